"""GPS alignment: recovers a seeded clock offset and rigid frame despite noise and multipath."""

from __future__ import annotations

import numpy as np
import pytest

from backend.gps.align import align_gps
from backend.gps.readers import GpsFixes
from fabslam.core.errors import GpsError
from fabslam.core.geometry import inverse, make_pose, rotation_angle, so3_exp, transform_points

T_END = 120.0
T_GPS0 = 5000.0  # receiver clock zero differs from the trajectory's


def _p_enu(t: np.ndarray) -> np.ndarray:
    """A closed figure-of-eight-like drive, ~8 m/s, with mild hills (m, ENU)."""
    w = 2 * np.pi / T_END
    return np.column_stack(
        [150.0 * np.sin(w * t), 80.0 * np.sin(2 * w * t), 1.5 * np.sin(5 * w * t + 0.3)]
    )


def _scene(
    rng: np.random.Generator,
    T_enu_w: np.ndarray,
    offset_s: float,
    noise_m: float,
    outliers: np.ndarray,
    sigma: bool = False,
) -> tuple[np.ndarray, np.ndarray, GpsFixes]:
    t_traj = np.arange(0.0, T_END, 0.1)
    p_w = transform_points(inverse(T_enu_w), _p_enu(t_traj))
    # Fix k is stamped T_GPS0 + k on the receiver clock and happened at k + offset_s on the
    # trajectory's clock (the clock model of align_gps with t_traj[0] = 0).
    k = np.arange(int(T_END) - 1, dtype=float)
    p_gps = _p_enu(k + offset_s) + rng.normal(scale=noise_m, size=(len(k), 3))
    p_gps[outliers, :2] += rng.choice([-1.0, 1.0], size=(len(outliers), 2)) * 15.0
    s = np.full(len(k), noise_m) if sigma else None
    return t_traj, p_w, GpsFixes(T_GPS0 + k, p_gps, s, source="synthetic")


def _T_true_3d() -> np.ndarray:
    # w is a camera-like frame (y down, z forward) rotated by an arbitrary yaw and tilt.
    R_enu_cam = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])
    R = so3_exp(np.array([0.02, -0.03, 0.8])) @ R_enu_cam
    return make_pose(R, np.array([30.0, -12.0, 4.0]))


def test_3d_recovers_offset_frame_and_rejects_multipath() -> None:
    rng = np.random.default_rng(11)
    T_true = _T_true_3d()
    outliers = np.array([7, 30, 55, 80, 101])
    t_traj, p_w, fixes = _scene(rng, T_true, offset_s=-0.43, noise_m=0.3, outliers=outliers)
    a = align_gps(t_traj, p_w, fixes, mode="3d")
    assert a.offset_s == pytest.approx(-0.43, abs=0.02)
    assert a.clock_shift_s == pytest.approx(-T_GPS0 - 0.43, abs=0.02)
    assert np.degrees(rotation_angle(a.T_enu_w[:3, :3].T @ T_true[:3, :3])) < 0.3
    np.testing.assert_allclose(a.T_enu_w[:3, 3], T_true[:3, 3], atol=0.3)
    # The first fix (trajectory time -0.43 s) is outside the trajectory's span.
    assert a.fix_index[0] == 1 and len(a.fix_index) == len(fixes) - 1
    assert sorted(a.fix_index[~a.inliers]) == list(outliers)
    assert (a.n_fixes, a.n_outliers) == (len(fixes) - 1 - 5, 5)
    # 3-D residual of isotropic 0.3 m noise: rms = 0.3 * sqrt(3).
    assert a.rmse_m == pytest.approx(0.3 * np.sqrt(3), rel=0.15)
    assert a.mode == "3d"


def test_2d_recovers_yaw_with_y_down_frame() -> None:
    rng = np.random.default_rng(5)
    R_enu_cam = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])
    yaw = -2.1
    R_true = so3_exp(np.array([0.0, 0.0, yaw])) @ R_enu_cam
    T_true = make_pose(R_true, np.array([-8.0, 20.0, 1.0]))
    t_traj, p_w, fixes = _scene(rng, T_true, offset_s=0.61, noise_m=0.25, outliers=np.array([40]))
    for up_w in (None, np.array([0.0, -1.0, 0.0])):
        a = align_gps(t_traj, p_w, fixes, mode="2d", up_w=up_w)
        assert a.offset_s == pytest.approx(0.61, abs=0.02)
        # The ground plane from PCA is within a fraction of a degree of the true one here.
        assert np.degrees(rotation_angle(a.T_enu_w[:3, :3].T @ R_true)) < 0.5
        np.testing.assert_allclose(a.T_enu_w[:3, 3], T_true[:3, 3], atol=0.3)
        assert a.n_outliers == 1 and a.fix_index[~a.inliers][0] == 40
        # Horizontal residual of isotropic noise: rms = 0.25 * sqrt(2).
        assert a.rmse_m == pytest.approx(0.25 * np.sqrt(2), rel=0.15)
        assert a.mode == "2d"


