"""The CLI's error boundary: every command's bad inputs, OS errors and bugs end in one line on
stderr (never a traceback), bad input and OS errors exit 1, a closed stdout exits quietly,
and `--out` never replaces what fabslam did not write."""

from __future__ import annotations

import errno
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fabslam.cli import main as main_mod
from fabslam.cli.main import COMMANDS, main
from fabslam.core.geometry import make_pose, so3_exp
from fabslam.core.poses_io import write_kitti_poses

REPO = Path(__file__).resolve().parents[1]


def _poses(n: int = 30) -> np.ndarray:
    t = np.arange(n) * 0.1
    return make_pose(so3_exp(np.outer(t, [0.0, 0.2, 0.05])),
                     np.column_stack([np.sin(t), 0.1 * t, 3 * t]))


def _kitti(path: Path, T: np.ndarray) -> Path:
    write_kitti_poses(path, T)
    return path


def _g2o(path: Path, info: str = "100", vid: str = "2", extra: str = "") -> Path:
    e = f"{info} 0 0 0 0 0 100 0 0 0 0 100 0 0 0 400 0 0 400 0 400"
    path.write_text(
        "VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\nVERTEX_SE3:QUAT 1 1 0 0 0 0 0 1\n"
        f"VERTEX_SE3:QUAT {vid} 2 0 0 0 0 0 1\n"
        f"EDGE_SE3:QUAT 0 1 1 0 0 0 0 0 1 {e}\nEDGE_SE3:QUAT 1 {vid} 1 0 0 0 0 0 1 {e}\n" + extra
    )
    return path


