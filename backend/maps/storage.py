"""The multi-session map folder on disk: writing, reading, and one writer at a time.

On disk (format "fabslam-map", version MAP_VERSION), one folder:

    map.json              format, version, camera, sessions (name, source, counts), creator
    vocabulary.npz        the vocabulary every session's words were quantised with
    graph.npz             the pose graph of all sessions (arrays of `PoseGraph`, lossless)
    loops.csv             every loop candidate, within and across sessions
    sessions/NN.npz       per session: keyframes (poses, times, features, stereo points),
                          appearance descriptors (float16) and word lists, per-frame references
                          and timestamps, ground truth when it was found, GPS fixes (in the
                          map's ENU frame) and their clock shift when the session had GPS

GPS (optional keys, so maps written before them read unchanged and the version stays 1):
map.json "gps" holds the map's one ENU frame (the geodetic origin set by the first session
with a geodetic log, or null for a local ENU log), T_enu_w (the GPS-linked component's frame
in ENU) and the sessions joined through GPS; each session record's "gps" names its log.

The whole folder is written under a temporary sibling name and switched in when complete
(`fabslam.core.atomic`), so an interrupted write leaves the previous map intact. map.json
carries a random `write_id` per write: a reader that finds the same id before and after
reading the parts has read one version, not a mix. One writer at a time: `update_map` holds
the map's lock for the whole read-modify-write.

Cohesion (over 500 lines, one file format): the map folder's writer, reader, atomic update
under the lock and the reader's cache (`MapReadCache`) share the format's private layout
(the session arrays, records and file identities); split, each would import the others'
internals.
"""

from __future__ import annotations

import csv
import json
import os
import secrets
import shutil
import zipfile
import zlib
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import IO, Any, TypeVar

import numpy as np
from numpy.typing import DTypeLike

from appearance.vocabulary import load_vocabulary, save_vocabulary
from backend.graph.posegraph import PoseGraph
from backend.maps.loops import LOOP_FIELDS, LoopCandidate, loops_csv
from backend.maps.records import (
    MapGpsFrame,
    Session,
    SessionGps,
    SessionMap,
    camera_from_record,
    camera_record,
)
from fabslam.core import __version__
from fabslam.core.atomic import (
    atomic_directory,
    atomic_file,
    clean_leftovers,
    path_lock,
    write_text_atomic,
)
from fabslam.core.errors import FabslamError, GraphError, MapError
from fabslam.core.jsonutil import dumps
from vo_frontend.keyframes import Keyframe, OdometryEdge
from vo_frontend.stereo import VOResult

MAP_FORMAT = "fabslam-map"
MAP_VERSION = 1

_GRAPH_FIELDS = ("sessions", "indices", "T_w_x", "edge_kind", "edge_a", "edge_b", "T_a_b",
                 "information", "edge_id", "fixed")


def _ragged(
    arrays: list[np.ndarray], dtype: DTypeLike, width: int
) -> tuple[np.ndarray, np.ndarray]:
    offsets = np.r_[0, np.cumsum([len(a) for a in arrays])].astype(np.int64)
    flat = (np.concatenate(arrays).astype(dtype) if arrays and offsets[-1]
            else np.zeros((0, width) if width else 0, dtype))
    return flat.reshape((-1, width) if width else -1), offsets


def _unragged(flat: np.ndarray, offsets: np.ndarray) -> tuple[np.ndarray, ...]:
    return tuple(flat[offsets[i]:offsets[i + 1]] for i in range(len(offsets) - 1))


def _points_c(kf: Keyframe) -> np.ndarray:
    if kf.points_c is None:
        raise MapError(f"keyframe {kf.id} has no points_c: a map holds stereo keyframes only")
    return kf.points_c


