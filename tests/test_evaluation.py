"""backend.evaluation.metrics: hand-computed cases, identities, bad input, evo agreement."""

from __future__ import annotations

import numpy as np
import pytest

from backend.evaluation.metrics import (
    KITTI_LENGTHS_M,
    ErrorStats,
    align,
    apply_alignment,
    associate,
    ate,
    compare,
    end_drift_pct,
    evaluate,
    kitti_segment_errors,
    path_length,
    rpe,
    trajectory_distances,
    umeyama,
    umeyama_2d,
)
from fabslam.core.errors import EvaluationError
from fabslam.core.geometry import chain, make_pose, so3_exp
from fabslam.core.poses_io import Trajectory, read_trajectory
from tests.conftest import need


def _random_pose(rng: np.random.Generator, t_scale: float = 5.0) -> np.ndarray:
    return make_pose(so3_exp(rng.uniform(-np.pi, np.pi, 3) * 0.5), rng.normal(0, t_scale, 3))


def _wiggly(rng: np.random.Generator, n: int = 60) -> np.ndarray:
    """(n, 4, 4) a smooth non-planar path with turning rotations, about 1 m per frame."""
    forward = np.array([0.1, 0.05, 1.0])
    steps = [
        make_pose(so3_exp(rng.normal(0, 0.05, 3)), forward + rng.normal(0, 0.1, 3))
        for _ in range(n - 1)
    ]
    return chain(np.stack(steps))


def _straight(n: int, spacing: float) -> np.ndarray:
    """(n, 4, 4) identity rotations moving along +z (KITTI forward) by `spacing` metres a frame."""
    t = np.zeros((n, 3))
    t[:, 2] = np.arange(n) * spacing
    return make_pose(np.repeat(np.eye(3)[None], n, axis=0), t)


def _traj(T: np.ndarray, hz: float = 10.0) -> Trajectory:
    return Trajectory(np.arange(len(T)) / hz, T)


def test_error_stats_known_values() -> None:
    s = ErrorStats.from_errors(np.array([3.0, 4.0]))
    assert s.rmse == pytest.approx(np.sqrt(12.5))
    assert (s.mean, s.median, s.std, s.min, s.max, s.n) == (3.5, 3.5, 0.5, 3.0, 4.0, 2)


