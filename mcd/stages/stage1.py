"""Stage 1: fit the body to 2D keypoints, all frames of a sequence at once (SMPLify-X style).

E1 = E_J + lambda_theta E_theta + lambda_lim E_lim + lambda_alpha E_alpha + lambda_beta E_beta
(DESIGN.md section 5; the terms are in :mod:`mcd.stages.losses` and :mod:`mcd.stages.priors`).
Bodies are fitted in the OpenCV camera frame (x right, y down, z forward).

Steps:

1. Start hypotheses per frame from the 2D torso: depth by similar triangles (model
   torso length over image length, the least foreshortened of neck-mid-hip,
   shoulder-hip and shoulder/hip widths), the in-plane roll from the mid-hip ->
   neck direction, the yaw +-psi with cos(psi) the image shoulder/hip width over
   that of a body facing the camera, the pitch +-phi with cos(phi) the image torso
   length over the model's (the signs, which end is nearer the camera, are what 2D
   cannot tell), and the starting pose, one of the prior's modes (standing, seated,
   knees bent).
2. Rigid step: orientation and translation of every hypothesis on the torso and
   head keypoints with its pose held. The orientation that fits best goes on with
   every starting pose; so do the other yaw signs of frames whose shoulders are
   nearly aligned in the image and the other pitch signs of frames whose torso is
   strongly foreshortened (the orientation flip: SMPLify tries both orientations
   when the shoulders are nearly aligned).
3. Pose steps (``Stage1Config.anneal``): orientation, translation, body joints
   (hands, toes, face at rest) and shape with the prior weights annealed from
   strong to weak; L-BFGS with a strong-Wolfe line search. After
   ``hypothesis_steps`` steps each frame keeps its lowest-energy start ("flipped"
   when that is another orientation). A frame that ends far above the sequence's
   median energy is refitted once from its best orientation not yet tried.
4. Frames without usable keypoints are skipped and filled from their neighbours
   (rotations slerped); no value is NaN.

All frames are one batch: every energy evaluation is one call of the body model
(Anny at low resolution by default) on all rows, each row with its own L-BFGS
history and step; a shared shape is optimised between the pose steps.

Shapes: T frames, K = 25 BODY_25 keypoints, P pose joints, S shape size.
"""
from __future__ import annotations

import contextlib
import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np
import roma
import torch

from mcd.body import BODY25_NAMES, BodyModel, BodyParams, load_body_model
from mcd.camera import project_points, undistort_pixels
from mcd.stages.config import AnnealStep, Stage1Config
from mcd.stages.losses import reprojection_term
from mcd.stages.priors import (
    MODE_NAMES,
    PosePrior,
    hyperbend_term,
    joint_limit_term,
    neutral_pull_term,
    pose_prior_for,
    shape_prior_term,
)
from mcd.tolerances import EPS_LENGTH

#: Frame flags of :class:`Stage1Result`.
FLAG_NO_KEYPOINTS = "no_keypoints"  # no usable keypoint: skipped, parameters filled from neighbours
FLAG_FLIPPED = "flipped"  # another orientation than the best rigid fit's won (flip or retry)
FLAG_FLIP_TRIED = "flip_tried"  # shoulders nearly aligned or torso foreshortened: several orientations fitted
FLAG_DEPTH_FALLBACK = "depth_fallback"  # no torso length visible: depth taken from the other frames
FLAG_RETRIED = "retried"  # energy far above the sequence's median: refitted from an untried orientation
FLAG_DIVERGED = "diverged"  # an optimisation step gave non-finite values; that step was undone
FLAG_POOR_FIT = "poor_fit"  # mean reprojection error above ``Stage1Config.poor_fit_px``

_KP = {n: i for i, n in enumerate(BODY25_NAMES)}
_TORSO = [_KP[n] for n in ("neck", "right_shoulder", "left_shoulder", "mid_hip", "right_hip", "left_hip")]
_TORSO_PAIRS = [(_KP[a], _KP[b]) for a, b in (
    ("neck", "mid_hip"), ("right_shoulder", "right_hip"), ("left_shoulder", "left_hip"),
    ("right_shoulder", "left_shoulder"), ("right_hip", "left_hip"))]
_RIGID = _TORSO + [_KP[n] for n in ("nose", "right_eye", "left_eye", "right_ear", "left_ear")]
_WIDTH_PAIRS = [(_KP["right_shoulder"], _KP["left_shoulder"]), (_KP["right_hip"], _KP["left_hip"])]

#: Columns: the body's left, back and up axes in each model's canonical coordinates.
_CANONICAL_AXES = {
    "anny": np.eye(3),  # z up, facing -y, left +x
    "smplx": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]),  # y up, facing +z, left +x
}
#: Box of valid shape values per model (Anny phenotypes live in [0, 1]).
_SHAPE_BOUNDS = {"anny": (0.0, 1.0)}


@dataclass
class Stage1Result:
    """Stage-1 bodies of a sequence, in the camera frame.

    params: BodyParams of T frames (shape (T, S) even when shared; pose joints not fitted are at rest).
    loss: (T,) final energy per frame (reprojection + pose priors, px^2 units; the shared shape prior
        excluded); 0 for skipped frames.
    reprojection_px: (T,) mean distance between projected model keypoints and usable detections (px);
        0 for skipped frames.
    flags: T tuples of FLAG_* strings.
    timings: seconds per step ("init", "rigid", "pose", "total") and "per_frame" (total / T).
    """

    params: BodyParams
    loss: np.ndarray
    reprojection_px: np.ndarray
    flags: list[tuple[str, ...]]
    timings: dict[str, float] = field(default_factory=dict)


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


def _as_camera(K, dist, dtype) -> tuple[torch.Tensor, torch.Tensor]:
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


def _fit_model(body_model: BodyModel, cfg: Stage1Config) -> BodyModel:
    """The model the optimiser evaluates: Anny at ``cfg.fit_resolution`` (same parameters), else the input."""
    if body_model.name == "anny" and body_model.resolution != cfg.fit_resolution:
        return load_body_model("anny", resolution=cfg.fit_resolution)
    return body_model


def _free_joints(model: BodyModel, prior: PosePrior, cfg: Stage1Config) -> torch.Tensor:
    names = list(prior.joint_names) if cfg.fit_joints is None else list(cfg.fit_joints)
    return torch.as_tensor(model.pose_index(names), dtype=torch.long)


