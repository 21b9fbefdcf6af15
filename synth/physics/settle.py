"""Quasi-static settling of one frame: apply the frame's pose, then step until equilibrium.

The body is one rigid body whose only degree of freedom is a vertical slide joint (a free
body keeps rolling on a cushion); its articulated pose is imposed by
moving its proxy spheres in place (``model.geom_pos``), spread over a few ramp steps so
the cushion is pushed rather than struck. Gravity then settles the support: the loop
stops once the contact forces carry the weight and nothing moves. The state carries over
to the next frame (warm start).

Shapes: P proxy spheres.
"""
from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from synth.physics.certificate import ContactForces, SimulationError, body_contact_forces, warning_numbers
from synth.physics.config import SettleConfig

__all__ = ["BodyHandle", "SettleResult", "settle_frame"]


@dataclass
class BodyHandle:
    """Where the simulated body lives in a compiled model.

    body_id; qpos_adr, dof_adr: its slide joint's addresses; geoms: contiguous range of its
    proxy sphere geom ids; weight: m g (N). levels: the body's bounding-volume nodes by
    depth, deepest first, each as (leaf nodes, their geoms, inner nodes, their children).
    """

    body_id: int
    qpos_adr: int
    dof_adr: int
    geoms: range
    weight: float
    levels: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]

    @staticmethod
    def from_model(model: mujoco.MjModel, body_name: str, joint_name: str) -> "BodyHandle":
        """Look the body up by name and make its sphere geoms movable in place.

        Geoms compiled at the body origin are flagged to share the body frame and would
        ignore ``geom_pos``: the flag is cleared. The body's static bounding-volume tree
        (midphase) is refitted whenever the spheres move (:meth:`set_spheres`).
        """
        bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, body_name)
        jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, joint_name)
        if bid < 0 or jid < 0:
            raise ValueError(f"model has no body {body_name!r} with joint {joint_name!r}")
        geoms = np.flatnonzero(model.geom_bodyid == bid)
        if len(geoms) == 0 or np.any(np.diff(geoms) != 1):
            raise ValueError(f"body {body_name!r}: expected a contiguous, non-empty range of geoms")
        if np.any(model.geom_type[geoms] != mujoco.mjtGeom.mjGEOM_SPHERE):
            raise ValueError(f"body {body_name!r}: expected sphere geoms only (their bounds do not depend on rotation)")
        if np.any(model.body_ipos[bid] != 0) or np.any(model.body_iquat[bid] != [1, 0, 0, 0]):
            raise ValueError(f"body {body_name!r}: expected its inertial frame at the body frame")
        model.geom_sameframe[geoms] = mujoco.mjtSameFrame.mjSAMEFRAME_NONE
        adr, num = int(model.body_bvhadr[bid]), int(model.body_bvhnum[bid])
        nodes = np.arange(adr, adr + num)
        depth = model.bvh_depth[nodes]
        levels = []
        for d in range(int(depth.max()), -1, -1):
            level = nodes[depth == d]
            ids = model.bvh_nodeid[level]
            inner = level[ids < 0]
            levels.append((level[ids >= 0], ids[ids >= 0], inner, adr + model.bvh_child[inner]))
        weight = float(model.body_subtreemass[bid] * -model.opt.gravity[2])
        return BodyHandle(bid, int(model.jnt_qposadr[jid]), int(model.jnt_dofadr[jid]),
                          range(int(geoms[0]), int(geoms[-1]) + 1), weight, levels)

    def set_spheres(self, model: mujoco.MjModel, centers: np.ndarray, radii: np.ndarray | None = None) -> None:
        """Move the proxy spheres to centers (P, 3) in the body frame (= world at qpos 0), resize
        them to radii (P,) if given, and refit the body's bounding boxes (leaves: the spheres;
        inner: their union)."""
        model.geom_pos[self.geoms.start:self.geoms.stop] = centers
        if radii is not None:
            g = slice(self.geoms.start, self.geoms.stop)
            model.geom_size[g, 0] = radii
            model.geom_rbound[g] = radii
            model.geom_aabb[g, 3:] = np.asarray(radii)[:, None]
        box = model.bvh_aabb
        for leaves, geoms, inner, children in self.levels:
            box[leaves, :3] = model.geom_pos[geoms]
            box[leaves, 3:] = model.geom_rbound[geoms, None]
            if len(inner):
                a, b = box[children[:, 0]], box[children[:, 1]]
                lo = np.minimum(a[:, :3] - a[:, 3:], b[:, :3] - b[:, 3:])
                hi = np.maximum(a[:, :3] + a[:, 3:], b[:, :3] + b[:, 3:])
                box[inner, :3] = (lo + hi) / 2
                box[inner, 3:] = (hi - lo) / 2


