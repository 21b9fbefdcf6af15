"""The one error type of ``mcd.io``: a file (or in-memory object) that breaks its format."""
from __future__ import annotations

from os import PathLike


class DatasetFormatError(ValueError):
    """A file, or an in-memory structure about to be written, does not match its format.

    The message names where (``file``: a path, or e.g. ``"Sequence 'seq0'"`` before writing),
    which ``field`` (a JSON key path such as ``camera.K``, an npz key, or ``(file)`` when the
    whole file is unreadable), what was ``expected`` and what was ``found``.
    """

    def __init__(self, file: str | PathLike, field: str, expected: str, found: str):
        self.file = str(file)
        self.field = field
        self.expected = expected
        self.found = found
        super().__init__(f"{self.file}: field '{field}': expected {expected}, found {found}")
