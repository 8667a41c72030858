"""Dense depth of a rectified stereo pair by semi-global block matching (OpenCV SGBM).

Depth is z along cam0's optical axis, z = fx * baseline / disparity, so its error grows with
z squared (sigma_z = z^2 sigma_d / (fx b)); callers that fuse depth cut it at a range where
that error is acceptable (see backend.dense.fusion.FusionConfig.depth_max_m).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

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
        block_size: matching window (px, odd). 7: on towns 3 and 4 (true poses, fused F at
            0.2 m) 7 beat 5 and 3 (3 was worst: 0.884 vs 0.900 on town 3 in HH mode).
        uniqueness: best cost must beat the second best by this percentage. 15 (OpenCV's
            5-15): on town 3 5 / 10 / 15 gave F 0.893 / 0.901 / 0.914 (with the other values
            here), precision rising more than recall falls.
        speckle_window, speckle_range: remove disparity blobs smaller than the window (px)
            whose disparities vary by less than the range (px); OpenCV's suggested 50-200 / 1-2
            (range 1 was no better on town 3).
        lr_check: max left-right disagreement (px) before a pixel is invalidated.
        mode: OpenCV's cost aggregation: "sgbm" (5 directions), "hh" (all 8: the full
            Hirschmueller algorithm, about twice the CPU) or "3way". "hh": on town 3 the
            median depth error within 15 m fell from 0.106 m to 0.057 m.
        p1, p2: smoothness penalties per unit of window area (OpenCV's P1 = p1 * block^2).
            p1 8 is OpenCV's documented value for grey images; p2 96 rather than its 32: on
            towns 3 / 4 F 0.914 -> 0.918 / 0.892 -> 0.900 (128 the same within 0.002; p1 4 /
            p2 64 worse).
        edge_px: invalidate pixels where the disparities of their edge_window x edge_window
            neighbourhood span more than this (px), 0 = off: at depth edges the window
            straddles foreground and background and SGBM gives depths between the two. 1.0 px:
            the ground's own disparity gradient (baseline / camera height = 0.33 px a row, 0.65
            px over 3 rows) passes; 0.5 removed the far ground (town 3 F 0.79), 2.0 half the
            gain of 1.0 (0.894 vs 0.899 vs 0.886 without).
        edge_window: that neighbourhood (px, odd); 5 removed too much (town 3 F 0.63).
        median: median filter of the valid disparities (3 or 5 px; 0 = off); 5: town 3 / 4 F
            0.918 -> 0.922 / 0.900 -> 0.904.

    Every value was chosen on synthetic towns 3 and 4 (200 frames, every 3rd frame fused with
    true poses at 0.1 m voxels, F at 0.2 m against the exact static geometry within 15 m;
    `benchmarks/dense.py` reports seed 0, never used here). Before issue 12's second round
    (block 5, uniqueness 5, SGBM mode, p2 32, no edge or median filter) they gave F 0.886 /
    0.874; with these values 0.922 / 0.904.
    """

    min_depth_m: float = 3.0
    block_size: int = 7
    uniqueness: int = 15
    speckle_window: int = 100
    speckle_range: int = 2
    lr_check: int = 1
    mode: Literal["sgbm", "hh", "3way"] = "hh"
    p1: int = 8
    p2: int = 96
    edge_px: float = 1.0
    edge_window: int = 3
    median: int = 5

    def __post_init__(self) -> None:
        if self.mode not in ("sgbm", "hh", "3way"):
            raise ConfigError(f"SgbmConfig.mode must be 'sgbm', 'hh' or '3way', found "
                              f"{self.mode!r}")
        if not 0 < self.p1 < self.p2:
            raise ConfigError(f"SgbmConfig: need 0 < p1 < p2, found {self.p1}, {self.p2}")
        if not (math.isfinite(self.edge_px) and self.edge_px >= 0):
            raise ConfigError(f"SgbmConfig.edge_px must be >= 0, found {self.edge_px}")
        if self.median not in (0, 3, 5):
            raise ConfigError(f"SgbmConfig.median must be 0, 3 or 5, found {self.median}")
        if self.edge_window < 3 or self.edge_window % 2 == 0:
            raise ConfigError(f"SgbmConfig.edge_window must be odd and >= 3, found "
                              f"{self.edge_window}")
        if not (math.isfinite(self.min_depth_m) and self.min_depth_m > 0):
            raise ConfigError(f"SgbmConfig.min_depth_m must be > 0, found {self.min_depth_m}")
        if self.block_size < 1 or self.block_size % 2 == 0:
            raise ConfigError(f"SgbmConfig.block_size must be odd and >= 1, found "
                              f"{self.block_size}")


_MODES = {"sgbm": cv2.STEREO_SGBM_MODE_SGBM, "hh": cv2.STEREO_SGBM_MODE_HH,
          "3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY}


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
            P1=c.p1 * b * b, P2=c.p2 * b * b, disp12MaxDiff=c.lr_check,
            uniquenessRatio=c.uniqueness, speckleWindowSize=c.speckle_window,
            speckleRange=c.speckle_range, mode=_MODES[c.mode],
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
        c = self.config
        valid = disp > 0.5
        if c.edge_px > 0:
            # depth edges: SGBM's window straddles the foreground and background there and
            # gives disparities between the two (and fattens the foreground)
            kernel = np.ones((c.edge_window, c.edge_window), np.uint8)
            dd = np.where(valid, disp, 0.0).astype(np.float32)
            lo = cv2.erode(np.where(valid, disp, 1e4).astype(np.float32), kernel)
            hi = cv2.dilate(dd, kernel)
            valid &= (hi - lo) <= c.edge_px
        disp = np.where(valid, disp, 0.0).astype(np.float32)
        if c.median:
            # a median of the valid disparities (invalid ones count as 0 and invalidate the
            # pixels near holes whose median they pull down) removes SGBM's isolated outliers
            med = cv2.medianBlur(disp, c.median)
            disp = np.where(valid & (med > 0.5), med, 0.0)
        with np.errstate(divide="ignore"):
            depth = np.where(disp > 0.5, self._fb / disp, 0.0).astype(np.float32)
        return depth
