"""Procedural body motions on furniture: sitting down, seated shifting, lying down, getting up.

A motion is T frames of body parameters in the frame of a support surface (the *anchor
frame*): origin at the support's rest centre (``SupportSurface.centre``), z up, y along
``-facing`` and x along the body's left (``lateral``). Anny's canonical frame (facing -y,
left at +x) is thus a person facing the way the furniture faces (SMPL-X's, y up and facing
+z, is turned into it by the global orientation, :func:`synth.posture.posture_to_pose`); the
floor is the plane z = -surface_height. :func:`anchor_frame` maps the anchor frame to the world.

Every motion is a blend of a few key postures (:class:`synth.posture.Posture`, anatomical angles)
driven by smooth timing curves, plus smooth joint-angle noise; the root is then placed
by contact rules computed with the body model itself (feet planted on the floor,
buttocks or back on the rest support surface). The physics simulation settles the final
height. Randomised by seed: phenotype, timing, key angles and noise.

Shapes: T frames, P pose joints (``BodyModel.pose_joint_names``), S shape values,
V body vertices.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any, Callable

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from mcd.body import PART_NAMES, BodyModel
from synth.posture import Posture, joint_limits, posture_to_pose

__all__ = [
    "Motion",
    "MotionAnchor",
    "MOTIONS",
    "anchor_frame",
    "make_motion",
    "sample_shape",
    "sit_down",
    "seated_shift",
    "lie_down",
    "get_up",
]

#: Phenotype ranges (gender, age, muscle, weight, height, proportions) of sampled adults;
#: at Anny's scale these give about 55-90 kg and 1.65-1.90 m.
SHAPE_RANGES = ((0.0, 1.0), (0.65, 0.9), (0.3, 0.7), (0.3, 0.7), (0.3, 0.6), (0.4, 0.6))

#: Gap (m) left between the body and the rest support when a frame is placed; gravity closes it.
CLEARANCE = 0.005
#: Gap (m) kept between a seated person's shins and the front edge of the seat.
EDGE_GAP = 0.03


# ----------------------------------------------------------------------------- anchor
@dataclass(frozen=True)
class MotionAnchor:
    """The numbers of a support surface a motion needs (anchor frame, metres).

    surface_height: rest top of the support above the floor. half_depth: half extent along
    the facing direction (the front edge is at y = -half_depth). half_width: lateral half
    extent. back_distance: distance from the centre to the backrest face behind a seated
    person (+y), None without a backrest. front_edge: the support ends in a front edge
    over a rigid base (sofa, bed, stool) that the shins must clear; False for a beanbag.
    """

    surface_height: float
    half_depth: float
    half_width: float
    back_distance: float | None = None
    front_edge: bool = True

    def __post_init__(self):
        for name in ("surface_height", "half_depth", "half_width"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"MotionAnchor.{name}: expected a length > 0 (m), got {v!r}")
        if self.back_distance is not None and not (np.isfinite(self.back_distance) and self.back_distance > 0):
            raise ValueError(f"MotionAnchor.back_distance: expected None or > 0 (m), got {self.back_distance!r}")

    @staticmethod
    def from_scene(scene_build, support: str) -> "MotionAnchor":
        """Anchor of ``scene_build.supports[support]`` (a ``synth.scenes.SceneBuild``)."""
        supports = scene_build.supports
        if support not in supports:
            raise ValueError(f"support: expected one of {sorted(supports)}, got {support!r}")
        s = supports[support]
        back = None
        if "backrest" in supports and support != "lying":
            back = float((supports["backrest"].centre - s.centre) @ -s.facing)
            back = back if back > 0 else None
        floor = 0.0  # the room's floor top (synth.scenes.recipes.Room)
        return MotionAnchor(surface_height=float(s.centre[2] - floor), half_depth=float(s.half_extent[1]),
                            half_width=float(s.half_extent[0]), back_distance=back,
                            front_edge=scene_build.furniture_type != "beanbag")


def anchor_frame(support) -> tuple[np.ndarray, np.ndarray]:
    """(rotation (3, 3), origin (3,)): anchor frame -> world, x_world = R @ x + origin.

    support: a ``synth.scenes.SupportSurface`` (centre, facing, lateral, normal).
    """
    R = np.stack([np.asarray(support.lateral, float), -np.asarray(support.facing, float),
                  np.asarray(support.normal, float)], axis=1)
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise ValueError("support: lateral, -facing and normal must form a right-handed orthonormal frame")
    return R, np.asarray(support.centre, float)


# ----------------------------------------------------------------------------- motion
@dataclass
class Motion:
    """T frames of one person's motion in the anchor frame of ``support``.

    name: registry name. fps: frames per second. shape: (S,) body shape. pose: (T, P, 3)
    axis-angle per pose joint. global_orient: (T, 3) axis-angle and transl: (T, 3) metres,
    both in the anchor frame. support: name of the scene support surface that anchors it
    ("seat", "lying", ...). phases: {phase name: (first frame, end frame)}.
    meta: the seed and the sampled parameters. root: (3,) the model's root joint at rest for
    this shape (model coordinates): the body turns about it, and ``transl`` is where it goes
    (Anny's root is the origin; SMPL-X's is not).
    """

    name: str
    fps: float
    shape: np.ndarray
    pose: np.ndarray
    global_orient: np.ndarray
    transl: np.ndarray
    support: str
    phases: dict[str, tuple[int, int]] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)
    root: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @property
    def num_frames(self) -> int:
        return int(self.pose.shape[0])

    def to_world(self, rotation, origin) -> tuple[np.ndarray, np.ndarray]:
        """(global_orient (T, 3), transl (T, 3)) model parameters in the world, given the anchor
        frame's rotation (3, 3) and origin (3,) (see :func:`anchor_frame`)."""
        R = np.asarray(rotation, float)
        go = (Rotation.from_matrix(R) * Rotation.from_rotvec(self.global_orient)).as_rotvec()
        # The model adds its rest root to transl: subtract it so the root lands where the motion puts it.
        return go, self.transl @ R.T + np.asarray(origin, float) - self.root


