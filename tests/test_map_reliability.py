"""A map is a database with one writer: concurrent writers serialised (none lost), readers see
one version, a kill between any two file-system steps of a map write leaves the old or the
new map, the same recording is never added twice, and damaged map parts are named errors."""

from __future__ import annotations

import json
import logging
import multiprocessing
import os
import queue
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from appearance.features import FeatureConfig, extract_descriptors
from appearance.vocabulary import VocabularyConfig, save_vocabulary, train_vocabulary
from backend.maps.sessions import MapReadCache, load_map, save_map, update_map
from backend.maps.storage import _session_arrays
from fabslam.app.multisession import join_sessions, merge_maps, session_from_sequence
from fabslam.app.pipeline import LoopConfig, RunConfig
from fabslam.cli.main import main
from fabslam.core import atomic
from fabslam.core.errors import MapError, OutputError
from sequences import open_sequence
from sequences.synthetic.generate import TownConfig, ensure_town

FEATURES = FeatureConfig(max_features=200, max_side=480)
CONFIG = RunConfig(loops=LoopConfig(features=FEATURES))
FORK = multiprocessing.get_context("fork")
LENGTHS = (10, 14, 18, 22, 26)  # five different recordings (the first frames of one drive)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("reliability")
    town = ensure_town(root / "town", TownConfig(seed=5, n_frames=26, n_sessions=1, width=480,
                                                 height=144, write_depth=False))
    images = sorted((town / "sequences" / "00" / "image_0").glob("*.png"))
    sets = [extract_descriptors(cv2.imread(str(f), cv2.IMREAD_GRAYSCALE), FEATURES)
            for f in images]
    vocab = train_vocabulary(sets, VocabularyConfig(n_words=300), FEATURES.kind,
                             np.random.default_rng(0))
    save_vocabulary(vocab, root / "vocab.npz")
    seq = open_sequence(town / "sequences" / "00")
    sessions = [session_from_sequence(seq.head(n), vocab, CONFIG, lambda *_: None)
                for n in LENGTHS]
    return {"root": root, "seq": town / "sequences" / "00", "vocab": vocab,
            "camera": seq.camera, "sessions": sessions}


def _map(world, idx) -> object:
    return join_sessions(None, [world["sessions"][i] for i in idx], world["camera"],
                         world["vocab"], CONFIG)[0]


# ---------------------------------------------------------------------------------------------
# One writer at a time


def _writer(path: Path, session, camera, vocab, start, done) -> None:
    start.wait(60)
    try:
        update_map(path, lambda smap: join_sessions(smap, [session], camera, vocab, CONFIG))
    except BaseException as exc:  # reported to the parent, not lost in a child
        done.put(f"{type(exc).__name__}: {exc}")
        return
    done.put("ok")


def _reader(path: Path, stop, seen) -> None:
    counts, errors = [], []
    while not stop.is_set():
        if not (path / "map.json").is_file():
            stop.wait(0.01)
            continue
        try:
            counts.append(len(load_map(path).sessions))
        except Exception as exc:
            errors.append(f"{type(exc).__name__}: {exc}")
    seen.put((counts, errors))


def _hold(path: Path, ready, release) -> None:
    with atomic.path_lock(path):
        ready.set()
        release.wait(60)


@pytest.mark.slow
def test_adding_a_session_links_the_session_files_it_did_not_change(world, tmp_path: Path
                                                                   ) -> None:
    """Each addition writes the new session, not every session again (issue 14: the map's
    write grew with its size); the map read back is the one joined in memory."""
    path = tmp_path / "map"
    s0, s1 = world["sessions"][:2]

    def add(session):
        return lambda smap: join_sessions(smap, [session], world["camera"], world["vocab"],
                                          CONFIG)

    update_map(path, add(s0))
    inode = (path / "sessions" / "00.npz").stat().st_ino
    joined, _ = update_map(path, add(s1))
    assert (path / "sessions" / "00.npz").stat().st_ino == inode  # linked, not rewritten
    loaded = load_map(path)
    assert [s.name for s in loaded.sessions] == [s.name for s in joined.sessions]
    for a, b in zip(loaded.sessions, joined.sessions, strict=True):
        assert np.array_equal(a.timestamps, b.timestamps)
        assert np.array_equal(a.vo.T_kf_frame, b.vo.T_kf_frame)
        assert all(np.array_equal(x, y) for x, y in zip(a.words, b.words, strict=True))
    assert np.array_equal(loaded.graph.T_w_x, joined.graph.T_w_x)


