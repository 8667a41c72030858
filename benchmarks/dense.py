"""Dense maps and 3-D objects on the synthetic town; prints one JSON object.

    .venv/bin/python benchmarks/dense.py [--town /tmp/dense_town0_o150] [--frames 200] [--seed 0]

The town (seed 0; the fusion's parameters were chosen on seed 1, the SGBM ones on seeds 3 and
4) is generated with 150 objects per class (60 left only 5 objects to find along the 116 m
drive) when the folder does not hold it. Session 00 is run through the VO (no loop closing:
no vocabulary needed); its keyframes are fused, and everything is measured against the
town's exact static geometry (the renderer's ray casts at the keyframes' true poses, movers
left out, within the fusion's depth range, sampled every 3 cm):

- F-score at 0.1 m and 0.2 m (precision: share of cloud points within d of the truth samples;
  recall: share of truth samples within d of the cloud) of
  (a) the town's exact depth with true poses (isolates the fusion; target >= 0.98 at 0.2 m),
  (b) SGBM depth with the optimised poses, SE3-aligned to the truth by the keyframe poses
      (`pose_alignment`: positions and points 10 m along each camera's axes; positions alone
      leave the roll about a nearly straight drive free, which moved the sidewalk objects of
      town seed 3 by 0.47 m, median) (target >= 0.90 at 0.2 m), and the baseline beside it:
      (c) every back-projected SGBM point of the same keyframes, voxel-downsampled to the same
      voxel size;
- fusion time per keyframe at 0.1 and 0.2 m voxels against the VO's time per frame in the same
  run (target <= 100 ms at 0.2 m), volume memory and the process's peak memory;
- objects from the per-frame score images (SGBM depth, optimised poses): precision, recall and
  median position error against the objects seen (>= 50 px, within the depth range) in at
  least `min_frames` keyframes (targets 0.9 / 0.9 / 0.3 m; every frame votes, as
  `DetectionConfig.frames` "all"), beside the keyframes' votes alone and a per-frame baseline
  (each frame's score blobs back-projected at their median depth, clustered over frames) on
  the keyframes and on every frame;
- two sessions fused into one volume (true town poses, SGBM depth) against each alone: the
  merged cloud's F-score at 0.2 m against both sessions' truth, and (`fscore_in_region`) the
  merged and each alone cloud's on the surface both sessions see, where a doubled surface
  would be; the merged volume also extracted without `FusionConfig.shared_support` (the
  extraction before issue 12's fix: every voxel above `min_weight`), the baseline beside it.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import resource
import time
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial import cKDTree

from backend.dense.evaluate import fscore_in_region, fscores, match_objects
from backend.dense.fusion import (
    FusionConfig,
    NaiveCloud,
    TsdfFusion,
    backproject,
    block_count_for,
    voxel_downsample,
)
from backend.dense.scores import DetectionConfig, ScoreVolume, read_score_folder
from backend.evaluation.alignment import umeyama
from fabslam.app.dense import DenseConfig, _read_exact_depth, dense_run, exact_depth_paths
from fabslam.app.pipeline import LoopConfig, RunConfig, process_sequence
from fabslam.core.geometry import make_pose
from fabslam.core.jsonutil import dumps
from fabslam.core.poses_io import read_kitti_poses
from sequences import open_sequence
from sequences.synthetic.generate import (
    TownConfig,
    build_town,
    cast_geometry,
    ensure_town,
    plan_sessions,
)
from vo_frontend.depth import StereoDepth

TRUTH_SPACING_M = 0.03
MIN_OBJECT_PX = 50
# lever arm of the orientation points in `pose_alignment` (m): about the distance the cloud and
# the objects are seen at (within the fusion's 15 m), so orientation errors weigh as they move
# the map
ALIGN_ARM_M = 10.0


def pose_alignment(T_est: np.ndarray, T_ref: np.ndarray, arm_m: float = ALIGN_ARM_M
                   ) -> np.ndarray:
    """T_ref_est (4, 4): the rigid transform that best maps the estimate's keyframe poses
    (K, 4, 4) onto the reference's: Umeyama on the positions and the points `arm_m` along
    each camera's x, y and z axes."""

    def points(T: np.ndarray) -> np.ndarray:
        p = T[:, :3, 3]
        return np.concatenate([p] + [p + arm_m * T[:, :3, k] for k in range(3)])

    R, t, _ = umeyama(points(T_est), points(T_ref), with_scale=False)
    return make_pose(R, t)


