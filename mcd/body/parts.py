"""Per-vertex body-part labels from skinning weights and rest-pose normals.

Every model maps its skeleton bones to coarse groups; the front/back and sole
splits use the rest-pose vertex normals, so the labels follow the geometry of
whichever topology is loaded.
"""
from __future__ import annotations

import numpy as np

from mcd.body.base import PART_NAMES

#: Bone groups a model maps its bones into (``bone_groups`` argument).
GROUPS = ("head", "torso", "pelvis", "thigh_left", "thigh_right", "lower_leg_left",
          "lower_leg_right", "foot_left", "foot_right", "arm_left", "arm_right",
          "hand_left", "hand_right")


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) area-weighted unit vertex normals of a mesh with (V, 3) vertices, (F, 3) faces."""
    tri = vertices[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    vn = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(vn, faces[:, k], fn)
    return vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-12)


def label_parts(
    rest_vertices: np.ndarray,
    faces: np.ndarray,
    dominant_group: np.ndarray,
    forward: np.ndarray,
    up: np.ndarray,
    hip_height: float,
) -> np.ndarray:
    """(V,) part label (index into PART_NAMES) per vertex.

    rest_vertices: (V, 3) rest pose; faces: (F, 3); dominant_group: (V,) index into GROUPS
    of the bone group with the largest skinning weight; forward, up: (3,) body axes at rest;
    hip_height: height of the hip joints along ``up``. The gluteus is the back-facing skin
    around the hips whichever bone dominates it (skinning splits buttocks between pelvis
    and thigh bones).
    """
    normals = vertex_normals(rest_vertices, faces)
    facing = normals @ forward
    groups = np.asarray(GROUPS)[dominant_group]
    names = np.empty(len(groups), dtype=object)
    for g in ("head", "thigh_left", "thigh_right", "lower_leg_left", "lower_leg_right",
              "arm_left", "arm_right", "hand_left", "hand_right"):
        names[groups == g] = g
    torso = groups == "torso"
    names[torso & (facing >= 0)] = "torso_front"
    names[torso & (facing < 0)] = "back"
    pelvis = groups == "pelvis"
    names[pelvis] = "torso_front"
    height = rest_vertices @ up - hip_height
    around_hips = (height > -0.12) & (height < 0.08) & np.isin(
        groups, ["pelvis", "torso", "thigh_left", "thigh_right"])
    names[around_hips & (facing < -0.2)] = "gluteus"
    for side in ("left", "right"):
        foot = groups == f"foot_{side}"
        sole = foot & (normals @ up < -0.5)
        names[foot & ~sole] = f"foot_{side}"
        names[sole] = f"sole_{side}"
    return np.array([PART_NAMES.index(n) for n in names], dtype=np.int64)
