"""EuRoC MAV (ASL layout) reader: ``mav0/cam0``, ``mav0/cam1``, ``state_groundtruth_estimate0``.

Each camera folder holds ``data/*.png``, ``data.csv`` (``timestamp_ns,filename``) and
``sensor.yaml`` (intrinsics [fu, fv, cu, cv], radial-tangential distortion, resolution and
T_BS, the camera's pose in the body (IMU) frame). The stereo pair is rectified here with
cv2.stereoRectify (alpha = 0: only valid pixels); images are remapped as they load.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from fabslam.core.camera import PinholeCamera, StereoCamera
from fabslam.core.errors import CalibrationError, DatasetError, TrajectoryError, at
from fabslam.core.geometry import (
    R_from_quat_wxyz,
    check_poses,
    make_pose,
    relative,
)
from fabslam.core.limits import MAX_COORDINATE_M, MAX_TIME_S, first_beyond
from fabslam.core.textio import data_lines
from sequences.base import (
    Remap,
    Sequence,
    covered_frames,
    ground_truth_for_frames,
    load_gray,
    read_yaml,
)

logger = logging.getLogger(__name__)

# Image and ground-truth stamps are associated within this limit (s), as TUM's associate.py
# does; EuRoC ground truth runs at 200 Hz, so interior frames are always far closer.
MAX_ASSOCIATION_DT = 0.02


@dataclass(frozen=True)
class EurocCamera:
    """One camera's sensor.yaml.

    Attributes:
        path: the sensor.yaml it came from.
        T_B_S: (4, 4) pose of the camera (sensor S) in the body frame B (m).
        K: (3, 3) intrinsic matrix of the raw (distorted) image (px).
        D: (4,) or (5,) radial-tangential coefficients k1 k2 p1 p2 [k3] (OpenCV order).
        size: (width, height) of the raw images (px).
    """

    path: Path
    T_B_S: np.ndarray
    K: np.ndarray
    D: np.ndarray
    size: tuple[int, int]


def find_mav0(path: Path) -> Path | None:
    """The ``mav0`` folder of a EuRoC sequence given it or its parent, else None."""
    for cand in (path / "mav0", path):
        if (cand / "cam0").is_dir() and (cand / "cam0" / "data.csv").is_file():
            return cand
    return None


def is_euroc(path: Path) -> bool:
    """True if `path` is a EuRoC sequence folder (holding mav0/cam0) or its mav0 folder."""
    return find_mav0(path) is not None


def read_sensor_yaml(path: Path) -> EurocCamera:
    """Read a EuRoC camera sensor.yaml.

    Raises:
        CalibrationError: missing file, invalid YAML, missing or malformed keys, an unsupported
            camera or distortion model, or a T_BS that is not a rigid transform.
    """
    if not path.is_file():
        raise CalibrationError(f"{path}: camera calibration file missing")
    # Some copies start with OpenCV's "%YAML:1.0" directive.
    data = read_yaml(path, strip_directives=True)
    if not isinstance(data, dict):
        raise CalibrationError(f"{path}: expected a mapping of keys, found {type(data).__name__}")
    model = data.get("camera_model", "pinhole")
    if model != "pinhole":
        raise CalibrationError(f"{path}: camera_model {model!r} not supported (pinhole only)")
    dist_model = data.get("distortion_model", "radial-tangential")
    if dist_model not in ("radial-tangential", "radtan"):
        raise CalibrationError(
            f"{path}: distortion_model {dist_model!r} not supported (radial-tangential only)"
        )
    tbs = data.get("T_BS")
    if not isinstance(tbs, dict) or "data" not in tbs:
        raise CalibrationError(f"{path}: missing key 'T_BS' with a 'data' list of 16 numbers")
    T_B_S = _numbers(path, "T_BS.data", tbs["data"], (16,)).reshape(4, 4)
    try:
        T_B_S = check_poses(T_B_S[None], what="T_BS")[0]
    except TrajectoryError as exc:
        raise CalibrationError(f"{path}: {exc}") from exc
    fu, fv, cu, cv = _numbers(path, "intrinsics", data.get("intrinsics"), (4,))
    D = _numbers(path, "distortion_coefficients", data.get("distortion_coefficients"), (4, 5))
    w, h = _numbers(path, "resolution", data.get("resolution"), (2,))
    if fu <= 0 or fv <= 0 or w <= 0 or h <= 0 or w != int(w) or h != int(h):
        raise CalibrationError(
            f"{path}: need positive focal lengths and an integer resolution, found intrinsics "
            f"{[fu, fv, cu, cv]} and resolution {[w, h]}"
        )
    K = np.array([[fu, 0.0, cu], [0.0, fv, cv], [0.0, 0.0, 1.0]])
    return EurocCamera(path, T_B_S, K, D, (int(w), int(h)))


def _numbers(path: Path, key: str, value: object, lengths: tuple[int, ...]) -> np.ndarray:
    ok = isinstance(value, list) and len(value) in lengths
    if ok and isinstance(value, list):
        try:
            arr = np.array([float(v) for v in value], dtype=np.float64)
        except (TypeError, ValueError):
            ok = False
        else:
            ok = bool(np.all(np.isfinite(arr)))
    if not ok:
        want = " or ".join(str(n) for n in lengths)
        raise CalibrationError(
            f"{path}: key '{key}' must be a list of {want} numbers, found {value!r}"
        )
    return arr


def read_image_csv(path: Path) -> tuple[np.ndarray, tuple[Path, ...]]:
    """Read a camera data.csv: ``timestamp_ns,filename`` per line, '#' header.

    Returns:
        (N,) int64 timestamps (ns) and the N image paths under the sibling ``data/`` folder.

    Raises:
        DatasetError: malformed lines, unsorted stamps, or a listed image that does not exist.
    """
    stamps: list[int] = []
    images: list[Path] = []
    for lineno, s in data_lines(path, DatasetError):
        fields = [f.strip() for f in s.split(",")]
        if len(fields) != 2:
            raise DatasetError(
                f"{at(path, lineno)}expected 'timestamp_ns,filename', found {len(fields)} fields"
            )
        try:
            t = int(fields[0])
        except ValueError as exc:
            raise DatasetError(
                f"{at(path, lineno)}timestamp {fields[0]!r} is not an integer (ns)"
            ) from exc
        if not 0 <= t <= MAX_TIME_S * 1e9:
            raise DatasetError(f"{at(path, lineno)}timestamp {t} ns is not in [0, "
                               f"{MAX_TIME_S:g} s]")
        if stamps and t <= stamps[-1]:
            raise DatasetError(f"{at(path, lineno)}timestamp {t} not after previous {stamps[-1]}")
        image = path.parent / "data" / fields[1]
        if not image.is_file():
            raise DatasetError(f"{image}: image missing (listed at {path}:{lineno})")
        stamps.append(t)
        images.append(image)
    if not images:
        raise DatasetError(f"{path}: no images listed")
    return np.array(stamps, dtype=np.int64), tuple(images)


def read_groundtruth_csv(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Read ``state_groundtruth_estimate0/data.csv`` (t_ns, p_RS_R xyz, q_RS wxyz, ...).

    Returns:
        (K,) times (s) and (K, 4, 4) body poses T_R_B in the ground-truth world frame R.

    Raises:
        TrajectoryError: fewer than 8 columns, non-numeric values, unsorted stamps.
    """
    stamps: list[int] = []
    rows: list[list[float]] = []
    for lineno, s in data_lines(path, TrajectoryError):
        fields = s.split(",")
        if len(fields) < 8:
            raise TrajectoryError(
                f"{at(path, lineno)}expected at least 8 columns (t_ns, p xyz, q wxyz), found "
                f"{len(fields)}"
            )
        try:
            t = int(fields[0])
            vals = [float(f) for f in fields[1:8]]
        except ValueError as exc:
            raise TrajectoryError(f"{at(path, lineno)}non-numeric value ({exc})") from exc
        q_max = float(np.max(np.abs(vals[3:7]))) if np.all(np.isfinite(vals)) else 0.0
        if (not np.all(np.isfinite(vals))
                or q_max * np.linalg.norm(np.divide(vals[3:7], max(q_max, 1e-300))) < 1e-6):
            raise TrajectoryError(f"{at(path, lineno)}non-finite value or zero quaternion")
        if not 0 <= t <= MAX_TIME_S * 1e9 or first_beyond(vals[:3], MAX_COORDINATE_M) is not None:
            raise TrajectoryError(f"{at(path, lineno)}timestamp {t} ns or position beyond "
                                  f"{MAX_TIME_S:g} s / {MAX_COORDINATE_M:g} m")
        # Scaled so that a quaternion of 1e308 keeps its direction (its norm overflows).
        vals[3:7] = [v / q_max for v in vals[3:7]]
        if stamps and t <= stamps[-1]:
            raise TrajectoryError(
                f"{at(path, lineno)}timestamp {t} not after previous {stamps[-1]}"
            )
        stamps.append(t)
        rows.append(vals)
    if not rows:
        raise TrajectoryError(f"{path}: no poses in file")
    v = np.array(rows)
    return np.array(stamps, dtype=np.int64) * 1e-9, make_pose(R_from_quat_wxyz(v[:, 3:7]), v[:, :3])