def _same_map_exactly(a, b) -> None:
    """Every stored array of every session, the graph and the loops equal, to the bit."""
    assert [s.name for s in a.sessions] == [s.name for s in b.sessions]
    for sa, sb in zip(a.sessions, b.sessions, strict=True):
        xa, xb = _session_arrays(sa), _session_arrays(sb)
        assert xa.keys() == xb.keys()
        for k in xa:
            assert np.asarray(xa[k]).dtype == np.asarray(xb[k]).dtype, k
            floats = np.asarray(xa[k]).dtype.kind == "f"  # points without depth are NaN
            assert np.array_equal(xa[k], xb[k], equal_nan=floats), k
        assert all(x.dtype == y.dtype and np.array_equal(x, y)
                   for x, y in zip(sa.descriptors, sb.descriptors, strict=True))
        assert sa.fingerprint == sb.fingerprint
    assert np.array_equal(a.graph.T_w_x, b.graph.T_w_x)
    assert a.loops == b.loops


def test_map_read_cache_reads_only_changed_session_files_and_gives_the_same_map(
        world, tmp_path: Path) -> None:
    """Issue 14: a batch's joins keep the map between them (`MapReadCache`): a join reads no
    session file it wrote itself, reads the one another writer added meanwhile, and every
    map it works on is the one a fresh `load_map` reads, to the bit (float16 descriptors
    included)."""
    path = tmp_path / "map"
    s0, s1, s2, s3 = world["sessions"][:4]
    cache = MapReadCache()

    def add(session):
        return lambda smap: join_sessions(smap, [session], world["camera"], world["vocab"],
                                          CONFIG)

    seen = []

    def add_seen(session):
        def f(smap):
            seen.append(smap)
            return add(session)(smap)
        return f

    update_map(path, add_seen(s0), cache=cache)
    assert seen == [None] and (cache.hits, cache.misses) == (0, 0)
    fresh = load_map(path)
    update_map(path, add_seen(s1), cache=cache)
    assert (cache.hits, cache.misses) == (1, 0)  # session 0 not read again
    update_map(path, add(s2))  # another writer, without the cache
    fresh2 = load_map(path)
    update_map(path, add_seen(s3), cache=cache)
    assert (cache.hits, cache.misses) == (3, 1)  # sessions 0 and 1 kept, 2 read
    _same_map_exactly(seen[1], fresh)
    _same_map_exactly(seen[2], fresh2)  # the other writer's session is in it
    final = load_map(path)
    again = load_map(path, cache)
    assert (cache.hits, cache.misses) == (7, 1)
    _same_map_exactly(final, again)
    # a session file rewritten (another inode): read again, not taken from the cache
    f = path / "sessions" / "00.npz"
    data = f.read_bytes()
    f.unlink()
    f.write_bytes(data)
    _same_map_exactly(load_map(path, cache), final)
    assert cache.misses == 2


@pytest.mark.slow
@pytest.mark.parametrize("writers", [2, 4])
def test_regression_concurrent_writers_on_one_map_lose_no_session(world, tmp_path: Path,
                                                                  writers: int) -> None:
    """Two `run --map SAME` at once used to both exit 0 with the map ending with only one of
    the new sessions. Every writer now holds the map's lock from its read to its write."""
    path = tmp_path / "map"
    first = 1 if writers == 2 else 0  # 2 writers onto an existing map; 4 creating a new one
    if first:
        save_map(path, _map(world, [0]))
    start, stop = FORK.Event(), FORK.Event()
    done, seen = FORK.Queue(), FORK.Queue()
    reader = FORK.Process(target=_reader, args=(path, stop, seen))
    reader.start()
    procs = [FORK.Process(target=_writer, args=(path, world["sessions"][first + i],
                                                world["camera"], world["vocab"], start, done))
             for i in range(writers)]
    for p in procs:
        p.start()
    start.set()
    results = [done.get(timeout=300) for _ in procs]
    for p in procs:
        p.join(60)
    stop.set()
    counts, errors = seen.get(timeout=60)
    reader.join(60)
    assert results == ["ok"] * writers
    smap = load_map(path)
    assert len(smap.sessions) == first + writers
    names = sorted(len(s.timestamps) for s in smap.sessions)
    assert names == sorted(LENGTHS[:first + writers])
    # The reader, reading while the writers replaced the map, saw whole versions only.
    assert errors == []
    assert counts == sorted(counts) and set(counts) <= set(range(1, first + writers + 1))


