"""Benchmark report: the paper's table layout in Markdown plus figures (PNG next to the report).

Figures, all on one frame (the one with the largest
ground-truth scene deformation) except the curves:

* ``overlay.png``: the input RGB with each method's projected body mesh and BODY_25 keypoints
  (white dots: the detections the methods saw; crosses: the model's keypoints);
* ``side_view.png``: ground truth and every method seen from the camera's side (depth axis
  horizontal), so that depth errors, invisible in the overlays, show as horizontal offsets;
* ``deformation_error.png``: per-vertex distance (mm) of the scene to its ground-truth deformed
  state, before (the rest mesh) and after (each deforming method's output), as in the paper's Fig. 4;
* ``pje_per_frame.png``: PJE per frame, one panel per sequence.

Meshes are drawn with a painter's algorithm (faces sorted far to near, back faces culled, Lambert
shading) in OpenCV: a figure needs no GL context.

Shapes: T frames, V body vertices, N scene vertices, F faces, K keypoints.
"""
from __future__ import annotations

import io
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.cm import ScalarMappable
from matplotlib.colors import Normalize
from matplotlib.figure import Figure

from mcd.body import load_body_model
from mcd.camera import project_points
from mcd.geometry.mesh import face_normals
from mcd.io import MethodResult, Sequence, read_results
from mcd.io._files import atomic_write_bytes
from mcd.tolerances import MIN_PROJECT_DEPTH
from validation.evaluate import params_np_to_torch
from validation.metrics import DEFORMED_REGION_THRESHOLD

#: Row order and names of the paper's Tables 1-2; other registered methods follow in name order.
TABLE_ORDER = ("smplifyx", "prox", "posa", "mcd_s1s2", "mcd_full", "mcd_elastic")
DISPLAY_NAMES = {"smplifyx": "SMPLify-X", "prox": "PROX", "posa": "POSA", "mcd_s1s2": "MoCapDeform (s1+s2)",
                 "mcd_full": "MoCapDeform (full)", "mcd_elastic": "MoCapDeform + elastic (beyond the paper)"}
#: (metrics key, column head, lower is better) of the paper's table.
PAPER_COLUMNS = (("pje_mm", "PJE", True), ("v2v_mm", "V2V", True), ("pa_pje_mm", "p.PJE", True),
                 ("pa_v2v_mm", "p.V2V", True), ("non_collision_pct", "non-col", False))
#: Columns of the second table (beyond the paper: exact ground truth of deformation and contacts).
EXTRA_COLUMNS = (("deform_err_mm", "deform. err (all)", True), ("deform_err_region_mm", "deform. err (region)", True),
                 ("contact_precision", "contact prec.", False), ("contact_recall", "contact rec.", False),
                 ("contact_precision_supported", "contact prec. (seated/lying)", False),
                 ("contact_recall_supported", "contact rec. (seated/lying)", False),
                 ("hit_err_mm", "hit err (median)", True),
                 ("support_height_err_mm", "pelvis height err on soft support (median)", True),
                 ("seconds_per_frame", "s / frame", True), ("failed_frames", "failed frames", True))
FIGURES = ("overlay", "side_view", "deformation_error", "pje_per_frame")
_GT_COLOR = (0.15, 0.15, 0.15)
#: Scene vertices within this distance (m) of the ground-truth body are drawn in the error maps.
_MAP_RADIUS_M = 0.35
_DPI = 100


@dataclass
class ReportFiles:
    """Paths written by :func:`write_report`: the Markdown and {figure name: PNG path}."""

    markdown: Path
    figures: dict[str, Path]


@dataclass
class FrameChoice:
    """The frame the per-frame figures show: sequence index, frame index, why it was chosen."""

    sequence: int
    frame: int
    reason: str


# ----------------------------------------------------------------------------- ordering and colours
def ordered_methods(names) -> list[str]:
    """Method names in the paper's row order, unknown methods after it (sorted)."""
    names = list(names)
    return [m for m in TABLE_ORDER if m in names] + sorted(m for m in names if m not in TABLE_ORDER)


def display_name(method: str) -> str:
    return DISPLAY_NAMES.get(method, method)


def method_color(method: str) -> tuple[float, float, float]:
    """A fixed colour per method (tab10 by table position), the same in every figure."""
    from matplotlib import colormaps

    order = list(TABLE_ORDER)
    idx = order.index(method) if method in order else len(order) + sum(map(ord, method)) % 5
    return tuple(colormaps["tab10"](idx % 10)[:3])


