"""Building multi-session maps: add a sequence as a session, merge two maps, evaluate.

Adding a session: VO over the sequence; FAB-MAP over every keyframe already in the map (each
keyframe one place) queried by the new keyframes in order (new keyframes become places too,
so the session's own loops are found as well); geometric verification of every match; the new
session pre-aligned into the map frame by the closures that agree (a consensus of the
per-closure alignments); then PCM-robust optimisation of the whole graph. All verified loop
edges stay in the stored graph and every optimisation judges all of them again, so a closure
wrongly kept early can still be cut out later, and the order sessions arrive in matters as
little as possible. Sessions joined by accepted closures form a component in one frame; a
session with none is its own component and says so.

Merging two maps: the second map's sessions are renumbered after the first's, re-quantised if
the vocabularies differ, queried against the first map's places, and the union optimised.

The join itself (FAB-MAP queries, verification, pre-alignment, optimisation and verdicts) is
`fabslam.app.mapjoin`; `MapUpdate` and `prealign` are importable from here too.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from appearance.vocabulary import Vocabulary
from backend.graph.posegraph import Edge
from backend.maps.loops import LoopCandidate
from backend.maps.sessions import (
    MapGpsFrame,
    Session,
    SessionMap,
    calibration_differences,
    duplicate_sessions,
    load_map,
    same_calibration,
    save_map,
    sequence_fingerprint,
)
from fabslam.app.frontend import run_frontend
from fabslam.app.loopclosing import keyframe_words, vo_pose_graph
from fabslam.app.mapjoin import (
    MapUpdate,
    duplicate_message,
    join_into_map,
    optimise_and_judge,
    prealign,
    shift_sessions,
)
from fabslam.app.mapreport import evaluate_map
from fabslam.app.runconfig import RunConfig
from fabslam.core.atomic import check_output_dir, path_lock
from fabslam.core.camera import StereoCamera
from fabslam.core.config import to_dict
from fabslam.core.errors import MapError
from fabslam.core.progress import Progress, no_progress
from sequences.base import Sequence as ImageSequence
from sequences.kitti import world_ground_truth
from vo_frontend.stereo import VOResult

if TYPE_CHECKING:
    from backend.gps.readers import GpsFixes


logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class JoinReport:
    """What `join_sessions` did: every addition's `MapUpdate`, in order.

    Attributes:
        additions: one update per session added (at least one).
    """

    additions: tuple[MapUpdate, ...]

    def __post_init__(self) -> None:
        if not self.additions:
            raise ValueError("JoinReport: no additions")

    @property
    def last(self) -> MapUpdate:
        """The last addition (its counts and components are the map's afterwards)."""
        return self.additions[-1]

    def as_dict(self) -> dict[str, Any]:
        """The last addition's `MapUpdate.as_dict()`, and under "additions" each addition's
        sessions added, keyframes in the map afterwards and timings."""
        return {**self.last.as_dict(), "additions": [
            {"added": list(r.added), "keyframes_in_map": r.keyframes_in_map,
             "timings_s": r.timings_s} for r in self.additions]}


@dataclass(frozen=True)
class MergeReport:
    """What `merge_maps` did.

    Attributes:
        update: the join of the second map's sessions (closures, components, timings).
        requantised: whether the second map's words were re-quantised with the first map's
            vocabulary (the two vocabularies differed).
    """

    update: MapUpdate
    requantised: bool

    def as_dict(self) -> dict[str, Any]:
        """`MapUpdate.as_dict()` and "requantised"."""
        return {**self.update.as_dict(), "requantised": self.requantised}


@dataclass(frozen=True)
class MergeSummary:
    """What `merge_map_folders` did (the JSON `fabslam merge` prints, `as_dict`).

    Attributes:
        merge: the merge (`merge_maps`).
        map: the merged map folder.
        config: the resolved run configuration.
    """

    merge: MergeReport
    map: Path
    config: RunConfig

    def as_dict(self) -> dict[str, Any]:
        return {**self.merge.as_dict(), "map": str(self.map),
                "config": {"run": to_dict(self.config)}}


def session_from_sequence(
    seq: ImageSequence, vocabulary: Vocabulary, config: RunConfig, progress: Progress
) -> Session:
    """VO and appearance words of a sequence, as a map session (not yet in any graph)."""
    front = run_frontend(seq, config, True, progress)
    words = keyframe_words(vocabulary, front.descriptors)
    return session_from_frontend(seq, front.vo, front.descriptors, words)


def session_from_frontend(
    seq: ImageSequence, vo: VOResult, descriptors: Sequence[np.ndarray],
    words: Sequence[np.ndarray],
) -> Session:
    """A map session from a sequence's VO result, keyframe descriptors and their words."""
    return Session(seq.name, str(seq.root), vo, tuple(descriptors), tuple(words),
                   seq.timestamps, seq.ground_truth, world_ground_truth(seq),
                   sequence_fingerprint(seq))


def map_from_run(
    session: Session, camera: StereoCamera, vocabulary: Vocabulary, loops: Sequence[LoopCandidate],
    loop_edges: Sequence[Edge], config: RunConfig | None = None,
) -> SessionMap:
    """A one-session map from a finished `process_sequence` run of that session: the map
    `join_sessions(None, [session], ...)` builds, without searching the loops again.

    The run searched them as a first map addition does (the same FAB-MAP over the same
    words, seeded with `config.seed`, the same verification, edge ids from the same VO
    graph), so its candidates and loop edges are that addition's; only the optimisation and
    the verdicts are made here, as the addition makes them.

    Args:
        session: the run's session (`session_from_frontend` of its result).
        camera: its calibration.
        vocabulary: the vocabulary the run quantised with (the map's).
        loops: the run's loop candidates (`RunResult.loops`).
        loop_edges: the run's loop edges, rejected ones included (`RunResult.loop_edges`).
        config: the run's settings.
    """
    config = config or RunConfig()
    graph = vo_pose_graph(session.vo, 0).add_edges(list(loop_edges))
    graph, judged, _ = optimise_and_judge(graph, list(loops), config)
    return SessionMap(camera, vocabulary, (session,), graph, judged)


def join_sessions(
    smap: SessionMap | None,
    sessions: Sequence[Session],
    camera: StereoCamera,
    vocabulary: Vocabulary,
    config: RunConfig | None = None,
    trace: list | None = None,
    gps_frame: MapGpsFrame | None = None,
) -> tuple[SessionMap, JoinReport]:
    """Add already-processed sessions to a map (or start one), one after another.

    Args:
        smap: the map, or None to start one.
        sessions: the sessions, in the order they are added.
        camera: their calibration.
        vocabulary: the map's vocabulary.
        config: run settings.
        trace: if given, gets (query key, best candidate key or None, its posterior) for every
            keyframe FAB-MAP judged, over all additions.
        gps_frame: the ENU frame of the sessions' GPS (`Session.gps`) when `smap` has none
            yet (`fabslam.app.gpsmap.read_map_gps`).

    Returns:
        The map and every addition's report (`JoinReport`; `.last`: the last addition's).
    """
    config = config or RunConfig()
    if not sessions:
        raise MapError("join_sessions: no sessions to add")
    reports: list[MapUpdate] = []
    for s in sessions:
        differences = [] if smap is None else calibration_differences(camera, smap.camera)
        if differences:
            raise MapError(f"session {s.name}: calibration differs from the map's: "
                           + ", ".join(differences) + " (session vs map)")
        t0 = time.perf_counter()
        smap, rep = join_into_map(smap, [s], camera, vocabulary, config, t0, t0, trace=trace,
                          gps_frame=gps_frame)
        reports.append(rep)
    assert smap is not None  # at least one session was joined
    return smap, JoinReport(tuple(reports))


def add_session(
    smap: SessionMap | None,
    seq: ImageSequence,
    vocabulary: Vocabulary,
    config: RunConfig | None = None,
    progress: Progress = no_progress,
    replace_existing: bool = False,
    gps: GpsFixes | None = None,
    gps_frame: MapGpsFrame | None = None,
) -> tuple[SessionMap, MapUpdate]:
    """Create a map from a sequence, or add the sequence to a map as a new session.

    Args:
        smap: the map, or None to start one.
        seq: the stereo sequence to add.
        vocabulary: the map's vocabulary (for a new map: the one it will keep).
        config: run settings.
        progress: callback over frames.
        replace_existing: if the map holds this recording already (same content, whatever
            the path), replace that session instead of refusing.
        gps: the session's GPS fixes in the map's ENU frame (`gpsmap.read_map_gps`): its
            clock is estimated, its fixes fused into the map's graph and stored with it.
        gps_frame: that ENU frame (the map's, or the one this session's log sets).

    Returns:
        The new map and a report of what happened (closures, components, timings).

    Raises:
        MapError: the sequence's calibration differs from the map's, or the map holds
            the same recording already (and not `replace_existing`).
        GpsError: the GPS clock cannot be aligned with the sequence (no overlap in time).
    """
    config = config or RunConfig()
    if not isinstance(seq.camera, StereoCamera) or config.camera == "mono":
        raise MapError(f"{seq.root}: a map needs metric sessions from rectified stereo "
                       "(monocular sessions have no common scale without Sim(3) closures)")
    if smap is not None and not same_calibration(smap.camera, seq.camera):
        raise MapError(
            f"{seq.root}: calibration differs from the map's (fx {seq.camera.left.fx:.3f} vs "
            f"{smap.camera.left.fx:.3f}, baseline {seq.camera.baseline_m:.4f} vs "
            f"{smap.camera.baseline_m:.4f} m, size {seq.camera.left.width}x"
            f"{seq.camera.left.height} vs {smap.camera.left.width}x{smap.camera.left.height})"
        )
    replaced: list[str] = []
    if smap is not None:
        fp = sequence_fingerprint(seq)
        dups = [i for i, s in enumerate(smap.sessions) if s.fingerprint == fp]
        if dups and not replace_existing:
            raise MapError(duplicate_message(seq.root, smap, dups[0]))
        if dups:
            replaced = [smap.sessions[i].name for i in dups]
            smap = without_sessions(smap, dups, config)
    t0 = time.perf_counter()
    session = session_from_sequence(seq, vocabulary, config, progress)
    if gps is not None:
        from fabslam.app.gpsmap import session_gps

        session = replace(session, gps=session_gps(session, gps, config))
    t_front = time.perf_counter()
    if smap is not None and replace_existing:
        # Recognised by the session's own data (maps that predate fingerprints).
        dups = [i for i, _ in duplicate_sessions(smap, [session])]
        if dups:
            replaced += [smap.sessions[i].name for i in dups]
            smap = without_sessions(smap, dups, config)
    new_map, report = join_into_map(smap, [session], seq.camera, vocabulary, config, t0, t_front,
                            gps_frame=gps_frame)
    return new_map, replace(report, replaced=tuple(replaced))


def join_session(
    smap: SessionMap | None,
    session: Session,
    camera: StereoCamera,
    vocabulary: Vocabulary,
    config: RunConfig | None = None,
) -> tuple[SessionMap, MapUpdate]:
    """Add a session whose frontend already ran (elsewhere: `fabslam batch`'s workers) to a
    map, or start a map with it: the join `add_session` does after its frontend.

    Args:
        smap: the map, or None to start one.
        session: the session (`session_from_sequence` with the map's vocabulary).
        camera: its calibration.
        vocabulary: the map's vocabulary (for a new map: the one it will keep).
        config: run settings.

    Returns:
        The new map and the addition's report (its "frontend" timing is 0: the frontend
        was timed where it ran).

    Raises:
        MapError: the calibration differs from the map's, or the map holds the same
            recording already.
    """
    config = config or RunConfig()
    if smap is not None:
        differences = calibration_differences(camera, smap.camera)
        if differences:
            raise MapError(f"{session.source}: calibration differs from the map's: "
                           + ", ".join(differences) + " (sequence vs map)")
    t0 = time.perf_counter()
    return join_into_map(smap, [session], camera, vocabulary, config, t0, t0)


def without_sessions(
    smap: SessionMap, drop: Sequence[int], config: RunConfig | None = None
) -> SessionMap | None:
    """The map rebuilt from its sessions except `drop` (None when none is left).

    Closures are searched and the graph optimised again over the remaining sessions, as if
    they had been added in their order.
    """
    keep = [s for i, s in enumerate(smap.sessions) if i not in set(drop)]
    if not keep:
        return None
    logger.info("rebuilding the map without session(s) %s", sorted(set(drop)))
    return join_sessions(None, keep, smap.camera, smap.vocabulary, config,
                         gps_frame=smap.gps_frame)[0]


def requantised(smap: SessionMap, vocabulary: Vocabulary) -> SessionMap:
    """The map with every keyframe's words re-quantised with another vocabulary."""
    sessions = tuple(
        replace(s, words=tuple(keyframe_words(vocabulary, s.descriptors)))
        for s in smap.sessions
    )
    return SessionMap(smap.camera, vocabulary, sessions, smap.graph, smap.loops,
                      smap.gps_frame)


def same_vocabulary(a: Vocabulary, b: Vocabulary) -> bool:
    return a.words.shape == b.words.shape and bool(np.array_equal(a.words, b.words))


def merge_maps(
    map_a: SessionMap, map_b: SessionMap, config: RunConfig | None = None,
    names: tuple[str, str] = ("the first map", "the second map"),
) -> tuple[SessionMap, MergeReport]:
    """Merge two independently built maps into one (map_a's vocabulary and frame).

    Args:
        map_a: the map whose vocabulary and frame the result keeps.
        map_b: the map joined to it.
        config: run settings (closure detection, verification, optimisation).
        names: how error messages name the two maps (their folders, say).

    Returns:
        The merged map and the report (`MergeReport`: the join's `MapUpdate` and whether
        map_b's words were re-quantised with map_a's vocabulary).

    Raises:
        MapError: the maps' calibrations differ (both named, the differing values given).
    """
    config = config or RunConfig()
    differences = calibration_differences(map_a.camera, map_b.camera)
    if differences:
        raise MapError(f"{names[0]} and {names[1]} were built with different calibrations: "
                       + ", ".join(differences))
    for i, j in duplicate_sessions(map_a, map_b.sessions):
        raise MapError(f"{names[1]}'s session {j} ({map_b.sessions[j].name}) is the same "
                       f"recording as {names[0]}'s session {i} ({map_a.sessions[i].name}); "
                       "a map cannot hold one recording twice")
    t0 = time.perf_counter()
    requant = not same_vocabulary(map_a.vocabulary, map_b.vocabulary)
    if requant:
        logger.info("vocabularies differ: re-quantising the second map's keyframes")
        map_b = requantised(map_b, map_a.vocabulary)
    n_a = len(map_a.sessions)
    graph_b = shift_sessions(map_b.graph, n_a)
    shift = map_a.graph.next_edge_id()
    loops_b = [replace(c, query=(c.query[0] + n_a, c.query[1]),
                       match=(c.match[0] + n_a, c.match[1]),
                       edge_id=c.edge_id + shift if c.edge_id >= 0 else -1)
               for c in map_b.loops]
    sessions_b, frame = list(map_b.sessions), map_a.gps_frame
    if map_b.gps_frame is not None:
        from fabslam.app.gpsmap import convert_sessions_gps

        sessions_b, frame = convert_sessions_gps(sessions_b, map_b.gps_frame, map_a.gps_frame,
                                                 f"{names[0]} and {names[1]}")
    if frame is not None and map_a.gps_frame is None:
        map_a = replace(map_a, gps_frame=frame)
    new_map, update = join_into_map(map_a, sessions_b, map_a.camera, map_a.vocabulary,
                            config, t0, t0, new_graph=graph_b, new_loops=loops_b)
    return new_map, MergeReport(update, requant)


def merge_map_folders(
    map_a: str | Path, map_b: str | Path, out: str | Path, config: RunConfig | None = None,
    *, wait: bool = True, force: bool = False,
) -> MergeSummary:
    """What `fabslam merge` does: two map folders merged into a third (inputs unchanged).

    Args:
        map_a, map_b: the two map folders (`merge_maps`: map_a's vocabulary and frame).
        out: the merged map folder: absent, empty or a map (replaced atomically).
        config: run settings.
        wait: another process writing `out` (holding its lock): wait for it (logged), or
            fail at once.
        force: replace `out` even if it holds files fabslam did not write.

    Returns:
        The `merge_maps` report, the output folder and the resolved run configuration
        (`MergeSummary`).

    Raises:
        MapError: a folder is not a map, the two are one map, the calibrations differ
            (both maps named), or they hold the same recording.
        OutputError: `out` holds what fabslam did not write (and not `force`), or is
            locked by another writer (and not `wait`).
    """
    config = config or RunConfig()
    map_a, map_b, out = Path(map_a), Path(map_b), Path(out)
    if map_a.resolve() == map_b.resolve():
        raise MapError(f"{map_a}: merging a map with itself (give two different maps)")
    check_output_dir(out, "map", ("map.json",), force)  # before the maps are read
    # `out` may be one of the inputs or another writer's map: one writer at a time.
    with path_lock(out, wait=wait, what="map"):
        merged, report = merge_maps(load_map(map_a), load_map(map_b), config,
                                    names=(str(map_a), str(map_b)))
        save_map(out, merged, force=force)
    return MergeSummary(report, out, config)


__all__ = [
    "JoinReport",
    "MapUpdate",
    "MergeReport",
    "MergeSummary",
    "add_session",
    "evaluate_map",
    "join_session",
    "join_sessions",
    "map_from_run",
    "merge_map_folders",
    "merge_maps",
    "prealign",
    "requantised",
    "same_vocabulary",
    "session_from_frontend",
    "session_from_sequence",
    "without_sessions",
]
