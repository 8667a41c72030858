"""GPS logs: readers of four formats, geodetic -> local ENU, one `GpsFixes` record.

Readers (the file edge) turn four formats into one `GpsFixes` record in a local metric ENU
frame (x east, y north, z up):

- ``enu``: CSV with a header ``Time,X,Y,Z`` (case-insensitive; E/N/U and East/North/Up also
  accepted) and an optional sigma column (``sigma``, ``sigma_m``, ``std``, ``accuracy``),
  e.g. the KITTI 00 log in the shared data.
- ``latlon``: CSV with ``time,lat,lon[,alt][,sigma]`` in WGS84 degrees (and metres).
- ``nmea``: NMEA 0183 GGA sentences (any talker: $GPGGA, $GNGGA, ...). The checksum is
  verified: a sentence with a wrong or missing checksum is skipped and counted. Fix quality 0
  (no fix) is skipped and counted. Times are UTC seconds of the day of the first fix; a jump
  back by more than 12 h is taken as midnight and adds a day. HDOP becomes a 1-sigma estimate
  ``HDOP * UERE`` with a rough user-equivalent range error per fix quality (`NMEA_UERE_M`).
- ``oxts``: a KITTI raw OXTS folder (``oxts/timestamps.txt`` and ``oxts/data/*.txt``, 30
  fields a line: lat lon alt roll pitch yaw ...). Times are seconds since midnight of the first
  timestamp's date (the clock of the shared ``00_gps_enu.csv``); ``pos_accuracy`` is the sigma.

Geodetic formats are converted with PROJ (`backend.gps.geodesy`) at an origin: the first fix in
time order unless one is given. Heights are used as the file gives them (ellipsoidal or
above mean sea level): locally the difference is a constant that the rigid alignment absorbs.

Bad input, and the documented repairs:

- NaN or non-numeric values, wrong field counts: `GpsError` naming the file and line.
- Missing columns: `GpsError` naming the file and the header found.
- Unsorted times: the fixes are sorted by time (stable) and the number of fixes that came
  earlier than a preceding fix is reported (`GpsReadReport.n_reordered`).
- Duplicate times: a repeated fix (same time, position within 1 mm) is dropped and counted
  (`n_duplicates_dropped`); two different positions at the same time are a `GpsError` naming
  both lines, since there is no way to tell which one is right.
- Gaps (dropouts) are normal; the largest one is reported (`largest_gap_s`).

The parsers are one module per format family: `backend.gps.table` (enu, latlon),
`backend.gps.nmea` and `backend.gps.oxts`, each filling a `backend.gps.rows.Rows`; this
module detects the format, checks, sorts and converts the rows into the record.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from backend.gps.geodesy import GeodeticOrigin, lla_to_enu
from backend.gps.nmea import NMEA_UERE_M, parse_nmea
from backend.gps.oxts import parse_oxts
from backend.gps.rows import Rows, read_text
from backend.gps.table import csv_table, parse_table, table_format
from fabslam.core.errors import GpsError
from fabslam.core.gnss import nmea_checksum
from fabslam.core.limits import MAX_COORDINATE_M, MAX_TIME_S, first_beyond

logger = logging.getLogger(__name__)

GPS_FORMATS = ("enu", "latlon", "nmea", "oxts")


# Two fixes at the same time whose positions differ by less than this are the same fix.
_DUPLICATE_TOL_M = 1e-3


@dataclass(frozen=True)
class GpsFixes:
    """GPS position fixes in a local metric ENU frame.

    Attributes:
        t: (N,) seconds on the receiver clock, strictly increasing.
        p_gps: (N, 3) metres in a local ENU frame (x east, y north, z up).
        sigma_m: (N,) 1-sigma horizontal position std in metres, or None when unknown.
        source: the file the fixes came from ("" when built in memory).
    """

    t: np.ndarray
    p_gps: np.ndarray
    sigma_m: np.ndarray | None = None
    source: str = ""

    def __post_init__(self) -> None:
        where = f"{self.source}: " if self.source else "GpsFixes: "
        t = np.array(self.t, dtype=np.float64)
        p = np.array(self.p_gps, dtype=np.float64)
        if t.ndim != 1:
            raise GpsError(f"{where}GPS times must have shape (N,), found {t.shape}")
        if p.shape != (t.shape[0], 3):
            raise GpsError(f"{where}GPS positions must have shape ({len(t)}, 3), found {p.shape}")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(p))):
            raise GpsError(f"{where}GPS times and positions must be finite")
        k = first_beyond(p, MAX_COORDINATE_M)
        if k is not None:
            raise GpsError(f"{where}GPS fix {k // 3} is at {p.reshape(-1)[k]:.3g} m, beyond "
                           f"{MAX_COORDINATE_M:g} m from the origin: not a position on Earth")
        k = first_beyond(t, MAX_TIME_S)
        if k is not None:
            raise GpsError(f"{where}GPS fix {k} has time {t[k]:.6g} s, beyond {MAX_TIME_S:g} s "
                           "(the year 2286)")
        if len(t) > 1 and not np.all(np.diff(t) > 0):
            k = int(np.argmax(np.diff(t) <= 0))
            raise GpsError(
                f"{where}GPS times must be strictly increasing; fix {k + 1} at "
                f"t={float(t[k + 1])!r} follows t={float(t[k])!r}"
            )
        sigma = self.sigma_m
        if sigma is not None:
            sigma = np.array(sigma, dtype=np.float64)
            if sigma.shape != t.shape:
                raise GpsError(f"{where}GPS sigma must have shape {t.shape}, found {sigma.shape}")
            if not (np.all(np.isfinite(sigma)) and np.all(sigma > 0)):
                raise GpsError(f"{where}GPS sigma must be finite and positive")
            sigma.setflags(write=False)
        t.setflags(write=False)
        p.setflags(write=False)
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "p_gps", p)
        object.__setattr__(self, "sigma_m", sigma)

    def __len__(self) -> int:
        return int(self.t.shape[0])


@dataclass(frozen=True)
class GpsReadReport:
    """What a reader found and repaired.

    Attributes:
        source: the file or folder read.
        fmt: one of `GPS_FORMATS`.
        n_fixes: fixes in the returned `GpsFixes`.
        n_bad_checksum: NMEA sentences skipped for a wrong or missing checksum.
        n_no_fix: NMEA GGA sentences skipped for fix quality 0.
        n_duplicates_dropped: repeated fixes (same time and position) dropped.
        n_reordered: fixes that came earlier than a preceding fix (the log was sorted).
        n_day_rollovers: NMEA midnight rollovers applied.
        largest_gap_s: largest time between consecutive fixes (s), 0 for fewer than 2.
        largest_gap_at_s: receiver time at which the largest gap starts (s).
        median_dt_s: median time between consecutive fixes (s), 0 for fewer than 2.
        origin: ENU origin for geodetic formats, None for ENU files.
    """

    source: str
    fmt: str
    n_fixes: int
    n_bad_checksum: int = 0
    n_no_fix: int = 0
    n_duplicates_dropped: int = 0
    n_reordered: int = 0
    n_day_rollovers: int = 0
    largest_gap_s: float = 0.0
    largest_gap_at_s: float = 0.0
    median_dt_s: float = 0.0
    origin: GeodeticOrigin | None = None

    def as_dict(self) -> dict[str, object]:
        """JSON-ready summary."""
        d: dict[str, object] = {
            k: getattr(self, k)
            for k in (
                "source",
                "fmt",
                "n_fixes",
                "n_bad_checksum",
                "n_no_fix",
                "n_duplicates_dropped",
                "n_reordered",
                "n_day_rollovers",
                "largest_gap_s",
                "largest_gap_at_s",
                "median_dt_s",
            )
        }
        if self.origin is not None:
            d["origin_lat_lon_h"] = [self.origin.lat_deg, self.origin.lon_deg, self.origin.h_m]
        return d


@dataclass(frozen=True)
class GpsLog:
    """Fixes and the reader's report."""

    fixes: GpsFixes
    report: GpsReadReport


