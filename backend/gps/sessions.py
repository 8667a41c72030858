"""GPS of several sessions in one pose graph: one ENU frame, one clock shift per session.

`fuse_gps` (backend.gps.fusion) fuses the GPS of one session and estimates its clock. A map
holds many sessions, each with its own clock (times of different sessions overlap) and its
own receiver clock shift, but one ENU frame: one T_enu_w variable for every session whose GPS
is fused. `fuse_sessions_gps` does that with the graph's single `GpsFactors` record: the
sessions' clocks are laid end to end on one virtual time axis (session s's keyframe times and
its fixes shifted by the same amount, with a gap between sessions), so that each fix is
interpolated between keyframes of its own session only.

Parts of the graph that no odometry or closure connects (sessions without closures to the
others) are joined through GPS: each part with fixes is first moved into the frame of the
first part with fixes (the anchor, which keeps the map's gauge) by a rigid fit of its poses to
its fixes, its gauge prior is made weak, and the joint optimisation places it by its fixes.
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
from backend.graph.gtsam_convert import gps_positions_w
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
        GpsError: no session has MIN_FIXES fixes inside its keyframes' time span.
        GraphError: not a 3-D graph with vertex times; OptimizationDivergedError.
    """
    if graph.dim != 3 or graph.t is None:
        raise GraphError("fuse_sessions_gps needs a 3-D pose graph with vertex times")
    t_virtual, shift = _virtual_times(graph)
    parts = graph_parts(graph)
    T = graph.T_w_x.copy()
    # Fixes of each session inside its own keyframes' span, on the virtual axis.
    chosen: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    for s, f in sorted(fixes.items()):
        rows = graph.sessions == s
        if not rows.any():
            continue
        tq = f.t + f.clock_offset_s + shift[s]
        inside = (tq >= t_virtual[rows].min()) & (tq <= t_virtual[rows].max())
        if inside.sum() >= MIN_FIXES:
            chosen[s] = (tq[inside], f.p_enu[inside], f.sigma_m[inside])
        else:
            logger.warning("session %d: only %d GPS fixes inside its time span; not fused", s,
                           int(inside.sum()))
    if not chosen:
        raise GpsError(f"no session has {MIN_FIXES} GPS fixes inside its keyframes' time span")

    def session_graph(sessions: list[int], poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions (K, 3) in w interpolated at those sessions' fixes, and the fixes."""
        t_all = np.concatenate([chosen[s][0] for s in sessions])
        p_all = np.concatenate([chosen[s][1] for s in sessions])
        order = np.argsort(t_all)
        g = dataclasses.replace(graph, t=t_virtual).with_poses(poses).with_gps(
            t_virtual, GpsFactors(t_all[order], p_all[order], np.ones(len(order))))
        fix, p_w = gps_positions_w(g, poses)
        return p_w, p_all[order][fix]

    part_of = {s: int(parts[np.flatnonzero(graph.sessions == s)[0]]) for s in chosen}
    gps_parts = sorted(set(part_of.values()), key=lambda p: int(np.flatnonzero(parts == p)[0]))
    anchor = gps_parts[0]
    anchor_sessions = [s for s in chosen if part_of[s] == anchor]
    T_enu_anchor = _fit_enu(*session_graph(anchor_sessions, T))
    info = graph.information.copy()
    T_ab = graph.T_a_b.copy()
    priors = np.flatnonzero(graph.kind_mask("prior"))
    for p in gps_parts[1:]:
        members = [s for s in chosen if part_of[s] == p]
        T_enu_part = _fit_enu(*session_graph(members, T))
        move = inverse(T_enu_anchor) @ T_enu_part
        rows = np.flatnonzero(parts == p)
        T[rows] = move @ T[rows]
        mine = priors[np.isin(graph.edge_a[priors], rows)]
        T_ab[mine] = move @ T_ab[mine]
        info[mine] = weak_information
    fused_sessions = sorted(chosen)
    t_all = np.concatenate([chosen[s][0] for s in fused_sessions])
    p_all = np.concatenate([chosen[s][1] for s in fused_sessions])
    sig_all = np.concatenate([chosen[s][2] for s in fused_sessions])
    order = np.argsort(t_all)
    work = dataclasses.replace(graph, information=info, T_a_b=T_ab).with_poses(T).with_gps(
        t_virtual, GpsFactors(t_all[order], p_all[order], sig_all[order], 0.0, huber_k))
    result = optimize(work, OptimizeConfig(init="file", max_iters=max_iters))
    assert result.T_enu_w is not None  # estimated whenever the graph has GPS factors
    poses = result.graph.T_w_x
    n_fixes, rmse = {}, {}
    for s in fused_sessions:
        p_w, p_enu = session_graph([s], poses)
        res = np.linalg.norm(transform_points(result.T_enu_w, p_w) - p_enu, axis=1)
        n_fixes[s] = len(res)
        rmse[s] = float(np.sqrt(np.mean(res**2)))
    joined = tuple(s for s in fused_sessions if part_of[s] != anchor)
    logger.info("GPS of sessions %s fused in one ENU frame (%s joined by GPS)", fused_sessions,
                list(joined) or "none")
    out = dataclasses.replace(graph, information=info, T_a_b=T_ab).with_poses(poses)
    return SessionsGpsFusion(out, result.T_enu_w, tuple(fused_sessions), joined, n_fixes, rmse,
                             result.final_error)
