"""Monocular VO beside the baselines a user would otherwise pick; prints one JSON object.

    .venv/bin/python benchmarks/vo_mono.py [SEQUENCE ...] [--no-pycolmap] [--frames N]
        (default: $FABSLAM_DATA/kitti/sequences/06, the left camera only)
    .venv/bin/python benchmarks/vo_mono.py --loops TOWN_SEQUENCE ... --vocab VOCAB.npz
        (monocular loop closing on sequences with revisits, e.g. a synthetic town's)
    .venv/bin/python benchmarks/vo_mono.py --gps TOWN_SEQUENCE GPS_LOG [--vocab VOCAB.npz]
        (monocular runs with GPS, e.g. a synthetic town's sequences/00 and gps/00_gga.nmea)

For each sequence, in the same run and on the same frames:

- `fabslam` monocular VO (`vo_frontend.mono`: two-view initialisation, PnP tracking,
  keyframes, windowed bundle adjustment);
- the stereo VO on the same sequence (metric, for reference, when the sequence is stereo);
- a plain OpenCV monocular VO, the textbook pipeline (GFTT corners, pyramidal LK,
  essential matrix and recoverPose frame to frame, the scale of each step from the depths
  of the points the previous step triangulated; no bundle adjustment);
- pycolmap's incremental mapping from scratch on the same images (SIFT, exhaustive
  matching, known intrinsics), the offline anchor.

Each with ATE RMSE after a Sim(3) alignment (SE(3) for stereo), end drift, the share of
frames reconstructed and CPU seconds per frame. Speed is also given as a ratio to the plain
OpenCV VO timed in the same run, which does not depend on how loaded the machine is.

With `--loops`, each sequence runs `fabslam run --mono` (`process_sequence`) three ways in
the same run: without loop closing, with Sim(3) closures in a Sim(3) graph (the default),
and with the same closures' rigid parts as SE(3) loops in the SE(3) graph (PCM and all:
what a graph without scale would do; `mono_graph: se3`), each with its Sim(3) ATE.

With `--gps SEQUENCE LOG` (repeatable), the sequence runs `process_sequence` three ways in the
same run: monocular without GPS, monocular with the GPS log (GPS factors in the Sim(3) graph,
`backend.gps.monofusion`) and stereo with the same log (`backend.gps.fusion`: what a user with
both cameras runs), with loop closing when `--vocab` is given; each with its ATE after an
SE(3) alignment (metric: no scale) and after a Sim(3) one, the scale error of the Sim(3)
alignment (|s - 1|: for the monocular run without GPS the scale is its arbitrary VO unit),
the GPS residuals and CPU seconds.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import cv2
import numpy as np
from _common import add_sequences_argument, cpu_timed

from appearance.vocabulary import load_vocabulary
from backend.evaluation.metrics import compare
from fabslam.app.pipeline import RunConfig, process_sequence
from fabslam.core.camera import PinholeCamera
from fabslam.core.geometry import inverse, make_pose
from fabslam.core.poses_io import Trajectory
from sequences import open_sequence
from sequences.base import Sequence
from vo_frontend.mono import run_mono_vo
from vo_frontend.stereo import run_stereo_vo


def _metrics(seq: Sequence, T_w_c: np.ndarray, align: str, valid: np.ndarray) -> dict:
    gt = seq.ground_truth
    if gt is None:
        return {"ate_rmse_m": None}
    idx = np.flatnonzero(valid)
    ev = compare(Trajectory(seq.timestamps[idx], T_w_c[idx]),
                 Trajectory(seq.timestamps[idx], gt[idx]), align, by_index=True)
    m = ev.metrics
    return {"ate_rmse_m": m["ate_rmse_m"], "end_drift_pct": m["end_drift_pct"],
            "kitti_t_err_pct": m["kitti_t_err_pct"], "scale": m["scale"],
            "frames_evaluated": int(len(idx))}


def plain_opencv_mono(seq: Sequence) -> tuple[np.ndarray, np.ndarray]:
    """The textbook monocular VO (no BA). Returns poses (N, 4, 4) and a valid mask (N,)."""
    K = seq.intrinsics.K
    n = len(seq)
    T_w_c = np.tile(np.eye(4), (n, 1, 1))
    valid = np.zeros(n, bool)
    valid[0] = True
    prev = seq[0].left
    pts = cv2.goodFeaturesToTrack(prev, 2000, 0.01, 8)
    scale = 1.0
    prev_depth: dict[int, float] = {}
    ids = np.arange(len(pts))
    next_id = len(pts)
    lk = {"winSize": (21, 21), "maxLevel": 3}
    for k in range(1, n):
        img = seq[k].left
        nxt, st, _ = cv2.calcOpticalFlowPyrLK(prev, img, pts, None, **lk)
        ok = st.ravel() == 1
        a, b, ids_ok = pts[ok].reshape(-1, 2), nxt[ok].reshape(-1, 2), ids[ok]
        T_w_c[k] = T_w_c[k - 1]
        if len(a) >= 8:
            E, mask = cv2.findEssentialMat(a, b, K, cv2.RANSAC, 0.999, 1.0)
            if E is not None and E.shape == (3, 3):
                _, R, t, mask = cv2.recoverPose(E, a, b, K, mask=mask)
                inl = mask.ravel() > 0
                T_cur_prev = make_pose(R, t.ravel())
                X = cv2.triangulatePoints(K @ np.eye(4)[:3], K @ T_cur_prev[:3],
                                          a[inl].T.astype(np.float64), b[inl].T.astype(np.float64))
                z = X[2] / X[3]  # depths in the previous camera, unit baseline
                depth = {int(i): float(d) for i, d in zip(ids_ok[inl], z, strict=True) if d > 0}
                common = [i for i in depth if i in prev_depth]
                if len(common) >= 10:
                    # the same points' depths from the previous step (in its scale) and
                    # from this one (unit baseline) give this step's length
                    scale = float(np.median([prev_depth[i] / depth[i] for i in common]))
                # depths in the current camera, in the current scale, for the next step
                p_cur = (T_cur_prev[:3, :3] @ (X[:3] / X[3]) + T_cur_prev[:3, 3:]) * scale
                prev_depth = {int(i): float(d) for i, d in
                              zip(ids_ok[inl], p_cur[2], strict=True) if d > 0}
                step = make_pose(R, t.ravel() * scale)
                T_w_c[k] = T_w_c[k - 1] @ inverse(step)
                valid[k] = True
        pts, ids = b.reshape(-1, 1, 2), ids_ok
        if len(pts) < 1000:
            new = cv2.goodFeaturesToTrack(img, 2000 - len(pts), 0.01, 8)
            if new is not None:
                pts = np.concatenate([pts, new]).astype(np.float32)
                ids = np.concatenate([ids, np.arange(next_id, next_id + len(new))])
                next_id += len(new)
        prev = img
    return T_w_c, valid


def pycolmap_incremental(seq: Sequence, work: Path) -> tuple[np.ndarray, np.ndarray, str]:
    """pycolmap's incremental mapping from scratch; poses (N, 4, 4), valid (N,), note."""
    import pycolmap

    images = work / "images"
    images.mkdir()
    for k in range(len(seq)):
        cv2.imwrite(str(images / f"{k:06d}.png"), seq[k].left)
    cam: PinholeCamera = seq.intrinsics
    db = work / "database.db"
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    reader.camera_params = f"{cam.fx},{cam.fy},{cam.cx},{cam.cy}"
    pycolmap.extract_features(db, images, camera_mode=pycolmap.CameraMode.SINGLE,
                              reader_options=reader)
    pycolmap.match_exhaustive(db)
    opts = pycolmap.IncrementalPipelineOptions()
    # Default options fail on forward driving ("no good initial image pair"); the issue's
    # measurement used init_min_tri_angle=4 (COLMAP's default is 16 degrees).
    opts.mapper.init_min_tri_angle = 4.0
    opts.ba_refine_focal_length = False
    opts.ba_refine_principal_point = False
    opts.ba_refine_extra_params = False
    recs = pycolmap.incremental_mapping(db, images, work / "sparse", options=opts)
    T = np.tile(np.eye(4), (len(seq), 1, 1))
    valid = np.zeros(len(seq), bool)
    if not recs:
        return T, valid, "no reconstruction"
    rec = max(recs.values(), key=lambda r: r.num_reg_images())
    for img in rec.images.values():
        k = int(Path(img.name).stem)
        T_c_w = np.eye(4)
        T_c_w[:3] = img.cam_from_world().matrix()
        T[k] = inverse(T_c_w)
        valid[k] = True
    return T, valid, f"{len(recs)} model(s); largest has {rec.num_reg_images()} images"