def _session_arrays(s: Session) -> dict[str, Any]:
    kfs = s.vo.keyframes
    kp, kp_off = _ragged([kf.keypoints for kf in kfs], np.float32, 2)
    des, _ = _ragged([kf.descriptors for kf in kfs], np.uint8, 32)
    # Stereo keyframes, the only ones a map holds, all have points_c.
    pts, _ = _ragged([_points_c(kf) for kf in kfs], np.float64, 3)
    app, app_off = _ragged(list(s.descriptors), np.float16, 128)
    words, words_off = _ragged(list(s.words), np.int32, 0)
    edges = s.vo.edges
    arrays = {
        "kf_id": np.array([kf.id for kf in kfs], np.int64),
        "kf_frame": np.array([kf.frame_index for kf in kfs], np.int64),
        "kf_t": np.array([kf.t for kf in kfs]),
        "kf_T_w_c": np.stack([kf.T_w_c for kf in kfs]),
        "kf_segment": np.array([kf.segment for kf in kfs], np.int64),
        "kp": kp, "kp_off": kp_off, "orb": des, "points_c": pts,
        "app": app, "app_off": app_off, "words": words, "words_off": words_off,
        "edge_ij": np.array([[e.i, e.j] for e in edges], np.int64).reshape(-1, 2),
        "edge_T": np.array([e.T_i_j for e in edges]).reshape(-1, 4, 4),
        "edge_info": np.array([e.information for e in edges]).reshape(-1, 6, 6),
        "frame_keyframe": s.vo.frame_keyframe, "T_kf_frame": s.vo.T_kf_frame,
        "frame_segment": s.vo.frame_segment,
        "lost_frames": np.array(s.vo.lost_frames, np.int64),
        "timestamps": s.timestamps,
    }
    if s.ground_truth is not None:
        arrays["ground_truth"] = s.ground_truth
    if s.world_ground_truth is not None:
        arrays["world_ground_truth"] = s.world_ground_truth
    if s.gps is not None:
        arrays.update(gps_t=s.gps.t, gps_p_enu=s.gps.p_enu, gps_sigma_m=s.gps.sigma_m,
                      gps_clock=np.array([s.gps.clock_shift_s, s.gps.offset_s]))
    return arrays


def _session_from_record(arrays: dict, rec: dict, where: Path) -> Session:
    """The session of a file's arrays and its map.json record (name, source, fingerprint,
    GPS log name)."""
    sess = _session_from_arrays(arrays, rec["name"], rec["source"], where)
    fp = rec.get("fingerprint")
    if isinstance(fp, str):
        sess = replace(sess, fingerprint=fp)
    if sess.gps is not None and isinstance(rec.get("gps"), dict):
        sess = replace(sess, gps=replace(sess.gps, source=str(rec["gps"].get("source", ""))))
    return sess


def _session_from_arrays(a: dict, name: str, source: str, where: Path) -> Session:
    try:
        kp = _unragged(a["kp"], a["kp_off"])
        orb = _unragged(a["orb"], a["kp_off"])
        pts = _unragged(a["points_c"], a["kp_off"])
        kfs = tuple(
            Keyframe(int(a["kf_id"][k]), int(a["kf_frame"][k]), float(a["kf_t"][k]),
                     a["kf_T_w_c"][k], int(a["kf_segment"][k]), kp[k], orb[k], pts[k])
            for k in range(len(a["kf_id"]))
        )
        edges = tuple(OdometryEdge(int(i), int(j), T, info) for (i, j), T, info
                      in zip(a["edge_ij"], a["edge_T"], a["edge_info"], strict=True))
        vo = VOResult(kfs, edges, a["frame_keyframe"], a["T_kf_frame"], a["frame_segment"],
                      tuple(int(x) for x in a["lost_frames"]), {})
        app = tuple(x.astype(np.float32) for x in _unragged(a["app"], a["app_off"]))
        words = _unragged(a["words"], a["words_off"])
        gps = None
        if "gps_t" in a:
            gps = SessionGps(a["gps_t"], a["gps_p_enu"], a["gps_sigma_m"],
                             float(a["gps_clock"][0]), float(a["gps_clock"][1]))
        return Session(name, source, vo, app, words, a["timestamps"], a.get("ground_truth"),
                       a.get("world_ground_truth"), gps=gps)
    except (KeyError, ValueError, IndexError, TypeError, FabslamError) as exc:
        raise MapError(f"{where}: corrupt session record ({type(exc).__name__}: {exc})") from exc


