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

Costs are gtsam's ``graph.error`` (= 0.5 chi2) of the edges that were optimised, with the gauge
prior excluded (it is zero at the fixed pose and not part of the problem); for Huber/Cauchy it
is the robust cost that LM minimises. An optimisation whose final cost is not finite or above
its initial cost raises `OptimizationDivergedError` instead of returning the worse estimate.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field, replace
from typing import Literal, SupportsFloat, SupportsIndex, SupportsInt, get_args

import gtsam
import numpy as np

from backend.graph.gtsam_convert import (
    T_ENU_W_KEY,
    FactorIndex,
    build_factor_graph,
    build_values,
    extract_poses,
    initial_T_enu_w,
    kernel,
    matrix,
    pose3,
    vertex_keys,
)
from backend.graph.pcm import PcmConfig, PcmResult, adjoint, loop_runs, se_log
from backend.graph.posegraph import (
    PoseGraph,
    edge_costs,
    odometry_poses,
    tangent_dim,
)
from fabslam.core.errors import ConfigError, GraphError
from fabslam.core.geometry import inverse
from fabslam.core.linalg import STRICT, is_positive_definite
from fabslam.core.progress import Progress

logger = logging.getLogger(__name__)

RobustKind = Literal["none", "huber", "cauchy", "gnc", "pcm"]
InitKind = Literal["auto", "file", "odometry", "chordal"]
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
MAX_LATER_TESTS = 50
# Edges whose joint marginals `_innovation_chi2` asks gtsam for in one query (<= 40 poses).
MARGINAL_CHUNK = 20
# Largest step (vertices, at both ends) between neighbouring loops of one run in the
# leave-runs-out test (`pcm.loop_runs`): a revisit matched at every keyframe steps by 1, one
# matched at every other keyframe by 2. Chosen on manhattan and intel, clustered, seed 0 (the
# training cases); seed 1 and the other families are held out. Runs of CORE_CLUSTER loops or
# more are not left out: what remains without a long revisit may be the odometry alone
# (sphere2500's 2,450 loops form one run), and chance runs of wrong loops are shorter.
RUN_GAP = 2


class OptimizationDivergedError(GraphError):
    """The optimiser ended with a non-finite cost or a cost above the initial one."""


@dataclass(frozen=True)
class OptimizeConfig:
    """Settings of a batch optimisation.

    Attributes:
        robust: "none", "huber", "cauchy", "gnc" or "pcm".
        init: "auto" (the candidate start with the lowest cost, `choose_start`), "file",
            "odometry" or "chordal".
        max_iters: LM iteration limit (gtsam default 100).
        kernel_k: Huber/Cauchy threshold in sigmas (defaults: 1.345 / 2.3849, the usual 95 %
            efficiency constants).
        pcm: PCM settings (robust == "pcm").
        gnc_after_pcm: run GNC instead of plain LM on the PCM survivors.
        relative_error_tol: LM relative cost decrease that stops (gtsam default).
        absolute_error_tol: LM absolute cost decrease that stops (gtsam default).
    """

    robust: RobustKind = "none"
    init: InitKind = "auto"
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
        init_used: the start LM ran from ("file", "odometry" or "chordal").
        init_errors: Gaussian cost (0.5 chi2) of every candidate start evaluated.
        init_notes: why a candidate start was unavailable, if one was.
        rejected_reasons: rejected edge id -> why it was rejected.
    """

    graph: PoseGraph
    initial_error: float
    final_error: float
    iterations: int
    converged: bool
    rejected_edge_ids: tuple[int, ...]
    time_s: float
    T_enu_w: np.ndarray | None = None
    init_used: str = "file"
    init_errors: dict[str, float] = field(default_factory=dict)
    init_notes: tuple[str, ...] = ()
    rejected_reasons: dict[int, str] = field(default_factory=dict)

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
    progress: Progress | None = None,
) -> OptimizeResult:
    """Optimise a pose graph in batch.

    Args:
        graph: the pose graph (its `T_w_x` is the "file" initial guess).
        config: settings; defaults to LM from the automatically chosen start, no robust
            handling.
        progress: called as progress(iteration, max_iters, "error ...") after every LM
            iteration of the final optimisation (`fabslam.core.progress`).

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
    fg, index = build_factor_graph(work, robust=robust)
    extra: dict[str, gtsam.Values] = (
        {"pcm": robust_values} if robust_values is not None and config.init == "auto" else {}
    )
    start = choose_start(work, config.init, fg, index, extra)
    values = start.values
    gnc = config.robust == "gnc" or (config.robust == "pcm" and config.gnc_after_pcm)
    if gnc:
        values, gnc_rejected = _gnc(work, fg, index, values, config)
        for i in gnc_rejected.tolist():
            reasons[int(i)] = "GNC (truncated least squares) weight below 0.5"
        keep_work = ~np.isin(work.edge_id, gnc_rejected)
        work = work.select_edges(keep_work)
        fg, index = build_factor_graph(work)
    params = _lm_params(config, progress)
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
    if config.init == "auto" and not gnc and _inconsistent(work, e1):
        escaped = _escape(work, fg, index, config, progress)
        if escaped is not None and escaped[1] < e1 * (1.0 - 1e-6):
            notes = (
                *start.notes,
                f"the optimum from the {start.used} start (cost {e1:.6g}) failed the chi2 test "
                f"of the whole graph; LM with a Cauchy kernel from the odometry, then without, "
                f"reached {escaped[1]:.6g}",
            )
            logger.warning("%s", notes[-1])
            result, e1, iterations = escaped
            start = Start(start.values, f"{start.used}, then Cauchy restart", start.errors, notes)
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
        init_used=start.used,
        init_errors=start.errors,
        init_notes=start.notes,
        rejected_reasons={int(i): reasons.get(int(i), "rejected") for i in rejected},
    )


