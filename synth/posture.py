"""Key postures of the procedural motions and how they become a body model's pose.

A :class:`Posture` is a few anatomical angles (hip and knee flexion, trunk lean, arm angles, ...);
:func:`posture_to_pose` turns it into the pose of a body model whose skeleton has a rig here (Anny's
and SMPL-X's joint names, rest-pose arm and elbow, joint limits), the rotations built in Anny's axes
and carried to the model's canonical axes. ``synth.motion`` blends postures over time.

Shapes: P pose joints (``BodyModel.pose_joint_names``).
"""
from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
from scipy.spatial.transform import Rotation

from mcd.body import BodyModel

__all__ = ["HINGES", "JOINT_LIMITS", "SMPLX_JOINT_LIMITS", "Posture", "joint_limits", "posture_to_pose"]

#: Largest rotation (rad) a motion may give each joint it drives; every other joint stays at rest.
JOINT_LIMITS: dict[str, float] = {
    **{f"upperleg01.{s}": np.radians(130) for s in "LR"},
    **{f"lowerleg01.{s}": np.radians(140) for s in "LR"},
    **{f"foot.{s}": np.radians(45) for s in "LR"},
    **{f"spine0{i}": np.radians(25) for i in range(1, 6)},
    "neck01": np.radians(40),
    **{f"upperarm01.{s}": np.radians(110) for s in "LR"},
    **{f"lowerarm01.{s}": np.radians(140) for s in "LR"},
}
#: JOINT_LIMITS for SMPL-X's joints (its three spine joints share Anny's five's range).
SMPLX_JOINT_LIMITS: dict[str, float] = {
    **{f"{s}_hip": np.radians(130) for s in ("left", "right")},
    **{f"{s}_knee": np.radians(140) for s in ("left", "right")},
    **{f"{s}_ankle": np.radians(45) for s in ("left", "right")},
    **{f"spine{i}": np.radians(25) for i in range(1, 4)},
    "neck": np.radians(40),
    **{f"{s}_shoulder": np.radians(110) for s in ("left", "right")},
    **{f"{s}_elbow": np.radians(140) for s in ("left", "right")},
}
#: Hinge joints: (axis, lowest allowed angle) of their flexion component (no hyper-extension).
HINGES: dict[str, tuple[np.ndarray, float]] = {
    **{f"lowerleg01.{s}": (np.array([1.0, 0.0, 0.0]), np.radians(-5)) for s in "LR"},
}


@dataclass(frozen=True)
class _Rig:
    """What :func:`posture_to_pose` needs of a body model's skeleton. Joint names take the side
    token ("{side}"); sides: (token, sign), left first, sign +1 on the left. elbow_axis_l: unit axis
    (rest frame, Anny's canonical axes) about which the left elbow flexes (the forearm moves
    forward), the right one its mirror image; rest_elbow: the rest pose's own elbow flexion;
    arm_raised: how far the rest arm is raised above Anny's A-pose (rad); limits: JOINT_LIMITS."""

    hip: str
    knee: str
    ankle: str
    shoulder: str
    elbow: str
    spine: tuple[str, ...]
    neck: str
    sides: tuple[tuple[str, float], tuple[str, float]]
    elbow_axis_l: np.ndarray
    rest_elbow: float
    arm_raised: float
    limits: dict[str, float]


#: Anny's rest pose already flexes the elbows by about 42 degrees and abducts the arms by
#: about 42 degrees from the vertical (the A-pose); SMPL-X's arms are straight and horizontal
#: (the T-pose), so its arm is lowered 48 degrees more and its elbow flexes about the vertical.
_RIGS = {
    "anny": _Rig(hip="upperleg01.{side}", knee="lowerleg01.{side}", ankle="foot.{side}",
                 shoulder="upperarm01.{side}", elbow="lowerarm01.{side}",
                 spine=("spine05", "spine04", "spine03", "spine02", "spine01"), neck="neck01",
                 sides=(("L", 1.0), ("R", -1.0)),
                 elbow_axis_l=np.array([-0.74, 0.0, -0.67]) / np.linalg.norm([-0.74, 0.0, -0.67]),
                 rest_elbow=np.radians(42.0), arm_raised=0.0, limits=JOINT_LIMITS),
    "smplx": _Rig(hip="{side}_hip", knee="{side}_knee", ankle="{side}_ankle", shoulder="{side}_shoulder",
                  elbow="{side}_elbow", spine=("spine1", "spine2", "spine3"), neck="neck",
                  sides=(("left", 1.0), ("right", -1.0)), elbow_axis_l=np.array([0.0, 0.0, -1.0]),
                  rest_elbow=0.0, arm_raised=np.radians(48.0), limits=SMPLX_JOINT_LIMITS),
}


