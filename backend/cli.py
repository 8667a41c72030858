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

logger = logging.getLogger("fabslam")


class ProgressBar:
    """A `fabslam.progress.Progress` callback drawing a tqdm bar on a terminal (stderr); as a
    context manager it closes the bar on exit."""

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

    def __enter__(self) -> ProgressBar:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _check_plot(path: Path | None) -> None:
    """Refuse an unsupported figure suffix before any work is done."""
    if path is not None:
        from backend.plots import image_format

        image_format(path)


def print_json(obj: object) -> None:
    """Print one JSON object on stdout."""
    # Imported here: jsonutil pulls in numpy, which `--help` and usage errors never need.
    from fabslam.jsonutil import dumps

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

# vo_frontend.datasets.FORMATS, spelled out so that building the parser imports no readers
# (OpenCV): `fabslam optimize` and `fabslam eval` start in a fraction of the time. A test
# keeps the two equal.
SEQUENCE_FORMATS = ("kitti", "euroc", "tum", "folder", "synthetic")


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
    _check_plot(args.plot)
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

    _check_plot(args.plot)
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
    p = sub.add_parser(
        "run",
        help="reconstruct the trajectory of one sequence",
        description="Stereo VO over SEQUENCE, pose graph, evaluation against ground truth when "
        "found. Writes trajectory.kitti.txt, trajectory.tum, graph.g2o, loops.csv, report.json "
        "and plots/ into --out (atomically: built aside, renamed when complete).",
    )
    p.add_argument("sequence", type=Path, help="sequence folder (KITTI, EuRoC, TUM, image folder)")
    p.add_argument("--out", type=Path, default=None,
                   help="output folder (required unless --map is given)")
    p.add_argument("--map", type=Path, default=None,
                   help="multi-session map folder: created, or the sequence is added to it as "
                   "a new session")
    p.add_argument("--format", choices=SEQUENCE_FORMATS, default=None,
                   help="force the sequence format")
    p.add_argument("--frames", type=_positive_int, default=None, help="only the first N frames")
    p.add_argument("--vocab", type=Path, default=None,
                   help="FAB-MAP vocabulary (from `fabslam vocab train`) for loop closing; "
                   "without it loops are not closed")
    p.add_argument("--no-loops", action="store_true", help="VO and odometry graph only")
    p.add_argument("--gps", type=Path, default=None,
                   help="GPS log to fuse (ENU CSV, NMEA GGA, KITTI OXTS folder, lat/lon CSV); "
                   "its frame and clock offset are estimated")
    p.set_defaults(handler=_cmd_run)


def _cmd_run(args: argparse.Namespace) -> int:
    from appearance.vocabulary import load_vocabulary
    from backend.pipeline import LoopConfig, RunConfig, process_sequence, write_run
    from vo_frontend.datasets import open_sequence

    if args.out is None and args.map is None:
        raise _usage_error(args, "run: give --out DIR, --map MAPDIR, or both")
    if args.map is not None and args.gps is not None:
        raise _usage_error(args, "run: --gps fuses one session; it cannot be combined with --map")
    seq = open_sequence(args.sequence, args.format)
    if args.frames is not None:
        seq = seq.head(args.frames)
    logger.info("%s: %d frames (%s)", seq.name, len(seq), seq.fmt)
    config = RunConfig(loops=LoopConfig(enabled=not args.no_loops))
    if args.map is not None:
        return _run_into_map(args, seq, config)
    vocab = None
    if args.vocab is not None and not args.no_loops:
        vocab = load_vocabulary(args.vocab)
    elif not args.no_loops:
        logger.warning("no --vocab given: loops are not closed (train one with `fabslam vocab "
                       "train` on images of your environment)")
    gps = None
    if args.gps is not None:
        from backend.gps import read_gps

        gps = read_gps(args.gps)
    with ProgressBar("VO", enabled=not args.quiet) as bar:
        result = process_sequence(seq, config, vocab, progress=bar, gps=gps)
    write_run(args.out, seq, result)
    counts = result.report["counts"]
    summary = {
        "out": str(args.out),
        "frames": counts["frames"],
        "keyframes": counts["keyframes"],
        "segments": counts["segments"],
        "loops_accepted": counts["loops_accepted"],
        "frames_per_s": result.report["throughput"]["frames_per_s_after_first"],
    }
    if result.report["gps"] is not None:
        summary["gps"] = {k: result.report["gps"][k]
                          for k in ("fixes_used", "gps_rmse_m", "offset_s")}
    metrics = result.report.get("metrics")
    if metrics:
        summary.update(
            {k: metrics[k] for k in ("ate_rmse_m", "end_drift_pct", "kitti_t_err_pct")}
        )
    print_json(summary)
    return 0


