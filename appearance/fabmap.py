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
evenly over each place's neighbours (places created within `motion_spread` steps of it); with
the default "frontier" model the neighbour after the newest place is the new place, so a camera
exploring is expected at a new place and one following an old route at that route's next place.
It is blended with a stationary share (uniform over places, `p_new_place` for an unseen one).
Consecutive frames of one physical place share the belief, so by default a match is decided on
the posterior mass of the best place and its topological neighbours ("neighbourhood" decision).
Observations without a single word (a blurred frame) carry no evidence and found no place: they
are dropped observations, whose posterior is the previous one carried forward (no motion step).
An optional temporal-consistency filter averages the evidence of the last few queries along
the route (`sequence_length`). The new place's likelihood is, by default, the mean likelihood
of place models built from sampled training images (the "sampling" normaliser); the alternative
Cummins & Newman also give is the "mean field" one, the likelihood of a single average place
whose p(e_q) is the prior of a fresh place (so it predicts each word at its training
frequency). The posterior is over all places plus "new"; the best place is a match when its
posterior reaches `match_threshold`, and then (optionally) absorbs the observation; otherwise
the observation founds a new place.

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
graded. By default (`calibration="vocabulary"`) kappa and the detector model p_detect /
p_false are learned from the vocabulary's training sequences (`appearance.calibration`:
word repeat rates between consecutive frames, and the kappa of least log-loss on revisits
simulated from them); indoor_train gives p_detect 0.65, p_false 0.0103, kappa 0.089 (5k
words), one drive of the synthetic town 0.49, 0.016, 0.089 (10k words). The config's own
values (the published 0.39 / 0.005, kappa 0.05 chosen earlier on the town) apply only to
vocabularies without a calibration.

Two inference paths compute the same numbers:

- "dense" (FAB-MAP 1.0): a (places x V) matrix of p(e_q | L), every term evaluated.
- "inverted" (FAB-MAP 2.0 form): log p(Z | L) is split into a default part, which depends on
  the place only through its observation count n, a per-place constant precomputed when the
  place changes, and corrections for the words the query makes "active" (observed, or child
  of an observed word in the tree), read from an inverted index of the words each place has
  seen. A query touches only the places that share active words.

Everything is in log space; the posterior is normalised with logsumexp.

Cohesion (over 500 lines, one algorithm): the FAB-MAP model and its inference, above.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np
from scipy.special import logsumexp

from appearance.chow_liu import ChowLiuTree

# FabMapConfig, FabMapModel and the option lists stay importable from here: FAB-MAP's API.
from appearance.fabmap_model import (  # noqa: F401
    CALIBRATIONS,
    DECISIONS,
    INFERENCE_KINDS,
    MOTION_MODELS,
    NEW_PLACE_METHODS,
    CalibrationSource,
    DecisionRule,
    FabMapConfig,
    FabMapModel,
    InferenceKind,
    MotionModel,
    NewPlaceMethod,
    TrainedVocabulary,
)
from appearance.place_stores import DenseStore, InvertedStore
from fabslam.core.errors import ConfigError, VocabularyError
from fabslam.core.progress import Progress, no_progress