def detect_gps_format(path: str | os.PathLike[str]) -> str:
    """Guess the format of a GPS file or folder: one of `GPS_FORMATS`.

    Raises:
        GpsError: the path does not exist or matches no format.
    """
    path = Path(path)
    if path.is_dir():
        return "oxts"
    lines = read_text(path)
    first = next((s.strip() for s in lines if s.strip() and not s.startswith("#")), None)
    if first is None:
        raise GpsError(f"{path}: empty file: cannot tell the GPS format")
    if "$" in first[:40]:
        return "nmea"
    header, header_line, _ = csv_table(path)
    fmt = table_format(header)
    if fmt is None:
        raise GpsError(
            f"{path}: cannot tell the GPS format: expected NMEA sentences or a CSV header like "
            f"'Time,X,Y,Z' or 'time,lat,lon,alt', found {header_line!r}"
        )
    return fmt


def _finish(path: Path, fmt: str, rows: Rows, origin: GeodeticOrigin | None) -> GpsLog:
    """Sort, drop repeated fixes, convert to ENU and build the log."""
    t = np.asarray(rows.t, dtype=np.float64)
    raw = np.asarray(rows.xyz, dtype=np.float64).reshape(-1, 3)
    sigma = np.asarray(rows.sigma, dtype=np.float64)
    prev_max = np.maximum.accumulate(t)
    n_reordered = int(np.sum(t[1:] < prev_max[:-1]))
    order = np.argsort(t, kind="stable")
    t, raw, sigma = t[order], raw[order], sigma[order]
    where = [rows.where[k] for k in order]

    geodetic = fmt in ("latlon", "nmea", "oxts")
    if geodetic:
        if origin is None:
            origin = GeodeticOrigin(*raw[0])
        p = lla_to_enu(raw, origin)
    else:
        origin = None
        p = raw

    same = np.flatnonzero(np.diff(t) == 0)
    if same.size:
        gap = np.linalg.norm(p[same + 1] - p[same], axis=1)
        if np.any(gap > _DUPLICATE_TOL_M):
            k = int(same[np.argmax(gap > _DUPLICATE_TOL_M)])
            raise GpsError(
                f"{where[k + 1]}: fix at t={float(t[k])!r} repeats the time of {where[k]} with a "
                f"position {gap[gap > _DUPLICATE_TOL_M][0]:.3f} m away (conflicting fixes)"
            )
    keep = np.ones(len(t), dtype=bool)
    keep[same + 1] = False
    t, p, sigma = t[keep], p[keep], sigma[keep]
    n_dup = int(np.sum(~keep))

    has_sigma = bool(np.all(np.isfinite(sigma)) and np.all(sigma > 0))
    if not has_sigma and np.any(np.isfinite(sigma)):
        logger.warning("%s: some sigma values missing or not positive; ignoring sigma", path)

    dt = np.diff(t)
    k_gap = int(np.argmax(dt)) if dt.size else 0
    report = GpsReadReport(
        source=str(path),
        fmt=fmt,
        n_fixes=len(t),
        n_bad_checksum=rows.n_bad_checksum,
        n_no_fix=rows.n_no_fix,
        n_duplicates_dropped=n_dup,
        n_reordered=n_reordered,
        n_day_rollovers=rows.n_day_rollovers,
        largest_gap_s=float(dt[k_gap]) if dt.size else 0.0,
        largest_gap_at_s=float(t[k_gap]) if dt.size else 0.0,
        median_dt_s=float(np.median(dt)) if dt.size else 0.0,
        origin=origin,
    )
    fixes = GpsFixes(t, p, sigma if has_sigma else None, source=str(path))
    return GpsLog(fixes, report)


