"""Multi-session maps on a tiny synthetic town: add, order, merge, save/load, bad input.

The town tests are slow (two towns, three runs); the rendered corridor gives the fast tier a
map of two sessions to join, save, load and export."""

from __future__ import annotations

import contextlib
import io
import json
import shutil
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from appearance.features import FeatureConfig, extract_descriptors
from appearance.vocabulary import VocabularyConfig, save_vocabulary, train_vocabulary
from backend.maps.sessions import MAP_VERSION, load_map, save_map
from fabslam.app.export import write_export
from fabslam.app.multisession import evaluate_map, join_sessions, merge_maps, session_from_sequence
from fabslam.app.pipeline import LoopConfig, RunConfig
from fabslam.cli.main import main
from fabslam.core.errors import MapError
from fabslam.core.geometry import inverse
from fabslam.core.jsonutil import dumps
from sequences import open_sequence
from sequences.synthetic.generate import TownConfig, ensure_town

FEATURES = FeatureConfig(max_features=300, max_side=640)
CONFIG = RunConfig(loops=LoopConfig(features=FEATURES))
SMALL = {"n_sessions": 1, "width": 480, "height": 144, "write_depth": False}


@pytest.fixture(scope="module")
def world(tmp_path_factory, shared_town):
    root = tmp_path_factory.mktemp("towns")
    town = ensure_town(root / "town", TownConfig(seed=3, n_frames=60, **SMALL))
    # the town `test_batch` learns its vocabulary from too (rendered once a session)
    other = shared_town(TownConfig(seed=4, n_frames=30, **SMALL))
    images = sorted((other / "sequences" / "00" / "image_0").glob("*.png"))
    sets = [extract_descriptors(cv2.imread(str(f), cv2.IMREAD_GRAYSCALE), FEATURES)
            for f in images]
    vocab = train_vocabulary(sets, VocabularyConfig(n_words=1000), FEATURES.kind,
                             np.random.default_rng(0))
    save_vocabulary(vocab, root / "vocab.npz")
    seq = open_sequence(town / "sequences" / "00")
    # Two drives over the same street: frames 0-39 and the whole 0-59.
    a = session_from_sequence(seq.head(40), vocab, CONFIG, lambda *_: None)
    b = session_from_sequence(seq, vocab, CONFIG, lambda *_: None)
    far = session_from_sequence(open_sequence(other / "sequences" / "00"), vocab, CONFIG,
                                lambda *_: None)
    return {"root": root, "town": town, "other": other, "vocab": vocab, "camera": seq.camera,
            "a": a, "b": b, "far": far}


@pytest.fixture(scope="module")
def map_ab(world):
    """`join_sessions(None, [a, b])` (map and report), made once for the tests that read it
    (a SessionMap is frozen: no test can change it)."""
    return join_sessions(None, [world["a"], world["b"]], world["camera"], world["vocab"], CONFIG)


@pytest.fixture(scope="module")
def first_map(world) -> tuple[Path, dict]:
    """`fabslam run SEQ --frames 40 --map M --vocab V`, a new map of the drive's first 40
    frames, and the JSON it printed: run once for both CLI tests, which add to copies of M."""
    mapdir = world["root"] / "first-map"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        assert main(["-q", "run", str(world["town"] / "sequences" / "00"), "--frames", "40",
                     "--map", str(mapdir), "--vocab", str(world["root"] / "vocab.npz")]) == 0
    return mapdir, json.loads(printed.getvalue())


@pytest.fixture(scope="module")
def map_a(world):
    """The map of session a alone (`join_sessions(None, [a])`), made once likewise."""
    smap, _ = join_sessions(None, [world["a"]], world["camera"], world["vocab"], CONFIG)
    return smap


def _start_offset(smap, s0: int, s1: int) -> float:
    """Distance between the first frames of two sessions that start at the same spot (m)."""
    T = inverse(smap.frame_poses(s0)[0]) @ smap.frame_poses(s1)[0]
    return float(np.linalg.norm(T[:3, 3]))


@pytest.mark.slow
def test_second_session_joins_the_first_through_verified_closures(map_ab) -> None:
    smap, report = map_ab
    assert smap.components() == [[0, 1]]
    assert report.last.inter_session_accepted >= 5
    assert _start_offset(smap, 0, 1) < 0.1
    metrics = evaluate_map(smap)
    joint = metrics.components[0].ate_joint_per_session_m
    assert joint is not None
    alone = {s.name: s.ate_alone_m for s in metrics.sessions}
    for name in joint:
        assert joint[name] <= 1.5 * alone[name] + 0.02


