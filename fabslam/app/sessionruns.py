"""Several sessions' runs at once, results in order: the sessions of a town are independent
until a map joins them, so the demo runs them in parallel processes where a core is free
(`fabslam.app.demo`), each result exactly the one `fabslam run` gives on that session alone.
"""

from __future__ import annotations

import multiprocessing
import os
import time
from collections.abc import Callable, Generator
from concurrent.futures import ProcessPoolExecutor
from contextlib import closing
from pathlib import Path
from typing import TypeVar

import cv2

from appearance.vocabulary import Vocabulary
from fabslam.app.pipeline import RunConfig, RunResult, process_sequence
from fabslam.core.cpuidle import IdleSample, idle_cores_between
from fabslam.core.progress import Progress, ProgressFactory, no_progress
from sequences import open_sequence
from sequences.base import Sequence
from vo_frontend.threads import opencv_threads

# How a session's folder becomes a sequence: `open_sequence`, or any module-level function
# (it is pickled for the worker processes) giving the same images, e.g.
# `sequences.stacks.open_with_stacks`.
SequenceOpener = Callable[[Path], Sequence]

_T = TypeVar("_T")
# What is done with a session's result in the process that ran it, before it is handed back
# (`iter_session_outputs`): finish(session folder, its sequence, its result) -> a picklable
# value. A module-level function or a picklable object, like the opener.
SessionFinish = Callable[[Path, Sequence, RunResult], _T]


def session_workers(workers: int, sample: IdleSample | None = None) -> int:
    """How many sessions to run at once: `workers` when the machine has a core to spare for
    the second one (at least one core idle now: `sample.idle_cores()`, the idle cores since
    the caller started the sample, its own use counted as idle, or `idle_cores()`, half a
    second of sleep, without one; where neither can be read, the 1-minute load average at
    least one below the core count), else 1.

    A second session process pays only on an idle core: on a busy 2-core machine (load ~10,
    measured) it made the warm demo 19 % more CPU time (111 vs 94 s) and no quicker, since
    the extra worker's imports and both processes' BLAS threads compete for the same cores.
    The results do not depend on it (`run_sessions`).

    Why idle time now rather than the load average alone: the 1-minute average lags by
    about a minute, so a demo started right after another one (or after any minute of work)
    saw a load of ~1.7 on an idle 2-core machine and ran its sessions one after the other
    (measured: warm demo right after a cold one, 1 worker).
    """
    if workers <= 1:
        return 1
    idle = sample.idle_cores() if sample is not None else idle_cores()
    if idle is not None:
        return workers if idle >= 1.0 else 1
    try:
        load = os.getloadavg()[0]
    except OSError:  # not available on this platform
        return workers
    return workers if (os.cpu_count() or 1) - load >= 1.0 else 1


def idle_cores(sample_s: float = 0.5, stat: Path = Path("/proc/stat")) -> float | None:
    """Cores idle over the next `sample_s` seconds, from the kernel's CPU time counters
    (Linux `/proc/stat`); None where they cannot be read.

    Half a second: long enough to average over the scheduler's time slices (a few ms),
    short beside the demo's own start-up (~2 s of imports), which an `IdleSample` started
    before them overlaps (`session_workers`).
    """
    try:
        before = stat.read_text()
        time.sleep(sample_s)
        after = stat.read_text()
    except OSError:
        return None
    return idle_cores_between(before, after)


def _run_session_process(seq_dir: Path, config: RunConfig, vocab: Vocabulary,
                         open_seq: SequenceOpener, finish: SessionFinish[_T],
                         ) -> tuple[RunResult, _T]:
    """One session's `fabslam run` in a worker process (module level: it is pickled)."""
    cv2.setNumThreads(1)
    return _run_session(seq_dir, config, vocab, no_progress, open_seq, finish)


def _run_session(seq_dir: Path, config: RunConfig, vocab: Vocabulary, progress: Progress,
                 open_seq: SequenceOpener, finish: SessionFinish[_T]) -> tuple[RunResult, _T]:
    # OpenCV's RANSAC (the VO's PnP) draws from a per-thread global RNG; reset to its initial
    # state (seed 0 means that), every session's result is the one of `fabslam run` on it
    # alone, whichever process runs it and whatever ran before.
    cv2.setRNGSeed(0)
    seq = open_seq(seq_dir)
    result = process_sequence(seq, config, vocab, progress)
    return result, finish(seq_dir, seq, result)


