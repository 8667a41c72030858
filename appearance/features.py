"""Local descriptors for place recognition: SIFT or RootSIFT from OpenCV.

Pure: grayscale images in, float32 descriptor arrays out. Loading images from disk is the
caller's job (the CLI uses the dataset readers' loader), which keeps this package free of I/O.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Literal, get_args

import cv2
import numpy as np

from fabslam.core.errors import ConfigError

logger = logging.getLogger(__name__)

DescriptorKind = Literal["sift", "rootsift"]
DESCRIPTOR_KINDS: tuple[DescriptorKind, ...] = get_args(DescriptorKind)
DESCRIPTOR_DIM = 128


@dataclass(frozen=True)
class FeatureConfig:
    """How descriptors are extracted.

    Attributes:
        kind: "sift" (raw OpenCV SIFT) or "rootsift" (L1-normalised, element-wise square root:
            Arandjelovic & Zisserman 2012; Euclidean distance then compares like the Hellinger
            kernel, which clusters and matches better than raw SIFT).
        max_features: keep at most this many keypoints per image (the strongest).
        contrast_threshold: SIFT's DoG contrast threshold (OpenCV default 0.04).
        max_side: images whose longer side exceeds this (px) are downscaled first, so that
            a 1226x370 KITTI frame and a 640x480 TUM frame yield comparable feature scales;
            None keeps the native size.
    """

    kind: DescriptorKind = "rootsift"
    max_features: int = 1000
    contrast_threshold: float = 0.04
    max_side: int | None = None

    def __post_init__(self) -> None:
        if self.kind not in DESCRIPTOR_KINDS:
            raise ConfigError(
                f"descriptor kind: expected one of {DESCRIPTOR_KINDS}, found {self.kind!r}"
            )
        if self.max_features < 1:
            raise ConfigError(f"max_features: expected >= 1, found {self.max_features}")
        if not self.contrast_threshold > 0:
            raise ConfigError(
                f"contrast_threshold: expected > 0, found {self.contrast_threshold}"
            )
        if self.max_side is not None and self.max_side < 16:
            raise ConfigError(f"max_side: expected >= 16 px or None, found {self.max_side}")


def root_sift(descriptors: np.ndarray) -> np.ndarray:
    """RootSIFT: L1-normalise each row, then take the element-wise square root.

    Args:
        descriptors: (N, 128) non-negative SIFT descriptors.

    Returns:
        (N, 128) float32, each row of unit L2 norm (all-zero rows stay zero).
    """
    d = np.asarray(descriptors, dtype=np.float32)
    l1 = d.sum(axis=1, keepdims=True)
    return np.sqrt(d / np.maximum(l1, np.float32(1e-12)), dtype=np.float32)


def extract_descriptors(image: np.ndarray, config: FeatureConfig | None = None) -> np.ndarray:
    """Detect keypoints and describe them.

    Args:
        image: (H, W) uint8 grayscale (a (H, W, 3) BGR image is converted).
        config: extraction settings (defaults: RootSIFT, 1000 features).

    Returns:
        (N, 128) float32 descriptors, N <= config.max_features (N = 0 for a blank image).
    """
    config = config or FeatureConfig()
    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    if img.ndim != 2:
        raise ConfigError(f"expected a (H, W) grayscale image, found shape {img.shape}")
    if img.dtype != np.uint8:
        img = np.clip(img, 0, 255).astype(np.uint8)
    if config.max_side is not None and max(img.shape) > config.max_side:
        s = config.max_side / max(img.shape)
        size = (max(1, round(img.shape[1] * s)), max(1, round(img.shape[0] * s)))
        img = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
    sift = cv2.SIFT.create(
        nfeatures=config.max_features, contrastThreshold=config.contrast_threshold
    )
    _, desc = sift.detectAndCompute(img, None)
    if desc is None:
        return np.zeros((0, DESCRIPTOR_DIM), dtype=np.float32)
    # OpenCV may return a few more than nfeatures when responses tie.
    desc = np.asarray(desc[: config.max_features], dtype=np.float32)
    return root_sift(desc) if config.kind == "rootsift" else desc
