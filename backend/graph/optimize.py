"""Pose-graph optimisation: batch Levenberg-Marquardt (with robust options) and iSAM2.

* `optimize(graph, config)`: initial guess from the file, by odometry chaining or chordal
  relaxation (gtsam lago for 2-D, gtsam.InitializePose3 for 3-D), then LM. Wrong loop closures
  are handled by a robust kernel on the loops (Huber, Cauchy), by GNC with truncated least
  squares (odometry and gauge as known inliers), or by the PCM pre-filter (`backend.graph.pcm`)
  followed by LM on the surviving closures. The result names the rejected edge ids.
* `IncrementalOptimizer`: iSAM2 fed keyframe by keyframe (used by `fabslam run`).

Costs are gtsam's ``graph.error`` (= 0.5 chi2) of the edges that were optimised, with the gauge
prior excluded (it is zero at the fixed pose and not part of the problem); for Huber/Cauchy it
is the robust cost that LM minimises. An optimisation whose final cost is not finite or above
its initial cost raises `OptimizationDivergedError` instead of returning the worse estimate.
"""

from __future__ import annotations

import logging
import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, get_args

import gtsam
import numpy as np

from backend.graph.gtsam_convert import (
    GAUGE_SIGMA,
    T_ENU_W_KEY,
    FactorIndex,
    build_factor_graph,
    build_values,
    edge_factor,
    extract_poses,
    g2o_factor_graph,
    initial_T_enu_w,
    kernel,
    matrix,
    pose2,
    pose3,
    vertex_keys,
)
from backend.graph.pcm import PcmConfig, adjoint, pcm_filter, se_log
from backend.graph.posegraph import (
    Edge,
    Key,
    PoseGraph,
    odometry_poses,
    planar_poses,
    tangent_dim,
)
from fabslam.core.errors import ConfigError, GraphError
from fabslam.core.geometry import inverse
from fabslam.core.linalg import STRICT, is_positive_definite

logger = logging.getLogger(__name__)

RobustKind = Literal["none", "huber", "cauchy", "gnc", "pcm"]
InitKind = Literal["file", "odometry", "chordal"]
# The runtime choices, derived from the types so there is one list.
ROBUST_CHOICES: tuple[RobustKind, ...] = get_args(RobustKind)
INIT_CHOICES: tuple[InitKind, ...] = get_args(InitKind)
# Cauchy kernel width (sigmas) with 95 % efficiency on Gaussian residuals.
CAUCHY_K = 2.3849
# Weight below which GNC has turned a loop off (TLS weights end at 0 or 1).
GNC_OUTLIER_WEIGHT = 0.5
# Relative slack on "final cost above initial cost": LM never accepts a step that raises the
# cost, so anything above rounding noise means the result is not an improvement.
DIVERGENCE_RTOL = 1e-9
# The PCM residual check tests loops that fail narrowly (chi2 up to this factor above the
# threshold) again with the estimate's own uncertainty added; a handful of the closest are
# enough and bound the cost of the marginal covariances.
INNOVATION_SCREEN = 10.0
MAX_INNOVATION_TESTS = 200
# Kept loops with the largest residuals that get the deleted-residual test per round.
MAX_LEAVE_OUT_TESTS = 300
# Loops the final variance-scaled check may drop (one per pass of the residual rounds).
MAX_FINAL_ROUNDS = 20


class OptimizationDivergedError(GraphError):
    """The optimiser ended with a non-finite cost or a cost above the initial one."""


