"""Multi-session maps in memory: the records and the component bookkeeping.

A map holds several sessions (drives of the same area) in one pose graph. Session s owns the
graph vertices (s, k), k its keyframe ids (gtsam symbol 'a' + s). Sessions joined by accepted
loop closures form a component and share one frame; a session with no closure to the others
is its own component, kept in its own frame (reported, never forced into a wrong one).

The folder these records are written to and read from is `backend.maps.storage`'s.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from appearance.vocabulary import Vocabulary
from backend.graph.posegraph import PoseGraph
from backend.maps.loops import LoopCandidate
from fabslam.core.camera import PinholeCamera, StereoCamera
from fabslam.core.errors import FabslamError, MapError
from vo_frontend.stereo import VOResult


@dataclass(frozen=True)
class SessionGps:
    """A session's GPS fixes in the map's ENU frame, with the session's receiver clock.

    Attributes:
        t: (F,) receiver times (s), strictly increasing.
        p_enu: (F, 3) positions in the map's ENU frame (m: east, north, up).
        sigma_m: (F,) 1-sigma position noise (m, isotropic).
        clock_shift_s: keyframe time minus receiver time (s): a fix stamped t belongs to
            sequence time t + clock_shift_s (estimated per session).
        offset_s: the same relative to starting both logs together (s).
        source: the log the fixes were read from.
    """

    t: np.ndarray
    p_enu: np.ndarray
    sigma_m: np.ndarray
    clock_shift_s: float
    offset_s: float = 0.0
    source: str = ""

    def __post_init__(self) -> None:
        t = np.asarray(self.t, dtype=np.float64).reshape(-1)
        p = np.asarray(self.p_enu, dtype=np.float64)
        sigma = np.asarray(self.sigma_m, dtype=np.float64).reshape(-1)
        if p.shape != (len(t), 3) or sigma.shape != t.shape:
            raise MapError(f"SessionGps: expected t (F,), p_enu (F, 3), sigma_m (F,), found "
                           f"{t.shape}, {p.shape}, {sigma.shape}")
        if not (np.isfinite(t).all() and np.isfinite(p).all() and np.all(sigma > 0)
                and np.isfinite([self.clock_shift_s, self.offset_s]).all()):
            raise MapError("SessionGps: times, positions and clock must be finite, sigmas "
                           "positive")
        if np.any(np.diff(t) <= 0):
            raise MapError("SessionGps: times must be strictly increasing")
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "p_enu", p)
        object.__setattr__(self, "sigma_m", sigma)
        object.__setattr__(self, "clock_shift_s", float(self.clock_shift_s))
        object.__setattr__(self, "offset_s", float(self.offset_s))


@dataclass(frozen=True)
class MapGpsFrame:
    """The one ENU frame every GPS session of a map is expressed in.

    Attributes:
        origin_lat_lon_h: geodetic origin (WGS84 deg, deg, m) of the ENU frame, or None when
            it came from a local ENU log (then every later log must be local ENU too).
        source: the log that set the frame.
        T_enu_w: (4, 4) pose of the GPS-linked component's frame in ENU, None before any
            fusion.
        joined: sessions whose GPS was fused: one frame together, whatever their closures.
    """

    origin_lat_lon_h: tuple[float, float, float] | None
    source: str = ""
    T_enu_w: np.ndarray | None = None
    joined: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if self.origin_lat_lon_h is not None:
            o = tuple(float(v) for v in self.origin_lat_lon_h)
            if len(o) != 3 or not np.isfinite(o).all() or not -90 <= o[0] <= 90:
                raise MapError(f"MapGpsFrame: bad geodetic origin {self.origin_lat_lon_h!r}")
            object.__setattr__(self, "origin_lat_lon_h", o)
        if self.T_enu_w is not None:
            T = np.asarray(self.T_enu_w, dtype=np.float64)
            if T.shape != (4, 4) or not np.isfinite(T).all():
                raise MapError("MapGpsFrame: T_enu_w must be a finite (4, 4) pose")
            object.__setattr__(self, "T_enu_w", T)
        object.__setattr__(self, "joined", tuple(sorted(int(s) for s in self.joined)))

    def record(self) -> dict[str, Any]:
        """The map.json record."""
        return {"origin_lat_lon_h": None if self.origin_lat_lon_h is None
                else list(self.origin_lat_lon_h), "source": self.source,
                "T_enu_w": None if self.T_enu_w is None else self.T_enu_w.tolist(),
                "joined": list(self.joined)}


@dataclass(frozen=True)
class Session:
    """One drive in a map.

    Attributes:
        name: short name (e.g. the sequence name).
        source: the sequence folder it was built from.
        vo: keyframes (poses in the session's own VO frame), odometry edges and per-frame
            references.
        descriptors: per keyframe, (N_k, 128) appearance descriptors (kept so that a merge
            with a map of another vocabulary can re-quantise).
        words: per keyframe, sorted observed word ids.
        timestamps: (N,) frame times (s).
        ground_truth: (N, 4, 4) per-frame cam0 poses in the session's own frame, or None.
        world_ground_truth: (N, 4, 4) per-frame poses in a frame common to all sessions
            (e.g. the synthetic town's), or None.
        fingerprint: hash of the input sequence's content (`sequence_fingerprint`), "" when
            unknown (maps written before it was recorded); recognises the same recording
            added twice whatever its path.
        gps: the session's GPS fixes in the map's ENU frame, or None.
    """

    name: str
    source: str
    vo: VOResult
    descriptors: tuple[np.ndarray, ...]
    words: tuple[np.ndarray, ...]
    timestamps: np.ndarray
    ground_truth: np.ndarray | None = None
    world_ground_truth: np.ndarray | None = None
    fingerprint: str = ""
    gps: SessionGps | None = None

    def __post_init__(self) -> None:
        k = len(self.vo.keyframes)
        if len(self.descriptors) != k or len(self.words) != k:
            raise MapError(
                f"session {self.name}: {k} keyframes but {len(self.descriptors)} descriptor "
                f"sets and {len(self.words)} word lists"
            )
        n = len(self.vo.frame_keyframe)
        if np.shape(self.timestamps) != (n,):
            raise MapError(f"session {self.name}: {n} frames but {np.shape(self.timestamps)} times")
        for name in ("ground_truth", "world_ground_truth"):
            gt = getattr(self, name)
            if gt is not None and np.shape(gt) != (n, 4, 4):
                raise MapError(f"session {self.name}: {name} has shape {np.shape(gt)}, "
                               f"expected ({n}, 4, 4)")


@dataclass(frozen=True)
class SessionMap:
    """Sessions, their joint pose graph, loop closures and the vocabulary.

    Attributes:
        camera: the stereo calibration every session shares.
        vocabulary: the vocabulary of every session's words.
        sessions: the sessions; session s owns graph vertices (s, k).
        graph: the pose graph of all sessions (optimised poses).
        loops: every loop candidate with its verdict.
        gps_frame: the map's ENU frame once a session brought GPS, else None.
    """

    camera: StereoCamera
    vocabulary: Vocabulary
    sessions: tuple[Session, ...]
    graph: PoseGraph
    loops: tuple[LoopCandidate, ...]
    gps_frame: MapGpsFrame | None = None

    def __post_init__(self) -> None:
        expected = sum(len(s.vo.keyframes) for s in self.sessions)
        if self.graph.n_vertices != expected:
            raise MapError(f"map graph has {self.graph.n_vertices} vertices, sessions have "
                           f"{expected} keyframes")

    def components(self) -> list[list[int]]:
        """Sessions grouped by the accepted closures that join them, and by GPS: the sessions
        whose GPS was fused share one frame (sorted, first = lowest)."""
        joined = self.gps_frame.joined if self.gps_frame is not None else ()
        return session_components(len(self.sessions), self.loops, joined)

    def joined_by_gps(self) -> list[int]:
        """Sessions that share their component's frame through GPS only: no chain of accepted
        closures links them to the component's first GPS-fused session."""
        if self.gps_frame is None or len(self.gps_frame.joined) < 2:
            return []
        by_loops = session_components(len(self.sessions), self.loops)
        part = {s: k for k, comp in enumerate(by_loops) for s in comp}
        anchor = part[self.gps_frame.joined[0]]
        return [s for s in self.gps_frame.joined if part[s] != anchor]

    def session_poses(self, s: int) -> np.ndarray:
        """(K, 4, 4) keyframe poses of session s in its component's frame."""
        rows = np.flatnonzero(self.graph.sessions == s)
        order = rows[np.argsort(self.graph.indices[rows])]
        return self.graph.T_w_x[order]

    def frame_poses(self, s: int) -> np.ndarray:
        """(N, 4, 4) per-frame poses of session s in its component's frame."""
        return self.sessions[s].vo.frame_poses(self.session_poses(s))


def sequence_fingerprint(seq: Any) -> str:
    """Hash of what identifies a recording: frame count, timestamps, calibration, and the
    bytes of its first, middle and last left images (not its path: a copy is the same
    recording).

    Args:
        seq: a `sequences.base.Sequence`.
    """
    h = hashlib.sha256()
    h.update(np.int64(len(seq)).tobytes())
    h.update(np.ascontiguousarray(seq.timestamps, np.float64).tobytes())
    cam = seq.camera
    h.update(json.dumps(camera_record(cam) if isinstance(cam, StereoCamera) else
                        repr(cam), sort_keys=True).encode())
    n = len(seq.left_paths)
    for i in sorted({0, n // 2, n - 1}):
        try:
            h.update(Path(seq.left_paths[i]).read_bytes())
        except OSError as exc:
            raise MapError(f"{seq.left_paths[i]}: cannot read ({exc.strerror})") from exc
    return h.hexdigest()[:32]


def _content_key(s: Session) -> str:
    """Hash of a session's own data (times and first keyframe's features): recognises a
    session copied from one map into another, with or without a recorded fingerprint."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(s.timestamps, np.float64).tobytes())
    if s.vo.keyframes:
        kf = s.vo.keyframes[0]
        h.update(np.ascontiguousarray(kf.descriptors).tobytes())
        h.update(np.ascontiguousarray(kf.keypoints, np.float32).tobytes())
    return h.hexdigest()[:32]


def same_recording(a: Session, b: Session) -> bool:
    """True when two sessions come from the same recording (by content, not by path)."""
    if a.fingerprint and a.fingerprint == b.fingerprint:
        return True
    return _content_key(a) == _content_key(b)


def duplicate_sessions(smap: SessionMap, sessions: Sequence[Session]) -> list[tuple[int, int]]:
    """(map session, new session) index pairs of the same recording."""
    return [(i, j) for j, new in enumerate(sessions) for i, old in enumerate(smap.sessions)
            if same_recording(old, new)]


def session_components(
    n_sessions: int, loops: Sequence[LoopCandidate], linked: Sequence[int] = ()
) -> list[list[int]]:
    """Connected components of sessions under accepted inter-session closures, the sessions
    in `linked` (e.g. those joined by GPS) counted as one more link between them all."""
    parent = list(range(n_sessions))

    def find(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    links = [(c.query[0], c.match[0]) for c in loops if c.accepted and c.query[0] != c.match[0]]
    links += [(int(linked[0]), int(s)) for s in linked[1:]]
    for a, b in links:
        ra, rb = find(a), find(b)
        if ra != rb:
            parent[max(ra, rb)] = min(ra, rb)
    groups: dict[int, list[int]] = {}
    for s in range(n_sessions):
        groups.setdefault(find(s), []).append(s)
    return sorted(groups.values())


def camera_record(camera: StereoCamera) -> dict:
    """JSON record of a rectified stereo camera."""
    c = camera.left
    return {"fx": c.fx, "fy": c.fy, "cx": c.cx, "cy": c.cy, "width": c.width,
            "height": c.height, "baseline_m": camera.baseline_m}


def camera_from_record(rec: dict, where: Path) -> StereoCamera:
    """The stereo camera of a `camera_record`; a bad record is a MapError naming `where`."""
    try:
        left = PinholeCamera(float(rec["fx"]), float(rec["fy"]), float(rec["cx"]),
                             float(rec["cy"]), int(rec["width"]), int(rec["height"]))
        return StereoCamera(left, float(rec["baseline_m"]))
    except (KeyError, TypeError, ValueError, FabslamError) as exc:
        raise MapError(f"{where}: bad camera record ({exc})") from exc


def same_calibration(a: StereoCamera, b: StereoCamera, rtol: float = 1e-6) -> bool:
    """True when two stereo cameras have the same intrinsics, size and baseline."""
    return not calibration_differences(a, b, rtol)


def calibration_differences(a: StereoCamera, b: StereoCamera, rtol: float = 1e-6) -> list[str]:
    """The calibration values in which two stereo cameras differ, as "name a vs b" texts
    (e.g. "fx 240.000 vs 250.000"); empty when they agree (see `same_calibration`)."""
    ra, rb = camera_record(a), camera_record(b)
    digits = {"width": 0, "height": 0, "baseline_m": 4}  # pixels whole, metres to 0.1 mm
    return [f"{k} {ra[k]:.{digits.get(k, 3)}f} vs {rb[k]:.{digits.get(k, 3)}f}"
            for k in ra if not np.isclose(ra[k], rb[k], rtol=rtol, atol=1e-9)]


__all__ = [
    "MapGpsFrame",
    "Session",
    "SessionGps",
    "SessionMap",
    "calibration_differences",
    "camera_from_record",
    "camera_record",
    "duplicate_sessions",
    "same_calibration",
    "same_recording",
    "sequence_fingerprint",
    "session_components",
]
