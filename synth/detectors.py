"""Synthetic detectors: OpenPose BODY_25 keypoints and person masks with controlled errors.

Keypoints (:func:`detect_keypoints`), per frame, in this order:

1. projection of the ground-truth 3D BODY_25 keypoints through the camera
   (``mcd.camera``, with the camera's distortion);
2. visibility: a keypoint is *out* when it is behind the camera or projects outside
   the image; it is *occluded* when the rendered depth of the scene and occluders
   alone (person removed) at its pixel is closer than the keypoint by more than
   ``occlusion_tolerance`` (keypoints lie inside the body, so the person's own
   surface is not part of the test);
3. noise, by ``noise_model``: "pixel": Gaussian, sigma ``sigma_px`` per coordinate; "oks": a
   detector's error (:func:`oks_noise_process`, drawn for the whole sequence): per keypoint
   sigma ``oks_scale`` x its COCO OKS sigma x the person's image scale (the square root of the
   person mask's area, as COCO's OKS scales), correlated over time, and ``oks_outliers`` of the
   keypoints placed on a wrong limb or on the other side's joint (plus their noise). Occluded
   keypoints: sigma times ``occluded_sigma_scale``;
4. confidence: visible keypoints get ``hi - (hi - lo) * min(1, |noise| / (3 sigma))``
   over ``confidence = (lo, hi)``, so larger errors come with lower confidence;
   occluded keypoints get a uniform draw in ``occluded_confidence``, or go missing
   when ``occluded = "missing"``;
5. random dropout with probability ``dropout`` per keypoint;
6. with probability ``swap_probability`` per frame, a left/right swap of the whole
   body (every left keypoint gets the right one's detection and vice versa), the
   typical OpenPose failure on people seen from behind or the side.

Missing keypoints (out, dropped, noisy position outside the image, occluded with
``"missing"``) are (0, 0, 0), as OpenPose writes them. Every frame draws the same
amount of random numbers whatever the outcome, so one setting does not shift the
random stream of the others.

Masks (:func:`degrade_mask`): ``mode="exact"`` returns the rendered visible-person
mask; ``"degraded"`` applies, in order, an erosion or dilation by a disk of radius
drawn from ``morph_px`` (negative erodes), a smooth random displacement of the
boundary (``boundary_noise_px`` amplitude, ``boundary_noise_scale_px`` correlation
length), and a number of filled circular holes drawn from ``holes`` with radii from
``hole_radius_px``, centred on mask pixels.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from mcd.body import BODY25_FLIP
from mcd.camera import project_points, world_to_camera_points
from mcd.io.structures import CameraInfo
from synth.config import KeypointConfig, MaskConfig

__all__ = ["OKS_SIGMAS_BODY25", "KeypointDetections", "OksNoise", "degrade_mask", "detect_keypoints",
           "keypoint_occlusion", "oks_noise_process", "person_scale"]

_NUM_KP = 25
_MIN_DEPTH = 0.05  # m; closer points count as behind the camera

#: Per-keypoint OKS sigmas in BODY_25 order: COCO's 17 body keypoints (nose .026, eyes .025,
#: ears .035, shoulders .079, elbows .072, wrists .062, hips .107, knees .087, ankles .089),
#: COCO-WholeBody's feet (big toe .068, small toe .066, heel .066), the neck as the shoulders and
#: the mid-hip as the hips (BODY_25 keypoints COCO does not annotate).
OKS_SIGMAS_BODY25 = np.array([
    0.026, 0.079, 0.079, 0.072, 0.062, 0.079, 0.072, 0.062, 0.107, 0.107, 0.087, 0.089, 0.107, 0.087,
    0.089, 0.025, 0.025, 0.035, 0.035, 0.068, 0.066, 0.066, 0.068, 0.066, 0.066])


@dataclass
class OksNoise:
    """A sequence's draw of the OKS keypoint-noise model (T frames, K = 25).

    unit: (T, K, 2) noise in units of each keypoint's sigma, unit variance per coordinate,
    correlated over time. source: (T, K) int, the keypoint whose position a detection takes:
    itself, or for an outlier another one (a wrong limb) or its left/right counterpart.
    """

    unit: np.ndarray
    source: np.ndarray

    @property
    def outlier(self) -> np.ndarray:
        """(T, K) bool: the detection lies on another keypoint's position."""
        return self.source != np.arange(self.source.shape[1])


