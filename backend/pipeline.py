"""Wiring of the three packages for one sequence: VO -> pose graph -> outputs and report.

`process_sequence` is the computation (the sequence's lazy image loading is its only input
I/O); `write_run` lays the results out on disk atomically in the documented run folder:

    trajectory.kitti.txt   one 3x4 row per input frame (cam0, frame of cam0 at frame 0)
    trajectory.tum         t x y z qx qy qz qw per input frame
    graph.g2o              the pose graph (VERTEX_SE3:QUAT / EDGE_SE3:QUAT)
    loops.csv              loop candidates and what became of them
    report.json            settings, timings, counts, metrics against ground truth if found
    plots/trajectory.png   top view, ground truth dashed when found
"""

from __future__ import annotations

import csv
import dataclasses
import io
import logging
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from backend.evaluation import compare
from backend.g2o import write_g2o
from backend.graph import Edge, PoseGraph
from backend.plots import plot_errors_over_distance, plot_trajectories_top
from fabslam.atomic import atomic_directory, write_text_atomic
from fabslam.errors import ConfigError
from fabslam.jsonutil import dumps
from fabslam.poses_io import Trajectory, write_kitti_poses, write_tum
from fabslam.progress import Progress, no_progress
from vo_frontend.camera import StereoCamera
from vo_frontend.datasets import sequence_summary
from vo_frontend.datasets.base import Frame, Sequence
from vo_frontend.stereo import StereoVOConfig, VOResult, run_stereo_vo

logger = logging.getLogger(__name__)

# A gauge prior on the first keyframe of every tracking segment: tight, because it only fixes
# the segment's frame, it does not claim knowledge (1 mm, 1e-3 rad).
_GAUGE_INFORMATION = np.diag([1e6] * 3 + [1e6] * 3)


@dataclass(frozen=True)
class RunConfig:
    """Settings of `fabslam run`.

    Attributes:
        vo: stereo VO settings.
        prefetch: frames decoded ahead of the VO in a background thread (image decoding
            releases the GIL, so it overlaps with tracking on a second core).
    """

    vo: StereoVOConfig = field(default_factory=StereoVOConfig)
    prefetch: int = 3

    def __post_init__(self) -> None:
        if self.prefetch < 0:
            raise ConfigError(f"RunConfig.prefetch must be >= 0, found {self.prefetch}")


@dataclass(frozen=True)
class RunResult:
    """Everything a run produced, in memory.

    Attributes:
        vo: the frontend's keyframes and edges.
        graph: the pose graph over keyframes (session 0).
        T_w_frame: (N, 4, 4) per-frame cam0 poses (frame of cam0 at frame 0).
        report: JSON-able report (settings, timings, counts, metrics).
        evaluation: per-pose errors against ground truth (distance (N,), errors (N,)) or None.
    """

    vo: VOResult
    graph: PoseGraph
    T_w_frame: np.ndarray
    report: dict
    evaluation: tuple[np.ndarray, np.ndarray] | None = None


def prefetched(seq: Sequence, depth: int) -> Iterator[Frame]:
    """Iterate over a sequence's frames, decoding up to `depth` frames ahead in a thread."""
    if depth == 0:
        yield from seq
        return
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="fabslam-load") as pool:
        pending = [pool.submit(seq.__getitem__, i) for i in range(min(depth, len(seq)))]
        for i in range(len(seq)):
            frame = pending.pop(0).result()
            nxt = i + depth
            if nxt < len(seq):
                pending.append(pool.submit(seq.__getitem__, nxt))
            yield frame


def vo_pose_graph(vo: VOResult, session: int = 0) -> PoseGraph:
    """The pose graph of one session's VO: keyframe vertices, odometry edges, segment gauges.

    Args:
        vo: the VO result.
        session: session number (gtsam symbol character 'a' + session).

    Returns:
        A 3-D PoseGraph with vertex times; keys (session, keyframe id).
    """
    kfs = vo.keyframes
    graph = PoseGraph.empty(3).add_vertices(
        [(session, kf.id) for kf in kfs],
        np.stack([kf.T_w_c for kf in kfs]),
        t=np.array([kf.t for kf in kfs]),
    )
    edges = [
        Edge("odometry", (session, e.i), (session, e.j), e.T_i_j, e.information, n)
        for n, e in enumerate(vo.edges)
    ]
    first_of_segment = [
        kf for k, kf in enumerate(kfs) if k == 0 or kfs[k - 1].segment != kf.segment
    ]
    edges += [
        Edge("prior", (session, kf.id), (session, kf.id), kf.T_w_c, _GAUGE_INFORMATION,
             len(edges) + n)
        for n, kf in enumerate(first_of_segment)
    ]
    return graph.add_edges(edges)


