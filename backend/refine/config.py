"""The settings of the offline refinement (`fabslam run --refine`, `run.refine` in a
configuration file): one frozen record, every value with where it came from.

    RefineConfig    tracks, robust loss, filters, the right principal point, the stereo check
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, get_args

from backend.refine.sift import SiftConfig
from backend.refine.tracks import TrackConfig
from fabslam.core.errors import ConfigError

#: pycolmap's robust losses by name.
RobustLoss = Literal["trivial", "huber", "soft_l1", "cauchy"]
LOSSES: tuple[str, ...] = get_args(RobustLoss)
#: Where the tracks come from: the VO's landmark ids, or guided matching of place features.
TrackSource = Literal["landmarks", "guided", "both", "sift", "landmarks_sift"]
TRACK_SOURCES: tuple[str, ...] = get_args(TrackSource)
#: What `run --refine` outputs when the stereo check fails: the refined run with a warning
#: (default), or the VO pass (with the warning and the refined run's figures in the report).
OnDisagreement = Literal["warn", "keep_vo"]
ON_DISAGREEMENT: tuple[str, ...] = get_args(OnDisagreement)
#: The right camera's principal point: held at its calibration, tested, or always estimated.
RightPrincipalPoint = Literal["fixed", "test", "free"]
RIGHT_PP_MODES: tuple[str, ...] = get_args(RightPrincipalPoint)


@dataclass(frozen=True)
class RefineConfig:
    """Settings of the offline refinement (`fabslam run --refine`).

    Every value was chosen on the synthetic town (`fabslam synth`, exact truth): sessions
    of seeds 0, 1, 2 (150 frames), the refined ATE over the VO's, averaged (the sweep:
    `benchmarks/refine.py --town 0,1,2` gives the defaults' row), never on KITTI.

    Attributes:
        enabled: refine after the VO pass (the `--refine` option).
        track_source: "landmarks": the stereo VO's own landmark tracks (LK across every
            frame, with their stereo matches; `landmark_tracks`); "guided": guided ORB
            matching of the keyframes' place features (`build_tracks`, settings in
            `tracks`); "both": the landmark tracks joined by guided matches of the place
            features (`combined_tracks`). Town (seeds 0-2, 150 frames; refined ATE over
            the VO's, mean of the seeds), with the ORB place features at their level's
            pixel centres (`vo_frontend.features.orb_level_pixels`): both 0.79x
            (0.94 / 0.60 / 0.82), guided 0.89x (0.87 / 0.66 / 1.14), landmarks 1.03x
            (1.12 / 1.01 / 0.96); seeds 3-5 alike:
            both 0.79x (0.49 / 1.20 / 0.67), guided 0.87x (0.55 / 1.37 / 0.69): both.
            (Before the pixel centres guided led: 0.89x against both 0.92x. The KITTI 06
            clip, only reported: both 1.7x, guided 2.6x, landmarks 1.25x the VO's.)
            "sift" (default, refine14): SIFT on the keyframes' stereo images, pose-guided
            matches (`backend.refine.sift`); "landmarks_sift": beside the landmark tracks.
            Town seeds 0-5 (VO passes of 2026-12-15): sift 0.77x (1.00 / 0.40 / 0.48 /
            0.83 / 0.68 / 1.22), landmarks_sift 0.84x, both 0.88x (0.61 / 0.58 / 0.89 /
            1.04 / 0.87 / 1.28). (KITTI 06, only reported: sift 0.025 m, both 0.043 m.)
        frames: with track_source "landmarks" or "both", also adjust the tracked frames between
            keyframes (their left observations of the landmarks), each as a view of its
            own: the frames' poses are refined rather than carried by their keyframe; with
            "sift", every frame a view (town seed 0: 0.94x the VO's against 1.00x; KITTI
            06, only reported: SE3 0.084 m, the offset test taking +0.39 px).
            Off: on the town (seeds 0-2, landmarks, 50 baselines) the refined ATE over the
            VO's was 1.04x with the frames and 1.03x without, at 1.2x the CPU.
        tracks: guided matching between keyframes (track_source "guided").
        loss: pycolmap's robust loss of the bundle adjustment. Town, 3 neighbours: Cauchy
            1.05x, no robust loss 1.08x.
        loss_scale_px: its scale (px): residuals beyond it are down-weighted. Town, 16
            neighbours: 0.58x at 1 px, 0.60x at 0.5 px (3 neighbours: 2 px 1.07x).
        max_reproj_px: observations farther than this from the triangulated point's
            projection are dropped, before the adjustment and after each round (px); the VO's
            PnP inlier gate is 2 px. Town, 16 neighbours: 0.58x at 2 px, 0.61x at 1 px
            (3 neighbours: 4 px 1.07x).
        min_tri_angle_deg: points whose rays (left and right cameras of all keyframes)
            spread less than this are dropped: too far to place. Town, 3 neighbours: 2 deg
            1.08x against 1.05x at 0.5 deg.
        min_points: a keyframe observing fewer triangulated points is not registered (its
            pose is carried by a registered neighbour): 20 points hold its 6 degrees of
            freedom several times over when a few matches are wrong.
        min_total_points: fewer points in all, or fewer than 2 registered keyframes, is a
            failure (the VO poses are kept).
        max_stereo_depth_baselines: with the right principal point held ("fixed"),
            right-image observations only for points nearer than this many baselines: the
            VO's landmark depth limit (50); town, 3 neighbours: 20 baselines 1.18x.
        offset_max_stereo_depth_baselines: the same limit where the offset is estimated
            ("test" and "free"); None: every stereo match is a right-image observation. A
            disparity offset c and a scale error s of the map are told apart only by how
            the disparity residual varies with the disparity d (c against (s - 1) d), so the
            offset needs the whole range of d: with d > 14 px alone (KITTI 06, 50
            baselines) the fit reads the matcher's depth-dependent error as an offset.
            Towns (150 frames, SIFT tracks; seeds 0-5 exact, seeds 0-4 also with the right
            images moved by +-0.2 px, a true offset: `benchmarks/refine.py --town S
            --shift 0.2`): the free fits' offsets at exact calibration -0.011 / -0.004 /
            +0.009 / -0.012 / -0.030 / +0.011 px, against -0.046 / -0.013 / -0.023 /
            -0.040 / -0.059 / +0.011 px with 50 baselines; with the test, refined ATE over
            the 16 sessions 0.029 m (|scale - 1| 0.7e-3 by Sim3) against 0.048 m
            (1.4e-3) with 50 baselines, where seed 4's +0.2 px was missed (found +0.15 px,
            statistic 3.4; 0.30 m); 100 baselines (free) as None within 0.001 m.
            (KITTI 06, only reported: the offset found +0.16 px against +0.25 px, scale
            0.9995 against 1.0024 by Sim3 to the truth.)
        right_principal_point: the right camera's principal point (a constant disparity
            offset, and a vertical one) in the adjustment: "fixed" at the calibration;
            "free": always estimated (on the town, exact calibration, it finds 0.05-0.12 px
            that trade against the scale and makes the refined ATE 3.6-5.4x the VO's: the
            stereo matches' own error against the rendered depth is +0.13 px at disparities
            below 10 px and -0.05 px at 40-60 px, an offset and a scale to the adjustment);
            "test": estimated only when it stands out of that (`offset_sigma_px`,
            `offset_chi2`). Test: with the default tracks ("both") it keeps every town at 0
            (seeds 0-5, statistics 0.18-0.97 against 3.84; refined ATE over the VO's 0.78x,
            fixed 0.79x). (The KITTI 06 clip, only reported: it takes +0.29 px at 11.2;
            with guided tracks +0.18 px at 4.1.)
        offset_sigma_px: the systematic error of the estimated offset under an exact
            calibration (px): the stereo matcher's own bias, which an adjustment with a free
            offset reads as one. Towns (exact calibration; seeds 0-5, 150 frames, SIFT
            tracks, every depth observed: `offset_max_stereo_depth_baselines`): the free
            fits' offsets -0.011, -0.004, +0.009, -0.012, -0.030, +0.011 px, RMS 0.015 px
            (`adjust.check_right_offset`); the test keeps all six at 0 (statistics
            0.03-2.9) and takes the true +-0.2 px of seeds 0-4 (statistics 103-190, found
            +0.18 to +0.23 and -0.23 to -0.24 px; one moved frame's phase correlation
            gives 0.22 px, the 8-bit rounding). (Before, guided ORB tracks and 50
            baselines: RMS 0.081 px, which takes the same decisions on these towns. The
            KITTI 06 clip, only reported: +0.16 px taken at 66; at 0.081 px at 3.9.)
        offset_chi2: the test's threshold on (offset / its standard error)^2, the error
            both statistical and `offset_sigma_px`: 3.84, chi-squared with 1 degree of
            freedom at 95 %, not tuned.
        max_disparity_bias_px: the stereo check after the adjustment: when the median
            disparity residuals of near (< 20 baselines) and far points differ by more than
            this (px), the stereo matches disagree with any one metric scale (a calibration
            error) and `fabslam run --refine` warns that the refined scale is uncertain.
            Town (exact calibration, seeds 0-2, guided and landmark tracks): at most
            0.032 px; 0.05 px is above that with a margin. With SIFT tracks and every
            depth observed where the offset is fitted: at most 0.016 px on the 16 town
            sessions above (offset found or none), 0.12-0.16 px with a true +-0.2 px
            held at 0 (50 baselines). (The KITTI 06 clip, only reported: 0.16 px guided,
            0.21 px landmarks; SIFT with the offset fitted over every depth 0.09 px, so
            the check fails there: `on_disagreement`.)
        on_disagreement: when the stereo check fails, "warn" (default): the refined
            trajectory with the warning; "keep_vo": the run's trajectory is the VO pass
            (status "rejected"; the refined run's metrics in the report). Chosen on the towns
            (refine17): seeds 0-3, 150 frames, the right images' rows moved in u by a roll
            (du = theta (v - cy), 1 / 2 / 3 / 5 / 8 mrad) or a bow (du = A ((v - cy) /
            (H / 2))^2, A = 0.3 / 0.6 / 1.0 px, and 0.15 / 0.45 px on seeds 0-1;
            `benchmarks/refine.py --roll`, `--bow`), errors no principal point absorbs:
            the check failed on 6 of the 36 sessions (gaps 0.05-0.13 px: seed 2 roll 3, 5,
            8 mrad, seed 3 roll 8 mrad, seeds 1 and 2 bow 1.0 px), and on every one of them
            the refined trajectory was closer to the truth than the VO pass (SE3 ATE,
            refined / VO: 0.055 / 0.143, 0.117 / 0.214, 0.053 / 0.374, 0.325 / 0.577,
            0.051 / 0.310, 0.171 / 0.225 m; 0.43x on average), so "warn".
            Exact calibration: the check passes on all four (gaps <= 0.011 px; nothing
            changes). The check misses errors that make the refinement worse (seed 1 roll
            2 / 3 / 5 / 8 mrad: refined 0.20 / 0.25 / 0.34 / 0.60 m against the VO's
            0.12 / 0.15 / 0.30 / 0.49 m, gaps <= 0.009 px): it is a warning, not a guard.
            (The KITTI 06 clip, only reported: the check fails at 0.09 px; refined 0.021 m,
            VO 0.077 m. "keep_vo" was the default from when KITTI's refined trajectory was
            2.6x the VO's, with older tracks.)
        rounds: bundle adjustment rounds, each followed by the reprojection filter.
        max_iterations: Ceres iterations per round.
        threads: Ceres threads (1: the machine is shared, and results repeat exactly).
    """

    enabled: bool = False
    track_source: TrackSource = "sift"
    frames: bool = False
    tracks: TrackConfig = field(default_factory=TrackConfig)
    sift: SiftConfig = field(default_factory=SiftConfig)
    loss: RobustLoss = "cauchy"
    loss_scale_px: float = 1.0
    max_reproj_px: float = 2.0
    min_tri_angle_deg: float = 0.5
    min_points: int = 20
    min_total_points: int = 100
    max_stereo_depth_baselines: float = 50.0
    offset_max_stereo_depth_baselines: float | None = None
    right_principal_point: RightPrincipalPoint = "test"
    offset_sigma_px: float = 0.015
    offset_chi2: float = 3.84
    max_disparity_bias_px: float = 0.05
    on_disagreement: OnDisagreement = "warn"
    rounds: int = 2
    max_iterations: int = 50
    threads: int = 1

    def __post_init__(self) -> None:
        if self.track_source not in TRACK_SOURCES:
            raise ConfigError(f"RefineConfig.track_source must be one of {TRACK_SOURCES}, "
                              f"found {self.track_source!r}")
        if self.right_principal_point not in RIGHT_PP_MODES:
            raise ConfigError(f"RefineConfig.right_principal_point must be one of "
                              f"{RIGHT_PP_MODES}, found {self.right_principal_point!r}")
        if not (self.offset_chi2 > 0 and self.offset_sigma_px >= 0):
            raise ConfigError(f"RefineConfig: offset_chi2 must be > 0 and offset_sigma_px "
                              f">= 0, found {self.offset_chi2}, {self.offset_sigma_px}")
        if not self.max_stereo_depth_baselines > 0 or not (
                self.offset_max_stereo_depth_baselines is None
                or self.offset_max_stereo_depth_baselines > 0):
            raise ConfigError("RefineConfig: max_stereo_depth_baselines and "
                              "offset_max_stereo_depth_baselines (or null) must be > 0")
        if self.on_disagreement not in ON_DISAGREEMENT:
            raise ConfigError(f"RefineConfig.on_disagreement must be one of {ON_DISAGREEMENT}, "
                              f"found {self.on_disagreement!r}")
        if self.loss not in LOSSES:
            raise ConfigError(f"RefineConfig.loss must be one of {LOSSES}, found {self.loss!r}")
        if self.loss_scale_px <= 0 or self.max_reproj_px <= 0 or self.min_tri_angle_deg < 0:
            raise ConfigError("RefineConfig: loss_scale_px and max_reproj_px must be > 0 and "
                              "min_tri_angle_deg >= 0")
        if self.min_points < 1 or self.rounds < 1 or self.max_iterations < 1 or self.threads < 1:
            raise ConfigError("RefineConfig: min_points, rounds, max_iterations and threads "
                              "must be >= 1")
