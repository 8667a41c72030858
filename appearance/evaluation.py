"""Precision-recall of place-recognition decisions against ground truth.

Ground truth is a square boolean matrix over the observations (truth[i, j]: i and j show the
same place), read from a CSV of index pairs `i,j` or a 0/1 .npy matrix. The convention:

- a query i is a positive (counts for recall) when it truly revisits an earlier observation,
  i.e. truth[i, j] for some j < i;
- a predicted match (i, j, p) is correct when truth[i, j];
- sweeping a threshold t over the predicted probabilities, the predictions with p >= t give
  precision = correct / predicted and recall = correct / positives.
"""

from __future__ import annotations

import os
import tokenize
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fabslam.core.errors import DatasetError, EvaluationError, at
from fabslam.core.textio import data_lines


@dataclass(frozen=True, eq=False)
class PrecisionRecall:
    """A precision-recall curve and its summaries.

    Attributes:
        thresholds: (K,) probability thresholds, decreasing.
        precision: (K,) precision of the predictions with p >= threshold.
        recall: (K,) recall of the same.
        recall_at_100: the highest recall reached at 100 % precision (0 if none).
        threshold_at_100: the threshold giving it (None when no prediction is correct first).
        average_precision: non-interpolated AP (mean precision at each correct prediction,
            divided by the number of positives).
        n_positives: queries that truly revisit an earlier observation.
        n_predictions: predicted matches (j >= 0).
    """

    thresholds: np.ndarray
    precision: np.ndarray
    recall: np.ndarray
    recall_at_100: float
    threshold_at_100: float | None
    average_precision: float
    n_positives: int
    n_predictions: int

    def summary(self) -> dict[str, object]:
        """JSON-ready summary (no curves)."""
        return {
            "recall_at_100_precision": self.recall_at_100,
            "threshold_at_100_precision": self.threshold_at_100,
            "average_precision": self.average_precision,
            "positives": self.n_positives,
            "predictions": self.n_predictions,
        }


def truth_from_pairs(pairs: np.ndarray, n: int) -> np.ndarray:
    """A symmetric (n, n) bool truth matrix from (P, 2) index pairs.

    Raises:
        EvaluationError: an index outside [0, n).
    """
    p = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    if p.size and (p.min() < 0 or p.max() >= n):
        raise EvaluationError(
            f"truth pairs: indices must lie in [0, {n}), found {p.min()}..{p.max()}"
        )
    t = np.zeros((n, n), dtype=bool)
    t[p[:, 0], p[:, 1]] = True
    t[p[:, 1], p[:, 0]] = True
    return t


def load_truth(path: str | os.PathLike[str], n: int) -> np.ndarray:
    """Read ground truth for n observations: CSV of `i,j` pairs or a square 0/1 .npy matrix.

    CSV: one pair per line, comma or whitespace separated; blank lines, lines starting with
    '#' and a header line that is not numeric are skipped. A matrix is symmetrised.

    Returns:
        (n, n) bool.

    Raises:
        DatasetError: naming the file (and line), when it is missing, malformed, of the wrong
            shape, or refers to indices outside [0, n).
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: truth file not found")
    if path.suffix.lower() == ".npy":
        try:
            m = np.load(path, allow_pickle=False)
            if not isinstance(m, np.ndarray):
                raise ValueError(f"holds {type(m).__name__}, not one array")
        except (OSError, ValueError, EOFError, SyntaxError, tokenize.TokenError) as exc:
            # (SyntaxError, TokenError: a damaged .npy header, which numpy parses as Python.)
            raise DatasetError(f"{path}: cannot read .npy truth matrix ({exc})") from exc
        if m.shape != (n, n):
            raise DatasetError(
                f"{path}: truth matrix must be ({n}, {n}) for {n} images, found {m.shape}"
            )
        if m.dtype != bool and (m.dtype.kind not in "iuf" or not np.all(np.isin(m, (0, 1)))):
            raise DatasetError(f"{path}: truth matrix must hold only 0 and 1")
        m = m.astype(bool)
        return m | m.T
    pairs = []
    for k, s in data_lines(path, DatasetError):
        fields = s.replace(",", " ").split()
        try:
            i, j = (int(f) for f in fields)
        except ValueError:
            if k == 1 and not any(f.lstrip("-").isdigit() for f in fields):
                continue  # header
            raise DatasetError(
                f"{at(path, k)}expected two integer indices 'i,j', found {s!r}"
            ) from None
        if not (0 <= i < n and 0 <= j < n):
            raise DatasetError(f"{at(path, k)}index out of range [0, {n}): {s!r}")
        pairs.append((i, j))
    if not pairs:
        # A zero-byte file used to be read as "0 positives", and every recall as 0.
        raise DatasetError(f"{path}: no 'i,j' pairs (the file is empty or holds only comments "
                           "and a header); a truth file lists at least one revisit")
    return truth_from_pairs(np.array(pairs, dtype=np.int64).reshape(-1, 2), n)


def precision_recall(
    matches: Sequence[tuple[int, int, float]] | np.ndarray, truth: np.ndarray
) -> PrecisionRecall:
    """Precision-recall of predicted matches.

    Args:
        matches: (i, j, p) per query: query i's best match j (-1 for none) with probability p.
        truth: (n, n) bool ground truth.

    Returns:
        The curve and its summaries.

    Raises:
        EvaluationError: truth not square, or indices outside it.
    """
    t = np.asarray(truth, dtype=bool)
    if t.ndim != 2 or t.shape[0] != t.shape[1]:
        raise EvaluationError(f"truth must be a square matrix, found shape {t.shape}")
    n = t.shape[0]
    earlier = np.tril(t, k=-1)
    n_pos = int(earlier.any(axis=1).sum())
    m = np.asarray(matches, dtype=np.float64).reshape(-1, 3)
    m = m[m[:, 1] >= 0]
    qi, qj = m[:, 0].astype(np.int64), m[:, 1].astype(np.int64)
    if m.size and (qi.min() < 0 or qi.max() >= n or qj.max() >= n):
        raise EvaluationError(f"match indices must lie in [0, {n})")
    correct = t[qi, qj]
    order = np.argsort(-m[:, 2], kind="stable")
    p_sorted, c_sorted = m[order, 2], correct[order]
    tp = np.cumsum(c_sorted)
    fp = np.cumsum(~c_sorted)
    # One curve point per distinct threshold: the last index of each run of equal p.
    last = np.r_[np.flatnonzero(np.diff(p_sorted) != 0), p_sorted.size - 1] if p_sorted.size \
        else np.zeros(0, dtype=np.int64)
    thr = p_sorted[last]
    prec = tp[last] / (tp[last] + fp[last])
    rec = tp[last] / n_pos if n_pos else np.zeros(last.size)
    clean = fp[last] == 0
    if clean.any():
        k = int(np.flatnonzero(clean)[-1])
        t100: float | None
        r100, t100 = float(rec[k]), float(thr[k])
        if tp[last][k] == 0:
            r100, t100 = 0.0, None
    else:
        r100, t100 = 0.0, None
    ap = float(np.sum((tp / np.arange(1, tp.size + 1))[c_sorted]) / n_pos) if n_pos else 0.0
    return PrecisionRecall(thr, prec, rec, r100, t100, ap, n_pos, int(m.shape[0]))
