"""Atomic outputs: the gap-free folder switch, leftovers of killed writers, the output guard
(`--out` never replaces what fabslam did not write) and the per-path writer lock."""

from __future__ import annotations

import errno
import logging
import multiprocessing
import os
import threading
from pathlib import Path

import pytest

from fabslam.core import atomic
from fabslam.core.atomic import (
    MARKER,
    atomic_directory,
    check_output_dir,
    clean_leftovers,
    path_lock,
    write_text_atomic,
)
from fabslam.core.errors import OutputError

FORK = multiprocessing.get_context("fork")


def _write(path: Path, text: str, kind: str | None = "run") -> None:
    with atomic_directory(path, kind=kind) as tmp:
        (tmp / "a.txt").write_text(text)


def _siblings(path: Path) -> list[str]:
    return sorted(p.name for p in path.parent.iterdir() if p.name != path.name)


def test_exchange_swaps_two_folders_in_one_step(tmp_path: Path) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir()
    b.mkdir()
    (a / "x").write_text("a")
    (b / "x").write_text("b")
    if not atomic._exchange(a, b):
        pytest.skip("this kernel or file system has no renameat2(RENAME_EXCHANGE)")
    assert (a / "x").read_text() == "b" and (b / "x").read_text() == "a"


def test_replace_keeps_nothing_but_the_new_version(tmp_path: Path) -> None:
    out = tmp_path / "out"
    _write(out, "old")
    _write(out, "new")
    assert (out / "a.txt").read_text() == "new"
    assert (out / MARKER).is_file()
    assert _siblings(out) == []


