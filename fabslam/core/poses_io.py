"""Trajectory file formats: KITTI (3x4 row-major per line) and TUM (t x y z qx qy qz qw).

Readers validate and raise `TrajectoryError` naming the file and line; writers are atomic.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fabslam.core.atomic import write_text_atomic
from fabslam.core.errors import TrajectoryError, at
from fabslam.core.geometry import (
    ROTATION_TOL,
    R_from_quat_wxyz,
    is_rotation,
    make_pose,
    quat_wxyz_from_R,
)
from fabslam.core.limits import MAX_COORDINATE_M, MAX_TIME_S, first_beyond
from fabslam.core.textio import data_lines

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class Trajectory:
    """Timestamped poses.

    Attributes:
        t: (N,) times in seconds, strictly increasing.
        T_w_c: (N, 4, 4) float64 poses of the camera (or body) c in the world frame w.
    """

    t: np.ndarray
    T_w_c: np.ndarray

    def __post_init__(self) -> None:
        t = np.asarray(self.t, dtype=np.float64)
        T = np.asarray(self.T_w_c, dtype=np.float64)
        if t.ndim != 1 or T.ndim != 3 or T.shape[1:] != (4, 4) or len(t) != len(T):
            raise TrajectoryError(
                f"Trajectory: expected t (N,) and T_w_c (N, 4, 4), found {t.shape} and {T.shape}"
            )
        if len(t) > 1 and np.any(np.diff(t) <= 0):
            raise TrajectoryError("Trajectory: timestamps must be strictly increasing")
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "T_w_c", T)

    def __len__(self) -> int:
        return len(self.t)

    @property
    def positions(self) -> np.ndarray:
        """(N, 3) positions in w (m)."""
        return self.T_w_c[:, :3, 3]


def _rows(path: Path) -> list[tuple[int, list[str]]]:
    if not path.is_file():
        raise TrajectoryError(f"{path}: no such file")
    rows = []
    for lineno, s in data_lines(path, TrajectoryError):
        rows.append((lineno, s.replace(",", " ").split()))
    if not rows:
        raise TrajectoryError(f"{path}: no poses in file")
    return rows


def _floats(path: Path, lineno: int, fields: list[str]) -> np.ndarray:
    try:
        vals = np.array([float(f) for f in fields])
    except ValueError as exc:
        raise TrajectoryError(f"{at(path, lineno)}non-numeric value ({exc})") from exc
    if not np.all(np.isfinite(vals)):
        raise TrajectoryError(f"{at(path, lineno)}non-finite value")
    return vals


def _check_position(path: Path, lineno: int, p: np.ndarray) -> None:
    if first_beyond(p, MAX_COORDINATE_M) is not None:
        raise TrajectoryError(f"{at(path, lineno)}position {np.max(np.abs(p)):.3g} m is beyond "
                              f"{MAX_COORDINATE_M:g} m: not a trajectory")


def _check_time(path: Path, lineno: int, t: float) -> None:
    if not abs(t) <= MAX_TIME_S:
        raise TrajectoryError(f"{at(path, lineno)}timestamp {t:.6g} s is beyond "
                              f"{MAX_TIME_S:g} s (the year 2286); nanoseconds? give seconds")


def read_kitti_poses(path: str | os.PathLike[str], expected_rows: int | None = None) -> np.ndarray:
    """Read a KITTI pose file: one row-major 3x4 matrix (12 numbers) per line.

    Args:
        path: file path.
        expected_rows: if given, the number of poses the file must hold (e.g. frame count).

    Returns:
        (N, 4, 4) float64 poses T_w_cam0.

    Raises:
        TrajectoryError: wrong column count, non-numeric values, non-rotations, wrong row count.
    """
    path = Path(path)
    rows = _rows(path)
    out = np.empty((len(rows), 4, 4))
    for k, (lineno, fields) in enumerate(rows):
        if len(fields) != 12:
            raise TrajectoryError(
                f"{at(path, lineno)}expected 12 numbers (a 3x4 pose), found {len(fields)}"
            )
        M = _floats(path, lineno, fields).reshape(3, 4)
        if not is_rotation(M[:, :3], tol=ROTATION_TOL):
            raise TrajectoryError(f"{at(path, lineno)}rotation block is not a rotation matrix")
        _check_position(path, lineno, M[:, 3])
        out[k] = make_pose(M[:, :3], M[:, 3])
    if expected_rows is not None and len(out) != expected_rows:
        raise TrajectoryError(f"{path}: expected {expected_rows} poses, found {len(out)}")
    return out


def write_kitti_poses(path: str | os.PathLike[str], T_w_c: np.ndarray) -> None:
    """Write (N, 4, 4) poses as a KITTI pose file (atomic)."""
    T = np.asarray(T_w_c, dtype=np.float64)
    lines = [" ".join(f"{v:.9e}" for v in M[:3, :].reshape(-1)) for M in T]
    write_text_atomic(path, "\n".join(lines) + "\n")


def read_tum(path: str | os.PathLike[str], drop_duplicate_times: bool = False) -> Trajectory:
    """Read a TUM trajectory: ``t x y z qx qy qz qw`` per line (comments with #).

    Args:
        path: file path.
        drop_duplicate_times: skip (with a warning) a line whose timestamp equals the previous
            one, keeping the first; real TUM ground truth has such lines (fr2/desk, line 10863),
            and evo's nearest-stamp matching uses the first of them too.

    Raises:
        TrajectoryError: wrong column count, non-numeric values, zero quaternion, unsorted times.
    """
    path = Path(path)
    rows = _rows(path)
    t = np.empty(len(rows))
    T = np.empty((len(rows), 4, 4))
    k = 0
    for lineno, fields in rows:
        if len(fields) != 8:
            raise TrajectoryError(
                f"{at(path, lineno)}expected 8 numbers (t x y z qx qy qz qw), found {len(fields)}"
            )
        v = _floats(path, lineno, fields)
        _check_time(path, lineno, v[0])
        _check_position(path, lineno, v[1:4])
        q_wxyz = np.array([v[7], v[4], v[5], v[6]])
        # Scaled before the norm: a quaternion of 1e308 (or finite components whose norm
        # overflows, 1e300) is a valid direction whose squared norm overflows.
        q_max = np.max(np.abs(q_wxyz))
        if q_max * np.linalg.norm(q_wxyz / max(q_max, 1e-300)) < 1e-6:
            raise TrajectoryError(f"{at(path, lineno)}zero quaternion")
        if k > 0 and drop_duplicate_times and v[0] == t[k - 1]:
            logger.warning("%sduplicate timestamp %r skipped", at(path, lineno), float(v[0]))
            continue
        if k > 0 and v[0] <= t[k - 1]:
            raise TrajectoryError(
                f"{at(path, lineno)}timestamp {v[0]} not after previous {t[k - 1]}"
            )
        t[k] = v[0]
        T[k] = make_pose(R_from_quat_wxyz(q_wxyz / q_max), v[1:4])
        k += 1
    return Trajectory(t[:k], T[:k])


def write_tum(path: str | os.PathLike[str], traj: Trajectory) -> None:
    """Write a trajectory in TUM format (x y z w quaternion order on disk; atomic)."""
    q = quat_wxyz_from_R(traj.T_w_c[:, :3, :3])
    p = traj.positions
    stamps = [f"{t:.9f}" for t in traj.t]
    if len(stamps) > 1 and np.any(np.diff([float(s) for s in stamps]) <= 0):
        # Steps below the 9 decimals would be written as equal stamps: use the shortest text
        # that reads back as the same float instead.
        stamps = [repr(float(t)) for t in traj.t]
    lines = [
        f"{t} {x:.9f} {y:.9f} {z:.9f} {qx:.9f} {qy:.9f} {qz:.9f} {qw:.9f}"
        for t, (x, y, z), (qw, qx, qy, qz) in zip(stamps, p, q, strict=True)
    ]
    write_text_atomic(path, "# timestamp tx ty tz qx qy qz qw\n" + "\n".join(lines) + "\n")


def read_times(path: str | os.PathLike[str], expected_rows: int | None = None) -> np.ndarray:
    """Read a KITTI-style times file: one time in seconds per line, strictly increasing.

    Raises:
        TrajectoryError: non-numeric, unsorted, or wrong count.
    """
    path = Path(path)
    rows = _rows(path)
    t = np.empty(len(rows))
    for k, (lineno, fields) in enumerate(rows):
        if len(fields) != 1:
            raise TrajectoryError(f"{at(path, lineno)}expected one number, found {len(fields)}")
        t[k] = _floats(path, lineno, fields)[0]
        _check_time(path, lineno, t[k])
        if k > 0 and t[k] <= t[k - 1]:
            raise TrajectoryError(f"{at(path, lineno)}time {t[k]} not after previous {t[k - 1]}")
    if expected_rows is not None and len(t) != expected_rows:
        raise TrajectoryError(f"{path}: expected {expected_rows} times, found {len(t)}")
    return t


def guess_format(path: str | os.PathLike[str]) -> str:
    """"kitti" or "tum", from the field count of the first pose line (12 or 8)."""
    path = Path(path)
    first = _rows(path)[0][1]
    fmt = {12: "kitti", 8: "tum"}.get(len(first))
    if fmt is None:
        raise TrajectoryError(
            f"{path}: cannot tell the format: first pose line has {len(first)} fields "
            "(KITTI has 12, TUM has 8)"
        )
    return fmt


def read_trajectory(
    path: str | os.PathLike[str],
    fmt: str | None = None,
    hz: float = 10.0,
    drop_duplicate_times: bool = False,
) -> Trajectory:
    """Read a KITTI or TUM file; the format is guessed from the column count when not given.

    KITTI files have no times: frame k gets time k / hz (KITTI odometry is recorded at 10 Hz).
    `drop_duplicate_times` is passed to `read_tum`.
    """
    path = Path(path)
    if fmt is None:
        fmt = guess_format(path)
    if fmt == "tum":
        return read_tum(path, drop_duplicate_times=drop_duplicate_times)
    if fmt == "kitti":
        T = read_kitti_poses(path)
        return Trajectory(np.arange(len(T)) / hz, T)
    raise TrajectoryError(f"{path}: unknown trajectory format {fmt!r} (kitti or tum)")
