"""Multi-session maps: the records, the on-disk format, and component bookkeeping.

A map holds several sessions (drives of the same area) in one pose graph. Session s owns the
graph vertices (s, k), k its keyframe ids (gtsam symbol 'a' + s). Sessions joined by accepted
loop closures form a component and share one frame; a session with no closure to the others
is its own component, kept in its own frame (reported, never forced into a wrong one).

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
    is_map,
    load_map,
    read_map_meta,
    save_map,
    update_map,
)

__all__ = [
    "MAP_FORMAT",
    "MAP_VERSION",
    "MapGpsFrame",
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
    "sequence_fingerprint",
    "session_components",
    "update_map",
]
