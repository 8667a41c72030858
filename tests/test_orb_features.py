"""ORB keypoints at their pyramid level's pixel centres (`vo_frontend.features`).

Regression for issue 11's refinement finding: OpenCV reports a level-L ORB keypoint at
x_L * 1.2^L while its level image is round(W / 1.2^L) wide, so positions of the upper levels
were up to 0.7 px off the corners they were found on (the VO's re-matching, loop
verification and the pycolmap refinement all used them).
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy.spatial import cKDTree

from vo_frontend.features import orb_features, orb_level_pixels


def _corner_image(rng: np.random.Generator, width: int = 1226, height: int = 370,
                  ss: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """A noisy image of bright rectangles on a dark ground, rendered at 8x8 samples a pixel,
    and their corners (C, 2) in the camera model's pixel-centre convention."""
    big = np.full((height * ss, width * ss), 60.0)
    corners = []
    for _ in range(220):
        w, h = rng.uniform(25, 70, 2)
        x0, y0 = rng.uniform(5, width - 80), rng.uniform(5, height - 80)
        a, b = round((x0 + 0.5) * ss), round((x0 + w + 0.5) * ss)
        c, d = round((y0 + 0.5) * ss), round((y0 + h + 0.5) * ss)
        big[c:d, a:b] = rng.uniform(150, 230)
        corners += [(x / ss - 0.5, y / ss - 0.5) for x in (a, b) for y in (c, d)]
    img = big.reshape(height, ss, width, ss).mean(axis=(1, 3)) + rng.normal(0, 2, (height, width))
    return np.clip(img, 0, 255).astype(np.uint8), np.array(corners)


def test_orb_keypoints_at_their_pyramid_level_pixel_centres() -> None:
    errors: dict[tuple[int, str], list[np.ndarray]] = {}
    for seed in range(6):
        img, corners = _corner_image(np.random.default_rng(seed))
        kps = cv2.ORB.create(3000, scaleFactor=1.2, nlevels=8).detect(img, None)
        raw = np.array([k.pt for k in kps], np.float64)
        level = np.array([k.octave for k in kps])
        fixed = orb_level_pixels(raw, level, img.shape[1], img.shape[0])
        assert np.array_equal(fixed[level == 0], raw[level == 0])
        tree = cKDTree(corners)
        for lv in range(8):
            for name, uv in (("raw", raw[level == lv]), ("fixed", fixed[level == lv])):
                d, i = tree.query(uv, distance_upper_bound=1.2 ** lv + 1)
                ok = np.isfinite(d)
                errors.setdefault((lv, name), []).append(uv[ok] - corners[i[ok]])
    mean = {key: np.concatenate(e).mean(axis=0) for key, e in errors.items()}
    # FAST's own offset on the full image, and every level after the move within 0.12 px
    # of it; OpenCV's reported positions of levels 3-4 are 0.3-0.4 px off.
    for lv in range(1, 6):
        assert np.abs(mean[(lv, "fixed")] - mean[(0, "raw")]).max() < 0.12, (lv, mean)
    assert np.abs(mean[(3, "raw")] - mean[(0, "raw")]).max() > 0.3
    assert np.abs(mean[(4, "raw")] - mean[(0, "raw")]).max() > 0.3


def test_orb_features_returns_the_moved_positions() -> None:
    img, _ = _corner_image(np.random.default_rng(7))
    uv, des = orb_features(img, 2000)
    kps, des_cv = cv2.ORB.create(2000, scaleFactor=1.2, nlevels=8).detectAndCompute(img, None)
    level = np.array([k.octave for k in kps])
    expected = orb_level_pixels(np.array([k.pt for k in kps]), level, img.shape[1], img.shape[0])
    assert uv.dtype == np.float32 and uv.shape == (len(kps), 2)
    assert np.allclose(uv, expected, atol=1e-4)
    assert np.array_equal(des, des_cv)
    assert (level > 0).any() and not np.allclose(uv[level > 0], [k.pt for k in kps if k.octave > 0])
