"""The `fabslam` command line: the top-level parser, logging and the error boundary.

`build_parser()` builds the argparse tree from the command modules (one per command, each
with `add_parser`; `main` builds only the command named on its line, when it names one);
`run_command(args)` executes a parsed namespace and returns an exit code; `main()` is the
error boundary: `FabslamError` and OS errors (read-only folder, full disk,
missing file) become one line `fabslam: error: ...` and exit 1, usage errors exit 2, a
closed stdout (`fabslam eval ... | head -1`) ends quietly with 141 as for a tool killed by
SIGPIPE, Ctrl-C exits 130, and anything else (a bug) prints one line naming a log file that
holds the traceback, and exits 70 (EX_SOFTWARE). Library code never prints: everything the
user sees is written here.
"""

from __future__ import annotations

import argparse
import datetime
import logging
import os
import sys
import tempfile
import traceback
from collections.abc import Sequence
from pathlib import Path

from fabslam.cli import batch, config, demo, export, merge, optimize, places, run, synth, vocab
from fabslam.cli import eval as eval_cmd
from fabslam.cli.common import Handler, HelpFormatter
from fabslam.core import __version__
from fabslam.core.errors import FabslamError

logger = logging.getLogger("fabslam")

# One module per command, each with `add_parser(sub)`; the order is the order of `--help`.
COMMANDS = (eval_cmd, run, batch, merge, export, optimize, vocab, places, synth, demo, config)
# Each module adds the command of its own name (fabslam.cli.eval adds "eval").
COMMAND_NAMES = tuple(m.__name__.rsplit(".", 1)[1] for m in COMMANDS)


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The argument parser (no side effects): every command, or only `command` (one of
    `COMMAND_NAMES`), which parses that command's lines the same way."""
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
    for module, name in zip(COMMANDS, COMMAND_NAMES, strict=True):
        if command is None or name == command:
            module.add_parser(sub)
    return parser


def command_of(argv: Sequence[str]) -> str | None:
    """The command a command line names: its first word that is not an option (the top-level
    options take no value), if that is a command; None otherwise (then the full parser
    reports the usage error or prints the help). Building one command's parser instead of all
    eleven saves ~3 ms of CPU a call, a tenth of `fabslam optimize` on a small graph."""
    for arg in argv:
        if arg == "--":
            return None
        if not arg.startswith("-"):
            return arg if arg in COMMAND_NAMES else None
    return None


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


EXIT_ERROR = 1
EXIT_INTERNAL = 70  # sysexits.h EX_SOFTWARE: a bug, not bad input
EXIT_BROKEN_PIPE = 141  # 128 + SIGPIPE, what a shell reports for `yes | head -1`


def one_line(text: object) -> str:
    """A message on one line (messages embedding other libraries' text may hold newlines)."""
    return " ".join(str(text).split())


def os_error_message(exc: OSError) -> str:
    """`path: reason` of an OS error."""
    where = exc.filename if exc.filename is not None else ""
    reason = exc.strerror or str(exc)
    if exc.filename2 is not None:
        where = f"{where} -> {exc.filename2}"
    return one_line(f"{where}: {reason}" if where != "" else reason)


def crash_log_dir() -> Path:
    """Where internal-error tracebacks go: $FABSLAM_LOG_DIR, else the temp folder."""
    return Path(os.environ.get("FABSLAM_LOG_DIR") or tempfile.gettempdir())


def _write_crash_log(argv: Sequence[str] | None) -> Path | None:
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    path = crash_log_dir() / f"fabslam-internal-error-{stamp}-{os.getpid()}.log"
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with path.open("w", encoding="utf-8") as fh:
            fh.write(f"fabslam {__version__}\nargv: {list(sys.argv if argv is None else argv)}\n")
            fh.write(traceback.format_exc())
    except OSError:
        return None
    return path


def _quiet_stdout() -> None:
    """Point stdout at /dev/null so that the interpreter's final flush cannot fail again."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError, AttributeError):
        pass


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point: the error boundary of every command."""
    words = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(command_of(words))
    args = parser.parse_args(words)
    _setup_logging(args.verbose)
    try:
        code = run_command(args)
        sys.stdout.flush()  # a closed pipe shows here, inside the boundary
        return code
    except FabslamError as exc:
        print(f"fabslam: error: {one_line(exc)}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        print("fabslam: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        _quiet_stdout()
        return EXIT_BROKEN_PIPE
    except MemoryError:
        print("fabslam: error: out of memory (try a smaller input or fewer frames)",
              file=sys.stderr)
        return EXIT_ERROR
    except OSError as exc:
        print(f"fabslam: error: {os_error_message(exc)}", file=sys.stderr)
        return EXIT_ERROR
    except Exception as exc:  # the last resort: a bug must still not dump a traceback
        log = _write_crash_log(argv)
        where = f"details in {log}" if log is not None else "no log could be written"
        print(f"fabslam: internal error: {type(exc).__name__}: {one_line(exc)[:300]}; "
              f"{where}", file=sys.stderr)
        if args.verbose:
            traceback.print_exc()
        return EXIT_INTERNAL


if __name__ == "__main__":
    sys.exit(main())
