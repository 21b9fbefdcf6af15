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

__all__ = [
    "PROX_CONTACT_PARTS", "BaselineConfig", "BaselineProblem", "BaselineResult", "BaselineScene", "BaselineTimings",
    "ContactTerm", "PosaConfig", "ProxConfig", "ScenePoints", "contact_term", "fit_baseline", "penetration_term",
    "posa_contact_sets", "prox_contact_sets", "run_posa", "run_prox", "temporal_terms",
]
