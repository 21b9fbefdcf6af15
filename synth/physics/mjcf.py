"""MJCF (MuJoCo XML) of a built scene: static rigid geoms plus one 3D flex per soft part.

Flex elasticity is integrated by the ``discrete`` integrator with the CG or Newton solver
(``implicit``/``implicitfast`` raise an error in MuJoCo 4).
Each soft part is a ``flexcomp type="direct"`` whose points are the part's tet nodes in
their fixed order, inside a static body carrying the part's pose, so flex vertex i is tet
node i and :func:`soft_surface_positions` reads the deformed scene in rest-mesh order.

Degrees of freedom (``MjcfOptions.dof``):

* ``"trilinear"`` / ``"quadratic"`` (default trilinear): the flex vertices (the full-resolution
  surface, which is what collides and what the scene mesh reads) are interpolated from a
  background grid of nodes (cells of ``order`` node spacings): ``node_spacing`` apart along
  a part's two longest local axes (its surface, where a body presses) and
  ``thickness_spacing`` along its shortest one. An indentation is resolved at the node
  spacing, and the cost depends mostly on the number of nodes and flex vertices, not on the
  number of tetrahedra. Why 5 cm along the surface and 20 cm through the thickness (one
  cell through a sofa cushion, mattress or back cushion; measured with trilinear dofs,
  67 kg adult, last frame of a 30-frame sit-down on the default sofa): on 10 cm cells
  the cushion sinks bilinearly between nodes and sags into the gap between the buttocks,
  so the body vertices below the rest seat surface lie a median 6.8 mm from the deformed
  surface (69 % within 1 cm; 93 body vertices within 1 cm of the soft parts); on 5 cm
  cells 3.3 mm (85 %; 118). 4, 3 and 2.5 cm cells give 88-89 % and 125-127 vertices,
  5 cm cubes (3 cells through the cushion) 90 % and 127, at 1.1-2.4x the dofs: what is
  left is the elastic rim of the dent, not the grid. Cost: 4.3 simulated frames/s against
  5.4 with 10 cm cubes (bench_physics, 2 cores). Lying on the bed: 193 -> 246 body
  vertices within 1 cm, on the beanbag 125 -> 177.
* Pins of interpolated dofs (``MjcfOptions.grid_pins``): ``"face"`` (shipped) holds every grid
  node on the part's ``pinned_faces``; ``"contact"`` only those of them on cells that contain
  one of the part's ``pinned_nodes`` (:func:`contact_pinned_grid_nodes`). They differ on the
  beanbag, whose grid's bottom plane reaches under the rim that curves up off the floor.
* ``"full"``: three dofs per tet node: exact locality but the cost grows with the mesh and
  light vertices make contacts soft; only practical for coarse meshes.

How far these settings are from converged (one cell through a cushion is too stiff in shear:
a finer cell deepens and widens the dent by 12-20 %) is measured by
``benchmarks/convergence_study.py``, reported in docs/ground-truth-convergence.md.

Collision filtering (contype / conaffinity bits): scene rigid geoms and flexes collide only
with the body. Geoms of the body must use ``contype=BODY_CONTYPE`` and
``conaffinity=BODY_CONAFFINITY`` (then body parts do not collide with each other).

Hook for the body: ``scene_to_mjcf(build, options, body_xml=..., body_assets=..., extra=...)``
inserts the body's bodies into ``<worldbody>``, its meshes into ``<asset>`` and any other
top-level sections (``equality``, ``contact``, ``actuator``, ``sensor``...) from ``extra``.
"""
from __future__ import annotations

import os
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from typing import Mapping, NamedTuple

import mujoco
import numpy as np

from synth.physics.config import MjcfOptions
from synth.scenes.build import SceneBuild, SoftPart

