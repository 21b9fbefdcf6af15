"""Offscreen rendering of a body on a (deforming) scene with pyrender (colours and lights:
:mod:`synth.appearance`; cameras: :mod:`synth.cameras`).

One :class:`Renderer` per sequence holds one GL context and one pyrender scene;
per frame only the vertex buffers of the body and the scene are rewritten
(``glBufferSubData``), so a frame costs the draw calls, not a scene rebuild.

Per frame (:meth:`Renderer.render`) three passes run:

* a colour pass: RGB; Lambert lighting (ambient plus directional lights) is computed
  per vertex in NumPy and drawn with pyrender's unlit FLAT shader, about six times
  cheaper under llvmpipe than pyrender's PBR shader (anti-aliased by 4x MSAA on EGL;
  pyrender's OSMesa path has no framebuffer objects and renders aliased);
* a SEG pass of everything: pixel classes (person, scene, scene occluder objects,
  placed occluders) and metric depth, sampled at pixel centres (SEG never multisamples);
* a SEG pass without the person: the depth of scene and occluders, which the
  synthetic detector uses for its keypoint occlusion test.

Depth is the z coordinate in the OpenCV camera frame (metres, float32), 0 where
nothing was drawn. Rendering is pinhole: cameras from :func:`sample_camera`
(:mod:`synth.cameras`) carry ``dist = 0`` (no distortion remap is implemented).

pyrender 0.1.45 traps, all avoided here: the camera is always an
explicit ``IntrinsicsCamera`` and the pyrender scene holds no lights (so no shadow
pass), so pyrender never computes ``Scene.bounds`` / ``centroid`` (``np.infty`` in
``Mesh.bounds``); the SEG node map lists every node that must appear, occluders
included; SEG passes cull back faces whatever the flags say, so the colour pass culls
them too and all meshes must have outward (counter-clockwise) faces. Two pyrender 0.1.45 defects are
worked around on the renderer instance (see :class:`Renderer`): its shader cache
never hits under PyOpenGL's OSMesa binding, and its draw order of nodes at equal
poses changes from process to process.

The GL platform is chosen before PyOpenGL is first imported: ``PYOPENGL_PLATFORM``
defaults to ``osmesa``; ``backend="egl"`` selects Mesa EGL if PyOpenGL is not loaded
yet (otherwise a RuntimeError says to set the variable before starting Python).
"""
from __future__ import annotations

import math
import os
import sys
from dataclasses import dataclass

os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

import numpy as np  # noqa: E402
import scipy.sparse  # noqa: E402

from mcd.camera import opencv_to_opengl_camera_pose, opencv_to_pyrender_intrinsics  # noqa: E402
from mcd.geometry.mesh import face_normals  # noqa: E402
from mcd.io.structures import CameraInfo, SceneMesh  # noqa: E402
from synth.appearance import Appearance, Light, OccluderBox  # noqa: E402
from synth.scenes.recipes import OCCLUDER_SIZES  # noqa: E402

__all__ = [
    "LABEL_NONE",
    "LABEL_PERSON",
    "LABEL_PLACED_OCCLUDER",
    "LABEL_SCENE",
    "LABEL_SCENE_OCCLUDER",
    "SCENE_OCCLUDER_LABELS",
    "RenderedFrame",
    "Renderer",
]

_BACKENDS = ("osmesa", "egl")
_PLATFORM_CLASS = {"osmesa": "OSMesaPlatform", "egl": "EGLPlatform"}
#: Pixel classes of ``RenderedFrame.labels`` / ``nonperson_labels``.
LABEL_NONE, LABEL_PERSON, LABEL_SCENE, LABEL_SCENE_OCCLUDER, LABEL_PLACED_OCCLUDER = 0, 1, 2, 3, 4
#: Scene classes drawn as occluders: the rigid occluder kinds of ``synth.scenes`` (their label).
SCENE_OCCLUDER_LABELS = tuple(OCCLUDER_SIZES)


