"""`fabslam batch` as a library call: many sequences into one map, their frontends in parallel.

    run_batch(sequences, map_dir, config, vocabulary=..., workers=2)       on this machine
    run_batch(sequences, map_dir, config, scheduler="tcp://host:8786")     on a Dask cluster

Each sequence's frontend (VO, keyframe features, appearance words: everything of a session
that needs only its own images) runs as one Dask task and comes back as the `Session` record
the map stores: plain numpy arrays and frozen dataclasses, no gtsam object (gtsam stays in
`backend/`, and it is the driver that optimises). The sessions then join the map in the driver,
one after another in the order given, each join exactly the one `fabslam run --map` makes
(`multisession.join_session`) and each written atomically under the map's lock
(`backend.maps.sessions.update_map`): a batch interrupted after k joins leaves a map of those k
sessions, and the map is the one the same `run --map` commands, run one after another, write.

Why Dask (`dask.distributed`) rather than Ray: it is pure Python and installs with pip (no
daemon, no binary wheel of its own, no object-store service); a `LocalCluster` of worker
processes runs on one laptop and the same `Client` code runs against a scheduler address on a
cluster (`dask scheduler` + `dask worker` by hand, or any deployment); futures are the model
the driver needs (submit all, join in order as they arrive), and a worker that dies mid-task
has its task rescheduled on another worker (`distributed.scheduler.allowed-failures`, 3 by
default), without anything of ours. Ray would bring a raylet daemon and an object store per
node for what is here a few dozen tasks of seconds to minutes each.

Worker processes run one thread each (`threads_per_worker=1`), and their BLAS and OpenCV pools
one thread too: Dask's nanny sets OMP/OPENBLAS/MKL_NUM_THREADS=1 before a worker starts, and
the task runs inside `vo_frontend.threads.frontend_threads` (OpenCV and threadpoolctl), so N
workers use N cores rather than N times the machine.

What a batch adds to the same `run --map` commands, and what is done about it (issue 14):
the local cluster's worker processes are forked from a fork server that imported fabslam
once (not a fresh interpreter importing numpy, OpenCV, gtsam and fabslam per worker); the
vocabulary goes to each worker once (`scatter(broadcast=True)`), not with every task; and
the driver keeps the map between its joins (`MapReadCache`): each join still reads the map
under its lock, but only the files that changed since its own last write (another writer's
session is read, so none is lost), and the join of session k runs while the frontends of
k+1, ... run.

`--refine` (pycolmap) and `--cloud` are not part of a batch task: the dense cloud of a map is
`fabslam export MAP --out DIR --cloud` over the joined map (`export.export_map_folder`).
"""

from __future__ import annotations

import logging
import os
import secrets
import time
from collections.abc import Sequence
from contextlib import suppress
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from appearance.vocabulary import Vocabulary, load_vocabulary
from backend.maps.sessions import (
    MapReadCache,
    Session,
    SessionMap,
    is_map,
    read_map_meta,
    update_map,
)
from fabslam.app.cluster import CONNECT_TIMEOUT_S, dask_client, worker_address, workers_cpu_s
from fabslam.app.multisession import MapUpdate, join_session, same_vocabulary, session_from_sequence
from fabslam.app.pipeline import RunConfig
from fabslam.app.run import MapMetrics, map_accuracy, open_input
from fabslam.core.camera import StereoCamera
from fabslam.core.config import to_dict
from fabslam.core.errors import ConfigError, FabslamError, MapError, OutputError
from fabslam.core.progress import Progress, no_progress
from vo_frontend.threads import frontend_threads

if TYPE_CHECKING:
    pass

logger = logging.getLogger(__name__)

#: Stage of a batch at which a sequence failed.
FailureStage = Literal["frontend", "join"]


