"""Pose-graph optimisation: batch Levenberg-Marquardt with the start chosen and robust options.

* `optimize(graph, config)`: the start is chosen automatically by default (`choose_start`:
  the lowest cost of the file poses, odometry chaining and the chordal relaxation, gtsam lago
  for 2-D and InitializePose3 for 3-D; costs computed in numpy; a relaxation that fails falls
  back with a note; an optimum that fails the chi2 test of the whole graph is retried from a
  Cauchy-kernel run from the odometry), or forced with `init`. Then LM. Wrong loop closures
  are handled by a robust kernel on the loops (Huber, Cauchy), by GNC with truncated least
  squares (odometry and gauge as known inliers), or by the PCM pre-filter (`backend.graph.pcm`)
  followed by the residual rounds of `_global_check` and LM on the surviving closures. Every
  threshold of the residual rounds is a chi2 quantile of the loops' own information at a
  family-wise level (`loop_threshold`), so no number depends on one graph's noise scale. The
  result names the rejected edge ids and why each was rejected.
* The incremental alternative, iSAM2 fed keyframe by keyframe, is `backend.graph.isam`.

Speed (issue 13, within 1.1x of bare gtsam): `fabslam optimize` without a robust stage hands
`optimize` gtsam.readG2o's factor graph and file poses (`factors`), built in C++; a forced
start is costed by LM's own initial error, and nothing is matched when no edge was rejected.
The automatic start costs the chordal candidate by the LM optimizer built on it (handed on
when it is used: every shared graph), the odometry candidate over the edges its chaining
does not compose (or by the file start's cost when the file's poses are the odometry), and
its optimizers share one COLAMD ordering (`colamd`). It watches LM's first iteration: a
cost still over `STUCK_FACTOR` times the chi2 threshold then goes to the Cauchy restart at
once (MIT: the 8 further iterations to the local minimum 385.1 are not run); when the
restart fails the test too, the first run is finished and the lower cost wins, as it would
without the shortcut.

The package, by job: `records` (OptimizeConfig, OptimizeResult, the divergence error), `start`
(the candidate starts and the automatic choice), `lm` (gtsam's LM parameters with the progress
hook, costs without the gauge, the divergence check, the Cauchy restart), `consistency` (chi2
tests of the whole graph and of one loop), `robust` (GNC and the residual rounds after PCM);
`optimize` here ties them together. Every name is importable from `backend.graph.optimize`.

Costs are gtsam's ``graph.error`` (= 0.5 chi2) of the edges that were optimised, with the gauge
prior excluded (it is zero at the fixed pose and not part of the problem); for Huber/Cauchy it
is the robust cost that LM minimises. An optimisation whose final cost is not finite or above
its initial cost raises `OptimizationDivergedError` instead of returning the worse estimate.
"""

from __future__ import annotations

import logging
import time
from dataclasses import replace

import gtsam
import numpy as np

from backend.graph.gtsam_convert import (
    T_ENU_W_KEY,
    FileFactors,
    build_factor_graph,
    extract_poses,
    kernel,
    matrix,
)
from backend.graph.optimize.consistency import (
    STUCK_FACTOR,
    inconsistent,
    loop_chi2,
    loop_threshold,
)
from backend.graph.optimize.lm import (
    _check_divergence,
    _escape,
    _first_iteration,
    _lm_params,
    _problem_error,
    colamd,
)
from backend.graph.optimize.records import (
    CAUCHY_K,
    INIT_CHOICES,
    ROBUST_CHOICES,
    InitKind,
    OptimizationDivergedError,
    OptimizeConfig,
    OptimizeResult,
    RobustKind,
)
from backend.graph.optimize.robust import _global_check, _gnc
from backend.graph.optimize.start import Start, choose_start, initial_values
from backend.graph.posegraph import PoseGraph, odometry_poses
from fabslam.core.errors import GraphError
from fabslam.core.progress import Progress

__all__ = [
    "CAUCHY_K",
    "INIT_CHOICES",
    "ROBUST_CHOICES",
    "InitKind",
    "OptimizationDivergedError",
    "OptimizeConfig",
    "OptimizeResult",
    "RobustKind",
    "Start",
    "_check_divergence",
    "choose_start",
    "initial_values",
    "loop_chi2",
    "loop_threshold",
    "odometry_poses",
    "optimize",
]

