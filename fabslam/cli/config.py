"""`fabslam config`: print the default configuration, check a configuration file."""

from __future__ import annotations

import argparse
from pathlib import Path

from fabslam.cli.common import HelpFormatter, print_json, usage_error

# fabslam.app.config.SECTIONS, spelled out so that building the parser imports no library
# code; a test keeps the two equal.
SECTIONS = ("run", "places", "optimize")


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "config",
        help="print the default configuration (YAML) or check a configuration file",
        description="A configuration file is YAML with one section per command (run: also "
        "read by merge; places:; optimize:), each any subset of that command's settings, "
        "nested by name. `--config FILE` applies it; options on the command line override "
        "it. Every report stores its resolved section under \"config\"; a report reads back "
        "as a configuration file (JSON is YAML).",
        formatter_class=HelpFormatter,
    )
    p.add_argument("--dump", action="store_true",
                   help="print the defaults as YAML (they load back identically)")
    p.add_argument("--command", choices=SECTIONS, default=None,
                   help="only this command's section (default: all sections)")
    p.add_argument("--check", type=Path, default=None, metavar="FILE",
                   help="validate a configuration file; prints its sections")
    p.set_defaults(handler=_cmd_config)


def _cmd_config(args: argparse.Namespace) -> int:
    from fabslam.app.config import check_file, dump_defaults

    if args.dump == (args.check is not None):
        raise usage_error(args, "config: give either --dump or --check FILE")
    if args.dump:
        print(dump_defaults(SECTIONS if args.command is None else (args.command,)), end="")
    else:
        print_json(check_file(args.check, args.command).as_dict())
    return 0
