"""Geometric verification of a loop from 2-D matches alone (monocular; scale left free).

Essential matrix (USAC RANSAC) + cheirality (`recoverPose`), a homography degeneracy test (a
dominant plane takes the homography's pose instead), Gauss-Newton refinement of the Sampson
error over rotation and translation direction. The translation comes back with unit norm,
the information has (near) zero weight along it and the result is marked ``scale_free``;
see `Verification.with_scale`.
"""

from __future__ import annotations

import logging

import cv2
import numpy as np

from fabslam.core.camera import PinholeCamera, StereoCamera
from fabslam.core.geometry import inverse, make_pose, so3_exp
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

# Information given to the unobservable translation direction of a monocular result: a
# standard deviation of 1000 (units of the unit-norm translation), i.e. no constraint, while
# keeping the matrix positive definite for code that inverts it.
_SCALE_FREE_INFORMATION = 1e-6
# Transfer (2-D) vs point-to-line (1-D) error at equal chi-square confidence:
# sqrt(chi2_2dof(95 %) / chi2_1dof(95 %)) = sqrt(5.991 / 3.841) = 1.25 (as in ORB-SLAM's
# model selection).
_HOMOGRAPHY_TO_EPIPOLAR = 1.25
# Shortest translation-over-plane-distance |t|/d of a homography decomposition that still
# gives a direction: below it the two views differ by a rotation alone (1 % of the distance
# to the plane).
_MIN_PLANE_BASELINE = 0.01
# A homography's second-best decomposition may explain at most 0.75 of the off-plane
# correspondences the best one explains (ORB-SLAM's initialiser asks the same of its
# good-point counts), and the best at least 10 of them (fewer decide nothing: a few stray
# matches agree with any pose).
_PLANE_AMBIGUITY = 0.75
_MIN_OFF_PLANE = 10


def verify_mono(
    query: Keyframe,
    match: Keyframe,
    camera: PinholeCamera | StereoCamera,
    config: VerifyConfig | None = None,
    rng: np.random.Generator | None = None,
) -> Verification:
    """Verify a loop from 2-D matches alone; the translation's scale is left free.

    Args:
        query: keyframe b (keypoints and descriptors used; points_c ignored).
        match: keyframe a.
        camera: intrinsics of the images (a StereoCamera's left camera is used).
        config: thresholds.
        rng: source of the RANSAC seeds; a fixed seed (0) when omitted.

    Returns:
        The verification; when accepted, T_a_b has a unit-norm translation (the direction
        from a's centre towards b's, in frame a), ``scale_free`` is True and the information
        (GTSAM order, right perturbation) is rank 5 plus a negligible 1e-6 along the
        translation direction. Use `Verification.with_scale` for a metric edge.
    """
    cfg = config or VerifyConfig()
    cam = camera.left if isinstance(camera, StereoCamera) else camera
    K = cam.K
    seeds = ransac_seeds(rng, 2)
    pairs = match_binary(query.descriptors, match.descriptors, cfg.ratio, cfg.max_hamming)
    n = len(pairs)

    def reject(reason: str, inliers: int = 0, rmse: float = float("nan"),
               same_place: bool = False) -> Verification:
        logger.debug("loop %d<-%d rejected: %s", match.id, query.id, reason)
        return Verification(match.id, query.id, False, reason, n, inliers, rmse, scale_free=True,
                            same_place=same_place)

    if n < cfg.min_inliers:
        return reject(f"too few matches ({n} < {cfg.min_inliers})")
    uv_b = np.ascontiguousarray(query.keypoints[pairs[:, 0]], dtype=np.float64)
    uv_a = np.ascontiguousarray(match.keypoints[pairs[:, 1]], dtype=np.float64)
    dist = np.zeros(5)
    try:
        E, mask = cv2.findEssentialMat(
            uv_a, uv_b, K, K, dist, dist, usac_params(cfg.epipolar_px, cfg, seeds[0])
        )
    except cv2.error:
        E, mask = None, None
    if E is None or mask is None or E.shape[0] < 3:
        return reject(f"no essential matrix found ({n} matches)")
    inl = mask.ravel().astype(bool)
    k = int(inl.sum())
    if k < cfg.min_inliers:
        return reject(f"too few essential-matrix inliers ({k} < {cfg.min_inliers}, of {n} "
                      f"matches)", k)
    if k < cfg.min_inlier_ratio * n:
        return reject(f"essential-matrix inlier ratio {k / n:.2f} < "
                      f"{cfg.min_inlier_ratio:.2f} ({k} of {n})", k)
    H_params = usac_params(_HOMOGRAPHY_TO_EPIPOLAR * cfg.epipolar_px, cfg, seeds[1])
    try:
        _, h_mask = cv2.findHomography(uv_a[inl], uv_b[inl], H_params)
    except cv2.error:
        h_mask = None
    k_h = 0 if h_mask is None else int(h_mask.sum())
    if k_h > cfg.max_homography_ratio * k:
        # A dominant plane (or a pure rotation): the essential matrix is ambiguous, the
        # homography is not. Its pose (ORB-SLAM's homography path) replaces E's.
        return _verify_homography(query, match, cam, cfg, uv_a[inl], uv_b[inl],
                                  h_mask.ravel().astype(bool), n, k, reject)
    n_front, R, t, pose_mask = cv2.recoverPose(E[:3], uv_a, uv_b, K, mask=mask.copy())
    front = pose_mask.ravel().astype(bool)
    if int(n_front) < cfg.min_inliers:
        return reject(f"too few inliers in front of both cameras ({int(n_front)} < "
                      f"{cfg.min_inliers})", int(n_front))
    # recoverPose gives x_b = R x_a + t, i.e. T_b_a.
    T_a_b = inverse(make_pose(R, t.ravel() / np.linalg.norm(t)))
    T_a_b = _refine_sampson(T_a_b, uv_a[front], uv_b[front], K)
    r = _sampson_px(T_a_b, uv_a, uv_b, K)
    final = front & (np.abs(r) <= cfg.epipolar_px)
    return _judged_pose(query, match, cam, cfg, T_a_b, uv_a, uv_b, r, final, n, reject,
                        "too few inliers after refinement")


