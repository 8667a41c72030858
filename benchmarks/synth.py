"""Synthetic town: rendering speed, realism and geometric exactness; prints one JSON object.

    .venv/bin/python benchmarks/synth.py [N_SAMPLE_FRAMES]   (default 60)

- Speed: stereo pairs (left, right and depth) rendered per second at the default size, with
  one thread and with two, over frames spread along both default sessions, and as a ratio to
  real time (10 Hz) measured in the same run. Also the rate of a whole small generation
  (rendering plus PNG writing), so disk cost shows.
- Realism: ORB features per left image (cv2.ORB_create(2000)), mean and minimum over the sample.
- Exactness: a Gaussian marker on a wall rendered from random poses: its centroid in the left
  image against the pinhole projection of its 3D centre (px), and its left-right offset against
  f * b / z (px); maximum over all poses. And, on the town itself, depth + poses predict where
  ORB corners of a frame land in the next one; pyramidal Lucas-Kanade from the prediction
  measures the residual: median and 95th percentile of its length (px; tracker noise on
  point-sampled edges, occlusion boundaries and movers included) and the length of its mean
  over the residuals below 1 px (a geometric bias would show there).
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from fabslam.core.geometry import relative, transform_points
from sequences.synthetic.generate import (
    Conditions,
    TownConfig,
    build_town,
    camera_of,
    generate_town,
    plan_sessions,
    render_stereo,
)
from sequences.synthetic.route import level_poses
from sequences.synthetic.textures import pack_atlas
from sequences.synthetic.town import SKY_ROWS, PlaneSet


def _render_all(town, jobs, camera, workers: int) -> tuple[float, list]:
    def one(job):
        plan, k = job
        rng = np.random.default_rng([k, plan.index])
        return render_stereo(town, plan.T_town_cam0[k], camera, plan.conditions,
                             t=float(plan.t[k]), rng=rng)

    t0 = time.perf_counter()
    if workers == 1:
        out = [one(j) for j in jobs]
    else:
        with ThreadPoolExecutor(workers) as pool:
            out = list(pool.map(one, jobs))
    return time.perf_counter() - t0, out


def _marker_check(town, camera, rng: np.random.Generator, n: int = 20) -> tuple[float, float]:
    res = 100.0
    rows, cols = np.mgrid[0:400, 0:600]
    worst_proj = worst_disp = 0.0
    for _ in range(n):
        s_m, h_m = rng.uniform(1.0, 5.0), rng.uniform(1.0, 3.0)
        d2 = (cols + 0.5 - s_m * res) ** 2 + (rows + 0.5 - (4.0 - h_m) * res) ** 2
        tex = (0.1 + 0.8 * np.exp(-d2 / (2 * 4.0**2))).astype(np.float32)
        wall_x = rng.uniform(6.0, 14.0)
        planes = PlaneSet(np.array([[wall_x, 3.0]]), np.array([[wall_x, -3.0]]), np.array([4.0]),
                          np.array([False]), np.array([0]), np.array([0.0]),
                          np.array([0], np.int8), np.array([0]))
        mtown = replace(town, planes=planes, atlas=pack_atlas([tex, np.ones((SKY_ROWS, 8),
                                                                             np.float32)]),
                        tex_size_m=np.array([[6.0, 4.0], [8.0, SKY_ROWS]]), sky_texture=1,
                        session_textures=(np.array([0]),))
        T = level_poses(np.array([[0.0, rng.uniform(-0.8, 0.8)]]),
                        np.radians([rng.uniform(-25.0, 25.0)]), 1.65)[0]
        left, right, _ = render_stereo(mtown, T, camera,
                                       Conditions(noise_sigma=0.0, blur_sigma=0.0, haze_m=1e9))
        p_cam = (np.linalg.inv(T) @ np.array([wall_x, 3.0 - s_m, h_m, 1.0]))[:3]
        u, v = camera.left.project(p_cam[None])[0]
        disp = camera.fb / p_cam[2]
        if not (u - disp > 10 and u < camera.left.width - 10 and 10 < v < camera.left.height - 10):
            continue
        ul, vl = _centroid(left, u, v)
        ur, _ = _centroid(right, u - disp, v)
        worst_proj = max(worst_proj, float(np.hypot(ul - u, vl - v)))
        worst_disp = max(worst_disp, abs((ul - ur) - disp))
    return worst_proj, worst_disp


def _centroid(img: np.ndarray, u: float, v: float, r: int = 8) -> tuple[float, float]:
    u0, v0 = int(round(u)), int(round(v))
    win = img[v0 - r : v0 + r + 1, u0 - r : u0 + r + 1].astype(float)
    w = np.clip(win - np.percentile(win, 20), 0, None)
    vv, uu = np.mgrid[-r : r + 1, -r : r + 1]
    return u0 + (w * uu).sum() / w.sum(), v0 + (w * vv).sum() / w.sum()


def _flow_check(camera, plan, k: int, a, b) -> np.ndarray:
    """LK residual vectors (px) of ORB corners of frame k predicted into frame k + 1.

    Tracks start at whole pixels, where the rendered depth is exact.
    """
    left_a, _, depth_a = a
    left_b = b[0]
    kps = cv2.ORB_create(500).detect(left_a, None)
    uv = np.round(np.array([kp.pt for kp in kps]))
    z = depth_a[np.round(uv[:, 1]).astype(int), np.round(uv[:, 0]).astype(int)]
    uv, z = uv[z > 0], z[z > 0]
    p = camera.left.backproject(uv, z)
    T_b_a = relative(plan.T_town_cam0[k + 1], plan.T_town_cam0[k])
    q = transform_points(T_b_a, p)
    pred = camera.left.project(q).astype(np.float32)
    found, ok, _ = cv2.calcOpticalFlowPyrLK(left_a, left_b, uv.astype(np.float32), pred.copy(),
                                            winSize=(11, 11), maxLevel=1,
                                            flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    good = ok[:, 0] == 1
    return found[good] - pred[good]


def main() -> dict:
    n_sample = int(sys.argv[1]) if len(sys.argv) > 1 else 60
    config = TownConfig()
    t0 = time.perf_counter()
    town = build_town(config)
    build_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    plans = plan_sessions(town)
    plan_s = time.perf_counter() - t0
    camera = camera_of(config)
    per = n_sample // len(plans)
    jobs = [(p, int(k)) for p in plans for k in np.linspace(0, len(p.t) - 2, per).astype(int)]
    _render_all(town, jobs[:2], camera, 1)
    t1, frames = _render_all(town, jobs, camera, 1)
    t2, _ = _render_all(town, jobs, camera, 2)
    orb = cv2.ORB_create(2000)
    n_orb = np.array([len(orb.detect(f[0], None)) for f in frames])
    resid = []
    for (plan, k), frame in zip(jobs[::6], frames[::6], strict=True):
        _, nxt = _render_all(town, [(plan, k + 1)], camera, 1)
        resid.append(_flow_check(camera, plan, k, frame, nxt[0]))
    resid = np.concatenate(resid)
    norm = np.linalg.norm(resid, axis=1)
    bias = np.linalg.norm(resid[norm < 1.0].mean(axis=0))
    proj_max, disp_max = _marker_check(town, camera, np.random.default_rng(0))
    small = replace(config, n_frames=25)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        generate_town(Path(tmp) / "town", small, workers=2)
        gen_s = time.perf_counter() - t0
    pairs_1 = len(jobs) / t1
    pairs_2 = len(jobs) / t2
    return {
        "size": [config.width, config.height],
        "sample_frames": len(jobs),
        "town_build_s": round(build_s, 2),
        "route_planning_s": round(plan_s, 2),
        "render_pairs_per_s_1_thread": round(pairs_1, 1),
        "render_pairs_per_s_2_threads": round(pairs_2, 1),
        "realtime_ratio_1_thread": round(pairs_1 / config.rate_hz, 2),
        "realtime_ratio_2_threads": round(pairs_2 / config.rate_hz, 2),
        "target_pairs_per_s": 20,
        "generate_2x25_frames_s_incl_build_and_png": round(gen_s, 2),
        "orb_features_mean": round(float(n_orb.mean()), 1),
        "orb_features_min": int(n_orb.min()),
        "marker_reprojection_max_px": round(proj_max, 4),
        "marker_disparity_max_err_px": round(disp_max, 4),
        "flow_check_median_px": round(float(np.median(norm)), 3),
        "flow_check_p95_px": round(float(np.percentile(norm, 95)), 3),
        "flow_check_bias_px": round(float(bias), 4),
        "flow_check_points": int(len(resid)),
    }


if __name__ == "__main__":
    print(json.dumps(main(), indent=2))
