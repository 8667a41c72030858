"""SIFT tracks of the refinement (`backend.refine.sift`, `run.refine.track_source: sift`):
stereo matches at a known disparity, pose-guided matches on the rendered corridor, and
`run --refine` with them."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scene import CAMERA, kitti_layout, stereo_frames, texture, trajectory

from backend.refine import RefineConfig
from backend.refine.sift import SiftConfig, sift_features, sift_tracks, stereo_features
from backend.refine.tracks import keyframe_pairs
from fabslam.app.pipeline import RunConfig
from fabslam.app.run import run_sequence
from fabslam.core.errors import ConfigError
from fabslam.core.geometry import inverse, transform_points


def test_stereo_matches_find_a_known_disparity() -> None:
    # The right image is the left one moved 7 px to the left: every match has disparity 7
    # and the depth f b / 7.
    left = (texture(np.random.default_rng(0), 512)[:160, :480] * 255).astype(np.uint8)
    right = np.roll(left, -7, axis=1)
    feats, desc = stereo_features(left, right, CAMERA, SiftConfig())
    ok = np.isfinite(feats.points_c[:, 2])
    assert ok.sum() > 100 and ok.mean() > 0.5
    assert desc.shape == (len(feats.uv), 128)
    assert np.allclose(np.linalg.norm(desc, axis=1), 1.0, atol=1e-4)
    z = feats.points_c[ok, 2]
    assert np.median(np.abs(z - CAMERA.fb / 7.0)) < 1e-6
    assert np.mean(np.abs(z - CAMERA.fb / 7.0) < 1e-3) > 0.95


def test_a_blank_image_has_no_features() -> None:
    uv, desc = sift_features(np.full((160, 480), 128, np.uint8), SiftConfig())
    assert uv.shape == (0, 2) and desc.shape == (0, 128)


def test_guided_sift_tracks_follow_the_true_poses() -> None:
    # Rendered corridor frames with their true poses: every track's observations agree with
    # one 3-D point (each keyframe's stereo point projects onto the others' features).
    T_w_c = trajectory(6, step_m=0.4)
    frames = list(stereo_frames(T_w_c))
    cfg = SiftConfig()
    out = [stereo_features(left, right, CAMERA, cfg) for left, right in frames]
    feats = [f for f, _ in out]
    pairs = keyframe_pairs(np.zeros(6, np.int64), np.empty((0, 2), np.int64), 3)
    tracks = sift_tracks(feats, [d for _, d in out], T_w_c, pairs, CAMERA.left, cfg)
    assert tracks.n_tracks > 200
    assert np.bincount(tracks.track).max() >= 4  # tracks longer than a pair
    # Reprojection of each observation's stereo point into the track's first view.
    first = np.full(tracks.n_tracks, -1)
    for m in range(len(tracks.track) - 1, -1, -1):
        first[tracks.track[m]] = m
    errs = []
    for m in range(len(tracks.track)):
        f0 = first[tracks.track[m]]
        a, b = tracks.keyframe[m], tracks.keyframe[f0]
        p = feats[a].points_c[tracks.feature[m]]
        if a == b or not np.isfinite(p[2]):
            continue
        q = CAMERA.left.project(transform_points(inverse(T_w_c[b]) @ T_w_c[a], p[None]))[0]
        errs.append(np.hypot(*(q - feats[b].uv[tracks.feature[f0]])))
    # (measured: median 0.08 px, 92 % within 3 px; the rest stereo depth errors of the
    # corridor's repeated texture, which the adjustment's 2 px filter drops)
    assert np.median(errs) < 0.2 and np.mean(np.asarray(errs) < 3.0) > 0.9


def test_sift_config_is_checked() -> None:
    for bad in ({"ratio": 0.0}, {"ratio": 1.5}, {"max_distance": 0.0}, {"radius_px": 0.0},
                {"min_disparity_px": 300.0}, {"neighbours": 0}, {"max_features": -1},
                {"stereo_max_dv_px": 0.0}):
        with pytest.raises(ConfigError):
            SiftConfig(**bad)  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def corridor(tmp_path_factory) -> Path:
    return kitti_layout(tmp_path_factory.mktemp("corridor"))


@pytest.mark.parametrize("frames", [False, True])
def test_run_refine_with_sift_tracks(corridor: Path, tmp_path: Path, frames: bool) -> None:
    config = replace(RunConfig(), refine=RefineConfig(enabled=True, track_source="sift",
                                                      frames=frames))
    run_sequence(corridor, tmp_path / "run", config)
    report = json.loads((tmp_path / "run" / "report.json").read_text())
    r = report["refine"]
    assert r["status"] == "ok", r
    assert r["pairs_matched"] > 0 and r["points"] > 100
    assert (r["frames_adjusted"] > 0) == frames
    assert r["scale_vs_vo"] == pytest.approx(1.0, abs=0.01)
    assert report["metrics"]["ate_rmse_m"] < 0.05
