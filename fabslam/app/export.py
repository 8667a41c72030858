"""`fabslam export`: a map's contents as the files users read and plot.

    sessions/NN_<name>.kitti.txt   per-frame cam0 poses of session NN in its component's frame
    sessions/NN_<name>.tum         the same with timestamps
    graph.g2o                      the pose graph of all sessions (accepted loops only)
    loops.csv                      every candidate within and across sessions, with verdicts
    report.json                    sessions, components, closures, metrics vs ground truth
    plots/map.png                  all sessions in one top view, one colour each, closures drawn

Written atomically: the folder is built aside and renamed when complete.
"""

from __future__ import annotations

from pathlib import Path

from backend.evaluation.plots import plot_trajectories_top
from backend.graph.g2o import write_g2o
from backend.maps.loops import loops_csv
from backend.maps.sessions import SessionMap, camera_record, load_map
from fabslam.app.multisession import evaluate_map
from fabslam.app.pipeline import loop_segments
from fabslam.core.atomic import atomic_directory, check_output_dir, write_text_atomic
from fabslam.core.jsonutil import dumps
from fabslam.core.poses_io import Trajectory, write_kitti_poses, write_tum

# What an export folder written before output markers holds.
EXPORT_LEGACY = ("report.json", "graph.g2o")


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


def export_map(smap: SessionMap, out_dir: str | Path, force: bool = False) -> dict:
    """Write the export folder; returns the report it wrote.

    Raises:
        OutputError: `out_dir` holds files fabslam did not write (and not `force`).
    """
    out_dir = Path(out_dir)
    report = map_report(smap)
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
        n_comp = len(report["components"])
        plot_trajectories_top(
            tmp / "plots" / "map.png", trajectories, loops=segments,
            title=f"{len(smap.sessions)} sessions, {n_comp} component(s), "
            f"{report['closures']['accepted']} closures", plane="xz",
        )
        write_text_atomic(tmp / "report.json", dumps(report))
    return report


def export_map_folder(map_dir: str | Path, out_dir: str | Path, force: bool = False) -> dict:
    """What `fabslam export` does: a map folder's export written into `out_dir`.

    Args:
        map_dir: the map folder (read under no lock: one consistent version is read).
        out_dir: the export folder: absent, empty or a previous export (replaced atomically).
        force: replace `out_dir` even if it holds files fabslam did not write.

    Returns:
        out, components and metrics (the rest is in out_dir/report.json).

    Raises:
        MapError: `map_dir` is not a readable map; nothing is written.
        OutputError: `out_dir` holds files fabslam did not write (and not `force`).
    """
    # Refused before the map is read (and its metrics computed).
    check_output_dir(out_dir, "export", EXPORT_LEGACY, force)
    report = export_map(load_map(map_dir), out_dir, force=force)
    return {"out": str(out_dir), "components": report["components"],
            "metrics": report["metrics"]}
