"""The join of new sessions to a multi-session map: the step every addition and merge makes.

FAB-MAP over every keyframe already in the map (each keyframe one place) queried by the new
keyframes in order (new keyframes become places too, so the session's own loops are found as
well); geometric verification of every match; the new sessions pre-aligned into the map frame
by the closures that agree (a consensus of the per-closure alignments); then PCM-robust
optimisation of the whole graph, which judges every verified closure again. The entry points
(`add_session`, `join_sessions`, `merge_maps`, ...) are `fabslam.app.multisession`'s.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from appearance.fabmap import fabmap_from_vocabulary
from appearance.vocabulary import Vocabulary
from backend.graph.optimize import optimize
from backend.graph.pcm import pcm_filter
from backend.graph.posegraph import Edge, PoseGraph
from backend.maps.loops import LoopCandidate
from backend.maps.sessions import (
    MapGpsFrame,
    Session,
    SessionMap,
    duplicate_sessions,
    same_recording,
    session_components,
)
from fabslam.app.loopclosing import detect_loops, judge_loops, regauge, vo_pose_graph
from fabslam.app.runconfig import RunConfig
from fabslam.core.camera import StereoCamera
from fabslam.core.errors import GraphError, MapError
from fabslam.core.geometry import inverse, rotation_angle

if TYPE_CHECKING:
    from fabslam.app.gpsmap import GpsAccuracy


logger = logging.getLogger(__name__)

# Two closure-implied alignments of a session agree within these bounds (verified closures
# are good to centimetres; a few metres of VO drift along the session is the tolerance).
_AGREE_M = 3.0
_AGREE_DEG = 5.0


@dataclass(frozen=True)
class MapUpdate:
    """What one addition of sessions to a map did.

    Attributes:
        sessions: sessions in the map afterwards.
        added: names of the sessions added.
        keyframes_in_map: graph vertices afterwards.
        new_candidates: FAB-MAP loop candidates of the added keyframes.
        new_verified: those that passed geometric verification.
        inter_session_candidates: candidates between different sessions, whole map.
        inter_session_accepted: those the optimiser kept.
        loops_accepted_total: closures the optimiser kept, whole map.
        components: sessions joined by accepted closures (one frame each).
        timings_s: frontend, place_recognition, optimisation and total wall times (s).
        replaced: names of the map's sessions of the same recording that the addition
            replaced (`add_session(..., replace_existing=True)`).
        joined_by_gps: sessions in a component only through GPS (no closure to its first
            GPS session), when the map has GPS.
        gps: per GPS session, its clock shift and residuals in the map's ENU frame
            (`fabslam.app.gpsmap.gps_accuracy`), when the map has GPS.
    """

    sessions: int
    added: tuple[str, ...]
    keyframes_in_map: int
    new_candidates: int
    new_verified: int
    inter_session_candidates: int
    inter_session_accepted: int
    loops_accepted_total: int
    components: list[list[int]]
    timings_s: dict[str, float] = field(default_factory=dict)
    replaced: tuple[str, ...] = ()
    joined_by_gps: tuple[int, ...] = ()
    gps: tuple[GpsAccuracy, ...] = ()

    def as_dict(self) -> dict[str, Any]:
        """The JSON record (keys in declaration order)."""
        return {
            "sessions": self.sessions, "added": list(self.added),
            "keyframes_in_map": self.keyframes_in_map, "new_candidates": self.new_candidates,
            "new_verified": self.new_verified,
            "inter_session_candidates": self.inter_session_candidates,
            "inter_session_accepted": self.inter_session_accepted,
            "loops_accepted_total": self.loops_accepted_total,
            "components": self.components, "timings_s": dict(self.timings_s),
            "replaced": list(self.replaced),
            **({"joined_by_gps": list(self.joined_by_gps),
                "gps": [g.as_dict() for g in self.gps]}
               if self.gps else {}),
        }


def union_graphs(a: PoseGraph, b: PoseGraph) -> PoseGraph:
    """Vertices and edges of both graphs (b's edge ids shifted past a's)."""
    if not a.n_vertices:
        return b
    shift = a.next_edge_id()
    keys = list(zip(b.sessions.tolist(), b.indices.tolist(), strict=True))
    return a.add_vertices(keys, b.T_w_x, t=b.t).add_edges(
        [replace(e, id=e.id + shift) for e in b.edges()]
    )


def shift_sessions(graph: PoseGraph, offset: int) -> PoseGraph:
    """The graph with every vertex's session number raised by `offset` (a merged map's
    second part, renumbered after the first's sessions)."""
    return replace(graph, sessions=graph.sessions + offset)


