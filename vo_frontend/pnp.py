"""Camera pose from 2D-3D matches: PnP RANSAC seeded with a predicted pose, then
Levenberg-Marquardt on the inliers (both VOs track with it)."""

from __future__ import annotations

import cv2
import numpy as np

from fabslam.core.geometry import make_pose


def pnp_pose(
    p_w: np.ndarray,
    uv: np.ndarray,
    K: np.ndarray,
    T_c_w_guess: np.ndarray,
    threshold_px: float,
    iterations: int,
    min_inliers: int,
) -> np.ndarray | None:
    """The world-to-camera pose that projects the points onto their pixels.

    Args:
        p_w: (N, 3) points in the world frame w (any unit; the pose's translation has it).
        uv: (N, 2) their pixels (px).
        K: (3, 3) intrinsics (undistorted pixels).
        T_c_w_guess: (4, 4) predicted world-to-camera pose (RANSAC's starting point).
        threshold_px: RANSAC inlier threshold (px).
        iterations: RANSAC iterations.
        min_inliers: fewer inliers than this is no pose.

    Returns:
        (4, 4) T_c_w, or None when RANSAC finds fewer than `min_inliers` inliers.
    """
    obj = np.ascontiguousarray(p_w, dtype=np.float64)
    img = np.ascontiguousarray(uv, dtype=np.float64)
    rvec, _ = cv2.Rodrigues(T_c_w_guess[:3, :3])
    tvec = T_c_w_guess[:3, 3].copy().reshape(3, 1)
    found, rvec, tvec, inl = cv2.solvePnPRansac(
        obj, img, K, None, rvec, tvec, useExtrinsicGuess=True,
        iterationsCount=iterations, reprojectionError=threshold_px,
        confidence=0.999, flags=cv2.SOLVEPNP_ITERATIVE,
    )
    if not found or inl is None or len(inl) < min_inliers:
        return None
    inl = inl.ravel()
    rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], K, None, rvec, tvec)
    R, _ = cv2.Rodrigues(rvec)
    return make_pose(R, tvec.ravel())
