"""Pose-graph benchmarks: optimum and speed on the standard g2o files, wrong loop closures,
GPS fusion on KITTI 00. Prints ONE JSON object.

1. standard: each file in $FABSLAM_DATA/posegraphs through the whole `fabslam optimize`
   (cli.main in-process: read, initialise, LM, write) against gtsam directly (gtsam.readG2o,
   the same gauge prior, the same start: gtsam's initialiser, the file poses, or the odometry
   chained in Python as a gtsam user would; LM with default parameters), alternated
   in one run, in CPU seconds of the process (`--clock wall`: wall seconds); the ratio of
   the medians is reported (where our automatic start takes the
   Cauchy restart, MIT, against gtsam on that path, `_gtsam_restart`). Known optima:
   manhattanOlson3500 chi2 146.1, parking-garage 2x error 1.268; the others are checked
   against gtsam's own LM result from the same start.
2. outliers: the families of OUTLIER_FAMILIES (g2o graphs cut to 2,500 poses, a generated
   torus) plus random or clustered (groups of 5 consistent) wrong closures
   (`backend.graph.outliers`) making 50 % and 80 % of all loops wrong, one case per
   `--seeds` seed; `--robust pcm` with default options beside gtsam GNC and max-clique PCM;
   RMSE of the positions against the outlier-free optimum, CPU seconds. A generated loop
   within the 0.99 quantile of chi2(d) of the true relative pose (own information) is
   "consistent by chance" and counted apart (`consistent_kept`; `wrong_kept_raw` counts
   every generated loop kept); each kept one is described (`kept_wrong_detail`: chi2 at the
   optimum, offset error, the RMSE it causes alone); cases of seeds outside DESIGN_SEEDS
   are marked `held_out`.
3. gps, 4. gps_sessions: GPS fusion on KITTI 00, in one session and in two
   (`benchmarks/posegraph_gps.py`, where they are described).

Cohesion (over 550 lines, one piece): issue 13's targets side by side, sharing the data
set-up, the clock and the gtsam baselines; the GPS parts live in `posegraph_gps.py`.

Usage: .venv/bin/python benchmarks/posegraph.py [--repeats N] [--only PART] [--seeds S ...]
       [--graphs NAME ...] [--clock cpu|wall]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import gtsam
import numpy as np
from _common import data_dir
from posegraph_gps import gps, gps_sessions

from backend.graph.g2o import read_g2o
from backend.graph.optimize import OptimizeConfig, optimize
from backend.graph.posegraph import PoseGraph
from fabslam.cli import main as cli

DATA = data_dir()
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
    """gtsam alone: readG2o, gauge prior on vertex 0, the start (`init`: "file", "chordal" =
    gtsam's initialiser, "odometry" = `_gtsam_odometry`), LM, writeG2o. Returns time, error,
    iterations.

    Written as lean as gtsam allows: lago gets readG2o's own graph when its noise models are
    diagonal (gtsam's "smart" models are, for a diagonal information matrix) and otherwise a
    copy with each factor's diagonal sigmas, the one conversion lago requires."""
    t0 = CLOCK[0]()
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
    elif init == "odometry":
        values = _gtsam_odometry(fg, values, first, is3d)
    opt = gtsam.LevenbergMarquardtOptimizer(fg, values, gtsam.LevenbergMarquardtParams())
    result = opt.optimize()
    gtsam.writeG2o(fg, result, str(out))
    return CLOCK[0]() - t0, fg.error(result), opt.iterations()


def _gtsam_odometry(
    fg: gtsam.NonlinearFactorGraph, values: gtsam.Values, first: int, is3d: bool
) -> gtsam.Values:
    """The odometry start as a gtsam user writes it (gtsam has no call for it): from the
    first pose, each vertex composed from its predecessor by the edge between consecutive
    ids, in file order; a vertex no such edge reaches keeps its file pose."""
    at = values.atPose3 if is3d else values.atPose2
    odo = gtsam.Values()
    odo.insert(first, at(first))
    get = odo.atPose3 if is3d else odo.atPose2
    for i in range(fg.size()):
        f = fg.at(i)
        k = f.keys()
        if len(k) == 2 and k[1] == k[0] + 1 and odo.exists(k[0]) and not odo.exists(k[1]):
            odo.insert(k[1], get(k[0]).compose(f.measured()))
    for k in values.keys():  # noqa: SIM118 - gtsam.Values is no mapping
        if not odo.exists(k):
            odo.insert(k, at(k))
    return odo


def _gtsam_restart(path: Path, out: Path, is3d: bool) -> tuple[float, float, int]:
    """gtsam alone on the path `optimize`'s Cauchy restart takes (MIT: the optimum 20.60 that
    the chordal and file starts miss): readG2o, the gauge prior on vertex 0, LM with a
    Cauchy kernel (CAUCHY_K) on the loops (edges between non-consecutive ids) from the file
    poses (the odometry chaining of the files where the restart is taken: MIT's file and
    odometry costs agree to 1e-6), then plain LM from there, writeG2o. What a gtsam user who
    knows which start the graph needs would run; the baseline of "auto" when our automatic
    start took the restart. Returns time, error, iterations of the plain LM."""
    from backend.graph.optimize import CAUCHY_K

    t0 = CLOCK[0]()
    fg, values = gtsam.readG2o(str(path), is3d)
    first = min(values.keys())
    if is3d:
        gauge = gtsam.PriorFactorPose3(
            first, values.atPose3(first), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)
        )
    else:
        gauge = gtsam.PriorFactorPose2(
            first, values.atPose2(first), gtsam.noiseModel.Isotropic.Sigma(3, 1e-6)
        )
    cauchy = gtsam.noiseModel.mEstimator.Cauchy.Create(CAUCHY_K)
    robust = gtsam.NonlinearFactorGraph()
    for i in range(fg.size()):
        f = fg.at(i)
        a, b = f.keys()
        if abs(a - b) == 1:
            robust.add(f)
        else:
            model = gtsam.noiseModel.Robust.Create(cauchy, f.noiseModel())
            robust.add(type(f)(a, b, f.measured(), model))
    fg.add(gauge)
    robust.add(gauge)
    params = gtsam.LevenbergMarquardtParams()
    start = gtsam.LevenbergMarquardtOptimizer(robust, values, params).optimize()
    opt = gtsam.LevenbergMarquardtOptimizer(fg, start, params)
    result = opt.optimize()
    gtsam.writeG2o(fg, result, str(out))
    return CLOCK[0]() - t0, fg.error(result), opt.iterations()


def _fabslam(path: Path, out: Path, init: str) -> tuple[float, dict]:
    buf = io.StringIO()
    t0 = CLOCK[0]()
    with contextlib.redirect_stdout(buf):
        code = cli.main(["-q", "optimize", str(path), "--out", str(out), "--init", init])
    dt = CLOCK[0]() - t0
    if code != 0:
        raise RuntimeError(f"fabslam optimize {path} exited {code}")
    return dt, json.loads(buf.getvalue())


# Which bare-gtsam run each of our starts is timed against: gtsam has no automatic choice;
# "auto" is compared with gtsam's chordal start (what a user who knows gtsam would pick), or,
# on a graph where our automatic start took the Cauchy restart because the chordal optimum
# failed the chi2 test (MIT), with `_gtsam_restart` (the run that reaches the optimum there;
# the ratio against the chordal start is reported beside it); "odometry" with gtsam from the
# odometry chained in Python (`_gtsam_odometry`: gtsam has no call for it), the same start,
# so the same LM iterations (from the file start LM needs one iteration fewer on intel: that
# ratio is reported beside it, `time_ratio_vs_gtsam_file`).
BASELINE_OF = {"auto": "chordal", "chordal": "chordal", "file": "file", "odometry": "odometry"}
# The baseline each start was timed against before the same-start odometry run, reported too.
ALSO_VS = {"odometry": "file"}
# Final errors within this relative distance count as the same optimum (LM stops at a
# relative decrease of 1e-5 per iteration, so two runs to one optimum agree to about that).
SAME_OPTIMUM_RTOL = 1e-4
# The start `optimize` picks may end at most this much above the best start's final error.
START_TOL = 0.005
TIME_TARGET = 1.1
# The clock of the speed comparison (`--clock`): CPU seconds of this process by default (all
# its threads, gtsam's included), which the other work on a shared machine inflates far less
# than wall time (at load 20 on 2 cores wall-time ratios of one case wandered 0.7-1.8).
CLOCKS = {"cpu": time.process_time, "wall": time.perf_counter}
CLOCK = [time.process_time]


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
            base: dict[str, list[float]] = {"file": [], "chordal": [], "odometry": []}
            reps: dict[str, dict] = {}
            berr: dict[str, tuple[float, int]] = {}
            # One untimed run first: it says whether the automatic start takes the restart
            # (then bare gtsam is also timed on that path) and warms the caches of both.
            _gtsam_direct(path, tmp / "gtsam.g2o", is3d, "chordal")
            restart = "restart" in _fabslam(path, tmp / "out.g2o", "auto")[1]["init_used"]
            if restart:
                base["restart"] = []
            # Alternated in one loop so that both see the same load on the shared machine.
            for _ in range(repeats):
                for init in ("file", "chordal", "odometry"):
                    bt, e, its = _gtsam_direct(path, tmp / "gtsam.g2o", is3d, init)
                    base[init].append(bt)
                    berr[init] = (e, its)
                if restart:
                    bt, e, its = _gtsam_restart(path, tmp / "gtsam.g2o", is3d)
                    base["restart"].append(bt)
                    berr["restart"] = (e, its)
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
                ref = "restart" if init == "auto" and restart else BASELINE_OF[init]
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
                if ref != BASELINE_OF[init]:
                    entry[init]["time_ratio_vs_gtsam_chordal"] = statistics.median(
                        ours[init]
                    ) / statistics.median(base[BASELINE_OF[init]])
                if init in ALSO_VS:
                    entry[init][f"time_ratio_vs_gtsam_{ALSO_VS[init]}"] = statistics.median(
                        ours[init]
                    ) / statistics.median(base[ALSO_VS[init]])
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
    out["clock"] = next(k for k, v in CLOCKS.items() if v is CLOCK[0])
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
    consistent: np.ndarray | None = None,
) -> dict:
    """Scores of one run. `consistent`: the generated loops consistent by chance with the
    outlier-free optimum (`_consistent_wrong`); kept, they count as `consistent_kept`, not as
    `wrong_kept`, and rejected, not as true loops lost. `wrong_kept_raw` is every generated
    loop kept (the two together). The RMSE is against the outlier-free optimum all the same
    (what a kept loop moves shows there)."""
    consistent = np.zeros(0, dtype=np.int64) if consistent is None else consistent
    err = T[:, :3, 3] - T_ref[:, :3, 3]
    true_lost = int((~np.isin(rejected, wrong)).sum())
    really = wrong[~np.isin(wrong, consistent)]
    out = {
        "wrong_kept": int((~np.isin(really, rejected)).sum()),
        "consistent_kept": int((~np.isin(consistent, rejected)).sum()),
        "wrong_kept_raw": int((~np.isin(wrong, rejected)).sum()),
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


# A generated loop is "consistent by chance" when its Mahalanobis distance to the true
# relative pose (its residual chi2 with its own information at the outlier-free optimum) is
# within the 0.99 quantile of chi2(d): a measurement that its own stated noise explains, as
# one true loop in a hundred would be farther. pcm15 used the family-wise level of the
# residual test (chi2 31.6 for intel's 1,570 loops at 50 %) instead; that called intel 50 %
# random seed 1's 1596-182 (chi2 21.2, 13 deg off, 0.20 m of RMSE) consistent.
CONSISTENT_QUANTILE = 0.99
# Kept generated loops described one by one (`_kept_wrong_detail`; one LM each).
MAX_DETAILED = 10


def _consistent_wrong(bad: PoseGraph, wrong: np.ndarray, T_ref: np.ndarray) -> np.ndarray:
    """The generated "wrong" loops that are consistent by chance with the outlier-free
    optimum `T_ref` (CONSISTENT_QUANTILE). A random offset within +-5 m and any angle
    between two poses a few metres apart sometimes lands within the loop's own noise of the
    true relative pose; no test can call such a loop wrong. Counted apart
    (`consistent_kept`), beside the raw count (`wrong_kept_raw`), never hidden."""
    from backend.graph.chi2 import chi2_ppf
    from backend.graph.optimize import loop_chi2
    from backend.graph.posegraph import tangent_dim

    rows = np.flatnonzero(np.isin(bad.edge_id, wrong))
    c2 = loop_chi2(bad, T_ref)[rows]
    return bad.edge_id[rows[c2 <= chi2_ppf(CONSISTENT_QUANTILE, tangent_dim(bad.dim))]]


def _kept_wrong_detail(
    graph: PoseGraph, bad: PoseGraph, kept: np.ndarray, T_ref: np.ndarray
) -> list[dict]:
    """What each kept generated loop (ids `kept`, at most MAX_DETAILED) is and does: its
    residual chi2 at the outlier-free optimum `T_ref` (its Mahalanobis distance to the true
    relative pose, own information), how far its measurement is from the true relative pose
    (m, deg), how far apart its poses truly are, and the RMSE (m, positions against
    `T_ref`) of the outlier-free graph with this loop alone added (LM from `T_ref`)."""
    from backend.graph.chi2 import chi2_ppf
    from backend.graph.optimize import loop_chi2
    from backend.graph.posegraph import tangent_dim
    from fabslam.core.geometry import inverse, rotation_angle

    c2 = loop_chi2(bad, T_ref)
    q = chi2_ppf(CONSISTENT_QUANTILE, tangent_dim(bad.dim))
    out = []
    for e in kept[:MAX_DETAILED].tolist():
        r = int(np.flatnonzero(bad.edge_id == e)[0])
        a, b = int(bad.edge_a[r]), int(bad.edge_b[r])
        T_a_b = inverse(T_ref[a]) @ T_ref[b]
        D = inverse(bad.T_a_b[r]) @ T_a_b
        alone = optimize(
            bad.select_edges(np.isin(bad.edge_id, np.r_[graph.edge_id, e])).with_poses(T_ref),
            OptimizeConfig(init="file"),
        )
        err = alone.graph.T_w_x[:, :3, 3] - T_ref[:, :3, 3]
        out.append({
            "id": e, "a": a, "b": b,
            "chi2_at_optimum": float(c2[r]),
            "consistent_by_chance": bool(c2[r] <= q),
            "offset_error_m": float(np.linalg.norm(D[:3, 3])),
            "offset_error_deg": float(np.degrees(rotation_angle(D[:3, :3]))),
            "true_distance_m": float(np.linalg.norm(T_a_b[:3, 3])),
            "rmse_alone_m": float(np.sqrt(np.mean(np.sum(err**2, axis=1)))),
        })
    return out


# Seeds the wrong-closure rules were designed on (issue 13, pcm16: 0-3 of every family);
# the cases of other seeds are marked "held_out".
DESIGN_SEEDS = (0, 1, 2, 3)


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
            consistent = _consistent_wrong(bad, wrong, ref.graph.T_w_x)
            case: dict[str, object] = {"n_wrong": len(wrong), "n_consistent": len(consistent)}
            t0 = time.process_time()
            res = optimize(bad, OptimizeConfig(robust="pcm"))
            dt = time.process_time() - t0
            rej = np.asarray(res.rejected_edge_ids, dtype=np.int64)
            case["held_out"] = seed not in DESIGN_SEEDS
            case["ours"] = _score(
                wrong, rej, n_true, res.graph.T_w_x, ref.graph.T_w_x, dt, consistent
            )
            kept = wrong[~np.isin(wrong, rej)]
            if len(kept):
                case["ours"]["kept_wrong_detail"] = _kept_wrong_detail(
                    graph, bad, kept, ref.graph.T_w_x
                )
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
                case[name] = _score(wrong, rj, n_true, T, ref.graph.T_w_x, dt, consistent)
            key = f"{kind}_{int(fraction * 100)}pct" + (f"_seed{seed}" if seed != seeds[0] else "")
            case["seed"] = seed
            fam_out[key] = case
            print(fam, kind, fraction, json.dumps(case, default=float), file=sys.stderr)
        out[fam] = fam_out
    out["targets"] = OUTLIER_TARGETS
    out["target_met_all"] = all_met
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--only", choices=("standard", "outliers", "gps", "gps_sessions"),
                        action="append")
    parser.add_argument("--graphs", nargs="*", help="standard: only these files")
    parser.add_argument("--clock", choices=tuple(CLOCKS), default="cpu",
                        help="standard: time ours and bare gtsam in CPU or wall seconds")
    parser.add_argument("--families", nargs="*", help="outliers: only these families")
    parser.add_argument("--no-baselines", action="store_true", help="outliers: ours only")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0],
                        help="outliers: seeds of the wrong closures (default 0)")
    args = parser.parse_args()
    parts = args.only or ["standard", "outliers", "gps", "gps_sessions"]
    result = {}
    if "standard" in parts:
        CLOCK[0] = CLOCKS[args.clock]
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
