"""`fabslam export`: a map's trajectories, loops and plots in one folder."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from fabslam.cli.common import ProgressBar, print_json
from fabslam.cli.dense_options import add_dense_arguments, dense_config

logger = logging.getLogger("fabslam")


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "export",
        help="write a map's trajectories, graph, loops, report and plots",
        description="Per-session trajectories in the common frame (KITTI and TUM), graph.g2o, "
        "loops.csv, report.json (sessions, components, closures, metrics when ground truth "
        "is found) and plots/ (all sessions in one top view, closures drawn).",
    )
    p.add_argument("map", type=Path)
    p.add_argument("--out", type=Path, required=True, help="output folder")
    add_dense_arguments(p)
    p.set_defaults(handler=_cmd_export)


def _cmd_export(args: argparse.Namespace) -> int:
    from backend.maps.sessions import load_map
    from fabslam.app.export import export_map

    smap = load_map(args.map)
    dense = None
    if (dcfg := dense_config(args)) is not None:
        from fabslam.app.dense import dense_map

        with ProgressBar("dense", enabled=not args.quiet) as bar:
            dense = dense_map(smap, dcfg, args.scores, progress=bar)
    report = export_map(smap, args.out, dense=dense)
    out = {"out": str(args.out), "components": report["components"], "metrics": report["metrics"]}
    if dense is not None:
        out["dense"] = dense.report
    print_json(out)
    return 0
