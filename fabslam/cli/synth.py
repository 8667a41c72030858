"""`fabslam synth`: write the synthetic town."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from fabslam.cli.common import ProgressBar, nonneg_int, positive_int, print_json

logger = logging.getLogger("fabslam")


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "synth",
        help="generate the synthetic town (stereo sessions, depth, GPS, place truth)",
        description="Render a procedurally generated town, driven in several sessions, into "
        "--out: KITTI layout (sequences/NN, poses/NN.txt), world_poses/, depth/, gps/ and "
        "places/ (see synth.json there). The same options give byte-identical files; the "
        "folder appears only when complete.",
    )
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--sessions", type=positive_int, default=2, help="drives (default 2)")
    p.add_argument("--frames", type=positive_int, default=600,
                   help="frames per session at 10 Hz (default 600)")
    p.add_argument("--seed", type=nonneg_int, default=0, help="master seed (default 0)")
    p.add_argument("--width", type=positive_int, default=960, help="image width (px)")
    p.add_argument("--height", type=positive_int, default=288, help="image height (px)")
    p.add_argument("--blocks", type=positive_int, default=5,
                   help="blocks per side of the square town, outer ring included (default 5)")
    p.add_argument("--movers", type=nonneg_int, default=6,
                   help="moving vehicles per session (default 6)")
    p.add_argument("--no-depth", action="store_true", help="do not write depth images")
    p.add_argument("--objects", type=nonneg_int, default=0,
                   help="objects of each of three classes to detect, with per-frame detector "
                   "score images in scores/ (default 0: none)")
    p.add_argument("--reuse", action="store_true",
                   help="keep --out as is if its synth.json holds the same settings")
    p.add_argument("--workers", type=positive_int, default=2, help="render threads")
    p.set_defaults(handler=_cmd_synth)


def _cmd_synth(args: argparse.Namespace) -> int:
    import json
    import time

    from sequences.synthetic.generate import TownConfig, ensure_town, generate_town

    config = TownConfig(
        seed=args.seed, n_sessions=args.sessions, n_frames=args.frames, width=args.width,
        height=args.height, blocks=args.blocks, movers_per_session=args.movers,
        write_depth=not args.no_depth, objects_per_class=args.objects,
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
