"""Precision-recall of place matches; ground-truth files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from appearance.evaluation import load_truth, precision_recall, truth_from_pairs
from fabslam.core.errors import DatasetError, EvaluationError


def test_precision_recall_by_hand() -> None:
    truth = truth_from_pairs(np.array([[3, 0], [4, 1], [5, 2]]), 6)
    # Queries 3, 4, 5 revisit; query 1 predicts a wrong match with p 0.8.
    matches = [(0, -1, 0.0), (1, 0, 0.8), (2, -1, 0.0), (3, 0, 0.95), (4, 1, 0.7), (5, 0, 0.6)]
    pr = precision_recall(matches, truth)
    assert pr.n_positives == 3 and pr.n_predictions == 4
    np.testing.assert_allclose(pr.thresholds, [0.95, 0.8, 0.7, 0.6])
    np.testing.assert_allclose(pr.precision, [1.0, 0.5, 2 / 3, 0.5])
    np.testing.assert_allclose(pr.recall, [1 / 3, 1 / 3, 2 / 3, 2 / 3])
    assert pr.recall_at_100 == pytest.approx(1 / 3)
    assert pr.threshold_at_100 == 0.95
    assert pr.average_precision == pytest.approx((1.0 + 2 / 3) / 3)


def test_no_correct_prediction_gives_zero_recall() -> None:
    truth = truth_from_pairs(np.array([[2, 0]]), 3)
    pr = precision_recall([(1, 0, 0.9), (2, 1, 0.5)], truth)
    assert pr.recall_at_100 == 0.0 and pr.threshold_at_100 is None
    assert pr.average_precision == 0.0
    with pytest.raises(EvaluationError, match="square"):
        precision_recall([], np.zeros((2, 3), bool))


def test_load_truth_csv_and_npy(tmp_path: Path) -> None:
    csv = tmp_path / "t.csv"
    csv.write_text("i,j\n# comment\n0, 9\n4 5\n\n")
    t = load_truth(csv, 10)
    assert t[9, 0] and t[0, 9] and t[5, 4] and t.sum() == 4
    m = np.zeros((10, 10), dtype=np.uint8)
    m[9, 0] = m[5, 4] = 1
    np.save(tmp_path / "t.npy", m)
    assert np.array_equal(load_truth(tmp_path / "t.npy", 10), t)


def test_bad_truth_files(tmp_path: Path) -> None:
    np.save(tmp_path / "rect.npy", np.zeros((10, 9)))
    with pytest.raises(DatasetError, match=r"rect.npy: truth matrix must be \(10, 10\)"):
        load_truth(tmp_path / "rect.npy", 10)
    np.save(tmp_path / "vals.npy", np.full((3, 3), 2))
    with pytest.raises(DatasetError, match="vals.npy: truth matrix must hold only 0 and 1"):
        load_truth(tmp_path / "vals.npy", 3)
    (tmp_path / "bad.csv").write_text("0,1\n2,x\n")
    with pytest.raises(DatasetError, match="bad.csv:2: expected two integer"):
        load_truth(tmp_path / "bad.csv", 3)
    (tmp_path / "range.csv").write_text("0,1\n0,7\n")
    with pytest.raises(DatasetError, match="range.csv:2: index out of range"):
        load_truth(tmp_path / "range.csv", 3)
    (tmp_path / "broken.npy").write_bytes(b"garbage")
    with pytest.raises(DatasetError, match="broken.npy: cannot read"):
        load_truth(tmp_path / "broken.npy", 3)
    with pytest.raises(DatasetError, match="not found"):
        load_truth(tmp_path / "none.csv", 3)
