"""Wiring of the three packages for one sequence: VO -> place recognition -> verified loops ->
robust pose graph -> outputs and report.

`process_sequence` is the computation (the sequence's lazy image loading is its only input
I/O); `write_run` lays the results out on disk atomically in the documented run folder:

    trajectory.kitti.txt   one 3x4 row per input frame (cam0, frame of cam0 at frame 0)
    trajectory.tum         t x y z qx qy qz qw per input frame
    graph.g2o              the optimised pose graph (VERTEX_SE3:QUAT / EDGE_SE3:QUAT; a
                           monocular run with loops or GPS: its Sim(3) graph, g2o_sim3)
    loops.csv              every FAB-MAP candidate, its verification and the optimiser's verdict
    report.json            settings, timings, counts, metrics against ground truth if found
    plots/trajectory.png   top view, ground truth dashed when found, accepted loops drawn
    plots/errors.png       ATE along the path (when ground truth is found)

The per-frame trajectory is exact, not interpolated: every frame keeps its pose relative to
its reference keyframe, so optimised keyframe poses carry the frames with them.

The steps live in `fabslam.app.frontend` (the VO pass), `fabslam.app.loopclosing` (the
keyframe pose graph, FAB-MAP queries and verification) and `fabslam.app.runconfig` (the
settings); their public names are importable from here too, as before the split.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

# GPS fusion and the plots (matplotlib) are imported where they are used, so that a run
# without them does not pay for them (issue 17: scipy.stats alone, pulled in by the GPS
# fusion, cost ~0.5 s CPU of a 51-frame run; matplotlib ~0.3 s, before the trajectory is
# even computed).
from appearance.fabmap import fabmap_from_vocabulary
from backend.evaluation.metrics import apply_alignment, compare
from backend.graph.g2o import write_g2o
from backend.graph.g2o_sim3 import write_sim3_g2o
from backend.graph.optimize import optimize
from backend.graph.posegraph import Edge, PoseGraph
from backend.graph.sim3graph import (
    SimEdge,
    SimPoseGraph,
    optimize_sim3,
    sim_frame_poses,
)
from backend.maps.loops import LoopCandidate, loops_csv
from fabslam.app.frontend import Frontend, prefetched, run_frontend
from fabslam.app.loopclosing import (
    GAUGE_INFORMATION,
    WEAK_GAUGE_INFORMATION,
    detect_loops,
    judge_loops,
    keyframe_words,
    regauge,
    vo_pose_graph,
    with_covariance_floor,
)
from fabslam.app.runconfig import (
    CAMERA_MODES,
    MONO_GRAPHS,
    CameraMode,
    LoopConfig,
    MonoGraphKind,
    RunConfig,
    Verifier,
    is_monocular,
)
from fabslam.core.atomic import atomic_directory, write_text_atomic
from fabslam.core.camera import PinholeCamera, StereoCamera
from fabslam.core.config import to_dict
from fabslam.core.errors import ConfigError
from fabslam.core.jsonutil import dumps
from fabslam.core.poses_io import Trajectory, write_kitti_poses, write_tum
from fabslam.core.progress import Progress, no_progress
from fabslam.core.sim3 import sim_rigid
from sequences import sequence_summary
from sequences.base import Sequence as ImageSequence
from vo_frontend.stereo import VOResult
from vo_frontend.verify import verify, verify_sim3

if TYPE_CHECKING:
    from appearance.vocabulary import Vocabulary
    from backend.gps.readers import GpsFixes

if TYPE_CHECKING:
    from fabslam.app.dense import DenseResult


@dataclass(frozen=True)
class RunResult:
    """Everything a run produced, in memory.

    Attributes:
        vo: the frontend's keyframes and edges.
        graph: the optimised pose graph over keyframes (session 0), rejected loops removed.
        T_w_frame: (N, 4, 4) per-frame cam0 poses (frame of cam0 at frame 0).
        loops: every loop candidate.
        report: JSON-able report (settings, config, timings, counts, metrics).
        evaluation: per-pose (distance (N,), ATE (N,)) against ground truth, or None.
        descriptors: per keyframe appearance descriptors (empty when loops were not closed).
        words: per keyframe observed word ids of those descriptors (empty likewise).
        sim_graph: a monocular run's optimised Sim(3) graph (keyframe scales, Sim(3) loops),
            or None; `graph` is then its rigid view (`SimPoseGraph.rigid_graph`).
        loop_edges: the loop edges of every verified candidate, before the optimiser's
            verdict (`graph` keeps only the accepted ones); empty without loop closing.
        place_trace: FAB-MAP's best candidate of every keyframe, (query key, candidate key
            or None, its posterior), as `detect_loops` traces it; empty likewise.
    """

    vo: VOResult
    graph: PoseGraph
    T_w_frame: np.ndarray
    loops: tuple[LoopCandidate, ...]
    report: dict
    evaluation: tuple[np.ndarray, np.ndarray] | None = None
    descriptors: tuple[np.ndarray, ...] = ()
    words: tuple[np.ndarray, ...] = ()
    sim_graph: SimPoseGraph | None = None
    loop_edges: tuple[Edge, ...] = ()
    place_trace: tuple[tuple[tuple[int, int], tuple[int, int] | None, float], ...] = ()


def process_sequence(
    seq: ImageSequence,
    config: RunConfig | None = None,
    vocabulary: Vocabulary | None = None,
    progress: Progress = no_progress,
    gps: GpsFixes | None = None,
) -> RunResult:
    """VO, loop closing (when a vocabulary is given) and robust optimisation of a sequence,
    evaluated against its ground truth when there is one.

    Args:
        seq: an opened stereo sequence (see `sequences.open_sequence`).
        config: run settings.
        vocabulary: the visual vocabulary for FAB-MAP; loop closing is skipped without one.
        progress: callback(done, total, message) over frames.
        gps: GPS fixes to fuse (their frame and clock offset are estimated), or None.

    Returns:
        The run's result. Its keyframes carry place features (for verification and maps)
        only when loops were closed: computing them costs more than tracking (issue 17).
    """
    config = config or RunConfig()
    mono = is_monocular(seq, config)
    notes = list(seq.notes)
    mono_gps = mono and gps is not None
    if mono_gps and config.mono_graph != "sim3":
        # GPS factors tie positions in metres to the map; a monocular map's unit drifts, so
        # only the Sim(3) graph (a scale per keyframe) can take them.
        raise ConfigError(f"{seq.root}: GPS fusion of a monocular run needs the Sim(3) graph "
                          f"(mono_graph: sim3), found mono_graph: {config.mono_graph}")
    skip_loops = None
    if not config.loops.enabled:
        skip_loops = "disabled"
    elif vocabulary is None:
        skip_loops = "no vocabulary"
    close_loops = skip_loops is None
    if mono_gps:
        notes.append("monocular with GPS: the metric scale is fixed by the GPS fixes (GPS "
                     "factors in the Sim(3) graph); metrics use an SE(3) alignment, "
                     "metrics_sim3 a Sim(3) one")
    elif mono:
        notes.append("monocular: the scale is unknown; poses are in VO units (the first two "
                     "keyframes are 1 unit apart) and metrics use a Sim(3) alignment")
    t_start = time.perf_counter()
    # The refinement matches the keyframes' place features (their tracked corners with
    # descriptors and stereo points).
    front = run_frontend(seq, config, close_loops, progress,
                         place_features=close_loops or config.refine.enabled)
    vo = front.vo
    t_vo = time.perf_counter()
    graph = vo_pose_graph(vo)
    candidates: list[LoopCandidate] = []
    words: list[np.ndarray] = []
    sim_loops: list[SimEdge] = []
    loop_edges: list[Edge] = []
    trace: list[tuple[tuple[int, int], tuple[int, int] | None, float]] = []
    if close_loops:
        assert vocabulary is not None  # close_loops implies a vocabulary
        rng = np.random.default_rng(config.seed)
        fabmap = fabmap_from_vocabulary(vocabulary, config.loops.fabmap, rng)
        words = keyframe_words(vocabulary, front.descriptors)
        kf_by_key = {(0, kf.id): kf for kf in vo.keyframes}
        camera: StereoCamera | PinholeCamera = seq.intrinsics if mono else seq.camera
        candidates, loop_edges = detect_loops(
            fabmap, [], kf_by_key, [((0, kf.id), w) for kf, w in zip(vo.keyframes, words,
                                                                    strict=True)],
            camera, config.loops, graph.next_edge_id(), rng, trace,
            verifier=verify_sim3 if mono else verify, sim_edges=sim_loops,
        )
        graph = graph.add_edges(loop_edges)
    else:
        notes.append(f"loop closing skipped: {skip_loops}")
    t_loops = time.perf_counter()
    rejected: tuple[int, ...] = ()
    rejected_reason = "rejected by PCM"
    gps_report = None
    sim_graph = None
    if mono and (close_loops or mono_gps) and config.mono_graph == "sim3":
        # Sim(3): each keyframe carries its scale, odometry states that consecutive
        # keyframes share it (to the VO's per-edge scale uncertainty).
        sim_graph = SimPoseGraph.from_pose_graph(graph, config.mono.scale_sigma_rel)
        sim_graph = sim_graph.add_edges(sim_loops)
        if gps is not None:
            from backend.gps.fusion import GpsFusionConfig
            from backend.gps.monofusion import fuse_gps_sim3

            mfused = fuse_gps_sim3(sim_graph, gps, GpsFusionConfig(), config.sim3)
            sim_graph, rejected = mfused.graph, mfused.rejected_edge_ids
            rejected_reason = "rejected by the Sim(3) residual check"
            scales = sim_graph.scales
            gps_report = {
                "source": gps.source, "fixes_used": mfused.n_fixes,
                "fixes_downweighted": mfused.n_downweighted, "gps_rmse_m": mfused.gps_rmse_m,
                "clock_shift_s": mfused.clock_shift_s, "offset_s": mfused.offset_s,
                "T_enu_w": mfused.T_enu_w,
                # metres per VO unit: the similarity alignment's, and the keyframes' after
                # the fusion (their spread is the scale drift the fixes corrected)
                "scale_alignment": mfused.initial_alignment.scale,
                "keyframe_scale": {"min": float(scales.min()),
                                   "median": float(np.median(scales)),
                                   "max": float(scales.max())},
            }
        elif sim_loops:
            sopt = optimize_sim3(sim_graph, config.sim3)
            sim_graph, rejected = sopt.graph, sopt.rejected_edge_ids
            rejected_reason = "rejected by the Sim(3) residual check"
        graph = sim_graph.rigid_graph()
        notes.append("monocular Sim(3) pose graph: "
                     + ("GPS factors fix the scale and correct its drift" if mono_gps else
                        "loop closures correct the scale drift"))
    elif mono and sim_loops:
        # The SE(3) baseline: each closure's rigid part (translation in the match's unit).
        graph = graph.add_edges([Edge("loop", e.a, e.b, sim_rigid(e.S_a_b), e.information[:6, :6],
                                      e.id) for e in sim_loops])
        notes.append("monocular closures used as SE(3) loops (mono_graph: se3): their scale "
                     "is ignored")
    if sim_graph is not None:
        pass  # optimised above
    elif gps is not None:
        from backend.gps.fusion import GpsFusionConfig, fuse_gps

        fused = fuse_gps(graph, gps, GpsFusionConfig(robust=config.backend.robust, init="file"))
        graph, rejected = fused.graph, fused.rejected_edge_ids
        gps_report = {
            "source": gps.source, "fixes_used": fused.n_fixes,
            "fixes_downweighted": fused.n_downweighted, "gps_rmse_m": fused.gps_rmse_m,
            "clock_shift_s": fused.clock_shift_s, "offset_s": fused.offset_s,
            "T_enu_w": fused.T_enu_w,
        }
    elif graph.kind_mask("loop").any():
        opt = optimize(graph, config.backend)
        graph, rejected = opt.graph, opt.rejected_edge_ids
    loops = judge_loops(candidates, rejected, rejected_reason)
    t_end = time.perf_counter()
    if sim_graph is not None:
        T_w_frame = sim_frame_poses(sim_graph.S_w_x, vo.frame_keyframe, vo.T_kf_frame)
    else:
        T_w_frame = vo.frame_poses(graph.T_w_x)
    n = len(seq)
    duration = float(seq.timestamps[-1] - seq.timestamps[0]) if n > 1 else 0.0
    steady = front.seconds_after_first_frame
    report: dict = {
        "sequence": sequence_summary(seq),
        "vo": "mono" if mono else "stereo",
        "scale": ("metric (fixed by GPS)" if mono_gps else
                  "unknown (monocular, VO units)" if mono else "metric (stereo baseline)"),
        "graph": "sim3" if sim_graph is not None else "se3",
        "settings": dataclasses.asdict(config),
        # The same settings as a configuration file's section: `fabslam run --config` with
        # this block (JSON is YAML) repeats the run.
        "config": {"run": to_dict(config)},
        "counts": {
            "frames": n,
            "keyframes": len(vo.keyframes),
            "odometry_edges": len(vo.edges),
            "segments": vo.n_segments,
            "lost_frames": list(vo.lost_frames),
            "loop_candidates": len(loops),
            "loops_verified": sum(c.verified for c in loops),
            "loops_accepted": sum(c.accepted for c in loops),
            "loops_rejected_by_optimiser": len(rejected),
        },
        "timings_s": {
            "total": t_end - t_start,
            "frontend": t_vo - t_start,
            "vo_stages": vo.timings_s,
            "vo_profile": vo.profile,
            "place_recognition_and_verification": t_loops - t_vo,
            "optimisation": t_end - t_loops,
        },
        "throughput": {
            "frames_per_s_after_first": (n - 1) / steady if steady > 0 else None,
            "realtime_factor": duration / steady if steady > 0 and duration > 0 else None,
            # The tracking thread's CPU seconds over the same frames: what the wall figures
            # would be with a core to itself, and unlike them independent of the machine's
            # load (the machine this is measured on is shared).
            "tracking_thread_cpu_s_after_first": front.cpu_seconds_after_first_frame,
        },
        "notes": notes,
        "gps": gps_report,
    }
    # With GPS a monocular run is metric: evaluated as a stereo run (SE(3)), and up to scale
    # (Sim(3)) beside it, which separates the scale's error from the shape's.
    report["metrics"], evaluation = evaluate_frames(seq, T_w_frame, mono and not mono_gps)
    if mono_gps:
        report["metrics_sim3"], _ = evaluate_frames(seq, T_w_frame, True)
    return RunResult(vo, graph, T_w_frame, loops, report, evaluation, front.descriptors,
                     tuple(words), sim_graph, tuple(loop_edges), tuple(trace))


def evaluate_frames(
    seq: ImageSequence, T_w_frame: np.ndarray, mono: bool
) -> tuple[dict | None, tuple[np.ndarray, np.ndarray] | None]:
    """A run's per-frame poses against the sequence's ground truth, if it has one.

    Args:
        seq: the sequence.
        T_w_frame: (N, 4, 4) per-frame cam0 poses.
        mono: align with Sim(3) (monocular, VO units) instead of SE(3).

    Returns:
        The metrics (`compare(...).metrics`) and (distance (N,) m, ATE (N,) m), or
        (None, None) without ground truth.
    """
    if seq.ground_truth is None:
        return None, None
    ev = compare(
        Trajectory(seq.timestamps, T_w_frame), Trajectory(seq.timestamps, seq.ground_truth),
        "sim3" if mono else "se3", by_index=True, est_name="estimate", ref_name="ground truth",
    )
    return ev.metrics, (ev.distance_m, ev.ate_errors_m)


def loop_segments(
    loops: Sequence[LoopCandidate], graph: PoseGraph, accepted: bool = True
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Positions of both ends of every accepted loop (or, with `accepted=False`, of every
    loop verified but rejected by the optimiser), from the graph's poses."""
    return [
        (graph.T_w_x[graph.row(c.match), :3, 3], graph.T_w_x[graph.row(c.query), :3, 3])
        for c in loops if c.verified and c.accepted == accepted
    ]


