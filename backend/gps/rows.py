"""What every GPS log parser fills (`Rows`) and the checked text read they share.

The parsers are one module per format family (`backend.gps.table`, `.nmea`, `.oxts`);
`backend.gps.readers` turns their rows into a `GpsFixes` record.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from fabslam.core.errors import GpsError


@dataclass
class Rows:
    """Mutable accumulator a parser fills; `backend.gps.readers.load_gps` turns it into a
    `GpsLog`."""

    where: list[str] = field(default_factory=list)
    t: list[float] = field(default_factory=list)
    xyz: list[tuple[float, float, float]] = field(default_factory=list)
    sigma: list[float] = field(default_factory=list)
    n_bad_checksum: int = 0
    n_no_fix: int = 0
    n_day_rollovers: int = 0


def read_text(path: Path) -> list[str]:
    """The lines of a text file; a missing or unreadable file is a GpsError naming it."""
    if not path.is_file():
        raise GpsError(f"{path}: no such file")
    try:
        return path.read_text(errors="strict").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise GpsError(f"{path}: cannot read: {exc}") from exc


__all__ = [
    "Rows",
    "read_text",
]