def oks_noise_process(num_frames: int, fps: float, outliers: float, correlation_s: float,
                      rng: np.random.Generator) -> OksNoise:
    """Draw the OKS model's noise for T frames at ``fps``.

    The unit noise is an AR(1) process per coordinate, e_t = r e_(t-1) + sqrt(1 - r^2) n_t with
    r = exp(-1 / (fps * correlation_s)) (0 when correlation_s is 0), so every frame has unit
    variance and tracked detections drift rather than jump. Each keypoint of each frame is an
    outlier with probability ``outliers``: half of them take the left/right counterpart's position
    (a side swap; the midline keypoints, which have none, a wrong limb instead), the others a
    random other keypoint's (a wrong limb).
    """
    if not (isinstance(num_frames, (int, np.integer)) and num_frames >= 1):
        raise ValueError(f"num_frames: expected an integer >= 1, got {num_frames!r}")
    if not (np.isfinite(fps) and fps > 0):
        raise ValueError(f"fps: expected a rate > 0, got {fps!r}")
    if not 0.0 <= outliers <= 1.0 or not correlation_s >= 0.0:
        raise ValueError(f"outliers, correlation_s: expected [0, 1] and >= 0, got {outliers!r}, {correlation_s!r}")
    T, K = int(num_frames), _NUM_KP
    n = rng.standard_normal((T, K, 2))
    u_out, u_kind, u_other = rng.random((T, K)), rng.random((T, K)), rng.integers(1, K, (T, K))
    r = float(np.exp(-1.0 / (fps * correlation_s))) if correlation_s > 0 else 0.0
    unit = np.empty_like(n)
    unit[0] = n[0]
    for t in range(1, T):
        unit[t] = r * unit[t - 1] + np.sqrt(1.0 - r * r) * n[t]
    own = np.broadcast_to(np.arange(K), (T, K))
    flip = np.broadcast_to(np.asarray(BODY25_FLIP), (T, K))
    wrong_limb = (own + u_other) % K  # any keypoint but itself
    swap = (u_kind < 0.5) & (flip != own)
    source = np.where(u_out < outliers, np.where(swap, flip, wrong_limb), own)
    return OksNoise(unit=unit, source=source)


def person_scale(person_mask) -> float:
    """COCO's object scale s of a person: the square root of its mask area (px); 0 for no mask."""
    return float(np.sqrt(np.count_nonzero(person_mask)))


@dataclass
class KeypointDetections:
    """Synthetic detections of one frame (K = 25, BODY_25 order, before any swap).

    keypoints: (K, 3) float32 (x, y, confidence) in pixels, (0, 0, 0) = missing; already
    swapped when ``swapped``. projected: (K, 2) float64 exact projections.
    in_view: (K,) bool, in front of the camera and inside the image. occluded: (K,) bool,
    hidden behind scene or occluders by the depth test. dropped: (K,) bool, random dropout.
    swapped: whether the left/right swap was applied.
    """

    keypoints: np.ndarray
    projected: np.ndarray
    in_view: np.ndarray
    occluded: np.ndarray
    dropped: np.ndarray
    swapped: bool


def keypoint_occlusion(uv, depth_cam, depth_nonperson, tolerance: float) -> np.ndarray:
    """Which points are hidden behind a rendered surface.

    uv: (K, 2) pixel positions; depth_cam: (K,) their camera-z depths (m);
    depth_nonperson: (H, W) rendered depth of what may hide them (0 = nothing).
    Returns (K,) bool: inside the image and the surface at the nearest pixel is closer
    than the point by more than ``tolerance`` metres.
    """
    uv = np.asarray(uv, dtype=np.float64)
    z = np.asarray(depth_cam, dtype=np.float64)
    D = np.asarray(depth_nonperson)
    if uv.ndim != 2 or uv.shape[1] != 2 or z.shape != (uv.shape[0],):
        raise ValueError(f"uv, depth_cam: expected shapes (K, 2), (K,), got {uv.shape}, {z.shape}")
    if D.ndim != 2:
        raise ValueError(f"depth_nonperson: expected shape (H, W), got {D.shape}")
    H, W = D.shape
    px = np.rint(uv).astype(np.int64)
    inside = (px[:, 0] >= 0) & (px[:, 0] < W) & (px[:, 1] >= 0) & (px[:, 1] < H)
    surf = np.zeros(len(z))
    surf[inside] = D[px[inside, 1], px[inside, 0]]
    return inside & (surf > 0) & (surf < z - tolerance)


