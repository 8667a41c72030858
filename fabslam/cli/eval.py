"""`fabslam eval`: compare a trajectory with a reference (poses or GPS)
(`fabslam.app.evaluate.evaluate_files` / `evaluate_gps_file`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from fabslam.cli.common import HelpFormatter, positive_float, print_json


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
        formatter_class=HelpFormatter,
    )
    p.add_argument("estimate", type=Path, metavar="ESTIMATE", help="estimated trajectory file")
    p.add_argument("reference", type=Path, metavar="REFERENCE", help="ground-truth file")
    p.add_argument(
        "--align",
        choices=("se3", "sim3", "none"),
        default="se3",
        help="alignment before the errors: se3, sim3 (monocular scale) or none",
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
        help="largest timestamp difference for TUM association, seconds",
    )
    p.add_argument(
        "--offset",
        type=float,
        default=0.0,
        metavar="S",
        help="seconds added to the estimate's timestamps before association",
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
        help="clock offsets searched, seconds",
    )
    g.add_argument(
        "--gps-outlier",
        type=positive_float,
        default=5.0,
        metavar="M",
        help="residual (m) above which a fix may be rejected as multipath",
    )
    p.set_defaults(handler=_cmd_eval)


def _cmd_eval(args: argparse.Namespace) -> int:
    from fabslam.app.evaluate import evaluate_files, evaluate_gps_file

    if args.gps:
        print_json(evaluate_gps_file(
            args.estimate, args.reference, gps_format=args.gps_format, times=args.times,
            align2d=args.align2d, up=None if args.gps_up is None else tuple(args.gps_up),
            offsets=tuple(args.gps_offsets), outlier_m=args.gps_outlier, plot=args.plot,
        ).as_dict())
    else:
        print_json(evaluate_files(args.estimate, args.reference, align=args.align,
                                  fmt=args.fmt, max_diff=args.max_diff, offset=args.offset,
                                  plot=args.plot).as_dict())
    return 0
