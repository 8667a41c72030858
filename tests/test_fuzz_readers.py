"""Seeded corruption of every file format fabslam reads: the only exception a reader may raise
is `FabslamError`, on one line, naming the file (or its folder), and it never hangs.

Each valid file of a tiny dataset is corrupted in many seeded ways (truncated, bytes flipped,
non-UTF-8 bytes, lines deleted / duplicated / swapped, a number replaced by a hostile value:
NaN, inf, 1e308, 1e400, an integer beyond int64, ...; for .npz files also arrays replaced by
ones of another shape, dtype or by NaN/1e308) and read again, with the reader's lazy parts
(images, ground truth) forced. The KITTI/TUM pose-file and g2o parsers have property tests of
their own (tests/test_properties_*.py); here they are corrupted as parts of datasets.
"""

from __future__ import annotations

import contextlib
import io
import re
import signal
from collections.abc import Callable, Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
from test_datasets_euroc import make_euroc
from test_datasets_tum import make_tum

from appearance.evaluation import load_truth
from appearance.vocabulary import (
    VocabularyConfig,
    load_vocabulary,
    save_vocabulary,
    train_vocabulary,
)
from backend.gps.readers import read_gps
from backend.graph.g2o import load_g2o
from backend.maps.loops import LoopCandidate
from backend.maps.sessions import Session, SessionMap, load_map, save_map
from fabslam.app.pipeline import vo_pose_graph
from fabslam.core.camera import PinholeCamera, StereoCamera
from fabslam.core.errors import FabslamError
from fabslam.core.geometry import make_pose, so3_exp
from fabslam.core.poses_io import write_kitti_poses
from sequences import open_sequence
from vo_frontend.keyframes import Keyframe, OdometryEdge
from vo_frontend.stereo import VOResult

# Corruptions per file: enough to reach every field of these small files several times.
CASES = 60
HANG_S = 30  # a reader of these tiny files that takes this long is stuck
HOSTILE = ("nan", "inf", "-inf", "1e308", "-1e308", "1e400", "0", "-1", "abc", "",
           "99999999999999999999999", "1e-320", "-0", "0x1F", "1,5", "NaN", "+")


class HangError(Exception):
    pass


@contextlib.contextmanager
def _deadline(seconds: int) -> Iterator[None]:
    def fire(*_: object) -> None:
        raise HangError(f"no answer within {seconds} s")

    old = signal.signal(signal.SIGALRM, fire)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


_NUMBER = re.compile(rb"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?")


def text_corruptions(data: bytes, rng: np.random.Generator) -> Iterator[tuple[str, bytes]]:
    """Seeded corruptions of a text file."""
    yield "empty", b""
    yield "non-UTF-8", b"\xff\xfe\x00" + data
    yield "CRLF", data.replace(b"\n", b"\r\n")
    lines = data.split(b"\n")
    numbers = list(_NUMBER.finditer(data))
    for k in range(CASES):
        kind = k % 8
        if kind == 0 and numbers:
            m = numbers[int(rng.integers(len(numbers)))]
            value = HOSTILE[int(rng.integers(len(HOSTILE)))].encode()
            yield f"number {m.group().decode()!r} at {m.start()} -> {value.decode()!r}", (
                data[:m.start()] + value + data[m.end():])
        elif kind == 1:
            cut = int(rng.integers(len(data) + 1))
            yield f"truncated at {cut}", data[:cut]
        elif kind == 2:
            b = bytearray(data)
            for _ in range(int(rng.integers(1, 4))):
                if b:
                    b[int(rng.integers(len(b)))] = int(rng.integers(256))
            yield "bytes flipped", bytes(b)
        elif kind == 3 and len(lines) > 1:
            i = int(rng.integers(len(lines)))
            yield f"line {i + 1} deleted", b"\n".join(lines[:i] + lines[i + 1:])
        elif kind == 4 and lines:
            i = int(rng.integers(len(lines)))
            yield f"line {i + 1} duplicated", b"\n".join(lines[:i + 1] + lines[i:])
        elif kind == 5 and len(lines) > 1:
            i, j = rng.choice(len(lines), 2, replace=False)
            ls = list(lines)
            ls[i], ls[j] = ls[j], ls[i]
            yield f"lines {i + 1} and {j + 1} swapped", b"\n".join(ls)
        elif kind == 6 and lines:
            i = int(rng.integers(len(lines)))
            toks = lines[i].split()
            if toks:
                toks.pop(int(rng.integers(len(toks))))
            ls = list(lines)
            ls[i] = b" ".join(toks)
            yield f"a field of line {i + 1} removed", b"\n".join(ls)
        elif kind == 7 and numbers:
            # Every number of one line hostile at once (e.g. a whole pose of 1e308).
            value = HOSTILE[int(rng.integers(len(HOSTILE)))].encode()
            i = int(rng.integers(len(lines)))
            ls = list(lines)
            ls[i] = _NUMBER.sub(value, ls[i])
            yield f"numbers of line {i + 1} -> {value.decode()!r}", b"\n".join(ls)