def _cases(tmp: Path) -> list[tuple[str, list[str], str]]:
    """(command, argv, expected text in the message) for bad inputs of every command."""
    ref = _kitti(tmp / "ref.txt", _poses())
    big = _poses()
    big[7, 0, 3] = 1e308
    huge_t = tmp / "huge_t.tum"
    huge_t.write_text("1e308 0 0 0 0 0 0 1\n1e309 0 0 0 0 0 0 1\n")
    quat = tmp / "quat.tum"
    quat.write_text("".join(f"{k * 0.1} {k} 0 0 1e308 0 0 1e308\n" for k in range(5)))
    empty = tmp / "empty.txt"
    empty.write_text("")
    latin = tmp / "latin.txt"
    latin.write_bytes(b"\xe9\xe8 0 0\n")
    collinear = _poses()
    collinear[:, :3, 3] = np.outer(np.arange(30), [1.0, 0.0, 0.0])
    one_point = _poses()
    one_point[:, :3, 3] = 5.0
    gps_same = tmp / "gps_same.csv"
    gps_same.write_text("Time,X,Y,Z\n" + "".join(f"{k},3,4,0\n" for k in range(30)))
    gps_huge = tmp / "gps_huge.csv"
    gps_huge.write_text("Time,X,Y,Z\n" + "".join(
        f"{k},{1e308 if k == 3 else k},0,0\n" for k in range(30)))
    tum_est = tmp / "est.tum"
    tum_est.write_text("".join(f"{0.1 * k} {np.sin(0.1 * k)} {0.01 * k} {0.3 * k} 0 0 0 1\n"
                               for k in range(30)))
    afile = tmp / "a_file.txt"
    afile.write_text("mine")
    folder = tmp / "photos"
    folder.mkdir()
    (folder / "holiday.jpg").write_bytes(b"x")
    notmap = tmp / "notmap"
    notmap.mkdir()
    (notmap / "x").write_text("x")
    good = _g2o(tmp / "good.g2o")
    split = tmp / "split.g2o"
    split.write_text(good.read_text() + "VERTEX_SE3:QUAT 7 5 0 0 0 0 0 1\n"
                     "VERTEX_SE3:QUAT 8 6 0 0 0 0 0 1\nEDGE_SE3:QUAT 7 8 1 0 0 0 0 0 1 "
                     "100 0 0 0 0 0 100 0 0 0 0 100 0 0 0 400 0 0 400 0 400\n")
    s = str
    return [
        ("eval", ["eval", s(tmp / "missing.txt"), s(ref)], "missing.txt"),
        ("eval", ["eval", s(empty), s(ref)], "empty.txt"),
        ("eval", ["eval", s(latin), s(ref)], "latin.txt"),
        ("eval", ["eval", s(_kitti(tmp / "big.txt", big)), s(ref)], "big.txt"),
        ("eval", ["eval", s(huge_t), s(huge_t)], "huge_t.tum"),
        ("eval", ["eval", s(_kitti(tmp / "pt.txt", one_point)), s(ref)], "same point"),
        ("eval", ["eval", s(tum_est), s(gps_same), "--gps"], "gps_same.csv"),
        ("eval", ["eval", s(tum_est), s(gps_huge), "--gps"], "gps_huge.csv"),
        ("eval", ["eval", s(tum_est), s(gps_same), "--gps", "--gps-offsets", "-1000000", "1e6",
                  "1e-5"], "more than 100000"),
        ("run", ["run", s(tmp / "noseq"), "--out", s(afile)], "a_file.txt"),
        ("run", ["run", s(tmp / "noseq"), "--out", s(folder)], "photos"),
        ("run", ["run", s(tmp / "noseq"), "--out", s(tmp / "o")], "noseq"),
        ("batch", ["batch", s(tmp / "noseq"), "--map", s(notmap)], "notmap"),
        ("batch", ["batch", s(tmp / "noseq"), "--map", s(tmp / "m"), "--vocab",
                   s(tmp / "novocab.npz")], "novocab.npz"),
        ("merge", ["merge", s(notmap), s(notmap), "--out", s(tmp / "m")], "itself"),
        ("merge", ["merge", s(notmap), s(tmp / "nomap"), "--out", s(tmp / "m")], "notmap"),
        ("merge", ["merge", s(notmap), s(tmp / "nomap"), "--out", s(afile)], "a_file.txt"),
        ("export", ["export", s(notmap), "--out", s(tmp / "e")], "notmap"),
        ("export", ["export", s(notmap), "--out", s(folder)], "photos"),
        ("optimize", ["optimize", s(tmp / "nograph.g2o"), "--out", s(tmp / "o.g2o")],
         "nograph.g2o"),
        ("optimize", ["optimize", s(good), "--out", s(folder)], "photos"),
        ("optimize", ["optimize", s(_g2o(tmp / "inf.g2o", info="1e308")), "--out",
                      s(tmp / "o.g2o")], "inf.g2o"),
        ("optimize", ["optimize", s(_g2o(tmp / "id.g2o", vid="18446744073709551616")),
                      "--out", s(tmp / "o.g2o")], "id.g2o"),
        ("optimize", ["optimize", s(split), "--init", "chordal", "--out", s(tmp / "o.g2o")],
         "connected"),
        ("vocab", ["vocab", "train", s(tmp / "noimages"), "--out", s(folder)], "photos"),
        ("vocab", ["vocab", "train", s(tmp / "noimages"), "--out", s(tmp / "v.npz")],
         "noimages"),
        ("places", ["places", s(tmp / "noimages"), "--out", s(folder)], "photos"),
        ("places", ["places", s(tmp / "noimages"), "--out", s(tmp / "p.csv")], "noimages"),
        ("synth", ["synth", "--out", s(afile), "--frames", "2"], "a_file.txt"),
        ("synth", ["synth", "--out", s(folder), "--frames", "2"], "photos"),
        ("demo", ["demo", "--data", s(tmp / "d"), "--out", s(folder)], "photos"),
        ("config", ["config", "--check", s(tmp / "noconfig.yaml")], "noconfig.yaml"),
        ("config", ["config", "--check", s(latin)], "latin.txt"),
        ("config", ["config", "--check", s(afile)], "a_file.txt"),
    ]


def test_every_command_has_bad_input_cases(tmp_path: Path) -> None:
    names = {c.__name__.rsplit(".", 1)[-1] for c in COMMANDS}
    assert {c for c, _, _ in _cases(tmp_path)} == names


@pytest.mark.slow
def test_regression_bad_inputs_of_every_command_give_one_line_exit_1(tmp_path: Path, capsys,
                                                                     monkeypatch) -> None:
    """274 hostile inputs once gave 30 tracebacks, 2 hangs and flawed messages; these are
    their kinds: each must be one line `fabslam: error: ...` naming the file, exit 1."""
    monkeypatch.setenv("FABSLAM_LOG_DIR", str(tmp_path / "logs"))
    before = {p: p.read_bytes() for p in (tmp_path / "photos", tmp_path / "a_file.txt")
              if p.is_file()}
    failures = []
    for _command, argv, expected in _cases(tmp_path):
        capsys.readouterr()
        code = main(["-q", *argv])
        err = capsys.readouterr().err
        lines = err.strip().splitlines()
        if code != 1 or len(lines) != 1 or not lines[0].startswith("fabslam: error: ") \
                or expected not in lines[0]:
            failures.append(f"{' '.join(argv)} -> exit {code}: {err!r}")
    assert failures == []
    assert not (tmp_path / "logs").exists()  # no internal error among them
    assert (tmp_path / "photos" / "holiday.jpg").read_bytes() == b"x"
    assert sorted(p.name for p in (tmp_path / "photos").iterdir()) == ["holiday.jpg"]
    assert (tmp_path / "a_file.txt").read_text() == "mine"
    assert before == {p: p.read_bytes() for p in before}
    # Nothing hidden was left beside the refused outputs.
    assert not [p for p in tmp_path.iterdir() if ".old-" in p.name or ".partial" in p.name]


