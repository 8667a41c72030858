"""EuRoC reader on a tiny ASL folder written to tmp_path with the MH_01 calibration."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from fabslam.core.camera import PinholeCamera, StereoCamera
from fabslam.core.errors import CalibrationError, DatasetError, TrajectoryError
from fabslam.core.geometry import inverse, make_pose, quat_wxyz_from_R, so3_exp, transform_points
from sequences import open_sequence
from sequences.euroc import read_euroc, read_sensor_yaml, stereo_rectify

# EuRoC MH_01_easy mav0/cam{0,1}/sensor.yaml (the same calibration ships with every sequence).
SENSOR_YAML = """\
# General sensor definitions.
sensor_type: camera
comment: VI-Sensor {name} (MT9M034)

# Sensor extrinsics wrt. the body-frame.
T_BS:
  cols: 4
  rows: 4
  data: [{T_BS}]

# Camera specific definitions.
rate_hz: 20
resolution: [752, 480]
camera_model: pinhole
intrinsics: [{intrinsics}] #fu, fv, cu, cv
distortion_model: radial-tangential
distortion_coefficients: [{distortion}]
"""
T_B_CAM0 = [
    0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975,
    0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768,
    -0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949,
    0.0, 0.0, 0.0, 1.0,
]  # fmt: skip
T_B_CAM1 = [
    0.0125552670891, -0.999755099723, 0.0182237714554, -0.0198435579556,
    0.999598781151, 0.0130119051815, 0.0251588363115, 0.0453689425024,
    -0.0253898008918, 0.0179005838253, 0.999517347078, 0.00786212447038,
    0.0, 0.0, 0.0, 1.0,
]  # fmt: skip
CAMS = {
    "cam0": (T_B_CAM0, [458.654, 457.296, 367.215, 248.375],
             [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]),
    "cam1": (T_B_CAM1, [457.587, 456.134, 379.999, 255.238],
             [-0.28368365, 0.07451284, -0.00010473, -3.55590700e-05]),
}  # fmt: skip
W, H = 752, 480
T0_NS = 1403636579763555584
FRAME_NS = 50_000_000  # 20 Hz
N = 6


def _fmt(vals: list[float]) -> str:
    return ", ".join(repr(v) for v in vals)


def body_pose(t: np.ndarray) -> np.ndarray:
    """T_R_B(t): constant velocity and constant-rate rotation about a fixed axis, which slerp
    and linear interpolation reproduce exactly."""
    t = np.asarray(t, dtype=np.float64) - T0_NS * 1e-9
    axis = np.array([0.2, -0.3, 0.9]) / np.linalg.norm([0.2, -0.3, 0.9])
    R = so3_exp(np.outer(0.8 * t + 0.1, axis))
    p = np.array([4.0, -1.0, 1.2]) + np.outer(t, [0.7, 0.2, -0.1])
    return make_pose(R, p)


def make_euroc(
    tmp_path: Path,
    *,
    stereo: bool = True,
    gt_span_ns: tuple[int, int] | None = (45_000_000, 210_000_000),
) -> Path:
    """A EuRoC folder with N frames per camera and ground truth at 200 Hz over gt_span_ns."""
    rng = np.random.default_rng(0)
    root = tmp_path / "MH_01_easy"
    mav0 = root / "mav0"
    stamps = [T0_NS + k * FRAME_NS for k in range(N)]
    for cam in ("cam0", "cam1") if stereo else ("cam0",):
        T_BS, intr, dist = CAMS[cam]
        (mav0 / cam / "data").mkdir(parents=True)
        (mav0 / cam / "sensor.yaml").write_text(
            SENSOR_YAML.format(
                name=cam, T_BS=_fmt(T_BS), intrinsics=_fmt(intr), distortion=_fmt(dist)
            )
        )
        rows = ["#timestamp [ns],filename"]
        for s in stamps:
            low = rng.integers(0, 256, (H // 16, W // 16), dtype=np.uint8)
            img = cv2.resize(low, (W, H), interpolation=cv2.INTER_LINEAR)
            assert cv2.imwrite(str(mav0 / cam / "data" / f"{s}.png"), img)
            rows.append(f"{s},{s}.png")
        (mav0 / cam / "data.csv").write_text("\n".join(rows) + "\n")
    if gt_span_ns is not None:
        t_ns = np.arange(T0_NS + gt_span_ns[0], T0_NS + gt_span_ns[1] + 1, 5_000_000)
        T = body_pose(t_ns * 1e-9)
        q = quat_wxyz_from_R(T[:, :3, :3])
        lines = [
            "#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], "
            "q_RS_y [], q_RS_z [], v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], "
            "b_w_RS_S_x [rad s^-1], b_w_RS_S_y [rad s^-1], b_w_RS_S_z [rad s^-1], "
            "b_a_RS_S_x [m s^-2], b_a_RS_S_y [m s^-2], b_a_RS_S_z [m s^-2]"
        ]
        for tn, Tk, qk in zip(t_ns, T, q, strict=True):
            vals = [*Tk[:3, 3], *qk, 0.7, 0.2, -0.1, 0, 0, 0, 0, 0, 0]
            lines.append(f"{tn}," + ",".join(f"{v:.12f}" for v in vals))
        (mav0 / "state_groundtruth_estimate0").mkdir()
        (mav0 / "state_groundtruth_estimate0" / "data.csv").write_text("\n".join(lines) + "\n")
    return root


def test_rectified_camera(tmp_path: Path) -> None:
    seq = open_sequence(make_euroc(tmp_path))
    assert seq.fmt == "euroc" and seq.name == "euroc-MH_01_easy"
    assert isinstance(seq.camera, StereoCamera)
    # |t_cam0_cam1| of the MH_01 calibration is 0.1101 m; rectification keeps it as the baseline.
    T_c0_c1 = inverse(np.reshape(T_B_CAM0, (4, 4))) @ np.reshape(T_B_CAM1, (4, 4))
    assert seq.camera.baseline_m == pytest.approx(np.linalg.norm(T_c0_c1[:3, 3]), rel=1e-9)
    assert seq.camera.baseline_m == pytest.approx(0.1101, abs=2e-4)
    cam = seq.intrinsics
    assert (cam.width, cam.height) == (W, H)
    # alpha=0 crops to valid pixels: the focal length grows less than it would for alpha=1 and
    # the principal point stays inside the image.
    assert 380 < cam.fx < 470 and cam.fx == pytest.approx(cam.fy)
    assert 0 < cam.cx < W and 0 < cam.cy < H
    frame = seq[0]
    assert frame.left.shape == (H, W) and frame.left.dtype == np.uint8
    assert frame.right is not None and frame.right.shape == (H, W)


def test_rectification_maps_align_epipolar_lines(tmp_path: Path) -> None:
    """A 3-D point seen at rectified pixels (u, v) and (u - fb/z, v) must sample the raw
    (distorted) images where cv2.projectPoints puts it in cam0 and cam1."""
    root = make_euroc(tmp_path)
    cam0 = read_sensor_yaml(root / "mav0" / "cam0" / "sensor.yaml")
    cam1 = read_sensor_yaml(root / "mav0" / "cam1" / "sensor.yaml")
    stereo, T_c0_rect, remap0, remap1 = stereo_rectify(cam0, cam1)
    T_c1_c0 = inverse(cam1.T_B_S) @ cam0.T_B_S
    maps = [cv2.convertMaps(r.map1, r.map2, cv2.CV_32FC1) for r in (remap0, remap1)]
    disparity = 20
    z = stereo.fb / disparity
    for u, v in [(376, 240), (200, 120), (550, 360), (300, 400)]:
        p_rect = stereo.left.backproject(np.array([[u, v]], float), np.array([z]))
        p_c0 = transform_points(T_c0_rect, p_rect)
        p_c1 = transform_points(T_c1_c0, p_c0)
        for (mapx, mapy), p, cam, ur in (
            (maps[0], p_c0, cam0, u),
            (maps[1], p_c1, cam1, u - disparity),
        ):
            raw, _ = cv2.projectPoints(p, np.zeros(3), np.zeros(3), cam.K, cam.D)
            np.testing.assert_allclose([mapx[v, ur], mapy[v, ur]], raw.reshape(2), atol=0.05)


def test_ground_truth_converted_to_rectified_cam0_and_trimmed(tmp_path: Path) -> None:
    root = make_euroc(tmp_path)
    seq = read_euroc(root)
    # Frame 0 (45 ms before the ground truth) and frame 5 (40 ms after) are not covered.
    assert len(seq) == N - 2
    assert any("dropped: 1 at the start, 1 at the end" in n for n in seq.notes)
    t_expected = (T0_NS + FRAME_NS * np.arange(1, N - 1)) * 1e-9
    np.testing.assert_allclose(seq.timestamps, t_expected, rtol=0, atol=1e-6)
    assert seq.left_paths[0].name == f"{T0_NS + FRAME_NS}.png"
    assert seq.right_paths is not None and seq.right_paths[0].name == seq.left_paths[0].name

    cam0 = read_sensor_yaml(root / "mav0" / "cam0" / "sensor.yaml")
    cam1 = read_sensor_yaml(root / "mav0" / "cam1" / "sensor.yaml")
    _, T_c0_rect, _, _ = stereo_rectify(cam0, cam1)
    T_R_rect = body_pose(t_expected) @ cam0.T_B_S @ T_c0_rect
    expected = inverse(T_R_rect[0]) @ T_R_rect
    assert seq.ground_truth is not None
    np.testing.assert_allclose(seq.ground_truth[0], np.eye(4), atol=1e-9)
    np.testing.assert_allclose(seq.ground_truth, expected, atol=1e-6)


def test_no_trimming_means_no_ground_truth(tmp_path: Path) -> None:
    seq = read_euroc(make_euroc(tmp_path), trim_to_ground_truth=False)
    assert len(seq) == N and seq.ground_truth is None
    assert any("trimming disabled" in n for n in seq.notes)


def test_full_coverage_keeps_every_frame(tmp_path: Path) -> None:
    seq = read_euroc(make_euroc(tmp_path, gt_span_ns=(0, (N - 1) * FRAME_NS)))
    assert len(seq) == N and seq.ground_truth is not None
    assert not any("dropped" in n for n in seq.notes)


def test_mav0_folder_and_monocular(tmp_path: Path) -> None:
    root = make_euroc(tmp_path, stereo=False, gt_span_ns=None)
    seq = open_sequence(root / "mav0")
    assert isinstance(seq.camera, PinholeCamera) and not seq.is_stereo
    assert seq.ground_truth is None and len(seq) == N
    assert seq[2].left.shape == (H, W)


# ---- bad input ------------------------------------------------------------------------------


def test_left_right_stamps_must_match(tmp_path: Path) -> None:
    root = make_euroc(tmp_path)
    csv = root / "mav0" / "cam1" / "data.csv"
    lines = csv.read_text().splitlines()
    csv.write_text("\n".join(lines[:-1]) + "\n")
    with pytest.raises(DatasetError, match=r"cam1/data\.csv: left/right timestamps differ"):
        read_euroc(root)


def test_listed_image_missing(tmp_path: Path) -> None:
    root = make_euroc(tmp_path)
    victim = root / "mav0" / "cam0" / "data" / f"{T0_NS + 2 * FRAME_NS}.png"
    victim.unlink()
    with pytest.raises(DatasetError, match=rf"{victim.name}: image missing \(listed at .*:4\)"):
        read_euroc(root)


def test_sensor_yaml_without_intrinsics(tmp_path: Path) -> None:
    root = make_euroc(tmp_path)
    yml = root / "mav0" / "cam1" / "sensor.yaml"
    yml.write_text(
        "\n".join(ln for ln in yml.read_text().splitlines() if not ln.startswith("intrinsics"))
    )
    with pytest.raises(CalibrationError, match=r"cam1/sensor\.yaml: key 'intrinsics'"):
        read_euroc(root)


def test_wrong_raw_image_size_fails_on_load(tmp_path: Path) -> None:
    root = make_euroc(tmp_path)
    bad = root / "mav0" / "cam1" / "data" / f"{T0_NS + 3 * FRAME_NS}.png"
    cv2.imwrite(str(bad), np.zeros((H, W - 8), np.uint8))
    seq = read_euroc(root)
    with pytest.raises(DatasetError, match=rf"{bad.name}: raw image is 744x480"):
        seq[2]  # frame 3 of the folder is frame 2 after trimming


def test_corrupt_image_fails_on_load(tmp_path: Path) -> None:
    root = make_euroc(tmp_path)
    bad = root / "mav0" / "cam0" / "data" / f"{T0_NS + 4 * FRAME_NS}.png"
    bad.write_bytes(b"\x89PNG but not really")
    seq = read_euroc(root)
    with pytest.raises(DatasetError, match=rf"{bad.name}: cannot decode image"):
        seq[3]


def test_malformed_ground_truth(tmp_path: Path) -> None:
    root = make_euroc(tmp_path)
    gt = root / "mav0" / "state_groundtruth_estimate0" / "data.csv"
    lines = gt.read_text().splitlines()
    lines[3] = ",".join(lines[3].split(",")[:5])
    gt.write_text("\n".join(lines) + "\n")
    with pytest.raises(TrajectoryError, match=r"data\.csv:4: expected at least 8 columns"):
        read_euroc(root)
