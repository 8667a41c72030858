"""The records and shared checks of geometric verification (`vo_frontend.verify`).

`VerifyConfig` (thresholds), `Verification` (the outcome of one candidate loop, a = match,
b = query, T_a_b the query's cam0 in the match's cam0) and the checks every verifier runs:
RANSAC seeds and USAC settings, the inliers' spatial spread, the optional sanity limits.
The verifiers themselves are `vo_frontend.verify.stereo`, `.mono` and `.sim3`.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from fabslam.core import linalg
from fabslam.core.camera import PinholeCamera
from fabslam.core.errors import ConfigError, FabslamError
from fabslam.core.geometry import rotation_angle
from fabslam.core.linalg import STRICT
from vo_frontend.keyframes import check_information

# The reason text of an accepted verification, as loops.csv has always written it.
ACCEPTED_REASON = "ok"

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
        same_place: the matches agree with one rigid view of one scene: an accepted pose,
            or (monocular) a dominant plane's homography whose pose is two-fold ambiguous or
            a pure rotation. The images then show the same place although no loop edge can
            be made; place verification (`fabslam places --verify`) asks this, a pose graph
            asks `accepted`. None (the default) means `accepted`.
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
    same_place: bool | None = None

    def __post_init__(self) -> None:
        what = f"Verification {self.a}<-{self.b}"
        if self.same_place is None:
            object.__setattr__(self, "same_place", self.accepted)
        elif self.accepted and not self.same_place:
            raise FabslamError(f"{what}: an accepted loop is the same place")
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


# ---- shared checks -------------------------------------------------------------------------
def ransac_seeds(rng: np.random.Generator | None, n: int) -> list[int]:
    """`n` RANSAC seeds drawn from `rng` (a generator seeded 0 when None: a pair always
    gets the same answer)."""
    rng = np.random.default_rng(0) if rng is None else rng
    return [int(s) for s in rng.integers(0, 2**31 - 1, size=n)]


def usac_params(threshold_px: float, cfg: VerifyConfig, seed: int) -> cv2.UsacParams:
    """USAC settings: OpenCV's RANSAC draws from a process-global generator, USAC takes a seed
    (reproducible without touching global state)."""
    params = cv2.UsacParams()
    params.threshold = threshold_px
    params.confidence = cfg.ransac_confidence
    params.maxIterations = cfg.ransac_iterations
    params.randomGeneratorState = seed
    return params


def _spread(uv: np.ndarray, camera: PinholeCamera) -> float:
    """Fraction of the image covered by the 5th-95th percentile box of the pixels (robust to
    a few stray inliers far from a cluster)."""
    if len(uv) < 2:
        return 0.0
    lo, hi = np.percentile(uv, [5.0, 95.0], axis=0)
    return float((hi[0] - lo[0]) * (hi[1] - lo[1]) / (camera.width * camera.height))


def spread_reason(
    uv_a: np.ndarray, uv_b: np.ndarray, camera: PinholeCamera, cfg: VerifyConfig
) -> str:
    """Empty string, or the reason the inliers (N, 2) of either image cover too little of it."""
    spread = min(_spread(uv_a, camera), _spread(uv_b, camera))
    if spread < cfg.min_spread:
        return (f"inliers spread over {100 * spread:.0f}% of the image (< "
                f"{100 * cfg.min_spread:.0f}%)")
    return ""


def sanity_reason(T_a_b: np.ndarray, cfg: VerifyConfig, metric: bool) -> str:
    """Empty string, or the reason the relative pose exceeds the configured limits."""
    deg = float(np.degrees(rotation_angle(T_a_b[:3, :3])))
    if cfg.max_rotation_deg is not None and deg > cfg.max_rotation_deg:
        return f"relative rotation {deg:.1f} deg exceeds the limit {cfg.max_rotation_deg} deg"
    dist = float(np.linalg.norm(T_a_b[:3, 3]))
    if metric and cfg.max_translation_m is not None and dist > cfg.max_translation_m:
        return f"relative translation {dist:.2f} m exceeds the limit {cfg.max_translation_m} m"
    return ""


__all__ = [
    "ACCEPTED_REASON",
    "Verification",
    "VerifyConfig",
    "ransac_seeds",
    "sanity_reason",
    "spread_reason",
    "usac_params",
]
