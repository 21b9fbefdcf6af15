"""Volumetric linear elasticity of a scene's soft parts: tetrahedral meshes (TetGen), P1 stiffness,
and frictionless unilateral contact with a posed body. An estimator's model of the foam, independent
of the ground truth's simulator (MuJoCo) and of its background grid."""
from mcd.elastic.contact import BodySurface, ContactSolution, ElasticPart
from mcd.elastic.fem import lame_parameters, stiffness_matrix, strain, tet_gradients, tet_volumes
from mcd.elastic.tetmesh import PartTetMesh, TetrahedralisationError, soft_part_meshes, tetrahedralise

__all__ = [
    "BodySurface", "ContactSolution", "ElasticPart",
    "lame_parameters", "stiffness_matrix", "strain", "tet_gradients", "tet_volumes",
    "PartTetMesh", "TetrahedralisationError", "soft_part_meshes", "tetrahedralise",
]