def test_no_wait_fails_at_once_while_another_writer_holds_the_map(world, tmp_path: Path,
                                                                 capsys) -> None:
    path = tmp_path / "map"
    save_map(path, _map(world, [0]))
    ready, release = FORK.Event(), FORK.Event()
    p = FORK.Process(target=_hold, args=(path, ready, release))
    p.start()
    try:
        assert ready.wait(60)
        with pytest.raises(OutputError, match="another fabslam process"):
            update_map(path, lambda smap: (smap, {}), wait=False)
        capsys.readouterr()
        code = main(["-q", "run", str(world["seq"]), "--frames", "5", "--map", str(path),
                     "--no-wait"])
        err = capsys.readouterr().err
        assert code == 1 and "is writing this map" in err and err.count("\n") == 1
    finally:
        release.set()
        p.join(60)


# ---------------------------------------------------------------------------------------------
# Kill between any two file-system steps


def _save_and_die(path: Path, smap, step: int) -> None:
    logging.disable(logging.CRITICAL)  # pytest's capture streams are not the child's
    calls = [0]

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
    save_map(path, smap)
    os._exit(0)


@pytest.mark.slow
def test_regression_kill_between_any_two_steps_of_a_map_write(world, tmp_path: Path) -> None:
    """Replacing a map was two renames with nothing at the path between them; stale
    .partial folders were never cleaned. Killed before each file-system call of save_map
    (mkdir, temp files, fsync, chmod, renames, the exchange, the old version's removal),
    the map opens at the old or the new version and the leftovers are gone after that open."""
    path = tmp_path / "map"
    old, new = _map(world, [0]), _map(world, [0, 1])
    save_map(path, old)
    killed, versions = 0, set()
    for step in range(500):
        p = FORK.Process(target=_save_and_die, args=(path, new, step))
        p.start()
        p.join(120)
        back = load_map(path)  # also cleans what the killed writer left
        assert len(back.sessions) in (1, 2), step
        assert sorted(os.listdir(tmp_path)) == [".map.lock", "map"] or \
            sorted(os.listdir(tmp_path)) == ["map"], (step, os.listdir(tmp_path))
        if p.exitcode == 0:
            assert len(back.sessions) == 2
            break
        assert p.exitcode == 137
        versions.add(len(back.sessions))
        killed += 1
        save_map(path, old)
    else:
        pytest.fail("the write never completed")
    assert killed >= 20
    # Killed before the switch: the old map; after it (removing the old version): the new.
    assert versions == {1, 2}


# ---------------------------------------------------------------------------------------------
# The same recording twice


def test_regression_merge_a_map_with_itself_is_refused(world, tmp_path: Path, capsys) -> None:
    """`merge A A` used to give one session twice with 5 "accepted" closures to itself."""
    a = _map(world, [0])
    with pytest.raises(MapError, match="same recording"):
        merge_maps(a, a, CONFIG)
    save_map(tmp_path / "a", a)
    shutil.copytree(tmp_path / "a", tmp_path / "copy")  # same content, other path
    capsys.readouterr()
    for other in ("a", "copy"):
        code = main(["-q", "merge", str(tmp_path / "a"), str(tmp_path / other), "--out",
                     str(tmp_path / "m")])
        err = capsys.readouterr().err
        assert code == 1 and err.startswith("fabslam: error:") and err.count("\n") == 1
    assert not (tmp_path / "m").exists()


