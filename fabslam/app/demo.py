"""`fabslam demo`: the whole system on the built-in synthetic town, no download needed.

Steps (each reuses what an earlier demo left in the data folder when its settings match):

1. the demo town (2 sessions by default) and a separate training town (another seed: the
   vocabulary is never learned on the images it is tested on);
2. a FAB-MAP vocabulary from every third training frame;
3. every session through `fabslam run` (VO, FAB-MAP, verification, PCM-robust optimisation);
4. all sessions into one multi-session map, exported in the common frame;
5. evaluation against the town's ground truth and GPS: ATE per session (VO alone, with loops,
   in the joint map frame with one alignment for all sessions, and with the session's GPS
   fused), the trajectory against GPS (clock offset and frame estimated), place recognition
   precision-recall against the town's place truth, and closure correctness against the
   ground-truth relative poses.

Output folder (written atomically):

    report.json            summary + everything measured
    sessions/NN/           the `fabslam run` folder of each session
    map/                   the multi-session map
    export/                its `fabslam export` folder (plots/map.png: all sessions)
    plots/precision_recall.png
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from appearance.evaluation import precision_recall
from appearance.features import FeatureConfig, extract_descriptors
from appearance.vocabulary import (
    Vocabulary,
    VocabularyConfig,
    load_vocabulary,
    save_vocabulary,
    train_vocabulary,
)
from backend.evaluation.metrics import compare
from backend.evaluation.plots import plot_precision_recall
from backend.gps.align import align_gps
from backend.gps.fusion import GpsFusionConfig, fuse_gps
from backend.gps.readers import read_gps
from backend.maps.sessions import SessionMap, save_map
from fabslam.app.export import export_map
from fabslam.app.multisession import join_sessions, session_from_frontend
from fabslam.app.pipeline import RunConfig, process_sequence, write_run
from fabslam.core.atomic import atomic_directory, check_output_dir, write_text_atomic
from fabslam.core.camera import StereoCamera
from fabslam.core.errors import FabslamError, MapError
from fabslam.core.geometry import inverse, rotation_angle
from fabslam.core.jsonutil import dumps
from fabslam.core.poses_io import Trajectory
from fabslam.core.progress import Progress
from sequences import open_sequence
from sequences.base import list_images, load_gray
from sequences.synthetic.generate import TownConfig, ensure_town

logger = logging.getLogger(__name__)

# The training town shares the generator (so the motifs that cause aliasing) but not the
# seed: other buildings, other routes.
TRAIN_SEED_OFFSET = 1000
TRAIN_FRAMES = 300
TRAIN_STRIDE = 3
VOCABULARY_WORDS = 5000
# A verified closure is correct when its relative pose agrees with the ground truth to
# within these bounds (verification is good to centimetres; this leaves room for VO drift
# inside the keyframe's own frame).
CLOSURE_TOL_M = 0.5
CLOSURE_TOL_DEG = 2.0

ProgressFactory = Callable[[str], Progress]


def training_town(config: TownConfig) -> TownConfig:
    """The training town of a demo town: another seed, one session, no depth images."""
    return TownConfig(seed=config.seed + TRAIN_SEED_OFFSET, n_sessions=1, n_frames=TRAIN_FRAMES,
                      width=config.width, height=config.height, write_depth=False)


def demo_vocabulary(
    path: Path, train_dir: Path, features: FeatureConfig, seed: int, progress: Progress
) -> Vocabulary:
    """The vocabulary learned from the training town, reused when its recipe matches."""
    recipe = {"train": str(train_dir.resolve()), "features": asdict(features),
              "words": VOCABULARY_WORDS, "stride": TRAIN_STRIDE, "seed": seed}
    recipe_path = path.with_suffix(".json")
    if path.is_file() and recipe_path.is_file():
        try:
            if json.loads(recipe_path.read_text()) == recipe:
                return load_vocabulary(path)
        except (OSError, ValueError, FabslamError):
            logger.info("%s: stale or unreadable; training again", path)
    files = list_images(train_dir / "sequences" / "00" / "image_0")[::TRAIN_STRIDE]
    sets = []
    for k, f in enumerate(files):
        sets.append(extract_descriptors(load_gray(f), features))
        progress(k + 1, len(files), "descriptors")
    vocab = train_vocabulary(sets, VocabularyConfig(n_words=VOCABULARY_WORDS), features.kind,
                             np.random.default_rng(seed))
    save_vocabulary(vocab, path)
    write_text_atomic(recipe_path, json.dumps(recipe, indent=2))
    return vocab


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


def _gps_figures(seq, result, town_dir: Path, name: str) -> dict:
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


# What a demo results folder written before output markers holds.
_DEMO_LEGACY = ("report.json", "map", "export")


def run_demo(
    data_dir: Path,
    out_dir: Path,
    town: TownConfig,
    config: RunConfig,
    progress: ProgressFactory,
    force: bool = False,
) -> dict:
    """Run the whole demo; returns the report (also written to out_dir/report.json).

    Raises:
        OutputError: `out_dir` holds files fabslam did not write (and not `force`).
    """
    # Refused before the town is rendered, not an hour later.
    check_output_dir(out_dir, "demo", _DEMO_LEGACY, force)
    t0 = time.perf_counter()
    town_dir = ensure_town(data_dir / "town", town, progress=progress("render town"))
    train_dir = ensure_town(data_dir / "train", training_town(town),
                            progress=progress("render training town"))
    t_data = time.perf_counter()
    vocab = demo_vocabulary(data_dir / "vocab.npz", train_dir, config.loops.features,
                            config.seed, progress("vocabulary"))
    t_vocab = time.perf_counter()
    truth_path = town_dir / "places" / "truth.npy"
    truth = np.load(truth_path) if truth_path.is_file() else None
    report: dict = {"town": str(town_dir), "training_town": str(train_dir),
                    "vocabulary_words": vocab.n_words, "sessions": [], "skipped": []}
    with atomic_directory(out_dir, kind="demo", legacy=_DEMO_LEGACY, force=force) as tmp:
        sessions = []
        camera = None
        for seq_dir in sorted((town_dir / "sequences").iterdir()):
            seq = open_sequence(seq_dir)
            camera = seq.camera
            result = process_sequence(seq, config, vocab, progress(f"session {seq_dir.name}"))
            write_run(tmp / "sessions" / seq_dir.name, seq, result)
            m = result.report["metrics"] or {}
            c = result.report["counts"]
            report["sessions"].append({
                "session": seq_dir.name, "name": seq.name, "frames": c["frames"],
                "keyframes": c["keyframes"],
                "segments": c["segments"], "lost_frames": len(c["lost_frames"]),
                "loops_accepted": c["loops_accepted"],
                "ate_vo_only_m": vo_only_ate(seq, result),
                "ate_with_loops_m": m.get("ate_rmse_m"),
                "kitti_t_err_pct": m.get("kitti_t_err_pct"),
                "realtime_factor": result.report["throughput"]["realtime_factor"],
            })
            report["sessions"][-1].update(_gps_figures(seq, result, town_dir, seq_dir.name))
            sessions.append(session_from_frontend(seq, result.vo, result.descriptors,
                                                  result.words))
        t_runs = time.perf_counter()
        place_trace: list = []
        if not isinstance(camera, StereoCamera):
            raise MapError(f"{town_dir}: no stereo sequences to build the demo map from")
        smap, _ = join_sessions(None, sessions, camera, vocab, config, place_trace)
        save_map(tmp / "map", smap)
        exported = export_map(smap, tmp / "export")
        t_map = time.perf_counter()
        report["map"] = {"components": exported["components"],
                         "closures": exported["closures"],
                         "metrics": exported["metrics"],
                         "closure_correctness": closure_correctness(smap)}
        if truth is not None:
            pr = place_recognition_pr(smap, place_trace, truth)
            (tmp / "plots").mkdir()
            plot_precision_recall(tmp / "plots" / "precision_recall.png", pr.pop("curves"),
                                  title="FAB-MAP on keyframes vs town place truth")
            report["place_recognition"] = pr
            report["map"]["inter_session_recall"] = closure_recall(smap, truth)
        else:
            report["skipped"].append("place recognition PR: no places/truth.npy in the town")
        report["timings_s"] = {"data": t_data - t0, "vocabulary": t_vocab - t_data,
                               "runs": t_runs - t_vocab, "map": t_map - t_runs,
                               "total": time.perf_counter() - t0}
        write_text_atomic(tmp / "report.json", dumps(report))
    return report


def summary_table(report: dict) -> str:
    """The terminal summary of a demo report."""
    lines = ["session  frames  kfs  seg  loops  ATE VO (m)  ATE loops (m)  ATE map (m)  "
             "vs GPS (m)  ATE +GPS (m)  x RT"]
    comps = report["map"]["metrics"]["components"]
    joint = {}
    for comp in comps:
        joint.update(comp.get("ate_joint_per_session_m", {}))
    for s in report["sessions"]:
        gps = s.get("gps") or {}
        lines.append(
            f"{s['session']:>7}  {s['frames']:>6}  {s['keyframes']:>3}  {s['segments']:>3}  "
            f"{s['loops_accepted']:>5}  {_f(s['ate_vo_only_m']):>10}  "
            f"{_f(s['ate_with_loops_m']):>13}  {_f(joint.get(s['name'])):>11}  "
            f"{_f(gps.get('vs_gps_rmse_m')):>10}  {_f(gps.get('fused_ate_m')):>12}  "
            f"{_f(s['realtime_factor'], 1):>4}"
        )
    m = report["map"]
    cc = m["closure_correctness"]
    lines.append(f"map: components {m['components']}, closures accepted "
                 f"{m['closures']['accepted']} ({m['closures']['inter_session_accepted']} "
                 f"across sessions), correct {cc['correct']}/{cc['accepted_checked']}")
    if "inter_session_recall" in m:
        r = m["inter_session_recall"]
        lines.append(f"inter-session closure recall: {r['closed']}/{r['positives']}"
                     f" = {_f(r['recall'], 3)}")
    if "place_recognition" in report:
        pr = report["place_recognition"]
        lines.append("FAB-MAP recall at 100% precision: " + ", ".join(
            f"{k} {_f(v['recall_at_100_precision'], 3)}" for k, v in pr.items()))
    for s in report["skipped"]:
        lines.append(f"skipped: {s}")
    lines.append(f"total {report['timings_s']['total']:.0f} s")
    return "\n".join(lines)


def _f(v: float | None, digits: int = 3) -> str:
    return "-" if v is None else f"{v:.{digits}f}"
