"""`fabslam vocab train` as a library call: a vocabulary learned from images, saved."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from appearance.features import DescriptorKind, FeatureConfig
from appearance.vocabulary import VocabularyConfig, default_vocabulary_size, save_vocabulary
from fabslam.app.images import describe_images, image_paths, input_lengths, learn_vocabulary
from fabslam.core.atomic import check_output_file
from fabslam.core.progress import ProgressFactory, no_progress_factory


@dataclass(frozen=True)
class VocabularySummary:
    """What `train_vocabulary_from_images` wrote.

    Attributes:
        out: the vocabulary file.
        images: images trained on.
        stats: the vocabulary's training statistics (`Vocabulary.stats`).
    """

    out: Path
    images: int
    stats: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {"out": str(self.out), "images": self.images, **self.stats}


def train_vocabulary_from_images(
    inputs: Sequence[str | Path],
    out: str | Path,
    *,
    words: int | None = 5000,
    seed: int = 0,
    features: int = 1000,
    descriptor: DescriptorKind = "rootsift",
    progress: ProgressFactory = no_progress_factory,
) -> VocabularySummary:
    """Learn visual words, the Chow-Liu tree and GIST statistics from images; save them.

    Each folder is one training sequence: FAB-MAP's detector model (p_detect, p_false) and
    likelihood exponent are calibrated on its consecutive frames (`appearance.calibration`)
    and stored with the vocabulary. Images smaller than 640 px are upscaled first
    (`FeatureConfig.min_side`), as `fabslam places` does.

    Args:
        inputs: image files and folders (a folder's images in name order).
        out: the vocabulary file (.npz), written atomically.
        words: vocabulary size; None: the default size for the training descriptors
            (`appearance.vocabulary.default_vocabulary_size`: 10000 words, at most a tenth of
            the descriptors).
        seed: k-means seed.
        features: features per image.
        descriptor: "rootsift" or "sift".
        progress: progress of the stages "features" and "vocabulary".

    Raises:
        DatasetError: an input is missing, empty or not an image.
        OutputError: `out` is a folder (refused before the training, not after it).
    """
    check_output_file(out)
    paths = image_paths([Path(p) for p in inputs], dirs_only=False)
    fcfg = FeatureConfig(kind=descriptor, max_features=features, min_side=640)
    descs, gists = describe_images(paths, fcfg, True, progress("features"))
    if words is None:
        words = default_vocabulary_size(sum(d.shape[0] for d in descs))
    vocab = learn_vocabulary(descs, gists, VocabularyConfig(n_words=words), descriptor, seed,
                             progress("vocabulary"),
                             sequence_lengths=input_lengths([Path(p) for p in inputs]))
    save_vocabulary(vocab, out)
    return VocabularySummary(Path(out), len(paths), dict(vocab.stats))
