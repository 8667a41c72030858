"""`fabslam batch`: many sequences into one map, frontends on Dask workers
(`fabslam.app.batch.run_batch`)."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from fabslam.cli.common import (
    SEQUENCE_FORMATS,
    HelpFormatter,
    ProgressBar,
    add_config_option,
    positive_int,
    print_json,
    resolve_config,
)


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "batch",
        help="add many sequences to a map, their frontends in parallel (Dask)",
        description="Run the frontend (VO, keyframe features, words) of every SEQUENCE as a "
        "Dask task, on --workers local processes or on the cluster at --scheduler, and join "
        "the sessions to --map in the order given, each join as `fabslam run --map` makes it "
        "and written atomically (an interrupted batch keeps every session that joined). "
        "Prints the report: per session the worker and timings, the failures with their "
        "messages; exits 1 if any sequence failed (the others still join).",
        formatter_class=HelpFormatter,
    )
    p.add_argument("sequences", type=Path, nargs="+", metavar="SEQUENCE",
                   help="sequence folders, in the order their sessions join the map")
    p.add_argument("--map", type=Path, required=True,
                   help="multi-session map folder: created, or the sessions are added to it")
    p.add_argument("--vocab", type=Path, default=None,
                   help="FAB-MAP vocabulary of a new map (an existing map keeps its own)")
    p.add_argument("--workers", type=positive_int, default=2,
                   help="worker processes of the local Dask cluster (one thread each)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="address of a running Dask scheduler (tcp://HOST:8786) whose workers "
                   "run the frontends, instead of a local cluster; the sequence paths must be "
                   "valid on the workers")
    p.add_argument("--format", choices=SEQUENCE_FORMATS, default=None,
                   help="force the sequence format (default: detected)")
    p.add_argument("--frames", type=positive_int, default=None,
                   help="only the first N frames of every sequence (default: all)")
    p.add_argument("--no-wait", action="store_true",
                   help="fail at once if another fabslam process is writing the map "
                   "(default: wait for it)")
    add_config_option(p, "run")
    p.set_defaults(handler=_cmd_batch)


def _cmd_batch(args: argparse.Namespace) -> int:
    from fabslam.app.batch import run_batch

    config = resolve_config(args, "run", {})
    # Dask logs every worker's start and stop at INFO on its own handler: shown with -vv only
    # (its warnings with -v), errors always.
    # (set after importing distributed, whose import sets its loggers' levels from its config)
    import distributed  # noqa: F401

    level = {0: logging.ERROR, 1: logging.WARNING}.get(args.verbose, logging.INFO)
    logging.getLogger("distributed").setLevel(level)
    with ProgressBar("frontends", enabled=not args.quiet) as front, \
            ProgressBar("joins", enabled=not args.quiet) as joins:
        report = run_batch(args.sequences, args.map, config, vocabulary=args.vocab,
                           workers=args.workers, scheduler=args.scheduler, fmt=args.format,
                           frames=args.frames, wait=not args.no_wait, frontend_progress=front,
                           join_progress=joins)
    print_json(report.as_dict())
    if report.ok:
        return 0
    for f in report.failures:
        print(f"fabslam: error: {f.message} ({f.stage})", file=sys.stderr)
    print(f"fabslam: error: {len(report.failures)} of {len(args.sequences)} sequences failed; "
          f"the other {len(report.sessions)} joined {args.map}", file=sys.stderr)
    return 1
