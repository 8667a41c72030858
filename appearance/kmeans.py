"""k-means for visual words: k-means++ seeding, Lloyd iterations on float32 in chunks, the
nearest-centre assignment shared with exact quantisation, and the split of V words over
coarse cells (`appearance.vocabulary`'s two-level training).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from fabslam.core.errors import VocabularyError

# Distances are computed for this many descriptors at a time in exact search and Lloyd steps
# (chunk x k float32 temporaries: 4096 x 10k = 160 MB at most).
CHUNK = 4096


def sq_dists(x: np.ndarray, x_sq: np.ndarray, c: np.ndarray, c_sq: np.ndarray) -> np.ndarray:
    """(n, k) squared Euclidean distances from rows of x to rows of c (float32)."""
    d = x @ c.T
    d *= -2.0
    d += x_sq[:, None]
    d += c_sq[None, :]
    return d


def assign_nearest(x: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest centre and its squared distance for every row of x, in chunks."""
    x_sq = np.einsum("ij,ij->i", x, x)
    c_sq = np.einsum("ij,ij->i", c, c)
    labels = np.empty(x.shape[0], dtype=np.int64)
    d2 = np.empty(x.shape[0], dtype=np.float32)
    for s in range(0, x.shape[0], CHUNK):
        d = sq_dists(x[s : s + CHUNK], x_sq[s : s + CHUNK], c, c_sq)
        lab = np.argmin(d, axis=1)
        labels[s : s + CHUNK] = lab
        d2[s : s + CHUNK] = np.maximum(d[np.arange(d.shape[0]), lab], 0.0)
    return labels, d2


def kmeans_pp(x: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """k-means++ seeding (Arthur & Vassilvitskii 2007) on the rows of x."""
    n = x.shape[0]
    centres = np.empty((k, x.shape[1]), dtype=np.float32)
    centres[0] = x[rng.integers(n)]
    d2 = np.einsum("ij,ij->i", x - centres[0], x - centres[0]).astype(np.float64)
    for i in range(1, k):
        total = d2.sum()
        j = rng.choice(n, p=d2 / total) if total > 0 else rng.integers(n)
        centres[i] = x[j]
        diff = x - centres[i]
        np.minimum(d2, np.einsum("ij,ij->i", diff, diff), out=d2)
    return centres


def kmeans(
    x: np.ndarray, k: int, rng: np.random.Generator, max_iter: int = 20, tol: float = 1e-4
) -> tuple[np.ndarray, np.ndarray, float]:
    """k-means++ seeding followed by Lloyd iterations.

    Ours rather than a library's, measured (benchmarks/kmeans.py: 50,000 RootSIFT descriptors
    of the indoor training images, 2000 clusters, 20 iterations each, one inertia function;
    two runs on the shared 2-core machine at load ~19, so compare the ratios):

    - ours: 186-189 s, inertia 0.0906 (k-means++ seeding 128 s of it, Lloyd ~60 s);
    - cv2.kmeans (KMEANS_PP_CENTERS): 266-297 s (1.4-1.6x ours), inertia 0.0879 (3 % lower);
    - scipy.cluster.vq.kmeans2: its k-means++ seeding is quadratic in k (26 s already for
      5000 x 200, where cv2 needed 0.6 s for seeding and 5 iterations), so not usable at
      vocabulary size; with random-point seeding 54-71 s but inertia 0.0913 (0.7 % higher,
      and empty clusters are only warned about); its Lloyd iterations from our seeds took
      115 s against our ~60 s, inertia 0.0900.

    None is as good and faster: cv2 is better by 3 % in inertia at 1.5x the time, scipy is
    faster only with a worse seeding, and our Lloyd step (one BLAS product per chunk, a sparse
    sum for the means) is the fastest of the three.

    Args:
        x: (n, D) points, n >= k.
        k: number of clusters.
        rng: seeded generator (seeding, and re-seeding of empty clusters).
        max_iter: Lloyd iterations at most.
        tol: stop when the mean squared distance improves by less than this fraction.

    Returns:
        centres (k, D) float32, labels (n,) int64, mean squared distance to the centre.

    Raises:
        VocabularyError: fewer points than clusters.
    """
    x = np.ascontiguousarray(x, dtype=np.float32)
    n = x.shape[0]
    if n < k:
        raise VocabularyError(f"k-means: need at least {k} points, found {n}")
    # Seeding on a subset: k-means++ is k passes over the data, and 64 points per centre
    # already place the seeds well; Lloyd then runs on all points.
    seed_pts = x if n <= 64 * k else x[rng.choice(n, 64 * k, replace=False)]
    centres = kmeans_pp(seed_pts, k, rng)
    prev = np.inf
    labels, d2 = assign_nearest(x, centres)
    for _ in range(max_iter):
        counts = np.bincount(labels, minlength=k)
        onehot = sp.csr_matrix(
            (np.ones(n, dtype=np.float32), (labels, np.arange(n))), shape=(k, n)
        )
        sums = np.asarray(onehot @ x)
        nonempty = counts > 0
        centres[nonempty] = sums[nonempty] / counts[nonempty, None]
        empty = np.flatnonzero(~nonempty)
        if empty.size:
            # Re-seed empty clusters at the points worst served by their centre.
            far = np.argsort(d2)[::-1][: empty.size]
            centres[empty] = x[far]
        labels, d2 = assign_nearest(x, centres)
        cost = float(d2.mean())
        if empty.size == 0 and prev - cost <= tol * max(prev, 1e-30):
            break
        prev = cost
    return centres, labels, float(d2.mean())


def allocate_words(sizes: np.ndarray, total: int) -> np.ndarray:
    """Split `total` words over cells proportionally to their sizes (largest remainder),
    at least 1 and at most `size` per cell."""
    sizes = np.asarray(sizes, dtype=np.int64)
    quota = sizes / sizes.sum() * total
    alloc = np.clip(np.floor(quota).astype(np.int64), 1, sizes)
    while alloc.sum() != total:
        if alloc.sum() < total:
            room = alloc < sizes
            score = np.where(room, quota - alloc, -np.inf)
            alloc[int(np.argmax(score))] += 1
        else:
            room = alloc > 1
            score = np.where(room, alloc - quota, -np.inf)
            alloc[int(np.argmax(score))] -= 1
    return alloc