def detect_keypoints(
    keypoints_world,
    camera: CameraInfo,
    depth_nonperson,
    cfg: KeypointConfig,
    rng: np.random.Generator,
    oks: tuple[np.ndarray, np.ndarray, float] | None = None,
) -> KeypointDetections:
    """Synthetic OpenPose BODY_25 detection of one frame (see the module docstring).

    keypoints_world: (25, 3) ground-truth 3D BODY_25 keypoints, world frame (m).
    depth_nonperson: (H, W) depth of the scene and occluders without the person
    (``RenderedFrame.depth_nonperson``), or None to skip the occlusion test.
    oks: with ``cfg.noise_model == "oks"``, this frame's (unit (K, 2), source (K,)) of
    :func:`oks_noise_process` and the person's scale (:func:`person_scale`, px).
    """
    if (cfg.noise_model == "oks") != (oks is not None):
        raise ValueError(f"oks: expected this frame's OKS noise exactly when cfg.noise_model is 'oks' "
                         f"(noise_model {cfg.noise_model!r}, oks {'given' if oks is not None else 'None'})")
    kw = np.asarray(keypoints_world, dtype=np.float64)
    if kw.shape != (_NUM_KP, 3):
        raise ValueError(f"keypoints_world: expected shape (25, 3), got {kw.shape}")
    if not np.isfinite(kw).all():
        raise ValueError("keypoints_world: contains NaN or inf")
    W, H = int(camera.width), int(camera.height)
    if depth_nonperson is not None and np.shape(depth_nonperson) != (H, W):
        raise ValueError(f"depth_nonperson: expected shape ({H}, {W}), got {np.shape(depth_nonperson)}")

    # Fixed draws per frame (see module docstring).
    noise = rng.standard_normal((_NUM_KP, 2))
    u_drop = rng.random(_NUM_KP)
    u_occ = rng.random(_NUM_KP)
    u_swap = rng.random()

    cam = world_to_camera_points(kw, camera.world_to_camera)
    uv = project_points(cam, camera.K, camera.dist)
    z = cam[:, 2]

    def inside(p):
        return (p[:, 0] >= -0.5) & (p[:, 0] <= W - 0.5) & (p[:, 1] >= -0.5) & (p[:, 1] <= H - 0.5)

    in_view = (z > _MIN_DEPTH) & inside(uv)
    occluded = np.zeros(_NUM_KP, bool)
    if depth_nonperson is not None:
        occluded = in_view & keypoint_occlusion(uv, z, depth_nonperson, cfg.occlusion_tolerance)

    if oks is not None:  # the sequence's correlated draw replaces this frame's own
        noise, source, scale = oks
        base = cfg.oks_scale * OKS_SIGMAS_BODY25 * scale
        origin = uv[source]
    else:
        base, origin = np.full(_NUM_KP, cfg.sigma_px), uv
    sigma = np.where(occluded, base * cfg.occluded_sigma_scale, base)
    noisy = origin + noise * sigma[:, None]
    lo, hi = cfg.confidence
    if (base > 0).any():
        conf = hi - (hi - lo) * np.minimum(1.0, np.linalg.norm(noise, axis=1) / 3.0)
    else:
        conf = np.full(_NUM_KP, hi)
    olo, ohi = cfg.occluded_confidence
    conf = np.where(occluded, olo + (ohi - olo) * u_occ, conf)

    dropped = u_drop < cfg.dropout
    keep = in_view & ~dropped & inside(noisy)
    if cfg.occluded == "missing":
        keep &= ~occluded
    out = np.zeros((_NUM_KP, 3), np.float32)
    out[keep, :2] = noisy[keep]
    out[keep, 2] = conf[keep]
    swapped = bool(u_swap < cfg.swap_probability)
    if swapped:
        out = out[list(BODY25_FLIP)]
    return KeypointDetections(keypoints=out, projected=uv, in_view=in_view, occluded=occluded,
                              dropped=dropped, swapped=swapped)


def _disk(radius: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))


def degrade_mask(mask, cfg: MaskConfig, rng: np.random.Generator) -> np.ndarray:
    """A detector's person mask from the exact one (see the module docstring).

    mask: (H, W) bool exact visible-person mask. Returns (H, W) bool.
    """
    m = np.asarray(mask)
    if m.ndim != 2 or m.dtype != bool:
        raise ValueError(f"mask: expected an (H, W) bool array, got {m.dtype} {m.shape}")
    # Same draws in every mode and outcome (module docstring).
    r_morph = rng.uniform(*cfg.morph_px)
    noise = rng.standard_normal(m.shape).astype(np.float32)
    n_holes = int(rng.integers(cfg.holes[0], cfg.holes[1] + 1))
    hole_u = rng.random(cfg.holes[1])
    hole_r = rng.uniform(*cfg.hole_radius_px, size=cfg.holes[1])
    if cfg.mode == "exact" or not m.any():
        return m.copy()

    out = m.astype(np.uint8)
    radius = int(round(abs(r_morph)))
    if radius > 0:
        out = (cv2.dilate if r_morph > 0 else cv2.erode)(out, _disk(radius))
    if cfg.boundary_noise_px > 0 and out.any():
        # Signed distance to the boundary (px, > 0 inside) plus a smooth noise field moves
        # the boundary by the field's value.
        inner = cv2.distanceTransform(out, cv2.DIST_L2, 5)
        outer = cv2.distanceTransform(1 - out, cv2.DIST_L2, 5)
        sdf = np.where(out > 0, inner - 0.5, 0.5 - outer)
        field = cv2.GaussianBlur(noise, (0, 0), cfg.boundary_noise_scale_px)
        field *= cfg.boundary_noise_px / max(float(field.std()), 1e-6)
        out = (sdf + field > 0).astype(np.uint8)
    ys, xs = np.nonzero(out)
    for i in range(n_holes if len(ys) else 0):
        j = min(int(hole_u[i] * len(ys)), len(ys) - 1)
        cv2.circle(out, (int(xs[j]), int(ys[j])), int(round(hole_r[i])), 0, thickness=-1)
    return out.astype(bool)