logger = logging.getLogger(__name__)


def optimize(
    graph: PoseGraph,
    config: OptimizeConfig | None = None,
    *,
    progress: Progress | None = None,
    factors: FileFactors | None = None,
) -> OptimizeResult:
    """Optimise a pose graph in batch.

    Args:
        graph: the pose graph (its `T_w_x` is the "file" initial guess).
        config: settings; defaults to LM from the automatically chosen start, no robust
            handling.
        progress: called as progress(iteration, max_iters, "error ...") after every LM
            iteration of the final optimisation (`fabslam.core.progress`).
        factors: `graph`'s factor graph and poses as gtsam read them from its g2o file
            (`backend.graph.gtsam_convert.read_factors`): used instead of building them from
            Python when nothing is robust (`config.robust` "none"); the result is the same.

    Returns:
        The optimised graph, the costs, the start used and the cost of every candidate start.

    Raises:
        OptimizationDivergedError: final cost non-finite or above the initial cost.
        GraphError: the linear solver failed.
    """
    config = config or OptimizeConfig()
    t0 = time.perf_counter()
    keep = np.ones(graph.n_edges, dtype=bool)
    reasons: dict[int, str] = {}
    robust_values = None
    if config.robust == "pcm":
        from backend.graph.pcm import pcm_filter

        keep, reasons, robust_values = _global_check(graph, pcm_filter(graph, config.pcm), config)
    work = graph.select_edges(keep)
    k = config.kernel_k
    if config.robust == "cauchy" and k is None:
        k = CAUCHY_K
    robust = kernel(config.robust, k) if config.robust in ("huber", "cauchy") else None
    file_values = None
    if factors is not None and config.robust == "none" and work is graph:
        fg, index, file_values = factors.fg, factors.index, factors.values
    else:
        fg, index = build_factor_graph(work, robust=robust)
    extra: dict[str, gtsam.Values] = (
        {"pcm": robust_values} if robust_values is not None and config.init == "auto" else {}
    )
    gnc = config.robust == "gnc" or (config.robust == "pcm" and config.gnc_after_pcm)
    # A forced start on a Gaussian graph is costed by LM's own initial error (the same 0.5
    # chi2 without the gauge), not evaluated once more before it.
    lazy_cost = config.init != "auto" and index.plain and not gnc
    # The automatic start watches LM's first iteration: a cost still far above the chi2 test's
    # threshold then (`STUCK_FACTOR`) means a local minimum that fails the test, and the
    # Cauchy restart is tried before the rest of the run is paid for (MIT: 9 iterations).
    watch = config.init == "auto" and not gnc
    # With the automatic start up to three optimizers are built on graphs of fg's structure
    # (the chordal candidate, costed by LM's own initial error, and the restart's two): one
    # elimination ordering for all, the one each would compute (`colamd`).
    ordering = colamd(fg) if watch else None
    params = _lm_params(config, progress, ordering)
    lm = (lambda v: gtsam.LevenbergMarquardtOptimizer(fg, v, params)) if watch else None
    start = choose_start(work, config.init, fg, index, extra, file_values,
                         forced_cost=not lazy_cost, lm=lm)
    values = start.values
    if gnc:
        values, gnc_rejected = _gnc(work, fg, index, values, config)
        for i in gnc_rejected.tolist():
            reasons[int(i)] = "GNC (truncated least squares) weight below 0.5"
        keep_work = ~np.isin(work.edge_id, gnc_rejected)
        work = work.select_edges(keep_work)
        fg, index = build_factor_graph(work)
        params = _lm_params(config, progress)
    escaped = None
    try:
        opt = (start.optimizer if start.optimizer is not None
               else gtsam.LevenbergMarquardtOptimizer(fg, values, params))
        # The optimiser has evaluated the graph error at the start and at the end already.
        e0 = _problem_error(fg, index, values, opt.error())
        done = _first_iteration(opt, params) if watch else False
        if watch and not done:
            e_first = _problem_error(fg, index, opt.values(), opt.error())
            if inconsistent(work, e_first, index.roots, STUCK_FACTOR):
                escaped = _escape(work, fg, index, config, progress, ordering,
                                  start.T_w_x_odometry)
                if escaped is not None and not inconsistent(work, escaped[1], index.roots):
                    _check_divergence(e0, e_first, "Levenberg-Marquardt")
                    note = _restart_note(
                        f"LM from the {start.used} start was at cost {e_first:.6g} after one "
                        f"iteration, over {STUCK_FACTOR:g}x the threshold of the chi2 test of "
                        f"the whole graph", escaped[1])
                    return _result(graph, work, index.keys, config, start, escaped, e0,
                                   reasons, t0, restart_note=note)
        result = opt.values() if done else opt.optimize()
        e1 = _problem_error(fg, index, result, opt.error())
    except RuntimeError as exc:
        raise GraphError(f"Levenberg-Marquardt failed: {exc}") from exc
    iterations = int(opt.iterations())
    if lazy_cost and not start.errors:
        start = replace(start, errors={start.used: e0})
    _check_divergence(e0, e1, "Levenberg-Marquardt")
    if watch and inconsistent(work, e1, index.roots):
        if escaped is None:
            escaped = _escape(work, fg, index, config, progress, ordering,
                              start.T_w_x_odometry)
        if escaped is not None and escaped[1] < e1 * (1.0 - 1e-6):
            note = _restart_note(
                f"the optimum from the {start.used} start (cost {e1:.6g}) failed the chi2 test "
                f"of the whole graph", escaped[1])
            return _result(graph, work, index.keys, config, start, escaped, e0, reasons, t0,
                           restart_note=note)
    return _result(graph, work, index.keys, config, start, (result, e1, iterations), e0,
                   reasons, t0)


