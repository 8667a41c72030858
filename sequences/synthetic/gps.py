"""A simulated GPS receiver for the synthetic town, and its two log formats.

The receiver measures the position of cam0's optical centre at `gps_rate_hz` on its own clock:
receiver time = sequence time (times.txt) + a per-session offset. A fix is the true position in
a local ENU frame (a rigid transform of the town frame, common to all sessions) plus white noise
(horizontal sigma, twice that vertically), a slow random-walk bias, occasional dropouts (runs of
missing fixes) and a few multipath outliers (tens of metres off).

ENU is the local tangent frame (east, north, up) at a geodetic origin; geodetic coordinates are
converted with pyproj's topocentric conversion through ECEF on WGS84 (`enu_pipeline`), so a
reader that inverts the same conversion recovers the ENU fixes to the printed precision.

Files: ``NN_enu.csv`` (``Time,X,Y,Z``: receiver time (s), east, north, up (m), like KITTI's
``00_gps_enu.csv``; dropouts are missing rows) and ``NN_gga.nmea`` (one ``$GPGGA`` sentence per
epoch; dropouts have fix quality 0 and empty position fields; the altitude field holds the
ellipsoidal height and the geoid separation is 0).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pyproj

from fabslam.core import gnss
from fabslam.core.atomic import write_text_atomic
from fabslam.core.geometry import transform_points
from fabslam.core.gnss import enu_pipeline

OUTLIER_RANGE_M = (15.0, 50.0)
DROPOUT_FIXES = (3, 10)


@dataclass(frozen=True)
class GpsTrack:
    """Fixes of one session.

    Attributes:
        receiver_t: (F,) epoch times on the receiver clock (s), every 1 / rate.
        enu: (F, 3) measured positions (m, ENU); NaN where `valid` is False.
        true_enu: (F, 3) true positions of cam0 (m, ENU).
        valid: (F,) False during dropouts.
        outlier: (F,) True for multipath outliers.
        time_offset_s: receiver time minus sequence time (s).
    """

    receiver_t: np.ndarray
    enu: np.ndarray
    true_enu: np.ndarray
    valid: np.ndarray
    outlier: np.ndarray
    time_offset_s: float


def enu_to_geodetic(
    enu: np.ndarray, origin: tuple[float, float, float]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ENU (N, 3) m at `origin` (lat deg, lon deg, h m) -> (lat deg, lon deg, h m) arrays."""
    tr = pyproj.Transformer.from_pipeline(enu_pipeline(*origin))
    lon, lat, h = tr.transform(enu[:, 0], enu[:, 1], enu[:, 2], direction="INVERSE")
    return np.asarray(lat), np.asarray(lon), np.asarray(h)


def simulate_gps(
    rng: np.random.Generator,
    position_town: Callable[[np.ndarray], np.ndarray],
    duration_s: float,
    T_enu_town: np.ndarray,
    rate_hz: float,
    sigma_m: float,
    bias_walk_m: float,
    dropout_rate: float,
    outlier_rate: float,
) -> GpsTrack:
    """Simulate the receiver over one session.

    Args:
        rng: randomness of the clock offset, noise, bias, dropouts and outliers.
        position_town: callable mapping (M,) sequence times (s) to (M, 3) cam0 positions in
            the town frame (m).
        duration_s: session length (s); fixes cover [0, duration_s].
        T_enu_town: (4, 4) rigid transform from the town frame to ENU.
        rate_hz, sigma_m, bias_walk_m, dropout_rate, outlier_rate: see `TownConfig`.
    """
    # receiver clock: seconds of the day (as in GGA sentences), epochs on whole 1/rate steps
    offset = float(rng.uniform(30000.0, 60000.0))
    dt = 1.0 / rate_hz
    first = np.ceil(offset * rate_hz) / rate_hz
    n = max(1, int(np.floor((offset + duration_s - first) * rate_hz + 1e-9)) + 1)
    receiver_t = first + np.arange(n) * dt
    p_town = np.asarray(position_town(receiver_t - offset))
    true_enu = transform_points(T_enu_town, p_town)
    scale = np.array([1.0, 1.0, 2.0])
    white = rng.standard_normal((n, 3)) * sigma_m * scale
    steps = rng.standard_normal((n, 3)) * bias_walk_m * np.sqrt(dt) * scale
    bias = rng.standard_normal(3) * 0.3 * scale + np.cumsum(steps, axis=0)
    enu = true_enu + white + bias
    outlier = rng.random(n) < outlier_rate
    n_out = int(outlier.sum())
    ang = rng.uniform(0.0, 2 * np.pi, n_out)
    mag = rng.uniform(*OUTLIER_RANGE_M, n_out)
    enu[outlier, 0] += mag * np.cos(ang)
    enu[outlier, 1] += mag * np.sin(ang)
    enu[outlier, 2] += rng.uniform(-10.0, 10.0, n_out)
    valid = np.ones(n, bool)
    k = 0
    while k < n:
        if rng.random() < dropout_rate:
            length = int(rng.integers(DROPOUT_FIXES[0], DROPOUT_FIXES[1] + 1))
            valid[k : k + length] = False
            k += length
        else:
            k += 1
    outlier &= valid
    enu[~valid] = np.nan
    return GpsTrack(receiver_t, enu, true_enu, valid, outlier, offset)


