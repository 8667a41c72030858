"""Property tests of the trajectory files (fabslam.core.poses_io): KITTI and TUM writers ->
readers round-trip random valid trajectories, and random corruptions of valid files raise
`FabslamError` (a `TrajectoryError`), never anything else (Hypothesis, derandomized)."""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from fabslam.core.errors import FabslamError
from fabslam.core.geometry import R_from_quat_wxyz, check_poses, make_pose
from fabslam.core.poses_io import (
    Trajectory,
    read_kitti_poses,
    read_times,
    read_trajectory,
    read_tum,
    write_kitti_poses,
    write_tum,
)

PROPS = settings(derandomize=True, max_examples=100, deadline=None)

unit = st.floats(-1.0, 1.0)
quats = st.tuples(unit, unit, unit, unit).map(np.array).filter(lambda q: np.linalg.norm(q) > 0.1)
# Positions as a pose file holds them: metres, from millimetres to a continent.
coords = st.one_of(st.floats(-1e6, 1e6), st.floats(-1e-3, 1e-3))
positions = arrays(np.float64, 3, elements=coords)
pose_lists = st.lists(st.builds(lambda q, p: make_pose(R_from_quat_wxyz(q), p), quats, positions),
                      min_size=1, max_size=12)
# Times: Unix seconds or seconds from the start, with steps from 1 ms (cameras run below 1 kHz)
start_times = st.one_of(st.floats(0.0, 1e4), st.floats(1.2e9, 2e9))
steps = st.lists(st.floats(1e-3, 100.0), min_size=11, max_size=11)


def _tmp() -> tempfile.TemporaryDirectory:
    return tempfile.TemporaryDirectory(prefix="fabslam-props-")


def _close(T_back: np.ndarray, T: np.ndarray) -> None:
    # KITTI writes 10 significant digits (%.9e), TUM 9 decimals: 5e-10 relative / absolute.
    np.testing.assert_allclose(T_back[:, :3, :3], T[:, :3, :3], atol=2e-9)
    scale = np.maximum(1.0, np.abs(T[:, :3, 3]))
    assert np.all(np.abs(T_back[:, :3, 3] - T[:, :3, 3]) <= 2e-9 * scale)


@PROPS
@given(pose_lists)
def test_kitti_write_read_round_trip(Ts: list[np.ndarray]) -> None:
    T = np.stack(Ts)
    with _tmp() as d:
        path = Path(d) / "poses.txt"
        write_kitti_poses(path, T)
        back = read_kitti_poses(path, expected_rows=len(T))
        traj = read_trajectory(path)  # format guessed from 12 columns
    check_poses(back)
    _close(back, T)
    assert np.array_equal(traj.t, np.arange(len(T)) / 10.0)


@PROPS
@given(pose_lists, start_times, steps)
def test_tum_write_read_round_trip(Ts: list[np.ndarray], t0: float, dt: list[float]) -> None:
    T = np.stack(Ts)
    t = t0 + np.concatenate([[0.0], np.cumsum(dt)])[: len(T)]
    with _tmp() as d:
        path = Path(d) / "traj.txt"
        write_tum(path, Trajectory(t, T))
        back = read_tum(path)
        guessed = read_trajectory(path)
    np.testing.assert_allclose(back.t, t, rtol=0, atol=1e-9)
    _close(back.T_w_c, T)
    assert np.array_equal(guessed.t, back.t)


def test_tum_round_trip_keeps_sub_nanosecond_steps_distinct() -> None:
    """Regression: write_tum printed times with 9 decimals, so a valid trajectory with steps
    below 0.5 ns was written with equal stamps and could not be read back; normal stamps keep
    their 9 decimals."""
    t = np.array([0.0, 1e-10, 2e-10])
    T = np.repeat(np.eye(4)[None], 3, axis=0)
    with _tmp() as d:
        path = Path(d) / "traj.txt"
        write_tum(path, Trajectory(t, T))
        back = read_tum(path)
        write_tum(path, Trajectory(np.array([0.0, 0.5]), T[:2]))
        first = path.read_text().splitlines()[1].split()[0]
    np.testing.assert_array_equal(back.t, t)
    assert first == "0.000000000"


# ---- corruptions ----------------------------------------------------------------------------
BAD_NUMBERS = ("nan", "NaN", "inf", "-inf", "abc", "1e400", "-1e400", "", "1,2", "0x10", "--1",
               "1e", "\x00", "\u00e9", "1_0", "infinity")


def _kitti_text(T: np.ndarray) -> str:
    return "".join(" ".join(f"{v:.9e}" for v in M[:3].ravel()) + "\n" for M in T)


def _tum_text(t: np.ndarray, T: np.ndarray) -> str:
    from fabslam.core.geometry import quat_wxyz_from_R

    q = quat_wxyz_from_R(T[:, :3, :3])
    return "# t x y z qx qy qz qw\n" + "".join(
        f"{tk:.6f} " + " ".join(f"{v:.6f}" for v in (*p, qk[1], qk[2], qk[3], qk[0])) + "\n"
        for tk, p, qk in zip(t, T[:, :3, 3], q, strict=True)
    )