def _pyrender(backend: str):
    """Import pyrender on the requested GL platform (PyOpenGL binds it on first import)."""
    if backend not in _BACKENDS:
        raise ValueError(f"render backend: expected one of {_BACKENDS}, got {backend!r}")
    if "OpenGL.platform" not in sys.modules:
        os.environ["PYOPENGL_PLATFORM"] = backend
    import OpenGL.platform

    loaded = type(OpenGL.platform.PLATFORM).__name__
    if loaded != _PLATFORM_CLASS[backend]:
        raise RuntimeError(
            f"render backend {backend!r} requested, but PyOpenGL is already loaded with {loaded}; "
            f"set PYOPENGL_PLATFORM={backend} before starting Python"
        )
    import pyrender

    return pyrender


# ----------------------------------------------------------------------------- renderer
@dataclass
class RenderedFrame:
    """The render of one frame (H x W image).

    rgb: (H, W, 3) uint8. depth: (H, W) float32 camera-z depth (m), 0 = nothing.
    labels: (H, W) uint8 class of the visible surface (``LABEL_*``).
    person_mask: (H, W) bool, visible person pixels. occluder_mask: (H, W) bool, visible
    occluder pixels (placed occluder boxes and the scene's occluder objects).
    depth_nonperson: (H, W) float32 depth of the scene and occluders alone (the person
    removed), 0 = nothing; nonperson_labels: (H, W) uint8 classes of that render.
    """

    rgb: np.ndarray
    depth: np.ndarray
    labels: np.ndarray
    depth_nonperson: np.ndarray
    nonperson_labels: np.ndarray

    @property
    def person_mask(self) -> np.ndarray:
        return self.labels == LABEL_PERSON

    @property
    def occluder_mask(self) -> np.ndarray:
        return (self.labels == LABEL_SCENE_OCCLUDER) | (self.labels == LABEL_PLACED_OCCLUDER)


def _face_to_vertex_matrix(faces: np.ndarray, n_vertices: int) -> scipy.sparse.csr_matrix:
    """(V, F) incidence matrix: summing face normals onto their corner vertices."""
    F = faces.shape[0]
    rows = faces.reshape(-1)
    cols = np.repeat(np.arange(F), 3)
    return scipy.sparse.csr_matrix((np.ones(3 * F, np.float32), (rows, cols)), shape=(n_vertices, F))


