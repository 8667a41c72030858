"""Matplotlib figures: trajectory top views, errors along the path, precision-recall curves.

Figures are built on `matplotlib.figure.Figure` with the Agg canvas directly, never through
pyplot, so no global figure state leaks between calls or threads. Every file is written
atomically (temporary sibling, then rename): a reader never sees half a PNG.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from fabslam.core.atomic import atomic_file
from fabslam.core.errors import ConfigError, EvaluationError, TrajectoryError

logger = logging.getLogger(__name__)

# Axis indices of the top-view planes. KITTI cameras are x right, y down, z forward, so a
# KITTI top view is "xz"; TUM/EuRoC worlds are z up, so theirs is "xy".
PLANES: dict[str, tuple[int, int]] = {"xy": (0, 1), "xz": (0, 2), "yz": (1, 2)}

# Formats the Agg canvas writes (by file suffix).
IMAGE_FORMATS = ("png", "pdf", "svg", "jpg", "jpeg")

DPI = 110
# Drawn above the estimates (zorder) so that agreement still shows the dashes.
REFERENCE_STYLE: dict[str, Any] = {
    "color": "0.35", "linestyle": "--", "linewidth": 1.2, "zorder": 3
}


def image_format(path: str | os.PathLike[str]) -> str:
    """The image format named by a file's suffix.

    Raises:
        ConfigError: the suffix is missing or not one of IMAGE_FORMATS.
    """
    fmt = Path(path).suffix.lower().lstrip(".")
    if fmt not in IMAGE_FORMATS:
        raise ConfigError(
            f"{path}: cannot write a figure with suffix {Path(path).suffix or '(none)'!r}: "
            f"expected one of {', '.join('.' + f for f in IMAGE_FORMATS)}"
        )
    return fmt


def _save(fig: Figure, path: str | os.PathLike[str]) -> Path:
    """Lay the figure out and write it atomically in the format its suffix names."""
    fmt = image_format(path)
    FigureCanvasAgg(fig)
    fig.tight_layout()
    with atomic_file(path, "wb") as fh:
        fig.savefig(fh, format=fmt, dpi=DPI)
    logger.debug("wrote %s", path)
    return Path(path)


def _check_positions(p: np.ndarray, what: str) -> np.ndarray:
    p = np.asarray(p, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
        raise TrajectoryError(
            f"{what}: expected a non-empty (N, 3) position array, found {p.shape}"
        )
    return p


def _draw_top(
    ax: Axes,
    trajectories: Sequence[tuple[str, np.ndarray]],
    reference: tuple[str, np.ndarray] | None,
    loops: Sequence[tuple[np.ndarray, np.ndarray]],
    plane: str,
) -> None:
    if plane not in PLANES:
        raise ConfigError(f"unknown plot plane {plane!r}: expected one of {', '.join(PLANES)}")
    i, j = PLANES[plane]
    if reference is not None:
        label, p = reference
        p = _check_positions(p, f"plot reference {label!r}")
        ax.plot(p[:, i], p[:, j], label=label, **REFERENCE_STYLE)
    for label, p in trajectories:
        p = _check_positions(p, f"plot trajectory {label!r}")
        ax.plot(p[:, i], p[:, j], linewidth=1.4, label=label)
        ax.plot(p[0, i], p[0, j], marker="o", color="k", markersize=4)
    for k, (p_a, p_b) in enumerate(loops):
        seg = np.stack([np.asarray(p_a, dtype=np.float64), np.asarray(p_b, dtype=np.float64)])
        if seg.shape != (2, 3):
            raise TrajectoryError(f"loop {k}: expected two (3,) positions, found {seg.shape}")
        ax.plot(
            seg[:, i],
            seg[:, j],
            color="tab:red",
            linewidth=0.6,
            alpha=0.8,
            label="loops" if k == 0 else None,
        )
    ax.set_xlabel(f"{plane[0]} (m)")
    ax.set_ylabel(f"{plane[1]} (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, linewidth=0.3)
    ax.legend(loc="best", fontsize="small")


def _draw_errors(ax: Axes, distance_m: np.ndarray, errors_m: np.ndarray, ylabel: str) -> None:
    d = np.asarray(distance_m, dtype=np.float64)
    e = np.asarray(errors_m, dtype=np.float64)
    if d.ndim != 1 or d.shape != e.shape or len(d) == 0:
        raise TrajectoryError(
            f"errors over distance: expected two non-empty (N,) arrays, found {d.shape} and "
            f"{e.shape}"
        )
    ax.plot(d, e, linewidth=1.0, color="tab:blue")
    rmse = float(np.sqrt(np.mean(e**2)))
    ax.axhline(rmse, color="tab:orange", linewidth=0.8, linestyle=":", label=f"RMSE {rmse:.3f}")
    ax.set_xlabel("distance travelled (m)")
    ax.set_ylabel(ylabel)
    ax.set_ylim(bottom=0.0)
    ax.grid(True, linewidth=0.3)
    ax.legend(loc="best", fontsize="small")


def plot_trajectories_top(
    path: str | os.PathLike[str],
    trajectories: Sequence[tuple[str, np.ndarray]],
    loops: Sequence[tuple[np.ndarray, np.ndarray]] = (),
    title: str = "",
    plane: str = "xz",
    reference: tuple[str, np.ndarray] | None = None,
) -> Path:
    """Top view of trajectories, with optional ground truth and loop-closure segments.

    Args:
        path: output image (.png, .pdf, .svg, .jpg); written atomically.
        trajectories: (label, positions (N, 3) in m) pairs, all in one world frame.
        loops: (p_a (3,), p_b (3,)) position pairs drawn as thin lines (closed loops).
        title: figure title.
        plane: "xz" for KITTI camera frames (x right, z forward), "xy" for z-up worlds.
        reference: (label, positions (N, 3)) ground truth, drawn dashed gray.

    Returns:
        The written path.
    """
    fig = Figure(figsize=(7.0, 6.0))
    ax = fig.add_subplot()
    _draw_top(ax, trajectories, reference, loops, plane)
    if title:
        ax.set_title(title)
    return _save(fig, path)


def plot_errors_over_distance(
    path: str | os.PathLike[str],
    distance_m: np.ndarray,
    errors_m: np.ndarray,
    title: str = "",
    ylabel: str = "position error (m)",
) -> Path:
    """A per-pose error along the distance travelled.

    Args:
        path: output image; written atomically.
        distance_m: (N,) distance along the reference path at each pose (m).
        errors_m: (N,) error at each pose (m).
        title: figure title.
        ylabel: y-axis label.

    Returns:
        The written path.
    """
    fig = Figure(figsize=(8.0, 3.5))
    ax = fig.add_subplot()
    _draw_errors(ax, distance_m, errors_m, ylabel)
    if title:
        ax.set_title(title)
    return _save(fig, path)


def plot_evaluation(
    path: str | os.PathLike[str],
    p_ref: np.ndarray,
    p_est: np.ndarray,
    distance_m: np.ndarray,
    errors_m: np.ndarray,
    labels: tuple[str, str] = ("estimate", "reference"),
    plane: str = "xz",
    title: str = "",
) -> Path:
    """One figure for `fabslam eval`: aligned top view beside the ATE along the path.

    Args:
        path: output image; written atomically.
        p_ref: (N, 3) matched reference positions (m).
        p_est: (N, 3) matched estimate positions after alignment, reference frame (m).
        distance_m: (N,) distance along the reference at each pose (m).
        errors_m: (N,) ATE of each pose (m).
        labels: legend labels of the estimate and the reference.
        plane: top-view plane (see `plot_trajectories_top`).
        title: figure title.

    Returns:
        The written path.
    """
    fig = Figure(figsize=(13.0, 5.5))
    ax_top, ax_err = fig.subplots(1, 2, width_ratios=(1.0, 1.2))
    _draw_top(ax_top, [(labels[0], p_est)], (labels[1], p_ref), (), plane)
    ax_top.set_title("top view (aligned)")
    _draw_errors(ax_err, distance_m, errors_m, "ATE (m)")
    ax_err.set_title("ATE along the path")
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def plot_precision_recall(
    path: str | os.PathLike[str],
    curves: Sequence[tuple[str, np.ndarray, np.ndarray]],
    title: str = "precision-recall",
) -> Path:
    """Precision-recall curves (recall on x, precision on y), e.g. of place recognition.

    Args:
        path: output image; written atomically.
        curves: (label, precision (K,), recall (K,)) triples, values in [0, 1].
        title: figure title.

    Returns:
        The written path.
    """
    fig = Figure(figsize=(6.0, 5.0))
    ax = fig.add_subplot()
    for label, precision, recall in curves:
        prec = np.asarray(precision, dtype=np.float64)
        rec = np.asarray(recall, dtype=np.float64)
        if prec.ndim != 1 or prec.shape != rec.shape:
            raise EvaluationError(
                f"precision-recall curve {label!r}: expected two (K,) arrays of equal length, "
                f"found {prec.shape} and {rec.shape}"
            )
        ax.plot(rec, prec, marker=".", markersize=3, linewidth=1.2, label=label)
    ax.set_xlim(0.0, 1.02)
    ax.set_ylim(0.0, 1.02)
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.grid(True, linewidth=0.3)
    if curves:
        ax.legend(loc="lower left", fontsize="small")
    if title:
        ax.set_title(title)
    return _save(fig, path)