def _inconsistent(graph: PoseGraph, error: float) -> bool:
    """The optimum fails the chi2 test of the whole graph: 2 x error above the 0.999 quantile
    of chi2(r), r = d (M - N + components) the redundancy. Then LM may have stopped in a
    local minimum (MIT: cost 385.1 from the chordal and the file starts; 20.6 exists)."""
    from scipy.stats import chi2

    from backend.graph.gtsam_convert import component_roots

    d = tangent_dim(graph.dim)
    r = d * (graph.n_edges - graph.n_vertices + len(component_roots(graph)))
    return r > 0 and 2.0 * error > chi2.isf(1e-3, r)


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
        cfg, _ = build_factor_graph(graph, robust=kernel("cauchy", CAUCHY_K))
        start = build_values(graph, odometry_poses(graph))
        robust = gtsam.LevenbergMarquardtOptimizer(cfg, start, _lm_params(config)).optimize()
        opt = gtsam.LevenbergMarquardtOptimizer(fg, robust, _lm_params(config, progress))
        result = opt.optimize()
        return result, _problem_error(fg, index, result, opt.error()), int(opt.iterations())
    except RuntimeError:
        return None


@dataclass(frozen=True)
class Start:
    """The initial estimate chosen by `choose_start`.

    Attributes:
        values: gtsam.Values of every vertex (and T_enu_w with GPS).
        used: "file", "odometry" or "chordal".
        errors: candidate -> Gaussian cost (0.5 chi2 over the graph's edges, no kernels, no
            gauge or GPS) of that start; only the candidates evaluated.
        notes: why a candidate was not available (e.g. chordal failed on a disconnected graph).
    """

    values: gtsam.Values
    used: str
    errors: dict[str, float]
    notes: tuple[str, ...] = ()