def truth_cloud(town, plan, frames: np.ndarray, T_w_town: np.ndarray, cam, depth_max: float
                ) -> np.ndarray:
    """Exact static surface seen from the keyframes (map frame w), sampled every 3 cm."""
    cond = dataclasses.replace(plan.conditions, movers=())
    parts = []
    for k in frames:
        g = cast_geometry(town, plan.T_town_cam0[k], cam, cond, float(plan.t[k]))
        p, c = backproject(g.depth, cam, T_w_town @ plan.T_town_cam0[k], depth_max)
        parts.append(voxel_downsample(p, c, TRUTH_SPACING_M)[0])
    pts = np.concatenate(parts)
    return voxel_downsample(pts, np.zeros((len(pts), 3), np.uint8), TRUTH_SPACING_M)[0]


def _f(d: dict) -> dict:
    return {k: {m: round(v, 4) for m, v in x.items()} for k, x in d.items()}


def expected_objects(town_dir: Path, name: str, frames: np.ndarray, T_w_c: np.ndarray,
                     pos_w: np.ndarray, depth_max: float, min_frames: int) -> tuple:
    """Objects seen (>= MIN_OBJECT_PX px, centre within depth_max) in >= min_frames keyframes
    (to be found) and the other visible ones (a detection of one is neither right nor wrong)."""
    fs = {int(k): i for i, k in enumerate(frames)}
    count = np.zeros(len(pos_w), int)
    visible = np.zeros(len(pos_w), bool)
    with open(town_dir / "objects" / f"{name}_visible.csv") as fh:
        for r in csv.DictReader(fh):
            k, o, n = int(r["frame"]), int(r["object"]), int(r["pixels"])
            visible[o] = True
            if k in fs and n >= MIN_OBJECT_PX:
                pc = np.linalg.inv(T_w_c[fs[k]]) @ np.r_[pos_w[o], 1.0]
                if 0 < pc[2] <= depth_max:
                    count[o] += 1
    exp = count >= min_frames
    return exp, visible & ~exp


def per_frame_baseline(scores, depths, poses, cam, classes, cfg: DetectionConfig):
    """Per-frame detections: each frame's blobs above 0.5 back-projected at their median
    depth, greedily clustered over frames within the class width; a cluster seen in
    >= min_frames frames is an object at its mean position."""
    out = []
    for c, cls in enumerate(classes):
        pts, fr = [], []
        for i, (s, d, T) in enumerate(zip(scores, depths, poses, strict=True)):
            mask = (s[:, :, c] > 0.5).astype(np.uint8)
            n, lab = cv2.connectedComponents(mask)
            for j in range(1, n):
                m = (lab == j) & (d > 0) & (d <= cfg.depth_max_m)
                if m.sum() < 5:
                    continue
                vv, uu = np.nonzero(m)
                z = float(np.median(d[m]))
                u, v = uu.mean(), vv.mean()
                p = np.array([(u - cam.cx) / cam.fx * z, (v - cam.cy) / cam.fy * z, z])
                pts.append(T[:3, :3] @ p + T[:3, 3])
                fr.append(i)
        clusters: list[list[int]] = []
        centres: list[np.ndarray] = []
        for i, p in enumerate(pts):
            if centres:
                dist = np.linalg.norm(np.array(centres) - p, axis=1)
                j = int(np.argmin(dist))
                if dist[j] <= cls.width_m:
                    clusters[j].append(i)
                    centres[j] = np.mean([pts[q] for q in clusters[j]], axis=0)
                    continue
            clusters.append([i])
            centres.append(p)
        for members, centre in zip(clusters, centres, strict=True):
            if len({fr[q] for q in members}) >= cfg.min_frames:
                out.append((c, centre, float(len(members))))
    return out


