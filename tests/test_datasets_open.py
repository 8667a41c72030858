"""open_sequence: format detection, forced formats, summaries, and the shared reader helpers."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from test_datasets_euroc import make_euroc
from test_datasets_folder import make_mono, make_stereo
from test_datasets_kitti import make_kitti
from test_datasets_tum import make_tum

from fabslam.core.errors import DatasetError
from fabslam.core.geometry import make_pose, so3_exp
from sequences import FORMATS, detect_format, open_sequence, sequence_summary
from sequences.base import Remap, ground_truth_for_frames


def test_detects_every_format(tmp_path: Path) -> None:
    kitti = make_kitti(tmp_path / "k", np.random.default_rng(0))
    euroc = make_euroc(tmp_path / "e", gt_span_ns=None)
    tum = make_tum(tmp_path / "t")
    folder = make_mono(tmp_path / "f")
    stereo_folder = make_stereo(tmp_path / "s")
    assert detect_format(kitti) == "kitti"
    assert detect_format(euroc) == "euroc" and detect_format(euroc / "mav0") == "euroc"
    assert detect_format(tum) == "tum" and detect_format(tum / "rgb.txt") == "tum"
    assert detect_format(folder) == "folder" and detect_format(stereo_folder) == "folder"
    for path, fmt in [(kitti, "kitti"), (euroc, "euroc"), (tum, "tum"), (folder, "folder")]:
        assert open_sequence(path).fmt == fmt
        assert open_sequence(str(path), fmt=fmt).fmt == fmt


def test_formats_listed() -> None:
    assert set(FORMATS) == {"kitti", "euroc", "tum", "folder", "synthetic"}


def test_forced_format_that_does_not_match(tmp_path: Path) -> None:
    tum = make_tum(tmp_path)
    with pytest.raises(DatasetError, match="not a KITTI sequence"):
        open_sequence(tum, fmt="kitti")
    with pytest.raises(DatasetError, match=r"not a EuRoC sequence \(expected mav0/cam0"):
        open_sequence(tum, fmt="euroc")


def test_unknown_format(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match=r"unknown sequence format 'rosbag' \(known: kitti"):
        open_sequence(tmp_path, fmt="rosbag")


def test_path_that_is_not_a_sequence(tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(
        DatasetError,
        match=r"not a sequence \(looked for KITTI: image_0/ and "
        r"calib\.txt; EuRoC: .*; TUM RGB-D: rgb\.txt; image "
        r"folder: .*calib\.yaml\)",
    ) as info:
        open_sequence(tmp_path)
    assert str(tmp_path) in str(info.value)
    with pytest.raises(DatasetError, match=r"nowhere: no such file or folder"):
        open_sequence(tmp_path / "nowhere")


def test_summary_is_json_ready(tmp_path: Path) -> None:
    seq = open_sequence(make_kitti(tmp_path, np.random.default_rng(1), times=False))
    summary = sequence_summary(seq)
    assert json.loads(json.dumps(summary)) == summary
    assert summary["name"] == "kitti-00" and summary["format"] == "kitti"
    assert summary["frames"] == 5 and summary["stereo"] is True
    assert summary["size"] == [40, 30]
    assert summary["baseline"] == pytest.approx(0.5)
    assert summary["has_ground_truth"] is False
    assert summary["duration_s"] == pytest.approx(0.4)
    assert "times.txt absent: assumed 10 Hz" in summary["notes"]
    mono = sequence_summary(open_sequence(make_mono(tmp_path)))
    assert mono["stereo"] is False and mono["baseline"] is None


def test_ground_truth_for_frames_covers_and_interpolates() -> None:
    t_gt = np.array([1.0, 1.1, 1.2, 1.3])
    rng = np.random.default_rng(2)
    T = make_pose(so3_exp(np.outer([0, 1, 2, 3], [0.0, 0.0, 0.1])), rng.normal(0, 1, (4, 3)))
    t_frames = np.array([0.95, 0.985, 1.05, 1.3, 1.319, 1.35])
    run = ground_truth_for_frames(t_frames, t_gt, T, max_dt=0.02)
    assert run is not None and (run.first, run.stop) == (1, 5) and run.far_inside == 1
    np.testing.assert_allclose(run.T_w_c[0], T[0])  # just before the span: nearest end pose
    np.testing.assert_allclose(run.T_w_c[1, :3, 3], (T[0, :3, 3] + T[1, :3, 3]) / 2)
    np.testing.assert_allclose(
        run.T_w_c[1, :3, :3], so3_exp(np.array([0.0, 0.0, 0.05])), atol=1e-12
    )
    np.testing.assert_allclose(run.T_w_c[2:], T[[3, 3]])
    assert ground_truth_for_frames(np.array([5.0, 6.0]), t_gt, T, 0.02) is None


def test_remap_checks_input_size() -> None:
    mapx, mapy = np.meshgrid(np.arange(4, dtype=np.float32), np.arange(3, dtype=np.float32))
    remap = Remap(mapx, mapy, (4, 3))
    img = np.arange(12, dtype=np.uint8).reshape(3, 4)
    np.testing.assert_array_equal(remap(img), img)
    with pytest.raises(DatasetError, match=r"raw image is 5x3, calibration says 4x3"):
        remap(np.zeros((3, 5), np.uint8))
