"""SMPL-X (the user's licensed model files) behind the BodyModel interface.

Canonical frame of SMPL-X: y up, the body facing +z. Hands, jaw and eyes stay
at rest; the pose covers the 21 body joints.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from mcd.body.base import MAIN_JOINTS, BodyModel, BodyOutput, BodyParams
from mcd.body.parts import GROUPS, label_parts
from mcd.body.pose_prior import PosePrior, smplx_pose_prior

#: SMPL-X joint names, in the model's order, for the 55 skeleton joints.
SMPLX_JOINTS = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2",
    "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar",
    "right_collar", "head", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow",
    "left_wrist", "right_wrist", "jaw", "left_eye_smplhf", "right_eye_smplhf",
) + tuple(f"left_hand_{i}" for i in range(15)) + tuple(f"right_hand_{i}" for i in range(15))

#: Rows of smplx's joint output (skeleton + vertex-selected extras) in BODY_25 order.
#: 55.. are the extras: nose, right/left eye, right/left ear, left toes/heel, right toes/heel.
_BODY25_FROM_SMPLX = (55, 12, 17, 19, 21, 16, 18, 20, 0, 2, 5, 8, 1, 4, 7,
                      56, 57, 58, 59, 60, 61, 62, 63, 64, 65)

#: Joint of the SMPL-X skeleton for each of the main joints (``mcd.body.MAIN_JOINTS``); "spine" is spine2.
MAIN_FROM_SMPLX = {
    "pelvis": 0, "hip_left": 1, "hip_right": 2, "knee_left": 4, "knee_right": 5,
    "ankle_left": 7, "ankle_right": 8, "foot_left": 10, "foot_right": 11, "spine": 6,
    "neck": 12, "head": 15, "collar_left": 13, "collar_right": 14, "shoulder_left": 16,
    "shoulder_right": 17, "elbow_left": 18, "elbow_right": 19, "wrist_left": 20, "wrist_right": 21,
}


def _joint_group(name: str) -> str:
    side = "left" if name.startswith("left") else "right"
    if name.endswith("hip"):
        return f"thigh_{side}"
    if name.endswith("knee"):
        return f"lower_leg_{side}"
    if name.endswith(("ankle", "foot")):
        return f"foot_{side}"
    if name.endswith(("shoulder", "elbow")):
        return f"arm_{side}"
    if name.endswith("wrist") or "_hand_" in name:
        return f"hand_{side}"
    if name == "pelvis":
        return "pelvis"
    if name.startswith(("spine", "left_collar", "right_collar")):
        return "torso"
    return "head"


class SMPLXBody(BodyModel):
    """SMPL-X from a model folder (``SMPLX_<GENDER>.npz``) or a model file."""

    name = "smplx"
    resolution = "full"
    #: y up, facing +z, left +x.
    canonical_axes = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])

    def __init__(self, model_path: str | Path, gender: str = "neutral", num_betas: int = 10,
                 dtype: torch.dtype = torch.float32):
        super().__init__()
        import smplx

        path = Path(model_path)
        if not path.exists():
            raise FileNotFoundError(f"SMPL-X model path {path} does not exist")
        self.smplx = smplx.SMPLX(str(path), gender=gender, num_betas=num_betas, use_pca=False,
                                 flat_hand_mean=True, dtype=dtype)
        file = path if path.is_file() else path / f"SMPLX_{gender.upper()}.npz"
        self.version = f"smplx-{smplx.__version__ if hasattr(smplx, '__version__') else 'pkg'}/{file.name}"
        self.shape_dim = self.smplx.num_betas
        self.shape_names = [f"beta{i}" for i in range(self.shape_dim)]
        self.joint_names = list(SMPLX_JOINTS)
        self.pose_joint_names = list(SMPLX_JOINTS[1:22])
        self.register_buffer("_dtype_probe", torch.zeros(1, dtype=dtype))
        self.register_buffer("faces", torch.as_tensor(self.smplx.faces.astype(np.int64)), persistent=False)
        self.main_joint_index = [MAIN_FROM_SMPLX[n] for n in MAIN_JOINTS]

        with torch.no_grad():
            rest_out = self.smplx()
        rest = rest_out.vertices[0].double().numpy()
        hip_height = float(rest_out.joints[0, 1:3, 1].mean())
        dominant = self.smplx.lbs_weights.argmax(1).numpy()
        group = np.array([GROUPS.index(_joint_group(n)) for n in SMPLX_JOINTS])
        labels = label_parts(rest, self.faces.numpy(), group[dominant], forward=np.array([0.0, 0.0, 1.0]),
                             up=np.array([0.0, 1.0, 0.0]), hip_height=hip_height)
        self.register_buffer("part_labels", torch.as_tensor(labels), persistent=False)

    def pose_prior(self) -> PosePrior:
        return smplx_pose_prior(self)

    def default_shape(self) -> torch.Tensor:
        return torch.zeros(self.shape_dim, dtype=self.dtype)

    def _forward(self, params: BodyParams) -> BodyOutput:
        B = params.batch_size
        dt = self.dtype
        zeros = torch.zeros(B, 3, dtype=dt)
        out = self.smplx(
            betas=params.shape.to(dt),
            body_pose=params.pose.to(dt).reshape(B, -1),
            global_orient=params.global_orient.to(dt),
            transl=params.transl.to(dt),
            left_hand_pose=torch.zeros(B, 45, dtype=dt),
            right_hand_pose=torch.zeros(B, 45, dtype=dt),
            jaw_pose=zeros, leye_pose=zeros, reye_pose=zeros,
            expression=torch.zeros(B, self.smplx.num_expression_coeffs, dtype=dt),
        )
        joints = out.joints[:, : len(SMPLX_JOINTS)]
        return BodyOutput(vertices=out.vertices, joints=joints,
                          keypoints=out.joints[:, list(_BODY25_FROM_SMPLX)],
                          main_joints=joints[:, self.main_joint_index])
