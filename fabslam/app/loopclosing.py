"""A session's keyframe pose graph and loop closing over it.

`vo_pose_graph` turns the VO into a pose graph with one gauge per connected part
(`regauge`); `detect_loops` queries FAB-MAP keyframe by keyframe and verifies every match
geometrically into loop edges; `judge_loops` records the optimiser's verdict on them. Used by
one sequence (`fabslam.app.pipeline`) and by maps of many sessions (`fabslam.app.multisession`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from appearance.fabmap import FabMap
from backend.graph.posegraph import Edge, PoseGraph
from backend.graph.sim3graph import SimEdge
from backend.maps.loops import LoopCandidate
from fabslam.app.runconfig import LoopConfig, Verifier
from fabslam.core.camera import PinholeCamera, StereoCamera
from fabslam.core.errors import FabslamError
from fabslam.core.sim3 import sim_from_pose
from vo_frontend.keyframes import Keyframe
from vo_frontend.stereo import VOResult
from vo_frontend.verify import ACCEPTED_REASON, Verification, verify

if TYPE_CHECKING:
    from appearance.vocabulary import Vocabulary


# Gauge priors. The first keyframe of a map (session 0, first segment) is held tight (1 mm,
# 1e-3 rad): it only fixes the frame, it claims no knowledge. Every other tracking segment and
# session starts with a weak prior (1 m, 1 rad) at its current (pre-aligned) pose: enough to
# keep a part that no closure joins determinate in its own frame -- and its marginal
# covariances computable, which weaker priors (1e-2 and below) broke in gtsam -- and too weak
# against tens of closures at a few centimetres each to bend what they connect.
GAUGE_INFORMATION = np.diag([1e6] * 6)
WEAK_GAUGE_INFORMATION = np.diag([1.0] * 6)


def vo_pose_graph(vo: VOResult, session: int = 0) -> PoseGraph:
    """The pose graph of one session's VO: keyframe vertices, odometry edges, segment gauges.

    Args:
        vo: the VO result.
        session: session number (gtsam symbol character 'a' + session).

    Returns:
        A 3-D PoseGraph with vertex times; keys (session, keyframe id); a prior on the first
        keyframe of every tracking segment, tight only for session 0's first (see `regauge`).
    """
    kfs = vo.keyframes
    graph = PoseGraph.empty(3).add_vertices(
        [(session, kf.id) for kf in kfs],
        np.stack([kf.T_w_c for kf in kfs]),
        t=np.array([kf.t for kf in kfs]),
    )
    edges = [
        Edge("odometry", (session, e.i), (session, e.j), e.T_i_j, e.information, n)
        for n, e in enumerate(vo.edges)
    ]
    first_of_segment = [
        kf for k, kf in enumerate(kfs) if k == 0 or kfs[k - 1].segment != kf.segment
    ]
    edges += [
        Edge("prior", (session, kf.id), (session, kf.id), kf.T_w_c, WEAK_GAUGE_INFORMATION,
             len(edges) + n)
        for n, kf in enumerate(first_of_segment)
    ]
    return regauge(graph.add_edges(edges))


def regauge(graph: PoseGraph, links: np.ndarray | None = None) -> PoseGraph:
    """One tight gauge per connected part of the graph, every other prior weak.

    Vertices are connected by odometry and loop edges (only the loops where `links` is True,
    when given). In each connected part, the prior on its first vertex (lowest session, then
    index) becomes the tight gauge; all other priors become weak. Priors hold their vertex's
    current pose. A part no closure joins to the rest is thus held in its own frame, which
    keeps the whole problem well conditioned (gtsam's marginals fail on a long chain held only
    by a weak prior).

    Args:
        graph: the pose graph.
        links: (M,) bool over edges; loops that count as connections (default: all).

    Returns:
        The graph with re-weighted priors.
    """
    priors = np.flatnonzero(graph.kind_mask("prior"))
    if len(priors) == 0:
        return graph
    joins = graph.kind_mask("odometry") | graph.kind_mask("loop")
    if links is not None:
        joins &= links | ~graph.kind_mask("loop")
    n = graph.n_vertices
    adjacency = coo_matrix((np.ones(int(joins.sum())), (graph.edge_a[joins], graph.edge_b[joins])),
                           shape=(n, n))
    _, part = connected_components(adjacency, directed=False)
    rows = graph.edge_a[priors]
    order = np.lexsort((graph.indices[rows], graph.sessions[rows]))
    info = graph.information.copy()
    info[priors] = WEAK_GAUGE_INFORMATION
    _, first = np.unique(part[rows[order]], return_index=True)
    info[priors[order[first]]] = GAUGE_INFORMATION
    T = graph.T_a_b.copy()
    T[priors] = graph.T_w_x[rows]
    return dataclasses.replace(graph, information=info, T_a_b=T)


def detect_loops(
    fabmap: FabMap,
    place_keys: list[tuple[int, int]],
    keyframes: dict[tuple[int, int], Keyframe],
    queries: Sequence[tuple[tuple[int, int], np.ndarray]],
    camera: StereoCamera | PinholeCamera,
    config: LoopConfig,
    first_edge_id: int,
    rng: np.random.Generator,
    trace: list[tuple[tuple[int, int], tuple[int, int] | None, float]] | None = None,
    verifier: Verifier = verify,
    sim_edges: list[SimEdge] | None = None,
) -> tuple[list[LoopCandidate], list[Edge]]:
    """Observe keyframes with FAB-MAP in order and verify every match geometrically.

    Verification is part of FAB-MAP's decision: a match it accepts but geometry refutes
    founds a new place instead of being absorbed into one it does not show (the decision of
    `fabslam places --verify`). Candidates below FAB-MAP's threshold but above
    `config.min_probability` are verified too, for closures FAB-MAP was unsure of.

    Args:
        fabmap: the place map (grows: a keyframe that matches nothing founds a new place).
        place_keys: keyframe key of each FAB-MAP place, in place order (appended to here).
        keyframes: keyframes by key, for verification (queries and all mapped places).
        queries: (key, word ids) of the keyframes to observe, in time order.
        camera: stereo camera of the query session.
        config: loop-closing settings.
        first_edge_id: id given to the first loop edge created.
        rng: RANSAC seed source.
        trace: if given, gets (query key, best candidate key or None, its posterior) for
            every query, matched or not: the input of precision-recall curves.
        verifier: the geometric check (`verify`; `verify_sim3` for a monocular Sim(3) run).
        sim_edges: receives the loop edges of Sim(3) verifications (`SimEdge`, S_a_b =
            query in match); needed when `verifier` gives them.

    Returns:
        All candidates (verified or not) and the SE(3) loop edges of the verified ones
        (a = matched keyframe, b = query keyframe, T_a_b = query in match).

    Raises:
        FabslamError: a Sim(3) verification was accepted and `sim_edges` is None.
    """
    candidates: list[LoopCandidate] = []
    edges: list[Edge] = []
    n_sim = 0
    for key, words in queries:
        checked: dict[int, Verification] = {}

        def check(place: int, key: tuple[int, int] = key,
                  checked: dict[int, Verification] = checked) -> bool:
            checked[place] = verifier(keyframes[key], keyframes[place_keys[place]], camera,
                                      config.verify, rng)
            return checked[place].accepted

        decision = fabmap.observe(words, verify=check)
        if trace is not None:
            best = place_keys[decision.candidate] if decision.candidate >= 0 else None
            trace.append((key, best, decision.candidate_probability))
        if decision.founded:
            place_keys.append(key)
        if decision.candidate < 0 or decision.candidate_probability < config.min_probability:
            continue
        mkey = place_keys[decision.candidate]
        q, m = keyframes[key], keyframes[mkey]
        v = checked.get(decision.candidate) or verifier(q, m, camera, config.verify, rng)
        edge_id = -1
        if v.accepted:
            assert v.T_a_b is not None and v.information is not None  # set when accepted
            edge_id = first_edge_id + len(edges) + n_sim
            if v.scale is not None:
                if sim_edges is None:
                    raise FabslamError("detect_loops: a Sim(3) verifier needs sim_edges")
                floor = (*config.loop_sigma_floor, config.loop_scale_sigma_floor)
                sim_edges.append(SimEdge("loop", mkey, key, sim_from_pose(v.T_a_b, v.scale),
                                         with_covariance_floor(v.information, floor), edge_id))
                n_sim += 1
            else:
                info = with_covariance_floor(v.information, config.loop_sigma_floor)
                edges.append(Edge("loop", mkey, key, v.T_a_b, info, edge_id))
        candidates.append(
            LoopCandidate(key, mkey, q.frame_index, m.frame_index, decision.candidate_probability,
                          v.inliers, v.accepted, False, v.reason, edge_id)
        )
    return candidates, edges


def with_covariance_floor(
    information: np.ndarray, sigma_floor: np.ndarray | Sequence[float]
) -> np.ndarray:
    """Information of the covariance inv(information) + diag(sigma_floor^2).

    Args:
        information: (6, 6) information, rotation first (or (7, 7) of a Sim(3) closure).
        sigma_floor: (6,) standard deviations added in quadrature (rad, rad, rad, m, m, m);
            (7,) with the log-scale's last.
    """
    cov = np.linalg.inv(information) + np.diag(np.asarray(sigma_floor, dtype=np.float64) ** 2)
    out = np.linalg.inv(cov)
    return 0.5 * (out + out.T)


def judge_loops(
    candidates: list[LoopCandidate], rejected_edge_ids: Sequence[int],
    rejected_reason: str = "rejected by PCM",
) -> tuple[LoopCandidate, ...]:
    """The optimiser's verdict on every verified candidate (an earlier verdict is replaced:
    maps judge all their closures again at every addition); unverified ones keep the
    verification's reason; rejected ones get `rejected_reason`."""
    rejected = set(int(i) for i in rejected_edge_ids)
    out = []
    for c in candidates:
        if not c.verified:
            out.append(dataclasses.replace(c, accepted=False))
        elif c.edge_id in rejected:
            out.append(dataclasses.replace(c, accepted=False, reason=rejected_reason))
        else:
            out.append(dataclasses.replace(c, accepted=True, reason=ACCEPTED_REASON))
    return tuple(out)


def keyframe_words(vocab: Vocabulary, descriptors: Sequence[np.ndarray]) -> list[np.ndarray]:
    """Observed word ids of each keyframe."""
    return [vocab.observed_words(d) for d in descriptors]


__all__ = [
    "GAUGE_INFORMATION",
    "WEAK_GAUGE_INFORMATION",
    "detect_loops",
    "judge_loops",
    "keyframe_words",
    "regauge",
    "vo_pose_graph",
    "with_covariance_floor",
]
