"""Settings of the ground-truth physics: the scene model, the settling loop, the simulated body.

They nest as ``SimConfig(mjcf=MjcfOptions(...), settle=SettleConfig(...))``, which is
``GeneratorConfig.physics`` (``synth.config``), so a generator config file can set any of them::

    physics: {n_spheres: 1500, mjcf: {timestep: 0.002, contact_solref: [0.004, 1.0]}, settle: {force_tol: 0.01}}

Importing this module is cheap (no MuJoCo): ``synth.config`` imports it for every command.
Units: metres, seconds, kilograms, newtons.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from mcd.config import DictConfig, bounds
from mcd.tolerances import CONTACT_DISTANCE

__all__ = ["MjcfOptions", "SettleConfig", "SimConfig"]


@dataclass(frozen=True)
class MjcfOptions(DictConfig):
    """Simulation settings of the scene model (``synth.physics.mjcf``).

    timestep: s, 1-4 ms suits the discrete integrator (4 ms settles a block on a cushion as
    well as 2 ms in half the steps). solver: "CG" or "Newton" (the two that handle flexes).
    tolerance, iterations: constraint solver. dof: "trilinear", "quadratic" or "full".
    node_spacing: distance (m) between background-grid nodes of interpolated dofs along a
    soft part's two longest local axes; thickness_spacing: along its shortest local axis
    (a cell spans ``order`` node spacings; both ignored for "full"). grid_pins: which
    background-grid nodes of an interpolated flex are held fixed (ignored for "full", which pins
    the part's ``pinned_nodes``): "face" (shipped) every node on the part's ``pinned_faces``;
    "contact" only those of them that are nodes of a cell containing one of the part's
    ``pinned_nodes`` (the tet nodes that the floor or frame holds; ``synth.physics.mjcf.
    contact_pinned_grid_nodes``). Identical on box parts; on the rounded beanbag "face" holds
    the whole bottom plane of its grid, also under the rim that curves up off the floor, and a
    pinned node holds the material of its cells by its trilinear weight, so with 20 cm cells
    the lower cell is held far beyond the 2 cm near the floor that are held physically, and
    the held region shrinks with the cells; "contact" holds the floor footprint (grown by at
    most one cell). Measured on the beanbag: it brings the change from 20 to 10 to 5 cm
    through the thickness from 12-14 % to 7-8 %, not inside the 5 % tolerance
    (docs/ground-truth-convergence.md, section 8). contact_solref, contact_solimp,
    friction: flex contacts (MuJoCo silently raises a solref time constant below two
    timesteps, so it must be >= 2 * timestep).
    flex_radius: collision thickness of flex elements (m). activelayers: tet layers below
    the flex surface that collide. flex_damping: viscous damping on every flex degree of
    freedom (N s/m): it stops slow free oscillations of single surface vertices far from a
    body, and the fast oscillation of the light nodes of background cells that a rounded
    part (the beanbag) barely fills, which grows without it on 5-7 cm cells; it vanishes at
    rest, so the equilibrium stays. MuJoCo refuses joint damping on flex nodes in the XML,
    so ``scene_to_mjcf`` records it as the custom numeric ``flex_damping`` and
    ``compile_scene`` applies it. gravity: (3,) m/s^2. memory: MuJoCo arena size (e.g.
    "256M"); None sizes it from the model (``synth.physics.mjcf.arena_bytes``) so that it is never
    outgrown.
    """

    timestep: float = field(default=0.004, metadata=bounds(1e-4, 1e-2))
    solver: Literal["CG", "Newton"] = "CG"
    tolerance: float = field(default=1e-6, metadata=bounds(0.0, lo_open=True))
    iterations: int = field(default=100, metadata=bounds(1))
    dof: Literal["trilinear", "quadratic", "full"] = "trilinear"
    node_spacing: float = field(default=0.05, metadata=bounds(0.0, lo_open=True))
    thickness_spacing: float = field(default=0.2, metadata=bounds(0.0, lo_open=True))
    grid_pins: Literal["face", "contact"] = "face"
    contact_solref: tuple[float, float] = (0.008, 1.0)
    contact_solimp: tuple[float, float, float] = (0.95, 0.99, 0.001)
    friction: float = field(default=0.8, metadata=bounds(0.0))
    flex_radius: float = field(default=0.001, metadata=bounds(0.0))
    activelayers: int = field(default=2, metadata=bounds(1))
    flex_damping: float = field(default=2.0, metadata=bounds(0.0))
    gravity: tuple[float, float, float] = (0.0, 0.0, -9.81)
    memory: str | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.contact_solref[0] >= 2 * self.timestep:
            raise self.field_error("contact_solref", f"time constant {self.contact_solref[0]} s must be >= "
                                                     f"2 * timestep = {2 * self.timestep} s")

    @property
    def order(self) -> int:
        """Interpolation order: 1 trilinear, 2 quadratic, 0 full."""
        return {"full": 0, "trilinear": 1, "quadratic": 2}[self.dof]


@dataclass(frozen=True)
class SettleConfig(DictConfig):
    """Settling loop of one frame (``synth.physics.settle``); steps are simulation steps of the
    model's timestep.

    ramp_steps: steps over which a new pose is blended in. check_every: steps between
    equilibrium checks (also the interval of the vertex-speed estimate). min_steps,
    max_steps: bounds per frame; first_max_steps: for a sequence's first frame, which
    starts from the rest scene with the body above it. force_tol: |force ratio - 1| to
    accept. speed_tol: m/s for the fastest flex vertex and the body. stable_checks:
    consecutive passing checks needed. max_drop: metres the body may fall below its
    imposed height before it is declared unsupported (it fell through or off the scene).
    """

    ramp_steps: int = field(default=5, metadata=bounds(0))
    check_every: int = field(default=5, metadata=bounds(1))
    min_steps: int = field(default=10, metadata=bounds(1))
    max_steps: int = field(default=2000, metadata=bounds(1))
    first_max_steps: int = field(default=6000, metadata=bounds(1))
    force_tol: float = field(default=0.02, metadata=bounds(0.0, lo_open=True))
    speed_tol: float = field(default=0.005, metadata=bounds(0.0, lo_open=True))
    stable_checks: int = field(default=3, metadata=bounds(1))
    max_drop: float = field(default=1.0, metadata=bounds(0.0, lo_open=True))

    def __post_init__(self) -> None:
        super().__post_init__()
        if min(self.max_steps, self.first_max_steps) < self.min_steps:
            raise self.field_error("max_steps", f"max_steps {self.max_steps} / first_max_steps "
                                                f"{self.first_max_steps} < min_steps {self.min_steps}")


@dataclass(frozen=True)
class SimConfig(DictConfig):
    """Physics of a simulated sequence (``synth.physics.simulate``).

    mjcf: scene model options (timestep, solver, flex dofs...); the 4 ms default step halves
    the settling cost against 2 ms with the same equilibria. settle: per-frame loop.
    n_spheres: proxy spheres on the body, None: one on every vertex of the body mesh after
    ``proxy_subdivisions`` midpoint subdivisions (None: as many as give 10,000 vertices), so no
    sampling is involved (``synth.physics.proxies.ProxyBuilder``). body_damping: slide-joint damping (N s/m); like
    the flexes' damping (``MjcfOptions.flex_damping``) it speeds settling and vanishes at
    rest, so it leaves the equilibrium alone. contact_distance: body/scene contact labels (m).
    max_rigid_penetration: deepest the imposed pose may sink into rigid furniture (m)
    before the motion is refused as not fitting the scene.
    """

    mjcf: MjcfOptions = field(default_factory=MjcfOptions)
    settle: SettleConfig = field(default_factory=SettleConfig)
    n_spheres: int | None = field(default=None, metadata=bounds(10))
    proxy_subdivisions: int | None = field(default=None, metadata=bounds(0, 3))
    body_damping: float = field(default=1000.0, metadata=bounds(0.0))
    contact_distance: float = field(default=CONTACT_DISTANCE, metadata=bounds(0.0))
    max_rigid_penetration: float = field(default=0.03, metadata=bounds(0.0))