def _consensus_alignment(hyps: list[tuple[np.ndarray, int]]) -> np.ndarray | None:
    """The alignment most closure-implied alignments agree with (ties: most inliers)."""
    if not hyps:
        return None
    T = np.stack([h[0] for h in hyps])
    inl = np.array([h[1] for h in hyps])
    d = np.linalg.norm(T[:, None, :3, 3] - T[None, :, :3, 3], axis=2)
    ang = np.degrees(rotation_angle(np.swapaxes(T[:, None, :3, :3], -1, -2) @ T[None, :, :3, :3]))
    support = ((d < _AGREE_M) & (ang < _AGREE_DEG)).sum(axis=1)
    best = np.lexsort((inl, support))[-1]
    return T[best]


def prealign(
    graph: PoseGraph, groups: Sequence[Sequence[int]], candidates: Sequence[LoopCandidate],
    anchored: set[int],
) -> tuple[PoseGraph, list[int]]:
    """Move each group of sessions into the anchored sessions' frame by its verified closures.

    Args:
        graph: the union graph (new sessions still in their own frames).
        groups: session groups that move together (one frame each).
        candidates: verified closures (a = match in an anchored session, b = query).
        anchored: sessions already in the map frame.

    Returns:
        The graph with moved poses, and the groups (indices) that were aligned.
    """
    T = graph.T_w_x.copy()
    aligned = []
    for g, sessions in enumerate(groups):
        hyps = []
        for c in candidates:
            if c.verified and c.query[0] in sessions and c.match[0] in anchored:
                T_w_a = graph.T_w_x[graph.row(c.match)]
                T_a_b = graph.T_a_b[graph.edge_row(c.edge_id)]
                T_s_b = graph.T_w_x[graph.row(c.query)]
                hyps.append((T_w_a @ T_a_b @ inverse(T_s_b), c.inliers))
        T_w_s = _consensus_alignment(hyps)
        if T_w_s is None:
            continue
        rows = np.flatnonzero(np.isin(graph.sessions, list(sessions)))
        T[rows] = T_w_s @ graph.T_w_x[rows]
        aligned.append(g)
    return graph.with_poses(T), aligned


def optimise_and_judge(
    graph: PoseGraph, candidates: list[LoopCandidate], config: RunConfig
) -> tuple[PoseGraph, tuple[LoopCandidate, ...], float]:
    """PCM-robust optimisation of the full graph; all loop edges are kept in the stored graph,
    with the verdict in the candidates."""
    t0 = time.perf_counter()
    if not graph.kind_mask("loop").any():
        return graph, judge_loops(candidates, ()), 0.0
    try:
        opt = optimize(regauge(graph), config.backend)
    except GraphError as exc:
        # A part joined only by closures that the checks then reject is left held by a weak
        # prior, which gtsam cannot always factor: gauge the parts the pairwise check keeps.
        logger.info("optimisation failed (%s); re-gauging by the PCM-consistent closures", exc)
        keep = pcm_filter(graph, config.backend.pcm).accepted
        opt = optimize(regauge(graph, links=keep), config.backend)
    optimised = graph.with_poses(opt.graph.T_w_x)
    return regauge(optimised), judge_loops(candidates, opt.rejected_edge_ids), (
        time.perf_counter() - t0
    )


def duplicate_message(source: object, smap: SessionMap, i: int) -> str:
    """The error text for `source`, the same recording as the map's session `i`."""
    old = smap.sessions[i]
    return (f"{source}: the same recording as map session {i} ({old.name}, added from "
            f"{old.source}); it is in the map already (give --replace to replace it)")


