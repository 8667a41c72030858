"""Monocular visual odometry: two-view initialisation, PnP tracking, windowed bundle adjustment.

The scale of a monocular reconstruction is unknown: it is set once, by the first two
keyframes (their distance is 1 unit), and then carried, with drift, by the landmarks. Every
result of this module is therefore in *VO units*, not metres; evaluate it with a Sim(3)
alignment, or fix the scale from outside (GPS, a known distance).

Per segment:

1. **Initialisation.** Corners (bucketed FAST, one per grid cell) of a reference frame are
   tracked (Lucas-Kanade) frame by frame until their median displacement exceeds
   `init_parallax_px`. An essential matrix and a homography are fitted (RANSAC); when the
   homography explains the matches as well as the epipolar geometry (ORB-SLAM's score ratio
   `R_H = S_H / (S_H + S_F) > homography_ratio`) the motion is rotation-dominant or the scene
   planar and the pair is not used: the reference moves on and initialisation tries again.
   Otherwise the relative pose is recovered from E, its inliers are triangulated, and the
   frames in between are placed by PnP on those points.
2. **Tracking.** Landmarks are tracked from the previous frame, predicted by a
   constant-velocity model, and the pose comes from PnP RANSAC refined by Levenberg-Marquardt.
3. **Keyframes** when the tracked share of the last keyframe's landmarks falls below
   `min_tracked_ratio`, or after `max_frames` frames. At a keyframe, features first seen at
   an earlier keyframe of the window are triangulated when their rays meet at more than
   `min_parallax_deg`; new corners fill empty cells; and the last `window` keyframes are
   bundle-adjusted with the two oldest held fixed (which fixes the gauge *and* the scale).
4. **Loss.** Too few PnP inliers ends the segment; the next frames initialise a new one, in
   its own scale, with no odometry edge across the gap (as the stereo VO does).

Each odometry edge carries the information of the relative pose from the window's bundle
adjustment with the landmarks marginalised (in VO units for the translation).

Cohesion (over 500 lines, one algorithm): `MonoVO` is one state machine (initialisation, tracking,
keyframes, loss) over shared tracking state.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from dataclasses import dataclass, field, replace

import numpy as np

from fabslam.core.camera import PinholeCamera
from fabslam.core.errors import ConfigError, DatasetError
from fabslam.core.geometry import inverse, make_pose, relative, so3_exp, so3_log, transform_points
from fabslam.core.progress import Progress, no_progress
from sequences.base import Frame
from vo_frontend.bundle import (
    BAConfig,
    Observations,
    StereoIntrinsics,
    bundle_adjust,
    pose_information,
    reprojection_errors,
)
from vo_frontend.features import (
    TrackerConfig,
    detect_bucketed,
    orb_descriptors,
    orb_features,
    track,
    with_cell_for,
)
from vo_frontend.keyframes import Keyframe, VOResult, odometry_edges
from vo_frontend.pnp import pnp_pose
from vo_frontend.stage_timer import StageTimer
from vo_frontend.two_view import TwoViewConfig, TwoViewInit, triangulate, two_view_init

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class MonoVOConfig:
    """Settings of the monocular VO.

    Attributes:
        max_features: corners tracked at most.
        place_features: multi-scale ORB features described per keyframe (for verification).
        min_inliers: fewer PnP inliers than this is a tracking failure.
        ransac_px: PnP and two-view RANSAC inlier threshold (px).
        ransac_iterations: PnP RANSAC iterations.
        init_parallax_px: median corner displacement from the reference frame before a
            two-view initialisation is tried (px). 1.5 % of the image diagonal: on the
            synthetic town at 10 Hz this is reached after 2-4 frames of driving.
        init_max_frames: frames a reference may be kept waiting for parallax before it is
            replaced by the current frame (a static camera never initialises).
        homography_ratio: ORB-SLAM's model selection threshold on S_H / (S_H + S_F) (0.45
            in Mur-Artal et al. 2015).
        min_init_points: triangulated points an initialisation needs.
        min_parallax_deg: smallest angle between the two rays of a triangulated point; below
            it depth is too uncertain (1 degree, ORB-SLAM's initialisation value).
        min_tracked_ratio: new keyframe when fewer than this share of the last keyframe's
            landmarks is still tracked.
        max_frames: new keyframe at least every this many frames.
        window: keyframes in the bundle-adjustment window (the two oldest held fixed).

    `max_frames` and `window` were chosen on three synthetic towns (seeds 3, 5 and 11,
    200-300 frames at 7-12 m/s, 10 Hz; never on the KITTI clip): max_frames 3 with a window
    of 7 gave the lowest mean Sim(3) ATE (0.15 m) and KITTI segment error (0.26 %), against
    0.19 m / 0.42 % for (4, 7), 0.18 m / 0.35 % for (4, 10) and 0.16 m / 0.27 % for (3, 10);
    2 frames gave keyframe baselines too short to triangulate (0.67 m on seed 5).
        scale_sigma_rel: relative standard deviation of the distance between consecutive
            keyframes stated by an odometry edge (`scale_information`); the two-view
            information alone is singular along the baseline.
        tracker, ba: component settings.
    """

    max_features: int = 1000
    place_features: int = 1000
    min_inliers: int = 30
    ransac_px: float = 2.0
    ransac_iterations: int = 100
    init_parallax_px: float | None = None
    init_max_frames: int = 30
    homography_ratio: float = 0.45
    min_init_points: int = 60
    min_parallax_deg: float = 1.0
    min_tracked_ratio: float = 0.6
    max_frames: int = 3
    window: int = 7
    scale_sigma_rel: float = 0.05
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    ba: BAConfig = field(default_factory=BAConfig)

    def __post_init__(self) -> None:
        if self.max_features < 50 or self.min_inliers < 6:
            raise ConfigError("MonoVOConfig: max_features >= 50 and min_inliers >= 6 needed")
        if self.window < 3:
            raise ConfigError(f"MonoVOConfig.window must be >= 3, found {self.window}")
        if self.ransac_px <= 0 or self.min_parallax_deg <= 0 or self.scale_sigma_rel <= 0:
            raise ConfigError("MonoVOConfig: ransac_px, min_parallax_deg and scale_sigma_rel "
                              "must be > 0")
        if self.init_parallax_px is not None and self.init_parallax_px <= 0:
            raise ConfigError("MonoVOConfig.init_parallax_px must be > 0")
        if not 0 < self.homography_ratio < 1 or not 0 < self.min_tracked_ratio <= 1:
            raise ConfigError("MonoVOConfig: homography_ratio in (0, 1), "
                              "min_tracked_ratio in (0, 1]")
        if self.max_frames < 1 or self.init_max_frames < 1 or self.min_init_points < 8:
            raise ConfigError("MonoVOConfig: max_frames, init_max_frames >= 1, "
                              "min_init_points >= 8")


class MonoVO:
    """Incremental monocular VO: feed frames with `process`, collect the result with `result`.

    Landmarks are created untriangulated when a corner is first detected at a keyframe (their
    first observation) and triangulated at a later keyframe once their rays are far enough
    apart. Only triangulated landmarks feed PnP and the bundle adjustment.
    """

    def __init__(self, camera: PinholeCamera, config: MonoVOConfig | None = None) -> None:
        cfg = config or MonoVOConfig()
        cfg = replace(cfg, tracker=with_cell_for(cfg.tracker, camera.width, camera.height,
                                                 cfg.max_features))
        if cfg.init_parallax_px is None:
            cfg = replace(cfg, init_parallax_px=0.015 * float(np.hypot(camera.width,
                                                                       camera.height)))
        self.cfg = cfg
        self._two_view = TwoViewConfig(cfg.ransac_px, cfg.homography_ratio, cfg.min_init_points,
                                       cfg.min_parallax_deg, cfg.ba)
        self.camera = camera
        self._K = camera.K
        # b is unused: every observation is monocular (right u NaN).
        self._intr = StereoIntrinsics(camera.fx, camera.fy, camera.cx, camera.cy, 0.0)
        self._timer = StageTimer()
        # landmarks: position (NaN until triangulated), first keyframe and pixel there
        self._lm_p_w = np.empty((0, 3))
        self._lm_kf = np.empty(0, np.int64)
        self._lm_uv0 = np.empty((0, 2))
        # current tracks
        self._uv = np.empty((0, 2), np.float32)
        self._lm = np.empty(0, np.int64)
        # keyframes
        self._kf_T_w_c: list[np.ndarray] = []
        self._kf_meta: list[tuple[int, float, int]] = []
        self._kf_obs: list[tuple[np.ndarray, np.ndarray]] = []  # lm ids, (n, 3) u v NaN
        self._kf_desc: list[tuple[np.ndarray, np.ndarray]] = []
        self._kf_desc_lm: list[np.ndarray] = []  # landmark of each described feature, -1: none
        self._kf_info: list[np.ndarray | None] = []
        self._kf_n_tri = 0
        # frames
        self._frame_kf: list[int] = []
        self._frame_T_kf_c: list[np.ndarray] = []
        self._frame_seg: list[int] = []
        self._frame_idx: list[int] = []
        self._lost: list[int] = []
        self._not_reconstructed: dict[int, str] = {}
        self._segment = -1
        self._T_w_prev = np.eye(4)
        self._velocity = np.eye(4)
        self._prev_img: np.ndarray | None = None
        self._frames_since_kf = 0
        # initialisation state: reference frame and the corners tracked from it
        self._init: dict | None = None
        self._pending: list[Frame] = []

    # ---- public -----------------------------------------------------------------------
    @property
    def n_keyframes(self) -> int:
        return len(self._kf_T_w_c)

    def keyframe_frame_index(self, k: int) -> int:
        """Input frame index of keyframe k."""
        return self._kf_meta[k][0]

    @property
    def not_reconstructed(self) -> dict[int, str]:
        """Frames held at the last pose instead of being reconstructed, with the reason."""
        return dict(self._not_reconstructed)

    def process(self, frame: Frame) -> None:
        """Track one frame (its left image; a right image is ignored)."""
        img = frame.left
        if self._init is not None or self._segment < 0 or self._prev_img is None:
            self._initialise(frame)
            return
        T_w_c = self._track(img)
        if T_w_c is None:
            self._lost.append(frame.index)
            logger.warning("frame %d: monocular tracking lost; a new segment starts (its scale "
                           "is unrelated to the previous one)", frame.index)
            self._init = None
            self._initialise(frame)
            return
        self._frames_since_kf += 1
        n_tri = int(np.sum(np.isfinite(self._lm_p_w[self._lm, 0]))) if len(self._lm) else 0
        if (n_tri < self.cfg.min_tracked_ratio * self._kf_n_tri
                or self._frames_since_kf >= self.cfg.max_frames):
            self._add_keyframe(frame, T_w_c)
            T_w_c = self._kf_T_w_c[-1]
        else:
            self._record_frame(len(self._kf_T_w_c) - 1, relative(self._kf_T_w_c[-1], T_w_c),
                               frame.index)
        self._velocity = relative(self._T_w_prev, T_w_c)
        self._T_w_prev = T_w_c
        self._prev_img = img

    def result(self) -> VOResult:
        """The keyframes, edges and per-frame poses so far (frames of a segment that never
        initialised are held at the last pose and listed in `not_reconstructed`)."""
        for f in self._pending:
            self._hold(f.index, "monocular initialisation not reached by the end")
        self._pending = []
        kfs = [
            Keyframe(k, fi, t, T_w_c, seg, uv, des, None, self._landmarks_c(T_w_c, lm))
            for k, (T_w_c, (fi, t, seg), (uv, des), lm) in enumerate(
                zip(self._kf_T_w_c, self._kf_meta, self._kf_desc, self._kf_desc_lm, strict=True)
            )
        ]
        edges = odometry_edges(kfs, self._kf_info)
        if not kfs:
            raise DatasetError(
                f"monocular VO: no frame could be initialised ({len(self._frame_idx)} frames; "
                f"first reason: {next(iter(self._not_reconstructed.values()), 'too few frames')})"
            )
        order = np.argsort(np.array(self._frame_idx, dtype=np.int64), kind="stable")
        return VOResult(
            tuple(kfs),
            edges,
            np.array(self._frame_kf, dtype=np.int64)[order],
            np.array(self._frame_T_kf_c).reshape(-1, 4, 4)[order],
            np.array(self._frame_seg, dtype=np.int64)[order],
            tuple(self._lost),
            dict(self._timer.s),
            self._timer.profile(),
        )

    def _landmarks_c(self, T_w_c: np.ndarray, lm: np.ndarray) -> np.ndarray:
        """(n, 3) landmarks of a keyframe's described features in its camera frame (VO
        units, the final bundle-adjusted positions), NaN where a feature has none."""
        p_w = np.full((len(lm), 3), np.nan)
        has = lm >= 0
        p_w[has] = self._lm_p_w[lm[has]]
        return transform_points(inverse(T_w_c), p_w)

    # ---- bookkeeping ------------------------------------------------------------------
    def _record_frame(self, kf: int, T_kf_c: np.ndarray, index: int) -> None:
        # Frames are recorded out of order (an initialisation places the frames it waited
        # for only once it succeeds), so each keeps its index for `result` to sort by.
        self._frame_kf.append(kf)
        self._frame_T_kf_c.append(T_kf_c)
        self._frame_seg.append(max(self._segment, 0))
        self._frame_idx.append(index)

    def _hold(self, index: int, reason: str) -> None:
        """A frame that cannot be reconstructed: held at the last pose (or the origin)."""
        self._not_reconstructed[index] = reason
        if self._kf_T_w_c:
            self._record_frame(len(self._kf_T_w_c) - 1,
                               relative(self._kf_T_w_c[-1], self._T_w_prev), index)
        else:
            # No keyframe yet: a placeholder keyframe 0 is made when the first one exists;
            # until then such frames refer to keyframe 0 at identity.
            self._record_frame(0, np.eye(4), index)

    # ---- initialisation ---------------------------------------------------------------
    def _initialise(self, frame: Frame) -> None:
        cfg = self.cfg
        img = frame.left
        if self._init is None:
            uv0 = detect_bucketed(img, np.empty((0, 2)), cfg.max_features, cfg.tracker)
            self._init = {"frame": frame, "uv0": uv0.astype(np.float32), "uv": uv0,
                          "alive": np.ones(len(uv0), bool), "tracks": []}
            self._pending = [frame]
            self._prev_img = img
            return
        st = self._init
        assert self._prev_img is not None  # set with the reference frame
        t0 = self._timer.now()
        uv, ok = track(self._prev_img, img, st["uv"], cfg.tracker)
        self._timer.add("track", t0)
        st["alive"] &= ok
        st["uv"] = uv
        st["tracks"].append((frame, uv.copy(), st["alive"].copy()))
        self._pending.append(frame)
        self._prev_img = img
        alive = st["alive"]
        if alive.sum() < cfg.min_init_points:
            self._restart_init(frame, f"{int(alive.sum())} corners survive from the reference")
            return
        disp = np.median(np.linalg.norm(uv[alive] - st["uv0"][alive], axis=1))
        if disp < cfg.init_parallax_px:
            if len(self._pending) > cfg.init_max_frames:
                self._restart_init(frame, f"median parallax {disp:.1f} px after "
                                   f"{cfg.init_max_frames} frames (static camera?)")
            return
        t0 = self._timer.now()
        res = two_view_init(st["uv0"][alive], uv[alive], self._K, self._two_view,
                            seed=frame.index)
        self._timer.add("init", t0)
        if res.reason != "ok":
            logger.info("frame %d: no initialisation from frame %d: %s", frame.index,
                        st["frame"].index, res.reason)
            if len(self._pending) > cfg.init_max_frames:
                self._restart_init(frame, res.reason)
            return
        self._start_segment(res, np.flatnonzero(alive))

    def _restart_init(self, frame: Frame, reason: str) -> None:
        """Give up the current reference: its frames are held; this frame becomes the next
        reference."""
        for f in self._pending[:-1]:
            self._hold(f.index, reason)
        self._pending = []
        self._init = None
        self._initialise(frame)

    def _start_segment(self, res: TwoViewInit, alive_idx: np.ndarray) -> None:
        cfg = self.cfg
        st = self._init
        assert st is not None
        ref: Frame = st["frame"]
        cur, uv_cur, _ = st["tracks"][-1]
        self._segment += 1
        # The segment continues from the last known pose.
        T_w_ref = self._T_w_prev.copy()
        T_w_cur = T_w_ref @ inverse(res.T_b_a)
        idx = alive_idx[res.inliers]  # corners (indices into uv0) that became landmarks
        n0 = len(self._lm_p_w)
        ids = np.arange(n0, n0 + len(idx))
        p_w = transform_points(T_w_ref, res.p_a)
        k0 = len(self._kf_T_w_c)
        self._lm_p_w = np.concatenate([self._lm_p_w, p_w])
        self._lm_kf = np.concatenate([self._lm_kf, np.full(len(idx), k0)])
        self._lm_uv0 = np.concatenate([self._lm_uv0, st["uv0"][idx].astype(np.float64)])
        # keyframe 0 of the segment: the reference
        self._push_keyframe(ref, T_w_ref, ids, st["uv0"][idx])
        self._record_frame(k0, np.eye(4), ref.index)
        # frames in between, by PnP on the new points (held at the reference when PnP fails)
        for f, uv_f, alive_f in st["tracks"][:-1]:
            good = alive_f[idx]
            T = self._pnp(p_w[good], uv_f[idx][good], inverse(T_w_ref)) if good.sum() >= \
                cfg.min_inliers else None
            if T is None:
                self._not_reconstructed[f.index] = "between initialisation frames, PnP failed"
                T = T_w_ref
            self._record_frame(k0, relative(T_w_ref, T), f.index)
        # keyframe 1: the current frame
        self._uv = uv_cur[idx].astype(np.float32)
        self._lm = ids
        self._init = None
        self._pending = []
        self._velocity = np.eye(4)
        self._T_w_prev = T_w_ref
        self._add_keyframe(cur, T_w_cur)
        self._T_w_prev = self._kf_T_w_c[-1]
        n_frames = len(st["tracks"])
        if n_frames > 1:
            # a per-frame velocity from the initialisation's span
            v = relative(self._kf_T_w_c[-2], self._kf_T_w_c[-1])
            w = so3_log(v[:3, :3]) / n_frames
            self._velocity = make_pose(so3_exp(w), v[:3, 3] / n_frames)
        logger.info("segment %d initialised between frames %d and %d (%d points)",
                    self._segment, ref.index, cur.index, len(ids))

    # ---- tracking ---------------------------------------------------------------------
    def _pnp(self, p_w: np.ndarray, uv: np.ndarray, T_c_w_guess: np.ndarray) -> np.ndarray | None:
        cfg = self.cfg
        T_c_w = pnp_pose(p_w, uv, self._K, T_c_w_guess, cfg.ransac_px, cfg.ransac_iterations,
                         cfg.min_inliers)
        return None if T_c_w is None else inverse(T_c_w)

    def _track(self, img: np.ndarray) -> np.ndarray | None:
        cfg = self.cfg
        t0 = self._timer.now()
        T_w_pred = self._T_w_prev @ self._velocity
        T_c_w_pred = inverse(T_w_pred)
        p_w = self._lm_p_w[self._lm]
        tri = np.isfinite(p_w[:, 0])
        guess = self._uv.copy()
        if tri.any():
            p_c = transform_points(T_c_w_pred, p_w[tri])
            front = p_c[:, 2] > 1e-6
            g = guess[tri]
            g[front] = self.camera.project(p_c[front]).astype(np.float32)
            guess[tri] = g
        assert self._prev_img is not None  # tracking follows an initialised frame
        uv, ok = track(self._prev_img, img, self._uv, cfg.tracker, uv_b_guess=guess)
        t0 = self._timer.add("track", t0)
        use = ok & tri
        if use.sum() < cfg.min_inliers:
            return None
        T_w_c = self._pnp(p_w[use], uv[use], T_c_w_pred)
        self._timer.add("pnp", t0)
        if T_w_c is None:
            return None
        # Drop tracks whose triangulated landmark disagrees with the pose.
        proj = np.full((len(uv), 2), np.nan)
        if tri.any():
            p_c = transform_points(inverse(T_w_c), p_w[tri])
            pr = np.full((int(tri.sum()), 2), np.nan)
            front = p_c[:, 2] > 1e-6
            pr[front] = self.camera.project(p_c[front])
            proj[tri] = pr
        err = np.linalg.norm(proj - uv, axis=1)
        keep = ok & (~tri | (err < 2 * cfg.ransac_px))
        if int(np.sum(keep & tri)) < cfg.min_inliers:
            return None
        self._uv, self._lm = uv[keep], self._lm[keep]
        return T_w_c

    # ---- keyframes --------------------------------------------------------------------
    def _push_keyframe(self, frame: Frame, T_w_c: np.ndarray, lm: np.ndarray,
                       uv: np.ndarray) -> None:
        uvr = np.column_stack([uv.astype(np.float64), np.full(len(uv), np.nan)])
        self._kf_T_w_c.append(T_w_c.copy())
        self._kf_meta.append((frame.index, frame.t, self._segment))
        self._kf_obs.append((lm.copy(), uvr))
        self._kf_info.append(None)
        t0 = self._timer.now()
        des_t, kept = orb_descriptors(frame.left, uv.astype(np.float32))
        uv_o, des_o = orb_features(frame.left, self.cfg.place_features)
        self._kf_desc.append((np.concatenate([uv[kept].astype(np.float32), uv_o]),
                              np.concatenate([des_t, des_o])))
        self._kf_desc_lm.append(np.concatenate([lm[kept], np.full(len(uv_o), -1)]))
        self._timer.add("describe", t0)

    def _add_keyframe(self, frame: Frame, T_w_c: np.ndarray) -> None:
        cfg = self.cfg
        self._push_keyframe(frame, T_w_c, self._lm, self._uv)
        k = len(self._kf_T_w_c) - 1
        t0 = self._timer.now()
        self._triangulate_new(k)
        self._timer.add("triangulate", t0)
        self._local_ba()
        # fill empty cells with new, untriangulated landmarks
        new_uv = detect_bucketed(frame.left, self._uv, cfg.max_features - len(self._uv),
                                 cfg.tracker)
        n0 = len(self._lm_p_w)
        ids = np.arange(n0, n0 + len(new_uv))
        self._lm_p_w = np.concatenate([self._lm_p_w, np.full((len(new_uv), 3), np.nan)])
        self._lm_kf = np.concatenate([self._lm_kf, np.full(len(new_uv), k)])
        self._lm_uv0 = np.concatenate([self._lm_uv0, new_uv.astype(np.float64)])
        self._uv = np.concatenate([self._uv, new_uv]).astype(np.float32)
        self._lm = np.concatenate([self._lm, ids])
        self._record_frame(k, np.eye(4), frame.index)
        self._kf_n_tri = int(np.sum(np.isfinite(self._lm_p_w[self._lm, 0])))
        self._frames_since_kf = 0

    def _triangulate_new(self, k: int) -> None:
        """Triangulate tracked landmarks first seen at an earlier keyframe of this segment."""
        cfg = self.cfg
        lm = self._lm
        cand = ~np.isfinite(self._lm_p_w[lm, 0]) & (self._lm_kf[lm] < k)
        cand &= np.array([self._kf_meta[j][2] == self._segment for j in self._lm_kf[lm]],
                         dtype=bool) if len(lm) else cand
        if not cand.any():
            return
        T_b_w = inverse(self._kf_T_w_c[k])
        ids = lm[cand]
        uv_b = self._uv[cand].astype(np.float64)
        for j in np.unique(self._lm_kf[ids]):
            sel = self._lm_kf[ids] == j
            T_a_w = inverse(self._kf_T_w_c[j])
            p_w, ang = triangulate(T_a_w, T_b_w, self._lm_uv0[ids[sel]], uv_b[sel], self._K)
            ok = np.isfinite(ang) & (ang >= cfg.min_parallax_deg)
            if ok.any():
                for T_x_w, uv_x in ((T_a_w, self._lm_uv0[ids[sel]]), (T_b_w, uv_b[sel])):
                    pc = transform_points(T_x_w, p_w)
                    pr = self.camera.project(np.where(pc[:, 2:] > 1e-9, pc, 1.0))
                    ok &= np.linalg.norm(pr - uv_x, axis=1) < cfg.ransac_px
            good = ids[sel][ok]
            self._lm_p_w[good] = p_w[ok]
            # the first observation becomes a keyframe observation of keyframe j
            lm_j, uvr_j = self._kf_obs[j]
            extra = good[~np.isin(good, lm_j)]
            if len(extra):
                uv0 = self._lm_uv0[extra]
                self._kf_obs[j] = (np.concatenate([lm_j, extra]), np.concatenate(
                    [uvr_j, np.column_stack([uv0, np.full(len(extra), np.nan)])]))

    def _local_ba(self) -> None:
        t0 = self._timer.now()
        k_new = len(self._kf_T_w_c) - 1
        seg = self._segment
        ks = [k for k in range(max(0, k_new - self.cfg.window + 1), k_new + 1)
              if self._kf_meta[k][2] == seg]
        if len(ks) < 2:
            return
        lm_ids = np.concatenate([self._kf_obs[k][0] for k in ks])
        uvr = np.concatenate([self._kf_obs[k][1] for k in ks])
        pose_idx = np.concatenate([np.full(len(self._kf_obs[k][0]), i) for i, k in enumerate(ks)])
        use = np.isfinite(self._lm_p_w[lm_ids, 0])
        # a landmark needs two observations in the window to be constrained
        uniq, local, counts = np.unique(lm_ids[use], return_inverse=True, return_counts=True)
        multi = counts[local] >= 2
        sel = np.flatnonzero(use)[multi]
        uniq, local = np.unique(lm_ids[sel], return_inverse=True)
        obs = Observations(pose_idx[sel], local, uvr[sel])
        T_c_w = inverse(np.stack([self._kf_T_w_c[k] for k in ks]))
        fixed = np.zeros(len(ks), bool)
        # Two fixed poses fix the 7-dof gauge of monocular BA (frame and scale).
        fixed[: min(2, len(ks) - 1)] = True
        if len(uniq) >= self.cfg.min_inliers:
            T_c_w, p_w, _, _ = bundle_adjust(T_c_w, self._lm_p_w[uniq], obs, self._intr, fixed,
                                             self.cfg.ba)
            self._lm_p_w[uniq] = p_w
            T_w_c = inverse(T_c_w)
            for i, k in enumerate(ks):
                self._kf_T_w_c[k] = T_w_c[i]
            err = reprojection_errors(T_c_w, p_w, obs, self._intr)
            bad = np.unique(uniq[obs.lm_idx[err > 2 * self.cfg.ransac_px]])
            self._lm_p_w[bad] = np.nan
            keep = ~np.isin(self._lm, bad)
            self._uv, self._lm = self._uv[keep], self._lm[keep]
            # Information of the new edge: the last two keyframes, the older one fixed,
            # the landmarks they share marginalised.
            two = (obs.pose_idx >= len(ks) - 2) & ~np.isin(uniq[obs.lm_idx], bad)
            obs2 = Observations(obs.pose_idx[two] - (len(ks) - 2), obs.lm_idx[two],
                                obs.uvr[two])
            u2, l2, c2 = np.unique(obs2.lm_idx, return_inverse=True, return_counts=True)
            both = c2[l2] >= 2
            obs2 = Observations(obs2.pose_idx[both], np.unique(l2[both], return_inverse=True)[1],
                                obs2.uvr[both])
            p2 = p_w[u2[np.unique(l2[both])]]
            if len(p2) >= 6:
                info = pose_information(T_c_w[-2:], p2, obs2, self._intr,
                                        np.array([True, False]), self.cfg.ba)
                self._kf_info[k_new] = info + scale_information(T_c_w[-2], T_c_w[-1],
                                                                self.cfg.scale_sigma_rel)
        self._timer.add("ba", t0)


def scale_information(T_ci_w: np.ndarray, T_cj_w: np.ndarray, sigma_rel: float) -> np.ndarray:
    """Information (6, 6) of the distance between two keyframes, in the left-perturbation
    coordinates of keyframe j (rotation first, as `pose_information`).

    Two views alone do not observe their distance: the information of their relative pose
    is singular along the baseline. What carries the scale from keyframe to keyframe is the
    window's landmarks, so the edge states the distance it has, to `sigma_rel` of itself.
    With the perturbation T_cj_w <- Exp(delta) T_cj_w, camera i sits at p = T_cj_w c_i and
    its distance changes by u . v (u = p / |p|; the rotation moves p perpendicular to u).

    Args:
        T_ci_w, T_cj_w: (4, 4) world-to-camera poses of keyframes i and j.
        sigma_rel: standard deviation of the distance, relative to it.

    Returns:
        (6, 6) information, rank one (zero when the keyframes coincide).
    """
    p = transform_points(T_cj_w, inverse(T_ci_w)[None, :3, 3])[0]
    d = float(np.linalg.norm(p))
    info = np.zeros((6, 6))
    if d > 0:
        u = p / d
        info[3:, 3:] = np.outer(u, u) / (sigma_rel * d) ** 2
    return info


def run_mono_vo(
    frames: Iterable[Frame],
    camera: PinholeCamera,
    config: MonoVOConfig | None = None,
    total: int = 0,
    progress: Progress = no_progress,
) -> tuple[VOResult, dict[int, str]]:
    """Run the monocular VO over frames.

    Args:
        frames: frames in time order (only the left image is used).
        camera: the (undistorted) camera.
        config: VO settings.
        total: number of frames, for progress reporting.
        progress: callback(done, total, message).

    Returns:
        The VO result (in VO units: the scale is that of the first two keyframes of each
        segment) and the frames that were not reconstructed, with the reason.
    """
    vo = MonoVO(camera, config)
    for n, frame in enumerate(frames, start=1):
        vo.process(frame)
        progress(n, total, "")
    res = vo.result()
    return res, vo.not_reconstructed
