"""Anny (the free MakeHuman-based model) behind the BodyModel interface.

Canonical frame at rest: z up, the body facing -y, its left side at +x, the
root (pelvis) at the origin. Pose deltas use Anny's 'local-ref' parameterisation:
each joint's rotation is expressed in world-aligned axes of the rest pose.
"""
from __future__ import annotations

import functools

import numpy as np
import roma
import torch

from mcd.body.base import MAIN_JOINTS, BodyModel, BodyOutput, BodyParams
from mcd.body.body25 import BODY25_NAMES
from mcd.body.parts import GROUPS, label_parts

#: Resolution presets: name -> Anny topology.
RESOLUTIONS = {"full": "anny", "low": "notoes_collapse10pc"}

_MAIN_JOINT_BONES = {
    "pelvis": "root",
    "hip_left": "upperleg01.L", "hip_right": "upperleg01.R",
    "knee_left": "lowerleg01.L", "knee_right": "lowerleg01.R",
    "ankle_left": "foot.L", "ankle_right": "foot.R",
    "foot_left": "toe3-1.L", "foot_right": "toe3-1.R",
    "spine": "spine03",
    "neck": "neck01",
    "head": "head",
    "collar_left": "clavicle.L", "collar_right": "clavicle.R",
    "shoulder_left": "upperarm01.L", "shoulder_right": "upperarm01.R",
    "elbow_left": "lowerarm01.L", "elbow_right": "lowerarm01.R",
    "wrist_left": "wrist.L", "wrist_right": "wrist.R",
}


def _bone_group(label: str) -> str:
    side = "left" if label.endswith(".L") else "right"
    if label.startswith(("upperleg",)):
        return f"thigh_{side}"
    if label.startswith("lowerleg"):
        return f"lower_leg_{side}"
    if label.startswith(("foot", "toe")):
        return f"foot_{side}"
    if label.startswith(("shoulder", "upperarm", "lowerarm")):
        return f"arm_{side}"
    if label.startswith(("wrist", "finger", "metacarpal", "thumb")):
        return f"hand_{side}"
    if label.startswith(("root", "pelvis")):
        return "pelvis"
    if label.startswith(("spine", "clavicle", "breast")):
        return "torso"
    return "head"


def _rest_vertices(module) -> torch.Tensor:
    """(V, 3) rest-pose vertices at the neutral phenotype."""
    with torch.no_grad():
        shape = torch.full((1, len(module.phenotype_labels)), 0.5, dtype=module.dtype)
        return module(phenotype_kwargs=shape)["vertices"][0]


def _body25_regressor(full_module) -> torch.Tensor:
    """(25, V) BODY_25 regressor of the full topology from Anny's COCO-23 regressor."""
    import anny

    regressor = anny.KeypointsRegressor.coco(full_module)
    rows = {n: regressor.regression_weights[i] for i, n in enumerate(regressor.labels)}
    # OpenPose places the neck and mid-hip halfway between the shoulders and the hips.
    rows["neck"] = 0.5 * (rows["left_shoulder"] + rows["right_shoulder"])
    rows["mid_hip"] = 0.5 * (rows["left_hip"] + rows["right_hip"])
    return torch.stack([rows[n] for n in BODY25_NAMES])


def _transfer_regressor(weights: torch.Tensor, source_rest: torch.Tensor, target_rest: torch.Tensor) -> torch.Tensor:
    """Move (K, Vs) regression weights onto another topology of the same body.

    Each source vertex hands its weight to the nearest target vertex at rest;
    the rows still sum to one.
    """
    from scipy.spatial import cKDTree

    nearest = cKDTree(target_rest.numpy()).query(source_rest.numpy())[1]
    out = torch.zeros(weights.shape[0], target_rest.shape[0], dtype=weights.dtype)
    out.index_add_(1, torch.as_tensor(nearest), weights)
    return out


@functools.lru_cache(maxsize=None)
def _anny_module(topology: str):
    import anny

    return anny.Anny(topology=topology).to(torch.float32)


