"""What a map is, as typed records: its accuracy against ground truth (`evaluate_map`) and the
report `fabslam export` writes (`map_report`: sessions, components, closures, metrics, GPS).

Every record is frozen and has `as_dict()`, the JSON it is written or printed as.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from backend.evaluation.metrics import compare
from backend.maps.sessions import SessionMap, camera_record
from fabslam.core.poses_io import Trajectory

if TYPE_CHECKING:  # gpsmap (the GPS readers, PROJ) is imported only for a map with GPS
    from fabslam.app.gpsmap import GpsAccuracy


@dataclass(frozen=True)
class SessionAccuracy:
    """One session of a map against its own ground truth.

    Attributes:
        session, name, frames: the session's index, name and frame count.
        ate_alone_m: ATE RMSE of its frames after its own SE3 alignment (m); None without
            ground truth.
    """

    session: int
    name: str
    frames: int
    ate_alone_m: float | None = None

    def as_dict(self) -> dict[str, Any]:
        """The JSON record; "ate_alone_m" only with ground truth."""
        out: dict[str, Any] = {"session": self.session, "name": self.name,
                               "frames": self.frames}
        if self.ate_alone_m is not None:
            out["ate_alone_m"] = self.ate_alone_m
        return out


@dataclass(frozen=True)
class ComponentAccuracy:
    """One component (sessions joined by accepted closures, one frame) against world ground
    truth, all its sessions under one SE3 alignment.

    Attributes:
        sessions: the component's session indices.
        ate_joint_m: ATE RMSE of all its frames together (m); None unless every session in
            it has world ground truth.
        ate_joint_per_session_m: session name -> ATE RMSE of that session's frames within
            the joint alignment (m); None with `ate_joint_m`.
    """

    sessions: tuple[int, ...]
    ate_joint_m: float | None = None
    ate_joint_per_session_m: dict[str, float] | None = None

    def as_dict(self) -> dict[str, Any]:
        """The JSON record; the joint ATEs only with world ground truth."""
        out: dict[str, Any] = {"sessions": list(self.sessions)}
        if self.ate_joint_m is not None:
            out["ate_joint_m"] = self.ate_joint_m
            out["ate_joint_per_session_m"] = dict(self.ate_joint_per_session_m or {})
        return out


@dataclass(frozen=True)
class MapAccuracy:
    """A map's accuracy (`evaluate_map`): every session alone, every component in one frame."""

    sessions: tuple[SessionAccuracy, ...]
    components: tuple[ComponentAccuracy, ...]

    def as_dict(self) -> dict[str, Any]:
        return {"sessions": [s.as_dict() for s in self.sessions],
                "components": [c.as_dict() for c in self.components]}


def _ate_rmse(metrics: dict[str, object]) -> float:
    value = metrics["ate_rmse_m"]
    assert isinstance(value, float)  # `compare` always gives the ATE (np.float64 is a float)
    return value


def evaluate_map(smap: SessionMap) -> MapAccuracy:
    """Accuracy of every session alone and of each component in one common frame.

    Per session: ATE against its own ground truth with its own SE3 alignment. Per component
    (when every session in it has world ground truth): one SE3 alignment for all its sessions
    together, and each session's ATE within it.
    """
    sessions = []
    for s, sess in enumerate(smap.sessions):
        ate = None
        if sess.ground_truth is not None:
            ev = compare(Trajectory(sess.timestamps, smap.frame_poses(s)),
                         Trajectory(sess.timestamps, sess.ground_truth), "se3", by_index=True)
            ate = _ate_rmse(ev.metrics)
        sessions.append(SessionAccuracy(s, sess.name, len(sess.timestamps), ate))
    components = []
    for comp in smap.components():
        if not all(smap.sessions[s].world_ground_truth is not None for s in comp):
            components.append(ComponentAccuracy(tuple(comp)))
            continue
        est = np.concatenate([smap.frame_poses(s) for s in comp])
        ref = np.concatenate([smap.sessions[s].world_ground_truth for s in comp])
        t = np.arange(len(est), dtype=np.float64)
        ev = compare(Trajectory(t, est), Trajectory(t, ref), "se3", by_index=True)
        start = 0
        per = {}
        for s in comp:
            n = len(smap.sessions[s].timestamps)
            e = ev.ate_errors_m[start:start + n]
            per[smap.sessions[s].name] = float(np.sqrt(np.mean(e**2)))
            start += n
        components.append(ComponentAccuracy(tuple(comp), _ate_rmse(ev.metrics), per))
    return MapAccuracy(tuple(sessions), tuple(components))


