"""Wrong loop closures: GNC with truncated least squares (`_gnc`) and the residual rounds
after the PCM pre-filter (`_global_check`, with the left-out tests of `_judge_left_out` and
the innovation tests of `_innovation_chi2`), then the gross check of the kept loops against
the verified loops' own tail (`_gross_check`) and the readmission of lone loops
(`_readmit`).

Cohesion (over 550 lines, one piece): the stages after PCM share one estimate, its marginal
queries (`_innovation_chi2`), the threshold and the residual scales (`_p_scale`,
`_tail_scale`); each stage's reasons are written by `_global_check`."""

from __future__ import annotations

import logging
import math

import gtsam
import numpy as np

from backend.graph.chi2 import chi2_median, chi2_ppf
from backend.graph.gtsam_convert import (
    FactorIndex,
    build_factor_graph,
    build_values,
    component_labels,
    extract_poses,
    kernel,
    vertex_keys,
)
from backend.graph.optimize.consistency import _gaussian_spread, loop_chi2, loop_threshold
from backend.graph.optimize.lm import _lm_params
from backend.graph.optimize.records import CAUCHY_K, OptimizeConfig
from backend.graph.pcm import PcmResult, adjoint, loop_runs, se_log
from backend.graph.posegraph import PoseGraph, odometry_poses, tangent_dim
from fabslam.core.errors import GraphError
from fabslam.core.geometry import inverse
from fabslam.core.linalg import STRICT, is_positive_definite

logger = logging.getLogger(__name__)

# Weight below which GNC has turned a loop off (TLS weights end at 0 or 1).
GNC_OUTLIER_WEIGHT = 0.5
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
# training cases); seed 1 and the other families are held out. A run of CORE_CLUSTER loops
# or more is left out only while it holds fewer than half of the kept loops: what remains
# without a majority run may be the odometry alone (sphere2500's 2,450 loops form one run),
# and the majority is what the others are judged against (the median's breakdown point, as
# in `_p_scale`). Chance runs of wrong loops are not always shorter than CORE_CLUSTER:
# manhattan 80 % clustered seed 2 drew two groups of 5 overlapping at both ends, a run of 10
# that was never left out (10 wrong kept, 60 true lost, 35.5 m). The cost: on sphere2500 80 %
# clustered seed 1 the kept set then does not settle (35 LM calls, rounds to the limit,
# 41 s of CPU against 4 calls, 9 s; same verdicts); leaving out only the runs that are a
# whole PCM cluster by themselves instead lost 71 true loops there.
RUN_GAP = 2


def _checked_lm(fg: gtsam.NonlinearFactorGraph, values: gtsam.Values,
                config: OptimizeConfig) -> gtsam.Values:
    """Levenberg-Marquardt from `values` with the run's parameters; gtsam's failure as the
    project's GraphError (every re-optimisation of the PCM residual check goes through here).
    """
    try:
        return gtsam.LevenbergMarquardtOptimizer(fg, values, _lm_params(config)).optimize()
    except RuntimeError as exc:
        raise GraphError(f"Levenberg-Marquardt failed in the PCM residual check: {exc}") from exc


def _refit(graph: PoseGraph, keep: np.ndarray, values: gtsam.Values, k_loops: float,
           config: OptimizeConfig) -> gtsam.Values:
    """The estimate of the edges `keep` (M,) by `_checked_lm` from `values`, with the Cauchy
    kernel `k_loops` on the loops: the re-optimisation after the kept set changed."""
    fg, _ = build_factor_graph(graph.select_edges(keep), robust=kernel("cauchy", k_loops))
    return _checked_lm(fg, values, config)