def stereo_rectify(
    cam0: EurocCamera, cam1: EurocCamera
) -> tuple[StereoCamera, np.ndarray, Remap, Remap]:
    """Rectify a calibrated pair (alpha = 0, zero disparity at infinity).

    Returns:
        The rectified StereoCamera (baseline from the rectified projection of cam1), the
        (4, 4) pose T_cam0_cam0rect of the rectified left camera in the raw cam0 frame (a pure
        rotation), and the left and right image remaps.

    Raises:
        CalibrationError: different resolutions, or a pair that does not rectify to cam1 at +x.
    """
    if cam0.size != cam1.size:
        raise CalibrationError(
            f"{cam1.path}: resolution {cam1.size} differs from cam0's {cam0.size}"
        )
    # stereoRectify wants the motion from cam0 coordinates to cam1 coordinates: T_cam1_cam0.
    T_cam1_cam0 = relative(cam1.T_B_S, cam0.T_B_S)
    R1, R2, P1, P2, _, _, _ = cv2.stereoRectify(
        cam0.K,
        cam0.D,
        cam1.K,
        cam1.D,
        cam0.size,
        T_cam1_cam0[:3, :3],
        T_cam1_cam0[:3, 3:],
        flags=cv2.CALIB_ZERO_DISPARITY,
        alpha=0,
    )
    w, h = cam0.size
    try:
        camera = StereoCamera.from_projections(P1, P2, w, h)
    except CalibrationError as exc:
        raise CalibrationError(f"{cam0.path} + {cam1.path}: {exc}") from exc
    left = Remap(
        *cv2.initUndistortRectifyMap(cam0.K, cam0.D, R1, P1, cam0.size, cv2.CV_16SC2), cam0.size
    )
    right = Remap(
        *cv2.initUndistortRectifyMap(cam1.K, cam1.D, R2, P2, cam1.size, cv2.CV_16SC2), cam1.size
    )
    # R1 rotates raw cam0 coordinates into the rectified frame: p_rect = R1 p_cam0.
    return camera, make_pose(R1.T, np.zeros(3)), left, right