# zlib level of the map's .npz files. numpy's savez_compressed uses 6; level 1 wrote a demo
# session (195 keyframes) in 1.4 instead of 2.5 s of CPU, 3 % larger (38.2 vs 37.3 MB):
# appearance descriptors, most of the bytes, hardly compress at any level.
_NPZ_LEVEL = 1
# Arrays stored without compression: ORB descriptors are 256 random-looking bits, which zlib
# cannot shrink (a demo session's 7.19 MB became 7.15 MB at level 1, for 0.2 s of CPU).
_NPZ_STORED = frozenset({"orb"})


def _savez(path: Path | IO[bytes], arrays: dict[str, Any]) -> None:
    """`np.savez_compressed` at `_NPZ_LEVEL` (the `_NPZ_STORED` arrays uncompressed) into a
    file path or an open binary file: the same .npz layout, read by `np.load`."""
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED, compresslevel=_NPZ_LEVEL) as zf:
        for name, value in arrays.items():
            # a member opened by name takes the archive's method (and level) of the moment
            zf.compression = zipfile.ZIP_STORED if name in _NPZ_STORED else zipfile.ZIP_DEFLATED
            with zf.open(f"{name}.npy", "w", force_zip64=True) as fh:
                np.lib.format.write_array(fh, np.asanyarray(value), allow_pickle=False)


def save_session_file(path: str | os.PathLike[str], session: Session) -> Path:
    """One session's file exactly as `save_map` writes it (its sessions/NN.npz), for a later
    `save_map(..., unchanged={index: path})` to link instead of compressing it again: a caller
    that has a session well before its map (the demo, while the other sessions still run)
    pays the compression then (a demo session's 1.0-1.4 s of CPU).

    Returns:
        `path` (written atomically, `atomic_file`).

    Raises:
        OutputError: `path` cannot be written (the message names it).
    """
    path = Path(path)
    with atomic_file(path, "wb") as fh:
        _savez(fh, _session_arrays(session))
    return path


def save_map(
    path: str | os.PathLike[str], smap: SessionMap, force: bool = False,
    unchanged: dict[int, Path] | None = None,
) -> Path:
    """Write a map folder atomically (a previous map at `path` survives until complete).

    Args:
        path: the map folder.
        smap: the map.
        force: replace `path` even if it holds something that is not a map.
        unchanged: session index -> a session file that holds exactly that session (the
            previous version's, when the session was loaded from it and not changed): linked
            (or copied) instead of compressed again. Adding a session to a map then writes
            the new session, the graph and the loops, not every session again (at zlib level
            6 the 8 sessions of `benchmarks/batch.py` took 2.7 s of CPU to write).

    Raises:
        OutputError: `path` holds something that is not a map (and not `force`), or cannot
            be written.
    """
    path = Path(path)
    with atomic_directory(path, kind="map", legacy=("map.json",), force=force) as tmp:
        save_vocabulary(smap.vocabulary, tmp / "vocabulary.npz")
        g = smap.graph
        _savez(tmp / "graph.npz", {**{f: getattr(g, f) for f in _GRAPH_FIELDS},
                                   "t": g.t if g.t is not None else np.zeros(0),
                                   "has_t": np.asarray(g.t is not None)})
        (tmp / "sessions").mkdir()
        for s, sess in enumerate(smap.sessions):
            target = tmp / "sessions" / f"{s:02d}.npz"
            source = (unchanged or {}).get(s)
            if source is None or not _link_or_copy(source, target):
                _savez(target, _session_arrays(sess))
        write_text_atomic(tmp / "loops.csv", loops_csv(smap.loops))
        meta = {
            "format": MAP_FORMAT,
            "version": MAP_VERSION,
            "created_by": f"fabslam {__version__}",
            "write_id": secrets.token_hex(8),
            "camera": camera_record(smap.camera),
            "sessions": [
                {"name": s.name, "source": s.source, "keyframes": len(s.vo.keyframes),
                 "frames": len(s.timestamps), "file": f"sessions/{i:02d}.npz",
                 "fingerprint": s.fingerprint, **_gps_record(smap, i)}
                for i, s in enumerate(smap.sessions)
            ],
            "components": smap.components(),
        }
        if smap.gps_frame is not None:
            meta["gps"] = smap.gps_frame.record()
        write_text_atomic(tmp / "map.json", dumps(meta))
    return path


