"""Monocular loop closing end to end: a synthetic town whose drive revisits its streets, the
monocular VO, FAB-MAP, Sim(3) verification and the Sim(3) graph (slow: a 600-frame town)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from appearance.features import extract_descriptors
from appearance.vocabulary import VocabularyConfig, save_vocabulary, train_vocabulary
from backend.evaluation.metrics import compare
from backend.graph.g2o_sim3 import read_sim3_g2o
from fabslam.app.pipeline import RunConfig, process_sequence
from fabslam.cli.main import main
from fabslam.core.errors import ConfigError
from fabslam.core.poses_io import Trajectory
from sequences import open_sequence
from sequences.synthetic.generate import TownConfig, ensure_town

SMALL = {"n_sessions": 1, "width": 480, "height": 144, "write_depth": False}


@pytest.fixture(scope="module")
def town(tmp_path_factory) -> tuple[Path, Path]:
    """Town seed 11 (600 frames: the drive comes back to its first streets after ~350
    frames) and a vocabulary from every third frame of another town (seed 1011)."""
    root = tmp_path_factory.mktemp("monoloops")
    town = ensure_town(root / "town", TownConfig(seed=11, n_frames=600, **SMALL))
    train = ensure_town(root / "train", TownConfig(seed=1011, n_frames=300, **SMALL))
    features = RunConfig().loops.features
    images = sorted((train / "sequences" / "00" / "image_0").glob("*.png"))[::3]
    sets = [extract_descriptors(cv2.imread(str(f), cv2.IMREAD_GRAYSCALE), features)
            for f in images]
    vocab = train_vocabulary(sets, VocabularyConfig(n_words=2000), features.kind,
                             np.random.default_rng(0), sequence_lengths=[len(sets)])
    save_vocabulary(vocab, root / "vocab.npz")
    return town / "sequences" / "00", root / "vocab.npz"


@pytest.mark.slow
def test_sim3_closures_halve_the_monocular_ate(town: tuple[Path, Path], tmp_path: Path,
                                              capsys, monkeypatch) -> None:
    import fabslam.app.run as run_module

    seq_dir, vocab = town
    out = tmp_path / "run"
    results = []

    def keep(*args, **kwargs):  # the run's own result, for its VO below
        results.append(process_sequence(*args, **kwargs))
        return results[-1]

    monkeypatch.setattr(run_module, "process_sequence", keep)
    assert main(["-q", "run", str(seq_dir), "--out", str(out), "--mono", "--vocab",
                 str(vocab)]) == 0
    assert len(results) == 1
    report = json.loads((out / "report.json").read_text())
    assert report["graph"] == "sim3" and report["counts"]["loops_accepted"] >= 5
    graph = read_sim3_g2o(out / "graph.g2o")
    assert graph.kind_mask("loop").sum() == report["counts"]["loops_accepted"]
    # the closures change the keyframes' scales (the drift they correct)
    assert np.ptp(np.log(graph.scales)) > 0.02
    # the same run's VO alone: what `--no-loops` gives (without loops a run's trajectory is
    # its VO's keyframe chain, `vo_pose_graph`, unoptimised; the monocular VO does not
    # depend on loop closing), here without running the 600 frames' VO a second time
    seq = open_sequence(seq_dir)
    ate_vo = compare(Trajectory(seq.timestamps, results[0].vo.frame_poses()),
                     Trajectory(seq.timestamps, seq.ground_truth), "sim3",
                     by_index=True).metrics["ate_rmse_m"]
    assert report["metrics"]["ate_rmse_m"] <= 0.5 * ate_vo


def test_gps_of_a_monocular_se3_graph_is_refused_with_the_reason(tmp_path: Path) -> None:
    """GPS factors on a monocular map need the scale of the Sim(3) graph: with the SE(3)
    baseline graph (`mono_graph: se3`) the refusal comes before the VO runs and names the
    sequence."""
    from scene import mono_folder

    from backend.gps.readers import GpsFixes

    folder = mono_folder(tmp_path / "mono")
    fixes = GpsFixes(np.arange(3.0), np.zeros((3, 3)))
    with pytest.raises(ConfigError, match="mono.*GPS fusion of a monocular run needs the "
                                          r"Sim\(3\) graph \(mono_graph: sim3\), found "
                                          "mono_graph: se3"):
        process_sequence(open_sequence(folder), RunConfig(mono_graph="se3"), None, gps=fixes)


def test_monocular_graph_kind_is_checked() -> None:
    with pytest.raises(ConfigError, match="mono_graph"):
        RunConfig(mono_graph="se2")  # type: ignore[arg-type]


def test_a_monocular_run_without_loops_is_its_vo_and_loop_closing_leaves_the_vo_alone(
        tmp_path: Path) -> None:
    """What `test_sim3_closures_halve_the_monocular_ate` relies on to take the VO-only
    trajectory from the run with loops: a run without loop closing returns its VO's own
    trajectory (`VOResult.frame_poses`), and the monocular VO is the same with loop closing."""
    from scene import mono_folder

    seq = open_sequence(mono_folder(tmp_path / "mono", n=12))
    features = RunConfig().loops.features
    sets = [extract_descriptors(f.left, features) for f in seq]
    vocab = train_vocabulary(sets, VocabularyConfig(n_words=50), features.kind,
                             np.random.default_rng(0))
    alone = process_sequence(seq, RunConfig(camera="mono"), None)
    closing = process_sequence(seq, RunConfig(camera="mono"), vocab)
    assert len(alone.vo.keyframes) >= 2
    assert np.array_equal(alone.T_w_frame, alone.vo.frame_poses())
    assert np.array_equal(closing.vo.frame_poses(), alone.vo.frame_poses())