def _scale_sample(pool: np.ndarray) -> np.ndarray:
    """Up to SCALE_SAMPLE rows of `pool` (kept verified loops), evenly spaced along it: the
    loops whose deleted residuals set a tail scale (`_tail_scale`)."""
    return pool[:: max(1, -(-len(pool) // SCALE_SAMPLE))]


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


def _not_bridging(graph: PoseGraph, kept: np.ndarray, fold: list[np.ndarray]) -> list[np.ndarray]:
    """The runs of `fold` that can be left out together without cutting the kept graph in
    more parts than it has.

    A run that is the only link between two parts (a session joined to the map by one
    revisit) has nothing to be judged against: without it one part is held only by its weak
    prior (`fabslam.app.loopclosing.regauge`), its estimate is that of no link at all, and
    gtsam's marginals of such a part fail (an 8-session map of the batch benchmark, once
    runs of 10 loops or more were left out too). Such runs stay kept, as PCM judged them:
    every run with a loop across two parts of the graph without the fold goes back, until
    the rest leaves the graph in as many parts as it had.
    """
    n_parts, _ = component_labels(graph, np.flatnonzero(kept))
    out = list(fold)
    while out:
        without = kept.copy()
        without[np.concatenate(out)] = False
        n, label = component_labels(graph, np.flatnonzero(without))
        if n <= n_parts:
            break
        out = [run for run in out
               if np.all(label[graph.edge_a[run]] == label[graph.edge_b[run]])]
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
) -> tuple[np.ndarray, np.ndarray, np.ndarray, gtsam.Values]:
    """Test the loops `rows` against the estimate from the kept edges without them.

    As a loop outside the kept set is tested in `_global_check`: LM (Cauchy kernel on the
    loops, from `values`) on `kept` minus `rows`, then the residual chi2 of each loop with
    its own information against `thr`; a loop that fails gets the test with the estimate's
    uncertainty (scaled by `p_scale`) added, the closest MAX_INNOVATION_TESTS of them.

    Returns:
        (K,) passed, (K,) residual chi2, (K,) chi2 with the uncertainty (inf: not tested),
        and the estimate without `rows`.
    """
    without = kept.copy()
    without[rows] = False
    work = graph.select_edges(without)
    fg, _ = build_factor_graph(work, robust=kernel("cauchy", k_loops))
    result = _checked_lm(fg, values, config)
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
    return ok, c2, c2_innov, result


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
    c = c2[verified & graph.kind_mask("loop")]
    if len(c) < MIN_SCALE_LOOPS:
        return 1.0
    return float(min(1.0, np.median(c) / chi2_median(tangent_dim(graph.dim))))


# The upper quantile of the deleted residuals that sets the scale of `_readmit`: real loop
# errors are heavier-tailed than one Gaussian scale says (intel's verified loops: largest
# deleted chi2 36x their median, a Gaussian's 13x), so the median (`_p_scale`) is tighter
# than the true loops' tail; the 0.99 quantile matched to chi2(d)'s covers it (largest true
# deleted chi2 below thr x scale at the outlier-free optima of manhattan, intel and kitti_00
# cut to 2,500 poses: 0.36 < 0.59, 1.44 < 1.95, 2.31 < 4.2); the cap keeps it stated.
TAIL_QUANTILE = 0.99
# Kept verified loops whose deleted-residual chi2 sets the scale of `_readmit` (its
# TAIL_QUANTILE): 5 marginal queries of MARGINAL_CHUNK edges, ~1 s of CPU on sphere2500.
SCALE_SAMPLE = 100
# How far beyond that tail scale (x the residual test's threshold) a kept loop's deleted
# residual must lie for `_gross_check` to reject it. Chosen on the shared graphs (no wrong
# loops; their largest ratio of deleted chi2 to thr x tail scale among the outstanding kept
# loops: parking-garage 3.72, kitti_00 3.70 (its 3370-2425), intel 2.26, sphere2500 0.67,
# CSAIL 0.66; MIT has too few verified loops) and the wrong loops kept on the design cases
# (seeds 0-3): manhattan 50 % random seed 3 15.0 (90-186, 0.75 m of RMSE), 80 % seed 2 27.4,
# 11.0 and 5.6, intel 50 % seed 1 6.5 (1596-182, 0.20 m). 5 lies between, only 1.34x above
# the largest true loop's.
GROSS_FACTOR = 5.0
# Loops `_gross_check` rejects at most (one LM and one marginal query each; the design cases
# kept up to 3 wrong loops).
MAX_GROSS_STEPS = 5


def _readmit(
    graph: PoseGraph,
    keep: np.ndarray,
    candidates: np.ndarray,
    verified: np.ndarray,
    values: gtsam.Values,
    thr: float,
) -> np.ndarray:
    """The loops of `candidates` (rejected, edge rows) whose innovation chi2 against the
    estimate `values` of the kept edges passes at the scale that the kept verified loops'
    own innovations show.

    The residual rounds scale only the estimate's covariance by `_p_scale` (the median of
    the loop residuals at the estimate, where each loop is fitted): a lone true loop that
    closes a long drift, kitti_00's 2455-400 (no neighbour, 2,055 odometry steps), fails
    there (chi2 94 against 23.1; 1.27 as stated) and the map is 2.9 m off without it. Here
    both Sigma and J P J^T are scaled by the TAIL_QUANTILE of the deleted-residual chi2 of
    up to SCALE_SAMPLE kept verified loops (the same statistic: the innovation of each
    against the estimate without it) over chi2(d)'s, capped at 1.

    Returns:
        (M,) edges kept, the readmitted loops added.
    """
    pool = np.flatnonzero(graph.kind_mask("loop") & keep & verified)
    if not len(candidates) or len(pool) < MIN_SCALE_LOOPS:
        return keep
    sample = _scale_sample(pool)
    work = graph.select_edges(keep)
    plain_fg, _ = build_factor_graph(work)
    T_w_x = extract_poses(graph, values)
    c = _innovation_chi2(graph, plain_fg, values, T_w_x, candidates)
    if not (c <= thr).any():
        # None passes even as stated (scale 1, the loosest): the sample's marginals are
        # not needed (2.5 s of CPU on sphere2500 50 % random, 20 % of the case).
        return keep
    deleted = _innovation_chi2(graph, plain_fg, values, T_w_x, sample, leave_out=True)
    scale = _tail_scale(deleted, graph.dim)
    ok = candidates[c <= thr * scale]
    logger.info("PCM readmission: %d of %d rejected loops pass at scale %.3g of stated",
                len(ok), len(candidates), scale)
    if not len(ok):
        return keep
    keep = keep.copy()
    keep[ok] = True
    return keep


def _tail_scale(deleted: np.ndarray, dim: int) -> float:
    """The scale of the true loops' deleted residuals: the TAIL_QUANTILE of `deleted` (the
    deleted-residual chi2 of kept verified loops) over chi2(d)'s, capped at 1 (the stated
    model); 1 with fewer than MIN_SCALE_LOOPS finite values."""
    q_stated = chi2_ppf(TAIL_QUANTILE, tangent_dim(dim))
    finite = deleted[np.isfinite(deleted)]
    if len(finite) < MIN_SCALE_LOOPS:
        return 1.0
    return min(1.0, float(np.quantile(finite, TAIL_QUANTILE)) / q_stated)


def _gross_check(
    graph: PoseGraph,
    keep: np.ndarray,
    verified: np.ndarray,
    values: gtsam.Values,
    thr: float,
    k_loops: float,
    config: OptimizeConfig,
) -> tuple[np.ndarray, dict[int, tuple[float, float]], gtsam.Values]:
    """Kept loops whose deleted residual is far outside the true loops' own tail, rejected
    one at a time.

    At the estimate `values` of the kept edges, the kept loops that stand out (chi2 above
    the median of the kept ones by more than a Gaussian's family-wise spread, as the
    deleted-residual bans of the rounds pick them; the MAX_LATER_TESTS largest) get the
    deleted-residual chi2 (stated model, Sigma - J P J^T) beside up to SCALE_SAMPLE kept
    verified loops. A wrong loop inside a revisit, between stretches that the true loops
    there fix to a few centimetres, passes the stated test (the stated covariances let the
    estimate bend to it) but sits far beyond every true loop's tail: the loop whose value
    exceeds the cut thr x GROSS_FACTOR x the sample's tail scale (`_tail_scale`, from the
    first pass) by the most is rejected, LM (Cauchy kernel `k_loops`) runs without it, and
    the test is repeated, at most MAX_GROSS_STEPS times. One at a time (Baarda's data
    snooping): a wrong loop bends its true neighbours' residuals too (all those above the
    cut at once lost 1-4 true loops of a 4-lap synthetic graph with one wrong loop).

    Returns:
        (M,) edges kept, per rejected row (deleted chi2, cut), and the estimate.
    """
    loops = graph.kind_mask("loop")
    gross: dict[int, tuple[float, float]] = {}
    cut = math.inf
    for _ in range(MAX_GROSS_STEPS):
        kept = np.flatnonzero(loops & keep)
        pool = np.flatnonzero(loops & keep & verified)
        if len(kept) < MIN_SCALE_LOOPS or len(pool) < MIN_SCALE_LOOPS:
            break
        T_w_x = extract_poses(graph, values)
        c2 = loop_chi2(graph, T_w_x)
        odd = kept[c2[kept] > float(np.median(c2[kept])) * _gaussian_spread(graph, config)]
        odd = odd[np.argsort(-c2[odd])][:MAX_LATER_TESTS]
        if not len(odd):
            break
        sample = _scale_sample(pool)
        work = graph.select_edges(keep)
        plain_fg, _ = build_factor_graph(work)
        # One set of marginals for the candidates and the sample (the sample only first).
        rows = np.r_[odd, sample] if math.isinf(cut) else odd
        deleted = _innovation_chi2(graph, plain_fg, values, T_w_x, rows, leave_out=True)
        d_odd = deleted[: len(odd)]
        if math.isinf(cut):
            d_sample = deleted[len(odd) :]
            cut = thr * GROSS_FACTOR * _tail_scale(d_sample[~np.isin(sample, odd)], graph.dim)
        worst = int(np.argmax(d_odd))
        if not d_odd[worst] > cut:
            break
        r = int(odd[worst])
        gross[r] = (float(d_odd[worst]), cut)
        keep = keep.copy()
        keep[r] = False
        logger.info("PCM gross check: loop %d rejected (deleted chi2 %.3g > cut %.3g)",
                    int(graph.edge_id[r]), d_odd[worst], cut)
        values = _refit(graph, keep, values, k_loops, config)
    return keep, gross, values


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
    fold_values: list[gtsam.Values] = []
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
        elif fold_values:
            # The lowest-cost start among the last estimate and those without each fold: when
            # a fold's runs were set aside, the estimate without them is the closer one
            # (manhattan 80 % clustered seed 0: the second round's LM took 50 iterations,
            # 2.2 s of CPU, from the estimate that the set-aside runs had bent).
            values = min([values, *fold_values], key=fg.error)
        fold_values = []
        result = _checked_lm(fg, values, config)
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
        # Every run but a majority one (RUN_GAP).
        judged = np.flatnonzero(loops & keep & new_keep & ~banned)
        runs = [
            run
            for run in loop_runs(graph, judged, RUN_GAP)
            if len(run) < CORE_CLUSTER or 2 * len(run) < len(judged)
        ]
        for fold in (runs[0::2], runs[1::2]):
            fold = _not_bridging(graph, keep & new_keep & ~banned, fold)
            if not fold:
                continue
            rows_f = np.concatenate(fold)
            ok_f, c2_f, c2_fi, est_f = _judge_left_out(graph, keep & new_keep & ~banned, rows_f,
                                                       result, k_loops, thr, scale, config)
            if not ok_f.all():
                fold_values.append(est_f)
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
    assert values is not None  # at least one round ran
    # Loops left out only by the innovation test of the last round (not banned, not set aside
    # by a run test, not verified pairwise): tried again at their own calibrated scale.
    # With the estimate's covariance scaled by `scale` <= 1 the innovation chi2 is at most
    # 1 / scale times the stated one: scale x c2_innov above thr fails even as stated.
    keep, gross, values = _gross_check(graph, keep, pcm.accepted, values, thr, k_loops,
                                       config)
    lone = loops & ~keep & ~pcm.accepted & ~banned & (scale * c2_innov <= thr)
    lone[list(run_fail)] = False
    cand = np.flatnonzero(lone)
    cand = cand[np.argsort(c2_innov[cand])][:MAX_LATER_TESTS]
    readmitted = _readmit(graph, keep, cand, pcm.accepted, values, thr)
    if readmitted is not keep:
        keep = readmitted
        values = _refit(graph, keep, values, k_loops, config)
    for r in np.flatnonzero(loops & ~keep).tolist():
        where = "verified by PCM" if pcm.accepted[r] else "not verified pairwise"
        if r in gross:
            v, cut = gross[r]
            reasons[int(graph.edge_id[r])] = (
                f"deleted-residual chi2 {v:.3g} > {cut:.3g}: {GROSS_FACTOR:g}x the threshold "
                f"at the tail scale of the verified loops' own deleted residuals; {where}"
            )
            continue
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