@dataclass(frozen=True)
class OptimizeConfig:
    """Settings of a batch optimisation.

    Attributes:
        robust: "none", "huber", "cauchy", "gnc" or "pcm".
        init: "file", "odometry" or "chordal".
        max_iters: LM iteration limit (gtsam default 100).
        kernel_k: Huber/Cauchy threshold in sigmas (defaults: 1.345 / 2.3849, the usual 95 %
            efficiency constants).
        pcm: PCM settings (robust == "pcm").
        gnc_after_pcm: run GNC instead of plain LM on the PCM survivors.
        relative_error_tol: LM relative cost decrease that stops (gtsam default).
        absolute_error_tol: LM absolute cost decrease that stops (gtsam default).
    """

    robust: RobustKind = "none"
    init: InitKind = "file"
    max_iters: int = 100
    kernel_k: float | None = None
    pcm: PcmConfig = field(default_factory=PcmConfig)
    gnc_after_pcm: bool = False
    relative_error_tol: float = 1e-5
    absolute_error_tol: float = 1e-5

    def __post_init__(self) -> None:
        if self.robust not in ROBUST_CHOICES:
            raise ConfigError(f"robust must be one of {ROBUST_CHOICES}, found {self.robust!r}")
        if self.init not in INIT_CHOICES:
            raise ConfigError(f"init must be one of {INIT_CHOICES}, found {self.init!r}")
        if self.max_iters < 1:
            raise ConfigError(f"max_iters must be positive, found {self.max_iters}")
        if self.kernel_k is not None and not self.kernel_k > 0:
            raise ConfigError(f"kernel_k must be positive, found {self.kernel_k}")


@dataclass(frozen=True)
class OptimizeResult:
    """Outcome of `optimize`.

    Attributes:
        graph: the input graph with the optimised poses and without the rejected edges.
        initial_error: gtsam error (0.5 chi2) at the initial guess.
        final_error: gtsam error at the result.
        iterations: LM iterations (for GNC: the GNC outer iterations are not exposed by gtsam,
            the count is that of the final LM run on the inliers).
        converged: stopped by the tolerances, not by the iteration limit.
        rejected_edge_ids: ids of the loop closures judged wrong.
        time_s: wall time of initialisation and optimisation (s).
        T_enu_w: (4, 4) estimated GPS-frame pose of the map frame, when GPS was fused.
    """

    graph: PoseGraph
    initial_error: float
    final_error: float
    iterations: int
    converged: bool
    rejected_edge_ids: tuple[int, ...]
    time_s: float
    T_enu_w: np.ndarray | None = None

    @property
    def initial_chi2(self) -> float:
        return 2.0 * self.initial_error

    @property
    def final_chi2(self) -> float:
        return 2.0 * self.final_error


def optimize(
    graph: PoseGraph,
    config: OptimizeConfig | None = None,
    *,
    g2o_path: str | os.PathLike[str] | None = None,
) -> OptimizeResult:
    """Optimise a pose graph in batch.

    Args:
        graph: the pose graph (its `T_w_x` is the "file" initial guess).
        config: settings; defaults to LM from the file poses, no robust handling.
        g2o_path: the g2o file `graph` was read from (`backend.graph.g2o.load_g2o`), if any. For a
            plain problem (robust "none", no GPS) gtsam then parses the file itself, which is
            faster than building the factors from Python; its parse is checked against `graph`
            and not used when it differs (`backend.graph.gtsam_convert.g2o_factor_graph`).

    Returns:
        The optimised graph and the costs.

    Raises:
        OptimizationDivergedError: final cost non-finite or above the initial cost.
        GraphError: chordal initialisation or the linear solver failed.
    """
    config = config or OptimizeConfig()
    t0 = time.perf_counter()
    keep = np.ones(graph.n_edges, dtype=bool)
    if config.robust == "pcm":
        keep = _global_check(graph, pcm_filter(graph, config.pcm).accepted, config)
    work = graph.select_edges(keep)
    k = config.kernel_k
    if config.robust == "cauchy" and k is None:
        k = CAUCHY_K
    robust = kernel(config.robust, k) if config.robust in ("huber", "cauchy") else None
    problem = None
    if g2o_path is not None and config.robust == "none":
        problem = g2o_factor_graph(g2o_path, work)
    if problem is not None:
        fg, file_values, index = problem
    else:
        fg, index = build_factor_graph(work, robust=robust)
        file_values = None
    values = _initial(work, config.init, fg, index, file_values)
    gnc = config.robust == "gnc" or (config.robust == "pcm" and config.gnc_after_pcm)
    if gnc:
        values, gnc_rejected = _gnc(work, fg, index, values, config)
        keep_work = ~np.isin(work.edge_id, gnc_rejected)
        work = work.select_edges(keep_work)
        fg, index = build_factor_graph(work)
    params = _lm_params(config)
    try:
        opt = gtsam.LevenbergMarquardtOptimizer(fg, values, params)
        # The optimiser has evaluated the graph error at the start and at the end already.
        e0 = _problem_error(fg, index, values, opt.error())
        result = opt.optimize()
        e1 = _problem_error(fg, index, result, opt.error())
    except RuntimeError as exc:
        raise GraphError(f"Levenberg-Marquardt failed: {exc}") from exc
    iterations = int(opt.iterations())
    _check_divergence(e0, e1, "Levenberg-Marquardt")
    T_enu_w = None
    if work.gps is not None:
        T_enu_w = matrix(result.atPose3(T_ENU_W_KEY))
    rejected = graph.edge_id[~np.isin(graph.edge_id, work.edge_id)]
    out = graph.select_edges(np.isin(graph.edge_id, work.edge_id))
    out = out.with_poses(extract_poses(graph, result, index.keys))
    return OptimizeResult(
        graph=out,
        initial_error=e0,
        final_error=e1,
        iterations=iterations,
        converged=iterations < config.max_iters,
        rejected_edge_ids=tuple(int(i) for i in rejected),
        time_s=time.perf_counter() - t0,
        T_enu_w=T_enu_w,
    )


