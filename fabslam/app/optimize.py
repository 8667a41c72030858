"""`fabslam optimize` as a library call: a g2o pose graph file optimised into another."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from backend.graph.g2o import load_g2o, write_g2o
from backend.graph.gtsam_convert import read_factors
from backend.graph.optimize import OptimizeConfig, optimize
from fabslam.core.atomic import check_output_file
from fabslam.core.config import to_dict
from fabslam.core.progress import Progress


@dataclass(frozen=True)
class RejectedEdge:
    """An edge the robust stage left out: its 0-based index in the file's edge order and why."""

    id: int
    reason: str


@dataclass(frozen=True)
class OptimizeSummary:
    """What `optimize_file` did (the JSON `fabslam optimize` prints, `as_dict`).

    Attributes:
        graph, out: the input and output .g2o files.
        config: the resolved settings.
        init_used: the start the optimisation began from; init_errors: gtsam error (0.5 chi2) of
            every candidate start evaluated; init_notes: why candidates were
            skipped.
        initial_chi2, final_chi2: chi2 = 2 x gtsam error, before and after;
            initial_gtsam_error, final_gtsam_error: the same as gtsam reports it.
        iterations, converged: LM iterations (all rounds) and whether LM converged.
        time_s: the whole call (read, optimise, write) (s); optimize_time_s: the optimisation.
        n_vertices, n_edges, n_loops: graph counts (n_loops: loop-closure edges).
        rejected_edges: edges left out of the output.
    """

    graph: Path
    out: Path
    config: OptimizeConfig
    init_used: str
    init_errors: dict[str, float]
    init_notes: tuple[str, ...]
    initial_chi2: float
    final_chi2: float
    initial_gtsam_error: float
    final_gtsam_error: float
    iterations: int
    converged: bool
    time_s: float
    optimize_time_s: float
    n_vertices: int
    n_edges: int
    n_loops: int
    rejected_edges: tuple[RejectedEdge, ...]

    def as_dict(self) -> dict[str, Any]:
        """The printed JSON, the resolved configuration under "config"."""
        return {
            "graph": str(self.graph), "out": str(self.out), "robust": self.config.robust,
            "init": self.config.init, "init_used": self.init_used,
            "init_errors": dict(self.init_errors), "init_notes": list(self.init_notes),
            "initial_chi2": self.initial_chi2, "final_chi2": self.final_chi2,
            "initial_gtsam_error": self.initial_gtsam_error,
            "final_gtsam_error": self.final_gtsam_error, "iterations": self.iterations,
            "converged": self.converged, "time_s": self.time_s,
            "optimize_time_s": self.optimize_time_s, "n_vertices": self.n_vertices,
            "n_edges": self.n_edges, "n_loops": self.n_loops,
            "rejected_edges": [{"id": e.id, "reason": e.reason} for e in self.rejected_edges],
            "config": {"optimize": to_dict(self.config)},
        }


def optimize_file(
    graph: str | Path, out: str | Path, config: OptimizeConfig | None = None,
    progress: Progress | None = None,
) -> OptimizeSummary:
    """Read a g2o pose graph (SE2 or SE3:QUAT), optimise it with gtsam, write the result
    atomically (edges the robust stage rejected left out).

    Args:
        graph: the input .g2o file.
        out: the output .g2o file.
        config: optimisation settings (default `OptimizeConfig()`).
        progress: callback(iteration, max_iters, message) per LM iteration.

    Returns:
        The start used and every candidate start's cost, costs, iterations, times, counts and
        the rejected edges with the reason of each (`OptimizeSummary`).

    Raises:
        GraphError: an unreadable graph, or a diverging optimisation (nothing is written).
        OutputError: `out` is a folder (refused before any work).
    """
    config = config or OptimizeConfig()
    check_output_file(out)
    t0 = time.perf_counter()
    g2o = load_g2o(graph)
    pose_graph = g2o.graph
    # Without a robust stage the factors are exactly the file's: gtsam's reader builds them
    # in C++ (our reader has checked the file first, with its line-numbered messages).
    factors = read_factors(graph, pose_graph) if config.robust == "none" else None
    result = optimize(pose_graph, config, progress=progress, factors=factors)
    write_g2o(out, result.graph, g2o.edge_records)
    return OptimizeSummary(
        graph=Path(graph), out=Path(out), config=config, init_used=result.init_used,
        init_errors=dict(result.init_errors), init_notes=tuple(result.init_notes),
        initial_chi2=result.initial_chi2, final_chi2=result.final_chi2,
        initial_gtsam_error=result.initial_error, final_gtsam_error=result.final_error,
        iterations=result.iterations, converged=result.converged,
        time_s=time.perf_counter() - t0, optimize_time_s=result.time_s,
        n_vertices=pose_graph.n_vertices, n_edges=pose_graph.n_edges,
        n_loops=int(pose_graph.kind_mask("loop").sum()),
        rejected_edges=tuple(RejectedEdge(i, result.rejected_reasons.get(i, "rejected"))
                             for i in result.rejected_edge_ids),
    )
