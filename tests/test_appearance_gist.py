"""The GIST-like global descriptor."""

from __future__ import annotations

import numpy as np
import pytest

from appearance.gist import GistConfig, gabor_bank, gist_descriptor
from fabslam.core.errors import ConfigError


def _stripes(vertical: bool, period: float = 8.0, size: int = 256) -> np.ndarray:
    x = np.arange(size)
    wave = 127.5 + 100 * np.sin(2 * np.pi * x / period)
    img = np.tile(wave, (size, 1)) if vertical else np.tile(wave[:, None], (1, size))
    return img.astype(np.uint8)


def test_shape_and_determinism() -> None:
    rng = np.random.default_rng(0)
    img = (rng.random((120, 160)) * 255).astype(np.uint8)
    g = gist_descriptor(img)
    assert g.shape == (512,) and g.dtype == np.float32 and np.all(g >= 0)
    assert np.array_equal(g, gist_descriptor(img))
    assert GistConfig().dim == 512


def test_orientation_selectivity() -> None:
    cfg = GistConfig()
    o = cfg.n_orientations
    per_channel = [gist_descriptor(_stripes(v)).reshape(cfg.n_scales, o, -1).mean(axis=(0, 2))
                   for v in (True, False)]
    # Vertical stripes vary along x: energy at orientation 0 (fx axis); horizontal at pi/2.
    assert int(np.argmax(per_channel[0])) == 0
    assert int(np.argmax(per_channel[1])) == o // 2


def test_similar_images_are_closer() -> None:
    rng = np.random.default_rng(1)
    a = (rng.random((96, 128)) * 255).astype(np.uint8)
    noisy = np.clip(a + rng.normal(0, 10, a.shape), 0, 255).astype(np.uint8)
    other = _stripes(True, size=128)

    def unit(x: np.ndarray) -> np.ndarray:
        return x / np.linalg.norm(x)

    ga, gn, go = (unit(gist_descriptor(i)) for i in (a, noisy, other))
    assert np.linalg.norm(ga - gn) < 0.5 * np.linalg.norm(ga - go)


def test_bank_and_config() -> None:
    bank = gabor_bank(64, 4, 8)
    assert bank.shape == (32, 64, 64) and bank[:, 0, 0].max() == 0.0
    with pytest.raises(ConfigError, match="multiple of grid"):
        GistConfig(size=130)
