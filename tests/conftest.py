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
