"""Chow-Liu tree over visual-word occurrence (Chow & Liu 1968; FAB-MAP's observation model).

The best tree-structured approximation (in KL divergence) of the joint distribution of the
binary word-occurrence variables z_1..z_V is the maximum-weight spanning tree of the complete
graph weighted by pairwise mutual information. Counts come from a binary occurrence matrix
(training images x words) via one sparse product Z^T Z; the mutual information is computed in
row blocks into one dense float32 matrix (V^2 * 4 bytes: 400 MB at 10k words) and the tree is
grown by a vectorised Prim's algorithm, rooted at the most frequent word.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from fabslam.core.errors import VocabularyError
from fabslam.core.progress import Progress, no_progress

logger = logging.getLogger(__name__)

# Rows of the MI matrix computed per block: 512 x 10k words of float64 temporaries ~ 40 MB each.
_BLOCK_ROWS = 512


@dataclass(frozen=True, eq=False)
class ChowLiuTree:
    """A rooted tree over V binary word variables with its probability tables.

    Attributes:
        parent: (V,) int32, parent word of each word; -1 for the root (exactly one).
        p_word: (V,) float64, p(z_i = 1), smoothed.
        p_given_parent: (V, 2) float64, p(z_i = 1 | z_parent = 0) and p(z_i = 1 | z_parent = 1);
            for the root both columns equal p_word.
        smoothing: pseudo-count added to each cell of every 2x2 joint table.
        n_images: number of training images the tables were counted over.
    """

    parent: np.ndarray
    p_word: np.ndarray
    p_given_parent: np.ndarray
    smoothing: float
    n_images: int

    def __post_init__(self) -> None:
        check_tree(self.parent, self.p_word, self.p_given_parent, "Chow-Liu tree")

    @property
    def n_words(self) -> int:
        return int(self.parent.shape[0])

    @property
    def root(self) -> int:
        return int(np.flatnonzero(self.parent < 0)[0])

    def children(self) -> tuple[np.ndarray, np.ndarray]:
        """Children of every word in CSR form.

        Returns:
            indptr (V + 1,) int64 and indices (V - 1,) int32: the children of word q are
            indices[indptr[q]:indptr[q + 1]].
        """
        v = self.n_words
        child = np.flatnonzero(self.parent >= 0).astype(np.int32)
        par = self.parent[child]
        order = np.argsort(par, kind="stable")
        indptr = np.zeros(v + 1, dtype=np.int64)
        np.cumsum(np.bincount(par, minlength=v), out=indptr[1:])
        return indptr, child[order]


def check_tree(
    parent: np.ndarray, p_word: np.ndarray, p_given_parent: np.ndarray, where: str
) -> None:
    """Check that arrays describe a valid rooted tree with probability tables.

    Raises:
        VocabularyError: naming `where`, on wrong shapes, several roots, a cycle, or
            probabilities outside (0, 1).
    """
    parent = np.asarray(parent)
    v = parent.shape[0] if parent.ndim == 1 else -1
    if v < 1 or parent.dtype.kind not in "iu":
        raise VocabularyError(f"{where}: parent must be a (V,) integer array, found {parent.shape}")
    if np.shape(p_word) != (v,) or np.shape(p_given_parent) != (v, 2):
        raise VocabularyError(
            f"{where}: expected p_word ({v},) and p_given_parent ({v}, 2), found "
            f"{np.shape(p_word)} and {np.shape(p_given_parent)}"
        )
    for name, arr in (("p_word", p_word), ("p_given_parent", p_given_parent)):
        a = np.asarray(arr)
        if not (np.all(np.isfinite(a)) and np.all(a > 0) and np.all(a < 1)):
            raise VocabularyError(f"{where}: {name} must lie strictly inside (0, 1)")
    roots = np.flatnonzero(parent < 0)
    if roots.size != 1 or np.any(parent >= v) or np.any(parent < -1):
        raise VocabularyError(
            f"{where}: expected exactly one root (-1) and parents in [0, {v}), "
            f"found {roots.size} roots"
        )
    # Pointer jumping: after ceil(log2 V) + 1 doublings every node of a tree has reached
    # past the root (-1); a node on a cycle never does.
    anc = parent.astype(np.int64)
    for _ in range(int(np.ceil(np.log2(v + 1))) + 1):
        up = anc >= 0
        anc[up] = anc[anc[up]]
    if np.any(anc >= 0):
        raise VocabularyError(f"{where}: parent array contains a cycle")


def _as_csc(occurrence: np.ndarray | sp.spmatrix) -> sp.csc_matrix:
    z = sp.csc_matrix(occurrence, dtype=np.float64)
    z.data[:] = 1.0
    return z


def _smoothed_marginal(n1: np.ndarray, n: int, alpha: float) -> np.ndarray:
    """p(z = 1) of words seen in n1 of n images, with the joint tables' pseudo-counts."""
    return (n1 + 2.0 * alpha) / (n + 4.0 * alpha)