def _initial_shape(model: BodyModel, shape, T: int, cfg: Stage1Config) -> torch.Tensor:
    """(1, S) shared or (T, S) per-frame starting shape."""
    S = model.shape_dim
    if shape is None:
        s = model.default_shape()[None]
    else:
        s = torch.as_tensor(shape.detach().cpu().numpy() if isinstance(shape, torch.Tensor) else np.asarray(shape),
                            dtype=model.dtype)
        s = s.reshape(1, -1) if s.ndim == 1 else s
        if s.ndim != 2 or s.shape[1] != S or s.shape[0] not in (1, T):
            raise ValueError(f"shape: expected (S,), (1, S) or (T, S) with S = {S}, T = {T}, got {tuple(s.shape)}")
        if not torch.isfinite(s).all():
            raise ValueError("shape: contains non-finite values")
    if cfg.shape_mode == "per_frame":
        return s.expand(T, S).clone()
    return s.mean(0, keepdim=True)


# ----------------------------------------------------------------------------- initialisation
@dataclass
class _Hypotheses:
    """Starting hypotheses of n fitted frames, 4 * M rows each (row = (f * 4 + o) * M + m).

    o = 2 * yaw + pitch: the signs of +-psi about the body's up axis (psi from the image
    shoulder/hip width, 0 when facing squarely) and of +-phi about its left axis (phi from the
    image torso length: the torso leaning toward or away from the camera); m: the starting pose,
    a neutral mode of the prior (``priors.MODE_NAMES``).
    R0: (n * 4 * M, 3, 3) canonical -> camera rotation; t0: (n * 4 * M, 3) translation.
    frame, orient, mode: (n * 4 * M,) indices. yaw_ambiguous, pitch_ambiguous: (n,) bool, the
    sign is a guess (shoulders nearly aligned / torso strongly foreshortened); depth_fallback: (n,).
    """

    R0: torch.Tensor
    t0: torch.Tensor
    frame: np.ndarray
    orient: np.ndarray
    mode: np.ndarray
    yaw_ambiguous: np.ndarray
    pitch_ambiguous: np.ndarray
    depth_fallback: np.ndarray


def _basis_rotation(angle: np.ndarray, axis: int) -> np.ndarray:
    """(n, 3, 3) rotations by ``angle`` about basis vector ``axis`` (0: left, 2: up)."""
    c, s = np.cos(angle), np.sin(angle)
    i, j = [(1, 2), None, (0, 1)][axis]
    R = np.zeros((len(angle), 3, 3))
    R[:, axis, axis] = 1.0
    R[:, i, i], R[:, i, j], R[:, j, i], R[:, j, j] = c, -s, s, c
    return R


