"""Plain image folder reader: images (or ``left/`` + ``right/``) plus a small ``calib.yaml``.

calib.yaml keys (pixels, metres, hertz)::

    fx: 718.856        # required
    fy: 718.856        # required
    cx: 607.19         # required
    cy: 185.22         # required
    baseline: 0.537    # optional: stereo (needs left/ and right/ of rectified images)
    hz: 10             # optional frame rate when times.txt is absent (default 10)
    width: 1241        # optional, checked against the first image
    height: 376        # optional, checked against the first image
    distortion: [k1, k2, p1, p2, k3]   # optional, monocular only: images are undistorted

Optional beside it: ``times.txt`` (one time in s per frame) and ``poses.txt`` (KITTI format,
one 3x4 T_w_cam0 row per frame).
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from fabslam.core.camera import PinholeCamera, StereoCamera
from fabslam.core.errors import CalibrationError, DatasetError, TrajectoryError
from fabslam.core.geometry import relative
from fabslam.core.poses_io import read_kitti_poses, read_times
from sequences.base import Remap, Sequence, list_images, load_gray, read_yaml

logger = logging.getLogger(__name__)

CALIB_NAMES = ("calib.yaml", "calib.yml")
DEFAULT_HZ = 10.0
_REQUIRED = ("fx", "fy", "cx", "cy")
_OPTIONAL = ("baseline", "hz", "width", "height", "distortion")


@dataclass(frozen=True)
class CalibFile:
    """The contents of a calib.yaml.

    Attributes:
        path: the file it came from.
        fx, fy, cx, cy: intrinsics (px).
        baseline_m: stereo baseline (m) or None for monocular.
        hz: frame rate (Hz) or None when not given.
        width, height: image size (px) or None when not given.
        distortion: (4,) or (5,) OpenCV radial-tangential coefficients k1 k2 p1 p2 [k3], or None.
    """

    path: Path
    fx: float
    fy: float
    cx: float
    cy: float
    baseline_m: float | None = None
    hz: float | None = None
    width: int | None = None
    height: int | None = None
    distortion: np.ndarray | None = None

    def camera(self, width: int, height: int) -> PinholeCamera:
        """The pinhole camera for images of the given size (px), checked against width/height.

        Raises:
            CalibrationError: the image size disagrees with width/height of the file.
        """
        for key, want, found in (("width", self.width, width), ("height", self.height, height)):
            if want is not None and want != found:
                raise CalibrationError(
                    f"{self.path}: key '{key}' is {want}, but the first image is {width}x{height}"
                )
        try:
            return PinholeCamera(self.fx, self.fy, self.cx, self.cy, width, height)
        except CalibrationError as exc:
            raise CalibrationError(f"{self.path}: {exc}") from exc


def find_calib(folder: Path) -> Path | None:
    """The calibration YAML inside `folder`, or None."""
    for name in CALIB_NAMES:
        if (folder / name).is_file():
            return folder / name
    return None


def read_calib_yaml(path: Path, allowed: tuple[str, ...] = _OPTIONAL) -> CalibFile:
    """Read and validate a calib.yaml.

    Args:
        path: the YAML file.
        allowed: optional keys accepted besides fx, fy, cx, cy.

    Raises:
        CalibrationError: unreadable or invalid YAML, a missing, unknown or invalid key.
    """
    data = read_yaml(path)
    if not isinstance(data, dict):
        raise CalibrationError(
            f"{path}: expected a mapping of keys (fx, fy, cx, cy, ...), found {type(data).__name__}"
        )
    unknown = sorted(str(k) for k in data if k not in _REQUIRED + allowed)
    if unknown:
        raise CalibrationError(
            f"{path}: unknown key '{unknown[0]}' (allowed: {', '.join(_REQUIRED + allowed)})"
        )
    for key in _REQUIRED:
        if key not in data:
            raise CalibrationError(f"{path}: missing key '{key}' (required: fx, fy, cx, cy)")
    fx, fy, cx, cy = (_number(path, data, k) for k in _REQUIRED)
    baseline = _number(path, data, "baseline", positive=True) if "baseline" in data else None
    hz = _number(path, data, "hz", positive=True) if "hz" in data else None
    width = _integer(path, data, "width") if "width" in data else None
    height = _integer(path, data, "height") if "height" in data else None
    distortion = None
    if "distortion" in data:
        d = data["distortion"]
        if (
            not isinstance(d, list)
            or len(d) not in (4, 5)
            or not all(_is_number(v) and math.isfinite(v) for v in d)
        ):
            raise CalibrationError(
                f"{path}: key 'distortion' must be a list of 4 or 5 numbers (k1 k2 p1 p2 [k3]), "
                f"found {d!r}"
            )
        distortion = np.array(d, dtype=np.float64)
    return CalibFile(path, fx, fy, cx, cy, baseline, hz, width, height, distortion)


def _is_number(v: object) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _number(path: Path, data: dict, key: str, positive: bool = False) -> float:
    v = data[key]
    if not _is_number(v) or not math.isfinite(v) or (positive and v <= 0):
        what = "a positive number" if positive else "a finite number"
        raise CalibrationError(f"{path}: key '{key}' must be {what}, found {v!r}")
    return float(v)


def _integer(path: Path, data: dict, key: str) -> int:
    v = data[key]
    if not isinstance(v, int) or isinstance(v, bool) or v <= 0:
        raise CalibrationError(f"{path}: key '{key}' must be a positive integer, found {v!r}")
    return v


def undistorter(calib: CalibFile, camera: PinholeCamera) -> Remap | None:
    """A remap that undistorts images into `camera` (same K), or None without distortion."""
    if calib.distortion is None or not np.any(calib.distortion):
        return None
    size = (camera.width, camera.height)
    map1, map2 = cv2.initUndistortRectifyMap(
        camera.K, calib.distortion, None, camera.K, size, cv2.CV_16SC2
    )
    return Remap(map1, map2, size)


def is_folder(path: Path) -> bool:
    """True if `path` holds a calibration YAML and images (directly or in left/)."""
    if not path.is_dir() or find_calib(path) is None:
        return False
    images_dir = path / "left" if (path / "left").is_dir() else path
    return bool(list_images(images_dir))


def read_folder(path: str | os.PathLike[str]) -> Sequence:
    """Open an image folder with a calib.yaml (see the module docstring for the layout).

    Args:
        path: the folder.

    Returns:
        A lazily loading Sequence; ground_truth from poses.txt (frame 0 = identity) or None.

    Raises:
        DatasetError: no calib.yaml, no images, left/right counts differ, bad times.txt.
        CalibrationError: invalid calib.yaml (the message names the file and key).
        TrajectoryError: poses.txt is malformed or has the wrong row count.
    """
    root = Path(path).resolve()
    calib_path = find_calib(root) if root.is_dir() else None
    if calib_path is None:
        raise DatasetError(
            f"{root}: not an image folder sequence (expected {' or '.join(CALIB_NAMES)})"
        )
    calib = read_calib_yaml(calib_path)
    notes: list[str] = []
    images_dir = root / "left" if (root / "left").is_dir() else root
    left = list_images(images_dir)
    if not left:
        raise DatasetError(f"{images_dir}: no images (png, jpg, ...)")
    right: tuple[Path, ...] | None = None
    if (root / "right").is_dir():
        if images_dir != root / "left":
            raise DatasetError(f"{root}: right/ exists but left/ does not")
        right = list_images(root / "right")
        if len(right) != len(left):
            raise DatasetError(
                f"{root / 'right'}: {len(right)} images, but left/ has {len(left)} (an image is "
                "missing)"
            )
        if calib.baseline_m is None:
            raise CalibrationError(f"{calib_path}: missing key 'baseline' (right/ exists)")
        if calib.distortion is not None:
            raise CalibrationError(
                f"{calib_path}: key 'distortion' is for monocular folders; stereo images in "
                "left/ and right/ must already be rectified"
            )
    elif calib.baseline_m is not None:
        raise CalibrationError(
            f"{calib_path}: key 'baseline' given but {root / 'right'} does not exist"
        )

    height, width = load_gray(left[0]).shape
    intrinsics = calib.camera(width, height)
    # A baseline is given exactly when right/ exists (checked above).
    try:
        camera: StereoCamera | PinholeCamera = (
            intrinsics if calib.baseline_m is None else StereoCamera(intrinsics, calib.baseline_m)
        )
    except CalibrationError as exc:
        raise CalibrationError(f"{calib_path}: {exc}") from exc
    remap = undistorter(calib, intrinsics)
    if remap is not None:
        notes.append("images undistorted with calib.yaml 'distortion' (same fx, fy, cx, cy)")

    n = len(left)
    timestamps = _timestamps(root, n, calib.hz, notes)
    ground_truth = None
    gt_path = root / "poses.txt"
    if gt_path.is_file():
        T_w_c = read_kitti_poses(gt_path, expected_rows=n)
        ground_truth = relative(T_w_c[0], T_w_c)
    for note in notes:
        logger.info("%s: %s", root, note)
    return Sequence(
        name=f"folder-{root.name}",
        root=root,
        fmt="folder",
        camera=camera,
        timestamps=timestamps,
        left_paths=left,
        right_paths=right,
        ground_truth=ground_truth,
        notes=tuple(notes),
        rectify_left=remap,
    )


def _timestamps(root: Path, n: int, hz: float | None, notes: list[str]) -> np.ndarray:
    times_path = root / "times.txt"
    if times_path.is_file():
        try:
            return read_times(times_path, expected_rows=n)
        except TrajectoryError as exc:
            raise DatasetError(str(exc)) from exc
    if hz is None:
        notes.append(f"times.txt absent and no 'hz' in calib.yaml: assumed {DEFAULT_HZ:g} Hz")
        hz = DEFAULT_HZ
    return np.arange(n) / hz
