"""The README's "Python API" examples, run as written (paths pointed at small test data), give
what the commands give."""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

import cv2
import numpy as np
from scene import kitti_layout
from test_appearance_cli import _texture
from test_graph_synthetic import laps_2d

from backend.graph.g2o import write_g2o
from fabslam.app.config import dump_defaults
from fabslam.app.vocab import train_vocabulary_from_images
from fabslam.cli.main import main

README = Path(__file__).resolve().parents[1] / "README.md"


def _examples() -> list[str]:
    """The indented code blocks of the README's "### Python API" section."""
    text = README.read_text(encoding="utf-8")
    section = text[text.index("### Python API"):]
    section = section[:section.index("\n## ")]
    blocks = re.findall(r"((?:^    .*\n|^\n)+)", section, flags=re.M)
    return [re.sub(r"^    ", "", b, flags=re.M).strip() + "\n" for b in blocks if b.strip()]


def _run(code: str, replace: dict[str, str]) -> dict:
    for old, new in replace.items():
        assert old in code, old
        code = code.replace(old, new)
    namespace: dict = {}
    exec(compile(code, str(README), "exec"), namespace)  # noqa: S102
    return namespace


def test_readme_has_the_two_examples() -> None:
    run, other = _examples()
    assert "run_sequence(" in run and len(run.splitlines()) <= 10
    assert "optimize_file(" in other and "recognise_places(" in other


def test_run_example_gives_what_the_command_gives(tmp_path: Path, capsys) -> None:
    seq = kitti_layout(tmp_path / "corridor")
    runs = tmp_path / "runs"
    runs.mkdir()
    (runs / "run.yaml").write_text(dump_defaults(("run",)))
    ns = _run(_examples()[0], {"../shared/data/kitti/sequences/06": str(seq),
                               "runs/": f"{runs}/"})
    printed = capsys.readouterr().out
    summary = ns["summary"].as_dict()
    assert str(summary["ate_rmse_m"]) in printed
    assert summary["frames"] == 12 and summary["ate_rmse_m"] < 0.02

    assert main(["-q", "run", str(seq), "--out", str(tmp_path / "cli"), "--config",
                 str(runs / "run.yaml")]) == 0
    cli = json.loads(capsys.readouterr().out)
    ignore = {"out", "frames_per_s"}
    assert {k: v for k, v in cli.items() if k not in ignore} == {
        k: v for k, v in summary.items() if k not in ignore}
    for name in ("trajectory.kitti.txt", "graph.g2o"):
        assert (tmp_path / "cli" / name).read_bytes() == (runs / "kitti06" / name).read_bytes()
    a = json.loads((tmp_path / "cli" / "report.json").read_text())
    b = json.loads((runs / "kitti06" / "report.json").read_text())
    assert a["config"] == b["config"]


