"""Multi-session maps on the default synthetic town; prints one JSON object.

    .venv/bin/python benchmarks/multisession.py [--data runs/demo]

Measures, on the two default demo sessions (town and vocabulary reused from `fabslam demo`
when present, generated otherwise):
- components, and the ATE of every session in the common frame (one SE3 alignment for all
  sessions together) against its ATE evaluated alone (target ratio <= 1.5), read two ways:
  the session processed on its own (its own map, its own loops), and the joint map's poses
  of that session with an alignment of their own (this isolates what the joint alignment
  costs);
- accepted inter-session closures checked against the ground-truth relative pose (target
  100 % precision) and their recall over keyframes that revisit another session (>= 50 %);
- the same result in the other order and through `merge` of two single-session maps;
- the cost of adding a session (place recognition + optimisation, VO excluded) to two maps
  of different size that hold the same overlap with it, against the growth of the map;
- gps: the two sessions with their GPS logs and no closure detection (`run --map --gps
  --no-loops`): joined through GPS alone, the ATE of each in the common frame, beside each
  session fused with its GPS on its own and put in ENU by its own T_enu_w (two
  `fabslam run --gps`); `--only gps` runs this part alone.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from _common import REPO

from backend.evaluation.metrics import align
from backend.gps.readers import GpsFixes
from fabslam.app.demo import (
    closure_correctness,
    closure_recall,
    demo_vocabulary,
    training_town,
)
from fabslam.app.multisession import (
    MapUpdate,
    evaluate_map,
    join_sessions,
    merge_maps,
    session_from_sequence,
)
from fabslam.app.pipeline import RunConfig
from fabslam.core.jsonutil import dumps
from fabslam.core.progress import no_progress
from sequences import open_sequence
from sequences.synthetic.generate import TownConfig, ensure_town


def summarise(smap, truth: np.ndarray, processed_alone: dict[str, float]) -> dict:
    """Components, joint ATE per session against the session's ATE alone (two readings:
    the same map poses with their own alignment, and the session processed on its own),
    and the closures' correctness and recall."""
    metrics = evaluate_map(smap)
    alone = {s.name: s.ate_alone_m for s in metrics.sessions}
    comps = []
    for c in metrics.components:
        per = c.ate_joint_per_session_m or {}
        comps.append({
            "sessions": list(c.sessions),
            "ate_joint_m": c.ate_joint_m,
            "per_session": {
                n: {"joint_m": v, "alone_same_poses_m": alone[n],
                    "ratio_same_poses": v / alone[n],
                    "processed_alone_m": processed_alone[n],
                    "ratio_processed_alone": v / processed_alone[n]}
                for n, v in per.items()
            },
        })
    inter = [c for c in smap.loops if c.accepted and c.query[0] != c.match[0]]
    correct = closure_correctness(smap)
    return {"components": smap.components(), "per_component": comps,
            "inter_session_accepted": len(inter), "closure_correctness": correct,
            "inter_session_recall": closure_recall(smap, truth)}


def gps_case(town_dir: Path, seqs: list, sessions: list, vocab, config: RunConfig) -> dict:
    """Sessions joined by GPS only (closure detection off) against each fused alone."""
    from dataclasses import replace

    from backend.evaluation.metrics import ate
    from backend.gps.fusion import GpsFusionConfig, fuse_gps
    from fabslam.app.gpsmap import read_map_gps, session_gps
    from fabslam.app.pipeline import vo_pose_graph
    from fabslam.core.geometry import transform_points

    cfg = replace(config, loops=replace(config.loops, enabled=False))
    frame, with_gps, known = None, [], []
    t0 = time.perf_counter()
    for seq, sess in zip(seqs, sessions, strict=True):
        fixes, frame = read_map_gps(town_dir / "gps" / f"{Path(seq.root).name}_enu.csv", frame,
                                    gps_fixes=known)
        known.append(fixes.p_gps)
        with_gps.append(replace(sess, gps=session_gps(sess, fixes, cfg)))
    smap, report = join_sessions(None, with_gps, seqs[0].camera, vocab, cfg, gps_frame=frame)
    t_ours = time.perf_counter() - t0
    metrics = evaluate_map(smap)
    # Baseline: each session fused alone, in ENU by its own estimated frame.
    t0 = time.perf_counter()
    enu = []
    for sess in with_gps:
        g = vo_pose_graph(sess.vo, 0)
        fixes = GpsFixes(sess.gps.t, sess.gps.p_enu, sess.gps.sigma_m)
        r = fuse_gps(g, fixes, GpsFusionConfig(robust="none", init="file"))
        enu.append(transform_points(r.T_enu_w, sess.vo.frame_poses(r.graph.T_w_x)[:, :3, 3]))
    t_base = time.perf_counter() - t0
    ref = np.concatenate([s.world_ground_truth[:, :3, 3] for s in with_gps])
    p_all = np.concatenate(enu)
    T_ref, _ = align(p_all, ref, "se3")
    err = np.linalg.norm(transform_points(T_ref, p_all) - ref, axis=1)
    n0 = len(enu[0])
    comp = metrics.components[0]
    return {
        "components": smap.components(),
        "joined_by_gps": smap.joined_by_gps(),
        "inter_session_accepted": report.last.inter_session_accepted,
        "ate_joint_per_session_m": comp.ate_joint_per_session_m,
        "ate_alone_m": {s.name: s.ate_alone_m for s in metrics.sessions},
        "gps": [g.as_dict() for g in report.last.gps] or None,
        "baseline_each_fused_alone_in_enu_ate_per_session_m": {
            with_gps[0].name: float(np.sqrt(np.mean(err[:n0] ** 2))),
            with_gps[1].name: float(np.sqrt(np.mean(err[n0:] ** 2)))},
        "baseline_ate_joint_m": float(ate(ref, p_all).rmse),
        "time_s_excluding_vo": t_ours, "baseline_time_s": t_base,
        "target": "session 1 <= 1.5 m in the common frame (town GPS noise 1.5 m here)",
    }


