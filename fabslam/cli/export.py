"""`fabslam export`: a map's trajectories, loops and plots in one folder
(`fabslam.app.export.export_map_folder`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from fabslam.cli.common import HelpFormatter, ProgressBar, print_json
from fabslam.cli.dense_options import add_dense_arguments, dense_config


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "export",
        help="write a map's trajectories, graph, loops, report and plots",
        description="Per-session trajectories in the common frame (KITTI and TUM), graph.g2o, "
        "loops.csv, report.json (sessions, components, closures, metrics when ground truth "
        "is found) and plots/ (all sessions in one top view, closures drawn).",
        formatter_class=HelpFormatter,
    )
    p.add_argument("map", type=Path, help="map folder")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--force", action="store_true",
                   help="replace --out even if it holds files fabslam did not write")
    add_dense_arguments(p)
    p.set_defaults(handler=_cmd_export)


def _cmd_export(args: argparse.Namespace) -> int:
    from fabslam.app.export import export_map_folder

    with ProgressBar("dense", enabled=not args.quiet) as bar:
        print_json(export_map_folder(args.map, args.out, force=args.force,
                                     dense=dense_config(args), scores=args.scores,
                                     progress=bar).as_dict())
    return 0