@pytest.mark.parametrize("with_scale", [False, True])
def test_umeyama_recovers_seeded_transform(with_scale: bool) -> None:
    rng = np.random.default_rng(7)
    R_true = so3_exp(rng.normal(0, 1.0, 3))
    t_true = rng.normal(0, 10.0, 3)
    s_true = 2.7 if with_scale else 1.0
    src = rng.normal(0, 3.0, (40, 3))
    dst = s_true * src @ R_true.T + t_true
    R, t, s = umeyama(src, dst, with_scale)
    np.testing.assert_allclose(R, R_true, atol=1e-12)
    np.testing.assert_allclose(t, t_true, atol=1e-10)
    assert s == pytest.approx(s_true, rel=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_umeyama_never_returns_a_reflection() -> None:
    rng = np.random.default_rng(3)
    src = rng.normal(0, 1.0, (20, 3))
    dst = src * np.array([1.0, 1.0, -1.0])  # a mirror image: best proper rotation is not it
    R, _, _ = umeyama(src, dst, with_scale=False)
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_umeyama_2d_recovers_yaw_translation_scale() -> None:
    rng = np.random.default_rng(11)
    yaw = 0.83
    R_true = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    t_true = np.array([512.3, -88.1])
    src = rng.normal(0, 50.0, (30, 2))
    dst = 1.5 * src @ R_true.T + t_true
    R, t, s = umeyama_2d(src, dst, with_scale=True)
    assert np.arctan2(R[1, 0], R[0, 0]) == pytest.approx(yaw, abs=1e-12)
    np.testing.assert_allclose(t, t_true, atol=1e-9)
    assert s == pytest.approx(1.5)
    R1, _, s1 = umeyama_2d(src, src @ R_true.T + t_true)
    assert s1 == 1.0
    np.testing.assert_allclose(R1, R_true, atol=1e-12)


def test_umeyama_bad_input() -> None:
    with pytest.raises(EvaluationError, match=r"expected \(N, 3\) points"):
        umeyama(np.zeros((5, 2)), np.zeros((5, 2)), False)
    with pytest.raises(EvaluationError, match="equal shape"):
        umeyama(np.zeros((5, 3)), np.zeros((4, 3)), False)
    with pytest.raises(EvaluationError, match="at least 3 point pairs, found 2"):
        umeyama(np.zeros((2, 3)), np.zeros((2, 3)), False)
    with pytest.raises(EvaluationError, match="scale is undetermined"):
        umeyama(np.ones((5, 3)), np.zeros((5, 3)), True)


def test_identical_trajectories_have_zero_error() -> None:
    T = _wiggly(np.random.default_rng(0))
    for mode in ("se3", "sim3", "none"):
        m = evaluate(_traj(T), _traj(T), align=mode, by_index=True)
        assert m["ate_rmse_m"] == pytest.approx(0.0, abs=1e-9)
        assert m["ate_max_m"] == pytest.approx(0.0, abs=1e-9)
        assert m["rpe_trans_rmse_m"] == pytest.approx(0.0, abs=1e-9)
        assert m["rpe_rot_rmse_deg"] == pytest.approx(0.0, abs=1e-6)
        assert m["end_drift_pct"] == pytest.approx(0.0, abs=1e-9)
        assert m["scale"] == pytest.approx(1.0)
        assert m["n_matched"] == len(T)


def test_rigidly_moved_trajectory_is_zero_under_se3_only() -> None:
    rng = np.random.default_rng(1)
    T_ref = _wiggly(rng)
    T_x = _random_pose(rng)  # the estimate lives in another world frame
    T_est = T_x @ T_ref
    m_se3 = evaluate(_traj(T_est), _traj(T_ref), align="se3", by_index=True)
    m_none = evaluate(_traj(T_est), _traj(T_ref), align="none", by_index=True)
    assert m_se3["ate_rmse_m"] == pytest.approx(0.0, abs=1e-8)
    assert m_none["ate_rmse_m"] > 1.0
    # relative errors do not depend on the world frame
    assert m_none["rpe_trans_rmse_m"] == pytest.approx(0.0, abs=1e-8)
    T_ref_est = np.array(m_se3["T_ref_est"] + [[0, 0, 0, 1]])
    np.testing.assert_allclose(T_ref_est, np.linalg.inv(T_x), atol=1e-9)


def test_scaled_trajectory_is_zero_only_under_sim3_with_recovered_scale() -> None:
    rng = np.random.default_rng(2)
    T_ref = _wiggly(rng)
    T_x = _random_pose(rng)
    T_est = T_x @ T_ref
    T_est[:, :3, 3] *= 0.25  # monocular VO: the estimate is four times too small
    m_sim3 = evaluate(_traj(T_est), _traj(T_ref), align="sim3", by_index=True)
    m_se3 = evaluate(_traj(T_est), _traj(T_ref), align="se3", by_index=True)
    assert m_sim3["ate_rmse_m"] == pytest.approx(0.0, abs=1e-8)
    assert m_sim3["scale"] == pytest.approx(4.0, rel=1e-10)
    assert m_sim3["rpe_trans_rmse_m"] == pytest.approx(0.0, abs=1e-8)
    assert m_se3["ate_rmse_m"] > 1.0
    assert m_se3["scale"] == 1.0


def test_constant_offset_of_one_metre_gives_ate_one() -> None:
    T_ref = _wiggly(np.random.default_rng(4))
    T_est = T_ref.copy()
    T_est[:, :3, 3] += np.array([0.6, 0.0, 0.8])  # |offset| = 1 m
    s = ate(T_ref, T_est, align_mode="none")
    assert (s.rmse, s.mean, s.median, s.max) == pytest.approx((1.0, 1.0, 1.0, 1.0))
    assert s.std == pytest.approx(0.0, abs=1e-12)
    assert ate(T_ref, T_est, align_mode="se3").rmse == pytest.approx(0.0, abs=1e-9)
    m = evaluate(_traj(T_est), _traj(T_ref), align="none", by_index=True)
    assert m["ate_rmse_m"] == pytest.approx(1.0)
    assert m["end_drift_pct"] == pytest.approx(100.0 / path_length(T_ref))


def test_align_and_apply_alignment_agree_with_ate() -> None:
    rng = np.random.default_rng(5)
    T_ref = _wiggly(rng)
    T_est = _random_pose(rng) @ T_ref
    T_est[:, :3, 3] += rng.normal(0, 0.2, (len(T_est), 3))
    T_ref_est, s = align(T_est, T_ref, "sim3")
    T_al = apply_alignment(T_ref_est, s, T_est)
    errors = np.linalg.norm(T_al[:, :3, 3] - T_ref[:, :3, 3], axis=1)
    assert ate(T_ref, T_est, "sim3").rmse == pytest.approx(np.sqrt(np.mean(errors**2)))
    # the aligned rotations stay rotations
    np.testing.assert_allclose(
        np.swapaxes(T_al[:, :3, :3], 1, 2) @ T_al[:, :3, :3],
        np.tile(np.eye(3), (len(T_al), 1, 1)),
        atol=1e-12,
    )


def test_align_rejects_unknown_mode() -> None:
    with pytest.raises(EvaluationError, match="unknown alignment 'se2'"):
        align(np.zeros((3, 3)), np.zeros((3, 3)), "se2")


def test_rpe_of_one_known_jump() -> None:
    n, j = 21, 8
    T_ref = _straight(n, 1.0)
    T_est = T_ref.copy()
    T_est[j:, 0, 3] += 0.5  # a 0.5 m sideways jump between frames j-1 and j
    R_jump = so3_exp(np.array([0.0, 0.0, np.radians(10.0)]))
    T_est[j:, :3, :3] = R_jump  # and a 10 deg roll from frame j on (motion along z unchanged)
    r = rpe(T_ref, T_est)
    assert r.trans_m.n == n - 1
    assert r.trans_m.max == pytest.approx(0.5)
    assert r.trans_m.rmse == pytest.approx(np.sqrt(0.25 / (n - 1)))
    assert r.trans_m.median == pytest.approx(0.0, abs=1e-12)
    assert r.rot_deg.max == pytest.approx(10.0)
    assert r.rot_deg.rmse == pytest.approx(np.sqrt(100.0 / (n - 1)))


def test_rpe_bad_input() -> None:
    with pytest.raises(EvaluationError, match="N >= 2"):
        rpe(np.eye(4)[None], np.eye(4)[None])


def test_associate_with_jittered_timestamps() -> None:
    rng = np.random.default_rng(6)
    t_ref = np.arange(0.0, 20.0, 0.01)  # mocap at 100 Hz
    t_cam = np.arange(0.3, 19.0, 1 / 30)  # camera at 30 Hz
    t_est = t_cam + rng.uniform(-0.003, 0.003, len(t_cam))
    idx_est, idx_ref = associate(t_est, t_ref, max_diff=0.01)
    np.testing.assert_array_equal(idx_est, np.arange(len(t_est)))
    np.testing.assert_array_equal(idx_ref, np.round(t_est / 0.01).astype(int))
    assert np.all(np.abs(t_est[idx_est] - t_ref[idx_ref]) <= 0.005 + 1e-12)
    # a tight tolerance keeps only the pairs closer than it
    ie, ir = associate(t_est, t_ref, max_diff=0.001)
    diff = np.abs(t_est - t_ref[np.round(t_est / 0.01).astype(int)])
    np.testing.assert_array_equal(ie, np.flatnonzero(diff <= 0.001))
    assert 0 < len(ie) < len(t_est)


def test_associate_pairs_are_unique_and_offset_applies() -> None:
    t_ref = np.array([0.0, 1.0, 2.0])
    t_est = np.array([0.996, 1.001, 1.006, 2.0])
    idx_est, idx_ref = associate(t_est, t_ref, max_diff=0.01)
    # 1.001 is nearest to 1.0; the other two near-1.0 stamps find it taken
    np.testing.assert_array_equal(idx_est, [1, 3])
    np.testing.assert_array_equal(idx_ref, [1, 2])
    idx_est, idx_ref = associate(t_est - 5.0, t_ref, max_diff=0.01, offset=5.0)
    np.testing.assert_array_equal(idx_est, [1, 3])
    idx_est, _ = associate(t_est, t_ref + 100.0, max_diff=0.01)
    assert len(idx_est) == 0
    idx_est, idx_ref = associate(np.array([]), t_ref)
    assert len(idx_est) == len(idx_ref) == 0


def test_kitti_segment_errors_of_a_one_percent_scale_error() -> None:
    spacing = 0.5
    T_ref = _straight(2001, spacing)  # 1 km straight ahead
    T_est = T_ref.copy()
    T_est[:, :3, 3] *= 1.01
    k = kitti_segment_errors(T_ref, T_est)
    assert k.t_err_pct == pytest.approx(1.0, abs=0.005)
    assert k.r_err_deg_per_100m == pytest.approx(0.0, abs=1e-6)
    assert k.reason is None
    # exact protocol: a segment of length L from frame f ends at the first frame beyond f + L
    # (one step past), every 10th start frame; the error is 1% of the travelled distance.
    expected, count = [], 0
    for f in range(0, 2001, 10):
        for L in KITTI_LENGTHS_M:
            last = f + int(round(L / spacing)) + 1
            if last <= 2000:
                expected.append(0.01 * (last - f) * spacing / L)
                count += 1
    assert k.n_segments == count
    assert k.t_err_pct == pytest.approx(100 * np.mean(expected), rel=1e-9)


def test_kitti_rotation_error_per_metre() -> None:
    T_ref = _straight(301, 1.0)
    T_est = T_ref.copy()
    # a constant heading error of 1 deg per 100 m of straight travel: frame k turned k/100 deg
    for k in range(301):
        T_est[k, :3, :3] = so3_exp(np.array([0.0, np.radians(k / 100.0), 0.0]))
    k = kitti_segment_errors(T_ref, T_est, lengths=(100.0, 200.0))
    # a segment of L m ends L + 1 frames later: (L + 1) / 100 deg over L m, i.e. (L + 1) / L
    # deg per 100 m; 20 start frames fit a 100 m segment, 10 fit a 200 m one.
    assert k.n_segments == 30
    expected = (20 * 101 / 100 + 10 * 201 / 200) / 30
    assert k.r_err_deg_per_100m == pytest.approx(expected, rel=1e-6)


def test_kitti_segment_errors_none_on_a_short_path() -> None:
    T = _straight(61, 1.0)  # 60 m, like the shared KITTI 06 clip
    k = kitti_segment_errors(T, T)
    assert k.t_err_pct is None and k.r_err_deg_per_100m is None
    assert k.n_segments == 0
    assert "60.0 m" in k.reason
    m = evaluate(_traj(T), _traj(T), by_index=True)
    assert m["kitti_t_err_pct"] is None
    assert m["kitti_r_err_deg_per_100m"] is None
    assert "no segment" in m["kitti_unavailable_reason"]


def test_end_drift_and_distances() -> None:
    T_ref = _straight(61, 1.0)
    p_est = T_ref[:, :3, 3].copy()
    p_est[-1] += np.array([0.36, 0.0, 0.48])  # 0.6 m off at the end of 60 m
    assert end_drift_pct(T_ref, p_est) == pytest.approx(1.0)
    np.testing.assert_allclose(trajectory_distances(T_ref), np.arange(61.0))
    assert path_length(T_ref) == pytest.approx(60.0)


def test_compare_arrays_match_metrics() -> None:
    rng = np.random.default_rng(8)
    T_ref = _wiggly(rng)
    T_est = T_ref.copy()
    T_est[:, :3, 3] += rng.normal(0, 0.1, (len(T_est), 3))
    ev = compare(_traj(T_est), _traj(T_ref), "se3", by_index=True)
    assert ev.metrics["ate_rmse_m"] == pytest.approx(np.sqrt(np.mean(ev.ate_errors_m**2)))
    assert ev.distance_m[-1] == pytest.approx(ev.metrics["path_length_m"])
    assert ev.T_est_aligned.shape == ev.T_ref.shape == (len(T_ref), 4, 4)


def test_time_association_in_evaluate() -> None:
    T = _wiggly(np.random.default_rng(9), n=50)
    ref = Trajectory(np.arange(50) * 0.1 + 1000.0, T)
    est = Trajectory(ref.t[::2] + 0.004, T[::2])
    m = evaluate(est, ref, align="se3", max_diff=0.01)
    assert m["n_matched"] == 25
    assert m["association"] == "time"
    assert m["ate_rmse_m"] == pytest.approx(0.0, abs=1e-9)
    with pytest.raises(EvaluationError, match="only 0 matched poses"):
        evaluate(est, ref, max_diff=0.001)


def test_bad_input_raises_evaluation_error() -> None:
    T = _wiggly(np.random.default_rng(10), n=20)
    with pytest.raises(EvaluationError, match=r"est\.txt has 19 poses but ref\.txt has 20"):
        evaluate(_traj(T[:19]), _traj(T), by_index=True, est_name="est.txt", ref_name="ref.txt")
    with pytest.raises(EvaluationError, match="no temporal overlap"):
        evaluate(Trajectory(np.arange(20) + 100.0, T), _traj(T))
    with pytest.raises(EvaluationError, match="only 2 matched poses"):
        evaluate(_traj(T[:2]), _traj(T[:2]), by_index=True)
    with pytest.raises(EvaluationError, match="unknown alignment 'affine'"):
        evaluate(_traj(T), _traj(T), align="affine", by_index=True)


def test_kitti_00_orb_matches_evo_ape(shared_data) -> None:
    est = read_trajectory(need(shared_data / "trajectories" / "KITTI_00_ORB.txt"))
    ref = read_trajectory(need(shared_data / "kitti" / "poses_full" / "00.txt"))
    m = evaluate(est, ref, align="se3", by_index=True)
    # evo_ape kitti 00.txt KITTI_00_ORB.txt -a: APE translation RMSE 1.303 m
    assert m["ate_rmse_m"] == pytest.approx(1.303, abs=1e-3)
    # ORB-SLAM2 (Mur-Artal & Tardos 2017, Table 2) reports 0.70 % and 0.25 deg/100 m on 00
    assert m["kitti_t_err_pct"] == pytest.approx(0.70, abs=0.01)
    assert m["kitti_r_err_deg_per_100m"] == pytest.approx(0.25, abs=0.01)
    assert m["n_matched"] == 4541


def test_tum_fr2_desk_orb_evaluates(shared_data) -> None:
    est = read_trajectory(need(shared_data / "trajectories" / "fr2_desk_ORB.txt"))
    ref = read_trajectory(
        need(shared_data / "trajectories" / "fr2_desk_groundtruth.txt"), drop_duplicate_times=True
    )
    m = evaluate(est, ref, align="sim3", max_diff=0.01)
    assert m["n_matched"] == 2174
    assert 0.0 < m["ate_rmse_m"] < 0.02
    assert m["scale"] == pytest.approx(1.0, abs=0.01)
    assert m["kitti_t_err_pct"] is None