def _judged_pose(
    query: Keyframe, match: Keyframe, cam: PinholeCamera, cfg: VerifyConfig,
    T_a_b: np.ndarray, uv_a: np.ndarray, uv_b: np.ndarray, r: np.ndarray, final: np.ndarray,
    n: int, reject, too_few: str,
) -> Verification:
    """The checks every monocular pose passes last, from the essential matrix or from the
    plane's homography alike: enough inliers (`final`, (n,) bool; `r` their Sampson
    residuals, px), their spread in both images, the pose's sanity limits; then the rank-5
    information of the accepted, scale-free pose. `too_few` names the inlier set in the
    rejection."""
    k = int(final.sum())
    rmse = float(np.sqrt(np.mean(r[final] ** 2))) if k else float("nan")
    if k < cfg.min_inliers:
        return reject(f"{too_few} ({k} < {cfg.min_inliers})", k, rmse)
    narrow = spread_reason(uv_a[final], uv_b[final], cam, cfg)
    if narrow:
        return reject(narrow, k, rmse)
    limit = sanity_reason(T_a_b, cfg, metric=False)
    if limit:
        return reject(limit, k, rmse)
    info = _mono_information(T_a_b, uv_a[final], uv_b[final], cam.K, cfg.sigma_px)
    return Verification(
        match.id, query.id, True, ACCEPTED_REASON, n, k, rmse, T_a_b, info, scale_free=True
    )


