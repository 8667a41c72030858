"""GPS logs as NMEA 0183 GGA sentences (any talker): checksums verified, fixes without a
fix skipped and counted, UTC times of day with midnight rollovers, HDOP * UERE as the sigma
(see `backend.gps.readers`).
"""

from __future__ import annotations

import math
import re
from pathlib import Path

from backend.gps.rows import Rows, read_text
from fabslam.core.errors import GpsError
from fabslam.core.gnss import nmea_checksum

# Rough 1-sigma user-equivalent range error (m) per GGA fix quality, so that HDOP * UERE is a
# horizontal 1-sigma: standalone GPS ~3 m, DGPS/SBAS ~1 m, RTK fixed ~2 cm, RTK float ~0.3 m,
# dead reckoning poor. Quality 3 (PPS) is treated as standalone.
NMEA_UERE_M = {1: 3.0, 2: 1.0, 3: 3.0, 4: 0.02, 5: 0.3, 6: 10.0, 7: 10.0, 8: 10.0}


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


def parse_nmea(path: Path) -> Rows:
    """The GGA fixes of an NMEA log (bad checksums and no-fix sentences skipped and
    counted in the rows)."""
    out = Rows()
    day = 0
    prev_t: float | None = None
    any_sentence = False
    for lineno, line in enumerate(read_text(path), 1):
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


__all__ = [
    "NMEA_UERE_M",
    "parse_nmea",
]