def _usage_error(args: argparse.Namespace, message: str) -> SystemExit:
    print(f"fabslam: error: {message}", file=sys.stderr)
    return SystemExit(2)


def _run_into_map(args: argparse.Namespace, seq, config) -> int:
    from appearance.vocabulary import load_vocabulary
    from backend.multisession import add_session
    from backend.sessions import is_map, load_map, save_map
    from fabslam.errors import MapError

    smap = None
    if args.map.exists():
        if is_map(args.map):
            smap = load_map(args.map)
        elif args.map.is_dir() and not any(args.map.iterdir()):
            pass
        else:
            raise MapError(f"{args.map}: exists and is not a fabslam map (no map.json)")
    if smap is not None:
        vocab = smap.vocabulary
        if args.vocab is not None:
            logger.warning("--vocab ignored: the map keeps the vocabulary it was built with")
    elif args.vocab is not None:
        vocab = load_vocabulary(args.vocab)
    else:
        raise MapError("a new map needs a vocabulary: give --vocab FILE "
                       "(train one with `fabslam vocab train`)")
    with ProgressBar(f"VO {seq.name}", enabled=not args.quiet) as bar:
        new_map, report = add_session(smap, seq, vocab, config, progress=bar)
    save_map(args.map, new_map)
    report["map"] = str(args.map)
    if args.out is not None:
        from backend.export import export_map

        export_map(new_map, args.out)
        report["export"] = str(args.out)
    print_json(report)
    return 0


@subcommand
def _add_merge(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "merge",
        help="merge two maps built independently into one",
        description="Re-quantise MAP_B with MAP_A's vocabulary if they differ, find and verify "
        "the closures between them, optimise the union (robust to wrong closures) and write "
        "MAP_C atomically. The inputs are not changed.",
    )
    p.add_argument("map_a", type=Path)
    p.add_argument("map_b", type=Path)
    p.add_argument("--out", type=Path, required=True, help="the merged map folder")
    p.set_defaults(handler=_cmd_merge)


def _cmd_merge(args: argparse.Namespace) -> int:
    from backend.multisession import merge_maps
    from backend.sessions import load_map, save_map

    merged, report = merge_maps(load_map(args.map_a), load_map(args.map_b))
    save_map(args.out, merged)
    report["map"] = str(args.out)
    print_json(report)
    return 0


@subcommand
def _add_export(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "export",
        help="write a map's trajectories, graph, loops, report and plots",
        description="Per-session trajectories in the common frame (KITTI and TUM), graph.g2o, "
        "loops.csv, report.json (sessions, components, closures, metrics when ground truth "
        "is found) and plots/ (all sessions in one top view, closures drawn).",
    )
    p.add_argument("map", type=Path)
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.set_defaults(handler=_cmd_export)


def _cmd_export(args: argparse.Namespace) -> int:
    from backend.export import export_map
    from backend.sessions import load_map

    report = export_map(load_map(args.map), args.out)
    print_json({"out": str(args.out), "components": report["components"],
                "metrics": report["metrics"]})
    return 0


@subcommand
def _add_optimize(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "optimize",
        help="optimise a g2o pose graph (LM, robust to wrong loop closures)",
        description="Read a g2o pose graph (SE2 or SE3:QUAT), optimise it with gtsam and write "
        "the result atomically. Prints one JSON object: costs (chi2 and gtsam error = 0.5 "
        "chi2), iterations, time, counts and the ids (0-based file order) of rejected edges. "
        "A diverging optimisation exits 1 and writes nothing.",
    )
    p.add_argument("graph", type=Path, help="input .g2o file")
    p.add_argument("--out", type=Path, required=True, help="output .g2o file")
    p.add_argument(
        "--robust", choices=("none", "huber", "cauchy", "gnc", "pcm"), default="none",
        help="handling of wrong loop closures (default none)",
    )
    p.add_argument(
        "--init", choices=("file", "odometry", "chordal"), default="file",
        help="initial guess: the file's vertices, odometry chaining or chordal relaxation",
    )
    p.add_argument("--max-iters", type=_positive_int, default=100, help="LM iteration limit")
    p.set_defaults(handler=_cmd_optimize)


