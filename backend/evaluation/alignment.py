"""Trajectory alignment: Umeyama's least-squares rigid or similarity transform between
corresponding positions (3-D, and planar for VO against GPS), and applying it to poses.

Pure numpy. An alignment ``(T_ref_est, scale)`` maps estimate positions into the reference
frame as ``p_ref = scale * R @ p_est + t``, ``R`` and ``t`` the rotation and translation blocks
of ``T_ref_est`` (the convention of `backend.evaluation.metrics`, and of evo's ``-a [-s]``).
"""

from __future__ import annotations

import logging
from typing import Literal, get_args

import numpy as np

from fabslam.core.errors import EvaluationError
from fabslam.core.geometry import make_pose
from fabslam.core.limits import MAX_COORDINATE_M, first_beyond

logger = logging.getLogger(__name__)

# Alignment of an estimated trajectory to its reference (not the GPS 2d/3d modes,
# backend.gps.align.GPS_ALIGN_MODES).
AlignMode = Literal["se3", "sim3", "none"]
ALIGN_MODES: tuple[AlignMode, ...] = get_args(AlignMode)


def _umeyama_nd(src: np.ndarray, dst: np.ndarray, with_scale: bool) -> tuple:
    """Least-squares similarity dst ~ s R src + t in any dimension (Umeyama 1991, eq. 34-42)."""
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.ndim != 2 or src.shape != dst.shape:
        raise EvaluationError(
            f"umeyama: expected two (N, m) point arrays of equal shape, found {src.shape} "
            f"and {dst.shape}"
        )
    n, m = src.shape
    if n < m:
        raise EvaluationError(f"umeyama: need at least {m} point pairs, found {n}")
    for name, x in (("source", src), ("destination", dst)):
        k = first_beyond(x, MAX_COORDINATE_M)
        if k is not None:
            # Checked before the SVD: LAPACK does not return on a matrix of infinities.
            raise EvaluationError(
                f"umeyama: {name} point {k // m} has coordinate {x.reshape(-1)[k]:.3g}: "
                f"non-finite or beyond {MAX_COORDINATE_M:g} m"
            )
    mean_src = src.mean(axis=0)
    mean_dst = dst.mean(axis=0)
    src_c = src - mean_src
    dst_c = dst - mean_dst
    _check_spread(src_c, float(np.max(np.abs(src))), "source", with_scale)
    _check_spread(dst_c, float(np.max(np.abs(dst))), "destination", with_scale)
    cov = dst_c.T @ src_c / n
    U, d, Vt = np.linalg.svd(cov)
    S = np.eye(m)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[-1, -1] = -1.0
    R = U @ S @ Vt
    if with_scale:
        var_src = float(np.mean(np.sum(src_c**2, axis=1)))
        if var_src <= 1e-24:
            raise EvaluationError(
                "umeyama: source points are all identical, the scale is undetermined"
            )
        s = float(np.trace(np.diag(d) @ S) / var_src)
    else:
        s = 1.0
    t = mean_dst - s * R @ mean_src
    return R, t, s


# Spread below which points count as identical (relative to the coordinates' magnitude, at
# least 1 m: 1e-12 m, the old scale test's 1e-24 m^2) or collinear (relative to the spread
# along the line): far above float64 rounding (1e-16), far below any real trajectory.
_IDENTICAL_REL = 1e-12
_COLLINEAR_REL = 1e-9


def _check_spread(x_c: np.ndarray, magnitude: float, name: str, with_scale: bool) -> None:
    """Refuse identical points, warn about collinear ones (3-D), naming what is undetermined.

    Raises:
        EvaluationError: every point is the same: the rotation (and scale) is undetermined.
    """
    n, m = x_c.shape
    sv = np.linalg.svd(x_c, compute_uv=False)
    rot_dof = {2: "1 rotational degree of freedom", 3: "all 3 rotational degrees of freedom"}
    if sv[0] / np.sqrt(n) <= _IDENTICAL_REL * max(1.0, magnitude):
        raise EvaluationError(
            f"umeyama: all {n} {name} points are the same point: the alignment's rotation "
            f"({rot_dof.get(m, 'all rotational degrees of freedom')}) is undetermined"
            + ("; the scale is undetermined" if with_scale else "")
        )
    if m == 3 and sv[1] <= _COLLINEAR_REL * sv[0]:
        logger.warning(
            "umeyama: the %d %s points lie on one line: the rotation about that line (1 "
            "degree of freedom) is undetermined and was chosen arbitrarily", n, name
        )


