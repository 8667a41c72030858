"""GPS logs as delimited tables: the ``enu`` (``Time,X,Y,Z``) and ``latlon``
(``time,lat,lon[,alt][,sigma]``) CSV formats; column names are matched case-insensitively,
blanks and a unit suffix ignored (see `backend.gps.readers` for the formats).
"""

from __future__ import annotations

import csv
import math
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from backend.gps.rows import Rows
from fabslam.core.errors import GpsError, at
from fabslam.core.textio import data_lines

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


def _split_row(line: str, delimiter: str | None) -> list[str]:
    if delimiter is None:
        return line.split()
    return [f.strip() for f in next(csv.reader([line], delimiter=delimiter))]


def csv_table(path: Path) -> tuple[list[str], str, list[tuple[int, list[str]]]]:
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


def table_format(header: list[str]) -> str | None:
    """"latlon" or "enu" for a normalised header with those columns and a time, else None."""
    if _find(header, _TIME_NAMES) is None:
        return None
    if all(_find(header, names) is not None for names in _LLA_NAMES):
        return "latlon"
    if all(_find(header, names) is not None for names in _ENU_NAMES):
        return "enu"
    return None


def parse_table(path: Path, fmt: str) -> Rows:
    """The rows of an ``enu`` or ``latlon`` CSV log (`fmt`); bad values are a GpsError naming
    the file and line."""
    header, header_line, rows = csv_table(path)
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
    out = Rows()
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


__all__ = [
    "csv_table",
    "parse_table",
    "table_format",
]