def choose_start(
    graph: PoseGraph,
    mode: str,
    fg: gtsam.NonlinearFactorGraph,
    index: FactorIndex,
    extra: dict[str, gtsam.Values] | None = None,
) -> Start:
    """The initial estimate for `fg` (built from `graph` with `index`).

    "auto" evaluates the file poses, odometry chaining and the chordal relaxation (gtsam lago
    for 2-D, InitializePose3 for 3-D) and starts from the one with the lowest cost. The costs
    are computed in numpy from the poses (`edge_costs`), so only the chosen start is turned
    into gtsam values. Why the lowest cost: the chordal start is a global estimate, the file
    and odometry starts are local; a start with a lower cost is closer to the optimum's basin
    on every shared benchmark graph (benchmarks/posegraph.py measures the final error from
    each start beside it), and a file that is already optimised keeps its own poses. When the
    chordal relaxation fails (e.g. a graph the initialiser cannot handle) the remaining
    candidates are used and the failure is noted. A forced chordal start that cannot be made
    (a disconnected graph) is a `GraphError`: the user asked for it, and the message names
    the parts and the other starts. `extra` adds candidates (name -> values of
    every vertex), e.g. the Cauchy estimate of the PCM residual rounds.
    """
    if mode not in INIT_CHOICES:
        raise ConfigError(f"init must be one of {INIT_CHOICES}, found {mode!r}")
    notes: list[str] = []
    errors: dict[str, float] = {}
    poses: dict[str, np.ndarray] = {}
    chordal_values = None
    want = ("file", "odometry", "chordal") if mode == "auto" else (mode,)
    for cand in want:
        if cand == "chordal":
            try:
                chordal_values = _chordal(graph, fg, index)
            except GraphError as exc:
                if mode != "auto":
                    raise
                notes.append(f"chordal start skipped: {exc}; started from the best other start")
                # Not a warning: the automatic choice has other starts. gtsam's message runs
                # over many lines (its first paragraph says what failed, the rest where to
                # read about it): one line of it here, the report's notes keep it whole.
                logger.info("chordal start skipped: %s; started from the best other start",
                            " ".join(str(exc).split("\n\n")[0].split()))
                continue
            poses[cand] = extract_poses(graph, chordal_values, index.keys)
        elif cand == "odometry":
            if not graph.kind_mask("odometry").any():
                notes.append("odometry start: the graph has no odometry edges")
                continue
            poses[cand] = odometry_poses(graph)
        else:
            poses[cand] = graph.T_w_x
        errors[cand] = float(np.sum(edge_costs(graph, poses[cand])))
    extra_values = dict(extra or {})
    for cand, vals in extra_values.items():
        poses[cand] = extract_poses(graph, vals, index.keys)
        errors[cand] = float(np.sum(edge_costs(graph, poses[cand])))
    if not poses:
        poses["file"] = graph.T_w_x
        errors["file"] = float(np.sum(edge_costs(graph, graph.T_w_x)))
    finite = {c: e for c, e in errors.items() if math.isfinite(e)}
    used = min(finite, key=lambda c: finite[c]) if finite else next(iter(poses))
    values = (chordal_values if used == "chordal" and chordal_values is not None
              else build_values(graph, poses[used]))
    if graph.gps is not None:
        values.insert(T_ENU_W_KEY, pose3(initial_T_enu_w(graph, poses[used])))
    if mode == "auto":
        logger.info(
            "start: %s (cost %s)",
            used,
            ", ".join(f"{c} {e:.6g}" for c, e in errors.items()),
        )
    return Start(values, used, errors, tuple(notes))


def loop_chi2(graph: PoseGraph, T_w_x: np.ndarray) -> np.ndarray:
    """(M,) chi2 of every edge's residual Log(Z^-1 T_a^-1 T_b) at the poses (N, 4, 4), with the
    exact logarithm (`edge_costs`: 2x gtsam's factor error). The first-order one (translation
    not mapped by V^-1) is off by orders of magnitude for a residual of a few tenths of a
    radian under a correlated information matrix: 2085 instead of 19.9 for MIT's loop 815."""
    return 2.0 * edge_costs(graph, T_w_x)


