"""Geometry: mesh cleaning and connectivity, ray casting, nearest neighbours, inside tests,
signed-distance grids, clustering, Procrustes alignment and ARAP deformation. NumPy in, NumPy
out, except where a docstring says torch."""
from mcd.geometry.arap import ArapDiagnostics, ArapResult, ArapSolver, arap_deform, cotangent_weights
from mcd.geometry.cluster import dbscan
from mcd.geometry.inside import InsideIndex, inside_mask, signed_distance
from mcd.geometry.mesh import (
    CleanMeshResult,
    SubMesh,
    TriMesh,
    as_points,
    boundary_edges,
    check_mesh,
    clean_mesh,
    edges,
    face_normals,
    is_closed,
    k_ring,
    subdivide,
    submesh,
    vertex_adjacency,
    vertex_normals,
)
from mcd.geometry.nearest import NearestResult, PointIndex, SurfaceIndex, SurfacePoints
from mcd.geometry.procrustes import ProcrustesResult, similarity_procrustes
from mcd.geometry.raycast import FirstHits, MeshRaycaster, RayHits, build_o3d_scene, first_hit
from mcd.geometry.sdf import SceneSDF, exposed_points, grid_bounds_around, sdf_from_scene

__all__ = [
    "ArapDiagnostics", "ArapResult", "ArapSolver", "arap_deform", "cotangent_weights",
    "dbscan",
    "InsideIndex", "inside_mask", "signed_distance",
    "CleanMeshResult", "SubMesh", "TriMesh", "as_points", "boundary_edges", "check_mesh", "clean_mesh",
    "edges", "face_normals", "is_closed", "k_ring", "subdivide", "submesh", "vertex_adjacency",
    "vertex_normals",
    "NearestResult", "PointIndex", "SurfaceIndex", "SurfacePoints",
    "ProcrustesResult", "similarity_procrustes",
    "FirstHits", "MeshRaycaster", "RayHits", "build_o3d_scene", "first_hit",
    "SceneSDF", "exposed_points", "grid_bounds_around", "sdf_from_scene",
]