def test_fallback_two_renames_when_exchange_is_missing(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setattr(atomic, "_exchange", lambda a, b: False)
    out = tmp_path / "out"
    _write(out, "old")
    _write(out, "new")
    assert (out / "a.txt").read_text() == "new"
    assert _siblings(out) == []


def test_failed_body_leaves_the_previous_version(tmp_path: Path) -> None:
    out = tmp_path / "out"
    _write(out, "old")
    with pytest.raises(RuntimeError), atomic_directory(out, kind="run") as tmp:
        (tmp / "a.txt").write_text("half")
        raise RuntimeError("boom")
    assert (out / "a.txt").read_text() == "old"
    assert _siblings(out) == []


def _kill_at(step: int, path: Path, fallback: bool) -> None:
    """Child: write `path` and die (os._exit, no cleanup) before the step-th file-system call."""
    calls = [0]
    if fallback:
        atomic._exchange = lambda a, b: False

    def wrap(fn):
        def inner(*a, **k):
            if calls[0] == step:
                os._exit(137)
            calls[0] += 1
            return fn(*a, **k)
        return inner

    for name in ("mkdir", "open", "fsync", "chmod", "replace", "rename", "unlink", "rmdir"):
        setattr(os, name, wrap(getattr(os, name)))
    atomic._exchange = wrap(atomic._exchange)
    with atomic_directory(path, kind="run") as tmp:
        (tmp / "a.txt").write_text("new")
        (tmp / "sub").mkdir()
        write_text_atomic(tmp / "sub" / "b.txt", "new")
    os._exit(0)


@pytest.mark.parametrize("fallback", [False, True], ids=["exchange", "two-renames"])
def test_regression_kill_between_any_two_steps_leaves_old_or_new(tmp_path: Path,
                                                                 fallback: bool) -> None:
    out = tmp_path / "out"
    steps = 0
    for step in range(200):
        _write(out, "old")
        p = FORK.Process(target=_kill_at, args=(step, out, fallback))
        p.start()
        p.join()
        if fallback:
            # Two renames have a gap; the next open puts the old version back.
            clean_leftovers(out)
        # Whatever the step, the path holds one complete version (never nothing).
        assert (out / "a.txt").read_text() in ("old", "new"), step
        if p.exitcode == 0:
            assert (out / "a.txt").read_text() == "new"
            assert (out / "sub" / "b.txt").read_text() == "new"
            break
        assert p.exitcode == 137
        steps += 1
        clean_leftovers(out)
        assert _siblings(out) == [], step
    else:
        pytest.fail("the write never completed")
    assert steps >= 8  # mkdir, temp files, fsyncs, renames, the switch, the removal


def test_regression_stale_partial_and_old_of_dead_process_are_cleaned(tmp_path: Path,
                                                                      caplog) -> None:
    out = tmp_path / "out"
    _write(out, "v1")
    p = FORK.Process(target=lambda: None)
    p.start()
    p.join()
    dead = p.pid
    (tmp_path / f".out.partial-{dead}-abcd").mkdir()
    (tmp_path / ".out.x1y2.partial").mkdir()  # the name older versions used
    (tmp_path / f".out.old-{dead}").mkdir()
    live = tmp_path / f".out.partial-{os.getpid()}-ffff"
    live.mkdir()
    with caplog.at_level(logging.WARNING):
        _write(out, "v2")
    assert _siblings(out) == [live.name]
    assert caplog.text.count("removed") == 3


def test_old_version_is_restored_when_nothing_is_at_the_path(tmp_path: Path) -> None:
    p = FORK.Process(target=lambda: None)
    p.start()
    p.join()
    old = tmp_path / f".out.old-{p.pid}"
    old.mkdir()
    (old / "a.txt").write_text("old")
    lines = clean_leftovers(tmp_path / "out")
    assert (tmp_path / "out" / "a.txt").read_text() == "old"
    assert "restored" in lines[0]


# ---------------------------------------------------------------------------------------------
# The output guard


def test_regression_out_never_deletes_a_folder_fabslam_did_not_write(tmp_path: Path) -> None:
    out = tmp_path / "photos"
    out.mkdir()
    (out / "holiday.jpg").write_bytes(b"\xff\xd8")
    with pytest.raises(OutputError, match=r"photos: folder exists, is not empty"):
        _write(out, "x")
    assert (out / "holiday.jpg").read_bytes() == b"\xff\xd8"
    assert _siblings(out) == []


def test_regression_out_never_replaces_a_file(tmp_path: Path) -> None:
    out = tmp_path / "notes.txt"
    out.write_text("mine")
    with pytest.raises(OutputError, match=r"notes.txt: exists and is not a folder"):
        _write(out, "x")
    assert out.read_text() == "mine"
    assert _siblings(out) == []


def test_other_kind_of_output_is_refused_same_kind_and_legacy_replaced(tmp_path: Path) -> None:
    out = tmp_path / "out"
    _write(out, "x", kind="export")
    with pytest.raises(OutputError, match="holds a fabslam export output, not a run output"):
        _write(out, "y", kind="run")
    _write(out, "z", kind="export")
    legacy = tmp_path / "legacy"
    legacy.mkdir()
    (legacy / "map.json").write_text("{}")
    check_output_dir(legacy, "map", ("map.json",))
    empty = tmp_path / "empty"
    empty.mkdir()
    check_output_dir(empty, "run")


def test_force_replaces_what_is_there(tmp_path: Path) -> None:
    out = tmp_path / "photos"
    out.mkdir()
    (out / "holiday.jpg").write_bytes(b"x")
    with atomic_directory(out, kind="run", force=True) as tmp:
        (tmp / "a.txt").write_text("new")
    assert sorted(p.name for p in out.iterdir()) == [MARKER, "a.txt"]
    f = tmp_path / "file"
    f.write_text("x")
    with atomic_directory(f, kind="run", force=True) as tmp:
        (tmp / "a.txt").write_text("new")
    assert (f / "a.txt").is_file()


def test_atomic_file_refuses_a_folder(tmp_path: Path) -> None:
    (tmp_path / "d").mkdir()
    with pytest.raises(OutputError, match="is a folder"):
        write_text_atomic(tmp_path / "d", "x")


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EROFS, errno.EACCES])
def test_regression_full_disk_or_read_only_is_an_output_error(tmp_path: Path, monkeypatch,
                                                              code: int) -> None:
    def fail(fd: int) -> None:
        raise OSError(code, os.strerror(code))

    monkeypatch.setattr(os, "fsync", fail)
    with pytest.raises(OutputError, match=r"out.txt: cannot write: "):
        write_text_atomic(tmp_path / "out.txt", "x")
    with pytest.raises(OutputError, match=r"/out: cannot write: "):
        _write(tmp_path / "out", "x")
    assert sorted(os.listdir(tmp_path)) == []


def test_read_only_parent_is_an_output_error(tmp_path: Path, monkeypatch) -> None:
    def fail(*a, **k):
        raise PermissionError(errno.EACCES, "Permission denied", str(a[0]))

    monkeypatch.setattr(os, "mkdir", fail)
    with pytest.raises(OutputError, match="Permission denied"):
        _write(tmp_path / "out", "x")


# ---------------------------------------------------------------------------------------------
# The lock


def _hold(path: Path, ready, release) -> None:
    with path_lock(path):
        ready.set()
        release.wait(30)


def test_lock_refuses_a_second_writer_with_no_wait_and_waits_otherwise(tmp_path: Path,
                                                                       caplog) -> None:
    target = tmp_path / "map"
    ready, release = FORK.Event(), FORK.Event()
    p = FORK.Process(target=_hold, args=(target, ready, release))
    p.start()
    try:
        assert ready.wait(30)
        with pytest.raises(OutputError, match=rf"another fabslam process \(pid {p.pid}\)"), \
                path_lock(target, wait=False, what="map"):
            pass
        # Released shortly: a waiting writer gets it, and says it waited.
        threading.Timer(0.5, release.set).start()
        with caplog.at_level(logging.WARNING), path_lock(target, what="map"):
            assert f"waiting for another fabslam process (pid {p.pid})" in caplog.text
    finally:
        release.set()
        p.join()
    assert atomic.lock_path(target).name == ".map.lock"
