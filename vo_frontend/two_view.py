"""Two-view geometry of a monocular camera: relative pose and structure with a degeneracy
check, and triangulation.

`two_view_init` fits an essential matrix and a homography (RANSAC) and refuses the pair when
the homography explains the matches as well as the epipolar geometry (ORB-SLAM's score ratio
`R_H = S_H / (S_H + S_F)`): rotation-dominant motion or a planar scene, where the pose from E
is unreliable. Otherwise the pose is recovered from E, the inliers triangulated, and both
refined by a two-view bundle adjustment.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from fabslam.core.errors import ConfigError
from fabslam.core.geometry import inverse, make_pose, transform_points
from vo_frontend.bundle import BAConfig, Observations, StereoIntrinsics, bundle_adjust


@dataclass(frozen=True)
class TwoViewConfig:
    """Settings of `two_view_init`.

    Attributes:
        ransac_px: RANSAC inlier threshold of E and H (px).
        homography_ratio: ORB-SLAM's model selection threshold on S_H / (S_H + S_F) (0.45
            in Mur-Artal et al. 2015).
        min_points: triangulated points a usable pair needs.
        min_parallax_deg: smallest angle between the two rays of a triangulated point; below
            it depth is too uncertain (1 degree, ORB-SLAM's initialisation value).
        ba: the two-view bundle adjustment's settings.
    """

    ransac_px: float = 2.0
    homography_ratio: float = 0.45
    min_points: int = 60
    min_parallax_deg: float = 1.0
    ba: BAConfig = field(default_factory=BAConfig)

    def __post_init__(self) -> None:
        if self.ransac_px <= 0 or self.min_parallax_deg <= 0:
            raise ConfigError("TwoViewConfig: ransac_px and min_parallax_deg must be > 0")
        if not 0 < self.homography_ratio < 1 or self.min_points < 8:
            raise ConfigError("TwoViewConfig: homography_ratio in (0, 1), min_points >= 8")


def _chi2_score(err2: np.ndarray, sigma2: float, threshold: float) -> float:
    """ORB-SLAM's model score: sum of (threshold - e^2/sigma^2) over inliers."""
    e = err2 / sigma2
    return float(np.sum(np.where(e < threshold, threshold - e, 0.0)))


def _epipolar_err2(F: np.ndarray, uv_a: np.ndarray, uv_b: np.ndarray) -> np.ndarray:
    """Symmetric squared distances (px^2) of both points to the other's epipolar line."""
    ha = np.column_stack([uv_a, np.ones(len(uv_a))])
    hb = np.column_stack([uv_b, np.ones(len(uv_b))])
    lb = ha @ F.T  # lines in b
    la = hb @ F  # lines in a
    num = np.sum(hb * lb, axis=1) ** 2
    return num / np.maximum(lb[:, 0] ** 2 + lb[:, 1] ** 2, 1e-12) + num / np.maximum(
        la[:, 0] ** 2 + la[:, 1] ** 2, 1e-12
    )


def _transfer_err2(H: np.ndarray, uv_a: np.ndarray, uv_b: np.ndarray) -> np.ndarray:
    """Symmetric squared transfer errors (px^2) of a homography b ~ H a."""
    def apply(M: np.ndarray, uv: np.ndarray) -> np.ndarray:
        h = np.column_stack([uv, np.ones(len(uv))]) @ M.T
        return h[:, :2] / np.where(np.abs(h[:, 2:]) > 1e-12, h[:, 2:], 1e-12)

    Hinv = np.linalg.inv(H)
    return np.sum((apply(H, uv_a) - uv_b) ** 2, axis=1) + np.sum(
        (apply(Hinv, uv_b) - uv_a) ** 2, axis=1
    )


def triangulate(
    T_a_w: np.ndarray, T_b_w: np.ndarray, uv_a: np.ndarray, uv_b: np.ndarray, K: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Triangulate matched pixels of two views (linear, then checked).

    Args:
        T_a_w, T_b_w: (4, 4) world-to-camera poses of the views.
        uv_a, uv_b: (N, 2) pixels (px).
        K: (3, 3) intrinsics.

    Returns:
        p_w (N, 3) points in w, and the parallax angle of each point's two rays (N,) (deg);
        points behind either camera get NaN parallax.
    """
    if len(uv_a) == 0:
        return np.empty((0, 3)), np.empty(0)
    P_a = K @ T_a_w[:3]
    P_b = K @ T_b_w[:3]
    X = cv2.triangulatePoints(P_a, P_b, uv_a.T.astype(np.float64), uv_b.T.astype(np.float64))
    w = X[3]
    p_w = (X[:3] / np.where(np.abs(w) > 1e-12, w, 1e-12)).T
    c_a = inverse(T_a_w)[:3, 3]
    c_b = inverse(T_b_w)[:3, 3]
    ra, rb = p_w - c_a, p_w - c_b
    cosang = np.sum(ra * rb, axis=1) / np.maximum(
        np.linalg.norm(ra, axis=1) * np.linalg.norm(rb, axis=1), 1e-12
    )
    ang = np.degrees(np.arccos(np.clip(cosang, -1.0, 1.0)))
    z_a = transform_points(T_a_w, p_w)[:, 2]
    z_b = transform_points(T_b_w, p_w)[:, 2]
    ang = np.where((z_a > 0) & (z_b > 0) & np.isfinite(p_w).all(axis=1), ang, np.nan)
    return p_w, ang


@dataclass(frozen=True)
class TwoViewInit:
    """A two-view initialisation.

    Attributes:
        T_b_a: (4, 4) pose of view a in view b's camera frame... i.e. x_b = T_b_a x_a, with
            |t| = 1 (the scale unit of the segment).
        p_a: (N, 3) triangulated points in view a's frame.
        inliers: (N,) indices into the matches given.
        reason: "ok", or why the pair was refused.
        score_ratio: S_H / (S_H + S_F).
    """

    T_b_a: np.ndarray
    p_a: np.ndarray
    inliers: np.ndarray
    reason: str
    score_ratio: float


def two_view_init(
    uv_a: np.ndarray, uv_b: np.ndarray, K: np.ndarray, cfg: TwoViewConfig, seed: int = 0
) -> TwoViewInit:
    """Relative pose and structure of two views from matched pixels, with a degeneracy check.

    Args:
        uv_a, uv_b: (N, 2) matched pixels (px).
        K: (3, 3) intrinsics.
        cfg: settings (RANSAC threshold, model selection, minimum points and parallax).
        seed: RANSAC seed (OpenCV's RNG), so results repeat.

    Returns:
        The initialisation; `reason` != "ok" when the pair must not be used.
    """
    empty = TwoViewInit(np.eye(4), np.empty((0, 3)), np.empty(0, np.int64), "", float("nan"))
    if len(uv_a) < cfg.min_points:
        return replace(empty, reason=f"{len(uv_a)} matches < {cfg.min_points}")
    a = uv_a.astype(np.float64)
    b = uv_b.astype(np.float64)
    cv2.setRNGSeed(seed)
    E, mask_e = cv2.findEssentialMat(a, b, K, cv2.RANSAC, 0.999, cfg.ransac_px)
    H, _ = cv2.findHomography(a, b, cv2.RANSAC, cfg.ransac_px)
    if E is None or H is None or E.shape != (3, 3):
        return replace(empty, reason="no two-view model")
    Kinv = np.linalg.inv(K)
    F = Kinv.T @ E @ Kinv
    # ORB-SLAM's chi-square thresholds at 95 %: 5.99 (2 dof, homography), 3.84 (1 dof, F),
    # both scored against the homography's 5.99 so the two scores are comparable.
    sigma2 = (cfg.ransac_px / 2.0) ** 2
    s_h = _chi2_score(_transfer_err2(H, a, b) / 2.0, sigma2, 5.99)
    err_f = _epipolar_err2(F, a, b) / 2.0
    s_f = _chi2_score(np.where(err_f / sigma2 < 3.84, err_f, np.inf), sigma2, 5.99)
    ratio = s_h / max(s_h + s_f, 1e-12)
    if ratio > cfg.homography_ratio:
        return replace(empty, reason=f"homography explains the motion (S_H ratio {ratio:.2f})",
                       score_ratio=ratio)
    n_good, R, t, mask_p = cv2.recoverPose(E, a, b, K, mask=mask_e.copy())
    inl = np.flatnonzero(mask_p.ravel() > 0)
    T_b_a = make_pose(R, t.ravel() / max(float(np.linalg.norm(t)), 1e-12))
    p_a, ang = triangulate(np.eye(4), T_b_a, a[inl], b[inl], K)
    ok = np.isfinite(ang) & (ang >= cfg.min_parallax_deg)
    if ok.sum() < cfg.min_points:
        return replace(empty, reason=f"{int(ok.sum())} points with parallax >= "
                       f"{cfg.min_parallax_deg} deg < {cfg.min_points}", score_ratio=ratio)
    T_b_a, p_a = _refine_two_view(T_b_a, p_a[ok], a[inl[ok]], b[inl[ok]], K, cfg.ba)
    return TwoViewInit(T_b_a, p_a, inl[ok], "ok", ratio)


def _refine_two_view(
    T_b_a: np.ndarray, p_a: np.ndarray, uv_a: np.ndarray, uv_b: np.ndarray, K: np.ndarray,
    ba: BAConfig,
) -> tuple[np.ndarray, np.ndarray]:
    """Two-view bundle adjustment of a minimal-sample solution (view a fixed), then the
    baseline rescaled to 1: the essential matrix of the best RANSAC sample is not refined,
    and its few tenths of a degree would seed the segment's drift."""
    intr = StereoIntrinsics(K[0, 0], K[1, 1], K[0, 2], K[1, 2], 0.0)
    n = len(p_a)
    nan = np.full((n, 1), np.nan)
    obs = Observations(np.repeat([0, 1], n), np.tile(np.arange(n), 2),
                       np.vstack([np.hstack([uv_a, nan]), np.hstack([uv_b, nan])]))
    T_c_w, p, _, _ = bundle_adjust(np.stack([np.eye(4), T_b_a]), p_a, obs, intr,
                                   np.array([True, False]), replace(ba, iterations=10))
    d = float(np.linalg.norm(T_c_w[1, :3, 3]))
    if not np.isfinite(d) or d <= 0:
        return T_b_a, p_a
    return make_pose(T_c_w[1, :3, :3], T_c_w[1, :3, 3] / d), p / d
