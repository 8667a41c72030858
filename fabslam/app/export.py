"""`fabslam export`: a map's contents as the files users read and plot.

    sessions/NN_<name>.kitti.txt   per-frame cam0 poses of session NN in its component's frame
    sessions/NN_<name>.tum         the same with timestamps
    graph.g2o                      the pose graph of all sessions (accepted loops only)
    loops.csv                      every candidate within and across sessions, with verdicts
    report.json                    sessions, components, closures, metrics vs ground truth
                                   and, for sessions with GPS, vs their fixes ("gps")
    plots/map.png                  all sessions in one top view, one colour each, start and end
                                   marked, closures drawn (accepted green, rejected red),
                                   ground truth dashed where the sessions have it
    cloud.ply, mesh.ply, objects.json, plots/cloud.png
                                   (with a dense result) see fabslam.app.dense

Written atomically: the folder is built aside and renamed when complete.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from backend.evaluation.metrics import align, apply_alignment
from backend.graph.g2o import write_g2o
from backend.maps.loops import loops_csv
from backend.maps.sessions import SessionMap, load_map
from fabslam.app.dense import DenseConfig, DenseResult, dense_map, write_dense
from fabslam.app.mapreport import MapReport, map_report
from fabslam.app.pipeline import loop_segments
from fabslam.core.atomic import atomic_directory, check_output_dir, write_text_atomic
from fabslam.core.jsonutil import dumps
from fabslam.core.poses_io import Trajectory, write_kitti_poses, write_tum
from fabslam.core.progress import Progress, no_progress

# What an export folder written before output markers holds.
EXPORT_LEGACY = ("report.json", "graph.g2o")


@dataclass(frozen=True)
class ExportSummary:
    """What `export_map_folder` wrote (the JSON `fabslam export` prints, `as_dict`).

    Attributes:
        out: the export folder.
        report: the map's report, as written to out/report.json (`MapReport`).
    """

    out: Path
    report: MapReport

    def as_dict(self) -> dict[str, Any]:
        """out, components and metrics; with GPS the sessions joined by it and each GPS
        session's accuracy; with dense maps their report (the rest is in report.json)."""
        out: dict[str, Any] = {"out": str(self.out), "components": self.report.components,
                               "metrics": self.report.metrics.as_dict()}
        if self.report.gps is not None:
            gps = self.report.gps.as_dict()
            out["gps"] = {k: gps[k] for k in ("joined_by_gps", "sessions")}
        if self.report.dense is not None:
            out["dense"] = self.report.dense
        return out


def ground_truth_in_map_frame(smap: SessionMap) -> list[tuple[str, np.ndarray]]:
    """Each session's ground-truth positions (N, 3) in its component's frame, for plots.

    A component whose sessions all have world ground truth gets one SE3 alignment for all of
    them (as its joint ATE does), so the plot shows how the sessions sit relative to each
    other; otherwise each session with its own ground truth is aligned to its own poses.
    Sessions without ground truth are left out.
    """
    out = []
    for comp in smap.components():
        sessions = [smap.sessions[s] for s in comp]
        if all(s.world_ground_truth is not None for s in sessions):
            est = np.concatenate([smap.frame_poses(s) for s in comp])
            ref = np.concatenate([s.world_ground_truth for s in sessions])
            T_est_ref, _ = align(ref, est, "se3")
            for sess in sessions:
                assert sess.world_ground_truth is not None  # checked for all above
                out.append((sess.name, apply_alignment(T_est_ref, 1.0,
                                                       sess.world_ground_truth)[:, :3, 3]))
            continue
        for s, sess in zip(comp, sessions, strict=True):
            if sess.ground_truth is not None:
                T_est_ref, _ = align(sess.ground_truth, smap.frame_poses(s), "se3")
                out.append((sess.name,
                            apply_alignment(T_est_ref, 1.0, sess.ground_truth)[:, :3, 3]))
    return out


