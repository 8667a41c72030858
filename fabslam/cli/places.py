"""`fabslam places`: FAB-MAP over image folders, with the loop-closure protocol against a truth
and geometric verification (`fabslam.app.places.recognise_places`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from fabslam.cli.common import (
    ConfigDefault,
    HelpFormatter,
    ProgressBars,
    add_config_option,
    given,
    nonneg_int,
    positive_float,
    positive_int,
    print_json,
    resolve_config,
)


def add_parser(sub: argparse._SubParsersAction) -> None:
    q = sub.add_parser(
        "places",
        help="FAB-MAP place recognition over image folders",
        description="Run FAB-MAP over the images of DIR... in order (name order within a "
        "folder, folders one after another). Writes one CSV row per image: "
        "index,path,match_index,match_path,probability (match_index -1: a new place), and "
        "verified,inliers with --verify. With --truth (CSV of index pairs i,j or a square 0/1 "
        ".npy matrix) prints the loop-closure protocol (each image's best earlier place, the "
        "exclusion window, recall at 100 % precision at the threshold and swept) and "
        "precision-recall; --plot draws the curve and the posterior matrix beside the truth.",
        formatter_class=HelpFormatter,
    )

    def default(field: str) -> ConfigDefault:
        return ConfigDefault("places", field)

    q.add_argument("dirs", nargs="+", type=Path, metavar="DIR")
    q.add_argument("--vocab", type=Path, default=None, help="vocabulary (.npz); default: "
                   "train one on the given images (biased: say so in reports)")
    q.add_argument("--out", type=Path, required=True, help="matches CSV")
    q.add_argument("--truth", type=Path, default=None, help="ground truth (.csv pairs or .npy)")
    q.add_argument("--plot", type=Path, default=None,
                   help="precision-recall figure (.png); the posterior matrix beside the "
                   "truth goes to NAME_matrix.png")
    q.add_argument("--threshold", type=positive_float, default=default("fabmap.match_threshold"),
                   help="posterior a match needs")
    q.add_argument("--words", type=positive_int, default=default("vocabulary.n_words"),
                   help="vocabulary size when training without --vocab, at most a quarter of "
                   "the images' descriptors (10 images x 1000 features: 2500 words)")
    q.add_argument("--seed", type=nonneg_int, default=default("seed"), help="random seed")
    q.add_argument("--features", type=positive_int, default=default("features.max_features"),
                   help="features per image")
    q.add_argument("--inference", choices=("inverted", "dense"),
                   default=default("fabmap.inference"),
                   help="how likelihoods are computed, with the same posteriors either way: "
                   "FAB-MAP 2.0's inverted index (touches only the places sharing words with "
                   "the image; scales) or FAB-MAP 1.0's dense pass over every word of every "
                   "place")
    q.add_argument("--ignore-recent", "--exclude", type=nonneg_int, metavar="N",
                   default=default("fabmap.ignore_recent"),
                   help="exclusion window: places of the last N images are not candidates, "
                   "nor counted as revisits by --truth (video: ~10)")
    q.add_argument("--sequence", type=positive_int, metavar="L",
                   default=default("fabmap.sequence_length"),
                   help="temporal-consistency filter over the last L images (1: off)")
    q.add_argument("--verify", action="store_true", default=None,
                   help="verify each accepted match geometrically (monocular, ORB); adds "
                   "the CSV columns verified,inliers")
    q.add_argument("--calib", type=Path, default=None,
                   help="calib.yaml for --verify; without it, the one beside the images")
    q.add_argument("--hybrid", action="store_true", default=None,
                   help="multiply in the GIST + BoW likelihood of Yang & Wang")
    q.add_argument("--new-place", choices=("sampled", "mean-field"),
                   default=default("fabmap.new_place"),
                   help="new-place likelihood: mean over sampled training places or the "
                   "mean-field average place")
    q.add_argument("--likelihood-exponent", type=positive_float, metavar="K", default=None,
                   help="tempering of the FAB-MAP likelihood, in (0, 1]; by default the "
                   "vocabulary's calibration on its training sequences gives it (1 = "
                   "untempered)")
    add_config_option(q, "places")
    q.set_defaults(handler=_cmd_places)


def _cmd_places(args: argparse.Namespace) -> int:
    from fabslam.app.places import recognise_places

    new_place = given(args.new_place)
    config = resolve_config(args, "places", {
        "fabmap.match_threshold": args.threshold,
        "vocabulary.n_words": args.words,
        "seed": args.seed,
        "features.max_features": args.features,
        "fabmap.inference": args.inference,
        "fabmap.ignore_recent": args.ignore_recent,
        "fabmap.sequence_length": args.sequence,
        "verify": args.verify,
        "fabmap.hybrid": args.hybrid,
        "fabmap.new_place": None if new_place is None else new_place.replace("-", "_"),
        "likelihood_exponent": args.likelihood_exponent,
    })
    with ProgressBars(enabled=not args.quiet) as bars:
        summary = recognise_places(args.dirs, args.out, config, vocabulary=args.vocab,
                                   truth=args.truth, plot=args.plot, calib=args.calib,
                                   progress=bars)
    print_json(summary.as_dict())
    return 0
