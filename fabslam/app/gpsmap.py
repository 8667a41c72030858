"""GPS across the sessions of a map: one ENU frame per map, one clock shift per session.

    read_map_gps(path, frame)            a session's log in the map's ENU frame (checked)
    session_gps(session, fixes, config)  its receiver clock estimated against the session's VO
    fuse_map_gps(graph, sessions, ...)   every GPS session in the map's graph, one T_enu_w
    convert_sessions_gps(...)            sessions of another map into this map's ENU frame
    gps_accuracy(smap)                   each session against its GPS, in the common frame

The map's ENU frame is set by the first session with GPS: the geodetic origin of its log
(latitude/longitude formats: its first fix), or, for a log already in local ENU metres (as
KITTI's 00_gps_enu.csv), that log's own frame; later geodetic logs are converted into the
origin's frame with `backend.gps.geodesy` (PROJ), later local logs are taken to be in the
same local frame (they cannot say otherwise), and a mix of the two is refused.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from backend.gps.fusion import GpsFusionConfig, fuse_gps
from backend.gps.geodesy import GeodeticOrigin, enu_to_lla, lla_to_enu
from backend.gps.readers import GpsFixes, load_gps
from backend.gps.sessions import covering_offsets, fuse_sessions_gps
from backend.graph.posegraph import GpsFactors, PoseGraph
from backend.maps.loops import LoopCandidate
from backend.maps.sessions import MapGpsFrame, Session, SessionGps, SessionMap
from fabslam.app.pipeline import WEAK_GAUGE_INFORMATION, RunConfig, regauge, vo_pose_graph
from fabslam.core.errors import FabslamError, GpsError
from fabslam.core.geometry import transform_points

logger = logging.getLogger(__name__)

# A log whose fixes are farther than this from every fix already in the map (or, for a
# geodetic log, from the map's origin) is another area, not a drive of this map: 50 km is
# beyond any city's extent (Greater London spans ~45 km), and there the ENU up axis has tilted
# by d / R_earth = 0.45 deg from the origin's, which the ground-plane (2-D) alignment of a
# session to its GPS assumes to be one direction (1.6 m of height error over 200 m).
MAX_DISTANCE_M = 50_000.0

# Default 1-sigma of a fix without one in its log (m), as `GpsFusionConfig.sigma_m`.
DEFAULT_SIGMA_M = GpsFusionConfig().sigma_m


def read_map_gps(
    path: str | Path, frame: MapGpsFrame | None, fmt: str | None = None,
    gps_fixes: Sequence[np.ndarray] = (),
) -> tuple[GpsFixes, MapGpsFrame]:
    """Read a session's GPS log in the map's ENU frame.

    Args:
        path: the log (any `backend.gps.readers` format).
        frame: the map's ENU frame, or None when no session has brought GPS yet (the log then
            sets it).
        fmt: force the log's format.
        gps_fixes: (F_i, 3) ENU fixes of the map's GPS sessions, for the distance check.

    Returns:
        The fixes in the map's ENU frame and the frame (the given one, or the new one).

    Raises:
        GpsError: unreadable log; a local ENU log for a map whose frame is geodetic (or the
            reverse); fixes more than MAX_DISTANCE_M from the map's origin or its fixes.
    """
    path = Path(path)
    origin = None
    if frame is not None and frame.origin_lat_lon_h is not None:
        origin = GeodeticOrigin(*frame.origin_lat_lon_h)
    log = load_gps(path, fmt, origin)
    geodetic = log.report.origin is not None
    if frame is None:
        o = log.report.origin
        new = MapGpsFrame(None if o is None else (o.lat_deg, o.lon_deg, o.h_m), str(path))
        return log.fixes, new
    if geodetic != (frame.origin_lat_lon_h is not None):
        fo = frame.origin_lat_lon_h
        have = (f"geodetic (origin {fo[0]:.6f}, {fo[1]:.6f})" if fo is not None
                else "a local ENU frame without geodetic origin")
        raise GpsError(f"{path}: a {'geodetic' if geodetic else 'local ENU'} log, but the "
                       f"map's GPS frame is {have} (set by {frame.source}); the two cannot "
                       "be converted into each other")
    p = log.fixes.p_gps
    if frame.origin_lat_lon_h is not None:
        d = float(np.min(np.linalg.norm(p, axis=1)))
        if d > MAX_DISTANCE_M:
            raise GpsError(f"{path}: its fixes are {d / 1000:.0f} km from the map's GPS origin "
                           f"({frame.origin_lat_lon_h[0]:.5f}, {frame.origin_lat_lon_h[1]:.5f}"
                           f"), more than {MAX_DISTANCE_M / 1000:.0f} km: another area, not a "
                           "drive of this map")
    known = [q for q in gps_fixes if len(q)]
    if known:
        d = _nearest_distance(p, np.concatenate(known))
        if d > MAX_DISTANCE_M:
            raise GpsError(f"{path}: its fixes are {d / 1000:.0f} km from every GPS fix of the "
                           f"map, more than {MAX_DISTANCE_M / 1000:.0f} km: another area, or "
                           "another local ENU frame, not a drive of this map")
    return log.fixes, frame


def _nearest_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Smallest distance between two point sets (m), on subsamples of at most 500 each (the
    bound it is checked against is kilometres, fixes are metres apart)."""
    a = a[:: max(1, len(a) // 500)]
    b = b[:: max(1, len(b) // 500)]
    return float(np.min(np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2)))


def session_gps(session: Session, fixes: GpsFixes, config: RunConfig) -> SessionGps:
    """The session's fixes with its receiver clock, estimated against its own VO trajectory
    (`fuse_gps` on the session's odometry graph: alignment, then the fused cost over shifts).

    Raises:
        GpsError: the clock cannot be aligned (no overlap in time, too few fixes in the
            session's span, a straight-line drive), naming the log.
    """
    graph = vo_pose_graph(session.vo, 0)
    t_kf = np.array([kf.t for kf in session.vo.keyframes])
    p_kf = np.stack([kf.T_w_c[:3, 3] for kf in session.vo.keyframes])
    try:
        fused = fuse_gps(graph, fixes, GpsFusionConfig(robust="none", init="file",
                                                      max_iters=config.backend.max_iters),
                         offsets=covering_offsets(t_kf, p_kf, fixes))
    except FabslamError as exc:
        span = (float(session.timestamps[0]), float(session.timestamps[-1]))
        raise GpsError(f"{fixes.source or 'GPS log'}: cannot align its clock with the "
                       f"sequence {session.name} (frames at {span[0]:.1f}-{span[1]:.1f} s, "
                       f"fixes at {fixes.t[0]:.1f}-{fixes.t[-1]:.1f} s on the receiver "
                       f"clock): {exc}") from exc
    sigma = fixes.sigma_m if fixes.sigma_m is not None else np.full(len(fixes), DEFAULT_SIGMA_M)
    logger.info("session %s: GPS clock shift %.3f s (offset %.3f s), %d fixes, RMS %.2f m",
                session.name, fused.clock_shift_s, fused.offset_s, fused.n_fixes,
                fused.gps_rmse_m)
    return SessionGps(fixes.t, fixes.p_gps, sigma, fused.clock_shift_s, fused.offset_s,
                      fixes.source)


def fuse_map_gps(
    graph: PoseGraph, sessions: Sequence[Session], loops: Sequence[LoopCandidate],
    frame: MapGpsFrame, config: RunConfig,
) -> tuple[PoseGraph, MapGpsFrame]:
    """Every GPS session's fixes fused into the map's graph (loops judged already).

    Args:
        graph: the map's graph after the loop closures were judged (every verified loop edge
            in it; the rejected ones are left out of the fusion).
        sessions: the map's sessions (session s owns vertices (s, k)).
        loops: every candidate with its verdict.
        frame: the map's ENU frame.
        config: run settings.

    Returns:
        The graph with the fused poses (gauge priors at them, one per part) and the frame with
        T_enu_w and the sessions joined in it.
    """
    rejected = [c.edge_id for c in loops if c.verified and not c.accepted]
    work = graph.without_edges(rejected)
    fixes = {s: GpsFactors(x.gps.t, x.gps.p_enu, x.gps.sigma_m, x.gps.clock_shift_s)
             for s, x in enumerate(sessions) if x.gps is not None}
    fused = fuse_sessions_gps(work, fixes, WEAK_GAUGE_INFORMATION,
                              max_iters=config.backend.max_iters)
    out = regauge(graph.with_poses(fused.graph.T_w_x))
    for s in fused.joined_by_gps:
        logger.info("session %d (%s) joined the map's frame by GPS", s, sessions[s].name)
    return out, replace(frame, T_enu_w=fused.T_enu_w, joined=fused.fused)


def convert_sessions_gps(
    sessions: Sequence[Session], source: MapGpsFrame | None, target: MapGpsFrame | None,
    where: str,
) -> tuple[list[Session], MapGpsFrame | None]:
    """Sessions of a map (GPS in `source`'s ENU frame) expressed in `target`'s ENU frame.

    Returns:
        The sessions and the frame the result uses (`target`, or `source` when the target map
        has no GPS frame yet).

    Raises:
        GpsError: one frame geodetic and the other local, or origins farther apart than
            MAX_DISTANCE_M.
    """
    if source is None or target is None:
        return list(sessions), target if target is not None else (
            None if source is None else replace(source, T_enu_w=None, joined=()))
    if (source.origin_lat_lon_h is None) != (target.origin_lat_lon_h is None):
        raise GpsError(f"{where}: one map's GPS frame is geodetic and the other's a local ENU "
                       "frame without origin; they cannot be converted into each other")
    if source.origin_lat_lon_h is None or source.origin_lat_lon_h == target.origin_lat_lon_h:
        return list(sessions), target
    assert target.origin_lat_lon_h is not None
    o_src = GeodeticOrigin(*source.origin_lat_lon_h)
    o_dst = GeodeticOrigin(*target.origin_lat_lon_h)
    d = float(np.linalg.norm(lla_to_enu(np.array([source.origin_lat_lon_h]), o_dst)[0]))
    if d > MAX_DISTANCE_M:
        raise GpsError(f"{where}: the maps' GPS origins are {d / 1000:.0f} km apart, more than "
                       f"{MAX_DISTANCE_M / 1000:.0f} km: maps of different areas")
    out = []
    for s in sessions:
        if s.gps is not None:
            p = lla_to_enu(enu_to_lla(s.gps.p_enu, o_src), o_dst)
            s = replace(s, gps=replace(s.gps, p_enu=p))
        out.append(s)
    return out, target


@dataclass(frozen=True)
class GpsAccuracy:
    """One GPS session of a map against its fixes (`gps_accuracy`).

    Attributes:
        session, name: the session's index and name.
        source: its GPS log.
        clock_shift_s: the receiver clock's shift against the session's VO (s).
        fixes: fixes inside the session's span.
        rmse_common_m, rmse_common_2d_m, median_common_2d_m: 3-D and horizontal RMS and
            horizontal median of the residuals in the map's ENU frame (T_enu_w of the map, no
            per-session alignment; m); None when the session's GPS was not fused.
        rmse_alone_m: 3-D RMS with the session's own best rigid alignment (m); None with
            fewer than 3 fixes.
        joined_by_gps: whether the session joins its component through GPS only.
    """

    session: int
    name: str
    source: str
    clock_shift_s: float
    fixes: int
    rmse_common_m: float | None = None
    rmse_common_2d_m: float | None = None
    median_common_2d_m: float | None = None
    rmse_alone_m: float | None = None
    joined_by_gps: bool = False

    def as_dict(self) -> dict[str, Any]:
        """The JSON record (keys in declaration order)."""
        return {
            "session": self.session, "name": self.name, "source": self.source,
            "clock_shift_s": self.clock_shift_s, "fixes": self.fixes,
            "rmse_common_m": self.rmse_common_m, "rmse_common_2d_m": self.rmse_common_2d_m,
            "median_common_2d_m": self.median_common_2d_m, "rmse_alone_m": self.rmse_alone_m,
            "joined_by_gps": self.joined_by_gps,
        }


def gps_accuracy(smap: SessionMap) -> list[GpsAccuracy]:
    """Each GPS session against its fixes: in the map's common ENU frame (T_enu_w of the map,
    no per-session alignment) when its GPS was fused, and with its own best rigid alignment.

    Returns:
        One `GpsAccuracy` per session with GPS, in session order.
    """
    from backend.evaluation.metrics import umeyama

    out: list[GpsAccuracy] = []
    frame = smap.gps_frame
    joined_by_gps = set(smap.joined_by_gps())
    for s, sess in enumerate(smap.sessions):
        g = sess.gps
        if g is None:
            continue
        tq = g.t + g.clock_shift_s
        t = sess.timestamps
        inside = (tq >= t[0]) & (tq <= t[-1])
        rec = GpsAccuracy(session=s, name=sess.name, source=g.source,
                          clock_shift_s=g.clock_shift_s, fixes=int(inside.sum()),
                          joined_by_gps=s in joined_by_gps)
        if inside.sum() >= 3:
            p = smap.frame_poses(s)[:, :3, 3]
            p_w = np.column_stack([np.interp(tq[inside], t, p[:, i]) for i in range(3)])
            z = g.p_enu[inside]
            if frame is not None and frame.T_enu_w is not None and s in frame.joined:
                d = transform_points(frame.T_enu_w, p_w) - z
                rec = replace(
                    rec, rmse_common_m=float(np.sqrt(np.mean(np.sum(d**2, axis=1)))),
                    rmse_common_2d_m=float(np.sqrt(np.mean(np.sum(d[:, :2]**2, axis=1)))),
                    # Multipath outliers (tens of metres) dominate an RMS of a few dozen
                    # fixes.
                    median_common_2d_m=float(np.median(np.linalg.norm(d[:, :2], axis=1))))
            R, tr, _ = umeyama(p_w, z, with_scale=False)
            d = p_w @ R.T + tr - z
            rec = replace(rec, rmse_alone_m=float(np.sqrt(np.mean(np.sum(d**2, axis=1)))))
        out.append(rec)
    return out