def _cmd_optimize(args: argparse.Namespace) -> int:
    import time

    from backend.g2o import load_g2o, write_g2o
    from backend.optimize import OptimizeConfig, optimize

    t0 = time.perf_counter()
    g2o = load_g2o(args.graph)
    graph = g2o.graph
    config = OptimizeConfig(robust=args.robust, init=args.init, max_iters=args.max_iters)
    result = optimize(graph, config, g2o_path=g2o.gtsam_path)
    write_g2o(args.out, result.graph, g2o.edge_records)
    print_json(
        {
            "graph": str(args.graph),
            "out": str(args.out),
            "robust": args.robust,
            "init": args.init,
            "initial_chi2": result.initial_chi2,
            "final_chi2": result.final_chi2,
            "initial_gtsam_error": result.initial_error,
            "final_gtsam_error": result.final_error,
            "iterations": result.iterations,
            "converged": result.converged,
            "time_s": time.perf_counter() - t0,
            "optimize_time_s": result.time_s,
            "n_vertices": graph.n_vertices,
            "n_edges": graph.n_edges,
            "n_loops": int(graph.kind_mask("loop").sum()),
            "rejected_edges": list(result.rejected_edge_ids),
        }
    )
    return 0


@subcommand
def _add_vocab(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "vocab",
        help="visual vocabularies for place recognition",
        description="Visual vocabularies (k-means words, coarse-to-fine index, Chow-Liu tree).",
    )
    vsub = p.add_subparsers(dest="vocab_command", metavar="ACTION", required=True)
    t = vsub.add_parser(
        "train",
        help="learn a vocabulary from images",
        description="Learn visual words from the SIFT/RootSIFT descriptors of IMAGES_OR_DIRS "
        "(folders: their images in name order), the Chow-Liu tree over the training images' "
        "word occurrences, and store both with the training word lists (FAB-MAP's new-place "
        "samples) in one versioned .npz.",
    )
    t.add_argument("inputs", nargs="+", type=Path, metavar="IMAGES_OR_DIRS")
    t.add_argument("--out", type=Path, required=True, help="vocabulary file (.npz)")
    t.add_argument("--words", type=_positive_int, default=None,
                   help="vocabulary size (default: 10000, at most a tenth of the training "
                        "descriptors)")
    t.add_argument("--seed", type=_nonneg_int, default=0, help="random seed")
    t.add_argument("--features", type=_positive_int, default=1000, help="features per image")
    t.add_argument("--descriptor", choices=("rootsift", "sift"), default="rootsift")
    t.set_defaults(handler=_cmd_vocab_train)

    q = sub.add_parser(
        "places",
        help="FAB-MAP place recognition over image folders",
        description="Run FAB-MAP over the images of DIR... in order (name order within a "
        "folder, folders one after another). Writes one CSV row per image: "
        "index,path,match_index,match_path,probability (match_index -1: a new place). "
        "With --truth (CSV of index pairs i,j or a square 0/1 .npy matrix) prints "
        "precision-recall; --plot draws the curve.",
    )
    q.add_argument("dirs", nargs="+", type=Path, metavar="DIR")
    q.add_argument("--vocab", type=Path, default=None, help="vocabulary (.npz); default: "
                   "train one on the given images (biased: say so in reports)")
    q.add_argument("--out", type=Path, required=True, help="matches CSV")
    q.add_argument("--truth", type=Path, default=None, help="ground truth (.csv pairs or .npy)")
    q.add_argument("--plot", type=Path, default=None,
                   help="precision-recall figure (.png); the posterior matrix beside the "
                        "truth goes to NAME_matrix.png")
    q.add_argument("--threshold", type=_positive_float, default=None,
                   help="posterior a match needs (default 0.9)")
    q.add_argument("--words", type=_positive_int, default=None,
                   help="vocabulary size when training without --vocab")
    q.add_argument("--seed", type=_nonneg_int, default=0, help="random seed")
    q.add_argument("--features", type=_positive_int, default=1000, help="features per image")
    q.add_argument("--inference", choices=("inverted", "dense"), default="inverted")
    q.add_argument("--ignore-recent", "--exclude", type=_nonneg_int, default=0, metavar="N",
                   help="exclusion window: places of the last N images are not candidates, "
                        "nor counted as revisits by --truth (video: ~10; default 0)")
    q.add_argument("--sequence", type=_positive_int, default=1, metavar="L",
                   help="temporal-consistency filter over the last L images (default 1: off)")
    q.add_argument("--verify", action="store_true",
                   help="verify each accepted match geometrically (monocular, ORB); adds "
                        "the CSV columns verified,inliers")
    q.add_argument("--calib", type=Path, default=None,
                   help="calib.yaml for --verify (default: the one beside the images)")
    q.add_argument("--hybrid", action="store_true",
                   help="multiply in the GIST + BoW likelihood of Yang & Wang")
    q.add_argument("--new-place", choices=("sampled", "mean-field"), default="sampled",
                   help="new-place likelihood: mean over sampled training places (default) or "
                        "the mean-field average place")
    q.add_argument("--likelihood-exponent", type=_positive_float, default=None, metavar="K",
                   help="tempering of the FAB-MAP likelihood, in (0, 1] (default: the "
                        "vocabulary's calibration on its training sequences; 1 = untempered)")
    q.set_defaults(handler=_cmd_places)


