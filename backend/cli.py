"""The `fabslam` command line: one module, one subcommand per job.

`build_parser()` builds the argparse tree; `run(args)` executes a parsed namespace and returns
an exit code; `main()` maps `FabslamError` to a one-line message (exit 1) and usage errors to
exit 2. Library code never prints: everything the user sees is written here.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from fabslam import __version__
from fabslam.errors import FabslamError

logger = logging.getLogger("fabslam")


class ProgressBar:
    """A `fabslam.progress.Progress` callback drawing a tqdm bar on a terminal (stderr)."""

    def __init__(self, desc: str, enabled: bool) -> None:
        self._desc = desc
        self._enabled = enabled and sys.stderr.isatty()
        self._bar = None

    def __call__(self, done: int, total: int, message: str = "") -> None:
        if not self._enabled:
            return
        if self._bar is None:
            from tqdm import tqdm

            self._bar = tqdm(total=total, desc=self._desc, unit="it", leave=False)
        self._bar.total = total
        self._bar.n = done
        if message:
            self._bar.set_postfix_str(message, refresh=False)
        self._bar.refresh()

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None


def print_json(obj: object) -> None:
    """Print one JSON object on stdout."""
    print(json.dumps(obj, indent=2, sort_keys=False, default=_json_default))


def _json_default(o: object) -> object:
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _positive_int(s: str) -> int:
    v = int(s)
    if v <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, found {s}")
    return v


def _nonneg_int(s: str) -> int:
    v = int(s)
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, found {s}")
    return v


def _positive_float(s: str) -> float:
    v = float(s)
    if not v > 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, found {s}")
    return v


Handler = Callable[[argparse.Namespace], int]


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser (no side effects)."""
    parser = argparse.ArgumentParser(
        prog="fabslam",
        description="Visual SLAM backend: VO, FAB-MAP place recognition, GTSAM pose graphs.",
    )
    parser.add_argument("--version", action="version", version=f"fabslam {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress bars, warnings only")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for add in _SUBCOMMANDS:
        add(sub)
    return parser


# Each entry adds one subcommand parser and sets `handler` on it.
_SUBCOMMANDS: list[Callable[[argparse._SubParsersAction], None]] = []


def subcommand(fn: Callable[[argparse._SubParsersAction], None]) -> Callable:
    _SUBCOMMANDS.append(fn)
    return fn


# SUBCOMMANDS-BEGIN (each area adds its parser + handler pair below, in its own block)
# SUBCOMMANDS-END


def run(args: argparse.Namespace) -> int:
    """Execute a parsed command line; returns the exit code."""
    handler: Handler = args.handler
    return handler(args)


def _setup_logging(verbose: bool, quiet: bool) -> None:
    level = logging.DEBUG if verbose else logging.WARNING if quiet else logging.INFO
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level)


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point."""
    parser = build_parser()
    args = parser.parse_args(argv)
    _setup_logging(args.verbose, args.quiet)
    try:
        return run(args)
    except FabslamError as exc:
        print(f"fabslam: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("fabslam: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
