"""Parameterised furniture, room and occluder recipes (validated dataclasses).

A recipe only describes; :func:`synth.scenes.build_scene` turns it into meshes. Every
furniture item has a local frame: origin on the floor at the centre of its footprint, z up,
and the side a person sits or lies down from facing +y (a seated person looks along +y).
Units: metres, kilograms, pascals, seconds.

Material defaults follow measured ranges of upholstery materials: polyurethane seat foam
has a compressive Young's modulus of roughly 10-100 kPa and a density of 30-60 kg/m^3;
mattress foam 20-60 kPa; bead-filled beanbags are softer (and much thicker, so they sink most).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Union

import numpy as np

__all__ = [
    "SoftMaterial",
    "MaterialRange",
    "MATERIAL_RANGES",
    "Sofa",
    "Beanbag",
    "Bed",
    "Stool",
    "Slab",
    "Room",
    "Occluder",
    "SceneRecipe",
    "Furniture",
    "FURNITURE_TYPES",
    "OCCLUDER_SIZES",
]


def _positive(obj, *names: str) -> None:
    for name in names:
        value = getattr(obj, name)
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
            raise ValueError(f"{type(obj).__name__}.{name}: expected a finite value > 0, got {value!r}")


def _non_negative(obj, *names: str) -> None:
    for name in names:
        value = getattr(obj, name)
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
            raise ValueError(f"{type(obj).__name__}.{name}: expected a finite value >= 0, got {value!r}")


def _less(obj, small: str, large: str) -> None:
    if not getattr(obj, small) < getattr(obj, large):
        raise ValueError(
            f"{type(obj).__name__}: expected {small} < {large}, got "
            f"{small}={getattr(obj, small)!r}, {large}={getattr(obj, large)!r}"
        )


def _finite_vector(obj, name: str, length: int) -> None:
    value = getattr(obj, name)
    arr = np.asarray(value, dtype=np.float64) if not isinstance(value, str) else None
    if arr is None or arr.shape != (length,) or not np.isfinite(arr).all():
        raise ValueError(f"{type(obj).__name__}.{name}: expected {length} finite numbers, got {value!r}")
    object.__setattr__(obj, name, tuple(float(x) for x in arr))


# ----------------------------------------------------------------------------- materials
@dataclass(frozen=True)
class SoftMaterial:
    """Isotropic soft material for MuJoCo flex elasticity (Saint Venant-Kirchhoff).

    young: Young's modulus (Pa), > 0. poisson: Poisson's ratio, in (-1, 0.5).
    density: kg/m^3, > 0. damping: Rayleigh stiffness damping (s), >= 0.
    """

    young: float
    poisson: float
    density: float
    damping: float = 0.02

    def __post_init__(self):
        _positive(self, "young", "density")
        _non_negative(self, "damping")
        nu = self.poisson
        if not (isinstance(nu, (int, float)) and math.isfinite(nu) and -1.0 < nu < 0.5):
            raise ValueError(f"SoftMaterial.poisson: expected a value in (-1, 0.5), got {nu!r}")


@dataclass(frozen=True)
class MaterialRange:
    """Uniform ranges to randomise a material: each field a (low, high) pair."""

    young: tuple[float, float]
    poisson: tuple[float, float]
    density: tuple[float, float]
    damping: tuple[float, float] = (0.01, 0.03)

    def __post_init__(self):
        for f in fields(self):
            lo, hi = getattr(self, f.name)
            if not lo <= hi:
                raise ValueError(f"MaterialRange.{f.name}: expected low <= high, got ({lo}, {hi})")
        # Both ends must be valid materials.
        SoftMaterial(self.young[0], self.poisson[0], self.density[0], self.damping[0])
        SoftMaterial(self.young[1], self.poisson[1], self.density[1], self.damping[1])

    def sample(self, rng: np.random.Generator) -> SoftMaterial:
        """One material drawn uniformly from the ranges (deterministic given ``rng``)."""
        return SoftMaterial(*(float(rng.uniform(*getattr(self, f.name))) for f in fields(self)))

    @property
    def middle(self) -> SoftMaterial:
        return SoftMaterial(*(0.5 * sum(getattr(self, f.name)) for f in fields(self)))


#: Realistic ranges per soft-part kind (used by the defaults and for randomisation).
MATERIAL_RANGES: dict[str, MaterialRange] = {
    "seat_foam": MaterialRange(young=(15e3, 80e3), poisson=(0.25, 0.4), density=(30.0, 60.0)),
    "back_foam": MaterialRange(young=(8e3, 40e3), poisson=(0.2, 0.4), density=(20.0, 40.0)),
    "mattress": MaterialRange(young=(15e3, 60e3), poisson=(0.25, 0.4), density=(35.0, 60.0)),
    "stool_foam": MaterialRange(young=(30e3, 100e3), poisson=(0.25, 0.4), density=(35.0, 60.0)),
    "beanbag": MaterialRange(young=(8e3, 30e3), poisson=(0.15, 0.35), density=(15.0, 30.0),
                             damping=(0.02, 0.05)),
}


def _default(kind: str, young: float) -> SoftMaterial:
    r = MATERIAL_RANGES[kind]
    return SoftMaterial(young, 0.5 * sum(r.poisson), 0.5 * sum(r.density), 0.5 * sum(r.damping))


def _check_material(obj, *names: str) -> None:
    for name in names:
        if not isinstance(getattr(obj, name), SoftMaterial):
            got = type(getattr(obj, name)).__name__
            raise TypeError(f"{type(obj).__name__}.{name}: expected a SoftMaterial, got {got}")


# ----------------------------------------------------------------------------- furniture
@dataclass(frozen=True)
class Sofa:
    """A sofa: rigid frame (base, two arms, back) with soft seat cushions and a back cushion.

    width: outer width along x. depth: outer depth along y. seat_height: top of the seat
    cushions above the floor. cushion_thickness: seat cushions. n_seats: seat cushions side
    by side. arm_width, arm_height: arms (height of their top above the floor).
    back_height: top of the rigid back. back_thickness: rigid back along y.
    back_cushion_thickness: along y; back_cushion_height: vertical extent above the seat.
    gap: clearance between neighbouring cushions and between cushions and the frame.
    """

    width: float = 1.9
    depth: float = 0.9
    seat_height: float = 0.45
    cushion_thickness: float = 0.14
    n_seats: int = 2
    arm_width: float = 0.16
    arm_height: float = 0.62
    back_height: float = 0.85
    back_thickness: float = 0.15
    back_cushion_thickness: float = 0.16
    back_cushion_height: float = 0.36
    gap: float = 0.01
    seat_material: SoftMaterial = field(default_factory=lambda: _default("seat_foam", 30e3))
    back_material: SoftMaterial = field(default_factory=lambda: _default("back_foam", 15e3))

    def __post_init__(self):
        _positive(self, "width", "depth", "seat_height", "cushion_thickness", "arm_width", "arm_height",
                  "back_height", "back_thickness", "back_cushion_thickness", "back_cushion_height")
        _non_negative(self, "gap")
        if not (isinstance(self.n_seats, int) and self.n_seats >= 1):
            raise ValueError(f"Sofa.n_seats: expected an integer >= 1, got {self.n_seats!r}")
        _less(self, "cushion_thickness", "seat_height")
        _less(self, "seat_height", "arm_height")
        _less(self, "seat_height", "back_height")
        if self.seat_width <= 0.2:
            raise ValueError(f"Sofa: each seat cushion would be {self.seat_width:.3f} m wide (width={self.width}, "
                             f"arm_width={self.arm_width}, n_seats={self.n_seats}); expected > 0.2 m")
        if self.seat_depth <= 0.3:
            raise ValueError(f"Sofa: seat depth would be {self.seat_depth:.3f} m (depth={self.depth}, "
                             f"back_thickness={self.back_thickness}, "
                             f"back_cushion_thickness={self.back_cushion_thickness}); expected > 0.3 m")
        if self.seat_height + self.back_cushion_height > self.back_height + 0.1:
            raise ValueError("Sofa.back_cushion_height: the back cushion would rise more than 0.1 m above back_height")
        _check_material(self, "seat_material", "back_material")

    @property
    def seat_width(self) -> float:
        """Width of one seat cushion (m)."""
        inner = self.width - 2 * self.arm_width - (self.n_seats + 1) * self.gap
        return inner / self.n_seats

    @property
    def seat_depth(self) -> float:
        """Depth of the seat cushions, from the back cushion to the front (m)."""
        return self.depth - self.back_thickness - self.back_cushion_thickness - 2 * self.gap


@dataclass(frozen=True)
class Beanbag:
    """A beanbag: one soft, squashed, rounded blob resting on the floor.

    radius_x, radius_y: horizontal semi-axes. height: total height. centre_height: height of
    the widest section above the floor. bottom_flatness: superellipse exponent of the lower
    half (> 2 flattens the bottom onto the floor); top_roundness: exponent of the upper half
    (2 = ellipsoidal dome). pin_height: nodes below this height are held by the floor.
    """

    radius_x: float = 0.45
    radius_y: float = 0.42
    height: float = 0.65
    centre_height: float = 0.25
    bottom_flatness: float = 4.0
    top_roundness: float = 2.2
    pin_height: float = 0.02
    material: SoftMaterial = field(default_factory=lambda: _default("beanbag", 15e3))

    def __post_init__(self):
        _positive(self, "radius_x", "radius_y", "height", "centre_height", "pin_height")
        _less(self, "centre_height", "height")
        _less(self, "pin_height", "centre_height")
        for name in ("bottom_flatness", "top_roundness"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and 1.5 <= value <= 10):
                raise ValueError(f"Beanbag.{name}: expected a value in [1.5, 10], got {value!r}")
        _check_material(self, "material")


@dataclass(frozen=True)
class Bed:
    """A bed: rigid frame (base box and headboard) carrying a mattress.

    width (x), length (y, the headboard at -y): outer frame size. frame_height: top of the
    base under the mattress. mattress_thickness. headboard_height: top of the headboard
    above the floor; headboard_thickness along y. gap: clearance mattress-headboard.
    """

    width: float = 1.4
    length: float = 2.05
    frame_height: float = 0.3
    mattress_thickness: float = 0.2
    headboard_height: float = 0.95
    headboard_thickness: float = 0.06
    gap: float = 0.01
    material: SoftMaterial = field(default_factory=lambda: _default("mattress", 25e3))

    def __post_init__(self):
        _positive(self, "width", "length", "frame_height", "mattress_thickness", "headboard_height",
                  "headboard_thickness")
        _non_negative(self, "gap")
        if self.headboard_height <= self.frame_height + self.mattress_thickness:
            raise ValueError(f"Bed.headboard_height: expected > frame_height + mattress_thickness "
                             f"= {self.frame_height + self.mattress_thickness}, got {self.headboard_height}")
        if self.length - self.headboard_thickness - self.gap <= 0.5:
            raise ValueError(f"Bed.length: leaves no room for a mattress, got {self.length}")
        _check_material(self, "material")


@dataclass(frozen=True)
class Stool:
    """A round stool: rigid legs and seat plate with a soft round top cushion.

    radius: seat radius. height: top of the cushion above the floor. top_thickness: cushion.
    plate_thickness: rigid plate under it. n_legs, leg_radius, leg_inset (leg axis distance
    inside the seat rim).
    """

    radius: float = 0.18
    height: float = 0.46
    top_thickness: float = 0.06
    plate_thickness: float = 0.025
    n_legs: int = 4
    leg_radius: float = 0.018
    leg_inset: float = 0.04
    material: SoftMaterial = field(default_factory=lambda: _default("stool_foam", 50e3))

    def __post_init__(self):
        _positive(self, "radius", "height", "top_thickness", "plate_thickness", "leg_radius", "leg_inset")
        if not (isinstance(self.n_legs, int) and self.n_legs >= 3):
            raise ValueError(f"Stool.n_legs: expected an integer >= 3, got {self.n_legs!r}")
        if self.top_thickness + self.plate_thickness >= self.height:
            raise ValueError(f"Stool.height: expected > top_thickness + plate_thickness, got {self.height}")
        if self.leg_inset + self.leg_radius >= self.radius:
            raise ValueError("Stool.leg_inset: legs would stick out of the seat")
        _check_material(self, "material")


@dataclass(frozen=True)
class Slab:
    """A soft rectangular block lying on the floor (a probe for material tests).

    size: (x, y, z) lengths. The bottom face is pinned to the floor.
    """

    size: tuple[float, float, float] = (0.6, 0.6, 0.15)
    material: SoftMaterial = field(default_factory=lambda: _default("seat_foam", 30e3))

    def __post_init__(self):
        _finite_vector(self, "size", 3)
        if min(self.size) <= 0:
            raise ValueError(f"Slab.size: expected 3 lengths > 0, got {self.size}")
        _check_material(self, "material")


Furniture = Union[Sofa, Beanbag, Bed, Stool, Slab]
FURNITURE_TYPES = {"sofa": Sofa, "beanbag": Beanbag, "bed": Bed, "stool": Stool, "slab": Slab}


# ----------------------------------------------------------------------------- room
@dataclass(frozen=True)
class Room:
    """Rigid floor (top face at z = 0) and optional walls.

    size: (x, y) floor extent, centred on the world origin. walls: which sides carry a wall,
    any of "back" (-y), "front" (+y), "left" (-x), "right" (+x). wall_height, thickness.
    """

    size: tuple[float, float] = (5.0, 4.0)
    walls: tuple[str, ...] = ("back", "left")
    wall_height: float = 2.5
    thickness: float = 0.1

    def __post_init__(self):
        _finite_vector(self, "size", 2)
        if min(self.size) <= 0:
            raise ValueError(f"Room.size: expected 2 lengths > 0, got {self.size}")
        _positive(self, "wall_height", "thickness")
        bad = set(self.walls) - {"back", "front", "left", "right"}
        if bad or len(set(self.walls)) != len(self.walls):
            raise ValueError(f"Room.walls: expected distinct names among back/front/left/right, got {self.walls!r}")
        object.__setattr__(self, "walls", tuple(self.walls))


#: Default (x, y, z) sizes of occluder kinds (m).
OCCLUDER_SIZES = {"table": (1.0, 0.6, 0.74), "cabinet": (0.8, 0.45, 1.2), "box": (0.45, 0.35, 0.35)}


@dataclass(frozen=True)
class Occluder:
    """A rigid object standing on the floor, used to occlude the person.

    kind: "table" (top and four legs), "cabinet" or "box" (solid blocks).
    position: (x, y) world position of its footprint centre. yaw: rotation about z (rad).
    size: (x, y, z) lengths; None takes :data:`OCCLUDER_SIZES` [kind].
    """

    kind: str
    position: tuple[float, float]
    yaw: float = 0.0
    size: tuple[float, float, float] | None = None

    def __post_init__(self):
        if self.kind not in OCCLUDER_SIZES:
            raise ValueError(f"Occluder.kind: expected one of {sorted(OCCLUDER_SIZES)}, got {self.kind!r}")
        _finite_vector(self, "position", 2)
        if not math.isfinite(self.yaw):
            raise ValueError(f"Occluder.yaw: expected a finite angle, got {self.yaw!r}")
        if self.size is None:
            object.__setattr__(self, "size", OCCLUDER_SIZES[self.kind])
        _finite_vector(self, "size", 3)
        if min(self.size) <= 0:
            raise ValueError(f"Occluder.size: expected 3 lengths > 0, got {self.size}")


@dataclass(frozen=True)
class SceneRecipe:
    """One furniture item placed in a room, plus occluders.

    position: (x, y) world position of the furniture's local origin; yaw: its rotation about
    z (rad). The furniture footprint and occluders must lie on the floor and must not overlap.
    """

    furniture: Furniture
    room: Room = field(default_factory=Room)
    occluders: tuple[Occluder, ...] = ()
    position: tuple[float, float] = (0.0, 0.0)
    yaw: float = 0.0

    def __post_init__(self):
        if not isinstance(self.furniture, tuple(FURNITURE_TYPES.values())):
            raise TypeError(f"SceneRecipe.furniture: expected one of {[t.__name__ for t in FURNITURE_TYPES.values()]}, "
                            f"got {type(self.furniture).__name__}")
        if not isinstance(self.room, Room):
            raise TypeError(f"SceneRecipe.room: expected a Room, got {type(self.room).__name__}")
        object.__setattr__(self, "occluders", tuple(self.occluders))
        for occ in self.occluders:
            if not isinstance(occ, Occluder):
                raise TypeError(f"SceneRecipe.occluders: expected Occluder items, got {type(occ).__name__}")
        _finite_vector(self, "position", 2)
        if not math.isfinite(self.yaw):
            raise ValueError(f"SceneRecipe.yaw: expected a finite angle, got {self.yaw!r}")

    @property
    def furniture_type(self) -> str:
        return next(k for k, t in FURNITURE_TYPES.items() if isinstance(self.furniture, t))