@dataclass(frozen=True)
class FrontendOutcome:
    """What one frontend task returns (pickled back to the driver).

    Attributes:
        sequence: the sequence path as given.
        session: the session record, or None when the frontend failed.
        camera: the sequence's stereo calibration (None when it failed before reading it).
        error: the failure's one-line message ("" when it succeeded).
        worker: address of the Dask worker that ran the task ("" outside a worker).
        seconds: wall time of the task in its worker (s).
        cpu_seconds: CPU time of the worker process over the task (s).
    """

    sequence: str
    session: Session | None
    camera: StereoCamera | None
    error: str
    worker: str
    seconds: float
    cpu_seconds: float

    def __post_init__(self) -> None:
        if (self.session is None) == (not self.error):
            raise ValueError("FrontendOutcome: exactly one of session and error must be set")


@dataclass(frozen=True)
class BatchSession:
    """One sequence of a batch that joined the map.

    Attributes:
        sequence: the sequence path as given.
        name: the session's name in the map.
        index: its session number in the map.
        worker: address of the Dask worker whose frontend produced it.
        frontend_s: wall time of the frontend task on that worker (s).
        frontend_cpu_s: CPU time of the worker process over that task (s).
        join_s: wall time of the join in the driver: read the map, place queries,
            verification, PCM and optimisation, write the map (s).
        keyframes_in_map: graph vertices after the join.
        loops_in_map: verified closures in the map after the join (what PCM judges).
        update: the join's report (as `fabslam run --map` gives it).
    """

    sequence: str
    name: str
    index: int
    worker: str
    frontend_s: float
    frontend_cpu_s: float
    join_s: float
    keyframes_in_map: int
    loops_in_map: int
    update: MapUpdate

    def as_dict(self) -> dict[str, Any]:
        return {"sequence": self.sequence, "name": self.name, "index": self.index,
                "worker": self.worker, "frontend_s": self.frontend_s,
                "frontend_cpu_s": self.frontend_cpu_s, "join_s": self.join_s,
                "keyframes_in_map": self.keyframes_in_map, "loops_in_map": self.loops_in_map,
                "new_verified": self.update.new_verified,
                "join_timings_s": dict(self.update.timings_s)}


@dataclass(frozen=True)
class BatchFailure:
    """A sequence that did not join: where it failed and why (the error's message)."""

    sequence: str
    stage: FailureStage
    message: str
    worker: str = ""

    def as_dict(self) -> dict[str, Any]:
        return {"sequence": self.sequence, "stage": self.stage, "message": self.message,
                "worker": self.worker}


@dataclass(frozen=True)
class BatchReport:
    """What `run_batch` did: the JSON `fabslam batch` prints.

    Attributes:
        map: the map folder.
        scheduler: the Dask scheduler's address (a local cluster's too).
        local_cluster: whether the batch started its own `LocalCluster`.
        workers: Dask workers the scheduler had when the tasks were submitted.
        sessions: the sequences that joined, in the order they joined.
        failures: the sequences that did not, with their messages.
        components: sessions joined by accepted closures, after the last join.
        seconds: wall time of the whole batch, cluster start-up included (s).
        metrics: `run.map_accuracy` of the final map (last joined session and the whole
            map), when ground truth exists and something joined.
        config: the resolved run configuration.
        workers_cpu_s: CPU time of the worker processes since they started, summed over
            the workers, read just before the batch let go of them (s); None when they could
            not be asked. With `scheduler`, it counts whatever else those workers ran.
    """

    map: Path
    scheduler: str
    local_cluster: bool
    workers: int
    sessions: tuple[BatchSession, ...]
    failures: tuple[BatchFailure, ...]
    components: list[list[int]]
    seconds: float
    metrics: MapMetrics | None
    config: RunConfig = field(default_factory=RunConfig)
    workers_cpu_s: float | None = None

    @property
    def ok(self) -> bool:
        """True when every sequence joined."""
        return not self.failures

    def as_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "map": str(self.map), "scheduler": self.scheduler,
            "local_cluster": self.local_cluster, "workers": self.workers,
            "joined": len(self.sessions), "failed": len(self.failures),
            "sessions": [s.as_dict() for s in self.sessions],
            "failures": [f.as_dict() for f in self.failures],
            "components": self.components, "seconds": self.seconds,
            "workers_cpu_s": self.workers_cpu_s,
        }
        if self.metrics is not None:
            out["metrics"] = self.metrics.as_dict()
        out["config"] = {"run": to_dict(self.config)}
        return out