def _unit(x: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(x, axis=-1, keepdims=True)
    return x / np.maximum(n, 1e-12)


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    """sRGB in [0, 1] -> linear RGB (the IEC 61966-2-1 curve)."""
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(c: np.ndarray) -> np.ndarray:
    """Linear RGB in [0, 1] -> sRGB."""
    c = np.clip(c, 0.0, 1.0)
    return np.where(c <= 0.0031308, 12.92 * c, 1.055 * c ** (1.0 / 2.4) - 0.055)


def lambert_irradiance(normals, lights: list[Light], ambient: float) -> np.ndarray:
    """(n, 3) float32 linear irradiance of pyrender's diffuse term at unit ``normals`` (n, 3):
    ambient + sum_i intensity_i * color_i * max(0, n . -direction_i) / pi.
    A surface of linear albedo a appears with linear colour a * irradiance."""
    normals = np.asarray(normals, np.float32)
    irradiance = np.full((len(normals), 3), float(ambient), np.float32)
    for light in lights:
        nl = np.clip(normals @ -_unit(np.asarray(light.direction, np.float64)).astype(np.float32), 0.0, None)
        irradiance += nl[:, None] * (np.asarray(light.color) * light.intensity / math.pi).astype(np.float32)
    return irradiance


class _DynamicMesh:
    """A pyrender mesh whose vertices may move every frame, shaded on the CPU.

    vertices: (N, 3) the full vertex array the faces index; faces: (F, 3); albedo: (N, 3)
    per-vertex sRGB. Smooth: indexed, area-weighted vertex normals. Flat: un-indexed (3F
    vertices), face normals, the albedo of each face's first vertex.

    Lighting is baked into vertex colours (Lambert, :func:`lambert_irradiance`) and drawn with
    pyrender's unlit FLAT shader: under llvmpipe pyrender's PBR fragment shader costs about
    six times a flat pass, and baking costs a few milliseconds of NumPy per frame.
    """

    def __init__(self, pyrender, vertices: np.ndarray, faces: np.ndarray, albedo: np.ndarray, smooth: bool,
                 lights: list[Light], ambient: float):
        self.faces = np.asarray(faces, dtype=np.int64)
        self.n_vertices = int(vertices.shape[0])
        self.smooth = smooth
        self.lights, self.ambient = lights, ambient
        self._used = np.unique(self.faces)
        albedo = srgb_to_linear(np.asarray(albedo, np.float32))
        if smooth:
            self._v2f = _face_to_vertex_matrix(self.faces, self.n_vertices)
            self._albedo = albedo
        else:
            self._albedo = albedo[self.faces[:, 0]]
        positions, colors = self._geometry(vertices)
        self.primitive = pyrender.Primitive(
            positions=positions, color_0=colors, indices=self.faces.astype(np.uint32) if smooth else None,
            material=pyrender.MetallicRoughnessMaterial(baseColorFactor=[1.0, 1.0, 1.0, 1.0]))
        self.mesh = pyrender.Mesh([self.primitive])
        # Interleaved layout pyrender uploads without normals: position (3), colour (4).
        self._buffer = np.ascontiguousarray(np.hstack([positions, colors]), dtype=np.float32)
        self._current = np.asarray(vertices)[self._used].copy()

    def _geometry(self, vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        v = vertices.astype(np.float32)
        fn = face_normals(v, self.faces, normalize=False).astype(np.float32)
        normals = _unit(self._v2f @ fn) if self.smooth else _unit(fn)
        rgb = linear_to_srgb(self._albedo * lambert_irradiance(normals, self.lights, self.ambient))
        if self.smooth:
            positions = v
        else:
            rgb = np.repeat(rgb, 3, axis=0)
            positions = v[self.faces].reshape(-1, 3)
        colors = np.concatenate([rgb, np.ones((len(rgb), 1), np.float32)], axis=1)
        return positions, colors.astype(np.float32)

    def set_vertices(self, vertices: np.ndarray) -> None:
        """vertices: (N, 3) world positions; uploads them when the used ones changed.

        Needs the renderer's GL context current (``Renderer`` makes it so).
        """
        if vertices.shape != (self.n_vertices, 3):
            raise ValueError(f"vertices: expected shape ({self.n_vertices}, 3), got {vertices.shape}")
        used = vertices[self._used]
        if np.array_equal(used, self._current):
            return
        if not np.isfinite(used).all():
            raise ValueError("vertices: contain NaN or inf")
        self._current = used
        positions, colors = self._geometry(vertices)
        self._buffer[:, :3] = positions
        self._buffer[:, 3:] = colors
        self.primitive.positions = positions
        self.primitive.color_0 = colors
        # pyrender 0.1.45 uploads a primitive once (``_add_to_context``); rewrite its vertex
        # buffer in place instead of rebuilding the mesh every frame.
        if self.primitive._in_context():
            from OpenGL.GL import GL_ARRAY_BUFFER, glBindBuffer, glBufferSubData

            glBindBuffer(GL_ARRAY_BUFFER, self.primitive._buffers[0])
            glBufferSubData(GL_ARRAY_BUFFER, 0, self._buffer.nbytes, self._buffer)
            glBindBuffer(GL_ARRAY_BUFFER, 0)


class Renderer:
    """Renders one camera's view of a body on a scene, frame after frame.

    camera: CameraInfo (pinhole: a non-zero ``dist`` is rejected); :meth:`set_camera`
    moves it later (same image size).
    scene: rest SceneMesh (N vertices, outward faces); per frame its vertices move. Faces
    of the classes in ``scene_occluder_labels`` are drawn as occluders.
    body_faces: (F, 3) body triangles; body_part_labels: (V,) indices into body_part_names
    (clothing colours). appearance: colours and lights; backend: "osmesa" or "egl";
    znear, zfar: depth clip range (m).
    Use as a context manager (or call :meth:`close`) to release the GL context.
    """

    def __init__(
        self,
        camera: CameraInfo,
        scene: SceneMesh,
        body_faces,
        body_part_labels,
        body_part_names,
        appearance: Appearance,
        backend: str = "osmesa",
        znear: float = 0.05,
        zfar: float = 50.0,
        scene_occluder_labels: tuple[str, ...] = SCENE_OCCLUDER_LABELS,
    ):
        pr = _pyrender(backend)
        self._pr = pr
        if not 0 < znear < zfar:
            raise ValueError(f"znear, zfar: expected 0 < znear < zfar, got {znear}, {zfar}")
        self.width, self.height = int(camera.width), int(camera.height)
        if not (1 <= self.width <= 4096 and 1 <= self.height <= 4096):
            raise ValueError(f"camera size: expected 1..4096 pixels per side, got {self.width}x{self.height}")
        labels = np.asarray(body_part_labels)
        self.scene = pr.Scene(bg_color=np.r_[appearance.background, 1.0])
        self._lights, self._ambient = appearance.lights, appearance.ambient
        self._body = _DynamicMesh(pr, np.zeros((labels.shape[0], 3)), np.asarray(body_faces, dtype=np.int64),
                                  appearance.body_vertex_colors(labels, body_part_names), True,
                                  self._lights, self._ambient)
        self._nodes: dict = {self.scene.add(self._body.mesh): LABEL_PERSON}
        # The scene, flat shaded (box-like rigid parts share corner vertices, which smooth
        # normals would round off), split by pixel class and into soft and rigid faces so
        # that only the soft parts are re-shaded and re-uploaded per frame.
        faces = np.asarray(scene.faces, dtype=np.int64)
        occ_ids = [i for i, n in enumerate(scene.label_names) if n in scene_occluder_labels]
        is_occ = np.isin(np.asarray(scene.labels)[faces[:, 0]], occ_ids)
        soft = np.asarray(scene.deformable)[faces].any(axis=1)
        albedo = appearance.scene_vertex_colors(scene)
        rest = np.asarray(scene.vertices, dtype=np.float64)
        self._scene_meshes = []
        for code, cls in ((LABEL_SCENE, ~is_occ), (LABEL_SCENE_OCCLUDER, is_occ)):
            for sel in (cls & soft, cls & ~soft):
                if sel.any():
                    mesh = _DynamicMesh(pr, rest, faces[sel], albedo, False, self._lights, self._ambient)
                    self._scene_meshes.append(mesh)
                    self._nodes[self.scene.add(mesh.mesh)] = code
        self._camera_node = self.scene.add(pr.IntrinsicsCamera(fx=1.0, fy=1.0, cx=0.0, cy=0.0, znear=znear, zfar=zfar))
        self.set_camera(camera)
        self._gl = pr.OffscreenRenderer(self.width, self.height)
        self._gl._renderer._program_cache = _program_cache(pr)()
        # pyrender draws nodes in the iteration order of a set (object ids) sorted by node
        # distance, so nodes at one pose (all ours but the boxes) come in a different order
        # in every process and exact depth ties (a leg standing on the floor) resolve
        # differently: draw in insertion order instead, for run-to-run identical images.
        self._gl._renderer._sorted_mesh_nodes = lambda scene: [n for n in self._nodes if n in scene.mesh_nodes]

    # -- context management
    def close(self) -> None:
        if self._gl is not None:
            self._gl.delete()
            self._gl = None

    def __enter__(self) -> "Renderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- scene content
    def set_camera(self, camera: CameraInfo) -> None:
        """Move the camera (same image size; pinhole: a non-zero ``dist`` is rejected)."""
        if np.any(np.asarray(camera.dist) != 0):
            raise ValueError(f"camera.dist: the renderer is pinhole, expected zeros, got {np.asarray(camera.dist)}")
        if (int(camera.width), int(camera.height)) != (self.width, self.height):
            raise ValueError(f"camera size: expected {self.width}x{self.height} (this renderer's), "
                             f"got {camera.width}x{camera.height}")
        intr = opencv_to_pyrender_intrinsics(camera.K)
        cam = self._camera_node.camera
        cam.fx, cam.fy, cam.cx, cam.cy = intr.fx, intr.fy, intr.cx, intr.cy
        self.scene.set_pose(self._camera_node, opencv_to_opengl_camera_pose(camera.world_to_camera))
        self.camera = camera

    def set_occluders(self, boxes: list[OccluderBox]) -> None:
        """Replace the placed occluder boxes (static for the rest of the sequence)."""
        import trimesh

        for node, code in list(self._nodes.items()):
            if code == LABEL_PLACED_OCCLUDER:
                self.scene.remove_node(node)
                del self._nodes[node]
        for box in boxes:
            tm = trimesh.creation.box(extents=np.asarray(box.size, dtype=np.float64), transform=box.pose())
            albedo = np.tile(np.asarray(box.color, np.float64), (len(tm.vertices), 1))
            mesh = _DynamicMesh(self._pr, np.asarray(tm.vertices), np.asarray(tm.faces), albedo, False,
                                self._lights, self._ambient)
            self._nodes[self.scene.add(mesh.mesh)] = LABEL_PLACED_OCCLUDER

    def _set_frame(self, body_vertices, scene_vertices) -> None:
        if self._gl is None:
            raise RuntimeError("Renderer is closed")
        self._gl._platform.make_current()
        self._body.set_vertices(np.asarray(body_vertices, dtype=np.float64))
        scene_vertices = np.asarray(scene_vertices, dtype=np.float64)
        for mesh in self._scene_meshes:
            mesh.set_vertices(scene_vertices)

    def _seg(self, codes: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
        """(labels (H, W) uint8, depth (H, W) float32) of the nodes whose class is in ``codes``.

        SEG draws exactly the mapped nodes, one flat colour each, without MSAA: the red
        channel carries the class code exactly.
        """
        node_map = {n: (c, 0, 0) for n, c in self._nodes.items() if c in codes}
        seg, depth = self._gl.render(self.scene, flags=self._pr.RenderFlags.SEG, seg_node_map=node_map)
        return np.ascontiguousarray(seg[..., 0]), depth.astype(np.float32)

    # -- rendering
    def render(self, body_vertices, scene_vertices) -> RenderedFrame:
        """All outputs of one frame.

        body_vertices: (V, 3) world; scene_vertices: (N, 3) world (deformed scene, rest order).
        """
        self._set_frame(body_vertices, scene_vertices)
        rgb, _ = self._gl.render(self.scene, flags=self._pr.RenderFlags.FLAT)
        labels, depth = self._seg((LABEL_PERSON, LABEL_SCENE, LABEL_SCENE_OCCLUDER, LABEL_PLACED_OCCLUDER))
        labels_np, depth_np = self._seg((LABEL_SCENE, LABEL_SCENE_OCCLUDER, LABEL_PLACED_OCCLUDER))
        return RenderedFrame(rgb=np.ascontiguousarray(rgb), depth=depth, labels=labels,
                             depth_nonperson=depth_np, nonperson_labels=labels_np)

    def person_mask(self, body_vertices, scene_vertices, with_occluders: bool = False,
                    with_scene: bool = True) -> np.ndarray:
        """(H, W) bool person mask of one frame (one SEG pass).

        with_occluders: let the placed occluder boxes hide the person; with_scene: let the
        scene hide it (False gives the whole silhouette).
        """
        self._set_frame(body_vertices, scene_vertices)
        codes = (LABEL_PERSON,)
        if with_scene:
            codes += (LABEL_SCENE, LABEL_SCENE_OCCLUDER)
        if with_occluders:
            codes += (LABEL_PLACED_OCCLUDER,)
        labels, _ = self._seg(codes)
        return labels == LABEL_PERSON


def _program_cache(pyrender):
    """A pyrender shader cache that hits.

    pyrender 0.1.45 keys its cache on ``OpenGL.contextdata.getContext()``, which PyOpenGL's
    OSMesa binding returns as a new pointer object on every call: every pass recompiled its
    shaders (a third of the frame time) and leaked the old programs. One Renderer owns one
    context, so programs are keyed by shaders and defines alone; the parent cache still
    holds each program once, for ``clear()``.
    """
    base = pyrender.shader_program.ShaderProgramCache

    class _Cache(base):
        def __init__(self):
            super().__init__()
            self._stable = {}

        def get_program(self, vertex_shader, fragment_shader, geometry_shader=None, defines=None):
            key = (vertex_shader, fragment_shader, geometry_shader, tuple(sorted((defines or {}).items())))
            if key not in self._stable:
                self._stable[key] = base.get_program(self, vertex_shader, fragment_shader, geometry_shader, defines)
            return self._stable[key]

        def clear(self):
            base.clear(self)
            self._stable = {}

    return _Cache
