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
  of different size that hold the same overlap with it, against the growth of the map.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from fabslam.app.demo import (  # noqa: E402
    closure_correctness,
    closure_recall,
    demo_vocabulary,
    training_town,
)
from fabslam.app.multisession import (  # noqa: E402
    evaluate_map,
    join_sessions,
    merge_maps,
    session_from_sequence,
)
from fabslam.app.pipeline import RunConfig  # noqa: E402
from fabslam.core.jsonutil import dumps  # noqa: E402
from fabslam.core.progress import no_progress  # noqa: E402
from sequences import open_sequence  # noqa: E402
from sequences.synthetic.generate import TownConfig, ensure_town  # noqa: E402


def summarise(smap, truth: np.ndarray, processed_alone: dict[str, float]) -> dict:
    """Components, joint ATE per session against the session's ATE alone (two readings:
    the same map poses with their own alignment, and the session processed on its own),
    and the closures' correctness and recall."""
    metrics = evaluate_map(smap)
    alone = {s["name"]: s["ate_alone_m"] for s in metrics["sessions"]}
    comps = []
    for c in metrics["components"]:
        per = c.get("ate_joint_per_session_m", {})
        comps.append({
            "sessions": c["sessions"],
            "ate_joint_m": c.get("ate_joint_m"),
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


def main() -> dict:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--data", type=Path, default=REPO / "runs" / "demo")
    args = ap.parse_args()
    config = RunConfig()
    town = TownConfig()
    town_dir = ensure_town(args.data / "town", town)
    train_dir = ensure_town(args.data / "train", training_town(town))
    vocab = demo_vocabulary(args.data / "vocab.npz", train_dir, config.loops.features,
                            config.seed, no_progress)
    truth = np.load(town_dir / "places" / "truth.npy")
    seqs = [open_sequence(p) for p in sorted((town_dir / "sequences").iterdir())]
    t0 = time.perf_counter()
    sessions = [session_from_sequence(s, vocab, config, no_progress) for s in seqs]
    t_front = time.perf_counter() - t0
    cam = seqs[0].camera

    ab, rep_ab = join_sessions(None, sessions, cam, vocab, config)
    ba, _ = join_sessions(None, sessions[::-1], cam, vocab, config)
    m0, _ = join_sessions(None, sessions[:1], cam, vocab, config)
    m1, _ = join_sessions(None, sessions[1:2], cam, vocab, config)
    merged, _ = merge_maps(m0, m1, config)
    processed_alone = {}
    for single in (m0, m1):
        rec = evaluate_map(single)["sessions"][0]
        processed_alone[rec["name"]] = rec["ate_alone_m"]
    # Growth: add session 1 to a map of session 0 alone, and to a map of session 0 plus a
    # drive of the training town (same camera, no overlap with session 1): the same closures
    # to find, in a larger map.
    other = session_from_sequence(open_sequence(train_dir / "sequences" / "00"), vocab,
                                  config, no_progress)
    m0_other, _ = join_sessions(None, [sessions[0], other], cam, vocab, config)
    _, rep_small = join_sessions(m0, sessions[1:2], cam, vocab, config)
    _, rep_large = join_sessions(m0_other, sessions[1:2], cam, vocab, config)
    small, large = rep_small["additions"][-1], rep_large["additions"][-1]

    def cost(a: dict) -> float:
        return a["timings_s"]["place_recognition"] + a["timings_s"]["optimisation"]

    res = {
        "town": str(town_dir),
        "sessions": [s.name for s in sessions],
        "keyframes": [len(s.vo.keyframes) for s in sessions],
        "frontend_s_both_sessions": t_front,
        "order_0_then_1": summarise(ab, truth, processed_alone),
        "order_1_then_0": summarise(ba, truth, processed_alone),
        "merge_of_single_session_maps": summarise(merged, truth, processed_alone),
        "add_session_cost": {
            "closures_found": [rep_small["new_verified"], rep_large["new_verified"]],
            "map_keyframes": [small["keyframes_in_map"] - len(sessions[1].vo.keyframes),
                              large["keyframes_in_map"] - len(sessions[1].vo.keyframes)],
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
    return res


if __name__ == "__main__":
    print(dumps(main()))
