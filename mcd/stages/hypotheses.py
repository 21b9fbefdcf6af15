"""Stage 1's start hypotheses: orientations, depths and starting poses from the 2D torso, and their rigid fits.

Per frame, 4 orientations (the signs of a yaw and a pitch that 2D cannot tell) times M starting
poses (the pose prior's neutral modes); the rigid step fits orientation and translation of each
with its pose held. The root translation is optimised as (x/z, y/z, log z)
(:func:`transl_to_ray_depth`) here and in Stage 1's pose steps.

Shapes: n fitted frames, K = 25 BODY_25 keypoints, M starting poses, R = n * 4 * M hypothesis
rows, N chosen rows, P pose joints.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import roma
import torch

from mcd.body import BODY25_NAMES
from mcd.body.pose_prior import MODE_NAMES, PosePrior
from mcd.camera import undistort_pixels
from mcd.energy.reprojection import reprojection_term
from mcd.optim.lbfgs import batched_lbfgs, revert_nonfinite_rows
from mcd.stages.config import Stage1Config
from mcd.tolerances import EPS_LENGTH

_KP = {n: i for i, n in enumerate(BODY25_NAMES)}
_TORSO = [_KP[n] for n in ("neck", "right_shoulder", "left_shoulder", "mid_hip", "right_hip", "left_hip")]
_TORSO_PAIRS = [(_KP[a], _KP[b]) for a, b in (
    ("neck", "mid_hip"), ("right_shoulder", "right_hip"), ("left_shoulder", "left_hip"),
    ("right_shoulder", "left_shoulder"), ("right_hip", "left_hip"))]
_RIGID = _TORSO + [_KP[n] for n in ("nose", "right_eye", "left_eye", "right_ear", "left_ear")]
_WIDTH_PAIRS = [(_KP["right_shoulder"], _KP["left_shoulder"]), (_KP["right_hip"], _KP["left_hip"])]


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


@dataclass
class StartHypotheses:
    """Starting hypotheses of n fitted frames, 4 * M rows each (row = (f * 4 + o) * M + m).

    o = 2 * yaw + pitch: the signs of +-psi about the body's up axis (psi from the image
    shoulder/hip width, 0 when facing squarely) and of +-phi about its left axis (phi from the
    image torso length: the torso leaning toward or away from the camera); m: the starting pose,
    a neutral mode of the prior (``mcd.body.pose_prior.MODE_NAMES``).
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


def start_hypotheses(kp: np.ndarray, usable: np.ndarray, K: torch.Tensor, dist: torch.Tensor, mode_kp: np.ndarray,
                axes: np.ndarray, cfg: Stage1Config) -> StartHypotheses:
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
    return StartHypotheses(R0=torch.as_tensor(R0, dtype=dt), t0=torch.as_tensor(t0, dtype=dt), frame=frame,
                       orient=orient, mode=mode, yaw_ambiguous=np.abs(ratio) < cfg.flip_threshold,
                       pitch_ambiguous=shortening < cfg.flip_threshold, depth_fallback=fallback)


def start_poses(prior: PosePrior, num_pose_joints: int) -> torch.Tensor:
    """(M, P, 3) the prior's neutral modes as whole-body poses (``mcd.body.pose_prior.MODE_NAMES`` order)."""
    return torch.stack([prior.mode_pose(m, num_pose_joints) for m in range(len(MODE_NAMES))])


@dataclass
class RigidFits:
    """Rigid-step result of every hypothesis row.

    x: (R, 6) rotation vector (applied to the row's R0) and root variables
    (:func:`transl_to_ray_depth`); score: (R,) final energy, inf where the step diverged.
    """

    x: torch.Tensor
    score: torch.Tensor


def rigid_fits(hyp: StartHypotheses, kp: torch.Tensor, usable: np.ndarray, mode_kp: torch.Tensor,
                K: torch.Tensor, dist: torch.Tensor, cfg: Stage1Config) -> RigidFits:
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
    fit = batched_lbfgs(energy, x0, cfg.camera_iterations, cfg.lbfgs_history)
    x, bad = revert_nonfinite_rows(x0, fit.x)
    f = fit.energy
    return RigidFits(x=x, score=torch.where(torch.as_tensor(bad), torch.full_like(f, float("inf")), f))


def start_rows(hyp: StartHypotheses, fits: RigidFits, rows: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(N, 3, 3) rotations and (N, 3) translations of the chosen hypothesis rows after the rigid step."""
    return roma.rotvec_to_rotmat(fits.x[rows, :3]) @ hyp.R0[rows], ray_depth_to_transl(fits.x[rows, 3:6])
