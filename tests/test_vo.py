"""Stereo VO and its windowed bundle adjustment on exactly rendered scenes."""

from __future__ import annotations

import numpy as np
import pytest
from scene import CAMERA, stereo_frames, trajectory

from fabslam.core.errors import ConfigError, DatasetError
from fabslam.core.geometry import inverse, make_pose, rotation_angle, so3_exp
from sequences.base import Frame
from vo_frontend.bundle import (
    BAConfig,
    Observations,
    StereoIntrinsics,
    bundle_adjust,
    pose_information,
)
from vo_frontend.keyframes import KeyframePolicy
from vo_frontend.stereo import StereoVO, StereoVOConfig, run_stereo_vo

INTR = StereoIntrinsics(500.0, 500.0, 320.0, 240.0, 0.5)


def _project(T_c_w: np.ndarray, p_w: np.ndarray, cam: StereoIntrinsics) -> np.ndarray:
    p_c = p_w @ T_c_w[:3, :3].T + T_c_w[:3, 3]
    x, y, z = p_c.T
    return np.stack(
        [cam.fx * x / z + cam.cx, cam.fy * y / z + cam.cy, cam.fx * (x - cam.b) / z + cam.cx], 1
    )


def _ba_problem(rng: np.random.Generator, n_poses: int = 4, n_points: int = 150):
    p_w = np.column_stack([rng.uniform(-6, 6, n_points), rng.uniform(-3, 3, n_points),
                           rng.uniform(6, 30, n_points)])
    T_w_c = np.stack([make_pose(so3_exp([0.0, 0.02 * k, 0.0]), [0.1 * k, 0.0, 1.0 * k])
                      for k in range(n_poses)])
    T_c_w = inverse(T_w_c)
    pose_idx = np.repeat(np.arange(n_poses), n_points)
    lm_idx = np.tile(np.arange(n_points), n_poses)
    uvr = np.concatenate([_project(T, p_w, INTR) for T in T_c_w])
    return T_c_w, p_w, Observations(pose_idx, lm_idx, uvr)


def test_bundle_adjust_recovers_perturbed_poses_and_points_exactly() -> None:
    rng = np.random.default_rng(3)
    T_c_w, p_w, obs = _ba_problem(rng)
    noisy_T = T_c_w.copy()
    for k in range(1, len(T_c_w)):
        noisy_T[k] = make_pose(so3_exp(rng.normal(0, 0.01, 3)), rng.normal(0, 0.05, 3)) @ T_c_w[k]
    noisy_p = p_w + rng.normal(0, 0.1, p_w.shape)
    fixed = np.array([True, False, False, False])
    T_out, p_out, cost0, cost1 = bundle_adjust(noisy_T, noisy_p, obs, INTR, fixed,
                                               BAConfig(iterations=20))
    assert cost1 < 1e-6 * cost0
    np.testing.assert_allclose(T_out[:, :3, 3], T_c_w[:, :3, 3], atol=1e-5)
    np.testing.assert_allclose(p_out, p_w, atol=1e-4)
    np.testing.assert_array_equal(T_out[0], noisy_T[0])


def test_bundle_adjust_whitening_removes_a_bias_along_edges() -> None:
    # issue 11: half the points are edge points whose tracks slide along the edge (here v,
    # 0.3 px more in every keyframe, as a slide grows along a track); whitened by their
    # aperture information (v at 1e-4 of u), they no longer pull the poses; the identity
    # whitening is the plain adjustment
    rng = np.random.default_rng(6)
    T_c_w, p_w, obs = _ba_problem(rng)
    edge = (obs.lm_idx % 2 == 0) & (obs.pose_idx > 0)
    uvr = obs.uvr.copy()
    uvr[edge, 1] += 0.3 * obs.pose_idx[edge]
    fixed = np.array([True, False, False, False])
    cfg = BAConfig(huber_px=1e6, iterations=20)
    U = np.tile(np.eye(3), (len(uvr), 1, 1))
    plain = bundle_adjust(T_c_w, p_w, Observations(obs.pose_idx, obs.lm_idx, uvr), INTR,
                          fixed, cfg)
    ident = bundle_adjust(T_c_w, p_w, Observations(obs.pose_idx, obs.lm_idx, uvr, U), INTR,
                          fixed, cfg)
    np.testing.assert_allclose(ident[0], plain[0], atol=1e-9)
    U[obs.lm_idx % 2 == 0, 1, 1] = 1e-2
    white = bundle_adjust(T_c_w, p_w, Observations(obs.pose_idx, obs.lm_idx, uvr, U), INTR,
                          fixed, cfg)

    def worst_deg(T: np.ndarray) -> float:
        return max(np.degrees(rotation_angle(a[:3, :3] @ b[:3, :3].T))
                   for a, b in zip(T, T_c_w, strict=True))

    assert worst_deg(plain[0]) > 0.02
    assert worst_deg(white[0]) < 0.1 * worst_deg(plain[0])


def test_pose_information_is_symmetric_positive_definite_and_scales_with_sigma() -> None:
    T_c_w, p_w, obs = _ba_problem(np.random.default_rng(4), n_poses=2)
    fixed = np.array([True, False])
    info1 = pose_information(T_c_w, p_w, obs, INTR, fixed, BAConfig(sigma_px=1.0))
    info2 = pose_information(T_c_w, p_w, obs, INTR, fixed, BAConfig(sigma_px=2.0))
    np.testing.assert_allclose(info1, info1.T, atol=1e-9 * np.abs(info1).max())
    assert np.linalg.eigvalsh(info1).min() > 0
    np.testing.assert_allclose(info1, 4.0 * info2, rtol=1e-6)


