"""Images named by the user: listing folders and files, describing them for place recognition.

Shared by `fabslam.app.vocab` (training a vocabulary) and `fabslam.app.places` (FAB-MAP over
image folders).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from appearance.features import DescriptorKind, FeatureConfig, extract_descriptors
from appearance.gist import gist_descriptor
from appearance.vocabulary import Vocabulary, VocabularyConfig, train_vocabulary
from fabslam.core.errors import DatasetError
from fabslam.core.progress import Progress, no_progress
from sequences.base import IMAGE_SUFFIXES, list_images, load_gray


def image_paths(inputs: Sequence[Path], dirs_only: bool) -> list[Path]:
    """The images of `inputs` in order: a folder's images in name order, files as given.

    Args:
        inputs: folders (and, unless `dirs_only`, image files).
        dirs_only: refuse anything that is not a folder.

    Raises:
        DatasetError: naming the input that is missing, empty or not an image.
    """
    paths: list[Path] = []
    for item in map(Path, inputs):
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
    paths: Sequence[Path], features: FeatureConfig, with_gist: bool,
    progress: Progress = no_progress,
) -> tuple[list[np.ndarray], list[np.ndarray] | None]:
    """Appearance descriptors (and GIST vectors) of images.

    Returns:
        Per image the (N_i, 128) float32 descriptors, and per image the GIST vector (or None
        without `with_gist`).
    """
    descs, gists = [], []
    for k, path in enumerate(paths):
        img = load_gray(path)
        descs.append(extract_descriptors(img, features))
        if with_gist:
            gists.append(gist_descriptor(img))
        progress(k + 1, len(paths), path.name)
    return descs, (gists if with_gist else None)


def learn_vocabulary(
    descs: list[np.ndarray], gists: list[np.ndarray] | None, config: VocabularyConfig,
    kind: DescriptorKind, seed: int, progress: Progress = no_progress,
) -> Vocabulary:
    """A vocabulary over the descriptors of a set of images (see `train_vocabulary`)."""
    return train_vocabulary(
        descs, config, kind, np.random.default_rng(seed),
        None if gists is None else np.asarray(gists), progress=progress,
    )