def bench_sequence(path: Path, frames: int | None, with_pycolmap: bool) -> dict:
    seq = open_sequence(path)
    if frames is not None:
        seq = seq.head(frames)
    n = len(seq)
    loaded = [seq[k] for k in range(n)]
    out: dict = {"sequence": str(path), "frames": n}

    (mono, not_rec), cpu, wall = cpu_timed(lambda: run_mono_vo(loaded, seq.intrinsics))
    valid = np.ones(n, bool)
    valid[list(not_rec)] = False
    out["fabslam_mono"] = {**_metrics(seq, mono.frame_poses(), "sim3", valid),
                           "keyframes": len(mono.keyframes), "segments": mono.n_segments,
                           "frames_reconstructed": int(valid.sum()),
                           "cpu_s_per_frame": cpu / n, "wall_s_per_frame": wall / n}
    (plain, pvalid), cpu_p, wall_p = cpu_timed(lambda: plain_opencv_mono(seq))
    out["opencv_plain_mono"] = {**_metrics(seq, plain, "sim3", pvalid),
                                "frames_reconstructed": int(pvalid.sum()),
                                "cpu_s_per_frame": cpu_p / n, "wall_s_per_frame": wall_p / n}
    out["fabslam_mono"]["cpu_ratio_to_opencv_plain"] = cpu / cpu_p
    if seq.is_stereo:
        stereo, cpu_s, wall_s = cpu_timed(lambda: run_stereo_vo(loaded, seq.camera))
        out["fabslam_stereo"] = {**_metrics(seq, stereo.frame_poses(), "se3", np.ones(n, bool)),
                                 "cpu_s_per_frame": cpu_s / n, "wall_s_per_frame": wall_s / n}
    if with_pycolmap:
        with tempfile.TemporaryDirectory() as tmp:
            (res, cpu_c, wall_c) = cpu_timed(lambda: pycolmap_incremental(seq, Path(tmp)))
        T_c, cvalid, note = res
        entry = {"note": note, "frames_reconstructed": int(cvalid.sum()),
                 "cpu_s_per_frame": cpu_c / n, "wall_s_per_frame": wall_c / n}
        if cvalid.sum() >= 3:
            entry.update(_metrics(seq, T_c, "sim3", cvalid))
        out["pycolmap_incremental"] = entry
    rate = (n - 1) / float(seq.timestamps[-1] - seq.timestamps[0]) if n > 1 else float("nan")
    out["fabslam_mono"]["realtime_factor_cpu"] = 1.0 / (
        out["fabslam_mono"]["cpu_s_per_frame"] * rate)
    return out


