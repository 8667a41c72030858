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


# ---------------------------------------------------------------------------------------------
# The loop-closure protocol


@dataclass(frozen=True, eq=False)
class ClosureReport:
    """Loop-closure decisions of one method on one sequence, against ground truth.

    The protocol: every query i proposes its best earlier observation j < i - exclude (the
    `exclude` most recent observations are never candidates, so a camera standing still
    does not "close loops"); the proposal is correct when truth[i, j]. A query is a positive
    when truth[i, j] holds for some j < i - exclude.

    Attributes:
        best: (n,) int64 proposed earlier observation of each query (-1: none).
        score: (n,) float64 its score (similarity or posterior; larger = more confident).
        correct: (n,) bool, proposal correct.
        exclude: recent observations excluded.
        threshold: the method's own acceptance threshold (None when it has none).
        accepted: proposals with score >= threshold (0 without threshold).
        accepted_correct: correct ones among them.
        recall_at_threshold: accepted_correct / positives (None without threshold).
        precision_at_threshold: accepted_correct / accepted (None without threshold or
            when nothing was accepted).
        swept: precision-recall with the threshold swept over the scores.
    """

    best: np.ndarray
    score: np.ndarray
    correct: np.ndarray
    exclude: int
    threshold: float | None
    accepted: int
    accepted_correct: int
    recall_at_threshold: float | None
    precision_at_threshold: float | None
    swept: PrecisionRecall

    def summary(self) -> dict[str, object]:
        """JSON-ready figures (no per-query arrays)."""
        return {
            "exclude_recent": self.exclude,
            "positives": self.swept.n_positives,
            "best_earlier_correct": int(self.correct.sum()),
            "threshold": self.threshold,
            "accepted": self.accepted,
            "accepted_correct": self.accepted_correct,
            "recall_at_threshold": self.recall_at_threshold,
            "precision_at_threshold": self.precision_at_threshold,
            "swept_recall_at_100_precision": self.swept.recall_at_100,
            "swept_threshold_at_100_precision": self.swept.threshold_at_100,
            "pr_auc": self.swept.average_precision,
        }


def check_exclude(exclude: int, n: int) -> None:
    """Raise EvaluationError unless 0 <= exclude < n - 1 (some query keeps a candidate)."""
    if exclude < 0:
        raise EvaluationError(f"exclusion window: expected >= 0 frames, found {exclude}")
    if n - 1 - exclude <= 0:
        raise EvaluationError(
            f"exclusion window of {exclude} recent frames leaves no earlier candidate in a "
            f"sequence of {n} images (use a window below {max(n - 1, 0)})"
        )


def best_earlier(scores: np.ndarray, exclude: int) -> tuple[np.ndarray, np.ndarray]:
    """Each query's best earlier observation in a score matrix.

    Args:
        scores: (n, n) float, scores[i, j] = evidence that i shows the place of j (only the
            strictly lower triangle j < i - exclude is read; NaN = no evidence).
        exclude: number of most recent observations that are not candidates.

    Returns:
        best (n,) int64 (-1 where query i has no candidate, i.e. i <= exclude) and its
        score (n,) float64 (0 there).

    Raises:
        EvaluationError: scores not square, or the window leaves no candidate at all.
    """
    s = np.asarray(scores, dtype=np.float64)
    if s.ndim != 2 or s.shape[0] != s.shape[1]:
        raise EvaluationError(f"scores must be a square matrix, found shape {s.shape}")
    n = s.shape[0]
    check_exclude(exclude, n)
    i, j = np.indices((n, n))
    masked = np.where((j < i - exclude) & ~np.isnan(s), s, -np.inf)
    best = np.argmax(masked, axis=1).astype(np.int64)
    score = masked[np.arange(n), best]
    none = ~np.isfinite(score)
    best[none] = -1
    score[none] = 0.0
    return best, score


def evaluate_closures(
    best: np.ndarray,
    score: np.ndarray,
    truth: np.ndarray,
    exclude: int,
    threshold: float | None = None,
) -> ClosureReport:
    """Score per-query proposals with the loop-closure protocol (see `ClosureReport`).

    Args:
        best: (n,) proposed earlier observation per query (-1: none); proposals inside the
            exclusion window are an error of the method, counted as wrong.
        score: (n,) confidence of each proposal.
        truth: (n, n) bool ground truth.
        exclude: recent observations excluded from candidates and from the positives.
        threshold: the method's acceptance threshold, or None.

    Returns:
        The report.

    Raises:
        EvaluationError: shapes disagree with the truth, an index is outside it, or the
            window leaves no candidate.
    """
    t = np.asarray(truth, dtype=bool)
    if t.ndim != 2 or t.shape[0] != t.shape[1]:
        raise EvaluationError(f"truth must be a square matrix, found shape {t.shape}")
    n = t.shape[0]
    b = np.asarray(best, dtype=np.int64).ravel()
    s = np.asarray(score, dtype=np.float64).ravel()
    if b.shape != (n,) or s.shape != (n,):
        raise EvaluationError(
            f"proposals for {b.shape[0]} queries and {s.shape[0]} scores, truth for {n} images"
        )
    if b.size and (b.min() < -1 or b.max() >= n):
        raise EvaluationError(f"proposed indices must lie in [-1, {n})")
    check_exclude(exclude, n)
    q = np.arange(n)
    has = b >= 0
    inside = has & (b >= q - exclude)
    correct = np.zeros(n, dtype=bool)
    correct[has] = t[q[has], b[has]] & ~inside[has]
    # Positives and correctness both ignore the excluded band.
    band = np.tril(t, k=-exclude - 1)
    swept = precision_recall(np.column_stack([q, b, s]), band | band.T)
    # precision_recall judges with the banded truth; a proposal inside the band is wrong.
    n_pos = int(band.any(axis=1).sum())
    if threshold is None:
        acc = acc_ok = 0
        rec = prec = None
    else:
        a = has & (s >= threshold)
        acc, acc_ok = int(a.sum()), int((a & correct).sum())
        rec = acc_ok / n_pos if n_pos else 0.0
        prec = acc_ok / acc if acc else None
    return ClosureReport(b, s, correct, exclude, threshold, acc, acc_ok, rec, prec, swept)