# ----------------------------------------------------------------------------- tables
def _rank_marks(values: dict[str, float | None], lower_better: bool, digits: int) -> dict[str, str]:
    """Per method "best", "second" or "" (the paper: bold best, bold italic second). Values equal at the
    shown precision tie; nothing is marked when all shown values are equal."""
    shown = {m: round(v, digits) for m, v in values.items() if v is not None and math.isfinite(v)}
    ranked = sorted(set(shown.values()), reverse=not lower_better)
    marks = {m: "" for m in values}
    if len(ranked) >= 2:
        for m, v in shown.items():
            marks[m] = "best" if v == ranked[0] else "second" if v == ranked[1] and len(ranked) >= 3 else ""
    return marks


def _digits(key: str) -> int:
    return 3 if key.startswith("contact_") else 2


def _fmt(value, key: str) -> str:
    if value is None:
        return "–"
    if isinstance(value, int) and not isinstance(value, bool):
        return str(value)
    if key == "non_collision_pct":
        return f"{value:.2f}%"
    return f"{value:.{_digits(key)}f}"


def _table(methods: dict, order: list[str], columns, extra_rows: list[tuple[str, dict]] = ()) -> str:
    heads = ["Method"] + [head for _, head, _ in columns]
    lines = ["| " + " | ".join(heads) + " |", "|" + "---|" + "---:|" * len(columns)]
    marks = {key: _rank_marks({m: methods[m].get(key) for m in order}, lower, _digits(key))
             for key, _, lower in columns}
    for m in order:
        cells = []
        for key, _, _ in columns:
            text = _fmt(methods[m].get(key), key)
            mark = marks[key][m]
            cells.append(f"**{text}**" if mark == "best" else f"***{text}***" if mark == "second" else text)
        lines.append(f"| {display_name(m)} | " + " | ".join(cells) + " |")
    for label, row in extra_rows:
        lines.append(f"| {label} | " + " | ".join(_fmt(row.get(key), key) for key, _, _ in columns) + " |")
    return "\n".join(lines)


def paper_table(metrics: dict) -> str:
    """Markdown table in the layout of the paper's Tables 1-2 (PJE, V2V, p.PJE, p.V2V in mm; non-col)."""
    methods = metrics["methods"]
    return _table(methods, ordered_methods(methods), PAPER_COLUMNS)


def extra_table(metrics: dict) -> str:
    """Deformation error (mm), contact precision/recall, seconds per frame and failed frames; the rest
    scene's own deformation error is the row every deforming method must beat."""
    methods = metrics["methods"]
    rows = [("rest scene (no deformation)", metrics["undeformed"])] if "undeformed" in metrics else []
    return _table(methods, ordered_methods(methods), EXTRA_COLUMNS, rows)


# ----------------------------------------------------------------------------- geometry helpers
@dataclass
class PosedFrame:
    """One body in the camera frame: vertices (V, 3), BODY_25 keypoints (25, 3), faces (F, 3)."""

    vertices: np.ndarray
    keypoints: np.ndarray
    faces: np.ndarray


def posed_frame(body, t: int, coord_frame: str, world_to_camera: np.ndarray) -> PosedFrame:
    """Frame ``t`` of a BodyParamsNP posed with the full-resolution model, mapped to the camera frame."""
    model = load_body_model(body.model, "full")
    params = params_np_to_torch(body).index(slice(t, t + 1))
    with torch.no_grad():
        out = model(params)
    V = out.vertices[0].double().numpy()
    Kp = out.keypoints[0].double().numpy()
    if coord_frame == "world":
        R, c = world_to_camera[:3, :3], world_to_camera[:3, 3]
        V, Kp = V @ R.T + c, Kp @ R.T + c
    return PosedFrame(vertices=V, keypoints=Kp, faces=model.faces.cpu().numpy())


def _to_camera(points_world: np.ndarray, world_to_camera: np.ndarray) -> np.ndarray:
    return points_world @ world_to_camera[:3, :3].T + world_to_camera[:3, 3]


def result_scene_camera(result: MethodResult, t: int, world_to_camera: np.ndarray) -> np.ndarray | None:
    """(N, 3) the method's deformed scene of frame ``t`` in the camera frame, or None."""
    if result.scene_vertices is None:
        return None
    v = np.asarray(result.scene_vertices[t], np.float64)
    return v if result.coord_frame == "camera" else _to_camera(v, world_to_camera)