def test_pose_information_matches_monte_carlo_spread_of_the_estimate() -> None:
    rng = np.random.default_rng(5)
    T_c_w, p_w, obs = _ba_problem(rng, n_poses=2, n_points=80)
    fixed = np.array([True, False])
    cov = np.linalg.inv(pose_information(T_c_w, p_w, obs, INTR, fixed, BAConfig(sigma_px=0.5)))
    estimates = []
    for _ in range(40):
        noisy = Observations(obs.pose_idx, obs.lm_idx, obs.uvr + rng.normal(0, 0.5, obs.uvr.shape))
        T_out, _, _, _ = bundle_adjust(T_c_w, p_w, noisy, INTR, fixed,
                                       BAConfig(sigma_px=0.5, huber_px=1e6, iterations=10))
        estimates.append(T_out[1, :3, 3])
    spread = np.std(np.array(estimates), axis=0)
    predicted = np.sqrt(np.diag(cov)[3:])
    # Translation sigma of T_c_w equals that of the camera position to first order here
    # (small rotation uncertainty); 40 samples estimate a std to within ~25 %.
    assert np.all(spread < 1.6 * predicted) and np.all(spread > 0.6 * predicted)


@pytest.fixture(scope="module")
def corridor() -> tuple[np.ndarray, list[Frame]]:
    T_w_c = trajectory(30)
    pairs = stereo_frames(T_w_c)
    frames = [Frame(i, 0.1 * i, left, right) for i, (left, right) in enumerate(pairs)]
    return T_w_c, frames


def test_stereo_vo_recovers_known_motion_in_rendered_corridor(corridor) -> None:
    T_w_c, frames = corridor
    res = run_stereo_vo(frames, CAMERA)
    T_est = res.frame_poses()
    assert res.lost_frames == ()
    assert res.n_segments == 1
    pos_err = np.linalg.norm(T_est[:, :3, 3] - T_w_c[:, :3, 3], axis=1)
    rot_err = np.degrees(rotation_angle(np.swapaxes(T_est[:, :3, :3], 1, 2) @ T_w_c[:, :3, :3]))
    # over 11.6 m of travel; 0.026 m with plain LK only, 0.031 m with the warped patches of
    # issue 11 (which halve the error on the street towns and the KITTI 06 clip)
    assert pos_err.max() < 0.035
    assert rot_err.max() < 0.3  # focal 240 px: 1 px of image motion is 0.24 deg
    assert len(res.edges) == len(res.keyframes) - 1
    for e in res.edges:
        assert np.linalg.eigvalsh(e.information).min() > 0
        fi, fj = res.keyframes[e.i].frame_index, res.keyframes[e.j].frame_index
        T_true = inverse(T_w_c[fi]) @ T_w_c[fj]
        assert np.linalg.norm(e.T_i_j[:3, 3] - T_true[:3, 3]) < 0.02


def test_keyframes_carry_descriptors_and_stereo_points(corridor) -> None:
    _, frames = corridor
    res = run_stereo_vo(frames[:6], CAMERA)
    kf = res.keyframes[0]
    assert len(kf.keypoints) > 50
    assert kf.descriptors.shape == (len(kf.keypoints), 32)
    finite = np.isfinite(kf.points_c).all(axis=1)
    assert finite.mean() > 0.5
    # Stereo points reproject onto their keypoints.
    uv = CAMERA.left.project(kf.points_c[finite])
    np.testing.assert_allclose(uv, kf.keypoints[finite], atol=1e-3)


def test_tracking_failure_starts_a_new_segment_without_inventing_motion(corridor) -> None:
    _, frames = corridor
    blank = np.full_like(frames[0].left, 128)
    seq = frames[:10] + [Frame(10, 1.0, blank, blank)] + [
        Frame(i + 1, f.t + 0.1, f.left, f.right) for i, f in enumerate(frames[10:20], start=10)
    ]
    res = run_stereo_vo(seq, CAMERA)
    assert res.lost_frames == (10,)
    assert res.n_segments == 2
    seg = np.array([kf.segment for kf in res.keyframes])
    for e in res.edges:
        assert seg[e.i] == seg[e.j]
    # The lost frame is placed at the last known pose: no motion claimed across the gap.
    T = res.frame_poses()
    np.testing.assert_allclose(T[10], T[9], atol=1e-9)


def test_vo_rejects_monocular_frames_and_bad_config() -> None:
    vo = StereoVO(CAMERA)
    with pytest.raises(DatasetError, match="right image"):
        vo.process(Frame(0, 0.0, np.zeros((CAMERA.left.height, CAMERA.left.width), np.uint8)))
    with pytest.raises(ConfigError, match="window"):
        StereoVOConfig(window=1)
    with pytest.raises(ConfigError, match="min_tracked_ratio"):
        KeyframePolicy(min_tracked_ratio=0.0)


@pytest.mark.slow
def test_regression_short_baseline_in_wide_scene_keeps_tracking() -> None:
    """With an 11 cm baseline (EuRoC's) in a 12 m wide corridor, no point lay within the
    50-baseline depth limit, keyframes got no landmarks and tracking was lost at once. The
    nearest points are now taken when too few are near enough."""
    from fabslam.core.camera import StereoCamera

    cam = StereoCamera(CAMERA.left, 0.11)
    T_w_c = trajectory(15, step_m=0.3)
    pairs = stereo_frames(T_w_c, camera=cam, half_width=6.0, half_height=4.0)
    res = run_stereo_vo([Frame(i, 0.05 * i, a, b) for i, (a, b) in enumerate(pairs)], cam)
    assert res.lost_frames == () and res.n_segments == 1
    err = np.linalg.norm(res.frame_poses()[:, :3, 3] - T_w_c[:, :3, 3], axis=1)
    assert err.max() < 0.1
