"""Stereo VO accuracy and throughput on the shared KITTI clip; prints one JSON object.

    .venv/bin/python benchmarks/vo_kitti.py [SEQUENCE] [--vocab FILE] [--fast-frames N]
        (default sequence: $FABSLAM_DATA/kitti/sequences/06; with --vocab, the command is run
        a second time with FAB-MAP loop closing and verification on)

Side by side (`side_by_side`), on the KITTI clip and on the synthetic fast drive (issue 11:
`TownConfig(drive="fast")`, N frames at 2.5 m a frame, 300 by default, generated once into
the fabslam cache; --fast-frames 0 skips it), in one process on frames decoded beforehand:
the stereo VO as it is, the stereo VO with the tracking it had before issue 11 (plain LK
from the prediction only: `rematch=False`, `tracker.warp_min=None`), and the plain OpenCV
stereo VO a user would write (GFTT + pyramidal LK frame to frame, depth by LK in the right
image, solvePnPRansac, no keyframes or BA): ATE (SE3), end drift from the start, lost frames
and CPU seconds per frame, with the CPU ratio to the reference workload (below) timed in the
same run.

Accuracy: ATE RMSE after SE3 alignment, end drift (from the start pose, and after the
alignment) and RPE, from the whole `fabslam run`.

Throughput, as the real-time factor (sequence duration / time) of
  * the frontend (`frames_per_s_after_first` of the run's report: from the first frame to the
    last, image decoding in its prefetch thread included), and
  * the whole command (`python -m fabslam -q run ...` in a subprocess: start-up, imports,
    reading, VO, evaluation, writing, plots),
each beside a reference workload timed in the same run on the same frames: the stereo pairs
read and decoded by the same reader, and OpenCV's goodFeaturesToTrack (700 corners) and
pyramidal LK (11 x 11 window, 3 levels) from each left image to the next, the plain
sparse-tracking loop a user would write with OpenCV alone. The
machine is shared; a slower or busier machine shows up in both, so the ratio (ours / the
reference's real-time factor) is the figure that carries from machine to machine. The
reference is timed before and after the command and the mean used; the load average is
printed with every measurement.

CPU seconds beside the wall: the tracking thread's (report.json) against the reference's
without decoding, and the whole command's (all threads) against the reference's with it.

Profile: the per-stage wall/CPU seconds and calls of the run (`timings_s.vo_profile` of its
report), and a cProfile of one tracked frame and one keyframe (the first of each from frame
10 on, frames decoded beforehand): the functions with the most own time.

Start-up: `python -m fabslam --help` (best of 3) beside `python -c pass`.

Also the evo-agreement check of `fabslam eval` on KITTI 00 (ORB-SLAM2).
"""

from __future__ import annotations

import argparse
import contextlib
import cProfile
import io
import json
import os
import pstats
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _common import REPO, data_dir, kitti_sequence, load_1min

# The environment the command would see from the shell, taken before cv2 is imported here
# (importing cv2 sets LD_LIBRARY_PATH). The pre-issue-17 code, started from a trimmed
# environment with that variable added, once ran in 3.1 instead of 6.4 s of CPU with the ATE
# changed in the fourth digit; the cause was not found, so the command gets the shell's.
_SHELL_ENV = dict(os.environ)

import numpy as np  # noqa: E402

from fabslam.cli.main import main  # noqa: E402

# The reference workload's settings: OpenCV's usual sparse-tracking loop, sized like our
# frontend (700 features at most, the same LK window and pyramid; vo_frontend.features).
REF_CORNERS = 700
REF_LK_WINDOW = 11
REF_LK_LEVELS = 3
PROFILE_FROM_FRAME = 10
PROFILE_TOP = 12


def _cli_json(argv: list[str]) -> dict:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = main(argv)
    if code != 0:
        raise SystemExit(f"fabslam {' '.join(argv)} exited {code}")
    return json.loads(out.getvalue())


def _machine() -> dict:
    model = "unknown"
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    return {"cpu": model, "cores": os.cpu_count(), "python": sys.version.split()[0]}


