"""`fabslam places`: FAB-MAP over image folders, with precision-recall against a truth."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from fabslam.cli.common import (
    ProgressBar,
    check_plot,
    nonneg_int,
    positive_float,
    positive_int,
    print_json,
)
from fabslam.cli.images import describe_images, image_paths, train_vocab

logger = logging.getLogger("fabslam")


def add_parser(sub: argparse._SubParsersAction) -> None:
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
    q.add_argument("--plot", type=Path, default=None, help="precision-recall figure (.png)")
    q.add_argument("--threshold", type=positive_float, default=None,
                   help="posterior a match needs (default 0.9)")
    q.add_argument("--words", type=positive_int, default=5000,
                   help="vocabulary size when training without --vocab")
    q.add_argument("--seed", type=nonneg_int, default=0, help="random seed")
    q.add_argument("--features", type=positive_int, default=1000, help="features per image")
    q.add_argument("--inference", choices=("inverted", "dense"), default="inverted")
    q.add_argument("--ignore-recent", type=nonneg_int, default=0,
                   help="places of the last N images are not candidates")
    q.add_argument("--hybrid", action="store_true",
                   help="multiply in the GIST + BoW likelihood of Yang & Wang")
    q.add_argument("--new-place", choices=("sampled", "mean-field"), default="sampled",
                   help="new-place likelihood: mean over sampled training places (default) or "
                        "the mean-field average place")
    q.add_argument("--likelihood-exponent", type=positive_float, default=None, metavar="K",
                   help="tempering of the FAB-MAP likelihood, in (0, 1] (default 0.05, tuned "
                        "for 10k-word vocabularies; 1 = untempered)")
    q.set_defaults(handler=_cmd_places)


def _cmd_places(args: argparse.Namespace) -> int:
    import numpy as np

    from appearance.evaluation import load_truth, precision_recall
    from appearance.fabmap import (
        FabMapConfig,
        fabmap_from_vocabulary,
        founding_observations,
        run_places,
    )
    from appearance.vocabulary import load_vocabulary
    from fabslam.core.atomic import check_output_file, write_text_atomic
    from fabslam.core.errors import ConfigError

    if args.plot is not None and args.truth is None:
        raise ConfigError("--plot draws the precision-recall curve and needs --truth")
    check_plot(args.plot)
    check_output_file(args.out)
    if args.plot is not None:
        check_output_file(args.plot)
    paths = image_paths(args.dirs, dirs_only=True)
    vocab = load_vocabulary(args.vocab) if args.vocab is not None else None
    kind = vocab.descriptor if vocab is not None else "rootsift"
    descs, gists = describe_images(paths, kind, args.features, args.hybrid, args.quiet)
    if vocab is None:
        n_desc = sum(d.shape[0] for d in descs)
        words = min(args.words, max(2, n_desc // 4))
        logger.warning(
            "no --vocab: training a %d-word vocabulary on the %d images being evaluated; "
            "results are optimistically biased (use a vocabulary trained on other images)",
            words, len(paths),
        )
        vocab = train_vocab(descs, gists, words, kind, args.seed, args.quiet)
        words_per_image = [vocab.training_words(i) for i in range(len(descs))]
    else:
        words_per_image = [vocab.observed_words(d) for d in descs]
    truth = load_truth(args.truth, len(paths)) if args.truth is not None else None
    cfg = FabMapConfig(
        inference=args.inference, ignore_recent=args.ignore_recent, hybrid=args.hybrid,
        new_place=args.new_place.replace("-", "_"),
        **({} if args.threshold is None else {"match_threshold": args.threshold}),
        **({} if args.likelihood_exponent is None
           else {"likelihood_exponent": args.likelihood_exponent}),
    )
    fm = fabmap_from_vocabulary(vocab, cfg, np.random.default_rng(args.seed))
    with ProgressBar("FAB-MAP", enabled=not args.quiet) as bar:
        matches = run_places(fm, words_per_image, gists, progress=bar)
    import csv
    import io

    # A place is named by the first image that founded it.
    match_image, cand_image = founding_observations(matches)
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(["index", "path", "match_index", "match_path", "probability"])
    predictions = []
    for k, m in enumerate(matches):
        j = int(match_image[k])
        writer.writerow([k, paths[k], j, paths[j] if j >= 0 else "", f"{m.probability:.6f}"])
        predictions.append((k, int(cand_image[k]), m.candidate_probability))
    write_text_atomic(args.out, buf.getvalue())
    summary: dict[str, object] = {
        "out": str(args.out),
        "images": len(paths),
        "places": fm.n_places,
        "matches": sum(m.match >= 0 for m in matches),
        "vocabulary": str(args.vocab) if args.vocab is not None else "trained on the inputs",
        "threshold": cfg.match_threshold,
    }
    if truth is not None:
        pr = precision_recall(predictions, truth)
        summary["precision_recall"] = pr.summary()
        if args.plot is not None:
            from backend.evaluation.plots import plot_precision_recall

            plot_precision_recall(args.plot, [("FAB-MAP", pr.precision, pr.recall)],
                                  title="FAB-MAP place recognition")
            summary["plot"] = str(args.plot)
    print_json(summary)
    return 0
