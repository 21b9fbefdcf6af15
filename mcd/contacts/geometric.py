"""The default body-centric contact estimator: pose-conditioned rules on body-part geometry and gravity.

POSA (the paper's estimator) is a learned cVAE whose weights are licensed; this one needs
no weights. A body rests on the regions that are lowest along gravity and face along it,
and which regions those are depends on the posture:

* feet on the floor (every posture): sole and foot vertices facing down, within
  ``floor_band`` of the body's lowest point;
* sitting (thighs nearer horizontal than vertical, torso not lying): gluteus and
  thigh vertices facing down, within ``seat_band`` of the lowest gluteus point (the seat,
  into which a soft cushion lets the buttocks sink);
* leaning back (sitting with the back tilted toward gravity): back and gluteus vertices
  facing backwards, within ``back_band`` of the body's most posterior point (the backrest);
* lying (torso within 60 degrees of horizontal): any vertex facing down within
  ``lying_band`` of the body's lowest point (the side facing gravity).

Posture weights and the tests are smooth (logistic), so the probabilities are graded
near the decision boundaries: probability = max over the rules of weight * test.

Shapes: B batch (frames), V body vertices.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from mcd.body import BodyModel
from mcd.contacts.base import ContactEstimator, body_vertices, unit_gravity
from mcd.geometry.mesh import vertex_normals


@dataclass(frozen=True)
class GeometricContactConfig:
    """Settings of :class:`GeometricContactEstimator` (lengths in m, cosines unitless).

    floor_band, seat_band, back_band, lying_band: height of the contact band of each rule.
    band_softness: logistic width of the band edges (m).
    facing_cos: a vertex faces the support when the cosine between its normal and the support
        direction exceeds this; facing_softness: logistic width of that test.
    seated_thigh_cos: thighs count as seated when |cos(thigh, vertical)| is below this.
    lying_torso_cos: the torso counts as lying when |cos(torso, vertical)| is below this.
    lean_sin: the back counts as leaning when it tilts toward gravity by more than asin(this).
    posture_softness: logistic width of the posture tests (cosine units).
    """

    floor_band: float = 0.03
    seat_band: float = 0.06
    back_band: float = 0.04
    lying_band: float = 0.06
    band_softness: float = 0.008
    facing_cos: float = 0.3
    facing_softness: float = 0.08
    seated_thigh_cos: float = 0.6
    lying_torso_cos: float = 0.5
    lean_sin: float = 0.2
    posture_softness: float = 0.05

    def __post_init__(self) -> None:
        for name in ("floor_band", "seat_band", "back_band", "lying_band", "band_softness", "facing_softness",
                     "posture_softness"):
            if not getattr(self, name) > 0:
                raise ValueError(f"GeometricContactConfig.{name}: expected > 0, got {getattr(self, name)}")
        for name in ("facing_cos", "seated_thigh_cos", "lying_torso_cos", "lean_sin"):
            if not -1.0 < getattr(self, name) < 1.0:
                raise ValueError(f"GeometricContactConfig.{name}: expected in (-1, 1), got {getattr(self, name)}")


def _unit(v: torch.Tensor) -> torch.Tensor:
    return v / v.norm(dim=-1, keepdim=True).clamp(min=1e-9)


def _long_axis(points: torch.Tensor) -> torch.Tensor:
    """(B, 3) unit principal axis (sign arbitrary) of (B, n, 3) point sets: a limb's direction."""
    centred = points - points.mean(1, keepdim=True)
    cov = centred.transpose(1, 2) @ centred
    return torch.linalg.eigh(cov.double())[1][..., -1].to(points.dtype)


class GeometricContactEstimator(ContactEstimator):
    """Rule-based contacts of a body model's posed meshes (see the module docstring)."""

    def __init__(self, body_model: BodyModel, config: GeometricContactConfig | None = None):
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
        self.torso_back, self.torso_front = mask("back"), mask("torso_front")
        self.head = mask("head")
        self.thighs = (mask("thigh_left"), mask("thigh_right"))

    def estimate(self, body, gravity_dir) -> torch.Tensor:
        """(B, V) contact probabilities of posed bodies; ``gravity_dir`` (3,) in their frame."""
        v = body_vertices(body, self.num_vertices)
        g = unit_gravity(gravity_dir, v.dtype)
        c = self.config
        n = vertex_normals(v, self.faces)
        up = -g
        height = v @ up  # (B, V)
        down = n @ g  # cosine between the normal and gravity

        def sig(x, width):
            return torch.sigmoid(x / width)

        def centre(m):
            return v[:, m].mean(1)

        def band(h, base, width):
            return sig(width - (h - base), c.band_softness)

        torso = _unit(centre(self.head) - centre(self.gluteus))
        lying = sig(c.lying_torso_cos - (torso @ up).abs(), c.posture_softness)
        thigh_cos = torch.stack([(_long_axis(v[:, t]) @ up).abs() for t in self.thighs])
        seated = sig(c.seated_thigh_cos - thigh_cos, c.posture_softness).amax(0) * (1 - lying)
        # The back's outward direction: from the chest to the back, square to the torso axis.
        posterior = centre(self.torso_back) - centre(self.torso_front)
        posterior = _unit(posterior - (posterior * torso).sum(-1, keepdim=True) * torso)
        leaning = sig((posterior @ g) - c.lean_sin, c.posture_softness) * seated

        facing_down = sig(down - c.facing_cos, c.facing_softness)
        lowest = height.amin(1, keepdim=True)
        feet = self.feet * facing_down * band(height, lowest, c.floor_band)
        seat_level = height[:, self.gluteus].amin(1, keepdim=True)
        seat = self.seat * facing_down * band(height, seat_level, c.seat_band) * seated[:, None]
        depth = torch.einsum("bvd,bd->bv", v, posterior)
        back_level = depth[:, self.back].amax(1, keepdim=True)
        facing_back = sig(torch.einsum("bvd,bd->bv", n, posterior) - c.facing_cos, c.facing_softness)
        back = self.back * facing_back * band(-depth, -back_level, c.back_band) * leaning[:, None]
        lying_rule = facing_down * band(height, lowest, c.lying_band) * lying[:, None]
        return torch.stack([feet, seat, back, lying_rule]).amax(0).float()
