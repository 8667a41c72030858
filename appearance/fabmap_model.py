"""FAB-MAP's settings and observation model: the detector model over the Chow-Liu tree.

The model of `appearance.fabmap` (see its docstring for the derivation): an image is a binary
word-occurrence vector Z, each place an appearance model p(e_q = 1 | L), linked by the
detector model p(z | e) and the Chow-Liu tree's word dependencies. `FabMapModel` holds the
per-word terms every inference path shares; `FabMapConfig` every setting of FAB-MAP.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal, Protocol, get_args

import numpy as np
from scipy.special import expit, logit

from appearance.chow_liu import ChowLiuTree
from fabslam.core.errors import ConfigError, VocabularyError

InferenceKind = Literal["dense", "inverted"]
NewPlaceMethod = Literal["sampled", "mean_field"]
DecisionRule = Literal["neighbourhood", "place"]
MotionModel = Literal["frontier", "clipped"]
CalibrationSource = Literal["vocabulary", "fixed"]
# The runtime choices, derived from the types so there is one list.
INFERENCE_KINDS: tuple[InferenceKind, ...] = get_args(InferenceKind)
NEW_PLACE_METHODS: tuple[NewPlaceMethod, ...] = get_args(NewPlaceMethod)
DECISIONS: tuple[DecisionRule, ...] = get_args(DecisionRule)
MOTION_MODELS: tuple[MotionModel, ...] = get_args(MotionModel)
CALIBRATIONS: tuple[CalibrationSource, ...] = get_args(CalibrationSource)

# p(e_q = 1) is kept inside [P_E_MIN, 1 - P_E_MIN]: a word rarer in training than the
# false-positive rate would otherwise get a zero (or negative) existence prior.
P_E_MIN = 1e-4


@dataclass(frozen=True)
class FabMapConfig:
    """Settings of FAB-MAP inference.

    Attributes:
        p_detect: p(z = 1 | e = 1), detection probability of a present scene element
            (0.39 in Cummins & Newman 2008).
        p_false: p(z = 1 | e = 0), false-positive probability (0 < p_false < p_detect).
        p_new_place: prior probability that an observation comes from an unseen place.
        motion_spread: the motion model moves the previous belief to places created within
            this many steps of it (topological neighbours along the route); the
            "neighbourhood" decision sums over the same places. 2 was chosen on the synthetic
            town (2 sessions x 300 frames, every 2nd frame): recall at 100 % precision 0.74 /
            0.88 with 5k / 10k words against 0.55 / 0.69 with 1 (0.88 / 0.97 against 0.84 /
            0.95 with the temporal filter L = 3).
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
        calibration: "vocabulary" (default): p_detect, p_false and likelihood_exponent come
            from the vocabulary's calibration on its training sequences
            (`appearance.calibration`, stored by `train_vocabulary` when it was given the
            sequences), the fields above only when it has none; "fixed": the fields as set.
        motion_model: "frontier" (FAB-MAP's topological model): the previous belief moves
            to the neighbours of each place, and the neighbour after the newest place is the
            new place, so exploring the frontier predicts a new place while following an old
            route predicts its next place; "clipped": neighbours clipped to the map (the
            new-place prior is then p_new_place whatever the previous belief).
        decision: what must reach `match_threshold`: "neighbourhood" (default), the
            posterior mass of the best place and its topological neighbours (places created
            within `motion_spread` of it: consecutive frames of one physical place, which
            share the belief between them), or "place", the best place's posterior alone
            (the published rule). The match is the best place either way.
        sequence_length: L of the temporal-consistency filter: the evidence for place j is
            the mean log-likelihood ratio (against the new place) of the last L queries at
            the places of the L observations up to the one that founded j (the route in
            observation time, the DBoW-style baseline's diagonal; terms it does not know are
            left out of the mean): a revisit follows the old route in order, an alias rarely
            lines up over L frames; 1 = off (images need not be a sequence). `fabslam run`,
            whose keyframes are a sequence, uses 3 (chosen on the town with the earlier
            place-index filter). With the route filter the towns (benchmarks/fabmap.py,
            2 x 300 and 2 x 600) select L = 2 of {2, 3, 5, 7, 10, 15} and prefer L = 1 to
            all of them, and so does the revisit in indoor_train (office_d435: 0.154 at
            L = 1, 0 at every L > 1; `benchmarks/fabmap_real.FILTER_PROVENANCE`).
    """

    p_detect: float = 0.39
    p_false: float = 0.005
    p_new_place: float = 0.9
    motion_spread: int = 2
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
    calibration: CalibrationSource = "vocabulary"
    decision: DecisionRule = "neighbourhood"
    motion_model: MotionModel = "frontier"
    sequence_length: int = 1

    def __post_init__(self) -> None:
        if self.calibration not in CALIBRATIONS:
            raise ConfigError(
                f"calibration: expected one of {CALIBRATIONS}, found {self.calibration!r}"
            )
        if self.motion_model not in MOTION_MODELS:
            raise ConfigError(
                f"motion_model: expected one of {MOTION_MODELS}, found {self.motion_model!r}"
            )
        if self.decision not in DECISIONS:
            raise ConfigError(f"decision: expected one of {DECISIONS}, found {self.decision!r}")
        if self.sequence_length < 1:
            raise ConfigError(f"sequence_length: expected >= 1, found {self.sequence_length}")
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


class TrainedVocabulary(Protocol):
    """What FAB-MAP reads of a trained vocabulary (`appearance.vocabulary.Vocabulary`).

    Named structurally, not imported: training a vocabulary calibrates FAB-MAP on its training
    sequences (`appearance.calibration`, which runs FAB-MAP), so this module must not import
    the vocabulary module back.
    """

    @property
    def chow_liu(self) -> ChowLiuTree | None: ...

    @property
    def n_training_images(self) -> int: ...

    @property
    def training_gist(self) -> np.ndarray: ...

    @property
    def stats(self) -> dict[str, Any]: ...

    def training_words(self, i: int) -> np.ndarray: ...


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
        p_e = np.clip((pz - p_false) / (p_detect - p_false), P_E_MIN, 1 - P_E_MIN)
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