def frontend_task(
    sequence: str, vocabulary: Vocabulary, config: RunConfig, fmt: str | None = None,
    frames: int | None = None,
) -> FrontendOutcome:
    """One sequence's frontend as a map session: what a batch's worker runs.

    Expected failures (a missing or malformed sequence, a bad calibration, unreadable images:
    `FabslamError` and OS errors) come back as the outcome's `error` instead of raising, so
    that Dask does not run a task again that would only fail again; a worker that dies is
    another matter (the scheduler reschedules its task).

    Args:
        sequence: the sequence folder (as the worker sees the file system).
        vocabulary: the map's vocabulary (the words of every keyframe).
        config: run settings.
        fmt: force the sequence format.
        frames: only the first N frames.
    """
    t0, c0 = time.perf_counter(), time.process_time()
    worker = worker_address()
    try:
        with frontend_threads():
            seq = open_input(sequence, fmt, frames)
            if not isinstance(seq.camera, StereoCamera) or config.camera == "mono":
                raise MapError(f"{seq.root}: a map needs metric sessions from rectified stereo "
                               "(monocular sessions have no common scale without Sim(3) "
                               "closures)")
            session = session_from_sequence(seq, vocabulary, config, no_progress)
    except (FabslamError, OSError) as exc:
        message = str(exc) if isinstance(exc, FabslamError) else f"{sequence}: {exc}"
        return FrontendOutcome(sequence, None, None, " ".join(message.split()), worker,
                               time.perf_counter() - t0, time.process_time() - c0)
    return FrontendOutcome(sequence, session, seq.camera, "", worker,
                           time.perf_counter() - t0, time.process_time() - c0)


def _initial_vocabulary(map_dir: Path, vocabulary: str | Path | None) -> Vocabulary:
    """The vocabulary the sessions are quantised with: the map's if it exists, else the
    given file's (checked before any work)."""
    if is_map(map_dir):
        if vocabulary is not None:
            logger.warning("--vocab ignored: the map keeps the vocabulary it was built with")
        read_map_meta(map_dir)  # format and version checked before any work
        return load_vocabulary(map_dir / "vocabulary.npz")
    if os.path.lexists(map_dir) and not (map_dir.is_dir() and not any(map_dir.iterdir())):
        raise MapError(f"{map_dir}: exists and is not a fabslam map (no map.json)")
    if vocabulary is None:
        raise MapError("a new map needs a vocabulary: give --vocab FILE "
                       "(train one with `fabslam vocab train`)")
    return load_vocabulary(vocabulary)


