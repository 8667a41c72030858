"""KITTI odometry reader: ``sequences/NN/{image_0, image_1, calib.txt, times.txt}``.

Ground truth, when present, is ``sequences/../poses/NN.txt`` (one 3x4 T_w_cam0 row per frame).
The synthetic town (sequences.synthetic.generate) writes this same layout.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np

from fabslam.core.camera import PinholeCamera, StereoCamera
from fabslam.core.errors import CalibrationError, DatasetError, TrajectoryError, at
from fabslam.core.geometry import relative
from fabslam.core.poses_io import read_kitti_poses, read_times
from fabslam.core.textio import data_lines
from sequences.base import Sequence, list_images, load_gray

logger = logging.getLogger(__name__)

# KITTI odometry is recorded at about 10 Hz (0.1036 s spacing in sequence 00's times.txt).
KITTI_HZ = 10.0


def is_kitti(path: Path) -> bool:
    """True if `path` looks like a KITTI odometry sequence folder."""
    return (path / "image_0").is_dir() and (path / "calib.txt").is_file()


def read_calib(path: Path) -> dict[str, np.ndarray]:
    """Read a KITTI calib.txt: lines ``KEY: v1 ... v12`` holding row-major 3x4 projections.

    Returns:
        Key (without colon) -> (3, 4) matrix, for every row of 12 numbers (P0..P3, Tr); rows
        with another count are skipped, except P0 and P1, which must have 12.

    Raises:
        CalibrationError: unreadable file, a line without ``KEY:``, or non-numeric values.
    """
    mats: dict[str, np.ndarray] = {}
    for lineno, s in data_lines(path, CalibrationError):
        key, sep, rest = s.partition(":")
        if not sep:
            raise CalibrationError(f"{at(path, lineno)}expected 'KEY: 12 numbers', found {s!r}")
        try:
            vals = np.array([float(v) for v in rest.split()])
        except ValueError as exc:
            raise CalibrationError(f"{at(path, lineno)}non-numeric value in {key} ({exc})") from exc
        if len(vals) != 12:
            if key.strip() in ("P0", "P1"):
                raise CalibrationError(
                    f"{at(path, lineno)}{key.strip()} must have 12 numbers (a 3x4 projection), "
                    f"found {len(vals)}"
                )
            continue
        if not np.all(np.isfinite(vals)):
            raise CalibrationError(f"{at(path, lineno)}non-finite value in {key}")
        mats[key.strip()] = vals.reshape(3, 4)
    return mats


def read_kitti(path: str | os.PathLike[str]) -> Sequence:
    """Open a KITTI odometry sequence folder (stereo when image_1 exists, else monocular).

    Args:
        path: the ``sequences/NN`` folder.

    Returns:
        A lazily loading Sequence; ground_truth is T_w_cam0 with frame 0 = identity.

    Raises:
        DatasetError: missing folders or images, left/right file lists that differ, bad times.
        CalibrationError: calib.txt missing P0 (or P1 while image_1 exists), or not rectified.
        TrajectoryError: the ground-truth pose file is malformed or has the wrong row count.
    """
    root = Path(path).resolve()
    if not is_kitti(root):
        raise DatasetError(f"{root}: not a KITTI sequence (expected image_0/ and calib.txt)")
    notes: list[str] = []
    left = list_images(root / "image_0")
    if not left:
        raise DatasetError(f"{root / 'image_0'}: no images")
    right: tuple[Path, ...] | None = None
    if (root / "image_1").is_dir():
        right = list_images(root / "image_1")
        _check_pairs(root, left, right)
    else:
        notes.append("image_1/ absent: monocular")

    calib_path = root / "calib.txt"
    mats = read_calib(calib_path)
    if "P0" not in mats:
        raise CalibrationError(f"{calib_path}: no P0 row (projection of camera 0)")
    first = load_gray(left[0])
    height, width = first.shape
    camera: StereoCamera | PinholeCamera
    if right is not None:
        if "P1" not in mats:
            raise CalibrationError(
                f"{calib_path}: no P1 row, but image_1/ exists (stereo needs the projection of "
                "camera 1)"
            )
        try:
            camera = StereoCamera.from_projections(mats["P0"], mats["P1"], width, height)
        except CalibrationError as exc:
            raise CalibrationError(f"{calib_path}: {exc}") from exc
    else:
        P0 = mats["P0"]
        try:
            camera = PinholeCamera(P0[0, 0], P0[1, 1], P0[0, 2], P0[1, 2], width, height)
        except CalibrationError as exc:
            raise CalibrationError(f"{calib_path}: {exc}") from exc

    n = len(left)
    times_path = root / "times.txt"
    if times_path.is_file():
        try:
            timestamps = read_times(times_path, expected_rows=n)
        except TrajectoryError as exc:
            raise DatasetError(str(exc)) from exc
    else:
        timestamps = np.arange(n) / KITTI_HZ
        notes.append(f"times.txt absent: assumed {KITTI_HZ:g} Hz")

    gt_path = root.parent.parent / "poses" / f"{root.name}.txt"
    ground_truth = None
    if gt_path.is_file():
        T_w_c = read_kitti_poses(gt_path, expected_rows=n)
        ground_truth = relative(T_w_c[0], T_w_c)
    else:
        notes.append(f"no ground truth at {gt_path}")
    for note in notes:
        logger.info("%s: %s", root, note)
    # A synthetic town (synth.json at its top) is KITTI on disk but should not say "kitti".
    town = (root.parent.parent / "synth.json").is_file()
    return Sequence(
        name=f"{'synth' if town else 'kitti'}-{root.name}",
        root=root,
        fmt="kitti",
        camera=camera,
        timestamps=timestamps,
        left_paths=left,
        right_paths=right,
        ground_truth=ground_truth,
        notes=tuple(notes),
    )


def _check_pairs(root: Path, left: tuple[Path, ...], right: tuple[Path, ...]) -> None:
    """Left and right images pair by file name; any unpaired file is an error."""
    left_names = [p.name for p in left]
    right_names = [p.name for p in right]
    if left_names == right_names:
        return
    only_left = sorted(set(left_names) - set(right_names))
    only_right = sorted(set(right_names) - set(left_names))
    if only_left:
        raise DatasetError(
            f"{root / 'image_1' / only_left[0]}: image missing ({len(only_left)} image_0 file(s) "
            f"without an image_1 partner; image_0 has {len(left)}, image_1 has {len(right)})"
        )
    raise DatasetError(
        f"{root / 'image_0' / only_right[0]}: image missing ({len(only_right)} image_1 file(s) "
        f"without an image_0 partner; image_0 has {len(left)}, image_1 has {len(right)})"
    )


def world_ground_truth(seq: Sequence) -> np.ndarray | None:
    """Per-frame cam0 poses in a frame shared by several sequences, when the dataset has one.

    The synthetic town writes ``world_poses/NN.txt`` beside ``poses/``: T_town_cam0 for every
    session in one town frame, so maps merged from several sessions can be judged in it.

    Returns:
        (N, 4, 4) poses, or None when the sequence is not KITTI-layout or has no such file.
    """
    if seq.fmt not in ("kitti", "synthetic"):
        return None
    path = seq.root.parent.parent / "world_poses" / f"{seq.root.name}.txt"
    if not path.is_file():
        return None
    # The file covers every frame on disk; `seq` may be only its first frames (Sequence.head).
    on_disk = len(list_images(seq.root / "image_0"))
    return read_kitti_poses(path, expected_rows=on_disk)[: len(seq)]
