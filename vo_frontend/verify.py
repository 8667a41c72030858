"""Geometric verification of a place match between two keyframes.

FAB-MAP proposes "keyframe b (the query) shows the place of keyframe a (the match)"; this
module checks the claim with geometry and, when it holds, measures the relative pose that the
pose graph uses as a loop edge (a = match, b = query, T_a_b = pose of the query's cam0 in the
match's cam0 frame, so that ``p_in_a = T_a_b @ p_in_b``).

Stereo keyframes (both with `points_c`):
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

Monocular keyframes: essential matrix (USAC RANSAC) + cheirality (`recoverPose`), a homography
degeneracy test (a dominant plane takes the homography's pose instead), Gauss-Newton
refinement of the Sampson error over rotation and translation direction. The translation
comes back with unit norm, the information has (near) zero weight along it and the result is
marked ``scale_free``; see `Verification.with_scale`.

Information matrices are 6x6 in GTSAM order (rotation rad, then translation m) for the right
perturbation T_a_b * Exp(xi), the convention of `vo_frontend.keyframes`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import cv2
import numpy as np

from fabslam.core import linalg
from fabslam.core.camera import PinholeCamera, StereoCamera
from fabslam.core.errors import ConfigError, FabslamError
from fabslam.core.geometry import inverse, make_pose, rotation_angle, so3_exp
from fabslam.core.linalg import STRICT, is_positive_definite
from fabslam.core.sim3 import sim_exp, sim_inverse, sim_parts, sim_transform, similarity_fit
from vo_frontend.bundle import (
    BAConfig,
    Observations,
    StereoIntrinsics,
    bundle_adjust,
    pose_information,
    reprojection_errors,
)
from vo_frontend.features import match_binary
from vo_frontend.keyframes import Keyframe, check_information

logger = logging.getLogger(__name__)

# The reason text of an accepted verification, as loops.csv has always written it.
ACCEPTED_REASON = "ok"

# Huber threshold (in sigmas) of the joint refinement: the observations are RANSAC inliers
# already, and at 3 sigma only ~3 % of good 3-D stereo residuals are down-weighted (at the
# VO's 2 sigma it would be ~26 %, which would bias the information low).
_BA_HUBER_SIGMAS = 3.0
# LM iterations of that refinement: it starts from the PnP pose and stereo points, a few
# steps from the optimum; it stops earlier on a relative cost decrease below 1e-6.
_BA_ITERATIONS = 10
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


@dataclass(frozen=True)
class VerifyConfig:
    """Thresholds of geometric verification.

    Attributes:
        ratio: Lowe ratio bound of ORB matching (best / second-best Hamming distance).
        max_hamming: largest accepted Hamming distance (of 256 bits), `match_binary`'s
            default, between ORB-SLAM's strict (50) and loose (100) bounds.
        min_inliers: fewest inliers (and matches) for an accepted loop. 30: ORB-SLAM asks for
            20 Sim3 RANSAC inliers and 40 after guided matching, VINS-Mono for 25 PnP inliers.
            On the shared TUM fr2/desk frames the true revisits reach 73 (1-10) and ~70 (5-6)
            essential-matrix inliers here, the worst different pair (2-3) 22, so 30 leaves
            margin on both sides; 30 well-spread points also condition a 6-DoF pose well.
        min_inlier_ratio: fewest inliers per candidate match (matches with depth for PnP);
            a true revisit explains a large share of the ratio-test survivors, a coincidental
            consensus among hundreds of wrong matches explains few.
        ransac_px: PnP RANSAC inlier threshold and final inlier gate on each reprojection
            residual (px); 2 px is the VO's tracking threshold.
        epipolar_px: essential-matrix RANSAC threshold on the point-to-epipolar-line
            distance (px), a 1-D error, hence half of ransac_px.
        ransac_iterations: RANSAC iterations at most (USAC stops earlier once confident):
            for 99.9 % confidence a 4-point PnP sample at a 25 % inlier ratio needs ~1800
            draws, a 5-point essential-matrix sample at 40 % ~700.
        ransac_confidence: RANSAC confidence.
        sigma_px: pixel noise of a keypoint (px) used for the information matrix. ORB/FAST
            positions are good to ~0.3-0.5 px, but errors are correlated across views; 1 px
            keeps the loop information honest, as the VO's `BAConfig.sigma_px`.
        min_disparity_px: triangulated points with a smaller disparity (deeper than
            f b / min_disparity_px) are not used. The reprojection error a disparity error
            causes in the other view is t * sigma_d / b whatever the depth (t the offset
            between the keyframes), so depth itself does not hurt RANSAC; but at small
            disparities the first-order depth model behind the information fails (sigma_d/d
            is not small) and a one-pixel stereo mismatch is a large depth error. 4 px: 12 %
            depth error at 0.5 px disparity noise; 95 m on KITTI (f b = 380 px m), 12 m on
            EuRoC (f b = 50 px m).
        max_depth_m: optional absolute depth limit (m) on top of min_disparity_px, None for
            none.
        min_spread: smallest fraction of the image covered by the inliers (area of the box
            spanning the 5th-95th percentiles of u and v, in both keyframes). Inliers bunched
            into one small patch (a poster, a sign, a logo seen elsewhere) are a classic
            false-positive cause and condition the pose badly. 3 % is a box of 1/6 x 1/6 of
            the image; true TUM fr2/desk revisits measure 4 % (5-6) to 27 % (1-10).
        max_disagreement_m, max_disagreement_deg: largest difference between the forward and
            the reverse PnP pose (stereo). Loop PnP with tens of inliers is good to a few cm
            and a fraction of a degree, aliasing gives metres and degrees.
        max_homography_ratio: monocular only; if a homography explains more than this share
            of the essential-matrix inliers, the scene is (nearly) planar or the motion a pure
            rotation and the essential matrix rests on the off-plane minority: its solution,
            hence the rotation, is ambiguous (ORB-SLAM switches to a homography when
            S_H / (S_H + S_F) > 0.45). On the shared TUM fr2/desk frames the clean revisit 1-10
            measures 0.38 and the desk-dominated 5-6 0.72, whose essential-matrix rotation
            then varies from 3 to 50 deg between RANSAC seeds. Such pairs take the pose
            of the homography's decomposition instead (`_verify_homography`).
        max_translation_m: optional sanity limit on |t_a_b| (m, stereo), None for none.
        max_rotation_deg: optional sanity limit on the relative rotation (deg), None for none.
    """

    ratio: float = 0.8
    max_hamming: int = 64
    min_inliers: int = 30
    min_inlier_ratio: float = 0.2
    ransac_px: float = 2.0
    epipolar_px: float = 1.0
    ransac_iterations: int = 2000
    ransac_confidence: float = 0.999
    sigma_px: float = 1.0
    min_disparity_px: float = 4.0
    max_depth_m: float | None = None
    min_spread: float = 0.03
    max_disagreement_m: float = 0.3
    max_disagreement_deg: float = 2.0
    max_homography_ratio: float = 0.6
    max_translation_m: float | None = None
    max_rotation_deg: float | None = None

    def __post_init__(self) -> None:
        if not 0 < self.ratio <= 1:
            raise ConfigError(f"VerifyConfig.ratio must be in (0, 1], found {self.ratio}")
        if not 0 < self.max_hamming <= 256:
            raise ConfigError(
                f"VerifyConfig.max_hamming must be in (0, 256], found {self.max_hamming}"
            )
        if self.min_inliers < 6:
            raise ConfigError(
                f"VerifyConfig.min_inliers must be >= 6 (a pose needs more than a minimal "
                f"sample), found {self.min_inliers}"
            )
        if not 0 <= self.min_inlier_ratio <= 1:
            raise ConfigError(
                f"VerifyConfig.min_inlier_ratio must be in [0, 1], found {self.min_inlier_ratio}"
            )
        if not 0 <= self.min_spread <= 1:
            raise ConfigError(f"VerifyConfig.min_spread must be in [0, 1], found {self.min_spread}")
        if not 0 < self.ransac_confidence < 1:
            raise ConfigError(
                f"VerifyConfig.ransac_confidence must be in (0, 1), found {self.ransac_confidence}"
            )
        if self.ransac_iterations < 1:
            raise ConfigError(
                f"VerifyConfig.ransac_iterations must be >= 1, found {self.ransac_iterations}"
            )
        positive = {
            "ransac_px": self.ransac_px,
            "epipolar_px": self.epipolar_px,
            "sigma_px": self.sigma_px,
            "min_disparity_px": self.min_disparity_px,
            "max_disagreement_m": self.max_disagreement_m,
            "max_disagreement_deg": self.max_disagreement_deg,
            "max_homography_ratio": self.max_homography_ratio,
        }
        for name in ("max_depth_m", "max_translation_m", "max_rotation_deg"):
            value = getattr(self, name)
            if value is not None:
                positive[name] = value
        for name, value in positive.items():
            if not (np.isfinite(value) and value > 0):
                raise ConfigError(f"VerifyConfig.{name} must be finite and > 0, found {value}")


@dataclass(frozen=True)
class Verification:
    """Outcome of verifying one candidate loop (a = match keyframe, b = query keyframe).

    Attributes:
        a: id of the match keyframe (the earlier place).
        b: id of the query keyframe.
        accepted: whether the loop passed every check.
        reason: `ACCEPTED_REASON` ("ok"), or why it was rejected (with the numbers): text for
            people and loops.csv; code decides on `accepted`.
        matches: ORB matches after the ratio and mutual tests.
        inliers: geometric inliers of the final estimate (0 if none was made).
        rmse_px: RMS reprojection residual of the inliers per pixel coordinate (px; stereo:
            u, v and right u of every observation; mono: Sampson distance), comparable to
            the keypoint noise; NaN if no estimate was made.
        T_a_b: (4, 4) pose of the query's cam0 in the match's cam0 (p_in_a = T_a_b @ p_in_b),
            metric for stereo, unit-norm translation for mono; None when rejected.
        information: (6, 6) inverse covariance of the right perturbation T_a_b * Exp(xi),
            xi = (rotation rad, translation m), GTSAM order; None when rejected.
        scale_free: True for monocular results: the translation's length is unknown and the
            information carries (almost) nothing along its direction.
        scale: for a Sim(3) result (`verify_sim3`), the scale s of the similarity
            S_a_b = [[s R, t], [0, 1]] (R, t those of T_a_b; p_in_a = s R p_in_b + t, each
            point in its keyframe's VO unit); the information is then 7x7, tangent
            (rotation, translation, log-scale). None for rigid results.
    """

    a: int
    b: int
    accepted: bool
    reason: str
    matches: int
    inliers: int
    rmse_px: float
    T_a_b: np.ndarray | None = None
    information: np.ndarray | None = None
    scale_free: bool = False
    scale: float | None = None

    def __post_init__(self) -> None:
        what = f"Verification {self.a}<-{self.b}"
        if self.accepted != (self.reason == ACCEPTED_REASON):
            raise FabslamError(f"{what}: reason must be 'ok' exactly when accepted")
        if self.accepted:
            if self.T_a_b is None or self.information is None:
                raise FabslamError(f"{what}: an accepted loop needs T_a_b and information")
            T = np.asarray(self.T_a_b, dtype=np.float64)
            if T.shape != (4, 4) or not np.all(np.isfinite(T)):
                raise FabslamError(f"{what}: T_a_b must be a finite 4x4 pose")
            object.__setattr__(self, "T_a_b", T)
            if self.scale is not None:
                if not (np.isfinite(self.scale) and self.scale > 0):
                    raise FabslamError(f"{what}: scale must be finite and > 0, found "
                                       f"{self.scale}")
                info7 = np.asarray(self.information, dtype=np.float64)
                if info7.shape != (7, 7):
                    raise FabslamError(f"{what}: a Sim(3) result needs a 7x7 information, "
                                       f"found {info7.shape}")
                object.__setattr__(self, "information", linalg.check_information(
                    info7, f"{what}: information matrix", STRICT))
            else:
                object.__setattr__(self, "information",
                                   check_information(self.information, what))

    def with_scale(self, distance_m: float) -> Verification:
        """A scale-free (monocular) result turned into a metric loop edge of a given length.

        The backend knows the distance between the two keyframes only from its current
        estimate (or another sensor). Scaling the unit translation to ``distance_m`` makes a
        direction error of delta rad a metric error of ``distance_m * delta``, so the
        translation rows and columns of the information divide by ``distance_m``. The
        information along the translation direction stays (almost) zero: use the edge as a
        BetweenFactor whose length is free, and re-derive it when the distance estimate moves
        a lot (or, better, use a rotation + bearing factor with the unit-scale result).

        Args:
            distance_m: assumed distance between the two keyframes (m), > 0.

        Returns:
            A copy with ``|t_a_b| = distance_m`` and the matching information.
        """
        if not self.accepted or not self.scale_free:
            raise FabslamError("with_scale applies to accepted scale-free (monocular) results")
        assert self.T_a_b is not None and self.information is not None  # accepted: both set
        if not (np.isfinite(distance_m) and distance_m > 0):
            raise FabslamError(f"with_scale: distance must be finite and > 0, found {distance_m}")
        T = self.T_a_b.copy()
        T[:3, 3] *= distance_m / np.linalg.norm(T[:3, 3])
        S = np.diag([1.0, 1.0, 1.0, 1.0 / distance_m, 1.0 / distance_m, 1.0 / distance_m])
        return replace(self, T_a_b=T, information=S @ self.information @ S)


def verify(
    query: Keyframe,
    match: Keyframe,
    camera: PinholeCamera | StereoCamera,
    config: VerifyConfig | None = None,
    rng: np.random.Generator | None = None,
) -> Verification:
    """Verify with the stereo path when both keyframes have depth and the camera is stereo,
    else with the monocular path (see `verify_stereo`, `verify_mono`)."""
    if (
        isinstance(camera, StereoCamera)
        and query.points_c is not None
        and match.points_c is not None
    ):
        return verify_stereo(query, match, camera, config, rng)
    return verify_mono(query, match, camera, config, rng)


# ---- stereo ---------------------------------------------------------------------------------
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
    seeds = _seeds(rng, 2)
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
    narrow = _spread_reason(uv_a[idx], uv_b[idx], camera.left, cfg)
    if narrow:
        return reject(narrow, k, rmse)
    T_a_b = inverse(T_c_w[1])
    limit = _sanity(T_a_b, cfg, metric=True)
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
    params = _usac(cfg.ransac_px, cfg, seed)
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


# ---- monocular ------------------------------------------------------------------------------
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
    seeds = _seeds(rng, 2)
    pairs = match_binary(query.descriptors, match.descriptors, cfg.ratio, cfg.max_hamming)
    n = len(pairs)

    def reject(reason: str, inliers: int = 0, rmse: float = float("nan")) -> Verification:
        logger.debug("loop %d<-%d rejected: %s", match.id, query.id, reason)
        return Verification(match.id, query.id, False, reason, n, inliers, rmse, scale_free=True)

    if n < cfg.min_inliers:
        return reject(f"too few matches ({n} < {cfg.min_inliers})")
    uv_b = np.ascontiguousarray(query.keypoints[pairs[:, 0]], dtype=np.float64)
    uv_a = np.ascontiguousarray(match.keypoints[pairs[:, 1]], dtype=np.float64)
    dist = np.zeros(5)
    try:
        E, mask = cv2.findEssentialMat(
            uv_a, uv_b, K, K, dist, dist, _usac(cfg.epipolar_px, cfg, seeds[0])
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
    H_params = _usac(_HOMOGRAPHY_TO_EPIPOLAR * cfg.epipolar_px, cfg, seeds[1])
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
    k = int(final.sum())
    rmse = float(np.sqrt(np.mean(r[final] ** 2))) if k else float("nan")
    if k < cfg.min_inliers:
        return reject(f"too few inliers after refinement ({k} < {cfg.min_inliers})", k, rmse)
    narrow = _spread_reason(uv_a[final], uv_b[final], cam, cfg)
    if narrow:
        return reject(narrow, k, rmse)
    limit = _sanity(T_a_b, cfg, metric=False)
    if limit:
        return reject(limit, k, rmse)
    info = _mono_information(T_a_b, uv_a[final], uv_b[final], K, cfg.sigma_px)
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
                      "pure rotation: no translation direction", k_e)
    sols.sort(key=lambda x: -x[0])
    if sols[0][0] < _MIN_OFF_PLANE or (len(sols) > 1
                                        and sols[1][0] >= _PLANE_AMBIGUITY * sols[0][0]):
        # Two physical decompositions explain about as many correspondences: the pose is
        # one of two, and a loop edge must not guess (ORB-SLAM's initialiser refuses such a
        # homography the same way).
        return reject(f"dominant plane ({int(h_inl.sum())} of {k_e} inliers): pose ambiguous "
                      f"between its decompositions ({sols[0][0]} vs "
                      f"{sols[1][0] if len(sols) > 1 else 0} off-plane epipolar inliers)",
                      int(h_inl.sum()))
    T_a_b = sols[0][2]
    r = _sampson_px(T_a_b, uv_a, uv_b, K)
    # The inliers are the homography's (its RANSAC gate is the epipolar one scaled to a 2-D
    # transfer error): the pose from one decomposition is not refined, so an epipolar gate
    # at 1 px would judge the decomposition's rounding, not the correspondences.
    final = h_inl
    k = int(final.sum())
    rmse = float(np.sqrt(np.mean(r[final] ** 2))) if k else float("nan")
    if k < cfg.min_inliers:
        return reject(f"too few inliers of the plane's pose ({k} < {cfg.min_inliers})", k, rmse)
    narrow = _spread_reason(uv_a[final], uv_b[final], cam, cfg)
    if narrow:
        return reject(narrow, k, rmse)
    limit = _sanity(T_a_b, cfg, metric=False)
    if limit:
        return reject(limit, k, rmse)
    info = _mono_information(T_a_b, uv_a[final], uv_b[final], K, cfg.sigma_px)
    return Verification(match.id, query.id, True, "ok", n, k, rmse, T_a_b, info, scale_free=True)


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


# ---- monocular, with scale (Sim(3)) ---------------------------------------------------------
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
    gen = np.random.default_rng(_seeds(rng, 1)[0])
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
    narrow = _spread_reason(uv_a[final], uv_b[final], cam, cfg)
    if narrow:
        return reject(narrow, k, rmse)
    R, t, s = sim_parts(S_ab)
    T_a_b = make_pose(R, t)
    limit = _sanity(T_a_b, cfg, metric=False)
    if limit:
        return reject(limit, k, rmse)
    J = _sim3_jacobian(S_ab, P_a[final], P_b[final], uv_a[final], uv_b[final], K)
    info = J.T @ J / cfg.sigma_px**2
    return Verification(match.id, query.id, True, ACCEPTED_REASON, n, k, rmse, T_a_b,
                        0.5 * (info + info.T), scale=float(s))


# ---- shared ---------------------------------------------------------------------------------
def _seeds(rng: np.random.Generator | None, n: int) -> list[int]:
    rng = np.random.default_rng(0) if rng is None else rng
    return [int(s) for s in rng.integers(0, 2**31 - 1, size=n)]


def _usac(threshold_px: float, cfg: VerifyConfig, seed: int) -> cv2.UsacParams:
    """USAC settings: OpenCV's RANSAC draws from a process-global generator, USAC takes a seed
    (reproducible without touching global state)."""
    params = cv2.UsacParams()
    params.threshold = threshold_px
    params.confidence = cfg.ransac_confidence
    params.maxIterations = cfg.ransac_iterations
    params.randomGeneratorState = seed
    return params


def _usable_depth(P: np.ndarray, max_depth_m: float) -> np.ndarray:
    """(N,) rows of (N, 3) points with a finite, positive depth up to max_depth_m."""
    with np.errstate(invalid="ignore"):
        return np.all(np.isfinite(P), axis=1) & (P[:, 2] > 0) & (P[:, 2] <= max_depth_m)


def _spread(uv: np.ndarray, camera: PinholeCamera) -> float:
    """Fraction of the image covered by the 5th-95th percentile box of the pixels (robust to
    a few stray inliers far from a cluster)."""
    if len(uv) < 2:
        return 0.0
    lo, hi = np.percentile(uv, [5.0, 95.0], axis=0)
    return float((hi[0] - lo[0]) * (hi[1] - lo[1]) / (camera.width * camera.height))


def _spread_reason(
    uv_a: np.ndarray, uv_b: np.ndarray, camera: PinholeCamera, cfg: VerifyConfig
) -> str:
    """Empty string, or the reason the inliers (N, 2) of either image cover too little of it."""
    spread = min(_spread(uv_a, camera), _spread(uv_b, camera))
    if spread < cfg.min_spread:
        return (f"inliers spread over {100 * spread:.0f}% of the image (< "
                f"{100 * cfg.min_spread:.0f}%)")
    return ""


def _sanity(T_a_b: np.ndarray, cfg: VerifyConfig, metric: bool) -> str:
    """Empty string, or the reason the relative pose exceeds the configured limits."""
    deg = float(np.degrees(rotation_angle(T_a_b[:3, :3])))
    if cfg.max_rotation_deg is not None and deg > cfg.max_rotation_deg:
        return f"relative rotation {deg:.1f} deg exceeds the limit {cfg.max_rotation_deg} deg"
    dist = float(np.linalg.norm(T_a_b[:3, 3]))
    if metric and cfg.max_translation_m is not None and dist > cfg.max_translation_m:
        return f"relative translation {dist:.2f} m exceeds the limit {cfg.max_translation_m} m"
    return ""


__all__ = ["Verification", "VerifyConfig", "verify", "verify_mono", "verify_sim3", "verify_stereo"]
