"""How far a simulated deformed surface is from that of a finer discretisation.

The ground truth is a discretised simulation, so its deformed scene carries a discretisation
error. A resolution is converged when refining it once more (the "next finer level": half the
node spacing, more cells through the thickness, quadratic dofs, half the timestep, a tighter
solver tolerance, denser body proxies) moves the deformed surface by little against the
deformation itself. The measure is taken over the *region*: the soft-scene vertices that the
finer level moves more than ``MOVED_DISTANCE`` from rest, where a body's dent is. Shapes: N scene
vertices.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from mcd.tolerances import GT_CONVERGENCE_ABS, GT_CONVERGENCE_REL

__all__ = ["MOVED_DISTANCE", "STUDIED", "SurfaceChange", "surface_change", "discretisation_record"]

#: Soft vertices displaced more than this from rest (m) form the region the change is measured on.
MOVED_DISTANCE = 0.005


#: What benchmarks/convergence_study.py measured at the default ``SimConfig()`` (table in
#: docs/ground-truth-convergence.md), per furniture type: the axis whose next finer level moved the
#: region surface most, that change (mean, p95, m) and its fraction of the region's displacement.
STUDIED: dict[str, dict] = {
    "stool": {"axis": "surface", "mean_m": 2.67e-3, "p95_m": 4.76e-3, "relative": 0.224, "within": False},
    "sofa": {"axis": "thickness", "mean_m": 2.39e-3, "p95_m": 4.43e-3, "relative": 0.124, "within": False},
    "bed": {"axis": "thickness", "mean_m": 4.29e-3, "p95_m": 6.61e-3, "relative": 0.204, "within": False},
    "beanbag": {"axis": "surface", "mean_m": 6.03e-3, "p95_m": 12.01e-3, "relative": 0.167, "within": False},
}


@dataclass(frozen=True)
class SurfaceChange:
    """Change of the region surface between a level and its next finer level.

    mean, p95: distance (m) between the two deformed positions of the region's vertices.
    displacement: mean rest-to-deformed displacement (m) of the region at the finer level.
    n_region: vertices in the region. relative: mean / displacement (0 for an empty region).
    within: mean <= GT_CONVERGENCE_REL * displacement and mean <= GT_CONVERGENCE_ABS.
    """

    mean: float
    p95: float
    displacement: float
    n_region: int

    @property
    def relative(self) -> float:
        return self.mean / self.displacement if self.displacement > 0 else 0.0

    @property
    def within(self) -> bool:
        return self.mean <= GT_CONVERGENCE_REL * self.displacement and self.mean <= GT_CONVERGENCE_ABS

    def to_dict(self) -> dict:
        return dict(asdict(self), relative=self.relative, within=self.within)


def surface_change(rest, coarse, fine, soft, moved: float = MOVED_DISTANCE) -> SurfaceChange:
    """:class:`SurfaceChange` of the deformed scene ``coarse`` against ``fine``.

    rest, coarse, fine: (N, 3) scene vertices at rest and deformed at the two levels (the same
    rest mesh, in rest-mesh order); soft: (N,) bool, the deformable vertices.
    """
    rest, coarse, fine = (np.asarray(a, dtype=np.float64) for a in (rest, coarse, fine))
    soft = np.asarray(soft, dtype=bool)
    if rest.ndim != 2 or rest.shape[1] != 3 or coarse.shape != rest.shape or fine.shape != rest.shape:
        raise ValueError(f"rest, coarse, fine: expected three (N, 3) arrays of one shape, got "
                         f"{rest.shape}, {coarse.shape}, {fine.shape}")
    if soft.shape != (len(rest),):
        raise ValueError(f"soft: expected a ({len(rest)},) bool mask, got shape {soft.shape}")
    displacement = np.linalg.norm(fine - rest, axis=1)
    region = soft & (displacement > moved)
    if not region.any():
        return SurfaceChange(mean=0.0, p95=0.0, displacement=0.0, n_region=0)
    change = np.linalg.norm(coarse[region] - fine[region], axis=1)
    return SurfaceChange(mean=float(change.mean()), p95=float(np.percentile(change, 95)),
                         displacement=float(displacement[region].mean()), n_region=int(region.sum()))


def discretisation_record(build, config) -> dict:
    """What a sequence's ground truth was discretised with, for its ``sim_meta``: the flex
    resolution (and background-grid cells per soft part), the timestep and solver tolerance,
    the body proxy, the tolerance a converged resolution meets, and what the resolution study
    measured for this furniture type at these settings (``None`` when the settings are not the
    studied default: nothing is known about their convergence).

    build: the scene's ``SceneBuild``; config: its ``SimConfig``.
    """
    from synth.physics.config import SimConfig
    from synth.physics.mjcf import part_cellcount

    o = config.mjcf
    studied = STUDIED.get(build.furniture_type) if config == SimConfig() else None
    return {
        "dof": o.dof, "node_spacing": o.node_spacing, "thickness_spacing": o.thickness_spacing,
        "grid_pins": o.grid_pins,
        "cells": {p.name: list(part_cellcount(p, o)) for p in build.soft_parts} if o.order else None,
        "timestep": o.timestep, "solver_tolerance": o.tolerance,
        "n_spheres": config.n_spheres, "proxy_subdivisions": config.proxy_subdivisions,
        "tolerance": {"relative": GT_CONVERGENCE_REL, "mean_m": GT_CONVERGENCE_ABS, "region_moved_m": MOVED_DISTANCE},
        "studied": dict(studied) if studied is not None else None,
    }
