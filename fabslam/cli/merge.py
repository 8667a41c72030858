"""`fabslam merge`: join two maps into one."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from fabslam.cli.common import print_json

logger = logging.getLogger("fabslam")


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "merge",
        help="merge two maps built independently into one",
        description="Re-quantise MAP_B with MAP_A's vocabulary if they differ, find and verify "
        "the closures between them, optimise the union (robust to wrong closures) and write "
        "MAP_C atomically. The inputs are not changed.",
    )
    p.add_argument("map_a", type=Path)
    p.add_argument("map_b", type=Path)
    p.add_argument("--out", type=Path, required=True, help="the merged map folder")
    p.add_argument("--no-wait", action="store_true",
                   help="fail at once if another fabslam process is writing --out")
    p.add_argument("--force", action="store_true",
                   help="replace --out even if it holds files fabslam did not write")
    p.set_defaults(handler=_cmd_merge)


def _cmd_merge(args: argparse.Namespace) -> int:
    from backend.maps.sessions import load_map, save_map
    from fabslam.app.multisession import merge_maps
    from fabslam.core.atomic import check_output_dir, path_lock
    from fabslam.core.errors import MapError

    if args.map_a.resolve() == args.map_b.resolve():
        raise MapError(f"{args.map_a}: merging a map with itself (give two different maps)")
    check_output_dir(args.out, "map", ("map.json",), args.force)
    # --out may be one of the inputs or another writer's map: one writer at a time.
    with path_lock(args.out, wait=not args.no_wait, what="map"):
        merged, report = merge_maps(load_map(args.map_a), load_map(args.map_b))
        save_map(args.out, merged, force=args.force)
    report["map"] = str(args.out)
    print_json(report)
    return 0
