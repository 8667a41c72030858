"""The Dask cluster a batch runs on (`fabslam.app.batch`): a local cluster of worker
processes forked from a fork server that imported fabslam once, quietened, or a client of a
scheduler given by address; and the workers' own figures (address, CPU time).
"""

from __future__ import annotations

import gc
import logging
import os
from collections.abc import Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING

from fabslam.core.errors import ClusterError

if TYPE_CHECKING:
    from distributed import Client

logger = logging.getLogger(__name__)

# Connecting to a scheduler given by address: a reachable scheduler answers within
# milliseconds on a LAN; a few seconds tell "nothing there" without a minute's hang (Dask's
# own default is 30 s).
CONNECT_TIMEOUT_S = 5.0

# A scheduler reached but with no worker yet (`dask worker` started after the batch): how long
# to wait for the first one before giving up with a clear error.
WORKER_WAIT_S = 30.0


def worker_address() -> str:
    """The address of the Dask worker this runs on; "" outside a worker."""
    try:
        from distributed import get_worker

        return str(get_worker().address)
    except (ImportError, ValueError):
        return ""


@contextmanager
def dask_client(
    workers: int = 2, scheduler: str | None = None,
    connect_timeout_s: float = CONNECT_TIMEOUT_S,
) -> Iterator[Client]:
    """A Dask client: of a new `LocalCluster` of `workers` single-threaded worker processes,
    or of the scheduler at `scheduler` (which must have at least one worker).

    Raises:
        ClusterError: the scheduler cannot be reached within `connect_timeout_s`, the address
            is malformed, or no worker joins it within `WORKER_WAIT_S`.
    """
    from distributed import Client, LocalCluster

    if scheduler is not None:
        reason: str | None = None
        try:
            client = Client(scheduler, timeout=connect_timeout_s)
        except (OSError, TimeoutError, ValueError, TypeError) as exc:
            reason = " ".join(str(exc).split())
        if reason is not None:
            # The half-made Client outlives its failed __init__ in a reference cycle; left to
            # the garbage collector, its __del__ stops its event loop whenever the collector
            # next runs, and when that is inside another Dask cluster's start-up (which holds
            # the loop lock the stop waits for) the process hangs: seen in the test suite, a
            # LocalCluster started after the unreachable-scheduler test. Collected here, at a
            # point where no loop is starting; the message carries the cause.
            gc.collect()
            raise ClusterError(f"{scheduler}: cannot reach the Dask scheduler within "
                               f"{connect_timeout_s:g} s ({reason}); start one with `dask "
                               "scheduler` and give its address, or leave out --scheduler "
                               "for a local cluster") from None
        with client:
            try:
                client.wait_for_workers(1, timeout=WORKER_WAIT_S)
            except (TimeoutError, OSError) as exc:
                raise ClusterError(f"{scheduler}: the Dask scheduler has no workers (none "
                                   f"joined within {WORKER_WAIT_S:g} s); start some with "
                                   f"`dask worker {scheduler}`") from exc
            yield client
        return
    import dask.config

    # No dashboard: no web server (and no port 8787 taken from another user) for a batch.
    # Worker processes forked from a fork server that imported the frontend once, rather than
    # spawned (a fresh interpreter per worker importing numpy, OpenCV, gtsam and fabslam
    # again) or forked from the driver (which may hold OpenCV's or OpenMP's thread pools,
    # whose threads a forked child lacks: a batch after a `run_into_map` in the same process
    # hung in its first task). Measured with 2 workers on the 2-core machine (2026-12-15):
    # start and stop of a spawned cluster 11-12 s wall and 5.0-5.8 s of CPU (load 17-20); from
    # the fork server 4.2 s and 2.1 s the first time in a process (the server's one
    # interpreter and imports), 0.4 s and 0.2 s after (load 11). Kept for as long as the
    # cluster lives, so that a worker restarted after a crash comes from the fork server too.
    method = _worker_start_method()
    with dask.config.set({"distributed.worker.multiprocessing-method": method, **QUIET_CLUSTER}):
        if method == "forkserver":
            _preload_fork_server()
        # Each nanny puts its pre-spawn environment (OMP_NUM_THREADS=1 and the other thread
        # limits meant for its worker) into the driver's own os.environ before it starts the
        # worker, and never takes it back: every process the driver starts after the batch
        # (a demo's session processes, a user's own pool) would inherit one thread per
        # library. The driver's values are put back when the cluster is gone.
        driver_env = {key: os.environ.get(key)
                      for key in dask.config.get("distributed.nanny.pre-spawn-environ")}
        try:
            with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                              dashboard_address=None, silence_logs=logging.ERROR) as cluster, \
                    Client(cluster) as client:
                yield client
        finally:
            for key, value in driver_env.items():
                if value is None:
                    os.environ.pop(key, None)
                else:
                    os.environ[key] = value


