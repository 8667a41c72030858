"""Image folder + calib.yaml reader on tiny folders written to tmp_path."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from fabslam.core.camera import PinholeCamera, StereoCamera
from fabslam.core.errors import CalibrationError, DatasetError, TrajectoryError
from fabslam.core.geometry import inverse, make_pose, so3_exp
from fabslam.core.poses_io import write_kitti_poses
from sequences import open_sequence
from sequences.folder import read_folder

W, H = 32, 24
CALIB = "fx: 40.0\nfy: 41.0\ncx: 15.5\ncy: 11.5\n"


def write_images(folder: Path, names: list[str], seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    for name in names:
        assert cv2.imwrite(str(folder / name), rng.integers(0, 256, (H, W), dtype=np.uint8))


def make_mono(tmp_path: Path, calib: str = CALIB, n: int = 4) -> Path:
    root = tmp_path / "walk"
    write_images(root, [f"img{k}.png" for k in range(n)])
    (root / "calib.yaml").write_text(calib)
    return root


def make_stereo(tmp_path: Path, calib: str = CALIB + "baseline: 0.12\n", n: int = 3) -> Path:
    root = tmp_path / "rig"
    write_images(root / "left", [f"{k:04d}.jpg" for k in range(n)], seed=1)
    write_images(root / "right", [f"{k:04d}.jpg" for k in range(n)], seed=2)
    (root / "calib.yaml").write_text(calib)
    return root


def test_mono_folder_natural_order_and_default_rate(tmp_path: Path) -> None:
    seq = open_sequence(make_mono(tmp_path, n=12))
    assert seq.fmt == "folder" and seq.name == "folder-walk" and len(seq) == 12
    assert [p.name for p in seq.left_paths[:3]] == ["img0.png", "img1.png", "img2.png"]
    assert seq.left_paths[-1].name == "img11.png"  # natural order: img2 before img10
    assert isinstance(seq.camera, PinholeCamera)
    assert (seq.camera.fx, seq.camera.fy, seq.camera.cx, seq.camera.cy) == (40, 41, 15.5, 11.5)
    assert (seq.camera.width, seq.camera.height) == (W, H)
    np.testing.assert_allclose(seq.timestamps, np.arange(12) / 10.0)
    assert any("assumed 10 Hz" in n for n in seq.notes)
    assert seq[11].left.shape == (H, W)


def test_hz_times_and_poses(tmp_path: Path) -> None:
    root = make_mono(tmp_path, CALIB + "hz: 25\nwidth: 32\nheight: 24\n")
    assert np.allclose(read_folder(root).timestamps, np.arange(4) / 25.0)
    (root / "times.txt").write_text("0.5\n0.6\n0.75\n0.8\n")
    rng = np.random.default_rng(3)
    T = make_pose(so3_exp(rng.normal(0, 0.2, (4, 3))), rng.normal(0, 1, (4, 3)))
    write_kitti_poses(root / "poses.txt", T)
    seq = read_folder(root)
    np.testing.assert_allclose(seq.timestamps, [0.5, 0.6, 0.75, 0.8])
    assert seq.ground_truth is not None
    np.testing.assert_allclose(seq.ground_truth, inverse(T[0]) @ T, atol=1e-7)


def test_stereo_folder(tmp_path: Path) -> None:
    seq = read_folder(make_stereo(tmp_path))
    assert isinstance(seq.camera, StereoCamera) and seq.camera.baseline_m == 0.12
    frame = seq[2]
    assert frame.right is not None and frame.right.shape == frame.left.shape == (H, W)


def test_distortion_is_applied_to_mono(tmp_path: Path) -> None:
    root = make_mono(tmp_path, CALIB + "distortion: [-0.3, 0.1, 0.0, 0.0]\n")
    seq = read_folder(root)
    raw = cv2.imread(str(seq.left_paths[0]), cv2.IMREAD_GRAYSCALE)
    expected = cv2.undistort(raw, seq.camera.K, np.array([-0.3, 0.1, 0.0, 0.0]))
    # Same maps, fixed-point vs float remap: a few grey levels at most.
    assert np.abs(seq[0].left.astype(int) - expected.astype(int))[4:-4, 4:-4].max() <= 8


# ---- bad input ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("calib", "match"),
    [
        ("fx: 40.0\nfy: 41.0\ncx: 15.5\n", r"calib\.yaml: missing key 'cy'"),
        (CALIB + "fx_typo: 3\n", r"calib\.yaml: unknown key 'fx_typo'"),
        (CALIB.replace("40.0", "fast"), r"calib\.yaml: key 'fx' must be a finite number"),
        (CALIB.replace("40.0", "-40.0"), r"calib\.yaml: PinholeCamera: focal lengths"),
        (CALIB + "hz: 0\n", r"calib\.yaml: key 'hz' must be a positive number"),
        (CALIB + "width: 33\n", r"calib\.yaml: key 'width' is 33, but the first image is 32x24"),
        (CALIB + "height: 2.5\n", r"calib\.yaml: key 'height' must be a positive integer"),
        (CALIB + "distortion: [1, 2]\n", r"calib\.yaml: key 'distortion' must be a list"),
        ("fx: [1, 2\ncy: 3\n", r"calib\.yaml:\d+: invalid YAML"),
        ("- 1\n- 2\n", r"calib\.yaml: expected a mapping"),
        (CALIB + "baseline: 0.1\n", r"calib\.yaml: key 'baseline' given but .*right does not"),
    ],
)
def test_bad_calib_yaml(tmp_path: Path, calib: str, match: str) -> None:
    with pytest.raises(CalibrationError, match=match):
        read_folder(make_mono(tmp_path, calib))


def test_stereo_without_baseline(tmp_path: Path) -> None:
    with pytest.raises(CalibrationError, match=r"calib\.yaml: missing key 'baseline'"):
        read_folder(make_stereo(tmp_path, CALIB))


def test_right_image_missing(tmp_path: Path) -> None:
    root = make_stereo(tmp_path)
    (root / "right" / "0001.jpg").unlink()
    with pytest.raises(DatasetError, match=r"rig/right: 2 images, but left/ has 3"):
        read_folder(root)


def test_left_right_size_mismatch_fails_on_load(tmp_path: Path) -> None:
    root = make_stereo(tmp_path)
    cv2.imwrite(str(root / "right" / "0002.jpg"), np.zeros((H - 4, W), np.uint8))
    seq = read_folder(root)
    assert seq[1].right is not None
    with pytest.raises(DatasetError, match=r"right/0002\.jpg: image is 32x20"):
        seq[2]


def test_corrupt_image_opens_lazily(tmp_path: Path) -> None:
    root = make_mono(tmp_path, n=8)
    (root / "img5.png").write_bytes(b"\x00" * 100)
    seq = read_folder(root)  # opening succeeds: frame 5 is not decoded yet
    assert seq[4].left.shape == (H, W)
    with pytest.raises(DatasetError, match=r"img5\.png: cannot decode image"):
        seq[5]


def test_bad_times_and_poses(tmp_path: Path) -> None:
    root = make_mono(tmp_path)
    (root / "times.txt").write_text("0.0\n0.1\n0.1\n0.3\n")
    with pytest.raises(DatasetError, match=r"times\.txt:3: time 0\.1 not after previous"):
        read_folder(root)
    (root / "times.txt").unlink()
    write_kitti_poses(root / "poses.txt", np.repeat(np.eye(4)[None], 3, axis=0))
    with pytest.raises(TrajectoryError, match=r"poses\.txt: expected 4 poses, found 3"):
        read_folder(root)


def test_no_calib(tmp_path: Path) -> None:
    root = make_mono(tmp_path)
    (root / "calib.yaml").unlink()
    with pytest.raises(DatasetError, match=r"walk: not an image folder sequence"):
        read_folder(root)
