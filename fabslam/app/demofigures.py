"""What `fabslam demo` measures on a map of the synthetic town, against its truth: FAB-MAP
precision-recall against the place truth, accepted closures against the ground-truth relative
poses, inter-session closure recall, the VO's own ATE, and each session against its GPS.
(`benchmarks/multisession.py` measures its maps with the same functions.)
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from appearance.evaluation import precision_recall
from backend.evaluation.metrics import compare
from backend.gps.align import align_gps
from backend.gps.fusion import GpsFusionConfig, fuse_gps
from backend.gps.readers import read_gps
from backend.maps.sessions import SessionMap
from fabslam.core.errors import FabslamError
from fabslam.core.geometry import inverse, rotation_angle
from fabslam.core.poses_io import Trajectory

# A verified closure is correct when its relative pose agrees with the ground truth to
# within these bounds (verification is good to centimetres; this leaves room for VO drift
# inside the keyframe's own frame).
CLOSURE_TOL_M = 0.5
CLOSURE_TOL_DEG = 2.0


def _frame_offsets(smap: SessionMap) -> np.ndarray:
    return np.r_[0, np.cumsum([len(s.timestamps) for s in smap.sessions])]


def place_recognition_pr(smap: SessionMap, trace: list, truth: np.ndarray) -> dict:
    """Precision-recall of FAB-MAP's best candidate per keyframe against the town's truth.

    Keyframes are the observations; a revisit (truth == 2) is a positive, a candidate is
    correct when truth says revisit. Reported overall, within and across sessions.
    """
    offsets = _frame_offsets(smap)
    keys = [(s, kf.id) for s, sess in enumerate(smap.sessions) for kf in sess.vo.keyframes]
    index = {k: i for i, k in enumerate(keys)}
    frame = np.array([offsets[s] + smap.sessions[s].vo.keyframes[k].frame_index
                      for s, k in keys])
    revisit = truth[np.ix_(frame, frame)] == 2
    session_of = np.array([s for s, _ in keys])
    out: dict[str, Any] = {}
    curves = []
    for name, mask in (("overall", np.ones_like(revisit)),
                       ("within_session", session_of[:, None] == session_of[None, :]),
                       ("across_sessions", session_of[:, None] != session_of[None, :])):
        t = revisit & mask
        matches = [(index[q], index[c] if c is not None and mask[index[q], index[c]] else -1, p)
                   for q, c, p in trace]
        pr = precision_recall(np.array(matches, dtype=np.float64).reshape(-1, 3), t)
        out[name] = pr.summary()
        curves.append((name, pr.precision, pr.recall))
    out["curves"] = curves
    return out


def closure_correctness(smap: SessionMap) -> dict:
    """Accepted closures checked against the ground-truth relative pose (world or session)."""
    good = bad = 0
    wrong = []
    for c in smap.loops:
        if not c.accepted:
            continue
        sa, sb = smap.sessions[c.match[0]], smap.sessions[c.query[0]]
        if sa is sb:
            gt_a = gt_b = (sa.world_ground_truth if sa.world_ground_truth is not None
                           else sa.ground_truth)
        else:
            # Across sessions only a frame common to both can judge the closure.
            gt_a, gt_b = sa.world_ground_truth, sb.world_ground_truth
        if gt_a is None or gt_b is None:
            continue
        T_true = inverse(gt_a[c.match_frame]) @ gt_b[c.query_frame]
        e = smap.graph.T_a_b[smap.graph.edge_row(c.edge_id)]
        d = inverse(T_true) @ e
        ok = bool(np.linalg.norm(d[:3, 3]) < CLOSURE_TOL_M
                  and np.degrees(rotation_angle(d[:3, :3])) < CLOSURE_TOL_DEG)
        good += ok
        bad += not ok
        if not ok:
            wrong.append([list(c.query), list(c.match)])
    total = good + bad
    return {"accepted_checked": total, "correct": good, "wrong": bad,
            "precision": good / total if total else None, "wrong_pairs": wrong}


def closure_recall(smap: SessionMap, truth: np.ndarray) -> dict:
    """Share of keyframes that revisit a place of another session (truth == 2) and got an
    accepted inter-session closure."""
    offsets = _frame_offsets(smap)
    positives = hit = 0
    closed = {c.query for c in smap.loops if c.accepted and c.query[0] != c.match[0]}
    for s, sess in enumerate(smap.sessions):
        others = np.concatenate([np.arange(offsets[o], offsets[o + 1])
                                 for o in range(s)]) if s else np.zeros(0, int)
        for kf in sess.vo.keyframes:
            g = offsets[s] + kf.frame_index
            if len(others) and (truth[g, others] == 2).any():
                positives += 1
                hit += (s, kf.id) in closed
    return {"positives": positives, "closed": hit,
            "recall": hit / positives if positives else None}


def vo_only_ate(seq, result) -> float | None:
    """ATE of the VO's own trajectory (before loop closing) against ground truth."""
    if seq.ground_truth is None:
        return None
    ev = compare(Trajectory(seq.timestamps, result.vo.frame_poses()),
                 Trajectory(seq.timestamps, seq.ground_truth), "se3", by_index=True)
    ate = ev.metrics["ate_rmse_m"]
    assert isinstance(ate, float)  # `evaluate` stores it as a float
    return float(ate)


def gps_figures(seq, result, town_dir: Path, name: str) -> dict:
    """The session's trajectory against its simulated GPS (offset and frame estimated), and
    the ATE after fusing that GPS into the session's optimised graph."""
    path = town_dir / "gps" / f"{name}_enu.csv"
    if not path.is_file():
        return {"gps": None}
    fixes = read_gps(path)
    T = result.T_w_frame
    vs_gps = align_gps(seq.timestamps, T[:, :3, 3], fixes, mode="3d")
    out: dict[str, Any] = {
        "gps": {"vs_gps_rmse_m": vs_gps.rmse_m, "vs_gps_offset_s": vs_gps.offset_s,
                "fixes": vs_gps.n_fixes, "outliers": vs_gps.n_outliers}}
    try:
        fused = fuse_gps(result.graph, fixes, GpsFusionConfig(init="file"))
    except FabslamError as exc:
        out["gps"]["fusion_error"] = str(exc)
        return out
    T_fused = result.vo.frame_poses(fused.graph.T_w_x)
    ev = compare(Trajectory(seq.timestamps, T_fused),
                 Trajectory(seq.timestamps, seq.ground_truth), "se3", by_index=True)
    out["gps"].update({"fused_ate_m": ev.metrics["ate_rmse_m"],
                       "fused_offset_s": fused.offset_s, "fused_fixes": fused.n_fixes})
    return out


__all__ = [
    "CLOSURE_TOL_DEG",
    "CLOSURE_TOL_M",
    "closure_correctness",
    "closure_recall",
    "gps_figures",
    "place_recognition_pr",
    "vo_only_ate",
]
