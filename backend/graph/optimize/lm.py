"""Levenberg-Marquardt runs: gtsam's parameters with the progress hook, the cost without the
gauge priors, the divergence check, and the Cauchy restart from the odometry (`_escape`)."""

from __future__ import annotations

import math
from typing import Any, SupportsFloat, SupportsIndex, SupportsInt

import gtsam
import numpy as np

from backend.graph.gtsam_convert import FactorIndex, build_factor_graph, build_values, kernel
from backend.graph.optimize.records import CAUCHY_K, OptimizationDivergedError, OptimizeConfig
from backend.graph.posegraph import PoseGraph, odometry_poses
from fabslam.core.progress import Progress

# Relative slack on "final cost above initial cost": LM never accepts a step that raises the
# cost, so anything above rounding noise means the result is not an improvement.
DIVERGENCE_RTOL = 1e-9


def _lm_params(
    config: OptimizeConfig,
    progress: Progress | None = None,
    ordering: gtsam.Ordering | None = None,
) -> gtsam.LevenbergMarquardtParams:
    """gtsam's LM parameters of `config`, with `progress` called after every iteration.

    `ordering`: the elimination ordering, when the caller has it (`colamd`: the one LM's
    constructor would compute; given, it is not computed again for every optimizer built on
    graphs of the same structure)."""
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(config.max_iters)
    params.setRelativeErrorTol(config.relative_error_tol)
    params.setAbsoluteErrorTol(config.absolute_error_tol)
    if ordering is not None:
        params.setOrdering(ordering)
    if progress is not None:
        total = config.max_iters

        # gtsam's stub types the hook's arguments as int-like and float-like numbers
        def hook(
            iteration: SupportsInt | SupportsIndex,
            error_before: SupportsFloat | SupportsIndex,
            error_after: SupportsFloat | SupportsIndex,
        ) -> None:
            progress(int(iteration), total, f"error {float(error_after):.6g}")

        params.iterationHook = hook
    return params


def colamd(fg: gtsam.NonlinearFactorGraph) -> gtsam.Ordering:
    """The COLAMD elimination ordering of `fg`: what gtsam's optimizers compute in their
    constructor when their parameters hold none (`Ordering::Create(COLAMD, graph)`), so the
    same ordering and the same iterations (manhattan: 3.5 of the 4.5 ms of building an LM
    optimizer; the candidate start costed by LM's own initial error, the restart's two runs)."""
    return gtsam.Ordering.ColamdNonlinearFactorGraph(fg)


def _problem_error(
    fg: gtsam.NonlinearFactorGraph,
    index: FactorIndex,
    values: gtsam.Values,
    total: float | None = None,
) -> float:
    """Graph error without the gauge priors (`total`: fg.error(values), if known)."""
    err = fg.error(values) if total is None else total
    for i in index.gauge:
        err -= fg.at(i).error(values)
    return float(max(err, 0.0)) if math.isfinite(err) else float("nan")


def _check_divergence(e0: float, e1: float, what: str) -> None:
    if not math.isfinite(e1) or e1 > e0 * (1.0 + DIVERGENCE_RTOL) + 1e-12:
        raise OptimizationDivergedError(
            f"{what} diverged: final cost {e1:.6g} (0.5 chi2) is not below the initial "
            f"{e0:.6g}; no result written"
        )


def _first_iteration(opt: gtsam.LevenbergMarquardtOptimizer,
                     params: gtsam.LevenbergMarquardtParams) -> bool:
    """LM's first iteration on its own, as gtsam's own loop (`defaultOptimize`) makes it, hook
    included. Returns True when that loop would stop there (or before it): then `opt.values()`
    is the result; otherwise `opt.optimize()` goes on exactly as the uninterrupted run would
    (the same iterations, errors and estimate: measured on every shared graph and start), so
    the caller may look at the estimate after one iteration before paying for the rest."""
    before = opt.error()
    if before <= params.getErrorTol() or opt.iterations() >= params.getMaxIterations():
        return True
    opt.iterate()
    after = opt.error()
    if params.iterationHook is not None:
        params.iterationHook(opt.iterations(), before, after)
    return (opt.iterations() >= params.getMaxIterations() or not math.isfinite(before)
            or gtsam.checkConvergence(params, before, after))


def cauchy_loops(
    graph: PoseGraph, fg: gtsam.NonlinearFactorGraph, index: FactorIndex
) -> gtsam.NonlinearFactorGraph:
    """A copy of `fg` (built from `graph` with `index`) whose loop-closure factors carry a
    Cauchy kernel (`CAUCHY_K`) around their own noise model: the factors are shared, only the
    loops are made again (MIT: 20 factors instead of 827 built from Python)."""
    cauchy = gtsam.noiseModel.mEstimator.Cauchy.Create(CAUCHY_K)
    out = gtsam.NonlinearFactorGraph(fg)
    rows = index.edge_rows
    loop = np.flatnonzero(rows >= 0)
    loop = loop[graph.edge_kind[rows[loop]] == "loop"]
    robust = gtsam.noiseModel.Robust.Create
    for i in loop.tolist():
        f: Any = out.at(i)  # a BetweenFactorPose2/3 (loops are never priors)
        a, b = f.keys()
        out.replace(i, type(f)(a, b, f.measured(), robust(cauchy, f.noiseModel())))
    return out


def _escape(
    graph: PoseGraph,
    fg: gtsam.NonlinearFactorGraph,
    index: FactorIndex,
    config: OptimizeConfig,
    progress: Progress | None,
    ordering: gtsam.Ordering | None = None,
    T_w_x_odometry: np.ndarray | None = None,
) -> tuple[gtsam.Values, float, int] | None:
    """LM with a Cauchy kernel on the loops from the odometry (the kernel lets the loops that
    disagree with the odometry pull less until the others have removed the drift), then
    plain LM from there. Returns (estimate, cost, iterations) or None when it fails.

    When `fg` holds the graph's edges as plain Gaussian factors (`index.plain`) the kernel
    goes on its own loop factors (`cauchy_loops`); otherwise (a kernel on them already) the
    Cauchy graph is built from the graph's arrays. `ordering`: `colamd(fg)` when known (the
    Cauchy graph of `cauchy_loops` has the same factors' keys, so the same ordering);
    `T_w_x_odometry`: `odometry_poses(graph)` when known."""
    if graph.gps is not None or not graph.kind_mask("odometry").any():
        return None
    try:
        cfg = (cauchy_loops(graph, fg, index) if index.plain else build_factor_graph(
            graph, robust=kernel("cauchy", CAUCHY_K), keys=index.keys, roots=index.roots)[0])
        T_odo = odometry_poses(graph) if T_w_x_odometry is None else T_w_x_odometry
        start = build_values(graph, T_odo, keys=index.keys)
        cauchy_params = _lm_params(config, ordering=ordering if index.plain else None)
        robust = gtsam.LevenbergMarquardtOptimizer(cfg, start, cauchy_params).optimize()
        opt = gtsam.LevenbergMarquardtOptimizer(fg, robust, _lm_params(config, progress, ordering))
        result = opt.optimize()
        return result, _problem_error(fg, index, result, opt.error()), int(opt.iterations())
    except RuntimeError:
        return None
