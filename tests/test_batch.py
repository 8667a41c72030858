"""`fabslam batch`: frontends on a real Dask LocalCluster (2 worker processes, no mocks), joins
in order; the batch map equals the sequential `run --map` map; a failing sequence; an
unreachable scheduler; a worker killed mid-task.

The cluster tests are slow (a tiny town of three drives, a cluster start of a few seconds
each); the unreachable scheduler is in the fast tier."""

from __future__ import annotations

import json
import os
import pickle
import shutil
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from appearance.features import FeatureConfig
from appearance.vocabulary import (
    VocabularyConfig,
    load_vocabulary,
    save_vocabulary,
    train_vocabulary,
)
from backend.maps.sessions import load_map
from fabslam.app.batch import frontend_task, map_differences, run_batch
from fabslam.app.pipeline import LoopConfig, RunConfig
from fabslam.app.run import run_into_map
from fabslam.app.vocab import train_vocabulary_from_images
from fabslam.cli.main import main
from fabslam.core.errors import ClusterError
from sequences.synthetic.generate import TownConfig, ensure_town

FEATURES = FeatureConfig(max_features=300, max_side=640)
CONFIG = RunConfig(loops=LoopConfig(features=FEATURES))
SMALL = {"width": 480, "height": 144, "write_depth": False}
UNREACHABLE = "tcp://127.0.0.1:1"  # port 1 (tcpmux): nothing listens there


@pytest.fixture(scope="module")
def world(tmp_path_factory, shared_town):
    """Two 40-frame drives around one block, a revisit of the first one's street, and a
    vocabulary learned on another town (the one `test_multisession` learns from)."""
    root = tmp_path_factory.mktemp("batch")
    town = ensure_town(root / "town", TownConfig(seed=3, n_sessions=2, n_frames=40, blocks=3,
                                                 **SMALL))
    other = shared_town(TownConfig(seed=4, n_sessions=1, n_frames=30, **SMALL))
    train_vocabulary_from_images([other / "sequences" / "00" / "image_0"], root / "vocab.npz",
                                 words=1000, features=FEATURES.max_features)
    vocab = load_vocabulary(root / "vocab.npz")
    drives = sorted((town / "sequences").iterdir())
    # A second, shorter recording of drive 00's street (its first 30 frames): the sessions
    # then close loops between them (the three drives alone start apart and share no street
    # within 40 frames).
    revisit = root / "revisit"
    for cam in ("image_0", "image_1"):
        (revisit / cam).mkdir(parents=True)
        for f in sorted((drives[0] / cam).glob("*.png"))[:30]:
            shutil.copy(f, revisit / cam / f.name)
    shutil.copy(drives[0] / "calib.txt", revisit / "calib.txt")
    times = (drives[0] / "times.txt").read_text().splitlines()[:30]
    (revisit / "times.txt").write_text("\n".join(times) + "\n")
    seqs = [str(drives[0]), str(revisit), str(drives[1])]
    return {"root": root, "seqs": seqs, "vocab_file": root / "vocab.npz", "vocab": vocab}


@pytest.fixture(scope="module")
def sequential_map(world):
    """The map of `fabslam run SEQ --map M` for the three drives, one after another."""
    out = world["root"] / "sequential"
    for s in world["seqs"]:
        run_into_map(s, out, CONFIG, vocabulary=world["vocab_file"])
    return load_map(out)


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file()}


@pytest.mark.slow
def test_frontend_task_returns_plain_arrays_without_gtsam(world) -> None:
    out = frontend_task(world["seqs"][0], world["vocab"], CONFIG)
    assert out.error == "" and out.session is not None and out.worker == ""
    blob = pickle.dumps(out)
    assert b"gtsam" not in blob  # nothing of the backend's types crosses to the driver
    assert len(out.session.vo.keyframes) == len(out.session.words) > 5
    assert out.seconds > 0 and out.cpu_seconds > 0