def _link_or_copy(source: Path, target: Path) -> bool:
    """Hard-link `source` as `target` (the same file system: the map's temporary sibling),
    else copy it; False when neither works (the caller writes the file afresh)."""
    try:
        os.link(source, target)
        return True
    except OSError:
        pass
    try:
        shutil.copyfile(source, target)
        return True
    except OSError:
        return False


def _gps_record(smap: SessionMap, i: int) -> dict[str, Any]:
    """A session's GPS entry of map.json (nothing for a session without GPS)."""
    g = smap.sessions[i].gps
    if g is None:
        return {}
    return {"gps": {"source": g.source, "fixes": len(g.t), "clock_shift_s": g.clock_shift_s,
                    "offset_s": g.offset_s, "joined_by_gps": i in smap.joined_by_gps()}}


def _gps_frame_from_record(rec: object, where: Path) -> MapGpsFrame | None:
    if rec is None:
        return None
    try:
        assert isinstance(rec, dict)
        origin = rec.get("origin_lat_lon_h")
        T = rec.get("T_enu_w")
        return MapGpsFrame(None if origin is None else tuple(origin), str(rec.get("source", "")),
                           None if T is None else np.asarray(T, dtype=np.float64),
                           tuple(rec.get("joined", ())))
    except (AssertionError, TypeError, ValueError, FabslamError) as exc:
        raise MapError(f"{where}: bad \"gps\" record ({exc})") from exc


def is_map(path: str | os.PathLike[str]) -> bool:
    """True when `path` is a folder with a map.json."""
    return (Path(path) / "map.json").is_file()


