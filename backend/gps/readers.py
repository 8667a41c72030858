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
"""

from __future__ import annotations

import csv
import logging
import math
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import date
from pathlib import Path

import numpy as np

from backend.gps.geodesy import GeodeticOrigin, lla_to_enu
from fabslam.core.errors import GpsError, at
from fabslam.core.gnss import nmea_checksum
from fabslam.core.limits import MAX_COORDINATE_M, MAX_TIME_S, first_beyond
from fabslam.core.textio import data_lines

logger = logging.getLogger(__name__)

GPS_FORMATS = ("enu", "latlon", "nmea", "oxts")

# Rough 1-sigma user-equivalent range error (m) per GGA fix quality, so that HDOP * UERE is a
# horizontal 1-sigma: standalone GPS ~3 m, DGPS/SBAS ~1 m, RTK fixed ~2 cm, RTK float ~0.3 m,
# dead reckoning poor. Quality 3 (PPS) is treated as standalone.
NMEA_UERE_M = {1: 3.0, 2: 1.0, 3: 3.0, 4: 0.02, 5: 0.3, 6: 10.0, 7: 10.0, 8: 10.0}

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


# --------------------------------------------------------------------------------------------
# Readers
# --------------------------------------------------------------------------------------------


@dataclass
class _Rows:
    """Mutable accumulator a parser fills; turned into a `GpsLog` by `_finish`."""

    where: list[str] = field(default_factory=list)
    t: list[float] = field(default_factory=list)
    xyz: list[tuple[float, float, float]] = field(default_factory=list)
    sigma: list[float] = field(default_factory=list)
    n_bad_checksum: int = 0
    n_no_fix: int = 0
    n_day_rollovers: int = 0


_TIME_NAMES = ("time", "t", "timestamp", "stamp", "time_s", "seconds")
_SIGMA_NAMES = ("sigma", "sigma_m", "std", "std_m", "accuracy", "hacc", "pos_accuracy")
_ENU_NAMES = (
    ("x", "e", "east", "x_m", "east_m"),
    ("y", "n", "north", "y_m", "north_m"),
    ("z", "u", "up", "z_m", "up_m"),
)
_LLA_NAMES = (
    ("lat", "latitude", "lat_deg"),
    ("lon", "lng", "long", "longitude", "lon_deg"),
)
_ALT_NAMES = ("alt", "altitude", "height", "h", "alt_m", "height_m")


def _norm_header(name: str) -> str:
    """'Time (s)' -> 'time', ' X ' -> 'x': case, blanks and a unit suffix do not matter."""
    return re.split(r"[\[(]", name, maxsplit=1)[0].strip().lower()


def _find(header: list[str], names: Sequence[str]) -> int | None:
    for k, h in enumerate(header):
        if h in names:
            return k
    return None


def _read_text(path: Path) -> list[str]:
    if not path.is_file():
        raise GpsError(f"{path}: no such file")
    try:
        return path.read_text(errors="strict").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise GpsError(f"{path}: cannot read: {exc}") from exc


def _split_row(line: str, delimiter: str | None) -> list[str]:
    if delimiter is None:
        return line.split()
    return [f.strip() for f in next(csv.reader([line], delimiter=delimiter))]


def _csv_table(path: Path) -> tuple[list[str], str, list[tuple[int, list[str]]]]:
    """Header (normalised), the raw header line, and numbered data rows of a delimited file."""
    if not path.is_file():
        raise GpsError(f"{path}: no such file")
    numbered = data_lines(path, GpsError)
    if not numbered:
        raise GpsError(f"{path}: empty file: expected a header line and GPS fixes")
    header_line = numbered[0][1]
    delimiter = next((d for d in (",", ";", "\t") if d in header_line), None)
    header = [_norm_header(h) for h in _split_row(header_line, delimiter)]
    rows = [(k, _split_row(s, delimiter)) for k, s in numbered[1:]]
    return header, header_line, rows


def _table_format(header: list[str]) -> str | None:
    if _find(header, _TIME_NAMES) is None:
        return None
    if all(_find(header, names) is not None for names in _LLA_NAMES):
        return "latlon"
    if all(_find(header, names) is not None for names in _ENU_NAMES):
        return "enu"
    return None


def _parse_table(path: Path, fmt: str) -> _Rows:
    header, header_line, rows = _csv_table(path)
    i_t = _find(header, _TIME_NAMES)
    if fmt == "enu":
        cols = [_find(header, names) for names in _ENU_NAMES]
        expected = "Time,X,Y,Z[,sigma]"
    else:
        cols = [_find(header, names) for names in _LLA_NAMES] + [_find(header, _ALT_NAMES)]
        expected = "time,lat,lon[,alt][,sigma]"
    required = [i_t, *cols] if fmt == "enu" else [i_t, *cols[:2]]
    if any(c is None for c in required):
        raise GpsError(
            f"{path}: missing columns for a {fmt} GPS file: expected a header like "
            f"{expected!r}, found {header_line!r}"
        )
    assert i_t is not None  # `required` above holds it
    i_sigma = _find(header, _SIGMA_NAMES)
    if not rows:
        raise GpsError(f"{path}: header {header_line!r} but no GPS fixes")
    # Only the columns used are parsed, so extra text columns (fix type, date) do no harm.
    used = [c for c in (i_t, *cols, i_sigma) if c is not None]
    out = _Rows()
    for lineno, fields in rows:
        if len(fields) != len(header):
            raise GpsError(
                f"{at(path, lineno)}expected {len(header)} fields as in the header "
                f"{header_line!r}, found {len(fields)}"
            )
        vals: dict[int, float] = {}
        for c in used:
            try:
                vals[c] = float(fields[c])
            except ValueError as exc:
                raise GpsError(
                    f"{at(path, lineno)}non-numeric value {fields[c]!r} in column {header[c]}"
                ) from exc
        bad = [header[c] for c in used if not math.isfinite(vals[c])]
        if bad:
            raise GpsError(f"{at(path, lineno)}non-finite value in column(s) {', '.join(bad)}")
        out.where.append(f"{path}:{lineno}")
        out.t.append(vals[i_t])
        x, y, z = (vals[c] if c is not None else 0.0 for c in cols)
        out.xyz.append((x, y, z))
        out.sigma.append(vals[i_sigma] if i_sigma is not None else math.nan)
    if fmt == "latlon":
        lat = np.array([v[0] for v in out.xyz])
        if np.any(np.abs(lat) > 90.0):
            k = int(np.argmax(np.abs(lat) > 90.0))
            raise GpsError(f"{out.where[k]}: latitude {lat[k]} outside [-90, 90] degrees")
    return out


def _nmea_angle(value: str, hemi: str, deg_digits: int, where: str) -> float:
    """'4807.038','N' (ddmm.mmm) -> 48.1173 degrees; south and west are negative."""
    if hemi not in ("N", "S", "E", "W") or len(value) < deg_digits + 2:
        raise GpsError(f"{where}: malformed NMEA coordinate {value!r},{hemi!r}")
    try:
        deg = float(value[:deg_digits])
        minutes = float(value[deg_digits:])
    except ValueError as exc:
        raise GpsError(f"{where}: malformed NMEA coordinate {value!r}") from exc
    if not (0.0 <= minutes < 60.0) or not math.isfinite(deg):
        raise GpsError(f"{where}: malformed NMEA coordinate {value!r}")
    angle = deg + minutes / 60.0
    return -angle if hemi in ("S", "W") else angle


def _nmea_time_of_day(value: str, where: str) -> float:
    m = re.fullmatch(r"(\d{2})(\d{2})(\d{2}(?:\.\d*)?)", value)
    if m is None:
        raise GpsError(f"{where}: malformed NMEA time {value!r} (expected hhmmss.ss)")
    hh, mm, ss = int(m[1]), int(m[2]), float(m[3])
    if hh > 23 or mm > 59 or ss >= 61.0:
        raise GpsError(f"{where}: NMEA time {value!r} out of range")
    return hh * 3600.0 + mm * 60.0 + ss


def _parse_nmea(path: Path) -> _Rows:
    out = _Rows()
    day = 0
    prev_t: float | None = None
    any_sentence = False
    for lineno, line in enumerate(_read_text(path), 1):
        start = line.find("$")
        if start < 0:
            continue
        sentence = line[start + 1 :].strip()
        any_sentence = True
        body, star, tail = sentence.partition("*")
        checksum_ok = False
        if star and re.fullmatch(r"[0-9A-Fa-f]{2}", tail[:2]):
            checksum_ok = int(tail[:2], 16) == nmea_checksum(body)
        fields = body.split(",")
        if not (len(fields[0]) == 5 and fields[0].endswith("GGA")):
            continue
        if not checksum_ok:
            out.n_bad_checksum += 1
            continue
        where = f"{path}:{lineno}"
        if len(fields) < 10:
            raise GpsError(f"{where}: GGA sentence with {len(fields)} fields, expected 15")
        quality = fields[6].strip()
        if quality in ("", "0"):
            out.n_no_fix += 1
            continue
        if not quality.isdigit():
            raise GpsError(f"{where}: malformed GGA fix quality {quality!r}")
        tod = _nmea_time_of_day(fields[1], where)
        lat = _nmea_angle(fields[2], fields[3], 2, where)
        lon = _nmea_angle(fields[4], fields[5], 3, where)
        try:
            alt = float(fields[9])
            # GGA altitude is above mean sea level; adding the geoid separation (field 11)
            # gives the ellipsoidal height PROJ expects.
            sep = float(fields[11]) if len(fields) > 11 and fields[11].strip() else 0.0
            hdop = float(fields[8]) if fields[8].strip() else math.nan
        except ValueError as exc:
            raise GpsError(f"{where}: malformed GGA number ({exc})") from exc
        if not (math.isfinite(alt) and math.isfinite(sep)):
            raise GpsError(f"{where}: non-finite GGA altitude")
        t = tod + 86400.0 * day
        # A jump back by more than half a day is midnight, not a reordered log.
        if prev_t is not None and t < prev_t - 43200.0:
            day += 1
            out.n_day_rollovers += 1
            t += 86400.0
        prev_t = t
        uere = NMEA_UERE_M.get(int(quality), NMEA_UERE_M[1])
        out.where.append(where)
        out.t.append(t)
        out.xyz.append((lat, lon, alt + sep))
        out.sigma.append(hdop * uere if math.isfinite(hdop) and hdop > 0 else math.nan)
    if not any_sentence:
        raise GpsError(f"{path}: no NMEA sentences ('$...') found")
    if not out.t:
        raise GpsError(
            f"{path}: no usable GGA fixes ({out.n_bad_checksum} with a bad checksum, "
            f"{out.n_no_fix} without a fix)"
        )
    return out


_OXTS_STAMP = re.compile(r"(\d{4})-(\d{2})-(\d{2})[ T](\d{2}):(\d{2}):(\d{2}(?:\.\d*)?)")
# KITTI OXTS data lines: lat lon alt roll pitch yaw vn ve vf vl vu ax ay az af al au wx wy wz
# wf wl wu pos_accuracy vel_accuracy navstat numsats posmode velmode orimode.
_OXTS_FIELDS = 30
_OXTS_POS_ACCURACY = 23


def _oxts_dir(path: Path) -> Path:
    """Accept the drive folder, its oxts/ folder or oxts/data/."""
    if (path / "oxts").is_dir():
        path = path / "oxts"
    if path.name == "data" and (path.parent / "timestamps.txt").is_file():
        path = path.parent
    return path


def _parse_oxts(path: Path) -> _Rows:
    folder = _oxts_dir(path)
    stamps_file = folder / "timestamps.txt"
    data_dir = folder / "data"
    if not stamps_file.is_file() or not data_dir.is_dir():
        raise GpsError(
            f"{path}: not a KITTI OXTS folder: expected oxts/timestamps.txt and oxts/data/*.txt"
        )
    stamps = [(k, s.strip()) for k, s in enumerate(_read_text(stamps_file), 1) if s.strip()]
    files = sorted(data_dir.glob("*.txt"))
    if len(files) != len(stamps):
        raise GpsError(
            f"{folder}: {len(stamps)} timestamps in timestamps.txt but {len(files)} files in data/"
        )
    if not files:
        raise GpsError(f"{folder}: no OXTS records")
    out = _Rows()
    day0: date | None = None
    for (lineno, stamp), data_file in zip(stamps, files, strict=True):
        m = _OXTS_STAMP.fullmatch(stamp)
        if m is None:
            raise GpsError(
                f"{at(stamps_file, lineno)}expected 'YYYY-MM-DD HH:MM:SS.fffffffff', "
                f"found {stamp!r}"
            )
        try:
            d = date(int(m[1]), int(m[2]), int(m[3]))
        except ValueError as exc:
            raise GpsError(f"{at(stamps_file, lineno)}invalid date {stamp!r}") from exc
        day0 = d if day0 is None else day0
        t = (d - day0).days * 86400.0 + int(m[4]) * 3600.0 + int(m[5]) * 60.0 + float(m[6])
        rows = [s for s in _read_text(data_file) if s.strip()]
        if len(rows) != 1:
            raise GpsError(f"{data_file}: expected one line of OXTS values, found {len(rows)}")
        fields = rows[0].split()
        if len(fields) != _OXTS_FIELDS:
            raise GpsError(
                f"{at(data_file, 1)}expected {_OXTS_FIELDS} OXTS values "
                f"(lat lon alt roll pitch yaw ...), found {len(fields)}"
            )
        try:
            vals = [float(f) for f in fields]
        except ValueError as exc:
            raise GpsError(f"{at(data_file, 1)}non-numeric value ({exc})") from exc
        if not all(math.isfinite(v) for v in vals[:3]):
            raise GpsError(f"{at(data_file, 1)}non-finite latitude, longitude or altitude")
        if abs(vals[0]) > 90.0:
            raise GpsError(f"{at(data_file, 1)}latitude {vals[0]} outside [-90, 90] degrees")
        out.where.append(f"{data_file} (timestamps.txt line {lineno})")
        out.t.append(t)
        out.xyz.append((vals[0], vals[1], vals[2]))
        out.sigma.append(vals[_OXTS_POS_ACCURACY])
    return out


def detect_gps_format(path: str | os.PathLike[str]) -> str:
    """Guess the format of a GPS file or folder: one of `GPS_FORMATS`.

    Raises:
        GpsError: the path does not exist or matches no format.
    """
    path = Path(path)
    if path.is_dir():
        return "oxts"
    lines = _read_text(path)
    first = next((s.strip() for s in lines if s.strip() and not s.startswith("#")), None)
    if first is None:
        raise GpsError(f"{path}: empty file: cannot tell the GPS format")
    if "$" in first[:40]:
        return "nmea"
    header, header_line, _ = _csv_table(path)
    fmt = _table_format(header)
    if fmt is None:
        raise GpsError(
            f"{path}: cannot tell the GPS format: expected NMEA sentences or a CSV header like "
            f"'Time,X,Y,Z' or 'time,lat,lon,alt', found {header_line!r}"
        )
    return fmt


def _finish(path: Path, fmt: str, rows: _Rows, origin: GeodeticOrigin | None) -> GpsLog:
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
        rows = _parse_oxts(path)
    elif fmt == "nmea":
        rows = _parse_nmea(path)
    else:
        rows = _parse_table(path, fmt)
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