@st.composite
def corrupted(draw: st.DrawFn, text: str) -> bytes:
    """A valid file's text with one random corruption."""
    lines = text.splitlines(keepends=True)
    data_rows = [i for i, line in enumerate(lines) if not line.startswith("#")]
    i = draw(st.sampled_from(data_rows))
    fields = lines[i].split()
    kind = draw(st.sampled_from(
        ["truncate", "bad_number", "drop_field", "add_field", "garbage_line", "garbage_file",
         "swap", "duplicate", "huge", "tiny_quaternion", "empty"]
    ))
    if kind == "truncate":
        cut = draw(st.integers(0, max(0, len(lines[i]) - 2)))
        lines[i] = lines[i][:cut] + "\n"
    elif kind == "bad_number":
        k = draw(st.integers(0, len(fields) - 1))
        fields[k] = draw(st.sampled_from(BAD_NUMBERS))
        lines[i] = " ".join(fields) + "\n"
    elif kind == "drop_field":
        del fields[draw(st.integers(0, len(fields) - 1))]
        lines[i] = " ".join(fields) + "\n"
    elif kind == "add_field":
        fields.insert(draw(st.integers(0, len(fields))), "1.0")
        lines[i] = " ".join(fields) + "\n"
    elif kind == "garbage_line":
        junk = draw(st.binary(min_size=1, max_size=40))
        return "".join(lines[:i]).encode() + junk + "".join(lines[i + 1 :]).encode()
    elif kind == "garbage_file":
        return draw(st.binary(min_size=0, max_size=200))
    elif kind == "swap" and len(data_rows) > 1:
        j = data_rows[(data_rows.index(i) + 1) % len(data_rows)]
        lines[i], lines[j] = lines[j], lines[i]
    elif kind == "duplicate":
        lines.insert(i, lines[i])
    elif kind == "huge":
        k = draw(st.integers(0, len(fields) - 1))
        fields[k] = draw(st.sampled_from(["1e300", "-1e300", "1e308", "1.7976931348623157e308"]))
        lines[i] = " ".join(fields) + "\n"
    elif kind == "tiny_quaternion" and len(fields) == 8:
        fields[4:8] = [draw(st.sampled_from(["0", "1e-300", "1e-200", "-0"])) for _ in range(4)]
        lines[i] = " ".join(fields) + "\n"
    elif kind == "empty":
        return b""
    return "".join(lines).encode()


def _read_or_fabslam_error(read, path: Path) -> object:  # noqa: ANN001
    """The reader's result, or None after a FabslamError; anything else fails the test."""
    try:
        return read(path)
    except FabslamError as exc:
        assert str(exc), "an error needs a message"
        return None


KITTI_FILE = _kitti_text(np.stack([make_pose(R_from_quat_wxyz(np.array(q, float)), p)
                                   for q, p in [((1, 0, 0, 0), (0, 0, 0)),
                                                ((0.9, 0.1, -0.3, 0.2), (1.5, -2.0, 30.0)),
                                                ((0.2, 0.7, 0.1, -0.6), (3.0, -4.0, 60.5))]]))
TUM_FILE = _tum_text(np.array([1.3e9, 1.3e9 + 0.033, 1.3e9 + 0.066]),
                     np.stack([make_pose(R_from_quat_wxyz(np.array(q, float)), p)
                               for q, p in [((1, 0, 0, 0), (0, 0, 0)),
                                            ((0.9, 0.1, -0.3, 0.2), (0.5, -0.2, 0.1)),
                                            ((0.2, 0.7, 0.1, -0.6), (1.0, -0.4, 0.2))]]))


@PROPS
@given(corrupted(KITTI_FILE))
def test_corrupt_kitti_files_raise_fabslam_error_only(data: bytes) -> None:
    with _tmp() as d:
        path = Path(d) / "poses.txt"
        path.write_bytes(data)
        T = _read_or_fabslam_error(read_kitti_poses, path)
        _read_or_fabslam_error(read_trajectory, path)
    if T is not None:  # the corruption left a valid file: what was read is valid poses
        check_poses(T)


@PROPS
@given(corrupted(TUM_FILE))
def test_corrupt_tum_files_raise_fabslam_error_only(data: bytes) -> None:
    with _tmp() as d:
        path = Path(d) / "traj.txt"
        path.write_bytes(data)
        traj = _read_or_fabslam_error(read_tum, path)
        _read_or_fabslam_error(read_trajectory, path)
        _read_or_fabslam_error(lambda p: read_tum(p, drop_duplicate_times=True), path)
    if traj is not None:
        assert isinstance(traj, Trajectory)
        check_poses(traj.T_w_c)
        assert np.all(np.isfinite(traj.t)) and np.all(np.diff(traj.t) > 0)


@PROPS
@given(corrupted("0.0\n0.1\n0.2\n0.3\n"))
def test_corrupt_times_files_raise_fabslam_error_only(data: bytes) -> None:
    with _tmp() as d:
        path = Path(d) / "times.txt"
        path.write_bytes(data)
        t = _read_or_fabslam_error(read_times, path)
    if t is not None:
        assert np.all(np.isfinite(t)) and np.all(np.diff(t) > 0)


def test_tum_quaternion_with_overflowing_norm_is_normalised() -> None:
    """Regression: components of 1e300 overflowed the quaternion norm and the reader returned
    a non-rotation (found by test_corrupt_tum_files_raise_fabslam_error_only); they are a
    finite quaternion like any other."""
    with _tmp() as d:
        path = Path(d) / "traj.txt"
        path.write_text("0.0 0 0 0 1e300 0 0 1e300\n1.0 0 0 0 0 0 0 1\n")
        traj = read_tum(path)
    check_poses(traj.T_w_c)
    # q = (w, x, y, z) ~ (1, 1, 0, 0): 90 degrees about x
    np.testing.assert_allclose(traj.T_w_c[0, :3, :3], [[1, 0, 0], [0, 0, -1], [0, 1, 0]],
                               atol=1e-12)