def binary_corruptions(data: bytes, rng: np.random.Generator) -> Iterator[tuple[str, bytes]]:
    """Seeded corruptions of a binary file (image, .npy, .npz)."""
    yield "empty", b""
    for k in range(CASES // 3):
        if k % 2 == 0:
            cut = int(rng.integers(len(data) + 1))
            yield f"truncated at {cut}", data[:cut]
        else:
            b = bytearray(data)
            for _ in range(int(rng.integers(1, 8))):
                b[int(rng.integers(len(b)))] = int(rng.integers(256))
            yield "bytes flipped", bytes(b)


def npz_corruptions(data: bytes, rng: np.random.Generator) -> Iterator[tuple[str, bytes]]:
    """Arrays of a valid .npz replaced by wrong ones (the zip itself stays valid)."""
    yield from binary_corruptions(data, rng)
    with np.load(io.BytesIO(data), allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    keys = sorted(arrays)
    for k in range(CASES):
        key = keys[int(rng.integers(len(keys)))]
        a = arrays[key]
        kind = k % 7
        if kind == 0:
            new, what = None, "removed"
        elif kind == 1:
            new, what = np.zeros((0,) + a.shape[1:], a.dtype), "emptied"
        elif kind == 2:
            new, what = np.array(["abc"] * max(a.size, 1)), "strings"
        elif kind == 3:
            new, what = np.concatenate([a.reshape(-1), a.reshape(-1)[:1]]) if a.size else \
                np.ones(3), "one element more, flattened"
        elif kind == 4 and a.dtype.kind == "f":
            b = a.copy()
            if b.size:
                b.reshape(-1)[int(rng.integers(b.size))] = rng.choice([np.nan, np.inf, 1e308])
            new, what = b, "a value NaN/inf/1e308"
        elif kind == 5 and a.dtype.kind in "iu":
            b = a.astype(np.int64).copy()
            if b.size:
                b.reshape(-1)[int(rng.integers(b.size))] = rng.choice([-1, 2**62, 10**9])
            new, what = b, "an index -1/2^62/1e9"
        else:
            new, what = np.float64(7.0), "a scalar"
        out = dict(arrays)
        if new is None:
            del out[key]
        else:
            out[key] = new
        buf = io.BytesIO()
        np.savez(buf, **out)
        yield f"array {key!r} {what}", buf.getvalue()


def _check(target: Path, read: Callable[[], object], corrupt, seed: int) -> list[str]:
    """Corrupt `target` every way, call `read` each time; the failures (not FabslamError, a
    message on several lines or not naming the file, a hang)."""
    original = target.read_bytes()
    rng = np.random.default_rng(seed)
    failures = []
    try:
        for label, data in corrupt(original, rng):
            target.write_bytes(data)
            try:
                with _deadline(HANG_S):
                    read()
            except FabslamError as exc:
                msg = str(exc)
                if "\n" in msg:
                    failures.append(f"{target.name}: {label}: message on several lines: {msg!r}")
                elif target.name not in msg and target.parent.name not in msg:
                    failures.append(f"{target.name}: {label}: message does not name the file: "
                                    f"{msg}")
            except Exception as exc:
                failures.append(f"{target.name}: {label}: {type(exc).__name__}: {exc}")
    finally:
        target.write_bytes(original)
    read()  # the original still reads (the corruption, not the fixture, was at fault)
    return failures


# ---------------------------------------------------------------------------------------------
# Tiny valid datasets


def _images(folder: Path, n: int, w: int = 64, h: int = 48, seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    for k in range(n):
        low = rng.integers(0, 256, (h // 8, w // 8), dtype=np.uint8)
        assert cv2.imwrite(str(folder / f"{k:06d}.png"), cv2.resize(low, (w, h)))


def _poses(n: int) -> np.ndarray:
    t = np.arange(n) * 0.1
    return make_pose(so3_exp(np.outer(t, [0.0, 0.3, 0.0])), np.outer(t, [0.1, 0.0, 1.0]))


def make_kitti(root: Path) -> Path:
    seq = root / "sequences" / "00"
    _images(seq / "image_0", 3)
    _images(seq / "image_1", 3, seed=1)
    P = "P{k}: 50.0 0.0 32.0 {tx} 0.0 50.0 24.0 0.0 0.0 0.0 1.0 0.0"
    (seq / "calib.txt").write_text("\n".join(
        P.format(k=k, tx=tx) for k, tx in enumerate((0.0, -27.0, 0.0, 0.0))) + "\n")
    (seq / "times.txt").write_text("0.000000e+00\n1.000000e-01\n2.000000e-01\n")
    (root / "poses").mkdir()
    write_kitti_poses(root / "poses" / "00.txt", _poses(3))
    return seq


def _read_sequence(root: Path) -> Callable[[], object]:
    def read() -> object:
        seq = open_sequence(root)
        for i in range(len(seq)):
            seq[i]
        return seq.ground_truth
    return read


def _tiny_map(root: Path) -> Path:
    """A one-session map of random keyframes (no images needed), with one loop row."""
    rng = np.random.default_rng(0)
    descs = [rng.random((30, 128)).astype(np.float32) for _ in range(4)]
    vocab = train_vocabulary(descs, VocabularyConfig(n_words=16, kmeans_iters=3), "rootsift",
                             np.random.default_rng(0))
    save_vocabulary(vocab, root / "vocab.npz")
    T = _poses(4)
    kfs = tuple(Keyframe(k, k, 0.1 * k, T[k], 0, rng.random((20, 2)).astype(np.float32) * 60,
                         rng.integers(0, 256, (20, 32), dtype=np.uint8),
                         rng.random((20, 3)) + [0, 0, 5]) for k in range(4))
    edges = tuple(OdometryEdge(k, k + 1, np.linalg.inv(T[k]) @ T[k + 1], np.eye(6) * 100)
                  for k in range(3))
    vo = VOResult(kfs, edges, np.arange(4), np.tile(np.eye(4), (4, 1, 1)),
                  np.zeros(4, np.int64), (), {})
    words = tuple(np.unique(rng.integers(0, 16, 8)).astype(np.int32) for _ in range(4))
    session = Session("s0", str(root), vo, tuple(descs), words, np.arange(4) * 0.1)
    camera = StereoCamera(PinholeCamera(50.0, 50.0, 32.0, 24.0, 64, 48), 0.5)
    loop = LoopCandidate((0, 3), (0, 0), 3, 0, 0.9, 12, False, False, "not verified", -1)
    smap = SessionMap(camera, vocab, (session,), vo_pose_graph(vo, 0), (loop,))
    return save_map(root / "map", smap)


G2O_SE3 = """VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1
VERTEX_SE3:QUAT 1 1 0 0 0 0 0 1
VERTEX_SE3:QUAT 2 2 0.1 0 0 0 0.0998 0.995
EDGE_SE3:QUAT 0 1 1 0 0 0 0 0 1 100 0 0 0 0 0 100 0 0 0 0 100 0 0 0 400 0 0 400 0 400
EDGE_SE3:QUAT 1 2 1 0.1 0 0 0 0.0998 0.995 100 0 0 0 0 0 100 0 0 0 0 100 0 0 0 400 0 0 400 0 400
EDGE_SE3:QUAT 0 2 2 0.1 0 0 0 0.0998 0.995 50 0 0 0 0 0 50 0 0 0 0 50 0 0 0 200 0 0 200 0 200
FIX 0
"""
G2O_SE2 = """VERTEX_SE2 0 0 0 0
VERTEX_SE2 1 1 0 0.1
EDGE_SE2 0 1 1 0 0.1 100 0 0 100 0 400
EDGE_SE2 1 0 -1 0 -0.1 100 0 0 100 0 400
"""
ENU_CSV = "Time,X,Y,Z\n0.0,0.0,0.0,0.0\n1.0,1.0,0.5,0.0\n2.0,2.0,1.5,0.1\n3.0,3.5,2.0,0.1\n"
LATLON_CSV = ("time,lat,lon,alt\n0.0,48.0,11.0,500.0\n1.0,48.00001,11.00001,500.0\n"
              "2.0,48.00002,11.00003,500.5\n3.0,48.00004,11.00004,501.0\n")
NMEA = ("$GPGGA,120000.00,4800.0000,N,01100.0000,E,1,08,0.9,500.0,M,47.0,M,,*4B\r\n"
        "$GPGGA,120001.00,4800.0006,N,01100.0006,E,1,08,0.9,500.1,M,47.0,M,,*40\r\n"
        "$GPGGA,120002.00,4800.0012,N,01100.0018,E,1,08,0.9,500.2,M,47.0,M,,*4D\r\n")


def _nmea_checksums(text: str) -> str:
    out = []
    for line in text.strip().split("\r\n"):
        body = line[1:line.index("*")]
        cs = 0
        for ch in body.encode():
            cs ^= ch
        out.append(f"${body}*{cs:02X}")
    return "\r\n".join(out) + "\r\n"


def _oxts(root: Path) -> Path:
    data = root / "drive" / "oxts" / "data"
    data.mkdir(parents=True)
    stamps = [f"2011-10-03 12:00:0{k}.000000000" for k in range(3)]
    (data.parent / "timestamps.txt").write_text("\n".join(stamps) + "\n")
    for k in range(3):
        vals = [48.0 + 1e-5 * k, 11.0 + 2e-5 * k, 500.0] + [0.0] * 20 + [0.5, 0.1, 4, 10, 5, 5, 6]
        (data / f"{k:010d}.txt").write_text(" ".join(f"{v:.12g}" for v in vals) + "\n")
    return root / "drive"


# ---------------------------------------------------------------------------------------------
# The suite: one test per format, every part of it corrupted


def _assert_none(failures: list[str]) -> None:
    assert not failures, f"{len(failures)} corruptions escaped:\n" + "\n".join(failures[:40])


def test_fuzz_kitti_sequence(tmp_path: Path) -> None:
    seq = make_kitti(tmp_path)
    read = _read_sequence(seq)
    failures = []
    for k, (target, corrupt) in enumerate([
        (seq / "calib.txt", text_corruptions), (seq / "times.txt", text_corruptions),
        (tmp_path / "poses" / "00.txt", text_corruptions),
        (seq / "image_0" / "000001.png", binary_corruptions),
    ]):
        failures += _check(target, read, corrupt, seed=k)
    _assert_none(failures)


def test_fuzz_tum_sequence(tmp_path: Path) -> None:
    t = 1305031102.175304 + np.linspace(-0.1, 0.3, 40)
    root = make_tum(tmp_path, gt_t=t)
    read = _read_sequence(root)
    failures = _check(root / "rgb.txt", read, text_corruptions, 10)
    failures += _check(root / "groundtruth.txt", read, text_corruptions, 11)
    first = sorted((root / "rgb").iterdir())[0]
    failures += _check(first, read, binary_corruptions, 12)
    _assert_none(failures)


@pytest.mark.slow
def test_fuzz_euroc_sequence(tmp_path: Path) -> None:
    root = make_euroc(tmp_path)
    read = _read_sequence(root)
    mav0 = root / "mav0"
    failures = []
    for k, target in enumerate([mav0 / "cam0" / "sensor.yaml", mav0 / "cam1" / "sensor.yaml",
                                mav0 / "cam0" / "data.csv",
                                mav0 / "state_groundtruth_estimate0" / "data.csv"]):
        failures += _check(target, read, text_corruptions, 20 + k)
    _assert_none(failures)


def test_fuzz_folder_sequence(tmp_path: Path) -> None:
    root = tmp_path / "rig"
    _images(root / "left", 3)
    _images(root / "right", 3, seed=1)
    (root / "calib.yaml").write_text("fx: 50.0\nfy: 50.0\ncx: 32.0\ncy: 24.0\nbaseline: 0.12\n"
                                     "hz: 10\n")
    write_kitti_poses(root / "poses.txt", _poses(3))
    read = _read_sequence(root)
    failures = _check(root / "calib.yaml", read, text_corruptions, 30)
    failures += _check(root / "poses.txt", read, text_corruptions, 31)
    _assert_none(failures)


@pytest.mark.parametrize("text", [G2O_SE3, G2O_SE2], ids=["se3", "se2"])
def test_fuzz_g2o(tmp_path: Path, text: str) -> None:
    path = tmp_path / "graph.g2o"
    path.write_text(text)
    _assert_none(_check(path, lambda: load_g2o(path), text_corruptions, 40))


@pytest.mark.parametrize("fmt", ["enu", "latlon", "nmea", "oxts"])
def test_fuzz_gps(tmp_path: Path, fmt: str) -> None:
    if fmt == "oxts":
        drive = _oxts(tmp_path)
        failures = _check(drive / "oxts" / "timestamps.txt", lambda: read_gps(drive),
                          text_corruptions, 50)
        failures += _check(drive / "oxts" / "data" / "0000000001.txt", lambda: read_gps(drive),
                           text_corruptions, 51)
    else:
        path = tmp_path / {"enu": "gps.csv", "latlon": "fixes.csv", "nmea": "log.nmea"}[fmt]
        path.write_text({"enu": ENU_CSV, "latlon": LATLON_CSV,
                         "nmea": _nmea_checksums(NMEA)}[fmt])
        failures = _check(path, lambda: read_gps(path, fmt), text_corruptions, 52)
    _assert_none(failures)


def test_fuzz_vocabulary(tmp_path: Path) -> None:
    root = tmp_path
    _tiny_map(root)
    path = root / "vocab.npz"
    _assert_none(_check(path, lambda: load_vocabulary(path), npz_corruptions, 60))


def test_fuzz_map_folder_parts(tmp_path: Path) -> None:
    mapdir = _tiny_map(tmp_path)

    def read() -> object:
        return load_map(mapdir)

    failures = _check(mapdir / "map.json", read, text_corruptions, 70)
    failures += _check(mapdir / "loops.csv", read, text_corruptions, 71)
    failures += _check(mapdir / "graph.npz", read, npz_corruptions, 72)
    failures += _check(mapdir / "sessions" / "00.npz", read, npz_corruptions, 73)
    failures += _check(mapdir / "vocabulary.npz", read, binary_corruptions, 74)
    _assert_none(failures)


def test_fuzz_truth_files(tmp_path: Path) -> None:
    csv_path = tmp_path / "truth.csv"
    csv_path.write_text("i,j\n3,0\n4,1\n5,2\n")
    failures = _check(csv_path, lambda: load_truth(csv_path, 6), text_corruptions, 80)
    m = np.zeros((6, 6), np.uint8)
    m[3, 0] = m[0, 3] = 1
    npy = tmp_path / "truth.npy"
    np.save(npy, m)
    failures += _check(npy, lambda: load_truth(npy, 6), binary_corruptions, 81)
    _assert_none(failures)


def test_corruption_generator_is_seeded() -> None:
    data = b"1 2 3\n4.5 6e3 7\n"
    a = list(text_corruptions(data, np.random.default_rng(5)))
    b = list(text_corruptions(data, np.random.default_rng(5)))
    assert a == b and len(a) >= CASES
    assert any(d != data for _, d in a)


def test_the_suite_catches_an_escaping_exception(tmp_path: Path) -> None:
    """The checker itself: a reader that lets a ValueError out is reported."""
    path = tmp_path / "x.txt"
    path.write_text("1 2\n")

    def reader() -> None:
        float(path.read_text().split()[0])

    failures = _check(path, reader, text_corruptions, 0)
    assert any("ValueError" in f for f in failures)