def _innovation_chi2(
    graph: PoseGraph,
    fg: gtsam.NonlinearFactorGraph,
    result: gtsam.Values,
    T_w_x: np.ndarray,
    rows: np.ndarray,
    leave_out: bool = False,
    p_scale: float = 1.0,
) -> np.ndarray:
    """chi2 of edge residuals against the estimate's own uncertainty.

    `p_scale` multiplies P: the estimate's covariance from the stated information, scaled to
    the residuals actually seen (`_p_scale`).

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
    joint = None
    for n, r in enumerate(rows.tolist()):
        a, b = int(graph.edge_a[r]), int(graph.edge_b[r])
        if n % MARGINAL_CHUNK == 0:
            # One joint query for the ends of the next MARGINAL_CHUNK edges: gtsam works out
            # a joint marginal from the Bayes tree per query, and on sphere2500 a query of
            # one edge's two poses costs 0.25 s of CPU, one of 40 poses 0.2 s.
            chunk = rows[n : n + MARGINAL_CHUNK]
            kv = gtsam.KeyVector()
            for k in np.unique(keys[np.r_[graph.edge_a[chunk], graph.edge_b[chunk]]]).tolist():
                kv.append(int(k))
            joint = marginals.jointMarginalCovariance(kv)
        assert joint is not None
        ka, kb = int(keys[a]), int(keys[b])
        P = np.block(
            [[joint.at(ka, ka), joint.at(ka, kb)], [joint.at(kb, ka), joint.at(kb, kb)]]
        )
        # Relative pose T_a^-1 T_b under right perturbations: d/d xi_a = -Ad(T_b^-1 T_a).
        J = np.hstack([-adjoint(inverse(T_w_x[b]) @ T_w_x[a], dim), np.eye(d)])
        JPJ = p_scale * (J @ P @ J.T)
        S = np.linalg.inv(graph.information[r]) + (-JPJ if leave_out else JPJ)
        e = se_log(inverse(graph.T_a_b[r]) @ inverse(T_w_x[a]) @ T_w_x[b], dim)
        if not is_positive_definite(0.5 * (S + S.T), STRICT):
            out[n] = np.inf
            continue
        out[n] = float(e @ np.linalg.solve(S, e))
    return out


def _judge_left_out(
    graph: PoseGraph,
    kept: np.ndarray,
    rows: np.ndarray,
    values: gtsam.Values,
    k_loops: float,
    thr: float,
    p_scale: float,
    config: OptimizeConfig,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Test the loops `rows` against the estimate from the kept edges without them.

    As a loop outside the kept set is tested in `_global_check`: LM (Cauchy kernel on the
    loops, from `values`) on `kept` minus `rows`, then the residual chi2 of each loop with
    its own information against `thr`; a loop that fails gets the test with the estimate's
    uncertainty (scaled by `p_scale`) added, the closest MAX_INNOVATION_TESTS of them.

    Returns:
        (K,) passed, (K,) residual chi2, (K,) chi2 with the uncertainty (inf: not tested).
    """
    without = kept.copy()
    without[rows] = False
    work = graph.select_edges(without)
    fg, _ = build_factor_graph(work, robust=kernel("cauchy", k_loops))
    try:
        result = gtsam.LevenbergMarquardtOptimizer(fg, values, _lm_params(config)).optimize()
    except RuntimeError as exc:
        raise GraphError(f"Levenberg-Marquardt failed in the PCM residual check: {exc}") from exc
    T_w_x = extract_poses(graph, result)
    c2 = loop_chi2(graph, T_w_x)[rows]
    ok = c2 <= thr
    c2_innov = np.full(len(rows), np.inf)
    # No screen: a true loop left out may be the one that held its stretch (CSAIL: chi2
    # 1.5e4 against the odometry alone, whose stated covariance is ~2000x the real errors).
    near = np.flatnonzero(~ok)
    near = near[np.argsort(c2[near])][:MAX_INNOVATION_TESTS]
    if len(near):
        plain_fg, _ = build_factor_graph(work)
        c2_innov[near] = _innovation_chi2(
            graph, plain_fg, result, T_w_x, rows[near], p_scale=p_scale
        )
        ok[near[c2_innov[near] <= thr]] = True
    return ok, c2, c2_innov


def loop_threshold(graph: PoseGraph, confidence: float) -> float:
    """chi2 threshold of the residual test of one loop: the quantile of chi2(d) at the
    family-wise level 1 - confidence over all L loops (Bonferroni: alpha / L each), so that
    on a graph without wrong loops all true loops pass together with probability `confidence`
    whatever the number of loops. The chi2 is that of the loop's own information: no number
    here depends on one graph's noise scale."""
    from scipy.stats import chi2

    n_loops = max(int(graph.kind_mask("loop").sum()), 1)
    return float(chi2.isf((1.0 - confidence) / n_loops, tangent_dim(graph.dim)))


