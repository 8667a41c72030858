"""`fabslam places` as a library call: FAB-MAP over image folders, matches CSV, precision-recall.

`recognise_places(dirs, out, config, vocabulary=..., truth=..., plot=...)` observes the images
of `dirs` in order (name order within a folder, folders one after another) and writes one CSV
row per image: index,path,match_index,match_path,probability (match_index -1: a new place; a
place is named by the first image that founded it).
"""

from __future__ import annotations

import csv
import io
import logging
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from appearance.evaluation import load_truth, precision_recall
from appearance.fabmap import (
    FabMapConfig,
    fabmap_from_vocabulary,
    founding_observations,
    run_places,
)
from appearance.features import FeatureConfig
from appearance.vocabulary import VocabularyConfig, load_vocabulary
from backend.evaluation.plots import image_format, plot_precision_recall
from fabslam.app.images import describe_images, image_paths, learn_vocabulary
from fabslam.core.atomic import check_output_file, write_text_atomic
from fabslam.core.config import to_dict
from fabslam.core.errors import ConfigError
from fabslam.core.progress import ProgressFactory, no_progress_factory

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class PlacesConfig:
    """Settings of `fabslam places`.

    Attributes:
        features: appearance features per image. With a given vocabulary its descriptor kind
            replaces `features.kind` (words only mean something in the descriptor space they
            were learned in).
        vocabulary: the vocabulary trained on the inputs when none is given; `n_words` is
            capped at a quarter of the images' descriptors (k-means needs several descriptors
            per word: 10 images x 1000 features train 2500 words, not 5000).
        fabmap: FAB-MAP settings.
        seed: seed of k-means and of FAB-MAP's new-place samples.
    """

    features: FeatureConfig = field(default_factory=lambda: FeatureConfig(max_features=1000))
    vocabulary: VocabularyConfig = field(
        default_factory=lambda: VocabularyConfig(n_words=5000))
    fabmap: FabMapConfig = field(default_factory=FabMapConfig)
    seed: int = 0

    def __post_init__(self) -> None:
        if self.seed < 0:
            raise ConfigError(f"PlacesConfig.seed must be >= 0, found {self.seed}")


def trained_words(config: VocabularyConfig, n_descriptors: int) -> int:
    """Words of a vocabulary trained on the evaluated images: at most a quarter of their
    descriptors."""
    return min(config.n_words, max(2, n_descriptors // 4))


def recognise_places(
    dirs: Sequence[str | Path],
    out: str | Path,
    config: PlacesConfig | None = None,
    *,
    vocabulary: str | Path | None = None,
    truth: str | Path | None = None,
    plot: str | Path | None = None,
    progress: ProgressFactory = no_progress_factory,
) -> dict[str, Any]:
    """FAB-MAP over the images of `dirs`; the matches CSV written to `out` atomically.

    Args:
        dirs: folders of images, observed in order.
        out: the matches CSV.
        config: settings (default `PlacesConfig()`).
        vocabulary: a vocabulary file (.npz); None: train one on the inputs (optimistically
            biased; a warning says so).
        truth: ground truth (CSV of index pairs i,j or a square 0/1 .npy matrix).
        plot: precision-recall figure (.png/.pdf/.svg), needs `truth`.
        progress: progress of the stages "features", "vocabulary", "FAB-MAP".

    Returns:
        The summary: out, images, places, matches, vocabulary, threshold, precision_recall
        and plot (with a truth), and the resolved configuration under "config".

    Raises:
        ConfigError: a plot without truth, an unsupported plot format, invalid settings.
        DatasetError: a folder is missing or holds no images.
        OutputError: `out` or `plot` is a folder (refused before any work).
    """
    config = config or PlacesConfig()
    if plot is not None and truth is None:
        raise ConfigError("--plot draws the precision-recall curve and needs --truth")
    if plot is not None:
        image_format(Path(plot))
    check_output_file(out)
    if plot is not None:
        check_output_file(plot)
    paths = image_paths([Path(d) for d in dirs], dirs_only=True)
    vocab = load_vocabulary(vocabulary) if vocabulary is not None else None
    features = config.features
    if vocab is not None:
        features = replace(features, kind=vocab.descriptor)
    descs, gists = describe_images(paths, features, config.fabmap.hybrid, progress("features"))
    if vocab is None:
        words = trained_words(config.vocabulary, sum(d.shape[0] for d in descs))
        logger.warning(
            "no --vocab: training a %d-word vocabulary on the %d images being evaluated; "
            "results are optimistically biased (use a vocabulary trained on other images)",
            words, len(paths),
        )
        vocab = learn_vocabulary(descs, gists, replace(config.vocabulary, n_words=words),
                                 features.kind, config.seed, progress("vocabulary"))
        words_per_image = [vocab.training_words(i) for i in range(len(descs))]
    else:
        words_per_image = [vocab.observed_words(d) for d in descs]
    truth_matrix = load_truth(truth, len(paths)) if truth is not None else None
    fm = fabmap_from_vocabulary(vocab, config.fabmap, np.random.default_rng(config.seed))
    matches = run_places(fm, words_per_image, gists, progress=progress("FAB-MAP"))

    match_image, cand_image = founding_observations(matches)
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(["index", "path", "match_index", "match_path", "probability"])
    predictions = []
    for k, m in enumerate(matches):
        j = int(match_image[k])
        writer.writerow([k, paths[k], j, paths[j] if j >= 0 else "", f"{m.probability:.6f}"])
        predictions.append((k, int(cand_image[k]), m.candidate_probability))
    write_text_atomic(out, buf.getvalue())
    summary: dict[str, Any] = {
        "out": str(out),
        "images": len(paths),
        "places": fm.n_places,
        "matches": sum(m.match >= 0 for m in matches),
        "vocabulary": str(vocabulary) if vocabulary is not None else "trained on the inputs",
        "threshold": config.fabmap.match_threshold,
    }
    if truth_matrix is not None:
        pr = precision_recall(predictions, truth_matrix)
        summary["precision_recall"] = pr.summary()
        if plot is not None:
            plot_precision_recall(plot, [("FAB-MAP", pr.precision, pr.recall)],
                                  title="FAB-MAP place recognition")
            summary["plot"] = str(plot)
    summary["config"] = {"places": to_dict(config)}
    return summary