__all__ = [
    "BODY_CONTYPE",
    "BODY_CONAFFINITY",
    "scene_to_mjcf",
    "CompiledScene",
    "compile_scene",
    "soft_surface_positions",
    "soft_max_speed",
    "warning_counts",
    "flex_id",
    "part_cellcount",
    "contact_pinned_grid_nodes",
    "IndentationProbe",
    "indentation_probe",
    "arena_bytes",
]

#: Collision bits. Scene geoms and flexes: contype = their own bit, conaffinity = BODY bit.
SCENE_RIGID_BIT, SCENE_SOFT_BIT, BODY_BIT = 1, 2, 4
#: contype / conaffinity for every geom of the body (collides with scene rigid and soft parts).
BODY_CONTYPE = BODY_BIT
BODY_CONAFFINITY = SCENE_RIGID_BIT | SCENE_SOFT_BIT

#: Custom numeric of the scene MJCF carrying MjcfOptions.flex_damping (applied by compile_scene).
FLEX_DAMPING_NUMERIC = "flex_damping"

_SECTIONS = ("compiler", "option", "size", "default", "asset", "worldbody", "deformable", "contact",
             "equality", "tendon", "actuator", "sensor", "keyframe", "visual", "statistic", "custom", "extension")


def _fmt(values, precision: int = 10) -> str:
    return " ".join(f"{v:.{precision}g}" for v in np.asarray(values, dtype=np.float64).ravel())


def _ints(values) -> str:
    return " ".join(str(int(v)) for v in np.asarray(values).ravel())


def flex_id(model: mujoco.MjModel, part: SoftPart) -> int:
    """Index of a soft part's flex in ``model`` (raises KeyError when absent)."""
    fid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_FLEX, part.name)
    if fid < 0:
        raise KeyError(f"model has no flex named {part.name!r}; was it built from this scene?")
    return fid


def part_cellcount(part: SoftPart, options: MjcfOptions) -> tuple[int, int, int]:
    """Background-grid cells per local axis of an interpolated flex (at least 1 each):
    ``node_spacing`` along the part's two longest axes, ``thickness_spacing`` along the shortest."""
    extent = part.tet.nodes.max(axis=0) - part.tet.nodes.min(axis=0)
    spacing = np.full(3, options.node_spacing)
    spacing[np.argmin(extent)] = options.thickness_spacing
    n = np.maximum(np.rint(extent / (spacing * max(options.order, 1))).astype(int), 1)
    return int(n[0]), int(n[1]), int(n[2])


def _grid_nodes(part: SoftPart, options: MjcfOptions) -> tuple[int, int, int]:
    """Background-grid nodes per axis of an interpolated flex: ``order`` (at least 1) per cell, plus one."""
    return tuple(max(options.order, 1) * c + 1 for c in part_cellcount(part, options))


def _pin_gridranges(part: SoftPart, n_nodes: tuple[int, int, int]) -> list[str]:
    """``grid_pins="face"``: one gridrange per pinned face, every grid node on it."""
    hi = [n - 1 for n in n_nodes]
    ranges = []
    for face in part.pinned_faces:
        axis, side = {"x": 0, "y": 1, "z": 2}[face[1]], face[0] == "+"
        lo_r, hi_r = [0, 0, 0], list(hi)
        lo_r[axis] = hi_r[axis] = hi[axis] if side else 0
        ranges.append(_ints(lo_r + hi_r))
    return ranges


