"""What the benchmark scripts share: the repository on `sys.path` (a script is run as
`python benchmarks/NAME.py`, not installed), the shared data folder, the default sequence,
CPU timing and the machine's load.

Imported first by every script (`import _common`; benchmarks/ is the script's own folder on
`sys.path`), before any project module.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

T = TypeVar("T")


def data_dir() -> Path:
    """The shared real-data folder: $FABSLAM_DATA, else ../shared/data beside the repository
    (as the tests find it)."""
    return Path(os.environ.get("FABSLAM_DATA", REPO.parent / "shared" / "data"))


def kitti_sequence(name: str = "06") -> Path:
    """A KITTI odometry sequence folder of the shared data (06: the clip every VO row uses)."""
    return data_dir() / "kitti" / "sequences" / name


def add_sequences_argument(ap: argparse.ArgumentParser) -> None:
    """The positional SEQUENCE ... of the VO benchmarks, KITTI 06 by default."""
    ap.add_argument("sequences", nargs="*", type=Path, default=[kitti_sequence()],
                    help="sequence folders (default: $FABSLAM_DATA/kitti/sequences/06)")


def cpu_timed(fn: Callable[[], T]) -> tuple[T, float, float]:
    """`fn()` with this process's CPU seconds (all threads: what a loaded shared machine does
    not change) and wall seconds."""
    c0, w0 = time.process_time(), time.perf_counter()
    out = fn()
    return out, time.process_time() - c0, time.perf_counter() - w0


def load_1min() -> float:
    """The 1-minute load average, rounded (printed beside every speed figure)."""
    return round(os.getloadavg()[0], 2)
