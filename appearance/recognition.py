"""Place recognition over an image sequence: FAB-MAP's decisions named by image, with the
posterior matrix, and the leave-out rule for vocabularies trained on the evaluated images.

Pure: word ids in, arrays and frozen dataclasses out (`fabslam places` and the benchmark
call it; loading images and writing files is theirs).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np

from appearance.fabmap import FabMap, PlaceMatch
from appearance.vocabulary import Vocabulary
from fabslam.core.errors import VocabularyError
from fabslam.core.progress import Progress, no_progress


@dataclass(frozen=True, eq=False)
class Recognition:
    """FAB-MAP's decisions over n images, with places named by the image that founded them.

    Attributes:
        matches: the decision of every image, in order.
        match_image: (n,) int64 founding image of the matched place (-1: a new place).
        candidate_image: (n,) int64 founding image of the best place regardless of the
            threshold (-1: no candidate), what the loop-closure protocol scores.
        candidate_probability: (n,) float64 its posterior as the decision counts it.
        posteriors: (n, n) float64; row i holds the posterior of every place at query i in
            the column of its founding image (0 where no place was founded).
        n_places: places in the map at the end.
    """

    matches: tuple[PlaceMatch, ...]
    match_image: np.ndarray
    candidate_image: np.ndarray
    candidate_probability: np.ndarray
    posteriors: np.ndarray
    n_places: int

    def __post_init__(self) -> None:
        n = len(self.matches)
        for name in ("match_image", "candidate_image", "candidate_probability"):
            if np.shape(getattr(self, name)) != (n,):
                raise VocabularyError(f"Recognition.{name}: expected ({n},)")
        if np.shape(self.posteriors) != (n, n):
            raise VocabularyError(f"Recognition.posteriors: expected ({n}, {n})")


def recognise(
    fabmap: FabMap,
    word_lists: Sequence[np.ndarray],
    gists: Sequence[np.ndarray] | None = None,
    progress: Progress = no_progress,
    verify: Callable[[int, int], bool] | None = None,
) -> Recognition:
    """Observe the images in order with an empty map.

    Args:
        fabmap: an empty map (`fabmap_from_vocabulary`).
        word_lists: observed word ids of each image.
        gists: per-image GIST when the hybrid term is on.
        progress: callback(done, total, message).
        verify: called as verify(query image, matched image) for every match FAB-MAP
            accepts; False turns it down (the image founds a new place, `PlaceMatch.rejected`).

    Returns:
        The decisions, by image.

    Raises:
        VocabularyError: the map is not empty.
    """
    if fabmap.n_places:
        raise VocabularyError("recognise needs an empty map")
    n = len(word_lists)
    founders: list[int] = []
    matches = []
    post = np.zeros((n, n))
    match_image = np.full(n, -1, dtype=np.int64)
    cand_image = np.full(n, -1, dtype=np.int64)
    cand_p = np.zeros(n)
    for k, w in enumerate(word_lists):
        check = None if verify is None else (lambda p, k=k: verify(k, founders[p]))
        m = fabmap.observe(w, None if gists is None else gists[k], check)
        assert fabmap.last_posterior is not None  # observe sets it
        places = fabmap.last_posterior.places
        post[k, founders] = places  # the posterior came before this image founded a place
        if m.match >= 0:
            match_image[k] = founders[m.match]
        if m.candidate >= 0:
            cand_image[k] = founders[m.candidate]
            cand_p[k] = m.candidate_probability
        if m.founded:
            founders.append(k)
        matches.append(m)
        progress(k + 1, n, "FAB-MAP")
    return Recognition(tuple(matches), match_image, cand_image, cand_p, post, fabmap.n_places)


def with_leave_out_samples(vocab: Vocabulary, n_images: int) -> Vocabulary:
    """A vocabulary trained on the images it will evaluate, marked so that FAB-MAP leaves
    each query's own image and its neighbours out of the new-place samples.

    Without this the query is one of the sampled "new places" and explains itself: the
    new-place term is then as likely as the best place and no revisit is ever accepted, or,
    untempered, every frame looks new. Its training images must be the n_images evaluated
    images, in evaluation order.

    Raises:
        VocabularyError: the vocabulary holds another number of training images.
    """
    if vocab.n_training_images != n_images:
        raise VocabularyError(
            f"leave-out samples: the vocabulary has {vocab.n_training_images} training images, "
            f"{n_images} are evaluated"
        )
    return replace(vocab, stats={**vocab.stats, "sample_frames": list(range(n_images))})
