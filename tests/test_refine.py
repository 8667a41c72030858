"""Offline refinement with pycolmap (`backend.refine`, `fabslam run --refine`).

Generated scenes with exact truth: a stereo rig driving forward through random points, each
point with its own ORB-like descriptor (a few bits flipped per view), observations with
0.3 px noise; the keyframe poses are perturbed by a drifting error the refinement must remove.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scene import kitti_layout

from backend.evaluation.metrics import compare
from backend.refine import KeyframeFeatures, RefineConfig, refine_stereo_keyframes
from backend.refine.tracks import (
    TrackConfig,
    Tracks,
    build_tracks,
    combined_tracks,
    keyframe_pairs,
    landmark_features,
    landmark_tracks,
)
from fabslam.app.pipeline import RunConfig
from fabslam.app.run import refine_summary, run_sequence
from fabslam.cli.main import main
from fabslam.core.camera import PinholeCamera, StereoCamera
from fabslam.core.errors import ConfigError, RefineError
from fabslam.core.geometry import inverse, make_pose, so3_exp
from fabslam.core.poses_io import Trajectory, read_kitti_poses

KITTI_LIKE = StereoCamera(PinholeCamera(700.0, 700.0, 600.0, 180.0, 1200, 360), 0.54)


def _scene_ids(rng: np.random.Generator, k: int = 12, n_points: int = 3000,
               step_m: float = 1.5, noise_px: float = 0.3,
               ) -> tuple[np.ndarray, list[KeyframeFeatures], list[np.ndarray]]:
    """True keyframe poses (k, 4, 4), their features (stereo points from noisy disparity)
    and each feature's point id (what the VO's landmark ids are)."""
    cam = KITTI_LIKE.left
    T_w_c = np.stack([make_pose(so3_exp(np.array([0.0, 0.01 * i, 0.0])),
                                np.array([0.02 * i * i, 0.0, step_m * i])) for i in range(k)])
    length = step_m * k
    p_w = np.column_stack([rng.uniform(-15, 15, n_points), rng.uniform(-3, 2, n_points),
                           rng.uniform(4, length + 30, n_points)])
    desc = rng.integers(0, 256, (n_points, 32), dtype=np.uint8)
    feats, ids = [], []
    for T in T_w_c:
        p_c = (p_w - T[:3, 3]) @ T[:3, :3]
        z = p_c[:, 2]
        vis = z > 2.0
        uv = np.full((n_points, 2), -1.0)
        uv[vis] = cam.project(p_c[vis])
        vis &= (uv[:, 0] > 5) & (uv[:, 0] < cam.width - 5) & (uv[:, 1] > 5) & (
            uv[:, 1] < cam.height - 5)
        idx = np.flatnonzero(vis)
        uv_obs = uv[idx] + rng.normal(0, noise_px, (len(idx), 2))
        disp = KITTI_LIKE.fb / z[idx] + rng.normal(0, noise_px, len(idx))
        depth = np.where(disp > 3.0, KITTI_LIKE.fb / np.maximum(disp, 1e-6), np.nan)
        d = desc[idx].copy()
        flips = rng.integers(0, 32, (len(idx), 2))
        d[np.arange(len(idx))[:, None], flips] ^= np.uint8(1)  # a few bits differ per view
        pts = cam.backproject(uv_obs, np.where(np.isfinite(depth), depth, 1.0))
        pts[~np.isfinite(depth)] = np.nan
        feats.append(KeyframeFeatures(uv_obs, d, pts))
        ids.append(idx.astype(np.int64))
    return T_w_c, feats, ids


def _scene(rng: np.random.Generator, k: int = 12, n_points: int = 3000, step_m: float = 1.5,
           noise_px: float = 0.3) -> tuple[np.ndarray, list[KeyframeFeatures]]:
    """True keyframe poses (k, 4, 4) and their features (stereo points from noisy disparity)."""
    T_w_c, feats, _ = _scene_ids(rng, k, n_points, step_m, noise_px)
    return T_w_c, feats


def _drift(T_w_c: np.ndarray, rng: np.random.Generator, rot: float = 2e-3,
           trans: float = 0.03) -> np.ndarray:
    """Poses with an accumulating random error (a VO's drift); the first is exact."""
    out = T_w_c.copy()
    err = np.eye(4)
    for i in range(1, len(T_w_c)):
        err = err @ make_pose(so3_exp(rng.normal(0, rot, 3)), rng.normal(0, trans, 3))
        out[i] = T_w_c[i] @ err
    return out


def _ate(T: np.ndarray, T_true: np.ndarray, align: str = "se3") -> dict:
    t = np.arange(len(T), dtype=float)
    return compare(Trajectory(t, T), Trajectory(t, T_true), align, by_index=True).metrics


def test_tracks_follow_the_true_correspondences() -> None:
    rng = np.random.default_rng(1)
    T_true, feats = _scene(rng, k=6, n_points=800)
    pairs = keyframe_pairs(np.zeros(6, int), np.empty((0, 2)), 3)
    tracks = build_tracks(feats, T_true, pairs, KITTI_LIKE.left, TrackConfig())
    assert tracks.n_tracks > 100
    # One feature per keyframe per track, and every track over >= 2 keyframes.
    key = tracks.track * 100 + tracks.keyframe
    assert len(np.unique(key)) == len(key)
    assert np.bincount(tracks.track).min() >= 2


@pytest.mark.slow
def test_refinement_removes_most_of_a_drift_and_stays_metric() -> None:
    rng = np.random.default_rng(0)
    T_true, feats = _scene(rng)
    T_vo = _drift(T_true, rng)
    before = _ate(T_vo, T_true)["ate_rmse_m"]
    out = refine_stereo_keyframes(T_vo, feats, np.zeros(len(T_vo), int), np.empty((0, 2)),
                                  KITTI_LIKE)
    after = _ate(out.T_w_c, T_true)
    assert out.registered.all()
    assert after["ate_rmse_m"] < 0.25 * before, (before, after["ate_rmse_m"])
    # The fixed stereo baseline keeps the scale: a Sim(3) alignment finds none to correct.
    assert _ate(out.T_w_c, T_true, "sim3")["scale"] == pytest.approx(1.0, abs=1e-3)
    rep = out.report
    assert rep["mean_reprojection_px_after"] < rep["mean_reprojection_px_before"]
    assert rep["points"] > 500 and rep["keyframes_registered"] == len(T_vo)
    np.testing.assert_allclose(out.T_w_c[0], T_vo[0], atol=1e-9)  # the gauge: held


def test_a_keyframe_without_points_is_carried_by_its_neighbour() -> None:
    rng = np.random.default_rng(2)
    T_true, feats = _scene(rng, n_points=1500)
    feats[5] = KeyframeFeatures(feats[5].uv[:5], feats[5].descriptors[:5],
                                feats[5].points_c[:5])
    T_vo = _drift(T_true, rng)
    out = refine_stereo_keyframes(T_vo, feats, np.zeros(len(T_vo), int), np.empty((0, 2)),
                                  KITTI_LIKE)
    assert not out.registered[5] and out.registered.sum() == len(T_vo) - 1
    assert "5" in out.report["not_registered"]
    assert "points (< 20)" in out.report["not_registered"]["5"]
    # Keyframe 5 moved with keyframe 4 (or 6): the VO's relative pose kept.
    rel_vo = inverse(T_vo[4]) @ T_vo[5]
    rel_new = inverse(out.T_w_c[4]) @ out.T_w_c[5]
    rel_vo6 = inverse(T_vo[6]) @ T_vo[5]
    rel_new6 = inverse(out.T_w_c[6]) @ out.T_w_c[5]
    assert np.allclose(rel_vo, rel_new, atol=1e-9) or np.allclose(rel_vo6, rel_new6, atol=1e-9)


def test_landmark_tracks_join_observations_by_id() -> None:
    tracks = landmark_tracks([np.array([5, 7, 9]), np.array([7, 3, 5]), np.array([9, 11])])
    # Landmarks 5, 7, 9 are seen twice; 3 and 11 once (no track).
    assert tracks.n_tracks == 3
    obs = sorted(zip(tracks.track.tolist(), tracks.keyframe.tolist(),
                     tracks.feature.tolist(), strict=True))
    assert obs == [(0, 0, 0), (0, 1, 2), (1, 0, 1), (1, 1, 0), (2, 0, 2), (2, 2, 0)]
    assert landmark_tracks([np.empty(0, np.int64)]).n_tracks == 0


def test_combined_tracks_rejoin_landmarks_the_vo_lost() -> None:
    rng = np.random.default_rng(5)
    T_true, feats, ids = _scene_ids(rng, k=8, n_points=800)
    # The VO lost every track at keyframe 4 and detected the points again as new landmarks.
    ids = [i if k < 4 else i + 100000 for k, i in enumerate(ids)]
    lm_feats = [KeyframeFeatures(f.uv, np.zeros_like(f.descriptors), f.points_c)
                for f in feats]
    alone = landmark_tracks(ids)
    pairs = keyframe_pairs(np.zeros(8, int), np.empty((0, 2)), 3)
    both = combined_tracks(ids, lm_feats, feats, T_true, pairs, KITTI_LIKE.left,
                           TrackConfig())

    def spans(t: Tracks) -> int:  # tracks over keyframes on both sides of the loss
        lo = np.zeros(t.n_tracks, bool)
        hi = np.zeros(t.n_tracks, bool)
        lo[t.track[t.keyframe < 4]] = True
        hi[t.track[t.keyframe >= 4]] = True
        return int((lo & hi).sum())

    assert spans(alone) == 0 and spans(both) > 100
    # Each track holds one feature per keyframe, and a place feature at a landmark's pixel
    # is that landmark's observation (no track of its own).
    key = both.track * 100 + both.keyframe
    assert len(np.unique(key)) == len(key)
    assert both.n_tracks <= alone.n_tracks + 800


def test_landmark_features_triangulate_the_stereo_match() -> None:
    cam = KITTI_LIKE
    p_c = np.array([[1.0, -0.5, 10.0], [-2.0, 0.3, 25.0]])
    uv = cam.left.project(p_c)
    uvr = np.column_stack([uv, uv[:, 0] - cam.fb / p_c[:, 2]])
    uvr = np.vstack([uvr, [100.0, 50.0, np.nan], [100.0, 50.0, 101.0]])  # none; negative
    f = landmark_features(uvr, cam)
    np.testing.assert_allclose(f.points_c[:2], p_c, atol=1e-9)
    assert np.isnan(f.points_c[2:]).all()
    np.testing.assert_array_equal(f.uv, uvr[:, :2])


def test_refinement_on_landmark_tracks_removes_most_of_a_drift() -> None:
    # The scene's observations as landmark observations (u, v, uR) with their ids.
    rng = np.random.default_rng(4)
    T_true, feats, ids = _scene_ids(rng)
    T_vo = _drift(T_true, rng)
    lm_feats = [landmark_features(np.column_stack(
        [f.uv, f.uv[:, 0] - KITTI_LIKE.fb / f.points_c[:, 2]]), KITTI_LIKE) for f in feats]
    before = _ate(T_vo, T_true)["ate_rmse_m"]
    out = refine_stereo_keyframes(T_vo, lm_feats, np.zeros(len(T_vo), int), np.empty((0, 2)),
                                  KITTI_LIKE, tracks=landmark_tracks(ids))
    assert out.registered.all()
    assert out.report["pairs_matched"] == 0  # no matching: the ids are the tracks
    assert _ate(out.T_w_c, T_true)["ate_rmse_m"] < 0.25 * before
    assert _ate(out.T_w_c, T_true, "sim3")["scale"] == pytest.approx(1.0, abs=1e-3)
    # Exact calibration: near and far stereo matches agree with one scale.
    disp = out.report["disparity_residual_px"]
    assert disp["n_near"] > 100 and disp["n_far"] > 100
    assert abs(disp["far"] - disp["near"]) < RefineConfig().max_disparity_bias_px


def test_a_disparity_bias_of_far_matches_is_reported() -> None:
    rng = np.random.default_rng(4)
    T_true, feats, ids = _scene_ids(rng)
    T_vo = _drift(T_true, rng)
    lm_feats = []
    for f in feats:
        z = f.points_c[:, 2]
        # Far matches (beyond 20 baselines) 0.3 px short of their disparity.
        u_r = f.uv[:, 0] - KITTI_LIKE.fb / z + np.where(z > 20 * KITTI_LIKE.baseline_m, 0.3, 0)
        lm_feats.append(landmark_features(np.column_stack([f.uv, u_r]), KITTI_LIKE))
    out = refine_stereo_keyframes(T_vo, lm_feats, np.zeros(len(T_vo), int), np.empty((0, 2)),
                                  KITTI_LIKE, tracks=landmark_tracks(ids))
    disp = out.report["disparity_residual_px"]
    assert disp["far"] - disp["near"] < -0.15, disp


def _offset_scene(offset_px: float, near_px: float = 0.0,
                  ) -> tuple[np.ndarray, np.ndarray, list[KeyframeFeatures], list[np.ndarray]]:
    """The landmark scene with every stereo match's disparity `offset_px` off (a right
    camera whose principal point is off by -offset_px), and matches nearer than 10 m another
    `near_px` (a matcher's depth-dependent error): true poses, drifted poses, features,
    ids."""
    rng = np.random.default_rng(4)
    T_true, feats, ids = _scene_ids(rng)
    T_vo = _drift(T_true, rng)
    lm_feats = []
    for f in feats:
        z = f.points_c[:, 2]
        u_r = f.uv[:, 0] - KITTI_LIKE.fb / z + offset_px + np.where(z < 10.0, near_px, 0.0)
        lm_feats.append(landmark_features(np.column_stack([f.uv, u_r]), KITTI_LIKE))
    return T_true, T_vo, lm_feats, ids


@pytest.mark.slow
def test_a_right_principal_point_offset_is_estimated_only_when_the_data_needs_it() -> None:
    cfg = RefineConfig(right_principal_point="test")
    # Exact calibration: the test keeps the principal point, the result is the fixed one's.
    T_true, T_vo, feats, ids = _offset_scene(0.0)
    out = refine_stereo_keyframes(T_vo, feats, np.zeros(len(T_vo), int), np.empty((0, 2)),
                                  KITTI_LIKE, cfg, tracks=landmark_tracks(ids))
    test = out.report["right_principal_point_test"]
    assert not test["taken"] and test["statistic"] < cfg.offset_chi2, test
    assert out.report["right_principal_point_px"] == [KITTI_LIKE.left.cx, KITTI_LIKE.left.cy]
    # Disparities 0.4 px short at every depth: taken, the offset found, the scale metric.
    T_true, T_vo, feats, ids = _offset_scene(0.4)
    fixed = refine_stereo_keyframes(T_vo, feats, np.zeros(len(T_vo), int), np.empty((0, 2)),
                                    KITTI_LIKE, RefineConfig(right_principal_point="fixed"),
                                    tracks=landmark_tracks(ids))
    assert fixed.report["right_principal_point_test"] is None
    out = refine_stereo_keyframes(T_vo, feats, np.zeros(len(T_vo), int), np.empty((0, 2)),
                                  KITTI_LIKE, cfg, tracks=landmark_tracks(ids))
    test = out.report["right_principal_point_test"]
    assert test["taken"] and test["statistic"] > 2 * cfg.offset_chi2, test
    assert test["offset_px"][0] == pytest.approx(0.4, abs=0.1)
    err_free = abs(_ate(out.T_w_c, T_true, "sim3")["scale"] - 1)
    err_fixed = abs(_ate(fixed.T_w_c, T_true, "sim3")["scale"] - 1)
    assert err_free < 0.5 * err_fixed, (err_free, err_fixed)
    disp = out.report["disparity_residual_px"]
    assert abs(disp["near"]) < 0.05 and abs(disp["far"]) < 0.05, disp


@pytest.mark.slow
def test_the_offset_is_fitted_over_every_depth_of_the_stereo_matches() -> None:
    # Disparities 0.4 px short, those nearer than 10 m another 0.1 px: an offset and a
    # scale are told apart by how the residual varies with the disparity, so fitted on the
    # near matches alone (50 baselines, the limit with the offset held) the depth-dependent
    # error moves both; over every depth they come out nearer the truth.
    T_true, T_vo, feats, ids = _offset_scene(0.4, near_px=0.1)
    err = {}
    for limit in (50.0, None):
        cfg = RefineConfig(right_principal_point="free", offset_max_stereo_depth_baselines=limit)
        out = refine_stereo_keyframes(T_vo, feats, np.zeros(len(T_vo), int), np.empty((0, 2)),
                                      KITTI_LIKE, cfg, tracks=landmark_tracks(ids))
        offset = out.report["right_principal_point_px"][0] - KITTI_LIKE.left.cx
        err[limit] = (abs(offset - 0.4), abs(_ate(out.T_w_c, T_true, "sim3")["scale"] - 1),
                      out.report["observations_before"])
    assert err[None][0] < 0.5 * err[50.0][0], err
    assert err[None][1] < 0.5 * err[50.0][1], err
    assert err[None][2] > err[50.0][2], err  # the far matches observed in the right image


def test_too_little_to_adjust_is_a_refine_error() -> None:
    rng = np.random.default_rng(3)
    _, feats = _scene(rng, k=3, n_points=30)
    with pytest.raises(RefineError, match="too little to adjust"):
        refine_stereo_keyframes(np.tile(np.eye(4), (3, 1, 1)), feats, np.zeros(3, int),
                                np.empty((0, 2)), KITTI_LIKE)
    with pytest.raises(RefineError, match="at least 2"):
        refine_stereo_keyframes(np.eye(4)[None], feats[:1], np.zeros(1, int),
                                np.empty((0, 2)), KITTI_LIKE)


def test_refine_config_is_checked() -> None:
    with pytest.raises(ConfigError, match="loss"):
        RefineConfig(loss="l2")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="max_reproj_px"):
        RefineConfig(max_reproj_px=0.0)
    with pytest.raises(ConfigError, match="radius_px"):
        TrackConfig(radius_px=-1.0)
    with pytest.raises(ConfigError, match="track_source"):
        RefineConfig(track_source="orb")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="right_principal_point"):
        RefineConfig(right_principal_point=True)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="offset_chi2"):
        RefineConfig(offset_chi2=0.0)
    with pytest.raises(ConfigError, match="offset_max_stereo_depth_baselines"):
        RefineConfig(offset_max_stereo_depth_baselines=0.0)
    with pytest.raises(ConfigError, match="on_disagreement"):
        RefineConfig(on_disagreement="ignore")  # type: ignore[arg-type]