def loop_chi2(graph: PoseGraph, T_w_x: np.ndarray) -> np.ndarray:
    """(M,) chi2 of every edge's residual Log(Z^-1 T_a^-1 T_b) at the poses (N, 4, 4)."""
    Z_inv = inverse(graph.T_a_b)
    T_a, T_b = T_w_x[graph.edge_a], T_w_x[graph.edge_b]
    E = Z_inv @ np.where(graph.kind_mask("prior")[:, None, None], T_a, inverse(T_a) @ T_b)
    r = se_log(E, graph.dim)
    return np.einsum("mi,mij,mj->m", r, graph.information, r)


def _innovation_chi2(
    graph: PoseGraph,
    fg: gtsam.NonlinearFactorGraph,
    result: gtsam.Values,
    T_w_x: np.ndarray,
    rows: np.ndarray,
    leave_out: bool = False,
) -> np.ndarray:
    """chi2 of edge residuals against the estimate's own uncertainty.

    P is the joint marginal covariance of an edge's two poses in the estimate `result` of
    `fg` and J P J^T that of their relative pose. For an edge not in `fg` the innovation
    covariance is Sigma_edge + J P J^T. For an edge in `fg` (`leave_out`) the deleted residual
    test uses Sigma_edge - J P J^T (the linear-Gaussian identity for the residual of a
    measurement against the estimate without it): a wrong loop that bent the estimate into
    agreeing with it has a small residual but nearly all of that edge's information in P.
    """
    dim = graph.dim
    try:
        marginals = gtsam.Marginals(fg, result)
    except RuntimeError as exc:
        raise GraphError(f"marginal covariances failed in the PCM residual check: {exc}") from exc
    keys = vertex_keys(graph.sessions, graph.indices)
    d = tangent_dim(dim)
    out = np.empty(len(rows))
    for n, r in enumerate(rows.tolist()):
        a, b = int(graph.edge_a[r]), int(graph.edge_b[r])
        kv = gtsam.KeyVector()
        kv.append(int(keys[a]))
        kv.append(int(keys[b]))
        P = marginals.jointMarginalCovariance(kv).fullMatrix()
        # Relative pose T_a^-1 T_b under right perturbations: d/d xi_a = -Ad(T_b^-1 T_a).
        J = np.hstack([-adjoint(inverse(T_w_x[b]) @ T_w_x[a], dim), np.eye(d)])
        JPJ = J @ P @ J.T
        S = np.linalg.inv(graph.information[r]) + (-JPJ if leave_out else JPJ)
        e = se_log(inverse(graph.T_a_b[r]) @ inverse(T_w_x[a]) @ T_w_x[b], dim)
        if not is_positive_definite(0.5 * (S + S.T), STRICT):
            out[n] = np.inf
            continue
        out[n] = float(e @ np.linalg.solve(S, e))
    return out


