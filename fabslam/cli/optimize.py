"""`fabslam optimize`: optimise a g2o pose graph (`fabslam.app.optimize.optimize_file`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from fabslam.cli.common import (
    ConfigDefault,
    HelpFormatter,
    ProgressBar,
    add_config_option,
    positive_int,
    print_json,
    resolve_config,
)


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "optimize",
        help="optimise a g2o pose graph (LM, robust to wrong loop closures)",
        description="Read a g2o pose graph (SE2 or SE3:QUAT), optimise it with gtsam and write "
        "the result atomically. Prints one JSON object: costs (chi2 and gtsam error = 0.5 "
        "chi2), iterations, time, counts, the ids (0-based file order) of rejected edges and "
        "the resolved configuration. A diverging optimisation exits 1 and writes nothing.",
        formatter_class=HelpFormatter,
    )
    p.add_argument("graph", type=Path, help="input .g2o file")
    p.add_argument("--out", type=Path, required=True, help="output .g2o file")
    p.add_argument(
        "--robust", choices=("none", "huber", "cauchy", "gnc", "pcm"),
        default=ConfigDefault("optimize", "robust"),
        help="handling of wrong loop closures",
    )
    p.add_argument(
        "--init", choices=("auto", "file", "odometry", "chordal"),
        default=ConfigDefault("optimize", "init"),
        help="initial guess: auto (whichever of the others has the lowest cost), the file's "
        "vertices, odometry chaining or chordal relaxation",
    )
    p.add_argument("--max-iters", type=positive_int, default=ConfigDefault("optimize",
                   "max_iters"), help="LM iteration limit")
    add_config_option(p, "optimize")
    p.set_defaults(handler=_cmd_optimize)


def _cmd_optimize(args: argparse.Namespace) -> int:
    from fabslam.app.optimize import optimize_file

    config = resolve_config(args, "optimize", {
        "robust": args.robust, "init": args.init, "max_iters": args.max_iters,
    })
    with ProgressBar("optimize", enabled=not args.quiet) as bar:
        print_json(optimize_file(args.graph, args.out, config, progress=bar).as_dict())
    return 0