#: Dask settings of the local cluster: its periodic work, which the sequential `run --map`
#: does not have, slowed down or off. Dask's defaults poll the event loop's latency every
#: 20 ms (`tick`: only for "event loop unresponsive" warnings), sample every worker's stack
#: every 10 ms (the dashboard's profiler, also while a frontend runs), read the workers'
#: memory every 100 ms and system figures every 500 ms (for the dashboard). Measured on the
#: 2-core machine at load 15-16 (2026-12-15), 2 idle workers over 15 s: 0.81 s of worker
#: and 0.55 s of driver CPU with the defaults, 0.10 s and 0.11 s with these, over a batch of
#: 140 s some 10 s of CPU. Memory is still watched, once a second (a frontend's memory grows
#: over seconds, not milliseconds).
QUIET_CLUSTER = {
    "distributed.admin.tick.interval": "1s",
    "distributed.admin.system-monitor.interval": "5s",
    "distributed.worker.memory.monitor-interval": "1s",
    "distributed.worker.profile.enabled": False,
    # glibc's own malloc thresholds in the workers, not Dask's MALLOC_TRIM_THRESHOLD_=65536
    # (its nanny puts it in the environment the fork server, and so every worker, starts
    # with). Any explicit trim threshold also fixes glibc's mmap threshold at 128 KiB (it
    # then no longer grows to the sizes a program frees), so that every image-sized array a
    # frontend allocates (a 480x144 float32 image is 270 KiB) is a fresh mmap whose pages are
    # faulted in and zeroed again. Measured on the benchmark's 8 frontends (2026-12-15,
    # load ~20): 23.5 s user + 6.1 s system CPU and 3.0 M page faults in 2 workers with
    # Dask's setting, against 23.9 s + 1.7 s and 0.65 M in one process (glibc's defaults).
    # The frontend's memory is a few hundred MB for seconds, returned when the task ends: the
    # trimming that setting buys (for long-lived workers holding many small objects) is
    # not needed here. A MALLOC_TRIM_THRESHOLD_ already in the driver's environment when the
    # fork server starts (the user's own, or one a Dask cluster with Dask's defaults put
    # there earlier in the same process: the nanny sets it in its own process) is kept.
    "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None,
}

#: What the fork server imports before it forks the local cluster's workers: the frontend
#: task's module and, through it, numpy, OpenCV, gtsam and the rest of fabslam.
WORKER_PRELOAD = ("distributed", "fabslam.app.batch")


def _worker_start_method() -> str:
    """How the local cluster starts its worker processes: "forkserver" where the platform
    has it (Linux, macOS), else "spawn"."""
    import multiprocessing

    return "forkserver" if "forkserver" in multiprocessing.get_all_start_methods() else "spawn"


def _preload_fork_server() -> None:
    """Have the fork server import `WORKER_PRELOAD` when it starts (no effect once it runs:
    it then has them from an earlier batch of this process)."""
    from distributed.utils import get_mp_context

    # Dask sets its own preload list the first time it makes the context; ours replaces it
    # (numpy and the rest come with fabslam).
    get_mp_context().set_forkserver_preload(list(WORKER_PRELOAD))


def _process_cpu_s() -> float:
    """CPU time of this process and its waited-for children (s): run on each worker."""
    import resource

    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def workers_cpu_s(client: Client) -> float | None:
    """The summed CPU time of the client's worker processes, or None if they do not answer
    (a report figure, never a reason to fail a batch whose map is written)."""
    try:
        return float(sum(client.run(_process_cpu_s).values()))
    except Exception as exc:  # a lost worker, a closed comm: the figure is left out
        logger.info("worker CPU times not read: %s", exc)
        return None
