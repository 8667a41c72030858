"""Geometric verification of a loop between two stereo keyframes (metric T_a_b).

1. ORB matching (mutual nearest neighbours + ratio test).
2. Forward PnP RANSAC: the query's pixels against the match's triangulated points.
3. Reverse PnP RANSAC: the match's pixels against the query's triangulated points. The two
   estimates come from independent 3-D data; a place that only looks alike (repeated
   facades, aliasing) rarely yields the same rigid motion both ways.
4. Joint refinement: a two-view stereo bundle adjustment (`vo_frontend.bundle`) with the
   match's pose fixed, every inlier seen in stereo where it has depth; the information is
   the query pose's Hessian with the landmarks marginalised. Stereo depth uncertainty
   (sigma_z = z^2 / (f b) * sigma_disparity) is thereby propagated exactly to first order,
   because each stereo observation constrains (u, v, u_right) with the pixel noise.
5. Inlier count, inlier ratio, spatial spread and optional sanity limits.
"""

from __future__ import annotations

import logging

import cv2
import numpy as np

from fabslam.core.camera import StereoCamera
from fabslam.core.errors import FabslamError
from fabslam.core.geometry import inverse, make_pose, rotation_angle
from fabslam.core.linalg import STRICT, is_positive_definite
from vo_frontend.bundle import (
    BAConfig,
    Observations,
    StereoIntrinsics,
    bundle_adjust,
    pose_information,
    reprojection_errors,
)
from vo_frontend.features import match_binary
from vo_frontend.keyframes import Keyframe
from vo_frontend.verify.core import (
    ACCEPTED_REASON,
    Verification,
    VerifyConfig,
    ransac_seeds,
    sanity_reason,
    spread_reason,
    usac_params,
)

logger = logging.getLogger(__name__)

# Huber threshold (in sigmas) of the joint refinement: the observations are RANSAC inliers
# already, and at 3 sigma only ~3 % of good 3-D stereo residuals are down-weighted (at the
# VO's 2 sigma it would be ~26 %, which would bias the information low).
_BA_HUBER_SIGMAS = 3.0
# LM iterations of that refinement: it starts from the PnP pose and stereo points, a few
# steps from the optimum; it stops earlier on a relative cost decrease below 1e-6.
_BA_ITERATIONS = 10


