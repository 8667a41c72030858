"""`fabslam demo` end to end on a short, small town (the default is 2 x 600 frames at 960x288),
and its plan: what is cached, what is made, the line it prints first."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from fabslam.app.demo import demo_town, describe_plan, plan_demo
from fabslam.app.pipeline import RunConfig
from fabslam.cli.main import main
from sequences.synthetic.generate import config_key

# 60 frames at half the default size: the smallest town whose sessions still track without
# loss and give the map every step (runs, map, export, evaluation, plots) to do.
SMALL = ["--frames", "60", "--width", "480", "--height", "144"]


@pytest.mark.slow
def test_demo_runs_everything_and_reports(tmp_path: Path, capsys) -> None:
    data, cache = tmp_path / "demo", tmp_path / "cache"
    argv = ["demo", "--data", str(data), "--cache", str(cache), *SMALL]
    assert main(argv) == 0
    captured = capsys.readouterr()
    table = captured.out
    assert "ATE VO (m)" in table and "map: components" in table
    first = captured.err.splitlines()[0]
    assert first.startswith("demo: render the town (2 x 60 stereo frames), train the vocabulary")
    out = data / "results"
    report = json.loads((out / "report.json").read_text())
    assert report["reused"] == {"town": False, "vocabulary": False}
    town = demo_town(0, 2, 60, 480, 144)
    assert Path(report["town"]) == cache / "towns" / config_key(town)
    assert not (data / "town").exists() and not (Path(report["town"]) / "depth").exists()
    assert [s["session"] for s in report["sessions"]] == ["00", "01"]
    assert [s["name"] for s in report["sessions"]] == ["synth-00", "synth-01"]
    for s in report["sessions"]:
        assert s["frames"] == 60 and s["lost_frames"] == 0
        assert s["ate_with_loops_m"] < 0.5
    for name in ("sessions/00/trajectory.kitti.txt", "sessions/01/plots/trajectory.png",
                 "map/map.json", "export/plots/map.png", "plots/precision_recall.png"):
        assert (out / name).is_file(), name
    assert report["map"]["closure_correctness"]["wrong"] == 0
    # A second demo, into another folder, takes the town and the vocabulary from the cache
    # and gives the same figures.
    again_dir = tmp_path / "again"
    assert main(["-q", "demo", "--data", str(again_dir), "--cache", str(cache), *SMALL]) == 0
    again = json.loads((again_dir / "results" / "report.json").read_text())
    assert again["reused"] == {"town": True, "vocabulary": True}
    assert again["town"] == report["town"]
    assert [s["ate_vo_only_m"] for s in again["sessions"]] == [
        s["ate_vo_only_m"] for s in report["sessions"]
    ]


def test_plan_says_what_is_made_and_where(tmp_path: Path) -> None:
    town, config = demo_town(), RunConfig()
    assert town.n_sessions == 2 and town.n_frames == 600 and not town.write_depth
    cached = plan_demo(tmp_path / "data", town, config, tmp_path / "cache")
    assert cached.town_dir == tmp_path / "cache" / "towns" / config_key(town)
    assert cached.render_town and cached.train_vocabulary
    line = describe_plan(cached, town)
    assert line.startswith("demo: render the town (2 x 600 stereo frames), train the vocabulary")
    assert "s on an idle 2-core machine" in line and "\n" not in line
    local = plan_demo(tmp_path / "data", town, config, None)
    assert local.town_dir == tmp_path / "data" / "town"
    assert local.vocab_path == tmp_path / "data" / "vocab.npz"
    # another seed or size is another cache folder; the default demo and its half-size
    # variant never share a town
    assert plan_demo(tmp_path, demo_town(seed=1), config, tmp_path).town_dir != cached.town_dir
    assert (plan_demo(tmp_path, demo_town(width=480, height=144), config, tmp_path).town_dir
            != cached.town_dir)


def test_sessions_run_in_parallel_only_with_a_core_to_spare(monkeypatch) -> None:
    import os

    from fabslam.app import sessionruns
    from fabslam.app.demo import session_workers

    monkeypatch.setattr(sessionruns, "idle_cores", lambda: 1.6)
    assert session_workers(2) == 2
    monkeypatch.setattr(sessionruns, "idle_cores", lambda: 0.3)
    assert session_workers(2) == 1
    assert session_workers(1) == 1
    # Where idle time cannot be read: the load average.
    monkeypatch.setattr(sessionruns, "idle_cores", lambda: None)
    monkeypatch.setattr(os, "cpu_count", lambda: 2)
    monkeypatch.setattr(os, "getloadavg", lambda: (0.4, 0.4, 0.4))
    assert session_workers(2) == 2
    monkeypatch.setattr(os, "getloadavg", lambda: (9.5, 9.0, 8.0))
    assert session_workers(2) == 1


def _stat(user: int, idle: int, iowait: int = 0) -> str:
    return (f"cpu  {user} 0 0 {idle} {iowait} 0 0 0 0 0\n"
            "cpu0 1 0 0 1 0 0 0 0 0 0\ncpu1 1 0 0 1 0 0 0 0 0 0\nintr 5 0\n")


def test_idle_cores_between_two_readings() -> None:
    from fabslam.app.sessionruns import idle_cores_between

    # 2 cores, 200 ticks passed: 150 idle (of which 20 waiting for I/O) -> 1.5 cores idle.
    assert idle_cores_between(_stat(100, 300, 10), _stat(150, 430, 30)) == pytest.approx(1.5)
    assert idle_cores_between(_stat(100, 300), _stat(300, 300)) == 0.0
    assert idle_cores_between(_stat(100, 300), _stat(100, 300)) is None  # no time passed
    assert idle_cores_between("garbage", _stat(100, 300)) is None
    assert idle_cores_between("", "") is None


def test_issue18_a_demo_right_after_another_runs_its_sessions_in_parallel(tmp_path,
                                                                         monkeypatch) -> None:
    """Regression: the 1-minute load average still counted the previous demo (~1.7 on an
    idle 2-core machine), so a second demo ran its sessions one after the other; the decision
    now reads the idle time of the moment, and the load average only where it cannot."""
    import os

    from fabslam.app import sessionruns

    stat = tmp_path / "stat"
    stat.write_text(_stat(1000, 1000))

    class Clock:  # the kernel's counters advance while idle_cores sleeps
        @staticmethod
        def sleep(seconds: float) -> None:
            stat.write_text(_stat(1010, 1190))  # 190 of 200 ticks idle

    monkeypatch.setattr(sessionruns, "time", Clock)
    monkeypatch.setattr(os, "getloadavg", lambda: (1.7, 1.2, 0.9))
    monkeypatch.setattr(os, "cpu_count", lambda: 2)
    assert sessionruns.idle_cores(0.5, stat) == pytest.approx(1.9)
    monkeypatch.setattr(sessionruns, "idle_cores", lambda: 1.9)
    assert sessionruns.session_workers(2) == 2
    monkeypatch.undo()
    assert sessionruns.idle_cores(0.0, tmp_path / "absent") is None


def test_idle_sample_counts_its_own_process_as_idle(tmp_path, monkeypatch) -> None:
    """The demo's idle-core sample starts before the CLI's imports (which fill its half
    second): the cores this process kept busy meanwhile are the ones it asks about, so they
    count as idle, and a sample that waited more than `max_s` is taken afresh."""
    from fabslam.app import sessionruns
    from fabslam.core import cpuidle

    stat = tmp_path / "stat"
    stat.write_text(_stat(1000, 1000))
    clock = {"wall": 100.0, "cpu": 10.0}

    class Clock:
        @staticmethod
        def perf_counter() -> float:
            return clock["wall"]

        @staticmethod
        def sleep(seconds: float) -> None:
            clock["wall"] += seconds

    monkeypatch.setattr(cpuidle, "time", Clock)
    monkeypatch.setattr(cpuidle, "_own_cpu_s", lambda: clock["cpu"])
    sample = cpuidle.IdleSample.start(stat)
    # 0.3 s of imports on one core (this process), the other core busy elsewhere: 200 ticks
    # of 2 cores, 60 idle, then the sample waits out its half second (idle: 40 more ticks)
    clock["wall"] += 0.3
    clock["cpu"] += 0.3
    stat.write_text(_stat(1160, 1040))
    assert sample.idle_cores() == pytest.approx(2 * 40 / 200 + 0.3 / 0.5)
    assert clock["wall"] == pytest.approx(100.5)  # slept only what was left of 0.5 s
    stat.write_text(_stat(1170, 1030))  # 0.3 cores idle + this process's 0.6: no spare core
    assert sessionruns.session_workers(2, sample) == 1
    stat.write_text(_stat(1150, 1050))  # 0.5 + 0.6: a core besides this process's session
    assert sessionruns.session_workers(2, sample) == 2
    # started long ago (a cold demo's render in between): half a second sampled afresh
    clock["wall"] += 10.0
    stat.write_text(_stat(1200, 1200))
    assert sample.idle_cores() is None  # the counters did not move over the fresh sample
    assert clock["wall"] == pytest.approx(100.5 + 10.0 + 0.5)
    assert cpuidle.IdleSample.start(tmp_path / "absent").idle_cores(0.0) is None
    with pytest.raises(ValueError, match="own_cpu_s"):
        cpuidle.IdleSample(None, 0.0, -1.0)


def test_demo_report_is_the_report_json_object() -> None:
    from fabslam.app.demo import DemoReport, summary_table

    map_entry = {"components": [[0]], "metrics": {"components": [{}]},
                 "closures": {"accepted": 3, "inter_session_accepted": 0},
                 "closure_correctness": {"correct": 3, "accepted_checked": 3}}
    session = {"session": "00", "name": "synth-00", "frames": 10, "keyframes": 4,
               "segments": 1, "loops_accepted": 3, "ate_vo_only_m": 0.2,
               "ate_with_loops_m": 0.1, "realtime_factor": 2.0}
    report = DemoReport("T", {}, "V", 50, (session,), ("no truth",),
                        {"town": True, "vocabulary": True}, 1, map_entry, None,
                        {"total": 3.0}, {"total": 5.0})
    d = report.as_dict()
    assert list(d) == ["town", "training_town", "vocabulary", "vocabulary_words", "sessions",
                       "skipped", "reused", "session_workers", "map", "timings_s", "cpu_s"]
    assert d["sessions"] == [session] and d["skipped"] == ["no truth"]
    with_pr = DemoReport(**{**report.__dict__, "place_recognition": {"overall": {}}})
    assert list(with_pr.as_dict())[9] == "place_recognition"
    assert summary_table(report) == summary_table(d)
    assert summary_table(report).endswith("total 3 s (5 s CPU)")
    with pytest.raises(ValueError, match="session_workers"):
        DemoReport(**{**report.__dict__, "session_workers": 0})
    with pytest.raises(ValueError, match="at least one session"):
        DemoReport(**{**report.__dict__, "sessions": ()})


def test_demo_bad_arguments_exit_2() -> None:
    for argv in (["demo", "--frames", "-5"], ["demo", "--sessions", "0"], ["demo", "--bogus"],
                 ["demo", "--width", "0"]):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 2


def _tiny_vocabulary(monkeypatch) -> None:
    """A vocabulary recipe small enough for a test: 10 training images (every third of 30
    frames), 200 words."""
    import fabslam.app.demo as demo

    monkeypatch.setattr(demo, "TRAIN_FRAMES", 30)
    monkeypatch.setattr(demo, "VOCABULARY_WORDS", 200)


@pytest.mark.slow
def test_vocabulary_made_beside_the_town_is_the_one_made_alone(tmp_path: Path,
                                                               monkeypatch) -> None:
    import numpy as np

    from appearance.vocabulary import load_vocabulary
    from fabslam.app.demo import _town_and_vocabulary
    from fabslam.core.progress import no_progress_factory

    _tiny_vocabulary(monkeypatch)
    town, config = demo_town(0, 1, 20, 480, 144), RunConfig()
    words = {}
    for workers in (2, 1):  # 2: side by side with the town; 1: one after the other
        plan = plan_demo(tmp_path, town, config, tmp_path / f"cache{workers}")
        assert plan.render_town and plan.train_vocabulary
        town_dir, vocab, _, _ = _town_and_vocabulary(plan, town, config, no_progress_factory,
                                                     workers)
        assert (town_dir / "synth.json").is_file()
        words[workers] = load_vocabulary(plan.vocab_path).words
        assert np.array_equal(vocab.words, words[workers])
    assert np.array_equal(words[2], words[1])


def test_a_failing_town_stops_the_vocabulary_beside_it(tmp_path: Path, monkeypatch) -> None:
    import threading

    import fabslam.app.demo as demo
    from fabslam.core.errors import DatasetError
    from fabslam.core.progress import no_progress_factory

    calls: list[int] = []
    started = threading.Event()

    def endless_vocabulary(path, train, features, seed, progress, workers=2):
        k = 0
        while True:  # stops only when its progress callback raises
            started.set()
            calls.append(k)
            progress(k, k + 1, "images")
            k += 1
            threading.Event().wait(0.001)

    def failing_town(out, config, progress=None, workers=2, force=False):
        started.wait(10.0)
        raise DatasetError(f"{out}: cannot write image")

    monkeypatch.setattr(demo, "demo_vocabulary", endless_vocabulary)
    monkeypatch.setattr(demo, "ensure_town", failing_town)
    town, config = demo_town(0, 1, 20, 480, 144), RunConfig()
    plan = plan_demo(tmp_path, town, config, tmp_path / "cache")
    with pytest.raises(DatasetError, match="cannot write image"):
        demo._town_and_vocabulary(plan, town, config, no_progress_factory, 2)
    n = len(calls)
    threading.Event().wait(0.05)
    assert n >= 1 and len(calls) == n  # the vocabulary thread has stopped
