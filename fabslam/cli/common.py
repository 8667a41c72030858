"""Pieces every command shares: help layout, progress bars, JSON output, argument types, and
options that override a configuration file."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

logger = logging.getLogger("fabslam")


class ProgressBar:
    """A `fabslam.core.progress.Progress` callback drawing a tqdm bar on a terminal (stderr); as a
    context manager it closes the bar on exit."""

    def __init__(self, desc: str, enabled: bool) -> None:
        self._desc = desc
        self._enabled = enabled and sys.stderr.isatty()
        self._bar: Any = None  # a tqdm bar once the first report arrives

    def __call__(self, done: int, total: int, message: str = "") -> None:
        if not self._enabled:
            return
        if self._bar is None:
            from tqdm import tqdm

            # Started at the first report's count: the rate is then measured from the next
            # report on, not as `done` items in no time (a first sample of "16513 it/s").
            self._bar = tqdm(total=total, initial=done, desc=self._desc, unit="it",
                             leave=False)
        self._bar.total = total
        self._bar.n = done
        if message:
            self._bar.set_postfix_str(message, refresh=False)
        self._bar.refresh()

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def __enter__(self) -> ProgressBar:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class ProgressBars:
    """A progress factory (`fabslam.core.progress.ProgressFactory`): one bar per named stage,
    the previous stage's bar closed when the next one starts; as a context manager it closes
    the last bar on exit."""

    def __init__(self, enabled: bool) -> None:
        self._enabled = enabled
        self._bar: ProgressBar | None = None

    def __call__(self, stage: str) -> ProgressBar:
        self.close()
        self._bar = ProgressBar(stage, enabled=self._enabled)
        return self._bar

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def __enter__(self) -> ProgressBars:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """`--help` with every option's default appended, "(default: X)"; options without a
    default (None), flags and positionals get none, and list defaults read as typed."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if ("%(default)" in text or default is None or default is argparse.SUPPRESS
                or action.nargs == 0 or not action.option_strings):
            return text
        if isinstance(default, tuple | list):
            shown = " ".join(str(v) for v in default)
        else:
            shown = "%(default)s"
        return f"{text} (default: {shown})"


class ConfigDefault:
    """The argparse default of an option that overrides a field of a command's
    configuration: shown in `--help` as that field's default, and recognised by
    `resolve_config` as "not given" (the configuration file, if any, then decides).

    Args:
        section: the configuration section ("run", "places", "optimize").
        field: the dotted field path in it, e.g. "fabmap.match_threshold".
    """

    def __init__(self, section: str, field: str) -> None:
        self.section = section
        self.field = field

    def __str__(self) -> str:
        # Imported only when --help is formatted: the configs pull in the libraries.
        from fabslam.app.config import default_config

        value: Any = default_config(self.section)
        for name in self.field.split("."):
            value = getattr(value, name)
        return str(value)

    __repr__ = __str__


def given(value: object) -> Any:
    """The option's value if it was given on the command line, else None."""
    return None if isinstance(value, ConfigDefault) else value


def add_config_option(p: argparse.ArgumentParser, section: str) -> None:
    """The `--config FILE` option of a command reading configuration section `section`."""
    p.add_argument(
        "--config", type=Path, default=None, metavar="FILE",
        help=f"configuration file (YAML) whose '{section}:' section sets any of the settings "
        f"(`fabslam config --dump --command {section}` prints them all); options given on "
        "the command line override it",
    )


def resolve_config(args: argparse.Namespace, section: str,
                   overrides: Mapping[str, object]) -> Any:
    """The command's configuration: defaults, then the --config file, then the options given.

    Args:
        args: the parsed command line (with `config`).
        section: the configuration section.
        overrides: dotted field path -> option value; None or a `ConfigDefault` (not
            given) leave the field alone.

    Raises:
        ConfigError: a bad file (named, with the key path) or a value the config refuses.
    """
    from fabslam.app.config import command_config
    from fabslam.core.config import apply_dict

    config = command_config(section, args.config)
    nested: dict[str, Any] = {}
    for path, value in overrides.items():
        if given(value) is None:
            continue
        *parents, name = path.split(".")
        node = nested
        for parent in parents:
            node = node.setdefault(parent, {})
        node[name] = value
    return apply_dict(config, nested) if nested else config


def print_json(obj: object) -> None:
    """Print one JSON object on stdout."""
    # Imported here: jsonutil pulls in numpy, which `--help` and usage errors never need.
    from fabslam.core.jsonutil import dumps

    print(dumps(obj))


def positive_int(s: str) -> int:
    v = int(s)
    if v <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, found {s}")
    return v


def nonneg_int(s: str) -> int:
    v = int(s)
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, found {s}")
    return v


def positive_float(s: str) -> float:
    v = float(s)
    if not v > 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, found {s}")
    return v


Handler = Callable[[argparse.Namespace], int]


# sequences.FORMATS, spelled out so that building the parser imports no readers
# (OpenCV): `fabslam optimize` and `fabslam eval` start in a fraction of the time. A test
# keeps the two equal.
SEQUENCE_FORMATS = ("kitti", "euroc", "tum", "folder", "synthetic")


def usage_error(args: argparse.Namespace, message: str) -> SystemExit:
    print(f"fabslam: error: {message}", file=sys.stderr)
    return SystemExit(2)