def _restart_note(why: str, reached: float) -> str:
    """The report's note of a Cauchy restart (`_escape`): `why` it was taken (the first run
    stuck after one iteration, or its optimum failing the chi2 test), then what it reached;
    the one wording of both cases."""
    return (f"{why}; LM with a Cauchy kernel from the odometry, then without, reached "
            f"{reached:.6g}")


def _result(
    graph: PoseGraph,
    work: PoseGraph,
    keys: np.ndarray,
    config: OptimizeConfig,
    start: Start,
    run: tuple[gtsam.Values, float, int],
    e0: float,
    reasons: dict[int, str],
    t0: float,
    restart_note: str | None = None,
) -> OptimizeResult:
    """The `OptimizeResult` of the LM run `run` (estimate, cost, iterations) on `work` (the
    edges of `graph` kept; `keys`: the gtsam key of each vertex row) from `start`, or from
    the Cauchy restart when `restart_note` (why it was taken) is given; `e0`: the start's
    cost, `reasons`: why each edge left out was, `t0`: when `optimize` began."""
    result, e1, iterations = run
    if restart_note is not None:
        logger.warning("%s", restart_note)
        start = Start(start.values, f"{start.used}, then Cauchy restart", start.errors,
                      (*start.notes, restart_note))
    T_enu_w = None
    if work.gps is not None:
        T_enu_w = matrix(result.atPose3(T_ENU_W_KEY))
    if work is graph:  # nothing rejected
        rejected, out = graph.edge_id[:0], graph
    else:
        kept = np.isin(graph.edge_id, work.edge_id)
        rejected, out = graph.edge_id[~kept], graph.select_edges(kept)
    T_w_x = extract_poses(graph, result, keys)
    if not np.isfinite(T_w_x).all():
        raise OptimizationDivergedError("Levenberg-Marquardt returned non-finite poses")
    # gtsam's poses are rigid by construction: `with_poses`'s rotation check is skipped.
    out = out._derive(T_w_x=T_w_x)
    return OptimizeResult(
        graph=out,
        initial_error=e0,
        final_error=e1,
        iterations=iterations,
        converged=iterations < config.max_iters,
        rejected_edge_ids=tuple(int(i) for i in rejected),
        time_s=time.perf_counter() - t0,
        T_enu_w=T_enu_w,
        init_used=start.used,
        init_errors=start.errors,
        init_notes=start.notes,
        rejected_reasons={int(i): reasons.get(int(i), "rejected") for i in rejected},
    )