def contact_pinned_grid_nodes(part: SoftPart, options: MjcfOptions) -> np.ndarray:
    """(nx, ny, nz) bool: the background-grid nodes that ``grid_pins="contact"`` pins.

    A node is pinned when it lies on one of the part's ``pinned_faces`` of its grid and is a
    node of a cell that contains one of the part's ``pinned_nodes`` (the tet nodes that the
    floor or the frame holds; a full-dof flex pins exactly those). On a box part every cell
    along a pinned face holds pinned tet nodes, so this is the whole face, as ``"face"``; on
    the rounded beanbag it is the floor footprint (tet nodes within ``pin_height`` of the
    floor), grown by at most one cell, instead of the whole bottom plane of its grid.
    The grid spans the bounding box of the tet nodes (MuJoCo's flexcomp), its node
    (gi, gj, gk) has index ``gi * ny * nz + gj * nz + gk``.
    """
    order = max(options.order, 1)
    cells = np.array(part_cellcount(part, options))
    n_nodes = np.array(_grid_nodes(part, options))
    lo, hi = part.tet.nodes.min(axis=0), part.tet.nodes.max(axis=0)
    mask = np.zeros(tuple(n_nodes), bool)
    if not len(part.pinned_nodes):
        return mask
    p = part.tet.nodes[part.pinned_nodes]
    cell = np.clip(np.floor((p - lo) / np.maximum(hi - lo, 1e-12) * cells).astype(int), 0, cells - 1)
    support = np.zeros(tuple(n_nodes), bool)
    for c in np.unique(cell, axis=0):
        s = c * order
        support[s[0]:s[0] + order + 1, s[1]:s[1] + order + 1, s[2]:s[2] + order + 1] = True
    for face in part.pinned_faces:
        axis, side = {"x": 0, "y": 1, "z": 2}[face[1]], face[0] == "+"
        index = [slice(None)] * 3
        index[axis] = n_nodes[axis] - 1 if side else 0
        mask[tuple(index)] |= support[tuple(index)]
    return mask


def _pin_contact_gridranges(part: SoftPart, options: MjcfOptions) -> list[str]:
    """``grid_pins="contact"``: gridranges covering :func:`contact_pinned_grid_nodes`, one per
    run of pinned nodes along a grid axis that no pinned face is normal to (in MuJoCo's
    flexcomp a pin ``id`` is checked against the flex's point count, not its grid nodes, so the
    grid is addressed by gridranges)."""
    mask = contact_pinned_grid_nodes(part, options)
    normal = {"xyz".index(f[1]) for f in part.pinned_faces}
    run = next((a for a in range(3) if a not in normal), 2)
    m = np.moveaxis(mask, run, -1)
    ranges = []
    for i, j in zip(*np.nonzero(m.any(axis=2))):
        ks = np.flatnonzero(m[i, j])
        breaks = np.flatnonzero(np.diff(ks) > 1)
        for a, b in zip(np.r_[ks[0], ks[breaks + 1]], np.r_[ks[breaks], ks[-1]]):
            lo_r, hi_r = [int(i), int(j)], [int(i), int(j)]
            lo_r.insert(run, int(a))
            hi_r.insert(run, int(b))
            ranges.append(_ints(lo_r + hi_r))
    return ranges


def _flex_xml(parent: ET.Element, part: SoftPart, o: MjcfOptions) -> None:
    body = ET.SubElement(parent, "body", name=f"{part.name}_frame", pos=_fmt(part.pose.translation),
                         quat=_fmt(part.pose.quat))
    m = part.material
    attrs = dict(name=part.name, type="direct", dim="3", dof=o.dof, point=_fmt(part.tet.nodes),
                 element=_ints(part.tet.tets), radius=_fmt([o.flex_radius]), mass=_fmt([part.mass]),
                 rgba="0.75 0.55 0.45 1")
    if o.order:
        cells = part_cellcount(part, o)
        attrs["cellcount"] = _ints(cells)
    flex = ET.SubElement(body, "flexcomp", **attrs)
    ET.SubElement(flex, "elasticity", young=_fmt([m.young]), poisson=_fmt([m.poisson]), damping=_fmt([m.damping]))
    ET.SubElement(flex, "contact", contype=str(SCENE_SOFT_BIT), conaffinity=str(BODY_BIT), selfcollide="none",
                  condim="3", friction=_fmt([o.friction]), solref=_fmt(o.contact_solref),
                  solimp=_fmt(o.contact_solimp), activelayers=str(o.activelayers))
    if o.order and o.grid_pins == "contact":
        ranges = _pin_contact_gridranges(part, o)
        if ranges:
            ET.SubElement(flex, "pin", gridrange=" ".join(ranges))
    elif o.order:
        for r in _pin_gridranges(part, _grid_nodes(part, o)):
            ET.SubElement(flex, "pin", gridrange=r)
    elif len(part.pinned_nodes):
        ET.SubElement(flex, "pin", id=_ints(part.pinned_nodes))


