"""Feature tracks across keyframes from the VO's keyframe features (pure numpy).

The stereo VO keeps, per keyframe, its described features: the tracked Lucas-Kanade corners
(sub-pixel) and multi-scale ORB features, each with an ORB descriptor and, where the right
image has a match, a stereo point in cam0. Tracks are built by guided matching between
keyframe pairs (consecutive keyframes of a segment and verified loop pairs): a feature with
stereo depth in keyframe i is projected into keyframe j with the VO's poses, and matched to
the keyframe-j feature within `radius_px` of the prediction whose descriptor is nearest
(Hamming), if near enough. Matches are joined into tracks (union-find); a track that reaches
one keyframe twice keeps its first feature there.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from fabslam.core.camera import PinholeCamera, StereoCamera
from fabslam.core.errors import ConfigError
from fabslam.core.geometry import inverse, transform_points


@dataclass(frozen=True)
class KeyframeFeatures:
    """The features of one keyframe, as the refinement reads them.

    Attributes:
        uv: (N, 2) float64 left-image pixels (u, v).
        descriptors: (N, 32) uint8 ORB descriptors.
        points_c: (N, 3) float64 stereo points in cam0 (m), NaN rows without stereo depth.
    """

    uv: np.ndarray
    descriptors: np.ndarray
    points_c: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.uv)
        if (self.uv.shape != (n, 2) or self.descriptors.shape != (n, 32)
                or self.points_c.shape != (n, 3)):
            raise ConfigError(f"KeyframeFeatures: uv {self.uv.shape}, descriptors "
                              f"{self.descriptors.shape}, points_c {self.points_c.shape} "
                              "disagree (expected (N, 2), (N, 32), (N, 3))")

    def then(self, other: KeyframeFeatures) -> KeyframeFeatures:
        """These features followed by `other`'s (the same keyframe's second source: feature
        i of `other` becomes feature N + i)."""
        return KeyframeFeatures(np.concatenate([self.uv, other.uv]),
                                np.concatenate([self.descriptors, other.descriptors]),
                                np.concatenate([self.points_c, other.points_c]))


@dataclass(frozen=True)
class TrackConfig:
    """Guided matching between keyframes.

    Attributes:
        radius_px: search radius around a feature's predicted position (px): the VO's pose
            error between keyframes 16 apart. On the town (refined ATE over the VO's, mean
            of seeds 0-2 at 16 neighbours): 0.58x at 6 px, 0.51x at 10 px, 0.61x at 15 px.
        max_hamming: largest ORB descriptor distance of a match (bits of 256); between
            ORB-SLAM's guided-search thresholds (50 and 100), not tuned.
        neighbours: each keyframe is matched with this many following keyframes of its
            segment (and with its verified loop partners). Longer tracks are what the
            refinement adds to the VO's window: on the synthetic town (seeds 0-2, 150 frames)
            the refined ATE over the VO's was 1.05x at 3, 0.74x at 8, 0.58x at 16 and 0.59x
            with every keyframe of the segment.
    """

    radius_px: float = 10.0
    max_hamming: int = 64
    neighbours: int = 16

    def __post_init__(self) -> None:
        if self.radius_px <= 0 or not 0 < self.max_hamming <= 256 or self.neighbours < 1:
            raise ConfigError("TrackConfig: radius_px > 0, max_hamming in (0, 256] and "
                              "neighbours >= 1 needed")


@dataclass(frozen=True)
class Tracks:
    """Feature tracks: observation m is feature `feature[m]` of keyframe `keyframe[m]`,
    belonging to track `track[m]` (0..n_tracks-1, each over >= 2 keyframes, one feature per
    keyframe).

    Attributes:
        track, keyframe, feature: (M,) int64.
        n_tracks: number of tracks.
    """

    track: np.ndarray
    keyframe: np.ndarray
    feature: np.ndarray
    n_tracks: int


def _bits(descriptors: np.ndarray) -> np.ndarray:
    return np.unpackbits(np.ascontiguousarray(descriptors, dtype=np.uint8), axis=1).astype(bool)


def ball_pairs(points: np.ndarray, queries: np.ndarray, radius: float,
               ) -> tuple[np.ndarray, np.ndarray]:
    """Every (query, point) pair within `radius` (Euclidean; rows of (Q, D) `queries` and
    (P, D) `points`). Returns (C,) int64 query rows and (C,) int64 point rows, queries in
    order."""
    near = cKDTree(points).query_ball_point(queries, radius)
    lengths = np.fromiter((len(c) for c in near), np.int64, len(near))
    qa = np.repeat(np.arange(len(queries)), lengths)
    qb = np.fromiter((j for c in near for j in c), np.int64, int(lengths.sum()))
    return qa, qb


def projected_candidates(a: KeyframeFeatures, b: KeyframeFeatures, T_cb_ca: np.ndarray,
                         camera: PinholeCamera, radius_px: float,
                         ) -> tuple[np.ndarray, np.ndarray]:
    """Candidate pairs for guided matching: each feature of a with stereo depth, projected
    into b by T_cb_ca (pose of camera a in camera b), against every b feature within
    `radius_px` of the projection. Returns (C,) int64 indices into a and into b."""
    none = (np.empty(0, np.int64), np.empty(0, np.int64))
    ia = np.flatnonzero(np.isfinite(a.points_c[:, 2]))
    if len(ia) == 0 or len(b.uv) == 0:
        return none
    p_b = transform_points(T_cb_ca, a.points_c[ia])
    front = p_b[:, 2] > 0.1
    ia, p_b = ia[front], p_b[front]
    if len(ia) == 0:
        return none
    qa, qb = ball_pairs(b.uv, camera.project(p_b), radius_px)
    return ia[qa], qb


def guided_matches(
    a: KeyframeFeatures, bits_a: np.ndarray, b: KeyframeFeatures, bits_b: np.ndarray,
    T_cb_ca: np.ndarray, camera: PinholeCamera, cfg: TrackConfig,
) -> np.ndarray:
    """Matches of a's features with stereo depth into b, guided by the relative pose.

    Args:
        a, b: the two keyframes' features; bits_a, bits_b: their unpacked descriptors.
        T_cb_ca: (4, 4) pose of camera a in camera b.
        camera: the left camera.
        cfg: matching settings.

    Returns:
        (K, 2) int64 feature indices (in a, in b), each b feature at most once.
    """
    qa, qb = projected_candidates(a, b, T_cb_ca, camera, cfg.radius_px)
    if len(qa) == 0:
        return np.empty((0, 2), np.int64)
    dist = np.count_nonzero(bits_a[qa] != bits_b[qb], axis=1)
    ok = dist <= cfg.max_hamming
    qa, qb, dist = qa[ok], qb[ok], dist[ok]
    if len(qa) == 0:
        return np.empty((0, 2), np.int64)
    # The nearest descriptor per a feature, then per b feature.
    order = np.lexsort((dist, qa))
    qa, qb, dist = qa[order], qb[order], dist[order]
    first = np.r_[True, qa[1:] != qa[:-1]]
    qa, qb, dist = qa[first], qb[first], dist[first]
    order = np.lexsort((dist, qb))
    qa, qb = qa[order], qb[order]
    first = np.r_[True, qb[1:] != qb[:-1]]
    return np.column_stack([qa[first], qb[first]])


def keyframe_pairs(segments: np.ndarray, loops: np.ndarray, neighbours: int) -> np.ndarray:
    """The keyframe pairs to match: each keyframe with its next `neighbours` in its segment,
    and the loop pairs.

    Args:
        segments: (K,) tracking segment of each keyframe.
        loops: (L, 2) keyframe ids of verified loop pairs.
        neighbours: following keyframes per keyframe.

    Returns:
        (P, 2) int64 pairs (i < j), unique.
    """
    k = len(segments)
    pairs = [(i, j) for i in range(k) for j in range(i + 1, min(k, i + neighbours + 1))
             if segments[i] == segments[j]]
    pairs += [(min(int(i), int(j)), max(int(i), int(j))) for i, j in loops if i != j]
    return np.unique(np.array(pairs, np.int64).reshape(-1, 2), axis=0)


def build_tracks(
    features: Sequence[KeyframeFeatures], T_w_c: np.ndarray, pairs: np.ndarray,
    camera: PinholeCamera, cfg: TrackConfig,
) -> Tracks:
    """Feature tracks over keyframes by guided matching of the given pairs (both ways).

    Args:
        features: per keyframe, its features.
        T_w_c: (K, 4, 4) keyframe poses (cam0 in the world frame).
        pairs: (P, 2) keyframe pairs to match.
        camera: the left camera.
        cfg: matching settings.

    Returns:
        The tracks.
    """
    offsets = np.r_[0, np.cumsum([len(f.uv) for f in features])].astype(np.int64)
    bits = [_bits(f.descriptors) for f in features]
    edges = []
    for i, j in pairs:
        T_cj_ci = inverse(T_w_c[j]) @ T_w_c[i]
        m = guided_matches(features[i], bits[i], features[j], bits[j], T_cj_ci, camera, cfg)
        edges.append(np.column_stack([m[:, 0] + offsets[i], m[:, 1] + offsets[j]]))
        m = guided_matches(features[j], bits[j], features[i], bits[i], inverse(T_cj_ci),
                           camera, cfg)
        edges.append(np.column_stack([m[:, 1] + offsets[i], m[:, 0] + offsets[j]]))
    e = np.concatenate(edges) if edges else np.empty((0, 2), np.int64)
    return tracks_from_links(offsets, e)


def tracks_from_links(offsets: np.ndarray, e: np.ndarray) -> Tracks:
    """Tracks from links between features: features of view k are nodes
    offsets[k]..offsets[k+1]-1, e (E, 2) int64 node pairs seen as the same point; joined by
    union-find, one feature per view per track (the first), tracks over >= 2 views."""
    n = int(offsets[-1])
    parent = np.arange(n)

    def find(x: int) -> int:
        root = x
        while parent[root] != root:
            root = parent[root]
        while parent[x] != root:
            parent[x], x = root, parent[x]
        return root

    for u, v in e:
        ru, rv = find(int(u)), find(int(v))
        if ru != rv:
            parent[max(ru, rv)] = min(ru, rv)
    roots = np.array([find(x) for x in range(n)], np.int64)
    node_kf = np.repeat(np.arange(len(offsets) - 1), np.diff(offsets))
    node_feat = np.arange(n) - offsets[node_kf]
    # One feature per keyframe per track (the first), and tracks over >= 2 keyframes.
    order = np.lexsort((node_feat, node_kf, roots))
    roots, node_kf, node_feat = roots[order], node_kf[order], node_feat[order]
    first = np.r_[True, (roots[1:] != roots[:-1]) | (node_kf[1:] != node_kf[:-1])]
    roots, node_kf, node_feat = roots[first], node_kf[first], node_feat[first]
    _, inv, counts = np.unique(roots, return_inverse=True, return_counts=True)
    keep = counts[inv] >= 2
    _, track = np.unique(roots[keep], return_inverse=True)
    return Tracks(track.astype(np.int64), node_kf[keep], node_feat[keep],
                  int(track.max()) + 1 if keep.any() else 0)


def landmark_features(track_uvr: np.ndarray, camera: StereoCamera) -> KeyframeFeatures:
    """A keyframe's VO landmark observations as refinement features.

    Args:
        track_uvr: (M, 3) left pixel (u, v) and right-image u of the stereo match (NaN where
            none), as the stereo VO records them (`Keyframe.track_uvr`).
        camera: the rectified stereo camera.

    Returns:
        The features: uv the left pixels, points_c from the disparity (NaN rows without a
        positive one), descriptors zero (these are joined by landmark id, never matched).
    """
    uvr = np.asarray(track_uvr, np.float64).reshape(-1, 3)
    disp = uvr[:, 0] - uvr[:, 2]
    ok = np.isfinite(disp) & (disp > 0)
    z = np.where(ok, camera.fb / np.where(ok, disp, 1.0), np.nan)
    p_c = camera.left.backproject(uvr[:, :2], np.where(ok, z, 1.0))
    p_c[~ok] = np.nan
    return KeyframeFeatures(uvr[:, :2].copy(), np.zeros((len(uvr), 32), np.uint8), p_c)


def landmark_tracks(track_ids: Sequence[np.ndarray]) -> Tracks:
    """Tracks from the VO's own landmark ids: every landmark seen by >= 2 keyframes is one
    track (its Lucas-Kanade track, as long as the VO followed it), no matching.

    Args:
        track_ids: per keyframe, (M_k,) landmark ids of its observations (`Keyframe.track_ids`;
            an id appears at most once per keyframe).

    Returns:
        The tracks; `feature` indexes each keyframe's observations in the given order.
    """
    kf = np.concatenate([np.full(len(ids), k, np.int64) for k, ids in enumerate(track_ids)]
                        or [np.empty(0, np.int64)])
    feat = np.concatenate([np.arange(len(ids), dtype=np.int64) for ids in track_ids]
                          or [np.empty(0, np.int64)])
    lm = np.concatenate([np.asarray(ids, np.int64) for ids in track_ids]
                        or [np.empty(0, np.int64)])
    uniq, inv, counts = np.unique(lm, return_inverse=True, return_counts=True)
    keep = counts[inv] >= 2
    _, track = np.unique(inv[keep], return_inverse=True)
    return Tracks(track.astype(np.int64), kf[keep], feat[keep],
                  int(track.max()) + 1 if keep.any() else 0)


def combined_tracks(
    track_ids: Sequence[np.ndarray], landmarks: Sequence[KeyframeFeatures],
    places: Sequence[KeyframeFeatures], T_w_c: np.ndarray,
    pairs: np.ndarray, camera: PinholeCamera, cfg: TrackConfig,
) -> Tracks:
    """The VO's landmark tracks joined with guided matches of place features: a landmark the
    VO lost and a later one it detected at the same point become one track.

    Args:
        track_ids: per view, (M_k,) landmark ids of its observations.
        landmarks: per view, those observations (`landmark_features`).
        places: per view, its place features (none for views without them); the features of
            view k are its M_k landmark observations, then these.
        T_w_c: (V, 4, 4) view poses; pairs: (P, 2) views to match (`keyframe_pairs`).
        camera: the left camera; cfg: matching settings.

    Returns:
        The tracks over each view's landmark observations followed by its place features.
    """
    sizes = [len(ids) + len(p.uv) for ids, p in zip(track_ids, places, strict=True)]
    offsets = np.r_[0, np.cumsum(sizes)].astype(np.int64)
    links = []
    # Landmark links: consecutive observations of one id.
    node = np.concatenate([offsets[k] + np.arange(len(ids)) for k, ids in enumerate(track_ids)]
                          or [np.empty(0, np.int64)]).astype(np.int64)
    lm = np.concatenate([np.asarray(ids, np.int64) for ids in track_ids]
                        or [np.empty(0, np.int64)])
    order = np.lexsort((node, lm))
    lm, node = lm[order], node[order]
    same = np.flatnonzero(lm[1:] == lm[:-1])
    links.append(np.column_stack([node[same], node[same + 1]]))
    # Guided matches between place features (offset past each view's landmark observations).
    base = offsets[:-1] + np.array([len(ids) for ids in track_ids], np.int64)
    bits = [_bits(p.descriptors) for p in places]
    for i, j in pairs:
        if len(places[i].uv) == 0 or len(places[j].uv) == 0:
            continue
        T_cj_ci = inverse(T_w_c[j]) @ T_w_c[i]
        m = guided_matches(places[i], bits[i], places[j], bits[j], T_cj_ci, camera, cfg)
        links.append(np.column_stack([m[:, 0] + base[i], m[:, 1] + base[j]]))
        m = guided_matches(places[j], bits[j], places[i], bits[i], inverse(T_cj_ci), camera,
                           cfg)
        links.append(np.column_stack([m[:, 1] + base[i], m[:, 0] + base[j]]))
    # A place feature at a tracked corner's pixel (the VO describes its tracks) is that
    # landmark's observation.
    for k, p in enumerate(places):
        if len(landmarks[k].uv) == 0 or len(p.uv) == 0:
            continue
        d, idx = cKDTree(landmarks[k].uv).query(p.uv, distance_upper_bound=1e-3)
        hit = np.flatnonzero(np.isfinite(d))
        links.append(np.column_stack([offsets[k] + idx[hit], base[k] + hit]))
    return tracks_from_links(offsets, np.concatenate(links).astype(np.int64))
