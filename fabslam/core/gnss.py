"""GNSS conventions shared by the GPS readers (backend) and the synthetic GPS writer
(vo_frontend): the geodetic-to-ENU conversion and the NMEA checksum."""

from __future__ import annotations


def enu_pipeline(lat_deg: float, lon_deg: float, h_m: float) -> str:
    """The PROJ pipeline from (lon deg, lat deg, ellipsoidal h m) on WGS84 to east-north-up
    metres at the origin (lat_deg, lon_deg, h_m): topocentric through ECEF."""
    return (
        "+proj=pipeline "
        "+step +proj=unitconvert +xy_in=deg +xy_out=rad "
        "+step +proj=cart +ellps=WGS84 "
        f"+step +proj=topocentric +ellps=WGS84 +lat_0={lat_deg!r} +lon_0={lon_deg!r} +h_0={h_m!r}"
    )


def nmea_checksum(body: str) -> int:
    """XOR of the characters between '$' and '*' of an NMEA sentence."""
    cs = 0
    for ch in body:
        cs ^= ord(ch)
    return cs