def detections_summary(dc, dp, ds, cls_true, pos_true, exp, ign) -> dict:
    m = match_objects(np.asarray(dc), np.asarray(dp).reshape(-1, 3), np.asarray(ds),
                      cls_true[exp], pos_true[exp], 1.0, pos_true[ign], cls_true[ign])
    return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in m.summary().items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--town", type=Path, default=Path("/tmp/dense_town0_o150"))
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--objects", type=int, default=150, help="objects per class in the town")
    args = ap.parse_args()

    cfg_town = TownConfig(seed=args.seed, n_sessions=2, n_frames=args.frames,
                          objects_per_class=args.objects)
    town_dir = ensure_town(args.town, cfg_town)
    meta = json.loads((town_dir / "synth.json").read_text())
    town = build_town(cfg_town)
    plans = plan_sessions(town)
    seq = open_sequence(town_dir / "sequences" / "00")
    cam = seq.intrinsics
    fcfg = FusionConfig()
    dcfg = DetectionConfig()
    depth_max = fcfg.depth_max_m
    T_town = [read_kitti_poses(town_dir / "world_poses" / f"{s:02d}.txt") for s in (0, 1)]
    T_w_town = np.linalg.inv(T_town[0][0])  # session 00's KITTI frame (cam0 at frame 0)
    out: dict = {"town": {"dir": str(town_dir), "seed": args.seed, "frames": args.frames,
                          "size": [cam.width, cam.height]}}

    # VO (optimised odometry graph) and the realistic dense pipeline, timed in one run
    t0 = time.perf_counter()
    result = process_sequence(seq, RunConfig(loops=LoopConfig(enabled=False)))
    vo_s = time.perf_counter() - t0
    frames = np.array(sorted(kf.frame_index for kf in result.vo.keyframes))
    T_opt = result.T_w_frame
    T_true = seq.ground_truth
    T_align = pose_alignment(T_opt[frames], T_true[frames])
    scores_dir = town_dir / "scores" / "00"
    dense = dense_run(seq, T_opt, frames, DenseConfig(), scores=scores_dir)
    comp = dense.components[0]
    rep = dense.report
    out["keyframes"] = len(frames)
    out["timing"] = {
        "vo_ms_per_frame": round(1e3 * vo_s / len(seq), 1),
        # SGBM and votes run on every frame processed (every frame votes), fusion on keyframes
        "frames_processed": rep["frames_processed"],
        "sgbm_ms_per_frame_processed": rep["ms_per_frame_processed"]["depth"],
        "fusion_ms_per_keyframe_0.1m": rep["ms_per_keyframe_fused"]["fusion"],
        "scores_ms_per_frame_processed": rep["ms_per_frame_processed"]["scores"],
        "volume_mb_0.1m": rep["volume_mb"],
    }

    # truth
    t0 = time.perf_counter()
    truth = truth_cloud(town, plans[0], frames, T_w_town, cam, depth_max)
    out["truth"] = {"samples": len(truth), "seconds": round(time.perf_counter() - t0, 1)}

    def moved(p: np.ndarray) -> np.ndarray:
        return p @ T_align[:3, :3].T + T_align[:3, 3]

    # (b) SGBM + optimised poses, (c) the naive cloud of the same depth
    sgbm = StereoDepth(seq.camera)
    depths = [sgbm(seq[int(k)].left, seq[int(k)].right) for k in frames]
    lefts = [seq[int(k)].left for k in frames]
    naive = NaiveCloud(cam, fcfg.voxel_m, depth_max)
    for d, img, k in zip(depths, lefts, frames, strict=True):
        naive.add(d, img, T_opt[k])
    out["fscore"] = {
        "sgbm_optimised_tsdf": _f(fscores(moved(comp.cloud.points), truth)),
        "sgbm_optimised_naive_baseline": _f(fscores(moved(naive.cloud().points), truth)),
        "cloud_points": {"tsdf": len(comp.cloud), "naive": len(naive.cloud())},
    }
    # (a) exact depth + true poses
    paths = exact_depth_paths(seq)
    exact = [_read_exact_depth(paths[int(k)], seq) for k in frames]
    fus = TsdfFusion(cam, fcfg, block_count_for(T_true[frames], fcfg))
    naive_x = NaiveCloud(cam, fcfg.voxel_m, depth_max)
    for d, img, k in zip(exact, lefts, frames, strict=True):
        fus.integrate(d, img, T_true[k])
        naive_x.add(d, img, T_true[k])
    out["fscore"]["exact_true_tsdf"] = _f(fscores(fus.cloud().points, truth))
    out["fscore"]["exact_true_naive_baseline"] = _f(fscores(naive_x.cloud().points, truth))

    # speed at 0.2 m voxels (same depth images), beside the VO's per-frame time
    f2 = FusionConfig(voxel_m=0.2)
    fus2 = TsdfFusion(cam, f2, block_count_for(T_opt[frames], f2))
    t0 = time.perf_counter()
    for d, img, k in zip(depths, lefts, frames, strict=True):
        fus2.integrate(d, img, T_opt[k])
    ms2 = 1e3 * (time.perf_counter() - t0) / len(frames)
    out["timing"]["fusion_ms_per_keyframe_0.2m"] = round(ms2, 1)
    out["timing"]["fusion_0.2m_over_vo_per_frame"] = round(ms2 / out["timing"]["vo_ms_per_frame"],
                                                           2)
    out["timing"]["volume_mb_0.2m"] = round(fus2.memory_bytes / 2**20, 1)
    out["fscore"]["sgbm_optimised_tsdf_0.2m_voxels"] = _f(fscores(moved(fus2.cloud().points),
                                                                 truth))

    # objects
    items = meta["objects"]["items"]
    pos_town = np.array([o["position"] for o in items])
    cls_true = np.array([o["class_index"] for o in items])
    pos_w = (T_w_town @ np.c_[pos_town, np.ones(len(pos_town))].T).T[:, :3]
    exp, ign = expected_objects(town_dir, "00", frames, T_true[frames], pos_w, depth_max,
                                dcfg.min_frames)
    objs = comp.objects
    dp = moved(np.array([o.position for o in objs]).reshape(-1, 3))
    out["objects"] = {
        "expected": int(exp.sum()), "visible_not_expected": int(ign.sum()),
        "voxel_volume_sgbm_optimised": detections_summary(
            [o.class_index for o in objs], dp, [o.score for o in objs], cls_true, pos_w, exp,
            ign),
    }
    folder = read_score_folder(scores_dir, len(seq))
    score_imgs = [folder.read(int(k), cam.height, cam.width) for k in frames]
    # the keyframes' votes alone (DetectionConfig(frames="keyframes"), before issue 12's
    # every-frame votes) on the same depth and poses
    vol_kf = ScoreVolume(folder.classes, cam, dataclasses.replace(dcfg, frames="keyframes"),
                         up=comp.up)
    for s, d, k in zip(score_imgs, depths, frames, strict=True):
        vol_kf.add(s, d, T_opt[k], int(k))
    det_kf = vol_kf.detect()
    out["objects"]["voxel_volume_sgbm_optimised_keyframes_only"] = detections_summary(
        [o.class_index for o in det_kf], moved(np.array([o.position for o in det_kf]).reshape(
            -1, 3)), [o.score for o in det_kf], cls_true, pos_w, exp, ign)
    base = per_frame_baseline(score_imgs, depths, [T_opt[k] for k in frames], cam,
                              folder.classes, dcfg)
    out["objects"]["per_frame_baseline_sgbm_optimised"] = detections_summary(
        [b[0] for b in base], moved(np.array([b[1] for b in base]).reshape(-1, 3)),
        [b[2] for b in base], cls_true, pos_w, exp, ign)
    # ... and on every frame, as the voxel volume votes (DetectionConfig.frames "all")
    every = np.arange(int(frames[0]), len(seq))
    kf_depth = dict(zip((int(k) for k in frames), depths, strict=True))
    base_all = per_frame_baseline(
        [folder.read(int(k), cam.height, cam.width) for k in every],
        [kf_depth[int(k)] if int(k) in kf_depth else sgbm(seq[int(k)].left, seq[int(k)].right)
         for k in every], [T_opt[k] for k in every], cam, folder.classes, dcfg)
    out["objects"]["per_frame_baseline_every_frame_sgbm_optimised"] = detections_summary(
        [b[0] for b in base_all], moved(np.array([b[1] for b in base_all]).reshape(-1, 3)),
        [b[2] for b in base_all], cls_true, pos_w, exp, ign)
    vol = ScoreVolume(folder.classes, cam, dcfg, up=comp.up)
    for s, d, k in zip(score_imgs, exact, frames, strict=True):
        vol.add(s, d, T_true[k], int(k))
    det = vol.detect()
    out["objects"]["voxel_volume_exact_true"] = detections_summary(
        [o.class_index for o in det], np.array([o.position for o in det]).reshape(-1, 3),
        [o.score for o in det], cls_true, pos_w, exp, ign)

    # two sessions in one volume (true town poses, SGBM) against each alone
    seq1 = open_sequence(town_dir / "sequences" / "01")
    frames1 = frames[frames < len(seq1)]  # the same keyframe spacing
    truth1 = truth_cloud(town, plans[1], frames1, T_w_town, cam, depth_max)
    T1 = np.einsum("ij,njk->nik", T_w_town, T_town[1])
    depths1 = [sgbm(seq1[int(k)].left, seq1[int(k)].right) for k in frames1]
    lefts1 = [seq1[int(k)].left for k in frames1]
    T0 = np.einsum("ij,njk->nik", T_w_town, T_town[0])

    def fuse(items_, cfg=fcfg):
        Ts = np.array([T for _, _, T, _ in items_])
        f = TsdfFusion(cam, cfg, block_count_for(Ts, cfg))
        for d, img, T, s in items_:
            f.integrate(d, img, T, session=s)
        mem.append(f.memory_bytes)
        return f.cloud().points

    mem: list[int] = []
    s0 = [(d, img, T, 0) for d, img, T in zip(depths, lefts, T0[frames], strict=True)]
    s1 = [(d, img, T, 1) for d, img, T in zip(depths1, lefts1, T1[frames1], strict=True)]
    c0, c1, c01 = fuse(s0), fuse(s1), fuse(s0 + s1)
    # the same volume extracted at min_weight alone (before issue 12's shared support)
    c01_any = fuse(s0 + s1, dataclasses.replace(fcfg, shared_support=False))
    both = np.concatenate([truth, truth1])
    both = voxel_downsample(both, np.zeros((len(both), 3), np.uint8), TRUTH_SPACING_M)[0]
    # the surface both sessions see (union samples with a sample of each session's truth
    # within the 3 cm spacing): there a doubled surface would show, on the same samples for
    # the merged cloud and each alone one (on the whole union the shared surface counts once
    # in the merged cloud but in both alone clouds, which weighs the merged precision towards
    # the surface one session sees alone)
    in0 = cKDTree(truth).query(both, distance_upper_bound=TRUTH_SPACING_M)[0] <= TRUTH_SPACING_M
    in1 = cKDTree(truth1).query(both, distance_upper_bound=TRUTH_SPACING_M)[0] <= TRUTH_SPACING_M
    overlap = in0 & in1

    def in_overlap(c: np.ndarray) -> dict:
        r = fscore_in_region(c, both, overlap, 0.2)
        return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in r.items()}

    out["two_sessions_true_poses_sgbm"] = {
        "session_00_alone": _f(fscores(c0, truth))["d=0.2"],
        "session_01_alone": _f(fscores(c1, truth1))["d=0.2"],
        "merged_vs_union_truth": _f(fscores(c01, both))["d=0.2"],
        "merged_without_shared_support": _f(fscores(c01_any, both))["d=0.2"],
        "overlap_truth_samples": int(overlap.sum()),
        "overlap_d=0.2": {"session_00_alone": in_overlap(c0), "session_01_alone": in_overlap(c1),
                          "merged": in_overlap(c01),
                          "merged_without_shared_support": in_overlap(c01_any)},
        "points": {"00": len(c0), "01": len(c1), "merged": len(c01),
                   "merged_without_shared_support": len(c01_any)},
        "volume_mb_merged_0.1m": round(mem[2] / 2**20, 1),
        "keyframes_merged": len(s0) + len(s1),
    }
    out["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    print(dumps(out))


if __name__ == "__main__":
    main()
