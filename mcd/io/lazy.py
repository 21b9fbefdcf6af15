"""A frame list that reads each frame from disk when it is accessed."""
from __future__ import annotations

from collections.abc import Callable, Sequence as SequenceABC
from typing import overload

import numpy as np

from mcd.io.structures import FrameInputs


class LazyFrames(SequenceABC):
    """Read-only list of T FrameInputs, each loaded (and validated) by ``loader(t)`` on access.

    keypoints: (T, 25, 3) float32, read up front (small), so code that needs only the
    detections never decodes images. Frames are not cached: each access reads again.
    """

    def __init__(self, loader: Callable[[int], FrameInputs], keypoints: np.ndarray):
        if keypoints.ndim != 3 or keypoints.shape[1:] != (25, 3):
            raise ValueError(f"keypoints: expected shape (T, 25, 3), got {keypoints.shape}")
        self._loader = loader
        self.keypoints = keypoints

    def __len__(self) -> int:
        return self.keypoints.shape[0]

    @overload
    def __getitem__(self, index: int) -> FrameInputs: ...
    @overload
    def __getitem__(self, index: slice) -> list[FrameInputs]: ...

    def __getitem__(self, index):
        if isinstance(index, slice):
            return [self._loader(t) for t in range(*index.indices(len(self)))]
        t = int(index)
        if t < 0:
            t += len(self)
        if not 0 <= t < len(self):
            raise IndexError(f"frame {index} out of range for {len(self)} frames")
        return self._loader(t)

    def __repr__(self) -> str:
        return f"LazyFrames({len(self)} frames)"
