"""KITTI odometry reader: tiny sequences written to tmp_path, and the shared real clip."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import need

from fabslam.core.camera import PinholeCamera, StereoCamera
from fabslam.core.errors import CalibrationError, DatasetError, TrajectoryError
from fabslam.core.geometry import inverse, make_pose, so3_exp
from fabslam.core.poses_io import write_kitti_poses
from sequences import open_sequence
from sequences.kitti import read_kitti

W, H, N = 40, 30, 5
FX, CX, CY, BASELINE = 100.0, 19.5, 14.5, 0.5


def _projection(tx: float) -> str:
    P = np.array([[FX, 0, CX, tx], [0, FX, CY, 0], [0, 0, 1, 0]])
    return " ".join(f"{v:.12e}" for v in P.reshape(-1))


def _poses(rng: np.random.Generator, n: int) -> np.ndarray:
    """n random poses whose first is NOT the identity (so re-expression is exercised)."""
    return make_pose(so3_exp(rng.normal(0, 0.3, (n, 3))), rng.normal(0, 2.0, (n, 3)))


def make_kitti(
    tmp_path: Path,
    rng: np.random.Generator,
    *,
    stereo: bool = True,
    p1: bool = True,
    times: bool = True,
    poses: np.ndarray | None = None,
) -> Path:
    seq = tmp_path / "sequences" / "00"
    cams = ["image_0", "image_1"] if stereo else ["image_0"]
    for cam in cams:
        (seq / cam).mkdir(parents=True)
        for k in range(N):
            img = rng.integers(0, 256, (H, W), dtype=np.uint8)
            assert cv2.imwrite(str(seq / cam / f"{k:06d}.png"), img)
    lines = [f"P0: {_projection(0.0)}"]
    if p1:
        lines.append(f"P1: {_projection(-FX * BASELINE)}")
    (seq / "calib.txt").write_text("\n".join(lines) + "\n")
    if times:
        (seq / "times.txt").write_text("".join(f"{0.1036 * k:.6e}\n" for k in range(N)))
    if poses is not None:
        (tmp_path / "poses").mkdir()
        write_kitti_poses(tmp_path / "poses" / "00.txt", poses)
    return seq


def test_stereo_sequence_fields(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    T_w_c = _poses(rng, N)
    seq = read_kitti(make_kitti(tmp_path, rng, poses=T_w_c))
    assert seq.fmt == "kitti" and seq.name == "kitti-00" and len(seq) == N
    assert isinstance(seq.camera, StereoCamera)
    assert seq.camera.baseline_m == pytest.approx(BASELINE, abs=1e-12)
    cam = seq.intrinsics
    assert (cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height) == (FX, FX, CX, CY, W, H)
    np.testing.assert_allclose(seq.timestamps, 0.1036 * np.arange(N), atol=1e-9)
    assert seq.notes == ()
    frame = seq[3]
    assert frame.index == 3 and frame.t == pytest.approx(0.1036 * 3)
    expected = cv2.imread(str(seq.left_paths[3]), cv2.IMREAD_GRAYSCALE)
    np.testing.assert_array_equal(frame.left, expected)
    assert frame.right is not None and frame.right.shape == (H, W)


def test_ground_truth_is_reexpressed_with_frame0_identity(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    T_w_c = _poses(rng, N)
    seq = read_kitti(make_kitti(tmp_path, rng, poses=T_w_c))
    assert seq.ground_truth is not None
    np.testing.assert_allclose(seq.ground_truth[0], np.eye(4), atol=1e-9)
    # Relative motions are unchanged by the re-expression.
    for k in range(1, N):
        np.testing.assert_allclose(
            inverse(seq.ground_truth[k - 1]) @ seq.ground_truth[k],
            inverse(T_w_c[k - 1]) @ T_w_c[k],
            atol=1e-7,
        )


def test_missing_times_assumes_10hz_and_no_gt_is_noted(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    seq = read_kitti(make_kitti(tmp_path, rng, times=False))
    np.testing.assert_allclose(seq.timestamps, np.arange(N) / 10.0)
    assert any("times.txt absent: assumed 10 Hz" in n for n in seq.notes)
    assert any("no ground truth" in n for n in seq.notes)
    assert seq.ground_truth is None


def test_monocular_without_image_1(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    seq = read_kitti(make_kitti(tmp_path, rng, stereo=False, p1=False))
    assert isinstance(seq.camera, PinholeCamera) and not seq.is_stereo
    assert seq[0].right is None
    assert any("monocular" in n for n in seq.notes)


def test_synthetic_alias_reads_kitti_layout(tmp_path: Path) -> None:
    rng = np.random.default_rng(4)
    seq = open_sequence(make_kitti(tmp_path, rng), fmt="synthetic")
    assert seq.fmt == "kitti" and len(seq) == N


# ---- bad input ------------------------------------------------------------------------------


def test_image_1_missing_a_file_fails_at_open(tmp_path: Path) -> None:
    seq = make_kitti(tmp_path, np.random.default_rng(5))
    (seq / "image_1" / "000003.png").unlink()
    with pytest.raises(DatasetError, match=r"image_1/000003\.png: image missing"):
        read_kitti(seq)


def test_corrupt_image_fails_on_load_only(tmp_path: Path) -> None:
    seq_dir = make_kitti(tmp_path, np.random.default_rng(6))
    (seq_dir / "image_0" / "000004.png").write_bytes(b"this is not a png at all")
    seq = read_kitti(seq_dir)  # lazy: opening does not decode frame 4
    assert seq[3].left.shape == (H, W)
    with pytest.raises(DatasetError, match=r"image_0/000004\.png: cannot decode image"):
        seq[4]


def test_left_right_size_mismatch_fails_on_load(tmp_path: Path) -> None:
    seq_dir = make_kitti(tmp_path, np.random.default_rng(7))
    cv2.imwrite(str(seq_dir / "image_1" / "000002.png"), np.zeros((H, W + 2), np.uint8))
    seq = read_kitti(seq_dir)
    with pytest.raises(DatasetError, match=r"image_1/000002\.png: image is 42x30"):
        seq[2]


def test_calib_without_p1_is_a_calibration_error(tmp_path: Path) -> None:
    seq = make_kitti(tmp_path, np.random.default_rng(8), p1=False)
    with pytest.raises(CalibrationError, match=r"calib\.txt: no P1 row"):
        read_kitti(seq)


def test_calib_with_short_row(tmp_path: Path) -> None:
    seq = make_kitti(tmp_path, np.random.default_rng(9))
    (seq / "calib.txt").write_text("P0: 1 2 3\nP1: " + _projection(-50.0) + "\n")
    with pytest.raises(CalibrationError, match=r"calib\.txt:1: P0 must have 12 numbers"):
        read_kitti(seq)


def test_pose_file_with_11_columns(tmp_path: Path) -> None:
    rng = np.random.default_rng(10)
    seq = make_kitti(tmp_path, rng, poses=_poses(rng, N))
    gt = tmp_path / "poses" / "00.txt"
    lines = gt.read_text().splitlines()
    lines[2] = " ".join(lines[2].split()[:11])
    gt.write_text("\n".join(lines) + "\n")
    with pytest.raises(TrajectoryError, match=r"00\.txt:3: expected 12 numbers .* found 11"):
        read_kitti(seq)


def test_pose_file_with_wrong_row_count(tmp_path: Path) -> None:
    rng = np.random.default_rng(11)
    seq = make_kitti(tmp_path, rng, poses=_poses(rng, N - 1))
    with pytest.raises(TrajectoryError, match=r"poses/00\.txt: expected 5 poses, found 4"):
        read_kitti(seq)


def test_times_with_wrong_count(tmp_path: Path) -> None:
    seq = make_kitti(tmp_path, np.random.default_rng(12))
    (seq / "times.txt").write_text("0.0\n0.1\n")
    with pytest.raises(DatasetError, match=r"times\.txt: expected 5 times, found 2"):
        read_kitti(seq)


def test_not_kitti(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="not a KITTI sequence"):
        read_kitti(tmp_path)


# ---- real data ------------------------------------------------------------------------------


def test_real_kitti_06(shared_data: Path) -> None:
    seq_dir = need(shared_data / "kitti" / "sequences" / "06")
    seq = open_sequence(seq_dir)
    assert seq.fmt == "kitti" and len(seq) == 51
    assert isinstance(seq.camera, StereoCamera)
    assert (seq.intrinsics.width, seq.intrinsics.height) == (1226, 370)
    assert seq.camera.baseline_m == pytest.approx(0.537, abs=1e-3)
    assert seq.ground_truth is not None and seq.ground_truth.shape == (51, 4, 4)
    np.testing.assert_allclose(seq.ground_truth[0], np.eye(4), atol=1e-6)
    # About 60 m of driving, mostly forward (+z of camera 0).
    assert 50.0 < seq.ground_truth[-1, 2, 3] < 70.0
    assert any("assumed 10 Hz" in n for n in seq.notes)
    frame = seq[50]
    assert frame.left.shape == (370, 1226) and frame.left.dtype == np.uint8
    assert frame.right is not None and frame.right.shape == (370, 1226)
