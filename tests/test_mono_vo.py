"""Monocular VO: two-view geometry on exact points, the VO on the rendered corridor (known
poses, compared after a Sim(3) alignment), degenerate input, and `fabslam run` on a
monocular sequence."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from scene import CAMERA, render, stereo_frames, texture, trajectory

from backend.evaluation.metrics import umeyama
from fabslam.core.errors import ConfigError, DatasetError, MapError
from fabslam.core.geometry import inverse, make_pose, rotation_angle, so3_exp, transform_points
from sequences.base import Frame
from vo_frontend.mono import (
    MonoVO,
    MonoVOConfig,
    run_mono_vo,
    scale_information,
    triangulate,
    two_view_init,
)

CAM = CAMERA.left
K = CAM.K


def _points(rng: np.random.Generator, n: int = 300) -> np.ndarray:
    return np.column_stack([rng.uniform(-5, 5, n), rng.uniform(-2, 2, n), rng.uniform(5, 25, n)])


def _project(T_c_w: np.ndarray, p_w: np.ndarray) -> np.ndarray:
    return CAM.project(transform_points(T_c_w, p_w))


def test_two_view_init_recovers_rotation_and_translation_direction() -> None:
    rng = np.random.default_rng(0)
    p_a = _points(rng)
    T_b_a = make_pose(so3_exp([0.01, 0.05, -0.02]), [0.3, -0.05, 1.0])
    uv_a = _project(np.eye(4), p_a)
    uv_b = _project(T_b_a, p_a) + rng.normal(0, 0.3, (len(p_a), 2))
    res = two_view_init(uv_a, uv_b, K, MonoVOConfig())
    assert res.reason == "ok"
    # OpenCV's essential matrix is the best minimal sample, not refined: with a 240 px focal
    # length, 0.3 px of noise leaves a few tenths of a degree.
    assert np.degrees(rotation_angle(res.T_b_a[:3, :3].T @ T_b_a[:3, :3])) < 0.6
    t_true = T_b_a[:3, 3] / np.linalg.norm(T_b_a[:3, 3])
    assert np.linalg.norm(res.T_b_a[:3, 3]) == pytest.approx(1.0)
    assert np.degrees(np.arccos(np.clip(res.T_b_a[:3, 3] @ t_true, -1, 1))) < 1.0
    # structure up to the scale of the true baseline
    scale = np.linalg.norm(T_b_a[:3, 3])
    err = np.linalg.norm(res.p_a * scale - p_a[res.inliers], axis=1)
    assert np.median(err) < 0.05 * np.median(p_a[:, 2])


def test_two_view_init_refuses_pure_rotation() -> None:
    rng = np.random.default_rng(1)
    p_a = _points(rng)
    T_b_a = make_pose(so3_exp([0.0, 0.08, 0.0]), [0.0, 0.0, 0.0])
    uv_a = _project(np.eye(4), p_a)
    uv_b = _project(T_b_a, p_a) + rng.normal(0, 0.3, (len(p_a), 2))
    res = two_view_init(uv_a, uv_b, K, MonoVOConfig())
    assert res.reason.startswith("homography explains the motion")
    assert res.score_ratio > 0.45


def test_triangulate_exact_points_and_rejects_points_behind() -> None:
    rng = np.random.default_rng(2)
    p_w = _points(rng, 50)
    T_a_w = np.eye(4)
    T_b_w = inverse(make_pose(so3_exp([0, 0.02, 0]), [1.0, 0, 0.5]))
    p, ang = triangulate(T_a_w, T_b_w, _project(T_a_w, p_w), _project(T_b_w, p_w), K)
    np.testing.assert_allclose(p, p_w, atol=1e-6)
    assert np.all(ang > 0)
    behind = np.array([[0.0, 0.0, -10.0]])
    uv_a = CAM.project(-behind)  # same pixel as a point in front, but the rays meet behind
    _, ang_b = triangulate(T_a_w, T_b_w, uv_a, CAM.project(transform_points(T_b_w, behind)), K)
    assert np.isnan(ang_b[0])


def test_scale_information_is_rank_one_along_the_baseline() -> None:
    T_ci_w = np.eye(4)
    T_cj_w = inverse(make_pose(so3_exp([0, 0.1, 0]), [0.0, 0.0, 2.0]))
    info = scale_information(T_ci_w, T_cj_w, 0.05)
    assert np.linalg.matrix_rank(info) == 1
    np.testing.assert_array_equal(info[:3], 0)
    # camera i seen from camera j is 2 m away: sigma 0.1 m along that direction
    p = transform_points(T_cj_w, np.zeros((1, 3)))[0]
    u = p / np.linalg.norm(p)
    assert u @ info[3:, 3:] @ u == pytest.approx(1 / 0.1**2)


@pytest.fixture(scope="module")
def corridor() -> tuple[np.ndarray, list[Frame]]:
    T_w_c = trajectory(40)
    pairs = stereo_frames(T_w_c)
    frames = [Frame(i, 0.1 * i, left, None) for i, (left, _) in enumerate(pairs)]
    return T_w_c, frames


def test_mono_vo_recovers_known_motion_in_rendered_corridor_up_to_scale(corridor) -> None:
    T_w_c, frames = corridor
    res, not_reconstructed = run_mono_vo(frames, CAM)
    T_est = res.frame_poses()
    assert res.lost_frames == ()
    assert res.n_segments == 1
    assert not_reconstructed == {}
    R, t, s = umeyama(T_est[:, :3, 3], T_w_c[:, :3, 3], with_scale=True)
    p_al = s * T_est[:, :3, 3] @ R.T + t
    err = np.linalg.norm(p_al - T_w_c[:, :3, 3], axis=1)
    path = np.sum(np.linalg.norm(np.diff(T_w_c[:, :3, 3], axis=0), axis=1))
    assert np.sqrt(np.mean(err**2)) < 0.01 * path  # 15.6 m of travel
    for e in res.edges:
        assert np.linalg.eigvalsh(e.information).min() > 0
    kf = res.keyframes[0]
    assert kf.points_c is None and len(kf.keypoints) > 50


def test_static_camera_never_initialises_and_says_why() -> None:
    tex = texture(np.random.default_rng(0))
    img = render(np.eye(4), tex, CAM)
    frames = [Frame(i, 0.1 * i, img, None) for i in range(40)]
    vo = MonoVO(CAM, MonoVOConfig(init_max_frames=10))
    for f in frames:
        vo.process(f)
    with pytest.raises(DatasetError, match="no frame could be initialised.*static camera"):
        vo.result()


def test_mono_config_checks_values() -> None:
    with pytest.raises(ConfigError, match="window"):
        MonoVOConfig(window=2)
    with pytest.raises(ConfigError, match="scale_sigma_rel"):
        MonoVOConfig(scale_sigma_rel=0.0)


def _write_folder(root: Path, frames: list[Frame], T_w_c: np.ndarray) -> Path:
    """A monocular image-folder sequence with ground truth (KITTI-style poses.txt)."""
    seq = root / "mono_seq"
    seq.mkdir()
    for f in frames:
        cv2.imwrite(str(seq / f"{f.index:06d}.png"), f.left)
    (seq / "calib.yaml").write_text(
        f"fx: {CAM.fx}\nfy: {CAM.fy}\ncx: {CAM.cx}\ncy: {CAM.cy}\nhz: 10\n"
    )
    np.savetxt(seq / "poses.txt", T_w_c[:, :3].reshape(len(T_w_c), 12))
    return seq


def test_run_on_a_monocular_folder_reports_sim3_metrics(corridor, tmp_path: Path) -> None:
    from fabslam.cli.main import main

    T_w_c, frames = corridor
    seq = _write_folder(tmp_path, frames, T_w_c)
    out = tmp_path / "run"
    assert main(["-q", "run", str(seq), "--out", str(out), "--no-loops"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["vo"] == "mono"
    assert report["metrics"]["align"] == "sim3"
    assert report["metrics"]["ate_rmse_m"] < 0.16
    assert any("scale is unknown" in n for n in report["notes"])
    assert len(np.loadtxt(out / "trajectory.kitti.txt")) == len(frames)


def test_regression_monocular_session_cannot_join_a_map(corridor, tmp_path: Path) -> None:
    from fabslam.app.multisession import add_session
    from fabslam.app.pipeline import RunConfig
    from sequences import open_sequence

    T_w_c, frames = corridor
    seq = open_sequence(_write_folder(tmp_path, frames[:5], T_w_c[:5]))
    with pytest.raises(MapError, match="monocular"):
        add_session(None, seq, None, RunConfig())  # type: ignore[arg-type]


def test_stereo_forced_on_a_monocular_sequence_is_an_error(corridor, tmp_path: Path) -> None:
    from fabslam.app.pipeline import RunConfig, run_frontend
    from sequences import open_sequence

    T_w_c, frames = corridor
    seq = open_sequence(_write_folder(tmp_path, frames[:5], T_w_c[:5]))
    with pytest.raises(ConfigError, match="monocular sequence"):
        run_frontend(seq, RunConfig(camera="stereo"), describe=False)
