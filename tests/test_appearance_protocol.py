"""The loop-closure protocol and the DBoW-style baseline ranker."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from appearance.bow_baseline import (
    BowConfig,
    bow_scores,
    idf_weights,
    l1_scores,
    sequence_filter,
    tfidf_vectors,
)
from appearance.evaluation import best_earlier, check_exclude, evaluate_closures, truth_from_pairs
from fabslam.core.errors import ConfigError, EvaluationError, VocabularyError


def test_best_earlier_respects_the_exclusion_window() -> None:
    s = np.array([[0, 0, 0, 0, 0],
                  [5, 0, 0, 0, 0],
                  [1, 9, 0, 0, 0],
                  [2, 3, 8, 0, 0],
                  [7, 1, 4, 6, 0]], dtype=float)
    best, score = best_earlier(s, 1)
    # Query 2 may only use 0 (1 is within the window), query 3 uses 0..1, query 4 0..2.
    np.testing.assert_array_equal(best, [-1, -1, 0, 1, 0])
    np.testing.assert_allclose(score, [0, 0, 1, 3, 7])
    best0, _ = best_earlier(s, 0)
    np.testing.assert_array_equal(best0, [-1, 0, 1, 2, 0])


def test_evaluate_closures_by_hand() -> None:
    # Queries 4 and 5 revisit 0 and 1; 3 revisits 2, inside a window of 1.
    truth = truth_from_pairs(np.array([[4, 0], [5, 1], [3, 2]]), 6)
    best = np.array([-1, -1, 0, 2, 0, 2])
    score = np.array([0.0, 0.0, 0.95, 0.99, 0.9, 0.5])
    r = evaluate_closures(best, score, truth, exclude=1, threshold=0.8)
    assert r.swept.n_positives == 2  # 3 -> 2 is excluded
    # 3 -> 2 lies inside the window: wrong whatever the truth says.
    np.testing.assert_array_equal(r.correct, [False, False, False, False, True, False])
    assert r.accepted == 3 and r.accepted_correct == 1
    assert r.recall_at_threshold == 0.5 and r.precision_at_threshold == pytest.approx(1 / 3)
    # Swept: 0.99 (wrong) comes first, so no recall at full precision.
    assert r.swept.recall_at_100 == 0.0
    s = r.summary()
    assert s["positives"] == 2 and s["best_earlier_correct"] == 1
    clean = evaluate_closures(np.array([-1, -1, -1, -1, 0, 1]), np.r_[0, 0, 0, 0, 0.7, 0.6],
                              truth, 1, 0.9)
    assert clean.swept.recall_at_100 == 1.0 and clean.swept.average_precision == 1.0
    assert clean.accepted == 0 and clean.precision_at_threshold is None


def test_protocol_bad_input() -> None:
    truth = np.zeros((4, 4), bool)
    with pytest.raises(EvaluationError, match="exclusion window of 3"):
        evaluate_closures(np.full(4, -1), np.zeros(4), truth, 3)
    with pytest.raises(EvaluationError, match="3 queries"):
        evaluate_closures(np.full(3, -1), np.zeros(3), truth, 0)
    with pytest.raises(EvaluationError, match="square"):
        best_earlier(np.zeros((3, 4)), 0)
    with pytest.raises(EvaluationError, match=">= 0"):
        check_exclude(-1, 5)
    check_exclude(3, 5)


def test_l1_score_is_dbow_formula() -> None:
    rng = np.random.default_rng(0)
    v = 50
    ids = [rng.integers(0, v, int(rng.integers(5, 40))) for _ in range(6)] + [np.zeros(0, int)]
    idf = rng.uniform(0.1, 3.0, v)
    x = tfidf_vectors(ids, idf)
    dense = x.toarray()
    np.testing.assert_allclose(dense[:-1].sum(axis=1), 1.0)
    s = l1_scores(x)
    ref = 1 - 0.5 * np.abs(dense[:, None] - dense[None]).sum(axis=2)
    np.testing.assert_allclose(s[:-1, :-1], ref[:-1, :-1], atol=1e-12)
    # An image without descriptors scores 0 against everything (not 0.5).
    assert np.all(s[-1] == 0) and np.all(s[:, -1] == 0)
    np.testing.assert_allclose(np.diag(s)[:-1], 1.0)


def test_idf_and_sequence_filter() -> None:
    occ = sp.csr_matrix(np.array([[1, 1, 0], [1, 0, 0], [1, 0, 0], [1, 1, 0]]))
    np.testing.assert_allclose(idf_weights(occ), [0.0, np.log(2), np.log(4)])
    with pytest.raises(VocabularyError):
        idf_weights(sp.csr_matrix((0, 3)))
    s = np.arange(16, dtype=float).reshape(4, 4)
    f = sequence_filter(s, 2)
    assert f[0, 0] == 0 and f[0, 3] == 3  # first row: one term
    assert f[2, 1] == pytest.approx((s[2, 1] + s[1, 0]) / 2)
    np.testing.assert_allclose(sequence_filter(s, 1), s)
    with pytest.raises(ConfigError):
        BowConfig(sequence_length=0)


def test_bow_ranks_a_revisit_first() -> None:
    rng = np.random.default_rng(3)
    v = 300
    places = [rng.choice(v, 60, replace=False) for _ in range(5)]
    seq = places + [np.r_[p[rng.random(60) < 0.7], rng.choice(v, 10)] for p in places[:3]]
    idf = np.ones(v)
    s = bow_scores(seq, idf)
    best, _ = best_earlier(s, 2)
    np.testing.assert_array_equal(best[5:], [0, 1, 2])
    f = bow_scores(seq, idf, BowConfig(sequence_length=2))
    assert f.shape == (8, 8)