def _verify_homography(
    query: Keyframe, match: Keyframe, cam: PinholeCamera, cfg: VerifyConfig,
    uv_a: np.ndarray, uv_b: np.ndarray, h_inl: np.ndarray, n: int, k_e: int, reject,
) -> Verification:
    """The monocular verification of a dominant-plane pair from its homography.

    H (a -> b) decomposes into up to four (R, t/d, normal) solutions (Malis & Vargas); the
    physical one sees the plane's inliers in front of both cameras (OpenCV's visible-points
    filter), and of those the one that explains the most essential-matrix inliers (the points
    off the plane decide) is kept, unless the second explains nearly as many. The pose then is
    checked like the essential-matrix one (inliers, spread, sanity); t/d too short to give
    a direction (a pure rotation) is rejected, since the edge would carry no translation.
    """
    K = cam.K
    a, b = uv_a[h_inl], uv_b[h_inl]
    k_h = int(h_inl.sum())
    # Without a pose the pair can still be the same place: a plane seen in both images by
    # as many inliers as any verification needs, inside an epipolar consensus (these
    # essential-matrix inliers, which passed the inlier-ratio test) spread as widely as
    # `_judged_pose` asks of a pose's inliers. TUM fr2/desk 5-6 is such a pair: a desk patch
    # of 45 inliers covering 1-3 % of the image, whose two decompositions explain 8 and 9
    # of the 22 off-plane points, while the essential matrix's rotation ranges over 3-22 deg
    # between RANSAC seeds (each explaining 59-67 of its 83 matches; all inliers: 4 %).
    plane_seen = k_h >= cfg.min_inliers and not spread_reason(uv_a, uv_b, cam, cfg)
    H, _ = cv2.findHomography(a, b, 0)
    if H is None:
        return reject(f"dominant plane ({int(h_inl.sum())} of {k_e} inliers): no homography",
                      k_e)
    count, Rs, ts, normals = cv2.decomposeHomographyMat(H, K)
    # The visibility test wants normalised camera coordinates (K^-1 applied), float32.
    pa = cv2.undistortPoints(a.reshape(-1, 1, 2), K, None).astype(np.float32)
    pb = cv2.undistortPoints(b.reshape(-1, 1, 2), K, None).astype(np.float32)
    keep = cv2.filterHomographyDecompByVisibleRefpoints(Rs, normals, pa, pb)
    sols = []
    for i in ([] if keep is None else [int(v) for v in keep.ravel()]):
        t = ts[i].ravel()
        if np.linalg.norm(t) < _MIN_PLANE_BASELINE:
            continue
        T_a_b = inverse(make_pose(Rs[i], t / np.linalg.norm(t)))
        # Points on the plane fit every decomposition exactly (they all induce H); only
        # the essential-matrix inliers off the plane tell the physical one apart.
        off = ~h_inl
        good = int(np.sum(np.abs(_sampson_px(T_a_b, uv_a[off], uv_b[off], K)) <= cfg.epipolar_px))
        sols.append((good, i, T_a_b))
    if not sols:
        return reject(f"dominant plane ({int(h_inl.sum())} of {k_e} inliers) seen under a "
                      "pure rotation: no translation direction", k_e, same_place=plane_seen)
    sols.sort(key=lambda x: -x[0])
    if sols[0][0] < _MIN_OFF_PLANE or (len(sols) > 1
                                        and sols[1][0] >= _PLANE_AMBIGUITY * sols[0][0]):
        # Two physical decompositions explain about as many correspondences: the pose is
        # one of two, and a loop edge must not guess (ORB-SLAM's initialiser refuses such a
        # homography the same way).
        return reject(f"dominant plane ({int(h_inl.sum())} of {k_e} inliers): pose ambiguous "
                      f"between its decompositions ({sols[0][0]} vs "
                      f"{sols[1][0] if len(sols) > 1 else 0} off-plane epipolar inliers)",
                      int(h_inl.sum()), same_place=plane_seen)
    T_a_b = sols[0][2]
    r = _sampson_px(T_a_b, uv_a, uv_b, K)
    # The inliers are the homography's (its RANSAC gate is the epipolar one scaled to a 2-D
    # transfer error): the pose from one decomposition is not refined, so an epipolar gate
    # at 1 px would judge the decomposition's rounding, not the correspondences.
    return _judged_pose(query, match, cam, cfg, T_a_b, uv_a, uv_b, r, h_inl, n, reject,
                        "too few inliers of the plane's pose")


def _perturb(T_a_b: np.ndarray, xi: np.ndarray) -> np.ndarray:
    """T_a_b * Exp(xi), xi = (omega, v), first order in v (as the bundle adjustment)."""
    R = T_a_b[:3, :3]
    return make_pose(R @ so3_exp(xi[:3]), T_a_b[:3, 3] + R @ xi[3:])


