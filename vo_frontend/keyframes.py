"""Keyframe records, odometry edges, the VO's result record, and the keyframe selection rule.

These are the plain records that cross from the frontend to the backend (no gtsam types).
Information matrices are 6x6 in GTSAM's tangent order: rotation (rad) first, then
translation (m), for a right perturbation T_i_j * Exp(xi).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from fabslam.core import linalg
from fabslam.core.errors import ConfigError, FabslamError
from fabslam.core.geometry import is_rotation, relative, rotation_angle


def _check_pose(T: np.ndarray, what: str) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)) or not is_rotation(T[:3, :3]):
        raise FabslamError(f"{what}: expected a finite 4x4 rigid transform")
    return T


def check_information(info: np.ndarray, what: str) -> np.ndarray:
    """Validate a 6x6 information matrix: finite, symmetric, positive definite (strictly: a
    monocular loop's is nearly singular by design; see `fabslam.core.linalg.STRICT`).

    Returns:
        The matrix as float64, exactly symmetrised.
    """
    info = np.asarray(info, dtype=np.float64)
    if info.shape != (6, 6) or not np.all(np.isfinite(info)):
        raise FabslamError(f"{what}: expected a finite 6x6 information matrix, found {info.shape}")
    return linalg.check_information(info, f"{what}: information matrix", linalg.STRICT)


@dataclass(frozen=True)
class Keyframe:
    """A keyframe of the VO.

    Attributes:
        id: keyframe number within the session (0-based, increasing).
        frame_index: index of the input frame it was taken at.
        t: timestamp (s).
        T_w_c: (4, 4) pose of cam0 in the session's VO frame w (cam0 at frame 0).
        segment: tracking segment (a new one starts after each tracking failure).
        keypoints: (N, 2) float32 left-image pixels (u, v) of described features.
        descriptors: (N, 32) uint8 ORB descriptors at those pixels.
        points_c: (N, 3) float64 stereo-triangulated points in cam0 (m), NaN rows where the
            feature has no stereo depth; None for monocular input.
        landmarks_c: (N, 3) float64 monocular landmarks in cam0, in VO units (the keyframe's
            own, drifting, unit of length), NaN rows where the feature has no triangulated
            landmark; None for stereo input. What a Sim(3) loop closure aligns
            (`vo_frontend.verify.verify_sim3`).
        track_ids: (M,) int64 ids of the VO's landmarks observed at this keyframe (stereo
            VO: the Lucas-Kanade tracks, one id per landmark across all the keyframes that
            saw it); None where the VO does not expose them. What the offline refinement
            joins into long tracks (`backend.refine.tracks.landmark_tracks`).
        track_uvr: (M, 3) float64 their observations: left pixel (u, v) and the right image's
            u of the stereo match (NaN where the right image has none).
    """

    id: int
    frame_index: int
    t: float
    T_w_c: np.ndarray
    segment: int
    keypoints: np.ndarray
    descriptors: np.ndarray
    points_c: np.ndarray | None = None
    landmarks_c: np.ndarray | None = None
    track_ids: np.ndarray | None = None
    track_uvr: np.ndarray | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "T_w_c", _check_pose(self.T_w_c, f"Keyframe {self.id}"))
        n = len(self.keypoints)
        if self.keypoints.shape != (n, 2) or self.descriptors.shape[0] != n:
            raise FabslamError(
                f"Keyframe {self.id}: {n} keypoints but descriptors {self.descriptors.shape}"
            )
        if self.points_c is not None and self.points_c.shape != (n, 3):
            raise FabslamError(
                f"Keyframe {self.id}: points_c {self.points_c.shape}, expected ({n}, 3)"
            )
        if self.landmarks_c is not None and self.landmarks_c.shape != (n, 3):
            raise FabslamError(
                f"Keyframe {self.id}: landmarks_c {self.landmarks_c.shape}, expected ({n}, 3)"
            )
        if (self.track_ids is None) != (self.track_uvr is None) or (
                self.track_ids is not None and self.track_uvr is not None
                and self.track_uvr.shape != (len(self.track_ids), 3)):
            raise FabslamError(
                f"Keyframe {self.id}: track_ids and track_uvr must come together, (M,) and "
                "(M, 3)"
            )


@dataclass(frozen=True)
class OdometryEdge:
    """Relative motion between two keyframes of the same segment.

    Attributes:
        i, j: keyframe ids (j follows i).
        T_i_j: (4, 4) pose of keyframe j in keyframe i.
        information: (6, 6) inverse covariance, rotation first (GTSAM order).
    """

    i: int
    j: int
    T_i_j: np.ndarray
    information: np.ndarray

    def __post_init__(self) -> None:
        what = f"OdometryEdge {self.i}->{self.j}"
        object.__setattr__(self, "T_i_j", _check_pose(self.T_i_j, what))
        object.__setattr__(self, "information", check_information(self.information, what))


@dataclass(frozen=True)
class VOResult:
    """What the VO produces for one sequence.

    Attributes:
        keyframes: keyframes in order (ids 0..K-1).
        edges: odometry edges between consecutive keyframes of the same segment.
        frame_keyframe: (N,) id of each frame's reference keyframe.
        T_kf_frame: (N, 4, 4) pose of each frame relative to its reference keyframe.
        frame_segment: (N,) segment of each frame.
        lost_frames: frames at which tracking failed and a new segment started.
        timings_s: wall seconds spent per stage.
        profile: per stage, wall and CPU seconds (of the tracking thread, where the stages
            run) and the number of calls: "track" and "pnp" run once a tracked frame,
            "stereo" and "ba" once a keyframe.
        frame_tracks: per input frame that was tracked but is no keyframe, the landmark ids
            (M,) int64 and left pixels (M, 2) float32 of its PnP-inlier tracks; None for
            keyframes (their observations are `Keyframe.track_ids`) and frames not tracked.
            Empty where the VO does not record them. What the offline refinement adds to
            the keyframes' observations (`backend.refine`).
    """

    keyframes: tuple[Keyframe, ...]
    edges: tuple[OdometryEdge, ...]
    frame_keyframe: np.ndarray
    T_kf_frame: np.ndarray
    frame_segment: np.ndarray
    lost_frames: tuple[int, ...]
    timings_s: dict[str, float]
    profile: dict[str, dict[str, float]] = field(default_factory=dict)
    frame_tracks: tuple[tuple[np.ndarray, np.ndarray] | None, ...] = ()

    def __post_init__(self) -> None:
        n = len(self.frame_keyframe)
        if self.frame_tracks and len(self.frame_tracks) != n:
            raise ValueError("VOResult: frame_tracks disagrees with the frames in length")
        if self.T_kf_frame.shape != (n, 4, 4) or self.frame_segment.shape != (n,):
            raise ValueError("VOResult: per-frame arrays disagree in length")

    @property
    def n_segments(self) -> int:
        return int(self.frame_segment.max()) + 1 if len(self.frame_segment) else 0

    def keyframe_poses(self) -> np.ndarray:
        """(K, 4, 4) keyframe poses T_w_c as estimated by the VO."""
        return np.stack([kf.T_w_c for kf in self.keyframes])

    def frame_poses(self, T_w_kf: np.ndarray | None = None) -> np.ndarray:
        """Per-frame poses T_w_c from (possibly optimised) keyframe poses.

        Args:
            T_w_kf: (K, 4, 4) keyframe poses; the VO's own if omitted.

        Returns:
            (N, 4, 4) poses of every input frame.
        """
        T_w_kf = self.keyframe_poses() if T_w_kf is None else T_w_kf
        return T_w_kf[self.frame_keyframe] @ self.T_kf_frame


@dataclass(frozen=True)
class KeyframePolicy:
    """When the tracker makes the current frame a keyframe.

    Attributes:
        min_tracked_ratio: new keyframe when the tracked landmarks of the last keyframe fall
            below this fraction. On the KITTI 06 clip, 0.7 -> 0.5 halves the keyframes and
            lowers ATE from 0.085 to 0.054 m: longer baselines between keyframes constrain the
            window better than more, nearly identical ones.
        min_tracked: new keyframe below this many tracked landmarks whatever the ratio.
        max_translation_m: new keyframe after this much translation since the last.
        max_rotation_deg: new keyframe after this much rotation since the last.
        max_frames: new keyframe at least every this many frames.
    """

    min_tracked_ratio: float = 0.5
    min_tracked: int = 100
    max_translation_m: float = 3.0
    max_rotation_deg: float = 5.0
    max_frames: int = 5

    def __post_init__(self) -> None:
        if not 0 < self.min_tracked_ratio <= 1:
            raise ConfigError("KeyframePolicy.min_tracked_ratio must be in (0, 1]")
        if self.max_frames < 1 or self.max_translation_m <= 0 or self.max_rotation_deg <= 0:
            raise ConfigError("KeyframePolicy: limits must be positive")

    def is_keyframe(
        self, n_tracked: int, n_at_keyframe: int, T_kf_c: np.ndarray, frames_since: int
    ) -> bool:
        """Decide for the current frame.

        Args:
            n_tracked: landmarks of the last keyframe still tracked now.
            n_at_keyframe: landmarks the last keyframe had.
            T_kf_c: (4, 4) current pose relative to the last keyframe.
            frames_since: frames since the last keyframe.
        """
        return bool(
            n_tracked < self.min_tracked
            or n_tracked < self.min_tracked_ratio * n_at_keyframe
            or np.linalg.norm(T_kf_c[:3, 3]) > self.max_translation_m
            or np.degrees(rotation_angle(T_kf_c[:3, :3])) > self.max_rotation_deg
            or frames_since >= self.max_frames
        )


def odometry_edges(
    keyframes: Sequence[Keyframe], information: Sequence[np.ndarray | None]
) -> tuple[OdometryEdge, ...]:
    """The odometry edges between consecutive keyframes of the same tracking segment.

    Args:
        keyframes: keyframes in order (ids 0..K-1).
        information: (6, 6) information of the edge into keyframe k, or None where the VO
            has none (the first keyframe of a segment).

    Returns:
        One edge k-1 -> k per keyframe k with information, within a segment.
    """
    return tuple(
        OdometryEdge(k - 1, k, relative(keyframes[k - 1].T_w_c, keyframes[k].T_w_c), info)
        for k in range(1, len(keyframes))
        if (info := information[k]) is not None
        and keyframes[k].segment == keyframes[k - 1].segment
    )
