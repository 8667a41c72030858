"""The `fabslam` command line: one module, one subcommand per job.

`build_parser()` builds the argparse tree; `run(args)` executes a parsed namespace and returns
an exit code; `main()` maps `FabslamError` to a one-line message (exit 1) and usage errors to
exit 2. Library code never prints: everything the user sees is written here.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from fabslam import __version__
from fabslam.errors import FabslamError
from fabslam.jsonutil import dumps

logger = logging.getLogger("fabslam")


class ProgressBar:
    """A `fabslam.progress.Progress` callback drawing a tqdm bar on a terminal (stderr)."""

    def __init__(self, desc: str, enabled: bool) -> None:
        self._desc = desc
        self._enabled = enabled and sys.stderr.isatty()
        self._bar = None

    def __call__(self, done: int, total: int, message: str = "") -> None:
        if not self._enabled:
            return
        if self._bar is None:
            from tqdm import tqdm

            self._bar = tqdm(total=total, desc=self._desc, unit="it", leave=False)
        self._bar.total = total
        self._bar.n = done
        if message:
            self._bar.set_postfix_str(message, refresh=False)
        self._bar.refresh()

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None


def print_json(obj: object) -> None:
    """Print one JSON object on stdout."""
    print(dumps(obj))


def _positive_int(s: str) -> int:
    v = int(s)
    if v <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, found {s}")
    return v


def _nonneg_int(s: str) -> int:
    v = int(s)
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, found {s}")
    return v


def _positive_float(s: str) -> float:
    v = float(s)
    if not v > 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, found {s}")
    return v


Handler = Callable[[argparse.Namespace], int]


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser (no side effects)."""
    parser = argparse.ArgumentParser(
        prog="fabslam",
        description="Visual SLAM backend: VO, FAB-MAP place recognition, GTSAM pose graphs.",
    )
    parser.add_argument("--version", action="version", version=f"fabslam {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    parser.add_argument(
        "-q", "--quiet", action="store_true", help="no progress bars, warnings only"
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for add in _SUBCOMMANDS:
        add(sub)
    return parser


# Each entry adds one subcommand parser and sets `handler` on it.
_SUBCOMMANDS: list[Callable[[argparse._SubParsersAction], None]] = []


def subcommand(fn: Callable[[argparse._SubParsersAction], None]) -> Callable:
    _SUBCOMMANDS.append(fn)
    return fn


# SUBCOMMANDS-BEGIN (each area adds its parser + handler pair below, in its own block)
@subcommand
def _add_eval(sub: argparse._SubParsersAction) -> None:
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
        type=_positive_float,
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
        type=_positive_float,
        default=5.0,
        metavar="M",
        help="residual (m) above which a fix may be rejected as multipath (default 5)",
    )
    p.set_defaults(handler=_cmd_eval)


def _cmd_eval_gps(args: argparse.Namespace) -> int:
    import numpy as np

    from backend.gps import evaluate_against_gps
    from fabslam.errors import ConfigError

    lo, hi, step = args.gps_offsets
    if not (step > 0 and hi > lo):
        raise ConfigError(f"--gps-offsets: expected MIN < MAX and STEP > 0, found {lo} {hi} {step}")
    # Round to the step's decimals so that grid values print as typed (-0.59, not -0.5899...).
    offsets = np.round(lo + np.arange(int(np.ceil((hi - lo) / step - 1e-9))) * step, 9)
    if args.plot is not None:
        from backend.plots import image_format

        image_format(args.plot)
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
        from backend.plots import plot_evaluation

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
    from backend.evaluation import compare
    from fabslam.poses_io import guess_format, read_trajectory

    if args.plot is not None:
        from backend.plots import image_format

        image_format(args.plot)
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
        from backend.plots import plot_evaluation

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


@subcommand
def _add_run(sub: argparse._SubParsersAction) -> None:
    from vo_frontend.datasets import FORMATS

    p = sub.add_parser(
        "run",
        help="reconstruct the trajectory of one sequence",
        description="Stereo VO over SEQUENCE, pose graph, evaluation against ground truth when "
        "found. Writes trajectory.kitti.txt, trajectory.tum, graph.g2o, loops.csv, report.json "
        "and plots/ into --out (atomically: built aside, renamed when complete).",
    )
    p.add_argument("sequence", type=Path, help="sequence folder (KITTI, EuRoC, TUM, image folder)")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--format", choices=FORMATS, default=None, help="force the sequence format")
    p.add_argument("--frames", type=_positive_int, default=None, help="only the first N frames")
    p.set_defaults(handler=_cmd_run)


def _cmd_run(args: argparse.Namespace) -> int:
    from backend.pipeline import process_sequence, write_run
    from vo_frontend.datasets import open_sequence

    seq = open_sequence(args.sequence, args.format)
    if args.frames is not None:
        seq = seq.head(args.frames)
    logger.info("%s: %d frames (%s)", seq.name, len(seq), seq.fmt)
    bar = ProgressBar("VO", enabled=not args.quiet)
    try:
        result = process_sequence(seq, progress=bar)
    finally:
        bar.close()
    write_run(args.out, seq, result)
    counts = result.report["counts"]
    summary = {
        "out": str(args.out),
        "frames": counts["frames"],
        "keyframes": counts["keyframes"],
        "segments": counts["segments"],
        "frames_per_s": result.report["throughput"]["frames_per_s_after_first"],
    }
    metrics = result.report.get("metrics")
    if metrics:
        summary.update(
            {k: metrics[k] for k in ("ate_rmse_m", "end_drift_pct", "kitti_t_err_pct")}
        )
    print_json(summary)
    return 0


# SUBCOMMANDS-END


def run(args: argparse.Namespace) -> int:
    """Execute a parsed command line; returns the exit code."""
    handler: Handler = args.handler
    return handler(args)


def _setup_logging(verbose: bool, quiet: bool) -> None:
    level = logging.DEBUG if verbose else logging.WARNING if quiet else logging.INFO
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level)


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point."""
    parser = build_parser()
    args = parser.parse_args(argv)
    _setup_logging(args.verbose, args.quiet)
    try:
        return run(args)
    except FabslamError as exc:
        print(f"fabslam: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("fabslam: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
