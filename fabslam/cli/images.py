"""Images given on the command line: listing, describing, training a vocabulary."""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from fabslam.cli.common import ProgressBar

if TYPE_CHECKING:  # annotations only: the CLI imports the libraries lazily
    from appearance.features import DescriptorKind

logger = logging.getLogger("fabslam")


def image_paths(inputs: Sequence[Path], dirs_only: bool) -> list[Path]:
    from fabslam.core.errors import DatasetError
    from sequences.base import IMAGE_SUFFIXES, list_images

    paths: list[Path] = []
    for item in inputs:
        if item.is_dir():
            found = list_images(item)
            if not found:
                others = sum(1 for p in item.iterdir() if p.is_file())
                raise DatasetError(
                    f"{item}: no images found (expected files ending in "
                    f"{', '.join(IMAGE_SUFFIXES)}; found {others} other files)"
                )
            paths.extend(found)
        elif dirs_only:
            raise DatasetError(f"{item}: expected a folder of images")
        elif item.is_file():
            if item.suffix.lower() not in IMAGE_SUFFIXES:
                raise DatasetError(
                    f"{item}: not an image file (expected a suffix among "
                    f"{', '.join(IMAGE_SUFFIXES)})"
                )
            paths.append(item)
        else:
            raise DatasetError(f"{item}: no such file or folder")
    return paths


def describe_images(
    paths: Sequence[Path], kind: DescriptorKind, n_features: int, with_gist: bool, quiet: bool
) -> tuple[list, list | None]:
    from appearance.features import FeatureConfig, extract_descriptors
    from appearance.gist import gist_descriptor
    from sequences.base import load_gray

    cfg = FeatureConfig(kind=kind, max_features=n_features)
    descs, gists = [], []
    with ProgressBar("features", enabled=not quiet) as bar:
        for k, path in enumerate(paths):
            img = load_gray(path)
            descs.append(extract_descriptors(img, cfg))
            if with_gist:
                gists.append(gist_descriptor(img))
            bar(k + 1, len(paths), path.name)
    return descs, (gists if with_gist else None)


def train_vocab(
    descs: list, gists: list | None, words: int, kind: DescriptorKind, seed: int, quiet: bool
):
    import numpy as np

    from appearance.vocabulary import VocabularyConfig, train_vocabulary

    with ProgressBar("vocabulary", enabled=not quiet) as bar:
        return train_vocabulary(
            descs, VocabularyConfig(n_words=words), kind, np.random.default_rng(seed),
            None if gists is None else np.asarray(gists), progress=bar,
        )
