"""Pose-graph benchmarks: optimum and speed on the standard g2o files, wrong loop closures,
GPS fusion on KITTI 00. Prints ONE JSON object.

1. standard: each file in $FABSLAM_DATA/posegraphs through the whole `fabslam optimize`
   (cli.main in-process: read, initialise, LM, write) against gtsam directly (gtsam.readG2o,
   the same gauge prior, the same gtsam initialiser, LM with default parameters), alternated
   in one run; the ratio of the medians is reported. Known optima: manhattanOlson3500 chi2
   146.1, parking-garage 2x error 1.268; the others are checked against gtsam's own LM result
   from the same start.
2. outliers: the families of OUTLIER_FAMILIES (g2o graphs cut to 2,500 poses, a generated
   torus) plus random or clustered (groups of 5 consistent) wrong closures
   (`backend.graph.outliers`) making 50 % and 80 % of all loops wrong, one case per
   `--seeds` seed; `--robust pcm` with default options beside gtsam GNC and max-clique PCM;
   RMSE of the positions against the outlier-free optimum, CPU seconds.
3. gps: KITTI 00 keyframes (every 10th frame) with drifting odometry from the ground truth
   (about 1 % segment error), loops from ground-truth proximity plus 30 % wrong ones, the real
   GPS log with its unknown clock offset and frame, fused by `backend.gps.fusion.fuse_gps`; ATE
   of the result against the ground truth.

Usage: .venv/bin/python benchmarks/posegraph.py [--repeats N] [--only PART] [--seeds S ...]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import gtsam
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from backend.graph.g2o import read_g2o  # noqa: E402
from backend.graph.optimize import OptimizeConfig, optimize  # noqa: E402
from backend.graph.posegraph import PoseGraph  # noqa: E402
from fabslam.cli import main as cli  # noqa: E402

DATA = Path(os.environ.get("FABSLAM_DATA", REPO.parent / "shared" / "data"))
FILES = {
    "manhattanOlson3500": False,
    "intel": False,
    "MIT": False,
    "CSAIL": False,
    "kitti_00": False,
    "parking-garage": True,
    "sphere2500": True,
}
KNOWN_CHI2 = {"manhattanOlson3500": 146.1, "parking-garage": 1.268}  # published chi2 optima


def _gtsam_direct(path: Path, out: Path, is3d: bool, init: str) -> tuple[float, float, int]:
    """gtsam alone: readG2o, gauge prior on vertex 0, initialiser, LM, writeG2o. Returns time,
    error, iterations.

    Written as lean as gtsam allows: lago gets readG2o's own graph when its noise models are
    diagonal (gtsam's "smart" models are, for a diagonal information matrix) and otherwise a
    copy with each factor's diagonal sigmas, the one conversion lago requires."""
    t0 = time.perf_counter()
    fg, values = gtsam.readG2o(str(path), is3d)
    first = min(values.keys())
    if is3d:
        fg.add(
            gtsam.PriorFactorPose3(
                first, values.atPose3(first), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)
            )
        )
    else:
        fg.add(
            gtsam.PriorFactorPose2(
                first, values.atPose2(first), gtsam.noiseModel.Isotropic.Sigma(3, 1e-6)
            )
        )
    if init == "chordal":
        if is3d:
            values = gtsam.InitializePose3.initialize(fg)
        else:
            try:
                values = gtsam.lago.initialize(fg)
            except ValueError:  # a non-diagonal noise model
                diag = gtsam.NonlinearFactorGraph()
                for i in range(fg.size()):
                    f = fg.at(i)
                    sig = gtsam.noiseModel.Diagonal.Sigmas(f.noiseModel().sigmas())
                    if isinstance(f, gtsam.BetweenFactorPose2):
                        k = f.keys()
                        diag.add(gtsam.BetweenFactorPose2(k[0], k[1], f.measured(), sig))
                    else:
                        diag.add(gtsam.PriorFactorPose2(f.keys()[0], f.prior(), sig))
                values = gtsam.lago.initialize(diag)
    opt = gtsam.LevenbergMarquardtOptimizer(fg, values, gtsam.LevenbergMarquardtParams())
    result = opt.optimize()
    gtsam.writeG2o(fg, result, str(out))
    return time.perf_counter() - t0, fg.error(result), opt.iterations()


