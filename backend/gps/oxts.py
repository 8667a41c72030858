"""GPS logs as a KITTI raw OXTS folder (``oxts/timestamps.txt`` and ``oxts/data/*.txt``,
30 fields a line; see `backend.gps.readers`).
"""

from __future__ import annotations

import math
import re
from datetime import date
from pathlib import Path

from backend.gps.rows import Rows, read_text
from fabslam.core.errors import GpsError, at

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


def parse_oxts(path: Path) -> Rows:
    """The fixes of a KITTI raw OXTS folder (the drive folder, its oxts/ or oxts/data/)."""
    folder = _oxts_dir(path)
    stamps_file = folder / "timestamps.txt"
    data_dir = folder / "data"
    if not stamps_file.is_file() or not data_dir.is_dir():
        raise GpsError(
            f"{path}: not a KITTI OXTS folder: expected oxts/timestamps.txt and oxts/data/*.txt"
        )
    stamps = [(k, s.strip()) for k, s in enumerate(read_text(stamps_file), 1) if s.strip()]
    files = sorted(data_dir.glob("*.txt"))
    if len(files) != len(stamps):
        raise GpsError(
            f"{folder}: {len(stamps)} timestamps in timestamps.txt but {len(files)} files in data/"
        )
    if not files:
        raise GpsError(f"{folder}: no OXTS records")
    out = Rows()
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
        rows = [s for s in read_text(data_file) if s.strip()]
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


__all__ = [
    "parse_oxts",
]