def umeyama(
    src_p: np.ndarray, dst_p: np.ndarray, with_scale: bool
) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares rigid (or similarity) transform between corresponding 3-D points.

    Minimises sum ||dst_i - (s R src_i + t)||^2 (Umeyama 1991, the method evo uses).

    Args:
        src_p: (N, 3) points in the source frame (e.g. estimate positions, m), N >= 3.
        dst_p: (N, 3) corresponding points in the destination frame (e.g. reference, m).
        with_scale: estimate s (Sim(3)); otherwise s = 1 (SE(3)).

    Returns:
        R (3, 3) rotation dst_R_src, t (3,) translation in dst (m), s scale (dimensionless).

    Raises:
        EvaluationError: shapes differ, fewer than 3 points, or degenerate points with scale.
    """
    src_p = np.asarray(src_p, dtype=np.float64)
    if src_p.ndim != 2 or src_p.shape[1] != 3:
        raise EvaluationError(f"umeyama: expected (N, 3) points, found {src_p.shape}")
    return _umeyama_nd(src_p, dst_p, with_scale)


def umeyama_2d(
    src_xy: np.ndarray, dst_xy: np.ndarray, with_scale: bool = False
) -> tuple[np.ndarray, np.ndarray, float]:
    """Planar version of `umeyama`: a yaw rotation and an xy translation (e.g. VO vs GPS ENU).

    Args:
        src_xy: (N, 2) points in the source plane (m), N >= 2.
        dst_xy: (N, 2) corresponding points in the destination plane (m).
        with_scale: also estimate a scale.

    Returns:
        R (2, 2) rotation by the yaw angle atan2(R[1, 0], R[0, 0]), t (2,) translation (m),
        s scale.
    """
    src_xy = np.asarray(src_xy, dtype=np.float64)
    if src_xy.ndim != 2 or src_xy.shape[1] != 2:
        raise EvaluationError(f"umeyama_2d: expected (N, 2) points, found {src_xy.shape}")
    return _umeyama_nd(src_xy, dst_xy, with_scale)


def positions_of(x: np.ndarray, what: str) -> np.ndarray:
    """(N, 3) positions (m) of (N, 4, 4) poses, or (N, 3) positions as they are.

    Raises:
        EvaluationError: any other shape (`what` names the array in the message).
    """
    x = np.asarray(x, dtype=np.float64)
    if x.ndim == 3 and x.shape[1:] == (4, 4):
        return x[:, :3, 3]
    if x.ndim == 2 and x.shape[1] == 3:
        return x
    raise EvaluationError(f"{what}: expected (N, 4, 4) poses or (N, 3) positions, found {x.shape}")


def align(est: np.ndarray, ref: np.ndarray, mode: AlignMode = "se3") -> tuple[np.ndarray, float]:
    """Alignment of an estimate onto a reference from corresponding positions.

    Args:
        est: (N, 4, 4) estimate poses or (N, 3) positions (m), in the estimate's world frame.
        ref: (N, 4, 4) reference poses or (N, 3) positions (m), same order as `est`.
        mode: "se3" (rotation + translation), "sim3" (and scale) or "none" (identity).

    Returns:
        T_ref_est (4, 4) rigid transform and scale s: p_ref ~ s * R @ p_est + t.

    Raises:
        EvaluationError: unknown mode, shape mismatch, too few points.
    """
    if mode not in ALIGN_MODES:
        raise EvaluationError(
            f"unknown alignment {mode!r}: expected one of {', '.join(ALIGN_MODES)}"
        )
    p_est = positions_of(est, "estimate")
    p_ref = positions_of(ref, "reference")
    if p_est.shape != p_ref.shape:
        raise EvaluationError(
            f"align: estimate has {len(p_est)} positions, reference has {len(p_ref)}"
        )
    if mode == "none":
        return np.eye(4), 1.0
    R, t, s = umeyama(p_est, p_ref, with_scale=mode == "sim3")
    return make_pose(R, t), s


def apply_alignment(T_ref_est: np.ndarray, scale: float, T_est: np.ndarray) -> np.ndarray:
    """Move estimate poses into the reference frame.

    Args:
        T_ref_est: (4, 4) rigid alignment.
        scale: Sim(3) scale applied to the estimate's translations.
        T_est: (N, 4, 4) poses T_westimate_c.

    Returns:
        (N, 4, 4) poses T_wref_c: rotation R @ R_est, translation scale * R @ t_est + t.
    """
    T_est = np.asarray(T_est, dtype=np.float64)
    R = T_ref_est[:3, :3]
    return make_pose(R @ T_est[:, :3, :3], scale * T_est[:, :3, 3] @ R.T + T_ref_est[:3, 3])