def bench_loops(path: Path, vocab_path: Path, frames: int | None) -> dict:
    """Monocular runs without loops, with Sim(3) loops and with SE(3) loops, same frames."""
    from dataclasses import replace

    seq = open_sequence(path)
    if frames is not None:
        seq = seq.head(frames)
    vocab = load_vocabulary(vocab_path)
    base = RunConfig(camera="mono")
    out: dict = {"sequence": str(path), "frames": len(seq), "vocabulary": str(vocab_path)}
    variants = {"no_loops": replace(base, loops=replace(base.loops, enabled=False)),
                "sim3_loops": base, "se3_graph_loops": replace(base, mono_graph="se3")}
    for name, cfg in variants.items():
        res, cpu, _ = cpu_timed(lambda cfg=cfg: process_sequence(seq, cfg, vocab))
        m, c = res.report["metrics"] or {}, res.report["counts"]
        out[name] = {"ate_rmse_m": m.get("ate_rmse_m"), "end_drift_pct": m.get("end_drift_pct"),
                     "kitti_t_err_pct": m.get("kitti_t_err_pct"),
                     "loops_verified": c["loops_verified"],
                     "loops_accepted": c["loops_accepted"], "cpu_s": cpu}
    if out["no_loops"]["ate_rmse_m"]:
        for name in ("sim3_loops", "se3_graph_loops"):
            out[name]["ate_ratio_to_no_loops"] = (out[name]["ate_rmse_m"]
                                                  / out["no_loops"]["ate_rmse_m"])
    return out


