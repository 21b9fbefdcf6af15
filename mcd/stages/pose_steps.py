"""Stage 1's pose steps: the energy of candidate rows and its annealed, batched L-BFGS.

Each candidate row is one start of a frame (a hypothesis after the rigid step). Every pose step
(``Stage1Config.anneal``) runs one L-BFGS per row at the step's prior weights, then, when the
shape is shared by the sequence, L-BFGS on that shape with the rows held. After
``Stage1Config.hypothesis_steps`` steps each frame keeps its lowest-energy row. For noisy
detections the last step runs instead on all frames at once, with a temporal term
(:func:`temporal_pass`).

Shapes: N candidate rows (b of them in one energy call), n fitted frames, K = 25 BODY_25
keypoints, F free pose joints, P pose joints, S shape size.
"""
from __future__ import annotations

import contextlib
import dataclasses
from dataclasses import dataclass

import numpy as np
import roma
import torch

from mcd.body import BodyModel
from mcd.body.pose_prior import PosePrior
from mcd.camera import project_points
from mcd.energy.priors import hyperbend_term, joint_limit_term, neutral_pull_term, shape_prior_term
from mcd.energy.reprojection import reprojection_term
from mcd.optim.lbfgs import LBFGSMemory, batched_lbfgs, revert_nonfinite_rows, shared_lbfgs
from mcd.stages.config import AnnealStep, Stage1Config
from mcd.stages.hypotheses import ray_depth_to_transl, transl_to_ray_depth
from mcd.tolerances import MIN_PROJECT_DEPTH


class CandidateEnergy:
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
        self.shared_shape: torch.Tensor | None = None  # (1, S) when the shape is shared
        self.depth_anchor: torch.Tensor | None = None  # (N,) log depths the later steps are pulled toward
        self.n_pose = 6 + 3 * len(free)

    def subset(self, rows: torch.Tensor) -> "CandidateEnergy":
        """The same problem on some of its rows (the shared shape carried over)."""
        out = CandidateEnergy(self.model, self.prior, self.free, self.kp[rows], self.K, self.dist, self.R0[rows],
                              self.cfg, self.per_frame_shape)
        out.shared_shape = self.shared_shape
        out.depth_anchor = None if self.depth_anchor is None else self.depth_anchor[rows]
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
        s = s.clamp(*self.model.shape_bounds)
        return s.expand(len(x), -1)

    def keypoints_cam(self, x, rows, pose=None, shared=None) -> torch.Tensor:
        """(b, K, 3) model keypoints in the camera frame (``pose`` overrides the rows' pose)."""
        p = self.model.default_params(len(x))
        p = p.replace(shape=self.shape(x, shared), pose=self.pose(x) if pose is None else pose)
        kp = self.model(p).keypoints
        return torch.einsum("nij,nkj->nki", self.rotation(x, rows), kp) + ray_depth_to_transl(x[:, 3:6])[:, None]

    def data_term(self, points_cam, rows) -> torch.Tensor:
        return reprojection_term(points_cam, self.kp[rows], self.K, self.dist, rho=self.cfg.rho_px)

    def energy(self, x, rows, step: AnnealStep, shared=None) -> torch.Tensor:
        """(b,) energy of rows at a step's weights (a shared shape's prior excluded)."""
        pose = self.pose(x)
        return self.energy_of(self.keypoints_cam(x, rows, pose, shared), x, rows, pose, step)

    def energy_of(self, points_cam, x, rows, pose, step: AnnealStep) -> torch.Tensor:
        """:meth:`energy` of the rows' model keypoints ``points_cam`` (b, K, 3), already evaluated."""
        e = self.data_term(points_cam, rows)
        e = e + step.pose_prior_weight * neutral_pull_term(pose, self.prior)
        e = e + self.cfg.joint_limit_weight * joint_limit_term(pose, self.prior)
        e = e + step.hyperbend_weight * hyperbend_term(pose, self.prior)
        if self.per_frame_shape:
            e = e + step.shape_prior_weight * shape_prior_term(self.shape(x), self.neutral)
        if self.depth_anchor is not None:
            e = e + self.cfg.depth_anchor_weight * (x[:, 5] - self.depth_anchor[rows]).square()
        return e

    def shared_energy(self, x, shared, step: AnnealStep) -> torch.Tensor:
        """Scalar energy of all rows as a function of the shared (1, S) shape."""
        rows = torch.arange(len(x))
        prior = shape_prior_term(self.shape(x[:1], shared), self.neutral).sum()
        # A shared shape stands for every row: weigh its prior as if each row had its own.
        return self.energy(x, rows, step, shared).sum() + len(x) * step.shape_prior_weight * prior