def _rig(model: BodyModel) -> _Rig:
    if model.name not in _RIGS:
        raise ValueError(f"model: motions are rigged for {sorted(_RIGS)}, got body model {model.name!r}")
    return _RIGS[model.name]


def joint_limits(model: BodyModel) -> dict[str, float]:
    """{pose joint name: largest rotation (rad) a motion gives it} of ``model`` (JOINT_LIMITS for Anny)."""
    return _rig(model).limits


@dataclass(frozen=True)
class Posture:
    """A key posture in anatomical angles (radians), blended linearly over time.

    hip: thigh flexion (+ forward). knee: flexion (+ shank backwards). ankle: plantar flexion;
    None keeps the soles parallel to the floor. trunk: forward flexion spread over the
    spine. side: lateral trunk lean (+ to the body's left). neck: head flexion. lean: whole
    body pitch backwards about the pelvis (+ reclines). abduction: legs apart.
    shoulder: arm forward flexion. arm_down: arm lowered from the rest A-pose (about 0.73
    hangs it vertically). arm_twist: internal rotation of the arm (forearms towards the
    belly). elbow: elbow flexion (0 straight).
    """

    hip: float = 0.0
    knee: float = 0.0
    ankle: float | None = None
    trunk: float = 0.0
    side: float = 0.0
    neck: float = 0.0
    lean: float = 0.0
    abduction: float = 0.05
    shoulder: float = 0.1
    arm_down: float = 0.6
    arm_twist: float = 0.0
    elbow: float = 0.3

    def blend(self, other: "Posture", w: float) -> "Posture":
        """(1 - w) self + w other, field by field."""
        out = {}
        for f in fields(self):
            a, b = getattr(self, f.name), getattr(other, f.name)
            if a is None or b is None:
                out[f.name] = None
            else:
                out[f.name] = (1.0 - w) * a + w * b
        return Posture(**out)


def posture_to_pose(posture: Posture, model: BodyModel) -> tuple[np.ndarray, np.ndarray]:
    """(pose (P, 3), global_orient (3,)) of a posture for ``model`` (Anny or SMPL-X).

    The rotations are built in Anny's canonical axes (x: the body's left, y: its back, z: up),
    where Anny's 'local-ref' rotations compose down the chain in rest-aligned axes, so a child's
    flexion adds to its parent's about the same world axis in the sagittal plane. SMPL-X's
    rest joint frames are aligned with its canonical axes too and compose the same way, so its
    rotations are the same ones carried to its axes (``canonical_axes``), and its global
    orientation also turns its canonical frame (y up, facing +z) into the anchor frame.
    """
    rig = _rig(model)
    pose = np.zeros((len(model.pose_joint_names), 3))

    def put(name, rotvec):
        pose[model.pose_index([name])[0]] = rotvec

    # The sole's pitch in the world is -lean - hip + knee + ankle (about x): zero keeps it flat.
    ankle = posture.lean + posture.hip - posture.knee if posture.ankle is None else posture.ankle
    for s, sign in rig.sides:
        put(rig.hip.format(side=s), (Rotation.from_rotvec([0.0, -sign * posture.abduction, 0.0])
                                     * Rotation.from_rotvec([-posture.hip, 0.0, 0.0])).as_rotvec())
        put(rig.knee.format(side=s), [posture.knee, 0.0, 0.0])
        put(rig.ankle.format(side=s), [ankle, 0.0, 0.0])
        # Lower the arm to the side, turn it inwards about its (then vertical) axis, flex it forward.
        arm = (Rotation.from_rotvec([-posture.shoulder, 0.0, 0.0])
               * Rotation.from_rotvec([0.0, 0.0, -sign * posture.arm_twist])
               * Rotation.from_rotvec([0.0, sign * (posture.arm_down + rig.arm_raised), 0.0]))
        put(rig.shoulder.format(side=s), arm.as_rotvec())
        axis = rig.elbow_axis_l * np.array([1.0, 1.0, sign])
        put(rig.elbow.format(side=s), (posture.elbow - rig.rest_elbow) * axis)
    for name in rig.spine:
        put(name, [posture.trunk / len(rig.spine), posture.side / len(rig.spine), 0.0])
    put(rig.neck, [posture.neck, 0.0, 0.0])
    go = np.array([-posture.lean, 0.0, 0.0])
    C = np.asarray(model.canonical_axes, np.float64)
    if np.array_equal(C, np.eye(3)):
        return pose, go
    # Rotations in Anny's axes, carried to the model's: R' = C R C^T, whose rotation vector is C r.
    return pose @ C.T, (Rotation.from_rotvec(go) * Rotation.from_matrix(C.T)).as_rotvec()