@dataclass(frozen=True)
class MapSessionRecord:
    """One session of a map as the export report lists it.

    Attributes:
        session, name: index and name.
        source: the sequence it was read from.
        frames, keyframes, segments: counts (segments: tracking segments, >1 after a loss).
        lost_frames: frames that could not be tracked (held at the last pose).
    """

    session: int
    name: str
    source: str
    frames: int
    keyframes: int
    segments: int
    lost_frames: tuple[int, ...]

    def as_dict(self) -> dict[str, Any]:
        return {"session": self.session, "name": self.name, "source": self.source,
                "frames": self.frames, "keyframes": self.keyframes, "segments": self.segments,
                "lost_frames": list(self.lost_frames)}


@dataclass(frozen=True)
class ClosureCounts:
    """Loop-closure candidates of a map, verified and accepted, all and between sessions."""

    candidates: int
    verified: int
    accepted: int
    inter_session_candidates: int
    inter_session_verified: int
    inter_session_accepted: int

    def as_dict(self) -> dict[str, Any]:
        return {"candidates": self.candidates, "verified": self.verified,
                "accepted": self.accepted,
                "inter_session_candidates": self.inter_session_candidates,
                "inter_session_verified": self.inter_session_verified,
                "inter_session_accepted": self.inter_session_accepted}


@dataclass(frozen=True)
class MapGpsReport:
    """A map's GPS: its ENU frame (`MapGpsFrame.record()`: geodetic origin or null, T_enu_w,
    the sessions fused), the sessions joined through GPS only, each GPS session's accuracy."""

    frame: dict[str, Any]
    joined_by_gps: tuple[int, ...]
    sessions: tuple[GpsAccuracy, ...]

    def as_dict(self) -> dict[str, Any]:
        return {"frame": self.frame, "joined_by_gps": list(self.joined_by_gps),
                "sessions": [s.as_dict() for s in self.sessions]}


@dataclass(frozen=True)
class MapReport:
    """A map's summary (report.json of `fabslam export`, `as_dict`).

    Attributes:
        camera: the calibration (`backend.maps.sessions.camera_record`).
        sessions: every session's counts.
        components: sessions joined by accepted closures (one frame each).
        closures: candidate, verified and accepted counts.
        metrics: accuracy against ground truth (`evaluate_map`).
        gps: the map's GPS frame and accuracy, when a session has GPS.
        dense: the dense maps' report (`fabslam.app.dense.DenseResult.report`), when built.
    """

    camera: dict[str, Any]
    sessions: tuple[MapSessionRecord, ...]
    components: list[list[int]]
    closures: ClosureCounts
    metrics: MapAccuracy
    gps: MapGpsReport | None = None
    dense: dict[str, Any] | None = None

    def as_dict(self) -> dict[str, Any]:
        """The JSON record: "gps" and "dense" only when present."""
        out: dict[str, Any] = {
            "camera": self.camera,
            "sessions": [s.as_dict() for s in self.sessions],
            "components": self.components,
            "closures": self.closures.as_dict(),
            "metrics": self.metrics.as_dict(),
        }
        if self.gps is not None:
            out["gps"] = self.gps.as_dict()
        if self.dense is not None:
            out["dense"] = self.dense
        return out


def map_report(smap: SessionMap) -> MapReport:
    """A map's sessions, components, closures and metrics (against ground truth; against GPS
    under `gps` when a session has GPS: the map's ENU frame and, per session,
    `fabslam.app.gpsmap.gps_accuracy`)."""
    loops = smap.loops
    inter = [c for c in loops if c.query[0] != c.match[0]]
    gps = None
    if smap.gps_frame is not None:
        from fabslam.app.gpsmap import gps_accuracy

        gps = MapGpsReport(smap.gps_frame.record(), tuple(smap.joined_by_gps()),
                           tuple(gps_accuracy(smap)))
    return MapReport(
        camera=camera_record(smap.camera),
        sessions=tuple(
            MapSessionRecord(i, s.name, s.source, len(s.timestamps), len(s.vo.keyframes),
                             s.vo.n_segments, tuple(s.vo.lost_frames))
            for i, s in enumerate(smap.sessions)
        ),
        components=smap.components(),
        closures=ClosureCounts(
            candidates=len(loops),
            verified=sum(c.verified for c in loops),
            accepted=sum(c.accepted for c in loops),
            inter_session_candidates=len(inter),
            inter_session_verified=sum(c.verified for c in inter),
            inter_session_accepted=sum(c.accepted for c in inter),
        ),
        metrics=evaluate_map(smap),
        gps=gps,
    )
