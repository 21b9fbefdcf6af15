"""Plug-in methods: the protocol a method from outside this package follows (docs/methods.md).

A plug-in is a callable ``fit(inputs: MethodInputs, config: FitConfig, seed: int) -> MethodEstimate``,
named on the command line as ``package.module:function`` or by the name its package registers in the
entry-point group ``mocapdeform.methods``. :func:`load_plugin` finds it; :func:`check_estimate`
checks what it returned, naming the method, the frame and the field of the first problem.
``mcd.pipeline.resolve_method`` puts the built-in methods first, then these.
"""
from __future__ import annotations

import importlib
import importlib.metadata
from dataclasses import dataclass, fields, replace
from typing import Any, Callable

import numpy as np
import torch

from mcd.body import BodyModel, BodyParams
from mcd.io import FrameInputs, SceneMesh

#: The entry-point group a package registers its methods in (``[project.entry-points."mocapdeform.methods"]``).
ENTRY_POINT_GROUP = "mocapdeform.methods"


@dataclass(frozen=True)
class MethodInputs:
    """One sequence of T frames as a plug-in method sees it, in the camera frame (OpenCV); never the
    ground truth.

    sequence: the sequence's name. frames: T ``mcd.io.FrameInputs`` (rgb (H, W, 3) uint8, depth (H, W),
    person_mask and occluder_mask (H, W) bool, keypoints (25, 3)), read on access.
    keypoints: (T, 25, 3) BODY_25 detections (x, y, confidence; 0: missing). person_masks: (T, H, W) bool.
    K: (3, 3) intrinsics; dist: (5,) k1, k2, p1, p2, k3; image_size: (W, H); world_to_camera: (4, 4).
    scene: the rest scene in the camera frame, repaired as for every method (vertices (N, 3), faces,
        labels, deformable (N,) bool, part_ids).
    gravity: (3,) unit gravity direction in the camera frame.
    frame_gaps: (T,) time from the previous frame in nominal frame periods (1 for evenly spaced frames).
    fps: nominal frame rate. body_model: the configured model (``FitConfig.body``), full resolution;
        the estimate's ``body`` is of this model.
    """

    sequence: str
    frames: list[FrameInputs]
    keypoints: np.ndarray
    person_masks: np.ndarray
    K: np.ndarray
    dist: np.ndarray
    image_size: tuple[int, int]
    world_to_camera: np.ndarray
    scene: SceneMesh
    gravity: np.ndarray
    frame_gaps: np.ndarray
    fps: float
    body_model: BodyModel

    @property
    def num_frames(self) -> int:
        """T, the number of frames."""
        return int(self.keypoints.shape[0])


@dataclass
class MethodEstimate:
    """What a plug-in method returns for a sequence of T frames, in the camera frame.

    body: BodyParams of ``inputs.body_model`` for T frames (shape (T, S), pose (T, P, 3),
        global_orient (T, 3), transl (T, 3); tensors or NumPy arrays, any float dtype), finite on every frame
        (a frame without an estimate carries the flag "failed" and some finite body).
    scene_vertices: (T, N, 3) the deformed scene in the rest mesh's vertex order, or None (scored
        against the rest mesh).
    body_contacts: (T, V) bool body-contact labels, or None.
    flags: T lists of flag strings (docs/results-format.md), or None (no flags).
    losses: T dicts loss name -> finite number, or None.
    """

    body: BodyParams
    scene_vertices: np.ndarray | None = None
    body_contacts: np.ndarray | None = None
    flags: list[list[str]] | None = None
    losses: list[dict[str, float]] | None = None


#: The plug-in signature.
PluginFunction = Callable[[MethodInputs, Any, int], MethodEstimate]


@dataclass(frozen=True)
class PluginMethod:
    """A resolved plug-in: ``name`` as given, ``target`` the ``module:attr`` it loads, the callable."""

    name: str
    target: str
    function: PluginFunction


class PluginOutputError(ValueError):
    """A plug-in returned something outside the protocol; the message names method, frame and field."""


def installed_plugins() -> dict[str, str]:
    """{entry-point name: "module:attr"} of the installed packages' ``mocapdeform.methods``."""
    return {ep.name: ep.value for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP)}


def _import_target(name: str, target: str) -> PluginFunction:
    module_name, _, attr = target.partition(":")
    if not module_name or not attr:
        raise ValueError(f"method {name!r}: expected 'package.module:function', got {target!r}")
    try:
        obj = importlib.import_module(module_name)
    except Exception as exc:  # noqa: BLE001 - any import failure of user code is the same refusal
        raise ValueError(f"method {name!r}: cannot import module {module_name!r} "
                         f"({type(exc).__name__}: {exc})") from exc
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise ValueError(f"method {name!r}: module {module_name!r} has no attribute {attr!r}")
        obj = getattr(obj, part)
    if not callable(obj):
        raise ValueError(f"method {name!r}: {target} is a {type(obj).__name__}, expected a callable "
                         "fit(inputs, config, seed)")
    return obj