def _global_check(graph: PoseGraph, keep: np.ndarray, config: OptimizeConfig) -> np.ndarray:
    """Residual check of every loop against the estimate from the kept ones, in rounds, then
    the final variance-scaled test (`_final_check`).

    Pairwise PCM cannot judge loops that no other loop is near; once the verified loops have
    removed the drift, a loop belongs when its residual passes chi2(dof, residual_confidence)
    with its own information (the estimate's uncertainty is neglected: stricter, not looser).
    When the final test drops a loop, the rounds run again without it and with the bans of
    the earlier rounds lifted: a true loop that the dropped one had pushed out (a wrong loop
    and a true one can pass PCM together, and then the true one fails its deleted-residual
    test) is judged again.
    """
    dropped = np.zeros(graph.n_edges, dtype=bool)
    for _ in range(MAX_FINAL_ROUNDS):
        keep = _residual_rounds(graph, keep, dropped.copy(), config)
        drop = _final_check(graph, keep, config)
        if drop is None:
            break
        dropped[drop] = True
        keep = keep & ~dropped
    return keep


def _residual_rounds(
    graph: PoseGraph, keep: np.ndarray, banned: np.ndarray, config: OptimizeConfig
) -> np.ndarray:
    """The rounds of `_global_check`; adds to `banned` (in place) the loops that fail the
    deleted-residual test, and returns the converged set of kept edges."""
    from scipy.stats import chi2  # here: scipy.stats costs ~0.5 s to import

    loops = graph.kind_mask("loop")
    thr = chi2.ppf(config.pcm.residual_confidence, tangent_dim(graph.dim))
    for _ in range(config.pcm.rounds):
        work = graph.select_edges(keep)
        # Cauchy on the loops: a wrong loop that slipped through the pairwise stage must not
        # bend the estimate into agreeing with it before its residual is judged.
        fg, index = build_factor_graph(work, robust=kernel("cauchy", CAUCHY_K))
        values = _initial(work, config.init, fg, index, None)
        try:
            result = gtsam.LevenbergMarquardtOptimizer(fg, values, _lm_params(config)).optimize()
        except RuntimeError as exc:
            raise GraphError(
                f"Levenberg-Marquardt failed in the PCM residual check: {exc}"
            ) from exc
        T_w_x = extract_poses(graph, result)
        c2 = loop_chi2(graph, T_w_x)
        new_keep = ~loops | (c2 <= thr)
        near = np.flatnonzero(loops & (c2 > thr) & (c2 <= INNOVATION_SCREEN * thr))
        near = near[np.argsort(c2[near])][:MAX_INNOVATION_TESTS]
        # Marginals from the Gaussian factors at the Cauchy estimate: the kernel's reweighting
        # does not give a covariance consistent with the edges' own information.
        plain_fg, _ = build_factor_graph(work)
        if len(near):
            c2_innov = _innovation_chi2(graph, plain_fg, result, T_w_x, near)
            new_keep[near[c2_innov <= thr]] = True
        # Kept loops with the largest residuals get the deleted-residual test.
        kept = np.flatnonzero(loops & keep & new_keep)
        worst = kept[np.argsort(-c2[kept])][:MAX_LEAVE_OUT_TESTS]
        if len(worst):
            c2_loo = _innovation_chi2(graph, plain_fg, result, T_w_x, worst, leave_out=True)
            # Sticky: the innovation test would re-admit such a loop in the next round, once
            # the estimate no longer bends towards it, and the rounds would oscillate.
            banned[worst[c2_loo > thr]] = True
        new_keep &= ~banned
        logger.info(
            "PCM residual check: %d of %d loops pass",
            int((new_keep & loops).sum()),
            int(loops.sum()),
        )
        if np.array_equal(new_keep, keep):
            break
        keep = new_keep
    return keep


