"""Shared fixtures: the real data folder (FABSLAM_DATA, default ../shared/data)."""

from __future__ import annotations

import importlib
import os
import sys
from pathlib import Path
from types import ModuleType

import pytest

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
