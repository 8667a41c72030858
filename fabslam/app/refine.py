"""`fabslam run --refine`: the VO pass refined offline with pycolmap (`backend.refine`).

    refine_run(seq, result, config)   the refined RunResult of a stereo run

The keyframes' poses (after loop closing) and the VO's landmark tracks (or, by
`RefineConfig.track_source`, their place features matched across keyframes and the accepted
loop pairs) go to `backend.refine.refine_stereo_keyframes`; every frame is then carried by
its keyframe (or, with `RefineConfig.frames`, adjusted too). A warning says when the stereo
matches disagree with one metric scale after the adjustment (`max_disparity_bias_px`); the
refined trajectory is still the output by default (on the towns it was the better one
wherever the check failed), or the VO pass with `RefineConfig.on_disagreement: keep_vo`.
When the refinement cannot be done (too few points, too few keyframes registered) the VO
pass is kept as the trajectory and the report says why.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from backend.evaluation.metrics import compare
from backend.refine import KeyframeFeatures, RefineConfig, refine_stereo_keyframes
from backend.refine.sift import sift_tracks, stereo_features
from backend.refine.tracks import (
    Tracks,
    combined_tracks,
    keyframe_pairs,
    landmark_features,
    landmark_tracks,
)
from fabslam.app.pipeline import RunResult, evaluate_frames
from fabslam.core.camera import StereoCamera
from fabslam.core.errors import ConfigError, RefineError
from fabslam.core.poses_io import Trajectory
from sequences.base import Sequence as ImageSequence
from vo_frontend.keyframes import Keyframe

logger = logging.getLogger(__name__)


def check_refinable(seq: ImageSequence, mono: bool) -> None:
    """Refuse `--refine` where it cannot run, before any work.

    Raises:
        ConfigError: a monocular run (the refinement needs the stereo baseline to stay metric;
            a monocular refinement is not built).
    """
    if mono or not isinstance(seq.camera, StereoCamera):
        raise ConfigError(f"{seq.root}: --refine needs a stereo run (the fixed stereo baseline "
                          "keeps the refined trajectory metric); monocular refinement is not "
                          "built yet")


def _place_features(keyframes: Sequence[Keyframe], allow_empty: bool) -> list[KeyframeFeatures]:
    """The keyframes' place features (their pixels, ORB descriptors and stereo points in the
    camera frame) as refinement features.

    Raises:
        RefineError: a keyframe has none (the VO ran without RunConfig.refine.enabled), or,
            unless `allow_empty`, a keyframe found no feature at all.
    """
    if any(kf.points_c is None or (not allow_empty and len(kf.keypoints) == 0)
           for kf in keyframes):
        raise RefineError("refine: keyframes without place features (run the VO with "
                          "RunConfig.refine.enabled)")
    return [KeyframeFeatures(np.asarray(kf.keypoints, np.float64), kf.descriptors,
                             np.asarray(kf.points_c, np.float64)) for kf in keyframes]


def _sift_tracks(seq: ImageSequence, frame_index: np.ndarray, T_w_view: np.ndarray,
                 segments: np.ndarray, loops: np.ndarray, config: RefineConfig,
                 ) -> tuple[list[KeyframeFeatures], Tracks, int]:
    """SIFT features of the views' stereo images (read again from the sequence) and their
    tracks by pose-guided matching (`backend.refine.sift`); also the number of pairs matched.

    Args:
        seq: the stereo sequence.
        frame_index: (V,) input frame of each view (keyframes first, then, with
            `RefineConfig.frames`, the other frames).
        T_w_view: (V, 4, 4) their poses; segments: (V,) their tracking segments.
        loops: (L, 2) accepted loop pairs (keyframe ids = the first views).
        config: refinement settings.
    """
    assert isinstance(seq.camera, StereoCamera)  # check_refinable
    features, descriptors = [], []
    for f in frame_index:
        frame = seq[int(f)]
        if frame.right is None:
            raise RefineError(f"refine: frame {int(f)} has no right image")
        feats, d = stereo_features(frame.left, frame.right, seq.camera, config.sift)
        features.append(feats)
        descriptors.append(d)
    # Pairs in time order: each view with the next ones of its segment, and the loops.
    order = np.argsort(frame_index, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    pairs = order[keyframe_pairs(segments[order], rank[loops], config.sift.neighbours)]
    tracks = sift_tracks(features, descriptors, T_w_view, pairs, seq.camera.left, config.sift)
    return features, tracks, len(pairs)


def refine_run(seq: ImageSequence, result: RunResult, config: RefineConfig) -> RunResult:
    """The run refined by a pycolmap bundle adjustment of its keyframes.

    Args:
        seq: the (stereo) sequence that was run.
        result: the VO pass (`pipeline.process_sequence` with `config.refine.enabled`, so
            that keyframes carry their place features).
        config: refinement settings.

    Returns:
        The refined run: keyframe poses in its graph, per-frame poses, metrics against the
        ground truth; its report has "refine" (status "ok" or "failed" with the reason, and
        the refinement's figures) and "vo_pass" (the VO pass's metrics). On failure, and
        with on_disagreement "keep_vo" when the stereo check fails (status "rejected", the
        refined metrics in "refined_metrics"), the poses are the VO pass's.

    Raises:
        ConfigError: a monocular run (`check_refinable`).
    """
    mono = result.report.get("vo") == "mono"
    check_refinable(seq, mono)
    assert isinstance(seq.camera, StereoCamera)  # check_refinable
    t0, c0 = time.perf_counter(), time.process_time()
    vo = result.vo
    graph = result.graph
    rows = np.array([graph.row((0, kf.id)) for kf in vo.keyframes])
    T_w_kf = graph.T_w_x[rows]
    report = dict(result.report)
    report["vo_pass"] = {"metrics": result.report.get("metrics")}
    notes = list(report.get("notes", []))
    k = len(vo.keyframes)
    segments = np.array([kf.segment for kf in vo.keyframes], np.int64)
    T_w_view = T_w_kf
    frame_views = np.empty(0, np.int64)  # input frames adjusted as views of their own
    n_pairs: int | None = None  # keyframe pairs matched here ("both"), not in backend.refine
    loops = np.array([(c.query[1], c.match[1]) for c in result.loops
                      if c.verified and c.accepted and c.query[0] == c.match[0] == 0],
                     np.int64).reshape(-1, 2)
    try:
        tracks = None
        if config.track_source in ("landmarks", "both"):
            if any(kf.track_ids is None or kf.track_uvr is None for kf in vo.keyframes):
                raise RefineError("refine: keyframes without the VO's landmark tracks")
            features = [landmark_features(np.asarray(kf.track_uvr), seq.camera)
                        for kf in vo.keyframes]
            ids = [np.asarray(kf.track_ids) for kf in vo.keyframes]
            if config.frames and vo.frame_tracks:
                # The tracked frames between keyframes: left observations only (the VO
                # matches the right image at keyframes), each frame a view with its pose.
                frame_views = np.array([f for f, tr in enumerate(vo.frame_tracks)
                                        if tr is not None], np.int64)
                for f in frame_views:
                    lm, uv = vo.frame_tracks[f]  # type: ignore[misc]
                    features.append(landmark_features(
                        np.column_stack([uv, np.full(len(uv), np.nan)]), seq.camera))
                    ids.append(np.asarray(lm))
                T_w_view = np.concatenate([T_w_kf, vo.frame_poses(T_w_kf)[frame_views]])
                segments = np.concatenate([segments, vo.frame_segment[frame_views]])
            if config.track_source == "landmarks":
                tracks = landmark_tracks(ids)
            else:
                no_places = KeyframeFeatures(np.empty((0, 2)), np.empty((0, 32), np.uint8),
                                             np.empty((0, 3)))
                places = _place_features(vo.keyframes, allow_empty=True)
                places += [no_places] * (len(features) - k)
                pairs = keyframe_pairs(segments[:k], loops, config.tracks.neighbours)
                n_pairs = len(pairs)
                tracks = combined_tracks(ids, features, places, T_w_view, pairs,
                                         seq.camera.left, config.tracks)
                features = [f.then(p) for f, p in zip(features, places, strict=True)]
        elif config.track_source == "landmarks_sift":
            # The VO's landmark tracks beside the SIFT tracks of the keyframes (separate
            # tracks: a SIFT keypoint is not at a tracked corner's pixel).
            if any(kf.track_ids is None or kf.track_uvr is None for kf in vo.keyframes):
                raise RefineError("refine: keyframes without the VO's landmark tracks")
            lm_feats = [landmark_features(np.asarray(kf.track_uvr), seq.camera)
                        for kf in vo.keyframes]
            lm = landmark_tracks([np.asarray(kf.track_ids) for kf in vo.keyframes])
            views = np.array([kf.frame_index for kf in vo.keyframes], np.int64)
            sift_feats, st, n_pairs = _sift_tracks(seq, views, T_w_kf, segments, loops, config)
            n_lm = np.array([len(f.uv) for f in lm_feats], np.int64)
            tracks = Tracks(np.concatenate([lm.track, st.track + lm.n_tracks]),
                            np.concatenate([lm.keyframe, st.keyframe]),
                            np.concatenate([lm.feature, st.feature + n_lm[st.keyframe]]),
                            lm.n_tracks + st.n_tracks)
            features = [a.then(b) for a, b in zip(lm_feats, sift_feats, strict=True)]
        elif config.track_source == "sift":
            views = np.array([kf.frame_index for kf in vo.keyframes], np.int64)
            if config.frames:
                # Every other frame a view of its own, its pose the VO's.
                frame_views = np.setdiff1d(np.arange(len(vo.frame_segment)), views)
                views = np.concatenate([views, frame_views])
                T_w_view = np.concatenate([T_w_kf, vo.frame_poses(T_w_kf)[frame_views]])
                segments = np.concatenate([segments, vo.frame_segment[frame_views]])
            features, tracks, n_pairs = _sift_tracks(seq, views, T_w_view, segments,
                                                     loops, config)
        else:
            features = _place_features(vo.keyframes, allow_empty=False)
        refined = refine_stereo_keyframes(T_w_view, features, segments, loops, seq.camera,
                                          config, tracks)
    except RefineError as e:
        logger.warning("%s; the VO pass is kept as the trajectory", e)
        notes.append(f"refinement failed, VO pass kept: {e}")
        report.update(notes=notes, refine={"status": "failed", "reason": str(e)})
        return replace(result, report=report)
    T_w_x = graph.T_w_x.copy()
    T_w_x[rows] = refined.T_w_c[:k]
    T_w_frame = vo.frame_poses(refined.T_w_c[:k])
    # A frame adjusted on its own takes its refined pose; the others (and frames too poorly
    # observed to register) are carried by their keyframe.
    own = refined.registered[k:]
    T_w_frame[frame_views[own]] = refined.T_w_c[k:][own]
    metrics, evaluation = evaluate_frames(seq, T_w_frame, mono)
    report["metrics"] = metrics
    report["refine"] = {
        "status": "ok",
        "registered": [int(kf.id) for kf, r in zip(vo.keyframes, refined.registered[:k],
                                                    strict=True) if r],
        "frames_adjusted": int(own.sum()),
        **refined.report,
        "wall_s": time.perf_counter() - t0,
        "app_cpu_s": time.process_time() - c0,
    }
    # What the run can know without ground truth: the stereo check, and how the refined
    # keyframes' scale compares with the VO's.
    t_kf = np.arange(k, dtype=np.float64)
    scale_vs_vo = compare(Trajectory(t_kf, refined.T_w_c[:k]), Trajectory(t_kf, T_w_kf),
                          "sim3", by_index=True).metrics["scale"] if k >= 3 else None
    report["refine"]["scale_vs_vo"] = scale_vs_vo
    if n_pairs is not None:
        report["refine"]["pairs_matched"] = n_pairs
    disp = refined.report.get("disparity_residual_px") or {}
    if disp.get("near") is not None and disp.get("far") is not None and min(
            disp["n_near"], disp["n_far"]) >= 50:
        bias = float(disp["far"] - disp["near"])
        if abs(bias) > config.max_disparity_bias_px:
            keep_vo = config.on_disagreement == "keep_vo"
            warning = (f"refine: far stereo matches disagree with near ones by {bias:+.2f} px "
                       "of disparity after the adjustment (a stereo calibration error no "
                       "motion explains): the refined metric scale is uncertain; "
                       + ("the VO pass is kept as the trajectory (refine.on_disagreement: "
                          "keep_vo)" if keep_vo else "compare with the VO pass in vo/"))
            logger.warning("%s", warning)
            notes.append(warning)
            report["refine"]["warning"] = warning
            if keep_vo:
                # The refined trajectory's own figures stay in the report (its metrics when
                # there is ground truth); the run's output is the VO pass.
                report["refine"].update(status="rejected", refined_metrics=metrics)
                report.update(metrics=result.report.get("metrics"), notes=notes)
                return replace(result, report=report)
    notes.append("trajectory refined with pycolmap (rig bundle adjustment); the VO pass is "
                 "in vo/")
    report["notes"] = notes
    return replace(result, graph=graph.with_poses(T_w_x), T_w_frame=T_w_frame, report=report,
                   evaluation=evaluation)