# Smallest PCM cluster trusted from the start of the residual rounds (the others must pass the
# residual test like any loop). Chance clusters of random wrong loops: at 80 % wrong on 2,500
# poses (7,255 loops) a loop has ~0.5 others within 10 steps of both its ends, so chance
# chains of 3-4 consistent wrong loops occur and bent manhattan's estimate by 43 m; chains of
# 10 are vanishingly rare, while a revisit of ten poses or more gives a true cluster that
# long. When no cluster is that long, all PCM clusters form the core.
CORE_CLUSTER = 10
# Fewest verified loops from which their residuals set the scale of the estimate's covariance.
MIN_SCALE_LOOPS = 10


def _p_scale(graph: PoseGraph, c2: np.ndarray, verified: np.ndarray) -> float:
    """How much smaller the real errors are than the stated covariances say, from the loops
    PCM verified: median chi2 / median of chi2(d), capped at 1 (never looser than stated).

    Benchmark files state covariances 10 to 10^5 times too large (intel's loops have a
    median chi2 of 0.016 on 3 dof); the estimate's covariance propagated from them is as
    inflated, and a wrong loop in a stretch that only odometry holds would pass an
    innovation test with it. The median breaks down only when wrong loops are half of the
    verified ones, and the cap makes that harmless (the stated model is used). 1 with fewer
    than MIN_SCALE_LOOPS verified loops (MIT has none)."""
    from scipy.stats import chi2

    c = c2[verified & graph.kind_mask("loop")]
    if len(c) < MIN_SCALE_LOOPS:
        return 1.0
    return float(min(1.0, np.median(c) / chi2.median(tangent_dim(graph.dim))))


def _gaussian_spread(graph: PoseGraph, config: OptimizeConfig) -> float:
    """How far above the median of L chi2(d) values the largest stays with probability
    `residual_confidence`: the family-wise quantile over the median (13.3 for 785 loops in 2-D)."""
    from scipy.stats import chi2

    d = tangent_dim(graph.dim)
    return loop_threshold(graph, config.pcm.residual_confidence) / float(chi2.median(d))


def _robust_start(graph: PoseGraph) -> gtsam.Values:
    """Start of the robust rounds: odometry chaining (the trusted edges alone) when the graph
    has odometry, else the file poses. Not chordal: the relaxation is Gaussian, and wrong
    loops among the candidates would bend the start itself."""
    if graph.kind_mask("odometry").any():
        return build_values(graph, odometry_poses(graph))
    return build_values(graph)


