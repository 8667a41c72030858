"""`fabslam merge`: join two maps into one (`fabslam.app.multisession.merge_map_folders`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from fabslam.cli.common import HelpFormatter, add_config_option, print_json, resolve_config


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "merge",
        help="merge two maps built independently into one",
        description="Re-quantise MAP_B with MAP_A's vocabulary if they differ, find and verify "
        "the closures between them, optimise the union (robust to wrong closures) and write "
        "the merged map into --out atomically. The inputs are not changed.",
        formatter_class=HelpFormatter,
    )
    p.add_argument("map_a", type=Path, metavar="MAP_A", help="map whose vocabulary and frame "
                   "the merged map keeps")
    p.add_argument("map_b", type=Path, metavar="MAP_B", help="map joined to it")
    p.add_argument("--out", type=Path, required=True, help="the merged map folder")
    p.add_argument("--no-wait", action="store_true",
                   help="fail at once if another fabslam process is writing --out "
                   "(default: wait for it)")
    p.add_argument("--force", action="store_true",
                   help="replace --out even if it holds files fabslam did not write")
    add_config_option(p, "run")
    p.set_defaults(handler=_cmd_merge)


def _cmd_merge(args: argparse.Namespace) -> int:
    from fabslam.app.multisession import merge_map_folders

    config = resolve_config(args, "run", {})
    print_json(merge_map_folders(args.map_a, args.map_b, args.out, config,
                                 wait=not args.no_wait, force=args.force).as_dict())
    return 0