@pytest.mark.slow
def test_order_of_sessions_and_merge_give_the_same_structure(world, map_ab, map_a) -> None:
    ab, _ = map_ab
    ba, _ = join_sessions(None, [world["b"], world["a"]], world["camera"], world["vocab"], CONFIG)
    map_b, _ = join_sessions(None, [world["b"]], world["camera"], world["vocab"], CONFIG)
    merged, report = merge_maps(map_a, map_b, CONFIG)
    assert report.requantised is False
    for smap in (ab, ba, merged):
        assert smap.components() == [[0, 1]]
        assert _start_offset(smap, 0, 1) < 0.1
    ate = [evaluate_map(m).components[0].ate_joint_m for m in (ab, merged)]
    assert abs(ate[0] - ate[1]) <= 0.1 * ate[0] + 0.01


@pytest.mark.slow
def test_a_session_with_no_overlap_stays_its_own_component(world, caplog) -> None:
    smap, report = join_sessions(None, [world["a"], world["far"]], world["camera"],
                                 world["vocab"], CONFIG)
    assert smap.components() == [[0], [1]]
    assert report.last.inter_session_accepted == 0
    assert "not joined to any other session" in caplog.text


@pytest.mark.slow
def test_map_save_load_round_trip(map_ab, tmp_path: Path) -> None:
    smap, _ = map_ab
    save_map(tmp_path / "m", smap)
    back = load_map(tmp_path / "m")
    np.testing.assert_array_equal(back.graph.T_w_x, smap.graph.T_w_x)
    np.testing.assert_array_equal(back.graph.edge_id, smap.graph.edge_id)
    assert back.loops == smap.loops
    assert back.components() == smap.components()
    for s_back, s in zip(back.sessions, smap.sessions, strict=True):
        assert len(s_back.vo.keyframes) == len(s.vo.keyframes)
        for w_back, w in zip(s_back.words, s.words, strict=True):
            np.testing.assert_array_equal(w_back, w)
        np.testing.assert_array_equal(s_back.vo.T_kf_frame, s.vo.T_kf_frame)
        np.testing.assert_allclose(s_back.descriptors[0], s.descriptors[0], atol=1e-3)
    np.testing.assert_array_equal(back.frame_poses(1), smap.frame_poses(1))


@pytest.mark.slow
def test_cli_run_into_map_export_and_bad_input(world, first_map, tmp_path: Path,
                                               capsys) -> None:
    seq = str(world["town"] / "sequences" / "00")
    mapdir = tmp_path / "map"
    shutil.copytree(first_map[0], mapdir)  # `run SEQ --frames 40 --map MAPDIR --vocab V`
    assert main(["-q", "run", seq, "--map", str(mapdir)]) == 0
    smap = load_map(mapdir)
    assert len(smap.sessions) == 2 and smap.components() == [[0, 1]]
    assert main(["-q", "export", str(mapdir), "--out", str(tmp_path / "exp")]) == 0
    exp = tmp_path / "exp"
    for name in ("graph.g2o", "loops.csv", "report.json", "plots/map.png",
                 "sessions/00_synth-00.kitti.txt", "sessions/01_synth-00.tum"):
        assert (exp / name).is_file(), name
    assert json.loads((exp / "report.json").read_text())["components"] == [[0, 1]]
    capsys.readouterr()

    # A sequence with another calibration is refused and the map on disk stays as it was.
    before = {p: p.read_bytes() for p in mapdir.rglob("*") if p.is_file()}
    other = tmp_path / "seq_other_calib" / "sequences" / "00"
    shutil.copytree(world["town"] / "sequences" / "00", other)
    calib = other / "calib.txt"
    lines = calib.read_text().splitlines()
    calib.write_text("\n".join(line.replace("2.400000000000e+02", "2.500000000000e+02")
                               for line in lines) + "\n")
    assert main(["-q", "run", str(other), "--frames", "10", "--map", str(mapdir)]) == 1
    assert "calibration differs" in capsys.readouterr().err
    assert {p: p.read_bytes() for p in mapdir.rglob("*") if p.is_file()} == before

    # Not a map; a map of another version.
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "x.txt").write_text("x")
    assert main(["-q", "run", seq, "--frames", "10", "--map", str(tmp_path / "junk")]) == 1
    assert "not a fabslam map" in capsys.readouterr().err
    meta = json.loads((mapdir / "map.json").read_text())
    meta["version"] = MAP_VERSION + 1
    (mapdir / "map.json").write_text(json.dumps(meta))
    with pytest.raises(MapError, match=f"version {MAP_VERSION + 1}"):
        load_map(mapdir)
    assert main(["-q", "export", str(mapdir), "--out", str(tmp_path / "exp2")]) == 1
    assert not (tmp_path / "exp2").exists()


