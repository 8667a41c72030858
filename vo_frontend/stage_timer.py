"""Time spent per stage of a frontend: wall and CPU seconds (of the calling thread), calls."""

from __future__ import annotations

import time


class StageTimer:
    """Wall and CPU time (of the calling thread) and calls per stage."""

    def __init__(self) -> None:
        self.s: dict[str, float] = {}
        self.cpu: dict[str, float] = {}
        self.calls: dict[str, int] = {}

    @staticmethod
    def now() -> tuple[float, float]:
        return time.perf_counter(), time.thread_time()

    def add(self, key: str, t0: tuple[float, float]) -> tuple[float, float]:
        t1 = self.now()
        self.s[key] = self.s.get(key, 0.0) + t1[0] - t0[0]
        self.cpu[key] = self.cpu.get(key, 0.0) + t1[1] - t0[1]
        self.calls[key] = self.calls.get(key, 0) + 1
        return t1

    def profile(self) -> dict[str, dict[str, float]]:
        return {k: {"wall_s": self.s[k], "cpu_s": self.cpu[k], "calls": self.calls[k]}
                for k in self.s}