class AnnyBody(BodyModel):
    """Anny body; ``resolution`` "full" (13,718 vertices) or "low" (1,229 vertices)."""

    name = "anny"

    def __init__(self, resolution: str = "full", dtype: torch.dtype = torch.float32):
        super().__init__()
        if resolution not in RESOLUTIONS:
            raise ValueError(f"resolution: expected one of {sorted(RESOLUTIONS)}, got {resolution!r}")
        import anny

        self.resolution = resolution
        self.version = f"{anny.__version__}/{RESOLUTIONS[resolution]}"
        self.anny = _anny_module(RESOLUTIONS[resolution])
        self.shape_dim = len(self.anny.phenotype_labels)
        self.shape_names = list(self.anny.phenotype_labels)
        self.joint_names = list(self.anny.bone_labels)
        self.pose_joint_names = self.joint_names[1:]
        self.register_buffer("_dtype_probe", torch.zeros(1, dtype=torch.float32))
        faces = self.anny.get_triangular_faces().long()
        self.register_buffer("faces", faces, persistent=False)

        self.main_joint_index = [self.joint_names.index(_MAIN_JOINT_BONES[n]) for n in MAIN_JOINTS]
        rest = _rest_vertices(self.anny)
        regressor = _body25_regressor(_anny_module(RESOLUTIONS["full"]))
        if resolution != "full":
            regressor = _transfer_regressor(regressor, _rest_vertices(_anny_module(RESOLUTIONS["full"])), rest)
        self.register_buffer("keypoint_regressor", regressor.float(), persistent=False)
        weights = self.anny.vertex_bone_weights
        dominant_bone = self.anny.vertex_bone_indices.gather(1, weights.argmax(1, keepdim=True))[:, 0]
        bone_group = np.array([GROUPS.index(_bone_group(b)) for b in self.joint_names])
        hips = [self.joint_names.index(b) for b in ("upperleg01.L", "upperleg01.R")]
        hip_height = float(self.anny(phenotype_kwargs=torch.full((1, self.shape_dim), 0.5, dtype=self.anny.dtype))[
            "bone_poses"][0, hips, 2, 3].mean())
        labels = label_parts(rest.double().numpy(), faces.numpy(), bone_group[dominant_bone.numpy()],
                             forward=np.array([0.0, -1.0, 0.0]), up=np.array([0.0, 0.0, 1.0]),
                             hip_height=hip_height)
        self.register_buffer("part_labels", torch.as_tensor(labels), persistent=False)
        self.to(dtype)

    def to(self, *args, **kwargs):
        out = super().to(*args, **kwargs)
        self.anny.to(*args, **kwargs)
        return out

    def default_shape(self) -> torch.Tensor:
        return torch.full((self.shape_dim,), 0.5, dtype=self.dtype)

    #: Anny phenotypes are normalised to [0, 1].
    shape_bounds = (0.0, 1.0)

    def _forward(self, params: BodyParams) -> BodyOutput:
        B = params.batch_size
        dt = self.dtype
        deltas = torch.eye(4, dtype=dt).repeat(B, len(self.joint_names), 1, 1)
        deltas[:, 1:, :3, :3] = roma.rotvec_to_rotmat(params.pose.to(dt))
        shape = params.shape.to(dt)
        out = self.anny(pose_parameters=deltas, phenotype_kwargs=shape, pose_parameterization="local-ref")
        R = roma.rotvec_to_rotmat(params.global_orient.to(dt))
        t = params.transl.to(dt)[:, None]
        vertices = torch.einsum("bij,bvj->bvi", R, out["vertices"]) + t
        joints = torch.einsum("bij,bvj->bvi", R, out["bone_poses"][:, :, :3, 3]) + t
        keypoints = torch.einsum("kv,bvd->bkd", self.keypoint_regressor, vertices)
        return BodyOutput(vertices=vertices, joints=joints, keypoints=keypoints,
                          main_joints=joints[:, self.main_joint_index])


@functools.lru_cache(maxsize=None)
def load_anny(resolution: str = "full") -> AnnyBody:
    """The process-wide Anny body of a resolution (built once, then shared)."""
    return AnnyBody(resolution)