def _image_paths(inputs: Sequence[Path], dirs_only: bool) -> list[Path]:
    from fabslam.errors import DatasetError
    from vo_frontend.datasets.base import IMAGE_SUFFIXES, list_images

    paths: list[Path] = []
    for item in inputs:
        if item.is_dir():
            found = list_images(item)
            if not found:
                others = sum(1 for p in item.iterdir() if p.is_file())
                raise DatasetError(
                    f"{item}: no images found (expected files ending in "
                    f"{', '.join(IMAGE_SUFFIXES)}; found {others} other files)"
                )
            paths.extend(found)
        elif dirs_only:
            raise DatasetError(f"{item}: expected a folder of images")
        elif item.is_file():
            if item.suffix.lower() not in IMAGE_SUFFIXES:
                raise DatasetError(
                    f"{item}: not an image file (expected a suffix among "
                    f"{', '.join(IMAGE_SUFFIXES)})"
                )
            paths.append(item)
        else:
            raise DatasetError(f"{item}: no such file or folder")
    return paths


def _describe_images(
    paths: Sequence[Path], kind: str, n_features: int, with_gist: bool, quiet: bool
) -> tuple[list, list | None]:
    from appearance.features import FeatureConfig, extract_descriptors
    from appearance.gist import gist_descriptor
    from vo_frontend.datasets.base import load_gray

    # Small images upscaled to the 640 px of the indoor training images (FeatureConfig).
    cfg = FeatureConfig(kind=kind, max_features=n_features, min_side=640)
    descs, gists = [], []
    with ProgressBar("features", enabled=not quiet) as bar:
        for k, path in enumerate(paths):
            img = load_gray(path)
            descs.append(extract_descriptors(img, cfg))
            if with_gist:
                gists.append(gist_descriptor(img))
            bar(k + 1, len(paths), path.name)
    return descs, (gists if with_gist else None)


def _train_vocab(descs: list, gists: list | None, words: int, kind: str, seed: int, quiet: bool,
                 lengths: list[int] | None = None):
    import numpy as np

    from appearance.vocabulary import VocabularyConfig, train_vocabulary

    with ProgressBar("vocabulary", enabled=not quiet) as bar:
        return train_vocabulary(
            descs, VocabularyConfig(n_words=words), kind, np.random.default_rng(seed),
            None if gists is None else np.asarray(gists), progress=bar, sequence_lengths=lengths,
        )


