"""A small SMPL-X-format model file built from scratch (no licensed data).

An icosphere-based blob with the real SMPL-X kinematic tree: enough vertices
(10,242) for smplx's built-in keypoint vertex ids, joints spread over a
humanoid layout, one-hot skinning to the nearest joint.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

SMPLX_PARENTS = [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 15, 15, 15,
                 20, 25, 26, 20, 28, 29, 20, 31, 32, 20, 34, 35, 20, 37, 38,
                 21, 40, 41, 21, 43, 44, 21, 46, 47, 21, 49, 50, 21, 52, 53]


def _joint_layout() -> np.ndarray:
    """(55, 3) joint positions of a T-posed humanoid, y up, facing +z (SMPL-X frame)."""
    J = np.zeros((55, 3))
    base = {
        0: (0, 0, 0), 1: (0.09, -0.08, 0), 2: (-0.09, -0.08, 0), 3: (0, 0.1, 0), 4: (0.1, -0.48, 0),
        5: (-0.1, -0.48, 0), 6: (0, 0.22, 0), 7: (0.1, -0.88, 0), 8: (-0.1, -0.88, 0), 9: (0, 0.32, 0),
        10: (0.1, -0.93, 0.1), 11: (-0.1, -0.93, 0.1), 12: (0, 0.48, 0), 13: (0.08, 0.42, 0),
        14: (-0.08, 0.42, 0), 15: (0, 0.6, 0), 16: (0.18, 0.44, 0), 17: (-0.18, 0.44, 0),
        18: (0.45, 0.44, 0), 19: (-0.45, 0.44, 0), 20: (0.7, 0.44, 0), 21: (-0.7, 0.44, 0),
        22: (0, 0.55, 0.05), 23: (0.03, 0.65, 0.08), 24: (-0.03, 0.65, 0.08),
    }
    for j, p in base.items():
        J[j] = p
    for j in range(25, 55):
        wrist = J[20] if j < 40 else J[21]
        k = (j - 25) % 15
        J[j] = wrist + np.array([np.sign(wrist[0]) * (0.03 + 0.02 * (k % 3)), 0.0, 0.02 * (k // 3 - 2)])
    return J


def write_fake_smplx(folder: Path, seed: int = 0) -> Path:
    """Write ``SMPLX_NEUTRAL.npz`` into ``folder`` and return its path."""
    rng = np.random.default_rng(seed)
    sphere = trimesh.creation.icosphere(subdivisions=5)
    J = _joint_layout()
    # Stretch the sphere into a body-sized ellipsoid around the joints.
    v = sphere.vertices * np.array([0.35, 0.85, 0.15])
    nearest = np.argmin(((v[:, None] - J[None, :22]) ** 2).sum(-1), axis=1)
    V = len(v)
    weights = np.zeros((V, 55))
    weights[np.arange(V), nearest] = 1.0
    J_regressor = np.zeros((55, V))
    for j in range(55):
        d = np.linalg.norm(v - J[j], axis=1)
        idx = np.argsort(d)[:8]
        J_regressor[j, idx] = 1.0 / 8
    v_template = v
    J_from_reg = J_regressor @ v_template
    kintree = np.array([[4294967295] + SMPLX_PARENTS[1:], list(range(55))], dtype=np.int64)
    data = dict(
        v_template=v_template,
        f=sphere.faces.astype(np.int64),
        J_regressor=J_regressor,
        weights=weights,
        kintree_table=kintree,
        shapedirs=rng.normal(scale=1e-3, size=(V, 3, 20)),
        posedirs=np.zeros((V, 3, 54 * 9)),
        lmk_faces_idx=np.arange(51, dtype=np.int64),
        lmk_bary_coords=np.full((51, 3), 1.0 / 3),
        dynamic_lmk_faces_idx=np.zeros((79, 17), dtype=np.int64),
        dynamic_lmk_bary_coords=np.full((79, 17, 3), 1.0 / 3),
        hands_componentsl=np.eye(45), hands_componentsr=np.eye(45),
        hands_meanl=np.zeros(45), hands_meanr=np.zeros(45),
        joint_layout=J_from_reg,
    )
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "SMPLX_NEUTRAL.npz"
    np.savez(path, **data)
    return path
