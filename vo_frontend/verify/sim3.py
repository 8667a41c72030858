"""Geometric verification of a monocular loop with the keyframes' landmarks: Sim(3).

As ORB-SLAM's Sim3Solver (see `verify_sim3`): the scale of the result is the ratio of the two
keyframes' VO units, what lets a closure correct the monocular scale drift.
"""

from __future__ import annotations

import logging

import numpy as np

from fabslam.core.camera import PinholeCamera, StereoCamera
from fabslam.core.geometry import make_pose
from fabslam.core.sim3 import sim_exp, sim_inverse, sim_parts, sim_transform, similarity_fit
from vo_frontend.features import match_binary
from vo_frontend.keyframes import Keyframe
from vo_frontend.verify.core import (
    ACCEPTED_REASON,
    Verification,
    VerifyConfig,
    ransac_seeds,
    sanity_reason,
    spread_reason,
)

logger = logging.getLogger(__name__)

# Reprojection chi2 of one point in both images at 99 % (4 dof: two pixels each), in units of
# sigma_px^2: the final inlier gate of the Sim(3) fit (ORB-SLAM's Sim3Solver gates each image
# at chi2(2) 99 % = 9.21 sigma^2).
_SIM3_GATE_CHI2 = 13.28
# Gauss-Newton steps of the 7-dof refinement (from the RANSAC fit, a few steps from the
# optimum; it stops earlier on a relative cost change below 1e-8).
_SIM3_REFINE_ITERATIONS = 10
# Step of the central-difference Jacobian in the tangent (rad, VO units, log-scale).
_SIM3_JACOBIAN_STEP = 1e-6