def process_sequence(
    seq: Sequence, config: RunConfig | None = None, progress: Progress = no_progress
) -> RunResult:
    """Run VO (and the backend) over a sequence and evaluate against its ground truth.

    Args:
        seq: an opened sequence (see `vo_frontend.datasets.open_sequence`).
        config: run settings.
        progress: callback(done, total, message) over frames.

    Returns:
        The run's result.

    Raises:
        ConfigError: for monocular sequences (the monocular frontend is not available yet).
    """
    config = config or RunConfig()
    if not isinstance(seq.camera, StereoCamera):
        raise ConfigError(
            f"{seq.root}: monocular sequence; `fabslam run` needs rectified stereo for now "
            "(monocular VO is not implemented yet)"
        )
    t_start = time.perf_counter()
    first_frame_at: list[float] = []

    def on_frame(done: int, total: int, message: str = "") -> None:
        if done == 1:
            first_frame_at.append(time.perf_counter())
        progress(done, total, message)

    vo = run_stereo_vo(prefetched(seq, config.prefetch), seq.camera, config.vo, len(seq), on_frame)
    t_vo = time.perf_counter()
    graph = vo_pose_graph(vo)
    T_w_frame = vo.frame_poses()
    t_end = time.perf_counter()
    n = len(seq)
    steady = t_vo - first_frame_at[0] if first_frame_at else 0.0
    duration = float(seq.timestamps[-1] - seq.timestamps[0]) if n > 1 else 0.0
    report: dict = {
        "sequence": sequence_summary(seq),
        "settings": dataclasses.asdict(config),
        "counts": {
            "frames": n,
            "keyframes": len(vo.keyframes),
            "odometry_edges": len(vo.edges),
            "segments": vo.n_segments,
            "lost_frames": list(vo.lost_frames),
            "landmarks_per_keyframe_mean": float(
                np.mean([len(kf.keypoints) for kf in vo.keyframes])
            ),
        },
        "timings_s": {
            "total": t_end - t_start,
            "vo": t_vo - t_start,
            "vo_stages": vo.timings_s,
            "backend": t_end - t_vo,
        },
        "throughput": {
            "frames_per_s_after_first": (n - 1) / steady if steady > 0 else None,
            "realtime_factor": (duration * (n - 1) / max(n - 1, 1)) / steady
            if steady > 0 and duration > 0 else None,
        },
        "notes": list(seq.notes),
    }
    evaluation = None
    if seq.ground_truth is not None:
        ev = compare(
            Trajectory(seq.timestamps, T_w_frame), Trajectory(seq.timestamps, seq.ground_truth),
            "se3", by_index=True, est_name="estimate", ref_name="ground truth",
        )
        report["metrics"] = ev.metrics
        evaluation = (ev.distance_m, ev.ate_errors_m)
    else:
        report["metrics"] = None
    return RunResult(vo, graph, T_w_frame, report, evaluation)


def _loops_csv(rows: list[dict]) -> str:
    buf = io.StringIO()
    fields = ["query", "match", "probability", "inliers", "accepted", "reason"]
    writer = csv.DictWriter(buf, fieldnames=fields, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return buf.getvalue()


def write_run(out_dir: str | Path, seq: Sequence, result: RunResult) -> Path:
    """Write a run's files into `out_dir` atomically (built aside, renamed when complete).

    Returns:
        The output folder.
    """
    out_dir = Path(out_dir)
    with atomic_directory(out_dir) as tmp:
        write_kitti_poses(tmp / "trajectory.kitti.txt", result.T_w_frame)
        write_tum(tmp / "trajectory.tum", Trajectory(seq.timestamps, result.T_w_frame))
        write_g2o(tmp / "graph.g2o", result.graph)
        write_text_atomic(tmp / "loops.csv", _loops_csv([]))
        plots = tmp / "plots"
        plots.mkdir()
        reference = None
        if seq.ground_truth is not None:
            reference = ("ground truth", seq.ground_truth[:, :3, 3])
        plot_trajectories_top(
            plots / "trajectory.png", [("fabslam", result.T_w_frame[:, :3, 3])],
            title=f"{seq.name}: top view", plane="xz", reference=reference,
        )
        if result.evaluation is not None:
            dist, err = result.evaluation
            plot_errors_over_distance(
                plots / "errors.png", dist, err, title=f"{seq.name}: ATE (SE3-aligned)"
            )
        report = dict(result.report)
        report["outputs"] = sorted(
            str(p.relative_to(tmp)) for p in tmp.rglob("*") if p.is_file()
        ) + ["report.json"]
        write_text_atomic(tmp / "report.json", dumps(report))
    return out_dir

