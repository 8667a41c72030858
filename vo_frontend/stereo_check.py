"""The stereo window check (issue 11): whether a stereo match found by LK's wide window is
also the best match of a small patch at the point, along its rectified row."""

from __future__ import annotations

import cv2
import numpy as np


def stereo_window_check(
    left: np.ndarray, right: np.ndarray, uv_left: np.ndarray, u_right: np.ndarray,
    window: int, reach_px: int, tol_px: float = 1.0,
) -> np.ndarray:
    """Whether each stereo match is also the best one of a small window along its row.

    LK's window (11 px) straddles depth edges: next to stronger structure at another depth
    (on the fast drive, far-rail points beside the median rail) the match takes that
    structure's disparity, and LK's 7 px refinement, started there, stays (foreground
    fattening). A `window` x `window` patch at the left pixel is mostly the point's own
    surface: its zero-mean NCC is scanned along the rectified row over integer disparities
    within `reach_px` of the match, and the match is kept only when the best of the scan lies
    within `tol_px` of it.

    Args:
        left, right: (H, W) uint8 rectified images.
        uv_left: (N, 2) left pixels (px); u_right: (N,) right-image u of their matches (px,
            finite).
        window: patch side (px, odd); reach_px: scan half-range (px); tol_px: largest
            distance (px) of the scan's best from the match's rounded u.

    Returns:
        (N,) bool, True where the match is consistent.
    """
    n = len(uv_left)
    if n == 0:
        return np.zeros(0, bool)
    h, R = window // 2, int(reach_px)
    P = h + R + 1
    Lp = cv2.copyMakeBorder(left, P, P, P, P, cv2.BORDER_REFLECT_101)
    Rp = cv2.copyMakeBorder(right, P, P, P, P, cv2.BORDER_REFLECT_101)
    iu = np.clip(np.rint(uv_left[:, 0]).astype(np.int64), 0, left.shape[1] - 1) + P
    iv = np.clip(np.rint(uv_left[:, 1]).astype(np.int64), 0, left.shape[0] - 1) + P
    ir = np.clip(np.rint(u_right).astype(np.int64), 0, right.shape[1] - 1) + P
    off = np.arange(-h, h + 1)
    rows = iv[:, None, None] + off[None, :, None]
    A = Lp[rows, iu[:, None, None] + off[None, None, :]].astype(np.float32)  # (N, w, w)
    A0 = A - A.mean(axis=(1, 2), keepdims=True)
    strip = Rp[rows, ir[:, None, None] + np.arange(-h - R, h + R + 1)[None, None, :]]
    strip = strip.astype(np.float32)  # (N, w, w + 2R)
    # NCC's numerator needs no zero-mean right patch (A0 sums to zero); the right patches'
    # variances from the strip's column sums, summed over `window` columns
    m = 2 * R + 1
    num = np.zeros((n, m), np.float32)
    for k in range(window):
        num += np.einsum("ni,nij->nj", A0[:, :, k], strip[:, :, k:k + m])
    col1, col2 = strip.sum(axis=1), (strip * strip).sum(axis=1)
    s1 = sum(col1[:, k:k + m] for k in range(window))
    s2 = sum(col2[:, k:k + m] for k in range(window))
    var_r = np.maximum(s2 - s1 * s1 / (window * window), 0.0)
    # NCC = num / sqrt(var_l var_r), and var_l is one number per point: the best of the
    # scan maximises num / sqrt(var_r)
    best = np.argmax(num / np.sqrt(var_r + 1e-6), axis=1) - R  # the scan's best - match (px)
    return np.asarray(np.abs(best) <= tol_px)