def load_plugin(name: str) -> PluginMethod:
    """The plug-in ``name``: ``module:attr``, else an installed entry point; ValueError when neither."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"method: expected a non-empty name, got {name!r}")
    if ":" in name:
        return PluginMethod(name, name, _import_target(name, name))
    plugins = installed_plugins()
    if name not in plugins:
        raise ValueError(f"method {name!r}: not a built-in method, not an installed entry point of group "
                         f"{ENTRY_POINT_GROUP!r} (installed: {sorted(plugins) or 'none'}) and not "
                         "'package.module:function'")
    return PluginMethod(name, plugins[name], _import_target(name, plugins[name]))


# ----------------------------------------------------------------------------- checking an estimate
def _fail(where: str, frame: int | None, field: str, message: str):
    at = "every frame" if frame is None else f"frame {frame}"
    raise PluginOutputError(f"{where}, {at}, field {field!r}: {message}")


def _check_array(where: str, field: str, value, shape: tuple[tuple[str, int], ...]) -> np.ndarray:
    """``value`` as a NumPy array of ``shape`` ((letter, size), ...), finite on every frame. A tensor
    may require grad, live on a GPU or be half precision: what is checked is what is kept."""
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu()
        arr = (value.float() if value.is_floating_point() and value.dtype not in (torch.float32, torch.float64)
               else value).numpy()
    else:
        arr = np.asarray(value)
    expected = "(" + ", ".join(f"{k}={n}" if k else str(n) for k, n in shape) + ")"
    if arr.shape != tuple(n for _, n in shape):
        _fail(where, None, field, f"expected shape {expected}, got {arr.shape}")
    if arr.dtype != bool:
        if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
            _fail(where, None, field, f"expected real numbers, got dtype {arr.dtype}")
        bad = ~np.isfinite(arr.reshape(arr.shape[0], -1)).all(axis=1)
        if bad.any():
            t = int(np.flatnonzero(bad)[0])
            _fail(where, t, field, f"non-finite value {arr[t][~np.isfinite(arr[t])].flat[0]}")
    return arr


def _check_per_frame(where: str, field: str, value, T: int, kind: type) -> list:
    if not isinstance(value, list) or len(value) != T:
        _fail(where, None, field, f"expected a list of T={T} per-frame {kind.__name__}s, got "
                                  f"{type(value).__name__}" + (f" of {len(value)}" if isinstance(value, list) else ""))
    for t, item in enumerate(value):
        if not isinstance(item, kind):
            _fail(where, t, field, f"expected a {kind.__name__}, got {type(item).__name__}")
    return value


def check_estimate(estimate, inputs: MethodInputs, method: str) -> MethodEstimate:
    """Validate a plug-in's estimate against its inputs and return it as checked: NumPy arrays (body
    params as CPU tensors of them), whatever device, dtype or autograd state it came in; raise
    PluginOutputError naming the method, the sequence, the frame and the field of the first problem."""
    where = f"method {method!r} on sequence {inputs.sequence!r}"
    if not isinstance(estimate, MethodEstimate):
        raise PluginOutputError(f"{where}: expected a mcd.methods.MethodEstimate, got {type(estimate).__name__}")
    T, model = inputs.num_frames, inputs.body_model
    if not isinstance(estimate.body, BodyParams):
        _fail(where, None, "body", f"expected mcd.body.BodyParams, got {type(estimate.body).__name__}")
    P = len(model.pose_joint_names)
    body_shapes = {"shape": (("T", T), ("S", model.shape_dim)), "pose": (("T", T), ("P", P), ("", 3)),
                   "global_orient": (("T", T), ("", 3)), "transl": (("T", T), ("", 3))}
    body = BodyParams(*(torch.as_tensor(_check_array(where, f"body.{f.name}", getattr(estimate.body, f.name),
                                                     body_shapes[f.name])) for f in fields(BodyParams)))
    scene = contacts = None
    if estimate.scene_vertices is not None:
        scene = _check_array(where, "scene_vertices", estimate.scene_vertices,
                             (("T", T), ("N", len(inputs.scene.vertices)), ("", 3)))
    if estimate.body_contacts is not None:
        contacts = _check_array(where, "body_contacts", estimate.body_contacts, (("T", T), ("V", model.num_vertices)))
        if contacts.dtype != bool:
            _fail(where, None, "body_contacts", f"expected bool labels, got dtype {contacts.dtype}")
    if estimate.flags is not None:
        for t, frame_flags in enumerate(_check_per_frame(where, "flags", estimate.flags, T, list)):
            if not all(isinstance(f, str) for f in frame_flags):
                _fail(where, t, "flags", f"expected flag strings, got {frame_flags!r}"[:200])
    if estimate.losses is not None:
        for t, frame_losses in enumerate(_check_per_frame(where, "losses", estimate.losses, T, dict)):
            for key, v in frame_losses.items():
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
                    _fail(where, t, f"losses.{key}", f"expected a finite number, got {v!r}")
    return replace(estimate, body=body, scene_vertices=scene, body_contacts=contacts)