def verify_stereo(
    query: Keyframe,
    match: Keyframe,
    camera: StereoCamera,
    config: VerifyConfig | None = None,
    rng: np.random.Generator | None = None,
) -> Verification:
    """Verify a loop between two stereo keyframes and measure their relative pose.

    Args:
        query: keyframe b (the current one); needs `points_c`.
        match: keyframe a (the place recognised); needs `points_c`.
        camera: the rectified stereo camera both keyframes were made with (the baseline
            turns stored depths back into right-image observations for the information).
        config: thresholds.
        rng: source of the RANSAC seeds; a fixed seed (0) when omitted, so a pair always gets
            the same answer.

    Returns:
        The verification; when accepted, T_a_b is metric (m) and information is 6x6 for
        T_a_b * Exp(xi), rotation first.

    Raises:
        FabslamError: if a keyframe has no depth or the camera is not a StereoCamera.
    """
    cfg = config or VerifyConfig()
    if not isinstance(camera, StereoCamera):
        raise FabslamError("verify_stereo needs a StereoCamera (its baseline models depth noise)")
    if query.points_c is None or match.points_c is None:  # written out so mypy narrows both
        kf = query if query.points_c is None else match
        raise FabslamError(f"verify_stereo: keyframe {kf.id} has no points_c (monocular?)")
    seeds = ransac_seeds(rng, 2)
    K = camera.left.K
    pairs = match_binary(query.descriptors, match.descriptors, cfg.ratio, cfg.max_hamming)
    n = len(pairs)

    def reject(reason: str, inliers: int = 0, rmse: float = float("nan")) -> Verification:
        logger.debug("loop %d<-%d rejected: %s", match.id, query.id, reason)
        return Verification(match.id, query.id, False, reason, n, inliers, rmse)

    if n < cfg.min_inliers:
        return reject(f"too few matches ({n} < {cfg.min_inliers})")
    iq, jm = pairs[:, 0], pairs[:, 1]
    P_a = match.points_c[jm]
    P_b = query.points_c[iq]
    uv_b = query.keypoints[iq].astype(np.float64)
    uv_a = match.keypoints[jm].astype(np.float64)
    max_depth = camera.fb / cfg.min_disparity_px
    if cfg.max_depth_m is not None:
        max_depth = min(max_depth, cfg.max_depth_m)
    has_a = _usable_depth(P_a, max_depth)
    has_b = _usable_depth(P_b, max_depth)

    # Forward: query pixels against the match's 3-D points gives T_b_a.
    n_fwd = int(has_a.sum())
    if n_fwd < cfg.min_inliers:
        return reject(f"too few matches with depth in the match keyframe ({n_fwd} < "
                      f"{cfg.min_inliers})")
    fwd = _pnp(P_a[has_a], uv_b[has_a], K, cfg, seeds[0])
    k_fwd = 0 if fwd is None else int(fwd[1].sum())
    if fwd is None or k_fwd < cfg.min_inliers:
        return reject(f"too few PnP inliers ({k_fwd} < {cfg.min_inliers}, of {n_fwd} matches "
                      f"with depth)", k_fwd)
    if k_fwd < cfg.min_inlier_ratio * n_fwd:
        return reject(f"PnP inlier ratio {k_fwd / n_fwd:.2f} < {cfg.min_inlier_ratio:.2f} "
                      f"({k_fwd} of {n_fwd})", k_fwd)
    # PnP of the match keyframe's points in the query image: T_b_a.
    T_b_a_fwd = fwd[0]

    # Reverse: match pixels against the query's 3-D points gives T_a_b directly.
    n_rev = int(has_b.sum())
    rev = _pnp(P_b[has_b], uv_a[has_b], K, cfg, seeds[1]) if n_rev >= cfg.min_inliers else None
    k_rev = 0 if rev is None else int(rev[1].sum())
    if rev is None or k_rev < cfg.min_inliers:
        return reject(f"too few reverse PnP inliers ({k_rev} < {cfg.min_inliers}, of {n_rev} "
                      f"matches with depth in the query)", k_fwd)
    dT = T_b_a_fwd @ rev[0]
    d_m = float(np.linalg.norm(dT[:3, 3]))
    d_deg = float(np.degrees(rotation_angle(dT[:3, :3])))
    if d_m > cfg.max_disagreement_m or d_deg > cfg.max_disagreement_deg:
        return reject(f"forward/backward pose disagree by {d_m:.2f} m / {d_deg:.1f} deg "
                      f"(limits {cfg.max_disagreement_m} m / {cfg.max_disagreement_deg} deg)",
                      k_fwd)

    # Joint two-view stereo refinement on every correspondence either direction accepted.
    inl = np.zeros(n, bool)
    inl[np.flatnonzero(has_a)[fwd[1]]] = True
    inl[np.flatnonzero(has_b)[rev[1]]] = True
    intr = StereoIntrinsics.from_camera(camera)
    ba_cfg = BAConfig(sigma_px=cfg.sigma_px, huber_px=_BA_HUBER_SIGMAS, iterations=_BA_ITERATIONS)
    T_c_w = np.stack([np.eye(4), T_b_a_fwd])
    fixed = np.array([True, False])
    idx = np.flatnonzero(inl)
    for _ in range(3):
        obs, p_w = _two_view_problem(idx, uv_a, uv_b, P_a, P_b, has_a, has_b, T_c_w[1], camera)
        T_c_w, p_w, _, _ = bundle_adjust(T_c_w, p_w, obs, intr, fixed, ba_cfg)
        worst = np.zeros(len(idx))
        np.maximum.at(worst, obs.lm_idx, reprojection_errors(T_c_w, p_w, obs, intr))
        if np.all(worst <= cfg.ransac_px):
            break
        idx = idx[worst <= cfg.ransac_px]
        if len(idx) < cfg.min_inliers:
            return reject(f"too few inliers after refinement ({len(idx)} < "
                          f"{cfg.min_inliers})", len(idx))
    else:
        obs, p_w = _two_view_problem(idx, uv_a, uv_b, P_a, P_b, has_a, has_b, T_c_w[1], camera)
        T_c_w, p_w, _, _ = bundle_adjust(T_c_w, p_w, obs, intr, fixed, ba_cfg)
    k = len(idx)
    err = reprojection_errors(T_c_w, p_w, obs, intr)
    # RMS per pixel coordinate: stereo observations have 3 (u, v, u_right), mono ones 2.
    n_coords = 2 * len(err) + int(np.isfinite(obs.uvr[:, 2]).sum())
    rmse = float(np.sqrt(np.sum(err**2) / n_coords)) if len(err) else float("nan")
    narrow = spread_reason(uv_a[idx], uv_b[idx], camera.left, cfg)
    if narrow:
        return reject(narrow, k, rmse)
    T_a_b = inverse(T_c_w[1])
    limit = sanity_reason(T_a_b, cfg, metric=True)
    if limit:
        return reject(limit, k, rmse)
    info = pose_information(T_c_w, p_w, obs, intr, fixed, ba_cfg)
    if not is_positive_definite(info, STRICT):
        return reject("degenerate geometry: pose information not positive definite", k, rmse)
    return Verification(match.id, query.id, True, ACCEPTED_REASON, n, k, rmse, T_a_b, info)