def main() -> dict:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--data", type=Path, default=REPO / "runs" / "demo")
    ap.add_argument("--only", choices=("gps",), default=None,
                    help="only the GPS case (sessions joined by GPS alone)")
    args = ap.parse_args()
    config = RunConfig()
    town = TownConfig()
    town_dir = ensure_town(args.data / "town", town)
    # the training town's drive is also a third session below
    train_dir = ensure_town(args.data / "train", training_town(town))
    vocab = demo_vocabulary(args.data / "vocab.npz", training_town(town), config.loops.features,
                            config.seed, no_progress)
    truth = np.load(town_dir / "places" / "truth.npy")
    seqs = [open_sequence(p) for p in sorted((town_dir / "sequences").iterdir())]
    t0 = time.perf_counter()
    sessions = [session_from_sequence(s, vocab, config, no_progress) for s in seqs]
    t_front = time.perf_counter() - t0
    cam = seqs[0].camera
    if args.only == "gps":
        return {"town": str(town_dir), "gps": gps_case(town_dir, seqs, sessions, vocab, config)}

    ab, rep_ab = join_sessions(None, sessions, cam, vocab, config)
    ba, _ = join_sessions(None, sessions[::-1], cam, vocab, config)
    m0, _ = join_sessions(None, sessions[:1], cam, vocab, config)
    m1, _ = join_sessions(None, sessions[1:2], cam, vocab, config)
    merged, _ = merge_maps(m0, m1, config)
    processed_alone = {}
    for single in (m0, m1):
        rec = evaluate_map(single).sessions[0]
        processed_alone[rec.name] = rec.ate_alone_m
    # Growth: add session 1 to a map of session 0 alone, and to a map of session 0 plus a
    # drive of the training town (same camera, no overlap with session 1): the same closures
    # to find, in a larger map.
    other = session_from_sequence(open_sequence(train_dir / "sequences" / "00"), vocab,
                                  config, no_progress)
    m0_other, _ = join_sessions(None, [sessions[0], other], cam, vocab, config)
    _, rep_small = join_sessions(m0, sessions[1:2], cam, vocab, config)
    _, rep_large = join_sessions(m0_other, sessions[1:2], cam, vocab, config)
    small, large = rep_small.last, rep_large.last

    def cost(a: MapUpdate) -> float:
        return a.timings_s["place_recognition"] + a.timings_s["optimisation"]

    res = {
        "town": str(town_dir),
        "sessions": [s.name for s in sessions],
        "keyframes": [len(s.vo.keyframes) for s in sessions],
        "frontend_s_both_sessions": t_front,
        "order_0_then_1": summarise(ab, truth, processed_alone),
        "order_1_then_0": summarise(ba, truth, processed_alone),
        "merge_of_single_session_maps": summarise(merged, truth, processed_alone),
        "add_session_cost": {
            "closures_found": [small.new_verified, large.new_verified],
            "map_keyframes": [small.keyframes_in_map - len(sessions[1].vo.keyframes),
                              large.keyframes_in_map - len(sessions[1].vo.keyframes)],
            "seconds_excluding_vo": [cost(small), cost(large)],
        },
        "targets": {"joint_over_alone_ate": 1.5, "inter_session_precision": 1.0,
                    "inter_session_recall": 0.5, "merge_ate_within": 0.10},
    }
    n = res["add_session_cost"]["map_keyframes"]
    s = res["add_session_cost"]["seconds_excluding_vo"]
    res["add_session_cost"]["cost_growth_over_size_growth"] = (s[1] / s[0]) / (n[1] / n[0])
    a = res["order_0_then_1"]["per_component"][0]["ate_joint_m"]
    b = res["merge_of_single_session_maps"]["per_component"][0]["ate_joint_m"]
    res["merge_vs_incremental_ate_relative_difference"] = (
        abs(a - b) / a if a is not None and b is not None else None
    )
    res["gps"] = gps_case(town_dir, seqs, sessions, vocab, config)
    return res


if __name__ == "__main__":
    print(dumps(main()))