def _parse_fragment(text: str, where: str) -> list[ET.Element]:
    if not text.strip():
        return []
    try:
        return list(ET.fromstring(f"<fragment>{text}</fragment>"))
    except ET.ParseError as err:
        raise ValueError(f"{where}: expected well-formed MJCF XML elements, got a parse error: {err}") from None


def scene_to_mjcf(build: SceneBuild, options: MjcfOptions | None = None, body_xml: str = "",
                  body_assets: str = "", extra: Mapping[str, str] | None = None) -> str:
    """MJCF XML string of the scene, ready for ``mujoco.MjModel.from_xml_string``.

    body_xml: elements appended to ``<worldbody>`` (the person's bodies; geoms should use
    BODY_CONTYPE / BODY_CONAFFINITY). body_assets: elements appended to ``<asset>``.
    extra: {section: xml} appended to other top-level sections, e.g. {"equality": "<weld .../>"}.
    Scene names are reserved: soft parts are flexes named ``part.name`` (bodies
    ``<part.name>_frame`` and ``<part.name>_<i>``), rigid geoms are named ``part.name``.
    """
    if not isinstance(build, SceneBuild):
        raise TypeError(f"build: expected a SceneBuild, got {type(build).__name__}")
    o = options or MjcfOptions()
    if not isinstance(o, MjcfOptions):
        raise TypeError(f"options: expected MjcfOptions, got {type(o).__name__}")
    extra = dict(extra or {})
    bad = set(extra) - set(_SECTIONS)
    if bad:
        raise ValueError(f"extra: unknown MJCF sections {sorted(bad)}; expected among {_SECTIONS}")

    root = ET.Element("mujoco", model=f"scene_{build.furniture_type}")
    ET.SubElement(root, "option", timestep=_fmt([o.timestep]), integrator="discrete", solver=o.solver,
                  tolerance=_fmt([o.tolerance]), iterations=str(o.iterations), gravity=_fmt(o.gravity),
                  cone="pyramidal")
    size = ET.SubElement(root, "size")
    world = ET.SubElement(root, "worldbody")
    ET.SubElement(world, "light", pos="0 0 4", dir="0 0 -1", directional="true")
    for part in build.rigid_parts:
        common = dict(name=part.name, pos=_fmt(part.pose.translation), quat=_fmt(part.pose.quat),
                      contype=str(SCENE_RIGID_BIT), conaffinity=str(BODY_BIT), friction=_fmt([o.friction, 0.005, 1e-4]),
                      rgba="0.6 0.6 0.62 1")
        if part.shape == "box":
            ET.SubElement(world, "geom", type="box", size=_fmt(part.size / 2), **common)
        else:
            # Cylinder geoms are centred; the part's local origin is its bottom cap.
            r, _, h = part.size
            common["pos"] = _fmt(part.pose.apply(np.array([0.0, 0.0, h / 2])))
            ET.SubElement(world, "geom", type="cylinder", size=_fmt([r, h / 2]), **common)
    for part in build.soft_parts:
        _flex_xml(world, part, o)
    if build.soft_parts and o.flex_damping > 0:
        custom = ET.SubElement(root, "custom")
        ET.SubElement(custom, "numeric", name=FLEX_DAMPING_NUMERIC, data=_fmt([o.flex_damping]))

    scene_names = {e.get("name") for e in world}
    fragments = [("asset", body_assets, "body_assets"), ("worldbody", body_xml, "body_xml")]
    fragments += [(name, text, f"extra[{name!r}]") for name, text in extra.items()]
    for section, text, where in fragments:
        elements = _parse_fragment(text, where)
        if not elements:
            continue
        target = root.find(section)
        if target is None:
            target = ET.Element(section)
            if section in ("compiler", "default"):
                root.insert(0, target)  # they must precede the elements that use them
            else:
                root.append(target)
        target.extend(elements)
    n_body_geoms = sum(1 for e in root.find("worldbody") for _ in e.iter("geom") if e.get("name") not in scene_names)
    size.set("memory", o.memory if o.memory is not None else f"{arena_bytes(build, o, n_body_geoms)}")
    return ET.tostring(root, encoding="unicode")