def _sim3_residuals(S_a_b: np.ndarray, P_a: np.ndarray, P_b: np.ndarray, uv_a: np.ndarray,
                    uv_b: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(n, 4) reprojection residuals (px) of the landmarks of b in a (S_a_b P_b against uv_a)
    and of those of a in b (S_a_b^-1 P_a against uv_b); a point behind a camera gets 1e6."""
    out = np.empty((len(P_a), 4))
    for cols, S, P, uv in ((slice(0, 2), S_a_b, P_b, uv_a),
                           (slice(2, 4), sim_inverse(S_a_b), P_a, uv_b)):
        q = sim_transform(S, P)
        z = q[:, 2]
        front = z > 1e-9
        zs = np.where(front, z, 1.0)
        proj = np.column_stack([K[0, 0] * q[:, 0] / zs + K[0, 2], K[1, 1] * q[:, 1] / zs + K[1, 2]])
        out[:, cols] = np.where(front[:, None], proj - uv, 1e6)
    return out


def _sim3_inlier_counts(S: np.ndarray, P_a: np.ndarray, P_b: np.ndarray, uv_a: np.ndarray,
                        uv_b: np.ndarray, K: np.ndarray, px: float) -> np.ndarray:
    """(H,) number of pairs that reproject within `px` in both images under each of the
    (H, 4, 4) hypotheses S_a_b (`_sim3_residuals` over a batch; a point behind a camera is
    no inlier)."""
    R, t, s = sim_parts(S)
    inv_s = 1.0 / s
    ok = np.ones((len(S), len(P_a)), bool)
    f, c = np.array([K[0, 0], K[1, 1]]), np.array([K[0, 2], K[1, 2]])
    # b's landmarks in a: s R p + t; a's in b: R^T (p - t) / s
    q_a = s[:, None, None] * np.einsum("hij,nj->hni", R, P_b) + t[:, None, :]
    q_b = inv_s[:, None, None] * np.einsum("hji,hnj->hni", R, P_a[None] - t[:, None, :])
    for q, uv in ((q_a, uv_a), (q_b, uv_b)):
        z = q[..., 2]
        front = z > 1e-9
        proj = f * q[..., :2] / np.where(front, z, 1.0)[..., None] + c
        ok &= front & np.all(np.abs(proj - uv[None]) <= px, axis=-1)
    return ok.sum(axis=1)


def _sim3_jacobian(S_a_b: np.ndarray, *args: np.ndarray) -> np.ndarray:
    """(4 n, 7) central-difference Jacobian of the residuals for S_a_b * Exp(xi)."""
    h = _SIM3_JACOBIAN_STEP
    cols = []
    for k in range(7):
        d = np.zeros(7)
        d[k] = h
        plus = _sim3_residuals(S_a_b @ sim_exp(d), *args).ravel()
        minus = _sim3_residuals(S_a_b @ sim_exp(-d), *args).ravel()
        cols.append((plus - minus) / (2 * h))
    return np.column_stack(cols)


def verify_sim3(
    query: Keyframe,
    match: Keyframe,
    camera: PinholeCamera | StereoCamera,
    config: VerifyConfig | None = None,
    rng: np.random.Generator | None = None,
) -> Verification:
    """Verify a monocular loop with the two keyframes' landmarks: a Sim(3) relative pose.

    As ORB-SLAM's Sim3Solver: ORB matches whose features both have a triangulated landmark
    (`Keyframe.landmarks_c`, each in its keyframe's VO unit) give 3-D-3D pairs; RANSAC over
    3-point similarity fits (Umeyama) counts the pairs that reproject within `ransac_px` in
    both images; the best fit is refined by Gauss-Newton on the inliers' reprojection errors
    in both images (landmarks held), and the inliers are gated at chi2(4) 99 %. The scale of
    the result is the ratio of the two keyframes' units: what lets a closure correct the
    monocular scale drift.

    Args:
        query: keyframe b (keypoints, descriptors and landmarks_c used).
        match: keyframe a.
        camera: intrinsics (a StereoCamera's left camera is used).
        config: thresholds (min_inliers, min_inlier_ratio over the pairs with landmarks,
            ransac_px, ransac_iterations, ransac_confidence, sigma_px, min_spread,
            max_rotation_deg).
        rng: source of the RANSAC samples; a fixed seed (0) when omitted.

    Returns:
        The verification; when accepted, T_a_b is the rigid part (rotation and translation
        in a's unit), `scale` the scale, the information 7x7 (rotation, translation,
        log-scale; right perturbation S_a_b * Exp(xi)) from the reprojection errors at
        `sigma_px`.
    """
    cfg = config or VerifyConfig()
    cam = camera.left if isinstance(camera, StereoCamera) else camera
    K = cam.K
    gen = np.random.default_rng(ransac_seeds(rng, 1)[0])
    pairs = match_binary(query.descriptors, match.descriptors, cfg.ratio, cfg.max_hamming)
    n = len(pairs)

    def reject(reason: str, inliers: int = 0, rmse: float = float("nan")) -> Verification:
        logger.debug("Sim(3) loop %d<-%d rejected: %s", match.id, query.id, reason)
        return Verification(match.id, query.id, False, reason, n, inliers, rmse)

    if query.landmarks_c is None or match.landmarks_c is None:
        return reject("no monocular landmarks in a keyframe (a Sim(3) closure needs them)")
    if n < cfg.min_inliers:
        return reject(f"too few matches ({n} < {cfg.min_inliers})")
    P_b = query.landmarks_c[pairs[:, 0]]
    P_a = match.landmarks_c[pairs[:, 1]]
    with np.errstate(invalid="ignore"):
        has = np.isfinite(P_a).all(1) & np.isfinite(P_b).all(1) & (P_a[:, 2] > 0) & (P_b[:, 2] > 0)
    m = int(has.sum())
    if m < cfg.min_inliers:
        return reject(f"too few matches with landmarks in both keyframes ({m} < "
                      f"{cfg.min_inliers}, of {n} matches)")
    P_a, P_b = P_a[has], P_b[has]
    uv_b = query.keypoints[pairs[has, 0]].astype(np.float64)
    uv_a = match.keypoints[pairs[has, 1]].astype(np.float64)
    args = (P_a, P_b, uv_a, uv_b, K)
    # RANSAC in batches of hypotheses, stopped adaptively at ransac_confidence.
    best_S, best_k, drawn, needed = np.eye(4), 0, 0, cfg.ransac_iterations
    while drawn < min(needed, cfg.ransac_iterations):
        h = min(200, cfg.ransac_iterations - drawn)
        sample = np.argsort(gen.random((h, m)), axis=1)[:, :3]
        S = similarity_fit(P_b[sample], P_a[sample])
        ok = np.isfinite(S).all((1, 2)) & (np.linalg.det(S[:, :3, :3]) > 0)
        counts = np.zeros(h, np.int64)
        counts[ok] = _sim3_inlier_counts(S[ok], P_a, P_b, uv_a, uv_b, K, cfg.ransac_px)
        j = int(np.argmax(counts))
        if counts[j] > best_k:
            best_S, best_k = S[j], int(counts[j])
            w = best_k / m
            needed = int(np.ceil(np.log(1 - cfg.ransac_confidence)
                                 / np.log(max(1 - w**3, 1e-12))))
        drawn += h
    if best_k < cfg.min_inliers:
        return reject(f"too few Sim(3) RANSAC inliers ({best_k} < {cfg.min_inliers}, of {m} "
                      f"matches with landmarks)", best_k)
    r = _sim3_residuals(best_S, *args)
    inl = np.all(np.abs(r) <= cfg.ransac_px, axis=1)
    S_ab = similarity_fit(P_b[inl], P_a[inl])
    if not np.isfinite(S_ab).all() or np.linalg.det(S_ab[:3, :3]) <= 0:
        S_ab = best_S
    gate = _SIM3_GATE_CHI2 * cfg.sigma_px**2
    cost = np.inf
    for _ in range(_SIM3_REFINE_ITERATIONS):
        r = _sim3_residuals(S_ab, *args)
        inl = np.sum(r**2, axis=1) <= gate
        if inl.sum() < 7:
            break
        sub = (P_a[inl], P_b[inl], uv_a[inl], uv_b[inl], K)
        J = _sim3_jacobian(S_ab, *sub)
        res = r[inl].ravel()
        new_cost = float(res @ res)
        step = np.linalg.lstsq(J, -res, rcond=None)[0]
        S_ab = S_ab @ sim_exp(step)
        if np.isfinite(cost) and abs(cost - new_cost) <= 1e-8 * cost:
            break
        cost = new_cost
    r = _sim3_residuals(S_ab, *args)
    final = np.sum(r**2, axis=1) <= gate
    k = int(final.sum())
    rmse = float(np.sqrt(np.mean(r[final] ** 2))) if k else float("nan")
    if k < cfg.min_inliers:
        return reject(f"too few inliers after refinement ({k} < {cfg.min_inliers})", k, rmse)
    if k < cfg.min_inlier_ratio * m:
        return reject(f"Sim(3) inlier ratio {k / m:.2f} < {cfg.min_inlier_ratio:.2f} ({k} of "
                      f"{m} matches with landmarks)", k, rmse)
    narrow = spread_reason(uv_a[final], uv_b[final], cam, cfg)
    if narrow:
        return reject(narrow, k, rmse)
    R, t, s = sim_parts(S_ab)
    T_a_b = make_pose(R, t)
    limit = sanity_reason(T_a_b, cfg, metric=False)
    if limit:
        return reject(limit, k, rmse)
    J = _sim3_jacobian(S_ab, P_a[final], P_b[final], uv_a[final], uv_b[final], K)
    info = J.T @ J / cfg.sigma_px**2
    return Verification(match.id, query.id, True, ACCEPTED_REASON, n, k, rmse, T_a_b,
                        0.5 * (info + info.T), scale=float(s))


__all__ = ["verify_sim3"]
