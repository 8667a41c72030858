"""Geodetic (WGS84 latitude, longitude, ellipsoidal height) <-> local ENU, via PROJ (pyproj).

The local frame is PROJ's topocentric frame at an origin: x east, y north, z up along the
ellipsoid normal at the origin. It is a rigid transform of ECEF, hence a true Euclidean
frame in which a metric trajectory aligns rigidly (a map projection such as tmerc is not,
its scale varies). Far from the origin z drops below the tangent plane by about
d^2 / (2 R_earth), 8 cm at 1 km, which is the geometry, not an error.

No ellipsoid formulas are written here: PROJ's `cart` (geodetic -> ECEF) and `topocentric`
(ECEF -> ENU) steps do the work.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np

from fabslam.core.errors import GpsError
from fabslam.core.gnss import enu_pipeline

if TYPE_CHECKING:
    from pyproj import Transformer


@dataclass(frozen=True)
class GeodeticOrigin:
    """Origin of a local ENU frame.

    Attributes:
        lat_deg: WGS84 latitude in degrees, in [-90, 90].
        lon_deg: WGS84 longitude in degrees, in [-180, 360).
        h_m: ellipsoidal height in metres.
    """

    lat_deg: float
    lon_deg: float
    h_m: float = 0.0

    def __post_init__(self) -> None:
        vals = (self.lat_deg, self.lon_deg, self.h_m)
        if not all(math.isfinite(float(v)) for v in vals):
            raise GpsError(f"ENU origin must be finite, got {vals}")
        if not -90.0 <= self.lat_deg <= 90.0:
            raise GpsError(f"ENU origin latitude must be in [-90, 90] deg, got {self.lat_deg}")
        if not -180.0 <= self.lon_deg < 360.0:
            raise GpsError(f"ENU origin longitude must be in [-180, 360) deg, got {self.lon_deg}")
        for name in ("lat_deg", "lon_deg", "h_m"):
            object.__setattr__(self, name, float(getattr(self, name)))


@lru_cache(maxsize=16)
def _transformer(lat_deg: float, lon_deg: float, h_m: float) -> Transformer:
    from pyproj import Transformer

    return Transformer.from_pipeline(enu_pipeline(lat_deg, lon_deg, h_m))


def lla_to_enu(lla: np.ndarray, origin: GeodeticOrigin) -> np.ndarray:
    """Convert geodetic coordinates to the local ENU frame at `origin`.

    Args:
        lla: (N, 3) latitude (deg), longitude (deg), ellipsoidal height (m), WGS84.
        origin: the ENU origin.

    Returns:
        (N, 3) float64 positions in metres: x east, y north, z up.

    Raises:
        GpsError: wrong shape, non-finite values, or latitude outside [-90, 90].
    """
    lla = np.asarray(lla, dtype=np.float64)
    if lla.ndim != 2 or lla.shape[1] != 3:
        raise GpsError(f"lla_to_enu: expected (N, 3) lat lon h, got shape {lla.shape}")
    if not np.all(np.isfinite(lla)):
        raise GpsError("lla_to_enu: non-finite latitude, longitude or height")
    if np.any(np.abs(lla[:, 0]) > 90.0):
        raise GpsError("lla_to_enu: latitude outside [-90, 90] degrees")
    tr = _transformer(origin.lat_deg, origin.lon_deg, origin.h_m)
    e, n, u = tr.transform(lla[:, 1], lla[:, 0], lla[:, 2])
    return np.column_stack([e, n, u]).astype(np.float64)


def enu_to_lla(p_enu: np.ndarray, origin: GeodeticOrigin) -> np.ndarray:
    """Inverse of `lla_to_enu`.

    Args:
        p_enu: (N, 3) metres in the ENU frame at `origin`.
        origin: the ENU origin.

    Returns:
        (N, 3) latitude (deg), longitude (deg), ellipsoidal height (m), WGS84.
    """
    from pyproj.enums import TransformDirection

    p_enu = np.asarray(p_enu, dtype=np.float64)
    if p_enu.ndim != 2 or p_enu.shape[1] != 3:
        raise GpsError(f"enu_to_lla: expected (N, 3) east north up, got shape {p_enu.shape}")
    tr = _transformer(origin.lat_deg, origin.lon_deg, origin.h_m)
    lon, lat, h = tr.transform(
        p_enu[:, 0], p_enu[:, 1], p_enu[:, 2], direction=TransformDirection.INVERSE
    )
    return np.column_stack([lat, lon, h]).astype(np.float64)