def _final_check(graph: PoseGraph, keep: np.ndarray, config: OptimizeConfig) -> int | None:
    """Deleted-residual test of the kept loops at the converged estimate, against the
    covariances scaled by the a-posteriori variance factor (`_leave_out_threshold`).

    The last line against a wrong loop that fits within conservative stated covariances: it
    is many real sigmas off, which only the variance factor of the whole graph reveals. Run
    on a converged set only (while the estimate is still moving a scaled test would ban true
    loops), and only the worst offender is dropped at a time, so that a true loop it
    distorted is judged again without it.

    Returns:
        The edge row to drop, or None when every kept loop passes.
    """
    work = graph.select_edges(keep)
    fg, index = build_factor_graph(work)
    values = _initial(work, config.init, fg, index, None)
    try:
        result = gtsam.LevenbergMarquardtOptimizer(fg, values, _lm_params(config)).optimize()
    except RuntimeError as exc:
        raise GraphError(f"Levenberg-Marquardt failed in the final loop check: {exc}") from exc
    T_w_x = extract_poses(graph, result)
    c2 = loop_chi2(graph, T_w_x)
    kept = np.flatnonzero(graph.kind_mask("loop") & keep)
    worst = kept[np.argsort(-c2[kept])][:MAX_LEAVE_OUT_TESTS]
    if not len(worst):
        return None
    c2_loo = _innovation_chi2(graph, fg, result, T_w_x, worst, leave_out=True)
    excess = c2_loo / _leave_out_threshold(graph, keep, c2, len(kept), config)
    if not excess.max() > 1.0:
        return None
    drop = int(worst[np.argmax(excess)])
    logger.info("final loop check: edge %d rejected", int(graph.edge_id[drop]))
    return drop


def variance_factor(graph: PoseGraph, edge_mask: np.ndarray, c2: np.ndarray) -> float:
    """A-posteriori variance factor of the stated edge covariances (Pope's estimate).

    Args:
        graph: the pose graph.
        edge_mask: (M,) edges in the estimate.
        c2: (M,) chi2 of every edge at the estimate (`loop_chi2`).

    Returns:
        Total chi2 of the masked edges over the redundancy d (M_used - N + 1) (d the tangent
        dimension, one pose fixed by the gauge); about 1 when the stated covariances are
        right, below 1 when they are conservative (manhattanOlson3500's loops state 0.15 m
        and 0.15 rad; their residuals are near 0.015), nan without redundancy.
    """
    d = tangent_dim(graph.dim)
    redundancy = d * (int(edge_mask.sum()) - graph.n_vertices + 1)
    if redundancy <= 0:
        return float("nan")
    return float(np.sum(c2[edge_mask]) / redundancy)


def _leave_out_threshold(
    graph: PoseGraph, keep: np.ndarray, c2: np.ndarray, n_tested: int, config: OptimizeConfig
) -> float:
    """chi2 threshold of the deleted-residual test of the kept loops.

    The chi2 quantile is Bonferroni-corrected for the `n_tested` loops (family-wise level
    1 - residual_confidence) and scaled by the variance factor when that is below 1: with
    conservative covariances a wrong loop that fits within the stated sigmas would pass an
    unscaled test although it is many real sigmas off. Never loosened above the stated model.
    """
    from scipy.stats import chi2  # here: scipy.stats costs ~0.5 s to import

    d = tangent_dim(graph.dim)
    alpha = (1.0 - config.pcm.residual_confidence) / max(n_tested, 1)
    s0 = variance_factor(graph, keep, c2)
    scale = min(1.0, s0) if math.isfinite(s0) and s0 > 0 else 1.0
    return float(chi2.isf(alpha, d) * scale)


def _lm_params(config: OptimizeConfig) -> gtsam.LevenbergMarquardtParams:
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(config.max_iters)
    params.setRelativeErrorTol(config.relative_error_tol)
    params.setAbsoluteErrorTol(config.absolute_error_tol)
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


def _gnc(
    work: PoseGraph,
    fg: gtsam.NonlinearFactorGraph,
    index: FactorIndex,
    values: gtsam.Values,
    config: OptimizeConfig,
) -> tuple[gtsam.Values, np.ndarray]:
    """GNC with TLS; returns GNC's estimate and the ids of the loops it turned off."""
    params = gtsam.GncLMParams(_lm_params(config))
    params.setLossType(gtsam.GncLossType.TLS)
    loop_factors = [
        i for i, r in enumerate(index.edge_rows.tolist()) if r >= 0 and work.edge_kind[r] == "loop"
    ]
    inliers = sorted(set(range(fg.size())) - set(loop_factors))
    params.setKnownInliers(inliers)
    try:
        gnc = gtsam.GncLMOptimizer(fg, values, params)
        estimate = gnc.optimize()
    except RuntimeError as exc:
        raise GraphError(f"GNC failed: {exc}") from exc
    weights = np.asarray(gnc.getWeights())
    off = [index.edge_rows[i] for i in loop_factors if weights[i] < GNC_OUTLIER_WEIGHT]
    return estimate, work.edge_id[np.asarray(off, dtype=np.int64)]


