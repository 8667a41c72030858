"""Levenberg-Marquardt runs: gtsam's parameters with the progress hook, the cost without the
gauge priors, the divergence check, and the Cauchy restart from the odometry (`_escape`)."""

from __future__ import annotations

import math
from typing import SupportsFloat, SupportsIndex, SupportsInt

import gtsam

from backend.graph.gtsam_convert import FactorIndex, build_factor_graph, build_values, kernel
from backend.graph.optimize.records import CAUCHY_K, OptimizationDivergedError, OptimizeConfig
from backend.graph.posegraph import PoseGraph, odometry_poses
from fabslam.core.progress import Progress

# Relative slack on "final cost above initial cost": LM never accepts a step that raises the
# cost, so anything above rounding noise means the result is not an improvement.
DIVERGENCE_RTOL = 1e-9


def _lm_params(
    config: OptimizeConfig, progress: Progress | None = None
) -> gtsam.LevenbergMarquardtParams:
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(config.max_iters)
    params.setRelativeErrorTol(config.relative_error_tol)
    params.setAbsoluteErrorTol(config.absolute_error_tol)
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


def _escape(
    graph: PoseGraph,
    fg: gtsam.NonlinearFactorGraph,
    index: FactorIndex,
    config: OptimizeConfig,
    progress: Progress | None,
) -> tuple[gtsam.Values, float, int] | None:
    """LM with a Cauchy kernel on the loops from the odometry (the kernel lets the loops that
    disagree with the odometry pull less until the others have removed the drift), then
    plain LM from there. Returns (estimate, cost, iterations) or None when it fails."""
    if graph.gps is not None or not graph.kind_mask("odometry").any():
        return None
    try:
        cfg, _ = build_factor_graph(graph, robust=kernel("cauchy", CAUCHY_K), keys=index.keys,
                                    roots=index.roots)
        start = build_values(graph, odometry_poses(graph), keys=index.keys)
        robust = gtsam.LevenbergMarquardtOptimizer(cfg, start, _lm_params(config)).optimize()
        opt = gtsam.LevenbergMarquardtOptimizer(fg, robust, _lm_params(config, progress))
        result = opt.optimize()
        return result, _problem_error(fg, index, result, opt.error()), int(opt.iterations())
    except RuntimeError:
        return None
