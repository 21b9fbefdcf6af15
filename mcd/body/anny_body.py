"""Anny (the free MakeHuman-based model) behind the BodyModel interface.

Canonical frame at rest: z up, the body facing -y, its left side at +x, the
root (pelvis) at the origin. Pose deltas use Anny's 'local-ref' parameterisation:
each joint's rotation is expressed in world-aligned axes of the rest pose.
"""
from __future__ import annotations

import contextlib
import functools

import numpy as np
import roma
import torch

from mcd.body.base import MAIN_JOINTS, BodyModel, BodyOutput, BodyParams
from mcd.body.body25 import BODY25_NAMES
from mcd.body.parts import GROUPS, label_parts
from mcd.body.pose_prior import PosePrior, anny_pose_prior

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


def _cache_skinning_kernels() -> None:
    """Keep one Warp skinning kernel per dtype set (process-wide, idempotent).

    Anny's Warp skinning builds a new kernel object on every call, and Warp generates and hashes its
    code each time (about 1 ms, several per fit iteration); the kernel depends only on its
    arguments, all dtypes and a bone count, so a cached one computes the same.
    """
    try:
        from anny.skinning import warp_skinning
    except ImportError:  # no Warp: Anny skins with torch, nothing to cache
        return
    if not hasattr(warp_skinning.get_kernel, "cache_info"):
        warp_skinning.get_kernel = functools.lru_cache(maxsize=None)(warp_skinning.get_kernel)


@functools.lru_cache(maxsize=None)
def _anny_module(topology: str):
    import anny

    _cache_skinning_kernels()
    return anny.Anny(topology=topology).to(torch.float32)


