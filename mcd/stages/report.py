"""Per-frame diagnostics of a fit result, under the names the result files carry.

Every stage and baseline result returns one :class:`FrameReport` per frame from its own
``frame_reports()``; :mod:`mcd.pipeline` only merges them into ``diagnostics.json``
(docs/results-format.md lists the keys).
"""
from __future__ import annotations

from dataclasses import dataclass, field

__all__ = ["FrameReport", "merge_reports"]


@dataclass
class FrameReport:
    """One frame's diagnostics: flags (condition names) and losses (name -> final value), both
    already carrying their stage prefix (``stage2_un``, ``prox_contact``...)."""

    flags: list[str] = field(default_factory=list)
    losses: dict[str, float] = field(default_factory=dict)


def merge_reports(first: list[FrameReport], *later: list[FrameReport]) -> list[FrameReport]:
    """Per frame, the flags of every report list in order and the union of their losses; raises
    ValueError when the lists cover different numbers of frames."""
    for reports in later:
        if len(reports) != len(first):
            raise ValueError(f"reports: expected {len(first)} frames in every list, got {len(reports)}")
    out = []
    for t, report in enumerate(first):
        merged = FrameReport(list(report.flags), dict(report.losses))
        for reports in later:
            merged.flags.extend(reports[t].flags)
            merged.losses.update(reports[t].losses)
        out.append(merged)
    return out
