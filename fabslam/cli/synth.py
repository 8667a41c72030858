"""`fabslam synth`: write the synthetic town (`fabslam.app.synth.write_town`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from fabslam.cli.common import HelpFormatter, ProgressBar, nonneg_int, positive_int, print_json


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "synth",
        help="generate the synthetic town (stereo sessions, depth, GPS, place truth)",
        description="Render a procedurally generated town, driven in several sessions, into "
        "--out: KITTI layout (sequences/NN, poses/NN.txt), world_poses/, depth/, gps/ and "
        "places/ (see synth.json there). The same options give byte-identical files; the "
        "folder appears only when complete.",
        formatter_class=HelpFormatter,
    )
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--sessions", type=positive_int, default=2, help="drives")
    p.add_argument("--frames", type=positive_int, default=600,
                   help="frames per session at 10 Hz")
    p.add_argument("--seed", type=nonneg_int, default=0, help="master seed")
    p.add_argument("--width", type=positive_int, default=960, help="image width (px)")
    p.add_argument("--height", type=positive_int, default=288, help="image height (px)")
    p.add_argument("--blocks", type=positive_int, default=5,
                   help="blocks per side of the square town, outer ring included")
    p.add_argument("--movers", type=nonneg_int, default=6,
                   help="moving vehicles per session")
    p.add_argument("--no-depth", action="store_true", help="do not write depth images")
    p.add_argument("--objects", type=nonneg_int, default=0,
                   help="objects of each of three classes to detect, with detector score "
                   "images of every frame in scores/ (0: none)")
    p.add_argument("--drive", choices=("town", "fast"), default="town",
                   help="town: drives through the street grid; fast: a straight highway at "
                   "25 m/s (2.5 m per frame) between guard rails, open sky, far scenery "
                   "(at most 1000 frames; --blocks, --movers and --objects do not apply)")
    p.add_argument("--reuse", action="store_true",
                   help="keep --out as is if its synth.json holds the same settings")
    p.add_argument("--workers", type=positive_int, default=2, help="render threads")
    p.add_argument("--force", action="store_true",
                   help="replace --out even if it holds files fabslam did not write")
    p.set_defaults(handler=_cmd_synth)


def _cmd_synth(args: argparse.Namespace) -> int:
    from fabslam.app.synth import write_town
    from sequences.synthetic.generate import TownConfig

    config = TownConfig(
        seed=args.seed, n_sessions=args.sessions, n_frames=args.frames, width=args.width,
        height=args.height, blocks=args.blocks, movers_per_session=args.movers,
        write_depth=not args.no_depth, objects_per_class=args.objects, drive=args.drive,
    )
    with ProgressBar("synth", enabled=not args.quiet) as bar:
        summary = write_town(args.out, config, reuse=args.reuse, workers=args.workers,
                             progress=bar, force=args.force)
    print_json(summary.as_dict())
    return 0