@pytest.mark.slow
def test_batch_on_two_local_workers_writes_the_sequential_map(world, sequential_map) -> None:
    out = world["root"] / "batch"
    calls: list[tuple[str, int, int]] = []
    report = run_batch(world["seqs"], out, CONFIG, vocabulary=world["vocab_file"], workers=2,
                       frontend_progress=lambda d, t, m="": calls.append(("front", d, t)),
                       join_progress=lambda d, t, m="": calls.append(("join", d, t)))
    assert report.ok and report.local_cluster and report.workers == 2
    assert [s.index for s in report.sessions] == [0, 1, 2]
    assert [s.sequence for s in report.sessions] == world["seqs"]  # joined in the given order
    assert all(s.worker.startswith("tcp://") and s.frontend_s > 0 and s.join_s > 0
               for s in report.sessions)
    assert ("front", 3, 3) in calls and calls[-1] == ("join", 3, 3)
    # the workers ran the frontends (their CPU counts them); the driver had run the
    # sequential map's OpenCV and BLAS work before (`sequential_map`): workers forked from
    # the driver then hung in their first task, those from the fork server do not
    assert report.workers_cpu_s is not None
    assert report.workers_cpu_s >= sum(s.frontend_cpu_s for s in report.sessions) > 0
    batch_map = load_map(out)
    # The drives share streets: the maps compared hold closures between sessions.
    assert any(c.accepted and c.query[0] != c.match[0] for c in sequential_map.loops)
    assert map_differences(batch_map, sequential_map, atol=1e-9) == []
    assert sum(c.accepted for c in batch_map.loops) == sum(c.accepted
                                                           for c in sequential_map.loops)
    assert report.components == sequential_map.components()


@pytest.mark.slow
def test_local_workers_keep_glibcs_malloc_thresholds_and_the_driver_its_environment(
        monkeypatch) -> None:
    """Dask's MALLOC_TRIM_THRESHOLD_ (65536) does not reach the local workers: with it,
    glibc's mmap threshold stays at 128 KiB and every image-sized array of a frontend is a
    fresh mmap (4.6x the page faults, a fifth more CPU, measured in `fabslam.app.cluster`).
    Regression (issue 14): the nanny's thread limits for its workers (OMP_NUM_THREADS=1, ...)
    stayed in the driver's own environment after the batch, so every process it started
    later had one thread per library."""
    from fabslam.app.cluster import dask_client

    for key in ("MALLOC_TRIM_THRESHOLD_", "OMP_NUM_THREADS", "MKL_NUM_THREADS",
                "OPENBLAS_NUM_THREADS"):
        monkeypatch.delenv(key, raising=False)
    with dask_client(1) as client:
        env = client.run(lambda: (os.environ.get("MALLOC_TRIM_THRESHOLD_"),
                                  os.environ.get("OMP_NUM_THREADS")))
    assert list(env.values()) == [(None, "1")]  # Dask's other settings stay in the workers
    assert [os.environ.get(key) for key in ("OMP_NUM_THREADS", "MKL_NUM_THREADS",
                                            "OPENBLAS_NUM_THREADS")] == [None, None, None]


@pytest.mark.slow
def test_a_failing_sequence_is_reported_the_others_join_exit_1(world, tmp_path, capsys
                                                               ) -> None:
    bad = tmp_path / "bad"
    shutil.copytree(world["seqs"][1], bad)
    (bad / "calib.txt").write_text("P0: 240 0 240\n")  # a projection row of 3 numbers, not 12
    seqs = [world["seqs"][0], str(bad), world["seqs"][2]]
    out = tmp_path / "map"
    # The first 12 frames of each drive: what is checked here is the failure's report and
    # that the others join, which needs no loops (the full drives' map is checked above).
    code = main(["-q", "batch", *seqs, "--map", str(out), "--vocab", str(world["vocab_file"]),
                 "--workers", "2", "--frames", "12"])
    captured = capsys.readouterr()
    assert code == 1
    report = json.loads(captured.out)
    assert report["joined"] == 2 and report["failed"] == 1
    failure = report["failures"][0]
    assert failure["sequence"] == str(bad) and failure["stage"] == "frontend"
    assert "calib.txt" in failure["message"] and failure["worker"].startswith("tcp://")
    assert [s["sequence"] for s in report["sessions"]] == [seqs[0], seqs[2]]
    assert "calib.txt" in captured.err and "1 of 3 sequences failed" in captured.err
    assert "Traceback" not in captured.err
    assert [s.name for s in load_map(out).sessions] == ["synth-00", "synth-01"]

    # Against an unreachable scheduler: a clear error before any work, the map untouched.
    before = _snapshot(out)
    t0 = time.perf_counter()
    with pytest.raises(ClusterError, match="cannot reach the Dask scheduler"):
        run_batch([world["seqs"][1]], out, CONFIG, scheduler=UNREACHABLE,
                  connect_timeout_s=1.0)
    assert time.perf_counter() - t0 < 30  # gave up at its timeout, not Dask's default
    assert _snapshot(out) == before