def undistort_mono(cam0: EurocCamera) -> tuple[PinholeCamera, Remap]:
    """Undistort a single camera (alpha = 0) into a pinhole camera of the same size."""
    K_new, _ = cv2.getOptimalNewCameraMatrix(cam0.K, cam0.D, cam0.size, 0)
    w, h = cam0.size
    camera = PinholeCamera(K_new[0, 0], K_new[1, 1], K_new[0, 2], K_new[1, 2], w, h)
    maps = cv2.initUndistortRectifyMap(cam0.K, cam0.D, None, K_new, cam0.size, cv2.CV_16SC2)
    return camera, Remap(*maps, cam0.size)


def read_euroc(
    path: str | os.PathLike[str],
    max_dt: float = MAX_ASSOCIATION_DT,
    trim_to_ground_truth: bool = True,
) -> Sequence:
    """Open a EuRoC ASL sequence (rectified stereo when cam1 exists, else undistorted mono).

    Ground truth is the body pose T_R_B, converted to the rectified cam0 frame
    (T_R_cam0rect = T_R_B @ T_B_cam0 @ T_cam0_cam0rect), interpolated at the image times and
    re-expressed so that frame 0 is the identity. EuRoC cameras start recording before and
    stop after the motion capture: with `trim_to_ground_truth` the frames the ground truth does
    not cover (more than `max_dt` outside its time span) are dropped and the count noted;
    otherwise every frame is kept and the sequence has no ground truth.

    Args:
        path: the sequence folder (holding mav0/) or the mav0 folder.
        max_dt: association limit between image and ground-truth stamps (s).
        trim_to_ground_truth: drop frames the ground truth does not cover.

    Raises:
        DatasetError: missing files or images, left/right stamps that differ, wrong image size.
        CalibrationError: a malformed sensor.yaml.
        TrajectoryError: a malformed ground-truth csv.
    """
    root = Path(path).resolve()
    mav0 = find_mav0(root)
    if mav0 is None:
        raise DatasetError(f"{root}: not a EuRoC sequence (expected mav0/cam0/data.csv)")
    notes: list[str] = []
    cam0 = read_sensor_yaml(mav0 / "cam0" / "sensor.yaml")
    stamps, left = read_image_csv(mav0 / "cam0" / "data.csv")
    _check_size(left[0], cam0)
    right: tuple[Path, ...] | None = None
    remap_right: Remap | None = None
    camera: StereoCamera | PinholeCamera
    if (mav0 / "cam1").is_dir():
        cam1 = read_sensor_yaml(mav0 / "cam1" / "sensor.yaml")
        stamps1, right = read_image_csv(mav0 / "cam1" / "data.csv")
        _check_stamps(mav0, stamps, stamps1)
        _check_size(right[0], cam1)
        camera, T_cam0_rect, remap_left, remap_right = stereo_rectify(cam0, cam1)
        notes.append("stereo rectified from sensor.yaml (cv2.stereoRectify, alpha=0)")
    else:
        camera, remap_left = undistort_mono(cam0)
        T_cam0_rect = np.eye(4)
        notes.append("cam1/ absent: monocular, cam0 undistorted (alpha=0)")
    timestamps = stamps * 1e-9

    ground_truth = None
    gt_path = mav0 / "state_groundtruth_estimate0" / "data.csv"
    if gt_path.is_file():
        t_gt, T_R_B = read_groundtruth_csv(gt_path)
        run = ground_truth_for_frames(timestamps, t_gt, T_R_B, max_dt)
        keep = covered_frames(run, len(left), trim_to_ground_truth,
                              "state_groundtruth_estimate0/data.csv", max_dt, notes)
        if keep is not None and run is not None:  # keep is None whenever run is
            timestamps, left = timestamps[keep], left[keep]
            right = right[keep] if right is not None else None
            T_R_c = run.T_w_c @ cam0.T_B_S @ T_cam0_rect
            ground_truth = relative(T_R_c[0], T_R_c)
    else:
        notes.append("state_groundtruth_estimate0/data.csv absent: no ground truth")
    for note in notes:
        logger.info("%s: %s", root, note)
    return Sequence(
        name=f"euroc-{mav0.parent.name}",
        root=mav0.parent,
        fmt="euroc",
        camera=camera,
        timestamps=timestamps,
        left_paths=left,
        right_paths=right,
        ground_truth=ground_truth,
        notes=tuple(notes),
        rectify_left=remap_left,
        rectify_right=remap_right,
    )


def _check_stamps(mav0: Path, stamps0: np.ndarray, stamps1: np.ndarray) -> None:
    """Left and right images pair by timestamp; EuRoC triggers both cameras together."""
    if len(stamps0) == len(stamps1) and np.array_equal(stamps0, stamps1):
        return
    only0 = np.setdiff1d(stamps0, stamps1)
    only1 = np.setdiff1d(stamps1, stamps0)
    first = (
        f"cam0 stamp {only0[0]} has no cam1 image"
        if len(only0)
        else (f"cam1 stamp {only1[0]} has no cam0 image")
    )
    raise DatasetError(
        f"{mav0 / 'cam1' / 'data.csv'}: left/right timestamps differ from "
        f"{mav0 / 'cam0' / 'data.csv'} ({len(only0)} only in cam0, {len(only1)} only in cam1; "
        f"{first})"
    )


def _check_size(image: Path, cam: EurocCamera) -> None:
    height, width = load_gray(image).shape
    if (width, height) != cam.size:
        raise DatasetError(
            f"{image}: image is {width}x{height}, {cam.path} says {cam.size[0]}x{cam.size[1]}"
        )
