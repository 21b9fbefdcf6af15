"""Versions of the packages that determine a dataset's or a result's content."""
from __future__ import annotations

import importlib.metadata
import platform

import mcd

_DISTRIBUTIONS = ("numpy", "torch", "mujoco", "open3d", "anny", "pyrender")


def package_versions() -> dict[str, str | None]:
    """{"python", "numpy", "torch", "mujoco", "open3d", "anny", "pyrender", "mcd"} -> version
    string, or None for a package that is not installed. Reads metadata, imports nothing heavy."""
    versions: dict[str, str | None] = {"python": platform.python_version()}
    for name in _DISTRIBUTIONS:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = None
    versions["mcd"] = mcd.__version__
    return versions
