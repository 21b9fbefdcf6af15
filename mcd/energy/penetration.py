"""E_pen / E_rigid: penetration of the body into the scene (pure functions).

* :func:`sdf_penetration_term` - depth below a static scene's signed distance (PROX's E_pen,
  Stage 2's E_rigid on the rigid parts);
* :func:`tangent_plane_collisions` - the collision test of Stage 3's E_pen on a deforming mesh,
  where no signed distance holds; the colliding rows then enter
  :func:`mcd.energy.contact.contact_term`.

Shapes: B frames, V body vertices, R rows (body vertex, nearest scene point).
"""
from __future__ import annotations

import torch

from mcd.geometry.sdf import SceneSDF

__all__ = ["sdf_penetration_term", "tangent_plane_collisions"]


def sdf_penetration_term(vertices: torch.Tensor, sdf: SceneSDF, rows: torch.Tensor | None = None,
                         weight: float = 1.0) -> torch.Tensor:
    """(B,) weight times the mean over the V vertices of relu(-d)^2 (m^2), d the signed distance at
    (B, V, 3) vertices.

    rows: None, or (B, V) bool: only these vertices are queried, the others count 0 (a caller that
    knows which vertices lie near the scene saves the grid reads of the rest).
    """
    if vertices.ndim != 3 or vertices.shape[-1] != 3:
        raise ValueError(f"vertices: expected shape (B, V, 3), got {tuple(vertices.shape)}")
    if rows is None:
        return weight * torch.relu(-sdf.query(vertices)).square().mean(-1)
    if rows.shape != vertices.shape[:2]:
        raise ValueError(f"rows: expected shape {tuple(vertices.shape[:2])} (B, V), got {tuple(rows.shape)}")
    frame, vertex = rows.nonzero(as_tuple=True)
    depth2 = torch.relu(-sdf.query(vertices[frame, vertex])).square()
    return weight * vertices.new_zeros(len(vertices)).index_add(0, frame, depth2) / vertices.shape[1]


def tangent_plane_collisions(vertices: torch.Tensor, points: torch.Tensor, normals: torch.Tensor) -> torch.Tensor:
    """(R,) bool: the body vertex lies behind the scene's tangent plane at its nearest point,
    (s - v) . n > 0. vertices, points: (R, 3) body vertices and nearest scene points; normals:
    (R, 3) outward unit scene normals there. No gradient (a selection)."""
    if vertices.shape != points.shape or points.shape != normals.shape or vertices.shape[-1:] != (3,):
        raise ValueError(f"vertices, points, normals: expected (R, 3) each, got {tuple(vertices.shape)}, "
                         f"{tuple(points.shape)}, {tuple(normals.shape)}")
    with torch.no_grad():
        return ((points - vertices) * normals).sum(-1) > 0