@pytest.mark.slow
def test_corrupt_session_file_is_named(map_a, tmp_path: Path) -> None:
    save_map(tmp_path / "m", map_a)
    (tmp_path / "m" / "sessions" / "00.npz").write_bytes(b"garbage")
    with pytest.raises(MapError, match="00.npz"):
        load_map(tmp_path / "m")


@pytest.mark.slow
def test_regression_loopless_session_beside_closed_ones_is_gauged_not_fatal(world) -> None:
    """A map whose sessions 0 and 1 share closures while session 2 has none used to reach
    gtsam with session 2 held only by a weak prior, where the marginals of the residual check
    failed (IndeterminateSystemException). Each connected part now has its own tight gauge."""
    smap, _ = join_sessions(None, [world["a"], world["far"], world["b"]], world["camera"],
                            world["vocab"], CONFIG)
    assert smap.components() == [[0, 2], [1]]
    far_poses = smap.session_poses(1)
    np.testing.assert_allclose(far_poses, np.stack([kf.T_w_c for kf in world["far"].vo.keyframes]),
                               atol=1e-6)


@pytest.mark.slow
def test_cli_run_into_map_prints_session_and_map_metrics_and_merge_reports(
    world, first_map, tmp_path: Path, capsys
) -> None:
    seq = str(world["town"] / "sequences" / "00")
    vocab = str(world["root"] / "vocab.npz")
    first, second = tmp_path / "first", tmp_path / "second"
    shutil.copytree(first_map[0], first)
    rep = first_map[1]  # what `run SEQ --frames 40 --map M --vocab V` printed
    assert rep["map"] == str(first_map[0]) and rep["added"] == ["synth-00"]
    session = rep["metrics"]["session"]
    assert set(session) == {"ate_rmse_m", "end_drift_pct", "kitti_t_err_pct"}
    alone = rep["metrics"]["map"]["sessions"][0]["ate_alone_m"]
    assert session["ate_rmse_m"] == pytest.approx(alone) and alone < 0.5
    assert rep["config"]["run"]["backend"]["robust"] == "pcm"
    assert main(["-q", "run", seq, "--map", str(second), "--vocab", vocab]) == 0
    capsys.readouterr()

    assert main(["-q", "merge", str(first), str(second), "--out", str(tmp_path / "m")]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["map"] == str(tmp_path / "m") and rep["components"] == [[0, 1]]
    assert rep["requantised"] is False and "run" in rep["config"]


@pytest.mark.slow
def test_merge_error_names_both_maps_and_the_differing_values(world, map_a, tmp_path: Path,
                                                               capsys) -> None:
    smap = map_a
    cam = world["camera"]
    other_cam = replace(cam, left=replace(cam.left, fx=cam.left.fx + 10), baseline_m=0.6)
    other = replace(smap, camera=other_cam)
    with pytest.raises(MapError) as exc:
        merge_maps(smap, other, CONFIG, names=("day1", "day2"))
    msg = str(exc.value)
    assert "day1 and day2" in msg
    assert f"fx {cam.left.fx:.3f} vs {cam.left.fx + 10:.3f}" in msg
    assert f"baseline_m {cam.baseline_m:.4f} vs 0.6000" in msg and "cx" not in msg
    with pytest.raises(MapError) as exc:
        join_sessions(smap, [world["b"]], other_cam, world["vocab"], CONFIG)
    assert str(exc.value) == (
        f"session synth-00: calibration differs from the map's: fx {cam.left.fx + 10:.3f} vs "
        f"{cam.left.fx:.3f}, baseline_m 0.6000 vs {cam.baseline_m:.4f} (session vs map)")
    save_map(tmp_path / "a", smap)
    save_map(tmp_path / "b", other)
    assert main(["-q", "merge", str(tmp_path / "a"), str(tmp_path / "b"), "--out",
                 str(tmp_path / "m")]) == 1
    err = capsys.readouterr().err
    assert str(tmp_path / "a") in err and str(tmp_path / "b") in err and "fx " in err
    assert not (tmp_path / "m").exists()

    # `run --map` with a sequence of another calibration names the sequence, the map and
    # the values, before any VO.
    seq = tmp_path / "seq_other_calib" / "sequences" / "00"
    shutil.copytree(world["town"] / "sequences" / "00", seq)
    calib = seq / "calib.txt"
    calib.write_text(calib.read_text().replace("2.400000000000e+02", "2.500000000000e+02"))
    assert main(["-q", "run", str(seq), "--map", str(tmp_path / "a")]) == 1
    err = capsys.readouterr().err
    assert f"{seq}: calibration differs from the map {tmp_path / 'a'}'s: fx 250.000 vs " \
        "240.000" in err


def test_corridor_sessions_join_save_load_and_export(tmp_path: Path) -> None:
    """The whole map path in seconds: two runs of the rendered corridor (12 frames, one the
    first 8 of the other), a vocabulary of its own frames, join, save, load, export. The
    first session's images are the second's first 8, so FAB-MAP (calibrated, verifying inside
    its decision) joins them: one component, both sessions still within 2 cm of the truth."""
    from scene import kitti_layout

    seq = open_sequence(kitti_layout(tmp_path / "corridor"))
    sets = [extract_descriptors(f.left, FEATURES) for f in seq]
    vocab = train_vocabulary(sets, VocabularyConfig(n_words=50), FEATURES.kind,
                             np.random.default_rng(0))
    a = session_from_sequence(seq.head(8), vocab, CONFIG, lambda *_: None)
    b = session_from_sequence(seq, vocab, CONFIG, lambda *_: None)
    smap, report = join_sessions(None, [a, b], seq.camera, vocab, CONFIG)
    assert [len(s.timestamps) for s in smap.sessions] == [8, 12]
    assert smap.components() == [[0, 1]] and report.last.inter_session_accepted > 0
    save_map(tmp_path / "m", smap)
    back = load_map(tmp_path / "m")
    assert back.components() == smap.components()
    np.testing.assert_array_equal(back.frame_poses(1), smap.frame_poses(1))
    exported = write_export(back, tmp_path / "exp")
    assert exported.components == smap.components()
    assert json.loads((tmp_path / "exp" / "report.json").read_text()) == json.loads(
        dumps(exported.as_dict()))
    assert (tmp_path / "exp" / "plots" / "map.png").is_file()
    for rec in evaluate_map(back).sessions:
        assert rec.ate_alone_m is not None and rec.ate_alone_m < 0.02


@pytest.mark.slow
def test_map_from_run_is_the_first_addition_of_the_run(tmp_path: Path) -> None:
    """A one-session map made from a finished run (its loops and FAB-MAP trace, not searched
    again: what the demo does) equals `join_sessions(None, [session])`: the same poses,
    verdicts and trace (the corridor has no revisit: FAB-MAP's decisions and the optimisation
    are compared, the loops only as the empty case; the demo's test covers closures)."""
    from scene import kitti_layout

    from fabslam.app.multisession import map_from_run, session_from_frontend
    from fabslam.app.pipeline import process_sequence

    seq = open_sequence(kitti_layout(tmp_path / "corridor"))
    sets = [extract_descriptors(f.left, FEATURES) for f in seq]
    vocab = train_vocabulary(sets, VocabularyConfig(n_words=50), FEATURES.kind,
                             np.random.default_rng(0))
    config = replace(CONFIG, loops=replace(CONFIG.loops, fabmap=replace(
        CONFIG.loops.fabmap, ignore_recent=1)))
    run = process_sequence(seq, config, vocab)
    assert len(run.place_trace) == len(run.vo.keyframes)
    session = session_from_frontend(seq, run.vo, run.descriptors, run.words)
    made = map_from_run(session, seq.camera, vocab, run.loops, run.loop_edges, config)
    trace: list = []
    joined, _ = join_sessions(None, [session], seq.camera, vocab, config, trace)
    np.testing.assert_array_equal(made.graph.T_w_x, joined.graph.T_w_x)
    np.testing.assert_array_equal(made.graph.information, joined.graph.information)
    assert made.loops == joined.loops
    assert list(run.place_trace) == trace
