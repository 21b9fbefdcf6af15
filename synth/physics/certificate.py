"""Per-frame checks of a settled simulation: force balance, stillness, warnings, and the
geometric consistency of the ground truth (contacts and penetration).

A frame is certified when (i) the summed contact normal force on the body balances its
weight within ``SIM_FORCE_RATIO_TOL``, (ii) no flex vertex and not the body moves faster
than ``SIM_MAX_SPEED``, (iii) MuJoCo raised no warning while simulating the frame, and
(iv) the full-resolution body penetrates the deformed scene by at most
``SIM_PENETRATION_P99`` at the 99th percentile of its penetrating vertices.

Shapes: V body vertices, N scene vertices, F faces, C contacts.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

import mujoco
import numpy as np
import open3d as o3d

from mcd.geometry import InsideIndex
from mcd.tolerances import (
    CONTACT_DISTANCE,
    SIM_BALANCE_HORIZONTAL_FORCE,
    SIM_BALANCE_TORQUE_ARM,
    SIM_FORCE_RATIO_TOL,
    SIM_MAX_SPEED,
    SIM_PENETRATION_P99,
)

__all__ = [
    "SimulationError",
    "ContactForces",
    "Penetration",
    "Certificate",
    "body_contact_forces",
    "warning_numbers",
    "penetration",
    "scene_contact_mask",
    "certify",
    "Balance",
    "balance",
]


class SimulationError(RuntimeError):
    """The simulation failed numerically or did not reach equilibrium.

    frame: the frame index (None before the first frame). reason: what failed.
    certificate: the failing frame's :class:`Certificate` when there is one.
    """

    def __init__(self, reason: str, frame: int | None = None, certificate: "Certificate | None" = None):
        self.reason = reason
        self.frame = frame
        self.certificate = certificate
        where = "" if frame is None else f"frame {frame}: "
        super().__init__(f"{where}{reason}")


@dataclass
class ContactForces:
    """Contact forces on the body (world frame, N).

    normal: (3,) sum of the normal force vectors. total: (3,) normal plus friction.
    normal_magnitude: sum of the normal force magnitudes. n_contacts: contacts on the body.
    by_target: {scene flex / geom name: normal magnitude} of what the body rests on.
    """

    normal: np.ndarray
    total: np.ndarray
    normal_magnitude: float
    n_contacts: int
    by_target: dict[str, float] = field(default_factory=dict)
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    forces: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    """points: (C, 3) contact positions; forces: (C, 3) total force of each on the body."""


def body_contact_forces(model: mujoco.MjModel, data: mujoco.MjData, body_geoms: range) -> ContactForces:
    """Forces the scene exerts on the body geoms ``body_geoms`` (a contiguous id range).

    The contact normal points from geom[0] to geom[1]; the force MuJoCo reports pushes
    geom[1] along it, so a body geom in slot 0 receives the opposite force.
    """
    normal, total = np.zeros(3), np.zeros(3)
    magnitude, n = 0.0, 0
    by_target: dict[str, float] = {}
    points, forces = [], []
    f6 = np.zeros(6)
    lo, hi = body_geoms.start, body_geoms.stop
    for i in range(data.ncon):
        c = data.contact[i]
        g0, g1 = int(c.geom[0]), int(c.geom[1])
        in0, in1 = lo <= g0 < hi, lo <= g1 < hi
        if in0 == in1 or c.efc_address < 0:
            continue
        mujoco.mj_contactForce(model, data, i, f6)
        frame = c.frame.reshape(3, 3)
        sign = 1.0 if in1 else -1.0
        fn = sign * f6[0] * frame[0]
        ft = fn + sign * (f6[1] * frame[1] + f6[2] * frame[2])
        normal += fn
        total += ft
        points.append(c.pos.copy())
        forces.append(ft)
        magnitude += abs(f6[0])
        n += 1
        other = 0 if in1 else 1
        if c.geom[other] >= 0:
            name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, int(c.geom[other]))
        else:
            name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_FLEX, int(c.flex[other]))
        by_target[name] = by_target.get(name, 0.0) + abs(f6[0])
    return ContactForces(normal=normal, total=total, normal_magnitude=magnitude, n_contacts=n, by_target=by_target,
                         points=np.reshape(points, (-1, 3)), forces=np.reshape(forces, (-1, 3)))


@dataclass
class Balance:
    """Would the body stay put without its slide joint? (The joint holds whatever horizontal
    force and torque the contacts leave unbalanced.)

    com: (3,) centre of mass of the posed body. support_margin: signed horizontal distance (m)
    from the centre of mass to the edge of the support polygon (the convex hull of the contact
    points seen from above; positive inside); minus the distance to the nearest contact point
    when the contacts span no polygon (one point, or a line); None without contacts.
    torque_arm: |horizontal contact torque about the centre of mass| / weight (m), the distance
    the weight would have to move to cancel it. horizontal_force_ratio: |horizontal contact
    force| / weight.
    """

    com: np.ndarray
    support_margin: float | None
    torque_arm: float
    horizontal_force_ratio: float

    @property
    def balanced(self) -> bool:
        return (self.support_margin is not None and self.support_margin >= 0.0
                and self.torque_arm <= SIM_BALANCE_TORQUE_ARM
                and self.horizontal_force_ratio <= SIM_BALANCE_HORIZONTAL_FORCE)


def balance(forces: ContactForces, com, weight: float) -> Balance:
    """:class:`Balance` of a body of ``weight`` (N) and centre of mass ``com`` (3,) under ``forces``."""
    from scipy.spatial import ConvexHull, QhullError

    com = np.asarray(com, dtype=np.float64)
    if com.shape != (3,) or not weight > 0:
        raise ValueError(f"com, weight: expected a (3,) point and a weight > 0 N, got {com.shape} and {weight!r}")
    torque = np.cross(forces.points - com, forces.forces).sum(axis=0) if forces.n_contacts else np.zeros(3)
    xy = forces.points[:, :2]
    hull = None
    if len(xy) >= 3:
        try:
            hull = ConvexHull(xy)
        except QhullError:  # collinear contacts: no polygon
            hull = None
    if hull is not None:
        # Facet rows (n, d) with n outward unit normals: inside where n.x + d <= 0.
        margin = float(-np.max(hull.equations[:, :2] @ com[:2] + hull.equations[:, 2]))
    else:
        margin = float(-np.min(np.linalg.norm(xy - com[:2], axis=1))) if len(xy) else None
    return Balance(com=com, support_margin=margin, torque_arm=float(np.linalg.norm(torque[:2]) / weight),
                   horizontal_force_ratio=float(np.linalg.norm(forces.total[:2]) / weight))


def warning_numbers(data: mujoco.MjData) -> np.ndarray:
    """(mjNWARNING,) MuJoCo's cumulative warning counters."""
    return np.array([data.warning[i].number for i in range(len(data.warning))], dtype=np.int64)