@dataclass
class SettleResult:
    """Outcome of one frame's settling. steps: simulation steps taken. converged: the
    criteria held for ``stable_checks`` checks. forces: contact forces at the end.
    max_vertex_speed, body_speed: m/s at the last check. warnings: {name: count} raised
    during the frame. offset: the slide joint's position (m, body height change)."""

    steps: int
    converged: bool
    forces: ContactForces
    max_vertex_speed: float
    body_speed: float
    warnings: dict[str, int]
    offset: float


_BAD_STATE = ("mjWARN_BADQPOS", "mjWARN_BADQVEL", "mjWARN_BADQACC")


def _check_health(data: mujoco.MjData, raised: dict[str, int], frame: int | None) -> None:
    """Raise SimulationError on a non-finite state or any MuJoCo warning raised this frame.

    On a bad state MuJoCo warns and silently resets the data: that is divergence too.
    """
    bad = [k for k in _BAD_STATE if raised.get(k)]
    if bad or not (np.isfinite(data.qpos).all() and np.isfinite(data.qvel).all()):
        raise SimulationError(f"the simulation diverged (non-finite or huge state; MuJoCo warnings {bad})", frame)
    other = {k: v for k, v in raised.items() if v}
    if other:
        raise SimulationError(f"MuJoCo warnings {other}", frame)


def _step(model: mujoco.MjModel, data: mujoco.MjData, frame: int | None) -> None:
    try:
        mujoco.mj_step(model, data)
    except mujoco.FatalError as err:  # e.g. the constraint arena overflowed: the frame cannot be simulated
        raise SimulationError(f"MuJoCo stopped: {str(err).splitlines()[0]}", frame) from None


def settle_frame(model: mujoco.MjModel, data: mujoco.MjData, body: BodyHandle, start, target,
                 config: SettleConfig = SettleConfig(), frame: int | None = None,
                 radii: tuple[np.ndarray, np.ndarray] | None = None) -> SettleResult:
    """Blend the proxy spheres from ``start`` (P, 3) to ``target`` (P, 3) (and their radii from
    ``radii[0]`` to ``radii[1]``, (P,) each, if given), then step until quasi-static equilibrium
    or ``config.max_steps``.

    The spheres sit at the imposed pose, so the slide joint's position is the body's
    settled height change; below ``-config.max_drop`` the body is unsupported. frame: the
    frame index, for error messages. Raises SimulationError on divergence, MuJoCo
    warnings or an unsupported body; returns converged=False when the step budget runs
    out (the caller decides).
    """
    start = np.asarray(start, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    warn0 = warning_numbers(data)
    names = [mujoco.mjtWarning(i).name for i in range(len(warn0))]

    def raised() -> dict[str, int]:
        return dict(zip(names, (warning_numbers(data) - warn0).tolist()))

    r0, r1 = (None, None) if radii is None else (np.asarray(radii[0], float), np.asarray(radii[1], float))
    steps = 0
    for k in range(1, config.ramp_steps + 1):
        w = k / config.ramp_steps
        body.set_spheres(model, start + (target - start) * w, None if r0 is None else r0 + (r1 - r0) * w)
        _step(model, data, frame)
        steps += 1
    body.set_spheres(model, target, r1)
    _check_health(data, raised(), frame)

    dt = config.check_every * model.opt.timestep
    prev = data.flexvert_xpos.copy()
    stable, converged = 0, False
    speed = body_speed = np.inf
    while steps < config.max_steps:
        for _ in range(config.check_every):
            _step(model, data, frame)
        steps += config.check_every
        _check_health(data, raised(), frame)
        offset = float(data.qpos[body.qpos_adr])
        if offset < -config.max_drop:
            raise SimulationError(f"the body fell {-offset:.2f} m below its imposed height: "
                                  "nothing in the scene supports it (is it placed over the furniture?)", frame)
        xpos = data.flexvert_xpos
        speed = float(np.max(np.linalg.norm(xpos - prev, axis=1)) / dt) if len(xpos) else 0.0
        prev = xpos.copy()
        body_speed = abs(float(data.qvel[body.dof_adr]))
        if steps < config.min_steps:
            continue
        forces = body_contact_forces(model, data, body.geoms)
        ok = (abs(forces.normal[2] / body.weight - 1.0) <= config.force_tol
              and max(speed, body_speed) <= config.speed_tol)
        stable = stable + 1 if ok else 0
        if stable >= config.stable_checks:
            converged = True
            break
    mujoco.mj_forward(model, data)
    return SettleResult(steps=steps, converged=converged, forces=body_contact_forces(model, data, body.geoms),
                        max_vertex_speed=speed, body_speed=body_speed, warnings=raised(),
                        offset=float(data.qpos[body.qpos_adr]))
