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
   wrong; `--robust pcm` from a chordal start; RMSE of the positions against the outlier-free
   optimum.
3. gps: not built yet (reported as not done).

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

from backend import cli  # noqa: E402
from backend.g2o import read_g2o  # noqa: E402
from backend.graph import PoseGraph, planar_poses  # noqa: E402
from backend.optimize import OptimizeConfig, optimize  # noqa: E402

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
    """gtsam alone: readG2o, gauge prior on vertex 0, initialiser, LM. Returns time, error, its."""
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
            diag = gtsam.NonlinearFactorGraph()  # lago takes diagonal noise models only
            for i in range(fg.size()):
                f = fg.at(i)
                sig = gtsam.noiseModel.Diagonal.Sigmas(
                    np.sqrt(np.diag(np.linalg.inv(f.noiseModel().information())))
                )
                if isinstance(f, gtsam.BetweenFactorPose2):
                    diag.add(gtsam.BetweenFactorPose2(f.keys()[0], f.keys()[1], f.measured(), sig))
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
            c["time_target_met"] = c["time_ratio"] <= 1.2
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


def outliers() -> dict:
    path = DATA / "posegraphs" / "manhattanOlson3500.g2o"
    if not path.is_file():
        return {"skipped": f"{path} not found"}
    graph = read_g2o(path)
    ref = optimize(graph, OptimizeConfig(init="chordal"))
    out: dict[str, object] = {"reference_chi2": ref.final_chi2}
    for fraction in (0.5, 0.8):
        bad, wrong_ids = with_wrong_loops(graph, fraction, np.random.default_rng(5))
        row: dict[str, object] = {
            "n_loops": int(bad.kind_mask("loop").sum()),
            "n_wrong": len(wrong_ids),
        }
        for robust in ("pcm",):
            t0 = time.perf_counter()
            res = optimize(bad, OptimizeConfig(robust=robust, init="chordal"))
            dt = time.perf_counter() - t0
            rej = np.asarray(res.rejected_edge_ids, dtype=np.int64)
            err = res.graph.T_w_x[:, :2, 3] - ref.graph.T_w_x[:, :2, 3]
            rmse = float(np.sqrt(np.mean(np.sum(err**2, axis=1))))
            row[robust] = {
                "time_s": dt,
                "rmse_m": rmse,
                "final_chi2": res.final_chi2,
                "wrong_rejected": int(np.isin(wrong_ids, rej).sum()),
                "true_rejected": int((~np.isin(rej, wrong_ids)).sum()),
                "target_met": bool(rmse <= 0.1 and dt <= 10.0),
            }
        out[f"{int(fraction * 100)}pct_wrong"] = row
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    result = {"standard": standard(args.repeats), "outliers": outliers()}
    result["gps"] = {
        "done": False,
        "reason": "GPS factors (backend.gtsam_convert.add_gps_factors, T_enu_w variable) are "
        "written but the KITTI 00 fusion benchmark was not built in this session",
    }
    print(json.dumps(result, indent=2, default=float))


if __name__ == "__main__":
    main()
