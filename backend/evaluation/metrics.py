"""Trajectory evaluation: association, ATE, RPE, KITTI segment errors, drift (alignment:
`backend.evaluation.alignment`).

Pure numpy (no I/O). The numbers follow the field's reference tools so that they can be
compared with published results:

- alignment and ATE as evo's ``evo_ape ... -a [-s]`` (Umeyama 1991 on positions, APE
  translation part),
- RPE as evo's ``evo_rpe`` with ``--delta 1 --delta_unit f`` on the associated poses,
- KITTI segment errors as the official devkit (``evaluate_odometry.cpp``),
- timestamp association as TUM's ``associate.py`` (greedy, unique pairs).

Conventions: ``T_ref`` and ``T_est`` are (N, 4, 4) poses T_w_c of the same camera in the
reference world frame and the estimate's world frame; an alignment ``(T_ref_est, scale)`` maps
estimate positions into the reference frame as ``p_ref = scale * R @ p_est + t`` where ``R`` and
``t`` are the rotation and translation blocks of ``T_ref_est``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

# align, apply_alignment, umeyama and umeyama_2d stay importable from here: the metrics' API.
from backend.evaluation.alignment import (  # noqa: F401
    ALIGN_MODES,
    AlignMode,
    align,
    apply_alignment,
    positions_of,
    umeyama,
    umeyama_2d,
)
from fabslam.core.errors import EvaluationError
from fabslam.core.geometry import inverse, relative, rotation_angle, so3_log
from fabslam.core.poses_io import Trajectory

logger = logging.getLogger(__name__)


# The KITTI odometry devkit's segment lengths (m) and start-frame step (every 10th frame,
# one second at KITTI's 10 Hz).
KITTI_LENGTHS_M: tuple[float, ...] = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)
KITTI_STEP = 10

# Umeyama in 3-D needs three non-collinear points; fewer matched poses cannot be aligned.
MIN_MATCHED = 3

END_DRIFT_DEFINITION = (
    "100 * ||p_est[-1] - p_ref[-1]|| / path_length(ref) over the matched poses, with p_est "
    "after the chosen alignment; with align=none the raw estimate is used (KITTI-style files "
    "both start at identity, so this is the drift accumulated from the first pose)"
)

END_DRIFT_FROM_START_DEFINITION = (
    "100 * ||p_est[-1] - p_ref[-1]|| / path_length(ref) with the estimate anchored at the first "
    "matched reference pose (no fit to the whole trajectory): the drift odometry accumulates"
)


@dataclass(frozen=True)
class ErrorStats:
    """Summary statistics of a set of non-negative errors (the same ones evo reports).

    Attributes:
        rmse, mean, median, std, min, max: in the unit of the errors; std is the population
            standard deviation (numpy's default, as evo).
        n: number of errors.
    """

    rmse: float
    mean: float
    median: float
    std: float
    min: float
    max: float
    n: int

    @classmethod
    def from_errors(cls, errors: np.ndarray) -> ErrorStats:
        """Statistics of a (N,) array of errors, N >= 1."""
        e = np.asarray(errors, dtype=np.float64)
        if e.ndim != 1 or len(e) == 0:
            raise EvaluationError(f"error statistics need a non-empty (N,) array, got {e.shape}")
        return cls(
            rmse=float(np.sqrt(np.mean(e**2))),
            mean=float(np.mean(e)),
            median=float(np.median(e)),
            std=float(np.std(e)),
            min=float(np.min(e)),
            max=float(np.max(e)),
            n=len(e),
        )


@dataclass(frozen=True)
class RpeResult:
    """Frame-to-frame relative pose errors.

    Attributes:
        trans_m: statistics of ||translation of E_i|| (m), E_i = inv(dQ_i) @ dP_i.
        rot_deg: statistics of the rotation angle of E_i (deg).
    """

    trans_m: ErrorStats
    rot_deg: ErrorStats


@dataclass(frozen=True)
class KittiSegmentErrors:
    """KITTI devkit segment errors, averaged over all segments of all lengths.

    Attributes:
        t_err_pct: mean translation error per segment length, in percent; None when no segment.
        r_err_deg_per_100m: mean rotation error per segment length, deg per 100 m; None when
            no segment.
        n_segments: number of (start frame, length) segments evaluated.
        reason: why the errors are None (path too short), else None.
    """

    t_err_pct: float | None
    r_err_deg_per_100m: float | None
    n_segments: int
    reason: str | None = None


@dataclass(frozen=True)
class Evaluation:
    """Everything `compare` computes: the flat metrics and the arrays to plot them.

    Attributes:
        metrics: flat JSON-able dict (see `evaluate`).
        t: (M,) times of the matched reference poses (s).
        T_ref: (M, 4, 4) matched reference poses T_w_c.
        T_est_aligned: (M, 4, 4) matched estimate poses in the reference frame after the
            alignment (rotation block is a rotation; translations carry the Sim(3) scale).
        ate_errors_m: (M,) position error of each matched pose (m).
        distance_m: (M,) distance travelled along the reference up to each pose (m).
    """

    metrics: dict[str, object]
    t: np.ndarray = field(repr=False)
    T_ref: np.ndarray = field(repr=False)
    T_est_aligned: np.ndarray = field(repr=False)
    ate_errors_m: np.ndarray = field(repr=False)
    distance_m: np.ndarray = field(repr=False)



def associate(
    t_est: np.ndarray, t_ref: np.ndarray, max_diff: float = 0.01, offset: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Match timestamps as TUM's associate.py: greedy unique nearest pairs within max_diff.

    Every pair (i, j) with |t_est[i] + offset - t_ref[j]| <= max_diff is a candidate; candidates
    are taken in order of increasing time difference, each index used at most once. The result
    is sorted by estimate index (and so by time on both sides).

    Args:
        t_est: (N,) increasing estimate times (s).
        t_ref: (M,) increasing reference times (s).
        max_diff: largest accepted time difference (s).
        offset: added to the estimate's times before matching (s), as evo's --t_offset.

    Returns:
        idx_est (K,), idx_ref (K,) int arrays of matched indices.
    """
    t_est = np.asarray(t_est, dtype=np.float64) + offset
    t_ref = np.asarray(t_ref, dtype=np.float64)
    if max_diff < 0:
        raise EvaluationError(f"associate: max_diff must be >= 0, found {max_diff}")
    lo = np.searchsorted(t_ref, t_est - max_diff, side="left")
    hi = np.searchsorted(t_ref, t_est + max_diff, side="right")
    counts = hi - lo
    cand_est = np.repeat(np.arange(len(t_est)), counts)
    starts = np.repeat(lo - (np.cumsum(counts) - counts), counts)
    cand_ref = np.arange(len(cand_est)) + starts
    diff = np.abs(t_est[cand_est] - t_ref[cand_ref])
    keep = diff <= max_diff
    cand_est, cand_ref, diff = cand_est[keep], cand_ref[keep], diff[keep]
    order = np.lexsort((cand_ref, cand_est, diff))
    used_est = np.zeros(len(t_est), dtype=bool)
    used_ref = np.zeros(len(t_ref), dtype=bool)
    out_est: list[int] = []
    out_ref: list[int] = []
    for k in order:
        i, j = cand_est[k], cand_ref[k]
        if not used_est[i] and not used_ref[j]:
            used_est[i] = used_ref[j] = True
            out_est.append(int(i))
            out_ref.append(int(j))
    idx_est = np.array(out_est, dtype=np.int64)
    idx_ref = np.array(out_ref, dtype=np.int64)
    by_est = np.argsort(idx_est, kind="stable")
    return idx_est[by_est], idx_ref[by_est]


def trajectory_distances(p: np.ndarray) -> np.ndarray:
    """Cumulative distance travelled, as the KITTI devkit's trajectoryDistances.

    Args:
        p: (N, 3) positions (m) or (N, 4, 4) poses.

    Returns:
        (N,) distance from the first pose to each pose along the path (m); starts at 0.
    """
    p = positions_of(p, "trajectory")
    steps = np.linalg.norm(np.diff(p, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def path_length(p: np.ndarray) -> float:
    """Total path length of (N, 3) positions or (N, 4, 4) poses (m)."""
    return float(trajectory_distances(p)[-1])


def ate(T_ref: np.ndarray, T_est: np.ndarray, align_mode: AlignMode = "se3") -> ErrorStats:
    """Absolute trajectory error (evo's APE, translation part) after alignment.

    Args:
        T_ref: (N, 4, 4) reference poses or (N, 3) positions (m).
        T_est: (N, 4, 4) estimate poses or (N, 3) positions, matched one to one with T_ref.
        align_mode: "se3", "sim3" or "none" (see `align`).

    Returns:
        Statistics of ||p_ref_i - (s R p_est_i + t)|| in metres.
    """
    p_ref = positions_of(T_ref, "reference")
    p_est = positions_of(T_est, "estimate")
    T_ref_est, s = align(p_est, p_ref, align_mode)
    p_al = s * p_est @ T_ref_est[:3, :3].T + T_ref_est[:3, 3]
    return ErrorStats.from_errors(np.linalg.norm(p_ref - p_al, axis=1))


def rpe(T_ref: np.ndarray, T_est: np.ndarray) -> RpeResult:
    """Frame-to-frame relative pose error (evo_rpe, delta 1 frame, all consecutive pairs).

    E_i = inv(inv(Q_i) Q_{i+1}) inv(P_i) P_{i+1} with Q the reference and P the estimate. Rigid
    alignment does not change E_i; pass the Sim(3)-aligned estimate to include a scale fix.

    Args:
        T_ref: (N, 4, 4) reference poses, N >= 2.
        T_est: (N, 4, 4) estimate poses matched one to one with T_ref.

    Returns:
        Translation (m) and rotation (deg) statistics over the N - 1 pairs.
    """
    T_ref = np.asarray(T_ref, dtype=np.float64)
    T_est = np.asarray(T_est, dtype=np.float64)
    if T_ref.shape != T_est.shape or T_ref.ndim != 3 or len(T_ref) < 2:
        raise EvaluationError(
            f"rpe: expected two (N, 4, 4) pose arrays of equal shape with N >= 2, found "
            f"{T_ref.shape} and {T_est.shape}"
        )
    dQ = relative(T_ref[:-1], T_ref[1:])
    dP = relative(T_est[:-1], T_est[1:])
    E = relative(dQ, dP)
    trans = np.linalg.norm(E[:, :3, 3], axis=1)
    # so3_log keeps full precision for the ~1e-3 rad frame-to-frame errors, unlike arccos.
    rot = np.degrees(np.linalg.norm(so3_log(E[:, :3, :3]), axis=1))
    return RpeResult(ErrorStats.from_errors(trans), ErrorStats.from_errors(rot))


def kitti_segment_errors(
    T_ref: np.ndarray,
    T_est: np.ndarray,
    lengths: tuple[float, ...] = KITTI_LENGTHS_M,
    step: int = KITTI_STEP,
) -> KittiSegmentErrors:
    """Segment errors of the official KITTI odometry devkit (evaluate_odometry.cpp).

    For every start frame 0, step, 2*step, ... and every length L, the segment ends at the
    first frame whose reference distance exceeds the start's by more than L; its error pose is
    inv(dP) dQ with dQ, dP the reference and estimate motions over the segment;
    t_err = ||translation|| / L and r_err = angle / L. Segments that run past the end are
    skipped. The results are the means over all segments (the devkit's summary numbers).

    Args:
        T_ref: (N, 4, 4) reference poses (m).
        T_est: (N, 4, 4) estimate poses matched one to one.
        lengths: segment lengths (m).
        step: start-frame step (frames).

    Returns:
        The mean errors, or None with a reason when no segment fits in the reference path.
    """
    T_ref = np.asarray(T_ref, dtype=np.float64)
    T_est = np.asarray(T_est, dtype=np.float64)
    if T_ref.shape != T_est.shape or T_ref.ndim != 3:
        raise EvaluationError(
            f"kitti_segment_errors: pose arrays differ in shape: {T_ref.shape} and {T_est.shape}"
        )
    dist = trajectory_distances(T_ref)
    first, last, seg_len = [], [], []
    for f in range(0, len(T_ref), step):
        for L in lengths:
            # The devkit's lastFrameFromSegmentLength: first frame with dist > dist[f] + L.
            k = int(np.searchsorted(dist, dist[f] + L, side="right"))
            if k < len(dist):
                first.append(f)
                last.append(k)
                seg_len.append(L)
    if not first:
        return KittiSegmentErrors(
            None,
            None,
            0,
            f"reference path is {dist[-1]:.1f} m, no segment of the KITTI lengths "
            f"({min(lengths):g}..{max(lengths):g} m) fits",
        )
    f_idx = np.array(first)
    l_idx = np.array(last)
    L_arr = np.array(seg_len)
    dQ = relative(T_ref[f_idx], T_ref[l_idx])
    dP = relative(T_est[f_idx], T_est[l_idx])
    E = relative(dP, dQ)
    t_err = np.linalg.norm(E[:, :3, 3], axis=1) / L_arr
    r_err = rotation_angle(E[:, :3, :3]) / L_arr
    return KittiSegmentErrors(
        t_err_pct=float(np.mean(t_err) * 100.0),
        r_err_deg_per_100m=float(np.degrees(np.mean(r_err)) * 100.0),
        n_segments=len(f_idx),
    )


def anchor_at_start(T_ref: np.ndarray, T_est: np.ndarray) -> np.ndarray:
    """Re-express an estimate so its first pose equals the reference's first pose.

    Args:
        T_ref: (N, 4, 4) reference poses.
        T_est: (N, 4, 4) estimate poses (matched to T_ref).

    Returns:
        (N, 4, 4) T_ref[0] @ inv(T_est[0]) @ T_est.
    """
    return T_ref[0] @ inverse(T_est[0]) @ T_est


def end_drift_pct(p_ref: np.ndarray, p_est: np.ndarray) -> float:
    """End-point drift in percent of the reference path length.

    Args:
        p_ref: (N, 3) reference positions or (N, 4, 4) poses (m).
        p_est: (N, 3) estimate positions or poses, already aligned as wanted (m).

    Returns:
        100 * ||p_est[-1] - p_ref[-1]|| / path_length(p_ref).
    """
    p_ref = positions_of(p_ref, "reference")
    p_est = positions_of(p_est, "estimate")
    length = path_length(p_ref)
    if length <= 0:
        raise EvaluationError("end drift: the reference does not move (path length 0)")
    return float(np.linalg.norm(p_est[-1] - p_ref[-1]) / length * 100.0)


def compare(
    est: Trajectory,
    ref: Trajectory,
    align_mode: AlignMode = "se3",
    max_diff: float = 0.01,
    offset: float = 0.0,
    by_index: bool = False,
    est_name: str = "estimate",
    ref_name: str = "reference",
) -> Evaluation:
    """Match, align and evaluate an estimated trajectory against a reference.

    Args:
        est: estimated trajectory.
        ref: reference (ground-truth) trajectory.
        align_mode: "se3", "sim3" (monocular) or "none".
        max_diff: timestamp association tolerance (s); unused with by_index.
        offset: added to the estimate's times before association (s).
        by_index: match pose k with pose k (KITTI files, which have no timestamps); both must
            hold the same number of poses.
        est_name, ref_name: names used in error messages (e.g. the file paths).

    Returns:
        The metrics and the matched, aligned arrays.

    Raises:
        EvaluationError: unequal counts with by_index, no temporal overlap, fewer than
            3 matched poses, or an unknown alignment.
    """
    if align_mode not in ALIGN_MODES:
        raise EvaluationError(
            f"unknown alignment {align_mode!r}: expected one of {', '.join(ALIGN_MODES)}"
        )
    if by_index:
        if len(est) != len(ref):
            raise EvaluationError(
                f"{est_name} has {len(est)} poses but {ref_name} has {len(ref)}: KITTI files are "
                "matched by index and must have one pose per frame each"
            )
        idx_est = idx_ref = np.arange(len(est))
    else:
        t0, t1 = est.t[0] + offset, est.t[-1] + offset
        if t1 < ref.t[0] - max_diff or t0 > ref.t[-1] + max_diff:
            raise EvaluationError(
                f"no temporal overlap: {est_name} spans {t0:.3f}..{t1:.3f} s, {ref_name} spans "
                f"{ref.t[0]:.3f}..{ref.t[-1]:.3f} s"
            )
        idx_est, idx_ref = associate(est.t, ref.t, max_diff, offset)
    n = len(idx_est)
    if n < MIN_MATCHED:
        raise EvaluationError(
            f"only {n} matched poses between {est_name} and {ref_name} (need at least "
            f"{MIN_MATCHED}; max time difference {max_diff} s)"
        )
    T_ref = ref.T_w_c[idx_ref]
    T_est = est.T_w_c[idx_est]
    T_ref_est, scale = align(T_est, T_ref, align_mode)
    T_al = apply_alignment(T_ref_est, scale, T_est)
    errors = np.linalg.norm(T_ref[:, :3, 3] - T_al[:, :3, 3], axis=1)
    ate_stats = ErrorStats.from_errors(errors)
    rpe_res = rpe(T_ref, T_al)
    kitti = kitti_segment_errors(T_ref, T_al)
    dist = trajectory_distances(T_ref)
    metrics: dict[str, object] = {
        "ate_rmse_m": ate_stats.rmse,
        "ate_mean_m": ate_stats.mean,
        "ate_median_m": ate_stats.median,
        "ate_std_m": ate_stats.std,
        "ate_min_m": ate_stats.min,
        "ate_max_m": ate_stats.max,
        "rpe_trans_rmse_m": rpe_res.trans_m.rmse,
        "rpe_trans_mean_m": rpe_res.trans_m.mean,
        "rpe_rot_rmse_deg": rpe_res.rot_deg.rmse,
        "rpe_rot_mean_deg": rpe_res.rot_deg.mean,
        "kitti_t_err_pct": kitti.t_err_pct,
        "kitti_r_err_deg_per_100m": kitti.r_err_deg_per_100m,
        "kitti_n_segments": kitti.n_segments,
        "kitti_unavailable_reason": kitti.reason,
        "end_drift_pct": end_drift_pct(T_ref, T_al) if dist[-1] > 0 else None,
        "end_drift_definition": END_DRIFT_DEFINITION,
        "end_drift_from_start_pct": end_drift_pct(T_ref, anchor_at_start(T_ref, T_est))
        if dist[-1] > 0 else None,
        "end_drift_from_start_definition": END_DRIFT_FROM_START_DEFINITION,
        "path_length_m": float(dist[-1]),
        "n_matched": n,
        "n_estimate": len(est),
        "n_reference": len(ref),
        "association": "index" if by_index else "time",
        "max_diff_s": None if by_index else max_diff,
        "align": align_mode,
        "scale": scale,
        "T_ref_est": T_ref_est[:3, :].tolist(),
    }
    logger.debug("evaluated %d matched poses: ATE RMSE %.4f m", n, ate_stats.rmse)
    return Evaluation(metrics, ref.t[idx_ref], T_ref, T_al, errors, dist)


def evaluate(
    est: Trajectory,
    ref: Trajectory,
    align: AlignMode = "se3",
    max_diff: float = 0.01,
    offset: float = 0.0,
    by_index: bool = False,
    est_name: str = "estimate",
    ref_name: str = "reference",
) -> dict[str, object]:
    """Flat JSON-able metrics of an estimate against a reference (see `compare` for arguments).

    Keys: ate_{rmse,mean,median,std,min,max}_m; rpe_trans_{rmse,mean}_m and
    rpe_rot_{rmse,mean}_deg (frame to frame); kitti_t_err_pct, kitti_r_err_deg_per_100m,
    kitti_n_segments and kitti_unavailable_reason (None values when the path is shorter than
    100 m); end_drift_pct and end_drift_definition; path_length_m (reference, matched poses);
    n_matched, n_estimate, n_reference, association, max_diff_s, align, scale, T_ref_est (3x4).
    """
    return compare(est, ref, align, max_diff, offset, by_index, est_name, ref_name).metrics
