"""Alignment of a trajectory against GPS: receiver clock offset and the rigid frame.

Alignment (`align_gps`, pure numpy) estimates the receiver clock offset by a coarse-to-fine
grid search and, at each offset, the rigid transform ``T_enu_w`` from the trajectory's map
frame w to ENU (2-D: yaw, east/north translation and a height offset on the trajectory's
ground plane; 3-D: full SE(3) by Umeyama), rejecting multipath outliers iteratively.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Literal, get_args

import numpy as np

from backend.evaluation.metrics import umeyama, umeyama_2d
from backend.gps.readers import GpsFixes
from fabslam.core.errors import GpsError
from fabslam.core.geometry import make_pose, transform_points

logger = logging.getLogger(__name__)

# How a trajectory meets GPS (not the se3/sim3/none of backend.evaluation.metrics.ALIGN_MODES).
GpsAlignMode = Literal["2d", "3d"]
GPS_ALIGN_MODES: tuple[GpsAlignMode, ...] = get_args(GpsAlignMode)


@dataclass(frozen=True)
class GpsAlignment:
    """A trajectory aligned to GPS: clock offset, rigid frame and residuals.

    Clock model: a fix stamped ``t_gps`` on the receiver clock happened at
    ``t_gps + clock_shift_s`` on the trajectory's clock, with
    ``clock_shift_s = t_traj[0] - t_gps[0] + offset_s``: the offset is relative to starting
    both logs together (the convention of the KITTI reference numbers).

    Attributes:
        offset_s: receiver clock offset relative to the start alignment (s).
        clock_shift_s: t_on_trajectory_clock - t_gps (s).
        T_enu_w: (4, 4) rigid transform from the trajectory's map frame w to ENU.
        rmse_m: RMS residual over the inliers (m): horizontal in 2-D mode, 3-D in 3-D mode.
        n_fixes: fixes used in the final fit (inliers).
        n_outliers: fixes inside the trajectory's time span rejected as outliers.
        fix_index: (K,) indices into the `GpsFixes` of the fixes inside the trajectory's span.
        residuals_m: (K,) residual norms of those fixes (m), same convention as rmse_m.
        inliers: (K,) bool, True for fixes used in the fit.
        mode: "2d" or "3d".
        rmse_z_m: RMS height residual over the inliers (m) after the height offset (2-D mode),
            or the vertical part of the 3-D residual (3-D mode).
        scale: metres per trajectory unit (`align_gps(..., with_scale=True)`, a monocular
            trajectory); 1 for a rigid alignment. The fit maps p_enu = T_enu_w (scale p_w).
    """

    offset_s: float
    clock_shift_s: float
    T_enu_w: np.ndarray
    rmse_m: float
    n_fixes: int
    n_outliers: int
    fix_index: np.ndarray
    residuals_m: np.ndarray
    inliers: np.ndarray
    mode: GpsAlignMode
    rmse_z_m: float
    scale: float = 1.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.scale) and self.scale > 0):
            raise GpsError(f"GpsAlignment: scale must be finite and positive, got {self.scale}")
        if self.mode not in GPS_ALIGN_MODES:
            raise GpsError(
                f"GpsAlignment: mode must be one of {GPS_ALIGN_MODES}, got {self.mode!r}"
            )
        if np.asarray(self.T_enu_w).shape != (4, 4):
            raise GpsError("GpsAlignment: T_enu_w must be (4, 4)")
        k = len(self.fix_index)
        if len(self.residuals_m) != k or len(self.inliers) != k:
            raise GpsError("GpsAlignment: fix_index, residuals_m and inliers differ in length")
        if int(np.sum(self.inliers)) != self.n_fixes or self.n_outliers != k - self.n_fixes:
            raise GpsError("GpsAlignment: n_fixes / n_outliers disagree with inliers")

    def as_dict(self) -> dict[str, object]:
        """JSON-ready summary (without the per-fix arrays)."""
        return {
            "mode": self.mode,
            "offset_s": self.offset_s,
            "clock_shift_s": self.clock_shift_s,
            "rmse_m": self.rmse_m,
            "rmse_z_m": self.rmse_z_m,
            "n_fixes": self.n_fixes,
            "n_outliers": self.n_outliers,
            "T_enu_w": np.asarray(self.T_enu_w).tolist(),
        }


# At most this many candidate clock offsets: each costs a robust fit, and 100 000 (e.g. -500 s
# to 500 s in 0.01 s steps) already takes minutes; more is a typo in MIN MAX STEP.
MAX_OFFSETS = 100_000


def offset_grid(lo: float, hi: float, step: float) -> np.ndarray:
    """Candidate clock offsets lo, lo + step, ... below hi (s), checked before allocating.

    Raises:
        GpsError: not lo < hi and step > 0, non-finite, or more than MAX_OFFSETS values.
    """
    if not (np.isfinite([lo, hi, step]).all() and step > 0 and hi > lo):
        raise GpsError(f"GPS offsets: expected finite MIN < MAX and STEP > 0, found {lo} {hi} "
                       f"{step}")
    count = (hi - lo) / step
    if not count <= MAX_OFFSETS:
        raise GpsError(f"GPS offsets: {lo} to {hi} in steps of {step} s are {count:.3g} "
                       f"candidates, more than {MAX_OFFSETS}; use a coarser step or a narrower "
                       "range")
    # Rounded to the step's decimals so that grid values print as typed (-0.59, not -0.5899).
    return np.round(lo + np.arange(int(np.ceil(count - 1e-9))) * step, 9)


def _principal_axes(p_w: np.ndarray, undetermined: str, what: str = "the trajectory"
                    ) -> np.ndarray:
    """(3, 3) principal directions (rows, by decreasing spread) of positions (N, 3).

    Raises:
        GpsError: the positions are nearly collinear; `undetermined` says what that leaves
            open and what to do instead.
    """
    _, s, Vt = np.linalg.svd(p_w - p_w.mean(axis=0), full_matrices=False)
    std = s / math.sqrt(len(p_w))
    # 0.1 m of sideways spread is less than a lane change; below it, or below 1e-3 of the
    # length, the rotation about the line is fitted to noise.
    if std[1] < 0.1 or std[1] < 1e-3 * std[0]:
        raise GpsError(
            f"GPS alignment: {what} is nearly a straight line ({std[0]:.2f} m spread "
            f"along it, {std[1]:.3f} m across): {undetermined}"
        )
    return Vt


def _ground_plane(p_w: np.ndarray, up_w: np.ndarray | None, p_enu: np.ndarray) -> np.ndarray:
    """Rotation R_p_w whose third row is the trajectory's up direction in w.

    The plane is the least-variance direction of the positions (PCA) unless `up_w` is given;
    the sign of the normal (up, not down) is the one a 3-D fit to ENU agrees with, since the
    other would mirror the trajectory in the plane.
    """
    if up_w is not None:
        n = np.asarray(up_w, dtype=np.float64)
        if n.shape != (3,) or not np.all(np.isfinite(n)) or np.linalg.norm(n) == 0:
            raise GpsError(f"align_gps: up_w must be a non-zero (3,) vector, got {up_w!r}")
        n = n / np.linalg.norm(n)
    else:
        n = _principal_axes(p_w, "its ground plane is undetermined; pass up_w or use 3-D mode")[2]
        R3, _, _ = umeyama(p_w, p_enu, with_scale=False)
        if n @ R3[2] < 0:
            n = -n
    helper = np.eye(3)[int(np.argmin(np.abs(n)))]
    u = np.cross(helper, n)
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    return np.stack([u, v, n])


def _fit(p_w: np.ndarray, p_enu: np.ndarray, R_p_w: np.ndarray | None, with_scale: bool = False
         ) -> tuple[np.ndarray, float]:
    """T_enu_w and the scale from matched points (p_enu = T_enu_w (s p_w)): 3-D Umeyama, or
    2-D (yaw + xy + height, the scale from the horizontal spread) on the plane."""
    if R_p_w is None:
        R, t, s = umeyama(p_w, p_enu, with_scale=with_scale)
        return make_pose(R, t), float(s)
    q = p_w @ R_p_w.T
    R2, t2, s = umeyama_2d(q[:, :2], p_enu[:, :2], with_scale=with_scale)
    Rz = np.eye(3)
    Rz[:2, :2] = R2
    dz = float(np.mean(p_enu[:, 2] - s * q[:, 2]))
    return make_pose(Rz @ R_p_w, np.array([t2[0], t2[1], dz])), float(s)


def _residuals(
    T_enu_w: np.ndarray, p_w: np.ndarray, p_enu: np.ndarray, planar: bool, scale: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """(N,) residual norms (horizontal when planar) and (N,) height residuals, m."""
    d = p_enu - transform_points(T_enu_w, scale * p_w)
    r = np.linalg.norm(d[:, :2], axis=1) if planar else np.linalg.norm(d, axis=1)
    return r, d[:, 2]


@dataclass(frozen=True)
class _Fit:
    T_enu_w: np.ndarray
    residuals: np.ndarray
    dz: np.ndarray
    inliers: np.ndarray
    cost: float
    scale: float = 1.0


def _robust_fit(
    p_w: np.ndarray,
    p_enu: np.ndarray,
    thr_base: np.ndarray,
    R_p_w: np.ndarray | None,
    max_iter: int,
    with_scale: bool = False,
) -> _Fit:
    """Fit, reject residuals above max(thr_base, 3 x median residual), refit until stable.

    The relative floor keeps a drifting estimate's large but genuine errors in the fit (they
    are what is being measured); the absolute threshold removes multipath jumps.
    """
    planar = R_p_w is not None
    min_fixes = 2 if planar else 3
    inl = np.ones(len(p_w), dtype=bool)
    for _ in range(max_iter):
        T, s = _fit(p_w[inl], p_enu[inl], R_p_w, with_scale)
        r, dz = _residuals(T, p_w, p_enu, planar, s)
        thr = np.maximum(thr_base, 3.0 * np.median(r[inl]))
        new = r <= thr
        if new.sum() < min_fixes or np.array_equal(new, inl):
            break
        inl = new
    else:
        T, s = _fit(p_w[inl], p_enu[inl], R_p_w, with_scale)
        r, dz = _residuals(T, p_w, p_enu, planar, s)
    # Truncated quadratic: outliers cost a constant, so the offset search is not pulled by them.
    cost = float(np.mean(np.minimum(r, thr) ** 2))
    return _Fit(T, r, dz, inl, cost, s)


def align_gps(
    t_traj: np.ndarray,
    p_traj: np.ndarray,
    fixes: GpsFixes,
    mode: GpsAlignMode = "2d",
    offsets: np.ndarray | None = None,
    outlier_m: float = 5.0,
    up_w: np.ndarray | None = None,
    max_iter: int = 10,
    with_scale: bool = False,
) -> GpsAlignment:
    """Estimate the receiver clock offset and the rigid transform from a trajectory to GPS.

    For each candidate offset (see `GpsAlignment` for the clock model) the trajectory positions
    are linearly interpolated at the GPS times that fall inside its time span and a rigid
    transform is fitted robustly (`backend.evaluation.metrics.umeyama`, unweighted). The offset
    minimising a truncated quadratic cost is searched coarse to fine: every 10th grid value
    first, then the full grid around the three best coarse values.

    Args:
        t_traj: (M,) strictly increasing trajectory times (s).
        p_traj: (M, 3) trajectory positions in its map frame w (m).
        fixes: GPS fixes in ENU.
        mode: "2d" aligns in the trajectory's ground plane (PCA of the positions, or `up_w`) to
            east/north with a height offset, residuals horizontal; "3d" fits SE(3) (Umeyama).
        offsets: (K,) candidate offsets (s), increasing; default -2 s to 2 s in 0.01 s steps.
        outlier_m: a fix is an outlier when its residual exceeds the largest of this, 3 sigma
            (when known) and 3 x the median residual.
        up_w: (3,) up direction in w for 2-D mode (e.g. (0, -1, 0) for KITTI cameras), or None.
        max_iter: outlier-rejection iterations per fit.
        with_scale: also estimate the trajectory's scale (a monocular trajectory in VO units:
            a similarity, `GpsAlignment.scale`); residuals and thresholds stay in metres.

    Returns:
        The alignment at the best offset.

    Raises:
        GpsError: bad shapes, an unknown mode, or fewer than 3 fixes inside the trajectory's
            time span at every offset.
    """
    if mode not in GPS_ALIGN_MODES:
        raise GpsError(f"align_gps: mode must be one of {GPS_ALIGN_MODES}, got {mode!r}")
    t_traj = np.asarray(t_traj, dtype=np.float64)
    p_traj = np.asarray(p_traj, dtype=np.float64)
    if t_traj.ndim != 1 or p_traj.shape != (len(t_traj), 3) or len(t_traj) < 2:
        raise GpsError(
            f"align_gps: expected t_traj (M,) and p_traj (M, 3) with M >= 2, found "
            f"{t_traj.shape} and {p_traj.shape}"
        )
    if not (np.all(np.isfinite(t_traj)) and np.all(np.isfinite(p_traj))):
        raise GpsError("align_gps: trajectory times and positions must be finite")
    if np.any(np.diff(t_traj) <= 0):
        raise GpsError("align_gps: trajectory times must be strictly increasing")
    # Integer steps divided once: grid values are exact decimals (-0.59, not -0.58999...).
    offsets = np.arange(-200, 200) / 100.0 if offsets is None else np.asarray(offsets, float)
    if offsets.ndim != 1 or offsets.size == 0 or not np.all(np.isfinite(offsets)):
        raise GpsError("align_gps: offsets must be a non-empty 1-D array of finite seconds")
    if not outlier_m > 0:
        raise GpsError(f"align_gps: outlier_m must be positive, got {outlier_m}")
    if len(fixes) < 3:
        raise GpsError(
            f"{fixes.source or 'align_gps'}: need at least 3 GPS fixes, found {len(fixes)}"
        )

    base_shift = float(t_traj[0] - fixes.t[0])
    thr_all = np.full(len(fixes), float(outlier_m))
    if fixes.sigma_m is not None:
        thr_all = np.maximum(thr_all, 3.0 * fixes.sigma_m)

    def matched(offset: float) -> tuple[np.ndarray, np.ndarray]:
        tq = fixes.t + base_shift + offset
        idx = np.flatnonzero((tq >= t_traj[0]) & (tq <= t_traj[-1]))
        p_w = np.column_stack([np.interp(tq[idx], t_traj, p_traj[:, i]) for i in range(3)])
        return idx, p_w

    R_p_w = None
    if mode == "2d":
        idx0, p_w0 = matched(float(offsets[len(offsets) // 2]))
        if len(idx0) < 3:
            raise GpsError(_no_overlap(fixes, t_traj, base_shift))
        R_p_w = _ground_plane(p_w0, up_w, fixes.p_gps[idx0])
    else:
        _principal_axes(p_traj, "the rotation about it is undetermined; use 2-D mode with up_w")
        _principal_axes(fixes.p_gps, "the rotation about it is undetermined; use 2-D mode",
                        f"the GPS log {fixes.source}".rstrip())

    cache: dict[int, tuple[np.ndarray, _Fit] | None] = {}

    def evaluate(k: int) -> float:
        if k not in cache:
            idx, p_w = matched(float(offsets[k]))
            cache[k] = None
            if len(idx) >= 3:
                fit = _robust_fit(p_w, fixes.p_gps[idx], thr_all[idx], R_p_w, max_iter,
                                  with_scale)
                cache[k] = (idx, fit)
        entry = cache[k]
        return math.inf if entry is None else entry[1].cost

    stride = 10
    coarse = list(range(0, len(offsets), stride))
    if coarse[-1] != len(offsets) - 1:
        coarse.append(len(offsets) - 1)
    coarse_cost = np.array([evaluate(k) for k in coarse])
    if not np.any(np.isfinite(coarse_cost)):
        raise GpsError(_no_overlap(fixes, t_traj, base_shift))
    for j in np.argsort(coarse_cost)[:3]:
        centre = coarse[int(j)]
        for k in range(max(0, centre - stride), min(len(offsets), centre + stride + 1)):
            evaluate(k)
    fits = {k: e for k, e in cache.items() if e is not None}
    best = min(fits, key=lambda k: fits[k][1].cost)
    idx, fit = fits[best]
    inl = fit.inliers
    rmse = float(np.sqrt(np.mean(fit.residuals[inl] ** 2)))
    rmse_z = float(np.sqrt(np.mean(fit.dz[inl] ** 2)))
    if best in (0, len(offsets) - 1):
        logger.warning(
            "GPS clock offset %.3f s is at the end of the searched range [%.3f, %.3f] s; "
            "widen the range",
            offsets[best],
            offsets[0],
            offsets[-1],
        )
    return GpsAlignment(
        offset_s=float(offsets[best]),
        clock_shift_s=base_shift + float(offsets[best]),
        T_enu_w=fit.T_enu_w,
        rmse_m=rmse,
        n_fixes=int(inl.sum()),
        n_outliers=int((~inl).sum()),
        fix_index=idx,
        residuals_m=fit.residuals,
        inliers=inl,
        mode=mode,
        rmse_z_m=rmse_z,
        scale=fit.scale,
    )


def _no_overlap(fixes: GpsFixes, t_traj: np.ndarray, base_shift: float) -> str:
    return (
        f"{fixes.source or 'align_gps'}: fewer than 3 GPS fixes fall inside the trajectory's "
        f"time span [{t_traj[0]:.3f}, {t_traj[-1]:.3f}] s (GPS spans "
        f"[{fixes.t[0] + base_shift:.3f}, {fixes.t[-1] + base_shift:.3f}] s after the start "
        "alignment)"
    )


# --------------------------------------------------------------------------------------------
# Evaluation of a trajectory file against a GPS log (the file edge of `fabslam eval --gps`)
# --------------------------------------------------------------------------------------------
