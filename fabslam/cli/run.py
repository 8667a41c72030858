"""`fabslam run`: one sequence end to end, into a run folder or a map."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from fabslam.cli.common import SEQUENCE_FORMATS, ProgressBar, positive_int, print_json, usage_error
from fabslam.cli.dense_options import add_dense_arguments, dense_config

logger = logging.getLogger("fabslam")


def add_parser(sub: argparse._SubParsersAction) -> None:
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
    p.add_argument("--frames", type=positive_int, default=None, help="only the first N frames")
    p.add_argument("--vocab", type=Path, default=None,
                   help="FAB-MAP vocabulary (from `fabslam vocab train`) for loop closing; "
                   "without it loops are not closed")
    p.add_argument("--no-loops", action="store_true", help="VO and odometry graph only")
    p.add_argument("--gps", type=Path, default=None,
                   help="GPS log to fuse (ENU CSV, NMEA GGA, KITTI OXTS folder, lat/lon CSV); "
                   "its frame and clock offset are estimated")
    add_dense_arguments(p)
    p.set_defaults(handler=_cmd_run)


def _cmd_run(args: argparse.Namespace) -> int:
    from appearance.vocabulary import load_vocabulary
    from fabslam.app.pipeline import LoopConfig, RunConfig, process_sequence, write_run
    from sequences import open_sequence

    if args.out is None and args.map is None:
        raise usage_error(args, "run: give --out DIR, --map MAPDIR, or both")
    if args.map is not None and args.out is None and dense_config(args) is not None:
        raise usage_error(args, "run: --cloud/--scores write into --out; give --out DIR too")
    if args.map is not None and args.gps is not None:
        raise usage_error(args, "run: --gps fuses one session; it cannot be combined with --map")
    seq = open_sequence(args.sequence, args.format)
    n_all = len(seq)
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
        from backend.gps.readers import read_gps

        gps = read_gps(args.gps)
    with ProgressBar("VO", enabled=not args.quiet) as bar:
        result = process_sequence(seq, config, vocab, progress=bar, gps=gps)
    dense = None
    if (dcfg := dense_config(args)) is not None:
        from fabslam.app.dense import dense_run

        frames = sorted(kf.frame_index for kf in result.vo.keyframes)
        with ProgressBar("dense", enabled=not args.quiet) as bar:
            dense = dense_run(seq, result.T_w_frame, frames, dcfg, args.scores, progress=bar,
                              sequence_frames=n_all)
    write_run(args.out, seq, result, dense=dense)
    counts = result.report["counts"]
    summary = {
        "out": str(args.out),
        "frames": counts["frames"],
        "keyframes": counts["keyframes"],
        "segments": counts["segments"],
        "loops_accepted": counts["loops_accepted"],
        "frames_per_s": result.report["throughput"]["frames_per_s_after_first"],
    }
    if dense is not None:
        summary["dense"] = dense.report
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


def _run_into_map(args: argparse.Namespace, seq, config) -> int:
    from appearance.vocabulary import load_vocabulary
    from backend.maps.sessions import is_map, load_map, save_map
    from fabslam.app.multisession import add_session
    from fabslam.core.errors import MapError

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
        from fabslam.app.export import export_map

        dense = None
        if (dcfg := dense_config(args)) is not None:
            from fabslam.app.dense import dense_map

            with ProgressBar("dense", enabled=not args.quiet) as bar:
                dense = dense_map(new_map, dcfg, args.scores, progress=bar)
            report["dense"] = dense.report
        export_map(new_map, args.out, dense=dense)
        report["export"] = str(args.out)
    print_json(report)
    return 0