def _fabslam(path: Path, out: Path, init: str) -> tuple[float, dict]:
    buf = io.StringIO()
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(buf):
        code = cli.main(["-q", "optimize", str(path), "--out", str(out), "--init", init])
    dt = time.perf_counter() - t0
    if code != 0:
        raise RuntimeError(f"fabslam optimize {path} exited {code}")
    return dt, json.loads(buf.getvalue())


# Which bare-gtsam run each of our starts is timed against: gtsam has no odometry start and
# no automatic choice; "auto" is compared with gtsam's chordal start (the one that reaches the
# optimum on every file, what a user who knows gtsam would pick), "odometry" with the file
# start (the same work: LM from poses given in Python).
BASELINE_OF = {"auto": "chordal", "chordal": "chordal", "file": "file", "odometry": "file"}
# Final errors within this relative distance count as the same optimum (LM stops at a
# relative decrease of 1e-5 per iteration, so two runs to one optimum agree to about that).
SAME_OPTIMUM_RTOL = 1e-4
# The start `optimize` picks may end at most this much above the best start's final error.
START_TOL = 0.005
TIME_TARGET = 1.1


def standard(repeats: int, names: list[str] | None = None) -> dict:
    out: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for name, is3d in FILES.items():
            if names and name not in names:
                continue
            path = DATA / "posegraphs" / f"{name}.g2o"
            if not path.is_file():
                out[name] = {"skipped": f"{path} not found"}
                continue
            ours: dict[str, list[float]] = {k: [] for k in BASELINE_OF}
            base: dict[str, list[float]] = {"file": [], "chordal": []}
            reps: dict[str, dict] = {}
            berr: dict[str, tuple[float, int]] = {}
            # Alternated in one loop so that both see the same load on the shared machine.
            for _ in range(repeats):
                for init in ("file", "chordal"):
                    bt, e, its = _gtsam_direct(path, tmp / "gtsam.g2o", is3d, init)
                    base[init].append(bt)
                    berr[init] = (e, its)
                for init in BASELINE_OF:
                    dt, rep = _fabslam(path, tmp / "out.g2o", init)
                    ours[init].append(dt)
                    reps[init] = rep
            reread = read_g2o(tmp / "out.g2o")
            entry: dict[str, object] = {
                "n_vertices": reread.n_vertices,
                "gtsam": {
                    init: {
                        "final_gtsam_error": berr[init][0],
                        "iterations": berr[init][1],
                        "time_s": statistics.median(base[init]),
                    }
                    for init in base
                },
            }
            for init, rep in reps.items():
                ref = BASELINE_OF[init]
                ratio = statistics.median(ours[init]) / statistics.median(base[ref])
                entry[init] = {
                    "init_used": rep["init_used"],
                    "init_errors": rep["init_errors"],
                    "final_gtsam_error": rep["final_gtsam_error"],
                    "iterations": rep["iterations"],
                    "time_s": statistics.median(ours[init]),
                    "time_ratio": ratio,
                    "time_ratio_vs": f"gtsam {ref}",
                    "time_target_met": ratio <= TIME_TARGET,
                }
            best = min(reps[k]["final_gtsam_error"] for k in ("file", "odometry", "chordal"))
            known = KNOWN_CHI2.get(name)
            # The optimum: the lowest cost any run reached (gtsam's or ours, any start) or the
            # published one. MIT's chordal and file starts both stop at 385.12 while a lower
            # minimum (20.60) exists, so "gtsam's result" is not the optimum per se.
            finals = [r["final_gtsam_error"] for r in reps.values()]
            finals += [berr[k][0] for k in berr]
            optimum = min(finals + ([0.5 * known] if known is not None else []))
            a = reps["auto"]["final_gtsam_error"]
            entry["optimum_gtsam_error"] = optimum
            # Published optima are printed to 4 digits: 0.05 of slack on top for those.
            slack = SAME_OPTIMUM_RTOL * max(optimum, 1.0) + (0.05 if known is not None else 0.0)
            entry["auto_optimum_reached"] = bool(abs(a - optimum) <= slack)
            entry["auto_vs_best_start"] = a / best - 1.0 if best > 0 else 0.0
            entry["auto_start_target_met"] = bool(a <= best * (1.0 + START_TOL))
            out[name] = entry
    ratios = [e[k]["time_ratio"] for e in out.values() if "auto" in e for k in BASELINE_OF]
    out["time_ratio_max"] = max(ratios, default=float("nan"))
    return out


