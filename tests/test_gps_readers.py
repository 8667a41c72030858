"""GPS readers: round trips on small files, geodetic accuracy, bad input and repairs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from pyproj import Geod

from backend.gps.geodesy import GeodeticOrigin, enu_to_lla, lla_to_enu
from backend.gps.readers import GpsFixes, detect_gps_format, load_gps, nmea_checksum, read_gps
from fabslam.core.errors import GpsError

# Karlsruhe, where KITTI was recorded.
LAT0, LON0, H0 = 49.011212, 8.422885, 112.0
WGS84 = Geod(ellps="WGS84")


def _offset_lla(dist_m: np.ndarray, az_deg: np.ndarray, dh_m: np.ndarray) -> np.ndarray:
    """Points at geodesic distances and azimuths from the origin (pyproj.Geod, not ENU)."""
    n = len(dist_m)
    lon, lat, _ = WGS84.fwd(np.full(n, LON0), np.full(n, LAT0), az_deg, dist_m)
    return np.column_stack([lat, lon, H0 + dh_m])


# ------------------------------------------------------------------ geodesy


def test_point_100m_north_is_0_100_0() -> None:
    origin = GeodeticOrigin(LAT0, LON0, H0)
    lla = _offset_lla(np.array([100.0, 100.0]), np.array([0.0, 90.0]), np.zeros(2))
    p = lla_to_enu(lla, origin)
    # The tangent plane and the geodesic differ by < 1 mm at 100 m (z drops d^2 / 2R = 0.8 mm).
    np.testing.assert_allclose(p[0], [0.0, 100.0, 0.0], atol=0.02)
    np.testing.assert_allclose(p[1], [100.0, 0.0, 0.0], atol=0.02)
    assert -0.002 < p[0, 2] < 0.0


def test_height_is_up_and_origin_is_zero() -> None:
    origin = GeodeticOrigin(LAT0, LON0, H0)
    p = lla_to_enu(np.array([[LAT0, LON0, H0], [LAT0, LON0, H0 + 10.0]]), origin)
    np.testing.assert_allclose(p, [[0, 0, 0], [0, 0, 10.0]], atol=1e-6)


def test_enu_lla_round_trip() -> None:
    rng = np.random.default_rng(3)
    origin = GeodeticOrigin(LAT0, LON0, H0)
    p = rng.uniform(-2000, 2000, size=(20, 3))
    np.testing.assert_allclose(lla_to_enu(enu_to_lla(p, origin), origin), p, atol=1e-6)


def test_origin_validated() -> None:
    with pytest.raises(GpsError, match="latitude must be in"):
        GeodeticOrigin(91.0, 0.0)
    with pytest.raises(GpsError, match="finite"):
        GeodeticOrigin(float("nan"), 0.0)


# ------------------------------------------------------------------ GpsFixes


def test_gps_fixes_validation() -> None:
    with pytest.raises(GpsError, match="strictly increasing"):
        GpsFixes(np.array([0.0, 1.0, 1.0]), np.zeros((3, 3)))
    with pytest.raises(GpsError, match=r"shape \(2, 3\)"):
        GpsFixes(np.array([0.0, 1.0]), np.zeros((2, 2)))
    with pytest.raises(GpsError, match="finite"):
        GpsFixes(np.array([0.0, np.nan]), np.zeros((2, 3)))
    with pytest.raises(GpsError, match="sigma must be finite and positive"):
        GpsFixes(np.array([0.0, 1.0]), np.zeros((2, 3)), np.array([1.0, 0.0]))
    t = np.array([0.0, 1.0])
    fixes = GpsFixes(t, np.zeros((2, 3)), source="x.csv")
    t[0] = -5.0
    assert fixes.t[0] == 0.0, "GpsFixes must own a copy of its arrays"
    assert not fixes.t.flags.writeable


# ------------------------------------------------------------------ ENU CSV


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_enu_csv_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    t = 46534.0 + np.cumsum(rng.uniform(0.9, 1.1, 12))
    p = rng.normal(scale=50.0, size=(12, 3))
    lines = ["Time,X,Y,Z"] + [
        f"{a:.9f},{x:.9f},{y:.9f},{z:.9f}" for a, (x, y, z) in zip(t, p, strict=True)
    ]
    f = _write(tmp_path / "g.csv", "\n".join(lines) + "\n")
    assert detect_gps_format(f) == "enu"
    fixes = read_gps(f)
    np.testing.assert_allclose(fixes.t, t, rtol=0, atol=1e-9)
    np.testing.assert_allclose(fixes.p_gps, p, atol=1e-9)
    assert fixes.sigma_m is None
    assert fixes.source == str(f)


def test_enu_csv_lower_case_with_sigma_and_units(tmp_path: Path) -> None:
    f = _write(
        tmp_path / "g.csv",
        "# exported by a logger\ntime (s), e, n, u, sigma\n0.0, 1, 2, 3, 0.5\n1.0, 4, 5, 6, 0.7\n",
    )
    fixes = read_gps(f, "enu")
    np.testing.assert_allclose(fixes.p_gps, [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_allclose(fixes.sigma_m, [0.5, 0.7])


def test_enu_csv_nan_names_file_and_line(tmp_path: Path) -> None:
    f = _write(tmp_path / "g.csv", "Time,X,Y,Z\n0,1,2,3\n1,nan,2,3\n")
    with pytest.raises(GpsError, match=r"g\.csv:3: non-finite value in column\(s\) x"):
        read_gps(f)


def test_enu_csv_non_numeric_and_field_count(tmp_path: Path) -> None:
    f = _write(tmp_path / "a.csv", "Time,X,Y,Z\n0,1,2,3\n1,oops,2,3\n")
    with pytest.raises(GpsError, match=r"a\.csv:3: non-numeric"):
        read_gps(f)
    f = _write(tmp_path / "b.csv", "Time,X,Y,Z\n0,1,2,3\n1,2,3\n")
    with pytest.raises(GpsError, match=r"b\.csv:3: expected 4 fields"):
        read_gps(f)


def test_missing_columns_names_file_and_header(tmp_path: Path) -> None:
    f = _write(tmp_path / "g.csv", "Time,X,Y\n0,1,2\n")
    with pytest.raises(GpsError, match=r"g\.csv: cannot tell the GPS format.*'Time,X,Y'"):
        read_gps(f)
    with pytest.raises(GpsError, match=r"g\.csv: missing columns for a enu GPS file.*'Time,X,Y'"):
        read_gps(f, "enu")


def test_unsorted_and_duplicate_times_are_repaired_and_reported(tmp_path: Path) -> None:
    f = _write(
        tmp_path / "g.csv",
        "Time,X,Y,Z\n0,0,0,0\n2,2,0,0\n1,1,0,0\n2,2,0,0\n3,3,0,0\n3,3,0.0001,0\n",
    )
    log = load_gps(f)
    np.testing.assert_array_equal(log.fixes.t, [0, 1, 2, 3])
    np.testing.assert_array_equal(log.fixes.p_gps[:, 0], [0, 1, 2, 3])
    assert log.report.n_reordered == 1
    assert log.report.n_duplicates_dropped == 2


def test_conflicting_duplicate_times_name_both_lines(tmp_path: Path) -> None:
    f = _write(tmp_path / "g.csv", "Time,X,Y,Z\n0,0,0,0\n1,1,0,0\n1,5,0,0\n")
    with pytest.raises(GpsError, match=r"g\.csv:4: fix at t=1\.0 repeats the time of .*g\.csv:3"):
        read_gps(f)


def test_largest_gap_reported(tmp_path: Path) -> None:
    t = [0.0, 1.0, 2.0, 9.5, 10.5, 11.5]
    f = _write(tmp_path / "g.csv", "Time,X,Y,Z\n" + "".join(f"{v},{v},0,0\n" for v in t))
    r = load_gps(f).report
    assert r.largest_gap_s == pytest.approx(7.5)
    assert r.largest_gap_at_s == pytest.approx(2.0)
    assert r.median_dt_s == pytest.approx(1.0)
    assert r.n_fixes == 6


def test_unknown_format_and_missing_file(tmp_path: Path) -> None:
    f = _write(tmp_path / "g.csv", "Time,X,Y,Z\n0,0,0,0\n")
    with pytest.raises(GpsError, match="unknown GPS format 'kml'"):
        read_gps(f, "kml")
    with pytest.raises(GpsError, match="no such file"):
        read_gps(tmp_path / "absent.csv")
    with pytest.raises(GpsError, match="empty file"):
        read_gps(_write(tmp_path / "e.csv", "\n# nothing\n"))


# ------------------------------------------------------------------ lat/lon CSV


def test_latlon_csv_matches_geodesic_distances(tmp_path: Path) -> None:
    dist = np.array([0.0, 50.0, 100.0, 200.0, 300.0])
    az = np.array([0.0, 0.0, 45.0, 90.0, 200.0])
    dh = np.array([0.0, 1.0, 2.0, -3.0, 0.5])
    lla = _offset_lla(dist, az, dh)
    rows = [f"{k * 0.5},{la:.10f},{lo:.10f},{h:.4f}" for k, (la, lo, h) in enumerate(lla)]
    f = _write(tmp_path / "ll.csv", "time,lat,lon,alt\n" + "\n".join(rows) + "\n")
    assert detect_gps_format(f) == "latlon"
    log = load_gps(f)
    o = log.report.origin
    assert o is not None
    np.testing.assert_allclose([o.lat_deg, o.lon_deg, o.h_m], lla[0], rtol=0, atol=1e-9)
    p = log.fixes.p_gps
    az_r = np.radians(az)
    np.testing.assert_allclose(p[:, 0], dist * np.sin(az_r), atol=0.03)
    np.testing.assert_allclose(p[:, 1], dist * np.cos(az_r), atol=0.03)
    # Height above the tangent plane: dh minus the curvature drop d^2 / (2 R).
    np.testing.assert_allclose(p[:, 2], dh - dist**2 / (2 * 6.371e6), atol=0.01)


def test_latlon_csv_given_origin_and_no_altitude(tmp_path: Path) -> None:
    lla = _offset_lla(np.array([10.0, 20.0]), np.array([0.0, 0.0]), np.zeros(2))
    rows = [f"{k},{la:.10f},{lo:.10f}" for k, (la, lo, _) in enumerate(lla)]
    f = _write(tmp_path / "ll.csv", "Timestamp,Latitude,Longitude\n" + "\n".join(rows) + "\n")
    fixes = read_gps(f, origin=GeodeticOrigin(LAT0, LON0, 0.0))
    np.testing.assert_allclose(fixes.p_gps[:, 1], [10.0, 20.0], atol=0.01)


def test_latlon_out_of_range_latitude(tmp_path: Path) -> None:
    f = _write(tmp_path / "ll.csv", "time,lat,lon\n0,49.0,8.4\n1,95.0,8.4\n")
    with pytest.raises(GpsError, match=r"ll\.csv:3: latitude 95\.0 outside"):
        read_gps(f)


# ------------------------------------------------------------------ NMEA


def _dm(angle: float, deg_digits: int, pos: str, neg: str) -> tuple[str, str]:
    a = abs(angle)
    deg = int(a)
    return f"{deg:0{deg_digits}d}{(a - deg) * 60:010.7f}", pos if angle >= 0 else neg


def _gga(
    talker: str,
    hhmmss: str,
    lat: float,
    lon: float,
    q: int,
    hdop: float,
    alt: float,
    sep: float = 47.5,
) -> str:
    la, ns = _dm(lat, 2, "N", "S")
    lo, ew = _dm(lon, 3, "E", "W")
    body = f"{talker}GGA,{hhmmss},{la},{ns},{lo},{ew},{q},08,{hdop:.1f},{alt:.3f},M,{sep},M,,"
    return f"${body}*{nmea_checksum(body):02X}"


def test_nmea_checksum_known_sentence() -> None:
    # The classic example from the NMEA 0183 literature.
    body = "GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,"
    assert nmea_checksum(body) == 0x47


def test_nmea_round_trip_with_skips_and_midnight(tmp_path: Path) -> None:
    lla = _offset_lla(np.array([0.0, 10.0, 20.0, 30.0]), np.zeros(4), np.zeros(4))
    sep = 47.5
    good = [
        _gga("GP", "235958.50", lla[0, 0], lla[0, 1], 1, 0.9, H0 - sep),
        _gga("GN", "235959.50", lla[1, 0], lla[1, 1], 2, 1.2, H0 - sep),
        _gga("GP", "000000.50", lla[2, 0], lla[2, 1], 4, 0.8, H0 - sep),
        _gga("GN", "000001.50", lla[3, 0], lla[3, 1], 1, 2.0, H0 - sep),
    ]
    bad_checksum = _gga("GP", "000001.00", 10.0, 10.0, 1, 1.0, 0.0)
    bad_checksum = bad_checksum[:-2] + f"{(int(bad_checksum[-2:], 16) ^ 0x01):02X}"
    no_fix = _gga("GP", "000001.20", 10.0, 10.0, 0, 1.0, 0.0)
    lines = [
        good[0],
        "$GPRMC,235958.50,A,4900.6727,N,00825.3731,E,0.0,0.0,010124,,,A*00",
        good[1],
        bad_checksum,
        "1700000000.1 " + good[2],  # a logger's own timestamp before the sentence
        no_fix,
        "$GPGGA,000001.30,4900.0,N,00800.0,E,1,08,1.0,100.0,M,47.5,M,,",  # no checksum
        good[3],
    ]
    f = _write(tmp_path / "log.nmea", "\n".join(lines) + "\n")
    assert detect_gps_format(f) == "nmea"
    log = load_gps(f)
    r = log.report
    assert (r.n_fixes, r.n_bad_checksum, r.n_no_fix, r.n_day_rollovers) == (4, 2, 1, 1)
    np.testing.assert_allclose(log.fixes.t, [86398.5, 86399.5, 86400.5, 86401.5])
    np.testing.assert_allclose(log.fixes.p_gps[:, 1], [0.0, 10.0, 20.0, 30.0], atol=0.01)
    np.testing.assert_allclose(log.fixes.p_gps[:, [0, 2]], 0.0, atol=0.01)
    # sigma = HDOP x UERE(quality): standalone 3 m, DGPS 1 m, RTK fixed 2 cm.
    np.testing.assert_allclose(log.fixes.sigma_m, [2.7, 1.2, 0.016, 6.0])
    assert r.origin is not None and r.origin.h_m == pytest.approx(H0)


def test_nmea_without_usable_fix(tmp_path: Path) -> None:
    f = _write(tmp_path / "x.nmea", _gga("GP", "120000.00", 49.0, 8.4, 0, 1.0, 0.0) + "\n")
    with pytest.raises(GpsError, match=r"no usable GGA fixes \(0 with a bad checksum, 1 without"):
        read_gps(f)


def test_nmea_malformed_field_with_valid_checksum(tmp_path: Path) -> None:
    body = "GPGGA,12xx00.00,4900.0000000,N,00825.0000000,E,1,08,1.0,100.0,M,47.5,M,,"
    f = _write(tmp_path / "x.nmea", f"${body}*{nmea_checksum(body):02X}\n")
    with pytest.raises(GpsError, match=r"x\.nmea:1: malformed NMEA time '12xx00\.00'"):
        read_gps(f)


# ------------------------------------------------------------------ KITTI OXTS


def _oxts_line(lat: float, lon: float, alt: float, pos_acc: float) -> str:
    vals = [lat, lon, alt] + [0.0] * 20 + [pos_acc, 0.1, 4, 10, 5, 5, 6]
    return " ".join(f"{v:.12g}" for v in vals) + "\n"


def _oxts_folder(root: Path, stamps: list[str], lla: np.ndarray, acc: list[float]) -> Path:
    data = root / "drive" / "oxts" / "data"
    data.mkdir(parents=True)
    (data.parent / "timestamps.txt").write_text("\n".join(stamps) + "\n")
    for k, ((la, lo, h), a) in enumerate(zip(lla, acc, strict=True)):
        (data / f"{k:010d}.txt").write_text(_oxts_line(la, lo, h, a))
    return root / "drive"


def test_oxts_folder_round_trip(tmp_path: Path) -> None:
    lla = _offset_lla(np.array([0.0, 5.0, 10.0]), np.array([0.0, 90.0, 90.0]), np.zeros(3))
    stamps = [
        "2011-10-03 23:59:59.900000000",
        "2011-10-03 23:59:59.999999999",
        "2011-10-04 00:00:00.100000123",
    ]
    drive = _oxts_folder(tmp_path, stamps, lla, [0.4, 0.5, 0.6])
    for path in (drive, drive / "oxts", drive / "oxts" / "data"):
        assert detect_gps_format(path) == "oxts"
        fixes = read_gps(path)
        np.testing.assert_allclose(
            fixes.t, [86399.9, 86399.999999999, 86400.100000123], rtol=0, atol=1e-7
        )
        np.testing.assert_allclose(fixes.p_gps[:, 0], [0.0, 5.0, 10.0], atol=0.01)
        np.testing.assert_allclose(fixes.sigma_m, [0.4, 0.5, 0.6])


def test_oxts_bad_inputs(tmp_path: Path) -> None:
    lla = np.array([[49.0, 8.4, 100.0], [49.0, 8.4001, 100.0]])
    drive = _oxts_folder(tmp_path, ["2011-10-03 12:00:00.0"], lla, [0.3, 0.3])
    with pytest.raises(GpsError, match="1 timestamps in timestamps.txt but 2 files in data/"):
        read_gps(drive)
    (drive / "oxts" / "timestamps.txt").write_text("2011-10-03 12:00:00.0\n12:00:01\n")
    with pytest.raises(GpsError, match=r"timestamps\.txt:2: expected 'YYYY-MM-DD"):
        read_gps(drive)
    (drive / "oxts" / "timestamps.txt").write_text("2011-10-03 12:00:00.0\n2011-10-03 12:00:01.0\n")
    (drive / "oxts" / "data" / "0000000001.txt").write_text("49.0 8.4 100.0\n")
    with pytest.raises(GpsError, match=r"0000000001\.txt:1: expected 30 OXTS values.*found 3"):
        read_gps(drive)
    with pytest.raises(GpsError, match="not a KITTI OXTS folder"):
        read_gps(tmp_path, "oxts")