def _nothing(seq_dir: Path, seq: Sequence, result: RunResult) -> None:
    return None


def run_sessions(seq_dirs: list[Path], config: RunConfig, vocab: Vocabulary,
                 progress: ProgressFactory, workers: int = 2,
                 open_seq: SequenceOpener = open_sequence) -> list[RunResult]:
    """`process_sequence` of every session, `workers` at a time, results in order
    (`iter_sessions`, collected)."""
    return list(iter_sessions(seq_dirs, config, vocab, progress, workers, open_seq))


def iter_sessions(seq_dirs: list[Path], config: RunConfig, vocab: Vocabulary,
                  progress: ProgressFactory, workers: int = 2,
                  open_seq: SequenceOpener = open_sequence) -> Generator[RunResult]:
    """`process_sequence` of every session, `workers` at a time, yielded in order
    (`iter_session_outputs` with nothing done after each run)."""
    with closing(iter_session_outputs(seq_dirs, config, vocab, progress, workers, open_seq,
                                      _nothing)) as runs:
        for result, _ in runs:
            yield result


def iter_session_outputs(
    seq_dirs: list[Path], config: RunConfig, vocab: Vocabulary, progress: ProgressFactory,
    workers: int, open_seq: SequenceOpener, finish: SessionFinish[_T],
) -> Generator[tuple[RunResult, _T]]:
    """`process_sequence` of every session, `workers` at a time, each result with what
    `finish` made of it in the process that ran it (e.g. its run folder written, its figures:
    in parallel, not after all runs), yielded in order.

    Sessions are independent until the map joins them, so they run in parallel: this process
    takes sessions 0, workers, 2 workers, ... (with a progress bar each), fresh worker
    processes (spawned, so no state is shared) the others. Each result is yielded as soon as
    it and those before it are done, so the caller writes session 0's outputs while the
    workers still run. Each result is the one a sequential run gives: the runs are seeded
    and depend on nothing else. (Spawned workers import the caller's main module again: a
    script calling this with workers > 1 needs the usual ``if __name__ == "__main__":``
    guard.) `open_seq` opens each session's folder (`SequenceOpener`).
    """
    if workers <= 1 or len(seq_dirs) <= 1:
        # One OpenCV thread for the whole run, as in the parallel case (the frontend sets it
        # for itself; FAB-MAP's verification, PnP and matching, would otherwise run on the
        # default pool): a session alone runs because no core is free, where a second thread
        # only waits for one. The results do not depend on it (the demo's trajectories,
        # graphs and loops are byte-identical either way, measured).
        with opencv_threads(1):
            for d in seq_dirs:
                yield _run_session(d, config, vocab, progress(f"session {d.name}"), open_seq,
                                   finish)
        return
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=workers - 1, mp_context=ctx) as pool:
        # BLAS keeps its default threads in the workers too: a single-threaded BLAS sums in
        # another order, and the runs would no longer equal sequential ones bit for bit
        futures = {k: pool.submit(_run_session_process, d, config, vocab, open_seq, finish)
                   for k, d in enumerate(seq_dirs) if k % workers}
        with opencv_threads(1):  # as in the workers: one session per core
            try:
                for k, d in enumerate(seq_dirs):
                    if k % workers == 0:
                        yield _run_session(d, config, vocab, progress(f"session {d.name}"),
                                           open_seq, finish)
                    else:
                        bar = progress(f"session {d.name} (in parallel)")
                        bar(0, 1)
                        result = futures[k].result()
                        bar(1, 1)
                        yield result
            except BaseException:
                for fut in futures.values():
                    fut.cancel()
                raise


__all__ = ["IdleSample", "SequenceOpener", "SessionFinish", "idle_cores", "idle_cores_between",
           "iter_session_outputs", "iter_sessions", "run_sessions", "session_workers"]
