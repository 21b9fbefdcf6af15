"""The per-frame diagnostics every method writes: flags and loss names as docs/results-format.md lists them."""
from __future__ import annotations

import re
from dataclasses import replace

import numpy as np
import pytest

from mcd.baselines import PosaConfig, ProxConfig
from mcd.baselines.prox import FLAG_NO_CONTACT, FLAG_OUTSIDE_SDF, FLAG_PENETRATING
from mcd.io.results import FLAG_FALLBACK_STAGE1
from mcd.pipeline import METHODS, FitConfig, fit_sequence
from mcd.stages.config import AnnealStep, Stage1Config
from mcd.stages.raycast_contacts import FRAME_STATUSES
from mcd.stages.stage1 import (FLAG_DEPTH_FALLBACK, FLAG_DIVERGED, FLAG_FLIP_TRIED, FLAG_FLIPPED, FLAG_NO_KEYPOINTS,
                               FLAG_POOR_FIT, FLAG_RETRIED)
from mcd.stages.stage2_config import Stage2Config
from mcd.stages.stage3_result import TERMS
from mcd.stages.stage3_config import Stage3Config
from mcd.stages.stage3_elastic import ElasticConfig, ElasticProblem
from tests.fixtures import seated_sequence

_STAGE2_TERMS = ("reprojection", "obs", "un", "rigid_pen", "temporal_transl", "temporal_orient", "temporal_pose",
                 "prior", "total")
_BASELINE_TERMS = ("reprojection", "prior", "penetration", "contact", "temporal_transl", "temporal_orient",
                   "temporal_pose", "total")
_STAGE1 = {"stage1", "stage1_reprojection_px"}

#: method -> the loss keys of each of its frames.
EXPECTED_LOSSES = {
    "smplifyx": _STAGE1,
    "mcd_s1s2": _STAGE1 | {f"stage2_{k}" for k in _STAGE2_TERMS},
    "mcd_full": _STAGE1 | {f"stage2_{k}" for k in _STAGE2_TERMS} | {f"stage3_{k}" for k in TERMS},
    "mcd_elastic": _STAGE1 | {f"stage2_{k}" for k in _STAGE2_TERMS} | {f"elastic_{k}" for k in ElasticProblem.TERMS},
    "prox": _STAGE1 | {f"prox_{k}" for k in _BASELINE_TERMS},
    "posa": _STAGE1 | {f"posa_{k}" for k in _BASELINE_TERMS},
}

_STAGE1_FLAGS = {FLAG_NO_KEYPOINTS, FLAG_FLIPPED, FLAG_FLIP_TRIED, FLAG_DEPTH_FALLBACK, FLAG_RETRIED, FLAG_DIVERGED,
                 FLAG_POOR_FIT}
_STAGE2_FLAGS = {FLAG_FALLBACK_STAGE1} | {f"stage2_fallback:{s}" for s in FRAME_STATUSES if s != "ok"}
_BASELINE_FLAGS = (FLAG_NO_CONTACT, FLAG_PENETRATING, FLAG_OUTSIDE_SDF)

#: method -> every flag it may write.
ALLOWED_FLAGS = {
    "smplifyx": _STAGE1_FLAGS,
    "mcd_s1s2": _STAGE1_FLAGS | _STAGE2_FLAGS,
    "mcd_full": _STAGE1_FLAGS | _STAGE2_FLAGS | {f"stage3_{f}" for f in ("no_deformable_contact",
                                                                         "unanchored_movable_area",
                                                                         "stage2_fallback")},
    "mcd_elastic": _STAGE1_FLAGS | _STAGE2_FLAGS | {f"elastic_{f}" for f in ("no_deformable_contact",
                                                                             "stage2_fallback", "solve_failed")},
    "prox": _STAGE1_FLAGS | {f"prox_{f}" for f in _BASELINE_FLAGS},
    "posa": _STAGE1_FLAGS | {f"posa_{f}" for f in _BASELINE_FLAGS},
}


@pytest.fixture(scope="module")
def results():
    seq = seated_sequence(T=2, width=160, height=120)
    # No person in frame 1's mask: Stage 2 cannot place it, so its fallback flags are written too.
    seq.frames[1] = replace(seq.frames[1], person_mask=np.zeros_like(seq.frames[1].person_mask))
    quick = (AnnealStep(pose_prior_weight=5.0, shape_prior_weight=5.0, hyperbend_weight=1.0, iterations=3),)
    cfg = FitConfig(stage1=Stage1Config(anneal=quick, camera_iterations=3, shape_iterations=2),
                    stage2=Stage2Config(transl_iterations=3, full_iterations=2, rescale_iterations=2),
                    stage3=Stage3Config(iterations=2, arap_every=1),
                    elastic=ElasticConfig(refine=Stage3Config(iterations=2, arap_every=1)),
                    prox=ProxConfig(iterations=2), posa=PosaConfig(iterations=2))
    return {m: fit_sequence(seq, m, cfg) for m in METHODS}


def test_every_method_is_checked():
    assert set(EXPECTED_LOSSES) == set(ALLOWED_FLAGS) == set(METHODS)


@pytest.mark.slow
@pytest.mark.parametrize("method", sorted(METHODS))
def test_diagnostics_keys(results, method):
    res = results[method]
    assert len(res.diagnostics) == 2
    for frame in res.diagnostics:
        assert set(frame) == {"flags", "losses", "timings_s"}
        assert set(frame["losses"]) == EXPECTED_LOSSES[method]
        assert not any(re.match(r"^(\w+?_)\1", k) for k in frame["losses"])  # no doubled prefix
        assert frame["flags"] == sorted(set(frame["flags"]))
        assert set(frame["flags"]) <= ALLOWED_FLAGS[method]
    if method in ("mcd_s1s2", "mcd_full", "mcd_elastic"):
        assert "stage2_fallback:no_mask" in res.diagnostics[1]["flags"]
