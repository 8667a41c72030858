"""Pinhole and rectified-stereo camera models built from a calibration.

Camera axes: x right, y down, z forward (the OpenCV / KITTI convention). Pixel coordinates
(u, v) have their origin at the centre of the top-left pixel.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fabslam.core.errors import CalibrationError
from fabslam.core.limits import MAX_BASELINE_M, MAX_FOCAL_PER_PX


@dataclass(frozen=True)
class PinholeCamera:
    """An undistorted pinhole camera.

    Attributes:
        fx, fy: focal lengths (px).
        cx, cy: principal point (px).
        width, height: image size (px).
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        vals = (self.fx, self.fy, self.cx, self.cy)
        if not all(np.isfinite(v) for v in vals) or self.fx <= 0 or self.fy <= 0:
            raise CalibrationError(
                f"PinholeCamera: focal lengths must be finite and positive, found fx={self.fx} "
                f"fy={self.fy}"
            )
        if self.width <= 0 or self.height <= 0:
            raise CalibrationError(
                f"PinholeCamera: image size must be positive, found {self.width}x{self.height}"
            )
        side = max(self.width, self.height)
        if max(self.fx, self.fy) > MAX_FOCAL_PER_PX * side:
            raise CalibrationError(
                f"PinholeCamera: focal length fx={self.fx:g} fy={self.fy:g} px is more than "
                f"{MAX_FOCAL_PER_PX:g} x the image side ({side} px): not a camera calibration"
            )
        if abs(self.cx) > 10 * self.width or abs(self.cy) > 10 * self.height:
            raise CalibrationError(
                f"PinholeCamera: principal point ({self.cx:g}, {self.cy:g}) px is far outside "
                f"the {self.width}x{self.height} image"
            )

    @property
    def K(self) -> np.ndarray:
        """(3, 3) intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def project(self, p_in_cam: np.ndarray) -> np.ndarray:
        """Project (N, 3) points in the camera frame (m) to (N, 2) pixels; z must be > 0."""
        p = np.asarray(p_in_cam, dtype=np.float64)
        z = p[:, 2]
        return np.stack([self.fx * p[:, 0] / z + self.cx, self.fy * p[:, 1] / z + self.cy], -1)

    def backproject(self, uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Lift (N, 2) pixels with (N,) depths along z (m) to (N, 3) points in the camera frame."""
        uv = np.asarray(uv, dtype=np.float64)
        z = np.asarray(depth, dtype=np.float64)
        x = (uv[:, 0] - self.cx) / self.fx * z
        y = (uv[:, 1] - self.cy) / self.fy * z
        return np.stack([x, y, z], axis=-1)


@dataclass(frozen=True)
class StereoCamera:
    """A rectified stereo pair: both cameras share `left`'s intrinsics; right is at +x baseline.

    Attributes:
        left: intrinsics of the (rectified) left camera, cam0.
        baseline_m: distance from cam0 to cam1 along cam0's x axis (m), > 0.
    """

    left: PinholeCamera
    baseline_m: float

    def __post_init__(self) -> None:
        if not np.isfinite(self.baseline_m) or not 0 < self.baseline_m <= MAX_BASELINE_M:
            raise CalibrationError(
                f"StereoCamera: baseline must be in (0, {MAX_BASELINE_M:g}] m, found "
                f"{self.baseline_m}"
            )

    @property
    def fb(self) -> float:
        """Focal length times baseline (px * m): depth z = fb / disparity."""
        return self.left.fx * self.baseline_m

    @property
    def T_cam0_cam1(self) -> np.ndarray:
        """(4, 4) pose of the right camera in the left camera frame."""
        T = np.eye(4)
        T[0, 3] = self.baseline_m
        return T

    def depth_from_disparity(self, disparity_px: np.ndarray) -> np.ndarray:
        """Depth z (m) of disparities (px, > 0)."""
        return self.fb / np.asarray(disparity_px, dtype=np.float64)

    @staticmethod
    def from_projections(P0: np.ndarray, P1: np.ndarray, width: int, height: int) -> StereoCamera:
        """Build from KITTI-style rectified 3x4 projection matrices P0 (left) and P1 (right).

        Raises:
            CalibrationError: if the matrices are not a rectified pair with positive baseline.
        """
        P0 = np.asarray(P0, dtype=np.float64)
        P1 = np.asarray(P1, dtype=np.float64)
        if P0.shape != (3, 4) or P1.shape != (3, 4):
            raise CalibrationError(f"expected 3x4 projections, found {P0.shape} and {P1.shape}")
        if not np.allclose(P0[:, :3], P1[:, :3], rtol=1e-6, atol=1e-6):
            raise CalibrationError("P0 and P1 have different intrinsics: not a rectified pair")
        fx = P0[0, 0]
        # P_i = K [I | t_i]: t0 is usually zero; the baseline is the x offset between them.
        baseline = (P0[0, 3] - P1[0, 3]) / fx
        cam = PinholeCamera(fx, P0[1, 1], P0[0, 2], P0[1, 2], width, height)
        return StereoCamera(cam, baseline)