def _smoothed_joint(
    n11: np.ndarray, n1_a: np.ndarray, n1_b: np.ndarray, n: int, alpha: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Smoothed 2x2 joint tables (p00, p01, p10, p11) of word pairs (a, b), p_xy =
    p(z_a = x, z_b = y), float64; n11 co-occurrence counts and the single counts n1_a, n1_b
    broadcast against each other."""
    denom = n + 4.0 * alpha
    p11 = (n11 + alpha) / denom
    p10 = (n1_a - n11 + alpha) / denom
    p01 = (n1_b - n11 + alpha) / denom
    p00 = (n - n1_a - n1_b + n11 + alpha) / denom
    return p00, p01, p10, p11


def mutual_information(
    occurrence: np.ndarray | sp.spmatrix, smoothing: float = 0.1, progress: Progress = no_progress
) -> np.ndarray:
    """Pairwise mutual information of binary word occurrence.

    Args:
        occurrence: (N, V) binary matrix (dense bool or scipy sparse), one row per image.
        smoothing: pseudo-count per cell of each 2x2 joint table (> 0).
        progress: progress callback over row blocks.

    Returns:
        (V, V) float32 MI in nats, symmetric, zero diagonal.
    """
    z = _as_csc(occurrence)
    n, v = z.shape
    n1 = np.asarray(z.sum(axis=0)).ravel()
    zt = z.T.tocsr()
    mi = np.empty((v, v), dtype=np.float32)
    p1 = _smoothed_marginal(n1, n, smoothing)
    p0 = 1.0 - p1
    n_blocks = (v + _BLOCK_ROWS - 1) // _BLOCK_ROWS
    for b in range(n_blocks):
        r0, r1 = b * _BLOCK_ROWS, min(v, (b + 1) * _BLOCK_ROWS)
        # Co-occurrence counts of this block of words with all words: one sparse product.
        n11 = (zt[r0:r1] @ z).toarray()
        p00, p01, p10, p11 = _smoothed_joint(n11, n1[r0:r1, None], n1[None, :], n, smoothing)
        a1, a0 = p1[r0:r1, None], p0[r0:r1, None]
        m = p11 * np.log(p11 / (a1 * p1[None, :]))
        m += p10 * np.log(p10 / (a1 * p0[None, :]))
        m += p01 * np.log(p01 / (a0 * p1[None, :]))
        m += p00 * np.log(p00 / (a0 * p0[None, :]))
        mi[r0:r1] = m
        progress(b + 1, n_blocks, "mutual information")
    np.fill_diagonal(mi, 0.0)
    return mi


def maximum_spanning_tree(weights: np.ndarray, root: int) -> np.ndarray:
    """Prim's algorithm on a dense symmetric weight matrix, vectorised over the frontier.

    Args:
        weights: (V, V) symmetric weights (larger = stronger edge).
        root: the word the tree is grown from.

    Returns:
        (V,) int32 parent of every node in the maximum-weight spanning tree; -1 at `root`.
    """
    v = weights.shape[0]
    parent = np.full(v, root, dtype=np.int32)
    parent[root] = -1
    in_tree = np.zeros(v, dtype=bool)
    in_tree[root] = True
    best = weights[root].astype(np.float64)
    best[root] = -np.inf
    for _ in range(v - 1):
        j = int(np.argmax(best))
        in_tree[j] = True
        best[j] = -np.inf
        row = weights[j]
        better = (row > best) & ~in_tree
        best[better] = row[better]
        parent[better] = j
    return parent


def learn_chow_liu(
    occurrence: np.ndarray | sp.spmatrix, smoothing: float = 0.1, progress: Progress = no_progress
) -> ChowLiuTree:
    """Learn the Chow-Liu tree and its tables from training word occurrences.

    Args:
        occurrence: (N, V) binary matrix, one row per training image (N >= 2).
        smoothing: pseudo-count per cell of each 2x2 joint table. A small value (0.1) keeps
            words never seen in training at a low, non-zero frequency instead of the 50 % a
            unit Laplace count would give with only a few dozen training images.
        progress: progress callback.

    Returns:
        The rooted tree (root = most frequent word) with p(z_i) and p(z_i | z_parent).

    Raises:
        VocabularyError: fewer than two images, or a non-positive smoothing.
    """
    z = _as_csc(occurrence)
    n, v = z.shape
    if n < 2:
        raise VocabularyError(f"Chow-Liu tree: need at least 2 training images, found {n}")
    if not smoothing > 0:
        raise VocabularyError(f"Chow-Liu tree: smoothing must be > 0, found {smoothing}")
    n1 = np.asarray(z.sum(axis=0)).ravel()
    root = int(np.argmax(n1))
    if v == 1:
        parent = np.array([-1], dtype=np.int32)
    else:
        mi = mutual_information(z, smoothing, progress)
        parent = maximum_spanning_tree(mi, root)
        del mi
    p_word = _smoothed_marginal(n1, n, smoothing)
    # Smoothed 2x2 joint of each word (child, a) with its parent (b), as in mutual_information.
    child = np.flatnonzero(parent >= 0)
    par = parent[child]
    zr = z.tocsr()
    n11 = np.asarray(zr[:, child].multiply(zr[:, par]).sum(axis=0)).ravel()
    p00, p01, p10, p11 = _smoothed_joint(n11, n1[child], n1[par], n, smoothing)
    p_given_parent = np.repeat(p_word[:, None], 2, axis=1)
    p_given_parent[child, 0] = p10 / (p10 + p00)
    p_given_parent[child, 1] = p11 / (p11 + p01)
    tree = ChowLiuTree(parent, p_word, p_given_parent, float(smoothing), int(n))
    logger.debug("Chow-Liu tree over %d words from %d images, root %d", v, n, root)
    return tree
