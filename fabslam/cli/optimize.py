"""`fabslam optimize`: optimise a g2o pose graph."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from fabslam.cli.common import positive_int, print_json

logger = logging.getLogger("fabslam")


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "optimize",
        help="optimise a g2o pose graph (LM, robust to wrong loop closures)",
        description="Read a g2o pose graph (SE2 or SE3:QUAT), optimise it with gtsam and write "
        "the result atomically. Prints one JSON object: costs (chi2 and gtsam error = 0.5 "
        "chi2), iterations, time, counts and the ids (0-based file order) of rejected edges. "
        "A diverging optimisation exits 1 and writes nothing.",
    )
    p.add_argument("graph", type=Path, help="input .g2o file")
    p.add_argument("--out", type=Path, required=True, help="output .g2o file")
    p.add_argument(
        "--robust", choices=("none", "huber", "cauchy", "gnc", "pcm"), default="none",
        help="handling of wrong loop closures (default none)",
    )
    p.add_argument(
        "--init", choices=("file", "odometry", "chordal"), default="file",
        help="initial guess: the file's vertices, odometry chaining or chordal relaxation",
    )
    p.add_argument("--max-iters", type=positive_int, default=100, help="LM iteration limit")
    p.set_defaults(handler=_cmd_optimize)


def _cmd_optimize(args: argparse.Namespace) -> int:
    import time

    from backend.graph.g2o import load_g2o, write_g2o
    from backend.graph.optimize import OptimizeConfig, optimize
    from fabslam.core.atomic import check_output_file

    check_output_file(args.out)
    t0 = time.perf_counter()
    g2o = load_g2o(args.graph)
    graph = g2o.graph
    config = OptimizeConfig(robust=args.robust, init=args.init, max_iters=args.max_iters)
    result = optimize(graph, config, g2o_path=g2o.gtsam_path)
    write_g2o(args.out, result.graph, g2o.edge_records)
    print_json(
        {
            "graph": str(args.graph),
            "out": str(args.out),
            "robust": args.robust,
            "init": args.init,
            "initial_chi2": result.initial_chi2,
            "final_chi2": result.final_chi2,
            "initial_gtsam_error": result.initial_error,
            "final_gtsam_error": result.final_error,
            "iterations": result.iterations,
            "converged": result.converged,
            "time_s": time.perf_counter() - t0,
            "optimize_time_s": result.time_s,
            "n_vertices": graph.n_vertices,
            "n_edges": graph.n_edges,
            "n_loops": int(graph.kind_mask("loop").sum()),
            "rejected_edges": list(result.rejected_edge_ids),
        }
    )
    return 0
