"""Offline refinement of a stereo VO's keyframes with pycolmap: known cameras, a two-camera
rig with the calibrated baseline (so the result stays metric), points triangulated from our
poses, then pycolmap's bundle adjustment with a robust loss.

pycolmap types stay inside this module: keyframe poses, features and pairs come in as numpy
arrays, refined poses and a plain report go out.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from backend.refine.adjust import adjust, check_right_offset
from backend.refine.config import RefineConfig
from backend.refine.tracks import (
    KeyframeFeatures,
    Tracks,
    build_tracks,
    keyframe_pairs,
)
from fabslam.core.camera import StereoCamera
from fabslam.core.errors import ConfigError, RefineError
from fabslam.core.geometry import inverse


@dataclass(frozen=True)
class RefineResult:
    """What the refinement produced.

    Attributes:
        T_w_c: (K, 4, 4) refined keyframe poses (cam0 in the input's world frame; the first
            registered keyframe of each connected part is held where it was).
        registered: (K,) bool, the keyframe took part in the adjustment; the others were
            carried by the nearest registered keyframe of their segment (relative pose kept).
        report: JSON-able figures: points, observations, mean reprojection error before
            and after (px), keyframes registered and why the others were not, CPU seconds.
    """

    T_w_c: np.ndarray
    registered: np.ndarray
    report: dict


def _rigid(T_a_b: np.ndarray) -> Any:
    """The pycolmap.Rigid3d of a (4, 4) pose T_a_b (maps points in b to a)."""
    import pycolmap

    return pycolmap.Rigid3d(pycolmap.Rotation3d(T_a_b[:3, :3]), T_a_b[:3, 3].copy())


def _matrix(rigid: Any) -> np.ndarray:
    """The (4, 4) pose of a pycolmap.Rigid3d."""
    T = np.eye(4)
    T[:3, :] = rigid.matrix()
    return T


def _triangulate(rays: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """Least-squares intersection of rays: (T, R, 3) unit directions and (T, R, 3) origins,
    NaN rows for absent rays; returns (T, 3) points (NaN where degenerate)."""
    valid = np.isfinite(rays[..., 0])
    d = np.where(valid[..., None], rays, 0.0)
    c = np.where(valid[..., None], centres, 0.0)
    P = np.eye(3) - d[..., :, None] * d[..., None, :]            # (T, R, 3, 3)
    P *= valid[..., None, None]
    A = P.sum(axis=1)
    b = (P @ c[..., None])[..., 0].sum(axis=1)
    ok = np.linalg.cond(A) < 1e8
    out = np.full((len(A), 3), np.nan)
    if ok.any():
        out[ok] = np.linalg.solve(A[ok], b[ok][..., None])[..., 0]
    return out


def refine_stereo_keyframes(
    T_w_c: np.ndarray,
    features: Sequence[KeyframeFeatures],
    segments: np.ndarray,
    loop_pairs: np.ndarray,
    camera: StereoCamera,
    config: RefineConfig | None = None,
    tracks: Tracks | None = None,
) -> RefineResult:
    """Refine stereo keyframe poses by a rig bundle adjustment in pycolmap.

    Args:
        T_w_c: (K, 4, 4) keyframe poses of cam0 (m), e.g. the optimised pose graph's.
        features: per keyframe, its features with stereo points (`KeyframeFeatures`).
        segments: (K,) tracking segment of each keyframe (matching stays within a segment
            except across loop pairs).
        loop_pairs: (L, 2) keyframe ids of verified loop closures.
        camera: the rectified stereo camera (its baseline is held fixed).
        config: refinement settings.
        tracks: the tracks over `features` when known (the VO's landmarks,
            `landmark_tracks`); None: built by guided matching (`build_tracks`).

    Returns:
        The refined poses, which keyframes were registered, and the report.

    Raises:
        RefineError: too few points or registered keyframes to adjust (the report's figures
            are in the message); the caller keeps the VO poses.
    """
    import pycolmap

    cfg = config or RefineConfig()
    t_cpu = time.process_time()
    T_w_c = np.asarray(T_w_c, np.float64)
    k = len(T_w_c)
    if len(features) != k or len(segments) != k:
        raise ConfigError(f"refine: {k} poses, {len(features)} feature sets, "
                          f"{len(segments)} segments")
    if k < 2:
        raise RefineError(f"refine: {k} keyframe(s); at least 2 are needed")
    left = camera.left
    b = camera.baseline_m
    if tracks is None:
        pairs = keyframe_pairs(np.asarray(segments), np.asarray(loop_pairs).reshape(-1, 2),
                               cfg.tracks.neighbours)
        tracks = build_tracks(features, T_w_c, pairs, left, cfg.tracks)
    else:
        pairs = np.empty((0, 2), np.int64)
    # Observations: left always, right where the feature has stereo depth (u_R = u - f b / z,
    # the VO's own stereo match).
    uv_l = np.concatenate([f.uv for f in features])
    z_all = np.concatenate([f.points_c[:, 2] for f in features])
    offsets = np.r_[0, np.cumsum([len(f.uv) for f in features])].astype(np.int64)
    node = offsets[tracks.keyframe] + tracks.feature
    uv = uv_l[node]
    z = z_all[node]
    # The depth limit of right-image observations: all of them where the offset is fitted
    # (`RefineConfig.offset_max_stereo_depth_baselines`).
    limit = (cfg.max_stereo_depth_baselines if cfg.right_principal_point == "fixed"
             else cfg.offset_max_stereo_depth_baselines)
    has_r = np.isfinite(z) & (z > 0) & (z <= (np.inf if limit is None else limit * b))
    uv_r = np.column_stack([uv[:, 0] - camera.fb / np.where(has_r, z, 1.0), uv[:, 1]])
    # Rays in the world frame from both cameras, for the triangulation from our poses.
    T_c_w = inverse(T_w_c)
    R_w_c = T_w_c[tracks.keyframe, :3, :3]
    c_l = T_w_c[tracks.keyframe, :3, 3]
    c_r = c_l + R_w_c[:, :, 0] * b

    def rays(uv_px: np.ndarray) -> np.ndarray:
        x = np.column_stack([(uv_px[:, 0] - left.cx) / left.fx, (uv_px[:, 1] - left.cy) / left.fy,
                             np.ones(len(uv_px))])
        d = (R_w_c @ x[:, :, None])[:, :, 0]
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    d_l, d_r = rays(uv), rays(uv_r)
    d_r[~has_r] = np.nan
    n_obs = len(node)
    max_len = int(np.bincount(tracks.track, minlength=tracks.n_tracks).max()) if n_obs else 0
    order = np.argsort(tracks.track, kind="stable")
    slot = np.empty(n_obs, np.int64)
    starts = np.r_[0, np.cumsum(np.bincount(tracks.track, minlength=tracks.n_tracks))]
    slot[order] = np.arange(n_obs) - starts[tracks.track[order]]
    R = np.full((tracks.n_tracks, 2 * max_len, 3), np.nan)
    C = np.zeros((tracks.n_tracks, 2 * max_len, 3))
    R[tracks.track, 2 * slot], C[tracks.track, 2 * slot] = d_l, c_l
    R[tracks.track, 2 * slot + 1], C[tracks.track, 2 * slot + 1] = d_r, c_r
    p_w = _triangulate(R, C) if tracks.n_tracks else np.empty((0, 3))

    # Triangulation angle: the largest angle between any ray of a track and its mean ray.
    def angle_ok(p: np.ndarray) -> np.ndarray:
        with np.errstate(invalid="ignore", divide="ignore"):
            v = p[:, None, :] - C
            v /= np.linalg.norm(v, axis=2, keepdims=True)
        # Absent rays take the track's first ray (slot 0: a left observation, always there).
        v = np.where(np.isfinite(R[..., :1]), v, v[:, :1])
        spread = np.linalg.norm(v.max(axis=1) - v.min(axis=1), axis=1)
        return np.isfinite(spread) & (spread >= np.radians(cfg.min_tri_angle_deg))

    good_pt = np.isfinite(p_w[:, 0]) & angle_ok(p_w) if tracks.n_tracks else np.zeros(0, bool)

    # Reprojection filter from our poses, per observation (left and right).
    def errors(p: np.ndarray, Tcw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pc = transform_points_batch(Tcw[tracks.keyframe], p[tracks.track])
        zc = np.maximum(pc[:, 2], 1e-6)
        e_l = np.hypot(left.fx * pc[:, 0] / zc + left.cx - uv[:, 0],
                       left.fy * pc[:, 1] / zc + left.cy - uv[:, 1])
        e_r = np.hypot(left.fx * (pc[:, 0] - b) / zc + left.cx - uv_r[:, 0],
                       left.fy * pc[:, 1] / zc + left.cy - uv_r[:, 1])
        e_l[pc[:, 2] <= 0] = np.inf
        e_r[~has_r | (pc[:, 2] <= 0)] = np.nan
        return e_l, e_r

    e_l, e_r = errors(np.where(np.isfinite(p_w), p_w, 0.0), T_c_w)
    keep_l = good_pt[tracks.track] & (e_l <= cfg.max_reproj_px)
    keep_r = keep_l & has_r & (np.nan_to_num(e_r, nan=np.inf) <= cfg.max_reproj_px)
    # A point needs observations in 2 keyframes after the filter.
    kf_count = np.zeros(tracks.n_tracks, np.int64)
    np.add.at(kf_count, tracks.track[keep_l], 1)
    keep_l &= kf_count[tracks.track] >= 2
    keep_r &= keep_l

    # The reconstruction: cameras 1 (left) and 2 (right), one rig, a frame per keyframe.
    rec = pycolmap.Reconstruction()
    params = [left.fx, left.fy, left.cx, left.cy]
    cam_l = pycolmap.Camera(model="PINHOLE", width=left.width, height=left.height,
                            params=params, camera_id=1)
    cam_r = pycolmap.Camera(model="PINHOLE", width=left.width, height=left.height,
                            params=params, camera_id=2)
    rec.add_camera(cam_l)
    rec.add_camera(cam_r)
    rig = pycolmap.Rig(rig_id=1)
    rig.add_ref_sensor(cam_l.sensor_id)
    T_cr_cl = np.eye(4)
    T_cr_cl[0, 3] = -b  # a point at x in cam0 is at x - b in cam1
    rig.add_sensor(cam_r.sensor_id, _rigid(T_cr_cl))
    rec.add_rig(rig)
    # Per keyframe: left keypoints = its features; right keypoints in the same order
    # (features without stereo depth get the left position and are never observed there).
    for kf in range(k):
        frame = pycolmap.Frame(frame_id=kf + 1, rig_id=1)
        frame.add_data_id(pycolmap.data_t(cam_l.sensor_id, 2 * kf + 1))
        frame.add_data_id(pycolmap.data_t(cam_r.sensor_id, 2 * kf + 2))
        frame.rig_from_world = _rigid(T_c_w[kf])
        rec.add_frame(frame)
        f = features[kf]
        zf = f.points_c[:, 2]
        rf = np.where(np.isfinite(zf) & (zf > 0), camera.fb / np.where(np.isfinite(zf), zf, 1.0),
                      0.0)
        for cam, kp, iid in ((cam_l, f.uv, 2 * kf + 1),
                             (cam_r, np.column_stack([f.uv[:, 0] - rf, f.uv[:, 1]]), 2 * kf + 2)):
            image = pycolmap.Image(name=f"kf{kf:06d}_{cam.camera_id - 1}",
                                   keypoints=np.ascontiguousarray(kp, np.float64),
                                   camera_id=cam.camera_id, image_id=iid)
            image.frame_id = kf + 1
            rec.add_image(image)
    # Registration: keyframes observing at least min_points of the kept points.
    pts_per_kf = np.zeros(k, np.int64)
    np.add.at(pts_per_kf, tracks.keyframe[keep_l], 1)
    registered = pts_per_kf >= cfg.min_points
    why: dict[int, str] = {
        int(i): f"{int(pts_per_kf[i])} points (< {cfg.min_points})"
        for i in np.flatnonzero(~registered)
    }
    keep_l &= registered[tracks.keyframe]
    keep_r &= keep_l
    kf_count[:] = 0
    np.add.at(kf_count, tracks.track[keep_l], 1)
    keep_l &= kf_count[tracks.track] >= 2
    keep_r &= keep_l
    for i in np.flatnonzero(registered):
        rec.register_frame(int(i) + 1)
    point_id: dict[int, int] = {}
    for t in np.unique(tracks.track[keep_l]):
        point_id[int(t)] = rec.add_point3D(p_w[t], pycolmap.Track())
    for m in np.flatnonzero(keep_l):
        pid = point_id[int(tracks.track[m])]
        kf, fidx = int(tracks.keyframe[m]), int(tracks.feature[m])
        rec.add_observation(pid, pycolmap.TrackElement(2 * kf + 1, fidx))
        if keep_r[m]:
            rec.add_observation(pid, pycolmap.TrackElement(2 * kf + 2, fidx))
    n_points = rec.num_points3D()
    if registered.sum() < 2 or n_points < cfg.min_total_points:
        raise RefineError(
            f"refine: too little to adjust: {int(registered.sum())} of {k} keyframes "
            f"registered, {n_points} points (at least 2 keyframes and "
            f"{cfg.min_total_points} points needed)"
        )
    rec.update_point_3d_errors()
    err_before = float(rec.compute_mean_reprojection_error())
    obs_before = int(rec.compute_num_observations())

    # Gauge: the first registered keyframe of every part that shares points is held fixed
    # (the rig's fixed baseline sets the scale; parts no point joins stay where they were).
    parts = _components(k, tracks.track[keep_l], tracks.keyframe[keep_l], registered)
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length = False
    options.refine_principal_point = False  # set per adjustment (`adjust.adjust`)
    options.refine_extra_params = False
    options.refine_sensor_from_rig = False
    options.print_summary = False
    options.ceres.loss_function_type = getattr(pycolmap.LossFunctionType, cfg.loss.upper())
    options.ceres.loss_function_scale = cfg.loss_scale_px
    options.ceres.solver_options.max_num_iterations = cfg.max_iterations
    options.ceres.solver_options.num_threads = cfg.threads
    # Ceres' own default (pycolmap sets 0, i.e. run to max_iterations): a relative cost
    # change below 1e-6 is converged.
    options.ceres.solver_options.function_tolerance = 1e-6
    obs_mgr = pycolmap.ObservationManager(rec)
    terminations: list[str] = []
    free_pp = cfg.right_principal_point == "free"
    for _ in range(cfg.rounds):
        summary = adjust(rec, options, parts, free_pp)
        terminations.append(str(summary.termination_type).rsplit(".", 1)[-1])
        obs_mgr.filter_points3D_with_large_reprojection_error(
            cfg.max_reproj_px, set(rec.point3D_ids()))
    offset_test: dict[str, Any] | None = None
    if cfg.right_principal_point == "test":
        rec, offset_test = check_right_offset(rec, options, parts, cfg.offset_sigma_px,
                                             cfg.offset_chi2)
    rec.update_point_3d_errors()
    err_after = float(rec.compute_mean_reprojection_error())
    T_new = T_w_c.copy()
    for i in np.flatnonzero(registered):
        T_new[i] = inverse(_matrix(rec.frame(int(i) + 1).rig_from_world))
    # Every stereo match of an adjusted point, also those beyond the depth limit of the
    # right-image observations: the check of the stereo calibration sees all depths.
    stereo = keep_l & np.isfinite(z) & (z > 0)
    uv_r_all = uv[:, 0] - camera.fb / np.where(stereo, z, 1.0)
    disparity = _disparity_residuals(rec, point_id, tracks, stereo, uv[:, 0] - uv_r_all,
                                     T_new, camera)
    right_pp = [float(x) for x in rec.camera(2).params[2:4]]
    T_new = _carry(T_w_c, T_new, registered, np.asarray(segments))
    report = {
        "keyframes": k,
        "keyframes_registered": int(registered.sum()),
        "not_registered": {str(i): r for i, r in why.items()},
        "pairs_matched": int(len(pairs)),
        "tracks": int(tracks.n_tracks),
        "points": int(rec.num_points3D()),
        "observations_before": obs_before,
        "observations_after": int(rec.compute_num_observations()),
        "mean_reprojection_px_before": err_before,
        "mean_reprojection_px_after": err_after,
        "parts": len(parts),
        "right_principal_point_px": right_pp,
        "ba_terminations": terminations,
        "right_principal_point_test": offset_test,
        "disparity_residual_px": disparity,
        "cpu_s": time.process_time() - t_cpu,
    }
    return RefineResult(T_new, registered, report)


def _disparity_residuals(rec: Any, point_id: dict[int, int], tracks: Tracks,
                         stereo: np.ndarray, disp: np.ndarray, T_w_c: np.ndarray,
                         camera: StereoCamera) -> dict[str, Any]:
    """Median disparity residual (observed u_L - u_R minus f b / z of the adjusted point, px)
    of the stereo matches `stereo` (M,) bool with disparities `disp` (M,) px, near
    (z < 20 baselines) and far, from the adjusted points, poses T_w_c and right camera
    (its principal point, when estimated): with an exact
    calibration both are ~0; a bias that differs with depth is a stereo error no rigid
    motion explains (a baseline or rectification error), and the metric scale then depends
    on which depths the adjustment trusts."""
    ids = set(rec.point3D_ids())
    alive = np.array([point_id.get(int(t), -1) in ids for t in tracks.track], bool)
    m = np.flatnonzero(stereo & alive) if len(alive) else np.empty(0, np.int64)
    out: dict[str, Any] = {"near": None, "far": None, "n_near": 0, "n_far": 0}
    if len(m) == 0:
        return out
    p_w = np.array([rec.point3D(point_id[int(t)]).xyz for t in tracks.track[m]])
    p_c = transform_points_batch(inverse(T_w_c[tracks.keyframe[m]]), p_w)
    z = np.maximum(p_c[:, 2], 1e-6)
    # The model's disparity: f b / z plus the right camera's principal-point offset, when
    # the adjustment estimated one (u_R = f (x - b) / z + cx_R).
    res = disp[m] - camera.fb / z - (camera.left.cx - float(rec.camera(2).params[2]))
    near = z < 20 * camera.baseline_m
    for name, sel in (("near", near), ("far", ~near)):
        if sel.any():
            out[name] = float(np.median(res[sel]))
            out[f"n_{name}"] = int(sel.sum())
    return out


def transform_points_batch(T_b_a: np.ndarray, p_a: np.ndarray) -> np.ndarray:
    """Points (n, 3) each moved by its own transform (n, 4, 4)."""
    return (T_b_a[:, :3, :3] @ p_a[:, :, None])[:, :, 0] + T_b_a[:, :3, 3]


def _components(k: int, track: np.ndarray, keyframe: np.ndarray,
                registered: np.ndarray) -> list[int]:
    """The first keyframe of each group of registered keyframes linked by shared points."""
    parent = np.arange(k)

    def find(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = int(parent[x])
        return x

    first_kf: dict[int, int] = {}
    for t, kf in zip(track.tolist(), keyframe.tolist(), strict=True):
        if t in first_kf:
            a, c = find(first_kf[t]), find(kf)
            if a != c:
                parent[max(a, c)] = min(a, c)
        else:
            first_kf[t] = kf
    return sorted({find(int(i)) for i in np.flatnonzero(registered)})


def _carry(T_old: np.ndarray, T_new: np.ndarray, registered: np.ndarray,
           segments: np.ndarray) -> np.ndarray:
    """Move every unregistered keyframe with the nearest registered keyframe of its segment
    (the relative pose of the VO kept); one with none in its segment stays where it was."""
    out = T_new.copy()
    for i in np.flatnonzero(~registered):
        same = np.flatnonzero(registered & (segments == segments[i]))
        if len(same) == 0:
            continue
        r = int(same[np.argmin(np.abs(same - i))])
        out[i] = T_new[r] @ inverse(T_old[r]) @ T_old[i]
    return out