def _sampson_px(T_a_b: np.ndarray, uv_a: np.ndarray, uv_b: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(N,) signed Sampson distances (px) of the correspondences to the epipolar geometry.

    The Sampson distance is the first-order geometric distance of (uv_a, uv_b) to the
    correspondence variety; with pixel noise sigma on each coordinate its std is sigma.
    It is invariant to the translation's scale.
    """
    T_b_a = inverse(T_a_b)
    t = T_b_a[:3, 3]
    t_x = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    K_inv = np.linalg.inv(K)
    F = K_inv.T @ (t_x @ T_b_a[:3, :3]) @ K_inv
    xa = np.column_stack([uv_a, np.ones(len(uv_a))])
    xb = np.column_stack([uv_b, np.ones(len(uv_b))])
    Fxa = xa @ F.T
    Ftxb = xb @ F
    num = np.sum(xb * Fxa, axis=1)
    den = np.sqrt(Fxa[:, 0] ** 2 + Fxa[:, 1] ** 2 + Ftxb[:, 0] ** 2 + Ftxb[:, 1] ** 2)
    return num / np.maximum(den, 1e-12)


def _sampson_jacobian(
    T_a_b: np.ndarray, uv_a: np.ndarray, uv_b: np.ndarray, K: np.ndarray
) -> np.ndarray:
    """(N, 6) derivative of the Sampson distances w.r.t. the right perturbation of T_a_b,
    by central differences (the residual is smooth and cheap; 12 evaluations)."""
    h = 1e-6
    J = np.empty((len(uv_a), 6))
    for c in range(6):
        e = np.zeros(6)
        e[c] = h
        J[:, c] = (_sampson_px(_perturb(T_a_b, e), uv_a, uv_b, K)
                   - _sampson_px(_perturb(T_a_b, -e), uv_a, uv_b, K)) / (2 * h)
    return J


def _direction(T_a_b: np.ndarray) -> np.ndarray:
    """(6,) unit tangent vector that stretches the translation along itself."""
    d = np.zeros(6)
    d[3:] = T_a_b[:3, :3].T @ T_a_b[:3, 3]
    return d / np.linalg.norm(d)


def _refine_sampson(
    T_a_b: np.ndarray, uv_a: np.ndarray, uv_b: np.ndarray, K: np.ndarray, iterations: int = 10
) -> np.ndarray:
    """Gauss-Newton on the Sampson distances over rotation and translation direction."""
    cost = float(np.sum(_sampson_px(T_a_b, uv_a, uv_b, K) ** 2))
    for _ in range(iterations):
        r = _sampson_px(T_a_b, uv_a, uv_b, K)
        D = _direction(T_a_b)
        J = _sampson_jacobian(T_a_b, uv_a, uv_b, K)
        J = J - np.outer(J @ D, D)
        xi = -np.linalg.lstsq(J, r, rcond=None)[0]
        T_new = _perturb(T_a_b, xi - D * (xi @ D))
        T_new[:3, 3] /= np.linalg.norm(T_new[:3, 3])
        new_cost = float(np.sum(_sampson_px(T_new, uv_a, uv_b, K) ** 2))
        if new_cost >= cost:
            break
        converged = cost - new_cost < 1e-10 * cost
        T_a_b, cost = T_new, new_cost
        if converged:
            break
    return T_a_b


def _mono_information(
    T_a_b: np.ndarray, uv_a: np.ndarray, uv_b: np.ndarray, K: np.ndarray, sigma_px: float
) -> np.ndarray:
    """(6, 6) Gauss-Newton information of the Sampson distances, exactly rank 5 plus
    `_SCALE_FREE_INFORMATION` along the translation direction."""
    J = _sampson_jacobian(T_a_b, uv_a, uv_b, K)
    D = _direction(T_a_b)
    Pr = np.eye(6) - np.outer(D, D)
    info = Pr @ (J.T @ J) @ Pr / sigma_px**2 + _SCALE_FREE_INFORMATION * np.outer(D, D)
    return 0.5 * (info + info.T)


__all__ = ["verify_mono"]
