"""Dense depth of a rectified stereo pair by semi-global block matching (OpenCV SGBM).

Depth is z along cam0's optical axis, z = fx * baseline / disparity, so its error grows with
z squared (sigma_z = z^2 sigma_d / (fx b)); callers that fuse depth cut it at a range where
that error is acceptable (see backend.dense.fusion.FusionConfig.depth_max_m).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from fabslam.core.camera import StereoCamera
from fabslam.core.errors import ConfigError, DatasetError


@dataclass(frozen=True)
class SgbmConfig:
    """Settings of the stereo matcher.

    Attributes:
        min_depth_m: nearest depth that must be matchable; sets the disparity range
            (fx b / min_depth rounded up to 16). 3 m: nearly everything a lane of the
            synthetic town (and of KITTI's streets) sees is farther; on the town (seed 1) 3 m
            matched more pixels than 2 m (the range is smaller) in 60 % of the time.
        block_size: matching window (px, odd). 5, the low end of OpenCV's suggested 3-11,
            keeps thin posts; 7, 9 and 11 were no more accurate on the town (seed 1).
        uniqueness: best cost must beat the second best by this percentage; 5 (the low end
            of OpenCV's 5-15) gave the town's fused cloud (seed 1) F 0.91 at 0.2 m vs 0.88 with
            10, at the same precision.
        speckle_window, speckle_range: remove disparity blobs smaller than the window (px)
            whose disparities vary by less than the range (px); OpenCV's suggested 50-200 / 1-2.
        lr_check: max left-right disagreement (px) before a pixel is invalidated.
    """

    min_depth_m: float = 3.0
    block_size: int = 5
    uniqueness: int = 5
    speckle_window: int = 100
    speckle_range: int = 2
    lr_check: int = 1

    def __post_init__(self) -> None:
        if not (math.isfinite(self.min_depth_m) and self.min_depth_m > 0):
            raise ConfigError(f"SgbmConfig.min_depth_m must be > 0, found {self.min_depth_m}")
        if self.block_size < 1 or self.block_size % 2 == 0:
            raise ConfigError(f"SgbmConfig.block_size must be odd and >= 1, found "
                              f"{self.block_size}")


class StereoDepth:
    """Depth images from rectified stereo pairs of one camera."""

    def __init__(self, camera: StereoCamera, config: SgbmConfig | None = None) -> None:
        self.camera = camera
        self.config = config or SgbmConfig()
        c = self.config
        fb = camera.left.fx * camera.baseline_m
        n_disp = int(16 * math.ceil(fb / c.min_depth_m / 16.0))
        self.n_disp = max(16, min(n_disp, 16 * (camera.left.width // 32)))
        b = c.block_size
        self._sgbm = cv2.StereoSGBM.create(
            minDisparity=0, numDisparities=self.n_disp, blockSize=b,
            # OpenCV's documented penalties for a grey image: 8 and 32 times the window area
            P1=8 * b * b, P2=32 * b * b, disp12MaxDiff=c.lr_check,
            uniquenessRatio=c.uniqueness, speckleWindowSize=c.speckle_window,
            speckleRange=c.speckle_range, mode=cv2.STEREO_SGBM_MODE_SGBM,
        )
        self._fb = fb

    def __call__(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """Depth of cam0's pixels.

        Args:
            left, right: (H, W) uint8 rectified images of cam0 and cam1.

        Returns:
            (H, W) float32 depth z (m) in cam0; 0 where no disparity was found.

        Raises:
            DatasetError: the images do not match the calibration.
        """
        cam = self.camera.left
        for name, img in (("left", left), ("right", right)):
            if img.shape[:2] != (cam.height, cam.width):
                raise DatasetError(f"stereo depth: {name} image is {img.shape[1]}x{img.shape[0]},"
                                   f" calibration says {cam.width}x{cam.height}")
        # SGBM leaves the leftmost numDisparities columns unmatched; padding both images on
        # the left lets those pixels match whatever part of their range lies in the right image
        n = self.n_disp
        lp = cv2.copyMakeBorder(left, 0, 0, n, 0, cv2.BORDER_CONSTANT, value=0)
        rp = cv2.copyMakeBorder(right, 0, 0, n, 0, cv2.BORDER_CONSTANT, value=0)
        disp = self._sgbm.compute(lp, rp)[:, n:].astype(np.float32) / 16.0
        with np.errstate(divide="ignore"):
            depth = np.where(disp > 0.5, self._fb / disp, 0.0).astype(np.float32)
        return depth
