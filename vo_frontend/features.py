"""Feature detection, tracking, stereo matching and description (OpenCV).

Tracking and stereo correspondence use pyramidal Lucas-Kanade: it gives sub-pixel positions
(what the VO's accuracy rests on) at a fraction of the cost of describing and matching every
frame. ORB descriptors are computed only at keyframes, for geometric verification of loops.
All pixel arrays are float32 (N, 2) in (u, v) order.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from fabslam.core.errors import ConfigError


@dataclass(frozen=True)
class TrackerConfig:
    """Parameters of detection and Lucas-Kanade tracking.

    Attributes:
        fast_threshold: FAST intensity threshold (0-255); 15-25 is usual for outdoor 8-bit.
        cell_px: side of the bucketing grid cell (px), or None to size it from the image
            (`StereoVO` picks cells so the grid has as many cells as it wants features);
            one feature per cell spreads features
            over the image, which conditions PnP far better than clustered corners.
        lk_window: Lucas-Kanade window side (px, odd).
        lk_levels: pyramid levels above the base image.
        fb_max_px: max forward-backward tracking error (px) to accept a track.
        stereo_refine_window: window (px, odd) of a second, single-level LK pass that refines
            stereo matches; large windows straddle depth edges and bias disparity low
            (measured on KITTI: -0.05 px at 21 px, -0.03 px at 7 px against 1-D NCC).
        stereo_max_dy_px: max vertical offset of a stereo match in rectified images (px).
        min_disparity_px: smallest accepted disparity (px); below it depth is meaningless.
        max_disparity_px: largest accepted disparity (px), limits near-field mismatches.
        border_px: features closer than this to the border are dropped (LK window support).
        warp_min: (stereo VO only; the monocular VO does not use it) tracks whose predicted
            patch deformation (largest entry of A - I, A the local affine map of a
            fronto-parallel patch under the predicted motion) exceeds this are tracked in
            patches warped by A (`track_warped`); None tracks every point with plain LK. On
            the synthetic fast drive (2.5 m a frame) ground points 10 m ahead grow by a third
            from frame to frame, and plain LK loses most of them even from an exact
            prediction. 0.05 was chosen on the synthetic towns: street town seed 2, ATE
            0.11 m at 0.05, 0.14 m at 0.1, 0.25 m without; fast drives seeds 0 and 1 no lost
            frame at either (drift 1.46 / 2.7 % at 0.05, 1.43 / 2.9 % at 0.1). Below it the
            deformation moves the border of an 11 px window by under 0.3 px, and the cheaper
            plain LK is kept.
    """

    fast_threshold: int = 20
    cell_px: int | None = None
    lk_window: int = 11
    lk_levels: int = 3
    fb_max_px: float = 0.7
    stereo_refine_window: int = 7
    stereo_max_dy_px: float = 1.0
    min_disparity_px: float = 0.5
    max_disparity_px: float = 250.0
    border_px: int = 10
    warp_min: float | None = 0.05

    def __post_init__(self) -> None:
        if self.warp_min is not None and not self.warp_min > 0:
            raise ConfigError(f"TrackerConfig.warp_min must be > 0 or None, found "
                              f"{self.warp_min}")
        if self.lk_window < 5 or self.lk_window % 2 == 0:
            raise ConfigError(
                f"TrackerConfig.lk_window must be odd and >= 5, found {self.lk_window}"
            )
        if self.cell_px is not None and self.cell_px < 4:
            raise ConfigError(f"TrackerConfig.cell_px must be >= 4, found {self.cell_px}")
        if not 0 < self.min_disparity_px < self.max_disparity_px:
            raise ConfigError("TrackerConfig: need 0 < min_disparity_px < max_disparity_px")


def with_cell_for(cfg: TrackerConfig, width: int, height: int, n_features: int) -> TrackerConfig:
    """`cfg` with `cell_px` sized so the grid of a (width x height) image has about
    `n_features` cells (6 to 32 px), unless `cfg` sets a cell size itself."""
    if cfg.cell_px is not None:
        return cfg
    cell = int(np.clip(np.sqrt(width * height / n_features), 6, 32))
    return replace(cfg, cell_px=cell)


_LK_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)


def _inside(uv: np.ndarray, shape: tuple[int, ...], border: int) -> np.ndarray:
    """(N,) pixels (N, 2) at least `border` px inside an image of shape (H, W)."""
    h, w = shape[:2]
    return (uv[:, 0] >= border) & (uv[:, 0] < w - border) & (uv[:, 1] >= border) & (
        uv[:, 1] < h - border
    )


def detect_bucketed(
    img: np.ndarray, occupied_uv: np.ndarray, max_new: int, cfg: TrackerConfig
) -> np.ndarray:
    """FAST corners, the strongest one per grid cell, in cells not already occupied.

    Args:
        img: (H, W) uint8 image.
        occupied_uv: (K, 2) pixels of features already tracked (their cells are skipped).
        max_new: at most this many new features.
        cfg: tracker configuration.

    Returns:
        (M, 2) float32 new feature positions (px), strongest first.
    """
    h, w = img.shape
    if cfg.cell_px is None:
        raise ConfigError("detect_bucketed needs a TrackerConfig with cell_px set")
    kps = cv2.FastFeatureDetector.create(cfg.fast_threshold, True).detect(img)
    if not kps or max_new <= 0:
        return np.empty((0, 2), np.float32)
    # KeyPoint.convert reads the positions in C++; a list over ~4,000 KITTI corners costs
    # ~1 ms, a tenth of the whole detection.
    uv = np.asarray(cv2.KeyPoint.convert(kps), dtype=np.float32).reshape(-1, 2)
    resp = np.fromiter((k.response for k in kps), dtype=np.float32, count=len(kps))
    keep = _inside(uv, (h, w), cfg.border_px)
    uv, resp = uv[keep], resp[keep]
    ncol = w // cfg.cell_px + 1
    cell = (uv[:, 1] // cfg.cell_px).astype(np.int64) * ncol + (uv[:, 0] // cfg.cell_px)
    if len(occupied_uv):
        occ = occupied_uv.astype(np.int64) // cfg.cell_px
        occ_cells = occ[:, 1] * ncol + occ[:, 0]
        free = ~np.isin(cell, occ_cells)
        uv, resp, cell = uv[free], resp[free], cell[free]
    order = np.argsort(-resp, kind="stable")
    _, first = np.unique(cell[order], return_index=True)
    best = order[first]
    best = best[np.argsort(-resp[best], kind="stable")][:max_new]
    return uv[best]


def aperture_information(
    img: np.ndarray, uv: np.ndarray, window: int, floor: float
) -> np.ndarray:
    """How well LK can place each point along each direction: the gradient structure tensor
    (the Hessian of LK's cost) summed over the point's window, divided by its larger
    eigenvalue, as an information matrix of the point's pixel position.

    A corner gets about the identity; a point on a straight edge (a guard rail's stripes, a
    lane line) only its component across the edge, because LK cannot tell where along an
    edge it is (the aperture problem) and slides along it, in the direction of the flow
    where the edge points at the vanishing point. Such an error is a bias, not noise: every
    rail point slides the same way.

    Args:
        img: (H, W) uint8 image the points were found in.
        uv: (N, 2) pixels (px), rounded to the nearest pixel for the tensor.
        window: the LK window side (px, odd).
        floor: smallest eigenvalue kept (relative to the larger one), so that the matrix
            stays invertible.

    Returns:
        (N, 2, 2) float64 symmetric matrices (dimensionless, in (u, v)), eigenvalues in
        [floor, 1].
    """
    n = len(uv)
    if n == 0:
        return np.zeros((0, 2, 2))
    # Only the points' windows are filtered (a whole-image Sobel and box filter cost ~9 ms on
    # a KITTI keyframe, these ~1 ms): each window plus the Sobel's 1 px rim, cut from the
    # image padded as cv2.Sobel pads it (reflect 101), so the sums are the same.
    h = window // 2 + 1
    pad = cv2.copyMakeBorder(img, h, h, h, h, cv2.BORDER_REFLECT_101).astype(np.float32)
    iu = np.clip(np.rint(uv[:, 0]).astype(np.int64), 0, img.shape[1] - 1)
    iv = np.clip(np.rint(uv[:, 1]).astype(np.int64), 0, img.shape[0] - 1)
    off = np.arange(2 * h + 1)
    P = pad[iv[:, None, None] + off[None, :, None], iu[:, None, None] + off[None, None, :]]
    # 3x3 Sobel: [1, 2, 1] smoothing across, [-1, 0, 1] difference along
    sm_v = P[:, :-2] + 2.0 * P[:, 1:-1] + P[:, 2:]
    sm_u = P[:, :, :-2] + 2.0 * P[:, :, 1:-1] + P[:, :, 2:]
    gx = (sm_v[:, :, 2:] - sm_v[:, :, :-2]).astype(np.float64)
    gy = (sm_u[:, 2:, :] - sm_u[:, :-2, :]).astype(np.float64)
    a, b, c = ((g1 * g2).sum(axis=(1, 2)) for g1, g2 in ((gx, gx), (gy, gy), (gx, gy)))
    S = np.stack([np.stack([a, c], -1), np.stack([c, b], -1)], -2)
    w, V = np.linalg.eigh(S)
    w = np.clip(w / np.maximum(w[:, 1:], 1e-12), floor, 1.0)
    out: np.ndarray = (V * w[:, None, :]) @ np.swapaxes(V, 1, 2)
    return out


def track(
    img_a: np.ndarray,
    img_b: np.ndarray,
    uv_a: np.ndarray,
    cfg: TrackerConfig,
    uv_b_guess: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Track points from image a to image b with a forward-backward consistency check.

    Args:
        img_a, img_b: (H, W) uint8 images.
        uv_a: (N, 2) float32 points in a (px).
        cfg: tracker configuration.
        uv_b_guess: optional (N, 2) initial positions in b (e.g. predicted by motion).

    Returns:
        uv_b: (N, 2) float32 tracked positions in b (undefined where not ok).
        ok: (N,) bool, tracked, consistent and inside the image.
    """
    n = len(uv_a)
    if n == 0:
        return np.empty((0, 2), np.float32), np.zeros(0, bool)
    win = (cfg.lk_window, cfg.lk_window)
    flags = 0
    guess = None
    if uv_b_guess is not None:
        guess = np.ascontiguousarray(uv_b_guess, dtype=np.float32).reshape(-1, 1, 2)
        flags = cv2.OPTFLOW_USE_INITIAL_FLOW
    p_a = np.ascontiguousarray(uv_a, dtype=np.float32).reshape(-1, 1, 2)
    p_b, st, _ = cv2.calcOpticalFlowPyrLK(
        img_a, img_b, p_a, guess, winSize=win, maxLevel=cfg.lk_levels,
        criteria=_LK_CRITERIA, flags=flags,
    )
    p_back, st_back, _ = cv2.calcOpticalFlowPyrLK(
        img_b, img_a, p_b, p_a.copy(), winSize=win, maxLevel=cfg.lk_levels,
        criteria=_LK_CRITERIA, flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
    )
    uv_b = p_b.reshape(-1, 2)
    fb = np.linalg.norm(p_back.reshape(-1, 2) - uv_a, axis=1)
    inside = _inside(uv_b, img_b.shape[:2], cfg.border_px)
    ok = (st.ravel() == 1) & (st_back.ravel() == 1) & (fb < cfg.fb_max_px) & inside
    return uv_b, ok


# Side of the square tile (px) each point gets in `track_warped`'s mosaics: an 11 px LK window
# at pyramid levels 0 and 1 plus a residual of up to ~10 px from the prediction (the
# constant-velocity prediction is within 1-2 px on the towns and the KITTI 06 clip; 48 px
# tiles tracked the same and cost twice as much).
WARP_TILE_PX = 32
WARP_LEVELS = 1


def patch_affine(T_b_a: np.ndarray, p_a: np.ndarray, fx: float, fy: float) -> np.ndarray:
    """Local affine maps of fronto-parallel patches from image a to image b.

    Args:
        T_b_a: (4, 4) pose of camera a in camera b (maps points of a into b).
        p_a: (N, 3) patch centres in camera a (m), z > 0.
        fx, fy: focal lengths (px) of both cameras.

    Returns:
        (N, 2, 2) float64 A with d(uv_b) = A d(uv_a) for pixels near each centre, the patch
        taken at the centre's depth in a (its normal along a's optical axis).
    """
    R, t = T_b_a[:3, :3], T_b_a[:3, 3]
    q = p_a @ R.T + t
    z_a = p_a[:, 2]
    # d q / d(u, v) = R diag(z / fx, z / fy, 0)[:, :2]
    dq = np.stack([R[:, 0][None, :] * (z_a / fx)[:, None],
                   R[:, 1][None, :] * (z_a / fy)[:, None]], axis=2)  # (N, 3, 2)
    iz = 1.0 / q[:, 2]
    J = np.zeros((len(q), 2, 3))
    J[:, 0, 0] = fx * iz
    J[:, 0, 2] = -fx * q[:, 0] * iz**2
    J[:, 1, 1] = fy * iz
    J[:, 1, 2] = -fy * q[:, 1] * iz**2
    out: np.ndarray = J @ dq
    return out


def track_warped(
    img_a: np.ndarray,
    img_b: np.ndarray,
    uv_a: np.ndarray,
    uv_b_pred: np.ndarray,
    A: np.ndarray,
    cfg: TrackerConfig,
) -> tuple[np.ndarray, np.ndarray]:
    """Track points whose patches deform, with the deformation predicted (as SVO's feature
    alignment does): each point's neighbourhood in b is resampled through its affine map A
    around the predicted position, so that it looks like the patch in a, and LK (with the
    forward-backward check) finds the remaining offset d; the track is uv_b_pred + A d.

    All points are tracked in one LK call: their patches are laid side by side in two mosaic
    images (one of a's patches, one of b's warped ones), `WARP_TILE_PX` square each.

    Args:
        img_a, img_b: (H, W) uint8 images.
        uv_a: (N, 2) points in a (px).
        uv_b_pred: (N, 2) predicted positions in b (px).
        A: (N, 2, 2) predicted local affine maps from a to b (`patch_affine`).
        cfg: tracker configuration (window, forward-backward bound, border).

    Returns:
        uv_b: (N, 2) float32 tracked positions in b (undefined where not ok).
        ok: (N,) bool, tracked, consistent, within the tile and inside the image.
    """
    n = len(uv_a)
    if n == 0:
        return np.empty((0, 2), np.float32), np.zeros(0, bool)
    tile, h = WARP_TILE_PX, WARP_TILE_PX // 2
    cols = int(np.ceil(np.sqrt(n)))
    rows = int(np.ceil(n / cols))
    pad = rows * cols - n
    off = np.arange(tile, dtype=np.float32) - np.float32(h)  # pixel offsets from a centre

    def mosaic(cu: np.ndarray, cv: np.ndarray, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Sampling maps of the tiles: centre (cu, cv) + a @ offset, laid out row-major,
        built in the (rows, tile, cols, tile) layout of the mosaic directly."""
        a = np.concatenate([a, np.tile(np.eye(2, dtype=np.float32), (pad, 1, 1))])
        a = a.reshape(rows, 1, cols, 1, 2, 2)
        cu = np.concatenate([cu, np.full(pad, -1e4, np.float32)]).reshape(rows, 1, cols, 1)
        cv = np.concatenate([cv, np.full(pad, -1e4, np.float32)]).reshape(rows, 1, cols, 1)
        ox_, oy_ = off.reshape(1, 1, 1, tile), off.reshape(1, tile, 1, 1)
        mx = cu + a[..., 0, 0] * ox_ + a[..., 0, 1] * oy_
        my = cv + a[..., 1, 0] * ox_ + a[..., 1, 1] * oy_
        return mx.reshape(rows * tile, cols * tile), my.reshape(rows * tile, cols * tile)

    ua = np.asarray(uv_a, np.float32)
    ub = np.asarray(uv_b_pred, np.float64)
    eye = np.tile(np.eye(2, dtype=np.float32), (n, 1, 1))
    maps = (*mosaic(ua[:, 0], ua[:, 1], eye),
            *mosaic(ub[:, 0].astype(np.float32), ub[:, 1].astype(np.float32),
                    A.astype(np.float32)))
    idx = np.arange(n)
    oy, ox = (idx // cols) * tile, (idx % cols) * tile
    mos_a = cv2.remap(img_a, maps[0], maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    mos_b = cv2.remap(img_b, maps[2], maps[3], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    centre = np.stack([ox + h, oy + h], axis=1).astype(np.float32).reshape(-1, 1, 2)
    win = (cfg.lk_window, cfg.lk_window)
    q, st, _ = cv2.calcOpticalFlowPyrLK(
        mos_a, mos_b, centre, centre.copy(), winSize=win, maxLevel=WARP_LEVELS,
        criteria=_LK_CRITERIA, flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
    )
    back, st_back, _ = cv2.calcOpticalFlowPyrLK(
        mos_b, mos_a, q, centre.copy(), winSize=win, maxLevel=WARP_LEVELS,
        criteria=_LK_CRITERIA, flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
    )
    d = (q - centre).reshape(-1, 2).astype(np.float64)
    fb = np.linalg.norm((back - centre).reshape(-1, 2), axis=1)
    uv_b = (ub + np.einsum("nij,nj->ni", A, d)).astype(np.float32)
    in_tile = np.abs(d).max(axis=1) < h - cfg.lk_window // 2 - 1
    inside = _inside(uv_b, img_b.shape[:2], cfg.border_px)
    ok = (st.ravel() == 1) & (st_back.ravel() == 1) & (fb < cfg.fb_max_px) & in_tile & inside
    return uv_b, ok


def stereo_match(
    left: np.ndarray,
    right: np.ndarray,
    uv_left: np.ndarray,
    cfg: TrackerConfig,
    disparity_guess: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Find left features in the rectified right image (same row, smaller u).

    Args:
        left, right: (H, W) uint8 rectified images.
        uv_left: (N, 2) float32 left pixels.
        cfg: tracker configuration.
        disparity_guess: optional (N,) expected disparities (px), e.g. from known depth.

    Returns:
        u_right: (N,) float32 right-image u coordinates.
        ok: (N,) bool, match found on the same row with a plausible disparity.
    """
    if len(uv_left) == 0:
        return np.empty(0, np.float32), np.zeros(0, bool)
    guess = None
    if disparity_guess is not None:
        guess = uv_left.copy()
        guess[:, 0] -= np.nan_to_num(disparity_guess, nan=0.0).astype(np.float32)
    uv_right, ok = track(left, right, uv_left, cfg, uv_b_guess=guess)
    if cfg.stereo_refine_window and ok.any():
        win = (cfg.stereo_refine_window, cfg.stereo_refine_window)
        p_l = np.ascontiguousarray(uv_left[ok], dtype=np.float32).reshape(-1, 1, 2)
        p_r: np.ndarray = np.ascontiguousarray(uv_right[ok], dtype=np.float32).reshape(-1, 1, 2)
        p_r, st, _ = cv2.calcOpticalFlowPyrLK(
            left, right, p_l, p_r, winSize=win, maxLevel=0, criteria=_LK_CRITERIA,
            flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
        )
        refined = p_r.reshape(-1, 2)
        moved = np.linalg.norm(refined - uv_right[ok], axis=1)
        good = (st.ravel() == 1) & (moved < 1.0)
        idx = np.flatnonzero(ok)
        uv_right[idx[good]] = refined[good]
        ok[idx[~good]] = False
    disp = uv_left[:, 0] - uv_right[:, 0]
    ok &= np.abs(uv_right[:, 1] - uv_left[:, 1]) <= cfg.stereo_max_dy_px
    ok &= (disp >= cfg.min_disparity_px) & (disp <= cfg.max_disparity_px)
    return uv_right[:, 0], ok


# ORB-SLAM's pyramid factor.
ORB_SCALE_FACTOR = 1.2


def orb_features(img: np.ndarray, n_features: int) -> tuple[np.ndarray, np.ndarray]:
    """Multi-scale ORB keypoints and descriptors (8 levels, factor 1.2, as ORB-SLAM).

    Args:
        img: (H, W) uint8 image.
        n_features: at most this many features.

    Returns:
        uv: (N, 2) float32 keypoint positions at full resolution (px), moved from where
            OpenCV reports them to their pyramid level's pixel centres (`orb_level_pixels`).
        descriptors: (N, 32) uint8.
    """
    kps, des = cv2.ORB.create(n_features, scaleFactor=ORB_SCALE_FACTOR,
                              nlevels=8).detectAndCompute(img, None)
    if des is None or not kps:
        return np.empty((0, 2), np.float32), np.empty((0, 32), np.uint8)
    # KeyPoint.convert reads the positions in C++ (the same float32 values as k.pt)
    uv = np.asarray(cv2.KeyPoint.convert(kps), dtype=np.float64).reshape(-1, 2)
    octave = np.fromiter((k.octave for k in kps), np.int64, len(kps))
    return orb_level_pixels(uv, octave, img.shape[1], img.shape[0]).astype(np.float32), des


def orb_level_pixels(uv: np.ndarray, level: np.ndarray, width: int, height: int,
                     scale_factor: float = ORB_SCALE_FACTOR) -> np.ndarray:
    """Full-resolution pixel positions of OpenCV ORB keypoints, in the pixel-centre
    convention of the camera model (`fabslam.core.camera`).

    OpenCV's ORB reports a keypoint found at integer pixel x_L of pyramid level L as
    x_L * s_L (s_L = scale_factor ** L), but its level image is cvRound(width / s_L) wide
    and made by `cv2.resize`, which maps pixel centres: level pixel x_L is at
    (x_L + 0.5) * width / W_L - 0.5 in the full image (the same in y with the height).
    The difference is a shift and a zoom about the image corner that grow with the level:
    on seeded synthetic corners (`tests/test_orb_features.py`) the reported positions of
    levels 3-4 are 0.3-0.4 px off (up to 0.7 px at level 7), the moved ones within 0.12 px
    of level 0's own FAST offset. Found in the refinement work of issue 11 (the pycolmap
    adjustment of the guided ORB tracks on the towns: 0.83x the VO's error with the moved
    positions, 0.89x without).

    Args:
        uv: (N, 2) keypoint positions as OpenCV reports them (px).
        level: (N,) their pyramid levels (`cv2.KeyPoint.octave` for ORB).
        width, height: size of the image they were detected in (px).
        scale_factor: the ORB pyramid's scale factor.

    Returns:
        (N, 2) float64 positions; level 0's unchanged.
    """
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    s = scale_factor ** np.asarray(level, np.float64)
    x_l = np.round(uv / s[:, None])
    # The level image's size as OpenCV's ORB computes it (cvRound of the full size over
    # the level's scale).
    size_l = np.floor(np.array([width, height], np.float64) / s[:, None] + 0.5)
    out = (x_l + 0.5) * np.array([width, height], np.float64) / size_l - 0.5
    return np.where((np.asarray(level) == 0)[:, None], uv, out)


def orb_descriptors(
    img: np.ndarray, uv: np.ndarray, size_px: float = 31.0
) -> tuple[np.ndarray, np.ndarray]:
    """ORB descriptors at given positions.

    Args:
        img: (H, W) uint8 image.
        uv: (N, 2) float32 positions (px).
        size_px: keypoint diameter used for orientation and the sampling pattern.

    Returns:
        descriptors: (M, 32) uint8 for the points ORB could describe.
        kept: (M,) int64 indices into uv of those points.
    """
    if len(uv) == 0:
        return np.empty((0, 32), np.uint8), np.empty(0, np.int64)
    kps = [cv2.KeyPoint(float(u), float(v), size_px, -1, 0, 0, i) for i, (u, v) in enumerate(uv)]
    orb = cv2.ORB.create(edgeThreshold=int(size_px), patchSize=int(size_px))
    described, des = orb.compute(img, kps)
    if des is None or not described:
        return np.empty((0, 32), np.uint8), np.empty(0, np.int64)
    return des, np.array([k.class_id for k in described], dtype=np.int64)


def match_binary(
    des_a: np.ndarray, des_b: np.ndarray, ratio: float = 0.8, max_hamming: int = 64
) -> np.ndarray:
    """Match binary descriptors: mutual nearest neighbours passing Lowe's ratio test.

    Args:
        des_a: (Na, 32) uint8.
        des_b: (Nb, 32) uint8.
        ratio: best/second-best distance ratio bound.
        max_hamming: largest accepted Hamming distance (of 256 bits).

    Returns:
        (M, 2) int64 index pairs (i into a, j into b).
    """
    if len(des_a) < 2 or len(des_b) < 2:
        return np.empty((0, 2), np.int64)
    # The two nearest neighbours as arrays: `cv2.batchDistance` is what BFMatcher's knnMatch
    # computes them with, without a DMatch object per descriptor to read back in Python
    # (verification matches ~1,600 against ~1,600 per candidate; same pairs, ~7 % less CPU).
    dist, nn = cv2.batchDistance(des_a, des_b, cv2.CV_32S, normType=cv2.NORM_HAMMING, K=2)
    d1, d2 = dist[:, 0].astype(np.float64), dist[:, 1].astype(np.float64)
    query = np.flatnonzero((d1 < ratio * d2) & (d1 <= max_hamming))
    if len(query) == 0:
        return np.empty((0, 2), np.int64)
    train = nn[query, 0].astype(np.int64)
    # The mutual check needs the nearest neighbour in a of only those b that some a chose
    # (a few in ten): each b's nearest neighbour does not depend on the other b searched with
    # it, so the pairs are the ones a search of every b gives, at a fraction of the cost.
    chosen = np.unique(train)
    _, back_nn = cv2.batchDistance(des_b[chosen], des_a, cv2.CV_32S,
                                   normType=cv2.NORM_HAMMING, K=1)
    back = np.full(len(des_b), -1, np.int64)
    back[chosen] = back_nn[:, 0]
    mutual = back[train] == query
    return np.column_stack([query[mutual], train[mutual]]).astype(np.int64).reshape(-1, 2)
