"""`fabslam demo`: the whole system on the synthetic town."""

from __future__ import annotations

import argparse
from pathlib import Path

from fabslam.cli.common import HelpFormatter, ProgressBars, nonneg_int, positive_int


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo",
        help="run the whole system on the built-in synthetic town",
        description="Generate (or reuse, from the user cache) the synthetic town, learn (or "
        "reuse) a vocabulary on a separate training town, run every session (VO, FAB-MAP, "
        "verification, robust optimisation), merge all sessions into one map, evaluate "
        "against ground truth, and write runs, map, export, plots and report.json into "
        "--out. Prints a summary table.",
        formatter_class=HelpFormatter,
    )
    p.add_argument("--data", type=Path, default=Path("runs") / "demo",
                   help="the demo's folder; holds the town with --no-cache")
    p.add_argument("--out", type=Path, default=None,
                   help="results folder (default: DATA/results)")
    p.add_argument("--sessions", type=positive_int, default=2, help="drives")
    p.add_argument("--frames", type=positive_int, default=600,
                   help="frames per session")
    p.add_argument("--seed", type=nonneg_int, default=0, help="town seed")
    p.add_argument("--width", type=positive_int, default=None,
                   help="image width (960 when not given; smaller is quicker and less accurate)")
    p.add_argument("--height", type=positive_int, default=None,
                   help="image height (288 when not given)")
    p.add_argument("--cache", type=Path, default=None,
                   help="where towns and vocabularies are kept for every later demo "
                   "($XDG_CACHE_HOME/fabslam, else ~/.cache/fabslam, when not given)")
    p.add_argument("--no-cache", action="store_true",
                   help="keep the town and vocabulary under --data instead of the cache")
    p.add_argument("--force", action="store_true",
                   help="replace --out even if it holds files fabslam did not write")
    p.set_defaults(handler=_cmd_demo)


def _cmd_demo(args: argparse.Namespace) -> int:
    import sys

    from fabslam.core.cpuidle import IdleSample

    # started before the demo's imports (~1.6 s of CPU), which fill its half second
    idle = IdleSample.start()
    from fabslam.app.demo import demo_town, describe_plan, plan_demo, run_demo, summary_table
    from fabslam.app.pipeline import RunConfig
    from sequences.synthetic.generate import default_cache_dir

    out = args.out or args.data / "results"
    cache = None if args.no_cache else (args.cache or default_cache_dir())
    town = demo_town(args.seed, args.sessions, args.frames, args.width, args.height)
    config = RunConfig(seed=args.seed)
    if not args.quiet:
        print(describe_plan(plan_demo(args.data, town, config, cache), town), file=sys.stderr,
              flush=True)
    with ProgressBars(enabled=not args.quiet) as bars:
        report = run_demo(args.data, out, town, config, bars, cache, force=args.force,
                          idle=idle)
    print(summary_table(report))
    print(f"results: {out} (report.json, sessions/, map/, export/plots/map.png)")
    return 0