@dataclass
class Penetration:
    """How the body sits in the scene. signed_distance: (V,) of the body vertices to the
    scene (negative inside a part). depth: (V,) max(0, -signed_distance). p99, max: of the
    depth over penetrating vertices (0 when none). n_penetrating: count."""

    signed_distance: np.ndarray
    depth: np.ndarray
    p99: float
    max: float
    n_penetrating: int


def penetration(scene_vertices, faces, part_ids, body_vertices, reach: float = 0.05) -> Penetration:
    """Signed distance of body vertices (V, 3) to a scene of closed parts.

    scene_vertices: (N, 3) (deformed); faces: (F, 3); part_ids: (N,) one closed surface each.
    Only parts whose bounding box, grown by ``reach``, meets the body are built and
    queried; the other vertices get +inf (farther than ``reach`` from every part).
    """
    sv = np.asarray(scene_vertices, dtype=np.float64)
    bv = np.asarray(body_vertices, dtype=np.float64)
    part_ids = np.asarray(part_ids)
    sd = np.full(len(bv), np.inf)
    lo_b, hi_b = bv.min(axis=0) - reach, bv.max(axis=0) + reach
    face_part = part_ids[faces[:, 0]]
    for pid in np.unique(face_part):
        verts = sv[part_ids == pid]
        lo, hi = verts.min(axis=0) - reach, verts.max(axis=0) + reach
        if np.any(lo > hi_b) or np.any(hi < lo_b):
            continue
        near = np.all((bv >= lo) & (bv <= hi), axis=1)
        if not near.any():
            continue
        index = InsideIndex(sv, faces[face_part == pid], check_closed=False)
        sd[near] = np.minimum(sd[near], index.signed_distance(bv[near]))
    depth = np.where(sd < 0, -sd, 0.0)
    inside = depth[depth > 0]
    return Penetration(signed_distance=sd, depth=depth,
                       p99=float(np.percentile(inside, 99)) if len(inside) else 0.0,
                       max=float(inside.max()) if len(inside) else 0.0, n_penetrating=int(len(inside)))


