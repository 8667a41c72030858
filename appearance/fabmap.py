"""FAB-MAP: probabilistic place recognition in the space of appearance.

Cummins & Newman, "FAB-MAP: Probabilistic localization and mapping in the space of
appearance", IJRR 2008 (the model, here "1.0"), and "Appearance-only SLAM at large scale with
FAB-MAP 2.0", IJRR 2010 (inference through an inverted index).

The model. An image is a binary vector Z = (z_1..z_V) of visual-word occurrence. Each place L
holds an appearance model p(e_q = 1 | L): the belief that the scene element behind word q
exists there. A detector model links the two: p(z_q = 1 | e_q = 1) = p_detect and
p(z_q = 1 | e_q = 0) = p_false. Words co-occur, which the Chow-Liu tree captures; with the
e-variables marginalised the observation likelihood is

    p(Z | L) = p(z_r | L) * prod_{q != r} p(z_q | z_pq, L),
    p(z_q | z_pq, L) = sum_{s in {0,1}} p(z_q | e_q = s, z_pq) p(e_q = s | L),

with p(z_q | e_q, z_pq) proportional to p(z_q | e_q) p(z_q | z_pq) / p(z_q) (normalised over
z_q), and p(z_r | L) = sum_s p(z_r | e_r = s) p(e_r = s | L) at the root.

A new place starts from the prior p(e_q = 1), the value that reproduces the training
frequency through the detector model (p(z_q) = p_detect p(e_q) + p_false (1 - p(e_q))), and
every observation associated with it updates each word by Bayes' rule (observations
independent given the place, detection errors independent of location). The model of a place
after n observations, m of which saw word q, is therefore a function of (m, n) only:
logit p(e_q | L) = logit p(e_q) + m log(p_detect / p_false) + (n - m) log((1 - p_detect) /
(1 - p_false)).

The location prior comes from a topological motion model: the previous posterior is spread
evenly over each place's neighbours (places created within `motion_spread` steps of it),
blended with a uniform share, and `p_new_place` is held out for an unseen place. The new
place's likelihood is, by default, the mean likelihood of place models built from sampled
training images (the "sampling" normaliser); the alternative Cummins & Newman also give is the
"mean field" one, the likelihood of a single average place whose p(e_q) is the prior of a
fresh place (so it predicts each word at its training frequency). The posterior is over all
places plus "new"; the best place is a match when its posterior reaches `match_threshold`,
and then (optionally) absorbs the observation; otherwise the observation founds a new place.

Calibration. The Chow-Liu model counts every observed word as separate evidence, but one scene
element (a window, a texture patch) yields many correlated words that the tree does not link,
so log-likelihood differences between places reach hundreds of nats with a 10k-word vocabulary
and the posterior saturates at 0 or 1: every aliased place becomes a "certain" match, and true
and false matches tie at p = 1, which leaves no threshold with full precision (the over-
confidence Cummins & Newman mention). The posterior therefore uses the tempered likelihood
p(Z | L)^kappa (`likelihood_exponent`), i.e. the evidence of about kappa times the observed
words counted as independent; the sampled new-place term is tempered alike (it is the mean of
the tempered sample likelihoods), so kappa = 1 is the model as published. kappa only rescales
log-likelihoods: the ranking of places for one query is unchanged, the probabilities become
graded. The default was chosen on the synthetic town and TUM benchmarks (benchmarks/fabmap.py)
with 10k-word vocabularies; smaller vocabularies give less evidence per image and want a
larger kappa (about 0.1 at 2k words).

Two inference paths compute the same numbers:

- "dense" (FAB-MAP 1.0): a (places x V) matrix of p(e_q | L), every term evaluated.
- "inverted" (FAB-MAP 2.0 form): log p(Z | L) is split into a default part, which depends on
  the place only through its observation count n, a per-place constant precomputed when the
  place changes, and corrections for the words the query makes "active" (observed, or child
  of an observed word in the tree), read from an inverted index of the words each place has
  seen. A query touches only the places that share active words.

Everything is in log space; the posterior is normalised with logsumexp.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal, get_args

import numpy as np
from scipy.special import expit, logit, logsumexp

from appearance.chow_liu import ChowLiuTree
from appearance.vocabulary import Vocabulary
from fabslam.core.errors import ConfigError, VocabularyError
from fabslam.core.progress import Progress, no_progress

logger = logging.getLogger(__name__)

InferenceKind = Literal["dense", "inverted"]
NewPlaceMethod = Literal["sampled", "mean_field"]
# The runtime choices, derived from the types so there is one list.
INFERENCE_KINDS: tuple[InferenceKind, ...] = get_args(InferenceKind)
NEW_PLACE_METHODS: tuple[NewPlaceMethod, ...] = get_args(NewPlaceMethod)

# p(e_q = 1) is kept inside [_P_E_MIN, 1 - _P_E_MIN]: a word rarer in training than the
# false-positive rate would otherwise get a zero (or negative) existence prior.
_P_E_MIN = 1e-4


@dataclass(frozen=True)
class FabMapConfig:
    """Settings of FAB-MAP inference.

    Attributes:
        p_detect: p(z = 1 | e = 1), detection probability of a present scene element
            (0.39 in Cummins & Newman 2008).
        p_false: p(z = 1 | e = 0), false-positive probability (0 < p_false < p_detect).
        p_new_place: prior probability that an observation comes from an unseen place.
        motion_spread: the motion model moves the previous belief to places created within
            this many steps of it (topological neighbours along the route).
        motion_weight: share of the place prior mass given by the motion model; the rest is
            spread uniformly over all places (so loops to far-away places stay possible).
        n_samples: training images used as sampled places for the new-place likelihood.
        new_place: the new-place likelihood: "sampled" (mean over the sampled training
            places) or "mean_field" (one average place at the training word frequencies;
            cheaper, and smoother when queries resemble no training image, but blind to the
            co-occurrence of a whole scene's words).
        match_threshold: posterior a place needs to count as a match.
        ignore_recent: the places created by the last k observations are not candidates (their
            prior is zero), so consecutive frames of one view do not "close loops".
        update_on_match: a matched place absorbs the observation (Bayes update); otherwise
            only new places change the map. Off by default: along a revisited street each
            absorbed view makes the place more like the next view, so one place swallows the
            whole street and later matches point metres behind the camera (measured on the
            synthetic town: recall at full precision 0.77 without, 0.08 with updates).
        inference: "inverted" (FAB-MAP 2.0 form, scales) or "dense" (FAB-MAP 1.0 form).
        hybrid: multiply the likelihood by the local+global term of Yang & Wang,
            exp(-w_g |g - g_L| / d_g^2) exp(-w_bow |b - b_L| / d_bow^2), with g the L2-normalised
            GIST and b the L2-normalised binary word vector.
        gist_weight, gist_scale: w_g and d_g of the hybrid term.
        bow_weight, bow_scale: w_bow and d_bow of the hybrid term.
        likelihood_exponent: kappa in (0, 1], the tempering of the Chow-Liu likelihood (see
            the module notes); 1 is the untempered model.
    """

    p_detect: float = 0.39
    p_false: float = 0.005
    p_new_place: float = 0.9
    motion_spread: int = 1
    motion_weight: float = 0.5
    n_samples: int = 200
    new_place: NewPlaceMethod = "sampled"
    match_threshold: float = 0.9
    ignore_recent: int = 0
    update_on_match: bool = False
    inference: InferenceKind = "inverted"
    hybrid: bool = False
    gist_weight: float = 0.5
    gist_scale: float = 0.3
    bow_weight: float = 0.5
    bow_scale: float = 0.3
    likelihood_exponent: float = 0.05

    def __post_init__(self) -> None:
        if not 0 < self.p_false < self.p_detect < 1:
            raise ConfigError(
                f"detector model: expected 0 < p_false < p_detect < 1, found "
                f"p_false={self.p_false}, p_detect={self.p_detect}"
            )
        if not 0 < self.p_new_place < 1:
            raise ConfigError(f"p_new_place: expected in (0, 1), found {self.p_new_place}")
        if self.motion_spread < 0:
            raise ConfigError(f"motion_spread: expected >= 0, found {self.motion_spread}")
        if not 0 <= self.motion_weight <= 1:
            raise ConfigError(f"motion_weight: expected in [0, 1], found {self.motion_weight}")
        if self.n_samples < 1:
            raise ConfigError(f"n_samples: expected >= 1, found {self.n_samples}")
        if not 0 < self.match_threshold <= 1:
            raise ConfigError(
                f"match_threshold: expected in (0, 1], found {self.match_threshold}"
            )
        if self.ignore_recent < 0:
            raise ConfigError(f"ignore_recent: expected >= 0, found {self.ignore_recent}")
        if self.new_place not in NEW_PLACE_METHODS:
            raise ConfigError(
                f"new_place: expected one of {NEW_PLACE_METHODS}, found {self.new_place!r}"
            )
        if self.hybrid and self.new_place != "sampled":
            raise ConfigError(
                "hybrid likelihood: the new-place GIST term needs new_place='sampled'"
            )
        if self.inference not in INFERENCE_KINDS:
            raise ConfigError(
                f"inference: expected one of {INFERENCE_KINDS}, found {self.inference!r}"
            )
        for name in ("gist_weight", "bow_weight"):
            if getattr(self, name) < 0:
                raise ConfigError(f"{name}: expected >= 0, found {getattr(self, name)}")
        if not 0 < self.likelihood_exponent <= 1:
            raise ConfigError(
                f"likelihood_exponent: expected in (0, 1], found {self.likelihood_exponent}"
            )
        for name in ("gist_scale", "bow_scale"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name}: expected > 0, found {getattr(self, name)}")


# ---------------------------------------------------------------------------------------------
# The observation model


@dataclass(frozen=True, eq=False)
class FabMapModel:
    """The detector model combined with the Chow-Liu tree, as per-word lookup tables.

    A word's state in an observation is s = 2 z_q + z_pq (z_pq = 0 for the root). For each
    word and state, `coef_e1[q, s]` = p(z_q | e_q = 1, z_pq) and `coef_e0[q, s]` =
    p(z_q | e_q = 0, z_pq), so the term of word q at a place with P = p(e_q = 1 | L) is
    log(coef_e1 P + coef_e0 (1 - P)).

    Attributes:
        tree: the Chow-Liu tree.
        p_detect, p_false: detector model.
        coef_e1, coef_e0: (V, 4) float64 tables as above.
        logit_prior: (V,) float64, logit p(e_q = 1) of a fresh place.
        children_indptr, children: the tree's children in CSR form.
    """

    tree: ChowLiuTree
    p_detect: float
    p_false: float
    coef_e1: np.ndarray
    coef_e0: np.ndarray
    logit_prior: np.ndarray
    children_indptr: np.ndarray
    children: np.ndarray

    @classmethod
    def build(cls, tree: ChowLiuTree, p_detect: float, p_false: float) -> FabMapModel:
        """Precompute the tables for a tree and a detector model."""
        v = tree.n_words
        pz = tree.p_word
        coef = {}
        for e, p1 in ((1, p_detect), (0, p_false)):
            c = np.empty((v, 4))
            for s in range(4):
                z, zp = s >> 1, s & 1
                # p(z_q = z | e), p(z_q = z | z_pq = zp), p(z_q = z); "n" = the other value of z.
                pze, pzne = (p1, 1 - p1) if z else (1 - p1, p1)
                pc = tree.p_given_parent[:, zp]
                pzp, pznp = (pc, 1 - pc) if z else (1 - pc, pc)
                pzm, pznm = (pz, 1 - pz) if z else (1 - pz, pz)
                num = pze * pzp / pzm
                c[:, s] = num / (num + pzne * pznp / pznm)
            root = tree.root
            c[root, :] = [1 - p1, 1 - p1, p1, p1]
            coef[e] = c
        p_e = np.clip((pz - p_false) / (p_detect - p_false), _P_E_MIN, 1 - _P_E_MIN)
        indptr, children = tree.children()
        return cls(tree, p_detect, p_false, coef[1], coef[0], logit(p_e), indptr, children)

    @property
    def n_words(self) -> int:
        return self.tree.n_words

    @property
    def log_odds_seen(self) -> float:
        return float(np.log(self.p_detect / self.p_false))

    @property
    def log_odds_missed(self) -> float:
        return float(np.log((1 - self.p_detect) / (1 - self.p_false)))

    def check_words(self, words: np.ndarray) -> np.ndarray:
        """Validate and normalise a list of observed word ids to sorted unique int64."""
        w = np.unique(np.asarray(words, dtype=np.int64).ravel())
        if w.size and (w[0] < 0 or w[-1] >= self.n_words):
            raise VocabularyError(
                f"observed word ids must lie in [0, {self.n_words}), found {w[0]}..{w[-1]}"
            )
        return w

    def states(self, words: np.ndarray) -> np.ndarray:
        """(V,) int8 state 2 z_q + z_pq of every word for an observation (sorted word ids)."""
        z = np.zeros(self.n_words, dtype=np.int8)
        z[words] = 1
        parent = self.tree.parent
        zp = np.where(parent >= 0, z[np.maximum(parent, 0)], 0).astype(np.int8)
        return 2 * z + zp

    def place_model(self, words: np.ndarray, m: np.ndarray, n: int) -> np.ndarray:
        """p(e_q = 1 | L) for words q after n observations of L of which m[q] saw q."""
        lo = self.logit_prior[words] + m * self.log_odds_seen + (n - m) * self.log_odds_missed
        return expit(lo)

    def default_model(self, n: int) -> np.ndarray:
        """(V,) p(e_q = 1 | L) of words never seen in n observations of L."""
        return expit(self.logit_prior + n * self.log_odds_missed)

    def log_terms(self, words: np.ndarray, states: np.ndarray, p_e: np.ndarray) -> np.ndarray:
        """log p(z_q | z_pq, L) for given words, their states and place-model values.

        Shapes broadcast: words and states (K,), p_e (..., K).
        """
        a = self.coef_e1[words, states]
        b = self.coef_e0[words, states]
        return np.log(p_e * (a - b) + b)


# ---------------------------------------------------------------------------------------------
# Place stores: the two inference paths


class DenseStore:
    """Places as rows of a dense (places x V) matrix of p(e_q = 1 | L): the FAB-MAP 1.0 form.

    Memory is places x V x 8 bytes, so this is for small maps and for checking the inverted
    index against the model as written.
    """

    def __init__(self, model: FabMapModel) -> None:
        self._model = model
        self._p = np.zeros((0, model.n_words))
        self._seen = np.zeros((0, model.n_words), dtype=bool)
        self._n = 0

    def __len__(self) -> int:
        return self._n

    def _grow(self) -> None:
        if self._n == self._p.shape[0]:
            cap = max(8, 2 * self._p.shape[0])
            p = np.zeros((cap, self._model.n_words))
            p[: self._n] = self._p[: self._n]
            seen = np.zeros((cap, self._model.n_words), dtype=bool)
            seen[: self._n] = self._seen[: self._n]
            self._p, self._seen = p, seen

    def add(self, words: np.ndarray) -> None:
        """A new place from one observation (sorted word ids)."""
        self._grow()
        self._p[self._n] = self._model.default_model(0)
        self._n += 1
        self.update(self._n - 1, words)

    def update(self, place: int, words: np.ndarray) -> None:
        """Bayes update of every word's p(e_q = 1 | L) with one more observation."""
        m = self._model
        z = np.zeros(m.n_words, dtype=bool)
        z[words] = True
        p = self._p[place]
        like1 = np.where(z, m.p_detect, 1 - m.p_detect)
        like0 = np.where(z, m.p_false, 1 - m.p_false)
        self._p[place] = like1 * p / (like1 * p + like0 * (1 - p))
        self._seen[place] |= z

    def log_likelihood(self, words: np.ndarray, states: np.ndarray) -> np.ndarray:
        """(places,) log p(Z | L) for every place (every word's term evaluated)."""
        q = np.arange(self._model.n_words)
        return self._model.log_terms(q, states, self._p[: self._n]).sum(axis=1)

    def overlap(self, words: np.ndarray) -> np.ndarray:
        """(places,) number of the observed words each place has seen."""
        return self._seen[: self._n][:, words].sum(axis=1)

    def support_size(self) -> np.ndarray:
        """(places,) number of distinct words each place has seen."""
        return self._seen[: self._n].sum(axis=1)


class InvertedStore:
    """Places in an inverted index over words: the FAB-MAP 2.0 form.

    log p(Z | L) = B_n(Z) + C(L) + sum over active words q seen at L of [D_q^s - D_q^00], where
    n is the number of observations of L, B_n(Z) the likelihood of a place of n observations
    that never saw any word, C(L) = sum over the words L has seen of D_q^00, and
    D_q^s = t_q^s(p(e_q | L)) - t_q^s(default) the change of word q's term in state s when L
    has seen q. Words a query leaves inactive (state 00) contribute only through C(L), so a
    query reads the posting lists of its active words alone. The place model depends on a
    posting's (m, n) only, numbered by a small code table, so the corrections of one query are
    a (active words x codes) table gathered per posting.
    """

    def __init__(self, model: FabMapModel) -> None:
        self._model = model
        v = model.n_words
        # Posting places are int64 because np.bincount would convert int32 on every query.
        self._post_place: list[np.ndarray] = [np.zeros(0, np.int64) for _ in range(v)]
        self._post_code: list[np.ndarray] = [np.zeros(0, np.int32) for _ in range(v)]
        self._post_len = np.zeros(v, dtype=np.int64)
        self._n_obs = np.zeros(0, dtype=np.int64)
        self._const = np.zeros(0)
        self._support: list[np.ndarray] = []
        self._m: list[np.ndarray] = []
        self._pos: list[np.ndarray] = []
        self._n_places = 0
        self._codes: dict[tuple[int, int], int] = {}
        self._code_m = np.zeros(0, dtype=np.int64)
        self._code_n = np.zeros(0, dtype=np.int64)
        self._n_hist: dict[int, int] = {}
        self._default: dict[int, tuple[np.ndarray, np.ndarray, float]] = {}

    def __len__(self) -> int:
        return self._n_places

    # -- bookkeeping ---------------------------------------------------------------------------

    def _code(self, m: int, n: int) -> int:
        key = (m, n)
        c = self._codes.get(key)
        if c is None:
            c = len(self._codes)
            self._codes[key] = c
            self._code_m = np.append(self._code_m, m)
            self._code_n = np.append(self._code_n, n)
        return c

    def _defaults(self, n: int) -> tuple[np.ndarray, np.ndarray, float]:
        """(default p_e (V,), default state-00 terms (V,), their sum) for places of n obs."""
        d = self._default.get(n)
        if d is None:
            m = self._model
            p = m.default_model(n)
            q = np.arange(m.n_words)
            t00 = m.log_terms(q, np.zeros(m.n_words, dtype=np.int8), p)
            d = (p, t00, float(t00.sum()))
            self._default[n] = d
        return d

    def _ensure_capacity(self, n_more: int) -> None:
        need = self._n_places + n_more
        if need > self._n_obs.shape[0]:
            cap = max(need, 2 * self._n_obs.shape[0], 16)
            self._n_obs = np.resize(self._n_obs, cap)
            self._const = np.resize(self._const, cap)

    def _reserve(self, q: int, size: int) -> None:
        """Make word q's posting arrays hold at least `size` entries (grown by half)."""
        cap = self._post_place[q].shape[0]
        if size > cap:
            cap = max(size, cap + cap // 2, 4)
            k = int(self._post_len[q])
            for lists in (self._post_place, self._post_code):
                arr = np.empty(cap, dtype=lists[q].dtype)
                arr[:k] = lists[q][:k]
                lists[q] = arr

    def _append_many(self, words: np.ndarray, place: int, code: int) -> np.ndarray:
        """Append `place` with `code` to the posting lists of distinct words; returns the
        (K,) int32 positions of the new entries."""
        pos = self._post_len[words]
        pp, pc = self._post_place, self._post_code
        for q, k in zip(words.tolist(), pos.tolist(), strict=True):
            if k == pp[q].shape[0]:
                self._reserve(q, k + 1)
            pp[q][k] = place
            pc[q][k] = code
        self._post_len[words] += 1
        return pos.astype(np.int32)

    def _place_constant(self, support: np.ndarray, m: np.ndarray, n: int) -> float:
        model = self._model
        zero = np.zeros(support.shape[0], dtype=np.int8)
        t = model.log_terms(support, zero, model.place_model(support, m, n))
        return float(t.sum() - self._defaults(n)[1][support].sum())

    def _count_n(self, n: int, delta: int) -> None:
        c = self._n_hist.get(n, 0) + delta
        if c:
            self._n_hist[n] = c
        else:
            del self._n_hist[n]

    # -- places --------------------------------------------------------------------------------

    def add(self, words: np.ndarray) -> None:
        """A new place from one observation (sorted unique word ids)."""
        self._ensure_capacity(1)
        j = self._n_places
        code = self._code(1, 1)
        w = np.asarray(words, dtype=np.int32)
        pos = self._append_many(w, j, code)
        m = np.ones(w.shape[0], dtype=np.int32)
        self._support.append(w)
        self._m.append(m)
        self._pos.append(pos)
        self._n_obs[j] = 1
        self._const[j] = self._place_constant(w, m, 1)
        self._count_n(1, 1)
        self._n_places += 1

    def add_many(self, word_lists: Sequence[np.ndarray]) -> None:
        """Add places of one observation each, in bulk (vectorised index construction)."""
        k = len(word_lists)
        if k == 0:
            return
        self._ensure_capacity(k)
        lens = np.array([len(w) for w in word_lists], dtype=np.int64)
        words = (
            np.concatenate([np.asarray(w, np.int32) for w in word_lists])
            if lens.sum() else np.zeros(0, np.int32)
        )
        places = np.repeat(np.arange(self._n_places, self._n_places + k, dtype=np.int64), lens)
        order = np.argsort(words, kind="stable")
        ws = words[order]
        starts = np.flatnonzero(np.r_[True, ws[1:] != ws[:-1]]) if ws.size else np.zeros(0, int)
        ends = np.r_[starts[1:], ws.size]
        pos_sorted = np.empty(ws.size, dtype=np.int32)
        code = self._code(1, 1)
        for s, e in zip(starts, ends, strict=True):
            q = int(ws[s])
            old = int(self._post_len[q])
            new_len = old + (e - s)
            self._reserve(q, new_len)
            self._post_place[q][old:new_len] = places[order[s:e]]
            self._post_code[q][old:new_len] = code
            self._post_len[q] = new_len
            pos_sorted[s:e] = np.arange(old, new_len)
        pos = np.empty_like(pos_sorted)
        pos[order] = pos_sorted
        bounds = np.r_[0, np.cumsum(lens)]
        model = self._model
        p1 = model.place_model(words, np.ones_like(words), 1)
        t = model.log_terms(words, np.zeros(words.shape[0], np.int8), p1)
        t -= self._defaults(1)[1][words]
        const = np.add.reduceat(t, bounds[:-1]) if t.size else np.zeros(k)
        const[lens == 0] = 0.0
        for i in range(k):
            a, b = bounds[i], bounds[i + 1]
            self._support.append(words[a:b])
            self._m.append(np.ones(b - a, dtype=np.int32))
            self._pos.append(pos[a:b])
        j0 = self._n_places
        self._n_obs[j0 : j0 + k] = 1
        self._const[j0 : j0 + k] = const
        self._count_n(1, k)
        self._n_places += k

    def update(self, place: int, words: np.ndarray) -> None:
        """Add one observation to an existing place."""
        n_old = int(self._n_obs[place])
        n = n_old + 1
        sup, m, pos = self._support[place], self._m[place], self._pos[place]
        w = np.asarray(words, dtype=np.int32)
        seen = np.isin(sup, w, assume_unique=True)
        m = m + seen
        fresh = w[~np.isin(w, sup, assume_unique=True)]
        for q, mq, k in zip(sup.tolist(), m.tolist(), pos.tolist(), strict=True):
            self._post_code[q][k] = self._code(mq, n)
        new_pos = self._append_many(fresh, place, self._code(1, n))
        sup = np.concatenate([sup, fresh])
        m = np.concatenate([m, np.ones(fresh.shape[0], dtype=np.int32)])
        pos = np.concatenate([pos, new_pos])
        self._support[place], self._m[place], self._pos[place] = sup, m, pos
        self._n_obs[place] = n
        self._const[place] = self._place_constant(sup, m, n)
        self._count_n(n_old, -1)
        self._count_n(n, 1)

    # -- queries -------------------------------------------------------------------------------

    def _active_postings(
        self, active: np.ndarray, with_codes: bool
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
        """Concatenated postings of the active words that have any.

        Returns:
            the words with postings (K,), their posting counts (K,), places (P,) and, when
            asked for, codes (P,).
        """
        lens = self._post_len[active]
        has = lens > 0
        act, lens = active[has], lens[has]
        if act.size == 0:
            return act, lens, np.zeros(0, np.int64), np.zeros(0, np.int32)
        pairs = list(zip(act.tolist(), lens.tolist(), strict=True))
        pp = self._post_place
        places = np.concatenate([pp[q][:k] for q, k in pairs])
        codes = None
        if with_codes:
            pc = self._post_code
            codes = np.concatenate([pc[q][:k] for q, k in pairs])
        return act, lens, places, codes

    def log_likelihood(self, words: np.ndarray, states: np.ndarray) -> np.ndarray:
        """(places,) log p(Z | L), touching only postings of the query's active words."""
        model = self._model
        n_pl = self._n_places
        if n_pl == 0:
            return np.zeros(0)
        active = np.flatnonzero(states)
        s_act = states[active]
        zero = np.zeros(active.shape[0], dtype=np.int8)
        # Default part per observation count n.
        ns = sorted(self._n_hist)
        base = np.zeros(max(ns) + 1)
        for n in ns:
            p_def, t00, k00 = self._defaults(n)
            pa = p_def[active]
            base[n] = k00 + float(
                (model.log_terms(active, s_act, pa) - model.log_terms(active, zero, pa)).sum()
            )
        if len(ns) > 1:
            out = base[self._n_obs[:n_pl]] + self._const[:n_pl]
        else:
            out = self._const[:n_pl] + base[ns[0]]
        n_codes = len(self._codes)
        act, lens, places, codes = self._active_postings(active, n_codes > 1)
        if places.size:
            s = states[act][:, None]
            cm, cn = self._code_m[None, :], self._code_n[None, :]
            lo = model.logit_prior[act][:, None]
            p_l = expit(lo + cm * model.log_odds_seen + (cn - cm) * model.log_odds_missed)
            p_d = expit(lo + cn * model.log_odds_missed)
            q = act[:, None]
            z0 = np.zeros_like(s)
            corr = (
                model.log_terms(q, s, p_l) - model.log_terms(q, s, p_d)
                - model.log_terms(q, z0, p_l) + model.log_terms(q, z0, p_d)
            )
            if n_codes == 1:
                weights = np.repeat(corr[:, 0], lens)
            else:
                assert codes is not None  # asked for when n_codes > 1
                weights = corr.ravel()[np.repeat(np.arange(act.shape[0]) * n_codes, lens) + codes]
            out += np.bincount(places, weights=weights, minlength=n_pl)
        return out

    def overlap(self, words: np.ndarray) -> np.ndarray:
        """(places,) number of the observed words each place has seen."""
        _, _, places, _ = self._active_postings(np.asarray(words, dtype=np.int64), False)
        return np.bincount(places, minlength=self._n_places)

    def support_size(self) -> np.ndarray:
        """(places,) number of distinct words each place has seen."""
        return np.array([s.shape[0] for s in self._support], dtype=np.int64)


# ---------------------------------------------------------------------------------------------
# Inference


@dataclass(frozen=True, eq=False)
class Posterior:
    """The belief after one observation.

    Attributes:
        places: (n_places,) float64 posterior of each mapped place.
        new: posterior of an unseen place (places.sum() + new == 1).
        log_likelihood: (n_places,) tempered log-likelihood kappa log p(Z | L), plus the
            hybrid term when enabled.
        log_likelihood_new: the same for a new place: log of the mean tempered likelihood of
            the sampled places, or the tempered likelihood of the mean-field place.
    """

    places: np.ndarray
    new: float
    log_likelihood: np.ndarray
    log_likelihood_new: float


@dataclass(frozen=True)
class PlaceMatch:
    """The decision for one observation.

    Attributes:
        query: observation index (0-based, in the order observed).
        match: matched place id, or -1 when the observation founded a new place.
        probability: posterior of the matched place, or of "new" when match == -1.
        place: id of the place the observation now belongs to.
        candidate: best existing place regardless of the threshold (-1 when the map was
            empty or every place was excluded); for precision-recall sweeps.
        candidate_probability: its posterior (0 when candidate == -1).
        p_new: posterior of a new place.
    """

    query: int
    match: int
    probability: float
    place: int
    candidate: int
    candidate_probability: float
    p_new: float


def _unit(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(n, 1e-12)


class FabMap:
    """A growing topological map with FAB-MAP inference.

    The map is mutable state by nature (it grows by one place per unmatched observation); it
    is owned by one caller, and `posterior` is pure with respect to it, `observe` is the only
    call that changes it.
    """

    def __init__(
        self,
        tree: ChowLiuTree,
        samples: Sequence[np.ndarray],
        config: FabMapConfig,
        rng: np.random.Generator,
        sample_gist: np.ndarray | None = None,
    ) -> None:
        """Create an empty map.

        Args:
            tree: the Chow-Liu tree of the vocabulary.
            samples: word lists of training images; `config.n_samples` of them (chosen with
                `rng` when there are more) become the sampled new-place models.
            config: inference settings.
            rng: seeded generator for the choice of samples.
            sample_gist: (len(samples), G) GIST of the training images, needed when
                config.hybrid is on.

        Raises:
            ConfigError: no samples, or the hybrid term without sample GIST.
        """
        if len(samples) == 0:
            raise ConfigError("FAB-MAP needs at least one training sample for the new-place term")
        self.config = config
        self.model = FabMapModel.build(tree, config.p_detect, config.p_false)
        store = DenseStore if config.inference == "dense" else InvertedStore
        self._places = store(self.model)
        # The mean-field term needs no sampled places: the store stays empty.
        self._samples = store(self.model)
        idx = np.arange(len(samples) if config.new_place == "sampled" else 0)
        if len(idx) > config.n_samples:
            idx = np.sort(rng.choice(len(samples), config.n_samples, replace=False))
        sample_words = [self.model.check_words(samples[int(i)]) for i in idx]
        for w in sample_words:
            self._samples.add(w)
        if config.hybrid:
            if sample_gist is None or np.shape(sample_gist)[0] != len(samples):
                raise ConfigError(
                    "hybrid likelihood: the training GIST descriptors are needed for the "
                    "sampled new-place term (train the vocabulary with GIST)"
                )
            self._sample_gist = _unit(np.asarray(sample_gist)[idx])
            self._sample_support = np.array([w.size for w in sample_words], dtype=np.int64)
        self._gist_sum: list[np.ndarray] = []
        self._all_words = np.arange(self.model.n_words)
        self._p_e_fresh = self.model.default_model(0)
        # Observation index that created each place (increasing: places are appended).
        self._created = np.zeros(0, dtype=np.int64)
        self._n_obs = 0
        self._prev: np.ndarray | None = None

    @property
    def n_places(self) -> int:
        return len(self._places)

    def add_places(self, word_lists: Sequence[np.ndarray], past: bool = False) -> None:
        """Add places of one observation each without inference (e.g. to build a large map
        fast, or to seed a map). Each counts as one observation; the motion state is reset.

        Args:
            word_lists: observed word ids of each place.
            past: the places come from earlier sessions, so `ignore_recent` never excludes
                them (recency is about the current drive). Only before any observation.
        """
        if past and self._n_obs > len(self._created) - int(np.sum(self._created < 0)):
            raise ConfigError("add_places(past=True) must come before any observation")
        if self.config.hybrid:
            raise ConfigError("add_places without GIST is not possible with the hybrid term")
        ws = [self.model.check_words(w) for w in word_lists]
        if isinstance(self._places, InvertedStore):
            self._places.add_many(ws)
        else:
            for w in ws:
                self._places.add(w)
        if past:
            # Created "long before" observation 0: outside every recency window.
            first = -(2**40) + len(self._created)
            self._created = np.r_[self._created, np.arange(first, first + len(ws))]
        else:
            self._created = np.r_[self._created, np.arange(self._n_obs, self._n_obs + len(ws))]
            self._n_obs += len(ws)
        self._prev = None

    # -- the location prior ---------------------------------------------------------------------

    def _log_prior(self) -> tuple[np.ndarray, float]:
        """(log prior over places (n,), log prior of a new place)."""
        cfg = self.config
        n = self.n_places
        if n == 0:
            return np.zeros(0), 0.0
        uniform = np.full(n, 1.0 / n)
        if self._prev is None or cfg.motion_weight == 0:
            mix = uniform
        else:
            s = cfg.motion_spread
            j = np.arange(n)
            # Mass of place i goes evenly to its neighbours i-s..i+s (clipped to the map).
            count = np.minimum(j + s, n - 1) - np.maximum(j - s, 0) + 1
            c = np.r_[0.0, np.cumsum(self._prev / count)]
            spread = c[np.minimum(j + s, n - 1) + 1] - c[np.maximum(j - s, 0)]
            mix = cfg.motion_weight * spread + (1 - cfg.motion_weight) * uniform
        if cfg.ignore_recent:
            first_recent = np.searchsorted(self._created, self._n_obs - cfg.ignore_recent)
            mix = mix.copy()
            mix[first_recent:] = 0.0
        total = mix.sum()
        if total <= 0:
            return np.full(n, -np.inf), 0.0
        with np.errstate(divide="ignore"):
            log_pl = np.log(mix / total) + np.log1p(-cfg.p_new_place)
        return log_pl, float(np.log(cfg.p_new_place))

    # -- likelihoods ----------------------------------------------------------------------------

    def _hybrid_log(
        self, store: DenseStore | InvertedStore, words: np.ndarray, gist: np.ndarray,
        place_gist: np.ndarray, support: np.ndarray,
    ) -> np.ndarray:
        cfg = self.config
        g_dist = np.linalg.norm(place_gist - gist[None, :], axis=1)
        overlap = store.overlap(words)
        denom = np.sqrt(np.maximum(support, 1) * max(words.size, 1))
        cos = np.where((support > 0) & (words.size > 0), overlap / denom, 0.0)
        b_dist = np.sqrt(np.maximum(2.0 - 2.0 * cos, 0.0))
        return -cfg.gist_weight * g_dist / cfg.gist_scale**2 - (
            cfg.bow_weight * b_dist / cfg.bow_scale**2
        )

    def posterior(self, words: np.ndarray, gist: np.ndarray | None = None) -> Posterior:
        """The posterior over places and "new" for an observation, without changing the map.

        Args:
            words: observed word ids (any order; duplicates ignored).
            gist: (G,) global descriptor of the image; required when config.hybrid.

        Returns:
            The posterior.
        """
        return self._posterior(self.model.check_words(words), gist)

    def _posterior(self, w: np.ndarray, gist: np.ndarray | None) -> Posterior:
        """`posterior` for word ids already checked by `FabMapModel.check_words`."""
        states = self.model.states(w)
        kappa = self.config.likelihood_exponent
        ll = kappa * self._places.log_likelihood(w, states)
        if self.config.new_place == "mean_field":
            ll_new = kappa * float(
                self.model.log_terms(self._all_words, states, self._p_e_fresh).sum()
            )
            return self._normalise(ll, ll_new)
        ll_s = kappa * self._samples.log_likelihood(w, states)
        if self.config.hybrid:
            if gist is None:
                raise ConfigError("hybrid likelihood: a GIST descriptor is needed per image")
            g = _unit(gist)
            if self.n_places:
                pg = _unit(np.array(self._gist_sum))
                ll = ll + self._hybrid_log(
                    self._places, w, g, pg, self._places.support_size()
                )
            ll_s = ll_s + self._hybrid_log(
                self._samples, w, g, self._sample_gist, self._sample_support
            )
        return self._normalise(ll, float(logsumexp(ll_s) - np.log(ll_s.shape[0])))

    def _normalise(self, ll: np.ndarray, ll_new: float) -> Posterior:
        """The posterior from the (tempered) log-likelihoods of the places and of "new"."""
        log_pl, log_pn = self._log_prior()
        joint = np.r_[ll + log_pl, ll_new + log_pn]
        post = np.exp(joint - logsumexp(joint))
        return Posterior(post[:-1], float(post[-1]), ll, ll_new)

    def observe(self, words: np.ndarray, gist: np.ndarray | None = None) -> PlaceMatch:
        """Localise one observation, then add it to the map (new place or matched place).

        Args:
            words: observed word ids.
            gist: (G,) global descriptor; required when config.hybrid.

        Returns:
            The decision.
        """
        w = self.model.check_words(words)
        post = self._posterior(w, gist)
        cfg = self.config
        k = self._n_obs
        if post.places.size and post.places.max() > 0:
            cand = int(np.argmax(post.places))
            p_cand = float(post.places[cand])
        else:
            cand, p_cand = -1, 0.0
        if cand >= 0 and p_cand >= cfg.match_threshold:
            match, place, prob = cand, cand, p_cand
            if cfg.update_on_match:
                self._places.update(cand, w)
                if cfg.hybrid:
                    assert gist is not None  # _posterior raised ConfigError otherwise
                    self._gist_sum[cand] = self._gist_sum[cand] + _unit(gist)
            self._prev = post.places / max(post.places.sum(), 1e-300)
        else:
            match, place, prob = -1, self.n_places, post.new
            self._places.add(w)
            self._created = np.append(self._created, k)
            if cfg.hybrid:
                assert gist is not None  # _posterior raised ConfigError otherwise
                self._gist_sum.append(_unit(gist))
            self._prev = np.r_[post.places, post.new]
        self._n_obs += 1
        return PlaceMatch(k, match, prob, place, cand, p_cand, post.new)


def fabmap_from_vocabulary(
    vocab: Vocabulary, config: FabMapConfig, rng: np.random.Generator
) -> FabMap:
    """An empty map using a vocabulary's Chow-Liu tree and training images as samples.

    Raises:
        VocabularyError: the vocabulary has no Chow-Liu tree or no training images.
        ConfigError: the hybrid term is on but the vocabulary holds no training GIST.
    """
    if vocab.chow_liu is None or vocab.n_training_images == 0:
        raise VocabularyError("vocabulary has no Chow-Liu tree or training images")
    samples = [vocab.training_words(i) for i in range(vocab.n_training_images)]
    gist = vocab.training_gist if vocab.training_gist.size else None
    return FabMap(vocab.chow_liu, samples, config, rng, gist)


def run_places(
    fabmap: FabMap,
    word_lists: Sequence[np.ndarray],
    gists: Sequence[np.ndarray] | None = None,
    progress: Progress = no_progress,
) -> list[PlaceMatch]:
    """Observe a stream of images in order; one decision per image."""
    out = []
    for k, w in enumerate(word_lists):
        out.append(fabmap.observe(w, None if gists is None else gists[k]))
        progress(k + 1, len(word_lists), "FAB-MAP")
    return out


def founding_observations(matches: Sequence[PlaceMatch]) -> tuple[np.ndarray, np.ndarray]:
    """Name places by the observation that founded them, for decisions made from an empty map.

    Args:
        matches: the decisions of every observation, in order (as `run_places` returns).

    Returns:
        (N,) int64 founding observation of each decision's matched place and (N,) of its
        candidate place; -1 where there is none.
    """
    founder: dict[int, int] = {}
    match = np.full(len(matches), -1, dtype=np.int64)
    cand = np.full(len(matches), -1, dtype=np.int64)
    for k, m in enumerate(matches):
        founder.setdefault(m.place, m.query)
        if m.match >= 0:
            match[k] = founder[m.match]
        if m.candidate >= 0:
            cand[k] = founder[m.candidate]
    return match, cand
