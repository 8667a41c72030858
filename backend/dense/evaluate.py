"""Accuracy and completeness of a reconstruction, and of 3-D object detections, against
exact truth.

F-score as in Tanks and Temples (Knapitsch et al., 2017): at a distance d, precision is the
share of reconstructed points within d of the truth, recall the share of truth samples within
d of the reconstruction, F = 2 P R / (P + R). The truth is a dense sampling of the true surface
(e.g. exact depth back-projected with true poses, downsampled well below d).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from fabslam.core.errors import FabslamError


def fscore(points: np.ndarray, truth: np.ndarray, d: float) -> dict[str, float]:
    """Precision, recall and F-score of `points` (N, 3) against truth samples (M, 3) at d (m).

    Raises:
        FabslamError: either set is empty.
    """
    if len(points) == 0 or len(truth) == 0:
        raise FabslamError(f"fscore: empty point set ({len(points)} points, {len(truth)} truth "
                           "samples)")
    to_truth, _ = cKDTree(truth).query(points, distance_upper_bound=d)
    to_points, _ = cKDTree(points).query(truth, distance_upper_bound=d)
    p = float(np.mean(to_truth <= d))
    r = float(np.mean(to_points <= d))
    f = 0.0 if p + r == 0 else 2 * p * r / (p + r)
    return {"precision": p, "recall": r, "fscore": f}


def fscores(points: np.ndarray, truth: np.ndarray, ds: tuple[float, ...] = (0.1, 0.2)
            ) -> dict[str, dict[str, float]]:
    """`fscore` at several distances, keyed "d=0.1" etc."""
    return {f"d={d:g}": fscore(points, truth, d) for d in ds}


def fscore_in_region(points: np.ndarray, truth: np.ndarray, in_region: np.ndarray, d: float
                     ) -> dict[str, float | int]:
    """`fscore` restricted to a part of the true surface (e.g. where two sessions overlap).

    Each point belongs to the truth sample nearest to it: precision is over the points whose
    nearest sample lies in the region (a wrong point counts where the surface it misplaces
    is), recall over the region's samples. A merged cloud and the clouds it was made of are so
    compared on the same surface, whatever else each holds: on all of it, the surface both
    sessions see counts once in the merged cloud but in both alone clouds.

    Args:
        points: (N, 3) reconstructed points (m).
        truth: (M, 3) truth samples (m), same frame.
        in_region: (M,) bool, the samples of the region.
        d: distance (m).

    Returns:
        precision, recall, fscore and points (how many points belong to the region).

    Raises:
        FabslamError: no point or no truth sample in the region.
    """
    sel = np.asarray(in_region, bool)
    if np.shape(sel) != (len(truth),):
        raise FabslamError(f"fscore_in_region: {np.shape(sel)} region flags for {len(truth)} "
                           "truth samples")
    if len(points) == 0 or not sel.any():
        raise FabslamError(f"fscore_in_region: empty ({len(points)} points, {int(sel.sum())} "
                           "truth samples in the region)")
    dist, idx = cKDTree(truth).query(points)
    mine = sel[idx]
    to_points, _ = cKDTree(points).query(truth[sel], distance_upper_bound=d)
    p = float(np.mean(dist[mine] <= d)) if mine.any() else 0.0
    r = float(np.mean(to_points <= d))
    f = 0.0 if p + r == 0 else 2 * p * r / (p + r)
    return {"precision": p, "recall": r, "fscore": f, "points": int(mine.sum())}


@dataclass(frozen=True)
class ObjectMatch:
    """Detections matched to true objects of the same class.

    Attributes:
        true_positives, false_positives, false_negatives: counts.
        errors_m: (TP,) 3-D position error of each matched detection (m).
    """

    true_positives: int
    false_positives: int
    false_negatives: int
    errors_m: np.ndarray

    def summary(self) -> dict[str, float | int | None]:
        tp, fp, fn = self.true_positives, self.false_positives, self.false_negatives
        return {
            "true_positives": tp, "false_positives": fp, "false_negatives": fn,
            "precision": tp / (tp + fp) if tp + fp else None,
            "recall": tp / (tp + fn) if tp + fn else None,
            "median_error_m": float(np.median(self.errors_m)) if len(self.errors_m) else None,
            "max_error_m": float(np.max(self.errors_m)) if len(self.errors_m) else None,
        }


def match_objects(
    det_class: np.ndarray, det_pos: np.ndarray, det_score: np.ndarray,
    true_class: np.ndarray, true_pos: np.ndarray, max_dist_m: float,
    ignore_pos: np.ndarray | None = None, ignore_class: np.ndarray | None = None,
) -> ObjectMatch:
    """Greedy matching, best score first, of detections to the nearest unmatched true object
    of the same class within `max_dist_m`.

    Args:
        det_class, det_pos, det_score: (D,), (D, 3), (D,) detections.
        true_class, true_pos: (T,), (T, 3) the objects that should be found.
        max_dist_m: a detection farther than this from every object of its class is false.
        ignore_pos, ignore_class: objects that exist but need not be found (e.g. seen in too
            few frames): a detection matching one is neither true nor false.
    """
    det_class = np.asarray(det_class)
    det_pos = np.asarray(det_pos, np.float64).reshape(-1, 3)
    true_pos = np.asarray(true_pos, np.float64).reshape(-1, 3)
    ig_pos = np.zeros((0, 3)) if ignore_pos is None else np.asarray(ignore_pos).reshape(-1, 3)
    ig_cls = np.zeros(0, int) if ignore_class is None else np.asarray(ignore_class)
    used = np.zeros(len(true_pos), bool)
    tp = fp = 0
    errors = []
    for i in np.argsort(-np.asarray(det_score), kind="stable"):
        same = np.flatnonzero((np.asarray(true_class) == det_class[i]) & ~used)
        if len(same):
            dist = np.linalg.norm(true_pos[same] - det_pos[i], axis=1)
            j = int(np.argmin(dist))
            if dist[j] <= max_dist_m:
                used[same[j]] = True
                tp += 1
                errors.append(float(dist[j]))
                continue
        ig = ig_cls == det_class[i]
        if ig.any() and np.linalg.norm(ig_pos[ig] - det_pos[i], axis=1).min() <= max_dist_m:
            continue
        fp += 1
    return ObjectMatch(tp, fp, int((~used).sum()), np.array(errors))


def truth_samples(
    depths: list[np.ndarray], camera, poses: np.ndarray, depth_max_m: float, spacing_m: float,
) -> np.ndarray:
    """Samples of the true surface: exact depth images back-projected with true poses
    (K, 4, 4), voxel-downsampled to `spacing_m` (well below the F-score distance)."""
    from backend.dense.fusion import backproject, voxel_downsample

    parts = []
    for d, T in zip(depths, poses, strict=True):
        p, c = backproject(d, camera, T, depth_max_m)
        parts.append(voxel_downsample(p, c, spacing_m)[0])
    if not parts:
        return np.zeros((0, 3))
    pts = np.concatenate(parts)
    return voxel_downsample(pts, np.zeros((len(pts), 3), np.uint8), spacing_m)[0]