def read_map_meta(path: str | os.PathLike[str]) -> dict:
    """The map.json of a map folder, checked for format and version.

    Raises:
        MapError: not a map folder, unreadable, or a format/version this fabslam cannot read.
    """
    path = Path(path)
    meta_path = path / "map.json"
    if not meta_path.is_file():
        clean_leftovers(path)
    if not meta_path.is_file():
        raise MapError(f"{path}: not a fabslam map (no map.json)")
    try:
        meta = json.loads(meta_path.read_bytes().decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise MapError(f"{meta_path}: not UTF-8 text (byte {exc.start}); the file is "
                       "damaged") from exc
    except (OSError, ValueError) as exc:
        raise MapError(f"{meta_path}: unreadable ({exc})") from exc
    if not isinstance(meta, dict) or meta.get("format") != MAP_FORMAT:
        raise MapError(f"{meta_path}: not a fabslam map (format {meta.get('format')!r}, "
                       f"expected {MAP_FORMAT!r})" if isinstance(meta, dict)
                       else f"{meta_path}: not a fabslam map")
    version = meta.get("version")
    if not isinstance(version, int) or isinstance(version, bool):
        # Not "version 1, this fabslam reads version 1" for a version written as "1".
        raise MapError(f"{meta_path}: \"version\" must be an integer, found {version!r}")
    if version != MAP_VERSION:
        raise MapError(
            f"{meta_path}: map format version {version}, this fabslam {__version__} reads "
            f"version {MAP_VERSION} (no migration from {version} exists; rebuild the map "
            "from its sequences)"
        )
    recs = meta.get("sessions")
    if not isinstance(recs, list):
        raise MapError(f"{meta_path}: \"sessions\" must be a list of session records, found "
                       f"{type(recs).__name__}")
    for i, rec in enumerate(recs):
        if not isinstance(rec, dict):
            raise MapError(f"{meta_path}: session record {i} is not an object")
        for key in ("name", "source", "file"):
            if not isinstance(rec.get(key), str):
                raise MapError(f"{meta_path}: session record {i} has no {key!r} string")
        f = Path(rec["file"])
        if f.is_absolute() or ".." in f.parts:
            raise MapError(f"{meta_path}: session record {i}: file {rec['file']!r} is not "
                           "inside the map folder")
    if not isinstance(meta.get("camera"), dict):
        raise MapError(f"{meta_path}: no camera record")
    return meta


def _read_loops(path: Path) -> tuple[LoopCandidate, ...]:
    try:
        return _parse_loops(path)
    except FileNotFoundError as exc:
        raise MapError(f"{path}: missing (the map folder is damaged)") from exc
    except UnicodeDecodeError as exc:
        raise MapError(f"{path}: not UTF-8 text (byte {exc.start})") from exc
    except (OSError, csv.Error) as exc:
        raise MapError(f"{path}: unreadable ({exc})") from exc


def _parse_loops(path: Path) -> tuple[LoopCandidate, ...]:
    out = []
    with path.open(newline="", encoding="utf-8") as fh:
        reader = csv.DictReader(fh)
        if tuple(reader.fieldnames or ()) != LOOP_FIELDS:
            raise MapError(f"{path}: header {reader.fieldnames}, expected {list(LOOP_FIELDS)}")
        for lineno, row in enumerate(reader, start=2):
            try:
                out.append(LoopCandidate(
                    (int(row["query_session"]), int(row["query"])),
                    (int(row["match_session"]), int(row["match"])),
                    int(row["query_frame"]), int(row["match_frame"]),
                    float(row["probability"]), int(row["inliers"]),
                    bool(int(row["verified"])), bool(int(row["accepted"])), row["reason"],
                    int(row["edge_id"]),
                ))
            except (TypeError, ValueError, FabslamError) as exc:
                raise MapError(f"{path}:{lineno}: bad loop row ({exc})") from exc
    return tuple(out)


class MapReadCache:
    """The sessions of a map's files as one process last read or wrote them, so that the
    next read of the map reads only the session files that changed (a mutable cache, not a
    record).

    A session file is never rewritten in place: a write of the map hard-links the files of
    unchanged sessions into the new version (`save_map(unchanged=...)`) and writes changed
    or new ones as new files. A file whose identity (device, inode, size, modification time
    in ns) and map.json record are those of a cached session therefore holds exactly that
    session; any other (another writer's session, a replaced one) is read from disk. What
    is cached is what `load_map` returns for the file, to the bit: sessions this process
    wrote are cached in their stored form (`_stored_session`: appearance descriptors
    through float16, as the file holds them), so that a map read through the cache is the
    map `load_map` reads.

    `fabslam batch` keeps one per map across its joins: each join then reads the graph,
    the loops and no session file (at 8 sessions of `benchmarks/batch.py` a join's full
    read took 0.7 s of CPU).
    """

    def __init__(self) -> None:
        self._sessions: dict[tuple[Any, ...], Session] = {}
        self._seen: dict[tuple[Any, ...], Session] = {}
        self.hits = 0
        self.misses = 0

    @staticmethod
    def key(file: Path, record: dict[str, Any]) -> tuple[Any, ...] | None:
        """The identity of a session file and its record; None when the file cannot be
        stat'ed (then it is read, and the read reports the error)."""
        try:
            st = os.stat(file)
        except OSError:
            return None
        return (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, dumps(record))

    def get(self, key: tuple[Any, ...] | None) -> Session | None:
        """The cached session of `key`, or None."""
        sess = self._sessions.get(key) if key is not None else None
        if sess is None:
            self.misses += 1
        else:
            self.hits += 1
        return sess

    def holds(self, session: Session) -> bool:
        """Whether `session` is one of the cached session objects (as read or stored)."""
        return any(cached is session for cached in self._sessions.values())

    def put(self, key: tuple[Any, ...] | None, session: Session) -> None:
        """Keep `session` as the one `key` holds (for this read; see `finish`)."""
        if key is not None:
            self._seen[key] = session

    def finish(self) -> None:
        """End a read: keep only the sessions of the map just read or written."""
        self._sessions, self._seen = self._seen, {}


def load_map(path: str | os.PathLike[str], cache: MapReadCache | None = None) -> SessionMap:
    """Read a map folder (one consistent version, even while a writer replaces it).

    Leftovers of writers that died mid-write are cleaned first (and logged). With a `cache`,
    session files it holds unchanged are not read again (`MapReadCache`); the map is the
    same.

    Raises:
        MapError: not a map, another format version, or a corrupt or missing part (the
            message names the file).
    """
    path = Path(path)
    clean_leftovers(path)
    for attempt in range(5):
        meta = read_map_meta(path)
        try:
            smap = _load_parts(path, meta, cache)
        except MapError:
            if attempt < 4 and _write_id(path) != meta.get("write_id"):
                continue  # replaced while we read: read the new version
            raise
        if _write_id(path) == meta.get("write_id"):
            if cache is not None:
                cache.finish()
            return smap
    raise MapError(f"{path}: replaced five times while being read; try again")


def _write_id(path: Path) -> object:
    try:
        return json.loads((path / "map.json").read_bytes()).get("write_id")
    except (OSError, ValueError, AttributeError):
        return None


def _load_parts(path: Path, meta: dict, cache: MapReadCache | None = None) -> SessionMap:
    camera = camera_from_record(meta["camera"], path / "map.json")
    vocab = load_vocabulary(path / "vocabulary.npz")
    graph_path = path / "graph.npz"
    try:
        with np.load(graph_path, allow_pickle=False) as z:
            g = {k: z[k] for k in z.files}
        graph = PoseGraph(3, **{f: g[f] for f in _GRAPH_FIELDS},
                          t=g["t"] if bool(g["has_t"]) else None)
    # zipfile raises NotImplementedError for a flipped flag bit (e.g. "strong encryption")
    # or compression method: corruption too.
    except (OSError, KeyError, ValueError, TypeError, IndexError, EOFError, GraphError,
            zipfile.BadZipFile, zlib.error, NotImplementedError) as exc:
        raise MapError(f"{graph_path}: corrupt or missing ({exc})") from exc
    sessions = []
    for rec in meta["sessions"]:
        f = path / rec["file"]
        key = cache.key(f, rec) if cache is not None else None
        sess = cache.get(key) if cache is not None else None
        if sess is None:
            try:
                with np.load(f, allow_pickle=False) as z:
                    arrays = {k: z[k] for k in z.files}
            except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error,
                    NotImplementedError) as exc:
                raise MapError(f"{f}: corrupt or missing ({exc})") from exc
            sess = _session_from_record(arrays, rec, f)
        sessions.append(sess)
        if cache is not None:
            cache.put(key, sess)
    loops_path = path / "loops.csv"
    loops = _read_loops(loops_path)
    n = len(sessions)
    if np.any(graph.sessions >= n):
        raise MapError(f"{graph_path}: vertices of session {int(graph.sessions.max())}, but "
                       f"map.json lists {n} sessions")
    for k, c in enumerate(loops):
        for key in (c.query, c.match):
            if not 0 <= key[0] < n:
                raise MapError(f"{loops_path}:{k + 2}: loop names session {key[0]}, the map has "
                               f"sessions 0-{n - 1}")
            try:
                graph.row(key)
            except GraphError as exc:
                raise MapError(f"{loops_path}:{k + 2}: loop names keyframe {key}, which the "
                               "graph does not have") from exc
        if c.verified and c.edge_id >= 0 and not np.any(graph.edge_id == c.edge_id):
            raise MapError(f"{loops_path}:{k + 2}: loop edge {c.edge_id} is not in the graph")
    gps_frame = _gps_frame_from_record(meta.get("gps"), path / "map.json")
    if gps_frame is not None and any(not 0 <= s < n for s in gps_frame.joined):
        raise MapError(f"{path / 'map.json'}: \"gps\" joins sessions {list(gps_frame.joined)}, "
                       f"the map has sessions 0-{n - 1}")
    try:
        return SessionMap(camera, vocab, tuple(sessions), graph, loops, gps_frame)
    except (ValueError, IndexError) as exc:
        raise MapError(f"{path}: parts of the map do not fit together ({exc})") from exc


