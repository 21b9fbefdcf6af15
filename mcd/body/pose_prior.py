"""The anatomical pose prior of each body model (the tables behind E_theta and E_alpha in :mod:`mcd.energy.priors`).

The paper uses VPoser, whose weights are licensed; this module gives a prior
that fits the embedded Anny model (and maps onto SMPL-X's body joints) from
anatomy alone.

Pose prior. Each prior joint j has an anatomical frame F_j (3 x 3, rows = the
flexion, abduction and twist axes in the model's canonical rest coordinates)
and the rotation vector r_j of the joint (in the model's pose parameterisation,
whose axes are the rest axes: Anny's 'local-ref', SMPL-X's rest T-pose) is read
in that frame as a_j = F_j r_j (radians). Two terms use a_j:

* joint limits: sum_j sum_c relu(lower_jc - a_jc)^2 + relu(a_jc - upper_jc)^2,
  zero inside an anatomical box per joint;
* weak pull toward the nearest neutral pose: min_m sum_j sum_c w_jc (a_jc - mu_mjc)^2,
  the minimum taken per joint group (each leg on its own, the rest of the body),
  over three relaxed modes: "standing" (legs straight, arms hanging at the sides:
  shoulder (-0.2, 0.55, 0) from Anny's A-pose), "seated" (hips and knees flexed
  1.5 rad, arms a little forward (-0.4, 0.55, 0), elbows bent 0.3 rad more) and
  "knees_bent" (hips straight, knees flexed 1.4 rad: kneeling, or lying on a bed
  with the lower legs over its edge). A pull toward one pose alone would fight every
  seated frame; the modes play the role of a mixture prior's components, and every
  other joint's mode is its rest pose. Stage 1 also starts each frame from each mode.

The rotation-vector box is the small-angle reading of flexion / abduction / twist
angles; its bounds are generous so that seated, leaning and lying poses stay
inside. Anny frames are the canonical axes (x = the body's left, y = back,
z = up), except the elbows whose flexion axis is computed from the rest arm
(upper arm x forearm). Bounds for the left side and the centre, in radians
(flexion, abduction, twist), the right side mirrored:

=============  ============================  ==========================================
joint          lower / upper                 meaning of the positive direction
=============  ============================  ==========================================
hip            (-2.4, -0.9, -0.8) / (0.6,    +x extension (thigh back), +y adduction,
               0.5, 0.8)                     +z rotation about the vertical
knee           (-0.1, -0.15, -0.4) / (2.6,   +x flexion (shin back)
               0.15, 0.4)
ankle          (-0.6, -0.4, -0.5) / (0.9,    +x plantar flexion
               0.4, 0.5)
spine (x5)     (-0.2, -0.2, -0.25) /         +x forward bend, per vertebra group
               (0.4, 0.2, 0.25)
neck/head (x4) (-0.45, -0.35, -0.45) /       +x nod forward
               (0.5, 0.35, 0.45)
clavicle       (-0.35,) * 3 / (0.35,) * 3
shoulder       (-3.0, -2.4, -1.6) / (1.0,    +x extension (arm back), -y raise sideways
               1.4, 1.6)                     (from Anny's A-pose)
elbow          (-rest - 0.1, -0.25, -0.6) /  +flexion about upper-arm x forearm; the rest
               (2.6 - rest, 0.25, 0.6)       elbow is already bent by ``rest`` rad
=============  ============================  ==========================================

The ankle's flexion enters the pull as the sole's pitch relative to the pelvis
(hip + knee + ankle flexion, which add since all three turn about the lateral axis):
feet rest flat whatever the hips and knees do, instead of keeping the ankle at rest.

Pull weights w_jc are 1 for the hip, knee, ankle and shoulder flexion/abduction,
4 to 10 where keypoints see little (twists, the elbow's off-hinge axes), and 5
per spine bone / 4 per neck bone so that a whole spine bend of angle t costs
about t^2, like one joint (an L2 pull spreads a bend evenly over a chain).

Hyper-bending (E_alpha, as SMPLify): sum over elbows and knees of
exp(straight - flexion), where ``straight`` is the flexion component of a
straight limb. It grows exponentially past straight and gently favours bent limbs.

Shape prior (E_beta): squared distance of the shape to the model's neutral shape
(Anny: all phenotypes 0.5; SMPL-X: betas 0).

Shapes: B batch, P the model's pose joints, J the prior's joints, S shape size.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from mcd.body.base import BodyModel

# (name, lower, upper, pull weights) for the left side and the centre; "hinge" marks the elbow frame.
_ANNY_TABLE: tuple[tuple[str, tuple, tuple, tuple], ...] = (
    ("upperleg01.L", (-2.4, -0.9, -0.8), (0.6, 0.5, 0.8), (1.0, 1.0, 4.0)),
    ("lowerleg01.L", (-0.1, -0.15, -0.4), (2.6, 0.15, 0.4), (1.0, 10.0, 4.0)),
    ("foot.L", (-0.6, -0.4, -0.5), (0.9, 0.4, 0.5), (1.0, 4.0, 4.0)),
    *((f"spine0{i}", (-0.2, -0.2, -0.25), (0.4, 0.2, 0.25), (5.0, 5.0, 5.0)) for i in (5, 4, 3, 2, 1)),
    *((n, (-0.45, -0.35, -0.45), (0.5, 0.35, 0.45), (4.0, 4.0, 4.0)) for n in ("neck01", "neck02", "neck03", "head")),
    ("clavicle.L", (-0.35, -0.35, -0.35), (0.35, 0.35, 0.35), (10.0, 10.0, 10.0)),
    ("upperarm01.L", (-3.0, -2.4, -1.6), (1.0, 1.4, 1.6), (1.0, 1.0, 2.0)),
    ("lowerarm01.L", "hinge", (2.6, 0.25, 0.6), (1.0, 10.0, 4.0)),
)

#: Neutral poses the pull chooses between (anatomical components, left side; right mirrored).
MODE_NAMES = ("standing", "seated", "knees_bent")
_MODES = {
    "standing": {"upperarm01.L": (-0.2, 0.55, 0.0)},
    "seated": {"upperleg01.L": (-1.5, 0.0, 0.0), "lowerleg01.L": (1.5, 0.0, 0.0),
               "upperarm01.L": (-0.4, 0.55, 0.0), "lowerarm01.L": (0.3, 0.0, 0.0)},
    "knees_bent": {"lowerleg01.L": (1.4, 0.0, 0.0), "upperarm01.L": (-0.2, 0.55, 0.0)},
}
#: Joint groups that pick their nearest mode independently; "body" holds every other joint.
GROUP_NAMES = ("body", "leg_left", "leg_right")
_GROUPS = {
    "leg_left": ("upperleg01.L", "lowerleg01.L", "foot.L"),
    "leg_right": ("upperleg01.R", "lowerleg01.R", "foot.R"),
}

#: Anny bone -> SMPL-X body joint, for the joints the SMPL-X prior shares with Anny's table.
_ANNY_TO_SMPLX = {
    "upperleg01": "hip", "lowerleg01": "knee", "foot": "ankle", "spine05": "spine1", "spine03": "spine2",
    "spine01": "spine3", "neck01": "neck", "head": "head", "clavicle": "collar", "upperarm01": "shoulder",
    "lowerarm01": "elbow",
}
#: SMPL-X joints standing for several Anny bones: 3 spine joints for 5 bones, neck and head for 4.
_SMPLX_CHAIN_SCALE = {"spine05": 5 / 3, "spine03": 5 / 3, "spine01": 5 / 3, "neck01": 2.0, "head": 2.0}
#: SMPL-X rests in a T-pose: the arm is raised 0.84 rad further than Anny's A-pose, and the
#: elbow is straight where Anny's rest bends it by 0.73 rad.
_SMPLX_SHOULDER_SHIFT = 0.84
_ANNY_REST_ELBOW = 0.73


@dataclass
class PosePrior:
    """Anatomical pose prior of one body model (see the module docstring).

    joint_names: (J) prior joints, a subset of the model's ``pose_joint_names``.
    pose_index: (J,) long, their indices into ``BodyParams.pose``.
    frames: (J, 3, 3) rows = flexion, abduction, twist axes in canonical rest coordinates.
    lower, upper: (J, 3) joint-limit box on the anatomical components (rad).
    pull: (J, 3) weights of the pull toward the nearest neutral pose.
    modes: (M, J, 3) anatomical components of the neutral poses (``MODE_NAMES``).
    groups: (J,) long, index into ``GROUP_NAMES``: each group picks its nearest mode on its own.
    leg_rows: (L, 3) long, rows (into J) of each leg's hip, knee and ankle.
    hinge_rows: (H,) long, rows (into J) of the elbows and knees.
    hinge_straight: (H,) flexion component of a straight limb (rad).
    """

    joint_names: tuple[str, ...]
    pose_index: torch.Tensor
    frames: torch.Tensor
    lower: torch.Tensor
    upper: torch.Tensor
    pull: torch.Tensor
    modes: torch.Tensor
    groups: torch.Tensor
    leg_rows: torch.Tensor
    hinge_rows: torch.Tensor
    hinge_straight: torch.Tensor

    def to(self, dtype: torch.dtype) -> "PosePrior":
        f = {k: getattr(self, k).to(dtype) for k in ("frames", "lower", "upper", "pull", "modes", "hinge_straight")}
        return PosePrior(self.joint_names, self.pose_index, groups=self.groups, leg_rows=self.leg_rows,
                         hinge_rows=self.hinge_rows, **f)

    def mode_pose(self, mode: int, num_pose_joints: int) -> torch.Tensor:
        """(P, 3) pose vector (rotation vectors) of neutral mode ``mode`` (index into ``MODE_NAMES``)."""
        pose = torch.zeros(num_pose_joints, 3, dtype=self.frames.dtype)
        pose[self.pose_index] = torch.einsum("jcd,jc->jd", self.frames, self.modes[mode])
        return pose


@dataclass
class _Row:
    """One prior joint: its model name, Anny name, frame (3, 3), bounds and pull (3,), straight flexion,
    and the offset (3,) of Anny's rest pose in this model's components (left-side values)."""

    name: str
    anny_name: str
    frame: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    pull: np.ndarray
    straight: float | None
    offset: np.ndarray


def _mirror_name(name: str) -> str:
    return name[:-2] + ".R" if name.endswith(".L") else name


def _mirror(v: np.ndarray) -> np.ndarray:
    # Mirroring x -> -x keeps a rotation vector's x component and negates y and z.
    return v * np.array([1.0, -1.0, -1.0])


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _hinge_frame(shoulder: np.ndarray, elbow: np.ndarray, wrist: np.ndarray) -> tuple[np.ndarray, float]:
    """(3, 3) elbow frame (flexion axis, third axis, forearm) and the rest flexion angle."""
    upper, fore = _unit(elbow - shoulder), _unit(wrist - elbow)
    flex = _unit(np.cross(upper, fore))
    return np.stack([flex, np.cross(flex, fore), fore]), float(np.arccos(np.clip(upper @ fore, -1.0, 1.0)))


def _rest_joints(model: BodyModel) -> dict[str, np.ndarray]:
    with torch.no_grad():
        joints = model(model.default_params(1)).joints[0].double().cpu().numpy()
    return dict(zip(model.joint_names, joints))


def _assemble(model: BodyModel, rows: list[_Row]) -> PosePrior:
    names = [r.name for r in rows]
    dt = model.dtype
    modes = np.zeros((len(MODE_NAMES), len(rows), 3))
    for m, mode in enumerate(MODE_NAMES):
        for j, r in enumerate(rows):
            left = r.anny_name[:-2] + ".L" if r.anny_name.endswith(".R") else r.anny_name
            target = np.array(_MODES[mode].get(left, (0.0, 0.0, 0.0))) + r.offset
            modes[m, j] = _mirror(target) if r.anny_name.endswith(".R") else target
    groups = [next((g for g, bones in _GROUPS.items() if r.anny_name in bones), "body") for r in rows]
    hinge_rows = [j for j, r in enumerate(rows) if r.straight is not None]
    anny = [r.anny_name for r in rows]
    legs = [[anny.index(b + side) for b in ("upperleg01", "lowerleg01", "foot")] for side in (".L", ".R")
            if all(b + side in anny for b in ("upperleg01", "lowerleg01", "foot"))]
    return PosePrior(
        joint_names=tuple(names),
        pose_index=torch.as_tensor(model.pose_index(names), dtype=torch.long),
        frames=torch.as_tensor(np.stack([r.frame for r in rows]), dtype=dt),
        lower=torch.as_tensor(np.stack([r.lower for r in rows]), dtype=dt),
        upper=torch.as_tensor(np.stack([r.upper for r in rows]), dtype=dt),
        pull=torch.as_tensor(np.stack([r.pull for r in rows]), dtype=dt),
        modes=torch.as_tensor(modes, dtype=dt),
        groups=torch.as_tensor([GROUP_NAMES.index(g) for g in groups], dtype=torch.long),
        leg_rows=torch.as_tensor(legs, dtype=torch.long).reshape(-1, 3),
        hinge_rows=torch.as_tensor(hinge_rows, dtype=torch.long),
        hinge_straight=torch.as_tensor([rows[j].straight for j in hinge_rows], dtype=dt),
    )


def _table_rows(joint_frame, rename, rest_offsets: dict[str, np.ndarray] | None = None) -> list[_Row]:
    """Expand the left/centre table to both sides.

    joint_frame(anny_name) -> ((3, 3) frame, rest flexion or None); rename(anny_name) -> (model joint
    name, chain scale) or None for a bone the model lacks; the scale widens the bounds and divides the
    pull of a joint that stands for several Anny bones of a chain (spine, neck). rest_offsets: Anny
    bone (left side, no suffix) -> (3,) components of Anny's rest pose in the model's rest (the
    bounds and modes move by them).
    """
    rest_offsets = rest_offsets or {}
    rows = []
    for left_name, lower, upper, pull in _ANNY_TABLE:
        for name in dict.fromkeys((left_name, _mirror_name(left_name))):
            renamed = rename(name)
            if renamed is None:
                continue
            model_name, scale = renamed
            frame, rest_flex = joint_frame(name)
            hinge = lower == "hinge"
            lo = np.array([-rest_flex - 0.1, -0.25, -0.6]) if hinge else np.array(lower, dtype=float)
            hi = np.array(upper, dtype=float) - (np.array([rest_flex, 0.0, 0.0]) if hinge else 0.0)
            offset = np.asarray(rest_offsets.get(name.split(".")[0], np.zeros(3)), dtype=float)
            if not hinge:  # a hinge's bounds already come from the model's own rest flexion
                lo, hi = lo + offset, hi + offset
            if name.endswith(".R"):
                lo, hi = np.minimum(_mirror(lo), _mirror(hi)), np.maximum(_mirror(lo), _mirror(hi))
            straight = -(rest_flex or 0.0) if name.startswith(("lowerleg01", "lowerarm01")) else None
            rows.append(_Row(model_name, name, frame, scale * lo, scale * hi, np.array(pull, dtype=float) / scale,
                             straight, offset))
    return rows


def anny_pose_prior(model: BodyModel) -> PosePrior:
    """The anatomical pose prior of an Anny body (any resolution); ``AnnyBody.pose_prior``."""
    joints = _rest_joints(model)

    def joint_frame(name):
        if name.startswith("lowerarm01"):
            side = name[-2:]
            return _hinge_frame(joints["upperarm01" + side], joints["lowerarm01" + side], joints["wrist" + side])
        return model.canonical_axes.T, (0.0 if name.startswith("lowerleg01") else None)

    return _assemble(model, _table_rows(joint_frame, rename=lambda n: (n, 1.0)))


def smplx_pose_prior(model: BodyModel) -> PosePrior:
    """The same anatomy on SMPL-X's 21 body joints (rest T-pose, y up, facing +z); ``SMPLXBody.pose_prior``."""
    joints = _rest_joints(model)

    def rename(name):
        side = {".L": "left_", ".R": "right_"}.get(name[-2:], "")
        bone = name[:-2] if side else name
        if bone not in _ANNY_TO_SMPLX:
            return None
        return side + _ANNY_TO_SMPLX[bone], _SMPLX_CHAIN_SCALE.get(bone, 1.0)

    def joint_frame(name):
        if name.startswith("lowerarm01"):
            side = rename(name)[0].split("_")[0] + "_"
            # SMPL-X's rest elbow is straight: the forearm flexes toward the front (+z).
            fore = _unit(joints[side + "wrist"] - joints[side + "elbow"])
            flex = _unit(np.cross(fore, np.array([0.0, 0.0, 1.0])))
            return np.stack([flex, np.cross(flex, fore), fore]), 0.0
        return model.canonical_axes.T, (0.0 if name.startswith("lowerleg01") else None)

    offsets = {"upperarm01": np.array([0.0, _SMPLX_SHOULDER_SHIFT, 0.0]),
               "lowerarm01": np.array([_ANNY_REST_ELBOW, 0.0, 0.0])}
    return _assemble(model, _table_rows(joint_frame, rename, offsets))