class AnnyBody(BodyModel):
    """Anny body; ``resolution`` "full" (13,718 vertices) or "low" (1,229 vertices)."""

    name = "anny"
    #: z up, facing -y, left +x.
    canonical_axes = np.eye(3)

    def __init__(self, resolution: str = "full", dtype: torch.dtype = torch.float32):
        super().__init__()
        if resolution not in RESOLUTIONS:
            raise ValueError(f"resolution: expected one of {sorted(RESOLUTIONS)}, got {resolution!r}")
        import anny

        self.resolution = resolution
        self.version = f"{anny.__version__}/{RESOLUTIONS[resolution]}"
        self.anny = _anny_module(RESOLUTIONS[resolution])
        self._held_rest: tuple[torch.Tensor, dict[str, torch.Tensor]] | None = None  # see fixed_shape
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

    def fitting_model(self, resolution: str | None) -> BodyModel:
        """Anny at ``resolution`` (the process-wide instance, used only when its dtype is this
        model's: a shared model is never converted), else this model."""
        if resolution is None or resolution == self.resolution:
            return self
        fit = load_anny(resolution)
        return fit if fit.dtype == self.dtype else self

    def pose_prior(self) -> PosePrior:
        return anny_pose_prior(self)

    @contextlib.contextmanager
    def fixed_shape(self, shape: torch.Tensor):
        """Within the block, the rest geometry of the (1, S) ``shape`` is computed once.

        While a caller optimises poses with the shape held, each model call would rebuild the rest
        mesh and skeleton from it. Calls whose shapes all equal ``shape`` and need no gradient with
        respect to it reuse the block's rest geometry; anything else is computed as usual.
        """
        key = shape.detach().to(self.dtype).reshape(1, -1)
        with torch.no_grad():
            rest = self._rest_of(key)
        outer, self._held_rest = self._held_rest, (key, rest)
        try:
            yield
        finally:
            self._held_rest = outer

    def default_shape(self) -> torch.Tensor:
        return torch.full((self.shape_dim,), 0.5, dtype=self.dtype)

    #: Anny phenotypes are normalised to [0, 1].
    shape_bounds = (0.0, 1.0)

    def _rest_of(self, shape: torch.Tensor) -> dict[str, torch.Tensor]:
        """Anny's rest model ("rest_vertices" (U, V, 3), "rest_bone_poses" (U, J, 4, 4)) of (U, S) shapes."""
        _, phenotypes, local_changes, facial_actions = self.anny.get_tensor_inputs(None, shape, None, None)
        return self.anny.get_rest_model(
            self.anny._get_phenotype_blendshape_coefficients(phenotypes, local_changes, facial_actions))

    def _rest_geometry(self, shape: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Rest vertices (B, V, 3) and rest bone poses (B, J, 4, 4) of (B, S) shapes; the bone poses
        are one row (1, J, 4, 4) when all rows share it and it needs no gradient (the kinematics
        broadcast it, computing its constant parts once instead of per row).

        The rest geometry depends on the shape alone and is a large part of a forward and backward
        pass, and the rows of a batch usually share one shape (a sequence's frames). It is computed
        once per distinct shape: rows that are one tensor expanded (stride 0, one variable whose
        gradient sums over the rows), or rows of equal values when no gradient flows to the shape.
        Rows with their own storage whose shape needs a gradient keep their own computation: each
        row gets its own gradient.
        """
        B = shape.shape[0]
        needs_grad = torch.is_grad_enabled() and shape.requires_grad
        inverse = None
        if B == 1 or shape.stride(0) == 0:
            unique = shape[:1]
        elif needs_grad:
            unique = shape
        else:
            unique, inverse = torch.unique(shape, dim=0, return_inverse=True)
            if len(unique) == B:
                unique, inverse = shape, None
        unique = unique.to(self.dtype)
        held = self._held_rest
        if held is not None and not needs_grad and len(unique) == 1 and torch.equal(unique, held[0]):
            rest = held[1]
        else:
            rest = self._rest_of(unique)
        vertices, bone_poses = rest["rest_vertices"], rest["rest_bone_poses"]
        if inverse is not None:
            return vertices[inverse], bone_poses[inverse]
        if len(unique) == 1 and not bone_poses.requires_grad:
            return vertices.expand(B, -1, -1), bone_poses
        return vertices.expand(B, -1, -1), bone_poses.expand(B, -1, -1, -1)

    def _forward(self, params: BodyParams) -> BodyOutput:
        from anny.utils.kinematics import forward_kinematic

        B = params.batch_size
        dt = self.dtype
        deltas = torch.eye(4, dtype=dt).repeat(B, len(self.joint_names), 1, 1)
        deltas[:, 1:, :3, :3] = roma.rotvec_to_rotmat(params.pose.to(dt))
        rest_vertices, rest_bone_poses = self._rest_geometry(params.shape)
        # Anny's own forward pass (RiggedModelWithLinearBlendShapes.forward) from the rest geometry on;
        # its kinematics broadcast a one-row rest skeleton over the batch.
        a = self.anny
        transforms, bone_poses = forward_kinematic((a.kinematic_chain_levels, a.kinematic_chain_indices),
                                                   rest_bone_poses, deltas, "local-ref", a.reference_bone_orientations)
        posed = self.anny.get_skinned_vertices(rest_vertices, transforms)
        R = roma.rotvec_to_rotmat(params.global_orient.to(dt))
        t = params.transl.to(dt)[:, None]
        vertices = torch.einsum("bij,bvj->bvi", R, posed) + t
        joints = torch.einsum("bij,bvj->bvi", R, bone_poses[:, :, :3, 3]) + t
        keypoints = torch.einsum("kv,bvd->bkd", self.keypoint_regressor, vertices)
        return BodyOutput(vertices=vertices, joints=joints, keypoints=keypoints,
                          main_joints=joints[:, self.main_joint_index])


@functools.lru_cache(maxsize=None)
def load_anny(resolution: str = "full") -> AnnyBody:
    """The process-wide Anny body of a resolution (built once, then shared)."""
    return AnnyBody(resolution)
