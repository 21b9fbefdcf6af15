"""Ground truth of a body moving on soft furniture: MuJoCo flex simulation, frame by frame.

``simulate_sequence(scene_build, body_model, motion, config, seed) -> GroundTruth``, the
settings in :class:`synth.physics.config.SimConfig`:

1. The motion (anchor frame) is mapped to the world through the scene's support surface
   and checked against the scene (inside the room, not inside rigid furniture).
2. The scene's MJCF (``synth.physics.mjcf``: soft parts as 3D flexes, discrete
   integrator) receives the body: one rigid body with a vertical slide joint, carrying
   the sphere proxy of ``synth.physics.proxies`` and the mass of the body's volume.
3. Per frame the proxy spheres move in place to the frame's pose (no recompilation) and
   the support settles under gravity until quasi-static equilibrium
   (``synth.physics.settle``); the state carries over to the next frame (the body is
   raised first where the carried-over offset would start the new pose below the floor).
4. Per frame the deformed scene is read in rest-mesh order, the body is lifted or lowered
   by the settled slide offset, contacts and penetration are measured on the
   full-resolution body, and a certificate is issued (``synth.physics.certificate``).

Shapes: T frames, V body vertices, N scene vertices, J joints, P proxy spheres.
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass, replace

import mujoco
import numpy as np
import torch

from mcd.body import BodyModel
from mcd.io.structures import BodyParamsNP, GroundTruth
from synth.motion import Motion, MotionAnchor, anchor_frame, make_motion
from synth.physics.certificate import (
    Certificate, SimulationError, balance, certify, penetration, scene_contact_mask,
)
from synth.physics.config import SimConfig
from synth.physics.convergence import discretisation_record
from synth.physics.mjcf import BODY_CONAFFINITY, BODY_CONTYPE, compile_scene, scene_to_mjcf, soft_surface_positions
from synth.physics.proxies import ProxyBuilder, mesh_centroid, proxy_mjcf
from synth.physics.settle import BodyHandle, settle_frame
from synth.scenes.build import SceneBuild

__all__ = ["BodySimulation", "FrameResult", "simulate_sequence", "check_motion_in_scene"]

_FAILURE_MODES = ("raise", "record")
#: A resting foot presses into the floor by about a millimetre of contact softness: no lift for that.
_FLOOR_SLACK = 0.002


@dataclass
class FrameResult:
    """One simulated frame. offset: settled slide offset (m). scene_vertices: (N, 3).
    body_vertices: (V, 3) settled. body_signed_distance: (V,) to the deformed scene (m,
    negative inside). certificate; contact_force: summed normal force magnitude (N)."""

    offset: float
    scene_vertices: np.ndarray
    body_vertices: np.ndarray
    body_signed_distance: np.ndarray
    certificate: Certificate
    contact_force: float


def _posed(model: BodyModel, shape: np.ndarray, pose: np.ndarray, global_orient: np.ndarray, transl: np.ndarray):
    """(vertices (T, V, 3), joints (T, J, 3)) of the imposed poses, float64."""
    T = len(pose)
    p = model.default_params(T)
    dt = p.pose.dtype
    p.shape = torch.as_tensor(np.broadcast_to(shape, (T, len(shape))).copy(), dtype=dt)
    p.pose = torch.as_tensor(pose, dtype=dt)
    p.global_orient = torch.as_tensor(global_orient, dtype=dt)
    p.transl = torch.as_tensor(transl, dtype=dt)
    with torch.no_grad():
        out = model(p)
    return out.vertices.double().numpy(), out.joints.double().numpy()


def check_motion_in_scene(scene_build: SceneBuild, vertices: np.ndarray, max_rigid_penetration: float,
                          sample: np.ndarray | None = None) -> None:
    """Raise ValueError when the imposed body leaves the room's floor or sits inside a rigid
    part (furniture frame, wall, occluder, the floor itself) deeper than
    ``max_rigid_penetration`` (m). vertices: (T, V, 3) world; sample: vertex ids to test
    against rigid parts (default all)."""
    mesh = scene_build.mesh
    floor = [p for p in scene_build.rigid_parts if p.label == "floor"]
    if floor:
        fv = mesh.vertices[floor[0].vertex_index]
        lo, hi = fv[:, :2].min(axis=0), fv[:, :2].max(axis=0)
        out = np.any((vertices[..., :2] < lo) | (vertices[..., :2] > hi), axis=-1)
        if out.any():
            t = int(np.flatnonzero(out.any(axis=1))[0])
            raise ValueError(f"motion: the body leaves the room's floor "
                             f"[{lo.round(2).tolist()}, {hi.round(2).tolist()}] "
                             f"at frame {t} (body x/y range {vertices[t, :, :2].min(0).round(2).tolist()} .. "
                             f"{vertices[t, :, :2].max(0).round(2).tolist()}): the motion does not fit the scene")
    ids = np.arange(vertices.shape[1]) if sample is None else np.asarray(sample)
    for part in scene_build.rigid_parts:
        keep = np.isin(mesh.faces[:, 0], part.vertex_index)
        for t in range(len(vertices)):
            pen = penetration(mesh.vertices, mesh.faces[keep], mesh.part_ids, vertices[t, ids])
            if pen.max > max_rigid_penetration:
                raise ValueError(
                    f"motion: at frame {t} the body sinks {pen.max * 100:.1f} cm into the rigid part "
                    f"{part.name!r} (allowed {max_rigid_penetration * 100:.1f} cm): the body is placed inside "
                    "the scene, not on the furniture (move the furniture or pick another support/motion)")


class BodySimulation:
    """The scene with one person in it, simulated frame by frame (keeps the MuJoCo state).

    scene_build: the scene. proxies: the person's :class:`ProxyBuilder`. config: settings.
    on_failure: "raise" a SimulationError at the first uncertified frame, or "record" it in
    the certificates. Call :meth:`step` with each frame's imposed body vertices (V, 3), in order.
    """

    def __init__(self, scene_build: SceneBuild, proxies: ProxyBuilder, first_vertices: np.ndarray,
                 config: SimConfig, on_failure: str = "raise"):
        self.scene_build = scene_build
        self.proxies = proxies
        self.config = config
        self.on_failure = on_failure
        first = proxies.proxy(first_vertices)
        body = proxy_mjcf(first, proxies.mass_properties, config.body_damping, BODY_CONTYPE, BODY_CONAFFINITY,
                          friction=config.mjcf.friction)
        self.xml = scene_to_mjcf(scene_build, config.mjcf, body_xml=body.body_xml)
        self.model, self.data = compile_scene(self.xml)
        self.body = BodyHandle.from_model(self.model, body.body_name, body.joint_name)
        self.body_faces = proxies.faces
        self.rest_vertices = scene_build.mesh.vertices
        self._soft = scene_build.mesh.deformable
        self._proxy = first
        floor = [p for p in scene_build.rigid_parts if p.label == "floor"]
        self._floor_top = float(scene_build.mesh.vertices[floor[0].vertex_index, 2].max()) if floor else None
        self.frames_done = 0
        self.total_steps = 0

    def _keep_above_floor(self, proxy) -> None:
        """Raise the slide offset carried over from the last frame so that no proxy sphere of
        the new pose (``proxy``, at offset 0) starts below the floor.

        After a deep sink (15-20 cm into a beanbag) the carried-over offset puts the feet of
        a person standing up through the floor box, whose contacts then push them out through
        its bottom and the body falls (standard preset seq0009, get_up: p99 penetration
        36-49 mm from the standing frames on in three of its four attempts; 30/30 certified
        with the lift).
        """
        if self._floor_top is None:
            return
        lowest = self._floor_top - float(np.min(proxy.centers[:, 2] - proxy.radii))
        adr = self.body.qpos_adr
        if self.data.qpos[adr] < lowest - _FLOOR_SLACK:
            self.data.qpos[adr] = lowest
            self.data.qvel[self.body.dof_adr] = 0.0
            mujoco.mj_forward(self.model, self.data)

    def step(self, vertices: np.ndarray) -> FrameResult:
        """Impose the pose with body vertices (V, 3) (world, before settling) and settle."""
        cfg = self.config
        t = self.frames_done
        target = self.proxies.proxy(vertices)
        self._keep_above_floor(target)
        settle = cfg.settle if t else replace(cfg.settle, max_steps=cfg.settle.first_max_steps)
        res = settle_frame(self.model, self.data, self.body, self._proxy.centers, target.centers, settle, frame=t,
                           radii=(self._proxy.radii, target.radii))
        self._proxy = target
        self.total_steps += res.steps
        scene_v = soft_surface_positions(self.model, self.data, self.scene_build)
        body_v = vertices + np.array([0.0, 0.0, res.offset])
        mesh = self.scene_build.mesh
        pen = penetration(scene_v, mesh.faces, mesh.part_ids, body_v)
        sink = float(np.max(self.rest_vertices[self._soft, 2] - scene_v[self._soft, 2])) if self._soft.any() else 0.0
        bal = balance(res.forces, mesh_centroid(body_v, self.body_faces), self.body.weight)
        cert = certify(res.forces, self.body.weight, res.max_vertex_speed, res.body_speed, res.warnings,
                       res.steps, res.converged, sink, pen, bal)
        self.frames_done += 1
        if not cert.passed and self.on_failure == "raise":
            raise SimulationError("; ".join(cert.failures), t, cert)
        return FrameResult(offset=res.offset, scene_vertices=scene_v, body_vertices=body_v,
                           body_signed_distance=pen.signed_distance, certificate=cert,
                           contact_force=res.forces.normal_magnitude)


def _check_inputs(scene_build, body_model, motion, config, seed, on_failure):
    if not isinstance(scene_build, SceneBuild):
        raise TypeError(f"scene_build: expected a synth.scenes.SceneBuild, got {type(scene_build).__name__}")
    if not isinstance(body_model, BodyModel):
        raise TypeError(f"body_model: expected a mcd.body.BodyModel, got {type(body_model).__name__}")
    if not isinstance(motion, (Motion, str)):
        raise TypeError(f"motion: expected a synth.motion.Motion or a motion name, got {type(motion).__name__}")
    if not isinstance(config, SimConfig):
        raise TypeError(f"config: expected a SimConfig, got {type(config).__name__}")
    if not isinstance(seed, (int, np.integer)):
        raise TypeError(f"seed: expected an int, got {type(seed).__name__}")
    if on_failure not in _FAILURE_MODES:
        raise ValueError(f"on_failure: expected one of {_FAILURE_MODES}, got {on_failure!r}")


def simulate_sequence(scene_build: SceneBuild, body_model: BodyModel, motion: Motion | str,
                      config: SimConfig | None = None, seed: int = 0, support: str | None = None,
                      on_failure: str = "raise") -> GroundTruth:
    """Simulate a motion on a scene and return its exact ground truth.

    scene_build: ``synth.scenes.build_scene(recipe)``. body_model: the body model whose
    vertices the ground truth holds (full-resolution Anny by default). motion: a
    :class:`synth.motion.Motion`, or a motion name generated here with ``seed``.
    seed: also picks where the proxy sampling starts; same inputs + seed -> same output.
    support: scene support surface the motion is anchored to (None: the motion's own).
    on_failure: "raise" a SimulationError at the first uncertified frame, or "record" it in
    the certificates.

    Returns GroundTruth with body (settled params; transl includes the settled height),
    joints (T, J, 3), vertices (T, V, 3), scene_vertices (T, N, 3) in rest-mesh order,
    body_contact (T, V), scene_contact (T, N), contact_forces (T,) (summed normal force
    magnitude on the body, N), certificates (per-frame dicts, see
    :class:`~synth.physics.certificate.Certificate`) and sim_meta.
    Raises ValueError on inputs that do not fit together (unknown support, a body outside
    the room or inside rigid furniture) and SimulationError on a numerical failure or,
    with ``on_failure="raise"``, an uncertified frame.
    """
    config = SimConfig() if config is None else config
    _check_inputs(scene_build, body_model, motion, config, seed, on_failure)
    support = support or (motion.support if isinstance(motion, Motion) else None)
    if isinstance(motion, str):
        default_support = "lying" if motion == "lie_down" else "seat"
        support = support or default_support
        if support not in scene_build.supports:
            raise ValueError(f"support: expected one of {sorted(scene_build.supports)}, got {support!r}")
        motion = make_motion(motion, body_model, MotionAnchor.from_scene(scene_build, support), seed=int(seed))
    if support not in scene_build.supports:
        raise ValueError(f"support: expected one of {sorted(scene_build.supports)}, got {support!r}")
    if motion.shape.shape != (body_model.shape_dim,) or motion.pose.shape[1:] != (len(body_model.pose_joint_names), 3):
        raise ValueError(f"motion: shape {motion.shape.shape} / pose {motion.pose.shape} do not fit body model "
                         f"{body_model.name} ({body_model.shape_dim} shape values, "
                         f"{len(body_model.pose_joint_names)} joints)")
    for name in ("pose", "global_orient", "transl"):
        if not np.isfinite(getattr(motion, name)).all():
            raise ValueError(f"motion.{name}: contains non-finite values")

    t_start = time.perf_counter()
    R, origin = anchor_frame(scene_build.supports[support])
    go, transl = motion.to_world(R, origin)
    vertices, joints = _posed(body_model, motion.shape, motion.pose, go, transl)
    proxies = ProxyBuilder(body_model, motion.shape, n_spheres=config.n_spheres, seed=int(seed),
                           subdivisions=config.proxy_subdivisions)
    check_motion_in_scene(scene_build, vertices, config.max_rigid_penetration, sample=proxies.body_vertex_ids)

    sim = BodySimulation(scene_build, proxies, vertices[0], config, on_failure)
    T, N = motion.num_frames, len(scene_build.mesh.vertices)
    offsets = np.zeros(T)
    scene_vertices = np.zeros((T, N, 3))
    body_contact = np.zeros((T, vertices.shape[1]), dtype=bool)
    scene_contact = np.zeros((T, N), dtype=bool)
    forces = np.zeros(T)
    certificates = []
    t_sim = 0.0
    for t in range(T):
        t0 = time.perf_counter()
        fr = sim.step(vertices[t])
        t_sim += time.perf_counter() - t0
        offsets[t] = fr.offset
        scene_vertices[t] = fr.scene_vertices
        body_contact[t] = fr.body_signed_distance <= config.contact_distance
        scene_contact[t] = scene_contact_mask(fr.scene_vertices, fr.body_vertices, sim.body_faces,
                                              config.contact_distance)
        forces[t] = fr.contact_force
        certificates.append(fr.certificate.to_dict())
    lift = np.stack([np.zeros(T), np.zeros(T), offsets], axis=1)
    wall = time.perf_counter() - t_start
    materials = {p.name: asdict(p.material) for p in scene_build.soft_parts}
    o = config.mjcf
    sim_meta = dict(
        engine=f"mujoco {mujoco.__version__}", integrator="discrete", timestep=o.timestep, solver=o.solver,
        dof=o.dof, mjcf=asdict(o), materials=materials,
        furniture_type=scene_build.furniture_type, support=support, motion=motion.name, motion_meta=motion.meta,
        fps=motion.fps, seed=int(seed), body_mass=proxies.mass, body_weight=sim.body.weight,
        n_spheres=len(proxies.vertex_ids), proxy_subdivisions=proxies.subdivisions, body_damping=config.body_damping,
        flex_damping=o.flex_damping,
        settle=asdict(config.settle),
        settle_offsets=offsets.tolist(), total_steps=sim.total_steps, wall_time=wall, sim_time=t_sim,
        frames_per_second=T / max(t_sim, 1e-12), steps_per_second=sim.total_steps / max(t_sim, 1e-12),
        n_dof=int(sim.model.nv), all_certified=all(c["passed"] for c in certificates),
        discretisation=discretisation_record(scene_build, config),
    )
    return GroundTruth(
        body=BodyParamsNP(model=body_model.name, model_version=body_model.version,
                          shape=np.broadcast_to(motion.shape, (T, len(motion.shape))).copy(),
                          pose=motion.pose.copy(), global_orient=go, transl=transl + lift),
        joints=joints + lift[:, None], vertices=vertices + lift[:, None], scene_vertices=scene_vertices,
        body_contact=body_contact, scene_contact=scene_contact, contact_forces=forces,
        certificates=certificates, sim_meta=sim_meta)
