"""`fabslam run`: one sequence end to end, into a run folder or a map
(`fabslam.app.run.run_sequence` / `run_into_map`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from fabslam.cli.common import (
    SEQUENCE_FORMATS,
    HelpFormatter,
    ProgressBar,
    add_config_option,
    positive_int,
    print_json,
    resolve_config,
    usage_error,
)
from fabslam.cli.dense_options import add_dense_arguments, dense_config


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "run",
        help="reconstruct the trajectory of one sequence",
        description="Stereo VO over SEQUENCE, pose graph, evaluation against ground truth when "
        "found. Writes trajectory.kitti.txt, trajectory.tum, graph.g2o, loops.csv, report.json "
        "and plots/ into --out (atomically: built aside, renamed when complete). Prints the "
        "summary, with the accuracy when ground truth is found (also with --map: the new "
        "session's and the map's).",
        formatter_class=HelpFormatter,
    )
    p.add_argument("sequence", type=Path, help="sequence folder (KITTI, EuRoC, TUM, image folder)")
    p.add_argument("--out", type=Path, default=None,
                   help="output folder (required unless --map is given)")
    p.add_argument("--map", type=Path, default=None,
                   help="multi-session map folder: created, or the sequence is added to it as "
                   "a new session")
    p.add_argument("--format", choices=SEQUENCE_FORMATS, default=None,
                   help="force the sequence format (default: detected)")
    p.add_argument("--frames", type=positive_int, default=None,
                   help="only the first N frames (default: all)")
    p.add_argument("--vocab", type=Path, default=None,
                   help="FAB-MAP vocabulary (from `fabslam vocab train`) for loop closing; "
                   "without it loops are not closed")
    p.add_argument("--no-loops", action="store_true", default=None,
                   help="VO and odometry graph only (sets loops.enabled: false)")
    p.add_argument("--mono", action="store_true", default=None,
                   help="monocular VO on the left camera even when the sequence is stereo "
                   "(monocular sequences always use it; sets camera: mono); the scale is "
                   "then unknown, unless --gps fixes it (GPS factors in its Sim(3) graph)")
    p.add_argument("--refine", action="store_true", default=None,
                   help="refine the stereo VO offline with pycolmap (rig bundle adjustment "
                   "of the keyframes; sets refine.enabled: true): trajectory.kitti.txt, "
                   "trajectory.tum and graph.g2o in --out are the refined ones, vo/ keeps the "
                   "VO pass; a refinement that fails keeps the VO pass and the report says why")
    p.add_argument("--replace", action="store_true",
                   help="with --map: if the map holds this recording already (recognised by "
                   "content, not path), replace that session instead of refusing")
    p.add_argument("--no-wait", action="store_true",
                   help="with --map: fail at once if another fabslam process is writing the "
                   "map (default: wait for it)")
    p.add_argument("--force", action="store_true",
                   help="replace --out even if it holds files fabslam did not write")
    p.add_argument("--gps", type=Path, default=None,
                   help="GPS log to fuse (ENU CSV, NMEA GGA, KITTI OXTS folder, lat/lon CSV); "
                   "its frame and clock offset are estimated (with --map: in the map's one ENU "
                   "frame, stored with the session; a session without closures joins the map "
                   "through it)")
    add_config_option(p, "run")
    add_dense_arguments(p)
    p.set_defaults(handler=_cmd_run)


def _cmd_run(args: argparse.Namespace) -> int:
    from fabslam.app.run import run_into_map, run_sequence

    if args.out is None and args.map is None:
        raise usage_error(args, "run: give --out DIR, --map MAPDIR, or both")
    if args.map is not None and args.out is None and dense_config(args) is not None:
        raise usage_error(args, "run: --cloud/--scores write into --out; give --out DIR too")
    if args.map is not None and args.refine:
        raise usage_error(args, "run: --refine refines a run folder (--out), not a map (--map)")
    config = resolve_config(args, "run", {"loops.enabled": False if args.no_loops else None,
                                          "camera": "mono" if args.mono else None,
                                          "refine.enabled": True if args.refine else None})
    dense = dense_config(args)
    with ProgressBar("VO", enabled=not args.quiet) as bar, \
            ProgressBar("dense", enabled=not args.quiet) as dense_bar:
        if args.map is not None:
            summary = run_into_map(args.sequence, args.map, config, fmt=args.format,
                                   frames=args.frames, vocabulary=args.vocab, gps=args.gps,
                                   export=args.out,
                                   progress=bar, replace_existing=args.replace,
                                   wait=not args.no_wait, force=args.force, dense=dense,
                                   scores=args.scores, dense_progress=dense_bar).as_dict()
        else:
            summary = run_sequence(args.sequence, args.out, config, fmt=args.format,
                                   frames=args.frames, vocabulary=args.vocab, gps=args.gps,
                                   progress=bar, force=args.force, dense=dense,
                                   scores=args.scores, dense_progress=dense_bar).as_dict()
    print_json(summary)
    return 0