# ----------------------------------------------------------------------------- helpers
def sample_shape(rng: np.random.Generator) -> np.ndarray:
    """(6,) an adult Anny phenotype drawn from SHAPE_RANGES."""
    return np.array([rng.uniform(lo, hi) for lo, hi in SHAPE_RANGES])


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * x * (x * (6.0 * x - 15.0) + 10.0)


def _ramp(t: np.ndarray, start: float, end: float) -> np.ndarray:
    """0 before ``start``, smooth rise, 1 after ``end`` (t, start, end in [0, 1])."""
    return _smoothstep((t - start) / max(end - start, 1e-9))


def _bump(t: np.ndarray, start: float, end: float) -> np.ndarray:
    """0 outside [start, end], a smooth hump of height 1 in between."""
    x = np.clip((t - start) / max(end - start, 1e-9), 0.0, 1.0)
    return np.sin(np.pi * x) ** 2


def _noise(rng: np.random.Generator, T: int, fps: float, dims: int, amplitude: float) -> np.ndarray:
    """(T, dims) smooth noise: per dimension, two sinusoids of 0.2-1.0 Hz with random phase."""
    t = np.arange(T) / fps
    out = np.zeros((T, dims))
    for _ in range(2):
        f = rng.uniform(0.2, 1.0, dims)
        ph = rng.uniform(0.0, 2 * np.pi, dims)
        out += np.sin(2 * np.pi * f * t[:, None] + ph)
    return amplitude / 2.0 * out


def _check_common(model, anchor, num_frames, fps, seed, shape):
    if not isinstance(model, BodyModel):
        raise TypeError(f"model: expected a mcd.body.BodyModel, got {type(model).__name__}")
    if not isinstance(anchor, MotionAnchor):
        raise TypeError(f"anchor: expected a MotionAnchor, got {type(anchor).__name__}")
    if not (isinstance(num_frames, (int, np.integer)) and num_frames >= 2):
        raise ValueError(f"num_frames: expected an integer >= 2, got {num_frames!r}")
    if not (np.isfinite(fps) and fps > 0):
        raise ValueError(f"fps: expected a rate > 0, got {fps!r}")
    if not isinstance(seed, (int, np.integer)):
        raise TypeError(f"seed: expected an int, got {type(seed).__name__}")
    if shape is not None:
        shape = np.asarray(shape, float)
        if shape.shape != (model.shape_dim,) or not np.isfinite(shape).all():
            raise ValueError(f"shape: expected {model.shape_dim} finite values, got shape {shape.shape}")
    return shape


