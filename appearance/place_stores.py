"""Place stores of FAB-MAP: the places' appearance models and their log-likelihoods.

Two stores compute the same numbers (see `appearance.fabmap`):

- `DenseStore` (FAB-MAP 1.0): a (places x V) matrix of p(e_q | L), every term evaluated;
- `InvertedStore` (FAB-MAP 2.0 form): a per-place default part that depends on the place
  only through its observation count, precomputed when the place changes, plus corrections
  for the query's active words, read from an inverted index of the words each place has seen.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.special import expit

from appearance.fabmap_model import FabMapModel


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
        ends = np.r_[starts[1:], ws.size] if ws.size else np.zeros(0, int)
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
        # Summed per place by bincount: reduceat mishandles places that saw no word (an
        # image without features), whose constant is 0.
        const = np.bincount(np.repeat(np.arange(k), lens), weights=t, minlength=k)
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
