"""GPS across the sessions of a map: one ENU frame, a clock per session, joining by GPS.

Fast: the multi-session fusion on generated graphs with known answers, the wide clock
search, the map frame's checks (another city, mixed frame kinds). Slow: the synthetic town
through `fabslam run --map --gps` (a session without closures joins by GPS), and KITTI 00's
real GPS with the sequence split in two sessions.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from backend.evaluation.metrics import ate
from backend.gps.readers import GpsFixes
from backend.gps.sessions import covering_offsets, fuse_sessions_gps
from backend.graph.posegraph import Edge, GpsFactors, PoseGraph
from backend.maps.loops import LoopCandidate
from backend.maps.sessions import MapGpsFrame, session_components
from fabslam.app.gpsmap import MAX_DISTANCE_M, read_map_gps
from fabslam.core.errors import GpsError
from fabslam.core.geometry import consecutive_relative, make_pose, so3_exp, transform_points
from tests.conftest import benchmark_module, need

# ENU = this rigid transform of the generated world (yaw 30 deg, a few hundred metres off).
T_ENU_WORLD = make_pose(so3_exp(np.array([0.0, 0.0, np.radians(30.0)])),
                        np.array([350.0, -120.0, 4.0]))


def _drive(rng: np.random.Generator, start: np.ndarray, n: int) -> np.ndarray:
    """(n, 4, 4) poses 1 s apart of a car at ~10 m/s turning left and right (z up)."""
    yaw = np.cumsum(rng.uniform(-0.25, 0.25, n)) + rng.uniform(0, 2 * np.pi)
    step = np.column_stack([np.cos(yaw), np.sin(yaw), np.zeros(n)]) * 10.0
    p = start + np.cumsum(step, axis=0)
    return np.stack([make_pose(so3_exp(np.array([0.0, 0.0, a])), q)
                     for a, q in zip(yaw, p, strict=True)])


def _session_graph(T_true: np.ndarray, session: int, rng: np.random.Generator) -> PoseGraph:
    """Odometry of T_true (noisy, 2 cm / 1 mrad) in the session's own frame, tight prior."""
    rel = consecutive_relative(T_true)
    noisy = np.stack([make_pose(r[:3, :3] @ so3_exp(rng.normal(0, 1e-3, 3)),
                                r[:3, 3] + rng.normal(0, 0.02, 3)) for r in rel])
    T = [np.eye(4)]
    for r in noisy:
        T.append(T[-1] @ r)
    n = len(T_true)
    info = np.diag([1e6] * 3 + [2500.0] * 3)
    return PoseGraph(3, np.full(n, session), np.arange(n), np.stack(T),
                     np.r_[np.full(n - 1, "odometry"), ["prior"]],
                     np.r_[np.arange(n - 1), [0]], np.r_[np.arange(1, n), [0]],
                     np.concatenate([noisy, np.eye(4)[None]]),
                     np.concatenate([np.tile(info, (n - 1, 1, 1)), np.eye(6)[None] * 1e6]),
                     np.arange(n), t=np.arange(n, dtype=np.float64))


def _fixes(T_true: np.ndarray, shift: float, rng: np.random.Generator, sigma: float = 1.0
           ) -> tuple[np.ndarray, np.ndarray]:
    """Receiver times (keyframe time - shift) and ENU fixes with noise of the true poses."""
    p = transform_points(T_ENU_WORLD, T_true[:, :3, 3]) + rng.normal(0, sigma, (len(T_true), 3))
    return np.arange(len(T_true), dtype=np.float64) - shift, p


def _two_sessions(rng: np.random.Generator) -> tuple[PoseGraph, list[np.ndarray]]:
    truths = [_drive(rng, np.zeros(3), 60), _drive(rng, np.array([80.0, 40.0, 0.0]), 60)]
    g0, g1 = (_session_graph(T, s, rng) for s, T in enumerate(truths))
    keys = list(zip(g1.sessions.tolist(), g1.indices.tolist(), strict=True))
    shift = g0.next_edge_id()
    union = g0.add_vertices(keys, g1.T_w_x, t=g1.t).add_edges(
        [e.__class__(e.kind, e.a, e.b, e.T_a_b, e.information, e.id + shift) for e in g1.edges()])
    return union, truths