def test_optimize_and_places_example_gives_what_the_commands_give(tmp_path: Path,
                                                                  capsys) -> None:
    g, _, wrong = laps_2d(np.random.default_rng(14), laps=3, n_wrong=10)
    write_g2o(tmp_path / "graph.g2o", g)
    train, a, b = tmp_path / "train", tmp_path / "a", tmp_path / "b"
    for d in (train, a, b):
        d.mkdir()
    for k in range(8):
        cv2.imwrite(str(train / f"t{k}.png"), _texture(100 + k))
    for k in range(4):  # four places, then the first two again (slightly shifted)
        cv2.imwrite(str(a / f"{k:02d}.png"), _texture(k))
    for k in range(2):
        cv2.imwrite(str(b / f"{k:02d}.png"), np.roll(_texture(k), 3, axis=1))
    (tmp_path / "truth.csv").write_text("4,0\n5,1\n")
    train_vocabulary_from_images([train], tmp_path / "vocab.npz", words=400, features=150)
    runs = tmp_path / "runs"
    runs.mkdir()
    ns = _run(_examples()[1], {
        '"graph.g2o"': f'"{tmp_path / "graph.g2o"}"', "runs/": f"{runs}/",
        '"imgs_a/", "imgs_b/"': f'"{a}", "{b}"', '"vocab.npz"': f'"{tmp_path / "vocab.npz"}"',
        '"truth.csv"': f'"{tmp_path / "truth.csv"}"',
    })
    capsys.readouterr()
    result, matches = ns["result"].as_dict(), ns["matches"].as_dict()
    assert set(wrong.tolist()) <= {e.id for e in ns["result"].rejected_edges}
    assert ns["matches"].images == 6 and matches["images"] == 6

    assert main(["-q", "optimize", str(tmp_path / "graph.g2o"), "--out",
                 str(tmp_path / "cli.g2o"), "--robust", "pcm"]) == 0
    cli = json.loads(capsys.readouterr().out)
    for key in ("final_chi2", "rejected_edges", "iterations", "config"):
        assert cli[key] == result[key], key
    assert (tmp_path / "cli.g2o").read_bytes() == (runs / "optimised.g2o").read_bytes()
    # The places summary's config block, as a file, repeats the run.
    cfg = tmp_path / "places.json"
    cfg.write_text(json.dumps(matches["config"]))
    assert main(["-q", "places", str(a), str(b), "--vocab", str(tmp_path / "vocab.npz"),
                 "--truth", str(tmp_path / "truth.csv"), "--out", str(tmp_path / "cli.csv"),
                 "--config", str(cfg)]) == 0
    cli = json.loads(capsys.readouterr().out)
    for key in ("images", "places", "matches", "precision_recall", "config"):
        assert cli[key] == matches[key], key
    assert (tmp_path / "cli.csv").read_text() == (runs / "matches.csv").read_text()


def test_every_function_the_readme_names_exists() -> None:
    import importlib

    text = README.read_text(encoding="utf-8")
    section = text[text.index("### Python API"):]
    section = section[:section.index("\n## ")].replace(".\n", ".")
    names = re.findall(r"`(fabslam\.app\.[a-z_]+)\.([a-z_]+)`", section)
    assert len(names) >= 7
    for module, name in names:
        assert callable(getattr(importlib.import_module(module), name)), f"{module}.{name}"


def _api_table() -> list[tuple[str, str, str, str]]:
    """(command, module, function, returned type or "") of each row of the README's table."""
    text = README.read_text(encoding="utf-8")
    section = text[text.index("### Python API"):]
    section = section[:section.index("\n## ")]
    rows = re.findall(r"^\| `fabslam ([^`]+)` \| `(fabslam\.app\.[a-z_]+)\.([a-z_]+)` \| (.*) \|$",
                      section, flags=re.M)
    return [(cmd, module, name, m.group(1) if (m := re.match(r"`([A-Za-z]+)`", ret)) else "")
            for cmd, module, name, ret in rows]


def test_every_command_has_a_library_call_in_the_readme_table() -> None:
    """Each command of the parser (and each `vocab` action, each `eval` and `run` mode the
    table names) has a row; each row's function exists and returns the record the table
    names, a frozen dataclass with `as_dict` (the printed JSON)."""
    import dataclasses
    import importlib
    import inspect

    from fabslam.cli.main import build_parser

    rows = _api_table()
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    assert {cmd.split()[0] for cmd, *_ in rows} == set(sub.choices)
    vocab = next(a for a in sub.choices["vocab"]._actions
                 if isinstance(a, argparse._SubParsersAction))
    assert {cmd.split()[1] for cmd, *_ in rows if cmd.startswith("vocab ")} == set(vocab.choices)
    typed = 0
    for cmd, module, name, returned in rows:
        func = getattr(importlib.import_module(module), name)
        annotation = inspect.signature(func).return_annotation
        if not returned:  # the YAML text; the demo's report (fabslam.app.demo is not typed yet)
            assert annotation in ("str", "dict"), (cmd, annotation)
            continue
        assert annotation == returned, (cmd, annotation, returned)
        record = getattr(importlib.import_module(module), returned)
        assert dataclasses.is_dataclass(record) and record.__dataclass_params__.frozen, returned
        assert callable(record.as_dict), returned
        typed += 1
    assert typed >= 12
