"""The body-model interface shared by Anny and SMPL-X.

Shapes: B batch, V vertices, F faces, J joints (the model's full skeleton),
P articulated pose joints (the root excluded), S shape coefficients.
"""
from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

if TYPE_CHECKING:
    from mcd.body.pose_prior import PosePrior

#: Body-part names of ``BodyModel.part_labels`` (index = label value).
PART_NAMES: tuple[str, ...] = (
    "head",
    "torso_front",
    "back",
    "gluteus",
    "thigh_left",
    "thigh_right",
    "lower_leg_left",
    "lower_leg_right",
    "foot_left",
    "foot_right",
    "sole_left",
    "sole_right",
    "arm_left",
    "arm_right",
    "hand_left",
    "hand_right",
)

#: The main body joints used by PJE for every body model (docs/conventions.md).
MAIN_JOINTS: tuple[str, ...] = (
    "pelvis",
    "hip_left", "hip_right",
    "knee_left", "knee_right",
    "ankle_left", "ankle_right",
    "foot_left", "foot_right",
    "spine",
    "neck",
    "head",
    "collar_left", "collar_right",
    "shoulder_left", "shoulder_right",
    "elbow_left", "elbow_right",
    "wrist_left", "wrist_right",
)


@dataclass
class BodyParams:
    """Parameters of B bodies (all tensors share dtype and device).

    shape: (B, S) Anny phenotypes in [0, 1] or SMPL-X betas.
    pose: (B, P, 3) axis-angle per articulated joint, in ``BodyModel.pose_joint_names`` order.
    global_orient: (B, 3) axis-angle of the root about the root joint.
    transl: (B, 3) translation (m) added after the global rotation.
    """

    shape: torch.Tensor
    pose: torch.Tensor
    global_orient: torch.Tensor
    transl: torch.Tensor

    @property
    def batch_size(self) -> int:
        return int(self.pose.shape[0])

    def detach(self) -> "BodyParams":
        return BodyParams(*(getattr(self, f.name).detach().clone() for f in fields(self)))

    def index(self, idx) -> "BodyParams":
        """Select frames: ``idx`` is anything torch indexing takes on the batch dim."""
        return BodyParams(*(getattr(self, f.name)[idx] for f in fields(self)))

    def to(self, dtype: torch.dtype | None = None, device=None) -> "BodyParams":
        return BodyParams(*(getattr(self, f.name).to(dtype=dtype, device=device) for f in fields(self)))

    def replace(self, **changes) -> "BodyParams":
        return replace(self, **changes)

    @staticmethod
    def cat(items: list["BodyParams"]) -> "BodyParams":
        return BodyParams(*(torch.cat([getattr(p, f.name) for p in items]) for f in fields(BodyParams)))


@dataclass
class BodyOutput:
    """Posed bodies.

    vertices: (B, V, 3). joints: (B, J, 3) skeleton joint positions.
    keypoints: (B, 25, 3) 3D positions of the OpenPose BODY_25 keypoints.
    main_joints: (B, len(MAIN_JOINTS), 3), the joints PJE is measured on.
    """

    vertices: torch.Tensor
    joints: torch.Tensor
    keypoints: torch.Tensor
    main_joints: torch.Tensor


def check_params(params: BodyParams, shape_dim: int, pose_joints: int) -> None:
    """Raise ValueError naming the field when ``params`` does not fit a model."""
    if not isinstance(params, BodyParams):
        raise TypeError(f"expected BodyParams, got {type(params).__name__}")
    B = params.pose.shape[0] if params.pose.dim() == 3 else None
    expected = {
        "shape": (B, shape_dim),
        "pose": (B, pose_joints, 3),
        "global_orient": (B, 3),
        "transl": (B, 3),
    }
    for name, want in expected.items():
        got = tuple(getattr(params, name).shape)
        if got != want:
            raise ValueError(f"BodyParams.{name}: expected shape {want}, got {got}")


