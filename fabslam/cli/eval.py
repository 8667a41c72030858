"""`fabslam eval`: compare a trajectory with a reference (poses or GPS)."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from fabslam.cli.common import check_plot, positive_float, print_json

logger = logging.getLogger("fabslam")


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "eval",
        help="compare an estimated trajectory with a reference (ATE, RPE, KITTI errors)",
        description=(
            "Align ESTIMATE onto REFERENCE and print one JSON object: ATE (as evo_ape), "
            "frame-to-frame RPE (as evo_rpe --delta 1), KITTI devkit segment errors "
            "(100..800 m; null when the path is shorter) and end drift. KITTI files are "
            "matched by index (equal pose counts required), TUM files by timestamp."
        ),
    )
    p.add_argument("estimate", type=Path, metavar="ESTIMATE", help="estimated trajectory file")
    p.add_argument("reference", type=Path, metavar="REFERENCE", help="ground-truth file")
    p.add_argument(
        "--align",
        choices=("se3", "sim3", "none"),
        default="se3",
        help="alignment before the errors: se3 (default), sim3 (monocular scale) or none",
    )
    p.add_argument(
        "--format",
        dest="fmt",
        choices=("kitti", "tum"),
        default=None,
        help="format of both files (default: guessed per file from the column count)",
    )
    p.add_argument(
        "--max-diff",
        type=positive_float,
        default=0.01,
        metavar="S",
        help="largest timestamp difference for TUM association, seconds (default 0.01)",
    )
    p.add_argument(
        "--offset",
        type=float,
        default=0.0,
        metavar="S",
        help="seconds added to the estimate's timestamps before association (default 0)",
    )
    p.add_argument(
        "--plot",
        type=Path,
        metavar="FILE",
        help="write a figure (.png, .pdf, .svg): aligned top view and ATE along the path",
    )
    g = p.add_argument_group(
        "GPS mode",
        "with --gps, REFERENCE is a GPS log; the receiver clock offset (searched in "
        "--gps-offsets) and the rigid frame T_enu_w are estimated and reported with the "
        "position RMSE (--align, --format, --max-diff and --offset do not apply)",
    )
    g.add_argument("--gps", action="store_true", help="evaluate ESTIMATE against a GPS log")
    g.add_argument(
        "--gps-format",
        choices=("enu", "latlon", "nmea", "oxts"),
        default=None,
        help="GPS log format (default: detected): ENU CSV, lat/lon CSV, NMEA GGA, KITTI OXTS dir",
    )
    g.add_argument(
        "--times",
        type=Path,
        metavar="FILE",
        help="times of a KITTI-format ESTIMATE (default: <stem>_times.txt or times.txt beside "
        "it, else 10 Hz)",
    )
    g.add_argument(
        "--align2d",
        action="store_true",
        help="align in the trajectory's ground plane (yaw + east/north + height offset) and "
        "report horizontal RMSE (default: full 3-D rigid alignment)",
    )
    g.add_argument(
        "--gps-up",
        type=float,
        nargs=3,
        metavar=("X", "Y", "Z"),
        default=None,
        help="up direction in the estimate's frame for --align2d (default: normal of the "
        "trajectory's best-fit plane); e.g. 0 -1 0 for KITTI camera frames",
    )
    g.add_argument(
        "--gps-offsets",
        type=float,
        nargs=3,
        metavar=("MIN", "MAX", "STEP"),
        default=(-2.0, 2.0, 0.01),
        help="clock offsets searched, seconds (default -2 2 0.01)",
    )
    g.add_argument(
        "--gps-outlier",
        type=positive_float,
        default=5.0,
        metavar="M",
        help="residual (m) above which a fix may be rejected as multipath (default 5)",
    )
    p.set_defaults(handler=_cmd_eval)


def _cmd_eval_gps(args: argparse.Namespace) -> int:
    import numpy as np

    from backend.gps.align import offset_grid
    from backend.gps.evaluate import evaluate_against_gps
    from fabslam.core.errors import ConfigError

    lo, hi, step = args.gps_offsets
    if not (step > 0 and hi > lo):
        raise ConfigError(f"--gps-offsets: expected MIN < MAX and STEP > 0, found {lo} {hi} {step}")
    offsets = offset_grid(lo, hi, step)
    check_plot(args.plot)
    ev = evaluate_against_gps(
        args.estimate,
        args.reference,
        gps_format=args.gps_format,
        times=args.times,
        mode="2d" if args.align2d else "3d",
        offsets=offsets,
        outlier_m=args.gps_outlier,
        up_w=None if args.gps_up is None else np.array(args.gps_up),
    )
    if args.plot is not None:
        from backend.evaluation.plots import plot_evaluation

        steps = np.linalg.norm(np.diff(ev.p_gps[:, :2], axis=0), axis=1)
        plot_evaluation(
            args.plot,
            ev.p_gps,
            ev.p_est_enu,
            np.concatenate([[0.0], np.cumsum(steps)]),
            ev.alignment.residuals_m,
            labels=(args.estimate.name, f"GPS {args.reference.name}"),
            plane="xy",
            title=f"{args.estimate.name} vs GPS: RMSE {ev.alignment.rmse_m:.3f} m, "
            f"offset {ev.alignment.offset_s:+.2f} s ({ev.alignment.mode})",
        )
    print_json({**ev.as_dict(), "plot": None if args.plot is None else str(args.plot)})
    return 0


def _cmd_eval(args: argparse.Namespace) -> int:
    if args.gps:
        return _cmd_eval_gps(args)
    from backend.evaluation.metrics import compare
    from fabslam.core.poses_io import guess_format, read_trajectory

    check_plot(args.plot)
    fmt_est = args.fmt or guess_format(args.estimate)
    fmt_ref = args.fmt or guess_format(args.reference)
    est = read_trajectory(args.estimate, fmt_est, drop_duplicate_times=True)
    ref = read_trajectory(args.reference, fmt_ref, drop_duplicate_times=True)
    by_index = fmt_est == fmt_ref == "kitti"
    if not by_index and "kitti" in (fmt_est, fmt_ref):
        logger.warning(
            "one KITTI file and one TUM file: matching by time, KITTI frame k at k/10 s"
        )
    ev = compare(
        est,
        ref,
        args.align,
        args.max_diff,
        args.offset,
        by_index,
        str(args.estimate),
        str(args.reference),
    )
    if args.plot is not None:
        from backend.evaluation.plots import plot_evaluation

        plot_evaluation(
            args.plot,
            ev.T_ref[:, :3, 3],
            ev.T_est_aligned[:, :3, 3],
            ev.distance_m,
            ev.ate_errors_m,
            labels=(args.estimate.name, args.reference.name),
            # KITTI cameras: y points down, so the ground plane is xz; TUM worlds are z up.
            plane="xz" if fmt_ref == "kitti" else "xy",
            title=f"{args.estimate.name}: ATE RMSE {ev.metrics['ate_rmse_m']:.3f} m "
            f"({args.align})",
        )
    print_json(
        {
            "estimate": str(args.estimate),
            "reference": str(args.reference),
            "format_estimate": fmt_est,
            "format_reference": fmt_ref,
            **ev.metrics,
            "plot": None if args.plot is None else str(args.plot),
        }
    )
    return 0
