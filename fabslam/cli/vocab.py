"""`fabslam vocab train`: learn a visual vocabulary from images
(`fabslam.app.vocab.train_vocabulary_from_images`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from fabslam.cli.common import HelpFormatter, ProgressBars, nonneg_int, positive_int, print_json


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "vocab",
        help="visual vocabularies for place recognition",
        description="Visual vocabularies (k-means words, coarse-to-fine index, Chow-Liu tree).",
        formatter_class=HelpFormatter,
    )
    vsub = p.add_subparsers(dest="vocab_command", metavar="ACTION", required=True)
    t = vsub.add_parser(
        "train",
        help="learn a vocabulary from images",
        description="Learn visual words from the SIFT/RootSIFT descriptors of IMAGES_OR_DIRS "
        "(folders: their images in name order), the Chow-Liu tree over the training images' "
        "word occurrences, and store both with the training word lists (FAB-MAP's new-place "
        "samples) in one versioned .npz. Each folder is a training sequence: FAB-MAP's "
        "detector model and likelihood exponent are calibrated on its consecutive frames.",
        formatter_class=HelpFormatter,
    )
    t.add_argument("inputs", nargs="+", type=Path, metavar="IMAGES_OR_DIRS")
    t.add_argument("--out", type=Path, required=True, help="vocabulary file (.npz)")
    t.add_argument("--words", type=positive_int, default=None,
                   help="vocabulary size (default: 10000, at most a tenth of the training "
                   "descriptors: appearance.vocabulary.default_vocabulary_size)")
    t.add_argument("--seed", type=nonneg_int, default=0, help="random seed")
    t.add_argument("--features", type=positive_int, default=1000, help="features per image")
    t.add_argument("--descriptor", choices=("rootsift", "sift"), default="rootsift",
                   help="local descriptor")
    t.set_defaults(handler=_cmd_vocab_train)


def _cmd_vocab_train(args: argparse.Namespace) -> int:
    from fabslam.app.vocab import train_vocabulary_from_images

    with ProgressBars(enabled=not args.quiet) as bars:
        summary = train_vocabulary_from_images(
            args.inputs, args.out, words=args.words, seed=args.seed, features=args.features,
            descriptor=args.descriptor, progress=bars,
        )
    print_json(summary.as_dict())
    return 0