# Wrong-closure families (issue 13): 2-D and 3-D benchmark graphs cut to at most 2,500
# poses, plus a generated torus; 50 % and 80 % wrong, random and clustered.
OUTLIER_FAMILIES = {
    "manhattanOlson3500": "g2o",
    "intel": "g2o",
    "kitti_00": "g2o",
    "sphere2500": "g2o",
    "torus": "generated",
}
OUTLIER_POSES = 2500
OUTLIER_TARGETS = {"wrong_kept": 0, "true_lost_frac": 0.01, "rmse_m": 0.05, "time_s": 5.0}


def _torus() -> PoseGraph:
    """The generated torus (`backend.graph.outliers.torus_graph`, seed 0): 12 rings of 30
    poses, odometry along the spiral, a loop to the pose one turn of the tube later, sigmas
    0.05 rad / 0.05 m."""
    from backend.graph.outliers import torus_graph

    return torus_graph(np.random.default_rng(0))[0]


def _gnc_baseline(graph: PoseGraph, threshold_chi2: float) -> tuple[np.ndarray, np.ndarray]:
    """gtsam.GncLMOptimizer with TLS as a user would run it: all edges, odometry and gauge as
    known inliers, from odometry chaining, inlier threshold the same chi2 as ours (gtsam
    compares 0.5 chi2). Returns the poses and the rejected loop ids."""
    from backend.graph.gtsam_convert import build_factor_graph, build_values, extract_poses
    from backend.graph.posegraph import odometry_poses

    fg, index = build_factor_graph(graph)
    values = build_values(graph, odometry_poses(graph))
    params = gtsam.GncLMParams(gtsam.LevenbergMarquardtParams())
    params.setLossType(gtsam.GncLossType.TLS)
    rows = index.edge_rows
    loop_f = [i for i, r in enumerate(rows.tolist()) if r >= 0 and graph.edge_kind[r] == "loop"]
    params.setKnownInliers(sorted(set(range(fg.size())) - set(loop_f)))
    gnc = gtsam.GncLMOptimizer(fg, values, params)
    gnc.setInlierCostThresholds(0.5 * threshold_chi2)
    est = gnc.optimize()
    w = np.asarray(gnc.getWeights())
    off = np.asarray([rows[i] for i in loop_f if w[i] < 0.5], dtype=np.int64)
    return extract_poses(graph, est), graph.edge_id[off]


def _clique_baseline(graph: PoseGraph) -> tuple[np.ndarray, np.ndarray]:
    """Maximum-clique PCM (`backend.graph.pcm.pcm_max_clique`), then LM on what it keeps."""
    from backend.graph.pcm import pcm_max_clique

    keep, _ = pcm_max_clique(graph)
    res = optimize(graph.select_edges(keep), OptimizeConfig(init="odometry"))
    return res.graph.T_w_x, graph.edge_id[~keep]


def _score(
    wrong: np.ndarray,
    rejected: np.ndarray,
    n_true: int,
    T: np.ndarray,
    T_ref: np.ndarray,
    dt: float,
) -> dict:
    err = T[:, :3, 3] - T_ref[:, :3, 3]
    true_lost = int((~np.isin(rejected, wrong)).sum())
    out = {
        "wrong_kept": int((~np.isin(wrong, rejected)).sum()),
        "true_lost": true_lost,
        "true_lost_frac": true_lost / max(n_true, 1),
        "rmse_m": float(np.sqrt(np.mean(np.sum(err**2, axis=1)))),
        "time_s": dt,
    }
    t = OUTLIER_TARGETS
    out["target_met"] = bool(
        out["wrong_kept"] <= t["wrong_kept"]
        and out["true_lost_frac"] <= t["true_lost_frac"]
        and out["rmse_m"] <= t["rmse_m"]
        and dt <= t["time_s"]
    )
    return out


