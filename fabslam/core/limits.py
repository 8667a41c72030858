"""Magnitudes a value read from a file may have, checked at the edge (readers, alignment).

Each bound is far beyond any real recording yet far inside float64's range, so that squares
and sums of such values never overflow (1e308 in a file used to hang an SVD or turn every
frame into a lost one) and a bad value is reported where it was read.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

# Positions (m): 1e9 m is 150 Earth radii; ECEF coordinates are below 6.4e6 m + altitude.
# Squares (1e18) and sums over 1e8 poses stay far from overflow, and float64 still resolves
# 0.1 um at that magnitude.
MAX_COORDINATE_M = 1e9

# Timestamps (s): 1e10 s after the Unix epoch is the year 2286. Nanosecond stamps (EuRoC's
# 1.4e18) are beyond it and must be converted by the reader.
MAX_TIME_S = 1e10

# g2o vertex ids are parsed as float64; beyond 2**53 consecutive integers are not distinct.
MAX_EXACT_ID = 2**53

# Focal length per image side: fx = 1000 * width is a 0.06 degree field of view, narrower
# than any lens used for visual odometry.
MAX_FOCAL_PER_PX = 1e3

# Stereo baseline (m): car and drone rigs are 0.05-1.5 m; 1 km is no stereo rig.
MAX_BASELINE_M = 1e3


def first_beyond(values: ArrayLike, limit: float) -> int | None:
    """Index (into the flattened array) of the first non-finite or |value| > limit, or None."""
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    bad = np.flatnonzero(~(np.abs(v) <= limit))
    return int(bad[0]) if len(bad) else None
