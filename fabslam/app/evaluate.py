"""`fabslam eval` as library calls: a trajectory file against a reference or a GPS log."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from backend.evaluation.metrics import AlignMode, compare
from fabslam.core.errors import ConfigError
from fabslam.core.poses_io import guess_format, read_trajectory

if TYPE_CHECKING:  # the GPS readers are imported only by `evaluate_gps_file`
    from backend.gps.evaluate import GpsEvaluation

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class EvaluationSummary:
    """What `evaluate_files` measured (the JSON `fabslam eval` prints, `as_dict`).

    Attributes:
        estimate, reference: the two trajectory files.
        format_estimate, format_reference: "kitti" or "tum", as read.
        metrics: `backend.evaluation.metrics.compare(...).metrics`: ATE (m), RPE, KITTI
            segment errors (null when the path is too short), end drift, alignment.
        plot: the figure written, if any.
    """

    estimate: Path
    reference: Path
    format_estimate: str
    format_reference: str
    metrics: dict[str, Any]
    plot: Path | None = None

    def as_dict(self) -> dict[str, Any]:
        """The files, their formats, the metrics flattened in, the plot path."""
        return {
            "estimate": str(self.estimate),
            "reference": str(self.reference),
            "format_estimate": self.format_estimate,
            "format_reference": self.format_reference,
            **self.metrics,
            "plot": None if self.plot is None else str(self.plot),
        }


@dataclass(frozen=True)
class GpsEvaluationSummary:
    """What `evaluate_gps_file` measured (the JSON `fabslam eval --gps` prints, `as_dict`).

    Attributes:
        evaluation: the clock offset, T_enu_w, residuals and the GPS reader's report
            (`backend.gps.evaluate.GpsEvaluation`).
        plot: the figure written, if any.
    """

    evaluation: GpsEvaluation
    plot: Path | None = None

    def as_dict(self) -> dict[str, Any]:
        """The alignment's numbers, where they came from, the plot path."""
        return {**self.evaluation.as_dict(), "plot": None if self.plot is None else str(self.plot)}

# The figures (matplotlib, ~1 s to import) and the GPS readers are imported inside the
# functions that need them: `fabslam eval` without --plot starts in half the time.


def evaluate_files(
    estimate: str | Path,
    reference: str | Path,
    *,
    align: AlignMode = "se3",
    fmt: str | None = None,
    max_diff: float = 0.01,
    offset: float = 0.0,
    plot: str | Path | None = None,
) -> EvaluationSummary:
    """ATE, RPE, KITTI segment errors and end drift of a trajectory file against a reference.

    KITTI files are matched by index (equal pose counts required), TUM files by timestamp.

    Args:
        estimate: estimated trajectory file (KITTI or TUM).
        reference: ground-truth file.
        align: "se3", "sim3" (monocular scale) or "none".
        fmt: "kitti" or "tum" for both files; None: guessed per file from the column count.
        max_diff: largest timestamp difference for TUM association (s).
        offset: seconds added to the estimate's timestamps before association.
        plot: figure of the aligned top view and the ATE along the path (.png/.pdf/.svg).

    Returns:
        The files, their formats, the metrics (`compare(...).metrics`) and the plot path
        (`EvaluationSummary`; `.as_dict()`: the JSON `fabslam eval` prints).
    """
    estimate, reference = Path(estimate), Path(reference)
    if plot is not None:
        from backend.evaluation.plots import image_format, plot_evaluation

        image_format(Path(plot))
    fmt_est = fmt or guess_format(estimate)
    fmt_ref = fmt or guess_format(reference)
    est = read_trajectory(estimate, fmt_est, drop_duplicate_times=True)
    ref = read_trajectory(reference, fmt_ref, drop_duplicate_times=True)
    by_index = fmt_est == fmt_ref == "kitti"
    if not by_index and "kitti" in (fmt_est, fmt_ref):
        logger.warning(
            "one KITTI file and one TUM file: matching by time, KITTI frame k at k/10 s"
        )
    ev = compare(est, ref, align, max_diff, offset, by_index, str(estimate), str(reference))
    if plot is not None:
        plot_evaluation(
            plot,
            ev.T_ref[:, :3, 3],
            ev.T_est_aligned[:, :3, 3],
            ev.distance_m,
            ev.ate_errors_m,
            labels=(estimate.name, reference.name),
            # KITTI cameras: y points down, so the ground plane is xz; TUM worlds are z up.
            plane="xz" if fmt_ref == "kitti" else "xy",
            title=f"{estimate.name}: ATE RMSE {ev.metrics['ate_rmse_m']:.3f} m ({align})",
        )
    return EvaluationSummary(estimate, reference, fmt_est, fmt_ref, dict(ev.metrics),
                             None if plot is None else Path(plot))


