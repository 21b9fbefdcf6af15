"""Comparison baselines on the same inputs and Stage-1 start as the method (DESIGN.md section 6):
PROX (fixed body-part contacts, rigid-scene penetration) and POSA (contacts from the body-centric
estimator). SMPLify-X is Stage 1 alone (:func:`mcd.stages.stage1.fit_stage1`)."""
from mcd.baselines.posa import PosaConfig, posa_contact_sets, run_posa
from mcd.baselines.prox import (
    PROX_CONTACT_PARTS,
    BaselineConfig,
    BaselineProblem,
    BaselineResult,
    BaselineScene,
    BaselineTimings,
    ContactTerm,
    ProxConfig,
    ScenePoints,
    contact_term,
    fit_baseline,
    penetration_term,
    prox_contact_sets,
    run_prox,
    temporal_terms,
)
from mcd.baselines.sdf import SceneSDF, exposed_points, grid_bounds_around, scene_sdf, sdf_from_scene

__all__ = [
    "PROX_CONTACT_PARTS", "BaselineConfig", "BaselineProblem", "BaselineResult", "BaselineScene", "BaselineTimings",
    "ContactTerm", "PosaConfig", "ProxConfig", "SceneSDF", "ScenePoints", "contact_term", "exposed_points",
    "fit_baseline", "grid_bounds_around", "penetration_term", "posa_contact_sets", "prox_contact_sets", "run_posa",
    "run_prox", "scene_sdf", "sdf_from_scene", "temporal_terms",
]