def write_run(
    out_dir: str | Path, seq: ImageSequence, result: RunResult, force: bool = False,
    dense: DenseResult | None = None,
    vo_pass: RunResult | None = None,
) -> Path:
    """Write a run's files into `out_dir` atomically (built aside, renamed when complete).

    Args:
        out_dir: the run folder: absent, empty, or a previous run folder.
        seq: the sequence that was run.
        result: what `process_sequence` returned.
        force: replace whatever `out_dir` holds.
        dense: dense maps of the run (`fabslam.app.dense.dense_run`), written beside the
            trajectory (cloud.ply, ...) and reported under "dense".
        vo_pass: the run before its refinement (`fabslam.app.refine`), whose trajectories
            and graph go into `out_dir/vo/` (the same files); `result` is then the refined run.

    Returns:
        The output folder.

    Raises:
        OutputError: `out_dir` holds files fabslam did not write (and not `force`).
    """
    from backend.evaluation.plots import plot_errors_over_distance, plot_trajectories_top

    out_dir = Path(out_dir)
    with atomic_directory(out_dir, kind="run", legacy=("report.json", "trajectory.kitti.txt"),
                          force=force) as tmp:
        write_kitti_poses(tmp / "trajectory.kitti.txt", result.T_w_frame)
        write_tum(tmp / "trajectory.tum", Trajectory(seq.timestamps, result.T_w_frame))
        if result.sim_graph is not None:
            write_sim3_g2o(tmp / "graph.g2o", result.sim_graph)
        else:
            write_g2o(tmp / "graph.g2o", result.graph)
        write_text_atomic(tmp / "loops.csv", loops_csv(result.loops))
        if vo_pass is not None:
            (tmp / "vo").mkdir()
            write_kitti_poses(tmp / "vo" / "trajectory.kitti.txt", vo_pass.T_w_frame)
            write_tum(tmp / "vo" / "trajectory.tum", Trajectory(seq.timestamps, vo_pass.T_w_frame))
            write_g2o(tmp / "vo" / "graph.g2o", vo_pass.graph)
        plots = tmp / "plots"
        plots.mkdir()
        reference = None
        T_plot, label = result.T_w_frame, "fabslam"
        metrics = result.report.get("metrics")
        if seq.ground_truth is not None:
            reference = ("ground truth", seq.ground_truth[:, :3, 3])
            if result.report.get("vo") == "mono" and result.report.get("gps") is None \
                    and metrics:
                # A monocular estimate is in VO units: drawn beside the ground truth only
                # after its Sim(3) alignment.
                T_plot = apply_alignment(np.asarray(metrics["T_ref_est"]), metrics["scale"],
                                         T_plot)
                label = "fabslam (mono, Sim3-aligned)"
        plot_trajectories_top(
            plots / "trajectory.png", [(label, T_plot[:, :3, 3])],
            loops=loop_segments(result.loops, result.graph),
            rejected=loop_segments(result.loops, result.graph, accepted=False),
            title=f"{seq.name}: top view", plane="xz", reference=reference,
        )
        if result.evaluation is not None:
            dist, err = result.evaluation
            aligned = ("Sim3" if result.report.get("vo") == "mono"
                       and result.report.get("gps") is None else "SE3")
            plot_errors_over_distance(
                plots / "errors.png", dist, err, title=f"{seq.name}: ATE ({aligned}-aligned)"
            )
        report = dict(result.report)
        if dense is not None:
            from fabslam.app.dense import write_dense

            write_dense(tmp, dense)
            report["dense"] = dense.report
        report["outputs"] = sorted(
            str(p.relative_to(tmp)) for p in tmp.rglob("*") if p.is_file()
        ) + ["report.json"]
        write_text_atomic(tmp / "report.json", dumps(report))
    return out_dir


__all__ = [
    "CAMERA_MODES",
    "CameraMode",
    "Frontend",
    "GAUGE_INFORMATION",
    "LoopConfig",
    "MONO_GRAPHS",
    "MonoGraphKind",
    "RunConfig",
    "RunResult",
    "Verifier",
    "WEAK_GAUGE_INFORMATION",
    "detect_loops",
    "evaluate_frames",
    "is_monocular",
    "judge_loops",
    "keyframe_words",
    "loop_segments",
    "prefetched",
    "process_sequence",
    "regauge",
    "run_frontend",
    "vo_pose_graph",
    "with_covariance_floor",
    "write_run",
]
