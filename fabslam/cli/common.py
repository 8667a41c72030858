"""Pieces every command shares: progress bars, JSON output, argument types."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

logger = logging.getLogger("fabslam")


class ProgressBar:
    """A `fabslam.core.progress.Progress` callback drawing a tqdm bar on a terminal (stderr); as a
    context manager it closes the bar on exit."""

    def __init__(self, desc: str, enabled: bool) -> None:
        self._desc = desc
        self._enabled = enabled and sys.stderr.isatty()
        self._bar: Any = None  # a tqdm bar once drawn (tqdm is imported lazily)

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

    def __enter__(self) -> ProgressBar:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def check_plot(path: Path | None) -> None:
    """Refuse an unsupported figure suffix before any work is done."""
    if path is not None:
        from backend.evaluation.plots import image_format

        image_format(path)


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