def test_sigma_sets_outlier_threshold() -> None:
    rng = np.random.default_rng(2)
    # The jumps are 21 m horizontally: beyond the 5 m default, within 3 x 8 m when sigma is 8 m.
    t_traj, p_w, fixes = _scene(rng, _T_true_3d(), 0.2, 0.3, np.array([12, 60]))
    assert align_gps(t_traj, p_w, fixes, "3d").n_outliers == 2
    loose = GpsFixes(fixes.t, fixes.p_gps, np.full(len(fixes), 8.0))
    assert align_gps(t_traj, p_w, loose, "3d").n_outliers == 0


def test_identity_when_nothing_to_recover() -> None:
    t = np.arange(0.0, 60.0, 0.1)
    p = _p_enu(t)
    fixes = GpsFixes(t[::10], p[::10])
    a = align_gps(t, p, fixes, "3d")
    assert a.offset_s == 0.0
    np.testing.assert_allclose(a.T_enu_w, np.eye(4), atol=1e-9)
    assert a.rmse_m < 1e-9
    d = a.as_dict()
    assert d["T_enu_w"] == a.T_enu_w.tolist() and d["n_fixes"] == 60


def test_offset_at_search_boundary_is_warned(caplog: pytest.LogCaptureFixture) -> None:
    rng = np.random.default_rng(0)
    t_traj, p_w, fixes = _scene(
        rng, _T_true_3d(), offset_s=1.5, noise_m=0.1, outliers=np.array([], int)
    )
    a = align_gps(t_traj, p_w, fixes, "3d", offsets=np.arange(-100, 101) / 100.0)
    assert a.offset_s == 1.0
    assert "end of the searched range" in caplog.text


def test_bad_inputs() -> None:
    t = np.arange(0.0, 60.0, 0.1)
    p = _p_enu(t)
    fixes = GpsFixes(t[::10], p[::10])
    with pytest.raises(GpsError, match="mode must be one of"):
        align_gps(t, p, fixes, mode="4d")
    with pytest.raises(GpsError, match=r"expected t_traj \(M,\) and p_traj \(M, 3\)"):
        align_gps(t, p[:, :2], fixes)
    with pytest.raises(GpsError, match="strictly increasing"):
        align_gps(t[::-1], p, fixes)
    with pytest.raises(GpsError, match="fewer than 3 GPS fixes fall inside"):
        align_gps(t[:15], p[:15], fixes, offsets=np.array([0.0]))
    with pytest.raises(GpsError, match="need at least 3 GPS fixes"):
        align_gps(t, p, GpsFixes(t[:2], p[:2]))
    with pytest.raises(GpsError, match=r"up_w must be a non-zero \(3,\) vector"):
        align_gps(t, p, fixes, mode="2d", up_w=np.zeros(3))


def test_straight_line_needs_2d_with_up() -> None:
    t = np.arange(0.0, 60.0, 0.1)
    line_w = np.column_stack([t * 5.0, np.zeros_like(t), np.zeros_like(t)])
    fixes = GpsFixes(t[::10], line_w[::10] @ so3_exp(np.array([0, 0, 0.5])).T)
    with pytest.raises(GpsError, match="straight line.*ground plane is undetermined"):
        align_gps(t, line_w, fixes, mode="2d")
    with pytest.raises(GpsError, match="straight line.*rotation about it is undetermined"):
        align_gps(t, line_w, fixes, mode="3d")
    a = align_gps(t, line_w, fixes, mode="2d", up_w=np.array([0.0, 0.0, 1.0]))
    np.testing.assert_allclose(a.T_enu_w[:3, :3], so3_exp(np.array([0, 0, 0.5])), atol=1e-9)
    assert a.offset_s == 0.0 and a.rmse_m < 1e-9