_R = TypeVar("_R")


def update_map(
    path: str | os.PathLike[str],
    update: Callable[[SessionMap | None], tuple[SessionMap, _R]],
    wait: bool = True,
    cache: MapReadCache | None = None,
) -> tuple[SessionMap, _R]:
    """Read-modify-write a map under its exclusive lock (one writer at a time).

    Args:
        path: the map folder; absent or an empty folder: a new map.
        update: given the current map (None for a new one), returns the new map and a
            report; called with the lock held, so no other writer's session is lost.
        wait: wait for another writer (logged) or fail at once.
        cache: sessions kept from this process's previous reads and writes of the map:
            only session files that changed since are read (another writer's included,
            since the map is read under the lock), and the sessions written are kept.

    Returns:
        What `update` returned (the map is saved at `path`).

    Raises:
        MapError: `path` is something other than a map or an empty folder.
        OutputError: locked by another process and not `wait`, or not writable.
    """
    path = Path(path)
    with path_lock(path, wait=wait, what="map"):
        clean_leftovers(path)
        smap = None
        if is_map(path):
            smap = load_map(path, cache)
        elif os.path.lexists(path) and not (path.is_dir() and not any(path.iterdir())):
            raise MapError(f"{path}: exists and is not a fabslam map (no map.json)")
        new_map, report = update(smap)
        save_map(path, new_map, unchanged=_unchanged_files(path, smap, new_map))
        if cache is not None:
            _keep_written(path, new_map, cache)
    return new_map, report


