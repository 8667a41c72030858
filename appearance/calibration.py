"""Calibrating FAB-MAP on training sequences: the detector model and the likelihood exponent.

Both are learned from the vocabulary's training images in their recorded order, apart from
every test set, so nothing is chosen on the images a map is later evaluated on.

Detector model. Two consecutive frames of a training sequence show (nearly) the same scene
elements: for word q with existence prior pi_q, the pair's occurrences (z_a, z_b) are
independent detections of one hidden e_q, so

    p(z_a, z_b) = pi_q p(z_a | e=1) p(z_b | e=1) + (1 - pi_q) p(z_a | e=0) p(z_b | e=0),

with p(z | e=1) = p_detect, p(z | e=0) = p_false and pi_q tied to the training frequency
p(z_q) = p_detect pi_q + p_false (1 - pi_q) exactly as `FabMapModel` ties it. The word
repeat rates between consecutive frames (the 2x2 count table of every word over all
consecutive pairs) then give the maximum-likelihood (p_detect, p_false): a grid search over
both, refined once on a finer grid around the best cell.

Likelihood exponent. The Chow-Liu likelihood counts correlated words as independent evidence
(see `appearance.fabmap`), so its log-likelihood ratios are too large by an unknown factor;
kappa rescales them. It is chosen as the value that makes FAB-MAP's decision "seen before"
versus "new place" best calibrated (least log-loss) on a simulated revisit task built from
the training sequences alone:

- the map holds the even frames of each sequence, the queries are the odd frames;
- a query is asked twice: once with the whole map (a revisit: its neighbours i +- 1 are
  there), once with the map's frames within `gap` of it removed (a new place);
- the new-place term samples the odd frames farther than `gap` from the query (never the
  query or its neighbours, and never a map frame);
- p(seen before) = 1 - p(new) under a uniform location prior with `p_new_place`.

`gap` is the frame distance beyond which two training frames share no more words than
unrelated frames do (measured: see `repeat_gap`). A training route that comes back to where it
started breaks that rule: indoor_train's office_d435 returns to its first frames (167-175 and
192-193 show frames 0-20, 60-200 fundamental-matrix inliers; issue 10), and those pairs would
count as "new places" that the map explains. `same_place` lists such pairs when they are known
(from geometry, not from the words); they are then neither a new place nor a new-place sample
of each other.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from appearance.chow_liu import ChowLiuTree
from appearance.fabmap_model import P_E_MIN
from fabslam.core.errors import VocabularyError


@dataclass(frozen=True)
class Calibration:
    """What was learned from the training sequences.

    Attributes:
        p_detect, p_false: detector model (maximum likelihood over consecutive pairs).
        likelihood_exponent: kappa with the least log-loss on the simulated revisits.
        gap: frames beyond which training frames count as different places.
        pairs: consecutive training pairs the detector model was fitted on.
        queries: simulated queries (each asked as revisit and as new place).
        log_loss: mean log-loss at the chosen kappa (nats).
    """

    p_detect: float
    p_false: float
    likelihood_exponent: float
    gap: int
    pairs: int
    queries: int
    log_loss: float

    def __post_init__(self) -> None:
        if not 0 < self.p_false < self.p_detect < 1:
            raise VocabularyError(
                f"calibration: expected 0 < p_false < p_detect < 1, found {self.p_false}, "
                f"{self.p_detect}"
            )
        if not 0 < self.likelihood_exponent <= 1:
            raise VocabularyError(
                f"calibration: likelihood exponent must be in (0, 1], found "
                f"{self.likelihood_exponent}"
            )

    def as_dict(self) -> dict[str, float | int]:
        return {
            "p_detect": self.p_detect, "p_false": self.p_false,
            "likelihood_exponent": self.likelihood_exponent, "gap": self.gap,
            "pairs": self.pairs, "queries": self.queries, "log_loss": self.log_loss,
        }


def consecutive_pairs(lengths: Sequence[int], step: int = 1) -> np.ndarray:
    """(P, 2) index pairs (i, i + step) within each of consecutive sequences of given lengths
    (images numbered across sequences in order; no pair spans two sequences)."""
    out = []
    start = 0
    for n in lengths:
        i = np.arange(start, start + n - step)
        out.append(np.column_stack([i, i + step]))
        start += n
    return np.concatenate(out).astype(np.int64) if out else np.zeros((0, 2), np.int64)


def _pair_tables(z: sp.csr_matrix, pairs: np.ndarray) -> tuple[np.ndarray, ...]:
    """Per word: counts of (1,1), discordant and (0,0) pairs."""
    a, b = z[pairs[:, 0]], z[pairs[:, 1]]
    n11 = np.asarray(a.multiply(b).sum(axis=0)).ravel()
    na = np.asarray(a.sum(axis=0)).ravel()
    nb = np.asarray(b.sum(axis=0)).ravel()
    n10 = na + nb - 2 * n11
    n00 = pairs.shape[0] - n11 - n10
    return n11, n10, n00


def _pair_loglik(tables: tuple[np.ndarray, ...], p_word: np.ndarray, pd: float,
                 pf: float) -> float:
    n11, n10, n00 = tables
    pi = np.clip((p_word - pf) / (pd - pf), P_E_MIN, 1 - P_E_MIN)
    p11 = pi * pd * pd + (1 - pi) * pf * pf
    p01 = pi * pd * (1 - pd) + (1 - pi) * pf * (1 - pf)
    p00 = pi * (1 - pd) ** 2 + (1 - pi) * (1 - pf) ** 2
    return float(np.sum(n11 * np.log(p11) + n10 * np.log(p01) + n00 * np.log(p00)))


def learn_detector_model(
    occurrence: sp.spmatrix, pairs: np.ndarray, p_word: np.ndarray
) -> tuple[float, float]:
    """Maximum-likelihood (p_detect, p_false) from pairs of frames of the same scene.

    Args:
        occurrence: (N, V) binary occurrence of the training images.
        pairs: (P, 2) indices of image pairs showing the same scene (consecutive frames).
        p_word: (V,) training word frequencies (the Chow-Liu tree's p_word).

    Returns:
        (p_detect, p_false), 0 < p_false < p_detect < 1.

    Raises:
        VocabularyError: no pairs.
    """
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    if pairs.shape[0] == 0:
        raise VocabularyError("detector model: needs consecutive training frames (none given)")
    z = sp.csr_matrix(occurrence, dtype=np.float64)
    tables = _pair_tables(z, pairs)
    pz = np.asarray(p_word, dtype=np.float64)

    def search(pds: np.ndarray, pfs: np.ndarray) -> tuple[float, float]:
        best = (-np.inf, 0.0, 0.0)
        for pd in pds:
            for pf in pfs[pfs < pd]:
                ll = _pair_loglik(tables, pz, float(pd), float(pf))
                if ll > best[0]:
                    best = (ll, float(pd), float(pf))
        return best[1], best[2]

    pd, pf = search(np.linspace(0.05, 0.95, 19), np.geomspace(1e-4, 0.3, 25))
    pd, pf = search(np.linspace(max(pd - 0.05, 0.01), min(pd + 0.05, 0.99), 21),
                    np.geomspace(pf / 1.4, pf * 1.4, 21))
    return pd, pf


def repeat_gap(occurrence: sp.spmatrix, lengths: Sequence[int], max_gap: int = 50) -> int:
    """The smallest frame distance at which training frames share no more words than frames
    `max_gap` apart do (within 25 % of that floor): beyond it, frames are different places.

    Args:
        occurrence: (N, V) binary occurrence, images in sequence order.
        lengths: lengths of the consecutive sequences.
        max_gap: the distance taken as "unrelated" (clipped to the longest sequence).
    """
    z = sp.csr_matrix(occurrence, dtype=np.float64)
    size = np.maximum(np.asarray(z.sum(axis=1)).ravel(), 1.0)

    def shared(step: int) -> float:
        p = consecutive_pairs(lengths, step)
        if p.shape[0] == 0:
            return np.nan
        s = np.asarray(z[p[:, 0]].multiply(z[p[:, 1]]).sum(axis=1)).ravel()
        return float(np.mean(s / size[p[:, 0]]))

    top = min(max_gap, max(lengths) - 1)
    if top < 2:
        raise VocabularyError("calibration needs a training sequence of at least 3 frames")
    floor = shared(top)
    for g in range(1, top + 1):
        if shared(g) <= 1.25 * floor:
            return g
    return top


def _log_mean_exp(x: np.ndarray, axis: int) -> np.ndarray:
    m = np.max(x, axis=axis, keepdims=True)
    return (m + np.log(np.mean(np.exp(x - m), axis=axis, keepdims=True))).squeeze(axis)


def calibrate_exponent(
    ll_place: np.ndarray,
    revisit_mask: np.ndarray,
    ll_sample: np.ndarray,
    sample_mask: np.ndarray,
    p_new_place: float,
    kappas: np.ndarray | None = None,
) -> tuple[float, float]:
    """The kappa of least log-loss for "seen before" vs "new place" (module notes).

    Args:
        ll_place: (Q, M) untempered log p(Z_q | map place m).
        revisit_mask: (Q, M) bool, map places kept when query q is asked as a new place
            (its neighbours removed); as a revisit every place is kept.
        ll_sample: (Q, S) untempered log-likelihoods of the sampled new places.
        sample_mask: (Q, S) bool, samples allowed for query q.
        p_new_place: prior of a new place.
        kappas: candidates (default: 60 values log-spaced over [0.005, 1]).

    Returns:
        (kappa, mean log-loss in nats) over the queries that have a sample and a place
        apart from them.

    Raises:
        VocabularyError: no such query.
    """
    ks = np.geomspace(0.005, 1.0, 60) if kappas is None else np.asarray(kappas)
    # A query needs a sample and a place apart from it to be asked as a new place.
    ok = sample_mask.any(axis=1) & revisit_mask.any(axis=1)
    if not ok.any():
        raise VocabularyError("calibration: no training frame lies farther than the repeat "
                              "gap from another (the training sequences are too short)")
    ll_place, revisit_mask = ll_place[ok], revisit_mask[ok]
    ll_sample, sample_mask = ll_sample[ok], sample_mask[ok]
    best = (np.inf, 1.0)
    for k in ks:
        lls = np.where(sample_mask, k * ll_sample, -np.inf)
        ln = np.log(np.maximum(sample_mask.sum(axis=1), 1))
        m = np.max(lls, axis=1, keepdims=True)
        new = (m.squeeze(1) + np.log(np.sum(np.exp(lls - m), axis=1)) - ln) + np.log(p_new_place)
        loss = 0.0
        for keep, seen in ((np.ones_like(revisit_mask), True), (revisit_mask, False)):
            n = np.maximum(keep.sum(axis=1), 1)
            lp = np.where(keep, k * ll_place, -np.inf)
            mp = np.max(lp, axis=1, keepdims=True)
            old = (mp.squeeze(1) + np.log(np.sum(np.exp(lp - mp), axis=1)) - np.log(n)
                   + np.log1p(-p_new_place))
            # log p(seen) and log p(new) of the two-way decision.
            top = np.maximum(old, new)
            z = top + np.log(np.exp(old - top) + np.exp(new - top))
            loss += float(np.mean(-(old - z) if seen else -(new - z)))
        loss /= 2
        if loss < best[0]:
            best = (loss, float(k))
    return best[1], best[0]


def calibrate(
    tree: ChowLiuTree,
    occurrence: sp.spmatrix,
    lengths: Sequence[int],
    p_new_place: float = 0.9,
    same_place: np.ndarray | None = None,
) -> Calibration:
    """Learn the detector model and kappa from training sequences (module notes).

    Args:
        tree: the vocabulary's Chow-Liu tree.
        occurrence: (N, V) binary occurrence of the training images in recorded order.
        lengths: lengths of the consecutive sequences the N images form (sum N); single
            images (length 1) add no pairs.
        p_new_place: the new-place prior FAB-MAP will use.
        same_place: optional (K, 2) int indices of training image pairs known to show the
            same place although farther apart than the gap (a route's revisit, checked by
            geometry): never a "new place" for each other (module notes). None: every pair
            beyond the gap is a different place.

    Returns:
        The calibration.

    Raises:
        VocabularyError: lengths do not add up, no sequence is long enough, or a
            same_place index lies outside the N images.
    """
    from appearance.fabmap import FabMap, FabMapConfig

    z = sp.csr_matrix(occurrence)
    lengths = [int(n) for n in lengths]
    if sum(lengths) != z.shape[0] or min(lengths, default=0) < 1:
        raise VocabularyError(
            f"calibration: sequence lengths {lengths} do not add up to {z.shape[0]} images"
        )
    n_img = z.shape[0]
    # Known same-place pairs as codes a * N + b, both orders (the masks below are Q x M).
    known = np.zeros(0, dtype=np.int64)
    if same_place is not None:
        sp_pairs = np.asarray(same_place, dtype=np.int64).reshape(-1, 2)
        if sp_pairs.size and (sp_pairs.min() < 0 or sp_pairs.max() >= z.shape[0]):
            raise VocabularyError(
                f"calibration: same_place indices must lie in [0, {z.shape[0]}), found "
                f"{sp_pairs.min()}..{sp_pairs.max()}"
            )
        known = np.unique(np.r_[sp_pairs[:, 0] * n_img + sp_pairs[:, 1],
                                sp_pairs[:, 1] * n_img + sp_pairs[:, 0]])
    pairs = consecutive_pairs(lengths)
    pd, pf = learn_detector_model(z, pairs, tree.p_word)
    gap = repeat_gap(z, lengths)
    words = [z.indices[z.indptr[i]:z.indptr[i + 1]] for i in range(z.shape[0])]
    seq = np.repeat(np.arange(len(lengths)), lengths)
    pos = np.concatenate([np.arange(n) for n in lengths])
    map_idx = np.flatnonzero(pos % 2 == 0)
    # Queries are the odd frames with a map neighbour on both sides in their own sequence.
    q_idx = np.flatnonzero((pos % 2 == 1) & (pos + 1 < np.asarray(lengths)[seq]))
    if q_idx.size == 0:
        raise VocabularyError("calibration needs a training sequence of at least 3 frames")
    cfg = FabMapConfig(p_detect=pd, p_false=pf, likelihood_exponent=1.0, n_samples=1,
                       motion_weight=0.0, calibration="fixed")
    fm = FabMap(tree, [words[0]], cfg, np.random.default_rng(0))
    fm.add_places([words[i] for i in map_idx])
    samp = FabMap(tree, [words[0]], cfg, np.random.default_rng(0))
    samp.add_places([words[i] for i in q_idx])
    ll_place = np.array([fm.log_likelihood(words[i]) for i in q_idx])
    ll_sample = np.array([samp.log_likelihood(words[i]) for i in q_idx])

    def far(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return ((seq[a][:, None] != seq[b][None, :]) | (
            np.abs(pos[a][:, None] - pos[b][None, :]) > gap)) & ~np.isin(
            a[:, None] * n_img + b[None, :], known)

    kappa, loss = calibrate_exponent(ll_place, far(q_idx, map_idx), ll_sample,
                                     far(q_idx, q_idx), p_new_place)
    return Calibration(pd, pf, kappa, gap, int(pairs.shape[0]), int(q_idx.size), loss)
