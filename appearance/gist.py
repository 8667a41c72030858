"""A GIST-like global descriptor (Oliva & Torralba 2001), as used by Yang & Wang for the hybrid
local+global likelihood.

The image is resized to a square, prefiltered (log intensity, high-pass, local contrast
normalisation, as in Oliva & Torralba's implementation), filtered in the frequency domain by a
bank of one-sided log-Gabor filters at `n_scales` scales x `n_orientations` orientations, and
the magnitude of each response is averaged over a `grid` x `grid` partition of the image:
4 x 8 x 16 = 512 numbers with the defaults.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from fabslam.core.errors import ConfigError


@dataclass(frozen=True)
class GistConfig:
    """Settings of the descriptor.

    Attributes:
        size: side (px) of the square the image is resized to (a multiple of grid).
        n_scales: filter scales; centre frequencies 0.25, 0.125, ... cycles/px.
        n_orientations: filter orientations over [0, pi).
        grid: cells per side of the pooling grid.
        prefilter_sigma: Gaussian sigma (px) of the prefilter's low-pass.
    """

    size: int = 128
    n_scales: int = 4
    n_orientations: int = 8
    grid: int = 4
    prefilter_sigma: float = 4.0

    def __post_init__(self) -> None:
        if self.grid < 1 or self.size < 16 or self.size % self.grid:
            raise ConfigError(
                f"GIST: size ({self.size}) must be >= 16 and a multiple of grid ({self.grid})"
            )
        if self.n_scales < 1 or self.n_orientations < 1:
            raise ConfigError("GIST: n_scales and n_orientations must be >= 1")
        if not self.prefilter_sigma > 0:
            raise ConfigError(f"GIST: prefilter_sigma must be > 0, found {self.prefilter_sigma}")

    @property
    def dim(self) -> int:
        return self.n_scales * self.n_orientations * self.grid * self.grid


@lru_cache(maxsize=8)
def gabor_bank(size: int, n_scales: int, n_orientations: int) -> np.ndarray:
    """Frequency-domain transfer functions of the filter bank.

    Args:
        size: filter side (px).
        n_scales, n_orientations: bank shape.

    Returns:
        (n_scales * n_orientations, size, size) float64, in np.fft.fft2 layout; scale-major.
    """
    f = np.fft.fftfreq(size)
    fx, fy = np.meshgrid(f, f)
    radius = np.hypot(fx, fy)
    angle = np.arctan2(fy, fx)
    radius[0, 0] = 1.0  # the DC term gets zero response below (log of 0 avoided)
    # One octave between scales; radial bandwidth ~0.55 octave (log-Gabor sigma ratio 0.65).
    sigma_r = np.log(0.65)
    sigma_t = np.pi / n_orientations / 1.2
    bank = np.empty((n_scales * n_orientations, size, size))
    for s in range(n_scales):
        fc = 0.25 / 2**s
        radial = np.exp(-(np.log(radius / fc) ** 2) / (2 * sigma_r**2))
        radial[0, 0] = 0.0
        for o in range(n_orientations):
            theta = np.pi * o / n_orientations
            d = np.angle(np.exp(1j * (angle - theta)))
            bank[s * n_orientations + o] = radial * np.exp(-(d**2) / (2 * sigma_t**2))
    return bank


def _prefilter(img: np.ndarray, sigma: float) -> np.ndarray:
    x = np.log1p(img.astype(np.float64))
    x = x - cv2.GaussianBlur(x, (0, 0), sigma)
    local = np.sqrt(cv2.GaussianBlur(x * x, (0, 0), sigma))
    return x / (local + 0.2 * local.mean() + 1e-9)


def gist_descriptor(image: np.ndarray, config: GistConfig | None = None) -> np.ndarray:
    """The GIST-like descriptor of one image.

    Args:
        image: (H, W) uint8 grayscale (or (H, W, 3) BGR).
        config: descriptor settings (default 512-d).

    Returns:
        (config.dim,) float32, ordered scale, orientation, grid row, grid column.
    """
    config = config or GistConfig()
    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    if img.ndim != 2:
        raise ConfigError(f"GIST: expected a (H, W) image, found shape {img.shape}")
    n = config.size
    x = cv2.resize(img.astype(np.float32), (n, n), interpolation=cv2.INTER_AREA)
    x = _prefilter(x, config.prefilter_sigma)
    spectrum = np.fft.fft2(x)
    bank = gabor_bank(n, config.n_scales, config.n_orientations)
    energy = np.abs(np.fft.ifft2(bank * spectrum[None]))
    g, c = config.grid, n // config.grid
    pooled = energy.reshape(bank.shape[0], g, c, g, c).mean(axis=(2, 4))
    return pooled.reshape(-1).astype(np.float32)