def choose_frame(sequences: list[Sequence]) -> FrameChoice:
    """The frame with the largest ground-truth scene displacement (the middle frame of the first
    sequence when nothing moves by more than the deformed-region threshold)."""
    best = (0.0, 0, 0)
    for i, seq in enumerate(sequences):
        if seq.gt is None:
            continue
        disp = np.linalg.norm(np.asarray(seq.gt.scene_vertices, np.float64) - seq.scene.vertices, axis=-1).max(1)
        t = int(disp.argmax())
        if disp[t] > best[0]:
            best = (float(disp[t]), i, t)
    if best[0] > DEFORMED_REGION_THRESHOLD:
        return FrameChoice(best[1], best[2], f"largest ground-truth deformation ({best[0] * 1000:.1f} mm)")
    return FrameChoice(0, len(sequences[0].frames) // 2, "middle frame (no ground-truth deformation)")


# ----------------------------------------------------------------------------- mesh painting
def paint_mesh(image: np.ndarray, vertices_cam: np.ndarray, faces: np.ndarray, K: np.ndarray, dist: np.ndarray,
               face_rgb, alpha: float = 1.0, shade: bool = True) -> np.ndarray:
    """Draw a mesh over an image (painter's algorithm, back faces culled); return the new image.

    image: (H, W, 3) uint8. vertices_cam: (V, 3) OpenCV camera frame. faces: (F, 3), outward
    (counter-clockwise) faces. K: (3, 3); dist: (5,). face_rgb: (3,) or (F, 3) colours in [0, 1].
    alpha: opacity of the mesh over the image.
    """
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"image: expected (H, W, 3) uint8, got {img.dtype} {img.shape}")
    v = np.asarray(vertices_cam, np.float64)
    f = np.asarray(faces, np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"vertices_cam, faces: expected (V, 3) and (F, 3), got {v.shape} and {f.shape}")
    colors = np.broadcast_to(np.asarray(face_rgb, np.float64), (len(f), 3))
    tri = v[f]
    centre = tri.mean(1)
    normal = face_normals(v, f)
    facing = -(normal * centre).sum(1) / np.maximum(np.linalg.norm(centre, axis=1), 1e-12)
    keep = (facing > 0) & (tri[..., 2] > MIN_PROJECT_DEPTH).all(1)
    uv = np.asarray(project_points(v, K, dist), np.float64)
    H, W = img.shape[:2]
    layer = img.copy()
    mask = np.zeros((H, W), np.uint8)
    light = 0.35 + 0.65 * facing if shade else np.ones(len(f))
    rgb = np.clip(colors * light[:, None], 0, 1) * 255
    pts = np.round(uv[f] * 4).astype(np.int32)  # 2 fractional bits: sub-pixel vertex positions
    for i in np.flatnonzero(keep)[np.argsort(-centre[keep, 2], kind="stable")]:
        p = pts[i]
        if (p[:, 0] < 0).all() or (p[:, 1] < 0).all() or (p[:, 0] >= 4 * W).all() or (p[:, 1] >= 4 * H).all():
            continue
        cv2.fillConvexPoly(layer, p, rgb[i].tolist(), lineType=cv2.LINE_AA, shift=2)
        cv2.fillConvexPoly(mask, p, 255, shift=2)
    sel = mask > 0
    out = img.copy()
    out[sel] = np.round((1 - alpha) * img[sel] + alpha * layer[sel]).astype(np.uint8)
    return out


def draw_keypoints(image: np.ndarray, uv: np.ndarray, color, marker: str, visible=None) -> np.ndarray:
    """Draw (K, 2) pixel positions: marker "dot" or "cross"; visible: optional (K,) bool."""
    out = image.copy()
    bgr = tuple(int(255 * c) for c in color)
    scale = max(1, round(min(image.shape[:2]) / 240))
    for k, (u, v) in enumerate(np.asarray(uv, np.float64)):
        if (visible is not None and not visible[k]) or not (np.isfinite(u) and np.isfinite(v)):
            continue
        p = (int(round(u)), int(round(v)))
        if marker == "dot":
            cv2.circle(out, p, 2 * scale, bgr, -1, cv2.LINE_AA)
        else:
            cv2.drawMarker(out, p, bgr, cv2.MARKER_CROSS, 5 * scale, scale, cv2.LINE_AA)
    return out