def bench_gps(path: Path, gps_path: Path, frames: int | None, vocab_path: Path | None) -> dict:
    """Monocular without GPS, monocular with GPS and stereo with GPS, same frames and log."""
    from dataclasses import replace

    from backend.gps.readers import read_gps

    seq = open_sequence(path)
    if frames is not None:
        seq = seq.head(frames)
    fixes = read_gps(gps_path)
    vocab = load_vocabulary(vocab_path) if vocab_path is not None else None
    out: dict = {"sequence": str(path), "frames": len(seq), "gps": str(gps_path),
                 "vocabulary": None if vocab_path is None else str(vocab_path)}
    mono = RunConfig(camera="mono")
    if vocab is None:
        mono = replace(mono, loops=replace(mono.loops, enabled=False))
    variants = {"mono": (mono, None), "mono_gps": (mono, fixes)}
    if seq.is_stereo:
        variants["stereo_gps"] = (replace(mono, camera="stereo"), fixes)
    for name, (cfg, gps) in variants.items():
        res, cpu, _ = cpu_timed(lambda cfg=cfg, gps=gps: process_sequence(seq, cfg, vocab, gps=gps))
        entry: dict = {"scale": res.report["scale"], "cpu_s": cpu,
                       "loops_accepted": res.report["counts"]["loops_accepted"]}
        if seq.ground_truth is not None:
            for align in ("se3", "sim3"):
                m = compare(Trajectory(seq.timestamps, res.T_w_frame),
                            Trajectory(seq.timestamps, seq.ground_truth), align,
                            by_index=True).metrics
                entry[f"ate_{align}_m"] = m["ate_rmse_m"]
                if align == "sim3":
                    entry["sim3_scale"] = m["scale"]
                    entry["scale_error_pct"] = 100.0 * abs(m["scale"] - 1.0)
        g = res.report.get("gps")
        if g is not None:
            entry.update({"gps_rmse_m": g["gps_rmse_m"], "fixes_used": g["fixes_used"],
                          "offset_s": g["offset_s"]})
            if "keyframe_scale" in g:
                entry["keyframe_scale_m_per_unit"] = g["keyframe_scale"]
        out[name] = entry
    if "stereo_gps" in out and out["stereo_gps"].get("ate_se3_m"):
        out["mono_gps"]["ate_se3_ratio_to_stereo_gps"] = (out["mono_gps"]["ate_se3_m"]
                                                          / out["stereo_gps"]["ate_se3_m"])
    if out["mono"].get("ate_se3_m"):
        out["mono_gps"]["ate_se3_ratio_to_mono"] = (out["mono_gps"]["ate_se3_m"]
                                                    / out["mono"]["ate_se3_m"])
    return out


def main() -> dict:
    ap = argparse.ArgumentParser(description=__doc__)
    add_sequences_argument(ap)
    ap.add_argument("--frames", type=int, default=None, help="only the first N frames")
    ap.add_argument("--no-pycolmap", action="store_true", help="skip the pycolmap anchor")
    ap.add_argument("--loops", nargs="+", type=Path, default=None, metavar="SEQUENCE",
                    help="monocular loop closing on these sequences instead (needs --vocab)")
    ap.add_argument("--vocab", type=Path, default=None,
                    help="vocabulary for --loops (and loop closing in --gps runs)")
    ap.add_argument("--gps", nargs=2, type=Path, action="append", default=None,
                    metavar=("SEQUENCE", "GPS_LOG"),
                    help="monocular with and without GPS beside stereo with GPS (repeatable)")
    args = ap.parse_args()
    if args.gps is not None:
        return {
            "benchmark": "monocular runs with GPS (GPS factors in the Sim(3) graph) beside "
                         "monocular without GPS and stereo with GPS",
            "targets": {"mono_gps_ate_se3_close_to_stereo_gps": True,
                        "mono_gps_ate_se3_far_below_mono": True},
            "results": [bench_gps(p, g, args.frames, args.vocab) for p, g in args.gps],
        }
    if args.loops is not None:
        if args.vocab is None:
            ap.error("--loops needs --vocab")
        return {
            "benchmark": "monocular loop closing (Sim(3) vs SE(3) graph vs no loops)",
            "targets": {"sim3_loops_ate_ratio_to_no_loops": 0.5},
            "results": [bench_loops(p, args.vocab, args.frames) for p in args.loops],
        }
    return {
        "benchmark": "monocular VO",
        "targets": {"mono_kitti06_ate_sim3_m": 0.06, "mono_end_drift_pct": 1.0,
                    "mono_realtime_factor": 1.0},
        "results": [bench_sequence(p, args.frames, not args.no_pycolmap)
                    for p in args.sequences],
    }


if __name__ == "__main__":
    print(json.dumps(main(), indent=1, default=float))
