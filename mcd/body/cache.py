"""The Anny model cache: built once per machine (about 3 minutes), loaded in under a second.

``python -m mcd.body.cache`` builds it with a visible message; the setup runs it once.
"""
from __future__ import annotations

import sys
import time


def anny_cache_ready() -> bool:
    """True when the default Anny model data is already cached on this machine."""
    from anny.paths import get_anny_cache_path

    root = get_anny_cache_path()
    return root.exists() and any(root.rglob("build_compact_model_data_*"))


def ensure_anny_cache(stream=sys.stderr) -> None:
    """Build the Anny cache for both resolutions if missing, telling the user it is happening."""
    from mcd.body.anny_body import RESOLUTIONS, load_anny

    if not anny_cache_ready():
        print("[mcd] building the Anny body-model cache (one-off, about 3 minutes)...",
              file=stream, flush=True)
    start = time.perf_counter()
    for resolution in RESOLUTIONS:
        load_anny(resolution)
    print(f"[mcd] Anny body model ready ({time.perf_counter() - start:.1f} s)", file=stream, flush=True)


if __name__ == "__main__":
    ensure_anny_cache()
