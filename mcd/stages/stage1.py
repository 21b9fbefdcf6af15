"""Stage 1: fit the body to 2D keypoints, all frames of a sequence at once (SMPLify-X style).

E1 = E_J + lambda_theta E_theta + lambda_lim E_lim + lambda_alpha E_alpha + lambda_beta E_beta
(the terms are in :mod:`mcd.energy`, the pose prior's tables in :mod:`mcd.body.pose_prior`).
Bodies are fitted in the OpenCV camera frame (x right, y down, z forward).

Steps:

1. Start hypotheses per frame from the 2D torso (:mod:`mcd.stages.hypotheses`): depth by similar triangles (model
   torso length over image length, the least foreshortened of neck-mid-hip,
   shoulder-hip and shoulder/hip widths), the in-plane roll from the mid-hip ->
   neck direction, the yaw +-psi with cos(psi) the image shoulder/hip width over
   that of a body facing the camera, the pitch +-phi with cos(phi) the image torso
   length over the model's (the signs, which end is nearer the camera, are what 2D
   cannot tell), and the starting pose, one of the prior's modes (standing, seated,
   knees bent).
2. Rigid step (:mod:`mcd.stages.hypotheses`): orientation and translation of every hypothesis on the torso and
   head keypoints with its pose held. The orientation that fits best goes on with
   every starting pose; so do the other yaw signs of frames whose shoulders are
   nearly aligned in the image and the other pitch signs of frames whose torso is
   strongly foreshortened (the orientation flip: SMPLify tries both orientations
   when the shoulders are nearly aligned).
3. Pose steps (``Stage1Config.anneal``, :mod:`mcd.stages.pose_steps`): orientation, translation, body joints
   (hands, toes, face at rest) and shape with the prior weights annealed from
   strong to weak; L-BFGS with a strong-Wolfe line search (:mod:`mcd.optim.lbfgs`). After
   ``hypothesis_steps`` steps each frame keeps its lowest-energy start ("flipped"
   when that is another orientation). A frame that ends far above the sequence's
   median energy is refitted once from its best orientation not yet tried.
   After the hypothesis steps each frame's root depth is pulled toward where they left it
   (``Stage1Config.depth_anchor_weight``), and detections noisier than
   ``Stage1Config.noise_reference_px`` (estimated from their second differences in time) get
   stronger pose priors: with weak priors the limbs chase noise and the body drifts toward the camera.
   For such detections the last pose step is run on all frames at once, with a temporal term
   (``Stage1Config.temporal_factor``, :func:`~mcd.stages.pose_steps.temporal_pass`).
4. Frames without usable keypoints are skipped and filled from their neighbours
   (rotations slerped); no value is NaN.

All frames are one batch: every energy evaluation is one call of the body model
(``BodyModel.fitting_model``: Anny at low resolution by default) on all rows, each row with its own L-BFGS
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

from mcd.body import BodyModel, BodyParams
from mcd.body.pose_prior import PosePrior
from mcd.stages.config import Stage1Config
from mcd.stages.hypotheses import rigid_fits, start_hypotheses, start_poses, start_rows
from mcd.stages.keypoints import check_camera, check_keypoints_2d, detection_noise_px, smoothing_strength
from mcd.stages.pose_steps import RowFit, fit_rows, temporal_pass
from mcd.stages.report import FrameReport

#: Frame flags of :class:`Stage1Result`.
FLAG_NO_KEYPOINTS = "no_keypoints"  # no usable keypoint: skipped, parameters filled from neighbours
FLAG_FLIPPED = "flipped"  # another orientation than the best rigid fit's won (flip or retry)
FLAG_FLIP_TRIED = "flip_tried"  # shoulders nearly aligned or torso foreshortened: several orientations fitted
FLAG_DEPTH_FALLBACK = "depth_fallback"  # no torso length visible: depth taken from the other frames
FLAG_RETRIED = "retried"  # energy far above the sequence's median: refitted from an untried orientation
FLAG_DIVERGED = "diverged"  # an optimisation step gave non-finite values; that step was undone
FLAG_POOR_FIT = "poor_fit"  # mean reprojection error above ``Stage1Config.poor_fit_px``
FLAG_NOISY_DETECTIONS = "noisy_detections"  # detections noisier than ``Stage1Config.noise_reference_px``: priors scaled


@dataclass
class Stage1Result:
    """Stage-1 bodies of a sequence, in the camera frame.

    params: BodyParams of T frames (shape (T, S) even when shared; pose joints not fitted are at rest).
    loss: (T,) final energy per frame (reprojection + pose priors, px^2 units; the shared shape prior
        excluded); 0 for skipped frames.
    reprojection_px: (T,) mean distance between projected model keypoints and usable detections (px);
        0 for skipped frames.
    flags: T tuples of FLAG_* strings.
    timings: seconds per step ("init", "rigid", "pose", "temporal", "total") and "per_frame" (total / T).
    detection_noise_px: the detections' noise estimate (``detection_noise_px``), None when too few frames.
    prior_scale: the factor the pose and hyperbend prior weights were scaled by for that noise.
    """

    params: BodyParams
    loss: np.ndarray
    reprojection_px: np.ndarray
    flags: list[tuple[str, ...]]
    timings: dict[str, float] = field(default_factory=dict)
    detection_noise_px: float | None = None
    prior_scale: float = 1.0

    def frame_reports(self) -> list[FrameReport]:
        """T reports: the flags, and the losses "stage1" (final energy) and "stage1_reprojection_px"."""
        return [FrameReport(flags=list(f), losses={"stage1": float(v), "stage1_reprojection_px": float(r)})
                for f, v, r in zip(self.flags, self.loss, self.reprojection_px)]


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


def noise_scaled_config(cfg: Stage1Config, noise_px: float | None) -> tuple[Stage1Config, float]:
    """``cfg`` with its anneal's pose and hyperbend prior weights scaled for detections of noise
    ``noise_px`` (per axis, px): by (noise / ``cfg.noise_reference_px``)^2, between 1 and
    ``cfg.max_prior_scale``. Returns the config and the factor (1: unchanged)."""
    if noise_px is None or cfg.noise_reference_px is None or noise_px <= cfg.noise_reference_px:
        return cfg, 1.0
    scale = min(cfg.max_prior_scale, (noise_px / cfg.noise_reference_px) ** 2)
    steps = tuple(dataclasses.replace(s, pose_prior_weight=s.pose_prior_weight * scale,
                                      hyperbend_weight=s.hyperbend_weight * scale) for s in cfg.anneal)
    return dataclasses.replace(cfg, anneal=steps), scale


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
    """Stage-1 bodies of the n fitted frames: a RowFit plus per-frame flags and step timings."""

    rows: RowFit
    flags: list[set[str]]
    timings: dict[str, float]


def _fit_frames(model: BodyModel, prior: PosePrior, free: torch.Tensor, kp: torch.Tensor, usable: np.ndarray,
                K: torch.Tensor, dist: torch.Tensor, shape0: torch.Tensor, axes: np.ndarray,
                cfg: Stage1Config, frame: np.ndarray, temporal: float = 0.0) -> _FrameFits:
    """Fit n frames that have usable keypoints.

    kp: (n, K, 3) detections (unusable ones zeroed); usable: (n, K); shape0: (n, S) per-frame or
    (1, S) shared starting shape; frame: (n,) their frame indices; temporal: the strength of the
    temporal term of the last pose step, then run on all frames at once
    (:func:`~mcd.stages.pose_steps.temporal_pass`; 0: per frame, as the others).
    """
    n = len(kp)
    flags: list[set[str]] = [set() for _ in range(n)]
    timings: dict[str, float] = {}
    tic = time.perf_counter()
    poses = start_poses(prior, len(model.pose_joint_names))
    M = len(poses)
    with torch.no_grad():
        mode_kp = model(model.default_params(M).replace(
            shape=shape0.mean(0, keepdim=True).expand(M, -1), pose=poses)).keypoints
    hyp = start_hypotheses(kp.double().numpy(), usable, K, dist, mode_kp.double().numpy(), axes, cfg)
    fits = rigid_fits(hyp, kp, usable, mode_kp, K, dist, cfg)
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

    def run(starts: torch.Tensor, run_cfg: Stage1Config, shape: torch.Tensor) -> RowFit:
        frame = hyp.frame[starts.numpy()]
        R0, t0 = start_rows(hyp, fits, starts)
        rows_shape = shape[frame] if run_cfg.shape_mode == "per_frame" else shape
        out = fit_rows(model, prior, free, frame, kp[frame], usable[frame], K, dist, R0, t0,
                       poses[torch.as_tensor(hyp.mode[starts.numpy()])], rows_shape, run_cfg)
        out.diverged |= ~torch.isfinite(fits.score[starts[out.start]]).numpy()
        return out

    # With a temporal term the last pose step runs on all frames at once, after the retries.
    joint = temporal > 0.0 and len(cfg.anneal) > cfg.hypothesis_steps and cfg.shape_mode != "per_frame"
    row_cfg = dataclasses.replace(cfg, anneal=cfg.anneal[:-1]) if joint else cfg
    tic = time.perf_counter()
    others = tried.clone()
    others[torch.arange(n), main] = False
    extra_f, extra_o = others.nonzero(as_tuple=True)
    starts = torch.cat([rows_of(torch.arange(n), main), rows_of(extra_f, extra_o)])
    rows = run(starts, row_cfg, shape0)
    flipped = (torch.as_tensor(hyp.orient)[starts[rows.start]] != main).numpy()
    # A frame that ends far above the sequence's median energy had a bad start: fit it again
    # from its best orientation not yet tried (shape held) and keep the lower energy.
    bad = (rows.loss > cfg.retry_factor * np.median(rows.loss)) & ~tried.all(1).numpy()
    retry = torch.as_tensor(np.flatnonzero(bad))
    if len(retry):
        untried = torch.where(tried[retry], torch.full_like(score[retry], float("inf")), score[retry])
        held = shape0 if cfg.shape_mode == "per_frame" else rows.shape[:1]
        second = run(rows_of(retry, untried.argmin(1)), dataclasses.replace(row_cfg, optimize_shape=False), held)
        for j, i in enumerate(retry.numpy()):
            flags[i].add(FLAG_RETRIED)
            if second.loss[j] < rows.loss[i]:
                rows.take(i, second, j)
                flipped[i] = True
    timings["pose"] = time.perf_counter() - tic
    tic = time.perf_counter()
    if joint:
        rows = temporal_pass(model, prior, free, frame, kp, usable, K, dist, rows, cfg, temporal)
    timings["temporal"] = time.perf_counter() - tic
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
    model = body_model.fitting_model(cfg.fit_resolution)
    dt = model.dtype
    K_t, dist_t = check_camera(K, dist, dt)
    T = kp_np.shape[0]
    if T == 0:
        raise ValueError("keypoints: expected at least one frame, got 0")
    axes = model.canonical_axes
    usable = kp_np[..., 2] > cfg.min_confidence
    valid = usable.any(1)
    fitted = np.flatnonzero(valid)
    prior = model.pose_prior().to(dt)
    free = _free_joints(model, prior, cfg)
    shape0 = _initial_shape(model, shape, T, cfg)
    flags: list[set[str]] = [set() if v else {FLAG_NO_KEYPOINTS} for v in valid]
    noise = detection_noise_px(kp_np, usable)
    fit_cfg, prior_scale = noise_scaled_config(cfg, noise)
    temporal = 0.0 if cfg.noise_reference_px is None else cfg.temporal_factor * smoothing_strength(
        noise, cfg.noise_reference_px)
    if prior_scale > 1.0:
        for t in fitted:
            flags[t].add(FLAG_NOISY_DETECTIONS)
    params = model.default_params(T).replace(shape=shape0.expand(T, -1).clone())
    loss, reproj = np.zeros(T), np.zeros(T)
    timings = {"init": time.perf_counter() - start, "rigid": 0.0, "pose": 0.0, "temporal": 0.0}
    if fitted.size == 0:
        # Nothing to fit: bodies at rest, facing the camera, at the default depth; all finite.
        R = torch.as_tensor(np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]]) @ axes.T, dtype=dt)
        params.global_orient[:] = roma.rotmat_to_rotvec(R)
        params.transl[:, 2] = cfg.default_depth_m
    else:
        kp_fit = torch.as_tensor(np.where(usable[fitted, :, None], kp_np[fitted], 0.0), dtype=dt)
        shape_fit = shape0[fitted] if cfg.shape_mode == "per_frame" else shape0
        with _torch_threads(cfg.torch_threads):
            result = _fit_frames(model, prior, free, kp_fit, usable[fitted], K_t, dist_t, shape_fit, axes, fit_cfg,
                                 fitted, temporal)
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
                        flags=[tuple(sorted(f)) for f in flags], timings=timings, detection_noise_px=noise,
                        prior_scale=prior_scale)
