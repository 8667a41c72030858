"""`fabslam export`: a map's contents as the files users read and plot.

    sessions/NN_<name>.kitti.txt   per-frame cam0 poses of session NN in its component's frame
    sessions/NN_<name>.tum         the same with timestamps
    graph.g2o                      the pose graph of all sessions (accepted loops only)
    loops.csv                      every candidate within and across sessions, with verdicts
    report.json                    sessions, components, closures, metrics vs ground truth
    plots/map.png                  all sessions in one top view, one colour each, closures drawn
    cloud.ply, mesh.ply, objects.json, plots/cloud.png
                                   (with a dense result) see fabslam.app.dense

Written atomically: the folder is built aside and renamed when complete.
"""

from __future__ import annotations

from pathlib import Path

from backend.evaluation.plots import plot_trajectories_top
from backend.graph.g2o import write_g2o
from backend.maps.loops import loops_csv
from backend.maps.sessions import SessionMap, camera_record
from fabslam.app.dense import DenseResult, write_dense
from fabslam.app.multisession import evaluate_map
from fabslam.app.pipeline import loop_segments
from fabslam.core.atomic import atomic_directory, write_text_atomic
from fabslam.core.jsonutil import dumps
from fabslam.core.poses_io import Trajectory, write_kitti_poses, write_tum


def map_report(smap: SessionMap) -> dict:
    """JSON-able summary of a map: sessions, components, closures and metrics."""
    loops = smap.loops
    inter = [c for c in loops if c.query[0] != c.match[0]]
    return {
        "camera": camera_record(smap.camera),
        "sessions": [
            {"session": i, "name": s.name, "source": s.source, "frames": len(s.timestamps),
             "keyframes": len(s.vo.keyframes), "segments": s.vo.n_segments,
             "lost_frames": list(s.vo.lost_frames)}
            for i, s in enumerate(smap.sessions)
        ],
        "components": smap.components(),
        "closures": {
            "candidates": len(loops),
            "verified": sum(c.verified for c in loops),
            "accepted": sum(c.accepted for c in loops),
            "inter_session_candidates": len(inter),
            "inter_session_verified": sum(c.verified for c in inter),
            "inter_session_accepted": sum(c.accepted for c in inter),
        },
        "metrics": evaluate_map(smap),
    }


def export_map(smap: SessionMap, out_dir: str | Path, dense: DenseResult | None = None) -> dict:
    """Write the export folder; returns the report it wrote.

    Args:
        dense: dense maps of `smap`'s current poses (`fabslam.app.dense.dense_map`), written
            beside the trajectories and reported under "dense".
    """
    out_dir = Path(out_dir)
    report = map_report(smap)
    if dense is not None:
        report["dense"] = dense.report
    with atomic_directory(out_dir) as tmp:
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
        n_comp = len(report["components"])
        plot_trajectories_top(
            tmp / "plots" / "map.png", trajectories, loops=segments,
            title=f"{len(smap.sessions)} sessions, {n_comp} component(s), "
            f"{report['closures']['accepted']} closures", plane="xz",
        )
        if dense is not None:
            write_dense(tmp, dense)
        write_text_atomic(tmp / "report.json", dumps(report))
    return report

