"""FAB-MAP: exactness against brute force, dense == inverted index, decisions, config."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from appearance.chow_liu import ChowLiuTree, learn_chow_liu
from appearance.fabmap import FabMap, FabMapConfig, FabMapModel, PlaceMatch, founding_observations
from fabslam.core.errors import ConfigError, VocabularyError


def _tiny_tree(rng: np.random.Generator, v: int = 5) -> ChowLiuTree:
    parent = np.array([-1] + [int(rng.integers(0, q)) for q in range(1, v)], dtype=np.int32)
    p_word = rng.uniform(0.1, 0.5, v)
    pgp = rng.uniform(0.05, 0.9, (v, 2))
    pgp[0] = p_word[0]
    return ChowLiuTree(parent, p_word, pgp, 0.1, 10)


class BruteForce:
    """FAB-MAP written out literally: joint over all hidden e-vectors, summed explicitly."""

    def __init__(self, tree: ChowLiuTree, samples: list[np.ndarray], cfg: FabMapConfig) -> None:
        self.t, self.cfg = tree, cfg
        pz = tree.p_word
        self.prior_e = np.clip((pz - cfg.p_false) / (cfg.p_detect - cfg.p_false), 1e-4, 1 - 1e-4)
        self.samples = [self._update(self.prior_e.copy(), self._z(s)) for s in samples]
        self.places: list[np.ndarray] = []
        self.created: list[int] = []
        self.prev: np.ndarray | None = None
        self.history: list[np.ndarray] = []
        self.obs_place: list[int] = []
        self.k = 0

    def _z(self, words: np.ndarray) -> np.ndarray:
        z = np.zeros(self.t.n_words, dtype=int)
        z[np.asarray(words, dtype=int)] = 1
        return z

    def _update(self, p: np.ndarray, z: np.ndarray) -> np.ndarray:
        c = self.cfg
        out = p.copy()
        for q in range(len(p)):
            l1 = c.p_detect if z[q] else 1 - c.p_detect
            l0 = c.p_false if z[q] else 1 - c.p_false
            out[q] = l1 * p[q] / (l1 * p[q] + l0 * (1 - p[q]))
        return out

    def _p_z(self, q: int, z: int, e: int, zp: int) -> float:
        c, t = self.cfg, self.t
        pd = c.p_detect if e else c.p_false
        pze = {1: pd, 0: 1 - pd}
        if t.parent[q] < 0:
            return pze[z]
        pc = t.p_given_parent[q, zp]
        pzp = {1: pc, 0: 1 - pc}
        pm = {1: t.p_word[q], 0: 1 - t.p_word[q]}
        num = {s: pze[s] * pzp[s] / pm[s] for s in (0, 1)}
        return num[z] / (num[0] + num[1])

    def likelihood(self, z: np.ndarray, p: np.ndarray) -> float:
        v = len(z)
        total = 0.0
        for e in itertools.product((0, 1), repeat=v):
            joint = 1.0
            for q in range(v):
                joint *= p[q] if e[q] else 1 - p[q]
                zp = z[self.t.parent[q]] if self.t.parent[q] >= 0 else 0
                joint *= self._p_z(q, int(z[q]), e[q], int(zp))
            total += joint
        return total

    def prior(self) -> tuple[np.ndarray, float]:
        c, n = self.cfg, len(self.places)
        if n == 0:
            return np.zeros(0), 1.0
        mix = np.full(n, 1.0 / n)
        if self.prev is not None and c.motion_model == "frontier" and c.motion_weight > 0:
            # Positions 0..n, n = the new place, reached from the newest place.
            prev = np.zeros(n)
            prev[: min(n, len(self.prev))] = self.prev[:n]
            prev /= prev.sum()
            full = np.zeros(n + 1)
            for i in range(n):
                nb = [j for j in range(i - c.motion_spread, i + c.motion_spread + 1)
                      if 0 <= j <= n]
                for j in nb:
                    full[j] += c.motion_weight * prev[i] / len(nb)
            full[:n] += (1 - c.motion_weight) * (1 - c.p_new_place) / n
            full[n] += (1 - c.motion_weight) * c.p_new_place
            for i in range(n):
                if self.created[i] >= self.k - c.ignore_recent:
                    full[i] = 0.0
            full /= full.sum()
            return full[:n], float(full[n])
        if self.prev is not None:
            spread = np.zeros(n)
            for i in range(n):
                nb = [j for j in range(i - c.motion_spread, i + c.motion_spread + 1) if 0 <= j < n]
                for j in nb:
                    spread[j] += self.prev[i] / len(nb)
            mix = c.motion_weight * spread + (1 - c.motion_weight) * mix
        for i in range(n):
            if self.created[i] >= self.k - c.ignore_recent:
                mix[i] = 0.0
        if mix.sum() == 0:
            return np.zeros(n), 1.0
        return (1 - c.p_new_place) * mix / mix.sum(), c.p_new_place

    def posterior(self, words: np.ndarray) -> tuple[np.ndarray, float]:
        z = self._z(words)
        kappa = self.cfg.likelihood_exponent
        lik = np.array([self.likelihood(z, p) ** kappa for p in self.places])
        if self.cfg.new_place == "mean_field":
            lik_new = self.likelihood(z, self.prior_e) ** kappa
        else:
            lik_new = np.mean([self.likelihood(z, p) ** kappa for p in self.samples])
        ratio = np.log(lik) - np.log(lik_new)
        self.ratio = ratio
        if self.cfg.sequence_length > 1:
            # Mean log-ratio along the route in observation time: query k-d at the place of
            # observation created[j]-d, terms without such a place (or unknown then) left out.
            mean = ratio.copy()
            for j in range(len(ratio)):
                terms = [ratio[j]]
                for d in range(1, self.cfg.sequence_length):
                    t, q = self.created[j] - d, self.k - d
                    if t < 0 or q < 0:
                        continue
                    place = self.obs_place[t]
                    if 0 <= place < len(self.history[q]):
                        terms.append(self.history[q][place])
                mean[j] = np.mean(terms)
            lik = lik_new * np.exp(mean)
        pr, pn = self.prior()
        joint = np.r_[pr * lik, pn * lik_new]
        joint /= joint.sum()
        return joint[:-1], float(joint[-1])

    def observe(self, words: np.ndarray) -> int:
        post, new = self.posterior(words)
        self.history.append(self.ratio)
        z = self._z(words)
        s = self.cfg.motion_spread if self.cfg.decision == "neighbourhood" else 0
        j = int(np.argmax(post)) if post.size else -1
        if post.size and post[max(j - s, 0) : j + s + 1].sum() >= self.cfg.match_threshold:
            if self.cfg.update_on_match:
                self.places[j] = self._update(self.places[j], z)
            self.prev = post / post.sum()
            self.obs_place.append(j)
        else:
            j = -1
            self.places.append(self._update(self.prior_e.copy(), z))
            self.created.append(self.k)
            self.prev = np.r_[post, new]
            self.obs_place.append(len(self.places) - 1)
        self.k += 1
        return j


def _stream(rng: np.random.Generator, v: int, n: int, protos: int, size: int) -> list[np.ndarray]:
    base = [rng.choice(v, size, replace=False) for _ in range(protos)]
    out = []
    for _ in range(n):
        b = base[int(rng.integers(protos))]
        keep = b[rng.random(b.size) < 0.8]
        out.append(np.unique(np.r_[keep, rng.choice(v, 1)]))
    return out


@pytest.mark.parametrize(
    ("inference", "kappa", "update", "new_place", "extra"),
    [("dense", 1.0, True, "sampled", {}), ("inverted", 1.0, True, "sampled", {}),
     ("dense", 0.4, False, "sampled", {}), ("inverted", 0.4, False, "sampled", {}),
     ("dense", 1.0, True, "mean_field", {}), ("inverted", 0.4, False, "mean_field", {}),
     ("inverted", 0.4, False, "sampled", {"motion_model": "clipped", "decision": "place"}),
     ("dense", 0.4, True, "sampled", {"sequence_length": 3}),
     ("inverted", 1.0, False, "sampled", {"sequence_length": 4, "motion_spread": 2})],
)
def test_posterior_equals_brute_force(
    inference: str, kappa: float, update: bool, new_place: str, extra: dict
) -> None:
    rng = np.random.default_rng(3)
    tree = _tiny_tree(rng, 5)
    samples = [rng.choice(5, int(rng.integers(0, 4)), replace=False) for _ in range(6)]
    cfg = FabMapConfig(
        p_detect=0.6, p_false=0.05, p_new_place=0.3, motion_weight=0.6, n_samples=6,
        match_threshold=0.5, ignore_recent=1, inference=inference,
        likelihood_exponent=kappa, update_on_match=update, new_place=new_place, **extra,
    )
    fm = FabMap(tree, samples, cfg, np.random.default_rng(0))
    bf = BruteForce(tree, samples, cfg)
    decisions = []
    for words in _stream(rng, 5, 14, 3, 3):
        post = fm.posterior(words)
        ref_places, ref_new = bf.posterior(words)
        np.testing.assert_allclose(post.places, ref_places, rtol=0, atol=1e-9)
        assert abs(post.new - ref_new) < 1e-9
        m = fm.observe(words)
        assert m.match == bf.observe(words)
        decisions.append(m.match)
    assert any(d >= 0 for d in decisions) and any(d < 0 for d in decisions)


def test_model_tables_are_conditional_distributions() -> None:
    rng = np.random.default_rng(0)
    tree = _tiny_tree(rng, 6)
    m = FabMapModel.build(tree, 0.39, 0.005)
    # p(z=0 | e, zp) + p(z=1 | e, zp) = 1 for every word, e and parent state.
    for coef in (m.coef_e1, m.coef_e0):
        np.testing.assert_allclose(coef[:, [0, 1]] + coef[:, [2, 3]], 1.0, atol=1e-12)
    assert m.coef_e1[tree.root, 2] == pytest.approx(0.39)


def _occurrences(rng: np.random.Generator, n: int, v: int) -> np.ndarray:
    """Images whose odd words tend to co-occur with the even word before them."""
    occ = rng.random((n, v)) < 0.06
    occ[:, 1::2] |= occ[:, 0::2] & (rng.random((n, v // 2)) < 0.7)
    return occ


def _learned_tree(rng: np.random.Generator, v: int) -> tuple[ChowLiuTree, list[np.ndarray]]:
    occ = _occurrences(rng, 60, v)
    return learn_chow_liu(occ), [np.flatnonzero(r) for r in occ]


@pytest.mark.parametrize(
    "kw",
    [
        {"update_on_match": True},
        {"ignore_recent": 2, "motion_weight": 0.9, "motion_spread": 2, "update_on_match": True},
        {"p_new_place": 0.5},
        {"likelihood_exponent": 0.5, "update_on_match": True},
    ],
)
def test_dense_and_inverted_agree(kw: dict) -> None:
    rng = np.random.default_rng(11)
    v = 120
    tree, samples = _learned_tree(rng, v)
    stream = _stream(rng, v, 50, 12, 15)
    maps = [
        FabMap(tree, samples,
               FabMapConfig(n_samples=30, inference=inf, **{"likelihood_exponent": 1.0, **kw}),
               np.random.default_rng(5))
        for inf in ("dense", "inverted")
    ]
    matched = 0
    for words in stream:
        a, b = (m.posterior(words) for m in maps)
        np.testing.assert_allclose(a.places, b.places, atol=1e-9)
        np.testing.assert_allclose(a.log_likelihood, b.log_likelihood, rtol=1e-9, atol=1e-8)
        assert abs(a.new - b.new) < 1e-9
        ma, mb = (m.observe(words) for m in maps)
        assert (ma.match, ma.place) == (mb.match, mb.place)
        matched += ma.match >= 0
    assert matched > 10
    assert maps[0].n_places == maps[1].n_places < 50


def test_hybrid_term_dense_and_inverted_agree() -> None:
    rng = np.random.default_rng(2)
    v = 80
    tree, samples = _learned_tree(rng, v)
    sample_gist = rng.random((len(samples), 16))
    stream = _stream(rng, v, 25, 6, 12)
    gists = rng.random((len(stream), 16))
    maps = [
        FabMap(tree, samples, FabMapConfig(n_samples=20, inference=inf, hybrid=True),
               np.random.default_rng(1), sample_gist)
        for inf in ("dense", "inverted")
    ]
    plain = FabMap(tree, samples, FabMapConfig(n_samples=20), np.random.default_rng(1))
    differs = False
    for words, g in zip(stream, gists, strict=True):
        a, b = (m.posterior(words, g) for m in maps)
        np.testing.assert_allclose(a.places, b.places, atol=1e-9)
        c = plain.posterior(words)
        if c.places.size == a.places.size and c.places.size:
            differs |= bool(np.abs(c.places - a.places).max() > 1e-6)
        for m in maps:
            m.observe(words, g)
        plain.observe(words)
    assert differs
    with pytest.raises(ConfigError, match="GIST"):
        maps[0].posterior(stream[0])


def test_revisits_are_matched_and_new_places_are_new() -> None:
    rng = np.random.default_rng(4)
    v = 400
    tree, samples = _learned_tree(rng, v)
    # Places drawn from the same distribution as the training images (as FAB-MAP assumes).
    protos = [np.flatnonzero(r) for r in _occurrences(rng, 10, v)]
    # Independent protos, not a route: the motion prior of the published model ("clipped",
    # new place always at p_new_place); the frontier model would give the places next to
    # the newest one a route's prior, and proto 9 resembles proto 7.
    fm = FabMap(tree, samples, FabMapConfig(n_samples=50, likelihood_exponent=1.0,
                                            motion_model="clipped"), np.random.default_rng(0))
    first = [fm.observe(p[rng.random(p.size) < 0.8]) for p in protos]
    assert all(m.match == -1 for m in first)
    again = [fm.observe(p[rng.random(p.size) < 0.8]) for p in protos]
    assert [m.match for m in again] == list(range(10))
    assert min(m.probability for m in again) > 0.9


def test_tempering_rescales_log_likelihoods_only() -> None:
    rng = np.random.default_rng(8)
    v = 200
    tree, samples = _learned_tree(rng, v)
    protos = [np.flatnonzero(r) for r in _occurrences(rng, 12, v)]
    maps = {
        k: FabMap(tree, samples, FabMapConfig(n_samples=40, likelihood_exponent=k,
                                              motion_weight=0.0), np.random.default_rng(0))
        for k in (1.0, 0.2)
    }
    for m in maps.values():
        m.add_places(protos)
    query = protos[3][rng.random(protos[3].size) < 0.8]
    plain, tempered = maps[1.0].posterior(query), maps[0.2].posterior(query)
    np.testing.assert_allclose(tempered.log_likelihood, 0.2 * plain.log_likelihood, rtol=1e-12)
    assert np.argmax(tempered.places) == np.argmax(plain.places) == 3
    # Same uniform prior, tempered evidence: p(L) / p(L') = (lik / lik')^0.2.
    log_ratio = np.log(tempered.places[3]) - np.log(tempered.places[0])
    assert log_ratio == pytest.approx(
        0.2 * (plain.log_likelihood[3] - plain.log_likelihood[0]), rel=1e-9
    )
    # Graded rather than saturated: the untempered posterior is (numerically) certain.
    assert plain.places[3] > 1 - 1e-6 and 0.1 < tempered.places[3] < 0.9


def test_bad_words_and_config() -> None:
    rng = np.random.default_rng(0)
    tree = _tiny_tree(rng, 5)
    fm = FabMap(tree, [np.array([0])], FabMapConfig(), rng)
    with pytest.raises(VocabularyError, match=r"\[0, 5\)"):
        fm.observe(np.array([7]))
    with pytest.raises(ConfigError, match="p_false < p_detect"):
        FabMapConfig(p_detect=0.1, p_false=0.2)
    with pytest.raises(ConfigError, match="inference"):
        FabMapConfig(inference="fast")
    with pytest.raises(ConfigError, match="p_new_place"):
        FabMapConfig(p_new_place=1.0)
    with pytest.raises(ConfigError, match="likelihood_exponent"):
        FabMapConfig(likelihood_exponent=0.0)
    with pytest.raises(ConfigError, match="new_place: expected one of"):
        FabMapConfig(new_place="mean-field")
    with pytest.raises(ConfigError, match="needs new_place='sampled'"):
        FabMapConfig(hybrid=True, new_place="mean_field")
    with pytest.raises(ConfigError, match="training sample"):
        FabMap(tree, [], FabMapConfig(), rng)


def test_founding_observations_name_places_by_their_first_image() -> None:
    # 0 and 1 found places 0 and 1; 2 matches place 1; 3 founds place 2 with place 0 as the
    # best candidate.
    matches = [
        PlaceMatch(0, -1, 1.0, 0, -1, 0.0, 1.0),
        PlaceMatch(1, -1, 0.8, 1, 0, 0.2, 0.8),
        PlaceMatch(2, 1, 0.95, 1, 1, 0.95, 0.05),
        PlaceMatch(3, -1, 0.6, 2, 0, 0.3, 0.6),
    ]
    match, cand = founding_observations(matches)
    np.testing.assert_array_equal(match, [-1, -1, 1, -1])
    np.testing.assert_array_equal(cand, [-1, 0, 1, 0])


def test_observation_without_words_founds_no_place() -> None:
    """A frame the detector found nothing in (blur) is no evidence: a dropped observation
    whose posterior is the previous one carried forward (no motion step), it founds no place
    (place -1), and the route goes on from the place before it."""
    tree = ChowLiuTree(np.arange(-1, 5, dtype=np.int32), np.full(6, 0.2), np.full((6, 2), 0.2),
                       0.1, 10)
    cfg = FabMapConfig(p_detect=0.8, p_false=0.01, p_new_place=0.5, motion_weight=0.6,
                       motion_spread=1, n_samples=3, match_threshold=0.7,
                       likelihood_exponent=1.0)
    samples = [np.array([0, 2, 4]), np.array([1, 3, 5]), np.array([0, 3])]
    fm = FabMap(tree, samples, cfg, np.random.default_rng(0))
    for w in (np.array([0, 1]), np.array([2, 3])):
        fm.observe(w)
    before = fm.last_posterior
    assert before is not None
    prior_next = fm._log_prior()
    m = fm.observe(np.zeros(0, dtype=np.int32))
    assert (m.match, m.place, m.founded) == (-1, -1, False)
    assert fm.n_places == 2
    assert fm.last_posterior is not None
    # The second observation founded place 1: it holds none of the carried belief.
    np.testing.assert_allclose(fm.last_posterior.places, np.r_[before.places, 0.0], rtol=1e-15)
    assert fm.last_posterior.new == before.new
    # The motion prior of the next query is the one the blank frame found: no step was made.
    for a, b in zip(fm._log_prior(), prior_next, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-15)
    assert fm.observe(np.array([4, 5])).place == 2


def test_observation_without_words_keeps_the_previous_match() -> None:
    """Blank frames inside a revisit are matched where the frame before them was, at its
    posterior (issue 10: a motion step without evidence blended the belief with the
    stationary share and could never reach the threshold); the map is not updated."""
    tree = ChowLiuTree(np.arange(-1, 5, dtype=np.int32), np.full(6, 0.2), np.full((6, 2), 0.2),
                       0.1, 10)
    cfg = FabMapConfig(p_detect=0.8, p_false=0.01, p_new_place=0.5, motion_weight=0.6,
                       motion_spread=0, n_samples=3, match_threshold=0.7,
                       likelihood_exponent=1.0, update_on_match=True)
    samples = [np.array([0, 2, 4]), np.array([1, 3, 5]), np.array([0, 3])]
    fm = FabMap(tree, samples, cfg, np.random.default_rng(0))
    for w in (np.array([0, 1]), np.array([2, 3]), np.array([4, 5])):
        assert fm.observe(w).founded
    revisit = fm.observe(np.array([0, 1]))
    assert revisit.match == 0 and revisit.probability >= 0.7
    ll = fm.log_likelihood(np.array([0, 1]))
    for k in (4, 5):
        m = fm.observe(np.zeros(0, dtype=np.int64))
        assert (m.query, m.match, m.place) == (k, 0, 0)
        assert m.probability == revisit.probability and m.p_new == revisit.p_new
    # No observation was absorbed into place 0 (update_on_match applies to words only).
    np.testing.assert_array_equal(fm.log_likelihood(np.array([0, 1])), ll)
    assert fm.n_places == 3
