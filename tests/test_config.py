"""Configuration files: dataclass <-> dict <-> YAML, errors naming file and key, precedence of
the command line, `fabslam config`, and `--help` showing every default."""

from __future__ import annotations

import argparse
import enum
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import pytest
import yaml

from backend.graph.g2o import write_g2o
from backend.graph.optimize import OptimizeConfig
from backend.graph.posegraph import Edge, PoseGraph
from fabslam.app.config import SECTIONS, command_config, default_config, dump_defaults
from fabslam.app.pipeline import RunConfig
from fabslam.app.places import PlacesConfig
from fabslam.cli import config as config_cmd
from fabslam.cli.main import build_parser, main
from fabslam.core.config import apply_dict, load_config, to_dict
from fabslam.core.errors import ConfigError


class Colour(enum.Enum):
    RED = "red"
    BLUE = "blue"


@dataclass(frozen=True)
class Inner:
    k: int = 1
    scale: float | None = None

    def __post_init__(self) -> None:
        if self.k < 0:
            raise ConfigError(f"Inner.k must be >= 0, found {self.k}")


@dataclass(frozen=True)
class Outer:
    mode: Literal["fast", "exact"] = "fast"
    colour: Colour = Colour.RED
    sigmas: tuple[float, ...] = (0.1, 0.2)
    size: tuple[int, int] = (3, 4)
    flag: bool = False
    name: str = "x"
    inner: Inner = field(default_factory=lambda: Inner(k=7))


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


# ---- the generic machinery ------------------------------------------------------------------

def test_every_supported_type_round_trips_through_yaml() -> None:
    cfg = Outer(mode="exact", colour=Colour.BLUE, sigmas=(1.0, 2.0, 3.0), size=(5, 6), flag=True,
                name="y", inner=Inner(k=2, scale=0.5))
    data = yaml.safe_load(yaml.safe_dump(to_dict(cfg)))
    assert data["colour"] == "blue" and data["sigmas"] == [1.0, 2.0, 3.0]
    assert apply_dict(Outer(), data) == cfg


def test_partial_dict_keeps_the_defaults_of_the_base_including_nested_ones() -> None:
    # RunConfig.backend defaults to robust="pcm" (not OptimizeConfig's "none"): a file that
    # only sets backend.max_iters must keep it.
    cfg = apply_dict(RunConfig(), {"backend": {"max_iters": 7}})
    assert cfg.backend.robust == "pcm" and cfg.backend.max_iters == 7
    assert cfg.loops == RunConfig().loops
    assert apply_dict(Outer(), {"inner": {"scale": 2}}).inner == Inner(k=7, scale=2.0)


@pytest.mark.parametrize(("data", "message"), [
    ({"mode": "slow"}, "cfg.yaml: s.mode: expected one of 'fast', 'exact', found 'slow'"),
    ({"colour": "green"}, "cfg.yaml: s.colour: expected one of 'red', 'blue', found 'green'"),
    ({"sigmas": 3}, "cfg.yaml: s.sigmas: expected a list, found int 3"),
    ({"sigmas": [1, "a"]}, "cfg.yaml: s.sigmas[1]: expected a number, found 'a'"),
    ({"size": [1, 2, 3]}, "cfg.yaml: s.size: expected a list of 2 values, found 3"),
    ({"flag": 1}, "cfg.yaml: s.flag: expected true or false, found int 1"),
    ({"name": 3}, "cfg.yaml: s.name: expected a string, found int 3"),
    ({"inner": {"k": 1.5}}, "cfg.yaml: s.inner.k: expected an integer, found float 1.5"),
    ({"inner": {"k": True}}, "cfg.yaml: s.inner.k: expected an integer, found bool True"),
    ({"inner": {"scale": "abc"}}, "cfg.yaml: s.inner.scale: expected a number, found 'abc'"),
    ({"inner": 3}, "cfg.yaml: s.inner: expected a mapping of Inner fields, found int 3"),
    ({"inner": {"kk": 1}}, "cfg.yaml: s.inner.kk: unknown key (known keys of Inner: k, scale)"),
    ({"inner": {"k": -1}}, "cfg.yaml: s.inner: Inner.k must be >= 0, found -1"),
])
def test_bad_values_name_the_file_and_the_key_path(data: dict, message: str) -> None:
    with pytest.raises(ConfigError) as exc:
        apply_dict(Outer(), data, "cfg.yaml: s")
    assert str(exc.value) == message


def test_yaml_1_1_exponents_without_a_dot_read_as_numbers() -> None:
    # PyYAML reads `1e-5` as the string "1e-5"; a float field accepts it.
    data = yaml.safe_load("relative_error_tol: 1e-5\n")
    assert data["relative_error_tol"] == "1e-5"
    assert apply_dict(OptimizeConfig(), data).relative_error_tol == 1e-5