class _Poser:
    """Batched forward kinematics of one person with the root at the origin (root placement
    helper). root: (3,) the model's rest root joint for this shape (``Motion.root``)."""

    def __init__(self, model: BodyModel, shape: np.ndarray):
        self.model = model
        self.shape = torch.as_tensor(shape, dtype=torch.float32)[None]
        labels = model.part_labels.cpu().numpy()
        self.masks = {p: labels == i for i, p in enumerate(PART_NAMES)}
        rest = model.default_params(1)
        rest.shape = self.shape.clone()
        with torch.no_grad():
            self.root = model(rest).joints[0, 0].double().numpy()

    def mask(self, *parts: str) -> np.ndarray:
        return np.any([self.masks[p] for p in parts], axis=0)

    def vertices(self, pose: np.ndarray, global_orient: np.ndarray) -> np.ndarray:
        """(T, V, 3) posed vertices with the root at the origin."""
        T = len(pose)
        p = self.model.default_params(T)
        p.shape = self.shape.expand(T, -1).clone()
        p.pose = torch.as_tensor(pose, dtype=torch.float32)
        p.global_orient = torch.as_tensor(global_orient, dtype=torch.float32)
        if self.root.any():  # Anny's root is at the origin already
            p.transl = torch.as_tensor(-self.root, dtype=torch.float32).expand(T, -1).clone()
        with torch.no_grad():
            return self.model(p).vertices.double().numpy()


