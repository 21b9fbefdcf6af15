"""The default body-centric contact estimator: pose-conditioned rules on body-part geometry and gravity.

POSA (the paper's estimator) is a learned cVAE whose weights are licensed; this one needs
no weights. A body rests on the regions that are lowest along gravity and face along it,
and which regions those are depends on the posture. Four rules, each a posture weight
times a template times a test on the posed body:

* feet on the floor (standing; sitting at weight ``seated_feet``): the soles;
* sitting (thighs nearer horizontal than vertical, torso not lying): gluteus and back of
  the thighs on the seat;
* leaning back (sitting with the back tilted toward gravity by more than asin(lean_sin)):
  back and gluteus against the backrest;
* lying (torso within 60 degrees of horizontal): the back, buttocks and back of the thighs
  where level with the trunk's lowest point (legs hanging over an edge drop out).

A template is where that support touches the body in the prior's neutral pose
(:mod:`mcd.body.pose_prior`: standing for the feet and lying, seated for seat and back):
vertices facing the support within ``floor_band`` / ``seat_band`` / ``back_band`` /
``lying_band`` of its extreme point. Templates are anatomical, so they survive the pose
errors of a Stage-1 body; the test on the posed body (the same facing test, within
``gate_band`` of the support level) removes template vertices a limb has lifted away.
Posture weights and tests are logistic, so probabilities are graded near the decision
boundaries: probability = max over the rules.

The defaults were chosen on two generated `standard` sets (seeds 0 and 1: 24 sequences on sofa,
beanbag, bed and stool; sit down, seated shift, get up, lie down) against their ground truth
(vertices within 1 cm of the deformed scene) on the frames where the furniture carries at least
half of the body's weight, for the best worse-of-both-sets precision / recall on Stage-1 bodies:
0.592 / 0.604 (seed 0) and 0.607 / 0.595 (seed 1) per frame; averaged over +-2 frames, as the
pipeline does (``mcd.pipeline.ContactsConfig.temporal_window``), 0.626 / 0.620 and 0.641 / 0.612.
A body-only estimator meets an ambiguity there: whether seated feet reach the floor, whether the
thighs rest on the seat (a sofa) or not (a stool), and how far a light or a heavy body sinks in
are not visible in the body alone. Even a template of each vertex's contact frequency per posture,
measured on the scored frames themselves, reaches only 0.58 / 0.64 or 0.65 / 0.57. Seated feet
touch the floor in 17% and 39% of the seated frames of the two sets, so their rule weighs 0.45
(``seated_feet``): under the 0.5 of a contact label. Unlabelled, they are no longer pulled onto the
floor by Stage 2, which keeps them out of it with its rigid-scene penetration term instead
(``mcd.stages.stage2_config.Stage2Config.rigid_pen_weight``; without it `mcd_full`'s non-collision on
`standard` fell from 98.2% to 97.5%, with it 98.6%). Registering them in Stage 2 all the same, with
its raycast threshold lowered to 0.4, made its PJE on the seed-1 set 145.4 mm instead of 141.4.

Shapes: B batch (frames), V body vertices.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import torch

from mcd.body import BodyModel
from mcd.config import DictConfig, bounds
from mcd.contacts.base import ContactEstimator, body_vertices, unit_gravity
from mcd.geometry.mesh import vertex_normals


_POSITIVE = bounds(0.0, lo_open=True)
_COSINE = bounds(-1.0, 1.0, lo_open=True, hi_open=True)


@dataclass(frozen=True)
class GeometricContactConfig(DictConfig):
    """Settings of :class:`GeometricContactEstimator` (lengths in m, cosines unitless).

    floor_band, seat_band, back_band, lying_band: depth of each rule's template band (m).
    band_softness: logistic width of the band edges (m).
    facing_cos: a vertex faces the support when the cosine between its normal and the support
        direction exceeds this; facing_softness: logistic width of that test.
    seated_thigh_cos: thighs count as seated when |cos(thigh, vertical)| is below this.
    lying_torso_cos: the torso counts as lying when |cos(torso, vertical)| is below this.
    lean_sin: the back counts as leaning when it tilts toward gravity by more than asin(this).
    posture_softness: logistic width of the posture tests (cosine units).
    gate_band: a template vertex counts only where the posed body has it this close to the level of
        its rule's support (m), so that a raised limb drops out.
    seated_feet: weight of the feet rule while sitting (1: a seated body's lowest feet touch the
        floor; 0: only a standing body's do; 0.45: they may, see above).
    """

    floor_band: float = field(default=0.003, metadata=_POSITIVE)
    seat_band: float = field(default=0.035, metadata=_POSITIVE)
    back_band: float = field(default=0.01, metadata=_POSITIVE)
    lying_band: float = field(default=0.08, metadata=_POSITIVE)
    band_softness: float = field(default=0.008, metadata=_POSITIVE)
    facing_cos: float = field(default=0.4, metadata=_COSINE)
    facing_softness: float = field(default=0.08, metadata=_POSITIVE)
    seated_thigh_cos: float = field(default=0.6, metadata=_COSINE)
    lying_torso_cos: float = field(default=0.6, metadata=_COSINE)
    lean_sin: float = field(default=0.4, metadata=_COSINE)
    posture_softness: float = field(default=0.05, metadata=_POSITIVE)
    seated_feet: float = field(default=0.45, metadata=bounds(0.0, 1.0))
    gate_band: float = field(default=0.065, metadata=_POSITIVE)


def _unit(v: torch.Tensor) -> torch.Tensor:
    return v / v.norm(dim=-1, keepdim=True).clamp(min=1e-9)


def _long_axis(points: torch.Tensor) -> torch.Tensor:
    """(B, 3) unit principal axis (sign arbitrary) of (B, n, 3) point sets: a limb's direction."""
    centred = points - points.mean(1, keepdim=True)
    cov = centred.transpose(1, 2) @ centred
    return torch.linalg.eigh(cov.double())[1][..., -1].to(points.dtype)


def _sigmoid(x: torch.Tensor, width: float) -> torch.Tensor:
    return torch.sigmoid(x / width)


class GeometricContactEstimator(ContactEstimator):
    """Rule-based contacts of a body model's posed meshes (see the module docstring)."""

    def __init__(self, body_model: BodyModel, config: GeometricContactConfig | None = None):
        from mcd.body.pose_prior import MODE_NAMES

        self.config = config or GeometricContactConfig()
        if not isinstance(self.config, GeometricContactConfig):
            raise TypeError(f"config: expected a GeometricContactConfig, got {type(self.config).__name__}")
        self.num_vertices = body_model.num_vertices
        self.faces = body_model.faces.detach().cpu().numpy()

        def mask(*parts):
            return torch.as_tensor(body_model.part_mask(*parts))

        self.feet = mask("sole_left", "sole_right", "foot_left", "foot_right")
        self.seat = mask("gluteus", "thigh_left", "thigh_right")
        self.gluteus = mask("gluteus")
        self.back = mask("back", "gluteus")
        self.trunk = mask("back", "gluteus", "torso_front")
        self.lying_parts = [mask(p) for p in ("back", "gluteus", "thigh_left", "thigh_right")]
        self.torso_back, self.torso_front = mask("back"), mask("torso_front")
        self.head = mask("head")
        self.thighs = (mask("thigh_left"), mask("thigh_right"))
        # Templates: where each support touches the body in the prior's neutral poses.
        prior = body_model.pose_prior()
        P = len(body_model.pose_joint_names)
        poses = torch.stack([prior.mode_pose(MODE_NAMES.index(m), P) for m in ("standing", "seated")])
        with torch.no_grad():
            rest = body_model(body_model.default_params(2).replace(pose=poses.to(body_model.dtype))).vertices.double()
        up = _unit(rest[0, self.head].mean(0) - rest[0, self.feet].mean(0))
        self.templates = self._rules(rest, -up.expand(2, 3), gates=None)

    def _rules(self, v: torch.Tensor, g: torch.Tensor, gates) -> dict[str, torch.Tensor]:
        """Per rule (feet, seat, back, lying) the (B, V) test of vertices (B, V, 3) under gravity (B, 3).

        gates: None to compute the tight tests of the templates, else the posture weights; then
        every test is loosened (``gate_band``) and multiplied by its template.
        """
        c = self.config
        sig = _sigmoid
        n = vertex_normals(v, self.faces)
        height = -torch.einsum("bvd,bd->bv", v, g)
        down = torch.einsum("bvd,bd->bv", n, g)

        def band(h, base, width):
            return sig(width - (h - base), c.band_softness)

        def width(tight):
            return tight if gates is None else c.gate_band

        facing_down = sig(down - c.facing_cos, c.facing_softness)
        lowest = height.amin(1, keepdim=True)
        feet = self.feet * facing_down * band(height, lowest, width(c.floor_band))
        seat_level = height[:, self.seat].amin(1, keepdim=True)
        seat = self.seat * facing_down * band(height, seat_level, width(c.seat_band))
        _, posterior = self._torso_axes(v)
        depth = torch.einsum("bvd,bd->bv", v, posterior)
        back_level = depth[:, self.back].amax(1, keepdim=True)
        facing_back = sig(torch.einsum("bvd,bd->bv", n, posterior) - c.facing_cos, c.facing_softness)
        back = self.back * facing_back * band(-depth, -back_level, width(c.back_band))
        if gates is None:
            # Lying on the back: the standing pose with gravity along its posterior direction.
            # Each resting part (upper back, buttocks, thighs) touches at its own lowest region.
            lh = -torch.einsum("bvd,bd->bv", v, posterior)
            ld = sig(torch.einsum("bvd,bd->bv", n, posterior) - c.facing_cos, c.facing_softness)
            lying = torch.zeros_like(lh)
            for part in self.lying_parts:
                lying = torch.maximum(lying, part * ld * band(lh, lh[:, part].amin(1, keepdim=True), c.lying_band))
            return {"feet": feet[0], "seat": seat[1], "back": back[1], "lying": lying[0]}
        trunk_level = height[:, self.trunk].amin(1, keepdim=True)
        # Lying: the support is under the trunk; legs hanging over an edge reach below it.
        level = sig(c.gate_band + (height - trunk_level), c.band_softness) * band(height, trunk_level, c.gate_band)
        lying = facing_down * level
        t = self.templates
        return {"feet": feet * t["feet"] * gates["feet"][:, None], "seat": seat * t["seat"] * gates["seat"][:, None],
                "back": back * t["back"] * gates["back"][:, None],
                "lying": lying * t["lying"] * gates["lying"][:, None]}

    def _torso_axes(self, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, 3) unit torso axis (buttocks -> head) and posterior direction of (B, V, 3) bodies.

        The posterior direction goes from the chest to the back, square to the torso axis.
        """
        torso = _unit(v[:, self.head].mean(1) - v[:, self.gluteus].mean(1))
        posterior = v[:, self.torso_back].mean(1) - v[:, self.torso_front].mean(1)
        return torso, _unit(posterior - (posterior * torso).sum(-1, keepdim=True) * torso)

    def postures(self, v: torch.Tensor, g: torch.Tensor) -> dict[str, torch.Tensor]:
        """(B,) weights of the rules' postures for vertices (B, V, 3) under unit gravity (3,)."""
        c = self.config
        sig = _sigmoid
        up = -g
        torso, posterior = self._torso_axes(v)
        lying = sig(c.lying_torso_cos - (torso @ up).abs(), c.posture_softness)
        thigh_cos = torch.stack([(_long_axis(v[:, t]) @ up).abs() for t in self.thighs])
        seated = sig(c.seated_thigh_cos - thigh_cos, c.posture_softness).amax(0) * (1 - lying)
        leaning = sig((posterior @ g) - c.lean_sin, c.posture_softness) * seated
        standing = (1 - seated) * (1 - lying)
        return {"feet": torch.maximum(standing, seated * c.seated_feet), "seat": seated, "back": leaning,
                "lying": lying}

    def estimate(self, body, gravity_dir) -> torch.Tensor:
        """(B, V) contact probabilities of posed bodies; ``gravity_dir`` (3,) in their frame."""
        v = body_vertices(body, self.num_vertices).double()
        g = unit_gravity(gravity_dir, v.dtype)
        rules = self._rules(v, g.expand(len(v), 3), self.postures(v, g))
        return torch.stack(list(rules.values())).amax(0).float()