# ---- files and sections ---------------------------------------------------------------------

def test_defaults_dump_loads_back_identically(tmp_path: Path) -> None:
    path = _write(tmp_path / "all.yaml", dump_defaults())
    assert list(yaml.safe_load(path.read_text())) == list(SECTIONS)
    for section in SECTIONS:
        assert command_config(section, path) == default_config(section)
    assert SECTIONS == config_cmd.SECTIONS


def test_cli_dump_round_trips_and_a_changed_value_comes_back(tmp_path: Path, capsys) -> None:
    assert main(["config", "--dump", "--command", "run"]) == 0
    text = capsys.readouterr().out
    data = yaml.safe_load(text)
    assert list(data) == ["run"]
    assert apply_dict(RunConfig(), data["run"]) == RunConfig()
    data["run"]["loops"]["fabmap"]["match_threshold"] = 0.75
    path = _write(tmp_path / "c.yaml", yaml.safe_dump(data))
    cfg = command_config("run", path)
    assert cfg.loops.fabmap.match_threshold == 0.75
    assert cfg.loops.fabmap.ignore_recent == 20  # LoopConfig's default, not FabMapConfig's
    assert main(["config", "--check", str(path)]) == 0
    assert json.loads(capsys.readouterr().out) == {"config": str(path), "sections": ["run"]}


def test_unknown_key_through_the_cli_is_one_line_naming_file_and_key(tmp_path: Path,
                                                                     capsys) -> None:
    path = _write(tmp_path / "cfg.yaml", "run:\n  loops:\n    threshold: 0.5\n")
    assert main(["config", "--check", str(path)]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"fabslam: error: {path}: run.loops.threshold: unknown key")
    assert len(err.splitlines()) == 1
    path = _write(tmp_path / "cfg.yaml", "run:\n  loops:\n    min_probability: abc\n")
    assert main(["-q", "run", str(tmp_path), "--out", str(tmp_path / "o"), "--config",
                 str(path)]) == 1
    assert capsys.readouterr().err.strip() == (
        f"fabslam: error: {path}: run.loops.min_probability: expected a number, found 'abc'")
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(("text", "needle"), [
    ("runn:\n  seed: 1\n", "runn: unknown section (known: run, places, optimize)"),
    ("- 1\n- 2\n", "expected a mapping of sections"),
    ("run: [1, 2\n", "invalid YAML"),
    ("run: 3\n", "run: expected a mapping of RunConfig fields, found int 3"),
])
def test_bad_files_are_named(tmp_path: Path, text: str, needle: str) -> None:
    path = _write(tmp_path / "bad.yaml", text)
    with pytest.raises(ConfigError, match=str(path)) as exc:
        command_config("run", path)
    assert needle in str(exc.value)


def test_a_report_reads_as_its_config_block(tmp_path: Path) -> None:
    report = {"graph": "g.g2o", "final_chi2": 1.0,
              "config": {"optimize": {"robust": "pcm", "max_iters": 9}}}
    path = _write(tmp_path / "report.json", json.dumps(report))
    assert command_config("optimize", path) == OptimizeConfig(robust="pcm", max_iters=9)
    report["config"] = {"optimize": {"robust": "pcm", "max_iter": 9}}
    _write(path, json.dumps(report))
    with pytest.raises(ConfigError, match=r"report.json: optimize.max_iter: unknown key"):
        command_config("optimize", path)


def test_missing_file_and_missing_section(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="nope.yaml: cannot read"):
        load_config(tmp_path / "nope.yaml", "run", RunConfig(), SECTIONS)
    path = _write(tmp_path / "only_places.yaml", "places:\n  seed: 3\n")
    assert command_config("run", path) == RunConfig()
    assert command_config("places", path) == PlacesConfig(seed=3)
    assert command_config("run", _write(tmp_path / "empty.yaml", "")) == RunConfig()


# ---- precedence: defaults < file < command line ---------------------------------------------

def _square_graph(path: Path) -> Path:
    T = np.stack([np.eye(4)] * 4)
    for i, (x, y) in enumerate(((0, 0), (1, 0), (1, 1), (0, 1))):
        T[i, :3, 3] = (x, y, 0)
    g = PoseGraph.empty(3).add_vertices([(0, i) for i in range(4)], T)
    info = np.eye(6) * 100
    edges = [Edge("odometry", (0, i), (0, (i + 1) % 4), np.linalg.inv(T[i]) @ T[(i + 1) % 4],
                  info, i) for i in range(4)]
    write_g2o(path, g.add_edges(edges))
    return path


