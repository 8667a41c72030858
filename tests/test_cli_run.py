"""`fabslam run`: outputs on a rendered KITTI-layout sequence, bad input, the real KITTI clip."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import need
from scene import kitti_layout, mono_folder

from fabslam.cli.main import main
from fabslam.core.poses_io import read_kitti_poses, read_tum


@pytest.fixture(scope="module")
def corridor_seq(tmp_path_factory) -> Path:
    return kitti_layout(tmp_path_factory.mktemp("corridor"))


def test_run_writes_every_documented_output(corridor_seq: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "run"
    assert main(["-q", "run", str(corridor_seq), "--out", str(out)]) == 0
    summary = json.loads(capsys.readouterr().out)
    for name in ("trajectory.kitti.txt", "trajectory.tum", "graph.g2o", "loops.csv",
                 "report.json", "plots/trajectory.png", "plots/errors.png"):
        assert (out / name).is_file(), name
    T = read_kitti_poses(out / "trajectory.kitti.txt")
    assert T.shape == (12, 4, 4)
    np.testing.assert_allclose(T[0], np.eye(4), atol=1e-9)
    assert len(read_tum(out / "trajectory.tum")) == 12
    report = json.loads((out / "report.json").read_text())
    assert report["counts"]["frames"] == 12
    assert report["metrics"]["ate_rmse_m"] < 0.02
    assert summary["ate_rmse_m"] == pytest.approx(report["metrics"]["ate_rmse_m"])
    assert "times.txt absent: assumed 10 Hz" in report["notes"]
    assert not list(tmp_path.glob(".run.*"))


@pytest.mark.slow
def test_run_replaces_a_previous_output_only_when_complete(corridor_seq: Path, tmp_path: Path,
                                                           capsys) -> None:
    out = tmp_path / "run"
    out.mkdir()
    (out / "old.txt").write_text("previous result")
    # A previous run folder (its marker): replaced; a folder of the user's is refused
    # (tests/test_cli_errors.py).
    (out / ".fabslam-output").write_text('{"kind": "run"}\n')
    broken = tmp_path / "broken"
    kitti_layout(broken, n=6)
    (broken / "sequences" / "00" / "image_1" / "000004.png").write_bytes(b"not a png")
    assert main(["-q", "run", str(broken / "sequences" / "00"), "--out", str(out)]) == 1
    err = [line for line in capsys.readouterr().err.splitlines() if "error" in line]
    assert len(err) == 1 and "000004.png" in err[0] and "cannot decode" in err[0]
    assert (out / "old.txt").read_text() == "previous result"
    assert not list(tmp_path.glob(".run.*"))
    assert main(["-q", "run", str(corridor_seq), "--out", str(out), "--frames", "5"]) == 0
    assert not (out / "old.txt").exists()
    assert len(read_kitti_poses(out / "trajectory.kitti.txt")) == 5


def test_run_on_a_path_that_is_not_a_sequence_exits_1(tmp_path: Path, capsys) -> None:
    assert main(["-q", "run", str(tmp_path), "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err
    assert str(tmp_path) in err and len(err.strip().splitlines()) == 1
    assert err.startswith("fabslam: error: ")
    assert not (tmp_path / "o").exists()


def test_run_usage_errors_exit_2(tmp_path: Path) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["run", str(tmp_path)])
    assert exc.value.code == 2
    with pytest.raises(SystemExit) as exc:
        main(["run", str(tmp_path), "--out", "o", "--frames", "-3"])
    assert exc.value.code == 2


def test_run_calib_without_p1_names_the_file(tmp_path: Path, capsys) -> None:
    seq = kitti_layout(tmp_path, n=3)
    calib = seq / "calib.txt"
    calib.write_text(calib.read_text().splitlines()[0] + "\n")
    assert main(["-q", "run", str(seq), "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err
    assert "calib.txt" in err and "P1" in err


@pytest.mark.slow
def test_run_on_real_kitti_clip(shared_data: Path, tmp_path: Path, capsys) -> None:
    seq = need(shared_data / "kitti" / "sequences" / "06")
    assert main(["-q", "run", str(seq), "--out", str(tmp_path / "r")]) == 0
    report = json.loads((tmp_path / "r" / "report.json").read_text())
    m = report["metrics"]
    # Regression bounds with margin over what this VO measures (0.054 m, 0.23 % aligned).
    assert m["ate_rmse_m"] < 0.10
    assert m["end_drift_pct"] < 0.6
    assert report["counts"]["segments"] == 1 and report["counts"]["lost_frames"] == []


def test_cli_sequence_formats_match_the_readers() -> None:
    from fabslam.cli.common import SEQUENCE_FORMATS
    from sequences import FORMATS

    assert SEQUENCE_FORMATS == FORMATS


def test_report_config_block_repeats_the_run_exactly(corridor_seq: Path, tmp_path: Path,
                                                     capsys) -> None:
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text("run:\n  seed: 3\n  vo:\n    max_features: 400\n    keyframes:\n"
                   "      max_frames: 2\n")
    first, second = tmp_path / "first", tmp_path / "second"
    assert main(["-q", "run", str(corridor_seq), "--out", str(first), "--config", str(cfg),
                 "--no-loops"]) == 0
    report = json.loads((first / "report.json").read_text())
    run = report["config"]["run"]
    assert (run["seed"], run["vo"]["max_features"], run["loops"]["enabled"]) == (3, 400, False)
    assert run["vo"]["keyframes"]["max_frames"] == 2 and run["backend"]["robust"] == "pcm"
    # At most 2 frames between keyframes: 12 frames give at least 6 keyframes.
    assert report["counts"]["keyframes"] >= 6
    again = tmp_path / "again.json"
    again.write_text(json.dumps(report["config"]))
    assert main(["-q", "run", str(corridor_seq), "--out", str(second), "--config",
                 str(again)]) == 0
    capsys.readouterr()
    report2 = json.loads((second / "report.json").read_text())
    assert report2["config"] == report["config"] and report2["settings"] == report["settings"]
    assert report2["counts"] == report["counts"]
    for name in ("trajectory.kitti.txt", "trajectory.tum", "graph.g2o"):
        assert (second / name).read_bytes() == (first / name).read_bytes(), name
    # The report itself reads as a configuration file, and names the inputs.
    assert report["inputs"] == {"sequence": str(corridor_seq), "format": None, "frames": None,
                                "vocabulary": None, "gps": None}
    third = tmp_path / "third"
    assert main(["-q", "run", report["inputs"]["sequence"], "--out", str(third), "--config",
                 str(first / "report.json")]) == 0
    assert (third / "graph.g2o").read_bytes() == (first / "graph.g2o").read_bytes()


def test_regression_monocular_error_comes_without_the_no_vocab_warning(tmp_path: Path,
                                                                       capsys) -> None:
    """A monocular sequence used to get the "no --vocab" warning before its real error (today
    monocular sequences run the monocular VO; the error is stereo asked of one)."""
    folder = mono_folder(tmp_path / "mono")
    cfg = tmp_path / "stereo.yaml"
    cfg.write_text("run:\n  camera: stereo\n")
    assert main(["run", str(folder), "--out", str(tmp_path / "o"), "--config", str(cfg)]) == 1
    err = capsys.readouterr().err
    assert "monocular sequence" in err and "no --vocab" not in err
    assert len(err.strip().splitlines()) == 1


def test_default_logging_shows_warnings_only_and_v_adds_info(corridor_seq: Path,
                                                             tmp_path: Path, capsys) -> None:
    argv = ["run", str(corridor_seq), "--out", str(tmp_path / "o"), "--frames", "3"]
    assert main(argv) == 0
    err = capsys.readouterr().err
    assert "WARNING" in err and "no --vocab" in err
    assert "INFO" not in err
    assert main(["-v", *argv]) == 0
    assert "INFO fabslam.app.run: kitti-00: 3 frames" in capsys.readouterr().err