def test_regression_same_sequence_twice_into_a_map_is_refused_or_replaced(world, tmp_path,
                                                                         capsys) -> None:
    """`run SEQ --map M` a second time used to add a duplicate session with closures to
    itself. It is recognised by content (a copy of the sequence at another path too)."""
    with pytest.raises(MapError, match="same recording"):
        join_sessions(_map(world, [0]), [world["sessions"][0]], world["camera"],
                      world["vocab"], CONFIG)
    seq, vocab, m = world["seq"], str(world["root"] / "vocab.npz"), str(tmp_path / "map")
    assert main(["-q", "run", str(seq), "--frames", "12", "--map", m, "--vocab", vocab]) == 0
    capsys.readouterr()
    copy = tmp_path / "copy" / "00"
    shutil.copytree(seq, copy)
    before = {p: p.read_bytes() for p in Path(m).rglob("*") if p.is_file()}
    for source in (seq, copy):
        assert main(["-q", "run", str(source), "--frames", "12", "--map", m]) == 1
        err = capsys.readouterr().err
        assert "same recording as map session 0" in err and "--replace" in err
    assert {p: p.read_bytes() for p in Path(m).rglob("*") if p.is_file()} == before
    assert main(["-q", "run", str(copy), "--frames", "12", "--map", m, "--replace"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["sessions"] == 1 and report["replaced"] == ["synth-00"]
    smap = load_map(m)
    assert [s.source for s in smap.sessions] == [str(copy)]


# ---------------------------------------------------------------------------------------------
# Damaged map parts


def _damage(path: Path, how: str) -> None:
    meta_path = path / "map.json"
    meta = json.loads(meta_path.read_text())
    if how == "no loops.csv":
        (path / "loops.csv").unlink()
    elif how == "loop names a missing session":
        lines = (path / "loops.csv").read_text().splitlines()
        assert len(lines) > 1, "the test map needs at least one loop row"
        cells = lines[1].split(",")
        cells[0] = "7"
        (path / "loops.csv").write_text("\n".join([lines[0], ",".join(cells)]) + "\n")
    elif how == "session without file":
        del meta["sessions"][0]["file"]
        meta_path.write_text(json.dumps(meta))
    elif how == "sessions is a string":
        meta["sessions"] = "abc"
        meta_path.write_text(json.dumps(meta))
    elif how == "map.json not UTF-8":
        meta_path.write_bytes(b"\xff\xfe" + meta_path.read_bytes())
    elif how == "file outside the map":
        meta["sessions"][0]["file"] = "../../etc/passwd"
        meta_path.write_text(json.dumps(meta))
    elif how == "no graph.npz":
        (path / "graph.npz").unlink()
    elif how == "truncated graph.npz":
        data = (path / "graph.npz").read_bytes()
        (path / "graph.npz").write_bytes(data[: len(data) // 2])
    elif how == "no camera":
        del meta["camera"]
        meta_path.write_text(json.dumps(meta))
    elif how == "version is a string":
        meta["version"] = "1"
        meta_path.write_text(json.dumps(meta))
    elif how == "camera fx is NaN":
        meta["camera"]["fx"] = float("nan")
        meta_path.write_text(json.dumps(meta))


DAMAGE = ("no loops.csv", "loop names a missing session", "session without file",
          "sessions is a string", "map.json not UTF-8", "file outside the map", "no graph.npz",
          "truncated graph.npz", "no camera", "camera fx is NaN", "version is a string")


@pytest.mark.parametrize("how", DAMAGE)
def test_regression_damaged_map_part_is_one_named_line(world, tmp_path: Path, capsys,
                                                       how: str) -> None:
    path = tmp_path / "map"
    save_map(path, _map(world, [0, 4]))
    _damage(path, how)
    with pytest.raises(MapError, match=str(path)):
        load_map(path)
    capsys.readouterr()
    assert main(["-q", "export", str(path), "--out", str(tmp_path / "exp")]) == 1
    err = capsys.readouterr().err
    assert err.startswith("fabslam: error: ") and err.count("\n") == 1, err
    assert "internal error" not in err


def test_export_during_replacement_reads_one_version(world, tmp_path: Path,
                                                     monkeypatch) -> None:
    """A reader whose map is replaced between its reads of map.json and of a part reads the
    new version whole (the write id changed) instead of a mix of the two."""
    path = tmp_path / "map"
    save_map(path, _map(world, [0]))
    newer = _map(world, [0, 1])
    from backend.maps import storage as mod

    real = mod._load_parts
    swapped = queue.SimpleQueue()

    def load_parts_then_replace(p, meta, *cache):
        if swapped.empty():
            swapped.put(1)
            save_map(path, newer)  # a writer switches the map in under the reader
        return real(p, meta, *cache)

    monkeypatch.setattr(mod, "_load_parts", load_parts_then_replace)
    assert len(load_map(path).sessions) == 2
