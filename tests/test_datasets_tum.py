"""TUM RGB-D reader on tiny sequences written to tmp_path."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import need

from fabslam.core.camera import PinholeCamera
from fabslam.core.errors import CalibrationError, DatasetError, TrajectoryError
from fabslam.core.geometry import inverse, make_pose, so3_exp
from fabslam.core.poses_io import Trajectory, write_tum
from sequences import open_sequence
from sequences.tum import read_tum_rgbd

W, H = 64, 48
T0 = 1305031102.175304
# About 30 Hz like the Kinect, with the slight jitter real stamps have.
IMAGE_T = T0 + np.array([0.0, 0.0331, 0.0667, 0.1001, 0.1335, 0.1668])


def camera_pose(t: np.ndarray) -> np.ndarray:
    """T_w_cam(t): constant velocity and rotation rate about a fixed axis (exact under slerp)."""
    s = np.asarray(t, dtype=np.float64) - T0
    axis = np.array([0.5, 0.5, -0.7]) / np.linalg.norm([0.5, 0.5, -0.7])
    return make_pose(
        so3_exp(np.outer(1.5 * s + 0.2, axis)),
        np.array([1.0, 2.0, 0.5]) + np.outer(s, [0.3, -0.2, 0.4]),
    )


def make_tum(
    tmp_path: Path,
    name: str = "rgbd_dataset_freiburg1_xyz",
    gt_t: np.ndarray | None = None,
) -> Path:
    rng = np.random.default_rng(0)
    root = tmp_path / name
    (root / "rgb").mkdir(parents=True)
    lines = ["# color images", "# file: 'rgbd_dataset_freiburg1_xyz.bag'", "# timestamp filename"]
    for t in IMAGE_T:
        rel = f"rgb/{t:.6f}.png"
        assert cv2.imwrite(str(root / rel), rng.integers(0, 256, (H, W, 3), dtype=np.uint8))
        lines.append(f"{t:.6f} {rel}")
    (root / "rgb.txt").write_text("\n".join(lines) + "\n")
    if gt_t is not None:
        write_tum(root / "groundtruth.txt", Trajectory(gt_t, camera_pose(gt_t)))
    return root


def test_defaults_by_sensor_name(tmp_path: Path) -> None:
    seq = open_sequence(make_tum(tmp_path))
    assert seq.fmt == "tum" and seq.name == "tum-rgbd_dataset_freiburg1_xyz"
    assert isinstance(seq.camera, PinholeCamera) and not seq.is_stereo
    cam = seq.camera
    expected = (517.3, 516.5, 318.6, 255.3, W, H)
    assert (cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height) == expected
    assert any("freiburg1 intrinsics" in n for n in seq.notes)
    assert any("radially distorted" in n for n in seq.notes)
    assert seq.ground_truth is None
    np.testing.assert_allclose(seq.timestamps, IMAGE_T, rtol=0, atol=1e-6)
    frame = seq[1]
    assert frame.left.shape == (H, W) and frame.right is None  # colour -> gray


def test_freiburg3_is_not_distorted(tmp_path: Path) -> None:
    seq = read_tum_rgbd(make_tum(tmp_path, name="rgbd_dataset_freiburg3_long_office_household"))
    assert (seq.camera.fx, seq.camera.fy) == (535.4, 539.2)
    assert not any("distorted" in n for n in seq.notes)


def test_calib_yaml_overrides_defaults_and_rgb_txt_path_accepted(tmp_path: Path) -> None:
    root = make_tum(tmp_path, name="my_own_recording")
    (root / "calib.yaml").write_text("fx: 500\nfy: 501\ncx: 31.5\ncy: 23.5\nwidth: 64\n")
    seq = open_sequence(root / "rgb.txt")
    assert (seq.camera.fx, seq.camera.fy, seq.camera.cx, seq.camera.cy) == (500, 501, 31.5, 23.5)
    assert seq.root == root.resolve()


def test_calib_yaml_distortion_undistorts(tmp_path: Path) -> None:
    root = make_tum(tmp_path, name="my_own_recording")
    (root / "calib.yaml").write_text(
        "fx: 50\nfy: 50\ncx: 31.5\ncy: 23.5\ndistortion: [0.26, -0.95, -0.005, 0.003, 1.16]\n"
    )
    seq = read_tum_rgbd(root)
    assert seq.rectify_left is not None
    assert seq[0].left.shape == (H, W)
    raw = cv2.imread(str(seq.left_paths[0]), cv2.IMREAD_GRAYSCALE)
    assert not np.array_equal(seq[0].left, raw)


def test_ground_truth_interpolated_and_trimmed(tmp_path: Path) -> None:
    # 100 Hz ground truth from 0.050 s to 0.120 s after T0: image 0 (50 ms before) and image 5
    # (47 ms after) are beyond the 0.02 s association limit; image 1 (17 ms before) is within.
    gt_t = T0 + np.arange(0.050, 0.1201, 0.01)
    seq = read_tum_rgbd(make_tum(tmp_path, gt_t=gt_t))
    assert len(seq) == 4
    np.testing.assert_allclose(seq.timestamps, IMAGE_T[1:5], rtol=0, atol=1e-6)
    assert any("dropped: 1 at the start, 1 at the end" in n for n in seq.notes)
    # Images 1 (17 ms before the span) and 4 (13.5 ms after it) get the nearest end pose.
    T = camera_pose(np.clip(IMAGE_T[1:5], gt_t[0], gt_t[-1]))
    expected = inverse(T[0]) @ T
    assert seq.ground_truth is not None
    np.testing.assert_allclose(seq.ground_truth, expected, atol=2e-6)


def test_ground_truth_gap_is_noted(tmp_path: Path) -> None:
    gt_t = T0 + np.concatenate([np.arange(-0.01, 0.04, 0.01), np.arange(0.09, 0.18, 0.01)])
    seq = read_tum_rgbd(make_tum(tmp_path, gt_t=gt_t))
    assert len(seq) == len(IMAGE_T)
    # Image 2 (0.0667) is 26.7 ms from the nearest sample (0.03 -> 0.09 gap).
    assert any("1 frame(s) lie in gaps" in n for n in seq.notes)
    np.testing.assert_allclose(
        seq.ground_truth, inverse(camera_pose(IMAGE_T[:1])) @ camera_pose(IMAGE_T), atol=2e-6
    )


# ---- bad input ------------------------------------------------------------------------------


def test_unknown_sensor_without_calib(tmp_path: Path) -> None:
    root = make_tum(tmp_path, name="kitchen_walk")
    with pytest.raises(CalibrationError, match=r"kitchen_walk: no calib\.yaml .* add .*calib"):
        read_tum_rgbd(root)


def test_listed_image_missing(tmp_path: Path) -> None:
    root = make_tum(tmp_path)
    victim = root / f"rgb/{IMAGE_T[3]:.6f}.png"
    victim.unlink()
    with pytest.raises(DatasetError, match=rf"{victim.name}: image missing \(listed at .*rgb\.txt"):
        read_tum_rgbd(root)


def test_malformed_rgb_txt(tmp_path: Path) -> None:
    root = make_tum(tmp_path)
    with (root / "rgb.txt").open("a") as f:
        f.write("1305031109.0 rgb/x.png extra\n")
    with pytest.raises(DatasetError, match=r"rgb\.txt:10: expected 'timestamp path'"):
        read_tum_rgbd(root)


def test_corrupt_image_fails_on_load(tmp_path: Path) -> None:
    root = make_tum(tmp_path)
    (root / f"rgb/{IMAGE_T[2]:.6f}.png").write_text("not an image")
    seq = read_tum_rgbd(root)
    with pytest.raises(DatasetError, match=r"cannot decode image"):
        seq[2]


def test_malformed_groundtruth(tmp_path: Path) -> None:
    root = make_tum(tmp_path)
    (root / "groundtruth.txt").write_text("# t x y z qx qy qz qw\n1305031102.2 1 2 3 0 0 0\n")
    with pytest.raises(TrajectoryError, match=r"groundtruth\.txt:2: expected 8 numbers"):
        read_tum_rgbd(root)


# ---- real data ------------------------------------------------------------------------------


def test_real_fr2_desk_ground_truth(tmp_path: Path, shared_data: Path) -> None:
    """The real fr2/desk ground truth (with its repeated stamps) against image stamps taken
    from a real estimate of that sequence (the images themselves are stand-ins)."""
    gt_file = need(shared_data / "trajectories" / "fr2_desk_groundtruth.txt")
    est = need(shared_data / "trajectories" / "fr2_desk_ORB.txt")
    stamps = [ln.split()[0] for ln in est.read_text().splitlines() if ln[:1].isdigit()][:20]
    root = tmp_path / "rgbd_dataset_freiburg2_desk"
    (root / "rgb").mkdir(parents=True)
    img = np.zeros((480, 640), np.uint8)
    for s in stamps:
        assert cv2.imwrite(str(root / f"rgb/{s}.png"), img)
    (root / "rgb.txt").write_text("".join(f"{s} rgb/{s}.png\n" for s in stamps))
    (root / "groundtruth.txt").symlink_to(gt_file)
    seq = open_sequence(root)
    assert len(seq) == 20 and (seq.camera.fx, seq.camera.cy) == (520.9, 249.7)
    assert seq.ground_truth is not None
    np.testing.assert_allclose(seq.ground_truth[0], np.eye(4), atol=1e-12)
    # fr2/desk moves slowly: well under 0.2 m and 0.2 rad in its first 0.65 s.
    assert np.linalg.norm(seq.ground_truth[-1, :3, 3]) < 0.2
    assert np.arccos((np.trace(seq.ground_truth[-1, :3, :3]) - 1) / 2) < 0.2
    assert not any("gaps" in n for n in seq.notes)
