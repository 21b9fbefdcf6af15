"""The contact-estimator interface: posed bodies + gravity -> per-vertex contact probabilities.

Shapes: B batch (frames), V body vertices.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import torch

from mcd.body import BodyOutput
from mcd.geometry.mesh import vertex_adjacency
from mcd.tolerances import EPS_LENGTH

#: Probability at or above which a vertex counts as in contact (POSA's threshold).
CONTACT_THRESHOLD = 0.5


class ContactEstimator:
    """Estimates which body vertices touch the scene.

    ``estimate(body, gravity_dir)`` takes a :class:`mcd.body.BodyOutput` or its (B, V, 3)
    vertices and the (3,) direction of gravity in the same frame (any length, pointing
    down), and returns (B, V) float probabilities in [0, 1] (a torch tensor).
    """

    num_vertices: int

    def estimate(self, body, gravity_dir) -> torch.Tensor:
        raise NotImplementedError


def contact_labels(probs, threshold: float = CONTACT_THRESHOLD) -> np.ndarray:
    """(B, V) bool: probabilities (B, V) at or above ``threshold``."""
    p = np.asarray(probs.detach().cpu() if isinstance(probs, torch.Tensor) else probs)
    if p.ndim != 2 or p.dtype.kind != "f":
        raise ValueError(f"probs: expected a float (B, V) array, got shape {p.shape} dtype {p.dtype}")
    if not 0.0 < threshold <= 1.0:
        raise ValueError(f"threshold: expected in (0, 1], got {threshold}")
    return p >= threshold


def temporal_mean(probs, window: int) -> np.ndarray:
    """(T, V) float64: each frame's probabilities (T, V) averaged with the ``window`` frames on either side
    (fewer at the ends of the sequence); window 0 returns them unchanged."""
    p = np.asarray(probs.detach().cpu() if isinstance(probs, torch.Tensor) else probs, dtype=np.float64)
    if p.ndim != 2:
        raise ValueError(f"probs: expected a (T, V) array, got shape {p.shape}")
    if int(window) != window or window < 0:
        raise ValueError(f"window: expected an integer >= 0, got {window}")
    T = len(p)
    csum = np.concatenate([np.zeros((1, p.shape[1])), np.cumsum(p, axis=0)])
    lo = np.clip(np.arange(T) - window, 0, T)
    hi = np.clip(np.arange(T) + window + 1, 0, T)
    return (csum[hi] - csum[lo]) / (hi - lo)[:, None]


def _check_rings(rings) -> int:
    if int(rings) != rings or rings < 0:
        raise ValueError(f"rings: expected an integer >= 0, got {rings}")
    return int(rings)


def spatial_mean(probs, faces, rings: int) -> np.ndarray:
    """(T, V) float64: each vertex's probabilities (T, V) averaged over the vertices within ``rings``
    edges of it on the body mesh (faces: (F, 3)), itself included; rings 0 returns them unchanged."""
    p = np.asarray(probs.detach().cpu() if isinstance(probs, torch.Tensor) else probs, dtype=np.float64)
    if p.ndim != 2:
        raise ValueError(f"probs: expected a (T, V) array, got shape {p.shape}")
    rings = _check_rings(rings)
    if rings == 0:
        return p
    f = np.asarray(faces.detach().cpu() if isinstance(faces, torch.Tensor) else faces)
    step = vertex_adjacency(f, p.shape[1]).astype(np.float64) + sp.identity(p.shape[1], format="csr")
    ring = step
    for _ in range(rings - 1):
        ring = ring @ step
    ring.data[:] = 1.0
    return np.asarray(ring @ p.T).T / np.asarray(ring.sum(1)).reshape(1, -1)


def spatial_support(probs, faces, rings: int, share: float) -> np.ndarray:
    """(T, V) float64: each vertex's probabilities (T, V) scaled by min(1, m / share), m the mean
    probability of the vertices within ``rings`` edges of it (:func:`spatial_mean`).

    A contact is a patch of skin: a label that fewer than ``share`` of its neighbours support (a
    detector's speck) fades, while a patch, its rim (about half its neighbours) and a band a few
    vertices wide keep theirs. rings 0 or share 0 returns the probabilities unchanged.
    """
    if not 0.0 <= share <= 1.0:
        raise ValueError(f"share: expected in [0, 1], got {share}")
    p = spatial_mean(probs, faces, 0)
    if _check_rings(rings) == 0 or share == 0.0:
        return p
    return p * np.minimum(1.0, spatial_mean(p, faces, rings) / share)


def body_vertices(body, num_vertices: int) -> torch.Tensor:
    """(B, V, 3) float vertices of a BodyOutput or an array, checked against the model's V."""
    if isinstance(body, BodyOutput):
        v = body.vertices
    elif isinstance(body, torch.Tensor):
        v = body
    elif isinstance(body, np.ndarray):
        v = torch.as_tensor(body)
    else:
        raise TypeError(f"body: expected a BodyOutput, torch.Tensor or numpy.ndarray, got {type(body).__name__}")
    v = v.detach()
    if v.ndim != 3 or v.shape[1:] != (num_vertices, 3):
        raise ValueError(f"body vertices: expected shape (B, {num_vertices}, 3), got {tuple(v.shape)}")
    if not torch.is_floating_point(v):
        v = v.double()
    if not torch.isfinite(v).all():
        raise ValueError("body vertices: contain non-finite values")
    return v


def unit_gravity(gravity_dir, dtype: torch.dtype) -> torch.Tensor:
    """(3,) unit vector along ``gravity_dir`` (any non-zero length)."""
    g = torch.as_tensor(np.asarray(gravity_dir.detach().cpu() if isinstance(gravity_dir, torch.Tensor)
                                   else gravity_dir, dtype=np.float64))
    if g.shape != (3,) or not torch.isfinite(g).all() or float(g.norm()) < EPS_LENGTH:
        raise ValueError(f"gravity_dir: expected a finite non-zero (3,) vector, got {g.tolist()}")
    return (g / g.norm()).to(dtype)