def write_export(smap: SessionMap, out_dir: str | Path, force: bool = False,
                 dense: DenseResult | None = None) -> MapReport:
    """Write the export folder; returns the report it wrote (out_dir/report.json).

    Args:
        smap: the map.
        out_dir: the export folder: absent, empty or a previous export (replaced atomically).
        force: replace `out_dir` even if it holds files fabslam did not write.
        dense: dense maps of `smap`'s current poses (`fabslam.app.dense.dense_map`), written
            beside the trajectories and reported under "dense".

    Raises:
        OutputError: `out_dir` holds files fabslam did not write (and not `force`).
    """
    # matplotlib (~0.4 s of CPU to import) only when a plot is drawn: the demo's main process
    # imports this module before its sessions start, and draws its first plot much later
    from backend.evaluation.plots import plot_trajectories_top

    out_dir = Path(out_dir)
    report = map_report(smap)
    if dense is not None:
        report = replace(report, dense=dense.report)
    with atomic_directory(out_dir, kind="export", legacy=EXPORT_LEGACY, force=force) as tmp:
        (tmp / "sessions").mkdir()
        trajectories = []
        for i, s in enumerate(smap.sessions):
            T = smap.frame_poses(i)
            stem = f"{i:02d}_{s.name}"
            write_kitti_poses(tmp / "sessions" / f"{stem}.kitti.txt", T)
            write_tum(tmp / "sessions" / f"{stem}.tum", Trajectory(s.timestamps, T))
            trajectories.append((f"{i}: {s.name}", T[:, :3, 3]))
        # The graph minus the loops the optimiser rejected.
        rejected = [c.edge_id for c in smap.loops if c.verified and not c.accepted]
        write_g2o(tmp / "graph.g2o", smap.graph.without_edges(rejected))
        write_text_atomic(tmp / "loops.csv", loops_csv(smap.loops))
        (tmp / "plots").mkdir()
        segments = loop_segments(smap.loops, smap.graph)
        plot_trajectories_top(
            tmp / "plots" / "map.png", trajectories, loops=segments,
            rejected=loop_segments(smap.loops, smap.graph, accepted=False),
            references=[("ground truth (SE3-aligned)", p)
                        for _, p in ground_truth_in_map_frame(smap)],
            title=f"{len(smap.sessions)} sessions, {len(report.components)} component(s), "
            f"{report.closures.accepted} closures", plane="xz",
        )
        if dense is not None:
            write_dense(tmp, dense)
        write_text_atomic(tmp / "report.json", dumps(report.as_dict()))
    return report


def export_map_folder(
    map_dir: str | Path, out_dir: str | Path, force: bool = False,
    dense: DenseConfig | None = None, scores: str | Path | None = None,
    progress: Progress = no_progress,
) -> ExportSummary:
    """What `fabslam export` does: a map folder's export written into `out_dir`.

    Args:
        map_dir: the map folder (read under no lock: one consistent version is read).
        out_dir: the export folder: absent, empty or a previous export (replaced atomically).
        force: replace `out_dir` even if it holds files fabslam did not write.
        dense: dense maps to build along the map's current poses (`dense_map`), or None.
        scores: with `dense`, the per-session score folders (one subfolder per session).
        progress: callback over the fused keyframes.

    Returns:
        The folder and the map's report (`ExportSummary`; `.as_dict()`: out, components,
        metrics, GPS and dense figures, the JSON `fabslam export` prints).

    Raises:
        MapError: `map_dir` is not a readable map; nothing is written.
        OutputError: `out_dir` holds files fabslam did not write (and not `force`).
    """
    # Refused before the map is read (and its metrics computed).
    check_output_dir(out_dir, "export", EXPORT_LEGACY, force)
    smap = load_map(map_dir)
    result = None if dense is None else dense_map(smap, dense, scores, progress=progress)
    return ExportSummary(Path(out_dir), write_export(smap, out_dir, force=force, dense=result))
