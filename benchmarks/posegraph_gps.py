"""GPS parts of the pose-graph benchmarks (`benchmarks/posegraph.py --only gps|gps_sessions`
runs them; importable for the tests that reuse their problems):

3. gps: KITTI 00 keyframes (every 10th frame) with drifting odometry from the ground truth
   (about 1 % segment error), loops from ground-truth proximity plus 30 % wrong ones, the real
   GPS log with its unknown clock offset and frame, fused by `backend.gps.fusion.fuse_gps`; ATE
   of the result against the ground truth.
4. gps_sessions: the same keyframes in two halves (two sessions, no closure between them),
   both with the real GPS log: one map frame through GPS beside each half fused alone.
"""

from __future__ import annotations

import time

import numpy as np
from _common import data_dir

from backend.graph.optimize import OptimizeConfig, optimize
from backend.graph.posegraph import PoseGraph

DATA = data_dir()


def _drifting_odometry(T_gt: np.ndarray, rng: np.random.Generator
                       ) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Relative motions (K-1 of (4, 4)) of keyframe poses T_gt (K, 4, 4) with the drift of
    `kitti_gps_problem` (+0.5 % scale, 5e-5 rad/m yaw, 0.5 % / 1e-3 rad noise), and their
    (6, 6) information matrices."""
    from fabslam.core.geometry import consecutive_relative, make_pose, so3_exp

    rel = consecutive_relative(T_gt)
    dist = np.linalg.norm(rel[:, :3, 3], axis=1)
    sig_t = np.maximum(0.005 * dist, 0.01)
    sig_r = 1e-3
    noisy = []
    info_odo = []
    for k in range(len(T_gt) - 1):
        yaw = 5e-5 * dist[k]
        R_bias = so3_exp(np.array([0.0, yaw, 0.0]))
        dR = so3_exp(rng.normal(0.0, sig_r, 3))
        dt = rng.normal(0.0, sig_t[k], 3)
        noisy.append(make_pose(rel[k, :3, :3] @ R_bias @ dR, 1.005 * rel[k, :3, 3] + dt))
        info_odo.append(np.diag(np.r_[np.full(3, sig_r**-2), np.full(3, sig_t[k] ** -2)]))
    return noisy, info_odo


def _proximity_loops(T_gt: np.ndarray, rng: np.random.Generator
                     ) -> tuple[list[tuple[int, int]], list[np.ndarray], np.ndarray]:
    """True loops of keyframe poses T_gt (K, 4, 4): for every keyframe the nearest earlier one
    at least 30 keyframes back and within 5 m, with noise (0.1 m, 0.01 rad); returns the
    pairs, the measurements and the (6, 6) information they share."""
    from fabslam.core.geometry import inverse, make_pose, so3_exp

    n = len(T_gt)
    p = T_gt[:, :3, 3]
    loops_ij = []
    for j in range(30, n):
        d = np.linalg.norm(p[: j - 29] - p[j], axis=1)
        i = int(np.argmin(d))
        if d[i] < 5.0:
            loops_ij.append((i, j))
    sig_lt, sig_lr = 0.1, 0.01
    info_loop = np.diag(np.r_[np.full(3, sig_lr**-2), np.full(3, sig_lt**-2)])
    Z_loop = []
    for i, j in loops_ij:
        Z = inverse(T_gt[i]) @ T_gt[j]
        Z_loop.append(
            make_pose(
                Z[:3, :3] @ so3_exp(rng.normal(0, sig_lr, 3)), Z[:3, 3] + rng.normal(0, sig_lt, 3)
            )
        )
    return loops_ij, Z_loop, info_loop


KITTI_STEP = 10  # keyframe every 10 frames (about 1 s and 8 m on KITTI 00)


def kitti_gps_problem(rng: np.random.Generator, step: int = KITTI_STEP) -> dict | None:
    """KITTI 00 keyframes with drifting odometry, loops from ground-truth proximity plus 30 %
    wrong ones, and the real GPS log. Returns None when the data is missing.

    Odometry: each keyframe step is the true motion with a systematic scale error (+0.5 %),
    a systematic yaw error (5e-5 rad per metre, about the camera's vertical y axis) and
    random noise (0.5 % of the step length per axis, 1e-3 rad per axis), the random part
    stated as its information: about 1 % KITTI segment error. Loops: for every keyframe the
    nearest earlier one at least 30 keyframes back and within 5 m, true relative pose plus
    noise (0.1 m, 0.01 rad). Wrong loops: random keyframe pairs, relative pose uniform in
    +-5 m (x, z), +-0.5 m (y) and a yaw in +-pi, with the true loops' information.
    """
    from backend.gps.readers import load_gps
    from fabslam.core.geometry import chain, make_pose, so3_exp
    from fabslam.core.poses_io import read_kitti_poses, read_times

    root = DATA / "kitti"
    paths = [root / "poses_full" / "00.txt", root / "poses_full" / "00_times.txt"]
    paths.append(root / "gps" / "00_gps_enu.csv")
    if not all(p.is_file() for p in paths):
        return None
    T_gt_all = read_kitti_poses(paths[0])
    t_all = read_times(paths[1], expected_rows=len(T_gt_all))
    fixes = load_gps(paths[2]).fixes
    T_gt = T_gt_all[::step]
    t = t_all[::step]
    n = len(T_gt)
    noisy, info_odo = _drifting_odometry(T_gt, rng)
    T_odo = T_gt[0] @ chain(np.stack(noisy))
    loops_ij, Z_loop, info_loop = _proximity_loops(T_gt, rng)
    n_true = len(loops_ij)
    n_wrong = int(round(n_true * 0.3 / 0.7))
    wa = rng.integers(0, n, n_wrong)
    wb = (wa + rng.integers(1, n, n_wrong)) % n
    for a, b in zip(wa.tolist(), wb.tolist(), strict=True):
        loops_ij.append((a, b))
        tr = np.array([rng.uniform(-5, 5), rng.uniform(-0.5, 0.5), rng.uniform(-5, 5)])
        Z_loop.append(make_pose(so3_exp(np.array([0.0, rng.uniform(-np.pi, np.pi), 0.0])), tr))
    ia = np.array([i for i, _ in loops_ij], dtype=np.int64)
    ib = np.array([j for _, j in loops_ij], dtype=np.int64)
    m_odo = n - 1
    graph = PoseGraph(
        3,
        np.zeros(n),
        np.arange(n),
        T_odo,
        np.r_[np.full(m_odo, "odometry"), np.full(len(ia), "loop")],
        np.r_[np.arange(m_odo), ia],
        np.r_[np.arange(1, n), ib],
        np.concatenate([np.stack(noisy), np.stack(Z_loop)]),
        np.concatenate([np.stack(info_odo), np.tile(info_loop, (len(ia), 1, 1))]),
        np.arange(m_odo + len(ia)),
        t=t,
    )
    wrong_ids = np.arange(m_odo + n_true, m_odo + len(ia))
    return {
        "graph": graph,
        "T_gt": T_gt,
        "t": t,
        "fixes": fixes,
        "wrong_ids": wrong_ids,
        "T_gt_all": T_gt_all,
        "t_all": t_all,
    }


def gps() -> dict:
    """KITTI 00: odometry with drift, 30 % wrong loops, the real GPS: ATE after fusion."""
    from backend.evaluation.metrics import ate, kitti_segment_errors
    from backend.gps.align import align_gps
    from backend.gps.fusion import GpsFusionConfig, fuse_gps

    prob = kitti_gps_problem(np.random.default_rng(0))
    if prob is None:
        return {"skipped": f"KITTI 00 poses, times or GPS not found under {DATA / 'kitti'}"}
    graph, T_gt, wrong = prob["graph"], prob["T_gt"], prob["wrong_ids"]
    gt_vs_gps = align_gps(prob["t_all"], prob["T_gt_all"][:, :3, 3], prob["fixes"], mode="2d")
    seg = kitti_segment_errors(T_gt, graph.T_w_x, step=1)
    t0 = time.perf_counter()
    loops_only = optimize(graph, OptimizeConfig(robust="pcm", init="chordal"))
    t_loops = time.perf_counter() - t0
    res = fuse_gps(graph, prob["fixes"], GpsFusionConfig())
    rej = np.asarray(res.rejected_edge_ids, dtype=np.int64)
    ate_fused = ate(T_gt, res.graph.T_w_x).rmse
    return {
        "keyframes": graph.n_vertices,
        "loops": int(graph.kind_mask("loop").sum()),
        "wrong_loops": len(wrong),
        "gps_fixes": len(prob["fixes"]),
        "ground_truth_vs_gps": {"offset_s": gt_vs_gps.offset_s, "rmse_2d_m": gt_vs_gps.rmse_m},
        "odometry_kitti_t_err_pct": seg.t_err_pct,
        "ate_odometry_m": ate(T_gt, graph.T_w_x).rmse,
        "ate_loops_only_m": ate(T_gt, loops_only.graph.T_w_x).rmse,
        "loops_only_time_s": t_loops,
        "ate_fused_m": ate_fused,
        "fusion_time_s": res.time_s,
        "clock_shift_s": res.clock_shift_s,
        "offset_s": res.offset_s,
        "initial_alignment_offset_s": res.initial_alignment.offset_s,
        "gps_rmse_m": res.gps_rmse_m,
        "n_fixes_fused": res.n_fixes,
        "n_fixes_downweighted": res.n_downweighted,
        "wrong_rejected": int(np.isin(wrong, rej).sum()),
        "true_rejected": int((~np.isin(rej, wrong)).sum()),
        "T_enu_w": np.asarray(res.T_enu_w).tolist(),
        "target_met": bool(ate_fused <= 1.0),
    }


def _session_graph(T_gt: np.ndarray, t: np.ndarray, session: int, rng: np.random.Generator,
                   gauge: float) -> PoseGraph:
    """One session of KITTI keyframes in its own frame (its first pose the identity): drifting
    odometry, true proximity loops within it, a gauge prior of information `gauge`."""
    from fabslam.core.geometry import chain, inverse

    noisy, info_odo = _drifting_odometry(T_gt, rng)
    T_own = chain(np.stack(noisy))
    loops_ij, Z_loop, info_loop = _proximity_loops(T_gt, rng)
    n, m = len(T_gt), len(T_gt) - 1
    ia = np.array([i for i, _ in loops_ij], dtype=np.int64).reshape(-1)
    ib = np.array([j for _, j in loops_ij], dtype=np.int64).reshape(-1)
    T_a_b = [*noisy, *Z_loop, inverse(T_own[0]) @ T_own[0]]
    infos = [*info_odo, *([info_loop] * len(ia)), np.eye(6) * gauge]
    return PoseGraph(
        3, np.full(n, session), np.arange(n), T_own,
        np.r_[np.full(m, "odometry"), np.full(len(ia), "loop"), ["prior"]],
        np.r_[np.arange(m), ia, [0]], np.r_[np.arange(1, n), ib, [0]],
        np.stack(T_a_b), np.stack(infos), np.arange(m + len(ia) + 1), t=t,
    )


def gps_sessions(step: int = KITTI_STEP) -> dict:
    """KITTI 00 split in two halves as two sessions (no images in the shared data: keyframe
    odometry from the ground truth with drift, as `gps()`), no closure between them, the
    real GPS log for both: one map frame through GPS (`backend.gps.sessions.
    fuse_sessions_gps`) beside each half fused alone and put in ENU by its own T_enu_w (what
    a user would do with two `fabslam run --gps`); joint ATE of both halves in one frame."""
    from backend.evaluation.metrics import ate
    from backend.gps.fusion import GpsFusionConfig, fuse_gps
    from backend.gps.readers import load_gps
    from backend.gps.sessions import covering_offsets, fuse_sessions_gps
    from backend.graph.posegraph import GpsFactors
    from fabslam.core.geometry import transform_points
    from fabslam.core.poses_io import read_kitti_poses, read_times

    root = DATA / "kitti"
    paths = [root / "poses_full" / "00.txt", root / "poses_full" / "00_times.txt",
             root / "gps" / "00_gps_enu.csv"]
    if not all(p.is_file() for p in paths):
        return {"skipped": f"KITTI 00 poses, times or GPS not found under {DATA / 'kitti'}"}
    rng = np.random.default_rng(1)
    T_gt_all = read_kitti_poses(paths[0])
    t_all = read_times(paths[1], expected_rows=len(T_gt_all))
    fixes = load_gps(paths[2]).fixes
    T_gt, t = T_gt_all[::step], t_all[::step]
    half = len(T_gt) // 2
    parts = [slice(0, half), slice(half, len(T_gt))]
    # Gauge priors as a map holds them: tight (1e6) on each part's first keyframe, the weak
    # one (1.0) for a part placed by GPS (fabslam.app.pipeline's GAUGE / WEAK_GAUGE).
    graphs = [_session_graph(T_gt[p], t[p], s, rng, 1e6) for s, p in enumerate(parts)]
    t0 = time.perf_counter()
    # Each half starts inside the one log: the clock is searched over every shift at which
    # the log covers the half (covering_offsets), not only +-2 s around starting together.
    alone = [fuse_gps(g, fixes, GpsFusionConfig(robust="pcm", init="file"),
                      offsets=covering_offsets(g.t, g.T_w_x[:, :3, 3], fixes))
             for g in graphs]
    t_alone = time.perf_counter() - t0
    enu_alone = np.concatenate([transform_points(r.T_enu_w, r.graph.T_w_x[:, :3, 3])
                                for r in alone])
    # Ours: each half's closures judged alone (as a map judges them before GPS), its clock
    # from its own fusion, then both halves in one graph with one T_enu_w.
    t0 = time.perf_counter()
    judged = [optimize(g, OptimizeConfig(robust="pcm", init="file")).graph for g in graphs]
    union = judged[0]
    shift = union.next_edge_id()
    b = judged[1]
    union = union.add_vertices(list(zip(b.sessions.tolist(), b.indices.tolist(), strict=True)),
                               b.T_w_x, t=b.t).add_edges(
        [e.__class__(e.kind, e.a, e.b, e.T_a_b, e.information, e.id + shift)
         for e in b.edges()])
    per = {s: GpsFactors(fixes.t, fixes.p_gps, np.ones(len(fixes)), r.clock_shift_s)
           for s, r in enumerate(alone)}
    fused = fuse_sessions_gps(union, per, np.eye(6))
    t_ours = time.perf_counter() - t0 + t_alone
    enu_ours = transform_points(fused.T_enu_w, fused.graph.T_w_x[:, :3, 3])
    ref = T_gt[:, :3, 3]
    ate_ours = ate(ref, enu_ours).rmse
    ate_alone = ate(ref, enu_alone).rmse
    return {
        "sessions": [int(p.stop - p.start) for p in parts],
        "gps_fixes": len(fixes),
        "inter_session_closures": 0,
        "clock_shift_s": [r.clock_shift_s for r in alone],
        "joined_by_gps": list(fused.joined_by_gps),
        "ate_fused_m": ate_ours,
        "ate_fused_per_session_m": [ate(ref[p], enu_ours[p]).rmse for p in parts],
        "gps_rmse_m": fused.rmse_m,
        "baseline_each_alone_in_enu_ate_m": ate_alone,
        "time_s": t_ours,
        "baseline_time_s": t_alone,
        "target": "<= 1.0 m",
        "target_met": bool(ate_ours <= 1.0),
    }
