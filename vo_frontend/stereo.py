"""Stereo visual odometry on rectified pairs.

Per frame: Lucas-Kanade tracking of landmarks from the previous frame (initialised by a
constant-velocity prediction), PnP RANSAC on the 2D-3D tracks, Gauss-Newton refinement on
the inliers. At keyframes: stereo matching of tracked and new (bucketed FAST) features,
triangulation, ORB descriptors for loop verification, and a windowed stereo bundle adjustment
over the last keyframes to hold drift down, each observation weighted by how well LK can place
it along each direction (`features.aperture_information`: a point on an edge only across
it). Each odometry edge carries the information of the relative pose with the shared
landmarks marginalised (`bundle.pose_information`).

A tracking failure (too few PnP inliers) does not invent motion: the frame starts a new
segment, which the pose graph leaves unconnected to the previous one until a loop closure (or
GPS) links them.

Cohesion (over 500 lines, one algorithm): `StereoVO` is one tracker whose steps share its
state (landmarks, velocity, the keyframe window): prediction, LK and warped tracking, the
re-matching fallback, keyframe creation and the windowed adjustment. Its records live in
`vo_frontend.keyframes` (`VOResult` is re-exported here for old imports).
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from concurrent.futures import Executor, Future
from dataclasses import dataclass, field, replace

import numpy as np

from fabslam.core.camera import StereoCamera
from fabslam.core.errors import ConfigError, DatasetError
from fabslam.core.geometry import inverse, relative, transform_points
from fabslam.core.progress import Progress, no_progress
from sequences.base import Frame
from vo_frontend.bundle import (
    BAConfig,
    Observations,
    StereoIntrinsics,
    bundle_adjust,
    pixel_residuals,
    pose_information,
    reprojection_errors,
)
from vo_frontend.features import (
    TrackerConfig,
    aperture_information,
    detect_bucketed,
    match_binary,
    orb_descriptors,
    orb_features,
    patch_affine,
    stereo_match,
    track,
    track_warped,
    with_cell_for,
)
from vo_frontend.keyframes import (
    Keyframe,
    KeyframePolicy,
    VOResult,
    odometry_edges,
)
from vo_frontend.pnp import pnp_pose
from vo_frontend.stage_timer import StageTimer
from vo_frontend.stereo_check import stereo_window_check
from vo_frontend.threads import frontend_threads

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class StereoVOConfig:
    """Settings of the stereo VO.

    Attributes:
        max_features: landmarks tracked at most (new ones fill free grid cells at keyframes).
        place_features: multi-scale ORB features described per keyframe (for verification).
        min_inliers: fewer PnP inliers than this is a tracking failure.
        ransac_px: PnP RANSAC inlier threshold (px).
        ransac_iterations: PnP RANSAC iterations.
        max_depth_baselines: landmarks deeper than this many baselines are not created
            (stereo depth error grows with z^2; 150 baselines is ~80 m on KITTI, 1 px of
            disparity error there is ~20 % of depth).
        min_landmarks: stereo landmarks a keyframe should have; when fewer than this lie
            within `max_depth_baselines`, the nearest farther ones are taken too.
        window: keyframes in the bundle-adjustment window.
        rematch: where LK from the constant-velocity prediction fails, find the pose from ORB
            matches of the previous stereo pair's features instead and track again from it
            (`StereoVO._rematch`).
        rematch_ratio: Lowe's ratio bound of those matches (0.8, Lowe's own value; with
            guard-rail posts every 2 m, most look-alike matches fail it).
        aperture_floor: the windowed adjustment weighs each keyframe observation by how
            well LK can place it along each direction (`features.aperture_information`), no
            direction below this fraction of its best one; None weighs every pixel alike.
            Issue 11: on the fast drive the W-beam rails and lane lines are edges whose
            tracks slide along themselves, towards the vanishing point; the near right rail
            outweighs the farther median rail, so the slides do not cancel and leave a yaw
            bias of the same sign on every seed (mirrored images flip it; with true tracks
            it goes). Chosen on fast seeds 0 / 1 (end drift 1.46 / 2.7 % without it): 0.01
            gives 0.30 / 1.43 %, 0.001 0.30 / 1.63 %, 0.05 0.33 / 1.38 % (with
            `stereo_outlier_px` 2); street towns 2 / 3 ATE 0.091 / 0.124 m -> 0.060 / 0.068 m.
            Full weighting is needed: giving full weight to directions down to 0.1 / 0.25 of
            the best (corners untouched) left 0.82 / 0.52 % on seed 0.
        stereo_outlier_px: after each windowed adjustment, the right-image matches of the
            window's observations whose disparity the adjusted landmark misses by more than
            this (px) are forgotten (`_drop_stereo_outliers`); None keeps them. 2 px, the
            PnP inlier bound: fast seeds 0 / 1 0.34 / 1.66 % -> 0.30 / 1.43 %.
        stereo_check_window: a new landmark's stereo match (LK, 11 px window) must also be
            the best match of a patch this many px wide at its left pixel, along the row
            within `stereo_check_reach_px` (zero-mean NCC; `stereo_check.stereo_window_check`);
            None keeps every match. Issue 11: LK's window straddles depth edges, and next to
            stronger structure at another depth the match takes that structure's disparity
            (fast drive: far-rail points beside the median rail, 8-20 px too large, which
            then survive tracking because LK's window moves with the median rail). Chosen on
            the new matches of fast seed 1 against the true depth: 5 px rejects 89 % of the
            matches > 3 px wrong and 0.6 % of those within 1 px (at a 24 px reach: 5 px 89 /
            1.0 %, 7 px 87 / 0.4 %, 3 px 94 / 8 %). End drift of fast seeds 0-3 without /
            with it 0.30 / 0.39, 1.44 / 1.41, 1.16 / 1.02, 1.35 / 1.06 % (held-out seeds 4-9
            do not confirm it: README, the fast drive's note). Not applied to tracked
            landmarks (their match starts from the landmark's depth) nor at a segment's first
            keyframe (no tracks yet: on fast seed 2 the 6 of 80 matches it rejected lost
            frames 1-2 at speed).
        stereo_check_reach_px: half-range of that scan (px); 12 on the same seed-1 matches
            (89 % / 0.6 %; 24 px: 89 % / 1.0 %, more look-alikes of the rails' period).
        tracker, keyframes, ba: component settings.
    """

    max_features: int = 700
    place_features: int = 1000
    min_inliers: int = 25
    ransac_px: float = 2.0
    ransac_iterations: int = 100
    max_depth_baselines: float = 50.0
    min_landmarks: int = 150
    window: int = 6
    rematch: bool = True
    rematch_ratio: float = 0.8
    aperture_floor: float | None = 0.01
    stereo_outlier_px: float | None = 2.0
    stereo_check_window: int | None = 5
    stereo_check_reach_px: int = 12
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    keyframes: KeyframePolicy = field(default_factory=KeyframePolicy)
    ba: BAConfig = field(default_factory=BAConfig)

    def __post_init__(self) -> None:
        if self.max_features < 20 or self.min_inliers < 6:
            raise ConfigError("StereoVOConfig: max_features >= 20 and min_inliers >= 6 needed")
        if self.min_landmarks < 0:
            raise ConfigError(
                f"StereoVOConfig.min_landmarks must be >= 0, found {self.min_landmarks}"
            )
        if self.window < 2:
            raise ConfigError(f"StereoVOConfig.window must be >= 2, found {self.window}")
        if not 0 < self.rematch_ratio <= 1:
            raise ConfigError(
                f"StereoVOConfig.rematch_ratio must be in (0, 1], found {self.rematch_ratio}"
            )
        if self.aperture_floor is not None and not 0 < self.aperture_floor <= 1:
            raise ConfigError(f"StereoVOConfig.aperture_floor must be in (0, 1] or None, "
                              f"found {self.aperture_floor}")
        if self.stereo_outlier_px is not None and not self.stereo_outlier_px > 0:
            raise ConfigError(f"StereoVOConfig.stereo_outlier_px must be > 0 or None, found "
                              f"{self.stereo_outlier_px}")
        if self.stereo_check_window is not None and (
                self.stereo_check_window < 3 or self.stereo_check_window % 2 == 0):
            raise ConfigError(f"StereoVOConfig.stereo_check_window must be odd and >= 3 or "
                              f"None, found {self.stereo_check_window}")
        if self.stereo_check_reach_px < 1:
            raise ConfigError(f"StereoVOConfig.stereo_check_reach_px must be >= 1, found "
                              f"{self.stereo_check_reach_px}")
        if self.ransac_px <= 0 or self.max_depth_baselines <= 0:
            raise ConfigError("StereoVOConfig: ransac_px and max_depth_baselines must be > 0")


# The place features of a keyframe that was not described (`StereoVO(describe=False)`).
_NO_PLACE_FEATURES = (np.empty((0, 2), np.float32), np.empty((0, 32), np.uint8), np.empty((0, 3)))


class StereoVO:
    """Incremental stereo VO: feed frames with `process`, collect the result with `result`."""

    def __init__(
        self,
        camera: StereoCamera,
        config: StereoVOConfig | None = None,
        executor: Executor | None = None,
        describe: bool = True,
    ) -> None:
        """Args:
            camera: rectified stereo camera.
            config: VO settings.
            executor: where the keyframes' place features are computed; they do not feed
                back into tracking, so a worker thread takes them off the tracking path
                (OpenCV releases the GIL). None computes them inline.
            describe: compute the keyframes' place features (ORB + stereo points, for loop
                verification). Without them keyframes carry no keypoints: for runs that close
                no loops, where they cost more than the tracking itself (issue 17: ~60 ms per
                keyframe on KITTI, about half of all frontend work).
        """
        self._executor = executor
        self._describe_keyframes = describe
        if not isinstance(camera, StereoCamera):
            raise ConfigError("StereoVO needs a StereoCamera (rectified stereo calibration)")
        self.camera = camera
        cfg = config or StereoVOConfig()
        cfg = replace(cfg, tracker=with_cell_for(cfg.tracker, camera.left.width,
                                                 camera.left.height, cfg.max_features))
        self.cfg = cfg
        self._K = camera.left.K
        self._intr = StereoIntrinsics.from_camera(camera)
        # The landmark depth limit, max_depth_baselines * b, as a disparity: f / that many.
        self._min_disp_px = camera.left.fx / cfg.max_depth_baselines
        self._timer = StageTimer()
        # landmarks
        self._lm_p_w = np.empty((0, 3))
        # current tracks: pixel in the previous frame and landmark id
        self._uv = np.empty((0, 2), np.float32)
        self._lm = np.empty(0, np.int64)
        # keyframes and their observations
        self._kf_T_w_c: list[np.ndarray] = []
        self._kf_meta: list[tuple[int, float, int]] = []  # frame index, t, segment
        self._kf_obs: list[tuple[np.ndarray, np.ndarray]] = []  # lm ids, (n, 3) u v uR
        # (n, 3, 3) square roots of the observations' aperture information, or None
        self._kf_sqrt_info: list[np.ndarray | None] = []
        self._kf_desc: list[Future | tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self._kf_info: list[np.ndarray | None] = []
        self._kf_n_lm: int = 0
        # per-frame bookkeeping
        self._frame_kf: list[int] = []
        self._frame_T_kf_c: list[np.ndarray] = []
        self._frame_seg: list[int] = []
        self._frame_tracks: list[tuple[np.ndarray, np.ndarray] | None] = []
        self._lost: list[int] = []
        self._segment = -1
        self._prev_img: np.ndarray | None = None
        self._prev_right: np.ndarray | None = None  # its right image (`_rematch`)
        self._tracking = False
        self._T_w_prev = np.eye(4)
        self._velocity = np.eye(4)  # T_prev_cur of the last step
        self._frames_since_kf = 0

    # ---- public -----------------------------------------------------------------------
    def process(self, frame: Frame) -> None:
        """Track one frame (stereo pair required)."""
        if frame.right is None:
            raise DatasetError(f"frame {frame.index}: stereo VO needs a right image")
        img_l = frame.left
        if not self._tracking:
            self._start_segment(frame, img_l)
            return
        T_w_c = self._track(frame, img_l)
        if T_w_c is None:
            self._lost.append(frame.index)
            self._tracking = False
            logger.warning(
                "frame %d: tracking lost (too few PnP inliers); a new segment starts. "
                "The motion across the gap is unknown.", frame.index,
            )
            self._start_segment(frame, img_l)
            return
        T_kf_c = relative(self._kf_T_w_c[-1], T_w_c)
        self._frames_since_kf += 1
        if self.cfg.keyframes.is_keyframe(
            len(self._lm), self._kf_n_lm, T_kf_c, self._frames_since_kf
        ):
            self._add_keyframe(frame, img_l, T_w_c)
            T_w_c = self._kf_T_w_c[-1]
        else:
            self._record_frame(len(self._kf_T_w_c) - 1, T_kf_c,
                               (self._lm.copy(), self._uv.copy()))
        self._velocity = relative(self._T_w_prev, T_w_c)
        self._T_w_prev = T_w_c
        self._prev_img = img_l
        self._prev_right = frame.right

    @property
    def n_keyframes(self) -> int:
        """Keyframes made so far."""
        return len(self._kf_T_w_c)

    def result(self) -> VOResult:
        """The keyframes, edges and per-frame poses so far."""
        kfs = []
        described = [d.result() if isinstance(d, Future) else d for d in self._kf_desc]
        for k, (T_w_c, (fi, t, seg), (uv, des, p_c), (lm, uvr)) in enumerate(
            zip(self._kf_T_w_c, self._kf_meta, described, self._kf_obs, strict=True)
        ):
            kfs.append(Keyframe(k, fi, t, T_w_c, seg, uv, des, p_c, track_ids=lm.copy(),
                                track_uvr=uvr.copy()))
        edges = odometry_edges(kfs, self._kf_info)
        return VOResult(
            tuple(kfs),
            edges,
            np.array(self._frame_kf, dtype=np.int64),
            np.array(self._frame_T_kf_c).reshape(-1, 4, 4),
            np.array(self._frame_seg, dtype=np.int64),
            tuple(self._lost),
            dict(self._timer.s),
            self._timer.profile(),
            tuple(self._frame_tracks),
        )

    # ---- internals --------------------------------------------------------------------
    def _record_frame(self, kf: int, T_kf_c: np.ndarray,
                      tracks: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        self._frame_tracks.append(tracks)
        self._frame_kf.append(kf)
        self._frame_T_kf_c.append(T_kf_c)
        self._frame_seg.append(self._segment)

    def _start_segment(self, frame: Frame, img_l: np.ndarray) -> None:
        """Start a segment at this frame if it has enough stereo landmarks.

        The new segment is placed at the last known pose; no odometry edge links it to the
        previous one, so no motion is claimed across the gap. A frame too poor to start from
        (e.g. blank) stays attached to the last pose and the next frame tries again.
        """
        self._uv = np.empty((0, 2), np.float32)
        self._lm = np.empty(0, np.int64)
        # The velocity is kept: the vehicle does not stop when tracking does, and the
        # constant-velocity prediction is only the next frame's starting point (LK seeds,
        # PnP guess), never claimed as the motion across the gap.
        self._prev_img = img_l
        self._prev_right = frame.right
        # No window check at a segment's start: it has no tracks yet, and at speed the next
        # frame (a standing-still prediction) needs every landmark it can get (fast seed 2:
        # 80 landmarks, 74 checked, and frames 1-2 were lost)
        candidate = self._stereo_features(frame, self._T_w_prev, check=False)
        if len(candidate[0]) < self.cfg.min_inliers and self._kf_T_w_c:
            if not self._lost or self._lost[-1] != frame.index:
                self._lost.append(frame.index)
            self._record_frame(len(self._kf_T_w_c) - 1,
                               relative(self._kf_T_w_c[-1], self._T_w_prev))
            return
        self._segment += 1
        self._add_keyframe(frame, img_l, self._T_w_prev, candidate)
        self._T_w_prev = self._kf_T_w_c[-1]
        self._tracking = True

    def _track(self, frame: Frame, img_l: np.ndarray) -> np.ndarray | None:
        """The current pose T_w_c, tracked from the constant-velocity prediction; where that
        fails (too few LK tracks or PnP inliers: a motion the prediction does not know, as
        on the first frames of a segment at speed), from descriptor matches instead
        (`_rematch`), whose pose then seeds LK again. None when both fail."""
        T_w_c = self._track_from(img_l, self._T_w_prev @ self._velocity)
        if T_w_c is not None or not self.cfg.rematch:
            return T_w_c
        T_w_guess = self._rematch(img_l)
        if T_w_guess is None:
            T_w_guess = self._coarse_pose(img_l)
        if T_w_guess is None:
            return None
        return self._track_from(img_l, T_w_guess)

    def _coarse_pose(self, img_l: np.ndarray) -> np.ndarray | None:
        """A rough pose of the current frame for `_track_from` to start from, when neither
        the prediction nor descriptor matches give one: plain LK without a prediction, two
        pyramid levels wider (a reach of about 4x), then PnP on whatever it tracked. Far
        points move little and keep their shape, so some track even when near ones cannot;
        this pose only seeds the tracking, whose own PnP must then pass `min_inliers`.
        T_w_c or None."""
        cfg = self.cfg
        t0 = self._timer.now()
        assert self._prev_img is not None  # set by _start_segment before any tracking
        wide = replace(cfg.tracker, lk_levels=cfg.tracker.lk_levels + 2)
        uv, ok = track(self._prev_img, img_l, self._uv, wide)
        T_w_c = None
        # PnP needs 6 points; twice that for RANSAC to have a choice
        seed_min = max(12, cfg.min_inliers // 2)
        if ok.sum() >= seed_min:
            T_c_w = pnp_pose(self._lm_p_w[self._lm[ok]], uv[ok].astype(np.float64), self._K,
                             inverse(self._T_w_prev), cfg.ransac_px, cfg.ransac_iterations,
                             seed_min)
            T_w_c = None if T_c_w is None else inverse(T_c_w)
        logger.debug("coarse pose: %d of %d tracked, pose %s", int(ok.sum()), len(ok),
                     "found" if T_w_c is not None else "not found")
        self._timer.add("rematch", t0)
        return T_w_c

    def _track_from(self, img_l: np.ndarray, T_w_pred: np.ndarray) -> np.ndarray | None:
        """LK tracks seeded by the prediction T_w_pred, then PnP: T_w_c or None."""
        cfg = self.cfg
        t0 = self._timer.now()
        T_c_w_pred = inverse(T_w_pred)
        p_w = self._lm_p_w[self._lm]
        p_c = transform_points(T_c_w_pred, p_w)
        guess = self._uv.copy()
        front = p_c[:, 2] > 0.5
        guess[front] = self.camera.left.project(p_c[front]).astype(np.float32)
        uv, ok = self._track_lk(img_l, p_w, front, guess, relative(self._T_w_prev, T_w_pred))
        t0 = self._timer.add("track", t0)
        if ok.sum() < cfg.min_inliers:
            return None
        obj = np.ascontiguousarray(p_w[ok])
        img = np.ascontiguousarray(uv[ok], dtype=np.float64)
        T_c_w = pnp_pose(obj, img, self._K, T_c_w_pred, cfg.ransac_px, cfg.ransac_iterations,
                         cfg.min_inliers)
        if T_c_w is None:
            return None
        proj = self.camera.left.project(transform_points(T_c_w, obj))
        good = np.linalg.norm(proj - img, axis=1) < cfg.ransac_px
        if good.sum() < cfg.min_inliers:
            return None
        idx = np.flatnonzero(ok)[good]
        self._uv = uv[idx]
        self._lm = self._lm[idx]
        self._timer.add("pnp", t0)
        return inverse(T_c_w)

    def _rematch(self, img_l: np.ndarray) -> np.ndarray | None:
        """A pose for the current frame from ORB matches between the previous stereo pair and
        the current image, whatever the motion: multi-scale ORB features of the previous left
        image with their stereo depth, matched to multi-scale ORB features of the current one
        by mutual nearest neighbours that pass Lowe's ratio test (which drops the look-alikes
        of repeated structure, e.g. guard-rail posts), then PnP RANSAC. T_w_c or None.

        Issue 11 (fast seed 8, whose first 8 frames were lost): describing the previous
        image's own multi-scale features, not only the tracks at one scale, is what finds the
        motion of a standing start at 2.5 m a frame on a sparse view: 344 stereo points
        against 59 tracks, 114 matches against 2-4, the pose 0.016 m from the truth (the
        tracks' matches found none, and the coarse pose, `_coarse_pose`, was 2.1 m off)."""
        cfg = self.cfg
        t0 = self._timer.now()
        # set by _start_segment before any tracking
        assert self._prev_img is not None and self._prev_right is not None
        uv_p, des_p = orb_features(self._prev_img, cfg.place_features)
        uR_p, ok_p = stereo_match(self._prev_img, self._prev_right, uv_p, cfg.tracker)
        uv_p, des_p, uR_p = uv_p[ok_p], des_p[ok_p], uR_p[ok_p]
        uv_o, des_o = orb_features(img_l, cfg.place_features)
        pairs = match_binary(des_p, des_o, cfg.rematch_ratio)
        T_w_c = None
        if len(pairs) >= cfg.min_inliers:
            i = pairs[:, 0]
            z = self.camera.depth_from_disparity(uv_p[i, 0].astype(np.float64) - uR_p[i])
            p_w = transform_points(self._T_w_prev, self.camera.left.backproject(uv_p[i], z))
            T_c_w = pnp_pose(p_w, uv_o[pairs[:, 1]].astype(np.float64), self._K,
                             inverse(self._T_w_prev), cfg.ransac_px, cfg.ransac_iterations,
                             cfg.min_inliers)
            T_w_c = None if T_c_w is None else inverse(T_c_w)
        logger.debug("rematch: %d stereo ORB features, %d matches, pose %s", len(uv_p),
                     len(pairs), "found" if T_w_c is not None else "not found")
        self._timer.add("rematch", t0)
        return T_w_c

    def _track_lk(
        self, img_l: np.ndarray, p_w: np.ndarray, front: np.ndarray, guess: np.ndarray,
        T_prev_pred: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:
        """LK from the previous frame, seeded with the predicted pixels; the landmarks whose
        patches the predicted motion deforms by more than `warp_min` (fast forward motion:
        near points grow from frame to frame, and plain LK loses them) are tracked in
        patches warped by that motion (`track_warped`), the others with plain LK.

        Args:
            img_l: the current left image.
            p_w: (N, 3) the tracks' landmarks (world, m); front: (N,) predicted in front.
            guess: (N, 2) predicted pixels.
            T_prev_pred: (4, 4) the predicted pose in the previous frame.

        Returns:
            uv (N, 2) float32 tracked pixels and ok (N,) bool.
        """
        tc = self.cfg.tracker
        assert self._prev_img is not None  # set by _start_segment before any tracking
        warp = np.zeros(len(p_w), bool)
        A = np.empty((0, 2, 2))
        if tc.warp_min is not None and len(p_w):
            cam = self.camera.left
            p_prev = transform_points(inverse(self._T_w_prev), p_w)
            cand = np.flatnonzero(front & (p_prev[:, 2] > 0.5))
            A = patch_affine(inverse(T_prev_pred), p_prev[cand], cam.fx, cam.fy)
            deform = np.abs(A - np.eye(2)).reshape(len(A), -1).max(axis=1)
            big = deform > tc.warp_min
            warp[cand[big]] = True
            A = A[big]
        uv = np.empty((len(p_w), 2), np.float32)
        ok = np.zeros(len(p_w), bool)
        plain = ~warp
        uv[plain], ok[plain] = track(self._prev_img, img_l, self._uv[plain], tc,
                                     uv_b_guess=guess[plain])
        if warp.any():
            uv[warp], ok[warp] = track_warped(self._prev_img, img_l, self._uv[warp],
                                              guess[warp], A, tc)
        return uv, ok

    def _stereo_features(
        self, frame: Frame, T_w_c: np.ndarray, check: bool = True
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Stereo-match tracked features and new bucketed corners at a keyframe; with
        `check`, the new corners' matches must pass `stereo_window_check` (see
        `StereoVOConfig.stereo_check_window`).

        Returns:
            new_uv (M, 2) and uR_new (M,) of new features with usable depth, and uR_tr (K,),
            ok_tr (K,) for the current tracks.
        """
        cfg = self.cfg
        tc = cfg.tracker
        assert frame.right is not None  # process() rejects frames without a right image
        t0 = self._timer.now()
        T_c_w = inverse(T_w_c)
        p_c_tracked = transform_points(T_c_w, self._lm_p_w[self._lm])
        disp_guess = self.camera.fb / np.maximum(p_c_tracked[:, 2], 1e-3)
        new_uv = detect_bucketed(frame.left, self._uv, cfg.max_features - len(self._uv), tc)
        # One LK call for tracked and new features: each call builds both images' pyramids
        # again (OpenCV's Python binding takes no prebuilt ones), and LK treats every point on
        # its own, so this is the same result as two calls. New features start from zero
        # disparity, which is what LK does without a guess.
        n_tr = len(self._uv)
        uR, ok = stereo_match(
            frame.left, frame.right, np.concatenate([self._uv, new_uv]), tc,
            np.concatenate([disp_guess, np.zeros(len(new_uv))]),
        )
        if check and cfg.stereo_check_window is not None and n_tr < len(ok):
            idx = n_tr + np.flatnonzero(ok[n_tr:])
            ok[idx] = stereo_window_check(frame.left, frame.right, new_uv[idx - n_tr], uR[idx],
                                          cfg.stereo_check_window, cfg.stereo_check_reach_px)
        uR_tr, ok_tr, uR_new, ok_new = uR[:n_tr], ok[:n_tr], uR[n_tr:], ok[n_tr:]
        disp = np.where(ok_new, new_uv[:, 0] - uR_new, -np.inf)
        min_disp = self._min_disp_px
        # With a short baseline (EuRoC's 11 cm) or an open scene, few points are near enough:
        # then the nearest `min_landmarks` points are taken, however far, rather than losing
        # track for want of landmarks.
        need = cfg.min_landmarks - int(np.sum(ok_tr))
        if need > 0 and np.sum(disp >= min_disp) < need:
            nearest = np.sort(disp[np.isfinite(disp)])[::-1]
            if len(nearest):
                min_disp = min(min_disp, float(nearest[min(need, len(nearest)) - 1]))
        ok_new &= disp >= min_disp
        self._timer.add("stereo", t0)
        return new_uv[ok_new], uR_new[ok_new], uR_tr, ok_tr

    def _add_keyframe(
        self,
        frame: Frame,
        img_l: np.ndarray,
        T_w_c: np.ndarray,
        stereo: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None,
    ) -> None:
        new_uv, uR_new, uR_tr, ok_tr = stereo or self._stereo_features(frame, T_w_c)
        z_new = self.camera.depth_from_disparity(new_uv[:, 0] - uR_new)
        p_c_new = self.camera.left.backproject(new_uv, z_new)
        new_ids = np.arange(len(self._lm_p_w), len(self._lm_p_w) + len(new_uv))
        self._lm_p_w = np.concatenate([self._lm_p_w, p_c_new @ T_w_c[:3, :3].T + T_w_c[:3, 3]])
        uv_all = np.concatenate([self._uv, new_uv]).astype(np.float32)
        uR_all = np.concatenate([np.where(ok_tr, uR_tr, np.nan), uR_new]).astype(np.float64)
        lm_all = np.concatenate([self._lm, new_ids])
        self._uv, self._lm = uv_all, lm_all
        uvr = np.column_stack([uv_all.astype(np.float64), uR_all])
        self._kf_T_w_c.append(T_w_c.copy())
        self._kf_meta.append((frame.index, frame.t, self._segment))
        self._kf_obs.append((lm_all, uvr))
        self._kf_sqrt_info.append(self._sqrt_info(img_l, uv_all))
        self._kf_info.append(None)
        k = len(self._kf_T_w_c) - 1
        if k > 0 and self._kf_meta[k - 1][2] == self._segment:
            self._local_ba()
        if not self._describe_keyframes:
            self._kf_desc.append(_NO_PLACE_FEATURES)
        elif self._executor is None:
            t0 = self._timer.now()
            self._kf_desc.append(self._describe(frame, uv_all, uR_all))
            self._timer.add("describe", t0)
        else:
            self._kf_desc.append(self._executor.submit(self._describe, frame, uv_all, uR_all))
        self._record_frame(k, np.eye(4))
        self._kf_n_lm = len(self._lm)
        self._frames_since_kf = 0

    def _describe(
        self, frame: Frame, uv_tracked: np.ndarray, uR_tracked: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Keyframe features for loop verification: the tracked corners (sub-pixel LK
        positions, described by single-scale ORB) plus multi-scale ORB features (scale
        invariance matters when a place is revisited from farther away), all with stereo
        depth where the right image has a match and the point is within the landmark depth
        limit."""
        assert frame.right is not None  # process() rejects frames without a right image
        des_t, kept = orb_descriptors(frame.left, uv_tracked)
        uv_o, des_o = orb_features(frame.left, self.cfg.place_features)
        uR_o, ok_o = stereo_match(frame.left, frame.right, uv_o, self.cfg.tracker)
        uv = np.concatenate([uv_tracked[kept], uv_o]).astype(np.float32)
        uR = np.concatenate([uR_tracked[kept], np.where(ok_o, uR_o, np.nan)])
        disp = uv[:, 0].astype(np.float64) - uR
        # The landmarks' depth limit applies here too: far points' depths are too noisy for
        # the PnP of a loop verification.
        valid = np.isfinite(disp) & (disp >= self._min_disp_px)
        z = np.where(valid, self.camera.depth_from_disparity(np.where(valid, disp, 1.0)), np.nan)
        return uv, np.concatenate([des_t, des_o]), self.camera.left.backproject(uv, z)

    def _drop_stereo_outliers(self, ks: list[int], rows: np.ndarray, T_c_w: np.ndarray,
                              p_w: np.ndarray, obs: Observations) -> None:
        """Forget the right-image match of every window observation whose disparity the
        adjusted landmark and pose miss by more than `stereo_outlier_px`: a wrong match (a
        look-alike post; on the fast drive, far-rail points next to the median rail, matched
        with the median rail's disparity) would otherwise keep pulling the landmark towards
        its depth in every later window.

        Args:
            ks: the window's keyframes; rows: (n,) each observation's row in the window's
                concatenated keyframe observations; T_c_w (len(ks), 4, 4), p_w (M, 3) and
                obs: the adjusted poses, landmarks and observations.
        """
        assert self.cfg.stereo_outlier_px is not None
        miss_uR = pixel_residuals(T_c_w, p_w, obs, self._intr)[:, 2]
        with np.errstate(invalid="ignore"):
            bad = np.abs(miss_uR) > self.cfg.stereo_outlier_px
        if not bad.any():
            return
        starts = np.cumsum([0] + [len(self._kf_obs[k][0]) for k in ks])
        for r in rows[bad]:
            i = int(np.searchsorted(starts, r, side="right")) - 1
            self._kf_obs[ks[i]][1][r - starts[i], 2] = np.nan

    def _sqrt_info(self, img_l: np.ndarray, uv: np.ndarray) -> np.ndarray | None:
        """(n, 3, 3) upper-triangular U, U^T U the information of an observation (u, v, uR)
        at the (n, 2) pixels uv of the keyframe image img_l: the aperture information M of
        (u, v), and M_uu for the right u (found on the same row, where only the u direction
        is searched). None when `aperture_floor` is None."""
        floor = self.cfg.aperture_floor
        if floor is None:
            return None
        M = aperture_information(img_l, uv, self.cfg.tracker.lk_window, floor)
        U = np.zeros((len(uv), 3, 3))
        U[:, :2, :2] = np.swapaxes(np.linalg.cholesky(M), 1, 2)
        U[:, 2, 2] = np.sqrt(M[:, 0, 0])
        return U

    def _local_ba(self) -> None:
        t0 = self._timer.now()
        k_new = len(self._kf_T_w_c) - 1
        seg = self._segment
        ks = [k for k in range(max(0, k_new - self.cfg.window + 1), k_new + 1)
              if self._kf_meta[k][2] == seg]
        lm_ids = np.concatenate([self._kf_obs[k][0] for k in ks])
        uvr = np.concatenate([self._kf_obs[k][1] for k in ks])
        pose_idx = np.concatenate([np.full(len(self._kf_obs[k][0]), i) for i, k in enumerate(ks)])
        infos = [self._kf_sqrt_info[k] for k in ks]
        sqrt_info = None if any(U is None for U in infos) else np.concatenate(
            [U for U in infos if U is not None])
        # Only landmarks with a stereo observation inside the window are well constrained.
        stereo_lm = np.unique(lm_ids[np.isfinite(uvr[:, 2])])
        use = np.isin(lm_ids, stereo_lm)
        uniq, local = np.unique(lm_ids[use], return_inverse=True)
        obs = Observations(pose_idx[use], local, uvr[use],
                           None if sqrt_info is None else sqrt_info[use])
        T_c_w = inverse(np.stack([self._kf_T_w_c[k] for k in ks]))
        fixed = np.zeros(len(ks), bool)
        fixed[0] = True
        T_c_w, p_w, _, _ = bundle_adjust(T_c_w, self._lm_p_w[uniq], obs, self._intr, fixed,
                                         self.cfg.ba)
        self._lm_p_w[uniq] = p_w
        T_w_c = inverse(T_c_w)
        for i, k in enumerate(ks):
            self._kf_T_w_c[k] = T_w_c[i]
        if self.cfg.stereo_outlier_px is not None:
            self._drop_stereo_outliers(ks, np.flatnonzero(use), T_c_w, p_w, obs)
        # Drop current tracks whose landmark the adjustment cannot explain.
        err = reprojection_errors(T_c_w, p_w, obs, self._intr)
        bad_lm = uniq[obs.lm_idx[(obs.pose_idx == len(ks) - 1) & (err > 2 * self.cfg.ransac_px)]]
        keep = ~np.isin(self._lm, bad_lm)
        self._uv, self._lm = self._uv[keep], self._lm[keep]
        # Information of the new edge: the last two keyframes, the older one fixed.
        two = obs.pose_idx >= len(ks) - 2
        obs2 = obs.take(two)
        u2, l2 = np.unique(obs2.lm_idx, return_inverse=True)
        obs2 = Observations(obs2.pose_idx - (len(ks) - 2), l2, obs2.uvr, obs2.sqrt_info)
        info = pose_information(T_c_w[-2:], p_w[u2], obs2, self._intr,
                                np.array([True, False]), self.cfg.ba)
        self._kf_info[k_new] = info + 1e-9 * np.eye(6)
        self._timer.add("ba", t0)


def run_stereo_vo(
    frames: Iterable[Frame],
    camera: StereoCamera,
    config: StereoVOConfig | None = None,
    total: int = 0,
    progress: Progress = no_progress,
) -> VOResult:
    """Run the stereo VO over frames.

    Args:
        frames: frames in time order (stereo).
        camera: rectified stereo camera.
        config: VO settings.
        total: number of frames, for progress reporting.
        progress: callback(done, total, message).

    Returns:
        The VO result.
    """
    vo = StereoVO(camera, config)
    with frontend_threads():
        for n, frame in enumerate(frames, start=1):
            vo.process(frame)
            progress(n, total, "")
    return vo.result()