def _reference(seq, duration_s: float) -> dict:
    """goodFeaturesToTrack + pyramidal LK from each left image to the next, the frames read
    and decoded by the same reader as the frontend's (stereo pairs), timed like it: from the
    first frame to the last (wall, CPU)."""
    import cv2

    load = load_1min()
    prev = seq[0].left
    decode_cpu = 0.0
    t0, c0 = time.perf_counter(), time.process_time()
    for i in range(1, len(seq)):
        c1 = time.process_time()
        cur = seq[i].left
        decode_cpu += time.process_time() - c1
        p = cv2.goodFeaturesToTrack(prev, REF_CORNERS, 0.01, 10)
        cv2.calcOpticalFlowPyrLK(prev, cur, p, None, winSize=(REF_LK_WINDOW, REF_LK_WINDOW),
                                 maxLevel=REF_LK_LEVELS)
        prev = cur
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"wall_s": wall, "cpu_s": cpu, "decode_cpu_s": decode_cpu,
            "tracking_cpu_s": cpu - decode_cpu, "frames_per_s": (len(seq) - 1) / wall,
            "realtime_factor": duration_s / wall, "load_1min": load}


def _command(argv: list[str]) -> dict:
    """Run `python -m fabslam ARGV` in a subprocess: wall and CPU seconds (user + system)."""
    env = dict(_SHELL_ENV, PYTHONPATH=os.pathsep.join(
        [str(REPO)] + [p for p in _SHELL_ENV.get("PYTHONPATH", "").split(os.pathsep) if p]))
    load = load_1min()
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "fabslam", *argv], env=env,
                          capture_output=True, text=True, check=False)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        raise SystemExit(f"fabslam {' '.join(argv)} exited {proc.returncode}: {proc.stderr}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return {"wall_s": wall, "cpu_s": cpu, "load_1min": load, "stdout": proc.stdout}


def _top(prof: cProfile.Profile) -> list[dict]:
    st = pstats.Stats(prof)
    rows = sorted(st.stats.items(), key=lambda kv: -kv[1][2])[:PROFILE_TOP]
    out = []
    for (file, line, fn), (_, ncalls, tottime, cumtime, _) in rows:
        where = f"{Path(file).name}:{line}({fn})" if file != "~" else fn
        out.append({"function": where, "calls": ncalls, "own_cpu_ms": round(1e3 * tottime, 3),
                    "cumulative_cpu_ms": round(1e3 * cumtime, 3)})
    return out


def _profile_frames(seq) -> dict:
    """cProfile of one tracked frame and one keyframe of the VO (frames decoded first)."""
    from vo_frontend.stereo import StereoVO
    from vo_frontend.threads import frontend_threads

    frames = [seq[i] for i in range(len(seq))]
    vo = StereoVO(seq.camera, describe=False)
    found: dict[str, dict] = {}
    with frontend_threads():
        for f in frames:
            before = vo.n_keyframes
            # CPU time, not wall: on a shared machine wall time charges other processes' turns
            # to whatever function was running.
            prof = cProfile.Profile(time.process_time)
            t0 = time.process_time()
            prof.enable()
            vo.process(f)
            prof.disable()
            cpu = time.process_time() - t0
            kind = "keyframe" if vo.n_keyframes > before else "frame"
            if f.index >= PROFILE_FROM_FRAME and kind not in found:
                found[kind] = {"frame_index": f.index, "cpu_ms_profiled": round(1e3 * cpu, 2),
                               "top_own_time": _top(prof)}
            if len(found) == 2:
                break
    return found


def _per_call_ms(profile: dict, stages: tuple[str, ...]) -> dict:
    out = {}
    for key in ("wall_s", "cpu_s"):
        out[key.replace("_s", "_ms")] = round(sum(
            1e3 * profile[s][key] / max(profile[s]["calls"], 1) for s in stages if s in profile
        ), 3)
    return out


def _run_and_measure(seq, seq_path: Path, extra: list[str], duration: float, tmp: str,
                     name: str) -> tuple[dict, dict]:
    ref_before = _reference(seq, duration)
    cmd = _command(["-q", "run", str(seq_path), "--out", f"{tmp}/{name}", *extra])
    ref_after = _reference(seq, duration)
    report = json.loads(Path(f"{tmp}/{name}/report.json").read_text())
    ref_rtf = 0.5 * (ref_before["realtime_factor"] + ref_after["realtime_factor"])
    thr = report["throughput"]
    frontend_rtf = thr["realtime_factor"]
    command_rtf = duration / cmd["wall_s"]
    # .get: the same script also measures older versions of the code (before issue 17),
    # whose reports have neither.
    prof = report["timings_s"].get("vo_profile", {})
    fe_cpu = thr.get("tracking_thread_cpu_s_after_first") or 0.0
    ref_cpu = 0.5 * (ref_before["cpu_s"] + ref_after["cpu_s"])
    # The frontend decodes in its prefetch thread: its tracking thread's CPU compares with
    # the reference's CPU without decoding.
    ref_track_cpu = 0.5 * (ref_before["tracking_cpu_s"] + ref_after["tracking_cpu_s"])
    out = {
        "reference_workload": {"before": ref_before, "after": ref_after,
                               "realtime_factor_mean": ref_rtf,
                               "realtime_factor_cpu_mean": duration / ref_cpu,
                               "realtime_factor_tracking_cpu_mean": duration / ref_track_cpu},
        "frontend": {
            "frames_per_s_after_first": thr["frames_per_s_after_first"],
            "realtime_factor": frontend_rtf,
            "ratio_to_reference": frontend_rtf / ref_rtf,
            "wall_s": report["timings_s"]["frontend"],
            "tracking_thread_cpu_s": fe_cpu or None,
            "realtime_factor_cpu": duration / fe_cpu if fe_cpu > 0 else None,
            "cpu_ratio_to_reference_tracking": ref_track_cpu / fe_cpu if fe_cpu > 0 else None,
        },
        "whole_command": {
            "argv": ["fabslam", "-q", "run", str(seq_path), "--out", "DIR", *extra],
            "wall_s": cmd["wall_s"], "cpu_s": cmd["cpu_s"], "load_1min": cmd["load_1min"],
            "realtime_factor": command_rtf, "ratio_to_reference": command_rtf / ref_rtf,
            "realtime_factor_cpu": duration / cmd["cpu_s"],
            "cpu_ratio_to_reference": ref_cpu / cmd["cpu_s"],
        },
        "stages": {
            "per_tracked_frame": _per_call_ms(prof, ("track", "pnp")),
            "per_keyframe": _per_call_ms(prof, ("stereo", "ba", "describe")),
            "vo_profile": prof,
            "timings_s": {k: v for k, v in report["timings_s"].items() if k != "vo_profile"},
        },
    }
    return out, report


FAST_SEED = 0


def _opencv_stereo_vo(frames: list, camera) -> tuple[np.ndarray, int]:
    """The plain stereo VO a user would write with OpenCV alone: GFTT corners in the previous
    left image, their depth by LK into its right image (same row, positive disparity), LK into
    the current left image, solvePnPRansac of those 3-D points, poses chained; a frame whose
    PnP fails keeps the previous motion. Returns (N, 4, 4) T_w_c and the failed frames."""
    import cv2

    from fabslam.core.geometry import inverse, make_pose

    K = camera.left.K
    T = [np.eye(4)]
    velocity = np.eye(4)
    failed = 0
    lk = {"winSize": (REF_LK_WINDOW, REF_LK_WINDOW), "maxLevel": REF_LK_LEVELS}
    for a, b in zip(frames[:-1], frames[1:], strict=True):
        p = cv2.goodFeaturesToTrack(a.left, REF_CORNERS, 0.01, 10)
        ok_pose = False
        if p is not None:
            pr, st_r, _ = cv2.calcOpticalFlowPyrLK(a.left, a.right, p, None, **lk)
            pb, st_b, _ = cv2.calcOpticalFlowPyrLK(a.left, b.left, p, None, **lk)
            uv, uvr, uvb = p.reshape(-1, 2), pr.reshape(-1, 2), pb.reshape(-1, 2)
            disp = uv[:, 0] - uvr[:, 0]
            ok = ((st_r.ravel() == 1) & (st_b.ravel() == 1) & (disp > 0.5)
                  & (np.abs(uv[:, 1] - uvr[:, 1]) < 1.0))
            if ok.sum() >= 6:
                z = camera.fb / disp[ok]
                P = camera.left.backproject(uv[ok], z)
                found, rvec, tvec, inl = cv2.solvePnPRansac(
                    P, uvb[ok].astype(np.float64), K, None, reprojectionError=2.0,
                    iterationsCount=100, confidence=0.999)
                if found and inl is not None and len(inl) >= 6:
                    R, _ = cv2.Rodrigues(rvec)
                    velocity = inverse(make_pose(R, tvec.ravel()))  # T_a_b
                    ok_pose = True
        failed += not ok_pose
        T.append(T[-1] @ velocity)
    return np.stack(T), failed


def _vo_rows(frames: list, camera, truth: np.ndarray, ref_cpu_per_frame: float) -> dict:
    """Stereo VO now, before issue 11's tracking, and the OpenCV baseline on the same frames."""
    from backend.evaluation.metrics import anchor_at_start, ate, end_drift_pct
    from fabslam.core.config import apply_dict
    from vo_frontend.stereo import StereoVO, StereoVOConfig
    from vo_frontend.threads import frontend_threads

    variants = {
        "stereo_vo": StereoVOConfig(),
        "stereo_vo_before_issue11_tracking": apply_dict(
            StereoVOConfig(), {"rematch": False, "tracker": {"warp_min": None}}),
    }
    rows: dict = {}

    def row(T: np.ndarray, cpu: float, lost: int, segments: int) -> dict:
        return {"ate_rmse_m": round(ate(truth, T).rmse, 4),
                "end_drift_from_start_pct": round(end_drift_pct(
                    truth[:, :3, 3], anchor_at_start(truth, T)[:, :3, 3]), 3),
                "lost_frames": lost, "segments": segments,
                "cpu_s_per_frame": round(cpu / len(frames), 5),
                "cpu_ratio_to_reference": round(cpu / len(frames) / ref_cpu_per_frame, 3),
                "load_1min": load_1min()}

    for name, cfg in variants.items():
        vo = StereoVO(camera, cfg, describe=False)
        c0 = time.process_time()
        with frontend_threads():
            for f in frames:
                vo.process(f)
        cpu = time.process_time() - c0
        r = vo.result()
        rows[name] = row(r.frame_poses(), cpu, len(r.lost_frames), r.n_segments)
    c0 = time.process_time()
    T, failed = _opencv_stereo_vo(frames, camera)
    rows["opencv_gftt_lk_pnp"] = row(T, time.process_time() - c0, failed, 1)
    return rows


def side_by_side(seq) -> dict:
    """`_vo_rows` on a sequence, frames decoded first, with the reference workload's CPU per
    frame (without decoding) timed before and after in the same run."""
    frames = [seq[i] for i in range(len(seq))]
    duration = float(seq.timestamps[-1] - seq.timestamps[0])
    ref = [_reference(seq, duration)]
    out = _vo_rows(frames, seq.camera, seq.ground_truth, 1.0)
    ref.append(_reference(seq, duration))
    ref_cpu = 0.5 * sum(r["tracking_cpu_s"] for r in ref) / (len(seq) - 1)
    for r in out.values():
        r["cpu_ratio_to_reference"] = round(r["cpu_s_per_frame"] / ref_cpu, 3)
    out["reference_workload_cpu_s_per_frame"] = round(ref_cpu, 5)
    new, old = out["stereo_vo"], out["stereo_vo_before_issue11_tracking"]
    out["cpu_now_over_before"] = round(new["cpu_s_per_frame"] / old["cpu_s_per_frame"], 3)
    return out


def fast_drive_sequence(frames: int, seed: int = FAST_SEED):
    """The synthetic fast drive (session 00), generated into the fabslam cache once."""
    from sequences import open_sequence
    from sequences.synthetic.generate import (
        TownConfig,
        config_key,
        default_cache_dir,
        ensure_town,
    )

    config = TownConfig(seed=seed, n_sessions=1, n_frames=frames, drive="fast")
    folder = ensure_town(default_cache_dir() / "towns" / config_key(config), config)
    return open_sequence(folder / "sequences" / "00")


def main_benchmark() -> dict:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("sequence", nargs="?", type=Path,
                    default=kitti_sequence())
    ap.add_argument("--vocab", type=Path, default=None,
                    help="also run with FAB-MAP loop closing, with this vocabulary")
    ap.add_argument("--fast-frames", type=int, default=300,
                    help="frames of the synthetic fast drive for the side-by-side rows "
                    "(0: skip it)")
    args = ap.parse_args()
    from sequences import open_sequence

    seq = open_sequence(args.sequence)
    duration = float(seq.timestamps[-1] - seq.timestamps[0])
    result: dict = {"sequence": str(args.sequence), "machine": _machine(),
                    "duration_s": duration}
    with tempfile.TemporaryDirectory() as tmp:
        vo_only, report = _run_and_measure(seq, args.sequence, ["--no-loops"], duration, tmp,
                                           "vo")
        m = report["metrics"] or {}
        result.update({
            "frames": report["counts"]["frames"],
            "keyframes": report["counts"]["keyframes"],
            "segments": report["counts"]["segments"],
            "ate_rmse_m": m.get("ate_rmse_m"),
            "end_drift_from_start_pct": m.get("end_drift_from_start_pct"),
            "end_drift_aligned_pct": m.get("end_drift_pct"),
            "rpe_trans_rmse_m": m.get("rpe_trans_rmse_m"),
            "path_length_m": m.get("path_length_m"),
            "vo_only": vo_only,
        })
        if args.vocab is not None:
            loops, report_l = _run_and_measure(seq, args.sequence,
                                               ["--vocab", str(args.vocab)], duration, tmp,
                                               "loops")
            loops["vocabulary"] = str(args.vocab)
            loops["loops_accepted"] = report_l["counts"]["loops_accepted"]
            loops["ate_rmse_m"] = (report_l["metrics"] or {}).get("ate_rmse_m")
            result["with_fabmap"] = loops
    result["side_by_side"] = {"kitti": side_by_side(seq)}
    if args.fast_frames > 0:
        fast = fast_drive_sequence(args.fast_frames)
        result["side_by_side"]["fast_drive"] = {
            "frames": args.fast_frames, "seed": FAST_SEED, "m_per_frame": 2.5,
            **side_by_side(fast)}
    result["profile_one_frame_and_keyframe"] = _profile_frames(seq)
    helps = [_command(["--help"]) for _ in range(3)]
    env_py = [_python_pass() for _ in range(3)]
    result["startup"] = {"fabslam_help_s": min(h["wall_s"] for h in helps),
                         "python_c_pass_s": min(env_py), "load_1min": load_1min()}
    result["targets"] = {"ate_rmse_m": 0.09, "end_drift_pct": 0.6,
                         "frontend_realtime_factor": 3.0, "with_fabmap_realtime_factor": 2.5,
                         "whole_command_wall_s": 4.0, "fabslam_help_s": 0.3}
    data = data_dir()
    est = data / "trajectories" / "KITTI_00_ORB.txt"
    ref = data / "kitti" / "poses_full" / "00.txt"
    if est.exists() and ref.exists():
        ev = _cli_json(["eval", str(est), str(ref), "--align", "se3"])
        result["eval_kitti00_orb_ate_rmse_m"] = ev["ate_rmse_m"]
        result["eval_kitti00_orb_evo_reference_m"] = 1.303
    return result


def _python_pass() -> float:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", "pass"], check=True)
    return time.perf_counter() - t0


if __name__ == "__main__":
    from fabslam.core.jsonutil import dumps

    print(dumps(main_benchmark()))