def join_into_map(
    smap: SessionMap | None,
    new_sessions: list[Session],
    camera: StereoCamera,
    vocabulary: Vocabulary,
    config: RunConfig,
    t0: float,
    t_front: float,
    new_graph: PoseGraph | None = None,
    new_loops: Sequence[LoopCandidate] = (),
    trace: list | None = None,
    gps_frame: MapGpsFrame | None = None,
) -> tuple[SessionMap, MapUpdate]:
    """Join new sessions (with their own graph and loops, or fresh VO graphs) to a map;
    FAB-MAP's best candidate of every query is appended to `trace` if given
    (`fabslam.app.loopclosing.detect_loops`). Sessions with GPS are fused in the map's ENU
    frame (`smap`'s, else `gps_frame`) after the closures are judged
    (`gpsmap.fuse_map_gps`)."""
    old_sessions = list(smap.sessions) if smap else []
    n_old = len(old_sessions)
    if smap is not None:
        for i, j in duplicate_sessions(smap, new_sessions):
            raise MapError(duplicate_message(f"session {new_sessions[j].name}", smap, i))
    for j, s in enumerate(new_sessions):
        for k in range(j):
            if same_recording(new_sessions[k], s):
                raise MapError(f"sessions {new_sessions[k].name} and {s.name}: the same "
                               "recording twice in one addition")
    if new_graph is None:
        new_graph = PoseGraph.empty(3)
        for i, s in enumerate(new_sessions):
            new_graph = union_graphs(new_graph, vo_pose_graph(s.vo, n_old + i))
    graph = union_graphs(smap.graph, new_graph) if smap else new_graph
    sessions = old_sessions + new_sessions
    keyframes = {(si, kf.id): kf for si, s in enumerate(sessions) for kf in s.vo.keyframes}
    rng = np.random.default_rng(config.seed)
    fabmap = fabmap_from_vocabulary(vocabulary, config.loops.fabmap, rng)
    place_keys = [(si, kf.id) for si, s in enumerate(old_sessions) for kf in s.vo.keyframes]
    fabmap.add_places([w for s in old_sessions for w in s.words], past=True)
    queries = [((n_old + i, kf.id), w) for i, s in enumerate(new_sessions)
               for kf, w in zip(s.vo.keyframes, s.words, strict=True)]
    candidates: list[LoopCandidate] = []
    edges: list[Edge] = []
    if config.loops.enabled:  # `run --map --no-loops`: sessions join by GPS or not at all
        candidates, edges = detect_loops(fabmap, place_keys, keyframes, queries, camera,
                                         config.loops, graph.next_edge_id(), rng, trace)
    if new_loops:
        # The new part's own loops are already in its graph; only closures to the old map
        # (or, for a fresh session, to itself) are new.
        keep = [c.match[0] < n_old for c in candidates]
        edge_ids = {c.edge_id for c, k in zip(candidates, keep, strict=True) if k}
        candidates = [c for c, k in zip(candidates, keep, strict=True) if k]
        edges = [e for e in edges if e.id in edge_ids]
    graph = graph.add_edges(edges)
    t_loops = time.perf_counter()
    all_candidates = list(smap.loops if smap else ()) + list(new_loops) + candidates
    new_ids = list(range(n_old, len(sessions)))
    groups = session_components(len(sessions), new_loops)
    groups = [g for g in groups if g[0] >= n_old]
    if n_old:
        graph, aligned = prealign(graph, groups, candidates, set(range(n_old)))
        logger.info("pre-aligned %d of %d new session groups by their closures",
                    len(aligned), len(groups))
    graph, loops, t_opt = optimise_and_judge(graph, all_candidates, config)
    frame = smap.gps_frame if smap is not None and smap.gps_frame is not None else gps_frame
    gps_report: tuple[GpsAccuracy, ...] = ()
    if frame is not None and any(s.gps is not None for s in sessions):
        from fabslam.app.gpsmap import fuse_map_gps, gps_accuracy

        t_gps = time.perf_counter()
        graph, frame = fuse_map_gps(graph, sessions, loops, frame, config)
        t_opt += time.perf_counter() - t_gps
    elif frame is not None:
        frame = replace(frame, T_enu_w=None, joined=())  # no session left with GPS
    new_map = SessionMap(camera, vocabulary, tuple(sessions), graph, loops, frame)
    if frame is not None and frame.T_enu_w is not None:
        gps_report = tuple(gps_accuracy(new_map))
    comps = new_map.components()
    inter = [c for c in loops if c.query[0] != c.match[0]]
    report = MapUpdate(
        sessions=len(sessions),
        added=tuple(sessions[i].name for i in new_ids),
        keyframes_in_map=graph.n_vertices,
        new_candidates=len(candidates),
        new_verified=sum(c.verified for c in candidates),
        inter_session_candidates=len(inter),
        inter_session_accepted=sum(c.accepted for c in inter),
        loops_accepted_total=sum(c.accepted for c in loops),
        components=comps,
        timings_s={"frontend": t_front - t0, "place_recognition": t_loops - t_front,
                   "optimisation": t_opt, "total": time.perf_counter() - t0},
        joined_by_gps=tuple(new_map.joined_by_gps()),
        gps=gps_report,
    )
    for i in new_ids if len(sessions) > 1 else ():
        if i in report.joined_by_gps:
            logger.info("session %d (%s) is joined to the map by GPS (no closure to it)", i,
                        sessions[i].name)
        elif not any(i in c and len(c) > 1 for c in comps):
            logger.warning("session %d (%s) is not joined to any other session yet: it stays "
                           "its own component in its own frame", i, sessions[i].name)
    return new_map, report


__all__ = [
    "MapUpdate",
    "duplicate_message",
    "join_into_map",
    "optimise_and_judge",
    "prealign",
    "shift_sessions",
    "union_graphs",
]