def _global_check(
    graph: PoseGraph, pcm: PcmResult, config: OptimizeConfig
) -> tuple[np.ndarray, dict[int, str], gtsam.Values | None]:
    """Residual check of every loop against the estimate from the kept ones, in rounds.

    Round 0 keeps the odometry and the loops PCM verified in clusters; each round optimises
    the kept edges with a Cauchy kernel on the loops (a wrong loop that slipped through must
    not bend the estimate into agreeing with it), then keeps every loop, verified or not,
    whose residual chi2 with its own information passes `loop_threshold`; a loop that fails
    by less than INNOVATION_SCREEN times the threshold is tested again with the estimate's
    own uncertainty added (drift that the loops kept so far have not removed yet). A loop
    not kept is judged against an estimate without it, so it cannot pass by bending the
    estimate. Runs of kept loops (`pcm.loop_runs`, fewer than CORE_CLUSTER loops) are also
    judged in two folds against the estimate without each fold (`_judge_left_out`), so that
    a run of mutually consistent wrong loops cannot pass by holding the estimate itself. The
    rounds end when the kept set repeats. On a graph whose verified loops show residuals
    smaller than stated (`_p_scale` < 1), the rounds first run with the Cauchy kernel in
    real sigmas (width times sqrt(scale)), without the deleted-residual bans and with the
    kept core loops dropped only by the left-out run test, until the kept set settles (at
    most `rounds`), then go on from there as above (`rounds` more).

    Returns:
        (M,) edges kept, a reason per rejected loop id, and the last Cauchy estimate.
    """
    loops = graph.kind_mask("loop")
    thr = loop_threshold(graph, config.pcm.residual_confidence)
    size = pcm.cluster_size if pcm.cluster_size is not None else np.zeros(graph.n_edges, int)
    core = pcm.accepted & (~loops | (size >= CORE_CLUSTER))
    if not (core & loops).any():
        core = pcm.accepted.copy()
    # Everything outside the core must pass the residual tests; chance clusters of wrong
    # loops (three random loops near each other, common at 80 % wrong) are not trusted.
    outside = loops & ~core
    keep = core.copy()
    reasons: dict[int, str] = {}
    values = None
    c2 = np.zeros(graph.n_edges)
    c2_innov = np.full(graph.n_edges, np.inf)
    seen: list[np.ndarray] = []
    first, scale = True, 1.0
    banned = np.zeros(graph.n_edges, dtype=bool)
    c2_loo_all = np.full(graph.n_edges, np.nan)
    run_fail: dict[int, tuple[float, float]] = {}
    # Loops a left-out run test set aside: tested like the loops outside the core after.
    aside = np.zeros(graph.n_edges, dtype=bool)
    # gtsam applies the kernel to the norm of the whitened d-dim residual, whose typical
    # square is d. CAUCHY_K as it stands was measured on the 3-dof loops (manhattan, intel:
    # sqrt(d) wider kept 25 instead of 5 wrong loops of intel at 80 % clustered); 6-dof
    # loops get it scaled by sqrt(d / 3), so that a typical loop is weighted as a typical
    # 3-dof one (unscaled, true loops of the generated torus kept chi2 50, 10 at the optimum).
    k_loops = CAUCHY_K * math.sqrt(tangent_dim(graph.dim) / 3.0)
    k_stated, calibrated = k_loops, False
    rounds_left = max(config.pcm.rounds, 1)
    while rounds_left > 0:
        rounds_left -= 1
        work = graph.select_edges(keep)
        fg, index = build_factor_graph(work, robust=kernel("cauchy", k_loops))
        if values is None:
            values = _robust_start(work)
        try:
            result = gtsam.LevenbergMarquardtOptimizer(fg, values, _lm_params(config)).optimize()
        except RuntimeError as exc:
            raise GraphError(
                f"Levenberg-Marquardt failed in the PCM residual check: {exc}"
            ) from exc
        values = result
        T_w_x = extract_poses(graph, result)
        c2 = loop_chi2(graph, T_w_x)
        if first:
            scale = _p_scale(graph, c2, core)
            if scale < 1.0:
                # Calibrated rounds: the kernel in real sigmas, its width scaled by the
                # residual scale the verified loops show (`_p_scale`, the graph's own: 1
                # where the statement is honest, no constant fitted). With the stated
                # covariances ~100x too loose (manhattan, intel) every residual sits deep
                # inside the stated width, where Cauchy is least squares, and runs of
                # consistent wrong loops in the core pull the estimate onto themselves with
                # full weight (manhattan 80 % clustered seed 0: 3 wrong kept, 193 true lost,
                # 24 m). Real errors are heavier-tailed than one scale says (CSAIL, intel:
                # the narrow kernel leaves true loops unfitted), so these rounds only sort
                # the loops; the deleted-residual bans wait, and once the kept set settles
                # the rounds go on with the stated kernel from it.
                k_loops, calibrated = k_stated * math.sqrt(scale), True
        new_keep = ~loops | (c2 <= thr)
        # Loops that fail get the test with the estimate's uncertainty: every loop PCM could
        # not verify (no partner near both ends, like every loop of MIT: at an estimate that
        # only the odometry holds there, the residual says nothing without the drift's
        # uncertainty) and the narrow failures (drift the kept loops have not removed yet);
        # the closest first, fewer after the first round.
        screen = (c2 <= INNOVATION_SCREEN * thr) | outside | aside
        near = np.flatnonzero(loops & (c2 > thr) & screen)
        near = near[np.argsort(c2[near])][: MAX_INNOVATION_TESTS if first else MAX_LATER_TESTS]
        c2_innov[:] = np.inf
        if len(near):
            # Marginals from the Gaussian factors at the Cauchy estimate: the kernel's
            # reweighting does not give a covariance consistent with the edges' information.
            plain_fg, _ = build_factor_graph(work)
            c2_innov[near] = _innovation_chi2(
                graph, plain_fg, result, T_w_x, near, p_scale=scale
            )
            new_keep[near[c2_innov[near] <= thr]] = True
            plain = (plain_fg, result)
        else:
            plain = None
        if calibrated:
            # Kept core loops stay through the calibrated rounds unless their run fails the
            # left-out test below: true loops with heavy-tailed errors (KITTI 00's, chi2
            # ~100 in real sigmas) are not fitted under the narrow kernel.
            new_keep |= core & keep
        # Kept loops that stand out from the kept ones (chi2 above the median by more than a
        # Gaussian's family-wise quantile over its median would) get the deleted-residual
        # test: a wrong loop with tighter information than the graph's (or than a graph with
        # conservative covariances, like intel's) pulls the estimate onto itself, and only
        # Sigma - J P J^T (its own information in P) reveals it. Banned for good once failed.
        kept_loops = np.flatnonzero(loops & keep & new_keep)
        if len(kept_loops) >= MIN_SCALE_LOOPS and not calibrated:
            med = float(np.median(c2[kept_loops]))
            odd = kept_loops[c2[kept_loops] > med * _gaussian_spread(graph, config)]
            odd = odd[np.argsort(-c2[odd])][:MAX_LATER_TESTS]
            if len(odd):
                if plain is None:
                    plain = (build_factor_graph(work)[0], result)
                c2_loo = _innovation_chi2(graph, plain[0], plain[1], T_w_x, odd, leave_out=True)
                banned[odd[c2_loo > thr]] = True
                for r, v in zip(odd.tolist(), c2_loo.tolist(), strict=True):
                    c2_loo_all[r] = v
        # Leave runs out (RRR's clusters, Latif et al. 2013, judged against the estimate
        # of the others): a run of mutually consistent wrong loops (perceptual aliasing: one
        # stretch matched to another, keyframe after keyframe) bends the estimate onto
        # itself and hides: each member's own residual is small (manhattan: chi2 0.0-0.05,
        # below the true loops' median) and a member's deleted residual is masked by the
        # rest of its run. The kept runs are split into two folds (neighbouring runs in
        # different folds); each fold is judged, loop by loop and with the same tests as a
        # loop outside the kept set, against the estimate from everything but that fold.
        # A loop that fails is set aside for the next round, not banned.
        runs = [
            run
            for run in loop_runs(graph, np.flatnonzero(loops & keep & new_keep & ~banned), RUN_GAP)
            if len(run) < CORE_CLUSTER
        ]
        for fold in (runs[0::2], runs[1::2]):
            if not fold:
                continue
            rows_f = np.concatenate(fold)
            ok_f, c2_f, c2_fi = _judge_left_out(graph, keep & new_keep & ~banned, rows_f,
                                                result, k_loops, thr, scale, config)
            new_keep[rows_f[~ok_f]] = False
            aside[rows_f[~ok_f]] = True
            for r, v, w in zip(rows_f[~ok_f].tolist(), c2_f[~ok_f].tolist(),
                               c2_fi[~ok_f].tolist(), strict=True):
                run_fail[r] = (v, w)
        new_keep &= ~banned
        first = False
        logger.info(
            "PCM residual check: %d of %d loops pass (threshold chi2 %.3g)",
            int((new_keep & loops).sum()),
            int(loops.sum()),
            thr,
        )
        done = np.array_equal(new_keep, keep) or any(np.array_equal(new_keep, k) for k in seen)
        if calibrated and (done or rounds_left == 0):
            k_loops, calibrated = k_stated, False
            rounds_left, seen = max(config.pcm.rounds, 1), []
            keep = new_keep
            continue
        if done:
            keep = new_keep
            break
        seen.append(keep)
        keep = new_keep
    for r in np.flatnonzero(loops & ~keep).tolist():
        where = "verified by PCM" if pcm.accepted[r] else "not verified pairwise"
        if banned[r]:
            reasons[int(graph.edge_id[r])] = (
                f"deleted-residual chi2 {c2_loo_all[r]:.3g} > {thr:.3g}: the estimate bent to "
                f"fit it (chi2 {c2[r]:.3g} at the estimate with it); {where}"
            )
            continue
        if r in run_fail and c2[r] <= thr:
            v, w = run_fail[r]
            innov = f", {w:.3g} with the estimate's uncertainty" if math.isfinite(w) else ""
            reasons[int(graph.edge_id[r])] = (
                f"residual chi2 {v:.3g}{innov} > {thr:.3g} against the estimate without its "
                f"run of consistent loops (chi2 {c2[r]:.3g} with it); {where}"
            )
            continue
        extra = (
            f", {c2_innov[r]:.3g} with the estimate's uncertainty"
            if math.isfinite(c2_innov[r])
            else ""
        )
        reasons[int(graph.edge_id[r])] = (
            f"residual chi2 {c2[r]:.3g}{extra} > {thr:.3g} (chi2({tangent_dim(graph.dim)}) "
            f"at family-wise {config.pcm.residual_confidence:g}); {where}"
        )
    return keep, reasons, values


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
        # The same family-wise chi2 as the PCM residual check (gtsam compares 0.5 chi2); the
        # default (0.5 chi2 = 1) would call most true loops of a well-stated graph outliers.
        gnc.setInlierCostThresholds(0.5 * loop_threshold(work, config.pcm.residual_confidence))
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
        mode: "auto" (the lowest-cost of the others: `choose_start`), "file" (graph.T_w_x),
            "odometry" (compose the odometry edges along each chain from the chain's first
            pose) or "chordal" (gtsam lago / InitializePose3 on the pose factors: the graph's
            edges and gauge).

    Returns:
        Values for every vertex (and T_enu_w when the graph has GPS factors), keyed by
        `vertex_keys`.
    """
    fg, index = build_factor_graph(graph, with_gps=False)
    return choose_start(graph, mode, fg, index).values


def _initial(
    graph: PoseGraph,
    mode: InitKind,
    fg: gtsam.NonlinearFactorGraph | None,
    index: FactorIndex,
) -> gtsam.Values:
    """`choose_start(...).values` for the factor graph `fg` (with `index`) built from `graph`."""
    if fg is None:
        fg, index = build_factor_graph(graph, with_gps=False)
    return choose_start(graph, mode, fg, index).values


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
        return _relax(fg, planar)
    except (RuntimeError, IndexError, ValueError) as exc:
        # gtsam's initialisers raise std::out_of_range ("map::at", IndexError here) on graphs
        # they cannot relax, e.g. one without a spanning tree from the anchor.
        first = exc
    # InitializePose3 also refuses well-posed graphs whose information spans many decades (the
    # demo map: odometry rotation information up to 1e8 beside loop closures near 1e2;
    # "Indeterminate linear system" in its position step): the relaxation with unit
    # information (the unweighted chordal relaxation) is still a global start, and the
    # automatic choice compares it by its cost under the true information like any other.
    unit = replace(graph, information=np.broadcast_to(
        np.eye(info.shape[-1]), info.shape).copy())
    fg_unit, _ = build_factor_graph(unit, with_gps=False, keys=index.keys)
    try:
        values = _relax(fg_unit, planar)
    except (RuntimeError, IndexError, ValueError):
        raise GraphError(
            f"chordal initialisation failed ({type(first).__name__}: {first})") from first
    logger.info("chordal relaxation with the graph's information failed (%s); used unit "
                "information", " ".join(str(first).split("\n\n")[0].split()))
    return values


def _relax(fg: gtsam.NonlinearFactorGraph, planar: bool) -> gtsam.Values:
    """gtsam's chordal relaxation of `fg`: lago in 2-D, InitializePose3 in 3-D."""
    if planar:
        return gtsam.lago.initialize(fg)
    return gtsam.InitializePose3.initialize(fg)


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
