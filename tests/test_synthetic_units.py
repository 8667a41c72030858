"""Units of the synthetic town: config validation, routes, the GPS receiver, place truth."""

from __future__ import annotations

import numpy as np
import pyproj
import pytest

from fabslam.core.errors import ConfigError
from fabslam.core.geometry import is_rotation
from fabslam.core.gnss import enu_pipeline
from sequences.synthetic.generate import TownConfig, depth_to_png
from sequences.synthetic.gps import (
    enu_to_geodetic,
    gga_sentence,
    nmea_checksum,
    random_T_enu_town,
    simulate_gps,
)
from sequences.synthetic.places import (
    REVISIT,
    SAME_PASS,
    place_matrix,
    place_pairs,
)
from sequences.synthetic.route import A_DEC, level_poses, plan_route
from sequences.synthetic.town import SIDEWALK_M, lane_offset, street_lines


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"n_frames": -1}, "n_frames"),
        ({"n_frames": 0}, "n_frames"),
        ({"n_sessions": 0}, "n_sessions"),
        ({"width": 8}, "width"),
        ({"fx": -3.0}, "fx"),
        ({"baseline_m": 0.0}, "baseline_m"),
        ({"blocks": 2}, "blocks"),
        ({"speed_range_mps": (9.0, 3.0)}, "speed_range"),
        ({"gps_origin": (95.0, 0.0, 0.0)}, "gps_origin"),
        ({"gps_outlier_rate": 0.7}, "gps_outlier_rate"),
        ({"n_frames": 2.5}, "integer"),
    ],
)
def test_config_rejects_bad_values(kw: dict, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        TownConfig(**kw)


def test_config_round_trips_through_a_dict() -> None:
    c = TownConfig(seed=7, n_sessions=3, fx=500.0, speed_range_mps=(5.0, 9.0))
    assert TownConfig.from_dict(c.to_dict()) == c
    assert TownConfig().focal_px == 480.0 and c.focal_px == 500.0
    with pytest.raises(ConfigError, match="unknown keys"):
        TownConfig.from_dict({**c.to_dict(), "colour": True})


def test_routes_stay_on_the_road_with_bounded_speed_and_turn_rate() -> None:
    config = TownConfig()
    lines = street_lines(config)
    rng = np.random.default_rng(3)
    for _ in range(3):
        route = plan_route(rng, lines, lane_offset(config), 60.0, config.speed_range_mps)
        t = np.arange(600) / 10.0
        xy, psi = route.state(t)
        v = np.linalg.norm(np.diff(xy, axis=0), axis=1) * 10.0
        assert v.min() > 0.4 and v.max() < config.speed_range_mps[1] + 0.2
        assert np.abs(np.diff(v)).max() * 10.0 < A_DEC + 0.5
        assert np.degrees(np.abs(np.diff(psi))).max() < 6.0
        road = config.street_width_m / 2 - SIDEWALK_M
        on_road = (np.abs(xy[:, None, 0] - lines[None]) < road).any(1) | (
            np.abs(xy[:, None, 1] - lines[None]) < road).any(1)
        assert on_road.all()
        T = route.poses(t, 1.65)
        assert is_rotation(T[:, :3, :3])
        np.testing.assert_allclose(T[:, :3, 2], np.stack([np.cos(psi), np.sin(psi), 0 * psi], 1),
                                   atol=1e-12)


def test_level_poses_axes() -> None:
    T = level_poses(np.array([[1.0, 2.0]]), np.array([np.pi / 2]), 1.5)[0]
    np.testing.assert_allclose(T[:3, 0], [1.0, 0.0, 0.0], atol=1e-12)   # right = east
    np.testing.assert_allclose(T[:3, 1], [0.0, 0.0, -1.0], atol=1e-12)  # down
    np.testing.assert_allclose(T[:3, 2], [0.0, 1.0, 0.0], atol=1e-12)   # looking north
    np.testing.assert_allclose(T[:3, 3], [1.0, 2.0, 1.5])


def test_nmea_checksum_and_sentence_format() -> None:
    # the classic example from the NMEA 0183 description
    assert nmea_checksum("GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,") == "47"
    s = gga_sentence(46799.5, -33.5, -70.25, 520.0, 9, 1.1)
    body, cs = s[1:].split("*")
    assert nmea_checksum(body) == cs
    f = body.split(",")
    assert f[1] == "125959.500" and f[2:6] == ["3330.0000000", "S", "07015.0000000", "W"]
    assert f[6] == "1" and f[9] == "520.000"
    empty = gga_sentence(10.0, None, None, None, 0, 0.0)[1:].split("*")[0].split(",")
    assert empty[6] == "0" and empty[2] == ""
    # minutes that round up to 60 carry into the degrees
    assert gga_sentence(0.0, 49.99999999999, 8.0, 0.0, 8, 1.0).split(",")[2] == "5000.0000000"


def test_enu_geodetic_conversion_round_trips() -> None:
    origin = (49.0114, 8.4165, 115.0)
    enu = np.array([[0.0, 0.0, 0.0], [120.0, -340.0, 4.0], [-800.0, 900.0, -2.0]])
    lat, lon, h = enu_to_geodetic(enu, origin)
    assert (lat[0], lon[0], h[0]) == pytest.approx(origin)
    tr = pyproj.Transformer.from_pipeline(enu_pipeline(*origin))
    back = np.stack(tr.transform(lon, lat, h), 1)
    np.testing.assert_allclose(back, enu, atol=1e-6)
    geod = pyproj.Geod(ellps="WGS84")
    _, _, dist = geod.inv(origin[1], origin[0], lon[1], lat[1])
    assert dist == pytest.approx(np.hypot(120.0, 340.0), rel=1e-4)


def test_gps_receiver_statistics() -> None:
    rng = np.random.default_rng(5)
    T = random_T_enu_town(rng)
    assert is_rotation(T[None, :3, :3]) and T[2, 2] == 1.0

    def line(t: np.ndarray) -> np.ndarray:
        return np.stack([8.0 * t, 0.5 * t, np.full_like(t, 1.65)], 1)

    track = simulate_gps(rng, line, 3000.0, T, 1.0, 2.0, 0.05, 0.02, 0.02)
    assert 30000 <= track.time_offset_s <= 60000
    np.testing.assert_allclose(np.diff(track.receiver_t), 1.0)
    t_seq = track.receiver_t - track.time_offset_s
    assert 0.0 <= t_seq[0] < 1.0 and t_seq[-1] <= 3000.0
    p = line(t_seq) @ T[:3, :3].T + T[:3, 3]
    np.testing.assert_allclose(track.true_enu, p, atol=1e-9)
    good = track.valid & ~track.outlier
    res = track.enu[good] - track.true_enu[good]
    # white noise of sigma 2 m per axis plus a bias that wanders a few metres over 50 minutes
    dev = res - np.mean(res, axis=0)
    assert 1.5 < np.std(np.diff(res[:, 0])) / np.sqrt(2) < 2.5
    assert np.abs(dev[:, :2]).max() < 20.0
    off = np.linalg.norm((track.enu - track.true_enu)[track.outlier, :2], axis=1)
    assert 0.01 < track.outlier.mean() < 0.04 and np.all(off > 5.0)
    assert 0.03 < (~track.valid).mean() < 0.25
    assert np.all(np.isnan(track.enu[~track.valid]))


def test_place_pairs_need_distance_and_view_overlap() -> None:
    xy = np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 0.5], [20.0, 0.0], [0.5, 0.0], [0.0, 1.0]])
    heading = np.radians([0.0, 10.0, 100.0, 0.0, 5.0, 180.0])
    session = np.array([0, 0, 0, 0, 1, 1])
    travelled = np.array([0.0, 3.0, 3.5, 60.0, 0.0, 1.0])
    pairs = place_pairs(xy, heading, session, travelled)
    got = {(int(i), int(j), bool(r)) for i, j, r in zip(pairs.i, pairs.j, pairs.revisit,
                                                         strict=True)}
    # 0-1 same pass; 0-4 and 1-4 another session; 2 looks sideways, 3 is far, 5 looks back
    assert got == {(0, 1, False), (0, 4, True), (1, 4, True)}
    m = place_matrix(len(xy), pairs)
    np.testing.assert_array_equal(m, m.T)
    assert m[0, 1] == SAME_PASS and m[4, 0] == REVISIT and m[2, 2] == SAME_PASS and m[0, 3] == 0
    revisit = place_pairs(np.zeros((2, 2)), np.zeros(2), np.zeros(2, int), np.array([0.0, 40.0]))
    assert revisit.revisit.tolist() == [True]


def test_depth_png_encoding() -> None:
    d = np.array([[0.0, 1.0, 2.5], [255.99, 256.0, 300.0]], np.float32)
    np.testing.assert_array_equal(depth_to_png(d), [[0, 256, 640], [65533, 0, 0]])