def _frames(postures: list[Posture], model: BodyModel, noise: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(pose (T, P, 3), global_orient (T, 3)) of T postures plus (T, P, 3) noise on
    the driven joints."""
    pose, go = zip(*(posture_to_pose(c, model) for c in postures))
    pose = np.stack(pose)
    driven = model.pose_index(list(joint_limits(model)))
    pose[:, driven] += noise[:, driven]
    return pose, np.stack(go)


def _seated_posture(rng: np.random.Generator) -> Posture:
    return Posture(hip=np.radians(rng.uniform(80, 92)), knee=np.radians(85), trunk=np.radians(rng.uniform(0, 8)),
                   abduction=np.radians(rng.uniform(3, 10)), shoulder=np.radians(rng.uniform(15, 30)),
                   arm_down=np.radians(rng.uniform(30, 36)), elbow=np.radians(rng.uniform(55, 75)))


def _fit_knee(poser: _Poser, posture: Posture, floor_gap: float, anchor: MotionAnchor) -> Posture:
    """Knee flexion that puts the soles ``floor_gap`` above the floor while the thighs rest
    on the seat. Searched between 40 degrees and the hip flexion (vertical shins, lowest
    feet), where the gap falls monotonically; the nearer end when out of reach."""
    seat = poser.mask("gluteus", "thigh_left", "thigh_right")
    feet = poser.mask("sole_left", "sole_right", "foot_left", "foot_right")
    knees = np.linspace(np.radians(40), max(posture.hip, np.radians(41)), 16)
    trial = [replace(posture, knee=float(k)) for k in knees]
    pose, go = _frames(trial, poser.model, np.zeros((len(trial), len(poser.model.pose_joint_names), 3)))
    v = poser.vertices(pose, go)
    gap = _seat_root_z(v, seat) + v[:, feet, 2].min(axis=1) + anchor.surface_height
    return replace(posture, knee=float(np.interp(floor_gap, gap[::-1], knees[::-1])))


def _seat_root_z(v: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(T,) root height that puts the lowest masked vertex of (T, V, 3) at CLEARANCE."""
    return CLEARANCE - v[:, mask, 2].min(axis=1)


def _seat_y(anchor: MotionAnchor, poser: "_Poser", seated: np.ndarray, support_mask: np.ndarray) -> float:
    """Pelvis position along y on a seat: well back but clear of a backrest, and forward
    enough that the shins and feet clear the seat's front edge by EDGE_GAP.

    seated: (V, 3) the seated body with its root at the origin; support_mask: (V,) the
    vertices that rest on the seat.
    """
    y = 0.0
    if anchor.back_distance is not None:
        y = float(min(anchor.back_distance - 0.16, anchor.half_depth * 0.5))
    if anchor.front_edge:
        legs = poser.mask("lower_leg_left", "lower_leg_right", "foot_left", "foot_right", "sole_left", "sole_right")
        root_z = _seat_root_z(seated[None], support_mask)[0]
        below = legs & (seated[:, 2] + root_z < 0.0)
        if below.any():
            y = min(y, -anchor.half_depth - EDGE_GAP - float(seated[below, 1].max()))
    return y


def _shape_or_sample(shape, rng) -> np.ndarray:
    drawn = sample_shape(rng)
    return drawn if shape is None else np.asarray(shape, float)


@dataclass
class _Start:
    """What every motion sets up first. rng: its generator, whose first draws are the person's
    shape (S,); T frames; t: (T,) normalised time in [0, 1]; poser: that person's kinematics."""

    rng: np.random.Generator
    shape: np.ndarray
    T: int
    t: np.ndarray
    poser: _Poser


def _start(model, anchor, num_frames, fps, seed, shape) -> _Start:
    shape = _check_common(model, anchor, num_frames, fps, seed, shape)
    rng = np.random.default_rng(seed)
    shape = _shape_or_sample(shape, rng)
    T = int(num_frames)
    return _Start(rng, shape, T, np.linspace(0.0, 1.0, T), _Poser(model, shape))


# ----------------------------------------------------------------------------- motions
def _sit_sequence(model, anchor, m: _Start, fps, seed, noise_deg, name, reverse):
    rng, shape, T, t, poser = m.rng, m.shape, m.T, m.t, m.poser
    start = rng.uniform(0.08, 0.22)
    end = rng.uniform(0.7, 0.85)
    seated = _seated_posture(rng)
    floor_gap = rng.uniform(0.02, 0.05)
    seated = _fit_knee(poser, seated, floor_gap, anchor)
    standing = Posture(hip=np.radians(rng.uniform(0, 5)), knee=np.radians(rng.uniform(2, 8)),
                       trunk=np.radians(rng.uniform(0, 4)), shoulder=np.radians(rng.uniform(0, 10)),
                       arm_down=np.radians(rng.uniform(32, 38)), elbow=np.radians(rng.uniform(10, 25)))
    lean_peak = np.radians(rng.uniform(20, 35))
    s = _ramp(t, start, end)           # 0 standing -> 1 seated
    bump = _bump(t, start, end)         # forward trunk lean while lowering
    if reverse:
        s, bump = s[::-1], bump[::-1]
    postures = [replace(standing.blend(seated, w), trunk=standing.blend(seated, w).trunk + lean_peak * b)
               for w, b in zip(s, bump)]
    noise = np.radians(noise_deg) * _noise(rng, T, fps, len(model.pose_joint_names) * 3, 1.0).reshape(T, -1, 3)
    pose, go = _frames(postures, model, noise)
    v = poser.vertices(pose, go)

    seat_mask = poser.mask("gluteus", "thigh_left", "thigh_right")
    foot_mask = poser.mask("sole_left", "sole_right", "foot_left", "foot_right")
    seated_frame = -1 if not reverse else 0
    seat_root = np.array([0.0, _seat_y(anchor, poser, v[seated_frame], seat_mask),
                          _seat_root_z(v[seated_frame][None], seat_mask)[0]])
    # Feet stay where they are when seated; the pelvis follows from the joint angles.
    foot_xy = seat_root[:2] + v[seated_frame, foot_mask, :2].mean(axis=0)
    foot_gap = seat_root[2] + v[seated_frame, foot_mask, 2].min() + anchor.surface_height
    transl = np.zeros((T, 3))
    transl[:, :2] = foot_xy - v[:, foot_mask, :2].mean(axis=1)
    floor = -anchor.surface_height
    transl[:, 2] = floor + foot_gap * s - v[:, foot_mask, 2].min(axis=1)
    # Never lower the buttocks through the seat on the way down.
    over_seat = transl[:, 1] + v[:, seat_mask, 1].max(axis=1) > -anchor.half_depth
    transl[:, 2] = np.where(over_seat, np.maximum(transl[:, 2], _seat_root_z(v, seat_mask)), transl[:, 2])
    phases = _phases(T, start, end, reverse)
    meta = dict(seed=int(seed), start=start, end=end, lean_peak=lean_peak, floor_gap=floor_gap,
                seated_knee=seated.knee, seated_hip=seated.hip, noise_deg=noise_deg)
    return Motion(name, float(fps), shape, pose, go, transl, "seat", phases, meta, root=poser.root)


def _phases(T: int, start: float, end: float, reverse: bool) -> dict[str, tuple[int, int]]:
    a, b = int(round(start * (T - 1))), int(round(end * (T - 1)))
    if not reverse:
        return {"standing": (0, a), "sitting_down": (a, b), "seated": (b, T)}
    a, b = T - 1 - b, T - 1 - a
    return {"seated": (0, a), "getting_up": (a, b), "standing": (b, T)}


def sit_down(model: BodyModel, anchor: MotionAnchor, num_frames: int = 30, fps: float = 30.0, seed: int = 0,
             shape=None, noise_deg: float = 2.0) -> Motion:
    """Standing in front of the seat, then sitting down onto it (feet stay planted).

    model: body model (the low-resolution Anny is enough). anchor: the seat. shape: (S,)
    fixed phenotype, or None to sample one. noise_deg: amplitude of the joint-angle noise.
    """
    m = _start(model, anchor, num_frames, fps, seed, shape)
    return _sit_sequence(model, anchor, m, fps, seed, noise_deg, "sit_down", reverse=False)


def get_up(model: BodyModel, anchor: MotionAnchor, num_frames: int = 30, fps: float = 30.0, seed: int = 0,
           shape=None, noise_deg: float = 2.0) -> Motion:
    """Seated, then leaning forward and standing up (feet stay planted). Arguments as
    :func:`sit_down`."""
    m = _start(model, anchor, num_frames, fps, seed, shape)
    return _sit_sequence(model, anchor, m, fps, seed, noise_deg, "get_up", reverse=True)


def seated_shift(model: BodyModel, anchor: MotionAnchor, num_frames: int = 30, fps: float = 30.0, seed: int = 0,
                 shape=None, noise_deg: float = 2.0) -> Motion:
    """Seated: shifting the weight from side to side, then leaning back (against the
    backrest when there is one). Arguments as :func:`sit_down`."""
    m = _start(model, anchor, num_frames, fps, seed, shape)
    rng, shape, T, t, poser = m.rng, m.shape, m.T, m.t, m.poser
    seated = _fit_knee(poser, _seated_posture(rng), rng.uniform(0.02, 0.05), anchor)
    lean_start = rng.uniform(0.5, 0.65)
    shift_amp = rng.uniform(0.03, 0.06)
    side_amp = np.radians(rng.uniform(4, 9))
    cycles = rng.uniform(0.8, 1.5)
    phase = rng.uniform(0, 2 * np.pi)
    seat_mask = poser.mask("gluteus", "thigh_left", "thigh_right")
    back_mask = poser.mask("back")
    max_lean = np.radians(rng.uniform(18, 28) if anchor.back_distance is not None else rng.uniform(6, 12))
    sway = (np.sin(2 * np.pi * cycles * np.clip(t / lean_start, 0, 1) + phase)
            * (1 - _ramp(t, lean_start - 0.1, lean_start)))
    lean = max_lean * _ramp(t, lean_start, min(lean_start + 0.3, 1.0))
    # Reclining opens the hips and the shoulders so thighs and hands stay where they were.
    postures = [replace(seated, side=float(side_amp * w), lean=float(l), hip=float(seated.hip - l),
                       shoulder=float(seated.shoulder - l), trunk=float(seated.trunk * (1 - l / max_lean)))
               for w, l in zip(sway, lean)]
    noise = np.radians(noise_deg) * _noise(rng, T, fps, len(model.pose_joint_names) * 3, 1.0).reshape(T, -1, 3)
    pose, go = _frames(postures, model, noise)
    v = poser.vertices(pose, go)
    transl = np.zeros((T, 3))
    transl[:, 0] = shift_amp * sway
    transl[:, 1] = _seat_y(anchor, poser, v[0], seat_mask)
    if anchor.back_distance is not None:
        # Recline until the upper back reaches the backrest face, not beyond.
        back_y = transl[:, 1] + v[:, back_mask, 1].max(axis=1)
        transl[:, 1] -= np.maximum(back_y - anchor.back_distance, 0.0)
    transl[:, 2] = _seat_root_z(v, seat_mask)
    a = int(round(lean_start * (T - 1)))
    meta = dict(seed=int(seed), lean_start=lean_start, shift_amp=shift_amp, max_lean=max_lean, noise_deg=noise_deg)
    return Motion("seated_shift", float(fps), shape, pose, go, transl, "seat",
                  {"shifting": (0, a), "leaning_back": (a, T)}, meta, root=poser.root)


def lie_down(model: BodyModel, anchor: MotionAnchor, num_frames: int = 30, fps: float = 30.0, seed: int = 0,
             shape=None, noise_deg: float = 2.0) -> Motion:
    """Seated at the front edge, then lying back: flat on a long support (a bed: the
    thighs stay on the mattress, the lower legs hang over the edge), reclined on a short
    one (a beanbag). Anchored to the "lying" support. Arguments as :func:`sit_down`."""
    m = _start(model, anchor, num_frames, fps, seed, shape)
    rng, shape, T, t, poser = m.rng, m.shape, m.T, m.t, m.poser
    bed = anchor.half_depth > 0.7
    seated = _fit_knee(poser, _seated_posture(rng), rng.uniform(0.0, 0.04), anchor)
    end_lean = np.radians(rng.uniform(85, 90) if bed else rng.uniform(45, 60))
    start = rng.uniform(0.1, 0.25)
    end = rng.uniform(0.7, 0.9)
    lying = replace(seated, lean=float(end_lean), hip=float(seated.hip - end_lean + np.radians(rng.uniform(0, 10))),
                    trunk=0.0, neck=np.radians(rng.uniform(5, 15)), shoulder=np.radians(rng.uniform(-5, 5)),
                    elbow=np.radians(rng.uniform(5, 20)), arm_down=np.radians(rng.uniform(25, 35)))
    if not bed:
        # Reclined in a beanbag the hands rest on the belly, not pressed into the bag.
        lying = replace(lying, knee=float(seated.knee * rng.uniform(0.5, 0.8)), shoulder=np.radians(rng.uniform(0, 10)),
                        elbow=np.radians(rng.uniform(95, 110)), arm_down=np.radians(rng.uniform(25, 30)),
                        arm_twist=np.radians(rng.uniform(70, 85)))
    s = _ramp(t, start, end)
    postures = [seated.blend(lying, w) for w in s]
    noise = np.radians(noise_deg) * _noise(rng, T, fps, len(model.pose_joint_names) * 3, 1.0).reshape(T, -1, 3)
    pose, go = _frames(postures, model, noise)
    v = poser.vertices(pose, go)
    support_mask = poser.mask("gluteus", "thigh_left", "thigh_right", "back", "head")
    transl = np.zeros((T, 3))
    # On a bed the knees sit just past the edge; on a beanbag the pelvis sits on the crown.
    if bed:
        transl[:, 1] = _seat_y(anchor, poser, v[0], poser.mask("gluteus", "thigh_left", "thigh_right"))
    transl[:, 2] = _seat_root_z(v, support_mask)
    a, b = int(round(start * (T - 1))), int(round(end * (T - 1)))
    meta = dict(seed=int(seed), start=start, end=end, end_lean=end_lean, bed=bed, noise_deg=noise_deg)
    return Motion("lie_down", float(fps), shape, pose, go, transl, "lying",
                  {"seated": (0, a), "lying_down": (a, b), "lying": (b, T)}, meta, root=poser.root)


#: Motion registry: name -> generator(model, anchor, num_frames, fps, seed, shape, noise_deg).
MOTIONS: dict[str, Callable[..., Motion]] = {
    "sit_down": sit_down,
    "seated_shift": seated_shift,
    "lie_down": lie_down,
    "get_up": get_up,
}


def make_motion(name: str, model: BodyModel, anchor: MotionAnchor, num_frames: int = 30, fps: float = 30.0,
                seed: int = 0, **kwargs) -> Motion:
    """The motion ``name`` of :data:`MOTIONS` (ValueError on an unknown name)."""
    if name not in MOTIONS:
        raise ValueError(f"motion: expected one of {sorted(MOTIONS)}, got {name!r}")
    return MOTIONS[name](model, anchor, num_frames=num_frames, fps=fps, seed=seed, **kwargs)
