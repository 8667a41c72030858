"""Stereo VO accuracy and throughput on the shared KITTI clip; prints one JSON object.

    .venv/bin/python benchmarks/vo_kitti.py [SEQUENCE] [--vocab FILE]
        (default sequence: $FABSLAM_DATA/kitti/sequences/06; with --vocab, FAB-MAP and loop
        verification run too, so the throughput is that of the whole loop-closing run)

Accuracy: ATE RMSE after SE3 alignment and end drift (from the start pose, and after the
alignment), from the whole `fabslam run` (CLI in-process, reading to writing). Throughput:
frames per second beyond start-up (first frame), as a ratio to real time (KITTI: 10 Hz), all
measured in the same run. Also the evo-agreement check of `fabslam eval` on KITTI 00 (ORB-SLAM2).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from fabslam.cli.main import main  # noqa: E402


def _cli_json(argv: list[str]) -> dict:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = main(argv)
    if code != 0:
        raise SystemExit(f"fabslam {' '.join(argv)} exited {code}")
    return json.loads(out.getvalue())


def main_benchmark() -> dict:
    data = Path(os.environ.get("FABSLAM_DATA", REPO.parent / "shared" / "data"))
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("sequence", nargs="?", type=Path,
                    default=data / "kitti" / "sequences" / "06")
    ap.add_argument("--vocab", type=Path, default=None)
    args = ap.parse_args()
    seq = args.sequence
    extra = ["--vocab", str(args.vocab)] if args.vocab else ["--no-loops"]
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        _cli_json(["-q", "run", str(seq), "--out", f"{tmp}/run", *extra])
        wall = time.perf_counter() - t0
        report = json.loads(Path(f"{tmp}/run/report.json").read_text())
    m = report["metrics"] or {}
    thr = report["throughput"]
    result = {
        "sequence": str(seq),
        "loop_closing": args.vocab is not None,
        "frames": report["counts"]["frames"],
        "keyframes": report["counts"]["keyframes"],
        "segments": report["counts"]["segments"],
        "ate_rmse_m": m.get("ate_rmse_m"),
        "end_drift_from_start_pct": m.get("end_drift_from_start_pct"),
        "end_drift_aligned_pct": m.get("end_drift_pct"),
        "rpe_trans_rmse_m": m.get("rpe_trans_rmse_m"),
        "path_length_m": m.get("path_length_m"),
        "frames_per_s_after_first": thr["frames_per_s_after_first"],
        "realtime_factor": thr["realtime_factor"],
        "wall_s_whole_cli": wall,
        "vo_stage_s": report["timings_s"]["vo_stages"],
        "targets": {"ate_rmse_m": 0.10, "end_drift_pct": 0.6, "realtime_factor": 3.0},
    }
    est = data / "trajectories" / "KITTI_00_ORB.txt"
    ref = data / "kitti" / "poses_full" / "00.txt"
    if est.exists() and ref.exists():
        ev = _cli_json(["eval", str(est), str(ref), "--align", "se3"])
        result["eval_kitti00_orb_ate_rmse_m"] = ev["ate_rmse_m"]
        result["eval_kitti00_orb_evo_reference_m"] = 1.303
    return result


if __name__ == "__main__":
    print(json.dumps(main_benchmark(), indent=2))
