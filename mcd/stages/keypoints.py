"""Input checks of Stage 1: BODY_25 detections and the pinhole camera (OpenCV conventions);
the detections' noise level.

Shapes: T frames, K = 25 BODY_25 keypoints.
"""
from __future__ import annotations

import numpy as np
import torch

from mcd.body import BODY25_NAMES


def check_keypoints_2d(keypoints, image_size: tuple[int, int]) -> np.ndarray:
    """Validate (T, 25, 3) BODY_25 detections (x, y, confidence); return them as float64 NumPy.

    image_size: (width, height) in pixels. Raises ValueError naming the frame and keypoint for
    NaN/inf anywhere, a confidence outside [0, 1], or a point with confidence > 0 outside the
    image [-0.5, W - 0.5] x [-0.5, H - 0.5] (OpenCV pixel centres at integers).
    """
    if isinstance(keypoints, torch.Tensor):
        keypoints = keypoints.detach().cpu().numpy()
    kp = np.asarray(keypoints)
    if kp.dtype.kind not in "fiu":
        raise TypeError(f"keypoints: expected a numeric (T, 25, 3) array, got dtype {kp.dtype}")
    if kp.ndim != 3 or kp.shape[1:] != (len(BODY25_NAMES), 3):
        raise ValueError(f"keypoints: expected shape (T, 25, 3) of BODY_25 (x, y, confidence), got {kp.shape}")
    if len(image_size) != 2 or min(image_size) <= 0:
        raise ValueError(f"image_size: expected (width, height) > 0, got {image_size}")
    W, H = image_size
    kp = kp.astype(np.float64)
    bad = ~np.isfinite(kp)
    if bad.any():
        t, k, c = (int(v) for v in np.argwhere(bad)[0])
        raise ValueError(f"keypoints: frame {t}, keypoint {k} ({BODY25_NAMES[k]}): {'xyc'[c]} = {kp[t, k, c]}; "
                         f"expected finite (x, y, confidence) ({int(bad.any(-1).sum())} keypoints non-finite)")
    conf = kp[..., 2]
    off = (conf < 0) | (conf > 1)
    if off.any():
        t, k = (int(v) for v in np.argwhere(off)[0])
        raise ValueError(f"keypoints: frame {t}, keypoint {k} ({BODY25_NAMES[k]}): confidence {conf[t, k]}; "
                         "expected in [0, 1]")
    x, y = kp[..., 0], kp[..., 1]
    outside = (conf > 0) & ((x < -0.5) | (x > W - 0.5) | (y < -0.5) | (y > H - 0.5))
    if outside.any():
        t, k = (int(v) for v in np.argwhere(outside)[0])
        raise ValueError(
            f"keypoints: frame {t}, keypoint {k} ({BODY25_NAMES[k]}) at ({x[t, k]:.2f}, {y[t, k]:.2f}) with "
            f"confidence {conf[t, k]:.3f} lies outside the {W}x{H} image ([-0.5, {W - 0.5}] x [-0.5, {H - 0.5}]); "
            f"{int(outside.sum())} such keypoints")
    return kp


def check_camera(K, dist, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """Validate intrinsics K (3, 3) and distortion dist (5,) = (k1, k2, p1, p2, k3) or None (none);
    return them as tensors of ``dtype``. Raises ValueError for other shapes, non-finite values or
    a focal length <= 0."""
    K = torch.as_tensor(np.asarray(K.detach().cpu() if isinstance(K, torch.Tensor) else K, dtype=np.float64))
    dist = torch.zeros(5, dtype=torch.float64) if dist is None else torch.as_tensor(
        np.asarray(dist.detach().cpu() if isinstance(dist, torch.Tensor) else dist, dtype=np.float64)).reshape(-1)
    if K.shape != (3, 3):
        raise ValueError(f"K: expected shape (3, 3), got {tuple(K.shape)}")
    if dist.shape != (5,):
        raise ValueError(f"dist: expected shape (5,) = (k1, k2, p1, p2, k3), got {tuple(dist.shape)}")
    if not (torch.isfinite(K).all() and torch.isfinite(dist).all()) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"K, dist: expected finite values and positive focal lengths, got K = {K.tolist()}")
    return K.to(dtype), dist.to(dtype)



#: Median length of a 2D vector of two N(0, 6 sigma^2) coordinates (a Rayleigh of scale sqrt(6) sigma),
#: in units of sigma: the second difference over time of a keypoint with i.i.d. noise sigma per axis.
_SECOND_DIFFERENCE_MEDIAN = float(np.sqrt(6.0) * np.sqrt(2.0 * np.log(2.0)))


def detection_noise_px(keypoints: np.ndarray, usable: np.ndarray, min_samples: int = 10) -> float | None:
    """Robust per-axis noise sigma (px) of a sequence's detections, from their second differences in time.

    keypoints: (T, K, 3); usable: (T, K) bool. Every keypoint usable in three consecutive frames gives
    one second difference x[t+1] - 2 x[t] + x[t-1]; for detections of i.i.d. noise sigma per axis on a
    motion smooth at the frame rate, its length has median 2.88 sigma. Motion adds to it (clean
    generated detections read 2-4 px), so this is an upper bound. None with fewer than
    ``min_samples`` differences (fewer than three frames).
    """
    kp = np.asarray(keypoints, dtype=np.float64)
    ok = usable[2:] & usable[1:-1] & usable[:-2]
    if ok.sum() < min_samples:
        return None
    d = kp[2:, :, :2] - 2.0 * kp[1:-1, :, :2] + kp[:-2, :, :2]
    return float(np.median(np.linalg.norm(d[ok], axis=-1)) / _SECOND_DIFFERENCE_MEDIAN)


def smoothing_strength(noise_px: float | None, reference_px: float) -> float:
    """The second-difference weight lambda of a temporal smoother for detections of noise
    ``noise_px`` (``detection_noise_px``): the ratio of the noise's variance to the motion's
    second-difference variance per axis, (noise^2 - reference^2) / (6 reference^2), taking the
    motion to read as ``reference_px`` on its own (a Whittaker / Hodrick-Prescott smoother,
    min |x - y|^2 + lambda |D2 x|^2, is the best linear estimate at that ratio). 0 (no smoothing)
    at or below the reference or unknown noise.
    """
    if noise_px is None or noise_px <= reference_px:
        return 0.0
    return (noise_px ** 2 - reference_px ** 2) / (6.0 * reference_px ** 2)
