"""Pose-graph benchmarks: optimum and speed on the standard g2o files, wrong loop closures,
GPS fusion on KITTI 00. Prints ONE JSON object.

1. standard: each file in $FABSLAM_DATA/posegraphs through the whole `fabslam optimize`
   (cli.main in-process: read, initialise, LM, write) against gtsam directly (gtsam.readG2o,
   the same gauge prior, the same gtsam initialiser, LM with default parameters), alternated
   in one run; the ratio of the medians is reported. Known optima: manhattanOlson3500 chi2
   146.1, parking-garage 2x error 1.268; the others are checked against gtsam's own LM result
   from the same start.
2. outliers: manhattanOlson3500 plus random wrong closures (random vertex pairs, relative pose
   uniform in +-5 m and +-pi, sigmas 0.1 m, 0.1 m, 0.05 rad) making 50 % and 80 % of all loops
   wrong, three seeds each; `--robust pcm` from a chordal start; RMSE of the positions against
   the outlier-free optimum.
3. gps: KITTI 00 keyframes (every 10th frame) with drifting odometry from the ground truth
   (about 1 % segment error), loops from ground-truth proximity plus 30 % wrong ones, the real
   GPS log with its unknown clock offset and frame, fused by `backend.gps.fusion.fuse_gps`; ATE
   of the result against the ground truth.

Usage: .venv/bin/python benchmarks/posegraph.py [--repeats N]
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
from backend.graph.posegraph import PoseGraph, planar_poses  # noqa: E402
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
KNOWN_CHI2 = {"manhattanOlson3500": 146.1, "parking-garage": 1.268}


def _gtsam_direct(path: Path, is3d: bool, init: str) -> tuple[float, float, int]:
    """gtsam alone: readG2o, gauge prior on vertex 0, initialiser, LM. Returns time, error, its.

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


def standard(repeats: int) -> dict:
    out: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, is3d in FILES.items():
            path = DATA / "posegraphs" / f"{name}.g2o"
            if not path.is_file():
                out[name] = {"skipped": f"{path} not found"}
                continue
            entry: dict[str, object] = {}
            for init in ("chordal", "file"):
                ours, base = [], []
                for _ in range(repeats):
                    dt, rep = _fabslam(path, Path(tmp) / "out.g2o", init)
                    ours.append(dt)
                    bt, berr, bits = _gtsam_direct(path, is3d, init)
                    base.append(bt)
                ratio = statistics.median(ours) / statistics.median(base)
                reread = read_g2o(Path(tmp) / "out.g2o")
                entry[init] = {
                    "final_chi2": rep["final_chi2"],
                    "final_gtsam_error": rep["final_gtsam_error"],
                    "gtsam_direct_error": berr,
                    "iterations": rep["iterations"],
                    "gtsam_direct_iterations": bits,
                    "fabslam_s": statistics.median(ours),
                    "gtsam_direct_s": statistics.median(base),
                    "time_ratio": ratio,
                    "time_target_met": ratio <= 1.2,
                    "output_vertices": reread.n_vertices,
                }
            c = entry["chordal"]
            known = KNOWN_CHI2.get(name)
            if known is not None:
                c["known_chi2"] = known
                c["optimum_reached"] = abs(c["final_chi2"] - known) <= 0.05 * known / 100 + 0.05
            else:
                c["optimum_reached"] = abs(
                    c["final_gtsam_error"] - c["gtsam_direct_error"]
                ) <= 1e-6 * max(1.0, c["gtsam_direct_error"])
            out[name] = entry
    return out