def test_regression_collinear_estimate_warns_naming_the_free_rotation(tmp_path: Path,
                                                                     capsys) -> None:
    ref = _kitti(tmp_path / "ref.txt", _poses())
    T = _poses()
    T[:, :3, 3] = np.outer(np.arange(30), [1.0, 0.0, 0.0])
    est = _kitti(tmp_path / "line.txt", T)
    assert main(["eval", str(est), str(ref)]) == 0
    err = capsys.readouterr().err
    assert "lie on one line" in err and "1 degree of freedom" in err


def test_internal_error_is_one_line_with_a_log(tmp_path: Path, capsys, monkeypatch) -> None:
    monkeypatch.setenv("FABSLAM_LOG_DIR", str(tmp_path))

    def boom(args) -> int:
        raise RuntimeError("a bug\nover two lines")

    monkeypatch.setattr(main_mod, "run_command", boom)
    code = main(["eval", "a", "b"])
    err = capsys.readouterr().err
    assert code == main_mod.EXIT_INTERNAL
    assert err.count("\n") == 1 and err.startswith("fabslam: internal error: RuntimeError: a "
                                                   "bug over two lines; details in ")
    log = Path(err.strip().rsplit("details in ", 1)[1])
    assert log.parent == tmp_path and "Traceback" in log.read_text()
    assert "RuntimeError: a bug" in log.read_text()


@pytest.mark.parametrize("exc, text", [
    (PermissionError(errno.EACCES, "Permission denied", "/data/out"), "/data/out: Permission"),
    (OSError(errno.ENOSPC, "No space left on device"), "No space left on device"),
    (MemoryError(), "out of memory"),
])
def test_os_errors_are_user_errors(capsys, monkeypatch, exc: BaseException, text: str) -> None:
    def fail(args) -> int:
        raise exc

    monkeypatch.setattr(main_mod, "run_command", fail)
    assert main(["eval", "a", "b"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("fabslam: error: ") and text in err


def test_regression_read_only_or_full_disk_while_writing_is_one_line(tmp_path: Path, capsys,
                                                                    monkeypatch) -> None:
    """Every writer used to trace back on a read-only folder or a full disk."""
    ref = _kitti(tmp_path / "ref.txt", _poses())
    good = _g2o(tmp_path / "g.g2o")
    for code in (errno.ENOSPC, errno.EROFS, errno.EACCES):
        def fail(fd: int, code: int = code) -> None:
            raise OSError(code, os.strerror(code))

        monkeypatch.setattr(os, "fsync", fail)
        for argv, out in ((["optimize", str(good), "--out"], "o.g2o"),
                          (["eval", str(ref), str(ref), "--plot"], "p.png")):
            capsys.readouterr()
            assert main(["-q", *argv, str(tmp_path / out)]) == 1
            err = capsys.readouterr().err
            assert err.count("\n") == 1 and f"{out}: cannot write: " in err, err
        monkeypatch.undo()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["g.g2o", "ref.txt"]


def test_regression_broken_pipe_exits_quietly(tmp_path: Path) -> None:
    """`fabslam eval ... | head -1` used to print a BrokenPipeError traceback and exit 0."""
    ref = _kitti(tmp_path / "ref.txt", _poses())
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    r, w = os.pipe()
    os.close(r)  # the reader is gone before fabslam writes
    proc = subprocess.run([sys.executable, "-m", "fabslam", "eval", str(ref), str(ref)],
                          stdout=w, stderr=subprocess.PIPE, env=env, timeout=300)
    os.close(w)
    assert proc.returncode == main_mod.EXIT_BROKEN_PIPE
    assert proc.stderr == b""


def test_regression_report_json_never_holds_nan_or_infinity() -> None:
    from fabslam.core.jsonutil import dumps

    text = dumps({"a": float("nan"), "b": [np.inf, 1.5], "c": np.float32(-np.inf),
                  "d": np.array([np.nan, 2.0])})
    assert json.loads(text) == {"a": None, "b": [None, 1.5], "c": None, "d": [None, 2.0]}
    assert "NaN" not in text and "Infinity" not in text
