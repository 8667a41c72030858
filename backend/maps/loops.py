"""Loop candidates: the record of one place match and what became of it, and loops.csv.

Both a run folder and a map folder store their candidates in this one CSV layout.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Sequence
from dataclasses import dataclass


@dataclass(frozen=True)
class LoopCandidate:
    """One FAB-MAP match and what became of it.

    Attributes:
        query, match: keyframe keys (session, keyframe id): the new view and the place it
            was recognised as.
        query_frame, match_frame: their input frame indices.
        probability: FAB-MAP posterior of the match.
        inliers: verification inliers.
        verified: geometric verification passed.
        accepted: the optimiser kept the closure (False when not verified).
        reason: verification verdict ("ok" or why not), or "rejected by PCM".
        edge_id: id of its loop edge in the graph (-1 when not verified).
    """

    query: tuple[int, int]
    match: tuple[int, int]
    query_frame: int
    match_frame: int
    probability: float
    inliers: int
    verified: bool
    accepted: bool
    reason: str
    edge_id: int = -1



LOOP_FIELDS = ("query_session", "query", "match_session", "match", "query_frame", "match_frame",
               "probability", "inliers", "verified", "accepted", "reason", "edge_id")


def loops_csv(loops: Sequence[LoopCandidate]) -> str:
    """loops.csv text: one row per candidate (keyframe ids and frame indices of both ends)."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(LOOP_FIELDS)
    for c in loops:
        writer.writerow([c.query[0], c.query[1], c.match[0], c.match[1], c.query_frame,
                         c.match_frame, repr(float(c.probability)), c.inliers, int(c.verified),
                         int(c.accepted), c.reason, c.edge_id])
    return buf.getvalue()