#: Bounds behind :func:`arena_bytes`: contacts per body geom (a proxy sphere pressed into a flex
#: touches a few of its elements: 1.6 per sphere measured seated; 21.6 when a body sank through a
#: quadratic beanbag) and constraint rows per contact (pyramidal cone, condim 3).
_CONTACTS_PER_BODY_GEOM = 32
_ROWS_PER_CONTACT = 4


def arena_bytes(build: SceneBuild, options: MjcfOptions, n_body_geoms: int) -> int:
    """MuJoCo arena (bytes) that the scene with a body of ``n_body_geoms`` geoms cannot outgrow.

    The arena holds the constraint rows of the contacts (sparse Jacobian rows of the dofs that
    move a flex vertex: 8 grid nodes trilinear, 27 quadratic, the tet's 4 for full dofs) and
    dof-sized vectors. Measured on the stool (4 frames sitting down): 0.9 KB a row trilinear,
    2.3 KB quadratic, with 1.6 contacts per proxy sphere. The bound doubles the rows' estimate
    from the contacts every body geom could make; untouched arena pages cost no memory, so a
    generous bound is free, but it must stay allocatable: nothing grows with dofs squared, and
    it is capped at half the machine's memory. Should a model outgrow it anyway, the settling
    loop reports a SimulationError (``synth.physics.settle``).
    """
    nodes_per_vertex = {0: 4, 1: 8, 2: 27}[options.order]
    nv = 6
    for part in build.soft_parts:
        if options.order:
            nv += 3 * int(np.prod([options.order * c + 1 for c in part_cellcount(part, options)]))
        else:
            nv += 3 * len(part.tet.nodes)
    rows = _ROWS_PER_CONTACT * _CONTACTS_PER_BODY_GEOM * max(n_body_geoms, 1)
    row_bytes = 32 * (3 * nodes_per_vertex + 6) + 256
    cap = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") // 2
    return int(min(2 * rows * row_bytes + 4096 * nv + (64 << 20), cap))


class CompiledScene(NamedTuple):
    """A compiled model and its data (unpacks as ``model, data = compile_scene(xml)``)."""

    model: mujoco.MjModel
    data: mujoco.MjData


def compile_scene(xml: str) -> CompiledScene:
    """Compile an MJCF string; the data is at the initial state after ``mj_forward``.

    Adds the custom numeric ``flex_damping`` (N s/m, see :class:`MjcfOptions`) to the damping
    of every flex degree of freedom. Raises ValueError with MuJoCo's message if the XML does
    not compile.
    """
    try:
        model = mujoco.MjModel.from_xml_string(xml)
    except ValueError as err:
        raise ValueError(f"MJCF does not compile: {err}") from None
    nid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_NUMERIC, FLEX_DAMPING_NUMERIC)
    if nid >= 0:
        flex_bodies = np.union1d(model.flex_nodebodyid, model.flex_vertbodyid)
        model.dof_damping[np.isin(model.dof_bodyid, flex_bodies)] += model.numeric_data[model.numeric_adr[nid]]
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return CompiledScene(model, data)


def warning_counts(data: mujoco.MjData) -> dict[str, int]:
    """MuJoCo warning counters by name (e.g. {"mjWARN_BADQACC": 0, ...}); all zero when healthy."""
    return {mujoco.mjtWarning(i).name: int(data.warning[i].number) for i in range(len(data.warning))}


