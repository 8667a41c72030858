"""`fabslam batch --workers 2` beside sequential `fabslam run --map`; prints one JSON object.

    .venv/bin/python benchmarks/batch.py [--data runs/bench-batch] [--sessions 8]
        [--frames 120] [--workers 2]

On a synthetic town of 8 drives around one block (`fabslam synth --sessions 8 --blocks 3`,
480x144 px, so that every drive revisits the others' streets) and a vocabulary learned on
another town (seed 1000), in the same run:

- sequential: `run_into_map` (what `fabslam run SEQ --map M` does) for every drive, one after
  another, in one process;
- batch: `run_batch` (what `fabslam batch SEQ... --map M --workers 2` does): a LocalCluster
  of 2 single-threaded worker processes (start-up included), joins in the driver;

and reports the wall-time ratio batch / sequential (target <= 0.6 on the 2-core machine), the
CPU time of each (this process and its children), whether the two maps are the same
(`batch.map_differences`: same sessions, same accepted closures, keyframe poses equal to
1e-9), and the join time of every session against the map's size (keyframes and verified
closures before it) with the closures it brings: the cost of a join grows with the whole map
if PCM and the optimisation re-judge everything.

    .venv/bin/python benchmarks/batch.py --case chain [--data runs/bench-batch] [--sessions 8]
        [--frames 120] [--stride 40] [--seed 2] [--drive-frames 680]

The join's cost at equal overlap: 8 windows of 120 frames, 40 frames apart, of one drive
through a 7-block town (seed 2, 680 frames; links to its images, so the overlapping frames
are the same images), so that every window after the first revisits the same 80 frames of
the map (the last 80 of the window before) while the map grows by one window a join. Their
frontends run once, in this process; the joins (`join_session` under `update_map`, with the
`MapReadCache` a batch keeps) run twice, the first pass to warm the process, the second
reported: per join its wall and CPU time, the closures it brings (to the window before it
and to earlier ones), the map's size before it, and the 8th join over the 2nd (target 1.5).
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import time
from pathlib import Path

from _common import REPO


def _cpu_parts() -> tuple[float, float]:
    """CPU seconds of this process, and of its waited-for children (the local cluster)."""
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime, kids.ru_utime + kids.ru_stime


def _fork_server_stat() -> tuple[float, float, int]:
    """CPU seconds (all, system) and minor page faults of the multiprocessing fork server
    this process started, its reaped children included (the local cluster's workers are its
    children, reaped by it: counted here, not in our RUSAGE_CHILDREN); zeros if none runs
    (Linux /proc)."""
    from multiprocessing import forkserver

    pid = getattr(forkserver._forkserver, "_forkserver_pid", None)
    if pid is None:
        return 0.0, 0.0, 0
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0, 0.0, 0
    # minflt, cminflt, utime, stime, cutime, cstime (fields 10-17 of proc(5)), clock ticks
    tick = os.sysconf("SC_CLK_TCK")
    minflt, cminflt, utime, stime, cutime, cstime = (int(fields[i]) for i in (7, 8, 11, 12,
                                                                               13, 14))
    return ((utime + stime + cutime + cstime) / tick, (stime + cstime) / tick,
            minflt + cminflt)


def _sys_and_faults() -> tuple[float, int]:
    """System CPU seconds and minor page faults of this process and its waited-for children
    (page faults that map fresh memory are most of a frontend's system time)."""
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_stime + kids.ru_stime, own.ru_minflt + kids.ru_minflt


def _cpu_s() -> float:
    """CPU seconds of this process and of its waited-for children (the local cluster)."""
    return sum(_cpu_parts())


def main() -> dict:
    from backend.maps.sessions import load_map
    from fabslam.app.batch import map_differences, run_batch
    from fabslam.app.pipeline import RunConfig
    from fabslam.app.run import run_into_map
    from fabslam.app.vocab import train_vocabulary_from_images
    from sequences.synthetic.generate import TownConfig, ensure_town

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--case", choices=["block", "chain"])
    ap.add_argument("--data", type=Path, default=REPO / "runs" / "bench-batch")
    ap.add_argument("--sessions", type=int, default=8)
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--workers", type=int, default=2)
    # Seed 1: when this benchmark was written, seed 0's third join failed in gtsam (an
    # indeterminate system in the PCM residual check's marginals, with `run --map` as with
    # `batch`; it joins since main's chordal-start fix); kept so that runs compare.
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    size = {"width": 480, "height": 144, "write_depth": False}
    town = ensure_town(args.data / "town", TownConfig(seed=args.seed, n_sessions=args.sessions,
                                                      n_frames=args.frames, blocks=3, **size))
    train = ensure_town(args.data / "train", TownConfig(seed=1000, n_sessions=1, n_frames=60,
                                                        **size))
    vocab = args.data / "vocab.npz"
    if not vocab.is_file():
        train_vocabulary_from_images([train / "sequences" / "00" / "image_0"], vocab,
                                     words=1000)
    seqs = sorted(str(p) for p in (town / "sequences").iterdir())
    config = RunConfig()
    maps = {k: args.data / f"map-{k}" for k in ("sequential", "batch")}
    for m in maps.values():
        shutil.rmtree(m, ignore_errors=True)
    load_before = os.getloadavg()

    # Where a sequential join's time goes: PCM (backend.graph.pcm.pcm_filter, looked up at
    # each call by backend.graph.optimize) inside the whole robust optimisation.
    import backend.graph.pcm as pcm_module
    import fabslam.app.mapjoin as mapjoin

    spent = {"pcm_s": 0.0, "optimize_s": 0.0}

    def timed(fn, what):
        def wrapper(*a, **kw):
            t = time.perf_counter()
            try:
                return fn(*a, **kw)
            finally:
                spent[what] += time.perf_counter() - t
        return wrapper

    real_pcm, real_opt = pcm_module.pcm_filter, mapjoin.optimize
    pcm_module.pcm_filter = timed(real_pcm, "pcm_s")
    mapjoin.optimize = timed(real_opt, "optimize_s")

    t0, c0, (s0, m0) = time.perf_counter(), _cpu_s(), _sys_and_faults()
    joins = []
    for k, s in enumerate(seqs):
        spent.update(pcm_s=0.0, optimize_s=0.0)
        # `fabslam run SEQ --map M [--vocab V]`: the vocabulary only for the map's first run
        rep = run_into_map(s, maps["sequential"], config, vocabulary=vocab if k == 0 else None)
        u = rep.update
        joins.append({"session": u.added[0], "keyframes_in_map": u.keyframes_in_map,
                      "new_verified": u.new_verified,
                      "seconds_excluding_vo": u.timings_s["place_recognition"]
                      + u.timings_s["optimisation"],
                      "frontend_s": u.timings_s["frontend"], **spent})
    wall_seq, cpu_seq = time.perf_counter() - t0, _cpu_s() - c0
    s1, m1 = _sys_and_faults()
    sys_seq, faults_seq = s1 - s0, m1 - m0
    pcm_module.pcm_filter, mapjoin.optimize = real_pcm, real_opt

    t0, (d0, k0), (f0, fs0, fm0) = time.perf_counter(), _cpu_parts(), _fork_server_stat()
    s0, m0 = _sys_and_faults()
    report = run_batch(seqs, maps["batch"], config, vocabulary=vocab, workers=args.workers)
    (d1, k1), (f1, fs1, fm1) = _cpu_parts(), _fork_server_stat()
    s1, m1 = _sys_and_faults()
    wall_batch = time.perf_counter() - t0
    # the driver, its reaped children (spawned workers, where they are spawned) and the fork
    # server with the workers it forked and reaped
    cpu_batch = (d1 - d0) + (k1 - k0) + (f1 - f0)
    load_after = os.getloadavg()

    seq_map, batch_map = load_map(maps["sequential"]), load_map(maps["batch"])
    differences = map_differences(seq_map, batch_map, atol=1e-9)
    # Map size before each join: keyframes and verified closures (what PCM judges) of the
    # sessions already in it, from the final map's loops (a closure belongs to the later of
    # its two sessions' joins).
    per_join = []
    verified_before = 0
    for k, (j, b) in enumerate(zip(joins, report.sessions, strict=True)):
        per_join.append({**j, "keyframes_before": j["keyframes_in_map"]
                         - len(seq_map.sessions[k].vo.keyframes),
                         "verified_closures_before": verified_before,
                         "batch_join_s": b.join_s,
                         "batch_join_excluding_io_s": b.update.timings_s["total"],
                         "batch_worker": b.worker, "batch_frontend_s": b.frontend_s,
                         "batch_frontend_cpu_s": b.frontend_cpu_s})
        verified_before = sum(c.verified for c in seq_map.loops
                              if max(c.query[0], c.match[0]) <= k)
    j2, j8 = per_join[1], per_join[-1]
    return {
        "town": str(town), "seed": args.seed, "sessions": len(seqs),
        "frames_per_session": args.frames,
        "workers": args.workers, "cpu_count": os.cpu_count(),
        "load_average_before": list(load_before), "load_average_after": list(load_after),
        "sequential": {"wall_s": wall_seq, "cpu_s": cpu_seq, "system_cpu_s": sys_seq,
                       "minor_page_faults": faults_seq},
        "batch": {"wall_s": wall_batch, "cpu_s": cpu_batch, "driver_cpu_s": d1 - d0,
                  "children_cpu_s": k1 - k0, "fork_server_cpu_s": f1 - f0,
                  "system_cpu_s": (s1 - s0) + (fs1 - fs0),
                  "minor_page_faults": (m1 - m0) + (fm1 - fm0),
                  "workers_cpu_s_reported": report.workers_cpu_s,
                  "frontend_tasks_cpu_s": sum(b.frontend_cpu_s for b in report.sessions),
                  "report_s": report.seconds,
                  "failures": [f.as_dict() for f in report.failures]},
        "wall_ratio_batch_over_sequential": wall_batch / wall_seq,
        "cpu_ratio_batch_over_sequential": cpu_batch / cpu_seq,
        "same_map": not differences, "map_differences": differences,
        "accepted_closures": sum(c.accepted for c in seq_map.loops),
        "verified_closures": sum(c.verified for c in seq_map.loops),
        "components": seq_map.components(),
        "joins": per_join,
        "last_over_second_join": (j8["seconds_excluding_vo"] / j2["seconds_excluding_vo"]
                                  if j2["seconds_excluding_vo"] > 0 else None),
        "targets": {"wall_ratio": 0.6, "last_over_second_join_at_equal_overlap": 1.5},
    }


def _chain_sequences(drive: Path, out: Path, n: int, length: int, stride: int) -> list[Path]:
    """`n` KITTI-layout sequences of `length` frames of one drive, started `stride` frames
    apart (links to the drive's images): window k revisits the last `length - stride` frames
    of window k - 1 and nothing of the earlier ones (unless the drive itself comes back)."""
    seqs = []
    times = (drive / "times.txt").read_text().split()
    for k in range(n):
        seq = out / f"{k:02d}"
        seqs.append(seq)
        if (seq / "times.txt").is_file():
            continue
        tmp = out / f".{k:02d}.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        for cam in ("image_0", "image_1"):
            (tmp / cam).mkdir(parents=True)
            frames = sorted((drive / cam).glob("*.png"))[k * stride:k * stride + length]
            for i, f in enumerate(frames):
                os.symlink(f.resolve(), tmp / cam / f"{i:06d}.png")
        shutil.copy(drive / "calib.txt", tmp / "calib.txt")
        (tmp / "times.txt").write_text(
            "\n".join(times[k * stride:k * stride + length]) + "\n")
        os.replace(tmp, seq)
    return seqs


def chain() -> dict:
    """Join time against the map's size at equal overlap: every session of a chain brings
    about the same closures (to the session before it) while the map grows."""
    import numpy as np

    from appearance.vocabulary import load_vocabulary
    from backend.maps.sessions import MapReadCache, update_map
    from fabslam.app.multisession import join_session, session_from_sequence
    from fabslam.app.pipeline import RunConfig
    from fabslam.app.run import open_input
    from fabslam.app.vocab import train_vocabulary_from_images
    from fabslam.core.progress import no_progress
    from sequences.synthetic.generate import TownConfig, ensure_town

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--case", choices=["block", "chain"])
    ap.add_argument("--data", type=Path, default=REPO / "runs" / "bench-batch")
    ap.add_argument("--sessions", type=int, default=8)
    ap.add_argument("--frames", type=int, default=120)
    # Windows 40 frames apart: the first 80 frames of window k are in window k - 1 (the
    # first 40 also in k - 2), so every window after the first revisits the same 80 frames of
    # the map, whatever its size.
    ap.add_argument("--stride", type=int, default=40)
    ap.add_argument("--seed", type=int, default=2)
    # The drive the windows are cut from: seed 2's 680-frame drive through a 7-block town
    # first comes back to streets it drove before after frame ~400 (seen in a chain of
    # stride 80 whose sixth window, frames 400-520, closed 8 loops to windows before the
    # fifth, the seventh and eighth 27-28); the default windows end at frame 400.
    ap.add_argument("--drive-frames", type=int, default=680)
    args = ap.parse_args()
    size = {"width": 480, "height": 144, "write_depth": False}
    n_frames = args.stride * (args.sessions - 1) + args.frames
    if n_frames > args.drive_frames:
        ap.error(f"{args.sessions} windows of {args.frames} frames {args.stride} apart need "
                 f"{n_frames} frames; --drive-frames is {args.drive_frames}")
    town = ensure_town(args.data / f"chain-town-{args.seed}",
                       TownConfig(seed=args.seed, n_sessions=1, n_frames=args.drive_frames,
                                  blocks=7, **size))
    train = ensure_town(args.data / "train", TownConfig(seed=1000, n_sessions=1, n_frames=60,
                                                        **size))
    vocab_file = args.data / "vocab.npz"
    if not vocab_file.is_file():
        train_vocabulary_from_images([train / "sequences" / "00" / "image_0"], vocab_file,
                                     words=1000)
    vocab = load_vocabulary(vocab_file)
    seqs = _chain_sequences(town / "sequences" / "00",
                            args.data / f"chain-{args.seed}-{args.frames}-{args.stride}",
                            args.sessions, args.frames, args.stride)
    config = RunConfig()
    opened = [open_input(s) for s in seqs]
    sessions = [session_from_sequence(q, vocab, config, no_progress) for q in opened]
    camera = opened[0].camera

    def joins(map_dir: Path) -> list[dict]:
        shutil.rmtree(map_dir, ignore_errors=True)
        cache = MapReadCache()  # what `fabslam batch` keeps between its joins
        out = []
        for k, session in enumerate(sessions):
            t, c = time.perf_counter(), time.process_time()
            smap, u = update_map(map_dir, lambda m, s=session: join_session(m, s, camera, vocab,
                                                                             config),
                                 cache=cache)
            wall, cpu = time.perf_counter() - t, time.process_time() - c
            brought = [x for x in smap.loops if max(x.query[0], x.match[0]) == k]
            out.append({"session": k, "keyframes_before": u.keyframes_in_map
                        - len(session.vo.keyframes),
                        "closures_before": sum(x.verified for x in smap.loops) - u.new_verified,
                        "new_verified": u.new_verified,
                        "verified_to_previous": sum(x.verified and min(x.query[0], x.match[0])
                                                    == k - 1 for x in brought),
                        "verified_to_earlier": sum(x.verified and min(x.query[0], x.match[0])
                                                   < k - 1 for x in brought),
                        "join_wall_s": wall, "join_cpu_s": cpu,
                        "place_recognition_s": u.timings_s["place_recognition"],
                        "optimisation_s": u.timings_s["optimisation"]})
        return out

    load_before = os.getloadavg()
    # A first pass warms the process (PCM's and gtsam's first calls cost 0.4-1.2 s more);
    # the second is reported.
    joins(args.data / "map-chain-warm-up")
    rows = joins(args.data / "map-chain")
    load_after = os.getloadavg()
    j2, j8 = rows[1], rows[-1]
    per_closure = [r["join_cpu_s"] / r["new_verified"] for r in rows[1:] if r["new_verified"]]
    return {
        "case": "chain", "town": str(town), "seed": args.seed, "sessions": args.sessions,
        "frames_per_session": args.frames, "stride": args.stride,
        "load_average_before": list(load_before), "load_average_after": list(load_after),
        "joins": rows,
        "last_over_second_join_cpu": j8["join_cpu_s"] / j2["join_cpu_s"],
        "last_over_second_join_wall": j8["join_wall_s"] / j2["join_wall_s"],
        "last_over_second_closures": (j8["new_verified"] / j2["new_verified"]
                                      if j2["new_verified"] else None),
        "join_cpu_per_closure_s": {"min": float(np.min(per_closure)),
                                   "max": float(np.max(per_closure))} if per_closure else None,
        "targets": {"last_over_second_join_at_equal_overlap": 1.5},
    }


if __name__ == "__main__":  # the cluster's worker processes import this file: guard the work
    from fabslam.core.jsonutil import dumps

    case = argparse.ArgumentParser(add_help=False)
    case.add_argument("--case", choices=["block", "chain"], default="block")
    print(dumps(chain() if case.parse_known_args()[0].case == "chain" else main()))
