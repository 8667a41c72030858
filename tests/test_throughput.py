"""What the frontend's throughput rests on (issue 17): work skipped where nothing reads it,
thread pools held to one thread and restored, one stereo LK call equal to two, and a run that
does not import what it does not use. No wall-clock assertions: the speed itself is measured
by benchmarks/vo_kitti.py against a reference workload in the same run."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from scene import CAMERA, stereo_frames, trajectory

from sequences.base import Frame
from vo_frontend.features import TrackerConfig, detect_bucketed, stereo_match
from vo_frontend.stereo import StereoVO, run_stereo_vo
from vo_frontend.threads import frontend_threads

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def frames() -> list[Frame]:
    pairs = stereo_frames(trajectory(12))
    return [Frame(i, 0.1 * i, left, right) for i, (left, right) in enumerate(pairs)]


def _run(frames: list[Frame], describe: bool):
    vo = StereoVO(CAMERA, describe=describe)
    for f in frames:
        vo.process(f)
    return vo.result()


def test_undescribed_keyframes_have_no_place_features_and_the_same_poses(frames) -> None:
    described = _run(frames, describe=True)
    plain = _run(frames, describe=False)
    assert len(plain.keyframes) == len(described.keyframes) >= 2
    for kf in plain.keyframes:
        assert kf.keypoints.shape == (0, 2)
        assert kf.descriptors.shape == (0, 32)
        assert kf.points_c.shape == (0, 3)
    assert all(len(kf.keypoints) > 50 for kf in described.keyframes)
    # Place features never feed back into tracking.
    np.testing.assert_array_equal(plain.frame_poses(), described.frame_poses())
    assert "describe" not in plain.profile


def test_profile_counts_every_stage_call(frames) -> None:
    res = run_stereo_vo(frames, CAMERA)
    n_kf = len(res.keyframes)
    prof = res.profile
    assert prof["track"]["calls"] == len(frames) - 1
    assert prof["pnp"]["calls"] == len(frames) - 1
    # The first keyframe's stereo runs too; the first keyframe has no window to adjust.
    assert prof["stereo"]["calls"] == n_kf
    assert prof["ba"]["calls"] == n_kf - 1
    for stage in prof.values():
        assert stage["cpu_s"] >= 0 and stage["wall_s"] >= 0
    assert set(res.timings_s) == set(prof)


def test_frontend_threads_limits_opencv_and_blas_and_restores_them() -> None:
    from threadpoolctl import threadpool_info

    before = cv2.getNumThreads()
    blas_before = [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]
    with frontend_threads():
        assert cv2.getNumThreads() == 1
        inside = [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]
        assert inside and all(n == 1 for n in inside)
    assert cv2.getNumThreads() == before
    assert [i["num_threads"] for i in threadpool_info()
            if i["user_api"] == "blas"] == blas_before


def test_frontend_threads_restores_opencv_after_an_exception() -> None:
    before = cv2.getNumThreads()
    with pytest.raises(RuntimeError), frontend_threads():
        raise RuntimeError("boom")
    assert cv2.getNumThreads() == before


def test_one_stereo_call_for_tracked_and_new_features_equals_two(frames) -> None:
    """`StereoVO._stereo_features` matches tracked features (with a disparity guess) and new
    ones (without) in one LK call; LK treats each point on its own, so the result is the
    same as two calls."""
    left, right = frames[3].left, frames[3].right
    cfg = TrackerConfig(cell_px=16)
    tracked = detect_bucketed(left, np.empty((0, 2), np.float32), 60, cfg)
    new = detect_bucketed(left, tracked, 200, cfg)
    guess = np.full(len(tracked), 12.0)
    u_t, ok_t = stereo_match(left, right, tracked, cfg, guess)
    u_n, ok_n = stereo_match(left, right, new, cfg)
    u, ok = stereo_match(left, right, np.concatenate([tracked, new]), cfg,
                         np.concatenate([guess, np.zeros(len(new))]))
    assert ok_t.sum() > 20 and ok_n.sum() > 50
    np.testing.assert_array_equal(ok, np.concatenate([ok_t, ok_n]))
    np.testing.assert_array_equal(u[ok], np.concatenate([u_t, u_n])[ok])


def test_regression_run_pipeline_does_not_import_scipy_stats_or_matplotlib() -> None:
    """Issue 17: `fabslam run` imported scipy.stats (through GPS fusion and PCM, ~0.5 s of
    CPU) and matplotlib (~0.3 s) before the first frame, whether it fused GPS or not."""
    code = ("import sys, fabslam.app.pipeline, fabslam.cli.run; "
            "print(sorted(m for m in ('scipy.stats', 'matplotlib') if m in sys.modules))")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env=env, check=True, cwd=ROOT)
    assert out.stdout.strip() == "[]"
