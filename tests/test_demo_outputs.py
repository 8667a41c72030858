"""What the demo makes of each session where the session ran (`SessionOutputs` through
`iter_session_outputs`): the run folder, the report entry and the map session file that
`save_map` links, on the rendered corridor (fast), and the same in a worker process (slow)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from appearance.features import FeatureConfig, extract_descriptors
from appearance.vocabulary import VocabularyConfig, train_vocabulary
from backend.maps.sessions import load_map, save_map, save_session_file
from fabslam.app.demo import SessionOutputs
from fabslam.app.multisession import map_from_run, session_from_frontend
from fabslam.app.pipeline import LoopConfig, RunConfig
from fabslam.app.sessionruns import iter_session_outputs, iter_sessions
from fabslam.core.progress import no_progress_factory
from sequences import open_sequence

FEATURES = FeatureConfig(max_features=300, max_side=640)
CONFIG = RunConfig(loops=LoopConfig(features=FEATURES))


@pytest.fixture(scope="module")
def corridor(tmp_path_factory: pytest.TempPathFactory):
    from scene import kitti_layout

    seq_dir = kitti_layout(tmp_path_factory.mktemp("corridor") / "corridor")
    seq = open_sequence(seq_dir)
    sets = [extract_descriptors(f.left, FEATURES) for f in seq]
    vocab = train_vocabulary(sets, VocabularyConfig(n_words=50), FEATURES.kind,
                             np.random.default_rng(0))
    return seq_dir, vocab


def _arrays(path: Path) -> dict[str, np.ndarray]:
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def test_outputs_are_made_where_the_session_ran(tmp_path: Path, corridor) -> None:
    seq_dir, vocab = corridor
    outputs = SessionOutputs(tmp_path / "sessions", tmp_path)
    (tmp_path / "sessions").mkdir()
    [(result, made)] = list(iter_session_outputs([seq_dir], CONFIG, vocab,
                                                 no_progress_factory, 1, open_sequence,
                                                 outputs))
    summary = made.summary
    [alone] = list(iter_sessions([seq_dir], CONFIG, vocab, no_progress_factory, 1))
    np.testing.assert_array_equal(result.T_w_frame, alone.T_w_frame)
    run_dir = tmp_path / "sessions" / seq_dir.name
    assert (run_dir / "trajectory.kitti.txt").is_file()
    assert (run_dir / "plots" / "trajectory.png").is_file()
    assert summary["session"] == seq_dir.name and summary["frames"] == 12
    assert summary["gps"] is None  # no gps/ log in this layout
    assert summary["ate_with_loops_m"] < 0.02
    # the map's session comes back with it, the one the sequence gives (nothing to rebuild)
    seq = open_sequence(seq_dir)
    again = session_from_frontend(seq, result.vo, result.descriptors, result.words)
    assert made.session.fingerprint == again.fingerprint and made.session.name == seq.name
    assert made.session.vo is result.vo and made.session.words == tuple(result.words)
    assert made.camera == seq.camera
    # The session file written beside the run is the one `save_map` writes, and is linked.
    seq = open_sequence(seq_dir)
    session = session_from_frontend(seq, result.vo, result.descriptors, result.words)
    smap = map_from_run(session, seq.camera, vocab, result.loops, result.loop_edges, CONFIG)
    made = outputs.map_file(seq_dir)
    save_map(tmp_path / "fresh", smap)
    save_map(tmp_path / "linked", smap, unchanged={0: made})
    fresh, linked = (tmp_path / m / "sessions" / "00.npz" for m in ("fresh", "linked"))
    assert os.stat(linked).st_ino == os.stat(made).st_ino
    a, b = _arrays(fresh), _arrays(linked)
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    back = load_map(tmp_path / "linked")
    np.testing.assert_array_equal(back.frame_poses(0), smap.frame_poses(0))


def test_save_session_file_leaves_no_temporary(tmp_path: Path, corridor) -> None:
    seq_dir, vocab = corridor
    [result] = list(iter_sessions([seq_dir], CONFIG, vocab, no_progress_factory, 1))
    seq = open_sequence(seq_dir)
    session = session_from_frontend(seq, result.vo, result.descriptors, result.words)
    path = save_session_file(tmp_path / "s.npz", session)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.npz"]
    assert _arrays(path)["kf_id"].tolist() == [kf.id for kf in result.vo.keyframes]


@pytest.mark.slow
def test_outputs_of_a_worker_process_are_the_same(tmp_path: Path, corridor) -> None:
    import shutil

    seq_dir, vocab = corridor
    # a second session of the same images in another folder (its own run folder and file)
    root = tmp_path / "town"
    shutil.copytree(seq_dir, root / "sequences" / "00")
    shutil.copytree(seq_dir, root / "sequences" / "01")
    (root / "poses").mkdir()
    for name in ("00", "01"):
        shutil.copyfile(seq_dir.parent.parent / "poses" / "00.txt",
                        root / "poses" / f"{name}.txt")
    dirs = [root / "sequences" / "00", root / "sequences" / "01"]
    made = {}
    for workers in (1, 2):
        out = tmp_path / f"w{workers}"
        (out / "sessions").mkdir(parents=True)
        outputs = SessionOutputs(out / "sessions", out)
        runs = list(iter_session_outputs(dirs, CONFIG, vocab, no_progress_factory, workers,
                                         open_sequence, outputs))
        made[workers] = [(r.T_w_frame, s.summary) for r, s in runs]
        # the worker's session comes back sharing its result's arrays (one pickle)
        for r, s in runs:
            assert s.session.vo is r.vo and s.session.descriptors is r.descriptors
        for d in dirs:
            assert (out / "sessions" / d.name / "report.json").is_file()
            assert outputs.map_file(d).is_file()
    for (T1, s1), (T2, s2) in zip(made[1], made[2], strict=True):
        np.testing.assert_array_equal(T1, T2)
        assert {k: v for k, v in s1.items() if k != "realtime_factor"} == {
            k: v for k, v in s2.items() if k != "realtime_factor"}
