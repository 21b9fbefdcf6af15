"""Move per-vertex labels between resolutions of the same body model (Anny full <-> low)."""
from __future__ import annotations

import functools

import numpy as np
import torch

from mcd.body.base import BodyModel


@functools.lru_cache(maxsize=None)
def _nearest_rest_vertex(source: BodyModel, target: BodyModel) -> np.ndarray:
    from scipy.spatial import cKDTree

    with torch.no_grad():
        src = source(source.default_params(1)).vertices[0].double().numpy()
        dst = target(target.default_params(1)).vertices[0].double().numpy()
    return cKDTree(src).query(dst)[1]


def transfer_vertex_labels(labels, source: BodyModel, target: BodyModel) -> np.ndarray:
    """(..., V_target) labels: each target vertex takes the label of the nearest source vertex at rest.

    labels: (..., V_source) array of any dtype. Both models must share a rest frame (two
    resolutions of one model).
    """
    labels = np.asarray(labels)
    if labels.shape[-1] != source.num_vertices:
        raise ValueError(f"labels: expected last dimension {source.num_vertices} (the source model's vertices), "
                         f"got shape {labels.shape}")
    if source.name != target.name:
        raise ValueError(f"transfer_vertex_labels: models must be resolutions of one body model, got "
                         f"{source.name!r} and {target.name!r}")
    if source is target:
        return labels
    return labels[..., _nearest_rest_vertex(source, target)]


def model_for_vertex_count(name: str, num_vertices: int) -> BodyModel:
    """The resolution of body model ``name`` that has ``num_vertices`` vertices."""
    from mcd.body import load_body_model

    if name == "anny":
        from mcd.body.anny_body import RESOLUTIONS

        for resolution in RESOLUTIONS:
            model = load_body_model("anny", resolution)
            if model.num_vertices == num_vertices:
                return model
    raise ValueError(f"no resolution of body model {name!r} has {num_vertices} vertices")
