"""Place ground truth: which frames, within and across sessions, see the same place.

Two frames see the same place when their cam0 centres are less than `PLACE_DIST_M` apart and
their optical axes differ by less than `PLACE_HEADING_DEG` (so the views overlap). A pair is a
*revisit* (what loop closing and multi-session merging look for) when the frames belong to
different sessions, or to the same session with at least `REVISIT_TRAVEL_M` driven between
them; otherwise the frames are merely neighbours on one pass.

Frames are numbered globally in session-major order: g = sum of the frame counts of the earlier
sessions + frame index.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

PLACE_DIST_M = 6.0
PLACE_HEADING_DEG = 35.0
REVISIT_TRAVEL_M = 30.0
NOT_SAME, SAME_PASS, REVISIT = 0, 1, 2


@dataclass(frozen=True)
class PlacePairs:
    """Same-place pairs i < j (global frame indices).

    Attributes:
        i, j: (P,) int64 global indices, i < j.
        distance_m: (P,) distance between the cam0 centres (m).
        heading_deg: (P,) absolute heading difference (deg).
        revisit: (P,) bool: a revisit rather than neighbours on one pass.
    """

    i: np.ndarray
    j: np.ndarray
    distance_m: np.ndarray
    heading_deg: np.ndarray
    revisit: np.ndarray


def place_pairs(
    xy: np.ndarray, heading: np.ndarray, session: np.ndarray, travelled_m: np.ndarray
) -> PlacePairs:
    """All same-place pairs.

    Args:
        xy: (N, 2) cam0 positions in the town frame (m).
        heading: (N,) optical-axis headings (rad).
        session: (N,) session index of each frame.
        travelled_m: (N,) distance driven since the session's first frame (m).
    """
    pairs = cKDTree(xy).query_pairs(PLACE_DIST_M, output_type="ndarray")
    if len(pairs) == 0:
        e = np.zeros(0, np.int64)
        return PlacePairs(e, e, np.zeros(0), np.zeros(0), np.zeros(0, bool))
    pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]
    i, j = pairs[:, 0].astype(np.int64), pairs[:, 1].astype(np.int64)
    dpsi = np.abs((heading[i] - heading[j] + np.pi) % (2 * np.pi) - np.pi)
    keep = np.degrees(dpsi) < PLACE_HEADING_DEG
    i, j, dpsi = i[keep], j[keep], dpsi[keep]
    dist = np.linalg.norm(xy[i] - xy[j], axis=1)
    revisit = (session[i] != session[j]) | (
        np.abs(travelled_m[i] - travelled_m[j]) >= REVISIT_TRAVEL_M
    )
    return PlacePairs(i, j, dist, np.degrees(dpsi), revisit)


def place_matrix(n: int, pairs: PlacePairs) -> np.ndarray:
    """(n, n) symmetric uint8 matrix: REVISIT, SAME_PASS (also the diagonal) or NOT_SAME."""
    m = np.zeros((n, n), np.uint8)
    code = np.where(pairs.revisit, REVISIT, SAME_PASS).astype(np.uint8)
    m[pairs.i, pairs.j] = code
    m[pairs.j, pairs.i] = code
    m[np.arange(n), np.arange(n)] = SAME_PASS
    return m
