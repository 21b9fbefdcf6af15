"""Body models behind one interface: Anny (default, embedded) and SMPL-X (user files)."""
from mcd.body.base import (
    MAIN_JOINTS,
    PART_NAMES,
    BodyModel,
    BodyOutput,
    BodyParams,
    LoadedParams,
    load_params,
    save_params,
    transform_params,
)
from mcd.body.body25 import BODY25_FLIP, BODY25_NAMES


def load_body_model(kind: str = "anny", resolution: str = "full", model_path=None, **kwargs) -> BodyModel:
    """A body model: ``kind`` "anny" (resolution "full"/"low") or "smplx" (``model_path`` required)."""
    if kind == "anny":
        from mcd.body.anny_body import load_anny

        return load_anny(resolution)
    if kind == "smplx":
        from mcd.body.smplx_body import SMPLXBody

        if model_path is None:
            raise ValueError("smplx body model: model_path (folder or .npz file of SMPL-X) is required")
        return SMPLXBody(model_path, **kwargs)
    raise ValueError(f"body model kind: expected 'anny' or 'smplx', got {kind!r}")


__all__ = [
    "BODY25_FLIP", "BODY25_NAMES", "MAIN_JOINTS", "PART_NAMES", "BodyModel", "BodyOutput",
    "BodyParams", "LoadedParams", "load_body_model", "load_params", "save_params", "transform_params",
]
