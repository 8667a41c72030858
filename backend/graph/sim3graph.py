"""Sim(3) pose graphs: the graph of a monocular run, whose scale drifts along the trajectory.

A monocular VO measures every relative motion in its current unit of length, and that unit
drifts. An SE(3) graph cannot absorb a loop closure that finds the two ends at different
scales; a Sim(3) graph can: each keyframe carries a scale, odometry states that consecutive
keyframes share it (to the VO's scale uncertainty), and a closure measured with its scale
ratio spreads the correction over the loop (Strasdat et al. 2010, ORB-SLAM's essential-graph
step). With GPS (`optimize_sim3_gps`) the fixes' position factors on the keyframes make it
metric and pull the scale drift back between them.

Cohesion (over 550 lines, one piece): the `SimPoseGraph` record and its optimisations, with
loops and with GPS factors, which share its conventions, keys and gtsam conversion.

Conventions (`fabslam.core.sim3`):
    * Vertex poses ``S_w_x`` (N, 4, 4) = ``[[s R, t], [0, 1]]``: p_w = s R p_x + t, with x's
      points in x's own (VO) unit. The rigid pose of keyframe x in the map is
      ``sim_rigid(S_w_x)``; its scale ``s`` is the map units per unit of keyframe x.
    * Edge measurements ``S_a_b`` (vertex b in vertex a's frame and unit; a prior edge
      has a == b and holds S_w_a).
    * Information matrices (M, 7, 7) in gtsam ``Similarity3`` tangent order
      ``(rx, ry, rz, tx, ty, tz, log s)`` for the right perturbation S * Exp(xi); the error of
      an edge is ``Log(Z^-1 S_a^-1 S_b)`` (gtsam's BetweenFactorSimilarity3).
    * Keys ``(session, index)`` as in `backend.graph.posegraph`.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import cast

import numpy as np

from backend.graph.chi2 import chi2_ppf
from backend.graph.posegraph import (
    EDGE_KINDS,
    MAX_SESSIONS,
    Edge,
    EdgeKind,
    GpsFactors,
    GraphRecords,
    Key,
    PoseGraph,
    check_information,
)
from fabslam.core.errors import ConfigError, GraphError
from fabslam.core.sim3 import (
    SIM3_DIM,
    check_similarities,
    sim_from_pose,
    sim_inverse,
    sim_log,
    sim_rigid,
    sim_scale,
)

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class SimEdge:
    """One Sim(3) measurement.

    Attributes:
        kind: "odometry", "loop" or "prior".
        a: key of the vertex the measurement is expressed in.
        b: key of the measured vertex (equal to `a` for a prior).
        S_a_b: (4, 4) similarity of b in a (for a prior: S_w_a), ``[[s R, t], [0, 1]]``.
        information: (7, 7) information, tangent order (rotation, translation, log-scale).
        id: edge identifier, unique in a graph.
    """

    kind: EdgeKind
    a: Key
    b: Key
    S_a_b: np.ndarray
    information: np.ndarray
    id: int

    def __post_init__(self) -> None:
        what = f"SimEdge {self.id}"
        if self.kind not in EDGE_KINDS:
            raise GraphError(f"{what}: kind must be one of {EDGE_KINDS}, found {self.kind!r}")
        if (self.kind == "prior") != (tuple(self.a) == tuple(self.b)):
            raise GraphError(f"{what}: a prior has a == b and only a prior has")
        S = check_similarities(self.S_a_b, what)
        if S.shape != (4, 4):
            raise GraphError(f"{what}: S_a_b must be one (4, 4) similarity, found {S.shape}")
        info = np.asarray(self.information, dtype=np.float64)
        if info.shape != (SIM3_DIM, SIM3_DIM):
            raise GraphError(f"{what}: information must be 7x7, found {info.shape}")
        object.__setattr__(self, "a", (int(self.a[0]), int(self.a[1])))
        object.__setattr__(self, "b", (int(self.b[0]), int(self.b[1])))
        object.__setattr__(self, "S_a_b", S)
        object.__setattr__(self, "information", check_information(info[None], what)[0])


def sim_information(info6: np.ndarray, scale_information: float) -> np.ndarray:
    """A 7x7 Sim(3) information from a 6x6 SE(3) one (rotation, translation) and the
    information of the log-scale (1 / sigma^2), uncorrelated with the rest."""
    info6 = np.asarray(info6, dtype=np.float64)
    out = np.zeros(info6.shape[:-2] + (SIM3_DIM, SIM3_DIM))
    out[..., :6, :6] = info6
    out[..., 6, 6] = scale_information
    return out


@dataclass(frozen=True)
class SimPoseGraph(GraphRecords):
    """Vertices with Sim(3) poses and Sim(3) edges; every operation returns a new graph.

    Attributes:
        sessions: (N,) session of each vertex.
        indices: (N,) index of each vertex within its session; (session, index) is unique.
        S_w_x: (N, 4, 4) initial (or estimated) similarities of the vertices in the map.
        edge_kind: (M,) edge kinds (strings from EDGE_KINDS).
        edge_a: (M,) vertex row of each edge's frame vertex.
        edge_b: (M,) vertex row of each edge's measured vertex (== edge_a for priors).
        S_a_b: (M, 4, 4) measurements.
        information: (M, 7, 7) information matrices (rotation, translation, log-scale).
        edge_id: (M,) unique edge ids.
        t: (N,) vertex times (s) or None.
    """

    sessions: np.ndarray
    indices: np.ndarray
    S_w_x: np.ndarray
    edge_kind: np.ndarray
    edge_a: np.ndarray
    edge_b: np.ndarray
    S_a_b: np.ndarray
    information: np.ndarray
    edge_id: np.ndarray
    t: np.ndarray | None = None

    def __post_init__(self) -> None:
        ses = np.asarray(self.sessions, dtype=np.int64).reshape(-1)
        idx = np.asarray(self.indices, dtype=np.int64).reshape(-1)
        n = len(ses)
        S = check_similarities(np.asarray(self.S_w_x, dtype=np.float64).reshape(-1, 4, 4),
                               "SimPoseGraph: vertex S_w_x")
        if len(idx) != n or len(S) != n:
            raise GraphError(f"SimPoseGraph: sessions, indices and S_w_x lengths differ: {n}, "
                             f"{len(idx)}, {len(S)}")
        if n and (ses.min() < 0 or ses.max() >= MAX_SESSIONS or idx.min() < 0):
            raise GraphError("SimPoseGraph: sessions must be in [0, 26) and indices non-negative")
        if len(np.unique((ses << 40) + idx)) != n:
            raise GraphError("SimPoseGraph: duplicate vertex keys")
        kind = np.asarray(self.edge_kind).astype("<U8").reshape(-1)
        ea = np.asarray(self.edge_a, dtype=np.int64).reshape(-1)
        eb = np.asarray(self.edge_b, dtype=np.int64).reshape(-1)
        Sab = check_similarities(np.asarray(self.S_a_b, dtype=np.float64).reshape(-1, 4, 4),
                                 "SimPoseGraph: edge S_a_b")
        info = np.asarray(self.information, dtype=np.float64).reshape(-1, SIM3_DIM, SIM3_DIM)
        eid = np.asarray(self.edge_id, dtype=np.int64).reshape(-1)
        m = len(kind)
        if not (len(ea) == len(eb) == len(Sab) == len(info) == len(eid) == m):
            raise GraphError("SimPoseGraph: edge arrays have different lengths")
        if m and (min(ea.min(), eb.min()) < 0 or max(ea.max(), eb.max()) >= n):
            raise GraphError("SimPoseGraph: an edge refers to a vertex row out of range")
        if not np.isin(kind, EDGE_KINDS).all():
            raise GraphError(f"SimPoseGraph: edge kinds must be in {EDGE_KINDS}")
        if np.any((kind == "prior") != (ea == eb)):
            raise GraphError("SimPoseGraph: priors (and only priors) have edge_a == edge_b")
        if len(np.unique(eid)) != m:
            raise GraphError("SimPoseGraph: duplicate edge ids")
        info = check_information(info, "SimPoseGraph: information of edge row")
        t = None
        if self.t is not None:
            t = np.asarray(self.t, dtype=np.float64).reshape(-1)
            if len(t) != n or not np.isfinite(t).all():
                raise GraphError(f"SimPoseGraph: t must be (N,) finite times, found {t.shape}")
        for name, val in (("sessions", ses), ("indices", idx), ("S_w_x", S), ("edge_kind", kind),
                          ("edge_a", ea), ("edge_b", eb), ("S_a_b", Sab), ("information", info),
                          ("edge_id", eid), ("t", t)):
            object.__setattr__(self, name, val)

    # ---------------------------------------------------------------------------- building
    @classmethod
    def from_pose_graph(cls, graph: PoseGraph, scale_sigma: float) -> SimPoseGraph:
        """The Sim(3) graph of an SE(3) graph whose edges are all at one local scale (a VO's).

        Every vertex starts at scale 1. Odometry and loop edges get scale ratio 1 with a
        log-scale standard deviation `scale_sigma` (the VO's scale uncertainty per edge);
        a prior also fixes the scale, as tightly as it fixes position (its translation
        information's largest diagonal entry): the tight gauge holds the first keyframe's
        unit, a weak segment prior hardly constrains its segment's.

        Args:
            graph: a 3-D pose graph (no GPS factors: they need a metric map).
            scale_sigma: > 0, standard deviation of log(s_b / s_a) per edge.

        Raises:
            GraphError: a 2-D graph or one with GPS fixes; ConfigError: scale_sigma <= 0.
        """
        if graph.dim != 3:
            raise GraphError("a Sim(3) graph needs a 3-D pose graph")
        if graph.gps is not None:
            raise GraphError("a Sim(3) graph takes no GPS factors")
        if not (np.isfinite(scale_sigma) and scale_sigma > 0):
            raise ConfigError(f"scale_sigma must be finite and > 0, found {scale_sigma}")
        prior = graph.kind_mask("prior")
        scale_info = np.full(graph.n_edges, 1.0 / scale_sigma**2)
        if prior.any():
            scale_info[prior] = np.max(np.diagonal(graph.information[prior][:, 3:, 3:],
                                                   axis1=1, axis2=2), axis=1)
        info = sim_information(graph.information, 0.0)
        info[:, 6, 6] = scale_info
        return cls(graph.sessions, graph.indices, sim_from_pose(graph.T_w_x), graph.edge_kind,
                   graph.edge_a, graph.edge_b, sim_from_pose(graph.T_a_b), info, graph.edge_id,
                   graph.t)

    def add_edges(self, edges: Sequence[SimEdge]) -> SimPoseGraph:
        """New graph with edges appended (their vertices must exist; ids must be new)."""
        if not edges:
            return self
        return self._replace(
            edge_kind=np.concatenate([self.edge_kind, [e.kind for e in edges]]),
            edge_a=np.concatenate([self.edge_a, [self.row(e.a) for e in edges]]),
            edge_b=np.concatenate([self.edge_b, [self.row(e.b) for e in edges]]),
            S_a_b=np.concatenate([self.S_a_b, np.stack([e.S_a_b for e in edges])]),
            information=np.concatenate([self.information,
                                        np.stack([e.information for e in edges])]),
            edge_id=np.concatenate([self.edge_id, [e.id for e in edges]]),
        )

    def without_edges(self, ids: Sequence[int]) -> SimPoseGraph:
        """New graph without the edges whose ids are listed."""
        keep = ~np.isin(self.edge_id, np.asarray(ids, dtype=np.int64))
        return self._replace(edge_kind=self.edge_kind[keep], edge_a=self.edge_a[keep],
                             edge_b=self.edge_b[keep], S_a_b=self.S_a_b[keep],
                             information=self.information[keep], edge_id=self.edge_id[keep])

    def with_poses(self, S_w_x: np.ndarray) -> SimPoseGraph:
        """New graph with the vertex similarities replaced by (N, 4, 4) `S_w_x`."""
        S = np.asarray(S_w_x, dtype=np.float64)
        if S.shape != self.S_w_x.shape:
            raise GraphError(f"with_poses: expected shape {self.S_w_x.shape}, found {S.shape}")
        return self._replace(S_w_x=S)

    # ----------------------------------------------------------------------------- queries
    @property
    def scales(self) -> np.ndarray:
        """(N,) scale of each vertex: map units per unit of the vertex's own frame."""
        return sim_scale(self.S_w_x)

    @property
    def T_w_x(self) -> np.ndarray:
        """(N, 4, 4) rigid poses of the vertices in the map (scale dropped)."""
        return sim_rigid(self.S_w_x)

    @cached_property
    def _row_of(self) -> dict[tuple[int, int], int]:
        return {(int(s), int(i)): r for r, (s, i) in enumerate(zip(self.sessions, self.indices,
                                                                   strict=True))}

    def row(self, key: Key) -> int:
        """Vertex row of a (session, index) key."""
        try:
            return self._row_of[(int(key[0]), int(key[1]))]
        except KeyError:
            raise GraphError(f"no vertex with key {tuple(key)}") from None

    def edge(self, k: int) -> SimEdge:
        """The k-th edge (row, not id) as a record."""
        return SimEdge(cast(EdgeKind, str(self.edge_kind[k])), self.key(self.edge_a[k]),
                       self.key(self.edge_b[k]), self.S_a_b[k], self.information[k],
                       int(self.edge_id[k]))

    def rigid_graph(self) -> PoseGraph:
        """The SE(3) view of the graph: vertices at their rigid poses in the map, the
        odometry and prior edges with their rigid parts and 6x6 information; loops, whose
        measurements change the scale, are left out (the Sim(3) graph keeps them)."""
        keep = ~self.kind_mask("loop")
        rigid = PoseGraph.empty(3).add_vertices(
            [self.key(r) for r in range(self.n_vertices)], self.T_w_x, t=self.t)
        return rigid.add_edges([
            Edge(cast(EdgeKind, str(k)), self.key(a), self.key(b), T, info[:6, :6], int(i))
            for k, a, b, T, info, i in zip(self.edge_kind[keep], self.edge_a[keep],
                                           self.edge_b[keep], sim_rigid(self.S_a_b[keep]),
                                           self.information[keep], self.edge_id[keep],
                                           strict=True)
        ])


def sim_edge_costs(graph: SimPoseGraph, S_w_x: np.ndarray | None = None) -> np.ndarray:
    """(M,) gtsam factor error (0.5 chi2) of every edge at the vertex similarities
    (the graph's own if None): 0.5 r^T I r, r = Log(Z^-1 S_a^-1 S_b) (prior: Log(Z^-1 S_a))."""
    S = graph.S_w_x if S_w_x is None else np.asarray(S_w_x, dtype=np.float64)
    S_a, S_b = S[graph.edge_a], S[graph.edge_b]
    prior = graph.kind_mask("prior")[:, None, None]
    rel = np.where(prior, S_a, sim_inverse(S_a) @ S_b)
    r = sim_log(sim_inverse(graph.S_a_b) @ rel)
    return 0.5 * np.einsum("mi,mij,mj->m", r, graph.information, r)


@dataclass(frozen=True)
class SimOptimizeConfig:
    """Settings of `optimize_sim3`.

    Attributes:
        loop_confidence: quantile of chi2(7) that bounds every edge's chi2 at the optimum
            and the rise of the graph's chi2 a loop may cause (`optimize_sim3`). 0.999: a
            consistent closure is lost about once in a thousand.
        max_iters: LM iterations per optimisation.
        relative_error_tol: LM relative cost decrease that stops (gtsam default).
    """

    loop_confidence: float = 0.999
    max_iters: int = 100
    relative_error_tol: float = 1e-5

    def __post_init__(self) -> None:
        if not 0 < self.loop_confidence < 1:
            raise ConfigError(f"SimOptimizeConfig.loop_confidence must be in (0, 1), found "
                              f"{self.loop_confidence}")
        if self.max_iters < 1 or not self.relative_error_tol > 0:
            raise ConfigError("SimOptimizeConfig: max_iters >= 1 and relative_error_tol > 0 "
                              "needed")


@dataclass(frozen=True)
class SimOptimizeResult:
    """Outcome of `optimize_sim3`.

    Attributes:
        graph: the input graph with the optimised similarities, rejected loops removed.
        initial_error: gtsam error (0.5 chi2) at the start, all loops in.
        final_error: gtsam error at the result.
        iterations: LM iterations of the final optimisation.
        rejected_edge_ids: ids of the loops judged wrong.
        rejected_reasons: rejected edge id -> why.
        time_s: wall time (s).
    """

    graph: SimPoseGraph
    initial_error: float
    final_error: float
    iterations: int
    rejected_edge_ids: tuple[int, ...]
    rejected_reasons: dict[int, str] = field(default_factory=dict)
    time_s: float = 0.0


def optimize_sim3(graph: SimPoseGraph, config: SimOptimizeConfig | None = None
                  ) -> SimOptimizeResult:
    """Levenberg-Marquardt on a Sim(3) graph (gtsam BetweenFactorSimilarity3) that keeps only
    the loops consistent with the odometry and with each other.

    A Sim(3) chain is flexible (its scale may change along it), so a wrong closure is not
    betrayed by its own residual: the chain bends to meet it and the odometry edges pay. The
    test is therefore the whole graph's: with every loop in, all edges within the
    `loop_confidence` quantile of chi2(7) accepts them all at once; otherwise the loops are
    added one at a time in edge order (time order for a run) and a loop is kept only if it
    raises the graph's chi2 by no more than that quantile (a consistent 7-dof constraint
    raises it by a chi2(7) variable).

    The start is the graph's own similarities (a VO's poses at scale 1). Without a prior
    edge the first vertex is held (pose and scale).

    Raises:
        GraphError: an empty graph, or LM makes the cost non-finite.
    """
    from backend.graph.gtsam_convert import sim3_factor_graph, sim3_optimize

    cfg = config or SimOptimizeConfig()
    if graph.n_vertices == 0:
        raise GraphError("optimize_sim3: the graph has no vertices")
    t0 = time.perf_counter()
    limit = chi2_ppf(cfg.loop_confidence, SIM3_DIM)

    def solve(g: SimPoseGraph) -> tuple[SimPoseGraph, float, int]:
        S, err, iters = sim3_optimize(g, sim3_factor_graph(g), cfg.max_iters,
                                      cfg.relative_error_tol)
        return g.with_poses(S), err, iters

    initial_error = float(np.sum(sim_edge_costs(graph)))
    loops = np.flatnonzero(graph.kind_mask("loop"))
    best, err, iters = solve(graph)
    moving = ~graph.kind_mask("prior")
    if not len(loops) or 2.0 * sim_edge_costs(best)[moving].max() <= limit:
        return SimOptimizeResult(best, initial_error, err, iters, (), {},
                                 time.perf_counter() - t0)
    loop_ids = graph.edge_id[loops]
    work, err, iters = solve(graph.without_edges(loop_ids.tolist()))
    rejected: dict[int, str] = {}
    for eid in loop_ids.tolist():
        trial = work.add_edges([graph.edge(int(np.flatnonzero(graph.edge_id == eid)[0]))])
        trial_best, trial_err, trial_iters = solve(trial)
        rise = 2.0 * (trial_err - err)
        if rise <= limit:
            work, err, iters = trial_best, trial_err, trial_iters
        else:
            rejected[eid] = (f"raises the graph's chi2 by {rise:.1f} > {limit:.1f} "
                             f"(chi2(7) at {cfg.loop_confidence})")
            logger.info("Sim(3) loop %d rejected: %s", eid, rejected[eid])
    return SimOptimizeResult(work, initial_error, err, iters, tuple(sorted(rejected)), rejected,
                             time.perf_counter() - t0)


def sim_frame_poses(S_w_kf: np.ndarray, frame_keyframe: np.ndarray,
                    T_kf_frame: np.ndarray) -> np.ndarray:
    """Rigid per-frame poses carried by Sim(3) keyframes.

    Args:
        S_w_kf: (K, 4, 4) keyframe similarities in the map.
        frame_keyframe: (N,) keyframe row of each frame.
        T_kf_frame: (N, 4, 4) frame poses in their keyframe (the keyframe's unit).

    Returns:
        (N, 4, 4) rigid T_w_frame: rotation R_w_kf R_kf_f, position s R_w_kf t_kf_f + t_w_kf.
    """
    return sim_rigid(S_w_kf[frame_keyframe] @ T_kf_frame)


# ---- GPS factors on a Sim(3) graph (a monocular run with GPS: the fixes set the scale) ----
@dataclass(frozen=True)
class SimGpsOptimizeResult:
    """Outcome of `optimize_sim3_gps`.

    Attributes:
        graph: the input graph with the optimised similarities (map frame w, metres).
        T_enu_w: (4, 4) the estimated rigid pose of the map frame w in the GPS's ENU frame.
        initial_error: gtsam error (0.5 chi2, GPS factors robust) at the start.
        final_error: gtsam error at the result.
        iterations: LM iterations.
        fix_index: (K,) indices of the fixes that became factors (inside the keyframes' span).
        residuals_m: (K,) 3-D residual norms of those fixes at the result (m).
    """

    graph: SimPoseGraph
    T_enu_w: np.ndarray
    initial_error: float
    final_error: float
    iterations: int
    fix_index: np.ndarray
    residuals_m: np.ndarray


def sim_gps_positions_w(graph: SimPoseGraph, gps: GpsFactors,
                        S_w_x: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Keyframe positions in w interpolated at the GPS fixes inside the keyframes' span.

    Args:
        graph: a Sim(3) graph with vertex times `t` (keyframe clock, s).
        gps: the fixes (receiver clock, shifted by `gps.clock_offset_s`).
        S_w_x: (N, 4, 4) vertex similarities (the graph's own if None).

    Returns:
        fix: (K,) fix indices; p_w: (K, 3) interpolated positions (map units).
    """
    fix, row_i, row_j, alpha = _sim_gps_brackets(graph, gps)
    S = graph.S_w_x if S_w_x is None else np.asarray(S_w_x, dtype=np.float64)
    p = (1.0 - alpha[:, None]) * S[row_i, :3, 3] + alpha[:, None] * S[row_j, :3, 3]
    return fix, p


def _sim_gps_brackets(graph: SimPoseGraph, gps: GpsFactors
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """`gtsam_convert.gps_brackets` of the graph's vertex times: fix indices, the rows of the
    keyframes before and after each, and the interpolation weight of the later one."""
    from backend.graph.gtsam_convert import gps_brackets

    if graph.t is None:
        raise GraphError("GPS factors on a Sim(3) graph need vertex times")
    stub = PoseGraph.empty(3).add_vertices(
        [graph.key(r) for r in range(graph.n_vertices)],
        np.broadcast_to(np.eye(4), (graph.n_vertices, 4, 4)), t=graph.t)
    return gps_brackets(stub.with_gps(graph.t, gps))


def optimize_sim3_gps(graph: SimPoseGraph, gps: GpsFactors, T_enu_w: np.ndarray,
                      config: SimOptimizeConfig | None = None) -> SimGpsOptimizeResult:
    """Levenberg-Marquardt on a Sim(3) graph with one Huber-robust GPS factor per fix.

    Each GPS factor ties the T_enu_w variable (a gtsam Pose3, `gtsam_convert.T_ENU_W_KEY`)
    and the two keyframes around the fix: r = R_enu_w p_w(alpha) + t_enu_w - z, where
    p_w(alpha) interpolates the keyframes' positions (the translations of their similarities,
    map units) linearly in time. The map frame's unit must be metres for this: the graph is
    given pre-scaled to the fixes (`fabslam` does it from a Sim(3) alignment,
    `backend.gps.monofusion`), and its priors must leave the scale free -- the fixes set it,
    and the odometry's scale edges carry it between the fixes. The keyframes' scales are free
    variables, so scale drift between fixes is corrected where the fixes pull.

    Args:
        graph: the Sim(3) graph in metres with vertex times (its loops already judged:
            every loop is kept).
        gps: the fixes, their clock shift and Huber threshold.
        T_enu_w: (4, 4) the initial rigid pose of w in ENU.
        config: LM settings (`max_iters`, `relative_error_tol`).

    Returns:
        The optimised graph, T_enu_w and the fixes' residuals.

    Raises:
        GraphError: no vertex times, fewer than 3 fixes in the keyframes' span, or LM makes
            the cost non-finite.
    """
    import gtsam

    from backend.graph.gtsam_convert import (
        T_ENU_W_KEY,
        sim3_factor_graph,
        sim_matrix,
        similarity3,
        vertex_keys,
    )

    cfg = config or SimOptimizeConfig()
    fix, row_i, row_j, alpha = _sim_gps_brackets(graph, gps)
    if len(fix) < 3:
        raise GraphError(f"only {len(fix)} GPS fixes fall inside the keyframes' time span")
    keys = vertex_keys(graph.sessions, graph.indices).tolist()
    fg = sim3_factor_graph(graph)
    for f, i, j, al in zip(fix.tolist(), row_i.tolist(), row_j.tolist(), alpha.tolist(),
                           strict=True):
        noise = gtsam.noiseModel.Robust.Create(
            gtsam.noiseModel.mEstimator.Huber.Create(gps.huber_k),
            gtsam.noiseModel.Isotropic.Sigma(3, float(gps.sigma_m[f])),
        )
        fg.add(gtsam.CustomFactor(noise, [T_ENU_W_KEY, keys[i], keys[j]],
                                  _sim_gps_error(al, gps.p_enu[f])))
    values = gtsam.Values()
    for k, S in zip(keys, graph.S_w_x, strict=True):
        values.insert(k, similarity3(S))
    values.insert(T_ENU_W_KEY, gtsam.Pose3(np.asarray(T_enu_w, dtype=np.float64)))
    initial_error = float(fg.error(values))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(cfg.max_iters)
    params.setRelativeErrorTol(cfg.relative_error_tol)
    opt = gtsam.LevenbergMarquardtOptimizer(fg, values, params)
    result = opt.optimize()
    err = float(fg.error(result))
    if not np.isfinite(err):
        raise GraphError(f"Sim(3) optimisation with GPS diverged: final cost {err}")
    S_out = np.stack([sim_matrix(result.atSimilarity3(k)) for k in keys])
    T_out = np.asarray(result.atPose3(T_ENU_W_KEY).matrix(), dtype=np.float64)
    out = graph.with_poses(S_out)
    _, p_w = sim_gps_positions_w(out, gps)
    res = np.linalg.norm(p_w @ T_out[:3, :3].T + T_out[:3, 3] - gps.p_enu[fix], axis=1)
    return SimGpsOptimizeResult(out, T_out, initial_error, err, int(opt.iterations()), fix, res)


def _sim_gps_error(alpha: float, z_enu: np.ndarray):  # noqa: ANN202 - gtsam callback
    """Residual T_enu_w p_w(alpha) - z of a fix between two Sim(3) keyframes, with analytic
    Jacobians in gtsam's retractions: Pose3 as in the SE(3) GPS factor ([-R [p]x, R]);
    Similarity3 S Exp(w, u, lambda) moves the position t by s R u to first order, so
    d p / d(w, u, lambda) = [0, s R, 0] (s R the similarity's linear part)."""

    def error(this, values, H):  # noqa: ANN001, ANN202 - gtsam callback
        k_ew, k_i, k_j = this.keys()
        T_ew = values.atPose3(k_ew)
        S_i, S_j = values.atSimilarity3(k_i), values.atSimilarity3(k_j)
        # gtsam's Similarity3 stores (R, t / s, s): the position in w is s * translation().
        p_i = S_i.scale() * np.asarray(S_i.translation())
        p_j = S_j.scale() * np.asarray(S_j.translation())
        p_w = (1.0 - alpha) * p_i + alpha * p_j
        R_ew = T_ew.rotation().matrix()
        r = R_ew @ p_w + T_ew.translation() - z_enu
        if H is not None:
            H[0] = np.hstack([-R_ew @ _skew(p_w), R_ew])
            H[1] = (1.0 - alpha) * np.hstack([np.zeros((3, 3)),
                                              S_i.scale() * R_ew @ S_i.rotation().matrix(),
                                              np.zeros((3, 1))])
            H[2] = alpha * np.hstack([np.zeros((3, 3)),
                                      S_j.scale() * R_ew @ S_j.rotation().matrix(),
                                      np.zeros((3, 1))])
        return r

    return error


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