def _stored_session(session: Session, record: dict[str, Any], file: Path) -> Session:
    """The session as `load_map` reads it back from its file: the arrays the file holds
    (`_session_arrays`, e.g. appearance descriptors through float16) without the
    compression round trip, which is lossless."""
    arrays = {k: np.asarray(v) for k, v in _session_arrays(session).items()}
    return _session_from_record(arrays, record, file)


def _keep_written(path: Path, new_map: SessionMap, cache: MapReadCache) -> None:
    """Cache the sessions of the map just written at `path` (under its lock): the ones read
    through the cache as they are (their files were linked), the others in stored form."""
    held = [cache.holds(sess) for sess in new_map.sessions]
    for i, rec in enumerate(read_map_meta(path)["sessions"][:len(new_map.sessions)]):
        f = path / rec["file"]
        sess = new_map.sessions[i]
        cache.put(cache.key(f, rec), sess if held[i] else _stored_session(sess, rec, f))
    cache.finish()


def _unchanged_files(path: Path, old: SessionMap | None, new: SessionMap) -> dict[int, Path]:
    """Session files of the map at `path` (read as `old`, under the lock) that hold the new
    map's sessions as they are: the same session objects at the same index."""
    if old is None:
        return {}
    records = read_map_meta(path)["sessions"]
    return {i: path / records[i]["file"]
            for i in range(min(len(old.sessions), len(new.sessions), len(records)))
            if new.sessions[i] is old.sessions[i]}


__all__ = [
    "MAP_FORMAT",
    "MAP_VERSION",
    "MapReadCache",
    "is_map",
    "load_map",
    "read_map_meta",
    "save_map",
    "save_session_file",
    "update_map",
]