def run_batch(
    sequences: Sequence[str | Path],
    map_dir: str | Path,
    config: RunConfig | None = None,
    *,
    vocabulary: str | Path | None = None,
    workers: int = 2,
    scheduler: str | None = None,
    fmt: str | None = None,
    frames: int | None = None,
    wait: bool = True,
    frontend_progress: Progress = no_progress,
    join_progress: Progress = no_progress,
    connect_timeout_s: float = CONNECT_TIMEOUT_S,
) -> BatchReport:
    """Add many sequences to a map (or create it): frontends as Dask tasks, joins in order.

    Args:
        sequences: the sequence folders, in the order their sessions join. With a
            `scheduler`, the paths must be valid on the workers' machines.
        map_dir: the map folder: created (absent or empty), or a map the sessions join;
            written atomically after every join.
        config: run settings (default `RunConfig()`), the same for every sequence.
        vocabulary: the vocabulary a new map keeps (required then; ignored, with a warning,
            for an existing map, which keeps its own).
        workers: worker processes of the local cluster (ignored with `scheduler`).
        scheduler: address of a running Dask scheduler ("tcp://host:8786"), or None for a
            local cluster started for this batch.
        fmt: force the sequence format.
        frames: only the first N frames of every sequence.
        wait: another process writing the map (holding its lock): wait for it, or fail.
        frontend_progress: callback over frontend tasks done.
        join_progress: callback over sequences joined (or failed).
        connect_timeout_s: how long to try reaching `scheduler`.

    Returns:
        The report: per joined session its worker and timings, the failures with their
        messages. A sequence that fails (in its worker, or at its join: a calibration that
        differs from the map's, a recording the map holds already) is reported and the
        others still join.

    Raises:
        ConfigError: no sequences, or `workers` < 1.
        MapError: `map_dir` is something else than a map, or a new map without a
            vocabulary; before any work.
        ClusterError: the scheduler cannot be reached, or has no workers; before any work
            (the map is untouched).
        OutputError: the map is locked by another writer (and not `wait`), or not writable.
    """
    config = config or RunConfig()
    if not sequences:
        raise ConfigError("batch: no sequences given")
    if workers < 1:
        raise ConfigError(f"batch: workers must be >= 1, found {workers}")
    t_start = time.perf_counter()
    map_dir = Path(map_dir)
    vocab = _initial_vocabulary(map_dir, vocabulary)
    paths = [str(s) for s in sequences]
    joined: list[BatchSession] = []
    failures: list[BatchFailure] = []
    last: tuple[SessionMap, int] | None = None
    # The map as this batch last wrote it: each join reads only what changed since (nothing,
    # unless another writer added a session meanwhile), still under the map's lock.
    cache = MapReadCache()
    with dask_client(workers, scheduler, connect_timeout_s) as client:
        address = str(client.scheduler.address)
        n_workers = len(client.scheduler_info()["workers"])
        logger.info("batch of %d sequences on %s (%d workers)", len(paths), address, n_workers)
        from distributed import wait as dask_wait

        # One copy of the vocabulary per worker, not one per task.
        vocab_future = client.scatter(vocab, broadcast=True, hash=False)
        token = secrets.token_hex(4)
        # Absolute paths: a worker's working folder need not be the driver's (with a shared
        # file system the same absolute path names the same sequence on every machine).
        futures = [client.submit(frontend_task, str(Path(p).absolute()), vocab_future, config,
                                 fmt, frames, key=f"fabslam-frontend-{token}-{i}", pure=False)
                   for i, p in enumerate(paths)]
        n = len(futures)
        frontend_progress(0, n, "")
        join_progress(0, n, "")
        for i, future in enumerate(futures):
            while not future.done():
                pending = [f for f in futures if not f.done()]
                with suppress(TimeoutError):  # a second without news: report and wait on
                    dask_wait(pending, timeout=1.0, return_when="FIRST_COMPLETED")
                frontend_progress(sum(f.done() for f in futures), n, "")
            frontend_progress(sum(f.done() for f in futures), n, "")
            outcome = _outcome(future, paths[i])
            future.release()  # the session's arrays leave the worker's memory
            if outcome.session is None or outcome.camera is None:
                logger.warning("%s: frontend failed on %s: %s", paths[i],
                               outcome.worker or "?", outcome.error)
                failures.append(BatchFailure(paths[i], "frontend", outcome.error,
                                             outcome.worker))
            else:
                try:
                    record, smap = _join_one(map_dir, paths[i], outcome, vocab, config, wait,
                                             cache)
                except OutputError:
                    raise  # the map cannot be written (locked, read-only, full): no join can
                except FabslamError as exc:  # this session's join: refused, or it failed
                    logger.warning("%s: not joined: %s", paths[i], exc)
                    failures.append(BatchFailure(paths[i], "join", " ".join(str(exc).split()),
                                                 outcome.worker))
                else:
                    joined.append(record)
                    last = (smap, record.index)
            join_progress(i + 1, n, f"{len(joined)} joined, {len(failures)} failed")
        workers_cpu = workers_cpu_s(client)
    final_map = last[0] if last else None
    return BatchReport(
        map=map_dir, scheduler=address, local_cluster=scheduler is None, workers=n_workers,
        sessions=tuple(joined), failures=tuple(failures),
        components=final_map.components() if final_map is not None else [],
        seconds=time.perf_counter() - t_start,
        metrics=map_accuracy(*last) if last else None, config=config,
        workers_cpu_s=workers_cpu,
    )