def outliers(
    seeds: tuple[int, ...] = (0,), baselines: bool = True, families: list[str] | None = None
) -> dict:
    """Wrong closures on every family: ours (`--robust pcm`), gtsam GNC, max-clique PCM; one
    case per seed (keys suffixed `_seedN` beyond the first seed). Times are CPU seconds of
    this process (`time.process_time`), which the other work on a shared machine does not
    inflate as it does wall time."""
    from backend.graph.optimize import loop_threshold
    from backend.graph.outliers import add_wrong_loops, first_vertices

    out: dict[str, object] = {}
    all_met = True
    for fam, src in OUTLIER_FAMILIES.items():
        if families and fam not in families:
            continue
        if src == "generated":
            graph = _torus()
        else:
            path = DATA / "posegraphs" / f"{fam}.g2o"
            if not path.is_file():
                out[fam] = {"skipped": f"{path} not found"}
                continue
            graph = first_vertices(read_g2o(path), OUTLIER_POSES)
        ref = optimize(graph)
        n_true = int(graph.kind_mask("loop").sum())
        fam_out: dict[str, object] = {"poses": graph.n_vertices, "true_loops": n_true}
        for kind, fraction, seed in (
            (k, f, s) for k in ("random", "clustered") for f in (0.5, 0.8) for s in seeds
        ):
            rng = np.random.default_rng(seed)
            bad, wrong = add_wrong_loops(graph, fraction, kind, rng, T_ref=ref.graph.T_w_x)
            case: dict[str, object] = {"n_wrong": len(wrong)}
            t0 = time.process_time()
            res = optimize(bad, OptimizeConfig(robust="pcm"))
            dt = time.process_time() - t0
            rej = np.asarray(res.rejected_edge_ids, dtype=np.int64)
            case["ours"] = _score(wrong, rej, n_true, res.graph.T_w_x, ref.graph.T_w_x, dt)
            all_met &= case["ours"]["target_met"]
            runs = {
                "gtsam_gnc": lambda g=bad: _gnc_baseline(g, loop_threshold(g, 0.999)),
                "max_clique_pcm": lambda g=bad: _clique_baseline(g),
            }
            for name, fn in runs.items() if baselines else ():
                t0 = time.process_time()
                try:
                    T, rj = fn()
                except Exception as exc:  # noqa: BLE001 - a baseline's failure is a result
                    case[name] = {"failed": f"{type(exc).__name__}: {exc}"}
                    continue
                dt = time.process_time() - t0
                case[name] = _score(wrong, rj, n_true, T, ref.graph.T_w_x, dt)
            key = f"{kind}_{int(fraction * 100)}pct" + (f"_seed{seed}" if seed != seeds[0] else "")
            fam_out[key] = case
            print(fam, kind, fraction, json.dumps(case, default=float), file=sys.stderr)
        out[fam] = fam_out
    out["targets"] = OUTLIER_TARGETS
    out["target_met_all"] = all_met
    return out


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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--only", choices=("standard", "outliers", "gps", "gps_sessions"),
                        action="append")
    parser.add_argument("--graphs", nargs="*", help="standard: only these files")
    parser.add_argument("--families", nargs="*", help="outliers: only these families")
    parser.add_argument("--no-baselines", action="store_true", help="outliers: ours only")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0],
                        help="outliers: seeds of the wrong closures (default 0)")
    args = parser.parse_args()
    parts = args.only or ["standard", "outliers", "gps", "gps_sessions"]
    result = {}
    if "standard" in parts:
        result["standard"] = standard(args.repeats, args.graphs)
    if "outliers" in parts:
        result["outliers"] = outliers(
            tuple(args.seeds), baselines=not args.no_baselines, families=args.families
        )
    if "gps" in parts:
        result["gps"] = gps()
    if "gps_sessions" in parts:
        result["gps_sessions"] = gps_sessions()
    print(json.dumps(result, indent=2, default=float))


if __name__ == "__main__":
    main()