def offset_grid(lo: float, hi: float, step: float) -> np.ndarray:
    """Clock offsets lo, lo + step, ... below hi (s), bounded before allocating
    (`backend.gps.align.offset_grid`).

    Raises:
        ConfigError: unless lo < hi and step > 0.
        GpsError: non-finite values, or more than `backend.gps.align.MAX_OFFSETS` offsets.
    """
    from backend.gps.align import offset_grid as bounded_offset_grid

    if not (step > 0 and hi > lo):
        raise ConfigError(f"--gps-offsets: expected MIN < MAX and STEP > 0, found {lo} {hi} {step}")
    return bounded_offset_grid(lo, hi, step)


def evaluate_gps_file(
    estimate: str | Path,
    gps: str | Path,
    *,
    gps_format: str | None = None,
    times: str | Path | None = None,
    align2d: bool = False,
    up: tuple[float, float, float] | None = None,
    offsets: tuple[float, float, float] = (-2.0, 2.0, 0.01),
    outlier_m: float = 5.0,
    plot: str | Path | None = None,
) -> GpsEvaluationSummary:
    """Position RMSE of a trajectory file against a GPS log, with the receiver clock offset
    and the rigid frame T_enu_w estimated.

    Args:
        estimate: estimated trajectory file (KITTI or TUM).
        gps: the GPS log (ENU CSV, lat/lon CSV, NMEA GGA, KITTI OXTS folder).
        gps_format: "enu", "latlon", "nmea", "oxts"; None: detected.
        times: times of a KITTI-format estimate (None: <stem>_times.txt or times.txt beside
            it, else 10 Hz).
        align2d: align in the trajectory's ground plane and report horizontal RMSE.
        up: up direction in the estimate's frame for `align2d` (None: the normal of the
            trajectory's best-fit plane).
        offsets: (min, max, step) of the clock offsets searched (s).
        outlier_m: residual above which a fix may be rejected as multipath (m).
        plot: figure of the aligned top view and the residuals along the path.

    Returns:
        The evaluation and the plot path (`GpsEvaluationSummary`; `.as_dict()`: the JSON
        `fabslam eval --gps` prints).
    """
    from backend.gps.evaluate import evaluate_against_gps

    estimate, gps = Path(estimate), Path(gps)
    grid = offset_grid(*offsets)
    if plot is not None:
        from backend.evaluation.plots import image_format, plot_evaluation

        image_format(Path(plot))
    ev = evaluate_against_gps(
        estimate, gps, gps_format=gps_format, times=times, mode="2d" if align2d else "3d",
        offsets=grid, outlier_m=outlier_m, up_w=None if up is None else np.array(up),
    )
    if plot is not None:
        steps = np.linalg.norm(np.diff(ev.p_gps[:, :2], axis=0), axis=1)
        plot_evaluation(
            plot,
            ev.p_gps,
            ev.p_est_enu,
            np.concatenate([[0.0], np.cumsum(steps)]),
            ev.alignment.residuals_m,
            labels=(estimate.name, f"GPS {gps.name}"),
            plane="xy",
            title=f"{estimate.name} vs GPS: RMSE {ev.alignment.rmse_m:.3f} m, "
            f"offset {ev.alignment.offset_s:+.2f} s ({ev.alignment.mode})",
        )
    return GpsEvaluationSummary(ev, None if plot is None else Path(plot))