def _outcome(future: Any, sequence: str) -> FrontendOutcome:
    """The task's outcome; a task that raised (a bug, or a worker lost more often than the
    scheduler allows) becomes a failed outcome naming the error."""
    try:
        outcome = future.result()
    except Exception as exc:  # anything a task can raise, reported as that sequence's failure
        return FrontendOutcome(sequence, None, None,
                               f"{sequence}: {type(exc).__name__}: {' '.join(str(exc).split())}",
                               "", 0.0, 0.0)
    assert isinstance(outcome, FrontendOutcome)
    return outcome


def _join_one(
    map_dir: Path, sequence: str, outcome: FrontendOutcome, vocab: Vocabulary,
    config: RunConfig, wait: bool, cache: MapReadCache | None = None,
) -> tuple[BatchSession, SessionMap]:
    """Join one frontend's session to the map on disk (read, join, write under the lock;
    session files `cache` holds unchanged are not read again)."""
    assert outcome.session is not None and outcome.camera is not None
    session, camera = outcome.session, outcome.camera

    def add(smap: SessionMap | None) -> tuple[SessionMap, MapUpdate]:
        if smap is not None and not same_vocabulary(smap.vocabulary, vocab):
            raise MapError(f"{map_dir}: the map's vocabulary changed while the batch ran "
                           "(another writer rebuilt it); the session's words do not fit it")
        return join_session(smap, session, camera, vocab, config)

    t0 = time.perf_counter()
    # The join runs beside the busy workers: OpenCV's and BLAS's pools one thread, as in the
    # workers (their threads would wait for cores the workers hold; `vo_frontend.threads`).
    with frontend_threads():
        smap, update = update_map(map_dir, add, wait=wait, cache=cache)
    join_s = time.perf_counter() - t0
    index = len(smap.sessions) - 1
    record = BatchSession(
        sequence=sequence, name=session.name, index=index, worker=outcome.worker,
        frontend_s=outcome.seconds, frontend_cpu_s=outcome.cpu_seconds, join_s=join_s,
        keyframes_in_map=update.keyframes_in_map,
        loops_in_map=sum(c.verified for c in smap.loops), update=update)
    return record, smap


def map_differences(a: SessionMap, b: SessionMap, atol: float = 1e-9) -> list[str]:
    """How two maps differ: sessions, accepted closures, keyframe poses; empty when the same.

    Args:
        a, b: the maps.
        atol: largest difference of any pose matrix element (m for translations) allowed.

    Returns:
        One text per difference found (e.g. "accepted closures differ: 3 only in the first").
    """
    out = []
    names = ([s.name for s in a.sessions], [s.name for s in b.sessions])
    if names[0] != names[1]:
        out.append(f"sessions differ: {names[0]} vs {names[1]}")
    acc = [{(c.query, c.match) for c in m.loops if c.accepted} for m in (a, b)]
    if acc[0] != acc[1]:
        out.append(f"accepted closures differ: {len(acc[0] - acc[1])} only in the first, "
                   f"{len(acc[1] - acc[0])} only in the second")
    ka = list(zip(a.graph.sessions.tolist(), a.graph.indices.tolist(), strict=True))
    kb = list(zip(b.graph.sessions.tolist(), b.graph.indices.tolist(), strict=True))
    if ka != kb:
        out.append(f"graph vertices differ ({len(ka)} vs {len(kb)})")
    else:
        d = float(np.max(np.abs(a.graph.T_w_x - b.graph.T_w_x))) if ka else 0.0
        if not d <= atol:
            out.append(f"keyframe poses differ by up to {d:.3g} (allowed {atol:g})")
    return out