def initial_values(graph: PoseGraph, mode: InitKind) -> gtsam.Values:
    """Initial estimate as gtsam.Values.

    Args:
        graph: the pose graph.
        mode: "file" (graph.T_w_x), "odometry" (compose the odometry edges along each chain from
            the chain's first pose) or "chordal" (gtsam lago / InitializePose3 on the pose
            factors: the graph's edges and gauge).

    Returns:
        Values for every vertex (and T_enu_w when the graph has GPS factors), keyed by
        `vertex_keys`.
    """
    if mode not in INIT_CHOICES:
        raise ConfigError(f"init must be one of {INIT_CHOICES}, found {mode!r}")
    index = FactorIndex(
        np.zeros(0, dtype=np.int64), (), (), vertex_keys(graph.sessions, graph.indices), False
    )
    return _initial(graph, mode, None, index, None)


def _initial(
    graph: PoseGraph,
    mode: InitKind,
    fg: gtsam.NonlinearFactorGraph | None,
    index: FactorIndex,
    file_values: gtsam.Values | None,
) -> gtsam.Values:
    """`initial_values` for the factor graph `fg` (with `index`) built from `graph`;
    `file_values` holds graph.T_w_x already (keyed by index.keys) when gtsam read the file."""
    if mode == "file":
        values = file_values if file_values is not None else build_values(graph)
    elif mode == "odometry":
        values = build_values(graph, odometry_poses(graph))
    elif mode == "chordal":
        values = _chordal(graph, fg, index)
    else:
        raise ConfigError(f"init must be one of {INIT_CHOICES}, found {mode!r}")
    if graph.gps is not None:
        T_w_x = extract_poses(graph, values, index.keys)
        values.insert(T_ENU_W_KEY, pose3(initial_T_enu_w(graph, T_w_x)))
    return values


def _chordal(
    graph: PoseGraph, fg: gtsam.NonlinearFactorGraph | None, index: FactorIndex
) -> gtsam.Values:
    """Chordal relaxation (gtsam lago for 2-D, InitializePose3 for 3-D) on the pose factors.

    `fg` goes to the initialiser as it is when it holds only Gaussian pose factors (and, for
    lago, only diagonal noise models, as gtsam's "smart" noise models are for a diagonal
    information matrix); otherwise the pose factors are rebuilt from the graph's arrays
    without kernels and GPS factors, 2-D ones with the diagonal of their covariance.
    """
    planar = graph.dim == 2
    _require_connected(graph)
    info = graph.information
    diagonal = bool(np.all(info == np.einsum("mii->mi", info)[:, :, None] * np.eye(info.shape[-1])))
    if fg is None or not index.plain or (planar and not diagonal):
        fg, _ = build_factor_graph(
            graph, with_gps=False, diagonal=planar and not diagonal, keys=index.keys
        )
    try:
        if planar:
            return gtsam.lago.initialize(fg)
        return gtsam.InitializePose3.initialize(fg)
    except (RuntimeError, IndexError) as exc:  # IndexError: gtsam's std::out_of_range
        raise GraphError(f"chordal initialisation failed: {exc}") from exc


