"""`fabslam demo`: the whole system on the synthetic town."""

from __future__ import annotations

import argparse
from pathlib import Path

from fabslam.cli.common import HelpFormatter, ProgressBars, nonneg_int, positive_int


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo",
        help="run the whole system on the built-in synthetic town",
        description="Generate (or reuse) the synthetic town under --data, learn a vocabulary "
        "on a separate training town, run every session (VO, FAB-MAP, verification, robust "
        "optimisation), merge all sessions into one map, evaluate against ground truth, and "
        "write runs, map, export, plots and report.json into --out. Prints a summary table.",
        formatter_class=HelpFormatter,
    )
    p.add_argument("--data", type=Path, default=Path("runs") / "demo",
                   help="where the demo town lives")
    p.add_argument("--out", type=Path, default=None,
                   help="results folder (default: DATA/results)")
    p.add_argument("--sessions", type=positive_int, default=2, help="drives")
    p.add_argument("--frames", type=positive_int, default=600,
                   help="frames per session")
    p.add_argument("--seed", type=nonneg_int, default=0, help="town seed")
    p.add_argument("--force", action="store_true",
                   help="replace --out even if it holds files fabslam did not write")
    p.set_defaults(handler=_cmd_demo)


def _cmd_demo(args: argparse.Namespace) -> int:
    from fabslam.app.demo import run_demo, summary_table
    from fabslam.app.pipeline import RunConfig
    from sequences.synthetic.generate import TownConfig

    out = args.out or args.data / "results"
    town = TownConfig(seed=args.seed, n_sessions=args.sessions, n_frames=args.frames)
    with ProgressBars(enabled=not args.quiet) as bars:
        report = run_demo(args.data, out, town, RunConfig(seed=args.seed), bars,
                          force=args.force)
    print(summary_table(report))
    print(f"results: {out} (report.json, sessions/, map/, export/plots/map.png)")
    return 0
