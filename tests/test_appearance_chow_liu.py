"""Chow-Liu tree: mutual information, the spanning tree, the tables."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from appearance.chow_liu import (
    ChowLiuTree,
    learn_chow_liu,
    maximum_spanning_tree,
    mutual_information,
)
from fabslam.core.errors import VocabularyError


def _mi_reference(occ: np.ndarray, a: float) -> np.ndarray:
    n, v = occ.shape
    out = np.zeros((v, v))
    for i in range(v):
        for j in range(v):
            if i == j:
                continue
            p = np.zeros((2, 2))
            for s in (0, 1):
                for t in (0, 1):
                    p[s, t] = (np.sum((occ[:, i] == s) & (occ[:, j] == t)) + a) / (n + 4 * a)
            pi, pj = p.sum(1), p.sum(0)
            out[i, j] = sum(p[s, t] * np.log(p[s, t] / (pi[s] * pj[t]))
                            for s in (0, 1) for t in (0, 1))
    return out


def test_mutual_information_matches_definition() -> None:
    rng = np.random.default_rng(0)
    occ = rng.random((40, 7)) < 0.3
    occ[:, 1] = occ[:, 0] ^ (rng.random(40) < 0.1)
    mi = mutual_information(sp.csr_matrix(occ), smoothing=0.5)
    np.testing.assert_allclose(mi, _mi_reference(occ, 0.5), atol=1e-6)
    assert np.allclose(mi, mi.T) and mi.min() >= -1e-7
    assert np.unravel_index(np.argmax(mi), mi.shape) in ((0, 1), (1, 0))


def _chain_data(rng: np.random.Generator, n: int, v: int) -> np.ndarray:
    """A Markov chain z0 -> z1 -> ... : each word copies its predecessor with prob 0.9."""
    z = np.zeros((n, v), dtype=bool)
    z[:, 0] = rng.random(n) < 0.5
    for q in range(1, v):
        flip = rng.random(n) < 0.1
        z[:, q] = z[:, q - 1] ^ flip
    return z


def test_tree_recovers_a_chain() -> None:
    rng = np.random.default_rng(1)
    occ = _chain_data(rng, 3000, 8)
    tree = learn_chow_liu(occ)
    edges = {tuple(sorted((q, int(p)))) for q, p in enumerate(tree.parent) if p >= 0}
    assert edges == {(q, q + 1) for q in range(7)}
    # p(z_q = 1 | parent = 1) ~ 0.9 and p(z_q = 1 | parent = 0) ~ 0.1 along the chain.
    child = np.flatnonzero(tree.parent >= 0)
    assert np.all(np.abs(tree.p_given_parent[child, 1] - 0.9) < 0.03)
    assert np.all(np.abs(tree.p_given_parent[child, 0] - 0.1) < 0.03)
    assert tree.root == int(np.argmax(occ.sum(0)))
    indptr, children = tree.children()
    assert indptr[-1] == 7 and set(children.tolist()) == set(child.tolist())


def test_tables_are_smoothed_counts() -> None:
    rng = np.random.default_rng(2)
    occ = rng.random((25, 5)) < 0.4
    a = 0.1
    tree = learn_chow_liu(occ, smoothing=a)
    n = occ.shape[0]
    np.testing.assert_allclose(tree.p_word, (occ.sum(0) + 2 * a) / (n + 4 * a))
    for q in np.flatnonzero(tree.parent >= 0):
        p = tree.parent[q]
        n11 = np.sum(occ[:, q] & occ[:, p])
        n01 = np.sum(~occ[:, q] & occ[:, p])
        assert tree.p_given_parent[q, 1] == pytest.approx((n11 + a) / (n11 + n01 + 2 * a))


def test_spanning_tree_is_maximum() -> None:
    rng = np.random.default_rng(3)
    w = rng.random((9, 9))
    w = w + w.T
    parent = maximum_spanning_tree(w, root=4)
    total = sum(w[q, p] for q, p in enumerate(parent) if p >= 0)
    from scipy.sparse.csgraph import minimum_spanning_tree

    ref = -minimum_spanning_tree(sp.csr_matrix(-w)).toarray().sum()
    assert total == pytest.approx(ref)
    assert parent[4] == -1


def test_invalid_trees_are_rejected() -> None:
    ok = np.full(3, 0.3), np.full((3, 2), 0.3)
    with pytest.raises(VocabularyError, match="cycle"):
        ChowLiuTree(np.array([-1, 2, 1], np.int32), *ok, 0.1, 5)
    with pytest.raises(VocabularyError, match="exactly one root"):
        ChowLiuTree(np.array([-1, -1, 0], np.int32), *ok, 0.1, 5)
    with pytest.raises(VocabularyError, match=r"inside \(0, 1\)"):
        ChowLiuTree(np.array([-1, 0, 0], np.int32), np.array([0.0, 0.3, 0.3]), ok[1], 0.1, 5)
    with pytest.raises(VocabularyError, match="at least 2"):
        learn_chow_liu(np.ones((1, 3), bool))