def load_gps(
    path: str | os.PathLike[str],
    fmt: str | None = None,
    origin: GeodeticOrigin | None = None,
) -> GpsLog:
    """Read a GPS log in any supported format, with a report of what was skipped or repaired.

    Args:
        path: a CSV or NMEA file, or a KITTI OXTS folder.
        fmt: one of `GPS_FORMATS`; detected from the content when None.
        origin: ENU origin for geodetic formats; the first fix (in time order) when None.
            Ignored for ``enu`` files, which are already local.

    Returns:
        The fixes (ENU metres, receiver seconds) and a `GpsReadReport`.

    Raises:
        GpsError: see the module docstring for the cases.
    """
    path = Path(path)
    if not path.exists():
        raise GpsError(f"{path}: no such file or folder")
    fmt = detect_gps_format(path) if fmt is None else fmt
    if fmt not in GPS_FORMATS:
        raise GpsError(f"{path}: unknown GPS format {fmt!r}; expected one of {GPS_FORMATS}")
    if fmt == "oxts":
        rows = parse_oxts(path)
    elif fmt == "nmea":
        rows = parse_nmea(path)
    else:
        rows = parse_table(path, fmt)
    log = _finish(path, fmt, rows, origin)
    r = log.report
    logger.info(
        "%s: %d %s fixes, median spacing %.3f s, largest gap %.3f s at t=%.3f",
        path,
        r.n_fixes,
        fmt,
        r.median_dt_s,
        r.largest_gap_s,
        r.largest_gap_at_s,
    )
    for what, n in (
        ("NMEA sentences with a bad checksum skipped", r.n_bad_checksum),
        ("GGA sentences without a fix skipped", r.n_no_fix),
        ("repeated fixes dropped", r.n_duplicates_dropped),
        ("fixes out of time order (log sorted)", r.n_reordered),
    ):
        if n:
            logger.warning("%s: %d %s", path, n, what)
    return log


def read_gps(
    path: str | os.PathLike[str],
    fmt: str | None = None,
    origin: GeodeticOrigin | None = None,
) -> GpsFixes:
    """Read a GPS log (see `load_gps`; the report is logged) and return its fixes."""
    return load_gps(path, fmt, origin).fixes


__all__ = [
    "GPS_FORMATS",
    "GpsFixes",
    "GpsLog",
    "GpsReadReport",
    "NMEA_UERE_M",
    "detect_gps_format",
    "load_gps",
    "nmea_checksum",
    "read_gps",
]
