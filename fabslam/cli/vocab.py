"""`fabslam vocab train`: learn a visual vocabulary from images."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from fabslam.cli.common import nonneg_int, positive_int, print_json
from fabslam.cli.images import describe_images, image_paths, train_vocab

logger = logging.getLogger("fabslam")


def add_parser(sub: argparse._SubParsersAction) -> None:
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
    t.add_argument("--words", type=positive_int, default=5000, help="vocabulary size")
    t.add_argument("--seed", type=nonneg_int, default=0, help="random seed")
    t.add_argument("--features", type=positive_int, default=1000, help="features per image")
    t.add_argument("--descriptor", choices=("rootsift", "sift"), default="rootsift")
    t.set_defaults(handler=_cmd_vocab_train)



def _cmd_vocab_train(args: argparse.Namespace) -> int:
    from appearance.vocabulary import save_vocabulary
    from fabslam.core.atomic import check_output_file

    check_output_file(args.out)  # before the training, not after
    paths = image_paths(args.inputs, dirs_only=False)
    descs, gists = describe_images(paths, args.descriptor, args.features, True, args.quiet)
    vocab = train_vocab(descs, gists, args.words, args.descriptor, args.seed, args.quiet)
    save_vocabulary(vocab, args.out)
    print_json({"out": str(args.out), "images": len(paths), **vocab.stats})
    return 0
