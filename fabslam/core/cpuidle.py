"""How many cores other processes leave idle, from the kernel's CPU time counters (Linux
`/proc/stat`), measured over an interval the caller fills with its own work.

Standard library only: a command starts an `IdleSample` before its imports (~1.6 s of CPU
for the demo's) and reads it when it decides how many worker processes to start, so the
half second the sample needs costs no wall time. The caller's own CPU time over the
interval counts as idle: those cores are busy with the work that asks.
"""

from __future__ import annotations

import os
import re
import time
from dataclasses import dataclass
from pathlib import Path

# The kernel's counters advance in scheduler ticks (100 Hz): half a second averages over
# the scheduler's time slices (a few ms) and holds ~100 ticks of the two cores; over 5 s the
# start of the interval says little about the moment of the decision (the demo's town is
# rendered in between on a cold run), so a fresh half second is sampled instead.
MIN_SAMPLE_S = 0.5
MAX_SAMPLE_S = 5.0
PROC_STAT = Path("/proc/stat")


def idle_cores_between(before: str, after: str) -> float | None:
    """Idle cores between two readings of `/proc/stat` (its first, all-CPU line: user nice
    system idle iowait irq softirq steal ...; idle + iowait is idle) times the core count
    (its `cpuN` lines); None if the texts are not such readings or no time passed."""
    def totals(text: str) -> tuple[float, float, int]:
        lines = text.splitlines()
        fields = lines[0].split() if lines else []
        if len(fields) < 6 or fields[0] != "cpu":
            raise ValueError("no cpu line")
        ticks = [float(x) for x in fields[1:]]
        cores = sum(1 for line in lines[1:] if re.match(r"cpu\d+\s", line))
        return sum(ticks[:8]), ticks[3] + ticks[4], cores

    try:
        total0, idle0, cores = totals(before)
        total1, idle1, _ = totals(after)
    except ValueError:
        return None
    if total1 <= total0 or cores == 0:
        return None
    return cores * (idle1 - idle0) / (total1 - total0)


def _own_cpu_s() -> float:
    """User + system CPU seconds of this process, all its threads (not its children)."""
    t = os.times()
    return t.user + t.system


@dataclass(frozen=True)
class IdleSample:
    """The start of an idle-core measurement (`start`), read later (`idle_cores`).

    Attributes:
        stat: the `/proc/stat` text at the start, or None where it cannot be read.
        wall_s: `time.perf_counter()` at the start (s).
        own_cpu_s: this process's CPU seconds at the start (user + system).
        path: the counters' file (`/proc/stat`; a test's copy).
    """

    stat: str | None
    wall_s: float
    own_cpu_s: float
    path: Path = PROC_STAT

    def __post_init__(self) -> None:
        if self.own_cpu_s < 0:
            raise ValueError(f"own_cpu_s: expected >= 0, found {self.own_cpu_s}")

    @classmethod
    def start(cls, path: Path = PROC_STAT) -> IdleSample:
        """A sample starting now."""
        try:
            text: str | None = path.read_text()
        except OSError:
            text = None
        return cls(text, time.perf_counter(), _own_cpu_s(), path)

    def idle_cores(self, min_s: float = MIN_SAMPLE_S,
                   max_s: float = MAX_SAMPLE_S) -> float | None:
        """Cores idle since the start plus the cores this process kept busy meanwhile (what
        the other processes leave it); waits until `min_s` have passed, and samples `min_s`
        afresh when more than `max_s` have. None where the counters cannot be read.
        """
        elapsed = time.perf_counter() - self.wall_s
        if self.stat is None or elapsed > max_s:
            fresh = IdleSample.start(self.path)
            if fresh.stat is None:
                return None
            return fresh.idle_cores(min_s, max_s=float("inf"))
        if elapsed < min_s:
            time.sleep(min_s - elapsed)
        try:
            after = self.path.read_text()
        except OSError:
            return None
        wall, own = time.perf_counter() - self.wall_s, _own_cpu_s() - self.own_cpu_s
        idle = idle_cores_between(self.stat, after)
        if idle is None or wall <= 0:
            return None
        return idle + own / wall


__all__ = ["IdleSample", "MAX_SAMPLE_S", "MIN_SAMPLE_S", "idle_cores_between"]