def _words(requested: int | None, descs: list, cap: bool = False) -> int:
    """--words, or the default size for these descriptors; `cap` keeps 4 descriptors per
    word at least (training on the evaluated images, which may be few)."""
    from appearance.vocabulary import default_vocabulary_size

    n = sum(d.shape[0] for d in descs)
    if requested is None:
        return default_vocabulary_size(n)
    return min(requested, max(2, n // 4)) if cap else requested


def _input_lengths(inputs: Sequence[Path]) -> list[int]:
    """Images per input (a folder is one recorded sequence, a file one image)."""
    from vo_frontend.datasets.base import list_images

    return [len(list_images(p)) if p.is_dir() else 1 for p in inputs]


def _cmd_vocab_train(args: argparse.Namespace) -> int:
    from appearance.vocabulary import save_vocabulary

    paths = _image_paths(args.inputs, dirs_only=False)
    descs, gists = _describe_images(paths, args.descriptor, args.features, True, args.quiet)
    # Each folder is a training sequence: FAB-MAP's detector model and likelihood exponent are
    # calibrated on its consecutive frames (appearance.calibration).
    vocab = _train_vocab(descs, gists, _words(args.words, descs), args.descriptor, args.seed,
                         args.quiet,
                         _input_lengths(args.inputs))
    save_vocabulary(vocab, args.out)
    print_json({"out": str(args.out), "images": len(paths), **vocab.stats})
    return 0


def _cmd_places(args: argparse.Namespace) -> int:
    from dataclasses import replace

    import numpy as np

    from appearance.evaluation import check_exclude, load_truth
    from appearance.fabmap import FabMapConfig, calibrated, fabmap_from_vocabulary
    from appearance.recognition import recognise, with_leave_out_samples
    from appearance.vocabulary import load_vocabulary
    from backend.places import (
        PairVerifier,
        find_calibration,
        places_csv,
        places_summary,
        plot_places,
    )
    from fabslam.atomic import write_text_atomic
    from fabslam.errors import ConfigError, DatasetError

    if args.plot is not None and args.truth is None:
        raise ConfigError("--plot draws the precision-recall curve and needs --truth")
    _check_plot(args.plot)
    paths = _image_paths(args.dirs, dirs_only=True)
    calib = find_calibration(args.calib, args.dirs) if args.verify else None
    if len(paths) > 1:
        check_exclude(args.ignore_recent, len(paths))
    truth = load_truth(args.truth, len(paths)) if args.truth is not None else None
    vocab = load_vocabulary(args.vocab) if args.vocab is not None else None
    kind = vocab.descriptor if vocab is not None else "rootsift"
    descs, gists = _describe_images(paths, kind, args.features, args.hybrid, args.quiet)
    empty = [str(p) for p, d in zip(paths, descs, strict=True) if d.shape[0] == 0]
    if len(empty) == len(paths):
        raise DatasetError(f"{args.dirs[0]}: no features in any of the {len(paths)} images")
    if len(paths) < 2:
        write_text_atomic(args.out, "index,path,match_index,match_path,probability\n"
                          f"0,{paths[0]},-1,,1.000000\n")
        print_json({"out": str(args.out), "images": 1, "matches": 0,
                    "note": "a single image: no earlier place to match"})
        return 0
    if vocab is None:
        words = _words(args.words, descs, cap=True)
        logger.warning("no --vocab: training a %d-word vocabulary on the %d images being "
                       "evaluated; each query's new-place term leaves out its own image and "
                       "its neighbours", words, len(paths))
        vocab = _train_vocab(descs, gists, words, kind, args.seed, args.quiet)
        vocab = with_leave_out_samples(vocab, len(paths))
        words_per_image = [vocab.training_words(i) for i in range(len(descs))]
        source = (f"trained on the {len(paths)} evaluated images (optimistic); new-place "
                  f"samples: the same images, each query's own and its +-"
                  f"{max(args.ignore_recent, 1)} neighbours left out")
    else:
        words_per_image = [vocab.observed_words(d) for d in descs]
        source = f"{args.vocab}; new-place samples: its {vocab.n_training_images} training images"
    cfg = FabMapConfig(
        inference=args.inference, ignore_recent=args.ignore_recent, hybrid=args.hybrid,
        new_place=args.new_place.replace("-", "_"), sequence_length=args.sequence,
        **({} if args.threshold is None else {"match_threshold": args.threshold}),
    )
    if args.likelihood_exponent is not None:
        # The learned detector model stays; only the exponent is the user's.
        cfg = replace(calibrated(cfg, vocab), likelihood_exponent=args.likelihood_exponent,
                      calibration="fixed")
    fm = fabmap_from_vocabulary(vocab, cfg, np.random.default_rng(args.seed))
    verifier = PairVerifier(paths, calib, seed=args.seed) if calib is not None else None
    with ProgressBar("FAB-MAP", enabled=not args.quiet) as bar:
        rec = recognise(fm, words_per_image, gists, progress=bar, verify=verifier)
    checks = verifier.checks if verifier is not None else None
    write_text_atomic(args.out, places_csv(paths, rec, checks))
    cal = vocab.stats.get("calibration")
    summary, report = places_summary(rec, calibrated(cfg, vocab), truth, checks)
    summary = {"out": str(args.out), **summary, "vocabulary": source,
               "calibration": ("none in the vocabulary: FabMapConfig defaults" if not cal else
                               "the vocabulary's training sequences" +
                               (" (exponent from --likelihood-exponent)"
                                if args.likelihood_exponent is not None else "")),
               "images_without_features": empty}
    if args.plot is not None and report is not None:
        summary["plots"] = [str(args.plot), str(plot_places(args.plot, report, rec, truth))]
    print_json(summary)
    return 0


@subcommand
def _add_synth(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "synth",
        help="generate the synthetic town (stereo sessions, depth, GPS, place truth)",
        description="Render a procedurally generated town, driven in several sessions, into "
        "--out: KITTI layout (sequences/NN, poses/NN.txt), world_poses/, depth/, gps/ and "
        "places/ (see synth.json there). The same options give byte-identical files; the "
        "folder appears only when complete.",
    )
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--sessions", type=_positive_int, default=2, help="drives (default 2)")
    p.add_argument("--frames", type=_positive_int, default=600,
                   help="frames per session at 10 Hz (default 600)")
    p.add_argument("--seed", type=_nonneg_int, default=0, help="master seed (default 0)")
    p.add_argument("--width", type=_positive_int, default=960, help="image width (px)")
    p.add_argument("--height", type=_positive_int, default=288, help="image height (px)")
    p.add_argument("--blocks", type=_positive_int, default=5,
                   help="blocks per side of the square town, outer ring included (default 5)")
    p.add_argument("--movers", type=_nonneg_int, default=6,
                   help="moving vehicles per session (default 6)")
    p.add_argument("--no-depth", action="store_true", help="do not write depth images")
    p.add_argument("--reuse", action="store_true",
                   help="keep --out as is if its synth.json holds the same settings")
    p.add_argument("--workers", type=_positive_int, default=2, help="render threads")
    p.set_defaults(handler=_cmd_synth)


def _cmd_synth(args: argparse.Namespace) -> int:
    import json
    import time

    from vo_frontend.datasets.synthetic import TownConfig, ensure_town, generate_town

    config = TownConfig(
        seed=args.seed, n_sessions=args.sessions, n_frames=args.frames, width=args.width,
        height=args.height, blocks=args.blocks, movers_per_session=args.movers,
        write_depth=not args.no_depth,
    )
    start = time.perf_counter()
    make = ensure_town if args.reuse else generate_town
    with ProgressBar("synth", enabled=not args.quiet) as bar:
        out = make(args.out, config, progress=bar, workers=args.workers)
    seconds = time.perf_counter() - start
    meta = json.loads((out / "synth.json").read_text())
    print_json({
        "out": str(out),
        "sessions": [s["name"] for s in meta["sessions"]],
        "frames_per_session": args.frames,
        "size": [args.width, args.height],
        "seconds": round(seconds, 2),
        "path_length_m": [round(s["path_length_m"], 1) for s in meta["sessions"]],
        "place_pairs": meta["places"]["pairs"],
        "cross_session_revisit_pairs": meta["places"]["cross_session_pairs"],
    })
    return 0


@subcommand
def _add_demo(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo",
        help="run the whole system on the built-in synthetic town",
        description="Generate (or reuse) the synthetic town under --data, learn a vocabulary "
        "on a separate training town, run every session (VO, FAB-MAP, verification, robust "
        "optimisation), merge all sessions into one map, evaluate against ground truth, and "
        "write runs, map, export, plots and report.json into --out. Prints a summary table.",
    )
    p.add_argument("--data", type=Path, default=Path("sequences") / "demo",
                   help="where the demo town lives (default sequences/demo)")
    p.add_argument("--out", type=Path, default=None,
                   help="results folder (default DATA/results)")
    p.add_argument("--sessions", type=_positive_int, default=2, help="drives (default 2)")
    p.add_argument("--frames", type=_positive_int, default=600,
                   help="frames per session (default 600)")
    p.add_argument("--seed", type=_nonneg_int, default=0, help="town seed (default 0)")
    p.set_defaults(handler=_cmd_demo)


def _cmd_demo(args: argparse.Namespace) -> int:
    from backend.demo import run_demo, summary_table
    from backend.pipeline import RunConfig
    from vo_frontend.datasets.synthetic import TownConfig

    out = args.out or args.data / "results"
    bars: list[ProgressBar] = []

    def progress(name: str) -> ProgressBar:
        for b in bars:
            b.close()
        bars.append(ProgressBar(name, enabled=not args.quiet))
        return bars[-1]

    town = TownConfig(seed=args.seed, n_sessions=args.sessions, n_frames=args.frames)
    try:
        report = run_demo(args.data, out, town, RunConfig(seed=args.seed), progress)
    finally:
        for b in bars:
            b.close()
    print(summary_table(report))
    print(f"results: {out} (report.json, sessions/, map/, export/plots/map.png)")
    return 0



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