@pytest.mark.slow
def test_unreachable_scheduler_is_one_clear_error_before_any_work(tmp_path, capsys) -> None:
    rng = np.random.default_rng(0)
    sets = [rng.random((50, 128), dtype=np.float32) for _ in range(4)]
    vocab = train_vocabulary(sets, VocabularyConfig(n_words=20), "rootsift", rng)
    save_vocabulary(vocab, tmp_path / "vocab.npz")
    seq = tmp_path / "seq"  # never opened: the scheduler is checked first
    out = tmp_path / "map"
    code = main(["-q", "batch", str(seq), "--map", str(out), "--vocab",
                 str(tmp_path / "vocab.npz"), "--scheduler", UNREACHABLE])
    err = capsys.readouterr().err
    assert code == 1
    assert err.startswith(f"fabslam: error: {UNREACHABLE}: cannot reach the Dask scheduler")
    assert len(err.strip().splitlines()) == 1
    assert not out.exists()
    with pytest.raises(ClusterError, match="cannot reach"):
        run_batch([seq], out, vocabulary=tmp_path / "vocab.npz", scheduler="nonsense:xx",
                  connect_timeout_s=1.0)


def test_issue14_an_unreachable_scheduler_leaves_no_half_made_client() -> None:
    """Regression: the Client that failed to connect outlived the error in a reference cycle,
    and its __del__, run by the garbage collector in the middle of the next LocalCluster's
    start-up, waited for the loop lock that start-up held: the full suite hung in the
    killed-worker test that follows the unreachable-scheduler test."""
    import gc

    from distributed import Client

    from fabslam.app.cluster import dask_client

    def clients() -> int:
        return sum(1 for o in gc.get_objects() if isinstance(o, Client))

    gc.collect()
    before = clients()
    enabled = gc.isenabled()
    gc.disable()  # only the code under test may collect
    try:
        with pytest.raises(ClusterError, match="cannot reach the Dask scheduler"), \
                dask_client(scheduler=UNREACHABLE, connect_timeout_s=1.0):
            pass
        assert clients() == before
    finally:
        if enabled:
            gc.enable()


@pytest.mark.slow
@pytest.mark.parametrize("method", ["spawn", "fork"])
def test_a_worker_killed_mid_task_is_retried_and_the_map_is_the_same(world, sequential_map,
                                                                      tmp_path, method,
                                                                      monkeypatch) -> None:
    """A worker killed mid-task is restarted by its nanny, the task runs again; with worker
    processes spawned (`dask worker`) and forked (`run_batch`'s own local cluster, issue 14)."""
    import dask.config
    from distributed import Client, LocalCluster

    # Dask's own cluster below puts its nanny's settings (MALLOC_TRIM_THRESHOLD_, ...) into
    # this process's environment: none of them outlives the test.
    for name in ("MALLOC_TRIM_THRESHOLD_", "OMP_NUM_THREADS", "MKL_NUM_THREADS",
                 "OPENBLAS_NUM_THREADS"):
        if name in os.environ:
            monkeypatch.setenv(name, os.environ[name])  # restored as it was
        else:
            monkeypatch.delenv(name, raising=False)  # removed again
    killed: list[str] = []

    def kill_one_busy_worker(address: str, stop: threading.Event) -> None:
        """SIGKILL the process of the first worker seen running a frontend for 0.5 s."""
        with Client(address, timeout=10) as client:
            while not stop.is_set():
                busy = [w for w, keys in client.processing().items()
                        if any(str(k).startswith("fabslam-frontend") for k in keys)]
                if busy:
                    time.sleep(0.5)  # into the task, not at its start
                    pid = client.run(os.getpid, workers=busy[:1])[busy[0]]
                    os.kill(pid, signal.SIGKILL)
                    killed.append(busy[0])
                    return
                time.sleep(0.05)

    with dask.config.set({"distributed.worker.multiprocessing-method": method}), \
            LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                         dashboard_address=None) as cluster:
        stop = threading.Event()
        killer = threading.Thread(target=kill_one_busy_worker,
                                  args=(cluster.scheduler_address, stop), daemon=True)
        killer.start()
        try:
            report = run_batch(world["seqs"], tmp_path / "map", CONFIG,
                               vocabulary=world["vocab_file"],
                               scheduler=cluster.scheduler_address)
        finally:
            stop.set()
            killer.join(timeout=30)
    assert killed, "no frontend was seen running: nothing was killed"
    assert report.ok and not report.local_cluster
    assert len(report.sessions) == 3
    assert map_differences(load_map(tmp_path / "map"), sequential_map, atol=1e-9) == []

