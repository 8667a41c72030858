"""`fabslam optimize` as a library call: a g2o pose graph file optimised into another."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from backend.graph.g2o import load_g2o, write_g2o
from backend.graph.optimize import OptimizeConfig, optimize
from fabslam.core.atomic import check_output_file
from fabslam.core.config import to_dict
from fabslam.core.progress import Progress


def optimize_file(
    graph: str | Path, out: str | Path, config: OptimizeConfig | None = None,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """Read a g2o pose graph (SE2 or SE3:QUAT), optimise it with gtsam, write the result
    atomically (edges the robust stage rejected left out).

    Args:
        graph: the input .g2o file.
        out: the output .g2o file.
        config: optimisation settings (default `OptimizeConfig()`).
        progress: callback(iteration, max_iters, message) per LM iteration.

    Returns:
        The start used and every candidate start's cost, costs (chi2 and gtsam error =
        0.5 chi2), iterations, times (s), counts, the rejected edges (0-based file order)
        with the reason of each, and the resolved configuration under "config".

    Raises:
        GraphError: an unreadable graph, or a diverging optimisation (nothing is written).
        OutputError: `out` is a folder (refused before any work).
    """
    config = config or OptimizeConfig()
    check_output_file(out)
    t0 = time.perf_counter()
    g2o = load_g2o(graph)
    pose_graph = g2o.graph
    result = optimize(pose_graph, config, progress=progress)
    write_g2o(out, result.graph, g2o.edge_records)
    return {
        "graph": str(graph),
        "out": str(out),
        "robust": config.robust,
        "init": config.init,
        "init_used": result.init_used,
        "init_errors": result.init_errors,
        "init_notes": list(result.init_notes),
        "initial_chi2": result.initial_chi2,
        "final_chi2": result.final_chi2,
        "initial_gtsam_error": result.initial_error,
        "final_gtsam_error": result.final_error,
        "iterations": result.iterations,
        "converged": result.converged,
        "time_s": time.perf_counter() - t0,
        "optimize_time_s": result.time_s,
        "n_vertices": pose_graph.n_vertices,
        "n_edges": pose_graph.n_edges,
        "n_loops": int(pose_graph.kind_mask("loop").sum()),
        "rejected_edges": [
            {"id": i, "reason": result.rejected_reasons.get(i, "rejected")}
            for i in result.rejected_edge_ids
        ],
        "config": {"optimize": to_dict(config)},
    }