def write_enu_csv(path: str | os.PathLike[str], track: GpsTrack) -> None:
    """Write the valid fixes as ``Time,X,Y,Z`` (receiver time s, ENU m); atomic."""
    lines = ["Time,X,Y,Z"]
    for t, (x, y, z) in zip(track.receiver_t[track.valid], track.enu[track.valid], strict=True):
        lines.append(f"{t:.6f},{x:.6f},{y:.6f},{z:.6f}")
    write_text_atomic(path, "\n".join(lines) + "\n")


def nmea_checksum(body: str) -> str:
    """XOR of the characters between '$' and '*', as two upper-case hex digits."""
    return f"{gnss.nmea_checksum(body):02X}"


def gga_sentence(
    t_receiver: float, lat: float | None, lon: float | None, h: float | None, n_sats: int,
    hdop: float,
) -> str:
    """One ``$GPGGA`` sentence; lat/lon/h None gives a no-fix sentence (quality 0)."""
    tod = t_receiver % 86400.0
    hh, rem = divmod(tod, 3600.0)
    mm, ss = divmod(rem, 60.0)
    stamp = f"{int(hh):02d}{int(mm):02d}{ss:06.3f}"
    if lat is None or lon is None or h is None:
        body = f"GPGGA,{stamp},,,,,0,00,,,M,,M,,"
    else:
        lat_s = _ddmm(abs(lat), 2)
        lon_s = _ddmm(abs(lon), 3)
        body = (
            f"GPGGA,{stamp},{lat_s},{'N' if lat >= 0 else 'S'},{lon_s},{'E' if lon >= 0 else 'W'},"
            f"1,{n_sats:02d},{hdop:.1f},{h:.3f},M,0.000,M,,"
        )
    return f"${body}*{nmea_checksum(body)}"


def _ddmm(deg: float, width: int) -> str:
    """Degrees as NMEA ``d..dmm.mmmmmmm`` (minutes rounded first, so 60.0000000 never shows)."""
    whole = int(deg)
    minutes = round((deg - whole) * 60.0, 7)
    if minutes >= 60.0:
        whole, minutes = whole + 1, minutes - 60.0
    return f"{whole:0{width}d}{minutes:010.7f}"


def write_gga(
    path: str | os.PathLike[str], track: GpsTrack, origin: tuple[float, float, float],
    rng: np.random.Generator,
) -> None:
    """Write every epoch as a GGA sentence (dropouts as quality-0 sentences); atomic."""
    good = np.where(track.valid[:, None], track.enu, 0.0)
    lat, lon, h = enu_to_geodetic(good, origin)
    n_sats = rng.integers(7, 13, len(track.receiver_t))
    hdop = rng.uniform(0.7, 1.6, len(track.receiver_t))
    lines = []
    for k, t in enumerate(track.receiver_t):
        if track.valid[k]:
            lines.append(gga_sentence(t, lat[k], lon[k], h[k], int(n_sats[k]), hdop[k]))
        else:
            lines.append(gga_sentence(t, None, None, None, 0, 0.0))
    write_text_atomic(path, "\r\n".join(lines) + "\r\n")


def random_T_enu_town(rng: np.random.Generator) -> np.ndarray:
    """A random rigid transform town -> ENU: a yaw about up and an offset of a few hundred m."""
    th = float(rng.uniform(0.0, 2 * np.pi))
    T = np.eye(4)
    T[:2, :2] = [[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]]
    T[:3, 3] = [rng.uniform(-400.0, 400.0), rng.uniform(-400.0, 400.0), rng.uniform(-2.0, 2.0)]
    return T