# ----------------------------------------------------------------------------- figures
def _save(fig: Figure, path: Path) -> Path:
    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=_DPI, bbox_inches="tight")
    return atomic_write_bytes(path, buf.getvalue())


def zoom_intrinsics(K: np.ndarray, box: tuple[int, int, int, int], scale: float) -> np.ndarray:
    """(3, 3) intrinsics of the image crop ``box`` = (u0, v0, u1, v1) resized by ``scale``
    (the pixel-centre convention of cv2.resize: u' = scale (u - u0 + 0.5) - 0.5)."""
    Kz = np.asarray(K, np.float64).copy()
    Kz[:2, :2] *= scale
    Kz[0, 2] = scale * (K[0, 2] - box[0] + 0.5) - 0.5
    Kz[1, 2] = scale * (K[1, 2] - box[1] + 0.5) - 0.5
    return Kz


def _display_scale(width: int, target: int = 480) -> float:
    return max(1.0, target / max(width, 1))


def _grid(n: int, max_cols: int = 3) -> tuple[int, int]:
    cols = min(n, max_cols)
    return math.ceil(n / cols), cols


def overlay_figure(seq: Sequence, t: int, results: dict[str, MethodResult], path: Path) -> Path:
    """Per method (and the ground truth) the projected body mesh and keypoints over frame ``t``'s RGB."""
    cam = seq.camera
    K, dist, w2c = np.asarray(cam.K, np.float64), np.asarray(cam.dist, np.float64), np.asarray(cam.world_to_camera)
    frame = seq.frames[t]
    scale = _display_scale(int(cam.width))
    rgb = np.asarray(frame.rgb, np.uint8)
    rgb = cv2.resize(rgb, (round(rgb.shape[1] * scale), round(rgb.shape[0] * scale)), interpolation=cv2.INTER_LINEAR)
    K = zoom_intrinsics(K, (0, 0, int(cam.width), int(cam.height)), scale)
    det = np.asarray(frame.keypoints, np.float64).copy()
    det[:, :2] = scale * (det[:, :2] + 0.5) - 0.5
    panels: list[tuple[str, PosedFrame | None, tuple]] = [("input + ground truth", None, _GT_COLOR)]
    if seq.gt is not None:
        panels[0] = ("ground truth", posed_frame(seq.gt.body, t, "world", w2c), (0.9, 0.9, 0.9))
    for m in ordered_methods(results):
        panels.append((display_name(m), posed_frame(results[m].body, t, results[m].coord_frame, w2c), method_color(m)))
    rows, cols = _grid(len(panels))
    aspect = rgb.shape[0] / rgb.shape[1]
    fig = Figure(figsize=(4.2 * cols, 4.2 * aspect * rows + 0.4))
    for i, (title, body, color) in enumerate(panels):
        img = rgb
        if body is not None:
            img = paint_mesh(img, body.vertices, body.faces, K, dist, color, alpha=0.65)
            img = draw_keypoints(img, project_points(body.keypoints, K, dist), color, "cross")
        img = draw_keypoints(img, det[:, :2], (1.0, 1.0, 1.0), "dot", visible=det[:, 2] > 0)
        ax = fig.add_subplot(rows, cols, i + 1)
        ax.imshow(img)
        ax.set_title(title, fontsize=10)
        ax.axis("off")
    fig.suptitle(f"{seq.name}, frame {t}: body mesh and keypoints (x) over the input; dots: 2D detections",
                 fontsize=10)
    return _save(fig, path)