def _hypotheses(kp: np.ndarray, usable: np.ndarray, K: torch.Tensor, dist: torch.Tensor, mode_kp: np.ndarray,
                axes: np.ndarray, cfg: Stage1Config) -> _Hypotheses:
    """Starting orientations and translations of n fitted frames from their 2D torso.

    kp: (n, K, 3) detections; usable: (n, K) bool; mode_kp: (M, K, 3) canonical model keypoints
    of each starting pose (0: standing); axes: (3, 3) columns left, back, up of the model's
    canonical frame.
    """
    n, M = len(kp), len(mode_kp)
    rest_kp = mode_kp[0]
    uv = np.where(usable[..., None], kp[..., :2], K[:2, 2].double().numpy())
    xn = undistort_pixels(uv, K.double().numpy(), dist.double().numpy())  # (n, K, 2) normalised

    depth = np.full(n, np.inf)
    for a, b in _TORSO_PAIRS:
        ok = usable[:, a] & usable[:, b]
        l2 = np.linalg.norm(xn[:, a] - xn[:, b], axis=-1)
        l3 = np.linalg.norm(rest_kp[a] - rest_kp[b])
        est = np.where(ok & (l2 > EPS_LENGTH), l3 / np.maximum(l2, EPS_LENGTH), np.inf)
        depth = np.minimum(depth, est)  # foreshortening only shortens: the smallest estimate is the best
    fallback = ~np.isfinite(depth)
    if fallback.any():
        depth[fallback] = np.median(depth[~fallback]) if (~fallback).any() else cfg.default_depth_m

    def centre(ids):
        ok = usable[:, ids]
        w = ok / np.maximum(ok.sum(1, keepdims=True), 1)
        return (xn[:, ids] * w[..., None]).sum(1), ok.any(1)

    upper, has_upper = centre([_KP["neck"], _KP["right_shoulder"], _KP["left_shoulder"]])
    lower, has_lower = centre([_KP["mid_hip"], _KP["right_hip"], _KP["left_hip"]])
    up2 = np.where((has_upper & has_lower)[:, None], upper - lower, [0.0, -1.0])
    up2 /= np.maximum(np.linalg.norm(up2, axis=-1, keepdims=True), EPS_LENGTH)
    left2 = np.stack([-up2[:, 1], up2[:, 0]], -1)

    ratios, counts = np.zeros(n), np.zeros(n)
    for r, l in _WIDTH_PAIRS:
        ok = usable[:, r] & usable[:, l]
        width = np.linalg.norm(rest_kp[l] - rest_kp[r])
        ratios += np.where(ok, ((xn[:, l] - xn[:, r]) * left2).sum(-1) * depth / width, 0.0)
        counts += ok
    ratio = np.where(counts > 0, ratios / np.maximum(counts, 1), 1.0)  # ~cos(yaw) of the torso
    psi = np.arccos(np.clip(ratio, -1.0, 1.0))
    # The torso's image length against the model's tells how far it leans toward the camera.
    model_torso = np.linalg.norm(rest_kp[[_KP["neck"], _KP["right_shoulder"], _KP["left_shoulder"]]].mean(0)
                                 - rest_kp[[_KP["mid_hip"], _KP["right_hip"], _KP["left_hip"]]].mean(0))
    shortening = np.where(has_upper & has_lower, np.linalg.norm(upper - lower, axis=-1) * depth / model_torso, 1.0)
    phi = np.arccos(np.clip(shortening, 0.0, 1.0))

    zeros = np.zeros((n, 1))
    left3 = np.concatenate([left2, zeros], -1)
    up3 = np.concatenate([up2, zeros], -1)
    facing = np.stack([left3, np.cross(up3, left3), up3], -1)  # columns: body left, back, up in the camera

    frame = np.repeat(np.arange(n), 4 * M)
    orient = np.tile(np.repeat(np.arange(4), M), n)
    mode = np.tile(np.arange(M), 4 * n)
    yaw = np.where(orient // 2 == 0, psi[frame], -psi[frame])
    pitch = np.where(orient % 2 == 0, phi[frame], -phi[frame])
    R0 = facing[frame] @ _basis_rotation(pitch, 0) @ _basis_rotation(yaw, 2) @ axes.T

    torso = np.zeros(kp.shape[1], dtype=bool)
    torso[_TORSO] = True
    ids = usable & torso
    ids = np.where(ids.any(1, keepdims=True), ids, usable)
    w = ids / ids.sum(1, keepdims=True)
    target = np.concatenate([(xn * w[..., None]).sum(1), np.ones((n, 1))], -1) * depth[:, None]
    model_centre = np.einsum("nk,nkd->nd", w[frame], mode_kp[mode])
    t0 = target[frame] - np.einsum("nij,nj->ni", R0, model_centre)
    dt = K.dtype
    return _Hypotheses(R0=torch.as_tensor(R0, dtype=dt), t0=torch.as_tensor(t0, dtype=dt), frame=frame,
                       orient=orient, mode=mode, yaw_ambiguous=np.abs(ratio) < cfg.flip_threshold,
                       pitch_ambiguous=shortening < cfg.flip_threshold, depth_fallback=fallback)


# ----------------------------------------------------------------------------- optimisation
# The frames' energies are independent given the shape, so each frame gets its own L-BFGS (own
# curvature history and strong-Wolfe step), all evaluated in one batched model call. A single
# torch.optim.LBFGS over the summed energy shares one step length and one curvature estimate
# between unrelated frames and converged several times slower here; it is kept for the shared
# shape, a small coupled problem.

#: Scale of the root's image position among the optimised variables: a unit then moves the
#: body by about 100 px (f / 5), like a radian of a joint, so that no direction dominates.
_RAY_SCALE = 5.0


def transl_to_ray_depth(t: torch.Tensor) -> torch.Tensor:
    """(n, 3) translations in front of the camera -> (5 x/z, 5 y/z, log z), the optimised variables.

    The root's image position and log depth are far better conditioned than metres: depth
    moves the projection of every keypoint little and couples with x, y when off-axis.
    """
    z = t[:, 2:3].clamp(min=EPS_LENGTH)
    return torch.cat([_RAY_SCALE * t[:, :2] / z, z.log()], 1)


def ray_depth_to_transl(u: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`transl_to_ray_depth`: (n, 3) -> translations (always in front)."""
    z = u[:, 2:3].exp()
    return torch.cat([u[:, :2] * z / _RAY_SCALE, z], 1)


def _value_and_grad(energy, x: torch.Tensor, rows: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    x = x.detach().requires_grad_(True)
    with torch.enable_grad():
        f = energy(x, rows)
        (g,) = torch.autograd.grad(f.sum(), x)
    return f.detach(), g


def _cubic_min(x1, f1, g1, x2, f2, g2, lo, hi):
    """Minimiser of the cubic through (x1, f1, g1), (x2, f2, g2), clamped to [lo, hi]; midpoint if none."""
    d1 = g1 + g2 - 3 * (f1 - f2) / (x1 - x2)
    d2_sq = d1 * d1 - g1 * g2
    d2 = d2_sq.clamp(min=0).sqrt()
    m = torch.where(x1 <= x2, x2 - (x2 - x1) * ((g2 + d2 - d1) / (g2 - g1 + 2 * d2)),
                    x1 - (x1 - x2) * ((g1 + d2 - d1) / (g1 - g2 + 2 * d2)))
    ok = (d2_sq >= 0) & torch.isfinite(m)
    return torch.where(ok, torch.minimum(torch.maximum(m, lo), hi), 0.5 * (lo + hi))


def _strong_wolfe_rows(energy, x, rows, d, f0, g0, t, c1=1e-4, c2=0.9, tol_change=1e-9, max_evals=25):
    """Per-row strong-Wolfe line search (Nocedal & Wright, algorithms 3.5 and 3.6), vectorised.

    x, d, g0: (B, n); f0, t: (B,). Returns the accepted step (B,), energy (B,) and gradient (B, n).
    """
    B = x.shape[0]
    gtd0 = (g0 * d).sum(1)
    d_max = d.abs().amax(1)
    zero = torch.zeros_like(t)
    prev = [zero.clone(), f0.clone(), g0.clone(), gtd0.clone()]  # t, f, g, gtd of the previous trial
    lo = [zero.clone(), f0.clone(), g0.clone(), gtd0.clone()]
    hi = [zero.clone(), f0.clone(), g0.clone(), gtd0.clone()]
    out_t, out_f, out_g = zero.clone(), f0.clone(), g0.clone()
    phase = torch.zeros(B, dtype=torch.long)  # 0 bracketing, 1 zoom, 2 done
    trial = t.clone()

    def put(state, mask, values):
        for s_, v in zip(state, values):
            s_[mask] = v[mask]

    for k in range(max_evals):
        act = phase < 2
        if not act.any():
            break
        idx = act.nonzero()[:, 0]
        f_a, g_a = _value_and_grad(energy, x[idx] + trial[idx, None] * d[idx], rows[idx])
        f_t, g_t = f0.clone(), g0.clone()
        f_t[idx], g_t[idx] = f_a, g_a
        gtd_t = (g_t * d).sum(1)
        cur = [trial.clone(), f_t, g_t, gtd_t]
        armijo_fail = f_t > f0 + c1 * trial * gtd0
        curvature_ok = gtd_t.abs() <= -c2 * gtd0

        br = act & (phase == 0)
        to_zoom_a = br & (armijo_fail | ((k > 0) & (f_t >= prev[1])))
        accept = br & ~to_zoom_a & curvature_ok
        to_zoom_b = br & ~to_zoom_a & ~accept & (gtd_t >= 0)
        extend = br & ~to_zoom_a & ~accept & ~to_zoom_b
        put(lo, to_zoom_a, prev)
        put(hi, to_zoom_a, cur)
        put(lo, to_zoom_b, cur)
        put(hi, to_zoom_b, prev)

        zm = act & (phase == 1)
        z_hi = zm & (armijo_fail | (f_t >= lo[1]))
        z_ok = zm & ~z_hi
        z_accept = z_ok & curvature_ok
        z_swap = z_ok & ~z_accept & (gtd_t * (hi[0] - lo[0]) >= 0)
        put(hi, z_hi, cur)
        put(hi, z_swap, lo)
        put(lo, z_ok & ~z_accept, cur)

        done = accept | z_accept
        out_t[done], out_f[done], out_g[done] = trial[done], f_t[done], g_t[done]
        phase[done] = 2
        phase[to_zoom_a | to_zoom_b] = 1

        # Next trials: extrapolate while bracketing, interpolate (safeguarded) inside the bracket.
        nxt = _cubic_min(prev[0], prev[1], prev[3], trial, f_t, gtd_t,
                         trial + 0.01 * (trial - prev[0]), trial * 10)
        put(prev, extend, cur)
        trial = torch.where(extend, nxt, trial)
        zoom = phase == 1
        width = (hi[0] - lo[0]).abs()
        tiny = zoom & (width * d_max < tol_change)
        out_t[tiny], out_f[tiny], out_g[tiny] = lo[0][tiny], lo[1][tiny], lo[2][tiny]
        phase[tiny] = 2
        a, b = torch.minimum(lo[0], hi[0]), torch.maximum(lo[0], hi[0])
        inner = _cubic_min(lo[0], lo[1], lo[3], hi[0], hi[1], hi[3], a + 0.1 * width, b - 0.1 * width)
        trial = torch.where(phase == 1, inner, trial)

    # Out of evaluations: the best point known (the bracket's low end, or the last extrapolation if it descended).
    left = phase < 2
    use_lo = left & (phase == 1)
    out_t[use_lo], out_f[use_lo], out_g[use_lo] = lo[0][use_lo], lo[1][use_lo], lo[2][use_lo]
    use_prev = left & (phase == 0) & (prev[1] < f0)
    out_t[use_prev], out_f[use_prev], out_g[use_prev] = prev[0][use_prev], prev[1][use_prev], prev[2][use_prev]
    return out_t, out_f, out_g


@dataclass
class _Memory:
    """Per-row L-BFGS curvature pairs, carried from one anneal step to the next.

    S, Y: (m, B, n) steps and gradient changes (newest first); rho: (m, B) 1 / (y . s), 0 in
    empty slots; gamma: (B,) initial inverse-Hessian scale.
    """

    S: torch.Tensor
    Y: torch.Tensor
    rho: torch.Tensor
    gamma: torch.Tensor

    @staticmethod
    def empty(history: int, B: int, n: int, dtype: torch.dtype) -> "_Memory":
        return _Memory(torch.zeros(history, B, n, dtype=dtype), torch.zeros(history, B, n, dtype=dtype),
                       torch.zeros(history, B, dtype=dtype), torch.ones(B, dtype=dtype))

    def rows(self, idx) -> "_Memory":
        return _Memory(self.S[:, idx], self.Y[:, idx], self.rho[:, idx], self.gamma[idx])


def _batched_lbfgs(energy, x: torch.Tensor, iterations: int, history: int, memory: _Memory | None = None,
                   tol_grad: float = 1e-7, tol_change: float = 1e-9) -> tuple[torch.Tensor, torch.Tensor, _Memory]:
    """Minimise B independent energies, one L-BFGS (with strong-Wolfe steps) per row.

    energy(x_rows (b, n), rows (b,) long) -> (b,) energies of those rows; x: (B, n) start.
    memory: curvature pairs of an earlier run on the same rows (a warm start), or None.
    Returns the minimisers (B, n), their energies (B,) and the memory.
    """
    B, n = x.shape
    x = x.detach().clone()
    rows = torch.arange(B)
    f, g = _value_and_grad(energy, x, rows)
    mem = _Memory.empty(history, B, n, x.dtype) if memory is None else memory.rows(slice(None))
    S, Y, rho, gamma = mem.S.clone(), mem.Y.clone(), mem.rho.clone(), mem.gamma.clone()
    active = g.abs().amax(1) > tol_grad
    for _ in range(iterations):
        if not active.any():
            break
        # Two-loop recursion; rows' empty history slots have rho = 0 and drop out.
        q = -g
        alpha = torch.zeros(history, B, dtype=x.dtype)
        for k in range(history):
            alpha[k] = rho[k] * (S[k] * q).sum(1)
            q = q - alpha[k, :, None] * Y[k]
        r = gamma[:, None] * q
        for k in reversed(range(history)):
            beta = rho[k] * (Y[k] * r).sum(1)
            r = r + S[k] * (alpha[k] - beta)[:, None]
        descent = (g * r).sum(1) < 0
        d = torch.where(descent[:, None], r, -g)
        have_pairs = (rho != 0).any(0)
        t0 = torch.where(have_pairs & descent, torch.ones_like(f), (1.0 / g.abs().sum(1)).clamp(max=1.0))

        idx = active.nonzero()[:, 0]
        t, f_new, g_new = _strong_wolfe_rows(energy, x[idx], rows[idx], d[idx], f[idx], g[idx], t0[idx],
                                             tol_change=tol_change)
        s = t[:, None] * d[idx]
        y = g_new - g[idx]
        ys = (y * s).sum(1)
        keep = ys > 1e-10
        sub = idx[keep]
        # Push the new pair onto the rows that have one (the others keep their history as it is).
        S[:, sub], Y[:, sub], rho[:, sub] = S[:, sub].roll(1, 0), Y[:, sub].roll(1, 0), rho[:, sub].roll(1, 0)
        S[0, sub], Y[0, sub], rho[0, sub] = s[keep], y[keep], 1.0 / ys[keep]
        gamma[sub] = ys[keep] / (y[keep] * y[keep]).sum(1)
        change = (f_new - f[idx]).abs()
        x[idx] = x[idx] + s
        f[idx], g[idx] = f_new, g_new
        still = (g_new.abs().amax(1) > tol_grad) & (change > tol_change) & (s.abs().amax(1) > tol_change)
        active[idx] = still
    return x, f, _Memory(S, Y, rho, gamma)


def _shared_lbfgs(variable: torch.Tensor, energy, iterations: int, history: int) -> None:
    """torch's L-BFGS (strong Wolfe) on one shared variable, in place; energy() -> scalar."""
    opt = torch.optim.LBFGS([variable], lr=1.0, max_iter=iterations, history_size=history,
                            line_search_fn="strong_wolfe", tolerance_grad=1e-7, tolerance_change=1e-9)

    def closure():
        opt.zero_grad()
        e = energy()
        e.backward()
        return e

    opt.step(closure)


class _Problem:
    """The Stage-1 energy of N candidate rows (constants; variables are passed in).

    A row's variables are packed as x = [omega (3), root (3), joints (F * 3), shape (S) if per frame]:
    omega rotates the row's starting orientation R0; root is (x/z, y/z, log z) of the translation
    (:func:`transl_to_ray_depth`); joints are the free pose joints.
    """

    def __init__(self, model: BodyModel, prior: PosePrior, free: torch.Tensor, kp: torch.Tensor,
                 K: torch.Tensor, dist: torch.Tensor, R0: torch.Tensor, cfg: Stage1Config, per_frame_shape: bool):
        self.model, self.prior, self.free, self.kp, self.K, self.dist, self.R0, self.cfg = (
            model, prior, free, kp, K, dist, R0, cfg)
        self.per_frame_shape = per_frame_shape
        self.neutral = model.default_shape().to(model.dtype)
        self.bounds = _SHAPE_BOUNDS.get(model.name)
        self.shared_shape: torch.Tensor | None = None  # (1, S) when the shape is shared
        self.n_pose = 6 + 3 * len(free)

    def subset(self, rows: torch.Tensor) -> "_Problem":
        """The same problem on some of its rows (the shared shape carried over)."""
        out = _Problem(self.model, self.prior, self.free, self.kp[rows], self.K, self.dist, self.R0[rows], self.cfg,
                       self.per_frame_shape)
        out.shared_shape = self.shared_shape
        return out

    def pack(self, omega, root, joints, shape=None) -> torch.Tensor:
        parts = [omega, root, joints.reshape(len(omega), -1)]
        return torch.cat(parts + ([shape] if self.per_frame_shape else []), 1)

    def rotation(self, x, rows) -> torch.Tensor:
        return roma.rotvec_to_rotmat(x[:, :3]) @ self.R0[rows]

    def pose(self, x) -> torch.Tensor:
        joints = x[:, 6:self.n_pose].reshape(len(x), -1, 3)
        zeros = torch.zeros(len(x), len(self.model.pose_joint_names), 3, dtype=x.dtype)
        return zeros.index_copy(1, self.free, joints)

    def shape(self, x, shared=None) -> torch.Tensor:
        """(b, S) shape values of the rows (clamped to the model's valid box)."""
        s = x[:, self.n_pose:] if self.per_frame_shape else (self.shared_shape if shared is None else shared)
        s = s if self.bounds is None else s.clamp(*self.bounds)
        return s.expand(len(x), -1)

    def keypoints_cam(self, x, rows, pose=None, shared=None) -> torch.Tensor:
        """(b, K, 3) model keypoints in the camera frame (``pose`` overrides the rows' pose)."""
        p = self.model.default_params(len(x))
        p = p.replace(shape=self.shape(x, shared), pose=self.pose(x) if pose is None else pose)
        kp = self.model(p).keypoints
        return torch.einsum("nij,nkj->nki", self.rotation(x, rows), kp) + ray_depth_to_transl(x[:, 3:6])[:, None]

    def data_term(self, points_cam, rows, weights=None) -> torch.Tensor:
        kp = self.kp[rows]
        if weights is not None:
            kp = torch.cat([kp[..., :2], kp[..., 2:] * weights[rows, :, None]], -1)
        return reprojection_term(points_cam, kp, self.K, self.dist, rho=self.cfg.rho_px)

    def energy(self, x, rows, step: AnnealStep, shared=None) -> torch.Tensor:
        """(b,) energy of rows at a step's weights (a shared shape's prior excluded)."""
        pose = self.pose(x)
        e = self.data_term(self.keypoints_cam(x, rows, pose, shared), rows)
        e = e + step.pose_prior_weight * neutral_pull_term(pose, self.prior)
        e = e + self.cfg.joint_limit_weight * joint_limit_term(pose, self.prior)
        e = e + step.hyperbend_weight * hyperbend_term(pose, self.prior)
        if self.per_frame_shape:
            e = e + step.shape_prior_weight * shape_prior_term(self.shape(x), self.neutral)
        return e

    def shared_energy(self, x, shared, step: AnnealStep) -> torch.Tensor:
        """Scalar energy of all rows as a function of the shared (1, S) shape."""
        rows = torch.arange(len(x))
        prior = shape_prior_term(self.shape(x[:1], shared), self.neutral).sum()
        # A shared shape stands for every row: weigh its prior as if each row had its own.
        return self.energy(x, rows, step, shared).sum() + len(x) * step.shape_prior_weight * prior


@contextlib.contextmanager
def _torch_threads(n: int | None):
    """Run the block with ``n`` torch intra-op threads (None: unchanged), restoring the setting."""
    before = torch.get_num_threads()
    if n is not None:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


@contextlib.contextmanager
def _fixed_shape(model: BodyModel, shape: torch.Tensor):
    """Within the block, Anny's rest geometry for the (1, S) ``shape`` is computed once.

    While the frames are optimised the shared shape is constant, yet each model call rebuilds
    the rest mesh and skeleton from it (about half of a call). The cache answers only calls whose
    phenotypes all equal ``shape``; anything else goes through the model's own code. Other models
    (or an Anny without these internals) run unchanged.
    """
    module = getattr(model, "anny", None)
    names = ("get_tensor_inputs", "_get_phenotype_blendshape_coefficients", "get_rest_model")
    if module is None or not all(hasattr(module, n) for n in names):
        yield
        return
    coefficients_of, rest_of = module._get_phenotype_blendshape_coefficients, module.get_rest_model
    with torch.no_grad():
        phenotypes = shape.detach().to(module.dtype).reshape(1, -1)
        inputs = module.get_tensor_inputs(None, phenotypes, None, None)
        coefficients = coefficients_of(*inputs[1:])
        rest = rest_of(coefficients)

    def cached_coefficients(phenotype_parameters, local_changes, facial_actions):
        same = (not phenotype_parameters.requires_grad and not local_changes.any() and not facial_actions.any()
                and torch.equal(phenotype_parameters, phenotypes.expand_as(phenotype_parameters)))
        return coefficients if same else coefficients_of(phenotype_parameters, local_changes, facial_actions)

    module._get_phenotype_blendshape_coefficients = cached_coefficients
    module.get_rest_model = lambda c: rest if c is coefficients else rest_of(c)
    try:
        yield
    finally:
        del module._get_phenotype_blendshape_coefficients
        del module.get_rest_model


def _guard(x_before: torch.Tensor, x_after: torch.Tensor) -> tuple[torch.Tensor, np.ndarray]:
    """Undo rows of an optimisation step that came out non-finite; returns (x, (N,) bool of those rows)."""
    bad = ~torch.isfinite(x_after).all(1)
    return torch.where(bad[:, None], x_before, x_after), bad.numpy()


def _start_poses(prior: PosePrior, num_pose_joints: int) -> torch.Tensor:
    """(M, P, 3) the prior's neutral modes as whole-body poses (``priors.MODE_NAMES`` order)."""
    return torch.stack([prior.mode_pose(m, num_pose_joints) for m in range(len(MODE_NAMES))])


@dataclass
class _RigidFits:
    """Rigid-step result of every hypothesis row.

    x: (R, 6) rotation vector (applied to the row's R0) and root variables
    (:func:`transl_to_ray_depth`); score: (R,) final energy, inf where the step diverged.
    """

    x: torch.Tensor
    score: torch.Tensor


def _rigid_fits(hyp: _Hypotheses, kp: torch.Tensor, usable: np.ndarray, mode_kp: torch.Tensor,
                K: torch.Tensor, dist: torch.Tensor, cfg: Stage1Config) -> _RigidFits:
    """Fit orientation and translation of every hypothesis row with its pose held.

    kp: (n, K, 3) detections; usable: (n, K); mode_kp: (M, K, 3) canonical keypoints of the
    starting poses. Only the torso and head keypoints count (all usable ones when fewer than
    three of those are): they are nearly rigid whatever the pose, so the energy compares
    orientations fairly, where limbs still at their starting pose would swamp it. A weak pull
    keeps the orientation near its start.
    """
    rigid = np.zeros(kp.shape[1], dtype=bool)
    rigid[_RIGID] = True
    w = usable & rigid
    w = torch.as_tensor(np.where(w.sum(1, keepdims=True) >= 3, w, usable), dtype=kp.dtype)
    rows_kp = kp[hyp.frame]
    rows_kp = torch.cat([rows_kp[..., :2], rows_kp[..., 2:] * w[hyp.frame, :, None]], -1)
    model_kp = mode_kp[torch.as_tensor(hyp.mode)]

    def energy(xr, rows):
        R = roma.rotvec_to_rotmat(xr[:, :3]) @ hyp.R0[rows]
        pts = torch.einsum("nij,nkj->nki", R, model_kp[rows]) + ray_depth_to_transl(xr[:, 3:6])[:, None]
        e = reprojection_term(pts, rows_kp[rows], K, dist, rho=cfg.rho_px)
        return e + cfg.rigid_rotation_weight * xr[:, :3].square().sum(1)

    x0 = torch.cat([torch.zeros_like(hyp.t0), transl_to_ray_depth(hyp.t0)], 1)
    x1, f, _ = _batched_lbfgs(energy, x0, cfg.camera_iterations, cfg.lbfgs_history)
    x, bad = _guard(x0, x1)
    return _RigidFits(x=x, score=torch.where(torch.as_tensor(bad), torch.full_like(f, float("inf")), f))


def _start_rows(hyp: _Hypotheses, fits: _RigidFits, rows: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(N, 3, 3) rotations and (N, 3) translations of the chosen hypothesis rows after the rigid step."""
    return roma.rotvec_to_rotmat(fits.x[rows, :3]) @ hyp.R0[rows], ray_depth_to_transl(fits.x[rows, 3:6])


def _anneal(problem: _Problem, x: torch.Tensor, steps: tuple[AnnealStep, ...], cfg: Stage1Config,
            memory: _Memory | None = None) -> tuple[torch.Tensor, np.ndarray, _Memory | None]:
    """Pose steps: per-row L-BFGS at each step's weights, then the shared shape.

    The rows' curvature memory carries over from step to step (the energy changes only in
    its prior weights). Returns x, (N,) bool of rows whose step diverged, and the memory.
    """
    per_frame = problem.per_frame_shape
    n_pose = problem.n_pose
    diverged = np.zeros(len(x), dtype=bool)
    for step in steps:
        if per_frame and not cfg.optimize_shape:
            # Per-frame shapes that stay fixed: optimise only the pose part of each row.
            fixed = x[:, n_pose:]
            x_new, _, memory = _batched_lbfgs(
                lambda xr, rows: problem.energy(torch.cat([xr, fixed[rows]], 1), rows, step), x[:, :n_pose],
                step.iterations, cfg.lbfgs_history, memory)
            x_new = torch.cat([x_new, fixed], 1)
        else:
            shared = contextlib.nullcontext() if per_frame else _fixed_shape(problem.model, problem.shape(x[:1]))
            with shared:
                x_new, _, memory = _batched_lbfgs(lambda xr, rows: problem.energy(xr, rows, step), x,
                                                  step.iterations, cfg.lbfgs_history, memory)
        x, bad = _guard(x, x_new)
        diverged |= bad
        if not per_frame and cfg.optimize_shape:
            shape = problem.shared_shape.clone().requires_grad_(True)
            _shared_lbfgs(shape, lambda: problem.shared_energy(x, shape, step), cfg.shape_iterations,
                          cfg.lbfgs_history)
            if torch.isfinite(shape).all():
                problem.shared_shape = shape.detach()
            else:
                diverged[:] = True
    return x, diverged, memory


@dataclass
class _RowFit:
    """Pose-step result, one row per fitted frame (in frame order).

    start: (n,) index of the start row each frame kept; R: (n, 3, 3) canonical -> camera;
    t: (n, 3) added after R (about the canonical origin); pose: (n, P, 3); shape: (n, S);
    loss: (n,) final energy; err: (n,) mean reprojection error (px); diverged: (n,) bool.
    """

    start: np.ndarray
    R: torch.Tensor
    t: torch.Tensor
    pose: torch.Tensor
    shape: torch.Tensor
    loss: np.ndarray
    err: np.ndarray
    diverged: np.ndarray

    def take(self, i: int, other: "_RowFit", j: int) -> None:
        """Replace frame i's row by row j of ``other`` (in place)."""
        for name in ("start", "R", "t", "pose", "shape", "loss", "err", "diverged"):
            getattr(self, name)[i] = getattr(other, name)[j]


def _fit_rows(model: BodyModel, prior: PosePrior, free: torch.Tensor, frame: np.ndarray, kp: torch.Tensor,
              usable: np.ndarray, K: torch.Tensor, dist: torch.Tensor, R0: torch.Tensor, t0: torch.Tensor,
              pose0: torch.Tensor, shape0: torch.Tensor, cfg: Stage1Config) -> _RowFit:
    """Run the pose steps on N start rows; after ``cfg.hypothesis_steps`` steps keep each frame's best row.

    kp: (N, K, 3) detections per row; usable: (N, K); R0, t0: rigid-step start; pose0: (N, P, 3);
    shape0: (N, S) per-frame shapes or (1, S) shared. Returns one row per frame, in frame order.
    """
    N = len(frame)
    per_frame = cfg.shape_mode == "per_frame"
    problem = _Problem(model, prior, free, kp, K, dist, R0, cfg, per_frame)
    if not per_frame:
        problem.shared_shape = shape0.clone()
    x = problem.pack(torch.zeros(N, 3, dtype=t0.dtype), transl_to_ray_depth(t0), pose0[:, free],
                     shape0 if per_frame else None)
    k = min(cfg.hypothesis_steps, len(cfg.anneal))
    x, diverged, memory = _anneal(problem, x, cfg.anneal[:k], cfg)
    with torch.no_grad():
        loss = problem.energy(x, torch.arange(N), cfg.anneal[k - 1]).numpy()
    keep = _best_per_frame(frame, loss)
    problem, x, frame, diverged = problem.subset(torch.as_tensor(keep)), x[keep], frame[keep], diverged[keep]
    x, bad, _ = _anneal(problem, x, cfg.anneal[k:], cfg, memory.rows(torch.as_tensor(keep)))
    rows = torch.arange(len(frame))
    with torch.no_grad():
        loss = problem.energy(x, rows, cfg.anneal[-1]).numpy().astype(np.float64)
        pose = problem.pose(x)
        uv = project_points(problem.keypoints_cam(x, rows, pose), K, dist)
        err = (uv - problem.kp[..., :2]).norm(dim=-1).numpy()
    use = usable[keep]
    err = (err * use).sum(1) / np.maximum(use.sum(1), 1)
    return _RowFit(start=keep, R=problem.rotation(x, rows).detach(), t=ray_depth_to_transl(x[:, 3:6]).detach(),
                   pose=pose, shape=problem.shape(x).detach(), loss=loss, err=err, diverged=diverged | bad)


def _best_per_frame(frame: np.ndarray, loss: np.ndarray) -> np.ndarray:
    """Per frame (in frame order) the index of its lowest-loss row; ties keep the earlier row."""
    order = np.lexsort((np.arange(len(frame)), loss, frame))
    first = np.ones(len(order), dtype=bool)
    first[1:] = frame[order][1:] != frame[order][:-1]
    return order[first]


# ----------------------------------------------------------------------------- output
def _fill_skipped(values: dict[str, torch.Tensor], valid: np.ndarray, rotations: set[str]) -> dict[str, torch.Tensor]:
    """Fill frames where ``valid`` is False from the nearest valid frames (linear / slerp between two)."""
    idx = np.flatnonzero(valid)
    out = {k: v.clone() for k, v in values.items()}
    for t in np.flatnonzero(~valid):
        before, after = idx[idx < t], idx[idx > t]
        a = before[-1] if before.size else after[0]
        b = after[0] if after.size else a
        s = 0.0 if a == b else (t - a) / (b - a)
        for k, v in values.items():
            if k in rotations:
                flat0, flat1 = v[a].reshape(-1, 3), v[b].reshape(-1, 3)
                step = torch.tensor([s], dtype=v.dtype)
                out[k][t] = roma.rotvec_slerp(flat0, flat1, step)[0].reshape(v[t].shape)
            else:
                out[k][t] = (1 - s) * v[a] + s * v[b]
    return out


def _camera_frame_params(model: BodyModel, R: torch.Tensor, t: torch.Tensor, pose: torch.Tensor,
                         shape: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(global_orient, transl), both (n, 3), of bodies whose canonical points X sit at R X + t.

    The model rotates about its own origin (Anny) or root joint (SMPL-X); matching the root
    joint's position makes either right.
    """
    with torch.no_grad():
        canon = model(model.default_params(len(R)).replace(shape=shape, pose=pose)).joints[:, 0]
        go = roma.rotmat_to_rotvec(R)
        posed = model(model.default_params(len(R)).replace(shape=shape, pose=pose, global_orient=go)).joints[:, 0]
    return go, torch.einsum("nij,nj->ni", R, canon) + t - posed


@dataclass
class _FrameFits:
    """Stage-1 bodies of the n fitted frames: a _RowFit plus per-frame flags and step timings."""

    rows: _RowFit
    flags: list[set[str]]
    timings: dict[str, float]


def _fit_frames(model: BodyModel, prior: PosePrior, free: torch.Tensor, kp: torch.Tensor, usable: np.ndarray,
                K: torch.Tensor, dist: torch.Tensor, shape0: torch.Tensor, axes: np.ndarray,
                cfg: Stage1Config) -> _FrameFits:
    """Fit n frames that have usable keypoints.

    kp: (n, K, 3) detections (unusable ones zeroed); usable: (n, K); shape0: (n, S) per-frame or
    (1, S) shared starting shape.
    """
    n = len(kp)
    flags: list[set[str]] = [set() for _ in range(n)]
    timings: dict[str, float] = {}
    tic = time.perf_counter()
    poses = _start_poses(prior, len(model.pose_joint_names))
    M = len(poses)
    with torch.no_grad():
        mode_kp = model(model.default_params(M).replace(
            shape=shape0.mean(0, keepdim=True).expand(M, -1), pose=poses)).keypoints
    hyp = _hypotheses(kp.double().numpy(), usable, K, dist, mode_kp.double().numpy(), axes, cfg)
    fits = _rigid_fits(hyp, kp, usable, mode_kp, K, dist, cfg)
    for i in np.flatnonzero(hyp.depth_fallback):
        flags[i].add(FLAG_DEPTH_FALLBACK)
    timings["rigid"] = time.perf_counter() - tic

    # Orientations per frame, best rigid fit first. Every starting pose of the best one goes on,
    # and of each other orientation the frame's 2D cannot rule out: a yaw sign when the
    # shoulders are nearly aligned, a pitch sign when the torso is strongly foreshortened
    # (the orientation flip).
    score = fits.score.reshape(n, 4, M).amin(2)  # (n, 4)
    main = score.argmin(1)
    o = torch.arange(4)
    yaw_amb, pitch_amb = torch.as_tensor(hyp.yaw_ambiguous), torch.as_tensor(hyp.pitch_ambiguous)
    tried = ((o // 2 == (main // 2)[:, None]) | yaw_amb[:, None]) & ((o % 2 == (main % 2)[:, None]) | pitch_amb[:, None])
    for i in np.flatnonzero(tried.sum(1).numpy() > 1):
        flags[i].add(FLAG_FLIP_TRIED)

    def rows_of(frames: torch.Tensor, orients: torch.Tensor) -> torch.Tensor:
        """Hypothesis rows of every starting pose of (frame, orientation) pairs, main ones first."""
        return ((frames * 4 + orients)[:, None] * M + torch.arange(M)).reshape(-1)

    def run(starts: torch.Tensor, run_cfg: Stage1Config, shape: torch.Tensor) -> _RowFit:
        frame = hyp.frame[starts.numpy()]
        R0, t0 = _start_rows(hyp, fits, starts)
        rows_shape = shape[frame] if run_cfg.shape_mode == "per_frame" else shape
        out = _fit_rows(model, prior, free, frame, kp[frame], usable[frame], K, dist, R0, t0,
                        poses[torch.as_tensor(hyp.mode[starts.numpy()])], rows_shape, run_cfg)
        out.diverged |= ~torch.isfinite(fits.score[starts[out.start]]).numpy()
        return out

    tic = time.perf_counter()
    others = tried.clone()
    others[torch.arange(n), main] = False
    extra_f, extra_o = others.nonzero(as_tuple=True)
    starts = torch.cat([rows_of(torch.arange(n), main), rows_of(extra_f, extra_o)])
    rows = run(starts, cfg, shape0)
    flipped = (torch.as_tensor(hyp.orient)[starts[rows.start]] != main).numpy()
    # A frame that ends far above the sequence's median energy had a bad start: fit it again
    # from its best orientation not yet tried (shape held) and keep the lower energy.
    bad = (rows.loss > cfg.retry_factor * np.median(rows.loss)) & ~tried.all(1).numpy()
    retry = torch.as_tensor(np.flatnonzero(bad))
    if len(retry):
        untried = torch.where(tried[retry], torch.full_like(score[retry], float("inf")), score[retry])
        held = shape0 if cfg.shape_mode == "per_frame" else rows.shape[:1]
        second = run(rows_of(retry, untried.argmin(1)), dataclasses.replace(cfg, optimize_shape=False), held)
        for j, i in enumerate(retry.numpy()):
            flags[i].add(FLAG_RETRIED)
            if second.loss[j] < rows.loss[i]:
                rows.take(i, second, j)
                flipped[i] = True
    timings["pose"] = time.perf_counter() - tic
    for i in range(n):
        if flipped[i]:
            flags[i].add(FLAG_FLIPPED)
        if rows.diverged[i]:
            flags[i].add(FLAG_DIVERGED)
        if rows.err[i] > cfg.poor_fit_px:
            flags[i].add(FLAG_POOR_FIT)
    return _FrameFits(rows=rows, flags=flags, timings=timings)


def fit_stage1(
    keypoints,
    K,
    dist,
    image_size: tuple[int, int],
    body_model: BodyModel,
    config: Stage1Config | None = None,
    shape=None,
) -> Stage1Result:
    """Fit the body model to the BODY_25 detections of a sequence (camera frame).

    keypoints: (T, 25, 3) detections (x, y, confidence) in pixels, confidence 0 = missing.
    K: (3, 3) intrinsics; dist: (5,) k1, k2, p1, p2, k3 (None = no distortion).
    image_size: (width, height) in pixels. body_model: any :class:`mcd.body.BodyModel`
    (Anny is evaluated at ``config.fit_resolution`` inside the fit).
    config: :class:`Stage1Config` (defaults if None).
    shape: optional starting shape (S,), (1, S) or (T, S); kept fixed when
    ``config.optimize_shape`` is False.

    Raises ValueError for NaN/inf or out-of-image keypoints (naming frame and keypoint).
    Frames without usable keypoints are flagged and filled from their neighbours.
    Deterministic: the same inputs and config give the same result.
    """
    cfg = config or Stage1Config()
    if not isinstance(cfg, Stage1Config):
        raise TypeError(f"config: expected a Stage1Config, got {type(cfg).__name__}")
    start = time.perf_counter()
    kp_np = check_keypoints_2d(keypoints, image_size)
    model = _fit_model(body_model, cfg)
    dt = model.dtype
    K_t, dist_t = _as_camera(K, dist, dt)
    T = kp_np.shape[0]
    if T == 0:
        raise ValueError("keypoints: expected at least one frame, got 0")
    axes = _CANONICAL_AXES.get(model.name)
    if axes is None:
        raise ValueError(f"fit_stage1: no canonical axes known for body model {model.name!r}")
    usable = kp_np[..., 2] > cfg.min_confidence
    valid = usable.any(1)
    fitted = np.flatnonzero(valid)
    prior = pose_prior_for(model).to(dt)
    free = _free_joints(model, prior, cfg)
    shape0 = _initial_shape(model, shape, T, cfg)
    flags: list[set[str]] = [set() if v else {FLAG_NO_KEYPOINTS} for v in valid]
    params = model.default_params(T).replace(shape=shape0.expand(T, -1).clone())
    loss, reproj = np.zeros(T), np.zeros(T)
    timings = {"init": time.perf_counter() - start, "rigid": 0.0, "pose": 0.0}
    if fitted.size == 0:
        # Nothing to fit: bodies at rest, facing the camera, at the default depth; all finite.
        R = torch.as_tensor(np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]]) @ axes.T, dtype=dt)
        params.global_orient[:] = roma.rotmat_to_rotvec(R)
        params.transl[:, 2] = cfg.default_depth_m
    else:
        kp_fit = torch.as_tensor(np.where(usable[fitted, :, None], kp_np[fitted], 0.0), dtype=dt)
        shape_fit = shape0[fitted] if cfg.shape_mode == "per_frame" else shape0
        with _torch_threads(cfg.torch_threads):
            result = _fit_frames(model, prior, free, kp_fit, usable[fitted], K_t, dist_t, shape_fit, axes, cfg)
        timings.update(result.timings)
        rows = result.rows
        for i, t in enumerate(fitted):
            flags[t] |= result.flags[i]
        go, transl = _camera_frame_params(model, rows.R, rows.t, rows.pose, rows.shape)
        values = {"shape": params.shape, "pose": params.pose, "global_orient": params.global_orient,
                  "transl": params.transl}
        for name, v in (("shape", rows.shape), ("pose", rows.pose), ("global_orient", go), ("transl", transl)):
            values[name][fitted] = v
        params = BodyParams(**_fill_skipped(values, valid, rotations={"pose", "global_orient"}))
        loss[fitted], reproj[fitted] = rows.loss, rows.err

    for name in ("shape", "pose", "global_orient", "transl"):
        if not torch.isfinite(getattr(params, name)).all():
            raise FloatingPointError(f"fit_stage1: non-finite BodyParams.{name} after the fit")
    timings["total"] = time.perf_counter() - start
    timings["per_frame"] = timings["total"] / T
    return Stage1Result(params=params.detach(), loss=loss, reprojection_px=reproj,
                        flags=[tuple(sorted(f)) for f in flags], timings=timings)
