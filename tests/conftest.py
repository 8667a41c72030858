"""Shared fixtures: the real data folder (FABSLAM_DATA, default ../shared/data)."""

from __future__ import annotations

import importlib
import os
import sys
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING

import pytest

if TYPE_CHECKING:
    from sequences.synthetic.generate import TownConfig

REPO = Path(__file__).resolve().parents[1]


def data_root() -> Path:
    return Path(os.environ.get("FABSLAM_DATA", REPO.parent / "shared" / "data")).resolve()


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The shared real-data folder; tests using it skip when it is absent."""
    root = data_root()
    if not root.is_dir():
        pytest.skip(f"real data not found at {root} (set FABSLAM_DATA to its location)")
    return root


@pytest.fixture(scope="session")
def shared_town(tmp_path_factory: pytest.TempPathFactory) -> Callable[[TownConfig], Path]:
    """`ensure_town` into one folder per town configuration for the whole test session:
    modules that ask for the same town (e.g. the seed-4 town the batch and multisession
    tests learn their vocabularies from) render it once. The folder is shared: read it, copy
    out of it, never write into it."""
    from sequences.synthetic.generate import config_key, ensure_town

    root = tmp_path_factory.getbasetemp() / "shared-towns"

    def get(config: TownConfig) -> Path:
        return ensure_town(root / config_key(config), config)

    return get


# The test files that take longest (towns rendered, frames run), roughly longest first: in
# a full xdist run at load ~40 their tests took, summed per file, gps_mono 937 s,
# mono_loops 920, demo 592, gps_map 543, batch 374, multisession 335, appearance_real 300,
# synthetic_generate 211, map_reliability 174, optimize_batch 161, refine 151,
# fast_drive 131, dense 101, cli_run 36; every other file less than 60. Under pytest-xdist
# (the README's full-suite command: `-n 2 --dist loadfile --no-loadscope-reorder`) each
# worker, when free, takes the next file in collection order; handing out the longest files
# first keeps one worker from starting a long file while the other has nothing left
# (longest processing time first).
# Files not listed keep their order, after these. A stale list costs time, never a result.
LONGEST_FIRST = (
    "test_gps_mono.py", "test_mono_loops.py", "test_multisession.py", "test_batch.py",
    "test_demo.py", "test_gps_map.py", "test_fast_drive.py", "test_refine.py",
    "test_map_reliability.py", "test_dense.py", "test_appearance_real.py",
    "test_synthetic_generate.py", "test_optimize_batch.py", "test_verify.py",
    "test_cli_run.py",
)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Under xdist, the files of `LONGEST_FIRST` first (a stable sort: the tests of a file
    keep their order); a run without xdist keeps pytest's order."""
    if "PYTEST_XDIST_WORKER" not in os.environ:
        return
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))


def benchmark_module(name: str) -> ModuleType:
    """A script of benchmarks/ imported as a module (for tests that reuse its problems)."""
    sys.path.insert(0, str(REPO / "benchmarks"))
    try:
        return importlib.import_module(name)
    finally:
        sys.path.remove(str(REPO / "benchmarks"))


def need(path: Path) -> Path:
    """Skip the calling test unless `path` exists."""
    if not path.exists():
        pytest.skip(f"needs {path} (part of the shared data; set FABSLAM_DATA)")
    return path


@pytest.fixture(autouse=True)
def _private_user_cache(monkeypatch: pytest.MonkeyPatch,
                        tmp_path_factory: pytest.TempPathFactory) -> None:
    """Tests never read or write the user's cache (`fabslam demo` keeps towns there); they
    share one of their own for the session."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path_factory.getbasetemp() / "xdg-cache"))