def _two_view_problem(
    idx: np.ndarray,
    uv_a: np.ndarray,
    uv_b: np.ndarray,
    P_a: np.ndarray,
    P_b: np.ndarray,
    has_a: np.ndarray,
    has_b: np.ndarray,
    T_b_a: np.ndarray,
    camera: StereoCamera,
) -> tuple[Observations, np.ndarray]:
    """Observations of the selected correspondences in pose 0 (a) and pose 1 (b), landmarks
    in frame a (from a's depth where it has one, else from b's, moved by T_a_b)."""
    m = len(idx)
    T_a_b = inverse(T_b_a)
    p_a = np.where(has_a[idx, None], P_a[idx],
                   np.nan_to_num(P_b[idx]) @ T_a_b[:3, :3].T + T_a_b[:3, 3])

    def uvr(uv: np.ndarray, P: np.ndarray, has: np.ndarray) -> np.ndarray:
        with np.errstate(invalid="ignore", divide="ignore"):
            u_right = np.where(has[idx], uv[idx, 0] - camera.fb / P[idx, 2], np.nan)
        return np.column_stack([uv[idx], u_right])

    obs = Observations(
        np.repeat([0, 1], m),
        np.tile(np.arange(m), 2),
        np.concatenate([uvr(uv_a, P_a, has_a), uvr(uv_b, P_b, has_b)]),
    )
    return obs, p_a


def _pnp(
    P_obj: np.ndarray, uv: np.ndarray, K: np.ndarray, cfg: VerifyConfig, seed: int
) -> tuple[np.ndarray, np.ndarray] | None:
    """USAC PnP, then Levenberg-Marquardt on the inliers and a re-gate at ransac_px.

    Returns:
        (4, 4) T_cam_obj and the (N,) bool inlier mask, or None when no pose was found.
    """
    if len(P_obj) < 6:
        return None
    params = usac_params(cfg.ransac_px, cfg, seed)
    P_obj = np.ascontiguousarray(P_obj, dtype=np.float64)
    uv = np.ascontiguousarray(uv, dtype=np.float64)
    dist = np.zeros(5)
    try:
        found, _, rvec, tvec, inl = cv2.solvePnPRansac(P_obj, uv, K, dist, params=params)
    except cv2.error:
        return None
    if not found or inl is None or len(inl) < 6:
        return None
    mask = np.zeros(len(P_obj), bool)
    mask[inl.ravel()] = True
    for _ in range(2):
        rvec, tvec = cv2.solvePnPRefineLM(P_obj[mask], uv[mask], K, dist, rvec, tvec)
        R, _ = cv2.Rodrigues(rvec)
        p_c = P_obj @ R.T + tvec.ravel()
        with np.errstate(invalid="ignore", divide="ignore"):
            proj = p_c[:, :2] / p_c[:, 2:3] * np.diag(K)[:2] + K[:2, 2]
        new = (p_c[:, 2] > 0) & (np.linalg.norm(proj - uv, axis=1) <= cfg.ransac_px)
        if new.sum() < 6:
            return None
        if np.array_equal(new, mask):
            break
        mask = new
    return make_pose(R, tvec.ravel()), mask


def _usable_depth(P: np.ndarray, max_depth_m: float) -> np.ndarray:
    """(N,) rows of (N, 3) points with a finite, positive depth up to max_depth_m."""
    with np.errstate(invalid="ignore"):
        return np.all(np.isfinite(P), axis=1) & (P[:, 2] > 0) & (P[:, 2] <= max_depth_m)


__all__ = ["verify_stereo"]
