"""TUM RGB-D reader (monocular): ``rgb.txt`` (``t path`` per line), optional ``groundtruth.txt``.

TUM sequences ship no intrinsics file. A ``calib.yaml`` beside rgb.txt (fx, fy, cx, cy, and
optionally width, height, distortion; see sequences.folder) takes precedence;
otherwise the published defaults of the freiburg1/2/3 sensors are chosen by the folder name.
Depth images are not used.
"""

from __future__ import annotations

import logging
import os
import re
from pathlib import Path

import numpy as np

from fabslam.core.camera import PinholeCamera
from fabslam.core.errors import CalibrationError, DatasetError, at
from fabslam.core.geometry import relative
from fabslam.core.poses_io import read_tum
from fabslam.core.textio import data_lines
from sequences.base import (
    Remap,
    Sequence,
    covered_frames,
    ground_truth_for_frames,
    load_gray,
)
from sequences.folder import find_calib, read_calib_yaml, undistorter

logger = logging.getLogger(__name__)

# The limit TUM's associate.py uses to pair timestamps of two streams (s).
MAX_ASSOCIATION_DT = 0.02

# Published intrinsics of the TUM RGB-D colour cameras (fx, fy, cx, cy in px, 640x480 images).
# freiburg1 and freiburg2 images are radially distorted; freiburg3 images are undistorted.
TUM_DEFAULT_INTRINSICS = {
    "1": (517.3, 516.5, 318.6, 255.3),
    "2": (520.9, 521.0, 325.1, 249.7),
    "3": (535.4, 539.2, 320.1, 247.6),
}
_SENSOR = re.compile(r"(?:freiburg|fr)([123])(?![0-9])", re.IGNORECASE)


def is_tum(path: Path) -> bool:
    """True if `path` is a TUM sequence folder (holds rgb.txt) or rgb.txt itself."""
    return (path / "rgb.txt").is_file() or (path.name == "rgb.txt" and path.is_file())


def read_image_list(path: Path) -> tuple[np.ndarray, tuple[Path, ...]]:
    """Read a TUM image list (rgb.txt): ``timestamp relative/path`` per line, '#' comments.

    Returns:
        (N,) times (s) and the N image paths (resolved against the list's folder).

    Raises:
        DatasetError: a malformed line, unsorted times, or a listed image that does not exist.
    """
    times: list[float] = []
    paths: list[Path] = []
    for lineno, s in data_lines(path, DatasetError):
        fields = s.split()
        if len(fields) != 2:
            raise DatasetError(
                f"{at(path, lineno)}expected 'timestamp path', found {len(fields)} fields"
            )
        try:
            t = float(fields[0])
        except ValueError as exc:
            raise DatasetError(f"{at(path, lineno)}non-numeric timestamp {fields[0]!r}") from exc
        if times and t <= times[-1]:
            raise DatasetError(f"{at(path, lineno)}timestamp {t} not after previous {times[-1]}")
        image = path.parent / fields[1]
        if not image.is_file():
            raise DatasetError(f"{image}: image missing (listed at {path}:{lineno})")
        times.append(t)
        paths.append(image)
    if not paths:
        raise DatasetError(f"{path}: no images listed")
    return np.array(times), tuple(paths)


def read_tum_rgbd(
    path: str | os.PathLike[str],
    max_dt: float = MAX_ASSOCIATION_DT,
    trim_to_ground_truth: bool = True,
) -> Sequence:
    """Open a TUM RGB-D sequence as a monocular sequence of its colour images.

    Ground truth (the colour camera's optical frame in the mocap world) is interpolated at the
    image times. Images more than `max_dt` outside the ground truth's time span have none:
    with `trim_to_ground_truth` those leading/trailing frames are dropped (and noted),
    otherwise the sequence keeps every frame and has no ground truth.

    Args:
        path: the sequence folder (holding rgb.txt) or rgb.txt itself.
        max_dt: association limit between image and ground-truth stamps (s).
        trim_to_ground_truth: drop frames the ground truth does not cover.

    Raises:
        DatasetError: no rgb.txt, malformed lines, missing images.
        CalibrationError: invalid calib.yaml, or no calib.yaml and an unknown sensor.
        TrajectoryError: groundtruth.txt is malformed.
    """
    p = Path(path).resolve()
    root = p.parent if p.name == "rgb.txt" and p.is_file() else p
    list_path = root / "rgb.txt"
    if not list_path.is_file():
        raise DatasetError(f"{root}: not a TUM RGB-D sequence (expected rgb.txt)")
    timestamps, images = read_image_list(list_path)
    notes: list[str] = []

    height, width = load_gray(images[0]).shape
    camera, remap = _camera(root, width, height, notes)

    ground_truth = None
    gt_path = root / "groundtruth.txt"
    if gt_path.is_file():
        # Real TUM ground truth repeats a stamp now and then (fr2/desk): keep the first.
        gt = read_tum(gt_path, drop_duplicate_times=True)
        run = ground_truth_for_frames(timestamps, gt.t, gt.T_w_c, max_dt)
        keep = covered_frames(run, len(images), trim_to_ground_truth, gt_path.name, max_dt,
                              notes)
        if keep is not None and run is not None:  # keep is None whenever run is
            timestamps, images = timestamps[keep], images[keep]
            ground_truth = relative(run.T_w_c[0], run.T_w_c)
    else:
        notes.append("groundtruth.txt absent: no ground truth")
    for note in notes:
        logger.info("%s: %s", root, note)
    return Sequence(
        name=f"tum-{root.name}",
        root=root,
        fmt="tum",
        camera=camera,
        timestamps=timestamps,
        left_paths=images,
        ground_truth=ground_truth,
        notes=tuple(notes),
        rectify_left=remap,
    )


def _camera(
    root: Path, width: int, height: int, notes: list[str]
) -> tuple[PinholeCamera, Remap | None]:
    """Intrinsics from calib.yaml, else from the freiburg sensor named in the folder name."""
    calib_path = find_calib(root)
    if calib_path is not None:
        calib = read_calib_yaml(calib_path, allowed=("width", "height", "distortion"))
        camera = calib.camera(width, height)
        remap = undistorter(calib, camera)
        if remap is not None:
            notes.append(f"images undistorted with {calib_path.name} 'distortion'")
        return camera, remap
    match = _SENSOR.search(root.name)
    if match is None:
        raise CalibrationError(
            f"{root}: no calib.yaml and the folder name names no TUM sensor (freiburg1/2/3): "
            f"add {root / 'calib.yaml'} with fx, fy, cx, cy"
        )
    sensor = match.group(1)
    fx, fy, cx, cy = TUM_DEFAULT_INTRINSICS[sensor]
    notes.append(
        f"no calib.yaml: assumed the published freiburg{sensor} intrinsics fx={fx} fy={fy} "
        f"cx={cx} cy={cy}"
    )
    if sensor in ("1", "2"):
        notes.append(
            f"freiburg{sensor} images are radially distorted and used as recorded (add "
            "calib.yaml with 'distortion' to undistort them)"
        )
    return PinholeCamera(fx, fy, cx, cy, width, height), None