def test_a_session_without_closures_joins_the_map_frame_through_its_gps() -> None:
    rng = np.random.default_rng(0)
    graph, truths = _two_sessions(rng)
    shifts = (-41000.25, -52000.75)  # each receiver's clock, unrelated to the other's
    fixes = {}
    for s, T in enumerate(truths):
        t, p = _fixes(T, shifts[s], rng)
        fixes[s] = GpsFactors(t, p, np.ones(len(t)), shifts[s])
    fused = fuse_sessions_gps(graph, fixes, np.eye(6))
    assert fused.fused == (0, 1)
    assert fused.joined_by_gps == (1,)
    # Both sessions in one frame: one rigid transform to the truth for all 120 poses.
    truth = np.concatenate(truths)
    assert ate(truth, fused.graph.T_w_x).rmse <= 0.5
    # ... and that frame is the ENU frame of the fixes, through the one T_enu_w.
    p_enu = transform_points(fused.T_enu_w, fused.graph.T_w_x[:, :3, 3])
    err = np.linalg.norm(p_enu - transform_points(T_ENU_WORLD, truth[:, :3, 3]), axis=1)
    assert np.sqrt(np.mean(err**2)) <= 0.6
    assert all(0.5 <= r <= 2.5 for r in fused.rmse_m.values())  # 3-D residual of 1 m noise
    # Without its GPS the second session stays where it was: in its own frame.
    alone = fuse_sessions_gps(graph, {0: fixes[0]}, np.eye(6))
    assert alone.joined_by_gps == ()
    np.testing.assert_allclose(alone.graph.T_w_x[60:], graph.T_w_x[60:], atol=1e-6)


def test_a_tracking_gap_is_bridged_by_gps() -> None:
    """A session whose tracking was lost halfway: the second segment, held in a wrong place
    by its own gauge prior, is placed by its fixes; fixes across the gap are not used."""
    rng = np.random.default_rng(2)
    T_true = _drive(rng, np.zeros(3), 80)
    g = _session_graph(T_true, 0, rng)
    g = g.select_edges(~((g.edge_kind == "odometry") & (g.edge_a == 39)))
    T = g.T_w_x.copy()
    T[40:] = make_pose(so3_exp(np.array([0.0, 0.0, 0.3])), np.array([20.0, -5.0, 0.0])) @ T[40:]
    g = g.with_poses(T).add_edges(
        [Edge("prior", (0, 40), (0, 40), T[40], np.eye(6) * 1e6, g.next_edge_id())])
    t, p = _fixes(T_true, 0.0, rng)
    fused = fuse_sessions_gps(g, {0: GpsFactors(t, p, np.ones(len(t)), 0.0)}, np.eye(6))
    assert fused.fused == (0,) and fused.joined_by_gps == ()
    assert fused.n_fixes[0] == 79  # of 80: the fix at 39 s lies between keyframes 39 and 40
    assert ate(T_true, fused.graph.T_w_x).rmse <= 0.5


