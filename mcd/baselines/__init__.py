"""Comparison baselines on the same inputs and Stage-1 start as the method:
PROX (fixed body-part contacts, rigid-scene penetration) and POSA (contacts from the body-centric
estimator). SMPLify-X is Stage 1 alone (:func:`mcd.stages.stage1.fit_stage1`)."""
from mcd.baselines.posa import PosaConfig, posa_contact_sets, run_posa
from mcd.baselines.config import PROX_CONTACT_PARTS, BaselineConfig, ProxConfig
from mcd.baselines.scene import BaselineScene
from mcd.baselines.prox import (
    BaselineProblem,
    BaselineResult,
    BaselineTimings,
    ContactTerm,
    contact_term,
    fit_baseline,
    prox_contact_sets,
    run_prox,
)

__all__ = [
    "PROX_CONTACT_PARTS", "BaselineConfig", "BaselineProblem", "BaselineResult", "BaselineScene", "BaselineTimings",
    "ContactTerm", "PosaConfig", "ProxConfig", "contact_term", "fit_baseline",
    "posa_contact_sets", "prox_contact_sets", "run_posa", "run_prox",
]
