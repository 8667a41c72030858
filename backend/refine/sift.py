"""SIFT tracks over stereo keyframes, matched along known poses (`track_source: sift`).

pycolmap's own reconstruction from scratch owes its accuracy to SIFT: keypoints placed to a
fraction of a pixel by the DoG extremum's quadratic fit, and descriptors that match over
long baselines. Here the same features are extracted on the keyframes' left and right
images (OpenCV's SIFT, 4-5x cheaper than pycolmap's CPU SIFT on a KITTI frame: 0.2 s
against 0.86 s, which also upsamples), but nothing is searched that the VO already knows:

- stereo: each left feature with the right feature on its row (rectified images) whose
  descriptor is nearest, by Lowe's ratio and mutually; its disparity is the feature's depth,
  and the right keypoint's own sub-pixel position is the right-image observation;
- across keyframes: a left feature with stereo depth is projected into the other keyframe
  by the VO's poses and matched to the nearest descriptor within `radius_px`, by ratio and
  mutually (`keyframe_pairs`: the next keyframes of its segment and the loop partners).

Matches are joined into tracks (`tracks.tracks_from_links`), then triangulated from our poses
and rig-adjusted as every other track source (`colmap.refine_stereo_keyframes`).

    sift_features(image, config)                                   keypoints, descriptors
    stereo_features(left, right, camera, config)                   a keyframe's KeyframeFeatures
    sift_tracks(features, descriptors, T_w_c, pairs, camera, cfg)  the tracks
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from backend.refine.tracks import (
    KeyframeFeatures,
    Tracks,
    ball_pairs,
    projected_candidates,
    tracks_from_links,
)
from fabslam.core.camera import PinholeCamera, StereoCamera
from fabslam.core.errors import ConfigError
from fabslam.core.geometry import inverse


@dataclass(frozen=True)
class SiftConfig:
    """SIFT extraction and matching for the refinement's `sift` track source.

    Attributes:
        max_features: strongest keypoints kept per image (0: all; OpenCV's default contrast
            threshold finds ~3,000 on a KITTI frame).
        contrast_threshold: OpenCV's DoG contrast threshold (its default 0.04, not tuned).
        ratio: Lowe's ratio test (nearest over second-nearest descriptor distance, both
            within the search window): 0.8, Lowe's own value (2004), not tuned.
        max_distance: largest RootSIFT distance of a match (unit vectors: 0 .. sqrt 2); a
            loose cap beside the ratio test, which does the selecting; not tuned.
        stereo_max_dv_px: largest row difference of a stereo match (rectified images; the
            DoG localisation of one feature in two views differs by a few tenths of a px);
            not tuned.
        min_disparity_px, max_disparity_px: accepted stereo disparities (px): the VO's stereo
            matcher's range (`vo_frontend.features.TrackerConfig`).
        radius_px: search radius around a feature's projection into another keyframe (px):
            the VO's pose error between keyframes 16 apart, as `TrackConfig.radius_px`
            (chosen on the towns for the ORB tracks; not swept again for SIFT).
        neighbours: each view is matched with this many following views of its segment (in
            time order) and with its loop partners: `TrackConfig.neighbours` (chosen on the
            towns for the ORB tracks; not swept again for SIFT).
    """

    max_features: int = 0
    contrast_threshold: float = 0.04
    ratio: float = 0.8
    max_distance: float = 0.7
    stereo_max_dv_px: float = 1.0
    min_disparity_px: float = 0.5
    max_disparity_px: float = 250.0
    radius_px: float = 10.0
    neighbours: int = 16

    def __post_init__(self) -> None:
        if self.max_features < 0 or not self.contrast_threshold > 0:
            raise ConfigError("SiftConfig: max_features >= 0 and contrast_threshold > 0 needed")
        if not 0 < self.ratio <= 1 or not self.max_distance > 0:
            raise ConfigError("SiftConfig: ratio in (0, 1] and max_distance > 0 needed")
        if not (self.stereo_max_dv_px > 0 and 0 <= self.min_disparity_px
                < self.max_disparity_px and self.radius_px > 0
                and self.neighbours >= 1):
            raise ConfigError("SiftConfig: stereo_max_dv_px > 0, 0 <= min_disparity_px < "
                              "max_disparity_px, radius_px > 0 and neighbours >= 1 needed")


def sift_features(image: np.ndarray, cfg: SiftConfig) -> tuple[np.ndarray, np.ndarray]:
    """SIFT keypoints of one grey image, with RootSIFT descriptors.

    Args:
        image: (H, W) uint8 grey image.
        cfg: extraction settings.

    Returns:
        (N, 2) float64 pixels (u, v; OpenCV's convention, pixel centres at integers, as the
        cameras' principal points) and (N, 128) float32 RootSIFT descriptors (unit L2 norm:
        L1-normalised, square-rooted, as COLMAP's L1_ROOT and `appearance.features`).
    """
    sift = cv2.SIFT.create(nfeatures=cfg.max_features, contrastThreshold=cfg.contrast_threshold)
    kp, desc = sift.detectAndCompute(np.ascontiguousarray(image, np.uint8), None)
    if desc is None or not kp:
        return np.empty((0, 2)), np.empty((0, 128), np.float32)
    uv = np.array([k.pt for k in kp], np.float64)
    d = np.asarray(desc, np.float32)
    d = np.sqrt(d / np.maximum(d.sum(axis=1, keepdims=True), np.float32(1e-12)))
    return uv, d


def _best_matches(qa: np.ndarray, qb: np.ndarray, dist: np.ndarray,
                  cfg: SiftConfig) -> np.ndarray:
    """From candidate pairs (a, b) with descriptor distances: each a's nearest b when it passes
    the ratio test against a's second candidate and `max_distance`, then each b's nearest a
    of those (mutual). Returns (K, 2) int64."""
    if len(qa) == 0:
        return np.empty((0, 2), np.int64)
    order = np.lexsort((dist, qa))
    qa, qb, dist = qa[order], qb[order], dist[order]
    first = np.r_[True, qa[1:] != qa[:-1]]
    idx = np.flatnonzero(first)
    second = np.full(len(idx), np.inf)
    has2 = (idx + 1 < len(qa)) & ~np.r_[first[1:], True][idx]
    second[has2] = dist[idx[has2] + 1]
    ok = (dist[idx] <= cfg.max_distance) & (dist[idx] < cfg.ratio * second)
    qa, qb, dist = qa[idx[ok]], qb[idx[ok]], dist[idx[ok]]
    order = np.lexsort((dist, qb))
    qa, qb = qa[order], qb[order]
    first = np.r_[True, qb[1:] != qb[:-1]] if len(qb) else np.empty(0, bool)
    return np.column_stack([qa[first], qb[first]]).astype(np.int64)


def _distances(da: np.ndarray, db: np.ndarray, qa: np.ndarray, qb: np.ndarray) -> np.ndarray:
    """Euclidean distances of descriptor rows da[qa] and db[qb] (unit vectors)."""
    dot = np.einsum("ij,ij->i", da[qa], db[qb])
    return np.sqrt(np.maximum(2.0 - 2.0 * dot, 0.0))


def stereo_features(left: np.ndarray, right: np.ndarray, camera: StereoCamera,
                    cfg: SiftConfig) -> tuple[KeyframeFeatures, np.ndarray]:
    """One stereo keyframe's SIFT features: left keypoints with their stereo points.

    Args:
        left, right: (H, W) uint8 rectified grey images of cam0 and cam1.
        camera: the rectified stereo camera.
        cfg: extraction and matching settings.

    Returns:
        The features (uv: left pixels; points_c: (N, 3) cam0 points from the disparity to the
        matched right keypoint, NaN rows without a stereo match; descriptors zero, as the
        tracks are matched here) and (N, 128) float32 RootSIFT descriptors.
    """
    uv_l, d_l = sift_features(left, cfg)
    uv_r, d_r = sift_features(right, cfg)
    p_c = np.full((len(uv_l), 3), np.nan)
    if len(uv_l) and len(uv_r):
        # Candidates: right keypoints on the same row band, at an accepted disparity.
        qa, qb = ball_pairs(uv_r[:, 1:2], uv_l[:, 1:2], cfg.stereo_max_dv_px)
        disp = uv_l[qa, 0] - uv_r[qb, 0]
        ok = (disp >= cfg.min_disparity_px) & (disp <= cfg.max_disparity_px)
        qa, qb = qa[ok], qb[ok]
        m = _best_matches(qa, qb, _distances(d_l, d_r, qa, qb), cfg)
        if len(m):
            disp = uv_l[m[:, 0], 0] - uv_r[m[:, 1], 0]
            z = camera.fb / disp
            p_c[m[:, 0]] = camera.left.backproject(uv_l[m[:, 0]], z)
    feats = KeyframeFeatures(uv_l, np.zeros((len(uv_l), 32), np.uint8), p_c)
    return feats, d_l


def guided_sift_matches(a: KeyframeFeatures, da: np.ndarray, b: KeyframeFeatures,
                        db: np.ndarray, T_cb_ca: np.ndarray, camera: PinholeCamera,
                        cfg: SiftConfig) -> np.ndarray:
    """Matches of a's features with stereo depth into b, guided by the relative pose.

    Args:
        a, b: the two keyframes' features; da, db: their (N, 128) RootSIFT descriptors.
        T_cb_ca: (4, 4) pose of camera a in camera b.
        camera: the left camera.
        cfg: matching settings.

    Returns:
        (K, 2) int64 feature indices (in a, in b), mutual and passing the ratio test.
    """
    qa, qb = projected_candidates(a, b, T_cb_ca, camera, cfg.radius_px)
    return _best_matches(qa, qb, _distances(da, db, qa, qb), cfg)


def sift_tracks(features: Sequence[KeyframeFeatures], descriptors: Sequence[np.ndarray],
                T_w_c: np.ndarray, pairs: np.ndarray, camera: PinholeCamera,
                cfg: SiftConfig) -> Tracks:
    """Tracks over keyframes by pose-guided SIFT matching of the given pairs (both ways).

    Args:
        features: per keyframe, its SIFT features (`stereo_features`).
        descriptors: per keyframe, their (N, 128) RootSIFT descriptors.
        T_w_c: (K, 4, 4) keyframe poses (cam0 in the world frame, m).
        pairs: (P, 2) keyframe pairs to match (`tracks.keyframe_pairs`).
        camera: the left camera.
        cfg: matching settings.

    Returns:
        The tracks (`feature` indexes each keyframe's SIFT features).
    """
    offsets = np.r_[0, np.cumsum([len(f.uv) for f in features])].astype(np.int64)
    links = [np.empty((0, 2), np.int64)]
    for i, j in np.asarray(pairs, np.int64).reshape(-1, 2):
        T_cj_ci = inverse(T_w_c[j]) @ T_w_c[i]
        m = guided_sift_matches(features[i], descriptors[i], features[j], descriptors[j],
                                T_cj_ci, camera, cfg)
        links.append(np.column_stack([m[:, 0] + offsets[i], m[:, 1] + offsets[j]]))
        m = guided_sift_matches(features[j], descriptors[j], features[i], descriptors[i],
                                inverse(T_cj_ci), camera, cfg)
        links.append(np.column_stack([m[:, 1] + offsets[i], m[:, 0] + offsets[j]]))
    return tracks_from_links(offsets, np.concatenate(links).astype(np.int64))
