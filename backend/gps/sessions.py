"""GPS of several sessions in one pose graph: one ENU frame, one clock shift per session.

`fuse_gps` (backend.gps.fusion) fuses the GPS of one session and estimates its clock. A map
holds many sessions, each with its own clock (times of different sessions overlap) and its
own receiver clock shift, but one ENU frame: one T_enu_w variable for every session whose GPS
is fused. `fuse_sessions_gps` does that with the graph's single `GpsFactors` record: the
sessions' clocks are laid end to end on one virtual time axis (session s's keyframe times and
its fixes shifted by the same amount, with a gap between sessions), so that each fix is
interpolated between keyframes of its own session only.

Parts of the graph that no odometry or closure connects (sessions without closures to the
others, tracking segments after a loss) are joined through GPS: each part with fixes is first
moved into the frame of the first part with fixes (the anchor, which keeps the map's gauge)
by a rigid fit of its poses to its fixes, its gauge prior is made weak, and the joint
optimisation places it by its fixes. A fix between two parts (in a tracking gap) is not used.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from backend.evaluation.metrics import umeyama
from backend.gps.readers import GpsFixes
from backend.graph.gtsam_convert import gps_brackets
from backend.graph.optimize import OptimizeConfig, optimize
from backend.graph.posegraph import GPS_HUBER_K, GpsFactors, PoseGraph
from fabslam.core.errors import GpsError, GraphError
from fabslam.core.geometry import inverse, make_pose, transform_points

logger = logging.getLogger(__name__)

# Gap between two sessions on the virtual time axis (s): longer than any clock shift searched
# (fuse_gps searches +-2 s around its alignment), so no fix can fall between two sessions.
SESSION_GAP_S = 1.0e4

# A part needs this many fixes inside its keyframes' span to be placed by GPS: 3 points fix a
# rigid transform; fewer leave it in its own frame.
MIN_FIXES = 3

# Rigid pre-alignment of a part: fixes whose residual exceeds max(this, 3 x median) are
# multipath outliers (the town simulates 15-50 m jumps; real standalone GPS errs by ~3 m).
PREALIGN_OUTLIER_M = 5.0


@dataclass(frozen=True)
class SessionsGpsFusion:
    """What `fuse_sessions_gps` estimated.

    Attributes:
        graph: the input graph with the fused poses (same edges; priors of moved parts moved
            with them).
        T_enu_w: (4, 4) pose of the anchor part's frame in the common ENU frame.
        fused: sessions whose fixes became factors (one frame together).
        joined_by_gps: of those, sessions outside the anchor part (placed by GPS alone).
        n_fixes: per fused session, fixes that became factors.
        rmse_m: per fused session, RMS 3-D residual of its fixes after fusion (m).
        final_error: the fused optimisation's cost.
    """

    graph: PoseGraph
    T_enu_w: np.ndarray
    fused: tuple[int, ...]
    joined_by_gps: tuple[int, ...]
    n_fixes: dict[int, int]
    rmse_m: dict[int, float]
    final_error: float


# Grid step of the wide clock search (s): at driving speeds (~10 m/s) 0.1 s is ~1 m, below
# the GPS noise; `fuse_gps` then refines around the best value by the fused cost.
WIDE_OFFSET_STEP_S = 0.1

# Below this many seconds of possible shifts the default search of `align_gps` (+-2 s) covers
# them.
WIDE_SEARCH_MIN_S = 4.0


def covering_offsets(
    t_traj: np.ndarray, p_traj: np.ndarray, fixes: GpsFixes, step: float = WIDE_OFFSET_STEP_S,
) -> np.ndarray | None:
    """Candidate clock offsets (`align_gps`'s convention: relative to starting both logs
    together) for a session that may start inside a longer GPS log.

    Every shift at which the log covers the whole session (+-2 s) is tried by a 3-D rigid
    alignment (`align_gps` in 3-D mode: its 2-D mode takes the ground plane's orientation from
    the middle offset, which is wrong at a wrong shift); the result is `align_gps`'s default
    +-2 s grid around the best one, for the 2-D alignment and the fused refinement.

    Args:
        t_traj: (M,) session times (s, increasing), M >= 2.
        p_traj: (M, 3) positions at those times in the session's frame (m).
        fixes: the GPS fixes.
        step: grid step of the wide search (s).

    Returns:
        (K,) offsets, or None when the log is not longer than the session by
        WIDE_SEARCH_MIN_S (the default search then applies).
    """
    from backend.gps.align import align_gps, offset_grid

    slack = (float(fixes.t[-1]) - float(fixes.t[0])) - (float(t_traj[-1]) - float(t_traj[0]))
    if slack < WIDE_SEARCH_MIN_S:
        return None
    # shift = t_traj[0] - t_gps[0] + offset; the log covers the session for offsets in
    # [-slack, 0]; 2 s on both sides for a log that starts or ends a little inside it.
    wide = offset_grid(-slack - 2.0, 2.0 + step / 2, step)
    best = align_gps(t_traj, p_traj, fixes, mode="3d", offsets=wide).offset_s
    return offset_grid(best - 2.0, best + 2.0, 0.01)


def graph_parts(graph: PoseGraph) -> np.ndarray:
    """(N,) connected-part label of every vertex under odometry and loop edges."""
    joins = graph.kind_mask("odometry") | graph.kind_mask("loop")
    n = graph.n_vertices
    adjacency = coo_matrix(
        (np.ones(int(joins.sum())), (graph.edge_a[joins], graph.edge_b[joins])), shape=(n, n)
    )
    return connected_components(adjacency, directed=False)[1]


def _virtual_times(graph: PoseGraph) -> tuple[np.ndarray, dict[int, float]]:
    """(N,) vertex times with the sessions laid end to end, and each session's time shift."""
    assert graph.t is not None
    t = graph.t.copy()
    shift: dict[int, float] = {}
    base = 0.0
    for s in np.unique(graph.sessions).tolist():
        rows = graph.sessions == s
        t0, t1 = float(graph.t[rows].min()), float(graph.t[rows].max())
        shift[s] = base - t0
        t[rows] += shift[s]
        base += (t1 - t0) + SESSION_GAP_S
    return t, shift


