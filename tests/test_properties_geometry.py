"""Property tests of the SE(3)/SO(3) algebra in fabslam.core.geometry and of the one
positive-definiteness check in fabslam.core.linalg (Hypothesis, derandomized: every run draws
the same examples)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from fabslam.core.errors import FabslamError, GraphError
from fabslam.core.geometry import (
    R_from_quat_wxyz,
    chain,
    check_poses,
    consecutive_relative,
    interpolate_poses,
    inverse,
    is_rotation,
    make_pose,
    quat_wxyz_from_R,
    relative,
    rotation_angle,
    so3_exp,
    so3_log,
    transform_points,
)
from fabslam.core.linalg import PD_RTOL, STRICT, check_information, is_positive_definite

PROPS = settings(derandomize=True, max_examples=150, deadline=None)

finite = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)
# Unit quaternions from 4 numbers away from the origin (a uniform-enough cover of SO(3)).
quats = st.tuples(finite, finite, finite, finite).map(np.array).filter(
    lambda q: np.linalg.norm(q) > 0.1
)
rotations = quats.map(R_from_quat_wxyz)
translations = arrays(np.float64, 3, elements=st.floats(-1e3, 1e3))
poses = st.builds(make_pose, rotations, translations)
# Rotation vectors with angle below pi (the log is unique there).
rotvecs = st.tuples(quats, st.floats(0.0, np.pi - 1e-6)).map(
    lambda qa: qa[0][1:] / max(np.linalg.norm(qa[0][1:]), 1e-12) * qa[1]
    if np.linalg.norm(qa[0][1:]) > 1e-6 else np.zeros(3)
)


def _close_pose(A: np.ndarray, B: np.ndarray, scale: float = 1.0) -> None:
    np.testing.assert_allclose(A[..., :3, :3], B[..., :3, :3], atol=1e-12)
    np.testing.assert_allclose(A[..., :3, 3], B[..., :3, 3], atol=1e-12 * max(1.0, scale))
    np.testing.assert_array_equal(A[..., 3, :], B[..., 3, :])


@PROPS
@given(poses)
def test_inverse_is_an_exact_two_sided_inverse(T: np.ndarray) -> None:
    scale = float(np.abs(T[:3, 3]).max())
    _close_pose(inverse(T) @ T, np.eye(4), scale)
    _close_pose(T @ inverse(T), np.eye(4), scale)
    _close_pose(inverse(inverse(T)), T, scale)
    assert is_rotation(inverse(T)[:3, :3], tol=1e-12)


@PROPS
@given(poses, poses, poses)
def test_composition_is_associative_and_inverts_in_reverse_order(
    A: np.ndarray, B: np.ndarray, C: np.ndarray
) -> None:
    scale = 1e3 * 3
    _close_pose((A @ B) @ C, A @ (B @ C), scale)
    _close_pose(inverse(A @ B), inverse(B) @ inverse(A), scale)
    _close_pose(relative(A, B), inverse(A) @ B, scale)
    _close_pose(A @ relative(A, B), B, scale)


@PROPS
@given(st.lists(poses, min_size=2, max_size=8))
def test_chain_of_consecutive_motions_rebuilds_the_trajectory(Ts: list[np.ndarray]) -> None:
    T = np.stack(Ts)
    rebuilt = chain(consecutive_relative(T), T[0])
    _close_pose(rebuilt, T, 1e3 * len(Ts))
    check_poses(rebuilt)  # still valid poses


@PROPS
@given(rotvecs)
def test_so3_log_exp_round_trip(w: np.ndarray) -> None:
    R = so3_exp(w)
    assert is_rotation(R, tol=1e-12)
    np.testing.assert_allclose(so3_log(R), w, atol=1e-9)
    assert float(rotation_angle(R)) == pytest.approx(float(np.linalg.norm(w)), abs=1e-7)


@PROPS
@given(rotations)
def test_so3_exp_log_round_trip_from_any_rotation(R: np.ndarray) -> None:
    w = so3_log(R)
    assert np.linalg.norm(w) <= np.pi + 1e-12
    np.testing.assert_allclose(so3_exp(w), R, atol=1e-12)


@PROPS
@given(quats)
def test_quaternion_round_trip_w_first_and_w_nonnegative(q: np.ndarray) -> None:
    R = R_from_quat_wxyz(q)
    q_back = quat_wxyz_from_R(R)
    assert q_back[0] >= 0
    assert np.linalg.norm(q_back) == pytest.approx(1.0, abs=1e-12)
    unit = q / np.linalg.norm(q)
    # q and -q are the same rotation
    assert min(np.abs(q_back - unit).max(), np.abs(q_back + unit).max()) < 1e-12
    np.testing.assert_allclose(R_from_quat_wxyz(q_back), R, atol=1e-12)


@PROPS
@given(poses, arrays(np.float64, (5, 3), elements=st.floats(-1e3, 1e3)))
def test_transform_points_matches_homogeneous_product_and_inverts(
    T: np.ndarray, p: np.ndarray
) -> None:
    q = transform_points(T, p)
    homog = (T @ np.column_stack([p, np.ones(len(p))]).T).T[:, :3]
    np.testing.assert_allclose(q, homog, atol=1e-9)
    np.testing.assert_allclose(transform_points(inverse(T), q), p, atol=1e-9)


@settings(derandomize=True, max_examples=60, deadline=None)  # slerp is slow to build
@given(
    st.lists(poses, min_size=2, max_size=6),
    st.floats(-1e6, 1e6),
    st.lists(st.floats(1e-3, 10.0), min_size=5, max_size=5),
)
def test_interpolation_hits_the_keys_and_holds_the_ends(
    Ts: list[np.ndarray], t0: float, steps: list[float]
) -> None:
    T = np.stack(Ts)
    t = t0 + np.concatenate([[0.0], np.cumsum(steps[: len(Ts) - 1])])
    at_keys = interpolate_poses(t, T, t)
    _close_pose(at_keys, T, 1e3)
    outside = interpolate_poses(t, T, np.array([t[0] - 5.0, t[-1] + 5.0]))
    _close_pose(outside, T[[0, -1]], 1e3)
    # the midpoint of a segment: translation halfway, rotation half the relative angle, to
    # within the time resolution: float64 stamps of size |t| resolve eps |t|, a fraction
    # eps |t| / dt of the step (2e-4 for Unix seconds and 1 ms steps)
    mid = interpolate_poses(t[:2], T[:2], np.array([(t[0] + t[1]) / 2]))[0]
    frac = 4 * np.finfo(float).eps * np.abs(t[:2]).max() / (t[1] - t[0])
    dp = np.abs(T[1, :3, 3] - T[0, :3, 3]).max()
    np.testing.assert_allclose(mid[:3, 3], (T[0, :3, 3] + T[1, :3, 3]) / 2,
                               atol=1e-9 + frac * dp)
    half = float(rotation_angle(T[0, :3, :3].T @ mid[:3, :3]))
    full = float(rotation_angle(T[0, :3, :3].T @ T[1, :3, :3]))
    assert half == pytest.approx(full / 2, abs=1e-7 + frac * full)


# ---- positive definiteness -------------------------------------------------------------------
spd_factors = arrays(np.float64, (6, 6), elements=st.floats(-10.0, 10.0))


@PROPS
@given(spd_factors, st.floats(1e-3, 1e3), st.floats(-6.0, 6.0))
def test_positive_definite_check_agrees_with_eigenvalues(
    B: np.ndarray, floor: float, log_scale: float
) -> None:
    """B B^T + floor I scaled by 10^s is positive definite at both tolerances; flipping the
    sign of its smallest eigenvalue makes it fail both; the result never depends on the scale
    (the tolerance is relative)."""
    A = (B @ B.T + floor * np.eye(6)) * 10.0**log_scale
    w, V = np.linalg.eigh(A)
    ok = w[0] > PD_RTOL * np.abs(A).max()
    assert is_positive_definite(A) == ok
    assert is_positive_definite(A, STRICT)
    np.testing.assert_allclose(check_information(A, "A"), A, rtol=1e-15, atol=0)
    w_bad = w.copy()
    w_bad[0] = -max(w[0], 1e-6 * w[-1])
    A_bad = (V * w_bad) @ V.T
    A_bad = 0.5 * (A_bad + A_bad.T)
    assert not is_positive_definite(A_bad) and not is_positive_definite(A_bad, STRICT)
    with pytest.raises(GraphError, match="not positive definite"):
        check_information(A_bad[None], "edge", error=GraphError)


@pytest.mark.parametrize(
    ("matrix", "message"),
    [
        (np.diag([1.0, np.nan, 1.0]), "non-finite"),
        (np.array([[1.0, 0.5, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]), "not symmetric"),
        (np.diag([1.0, 1e-14, 1.0]), "not positive definite"),
        (np.zeros((3, 4)), "expected"),
    ],
)
def test_check_information_names_the_problem(matrix: np.ndarray, message: str) -> None:
    with pytest.raises(FabslamError, match=message):
        check_information(matrix, "info")
    if message in ("non-finite", "not positive definite"):
        assert not is_positive_definite(matrix)


def test_strict_tolerance_accepts_a_monocular_loops_information() -> None:
    """A scale-free loop carries 1e-6 along its translation direction against entries of ~6e8
    (tests/test_verify.py's scenes): positive definite, but below PD_RTOL of its scale."""
    A = np.diag([6e8, 6e8, 6e8, 6e8, 6e8, 1e-6])
    assert is_positive_definite(A, STRICT)
    assert not is_positive_definite(A, PD_RTOL)