def _require_connected(graph: PoseGraph) -> None:
    """Chordal relaxation solves for all rotations at once: it needs one connected graph
    (gtsam's lago used to fail with `IndexError: map::at` on a disconnected one).

    Raises:
        GraphError: the edges leave the vertices in more than one part.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n = graph.n_vertices
    adj = coo_matrix((np.ones(len(graph.edge_a)), (graph.edge_a, graph.edge_b)), shape=(n, n))
    parts, label = connected_components(adj, directed=False)
    if parts > 1:
        other = int(np.flatnonzero(label != label[0])[0])
        raise GraphError(
            f"chordal initialisation needs a connected graph; the edges leave {n} vertices in "
            f"{parts} parts (vertex {graph.key(0)} and vertex {graph.key(other)} are not "
            "linked): use --init file or --init odometry"
        )


class IncrementalOptimizer:
    """iSAM2 over a growing pose graph: add keyframes with their factors, read the estimate.

    The first vertex ever added gets the gauge prior. Not a value object: it wraps the stateful
    gtsam.ISAM2 solver.

    Args:
        dim: 2 or 3.
        relinearize_threshold: iSAM2 relinearisation threshold (gtsam default 0.1).
        robust_loops: kernel name for loop factors ("none", "huber", "cauchy").
    """

    def __init__(
        self, dim: int = 3, relinearize_threshold: float = 0.1, robust_loops: str = "none"
    ) -> None:
        if dim not in (2, 3):
            raise ConfigError(f"dim must be 2 or 3, found {dim}")
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(relinearize_threshold)
        self._isam = gtsam.ISAM2(params)
        self._dim = dim
        self._kernel = kernel(robust_loops)
        self._keys: list[Key] = []
        self._known: set[Key] = set()

    @property
    def keys(self) -> tuple[Key, ...]:
        """Vertex keys added so far, in order."""
        return tuple(self._keys)

    def update(
        self,
        new_keys: Sequence[Key],
        T_w_x_guess: np.ndarray,
        edges: Sequence[Edge] = (),
        extra_iterations: int = 0,
    ) -> None:
        """Add vertices (with initial guesses) and edges, and update the estimate.

        Args:
            new_keys: K keys not added before.
            T_w_x_guess: (K, 4, 4) initial poses of the new vertices.
            edges: edges between added or new vertices.
            extra_iterations: further iSAM2 updates without new factors (more relinearisation).
        """
        T = np.asarray(T_w_x_guess, dtype=np.float64).reshape(-1, 4, 4)
        if len(T) != len(new_keys):
            raise GraphError(f"update: {len(new_keys)} keys but {len(T)} poses")
        fg = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        for key, Tk in zip(new_keys, T, strict=True):
            key = (int(key[0]), int(key[1]))
            if key in self._known:
                raise GraphError(f"update: vertex {key} was already added")
            gk = int(vertex_keys(np.array([key[0]]), np.array([key[1]]))[0])
            pose: Any = pose2(Tk) if self._dim == 2 else pose3(Tk)  # Pose2 or Pose3, by dim
            values.insert(gk, pose)
            if not self._keys:
                noise = gtsam.noiseModel.Isotropic.Sigma(tangent_dim(self._dim), GAUGE_SIGMA)
                prior = gtsam.PriorFactorPose2 if self._dim == 2 else gtsam.PriorFactorPose3
                fg.add(prior(gk, pose, noise))
            self._keys.append(key)
            self._known.add(key)
        for e in edges:
            for k in (e.a, e.b):
                if k not in self._known:
                    raise GraphError(f"update: edge {e.id} refers to unknown vertex {k}")
            fg.add(edge_factor(self._dim, e, self._kernel if e.kind == "loop" else None))
        try:
            self._isam.update(fg, values)
            for _ in range(extra_iterations):
                self._isam.update()
        except RuntimeError as exc:
            raise GraphError(f"iSAM2 update failed: {exc}") from exc

    def estimate(self) -> np.ndarray:
        """(K, 4, 4) current poses of all vertices, in the order they were added."""
        est = self._isam.calculateEstimate()
        k = np.asarray(self._keys, dtype=np.int64).reshape(-1, 2)
        gkeys = vertex_keys(k[:, 0], k[:, 1]).tolist()
        if self._dim == 2:
            xyt = np.array([[p.x(), p.y(), p.theta()] for p in (est.atPose2(g) for g in gkeys)])
            return planar_poses(xyt.reshape(-1, 3))
        return np.stack([est.atPose3(g).matrix() for g in gkeys]) if gkeys else np.zeros((0, 4, 4))