def _fit_enu(p_w: np.ndarray, p_enu: np.ndarray) -> np.ndarray:
    """Rigid T_enu_w of matched positions, refitted once without the outliers."""
    R, t, _ = umeyama(p_w, p_enu, with_scale=False)
    T = make_pose(R, t)
    r = np.linalg.norm(transform_points(T, p_w) - p_enu, axis=1)
    keep = r <= max(PREALIGN_OUTLIER_M, 3.0 * float(np.median(r)))
    if keep.sum() >= MIN_FIXES and not keep.all():
        R, t, _ = umeyama(p_w[keep], p_enu[keep], with_scale=False)
        T = make_pose(R, t)
    return T


def fuse_sessions_gps(
    graph: PoseGraph,
    fixes: Mapping[int, GpsFactors],
    weak_information: np.ndarray,
    huber_k: float = GPS_HUBER_K,
    max_iters: int = 100,
) -> SessionsGpsFusion:
    """Fuse the GPS of several sessions into one multi-session pose graph (one T_enu_w).

    The graph's loop closures must have been judged already (pass only the accepted ones):
    as in `fuse_gps`, GPS must not decide which closures are right.

    Args:
        graph: a 3-D pose graph with vertex times (each session's own clock), gauge priors
            (one tight prior per connected part, as `fabslam.app.pipeline.regauge` sets).
        fixes: session -> its fixes in the common ENU frame with its clock shift
            (`GpsFactors.clock_offset_s`: keyframe time minus receiver time; its huber_k is
            not used, `huber_k` is).
        weak_information: (6, 6) information given to the gauge priors of the parts placed
            by GPS (their tight prior would hold them where they were).
        huber_k: Huber threshold of the GPS factors (sigmas of the 3-D residual norm).
        max_iters: LM iteration limit.

    Returns:
        The fused poses, T_enu_w and per-session GPS figures.

    Raises:
        GpsError: no part of the graph has MIN_FIXES fixes inside its keyframes' time span.
        GraphError: not a 3-D graph with vertex times; OptimizationDivergedError.
    """
    if graph.dim != 3 or graph.t is None:
        raise GraphError("fuse_sessions_gps needs a 3-D pose graph with vertex times")
    t_virtual, shift = _virtual_times(graph)
    parts = graph_parts(graph)
    # Every session's fixes inside its own keyframes' span, on the virtual time axis.
    t_l, p_l, s_l = [], [], []
    for s, f in sorted(fixes.items()):
        rows = graph.sessions == s
        if not rows.any():
            continue
        tq = f.t + f.clock_offset_s + shift[s]
        inside = (tq >= t_virtual[rows].min()) & (tq <= t_virtual[rows].max())
        t_l.append(tq[inside])
        p_l.append(f.p_enu[inside])
        s_l.append(f.sigma_m[inside])
    if not t_l or not sum(len(t) for t in t_l):
        raise GpsError("no session has GPS fixes inside its keyframes' time span")
    t_all, p_all, sig_all = (np.concatenate(x) for x in (t_l, p_l, s_l))
    order = np.argsort(t_all)
    t_all, p_all, sig_all = t_all[order], p_all[order], sig_all[order]
    timed = dataclasses.replace(graph, t=t_virtual)
    fix, row_i, row_j, alpha = gps_brackets(timed.with_gps(t_virtual,
                                                           GpsFactors(t_all, p_all, sig_all)))
    # A fix between two tracking segments (no odometry across the gap) belongs to neither.
    same = parts[row_i] == parts[row_j]
    fix, row_i, row_j, alpha = fix[same], row_i[same], row_j[same], alpha[same]
    fix_part = parts[row_i]
    counts = np.bincount(fix_part, minlength=int(parts.max()) + 1)
    placed = counts >= MIN_FIXES
    if not placed.any():
        raise GpsError(f"no part of the map has {MIN_FIXES} GPS fixes inside its keyframes' "
                       "time span")
    keep = placed[fix_part]
    fix, row_i, row_j, alpha, fix_part = (x[keep] for x in (fix, row_i, row_j, alpha, fix_part))

    def positions(poses: np.ndarray, mask: np.ndarray) -> np.ndarray:
        a = alpha[mask, None]
        return (1.0 - a) * poses[row_i[mask], :3, 3] + a * poses[row_j[mask], :3, 3]

    # Parts in the order of their first vertex: the first with fixes keeps its gauge.
    gps_parts = sorted(np.unique(fix_part).tolist(),
                       key=lambda q: int(np.flatnonzero(parts == q)[0]))
    anchor = gps_parts[0]
    T = graph.T_w_x.copy()
    on_anchor = fix_part == anchor
    T_enu_anchor = _fit_enu(positions(T, on_anchor), p_all[fix[on_anchor]])
    info = graph.information.copy()
    T_ab = graph.T_a_b.copy()
    priors = np.flatnonzero(graph.kind_mask("prior"))
    for q in gps_parts[1:]:
        mine = fix_part == q
        move = inverse(T_enu_anchor) @ _fit_enu(positions(T, mine), p_all[fix[mine]])
        rows = np.flatnonzero(parts == q)
        T[rows] = move @ T[rows]
        held = priors[np.isin(graph.edge_a[priors], rows)]
        T_ab[held] = move @ T_ab[held]
        info[held] = weak_information
    used = np.zeros(len(t_all), dtype=bool)
    used[fix] = True
    work = dataclasses.replace(graph, information=info, T_a_b=T_ab).with_poses(T).with_gps(
        t_virtual, GpsFactors(t_all[used], p_all[used], sig_all[used], 0.0, huber_k))
    result = optimize(work, OptimizeConfig(init="file", max_iters=max_iters))
    assert result.T_enu_w is not None  # estimated whenever the graph has GPS factors
    poses = result.graph.T_w_x
    res = np.linalg.norm(
        transform_points(result.T_enu_w, positions(poses, np.ones(len(fix), bool)))
        - p_all[fix], axis=1)
    fix_session = graph.sessions[row_i]
    fused_sessions = sorted(int(x) for x in np.unique(fix_session))
    n_fixes = {s: int(np.sum(fix_session == s)) for s in fused_sessions}
    rmse = {s: float(np.sqrt(np.mean(res[fix_session == s] ** 2))) for s in fused_sessions}
    joined = tuple(s for s in fused_sessions if not np.any(fix_part[fix_session == s] == anchor))
    logger.info("GPS of sessions %s fused in one ENU frame (%s joined by GPS)", fused_sessions,
                list(joined) or "none")
    out = dataclasses.replace(graph, information=info, T_a_b=T_ab).with_poses(poses)
    return SessionsGpsFusion(out, result.T_enu_w, tuple(fused_sessions), joined, n_fixes, rmse,
                             result.final_error)