def test_optimize_command_line_overrides_the_file_which_overrides_defaults(
    tmp_path: Path, capsys
) -> None:
    graph = _square_graph(tmp_path / "sq.g2o")
    cfg = _write(tmp_path / "c.yaml", "optimize:\n  robust: huber\n  max_iters: 3\n"
                 "  pcm: {window: 4}\n")
    assert main(["-q", "optimize", str(graph), "--out", str(tmp_path / "o.g2o"), "--config",
                 str(cfg), "--max-iters", "5"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["robust"] == "huber"
    used = rep["config"]["optimize"]
    assert (used["robust"], used["max_iters"], used["pcm"]["window"]) == ("huber", 5, 4)
    assert used["init"] == "auto"  # the default start (issue 13)
    # The stored block reproduces the configuration.
    again = _write(tmp_path / "again.json", json.dumps(rep["config"]))
    assert command_config("optimize", again) == OptimizeConfig(
        robust="huber", max_iters=5, pcm=OptimizeConfig().pcm.__class__(window=4))


def test_places_options_override_the_file(tmp_path: Path, monkeypatch) -> None:
    import fabslam.app.places as places

    seen = {}

    def fake(dirs, out, config, **kwargs):  # noqa: ANN001, ANN003
        seen["config"] = config
        return places.PlacesSummary(Path(out), images=0, matches=0, config=config)

    monkeypatch.setattr(places, "recognise_places", fake)
    cfg = _write(tmp_path / "c.yaml", "places:\n  seed: 4\n  fabmap:\n    match_threshold: 0.5\n"
                 "    new_place: mean_field\n  vocabulary: {n_words: 300}\n")
    base = ["-q", "places", str(tmp_path), "--out", str(tmp_path / "m.csv"), "--config",
            str(cfg)]
    assert main(base) == 0
    c = seen["config"]
    assert (c.seed, c.fabmap.match_threshold, c.fabmap.new_place, c.vocabulary.n_words) == (
        4, 0.5, "mean_field", 300)
    assert c.features.max_features == 1000 and c.fabmap.hybrid is False
    assert main(base + ["--threshold", "0.8", "--new-place", "sampled", "--hybrid",
                        "--words", "200"]) == 0
    c = seen["config"]
    assert (c.seed, c.fabmap.match_threshold, c.fabmap.new_place, c.fabmap.hybrid,
            c.vocabulary.n_words) == (4, 0.8, "sampled", True, 200)
    assert main(["-q", "places", str(tmp_path), "--out", str(tmp_path / "m.csv")]) == 0
    assert seen["config"] == PlacesConfig()


def test_run_no_loops_overrides_the_file(tmp_path: Path, monkeypatch) -> None:
    import fabslam.app.run as run

    seen = {}

    class Report:
        def as_dict(self) -> dict:
            return {}

    def fake(sequence, out, config, **kwargs):  # noqa: ANN001, ANN003
        seen["config"] = config
        return Report()

    monkeypatch.setattr(run, "run_sequence", fake)
    cfg = _write(tmp_path / "c.yaml", "run:\n  seed: 9\n  loops: {enabled: true}\n")
    argv = ["-q", "run", str(tmp_path), "--out", str(tmp_path / "o"), "--config", str(cfg)]
    assert main(argv) == 0
    assert seen["config"].seed == 9 and seen["config"].loops.enabled
    assert main(argv + ["--no-loops"]) == 0
    assert seen["config"].seed == 9 and not seen["config"].loops.enabled


# ---- help -----------------------------------------------------------------------------------

def _subparsers(parser: argparse.ArgumentParser, prefix: str = ""):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield f"{prefix}{name}", sub
                yield from _subparsers(sub, f"{prefix}{name} ")


def test_help_shows_every_default_once_and_no_stale_names() -> None:
    commands = dict(_subparsers(build_parser()))
    assert {"run", "places", "optimize", "vocab train", "merge", "config"} <= set(commands)
    for name, parser in commands.items():
        text = " ".join(parser.format_help().split())
        options = text[text.index("options:"):]
        for action in parser._actions:
            if not action.option_strings or action.nargs == 0 or action.default is None:
                continue
            assert action.help, f"{name} {action.option_strings[0]} has no help"
            opt = action.option_strings[-1]
            shown = parser._get_formatter()._get_help_string(action)
            assert shown.count("(default: ") == 1, f"{name} {opt}: {shown}"
            assert " ".join((shown % {"default": action.default}).split()) in options, opt
        assert "(default " not in text, name  # hand-written duplicates are gone
        assert "MAP_C" not in text
    opt = " ".join(commands["optimize"].format_help().split())
    assert "(default: auto)" in opt and "(default: 100)" in opt and "(default: none)" in opt
    train = " ".join(commands["vocab train"].format_help().split())
    for default in ("(default: 10000, at most a tenth", "(default: 0)", "(default: 1000)",
                    "(default: rootsift)"):
        assert default in train
    places = " ".join(commands["places"].format_help().split())
    assert "2500 words" in places and "FAB-MAP 2.0" in places