def soft_surface_positions(model: mujoco.MjModel, data: mujoco.MjData, build: SceneBuild) -> np.ndarray:
    """(N, 3) scene vertices with every soft part replaced by its current flex surface.

    Rigid parts keep their rest positions. Reads ``data.flexvert_xpos``, which MuJoCo updates
    in ``mj_forward`` / ``mj_step`` (call ``mj_forward`` after setting a state by hand).
    Raises ValueError on a model that does not match ``build`` or on non-finite positions.
    """
    vertices = build.mesh.vertices.copy()
    for part in build.soft_parts:
        fid = flex_id(model, part)
        if model.flex_vertnum[fid] != len(part.tet.nodes):
            raise ValueError(f"flex {part.name!r} has {model.flex_vertnum[fid]} vertices, expected "
                             f"{len(part.tet.nodes)}: the model was not built from this scene")
        x = data.flexvert_xpos[model.flex_vertadr[fid] + part.tet.surface_nodes]
        if not np.isfinite(x).all():
            raise ValueError(f"flex {part.name!r}: non-finite vertex positions (the simulation diverged)")
        vertices[part.vertex_index] = x
    return vertices


def soft_max_speed(model: mujoco.MjModel, data: mujoco.MjData, build: SceneBuild) -> float:
    """Fastest degree-of-freedom point of the scene's flexes (m/s).

    These are the flex vertices for "full" dofs and the background-grid nodes with mass for
    interpolated dofs; trilinear weights are non-negative, so no flex vertex moves faster.
    Uses ``data.cvel`` (valid after ``mj_forward`` / ``mj_step``).
    """
    speed = 0.0
    for part in build.soft_parts:
        fid = flex_id(model, part)
        if model.flex_interp[fid]:
            bodies = model.flex_nodebodyid[model.flex_nodeadr[fid]:model.flex_nodeadr[fid] + model.flex_nodenum[fid]]
        else:
            bodies = model.flex_vertbodyid[model.flex_vertadr[fid]:model.flex_vertadr[fid] + model.flex_vertnum[fid]]
        # Massless nodes lie in empty background cells and move no vertex: skip them.
        bodies = np.unique(bodies)
        bodies = bodies[model.body_mass[bodies] > 0]
        # Slide-jointed bodies do not rotate: the translational part of cvel is their velocity.
        v = data.cvel[bodies, 3:]
        if not np.isfinite(v).all():
            raise ValueError(f"flex {part.name!r}: non-finite velocities (the simulation diverged)")
        if len(v):
            speed = max(speed, float(np.linalg.norm(v, axis=1).max()))
    return speed


# ----------------------------------------------------------------------------- probing
@dataclass
class IndentationProbe:
    """Result of dropping a rigid block on a support surface and letting it settle.

    sink: deepest rest-to-current drop of the support's vertices (m). block_drop: how far the
    block's bottom went below the rest surface (m). support_force: vertical component of the
    net contact force on the block at the end (N); weight: m g (N). penetration_max /
    penetration_p99: depth of the deformed soft vertices inside the block (m; over vertices
    that are inside, 0 if none). settled: block speed stayed below ``speed_tol`` for the
    final 0.1 s. steps, wall_time (s), cpu_time (s, this process; robust to a loaded machine),
    steps_per_second (by wall time). warnings: MuJoCo warning counters.
    n_dof: model.nv. n_contacts: contacts at the end.
    """

    sink: float
    block_drop: float
    support_force: float
    weight: float
    penetration_max: float
    penetration_p99: float
    settled: bool
    steps: int
    wall_time: float
    cpu_time: float
    steps_per_second: float
    warnings: dict[str, int] = field(default_factory=dict)
    n_dof: int = 0
    n_contacts: int = 0