def _anneal(problem: CandidateEnergy, x: torch.Tensor, steps: tuple[AnnealStep, ...], cfg: Stage1Config,
            memory: LBFGSMemory | None = None) -> tuple[torch.Tensor, np.ndarray, LBFGSMemory | None]:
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
            fit = batched_lbfgs(
                lambda xr, rows: problem.energy(torch.cat([xr, fixed[rows]], 1), rows, step), x[:, :n_pose],
                step.iterations, cfg.lbfgs_history, memory)
            x_new, memory = torch.cat([fit.x, fixed], 1), fit.memory
        else:
            shared = contextlib.nullcontext() if per_frame else problem.model.fixed_shape(problem.shape(x[:1]))
            with shared:
                fit = batched_lbfgs(lambda xr, rows: problem.energy(xr, rows, step), x,
                                    step.iterations, cfg.lbfgs_history, memory)
            x_new, memory = fit.x, fit.memory
        x, bad = revert_nonfinite_rows(x, x_new)
        diverged |= bad
        if not per_frame and cfg.optimize_shape:
            shape = problem.shared_shape.clone().requires_grad_(True)
            shared_lbfgs(shape, lambda: problem.shared_energy(x, shape, step), cfg.shape_iterations,
                          cfg.lbfgs_history)
            if torch.isfinite(shape).all():
                problem.shared_shape = shape.detach()
            else:
                diverged[:] = True
    return x, diverged, memory


@dataclass
class RowFit:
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

    def take(self, i: int, other: "RowFit", j: int) -> None:
        """Replace frame i's row by row j of ``other`` (in place)."""
        for name in ("start", "R", "t", "pose", "shape", "loss", "err", "diverged"):
            getattr(self, name)[i] = getattr(other, name)[j]


def fit_rows(model: BodyModel, prior: PosePrior, free: torch.Tensor, frame: np.ndarray, kp: torch.Tensor,
             usable: np.ndarray, K: torch.Tensor, dist: torch.Tensor, R0: torch.Tensor, t0: torch.Tensor,
             pose0: torch.Tensor, shape0: torch.Tensor, cfg: Stage1Config) -> RowFit:
    """Run the pose steps on N start rows; after ``cfg.hypothesis_steps`` steps keep each frame's best row.

    kp: (N, K, 3) detections per row; usable: (N, K); R0, t0: rigid-step start; pose0: (N, P, 3);
    shape0: (N, S) per-frame shapes or (1, S) shared. Returns one row per frame, in frame order.
    """
    N = len(frame)
    per_frame = cfg.shape_mode == "per_frame"
    problem = CandidateEnergy(model, prior, free, kp, K, dist, R0, cfg, per_frame)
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
    if cfg.depth_anchor_weight > 0:
        problem.depth_anchor = x[:, 5].detach().clone()
    x, bad, _ = _anneal(problem, x, cfg.anneal[k:], cfg, memory.rows(torch.as_tensor(keep)))
    rows = torch.arange(len(frame))
    with torch.no_grad():
        loss = problem.energy(x, rows, cfg.anneal[-1]).numpy().astype(np.float64)
        pose = problem.pose(x)
        uv = project_points(problem.keypoints_cam(x, rows, pose), K, dist)
        err = (uv - problem.kp[..., :2]).norm(dim=-1).numpy()
    use = usable[keep]
    err = (err * use).sum(1) / np.maximum(use.sum(1), 1)
    return RowFit(start=keep, R=problem.rotation(x, rows).detach(), t=ray_depth_to_transl(x[:, 3:6]).detach(),
                   pose=pose, shape=problem.shape(x).detach(), loss=loss, err=err, diverged=diverged | bad)


def consecutive_triples(frame: np.ndarray) -> np.ndarray:
    """Indices i of the rows (i, i + 1, i + 2) whose frame indices (n,) are three consecutive frames."""
    frame = np.asarray(frame)
    return np.flatnonzero((frame[2:] - frame[1:-1] == 1) & (frame[1:-1] - frame[:-2] == 1))


