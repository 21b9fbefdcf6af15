"""Body-centric contact estimators: posed bodies + gravity -> per-vertex contact probabilities (B, V).

* ``default`` (:class:`GeometricContactEstimator`): pose-conditioned rules, no learned weights;
* ``oracle`` (:class:`OracleContactEstimator`): the ground truth;
* ``noisy_oracle`` (:class:`NoisyOracleContactEstimator`): the ground truth dilated, eroded, flipped.

Vertices with probability >= ``CONTACT_THRESHOLD`` (0.5) are contacts (:func:`contact_labels`).
:func:`temporal_mean` averages a sequence's per-frame probabilities over neighbouring frames,
:func:`spatial_support` fades the labels that their mesh neighbours do not share.
"""
from __future__ import annotations

from mcd.body import BodyModel
from mcd.contacts.base import CONTACT_THRESHOLD, ContactEstimator, contact_labels, spatial_mean, spatial_support, temporal_mean
from mcd.contacts.geometric import GeometricContactConfig, GeometricContactEstimator
from mcd.contacts.oracle import (
    NoisyOracleConfig,
    NoisyOracleContactEstimator,
    OracleContactEstimator,
    grow_contacts,
    shrink_contacts,
)

ESTIMATORS = ("default", "oracle", "noisy_oracle")


def make_contact_estimator(kind: str, body_model: BodyModel, gt_contacts=None, config=None) -> ContactEstimator:
    """The estimator ``kind`` (one of ``ESTIMATORS``) for ``body_model``'s mesh.

    gt_contacts: (T, V) bool ground truth, required by the oracles. config: the estimator's
    config dataclass (GeometricContactConfig / NoisyOracleConfig), defaults if None.
    """
    if kind == "default":
        return GeometricContactEstimator(body_model, config)
    if kind in ("oracle", "noisy_oracle"):
        if gt_contacts is None:
            raise ValueError(f"contact estimator {kind!r}: needs ground-truth contacts (T, V), got None")
        if kind == "oracle":
            if config is not None:
                raise ValueError("contact estimator 'oracle': takes no config")
            return OracleContactEstimator(gt_contacts)
        return NoisyOracleContactEstimator(gt_contacts, body_model.faces, config)
    raise ValueError(f"contact estimator: expected one of {ESTIMATORS}, got {kind!r}")


__all__ = [
    "CONTACT_THRESHOLD", "ESTIMATORS", "ContactEstimator", "GeometricContactConfig", "GeometricContactEstimator",
    "NoisyOracleConfig", "NoisyOracleContactEstimator", "OracleContactEstimator", "contact_labels",
    "grow_contacts", "make_contact_estimator", "shrink_contacts", "spatial_mean", "spatial_support",
    "temporal_mean",
]
