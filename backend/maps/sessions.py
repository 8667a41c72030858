"""Multi-session maps: the records, the on-disk format, and component bookkeeping.

A map holds several sessions (drives of the same area) in one pose graph. Session s owns the
graph vertices (s, k), k its keyframe ids (gtsam symbol 'a' + s). Sessions joined by accepted
loop closures form a component and share one frame; a session with no closure to the others
is its own component, kept in its own frame (reported, never forced into a wrong one).

On disk (format "fabslam-map", version MAP_VERSION), one folder: map.json, vocabulary.npz,
graph.npz, loops.csv and sessions/NN.npz, written atomically, read as one version, one
writer at a time (`update_map`); the layout is described in `backend.maps.storage`.

The records and the component bookkeeping are `backend.maps.records`, the folder on disk
`backend.maps.storage`; every public name of both is importable from here, as before.
"""

from __future__ import annotations

from backend.maps.records import (
    MapGpsFrame,
    Session,
    SessionGps,
    SessionMap,
    calibration_differences,
    camera_from_record,
    camera_record,
    duplicate_sessions,
    same_calibration,
    same_recording,
    sequence_fingerprint,
    session_components,
)
from backend.maps.storage import (
    MAP_FORMAT,
    MAP_VERSION,
    MapReadCache,
    is_map,
    load_map,
    read_map_meta,
    save_map,
    save_session_file,
    update_map,
)

__all__ = [
    "MAP_FORMAT",
    "MAP_VERSION",
    "MapGpsFrame",
    "MapReadCache",
    "Session",
    "SessionGps",
    "SessionMap",
    "calibration_differences",
    "camera_from_record",
    "camera_record",
    "duplicate_sessions",
    "is_map",
    "load_map",
    "read_map_meta",
    "same_calibration",
    "same_recording",
    "save_map",
    "save_session_file",
    "sequence_fingerprint",
    "session_components",
    "update_map",
]