# ---- fabslam run --refine on a rendered corridor (KITTI layout) -----------------------------

@pytest.fixture(scope="module")
def corridor(tmp_path_factory) -> Path:
    return kitti_layout(tmp_path_factory.mktemp("corridor"))


@pytest.mark.slow
def test_run_refine_writes_refined_and_vo_pass(corridor: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "run"
    assert main(["-q", "run", str(corridor), "--out", str(out), "--refine"]) == 0
    summary = json.loads(capsys.readouterr().out)
    for name in ("trajectory.kitti.txt", "trajectory.tum", "graph.g2o"):
        assert (out / name).is_file() and (out / "vo" / name).is_file(), name
    report = json.loads((out / "report.json").read_text())
    assert report["refine"]["status"] == "ok", report["refine"]
    assert report["vo_pass"]["metrics"]["ate_rmse_m"] < 0.05
    assert report["metrics"]["ate_rmse_m"] < 0.05
    assert summary["refine"]["status"] == "ok"
    assert summary["refine"]["vo"]["ate_rmse_m"] == pytest.approx(
        report["vo_pass"]["metrics"]["ate_rmse_m"])
    T_vo = read_kitti_poses(out / "vo" / "trajectory.kitti.txt")
    assert T_vo.shape == (12, 4, 4)
    assert _ate(T_vo, read_kitti_poses(out / "trajectory.kitti.txt"))["ate_rmse_m"] < 0.05


def test_failed_refinement_keeps_the_vo_pass(corridor: Path, tmp_path: Path) -> None:
    # More points per keyframe than the corridor has: nothing can be registered.
    config = replace(RunConfig(), refine=RefineConfig(enabled=True, min_points=100000))
    summary = run_sequence(corridor, tmp_path / "run", config)
    out = tmp_path / "run"
    report = json.loads((out / "report.json").read_text())
    assert report["refine"]["status"] == "failed"
    assert "too little to adjust" in report["refine"]["reason"]
    assert any("VO pass kept" in n for n in report["notes"])
    assert (out / "trajectory.kitti.txt").read_bytes() == (
        out / "vo" / "trajectory.kitti.txt").read_bytes()
    assert summary.refine is not None and summary.refine["status"] == "failed"
    assert report["metrics"] == report["vo_pass"]["metrics"]


@pytest.mark.parametrize("keep_vo", [True, False])
def test_a_failed_stereo_check_keeps_the_vo_pass(corridor: Path, tmp_path: Path,
                                                  keep_vo: bool) -> None:
    # A stereo check no adjustment can pass (any disagreement fails it). The "both" tracks:
    # the corridor's SIFT tracks have fewer than the check's 50 far stereo matches.
    refine = RefineConfig(enabled=True, track_source="both", max_disparity_bias_px=1e-9,
                          on_disagreement="keep_vo" if keep_vo else "warn")
    summary = run_sequence(corridor, tmp_path / "run", replace(RunConfig(), refine=refine))
    out = tmp_path / "run"
    report = json.loads((out / "report.json").read_text())
    r = report["refine"]
    assert "disagree" in r["warning"]
    same = (out / "trajectory.kitti.txt").read_bytes() == (
        out / "vo" / "trajectory.kitti.txt").read_bytes()
    if keep_vo:
        assert r["status"] == "rejected" and "VO pass is kept" in r["warning"]
        assert same and report["metrics"] == report["vo_pass"]["metrics"]
        assert r["refined_metrics"]["ate_rmse_m"] != report["metrics"]["ate_rmse_m"]
        assert summary.refine is not None and summary.refine["status"] == "rejected"
    else:
        assert r["status"] == "ok" and "refined_metrics" not in r and not same


@pytest.mark.parametrize("source", ["landmarks", "both"])
def test_refine_on_the_vo_landmark_tracks_with_the_frames(corridor: Path, tmp_path: Path,
                                                          source: str) -> None:
    config = replace(RunConfig(), refine=RefineConfig(enabled=True, track_source=source,
                                                      frames=True))  # type: ignore[arg-type]
    run_sequence(corridor, tmp_path / "run", config)
    report = json.loads((tmp_path / "run" / "report.json").read_text())
    r = report["refine"]
    assert r["status"] == "ok", r
    assert r["frames_adjusted"] > 0
    assert (r["pairs_matched"] == 0) == (source == "landmarks")  # "both" matches pairs too
    assert r["scale_vs_vo"] == pytest.approx(1.0, abs=0.01)
    assert report["metrics"]["ate_rmse_m"] < 0.05
    assert "warning" not in r  # the corridor's calibration is exact
    assert refine_summary(report) is not None and "warning" not in refine_summary(report)
    report["refine"]["warning"] = "refine: far stereo matches disagree"
    assert refine_summary(report)["warning"] == "refine: far stereo matches disagree"


def test_refine_of_a_monocular_run_is_refused_before_any_work(corridor: Path, tmp_path: Path,
                                                             capsys) -> None:
    out = tmp_path / "mono"
    assert main(["-q", "run", str(corridor), "--out", str(out), "--mono", "--refine"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("fabslam: error:") and "--refine needs a stereo run" in err
    assert len(err.splitlines()) == 1
    assert not out.exists()
    with pytest.raises(ConfigError, match="monocular refinement is not built"):
        run_sequence(corridor, out, RunConfig(camera="mono",
                                              refine=RefineConfig(enabled=True)))


def test_refine_with_map_is_a_usage_error(corridor: Path, tmp_path: Path) -> None:
    with pytest.raises(SystemExit) as e:
        main(["run", str(corridor), "--map", str(tmp_path / "m"), "--refine"])
    assert e.value.code == 2


def test_pairs_are_neighbours_within_a_segment_and_the_loops() -> None:
    segments = np.array([0, 0, 0, 1, 1])
    pairs = keyframe_pairs(segments, np.array([[4, 0], [2, 2]]), 2)
    assert pairs.tolist() == [[0, 1], [0, 2], [0, 4], [1, 2], [3, 4]]


def test_keyframe_track_fields_come_together() -> None:
    from fabslam.core.errors import FabslamError
    from vo_frontend.keyframes import Keyframe

    empty = (np.empty((0, 2), np.float32), np.empty((0, 32), np.uint8))
    Keyframe(0, 0, 0.0, np.eye(4), 0, *empty, track_ids=np.arange(3),
             track_uvr=np.zeros((3, 3)))
    with pytest.raises(FabslamError, match="track_ids and track_uvr"):
        Keyframe(0, 0, 0.0, np.eye(4), 0, *empty, track_ids=np.arange(3))
    with pytest.raises(FabslamError, match="track_ids and track_uvr"):
        Keyframe(0, 0, 0.0, np.eye(4), 0, *empty, track_ids=np.arange(3),
                 track_uvr=np.zeros((2, 3)))


def test_benchmark_roll_shears_the_right_images_by_their_row(tmp_path: Path) -> None:
    """`benchmarks/refine.py --roll` / `--bow`: content at (u, v) goes to u + du(v) in the
    right images only; a ramp (exact for Keys' cubic) tells the shift of every row."""
    import cv2

    from tests.conftest import benchmark_module

    bench = benchmark_module("refine")
    seq = kitti_layout(tmp_path, n=2)
    left_before = cv2.imread(str(seq / "image_0" / "000000.png"), cv2.IMREAD_UNCHANGED)
    h, w = left_before.shape
    slope = 100.0  # DN per px in 16 bits (480 px wide): the rounding costs <= 0.005 px
    ramp = np.tile(np.rint(1000.0 + slope * np.arange(w)), (h, 1)).astype(np.uint16)
    for name in ("000000.png", "000001.png"):
        cv2.imwrite(str(seq / "image_1" / name), ramp)
    bench.shift_right_image_rows(seq, 2.0)
    rolled = cv2.imread(str(seq / "image_1" / "000001.png"), cv2.IMREAD_UNCHANGED)
    assert rolled.dtype == np.uint16 and rolled.shape == (h, w)
    # Away from the repeated border, (ramp - rolled) / slope is each row's shift.
    inner = slice(8, w - 8)
    du = (ramp[:, inner].astype(float) - rolled[:, inner]).mean(axis=1) / slope
    cy = 79.5  # tests/scene.py's camera
    expected = 2e-3 * (np.arange(h) - cy)
    np.testing.assert_allclose(du, expected, atol=0.5 / slope + 1e-9)
    assert du[0] == pytest.approx(-0.159, abs=0.005) and du[-1] == pytest.approx(0.159,
                                                                                  abs=0.005)
    # Without the rounding (a float image) the shift of a ramp, and of a parabola, is exact.
    u = np.arange(w, dtype=np.float64)
    for shape in (lambda x: 3.0 * x, lambda x: 0.01 * (x - 200.0) ** 2):
        moved_f = bench.shift_rows(np.tile(shape(u), (h, 1)), expected)
        for v in (0, 40, h - 1):
            np.testing.assert_allclose(moved_f[v, inner], shape(u - expected[v])[inner],
                                       atol=1e-9)
    # The left images are untouched; no roll moves nothing.
    assert np.array_equal(cv2.imread(str(seq / "image_0" / "000000.png"),
                                     cv2.IMREAD_UNCHANGED), left_before)
    texture = np.random.default_rng(0).integers(0, 256, (h, w)).astype(np.uint8)
    assert np.array_equal(bench.shift_rows(texture, np.zeros(h)), texture)
    # A whole-pixel shift of a row is a copy of the row moved (border repeated).
    moved = bench.shift_rows(texture, np.full(h, 3.0))
    assert np.array_equal(moved[:, 3:], texture[:, :-3])
    assert np.array_equal(moved[:, :3], np.repeat(texture[:, :1], 3, axis=1))
    with pytest.raises(ValueError, match="du_px"):
        bench.shift_rows(texture, np.zeros(h + 1))
    # --bow: bow_px * ((v - cy) / (H / 2))^2, 0 at cy, ~bow_px at the top and bottom rows.
    for name in ("000000.png", "000001.png"):
        cv2.imwrite(str(seq / "image_1" / name), ramp)
    bench.shift_right_image_rows(seq, bow_px=0.3)
    bowed = cv2.imread(str(seq / "image_1" / "000000.png"), cv2.IMREAD_UNCHANGED)
    du = (ramp[:, inner].astype(float) - bowed[:, inner]).mean(axis=1) / slope
    expected = 0.3 * ((np.arange(h) - cy) / (h / 2)) ** 2
    np.testing.assert_allclose(du, expected, atol=0.5 / slope + 1e-9)
    assert du[0] == pytest.approx(0.296, abs=0.005) and du[80] == pytest.approx(0.0, abs=0.005)