logger = logging.getLogger(__name__)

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
        single_ratio: (n_places,) this observation's own log_likelihood - log_likelihood_new
            before the sequence filter (what the filter remembers).
    """

    places: np.ndarray
    new: float
    log_likelihood: np.ndarray
    log_likelihood_new: float
    single_ratio: np.ndarray | None = None


@dataclass(frozen=True)
class PlaceMatch:
    """The decision for one observation.

    Attributes:
        query: observation index (0-based, in the order observed).
        match: matched place id, or -1 when the observation founded a new place (or, with
            no words, was not mapped).
        probability: the decision's posterior of the matched place (with its neighbours
            under config.decision == "neighbourhood"), or of "new" when match == -1.
        place: id of the place the observation now belongs to; -1 for an observation
            without words that was not matched (it has no appearance to found a place with).
        candidate: best existing place regardless of the threshold (-1 when the map was
            empty or every place was excluded); for precision-recall sweeps.
        candidate_probability: its posterior as the decision counts it (0 when
            candidate == -1).
        p_new: posterior of a new place.
        rejected: the candidate reached the threshold but the caller's check (geometric
            verification) refused it, so the observation founded a new place.
    """

    query: int
    match: int
    probability: float
    place: int
    candidate: int
    candidate_probability: float
    p_new: float
    rejected: bool = False

    @property
    def founded(self) -> bool:
        """The observation founded a new place (it was not matched and had words)."""
        return self.match < 0 and self.place >= 0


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
        sample_frames: np.ndarray | None = None,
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
            sample_frames: (len(samples),) int, for samples that are images of the
                observed sequence itself (a vocabulary trained on the evaluated images), the
                observation index each will have; -1 for other images. A sample within
                max(ignore_recent, 1) observations of the query is left out of its new-place
                term (leave-one-out: the query and its neighbours never explain themselves).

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
        frames = (np.full(len(samples), -1, np.int64) if sample_frames is None
                  else np.asarray(sample_frames, dtype=np.int64).ravel())
        if frames.shape[0] != len(samples):
            raise ConfigError(f"sample_frames: {frames.shape[0]} entries for {len(samples)} "
                              "samples")
        self._sample_frames = frames[idx]
        # Past (tempered) log-likelihood ratios of the last queries, for the sequence filter.
        self._history: list[np.ndarray] = []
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
        # Place of each observation of this session (-1: none), the route the sequence
        # filter follows; a list, so that the default path pays one append per query.
        self._obs_place: list[int] = []
        self._n_obs = 0
        self._prev: np.ndarray | None = None
        self.last_posterior: Posterior | None = None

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
            self._obs_place.extend(range(self.n_places - len(ws), self.n_places))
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
        if self._prev is not None and cfg.motion_weight > 0 and cfg.motion_model == "frontier":
            return self._frontier_prior(uniform)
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

    def _frontier_prior(self, uniform: np.ndarray) -> tuple[np.ndarray, float]:
        """The "frontier" motion model: positions 0..n, n being the new place; the previous
        belief over places 0..n-1 spreads evenly over each place's neighbours i-s..i+s
        clipped to 0..n, the "new" neighbour of the newest place included; blended with
        (1 - motion_weight) of the stationary prior (uniform places, p_new_place new)."""
        cfg = self.config
        n = uniform.shape[0]
        s = cfg.motion_spread
        assert self._prev is not None  # the caller checked
        prev = np.zeros(n)
        m = min(n, self._prev.shape[0])
        prev[:m] = self._prev[:m]
        prev /= max(prev.sum(), 1e-300)
        j = np.arange(n)
        lo, hi = np.maximum(j - s, 0), np.minimum(j + s, n)
        c = np.r_[0.0, np.cumsum(prev / (hi - lo + 1))]
        k = np.arange(n + 1)
        # Position k receives from places i with lo(i) <= k <= hi(i), i.e. i in [k-s, k+s].
        a, b = np.maximum(k - s, 0), np.minimum(k + s, n - 1)
        spread = np.where(b >= a, c[np.minimum(b, n - 1) + 1] - c[a], 0.0)
        mix = cfg.motion_weight * spread
        mix[:n] += (1 - cfg.motion_weight) * (1 - cfg.p_new_place) * uniform
        mix[n] += (1 - cfg.motion_weight) * cfg.p_new_place
        if cfg.ignore_recent:
            first_recent = np.searchsorted(self._created, self._n_obs - cfg.ignore_recent)
            mix[first_recent:n] = 0.0
        total = mix.sum()
        with np.errstate(divide="ignore"):
            log_mix = np.log(mix / total)
        return log_mix[:n], float(log_mix[n])

    # -- likelihoods ----------------------------------------------------------------------------

    def log_likelihood(self, words: np.ndarray) -> np.ndarray:
        """(n_places,) untempered log p(Z | L) of every place (no prior, map unchanged)."""
        w = self.model.check_words(words)
        return self._places.log_likelihood(w, self.model.states(w))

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
        near = (self._sample_frames >= 0) & (
            np.abs(self._sample_frames - self._n_obs) <= max(self.config.ignore_recent, 1))
        if near.all():
            raise ConfigError("every new-place sample is within the exclusion window of "
                              f"observation {self._n_obs}: too few samples")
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
        ll_s = ll_s[~near]
        return self._normalise(ll, float(logsumexp(ll_s) - np.log(ll_s.shape[0])))

    def _sequence_ll(self, ll: np.ndarray, ll_new: float) -> np.ndarray:
        """The temporal-consistency filter (config.sequence_length): the mean log-likelihood
        ratio r = ll - ll_new along the route in observation time, the form of the DBoW-style
        baseline's sequence filter (`appearance.bow_baseline.sequence_filter`):

            L_j = mean over k < L of r_{i-k}[route(f_j - k)],

        f_j the observation that founded place j and route(t) the place observation t
        belongs to (the one it founded or was matched to). Terms where observation f_j - k
        has no place (before the map, a blank frame), where query i-k had no words, or where
        query i-k did not know that place yet are left out of the mean (the baseline's
        first rows and columns average fewer terms too). Returned as ll_new + L.

        Why observation time, not place index: before issue 10 the diagonal ran over place
        indices (r_{i-k}[j-k]) and divided by L whatever was known. Places are founded only
        by unmatched observations, so place j-k is not k observations before place j once a
        first pass matched some of its own frames (the 2 x 600 town: 239 places for 600
        observations): the evidence peaked a few places after the true match (recall at 100 %
        precision 0.09 against 0.83 without the filter); and the fixed division by L gave
        places near the start of the map, whose diagonal leaves it, only part of their
        evidence (rtabmap_corridor's first revisits, 40-46, went to places 13-19 at L = 10).
        """
        length = self.config.sequence_length
        total = ll - ll_new
        count = np.ones_like(total)
        created = self._created[: total.shape[0]]
        route = np.asarray(self._obs_place, dtype=np.int64)
        for k, past in enumerate(reversed(self._history[-(length - 1):]), start=1):
            if past.shape[0] == 0:
                continue
            t = created - k
            prev = np.full(t.shape[0], -1, dtype=np.int64)
            now = t >= 0
            prev[now] = route[t[now]]
            if not now.all():
                # Places of earlier sessions (`add_places(past=True)`) follow each other in
                # their own (negative) observation numbers.
                pos = np.searchsorted(self._created, t[~now])
                hit = (pos < self._created.shape[0]) & (
                    self._created[np.minimum(pos, self._created.shape[0] - 1)] == t[~now])
                prev[~now] = np.where(hit, pos, -1)
            ok = (prev >= 0) & (prev < past.shape[0])
            total[ok] += past[prev[ok]]
            count[ok] += 1.0
        return ll_new + total / count

    def _normalise(self, ll: np.ndarray, ll_new: float) -> Posterior:
        """The posterior from the (tempered) log-likelihoods of the places and of "new"."""
        raw = ll - ll_new
        if self.config.sequence_length > 1:
            ll = self._sequence_ll(ll, ll_new)
        log_pl, log_pn = self._log_prior()
        joint = np.r_[ll + log_pl, ll_new + log_pn]
        post = np.exp(joint - logsumexp(joint))
        return Posterior(post[:-1], float(post[-1]), ll, ll_new, raw)

    def _carried(self) -> Posterior:
        """The posterior of an observation without words: the previous query's, unchanged
        (places founded since have none of it), or the stationary prior when there is no
        previous belief (the first query, or right after `add_places`).

        The previous query excluded every place created within `ignore_recent` of it, a
        superset of those this one excludes, so the carried belief respects the window.
        """
        n = self.n_places
        last = self.last_posterior
        if self._prev is None or last is None or last.places.shape[0] > n:
            return self._normalise(np.zeros(n), 0.0)
        pad = n - last.places.shape[0]
        return Posterior(np.r_[last.places, np.zeros(pad)], last.new,
                         np.r_[last.log_likelihood, np.zeros(pad)], last.log_likelihood_new,
                         np.zeros(n))

    def observe(
        self,
        words: np.ndarray,
        gist: np.ndarray | None = None,
        verify: Callable[[int], bool] | None = None,
    ) -> PlaceMatch:
        """Localise one observation, then add it to the map (new place or matched place).

        Args:
            words: observed word ids.
            gist: (G,) global descriptor; required when config.hybrid.
            verify: called with the place id when a match reaches the threshold; False
                turns the match down (the observation founds a new place, as if FAB-MAP
                had not matched): geometric verification inside the decision, so a
                rejected view is not absorbed into a place it does not show.

        Returns:
            The decision.
        """
        w = self.model.check_words(words)
        cfg = self.config
        k = self._n_obs
        # A frame without a single word is one the detector failed on (blur, over-
        # exposure), not a view of a scene without elements: "every word absent" would be
        # strong evidence for every sparse place, and a place founded from it would explain
        # every later sparse view (measured on rtabmap_corridor, whose files 019 and 046 are
        # blurred: their empty places drew up to 0.41 of the posterior of other queries).
        # So it carries no evidence and, unless it is matched, it is left out of the map
        # (place -1). It is a dropped observation, not a step of the motion model: its
        # posterior is the previous query's, carried forward unchanged (`_carried`), and the
        # belief the next query's motion prior moves on is the one before it. A motion step
        # without evidence would only blend the belief with the stationary share
        # (1 - motion_weight of it uniform), so a blank frame inside a revisit could never
        # reach the threshold whatever the frames around it say (issue 10: corridor file
        # 046 between two matches at 0.995 and 0.997 had 0.386). No threshold: exactly 0
        # words.
        blank = w.size == 0 and not cfg.hybrid
        post = self._carried() if blank else self._posterior(w, gist)
        if post.places.size and post.places.max() > 0:
            cand = int(np.argmax(post.places))
            s = cfg.motion_spread if cfg.decision == "neighbourhood" else 0
            p_cand = float(post.places[max(cand - s, 0) : cand + s + 1].sum())
        else:
            cand, p_cand = -1, 0.0
        accept = cand >= 0 and p_cand >= cfg.match_threshold
        rejected = bool(accept and verify is not None and not verify(cand))
        if accept and not rejected:
            match, place, prob = cand, cand, p_cand
            if cfg.update_on_match and not blank:
                self._places.update(cand, w)
                if cfg.hybrid:
                    assert gist is not None  # _posterior raised ConfigError otherwise
                    self._gist_sum[cand] = self._gist_sum[cand] + _unit(gist)
            if not blank:  # a dropped observation leaves the belief as it was
                self._prev = post.places / max(post.places.sum(), 1e-300)
        elif blank:
            match, place, prob = -1, -1, post.new
        else:
            match, place, prob = -1, self.n_places, post.new
            self._places.add(w)
            self._created = np.append(self._created, k)
            if cfg.hybrid:
                assert gist is not None  # _posterior raised ConfigError otherwise
                self._gist_sum.append(_unit(gist))
            self._prev = np.r_[post.places, post.new]
        self._n_obs += 1
        self._obs_place.append(place)
        if cfg.sequence_length > 1:
            assert post.single_ratio is not None  # _normalise sets it
            # A query without words has no evidence of its own: left out of the filter.
            ratio = np.zeros(0) if blank else post.single_ratio
            self._history = [*self._history[-(cfg.sequence_length - 2):], ratio] \
                if cfg.sequence_length > 2 else [ratio]
        self.last_posterior = post
        return PlaceMatch(k, match, prob, place, cand, p_cand, post.new, rejected)


def fabmap_from_vocabulary(
    vocab: TrainedVocabulary, config: FabMapConfig, rng: np.random.Generator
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
    frames = vocab.stats.get("sample_frames")
    return FabMap(vocab.chow_liu, samples, calibrated(config, vocab), rng, gist,
                  None if frames is None else np.asarray(frames, dtype=np.int64))


def calibrated(config: FabMapConfig, vocab: TrainedVocabulary) -> FabMapConfig:
    """The config with the vocabulary's learned detector model and exponent when
    config.calibration == "vocabulary" and the vocabulary has a calibration."""
    cal = vocab.stats.get("calibration")
    if config.calibration != "vocabulary" or not cal:
        return config
    return replace(config, p_detect=float(cal["p_detect"]), p_false=float(cal["p_false"]),
                   likelihood_exponent=float(cal["likelihood_exponent"]))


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
        if m.place >= 0:
            founder.setdefault(m.place, m.query)
        if m.match >= 0:
            match[k] = founder[m.match]
        if m.candidate >= 0:
            cand[k] = founder[m.candidate]
    return match, cand
