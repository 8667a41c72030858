"""Evaluation of a trajectory file against a GPS log: read both, align, report residuals."""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from backend.gps.align import GpsAlignment, GpsAlignMode, align_gps
from backend.gps.readers import GpsReadReport, load_gps
from fabslam.core.errors import FabslamError, GpsError
from fabslam.core.geometry import transform_points

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class GpsEvaluation:
    """A trajectory file evaluated against a GPS log.

    Attributes:
        estimate: the trajectory file.
        times_source: where the trajectory's times came from (a file, or an assumption).
        alignment: the estimated clock offset, frame and residuals.
        gps: the GPS reader's report.
        p_gps: (K, 3) ENU positions of the fixes inside the trajectory's span (m).
        p_est_enu: (K, 3) trajectory positions at those fixes' times, mapped to ENU (m).
    """

    estimate: str
    times_source: str
    alignment: GpsAlignment
    gps: GpsReadReport
    p_gps: np.ndarray = field(repr=False)
    p_est_enu: np.ndarray = field(repr=False)

    def as_dict(self) -> dict[str, object]:
        """JSON-ready summary: the alignment's numbers first, then where they came from."""
        return {
            **self.alignment.as_dict(),
            "estimate": self.estimate,
            "times": self.times_source,
            "gps": self.gps.as_dict(),
        }


def _trajectory_with_times(
    estimate: Path, times: Path | None, hz: float
) -> tuple[np.ndarray, np.ndarray, str]:
    from fabslam.core.poses_io import guess_format, read_kitti_poses, read_times, read_trajectory

    fmt = guess_format(estimate)
    if fmt == "tum":
        if times is not None:
            logger.warning("%s: TUM file carries its own times; ignoring %s", estimate, times)
        traj = read_trajectory(estimate, "tum", drop_duplicate_times=True)
        return traj.t, traj.positions, f"{estimate} (TUM timestamps)"
    T_w_c = read_kitti_poses(estimate)
    if times is None:
        beside = (estimate.with_name(f"{estimate.stem}_times.txt"), estimate.parent / "times.txt")
        times = next((c for c in beside if c.is_file()), None)
    if times is None:
        logger.warning(
            "%s: KITTI poses carry no times and no times file was found (--times, %s_times.txt "
            "or times.txt beside it): assuming %.1f Hz",
            estimate,
            estimate.stem,
            hz,
        )
        return np.arange(len(T_w_c)) / hz, T_w_c[:, :3, 3], f"assumed {hz:g} Hz"
    t = read_times(times, expected_rows=len(T_w_c))
    return t, T_w_c[:, :3, 3], str(times)


def evaluate_against_gps(
    estimate: str | os.PathLike[str],
    gps_path: str | os.PathLike[str],
    gps_format: str | None = None,
    times: str | os.PathLike[str] | None = None,
    mode: GpsAlignMode = "3d",
    offsets: np.ndarray | None = None,
    outlier_m: float = 5.0,
    up_w: np.ndarray | None = None,
    hz: float = 10.0,
) -> GpsEvaluation:
    """Read a trajectory and a GPS log and align them (`align_gps`).

    Args:
        estimate: KITTI or TUM trajectory file. KITTI poses take their times from `times`,
            else from ``<stem>_times.txt`` or ``times.txt`` beside the file, else `hz`.
        gps_path: GPS file or OXTS folder (see `load_gps`).
        gps_format: one of `GPS_FORMATS`, or None to detect it.
        times: times file for a KITTI estimate (one time in seconds per line).
        mode, offsets, outlier_m, up_w: as in `align_gps`.
        hz: frame rate assumed for a KITTI estimate without any times file.

    Returns:
        The evaluation (alignment, reader report and matched positions for plotting).

    Raises:
        GpsError: unreadable GPS log or no usable overlap.
        TrajectoryError: unreadable trajectory or times file.
    """
    estimate = Path(estimate)
    log = load_gps(gps_path, gps_format)
    t_traj, p_traj, times_source = _trajectory_with_times(
        estimate, None if times is None else Path(times), hz
    )
    try:
        alignment = align_gps(t_traj, p_traj, log.fixes, mode, offsets, outlier_m, up_w)
    except FabslamError as exc:
        raise GpsError(f"{estimate} vs {gps_path}: {exc}") from exc
    idx = alignment.fix_index
    tq = log.fixes.t[idx] + alignment.clock_shift_s
    p_w = np.column_stack([np.interp(tq, t_traj, p_traj[:, i]) for i in range(3)])
    return GpsEvaluation(
        estimate=str(estimate),
        times_source=times_source,
        alignment=alignment,
        gps=log.report,
        p_gps=log.fixes.p_gps[idx],
        p_est_enu=transform_points(alignment.T_enu_w, p_w),
    )
