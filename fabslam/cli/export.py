"""`fabslam export`: a map's trajectories, loops and plots in one folder."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from fabslam.cli.common import print_json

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
    p.add_argument("--force", action="store_true",
                   help="replace --out even if it holds files fabslam did not write")
    p.set_defaults(handler=_cmd_export)


def _cmd_export(args: argparse.Namespace) -> int:
    from backend.maps.sessions import load_map
    from fabslam.app.export import export_map
    from fabslam.core.atomic import check_output_dir

    # Refused before the map is read (and its metrics computed).
    check_output_dir(args.out, "export", ("report.json", "graph.g2o"), args.force)
    report = export_map(load_map(args.map), args.out, force=args.force)
    print_json({"out": str(args.out), "components": report["components"],
                "metrics": report["metrics"]})
    return 0