def scene_contact_mask(scene_vertices, body_vertices, body_faces, distance: float = CONTACT_DISTANCE) -> np.ndarray:
    """(N,) True for scene vertices within ``distance`` of the body surface or inside it.

    scene_vertices: (N, 3); body_vertices: (V, 3) closed body mesh with body_faces (F, 3).
    """
    sv = np.asarray(scene_vertices, dtype=np.float64)
    bv = np.asarray(body_vertices, dtype=np.float64)
    out = np.zeros(len(sv), dtype=bool)
    lo, hi = bv.min(axis=0) - distance, bv.max(axis=0) + distance
    near = np.all((sv >= lo) & (sv <= hi), axis=1)
    if not near.any():
        return out
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(bv.astype(np.float32)),
                        o3d.core.Tensor(np.asarray(body_faces).astype(np.uint32)))
    q = o3d.core.Tensor(sv[near].astype(np.float32))
    d = scene.compute_distance(q).numpy()
    inside = scene.compute_occupancy(q, nsamples=3).numpy() > 0.5
    out[near] = (d <= distance) | inside
    return out


@dataclass
class Certificate:
    """Equilibrium and consistency certificate of one frame.

    force_ratio: vertical component of the summed contact normal force / weight.
    total_force_ratio: the same with friction included (what balances the slide joint).
    max_vertex_speed: fastest flex vertex (m/s) over the last check interval; body_speed
    (m/s) of the body. warnings: {name: count} raised while simulating this frame.
    steps: simulation steps spent on the frame; converged: the settle loop met its
    criteria. sink: deepest drop of a soft-part vertex below its rest position (m).
    penetration_p99, penetration_max (m), n_penetrating: body vs deformed scene.
    n_contacts: contacts on the body. support_forces: {scene part: normal force (N)}.
    com_support_margin, torque_arm (m), horizontal_force_ratio, balanced: see :class:`Balance`
    (recorded; not a check of ``passed``).
    passed: every check holds; failures: the checks that do not.
    """

    force_ratio: float
    total_force_ratio: float
    max_vertex_speed: float
    body_speed: float
    warnings: dict[str, int]
    steps: int
    converged: bool
    sink: float
    penetration_p99: float
    penetration_max: float
    n_penetrating: int
    n_contacts: int
    support_forces: dict[str, float]
    com_support_margin: float | None = None
    torque_arm: float | None = None
    horizontal_force_ratio: float | None = None
    balanced: bool = False
    passed: bool = False
    failures: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return asdict(self)


def certify(forces: ContactForces, weight: float, max_vertex_speed: float, body_speed: float,
            warnings: dict[str, int], steps: int, converged: bool, sink: float, pen: Penetration,
            bal: Balance | None = None, force_tol: float = SIM_FORCE_RATIO_TOL, speed_tol: float = SIM_MAX_SPEED,
            penetration_tol: float = SIM_PENETRATION_P99) -> Certificate:
    """Assemble a frame's :class:`Certificate` and decide whether it passes."""
    if not weight > 0:
        raise ValueError(f"weight: expected > 0 N, got {weight!r}")
    cert = Certificate(
        force_ratio=float(forces.normal[2] / weight), total_force_ratio=float(forces.total[2] / weight),
        max_vertex_speed=float(max_vertex_speed), body_speed=float(body_speed),
        warnings={k: int(v) for k, v in warnings.items()}, steps=int(steps), converged=bool(converged),
        sink=float(sink), penetration_p99=pen.p99, penetration_max=pen.max, n_penetrating=pen.n_penetrating,
        n_contacts=forces.n_contacts, support_forces={k: float(v) for k, v in forces.by_target.items()})
    if bal is not None:
        cert.com_support_margin, cert.torque_arm = bal.support_margin, bal.torque_arm
        cert.horizontal_force_ratio, cert.balanced = bal.horizontal_force_ratio, bal.balanced
    if not abs(cert.force_ratio - 1.0) <= force_tol:
        cert.failures.append(f"force_ratio {cert.force_ratio:.4f} outside 1 +- {force_tol}")
    if not max(cert.max_vertex_speed, cert.body_speed) <= speed_tol:
        cert.failures.append(f"speed {max(cert.max_vertex_speed, cert.body_speed):.4g} m/s above {speed_tol}")
    raised = {k: v for k, v in cert.warnings.items() if v}
    if raised:
        cert.failures.append(f"MuJoCo warnings {raised}")
    if not converged:
        cert.failures.append(f"no equilibrium within {steps} steps")
    if not cert.penetration_p99 <= penetration_tol:
        cert.failures.append(f"penetration p99 {cert.penetration_p99 * 1e3:.1f} mm above "
                             f"{penetration_tol * 1e3:.0f} mm")
    cert.passed = not cert.failures
    return cert