def side_axes(world_to_camera: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(camera centre (3,), horizontal unit viewing direction (3,)) in the world frame (z up)."""
    R, c = world_to_camera[:3, :3], world_to_camera[:3, 3]
    centre = -R.T @ c
    forward = R[2].copy()  # the camera's z axis in world coordinates
    forward[2] = 0.0
    n = np.linalg.norm(forward)
    return centre, (forward / n if n > 1e-9 else np.array([1.0, 0.0, 0.0]))


def side_view_figure(seq: Sequence, t: int, results: dict[str, MethodResult], path: Path,
                     max_points: int = 3000) -> Path:
    """Ground truth and each method seen from the side: horizontal distance from the camera along its
    viewing direction (m) against world height z (m); the legend gives each body's mean depth error."""
    w2c = np.asarray(seq.camera.world_to_camera, np.float64)
    c2w = np.linalg.inv(w2c)
    centre, forward = side_axes(w2c)
    rng = np.random.default_rng(0)

    def world(points_cam):
        return points_cam @ c2w[:3, :3].T + c2w[:3, 3]

    def plot(ax, pts, n, **kw):
        pts = pts[rng.permutation(len(pts))[:n]]
        ax.scatter((pts - centre) @ forward, pts[:, 2], rasterized=True, **kw)

    fig = Figure(figsize=(7.5, 5.0))
    ax = fig.add_subplot(1, 1, 1)
    gt = posed_frame(seq.gt.body, t, "world", w2c) if seq.gt is not None else None
    bodies = [(display_name(m), posed_frame(results[m].body, t, results[m].coord_frame, w2c), method_color(m))
              for m in ordered_methods(results)]
    ref = world(gt.vertices if gt is not None else np.concatenate([b.vertices for _, b, _ in bodies]))
    lo, hi = ref.min(0) - 0.6, ref.max(0) + 0.6
    rest = seq.scene.vertices
    near = rest[((rest > lo) & (rest < hi)).all(1)]
    if len(near):
        plot(ax, near, 4 * max_points, s=1, c="0.8", label="rest scene")
    if gt is not None:
        plot(ax, world(gt.vertices), max_points, s=2, color=_GT_COLOR, label="ground truth")
    gt_depth = None if gt is None else float(gt.vertices[:, 2].mean())
    for name, body, color in bodies:
        label = name if gt_depth is None else \
            f"{name} (depth error {1000 * (body.vertices[:, 2].mean() - gt_depth):+.0f} mm)"
        plot(ax, world(body.vertices), max_points, s=2, color=color, alpha=0.6, label=label)
    ax.set_xlabel("distance from the camera along its viewing direction (m)")
    ax.set_ylabel("height z (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(fontsize=8, markerscale=4, loc="best")
    ax.grid(alpha=0.3)
    ax.set_title(f"{seq.name}, frame {t}: side view (depth errors show as horizontal offsets)", fontsize=10)
    return _save(fig, path)


def _map_faces(seq: Sequence, t: int) -> np.ndarray:
    """Scene faces shown in the error maps: those touching the deformed region, or else near the body."""
    rest = seq.scene.vertices
    gt_scene = np.asarray(seq.gt.scene_vertices[t], np.float64)
    show = np.linalg.norm(gt_scene - rest, axis=1) > DEFORMED_REGION_THRESHOLD
    if show.any():
        centre, radius = rest[show].mean(0), np.linalg.norm(rest[show] - rest[show].mean(0), axis=1).max() + 0.15
    else:
        body = np.asarray(seq.gt.vertices[t], np.float64)
        centre, radius = body.mean(0), np.linalg.norm(body - body.mean(0), axis=1).max() + _MAP_RADIUS_M
    show = np.linalg.norm(rest - centre, axis=1) < radius
    return np.flatnonzero(show[seq.scene.faces].all(1))


def deformation_map_figure(seq: Sequence, t: int, results: dict[str, MethodResult], path: Path) -> Path:
    """Colour-coded per-vertex distance (mm) of the scene to its ground truth at frame ``t``: the rest
    mesh ("before") and every method that outputs a deformed scene ("after"), one colour scale."""
    cam = seq.camera
    K, dist, w2c = np.asarray(cam.K, np.float64), np.asarray(cam.dist, np.float64), np.asarray(cam.world_to_camera)
    gt_cam = _to_camera(np.asarray(seq.gt.scene_vertices[t], np.float64), w2c)
    rest_cam = _to_camera(seq.scene.vertices, w2c)
    panels = [("before: rest scene", rest_cam)]
    for m in ordered_methods(results):
        v = result_scene_camera(results[m], t, w2c)
        if v is not None:
            panels.append((f"after: {display_name(m)}", v))
    face_ids = _map_faces(seq, t)
    faces = seq.scene.faces[face_ids]
    errors = [1000 * np.linalg.norm(v - gt_cam, axis=1) for _, v in panels]
    vmax = max(1.0, float(max(e[faces].max() if len(faces) else 0.0 for e in errors)))
    from matplotlib import colormaps

    cmap, norm = colormaps["jet"], Normalize(0.0, vmax)
    shown = np.unique(faces)
    uv = np.asarray(project_points(np.concatenate([gt_cam[shown], rest_cam[shown]]), K, dist))
    H, W = int(cam.height), int(cam.width)
    box = (0, 0, W, H)
    if len(uv):
        (u0, v0), (u1, v1) = uv.min(0), uv.max(0)
        mu, mv = 0.1 * (u1 - u0) + 5, 0.1 * (v1 - v0) + 5
        crop = (int(max(0, u0 - mu)), int(max(0, v0 - mv)), int(min(W, u1 + mu + 1)), int(min(H, v1 + mv + 1)))
        if crop[2] > crop[0] and crop[3] > crop[1]:
            box = crop
    scale = _display_scale(box[2] - box[0], 420)
    Kz = zoom_intrinsics(K, box, scale)
    size = (round(scale * (box[3] - box[1])), round(scale * (box[2] - box[0])))
    rows, cols = _grid(len(panels), 2)
    fig = Figure(figsize=(4.5 * cols + 0.8, 4.0 * rows))
    for i, ((title, verts), err) in enumerate(zip(panels, errors)):
        canvas = np.full(size + (3,), 255, np.uint8)
        colors = cmap(norm(err[faces].mean(1)))[:, :3] if len(faces) else np.zeros((0, 3))
        img = paint_mesh(canvas, verts, faces, Kz, dist, colors, alpha=1.0) if len(faces) else canvas
        ax = fig.add_subplot(rows, cols, i + 1)
        ax.imshow(img)
        region = err[shown] if len(shown) else np.zeros(1)
        ax.set_title(f"{title}\nmean {region.mean():.1f} mm, max {region.max():.1f} mm", fontsize=9)
        ax.axis("off")
    fig.colorbar(ScalarMappable(norm=norm, cmap=cmap), ax=fig.axes, label="distance to ground truth (mm)",
                 shrink=0.8)
    note = "" if len(panels) > 1 else " (no method outputs a deformed scene)"
    fig.suptitle(f"{seq.name}, frame {t}: scene deformation error{note}", fontsize=10, y=1.04)
    return _save(fig, path)


def pje_curves_figure(metrics: dict, path: Path) -> Path:
    """PJE (mm) per frame of every method, one panel per sequence."""
    methods = ordered_methods(metrics["methods"])
    seq_names = sorted({s for m in methods for s in metrics["methods"][m].get("per_frame_pje_mm", {})})
    rows, cols = _grid(max(len(seq_names), 1), 3)
    fig = Figure(figsize=(4.5 * cols, 3.0 * rows))
    for i, name in enumerate(seq_names):
        ax = fig.add_subplot(rows, cols, i + 1)
        for m in methods:
            curve = metrics["methods"][m].get("per_frame_pje_mm", {}).get(name)
            if curve:
                ax.plot(np.arange(len(curve)), curve, marker=".", color=method_color(m), label=display_name(m))
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("frame")
        ax.set_ylabel("PJE (mm)")
        ax.grid(alpha=0.3)
        ax.set_ylim(bottom=0)
    if seq_names:
        fig.axes[0].legend(fontsize=7)
    else:
        fig.add_subplot(1, 1, 1).text(0.5, 0.5, "no ground truth: no PJE", ha="center")
    fig.tight_layout()
    return _save(fig, path)


# ----------------------------------------------------------------------------- the report
def load_method_results(results_roots: dict[str, Path],
                        sequences: list[Sequence]) -> dict[str, dict[str, MethodResult]]:
    """{method: {sequence name: MethodResult}} of the sequences present under each method's root."""
    out: dict[str, dict[str, MethodResult]] = {}
    for method, root in results_roots.items():
        for seq in sequences:
            d = Path(root) / seq.name
            if (d / "result.json").is_file():
                out.setdefault(method, {})[seq.name] = read_results(
                    d, num_frames=len(seq.frames), num_scene_vertices=len(seq.scene.vertices))
    return out


def markdown_report(metrics: dict, figures: dict[str, Path], run_info: dict | None, frame: FrameChoice | None,
                    sequences: list[Sequence], base: Path) -> str:
    """The text of report.md (figures linked relative to ``base``)."""
    info = run_info or {}
    frames = sum(len(s.frames) for s in sequences)
    lines = ["# MoCapDeform benchmark", ""]
    facts = [f"{len(sequences)} sequence(s), {frames} frame(s)"]
    for key in ("preset", "seed", "data"):
        if info.get(key) is not None:
            facts.append(f"{key} `{info[key]}`")
    lines += ["; ".join(facts) + ".", ""]
    if info.get("run_file"):
        lines += [f"Resolved configuration, seed and package versions: [`{info['run_file']}`]({info['run_file']}).", ""]
    lines += ["## Pose accuracy and collisions (layout of the paper's Tables 1-2)", "",
              "PJE, V2V, p.PJE, p.V2V (after Procrustes alignment with scale) in mm, lower is better; non-col: "
              "percentage of body vertices outside the scene (the deformed scene for methods that output one), "
              "higher is better. **Bold**: best, ***bold italic***: second best.", "",
              paper_table(metrics), "",
              "## Scene deformation, contacts and run time", "",
              "Deformation error: mean per-vertex distance (mm) of the scene to its simulated ground truth, over all "
              "scene vertices and over the deformed region (ground-truth displacement above "
              f"{DEFORMED_REGION_THRESHOLD * 1000:.0f} mm); methods that do not deform the scene are scored with "
              "the rest mesh. Contact precision/recall of the body-contact labels against the ground truth "
              "(– where a method outputs no labels).", "",
              extra_table(metrics), ""]
    failures = info.get("failures") or []
    if failures:
        lines += ["## Failures", ""] + [f"- {f['method']} on {f['sequence']}: {f['error']}" for f in failures] + [""]
    if "needs_ground_truth" in metrics:
        lines += ["No ground truth: " + ", ".join(metrics["needs_ground_truth"]) + " could not be scored.", ""]
    captions = {
        "overlay": "Body mesh and keypoints of each method projected over the input frame.",
        "side_view": "Side view: ground truth (dark) and the methods; depth errors show as horizontal offsets.",
        "deformation_error": "Per-vertex scene deformation error before (rest mesh) and after (deformed output).",
        "pje_per_frame": "PJE per frame.",
    }
    if figures:
        lines += ["## Figures", ""]
        if frame is not None:
            lines += [f"Per-frame figures show sequence `{sequences[frame.sequence].name}`, frame {frame.frame} "
                      f"({frame.reason}).", ""]
        if info.get("view_file"):
            lines += [f"3D view of this sequence over time, every method toggleable: [`{info['view_file']}`]"
                      f"({info['view_file']}); open it with `rerun {info['view_file']}` (docs/viewing.md).", ""]
        for name in FIGURES:
            if name in figures:
                rel = Path(figures[name]).relative_to(base).as_posix()
                lines += [f"![{captions[name]}]({rel})", "", f"*{captions[name]}*", ""]
    return "\n".join(lines)


def write_report(out_dir: str | Path, metrics: dict, sequences: list[Sequence],
                 results: dict[str, dict[str, MethodResult]], run_info: dict | None = None) -> ReportFiles:
    """Write ``out_dir/report.md`` and its figures (PNG, same folder).

    metrics: the :func:`validation.evaluate.evaluate` report. sequences: the evaluated sequences
    (with frames and, for the GT figures, ground truth). results: {method: {sequence: MethodResult}}
    (:func:`load_method_results`). run_info: optional facts for the header ("preset", "seed", "data",
    "run_file" (relative path of the resolved config), "failures" [{method, sequence, error}], "view_file"
    (relative path of the Rerun recording of the figures' sequence)).
    """
    if not isinstance(metrics, dict) or "methods" not in metrics:
        raise ValueError(f"metrics: expected the evaluate report {{'methods': ...}}, got {type(metrics).__name__}")
    if not sequences:
        raise ValueError("sequences: expected at least one evaluated sequence, got none")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    figures: dict[str, Path] = {}
    frame = None
    with_gt = [s for s in sequences if s.gt is not None]
    if with_gt:
        frame = choose_frame(with_gt)
        seq = with_gt[frame.sequence]
        per_seq = {m: r[seq.name] for m, r in results.items() if seq.name in r}
        figures["overlay"] = overlay_figure(seq, frame.frame, per_seq, out / "overlay.png")
        figures["side_view"] = side_view_figure(seq, frame.frame, per_seq, out / "side_view.png")
        figures["deformation_error"] = deformation_map_figure(seq, frame.frame, per_seq, out / "deformation_error.png")
        figures["pje_per_frame"] = pje_curves_figure(metrics, out / "pje_per_frame.png")
        sequences = with_gt
    text = markdown_report(metrics, figures, run_info, frame, sequences, out)
    md = atomic_write_bytes(out / "report.md", (text + "\n").encode("utf-8"))
    return ReportFiles(markdown=md, figures=figures)