def _block_xml(centre, size, mass: float) -> str:
    half = np.asarray(size, float) / 2
    pos = np.asarray(centre, float) + (0.0, 0.0, half[2] + 0.002)
    # A vertical slide joint only: a free block would roll or slide off a domed cushion.
    return (f'<body name="probe_block" pos="{_fmt(pos)}"><joint name="probe_block" type="slide" axis="0 0 1"/>'
            f'<geom name="probe_block" type="box" size="{_fmt(half)}" mass="{mass:.10g}" '
            f'contype="{BODY_CONTYPE}" conaffinity="{BODY_CONAFFINITY}" rgba="0.2 0.3 0.8 1"/></body>')


def _net_contact_force(model: mujoco.MjModel, data: mujoco.MjData, geom: int) -> np.ndarray:
    """(3,) world-frame sum of the contact forces acting on ``geom``."""
    total, f6 = np.zeros(3), np.zeros(6)
    for i in range(data.ncon):
        c = data.contact[i]
        if geom not in (c.geom1, c.geom2):
            continue
        mujoco.mj_contactForce(model, data, i, f6)
        # The contact frame's first row is the normal, pointing from geom1 to geom2.
        f = c.frame.reshape(3, 3).T @ f6[:3]
        total += f if c.geom2 == geom else -f
    return total


def indentation_probe(build: SceneBuild, options: MjcfOptions | None = None, support: str = "seat",
                      mass: float = 70.0, block_size=(0.34, 0.34, 0.1), duration: float = 1.5,
                      speed_tol: float = 0.01) -> IndentationProbe:
    """Drop a rigid block of ``mass`` (kg) onto ``build.supports[support]`` and simulate.

    The block slides along z only (no tipping, no sliding off). A 70 kg block of 0.34 x 0.34 m
    (about 6 kPa, an adult's mean seated pressure) is the default. Runs ``duration`` seconds,
    stopping early once the block has been still for 0.1 s (``speed_tol`` <= 0 never stops
    early). Raises ValueError if the simulation produces non-finite values.
    """
    if support not in build.supports:
        raise ValueError(f"support: expected one of {sorted(build.supports)}, got {support!r}")
    if not mass > 0:
        raise ValueError(f"mass: expected > 0 kg, got {mass!r}")
    o = options or MjcfOptions()
    s = build.supports[support]
    half = np.asarray(block_size, float) / 2
    model, data = compile_scene(scene_to_mjcf(build, o, body_xml=_block_xml(s.centre, block_size, mass)))
    bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "probe_block")
    gid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "probe_block")
    n_max = int(round(duration / o.timestep))
    n_still_needed = int(round(0.1 / o.timestep))
    still, steps = 0, 0
    t0, c0 = time.perf_counter(), time.process_time()
    while steps < n_max and still < n_still_needed:
        mujoco.mj_step(model, data)
        steps += 1
        still = still + 1 if np.linalg.norm(data.cvel[bid, 3:]) < speed_tol else 0
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    if not (np.isfinite(data.qpos).all() and np.isfinite(data.qvel).all()):
        raise ValueError("indentation_probe: the simulation diverged (non-finite state)")
    verts = soft_surface_positions(model, data, build)
    soft = np.flatnonzero(build.mesh.deformable)
    local = (verts[soft] - data.xpos[bid]) @ data.xmat[bid].reshape(3, 3)
    depth = np.min(half - np.abs(local), axis=1)
    depth = depth[depth > 0]
    return IndentationProbe(
        sink=float(np.max(build.mesh.vertices[s.vertex_index, 2] - verts[s.vertex_index, 2])),
        block_drop=float(s.height - (data.xpos[bid, 2] - half[2])),
        support_force=float(_net_contact_force(model, data, gid)[2]),
        weight=float(mass * -o.gravity[2]),
        penetration_max=float(depth.max()) if len(depth) else 0.0,
        penetration_p99=float(np.percentile(depth, 99)) if len(depth) else 0.0,
        settled=still >= n_still_needed,
        steps=steps,
        wall_time=wall,
        cpu_time=cpu,
        steps_per_second=steps / max(wall, 1e-12),
        warnings=warning_counts(data),
        n_dof=int(model.nv),
        n_contacts=int(data.ncon),
    )