def save_params(path: str | Path, params: BodyParams, model_name: str, model_version: str) -> None:
    """Write parameters to ``.npz`` (atomically) with the model's name and version."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp.npz")
    arrays = {f.name: getattr(params, f.name).detach().cpu().numpy() for f in fields(params)}
    np.savez(tmp, model=np.array(model_name), model_version=np.array(model_version), **arrays)
    tmp.replace(path)


@dataclass
class LoadedParams:
    params: BodyParams
    model_name: str
    model_version: str


def load_params(path: str | Path, dtype: torch.dtype = torch.float32) -> LoadedParams:
    """Read parameters written by :func:`save_params`."""
    path = Path(path)
    try:
        data = np.load(path, allow_pickle=False)
    except Exception as exc:  # noqa: BLE001 - re-raised with the file name
        raise ValueError(f"{path}: not a readable .npz body-parameter file ({exc})") from exc
    missing = [k for k in ("model", "model_version", "shape", "pose", "global_orient", "transl") if k not in data]
    if missing:
        raise ValueError(f"{path}: missing field(s) {missing}")
    params = BodyParams(*(torch.as_tensor(data[f.name], dtype=dtype) for f in fields(BodyParams)))
    return LoadedParams(params, str(data["model"]), str(data["model_version"]))


class BodyModel(torch.nn.Module):
    """A batched, differentiable body model (see ``mcd.body.anny_body`` / ``smplx_body``).

    Subclasses set: ``name``, ``version``, ``faces`` (F, 3) long, ``part_labels`` (V,) long,
    ``joint_names`` (J), ``pose_joint_names`` (P), ``shape_dim`` (S), ``canonical_axes``, and
    implement ``_forward`` and ``pose_prior``.
    """

    name: str
    version: str
    resolution: str
    shape_dim: int
    joint_names: list[str]
    pose_joint_names: list[str]
    #: (3, 3) columns: the body's left, back and up directions in the model's canonical coordinates.
    canonical_axes: np.ndarray

    @property
    def num_vertices(self) -> int:
        return int(self.part_labels.shape[0])

    @property
    def dtype(self) -> torch.dtype:
        # A registered buffer follows ``.to(dtype)`` like the model's own tensors.
        return self._dtype_probe.dtype

    def default_shape(self) -> torch.Tensor:
        """(S,) the neutral shape."""
        raise NotImplementedError

    #: (low, high) box of valid shape values; the optimisers clamp to it (unbounded by default).
    shape_bounds: tuple[float, float] = (-math.inf, math.inf)

    def fitting_model(self, resolution: str | None) -> "BodyModel":
        """The model an optimiser evaluates in place of this one: the same body (same parameters)
        at ``resolution`` where the model has several resolutions, else this model."""
        return self

    def fixed_shape(self, shape: torch.Tensor) -> contextlib.AbstractContextManager:
        """A context in which the model may reuse the rest geometry of the (1, S) ``shape``, held fixed
        by the caller (a speed-up only: outputs are unchanged). By default nothing is reused."""
        return contextlib.nullcontext()

    def pose_prior(self) -> "PosePrior":
        """The anatomical pose prior of this model (:mod:`mcd.body.pose_prior`), in its dtype."""
        raise NotImplementedError(f"body model {type(self).__name__} ({self.name!r}) defines no pose prior; "
                                  "subclasses implement pose_prior()")

    def default_params(self, batch_size: int = 1) -> BodyParams:
        """B bodies at the neutral shape, rest pose, identity root, origin."""
        B = batch_size
        dt = self.dtype
        return BodyParams(
            shape=self.default_shape().to(dt).expand(B, -1).clone(),
            pose=torch.zeros(B, len(self.pose_joint_names), 3, dtype=dt),
            global_orient=torch.zeros(B, 3, dtype=dt),
            transl=torch.zeros(B, 3, dtype=dt),
        )

    def pose_index(self, names: list[str]) -> list[int]:
        """Indices into ``pose`` of the given pose-joint names (ValueError on unknown names)."""
        unknown = [n for n in names if n not in self.pose_joint_names]
        if unknown:
            raise ValueError(f"unknown pose joint(s) {unknown} for body model {self.name}")
        return [self.pose_joint_names.index(n) for n in names]

    def part_mask(self, *part_names: str) -> np.ndarray:
        """(V,) bool mask of the vertices whose part is one of ``part_names``."""
        unknown = [p for p in part_names if p not in PART_NAMES]
        if unknown:
            raise ValueError(f"unknown body part(s) {unknown}; known: {PART_NAMES}")
        ids = [PART_NAMES.index(p) for p in part_names]
        return np.isin(self.part_labels.cpu().numpy(), ids)

    def forward(self, params: BodyParams) -> BodyOutput:
        check_params(params, self.shape_dim, len(self.pose_joint_names))
        return self._forward(params)

    def _forward(self, params: BodyParams) -> BodyOutput:
        raise NotImplementedError

    def save(self, path: str | Path, params: BodyParams) -> None:
        save_params(path, params, self.name, self.version)


def transform_params(model: BodyModel, params: BodyParams, rotation: torch.Tensor,
                     translation: torch.Tensor) -> BodyParams:
    """Parameters of the same bodies after the rigid map x -> rotation @ x + translation.

    rotation: (3, 3); translation: (3,). The model rotates about its root joint j0
    (which depends on shape), so transl' = A (j0 + t) + b - j0 and orient' = A R.
    """
    import roma

    dt = params.pose.dtype
    A = torch.as_tensor(rotation, dtype=dt)
    b = torch.as_tensor(translation, dtype=dt)
    if A.shape != (3, 3) or b.shape != (3,):
        raise ValueError(f"transform_params: expected rotation (3, 3) and translation (3,), "
                         f"got {tuple(A.shape)} and {tuple(b.shape)}")
    at_origin = params.replace(global_orient=torch.zeros_like(params.global_orient),
                               transl=torch.zeros_like(params.transl), pose=torch.zeros_like(params.pose))
    with torch.no_grad():
        j0 = model(at_origin).joints[:, 0].to(dt)
    R = roma.rotvec_to_rotmat(params.global_orient)
    orient = roma.rotmat_to_rotvec(A @ R)
    transl = (j0 + params.transl) @ A.T + b - j0
    return params.replace(global_orient=orient, transl=transl)
