"""A DBoW-style bag-of-words ranker: the baseline FAB-MAP is measured against.

Gálvez-López & Tardós, "Bags of binary words for fast place recognition in image sequences",
T-RO 2012, with the scoring of Nistér & Stewénius 2006: each image is a tf-idf weighted word
histogram, v_q = (n_q / n) * idf_q with n_q the descriptors of the image quantised to word q,
n all its descriptors and idf_q = log(N / N_q) over the N training images of the vocabulary
(N_q of them contain q); v is L1-normalised and two images score

    s(a, b) = 1 - 0.5 * |v_a - v_b|_1 = sum_q min(v_a,q, v_b,q)   (in [0, 1]),

the second form because both vectors are non-negative with unit L1 norm. Only words two
images share contribute, so the matrix is computed through the sparse word x image index.

The optional sequence filter averages the scores along the diagonal of the last L queries,
s_L(i, j) = mean_{k < L} s(i - k, j - k): a revisit of a route is a run of matching pairs,
an alias is usually one (SeqSLAM's idea, Milford & Wyeth 2012, at its simplest).

Pure numpy/scipy: word ids in, score matrices out.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from fabslam.core.errors import ConfigError, VocabularyError


@dataclass(frozen=True)
class BowConfig:
    """Settings of the baseline ranker.

    Attributes:
        sequence_length: L of the sequence filter (1 = single images). The issue's baseline
            figure uses 10.
    """

    sequence_length: int = 1

    def __post_init__(self) -> None:
        if self.sequence_length < 1:
            raise ConfigError(f"sequence_length: expected >= 1, found {self.sequence_length}")


def idf_weights(occurrence: sp.spmatrix | np.ndarray) -> np.ndarray:
    """Inverse document frequency of every word from the training images.

    Args:
        occurrence: (N, V) occurrence (or count) matrix of the N training images.

    Returns:
        (V,) float64 log(N / N_q); a word no training image contains gets log(N), the
        weight of the rarest word seen (DBoW2 gives such words the weight of one image).

    Raises:
        VocabularyError: no training images.
    """
    z = sp.csr_matrix(occurrence)
    n = z.shape[0]
    if n == 0:
        raise VocabularyError("idf weights need at least one training image")
    df = np.asarray((z > 0).sum(axis=0)).ravel()
    return np.log(n / np.maximum(df, 1))


def tfidf_vectors(word_ids: Sequence[np.ndarray], idf: np.ndarray) -> sp.csr_matrix:
    """L1-normalised tf-idf vectors of images.

    Args:
        word_ids: per image, the (N_i,) word id of every descriptor (repeats count).
        idf: (V,) idf weights.

    Returns:
        (n, V) float64 CSR; an image without descriptors is an all-zero row (it scores 0
        against everything).

    Raises:
        VocabularyError: a word id outside [0, V).
    """
    v = int(np.shape(idf)[0])
    rows, cols = [], []
    for i, w in enumerate(word_ids):
        w = np.asarray(w, dtype=np.int64).ravel()
        if w.size and (w.min() < 0 or w.max() >= v):
            raise VocabularyError(f"image {i}: word ids must lie in [0, {v})")
        rows.append(np.full(w.size, i, dtype=np.int64))
        cols.append(w)
    r = np.concatenate(rows) if rows else np.zeros(0, np.int64)
    c = np.concatenate(cols) if cols else np.zeros(0, np.int64)
    counts = sp.csr_matrix((np.ones(r.size), (r, c)), shape=(len(word_ids), v))
    counts.sum_duplicates()
    x = sp.csr_matrix(counts.multiply(np.asarray(idf, np.float64)[None, :]))
    # tf = n_q / n and the L1 normalisation cancel the 1/n: only the idf-weighted counts,
    # normalised, remain.
    norm = np.asarray(x.sum(axis=1)).ravel()
    scale = np.where(norm > 0, 1.0 / np.where(norm > 0, norm, 1.0), 0.0)
    x = sp.csr_matrix(sp.diags(scale) @ x)
    x.eliminate_zeros()
    return x


def l1_scores(vectors: sp.csr_matrix) -> np.ndarray:
    """(n, n) symmetric DBoW L1 scores sum_q min(a_q, b_q) between all images.

    Cost: one pass per image over the postings of its words (inverted index), so pairs
    sharing no word cost nothing.
    """
    x = sp.csr_matrix(vectors)
    n = x.shape[0]
    xc = x.tocsc()
    out = np.zeros((n, n))
    for i in range(n):
        a0, a1 = x.indptr[i], x.indptr[i + 1]
        words, vals = x.indices[a0:a1], x.data[a0:a1]
        if words.size == 0:
            continue
        starts, ends = xc.indptr[words], xc.indptr[words + 1]
        lens = ends - starts
        idx = np.concatenate([np.arange(s, e) for s, e in zip(starts, ends, strict=True)])
        mins = np.minimum(np.repeat(vals, lens), xc.data[idx])
        out[i] = np.bincount(xc.indices[idx], weights=mins, minlength=n)
    return out


def sequence_filter(scores: np.ndarray, length: int) -> np.ndarray:
    """Average of scores along diagonals over the last `length` queries.

    Args:
        scores: (n, n) scores.
        length: L >= 1; L = 1 returns a copy.

    Returns:
        (n, n) s_L(i, j) = mean over k < L with i - k >= 0 and j - k >= 0 of
        s(i - k, j - k) (the first rows and columns average fewer terms).
    """
    if length < 1:
        raise ConfigError(f"sequence filter length: expected >= 1, found {length}")
    s = np.asarray(scores, dtype=np.float64)
    total = s.copy()
    count = np.ones_like(s)
    for k in range(1, length):
        total[k:, k:] += s[:-k, :-k]
        count[k:, k:] += 1.0
    return total / count


def bow_scores(
    word_ids: Sequence[np.ndarray], idf: np.ndarray, config: BowConfig | None = None
) -> np.ndarray:
    """The baseline's (n, n) score matrix for a sequence of images.

    Args:
        word_ids: per image, the word id of every descriptor (`Vocabulary.quantise`).
        idf: (V,) weights from `idf_weights` of the vocabulary's training images.
        config: baseline settings.

    Returns:
        (n, n) float64 scores in [0, 1] (symmetric when sequence_length == 1).
    """
    cfg = config or BowConfig()
    s = l1_scores(tfidf_vectors(word_ids, idf))
    return sequence_filter(s, cfg.sequence_length) if cfg.sequence_length > 1 else s
