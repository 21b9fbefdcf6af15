"""Occluders placed between the camera and the person to hide a requested fraction.

An occluder is one upright box (:class:`synth.appearance.OccluderBox`) standing on the
floor, aligned with the camera's horizontal viewing direction and entirely closer
to the camera than every body vertex of the sequence. It enters the view from one
side: ``"left"``/``"right"`` (a tall panel whose inner vertical edge is placed) or
``"bottom"`` (a wide counter whose height is placed).

The target is a set of image points per frame: the visible body pixels rendered
without occluders (``target="body"``), or the projections of the body vertices in
contact with the scene (``target="contact"``, whatever their self-occlusion). For a
box of that form, whether the ray through a target point crosses the box reduces to
one threshold per ray (its extreme lateral position or lowest height inside the
box's depth slab), so the edge position that hides the requested fraction, averaged
over frames, is found exactly by bisection (:func:`plan_occluder`). The achieved
fraction is then measured from the renders (:func:`body_occlusion_fraction`,
:func:`points_occlusion_fraction`); fractions are absolute (0.3 = 30 % of the target).

The box is not part of the scene mesh the method receives (a foreign object, like a
passer-by); it may cut through furniture that extends towards the camera.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mcd.camera import pixels_to_rays
from mcd.io.structures import CameraInfo
from synth.appearance import OccluderBox

__all__ = [
    "OcclusionPlan",
    "body_occlusion_fraction",
    "plan_occluder",
    "points_occlusion_fraction",
]

_SIDES = ("left", "right", "bottom")
_MARGIN = 0.5  # m beyond the outermost target ray, so the box's far extents never matter
_MIN_NEAR = 0.3  # m, nearest allowed box face (beyond any sensible znear)


@dataclass
class OcclusionPlan:
    """A planned occluder.

    box: the occluder. side: "left", "right" or "bottom". requested: the target fraction.
    predicted: (T,) fraction of each frame's target points the box hides (ray test);
    NaN-free, frames without target points get 0.
    """

    box: OccluderBox
    side: str
    requested: float
    predicted: np.ndarray

    def to_dict(self) -> dict:
        return {"box": self.box.to_dict(), "side": self.side, "requested": float(self.requested),
                "predicted": [float(x) for x in self.predicted]}


def _horizontal(v: np.ndarray) -> np.ndarray:
    h = np.array([v[0], v[1], 0.0])
    n = np.linalg.norm(h)
    if n < 1e-6:
        raise ValueError("plan_occluder: the camera looks straight up or down; no horizontal direction")
    return h / n


def plan_occluder(
    camera: CameraInfo,
    target_uv: list,
    body_vertices,
    requested: float,
    side: str,
    rng: np.random.Generator,
    color=(0.35, 0.35, 0.4),
) -> OcclusionPlan:
    """Place one box that hides ``requested`` of the target points, averaged over frames.

    target_uv: T arrays (P_t, 2) of target pixel positions (u, v), one per frame.
    body_vertices: (T, V, 3) world body vertices; the box stays in front of all of them.
    requested: fraction in (0, 1). side: "left", "right" or "bottom". rng draws the box
    depth (35-60 % of the way to the body) and thickness.
    """
    if not 0.0 < requested < 1.0:
        raise ValueError(f"requested: expected a fraction in (0, 1), got {requested}")
    if side not in _SIDES:
        raise ValueError(f"side: expected one of {_SIDES}, got {side!r}")
    bv = np.asarray(body_vertices, dtype=np.float64)
    if bv.ndim != 3 or bv.shape[-1] != 3:
        raise ValueError(f"body_vertices: expected shape (T, V, 3), got {bv.shape}")
    if len(target_uv) != bv.shape[0]:
        raise ValueError(f"target_uv: expected {bv.shape[0]} frames, got {len(target_uv)}")

    T = np.asarray(camera.world_to_camera, dtype=np.float64)
    R, centre = T[:3, :3], -T[:3, :3].T @ T[:3, 3]
    forward = _horizontal(R[2])
    right = np.cross(forward, [0.0, 0.0, 1.0])
    s_body = float(((bv - centre) @ forward).min())
    near = s_body * rng.uniform(0.35, 0.6)
    thickness = rng.uniform(0.05, 0.25)
    if near < _MIN_NEAR or near + thickness > 0.9 * s_body:
        near = max(_MIN_NEAR, 0.5 * s_body)
        thickness = min(thickness, 0.9 * s_body - near)
    if thickness <= 0.01:
        raise ValueError(f"plan_occluder: the body is too close to the camera ({s_body:.2f} m) for an occluder")

    # Per target ray: lateral position (t) and height (z) where it enters and leaves the slab.
    thresholds, lat_extent, z_extent = [], [], []
    for uv in target_uv:
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        if len(uv) == 0:
            thresholds.append(np.empty(0))
            continue
        d = pixels_to_rays(uv, camera.K, camera.dist) @ R  # world directions (rows)
        fd = d @ forward
        if np.any(fd <= 0):
            raise ValueError("plan_occluder: a target point lies behind the camera's horizontal plane")
        lam = np.stack([near / fd, (near + thickness) / fd], axis=1)
        t = lam * (d @ right)[:, None]
        z = centre[2] + lam * d[:, 2:3]
        lat_extent.append([t.min(), t.max()])
        z_extent.append(z.max())
        thresholds.append({"left": t.min(1), "right": -t.max(1), "bottom": z.min(1)}[side])
    if not lat_extent:
        raise ValueError("plan_occluder: no target points in any frame")

    def predicted(edge: float) -> np.ndarray:
        return np.array([float((th <= edge).mean()) if len(th) else 0.0 for th in thresholds])

    used = [th for th in thresholds if len(th)]
    lo, hi = min(th.min() for th in used), max(th.max() for th in used)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if predicted(mid)[[len(th) > 0 for th in thresholds]].mean() < requested:
            lo = mid
        else:
            hi = mid
    edge = hi
    t_lo = min(e[0] for e in lat_extent) - _MARGIN
    t_hi = max(e[1] for e in lat_extent) + _MARGIN
    top = max(z_extent) + _MARGIN
    if side == "left":
        t_range, z_range = (t_lo, edge), (0.0, top)
    elif side == "right":
        t_range, z_range = (-edge, t_hi), (0.0, top)
    else:
        t_range, z_range = (t_lo, t_hi), (0.0, max(edge, 1e-3))
    s_mid, t_mid = near + 0.5 * thickness, 0.5 * (t_range[0] + t_range[1])
    box_centre = centre + s_mid * forward + t_mid * right
    box_centre[2] = 0.5 * (z_range[0] + z_range[1])
    box = OccluderBox(
        center=box_centre,
        size=np.array([t_range[1] - t_range[0], thickness, z_range[1] - z_range[0]]),
        yaw=math.atan2(right[1], right[0]),
        color=np.asarray(color, dtype=np.float64),
    )
    return OcclusionPlan(box=box, side=side, requested=float(requested), predicted=predicted(edge))


def body_occlusion_fraction(mask_unoccluded, mask_occluded) -> float:
    """Fraction of the visible body that the occluders hide.

    mask_unoccluded: (H, W) bool person mask rendered without occluders;
    mask_occluded: (H, W) bool person mask with them. 0 when the body is not visible.
    """
    a, b = np.asarray(mask_unoccluded, bool), np.asarray(mask_occluded, bool)
    if a.shape != b.shape or a.ndim != 2:
        raise ValueError(f"masks: expected two (H, W) arrays of one shape, got {a.shape}, {b.shape}")
    n = int(a.sum())
    return 0.0 if n == 0 else float((a & ~b).sum()) / n


def points_occlusion_fraction(uv, depth_cam, depth_nonperson, nonperson_is_occluder, tolerance: float = 0.0) -> float:
    """Fraction of points hidden by an occluder.

    uv: (P, 2) pixel positions; depth_cam: (P,) camera-z depths (m);
    depth_nonperson: (H, W) depth of scene + occluders without the person;
    nonperson_is_occluder: (H, W) bool, where that render shows an occluder.
    A point counts when its nearest pixel shows an occluder closer than the point.
    Points outside the image do not count; 0 when there are none.
    """
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    z = np.asarray(depth_cam, dtype=np.float64).reshape(-1)
    if len(uv) != len(z):
        raise ValueError(f"uv, depth_cam: expected equal lengths, got {len(uv)}, {len(z)}")
    D = np.asarray(depth_nonperson)
    occ = np.asarray(nonperson_is_occluder, bool)
    if D.shape != occ.shape or D.ndim != 2:
        raise ValueError(f"depth_nonperson, nonperson_is_occluder: expected one (H, W) shape, "
                         f"got {D.shape}, {occ.shape}")
    H, W = D.shape
    px = np.rint(uv).astype(np.int64)
    inside = (px[:, 0] >= 0) & (px[:, 0] < W) & (px[:, 1] >= 0) & (px[:, 1] < H)
    if not inside.any():
        return 0.0
    p = px[inside]
    hidden = occ[p[:, 1], p[:, 0]] & (D[p[:, 1], p[:, 0]] > 0) & (D[p[:, 1], p[:, 0]] < z[inside] - tolerance)
    return float(hidden.mean())