def temporal_pass(model: BodyModel, prior: PosePrior, free: torch.Tensor, frame: np.ndarray, kp: torch.Tensor,
                  usable: np.ndarray, K: torch.Tensor, dist: torch.Tensor, rows: RowFit, cfg: Stage1Config,
                  strength: float) -> RowFit:
    """The last pose step (``cfg.anneal[-1]``) run on all frames at once, with a temporal term.

    The term is ``strength`` times, per keypoint and triple of consecutive frames, the squared second
    difference of the model keypoints in the camera frame, measured in px at the middle frame's
    depth (f / z): a Whittaker smoother of the bodies rather than of the detections
    (:func:`mcd.stages.keypoints.smoothing_strength`), in E_J's px^2. The frames start where ``rows``
    (fitted up to the step before, with the shape shared) left them, are anchored to that depth and
    keep the shape (held). frame: (n,) frame index of each row (in order); kp: (n, K, 3); usable:
    (n, K). Where the joint L-BFGS goes non-finite or does not lower the energy, the last step runs
    per frame instead (as without the term), so every frame ends with it. One L-BFGS over all
    frames with the step's iterations: on long sequences it ends less converged than per frame.
    """
    if cfg.shape_mode == "per_frame":
        raise ValueError("temporal_pass: expected the shared shape mode, got per-frame shapes")
    n = len(frame)
    mid = torch.as_tensor(consecutive_triples(frame) + 1, dtype=torch.long)
    problem = CandidateEnergy(model, prior, free, kp, K, dist, rows.R, cfg, per_frame_shape=False)
    problem.shared_shape = rows.shape[:1]
    root = transl_to_ray_depth(rows.t)
    if cfg.depth_anchor_weight > 0:
        problem.depth_anchor = root[:, 2].clone()
    step, every = cfg.anneal[-1], torch.arange(n)
    focal = float(K[0, 0])

    def energy(x: torch.Tensor) -> torch.Tensor:
        pose = problem.pose(x)
        P = problem.keypoints_cam(x, every, pose)
        e = problem.energy_of(P, x, every, pose, step).sum()
        if len(mid):
            d2 = P[mid + 1] - 2.0 * P[mid] + P[mid - 1]
            scale = focal / P[mid, :, 2].detach().mean(1).clamp_min(MIN_PROJECT_DEPTH)
            e = e + strength * (d2.square().sum((1, 2)) * scale.square()).sum()
        return e

    x0 = problem.pack(torch.zeros(n, 3, dtype=rows.t.dtype), root, rows.pose[:, free])
    x = x0.clone().requires_grad_(True)
    diverged = rows.diverged
    with model.fixed_shape(rows.shape[:1]):
        with torch.no_grad():
            before = float(energy(x0))
        shared_lbfgs(x, lambda: energy(x), step.iterations, cfg.lbfgs_history)
        with torch.no_grad():
            after = float(energy(x)) if torch.isfinite(x).all() else float("inf")
    if after < before:
        x = x.detach()
    else:  # the last step per frame, the shape held
        x, bad, _ = _anneal(problem, x0, (step,), dataclasses.replace(cfg, optimize_shape=False))
        diverged = diverged | bad
    with torch.no_grad():
        pose = problem.pose(x)
        loss = problem.energy(x, every, step).numpy().astype(np.float64)
        uv = project_points(problem.keypoints_cam(x, every, pose), K, dist)
        err = (uv - kp[..., :2]).norm(dim=-1).numpy()
    err = (err * usable).sum(1) / np.maximum(usable.sum(1), 1)
    return RowFit(start=rows.start, R=problem.rotation(x, every).detach(), t=ray_depth_to_transl(x[:, 3:6]).detach(),
                  pose=pose.detach(), shape=rows.shape, loss=loss, err=err, diverged=diverged)


def _best_per_frame(frame: np.ndarray, loss: np.ndarray) -> np.ndarray:
    """Per frame (in frame order) the index of its lowest-loss row; ties keep the earlier row."""
    order = np.lexsort((np.arange(len(frame)), loss, frame))
    first = np.ones(len(order), dtype=bool)
    first[1:] = frame[order][1:] != frame[order][:-1]
    return order[first]
