"""backend.evaluation.plots: valid images written atomically, no pyplot state, clear errors."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread

from backend.evaluation.plots import (
    plot_errors_over_distance,
    plot_evaluation,
    plot_precision_recall,
    plot_trajectories_top,
)
from fabslam.core.errors import ConfigError, EvaluationError, TrajectoryError
from tests.conftest import REPO

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _loop_path(n: int = 80) -> np.ndarray:
    a = np.linspace(0, 2 * np.pi, n)
    return np.stack([20 * np.cos(a), 0.3 * np.sin(3 * a), 30 * np.sin(a)], axis=1)


def _assert_only_png(folder: Path, name: str) -> None:
    assert sorted(p.name for p in folder.iterdir()) == [name]
    data = (folder / name).read_bytes()
    assert data[:8] == PNG_MAGIC
    img = imread(folder / name)
    assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100


def test_top_view_with_reference_and_loops(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    p_gt = _loop_path()
    p_est = p_gt + rng.normal(0, 0.3, p_gt.shape)
    out = plot_trajectories_top(
        tmp_path / "traj.png",
        [("VO", p_est)],
        loops=[(p_est[0], p_est[-1]), (p_est[10], p_est[50])],
        title="demo",
        plane="xz",
        reference=("ground truth", p_gt),
    )
    assert out == tmp_path / "traj.png"
    _assert_only_png(tmp_path, "traj.png")


def test_errors_over_distance_and_precision_recall(tmp_path: Path) -> None:
    d = np.linspace(0, 60, 51)
    plot_errors_over_distance(tmp_path / "err.png", d, 0.01 * d, title="ATE")
    _assert_only_png(tmp_path, "err.png")
    (tmp_path / "err.png").unlink()
    recall = np.linspace(0, 1, 11)
    plot_precision_recall(tmp_path / "pr.png", [("FAB-MAP", 1 - 0.5 * recall**2, recall)])
    _assert_only_png(tmp_path, "pr.png")


def test_evaluation_figure_overwrites_atomically(tmp_path: Path) -> None:
    p = _loop_path()
    target = tmp_path / "sub" / "eval.png"
    target.parent.mkdir()
    target.write_bytes(b"old")
    plot_evaluation(target, p, p + 0.1, np.arange(len(p), dtype=float), np.full(len(p), 0.1))
    _assert_only_png(target.parent, "eval.png")


def test_bad_input_leaves_no_file(tmp_path: Path) -> None:
    p = _loop_path()
    with pytest.raises(ConfigError, match=r"suffix '\.bmpx'"):
        plot_trajectories_top(tmp_path / "traj.bmpx", [("VO", p)])
    with pytest.raises(ConfigError, match="unknown plot plane 'xw'"):
        plot_trajectories_top(tmp_path / "traj.png", [("VO", p)], plane="xw")
    with pytest.raises(TrajectoryError, match=r"expected a non-empty \(N, 3\) position array"):
        plot_trajectories_top(tmp_path / "traj.png", [("VO", p[:, :2])])
    with pytest.raises(TrajectoryError, match=r"found \(5,\) and \(4,\)"):
        plot_errors_over_distance(tmp_path / "err.png", np.zeros(5), np.zeros(4))
    with pytest.raises(EvaluationError, match="curve 'x'"):
        plot_precision_recall(tmp_path / "pr.png", [("x", np.zeros(3), np.zeros(2))])
    assert list(tmp_path.iterdir()) == []


def test_plots_do_not_use_pyplot(tmp_path: Path) -> None:
    code = (
        "import sys, numpy as np\n"
        "from backend.evaluation.plots import plot_errors_over_distance\n"
        f"plot_errors_over_distance({str(tmp_path / 'e.png')!r}, np.arange(3.0), np.ones(3))\n"
        "assert 'matplotlib.pyplot' not in sys.modules, 'pyplot was imported'\n"
    )
    subprocess.run([sys.executable, "-c", code], cwd=REPO, check=True, timeout=120)
    assert (tmp_path / "e.png").read_bytes()[:8] == PNG_MAGIC