def with_wrong_loops(
    graph: PoseGraph, fraction: float, rng: np.random.Generator
) -> tuple[PoseGraph, np.ndarray]:
    """Add random wrong loops so that `fraction` of all loops are wrong; returns their ids."""
    n_true = int(graph.kind_mask("loop").sum())
    n_wrong = int(round(n_true * fraction / (1.0 - fraction)))
    a = rng.integers(0, graph.n_vertices, n_wrong)
    b = (a + rng.integers(1, graph.n_vertices, n_wrong)) % graph.n_vertices  # b != a
    xyt = np.column_stack(
        [
            rng.uniform(-5, 5, n_wrong),
            rng.uniform(-5, 5, n_wrong),
            rng.uniform(-np.pi, np.pi, n_wrong),
        ]
    )
    info = np.tile(np.diag([1 / 0.1**2, 1 / 0.1**2, 1 / 0.05**2]), (n_wrong, 1, 1))
    ids = graph.next_edge_id() + np.arange(n_wrong)
    bad = PoseGraph(
        graph.dim,
        graph.sessions,
        graph.indices,
        graph.T_w_x,
        np.r_[graph.edge_kind, np.full(n_wrong, "loop")],
        np.r_[graph.edge_a, a],
        np.r_[graph.edge_b, b],
        np.concatenate([graph.T_a_b, planar_poses(xyt)]),
        np.concatenate([graph.information, info]),
        np.r_[graph.edge_id, ids],
        fixed=graph.fixed,
    )
    return bad, ids


def outliers(seeds: tuple[int, ...] = (5, 6, 7)) -> dict:
    path = DATA / "posegraphs" / "manhattanOlson3500.g2o"
    if not path.is_file():
        return {"skipped": f"{path} not found"}
    graph = read_g2o(path)
    ref = optimize(graph, OptimizeConfig(init="chordal"))
    out: dict[str, object] = {"reference_chi2": ref.final_chi2}
    all_met = True
    for fraction in (0.5, 0.8):
        runs = []
        for seed in seeds:
            bad, wrong_ids = with_wrong_loops(graph, fraction, np.random.default_rng(seed))
            t0 = time.perf_counter()
            res = optimize(bad, OptimizeConfig(robust="pcm", init="chordal"))
            dt = time.perf_counter() - t0
            rej = np.asarray(res.rejected_edge_ids, dtype=np.int64)
            err = res.graph.T_w_x[:, :2, 3] - ref.graph.T_w_x[:, :2, 3]
            rmse = float(np.sqrt(np.mean(np.sum(err**2, axis=1))))
            met = bool(rmse <= 0.1 and dt <= 10.0)
            all_met &= met
            runs.append(
                {
                    "seed": seed,
                    "n_loops": int(bad.kind_mask("loop").sum()),
                    "n_wrong": len(wrong_ids),
                    "time_s": dt,
                    "rmse_m": rmse,
                    "final_chi2": res.final_chi2,
                    "wrong_kept": int((~np.isin(wrong_ids, rej)).sum()),
                    "true_rejected": int((~np.isin(rej, wrong_ids)).sum()),
                    "target_met": met,
                }
            )
        out[f"{int(fraction * 100)}pct_wrong"] = runs
    out["target_met_all"] = all_met
    return out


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
    from fabslam.core.geometry import chain, consecutive_relative, inverse, make_pose, so3_exp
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
    rel = consecutive_relative(T_gt)
    dist = np.linalg.norm(rel[:, :3, 3], axis=1)
    sig_t = np.maximum(0.005 * dist, 0.01)
    sig_r = 1e-3
    noisy = []
    info_odo = []
    for k in range(n - 1):
        yaw = 5e-5 * dist[k]
        R_bias = so3_exp(np.array([0.0, yaw, 0.0]))
        dR = so3_exp(rng.normal(0.0, sig_r, 3))
        dt = rng.normal(0.0, sig_t[k], 3)
        noisy.append(make_pose(rel[k, :3, :3] @ R_bias @ dR, 1.005 * rel[k, :3, 3] + dt))
        info_odo.append(np.diag(np.r_[np.full(3, sig_r**-2), np.full(3, sig_t[k] ** -2)]))
    T_odo = T_gt[0] @ chain(np.stack(noisy))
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    result = {"standard": standard(args.repeats), "outliers": outliers(), "gps": gps()}
    print(json.dumps(result, indent=2, default=float))


if __name__ == "__main__":
    main()