def test_wide_clock_search_finds_a_session_that_starts_inside_a_longer_log() -> None:
    rng = np.random.default_rng(1)
    T = _drive(rng, np.zeros(3), 200)
    t_log, p_log = _fixes(T, -1000.0, rng)
    fixes = GpsFixes(t_log, p_log)
    # The session is frames 120-179 of the drive, on its own clock starting at 0 s.
    t_sess = np.arange(60, dtype=np.float64)
    p_sess = transform_points(np.linalg.inv(T[120]), T[120:180, :3, 3])
    offsets = covering_offsets(t_sess, p_sess, fixes)
    assert offsets is not None
    # Truth: the fix stamped 1120 s is at session time 0; shift = 0 - 1000 + offset.
    best = offsets[len(offsets) // 2]
    assert best == pytest.approx(-120.0, abs=0.2)
    assert covering_offsets(t_sess, p_sess, GpsFixes(t_log[:61], p_log[:61])) is None


def test_components_count_gps_as_a_link() -> None:
    loop = LoopCandidate((2, 5), (0, 3), 50, 30, 0.9, 40, True, True, "accepted", 7)
    assert session_components(4, [loop]) == [[0, 2], [1], [3]]
    assert session_components(4, [loop], linked=(1, 3)) == [[0, 2], [1, 3]]
    assert session_components(4, [loop], linked=(0, 1)) == [[0, 1, 2], [3]]


def _latlon_csv(path: Path, lat: float, lon: float, n: int = 20) -> Path:
    rows = [f"{k:.1f},{lat + 1e-4 * k:.8f},{lon + 1e-4 * k:.8f},110.0" for k in range(n)]
    path.write_text("time,lat,lon,alt\n" + "\n".join(rows) + "\n")
    return path


def test_map_gps_frame_refuses_another_city_and_mixed_frames(tmp_path: Path) -> None:
    karlsruhe = _latlon_csv(tmp_path / "ka.csv", 49.0114, 8.4165)
    fixes, frame = read_map_gps(karlsruhe, None)
    assert frame.origin_lat_lon_h == pytest.approx((49.0114, 8.4165, 110.0))
    assert np.linalg.norm(fixes.p_gps[0]) < 1e-6
    # A drive 3 km away converts into the map's frame (north: ~3.3 km per 0.03 deg).
    near = _latlon_csv(tmp_path / "near.csv", 49.0414, 8.4165)
    p, same = read_map_gps(near, frame, gps_fixes=[fixes.p_gps])
    assert same is frame
    assert p.p_gps[0, 1] == pytest.approx(3336.0, rel=0.01)
    # Stuttgart is ~60 km away: another area, refused naming the file and the bound.
    stuttgart = _latlon_csv(tmp_path / "stuttgart.csv", 48.7758, 9.1829)
    with pytest.raises(GpsError, match=r"stuttgart\.csv: its fixes are 6\d km from the map's "
                                       r"GPS origin .* more than 50 km"):
        read_map_gps(stuttgart, frame, gps_fixes=[fixes.p_gps])
    enu = tmp_path / "enu.csv"
    enu.write_text("Time,X,Y,Z\n" + "\n".join(f"{k},{k},{2 * k},0" for k in range(10)) + "\n")
    with pytest.raises(GpsError, match=r"enu\.csv: a local ENU log, but the map's GPS frame is "
                                       "geodetic"):
        read_map_gps(enu, frame)
    # Local frames: a log 100 km from every fix of the map is refused too.
    _, local = read_map_gps(enu, None)
    assert local.origin_lat_lon_h is None
    far = tmp_path / "far.csv"
    far.write_text("Time,X,Y,Z\n" + "\n".join(f"{k},{1e5 + k},0,0" for k in range(10)) + "\n")
    with pytest.raises(GpsError, match=r"far\.csv: its fixes are 100 km from every GPS fix"):
        read_map_gps(far, local, gps_fixes=[np.zeros((1, 3))])
    assert MAX_DISTANCE_M == 50_000.0


def test_map_gps_frame_record_round_trip() -> None:
    frame = MapGpsFrame((49.0, 8.4, 110.0), "a.nmea", np.eye(4), (2, 0))
    rec = json.loads(json.dumps(frame.record()))
    assert rec == {"origin_lat_lon_h": [49.0, 8.4, 110.0], "source": "a.nmea",
                   "T_enu_w": np.eye(4).tolist(), "joined": [0, 2]}


@pytest.mark.slow
def test_kitti00_in_two_halves_one_frame_through_real_gps(shared_data: Path) -> None:
    """KITTI 00 (no images in the shared data: keyframe odometry with drift from its ground
    truth, as the GPS benchmark builds it) in two sessions without closures between them."""
    need(shared_data / "kitti" / "gps" / "00_gps_enu.csv")
    need(shared_data / "kitti" / "poses_full" / "00.txt")
    out = benchmark_module("posegraph_gps").gps_sessions(step=20)
    assert out["joined_by_gps"] == [1]
    assert out["ate_fused_m"] <= 1.0
    # The same receiver and sequence clock: both halves find the same shift.
    assert abs(out["clock_shift_s"][0] - out["clock_shift_s"][1]) <= 0.2


@pytest.mark.slow
def test_town_session_without_closures_joins_by_gps(tmp_path: Path, capsys) -> None:
    """Two town sessions added with `run --map --gps --no-loops`: no closure can join them;
    GPS does (one component, flagged), the second session within 1.5 m in the common frame;
    export reports accuracy against GPS; bad GPS logs leave the map unchanged."""
    import cv2

    from appearance.features import FeatureConfig, extract_descriptors
    from appearance.vocabulary import VocabularyConfig, save_vocabulary, train_vocabulary
    from fabslam.cli.main import main
    from sequences.synthetic.generate import TownConfig, ensure_town

    # GPS noise 1 m (the figure; the town's default is 1.5 m), 250 frames = 25 s.
    town = ensure_town(tmp_path / "town", TownConfig(
        seed=3, n_sessions=2, n_frames=250, width=480, height=144, write_depth=False,
        gps_sigma_m=1.0))
    features = FeatureConfig(max_features=300, max_side=640)
    images = sorted((town / "sequences" / "00" / "image_0").glob("*.png"))[::10]
    sets = [extract_descriptors(cv2.imread(str(f), cv2.IMREAD_GRAYSCALE), features)
            for f in images]
    save_vocabulary(train_vocabulary(sets, VocabularyConfig(n_words=200), features.kind,
                                     np.random.default_rng(0)), tmp_path / "vocab.npz")
    cfg = tmp_path / "run.yaml"
    cfg.write_text("run:\n  loops:\n    features:\n      max_features: 300\n")
    mapdir = tmp_path / "map"
    seq, gps = town / "sequences", town / "gps"
    assert main(["-q", "run", str(seq / "00"), "--map", str(mapdir), "--vocab",
                 str(tmp_path / "vocab.npz"), "--gps", str(gps / "00_gga.nmea"), "--no-loops",
                 "--config", str(cfg)]) == 0
    capsys.readouterr()
    shutil.copytree(mapdir, tmp_path / "map00")  # session 00 alone, for the merge below
    assert main(["-q", "run", str(seq / "01"), "--map", str(mapdir), "--gps",
                 str(gps / "01_gga.nmea"), "--no-loops", "--config", str(cfg)]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["inter_session_accepted"] == 0
    assert report["components"] == [[0, 1]]
    assert report["joined_by_gps"] == [1]
    comp = report["metrics"]["map"]["components"][0]
    assert comp["ate_joint_per_session_m"]["synth-01"] <= 1.5
    meta = json.loads((mapdir / "map.json").read_text())
    origin = json.loads((gps / "truth.json").read_text())
    assert meta["version"] == 1
    assert meta["gps"]["joined"] == [0, 1]
    assert meta["gps"]["origin_lat_lon_h"][0] == pytest.approx(origin["origin"]["lat_deg"],
                                                               abs=0.01)
    assert [s["gps"]["joined_by_gps"] for s in meta["sessions"]] == [False, True]
    assert main(["-q", "export", str(mapdir), "--out", str(tmp_path / "export")]) == 0
    exported = json.loads(capsys.readouterr().out)
    rec = {r["name"]: r for r in exported["gps"]["sessions"]}
    assert rec["synth-01"]["joined_by_gps"] is True
    assert 0.3 <= rec["synth-01"]["median_common_2d_m"] <= 2.5  # 1 m noise per axis
    assert "ate_joint_m" in exported["metrics"]["components"][0]

    # merge keeps the sessions' GPS: a map of 01 alone merged into the map of 00 alone.
    assert main(["-q", "run", str(seq / "01"), "--map", str(tmp_path / "map01"), "--vocab",
                 str(tmp_path / "vocab.npz"), "--gps", str(gps / "01_gga.nmea"), "--no-loops",
                 "--config", str(cfg)]) == 0
    no_loops = tmp_path / "merge.yaml"
    no_loops.write_text("run:\n  loops:\n    enabled: false\n")
    assert main(["-q", "merge", str(tmp_path / "map00"), str(tmp_path / "map01"), "--out",
                 str(tmp_path / "merged"), "--config", str(no_loops)]) == 0
    capsys.readouterr()
    merged = json.loads((tmp_path / "merged" / "map.json").read_text())
    assert merged["components"] == [[0, 1]]
    assert [s["gps"]["joined_by_gps"] for s in merged["sessions"]] == [False, True]
    assert merged["gps"]["origin_lat_lon_h"] == meta["gps"]["origin_lat_lon_h"]

    # Bad input: the map stays byte for byte what it was.
    before = {p.name: p.read_bytes() for p in mapdir.iterdir() if p.is_file()}
    far = _latlon_csv(tmp_path / "stuttgart.csv", 48.7758, 9.1829)
    short = tmp_path / "short.nmea"
    fixed = [line for line in (gps / "01_gga.nmea").read_text().splitlines(True)
             if ",N," in line]  # sentences with a position (dropouts have none)
    short.write_text("".join(fixed[:2]))  # two fixes: no clock offset can align them
    for log, message in ((far, "stuttgart.csv: its fixes are"),
                         (short, "short.nmea: cannot align its clock")):
        assert main(["-q", "run", str(seq / "01"), "--map", str(mapdir), "--gps", str(log),
                     "--replace", "--no-loops", "--config", str(cfg)]) == 1
        err = capsys.readouterr().err
        assert err.startswith("fabslam: error: ") and message in err, err
        assert len(err.strip().splitlines()) == 1
        assert {p.name: p.read_bytes() for p in mapdir.iterdir() if p.is_file()} == before
