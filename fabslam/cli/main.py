"""The `fabslam` command line: the top-level parser, logging and the error boundary.

`build_parser()` builds the argparse tree from the command modules (one per command, each
with `add_parser`); `run_command(args)` executes a parsed namespace and returns an exit code;
`main()` maps `FabslamError` to a one-line message (exit 1) and usage errors to exit 2.
Library code never prints: everything the user sees is written here.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence

from fabslam.cli import config, demo, export, merge, optimize, places, run, synth, vocab
from fabslam.cli import eval as eval_cmd
from fabslam.cli.common import Handler, HelpFormatter
from fabslam.core import __version__
from fabslam.core.errors import FabslamError

logger = logging.getLogger("fabslam")

# One module per command, each with `add_parser(sub)`; the order is the order of `--help`.
COMMANDS = (eval_cmd, run, merge, export, optimize, vocab, places, synth, demo, config)


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser (no side effects)."""
    parser = argparse.ArgumentParser(
        prog="fabslam",
        description="Visual SLAM backend: VO, FAB-MAP place recognition, GTSAM pose graphs.",
        formatter_class=HelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"fabslam {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0,
                        help="log what happens (INFO); -vv: debug logging")
    parser.add_argument(
        "-q", "--quiet", action="store_true", help="no progress bars (warnings still shown)"
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for command in COMMANDS:
        command.add_parser(sub)
    return parser


def run_command(args: argparse.Namespace) -> int:
    """Execute a parsed command line; returns the exit code."""
    handler: Handler = args.handler
    return handler(args)


def _setup_logging(verbose: int) -> None:
    # Warnings by default (the progress bars show that work goes on); -v tells what happens.
    level = logging.DEBUG if verbose >= 2 else logging.INFO if verbose else logging.WARNING
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level)


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point."""
    parser = build_parser()
    args = parser.parse_args(argv)
    _setup_logging(args.verbose)
    try:
        return run_command(args)
    except FabslamError as exc:
        print(f"fabslam: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("fabslam: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
