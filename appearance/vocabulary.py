"""Visual vocabulary: k-means words (`appearance.kmeans`), a coarse-to-fine index for fast
quantisation, file format.

Words are learned by two-level hierarchical k-means: k-means++ / Lloyd with C ~ sqrt(V) coarse
cells over all training descriptors, then each cell's descriptors are clustered into a share of
the V words proportional to the cell's size. Words are stored cell by cell, so cell c owns the
contiguous word ids cell_offsets[c]:cell_offsets[c+1].

Quantisation assigns a descriptor to its nearest word (Euclidean). The exact search costs
V dot products per descriptor; the index instead ranks the C coarse centres, then searches
only the words of the `n_probe` nearest cells (a few percent of V), grouping the descriptors by
probed cell so each cell is one small matrix product. `Vocabulary.agreement` measures how often
the index returns the exact nearest word.

File format (.npz, no pickles): `format_version`, `kind`, `descriptor`, the words and index,
the Chow-Liu tree, the training images' word lists (FAB-MAP samples its new-place models from
them), optional training GIST descriptors, and training statistics as JSON.

Cohesion (over 500 lines, one piece): the `Vocabulary` record, its training and its file
format.
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
import zipfile
import zlib
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from functools import cached_property, lru_cache
from pathlib import Path
from typing import Any, cast

import numpy as np
import scipy.sparse as sp
from threadpoolctl import ThreadpoolController

from appearance.chow_liu import ChowLiuTree, learn_chow_liu
from appearance.features import DESCRIPTOR_DIM, DESCRIPTOR_KINDS, DescriptorKind
from appearance.kmeans import allocate_words, assign_nearest, kmeans, sq_dists
from fabslam.core.atomic import atomic_file
from fabslam.core.errors import ConfigError, VocabularyError
from fabslam.core.progress import Progress, no_progress

logger = logging.getLogger(__name__)

FORMAT_VERSION = 1
FILE_KIND = "fabslam-vocabulary"



@dataclass(frozen=True)
class VocabularyConfig:
    """Settings of vocabulary training.

    Attributes:
        n_words: vocabulary size V.
        n_cells: coarse cells C of the index; None chooses round(sqrt(V)) (balances the
            coarse ranking, C products, against the fine search, n_probe * V / C products).
        n_probe: cells searched per descriptor at quantisation time.
        kmeans_iters: Lloyd iterations per k-means run (at most).
        max_descriptors: training descriptors used at most (a random subset beyond that).
        smoothing: Chow-Liu pseudo-count per joint-table cell.
    """

    n_words: int = 2000
    n_cells: int | None = None
    n_probe: int = 4
    kmeans_iters: int = 20
    max_descriptors: int = 200_000
    smoothing: float = 0.1

    def __post_init__(self) -> None:
        if self.n_words < 2:
            raise ConfigError(f"n_words: expected >= 2, found {self.n_words}")
        if self.n_cells is not None and not 1 <= self.n_cells <= self.n_words:
            raise ConfigError(f"n_cells: expected 1..n_words, found {self.n_cells}")
        if self.n_probe < 1:
            raise ConfigError(f"n_probe: expected >= 1, found {self.n_probe}")
        if self.kmeans_iters < 1:
            raise ConfigError(f"kmeans_iters: expected >= 1, found {self.kmeans_iters}")
        if self.max_descriptors < self.n_words:
            raise ConfigError(
                f"max_descriptors: expected >= n_words ({self.n_words}), "
                f"found {self.max_descriptors}"
            )
        if not self.smoothing > 0:
            raise ConfigError(f"smoothing: expected > 0, found {self.smoothing}")

    @property
    def cells(self) -> int:
        return self.n_cells if self.n_cells is not None else max(1, round(self.n_words**0.5))


# ---------------------------------------------------------------------------------------------
# BLAS threads


@lru_cache(maxsize=1)
def _blas_controller() -> ThreadpoolController:
    """threadpoolctl's view of the BLAS/OpenMP libraries loaded in this process (numpy's and
    scipy's OpenBLAS bundle their own). Made once: scanning the loaded libraries costs ~1 ms,
    a limit through it ~25 us."""
    return ThreadpoolController()


# One block at a time: OpenBLAS (pthreads build) has one process-wide thread count, and
# threadpoolctl lets only the thread that set it restore it.
_blas_lock = threading.RLock()


@contextmanager
def single_threaded_blas() -> Iterator[None]:
    """Run the enclosed matrix products on one BLAS thread, then restore the thread count.

    Quantisation is many small products (a descriptor batch against one cell's words). A
    multi-threaded OpenBLAS hands each to a second thread and waits for it; on a shared,
    loaded machine that thread often is not scheduled for a whole timeslice, which turned
    5 ms per 1000 descriptors into a 200-600 ms tail. One thread does the same work at full
    speed with no waiting.

    The limit is set with threadpoolctl. OpenBLAS's thread count is process-wide: while a
    thread is inside, every BLAS call of the process runs on one thread. Blocks of different
    threads run one after the other (a lock), so each restores what it set; overlapping
    blocks would otherwise restore in the wrong order or, in threadpoolctl, not at all.
    """
    with _blas_lock, _blas_controller().limit(limits=1, user_api="blas"):
        yield


# ---------------------------------------------------------------------------------------------
# The vocabulary


@dataclass(frozen=True, eq=False)
class Vocabulary:
    """Visual words with a coarse-to-fine index, a Chow-Liu tree and training word lists.

    Attributes:
        words: (V, D) float32 word centres, stored cell by cell.
        cell_centres: (C, D) float32 coarse centres.
        cell_offsets: (C + 1,) int64; cell c owns word ids cell_offsets[c]:cell_offsets[c+1].
        descriptor: descriptor kind the words were learned from ("sift" or "rootsift").
        n_probe: cells searched per descriptor by the approximate quantiser.
        chow_liu: the tree over word occurrence (None only while training).
        training_indptr, training_indices: CSR rows of the training images' observed words
            (image i saw words training_indices[training_indptr[i]:training_indptr[i+1]]).
        training_gist: (n_train, G) float32 global descriptors of the training images, or
            (0, 0) when none were computed.
        stats: training statistics (JSON-serialisable).
    """

    words: np.ndarray
    cell_centres: np.ndarray
    cell_offsets: np.ndarray
    descriptor: DescriptorKind
    n_probe: int
    chow_liu: ChowLiuTree | None
    training_indptr: np.ndarray = field(default_factory=lambda: np.zeros(1, dtype=np.int64))
    training_indices: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int32))
    training_gist: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), np.float32))
    stats: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        _check_arrays(self, "vocabulary")

    @property
    def n_words(self) -> int:
        return int(self.words.shape[0])

    @property
    def n_cells(self) -> int:
        return int(self.cell_centres.shape[0])

    @property
    def n_training_images(self) -> int:
        return int(self.training_indptr.shape[0] - 1)

    def training_words(self, i: int) -> np.ndarray:
        """Sorted word ids observed in training image i."""
        return self.training_indices[self.training_indptr[i] : self.training_indptr[i + 1]]

    def training_occurrence(self) -> sp.csr_matrix:
        """(n_train, V) binary occurrence matrix of the training images."""
        n = self.n_training_images
        data = np.ones(self.training_indices.shape[0], dtype=np.float64)
        return sp.csr_matrix(
            (data, self.training_indices, self.training_indptr), shape=(n, self.n_words)
        )

    @cached_property
    def _word_sq(self) -> np.ndarray:
        return np.einsum("ij,ij->i", self.words, self.words)

    @cached_property
    def _cell_sq(self) -> np.ndarray:
        return np.einsum("ij,ij->i", self.cell_centres, self.cell_centres)

    def _check_descriptors(self, descriptors: np.ndarray) -> np.ndarray:
        d = np.ascontiguousarray(descriptors, dtype=np.float32)
        if d.ndim != 2 or d.shape[1] != self.words.shape[1]:
            raise VocabularyError(
                f"expected (N, {self.words.shape[1]}) descriptors, found {np.shape(descriptors)}"
            )
        return d

    def quantise(
        self, descriptors: np.ndarray, exact: bool = False, n_probe: int | None = None
    ) -> np.ndarray:
        """Nearest word of every descriptor.

        Args:
            descriptors: (N, D) float32 descriptors of this vocabulary's kind.
            exact: search all V words instead of the coarse-to-fine index.
            n_probe: cells searched (default: self.n_probe); ignored when exact.

        Returns:
            (N,) int32 word ids.
        """
        x = self._check_descriptors(descriptors)
        if x.shape[0] == 0:
            return np.zeros(0, dtype=np.int32)
        with single_threaded_blas():
            if exact:
                return assign_nearest(x, self.words)[0].astype(np.int32)
            return self._quantise_index(x, n_probe)

    def _quantise_index(self, x: np.ndarray, n_probe: int | None) -> np.ndarray:
        """Coarse-to-fine search: rank the cells, search the words of the nearest n_probe."""
        n = x.shape[0]
        p = min(self.n_cells, n_probe or self.n_probe)
        x_sq = np.einsum("ij,ij->i", x, x)
        dc = sq_dists(x, x_sq, self.cell_centres, self._cell_sq)
        probes = np.argpartition(dc, p - 1, axis=1)[:, :p]
        flat = probes.ravel()
        query = np.repeat(np.arange(n), p)
        order = np.argsort(flat, kind="stable")
        cells = flat[order]
        query = query[order]
        starts = np.flatnonzero(np.r_[True, cells[1:] != cells[:-1]])
        ends = np.r_[starts[1:], cells.size]
        best_d = np.full(n, np.inf, dtype=np.float32)
        best_w = np.zeros(n, dtype=np.int32)
        off = self.cell_offsets
        for s, e in zip(starts, ends, strict=True):
            c = cells[s]
            w0, w1 = off[c], off[c + 1]
            q = query[s:e]
            d = x[q] @ self.words[w0:w1].T
            d *= -2.0
            d += self._word_sq[w0:w1][None, :]
            j = np.argmin(d, axis=1)
            dmin = d[np.arange(q.size), j]
            better = dmin < best_d[q]
            best_d[q[better]] = dmin[better]
            best_w[q[better]] = w0 + j[better]
        return best_w

    def observed_words(self, descriptors: np.ndarray) -> np.ndarray:
        """Sorted unique word ids observed among the descriptors of one image ((K,) int32)."""
        return np.unique(self.quantise(descriptors)).astype(np.int32)

    def occurrence(self, descriptors: np.ndarray) -> np.ndarray:
        """Binary word-occurrence vector of one image ((V,) bool)."""
        z = np.zeros(self.n_words, dtype=bool)
        z[self.quantise(descriptors)] = True
        return z

    def agreement(self, descriptors: np.ndarray, n_probe: int | None = None) -> float:
        """Fraction of descriptors the index quantises to their exact nearest word."""
        x = self._check_descriptors(descriptors)
        if x.shape[0] == 0:
            return 1.0
        return float(np.mean(self.quantise(x, n_probe=n_probe) == self.quantise(x, exact=True)))

    def with_training(
        self,
        chow_liu: ChowLiuTree | None,
        training_words: list[np.ndarray],
        training_gist: np.ndarray | None,
        stats: dict,
    ) -> Vocabulary:
        """A copy with the Chow-Liu tree, training word lists, GIST and statistics set."""
        indptr = np.zeros(len(training_words) + 1, dtype=np.int64)
        np.cumsum([len(w) for w in training_words], out=indptr[1:])
        indices = (
            np.concatenate(training_words).astype(np.int32)
            if training_words
            else np.zeros(0, dtype=np.int32)
        )
        gist = (
            np.zeros((0, 0), np.float32)
            if training_gist is None
            else np.asarray(training_gist, np.float32)
        )
        return Vocabulary(
            self.words, self.cell_centres, self.cell_offsets, self.descriptor, self.n_probe,
            chow_liu, indptr, indices, gist, {**self.stats, **stats},
        )


def _check_arrays(v: Vocabulary, where: str) -> None:
    """Shape and consistency checks shared by the constructor and the loader."""
    if v.descriptor not in DESCRIPTOR_KINDS:
        raise VocabularyError(
            f"{where}: descriptor kind must be one of {DESCRIPTOR_KINDS}, found {v.descriptor!r}"
        )
    w, c, off = v.words, v.cell_centres, v.cell_offsets
    if w.ndim != 2 or w.shape[0] < 2 or w.dtype != np.float32 or not np.all(np.isfinite(w)):
        raise VocabularyError(f"{where}: words must be finite (V >= 2, D) float32, found "
                              f"{w.shape} {w.dtype}")
    if c.ndim != 2 or c.shape[1] != w.shape[1] or c.dtype != np.float32 or c.shape[0] < 1:
        raise VocabularyError(f"{where}: cell centres must be (C, {w.shape[1]}) float32, found "
                              f"{c.shape} {c.dtype}")
    if (
        off.shape != (c.shape[0] + 1,)
        or off[0] != 0
        or off[-1] != w.shape[0]
        or np.any(np.diff(off) < 1)
    ):
        raise VocabularyError(
            f"{where}: cell offsets must rise strictly from 0 to {w.shape[0]} over "
            f"{c.shape[0] + 1} entries"
        )
    if v.n_probe < 1:
        raise VocabularyError(f"{where}: n_probe must be >= 1, found {v.n_probe}")
    if v.chow_liu is not None and v.chow_liu.n_words != w.shape[0]:
        raise VocabularyError(
            f"{where}: Chow-Liu tree has {v.chow_liu.n_words} words, vocabulary {w.shape[0]}"
        )
    ip, ix = v.training_indptr, v.training_indices
    if (
        ip.ndim != 1
        or ip.shape[0] < 1
        or ip[0] != 0
        or ip[-1] != ix.shape[0]
        or np.any(np.diff(ip) < 0)
        or (ix.size and (ix.min() < 0 or ix.max() >= w.shape[0]))
    ):
        raise VocabularyError(f"{where}: training word lists are inconsistent")
    g = v.training_gist
    if g.ndim != 2 or (g.size and g.shape[0] != ip.shape[0] - 1):
        raise VocabularyError(
            f"{where}: training GIST must be (n_train, G) with n_train = {ip.shape[0] - 1}, "
            f"found {g.shape}"
        )


# Default vocabulary size: 10k words, chosen on the synthetic town (recall at 100 % precision
# 0.88 / 0.97 with 10k words against 0.74 / 0.88 with 5k, benchmarks/fabmap.py --town), but at
# least 10 training descriptors per word (the town's 10k words had about 10 each), so a small
# training set (indoor_train: 64k descriptors, 6.4k words) does not split its clusters into
# words of one or two descriptors.
DEFAULT_WORDS = 10_000
MIN_DESCRIPTORS_PER_WORD = 10


def default_vocabulary_size(n_descriptors: int) -> int:
    """The default number of words for a training set of n_descriptors (see DEFAULT_WORDS)."""
    return int(max(2, min(DEFAULT_WORDS, n_descriptors // MIN_DESCRIPTORS_PER_WORD)))


def train_words(
    descriptors: np.ndarray,
    config: VocabularyConfig,
    descriptor: DescriptorKind,
    rng: np.random.Generator,
    progress: Progress = no_progress,
) -> Vocabulary:
    """Learn the words and the coarse index by two-level hierarchical k-means.

    Args:
        descriptors: (N, D) float32 training descriptors, N >= config.n_words.
        config: vocabulary settings.
        descriptor: the descriptors' kind ("sift" or "rootsift").
        rng: seeded generator.
        progress: progress callback over cells.

    Returns:
        A vocabulary without Chow-Liu tree or training word lists.

    Raises:
        VocabularyError: fewer descriptors than words.
    """
    x = np.ascontiguousarray(descriptors, dtype=np.float32)
    if x.ndim != 2 or x.shape[1] != DESCRIPTOR_DIM:
        raise VocabularyError(f"expected (N, {DESCRIPTOR_DIM}) descriptors, found {x.shape}")
    v = config.n_words
    if x.shape[0] < v:
        raise VocabularyError(
            f"cannot learn {v} words from {x.shape[0]} descriptors: use fewer words "
            f"(--words) or more training images"
        )
    if x.shape[0] > config.max_descriptors:
        x = x[np.sort(rng.choice(x.shape[0], config.max_descriptors, replace=False))]
    t0 = time.perf_counter()
    n_cells = min(config.cells, v)
    centres, labels, coarse_cost = kmeans(x, n_cells, rng, config.kmeans_iters)
    sizes = np.bincount(labels, minlength=n_cells)
    keep = sizes > 0
    centres, sizes = centres[keep], sizes[keep]
    remap = np.cumsum(keep) - 1
    labels = remap[labels]
    alloc = allocate_words(sizes, v)
    order = np.argsort(labels, kind="stable")
    bounds = np.r_[0, np.cumsum(sizes)]
    words = []
    sq_err = 0.0
    for c in range(centres.shape[0]):
        pts = x[order[bounds[c] : bounds[c + 1]]]
        wc, _, cost = kmeans(pts, int(alloc[c]), rng, config.kmeans_iters)
        words.append(wc)
        sq_err += cost * pts.shape[0]
        progress(c + 1, centres.shape[0], "k-means")
    offsets = np.r_[0, np.cumsum(alloc)].astype(np.int64)
    vocab = Vocabulary(
        np.concatenate(words).astype(np.float32),
        centres.astype(np.float32),
        offsets,
        descriptor,
        min(config.n_probe, centres.shape[0]),
        None,
        stats={
            "n_words": v,
            "n_cells": int(centres.shape[0]),
            "n_descriptors": int(x.shape[0]),
            "coarse_mse": coarse_cost,
            "word_mse": sq_err / x.shape[0],
            "kmeans_seconds": time.perf_counter() - t0,
        },
    )
    sample = x[rng.choice(x.shape[0], min(2000, x.shape[0]), replace=False)]
    agreement = vocab.agreement(sample)
    return replace(vocab, stats={**vocab.stats, "index_agreement": agreement})


def train_vocabulary(
    descriptor_sets: list[np.ndarray],
    config: VocabularyConfig,
    descriptor: DescriptorKind,
    rng: np.random.Generator,
    training_gist: np.ndarray | None = None,
    progress: Progress = no_progress,
    sequence_lengths: Sequence[int] | None = None,
) -> Vocabulary:
    """Learn words, quantise the training images, and learn the Chow-Liu tree over them.

    Args:
        descriptor_sets: one (N_i, D) float32 array per training image.
        config: vocabulary settings.
        descriptor: kind of the descriptors.
        rng: seeded generator.
        training_gist: optional (n_images, G) global descriptors, stored for the hybrid
            new-place term.
        progress: progress callback.
        sequence_lengths: when the images are recorded sequences in order (e.g. one folder
            each), their lengths: FAB-MAP's detector model and likelihood exponent are then
            learned from them (`appearance.calibration`) and stored in stats["calibration"].

    Returns:
        The complete vocabulary.

    Raises:
        VocabularyError: fewer than two images, or fewer descriptors than words.
    """
    if len(descriptor_sets) < 2:
        raise VocabularyError(
            f"vocabulary training needs at least 2 images, found {len(descriptor_sets)}"
        )
    if training_gist is not None and np.shape(training_gist)[0] != len(descriptor_sets):
        raise VocabularyError(
            f"training GIST has {np.shape(training_gist)[0]} rows for "
            f"{len(descriptor_sets)} images"
        )
    t0 = time.perf_counter()
    allx = np.concatenate([np.asarray(d, np.float32).reshape(-1, DESCRIPTOR_DIM)
                           for d in descriptor_sets])
    vocab = train_words(allx, config, descriptor, rng, progress)
    observed = [vocab.observed_words(d) for d in descriptor_sets]
    trained = vocab.with_training(None, observed, training_gist, {})
    tree = learn_chow_liu(trained.training_occurrence(), config.smoothing, progress)
    stats: dict[str, Any] = {
        "n_images": len(descriptor_sets),
        "mean_words_per_image": float(np.mean([len(o) for o in observed])),
        "smoothing": config.smoothing,
        "train_seconds": time.perf_counter() - t0,
    }
    logger.info(
        "vocabulary: %d words in %d cells from %d images (%d descriptors), index agreement %.3f",
        vocab.n_words, vocab.n_cells, len(descriptor_sets), allx.shape[0],
        vocab.stats["index_agreement"],
    )
    if sequence_lengths is not None and max(sequence_lengths, default=0) >= 3:
        from appearance.calibration import calibrate

        try:
            cal = calibrate(tree, trained.training_occurrence(), sequence_lengths)
        except VocabularyError as exc:
            # A vocabulary is still useful without it: FAB-MAP then uses its config's values.
            logger.warning("no FAB-MAP calibration stored: %s", exc)
        else:
            stats["calibration"] = cal.as_dict()
            logger.info("calibration on the training sequences: %s", cal.as_dict())
    return replace(trained, chow_liu=tree, stats={**trained.stats, **stats})


# ---------------------------------------------------------------------------------------------
# File format


def save_vocabulary(vocab: Vocabulary, path: str | os.PathLike[str]) -> Path:
    """Write the vocabulary as a versioned .npz, atomically.

    Raises:
        VocabularyError: the vocabulary has no Chow-Liu tree.
    """
    if vocab.chow_liu is None:
        raise VocabularyError(f"{path}: refusing to save a vocabulary without Chow-Liu tree")
    t = vocab.chow_liu
    arrays: dict[str, Any] = {
        "format_version": np.array(FORMAT_VERSION, dtype=np.int64),
        "kind": np.array(FILE_KIND),
        "descriptor": np.array(vocab.descriptor),
        "n_probe": np.array(vocab.n_probe, dtype=np.int64),
        "words": vocab.words,
        "cell_centres": vocab.cell_centres,
        "cell_offsets": vocab.cell_offsets,
        "cl_parent": t.parent,
        "cl_p_word": t.p_word,
        "cl_p_given_parent": t.p_given_parent,
        "cl_smoothing": np.array(t.smoothing),
        "cl_n_images": np.array(t.n_images, dtype=np.int64),
        "training_indptr": vocab.training_indptr,
        "training_indices": vocab.training_indices,
        "training_gist": vocab.training_gist,
        "stats_json": np.array(json.dumps(vocab.stats, sort_keys=True)),
    }
    path = Path(path)
    with atomic_file(path, "wb") as fh:
        np.savez_compressed(fh, **arrays)
    return path


_REQUIRED = (
    "format_version", "kind", "descriptor", "n_probe", "words", "cell_centres", "cell_offsets",
    "cl_parent", "cl_p_word", "cl_p_given_parent", "cl_smoothing", "cl_n_images",
    "training_indptr", "training_indices", "training_gist", "stats_json",
)


def load_vocabulary(path: str | os.PathLike[str]) -> Vocabulary:
    """Read a vocabulary written by `save_vocabulary`, checking version and shapes.

    Raises:
        VocabularyError: naming the file, when it is missing, not an .npz, corrupt, of another
            kind or format version, or internally inconsistent.
    """
    path = Path(path)
    if not path.is_file():
        raise VocabularyError(f"{path}: vocabulary file not found")
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in _REQUIRED if k not in z.files]
            if "format_version" in z.files and "kind" in z.files:
                kind = str(z["kind"])
                if kind != FILE_KIND:
                    raise VocabularyError(
                        f"{path}: not a fabslam vocabulary (kind {kind!r}, expected {FILE_KIND!r})"
                    )
                version = int(z["format_version"])
                if version != FORMAT_VERSION:
                    raise VocabularyError(
                        f"{path}: vocabulary format version {version}, this fabslam reads "
                        f"version {FORMAT_VERSION}: retrain it with `fabslam vocab train`"
                    )
            if missing:
                raise VocabularyError(
                    f"{path}: not a fabslam vocabulary (missing {', '.join(missing)})"
                )
            a = {k: z[k] for k in _REQUIRED}
    except VocabularyError:
        raise
    except (OSError, ValueError, EOFError, KeyError, TypeError, zipfile.BadZipFile,
            zlib.error) as exc:
        raise VocabularyError(f"{path}: cannot read vocabulary ({exc})") from exc
    where = str(path)
    try:
        return _vocabulary_from_arrays(a, where)
    except (ValueError, TypeError, IndexError, KeyError) as exc:
        # Arrays of the wrong dtype or shape for their field: a damaged or foreign file.
        raise VocabularyError(f"{where}: corrupt vocabulary ({type(exc).__name__}: "
                              f"{exc})") from exc


def _vocabulary_from_arrays(a: dict, where: str) -> Vocabulary:
    try:
        tree = ChowLiuTree(
            a["cl_parent"].astype(np.int32),
            a["cl_p_word"].astype(np.float64),
            a["cl_p_given_parent"].astype(np.float64),
            float(a["cl_smoothing"]),
            int(a["cl_n_images"]),
        )
    except VocabularyError as exc:
        raise VocabularyError(f"{where}: {exc}") from exc
    if not (a["cell_offsets"].dtype.kind in "iu" and a["training_indptr"].dtype.kind in "iu"):
        raise VocabularyError(f"{where}: index arrays must be integers")
    try:
        stats = json.loads(str(a["stats_json"]))
    except json.JSONDecodeError as exc:
        raise VocabularyError(f"{where}: training statistics are not JSON ({exc})") from exc
    try:
        vocab = Vocabulary(
            a["words"], a["cell_centres"], a["cell_offsets"].astype(np.int64),
            cast(DescriptorKind, str(a["descriptor"])),  # checked by Vocabulary
            int(a["n_probe"]), tree,
            a["training_indptr"].astype(np.int64), a["training_indices"].astype(np.int32),
            a["training_gist"], stats,
        )
    except VocabularyError as exc:
        raise VocabularyError(f"{where}: {str(exc).removeprefix('vocabulary: ')}") from exc
    return vocab
