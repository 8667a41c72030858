"""The synthetic town: a procedurally generated, exactly rendered stereo dataset with loops,
several sessions, GPS and place ground truth (the embedded default of fabslam).

`generate_town(out_dir, config)` writes (all paths relative to out_dir):

    synth.json                     config, seed, camera, sessions, and this layout
    sequences/NN/image_0/%06d.png  cam0 (left), 8-bit grey, rectified
    sequences/NN/image_1/%06d.png  cam1 (right)
    sequences/NN/calib.txt         P0: / P1: rows (KITTI), P1[0,3] = -fx * baseline
    sequences/NN/times.txt         frame times (s), from 0 at `rate_hz`
    poses/NN.txt                   KITTI ground truth T_w_cam0, w = cam0 at frame 0 of session NN
    world_poses/NN.txt             T_town_cam0 in the town frame common to all sessions
    depth/NN/%06d.png              (if write_depth) cam0 depth along z: uint16, m = value / 256,
                                   0 = no depth (sky, or 256 m and beyond)
    gps/NN_enu.csv                 GPS fixes Time,X,Y,Z (receiver clock s, ENU m), gaps = dropouts
    gps/NN_gga.nmea                the same epochs as $GPGGA sentences around `gps_origin`
    gps/truth.json                 origin, ENU pipeline, T_enu_town, per-session time offsets,
                                   outlier epochs
    scores/NN/%06d.png             (if objects_per_class) detector scores of cam0, RGB = the
                                   three object classes, score = value / 255; classes.txt
    objects/NN_visible.csv         (likewise) frame,object,pixels: objects visible in cam0
    places/index.csv               global frame index -> session, frame, time, image, pose
    places/pairs.csv               same-place pairs i < j (global indices), revisit flag
    places/truth.npy               (if N <= DENSE_PLACES_MAX) N x N uint8: 2 revisit, 1 same
                                   pass (and diagonal), 0 different place; symmetric

Town frame: x east, y north, z up, ground at z = 0 (see synthetic_town). Camera frame (KITTI):
x right, y down, z forward; cam1 is cam0 shifted by +baseline along x. Global frame numbering
is session-major (see synthetic_places). The same config gives byte-identical files.

The folder appears only when complete (built under a temporary sibling, then renamed), and
`ensure_town` reuses a folder whose synth.json holds the same config and format version.

Cohesion (over 500 lines, one piece): the dataset writer, session plans, ordered rendering
and every file of the layout above, which share that layout and the byte-identical-output
guarantee.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from collections import Counter
from collections.abc import Callable, Generator, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import closing, contextmanager
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any, TypeVar

import cv2
import numpy as np

from fabslam.core.atomic import atomic_directory, write_text_atomic
from fabslam.core.camera import PinholeCamera, StereoCamera
from fabslam.core.errors import ConfigError, DatasetError
from fabslam.core.geometry import relative
from fabslam.core.gnss import enu_pipeline
from fabslam.core.poses_io import write_kitti_poses
from fabslam.core.progress import Progress, no_progress
from sequences.stacks import CAMERA_FOLDERS, create_stack, stack_path
from sequences.synthetic.config import FORMAT_VERSION, TownConfig
from sequences.synthetic.gps import (
    random_T_enu_town,
    simulate_gps,
    write_enu_csv,
    write_gga,
)
from sequences.synthetic.highway import build_highway, fast_route
from sequences.synthetic.objects import OBJECT_CLASSES, classes_txt, score_maps
from sequences.synthetic.places import (
    PLACE_DIST_M,
    PLACE_HEADING_DEG,
    REVISIT_TRAVEL_M,
    place_matrix,
    place_pairs,
)
from sequences.synthetic.render import (
    Conditions,
    ViewGeometry,
    cast_geometry,
    render_stereo,
)
from sequences.synthetic.route import Route, plan_route
from sequences.synthetic.town import KIND_OBJECT, Town, build_street_town, place_movers

__all__ = [
    "Conditions",
    "SessionPlan",
    "TownConfig",
    "ViewGeometry",
    "build_town",
    "camera_of",
    "cast_geometry",
    "config_key",
    "default_cache_dir",
    "ensure_town",
    "generate_town",
    "plan_sessions",
    "render_left_images",
    "render_stereo",
]

logger = logging.getLogger(__name__)

_T = TypeVar("_T")

DENSE_PLACES_MAX = 10000
DEPTH_SCALE = 256.0
ROUTE_CANDIDATES = 48
# An explicit zlib level makes OpenCV use the default deflate strategy instead of its 16-bit
# default, which shrinks the smooth depth images about 20 times at the same speed.
_DEPTH_PNG = (cv2.IMWRITE_PNG_COMPRESSION, 1)


def camera_of(config: TownConfig) -> StereoCamera:
    """The rectified stereo camera of a config (principal point at the image centre)."""
    f = config.focal_px
    cam = PinholeCamera(f, f, (config.width - 1) / 2, (config.height - 1) / 2, config.width,
                        config.height)
    return StereoCamera(cam, config.baseline_m)


@dataclass(frozen=True)
class SessionPlan:
    """One session: its route, frame poses and conditions (built by `plan_sessions`).

    Attributes:
        index: session number.
        route: the drive.
        t: (N,) frame times (s).
        T_town_cam0: (N, 4, 4) frame poses in the town frame.
        conditions: photometry, facade variant and movers.
    """

    index: int
    route: Route
    t: np.ndarray
    T_town_cam0: np.ndarray
    conditions: Conditions

    @property
    def name(self) -> str:
        """The KITTI sequence name: "00", "01", ..."""
        return f"{self.index:02d}"


def build_town(config: TownConfig) -> Town:
    """The scene model of `config`: the street grid (`town.build_street_town`) or, for
    `drive="fast"`, the highway (`highway.build_highway`)."""
    if config.drive == "fast":
        return build_highway(config)
    return build_street_town(config)


def _rng(config: TownConfig, *key: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([config.seed, *key]))


def _route_score(route: Route, t_end: float, earlier: list[Route]) -> float:
    """Higher for routes with revisits within themselves, and, after the first session, with
    some streets (driven the same way) shared with earlier sessions and some new ones."""
    edges = route.directed_edges(t_end)
    repeats = sum(1 for n in Counter(edges).values() if n > 1)
    if not earlier:
        return float(min(repeats, 4))
    seen = {e for r in earlier for e in r.directed_edges(t_end)}
    shared = len(set(edges) & seen)
    score = min(repeats, 2) + 2.0 * min(shared, 2) + min(len(set(edges) - seen), 3)
    if min(float(np.linalg.norm(route.xy[0] - r.xy[0])) for r in earlier) < 30.0:
        score -= 10.0
    return score


def _conditions(session: int, rng: np.random.Generator) -> Conditions:
    """Session 0 has nominal photometry; later ones other exposure, gamma, noise and light."""
    if session == 0:
        return Conditions(session=0)
    return Conditions(
        session=session,
        exposure=float(rng.uniform(0.7, 1.3)),
        gamma=float(rng.uniform(0.8, 1.25)),
        noise_sigma=float(rng.uniform(1.0, 3.0)),
        right_gain=float(rng.uniform(0.97, 1.03)),
        sun_azimuth=float(rng.uniform(0.0, 2 * np.pi)),
        ambient=float(rng.uniform(0.45, 0.75)),
        sky=float(rng.uniform(0.75, 1.0)),
        haze_m=float(rng.uniform(400.0, 1000.0)),
    )


def plan_sessions(town: Town) -> list[SessionPlan]:
    """Routes, frame poses and conditions of every session of the town's config.

    Session 0 is chosen (among `ROUTE_CANDIDATES` random drives) for the most streets driven
    twice; every later session for a mix of streets shared with the earlier sessions and new
    ones, starting at least 30 m from where they started.
    """
    config = town.config
    duration = (config.n_frames - 1) / config.rate_hz
    plans: list[SessionPlan] = []
    routes: list[Route] = []
    t = np.arange(config.n_frames) / config.rate_hz
    if config.drive == "fast":
        # every session drives the same road from its start, in its own conditions, no movers
        for k in range(config.n_sessions):
            rng = _rng(config, 0x5E55, k)
            route = fast_route(rng, config)
            cond = _conditions(k, rng)
            plans.append(SessionPlan(k, route, t, route.poses(t, config.camera_height_m), cond))
        return plans
    for k in range(config.n_sessions):
        rng = _rng(config, 0x5E55, k)
        cands = [plan_route(rng, town.lines, town.lane_offset_m, duration, config.speed_range_mps)
                 for _ in range(ROUTE_CANDIDATES)]
        scores = [_route_score(c, duration, routes) for c in cands]
        best = cands[int(np.argmax(scores))]
        routes.append(best)
        T = best.poses(t, config.camera_height_m)
        movers = place_movers(rng, town, k, T[:, :2, 3], t)
        cond = replace(_conditions(k, rng), movers=movers)
        plans.append(SessionPlan(k, best, t, T, cond))
    return plans


def config_key(config: TownConfig) -> str:
    """A short hash of the config and the format version: the name of a town's cache folder.

    Two configs share a key only if they are equal (up to a 64-bit hash collision), and
    `ensure_town` still compares the full config in the folder's synth.json before reusing it.
    """
    text = json.dumps({"format_version": FORMAT_VERSION, "config": config.to_dict()},
                      sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def default_cache_dir() -> Path:
    """The user's fabslam cache: `$XDG_CACHE_HOME/fabslam`, else `~/.cache/fabslam`."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "fabslam"


def ensure_town(
    out_dir: str | os.PathLike[str], config: TownConfig, progress: Progress | None = None,
    workers: int = 2, force: bool = False,
) -> Path:
    """The town folder for `config`: reused if its synth.json matches, else (re)generated."""
    out = Path(out_dir)
    meta = out / "synth.json"
    if meta.is_file():
        try:
            data = json.loads(meta.read_text())
            if (data.get("format_version") == FORMAT_VERSION
                    and data.get("config") == config.to_dict()):
                logger.info("%s: reusing the synthetic town (same config)", out)
                return out
        except (OSError, ValueError):
            logger.info("%s: unreadable synth.json; regenerating", out)
    return generate_town(out, config, progress=progress, workers=workers, force=force)


def generate_town(
    out_dir: str | os.PathLike[str], config: TownConfig, progress: Progress | None = None,
    workers: int = 2, force: bool = False,
) -> Path:
    """Generate the whole dataset of `config` into `out_dir` (replacing a previous town).

    Args:
        out_dir: the folder to create; written under a temporary sibling and renamed at the
            end, so an interrupted run leaves no folder that looks complete.
        config: what to generate.
        progress: called as progress(done, total, message) before the town is built, before
            the drives are planned, and after each stereo frame.
        workers: rendering threads (the output does not depend on it).
        force: replace `out_dir` even when it is not empty and not a synthetic town.

    Returns:
        `out_dir` as a Path.

    Raises:
        ConfigError: the config does not fit (e.g. textures too large for the atlas).
        DatasetError: an image cannot be written.
        OutputError: `out_dir` holds files fabslam did not write (and not `force`).
    """
    report = progress or no_progress
    out = Path(out_dir)
    total = config.n_sessions * config.n_frames
    report(0, total, "building the town")
    town = build_town(config)
    report(0, total, "planning the drives")
    plans = plan_sessions(town)
    camera = camera_of(config)
    with atomic_directory(out, kind="synth", legacy=("synth.json",), force=force) as tmp:
        done = 0
        for plan in plans:
            _write_session_files(tmp, plan, camera, config)
            stacks = _session_stacks(tmp, plan, camera, config)
            done = _render_session(tmp, town, plan, camera, config, workers, report, done, total,
                                   stacks)
            for stack in stacks:
                stack.flush()
            del stacks
        objects = _write_objects(tmp, town, plans, camera, config) if town.objects else None
        gps_truth = _write_gps(tmp, plans, config)
        places = _write_places(tmp, plans)
        meta = _metadata(town, plans, camera, gps_truth, places)
        if objects is not None:
            meta["objects"] = objects
        write_text_atomic(tmp / "synth.json", json.dumps(meta, indent=2) + "\n")
    return out


def _write_session_files(root: Path, plan: SessionPlan, camera: StereoCamera,
                         config: TownConfig) -> None:
    seq = root / "sequences" / plan.name
    for sub in ("image_0", "image_1"):
        (seq / sub).mkdir(parents=True, exist_ok=True)
    if config.write_depth:
        (root / "depth" / plan.name).mkdir(parents=True, exist_ok=True)
    K = camera.left.K
    P0 = np.concatenate([K, np.zeros((3, 1))], axis=1)
    P1 = P0.copy()
    P1[0, 3] = -camera.left.fx * camera.baseline_m
    calib = "".join(
        f"{name}: " + " ".join(f"{v:.12e}" for v in P.reshape(-1)) + "\n"
        for name, P in (("P0", P0), ("P1", P1))
    )
    write_text_atomic(seq / "calib.txt", calib)
    write_text_atomic(seq / "times.txt", "".join(f"{t:.6e}\n" for t in plan.t))
    T_w_cam0 = relative(plan.T_town_cam0[0], plan.T_town_cam0)
    T_w_cam0[0] = np.eye(4)
    write_kitti_poses(root / "poses" / f"{plan.name}.txt", T_w_cam0)
    write_kitti_poses(root / "world_poses" / f"{plan.name}.txt", plan.T_town_cam0)


def _imwrite(path: Path, img: np.ndarray, params: tuple[int, ...] = ()) -> None:
    if not cv2.imwrite(str(path), img, list(params)):
        raise DatasetError(f"{path}: cannot write image")


def depth_to_png(depth_m: np.ndarray) -> np.ndarray:
    """Depth (m, 0 = none) -> uint16 in 1/256 m; 0 for none and for 256 m and beyond."""
    q = np.round(depth_m.astype(np.float64) * DEPTH_SCALE)
    return np.where((q > 0) & (q <= 65535), q, 0).astype(np.uint16)


def _session_stacks(root: Path, plan: SessionPlan, camera: StereoCamera,
                    config: TownConfig) -> list[np.memmap]:
    """The session's cam0 and cam1 image stacks to fill (`config.frame_stacks`), else none."""
    if not config.frame_stacks:
        return []
    seq = root / "sequences" / plan.name
    return [create_stack(stack_path(seq, folder), len(plan.t), camera.left.height,
                         camera.left.width) for folder in CAMERA_FOLDERS]


def _render_frame(root: Path, town: Town, plan: SessionPlan, camera: StereoCamera,
                  config: TownConfig, k: int, stacks: Sequence[np.ndarray] = ()) -> None:
    rng = _rng(config, 0x401E, plan.index, k)
    left, right, depth = render_stereo(town, plan.T_town_cam0[k], camera, plan.conditions,
                                       t=float(plan.t[k]), rng=rng)
    seq = root / "sequences" / plan.name
    _imwrite(seq / "image_0" / f"{k:06d}.png", left)
    assert right is not None  # render_stereo renders both images unless told not to
    _imwrite(seq / "image_1" / f"{k:06d}.png", right)
    for stack, img in zip(stacks, (left, right), strict=False):
        stack[k] = img
    if config.write_depth:
        _imwrite(root / "depth" / plan.name / f"{k:06d}.png", depth_to_png(depth),
                 _DEPTH_PNG)


@contextmanager
def _single_threaded_opencv(workers: int) -> Iterator[None]:
    """OpenCV's own threads off while `workers` > 1 rendering threads run, restored after.

    Each frame's remaps and blurs are small; letting OpenCV split them again over the two
    cores as well as running two frames at once cost about 20 % more CPU time for the same
    images (measured on this project's 2-core machine: 3.4 vs 4.3 CPU s for 60 frames).
    The images do not depend on it.
    """
    if workers <= 1:
        yield
        return
    before = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        yield
    finally:
        cv2.setNumThreads(before)


def _in_order(frames: Sequence[int], fn: Callable[[int], _T], workers: int) -> Generator[_T]:
    """fn(k) for every frame k, results yielded in order, `workers` threads at a time."""
    if workers <= 1:
        for k in frames:
            yield fn(k)
        return
    pool = ThreadPoolExecutor(max_workers=workers)
    pending: list[Future[_T]] = []
    try:
        with _single_threaded_opencv(workers):
            # a bounded window of frames in flight keeps memory flat and progress in order
            nxt = 0
            while nxt < len(frames) or pending:
                while nxt < len(frames) and len(pending) < 2 * workers:
                    pending.append(pool.submit(fn, frames[nxt]))
                    nxt += 1
                yield pending.pop(0).result()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _render_session(
    root: Path, town: Town, plan: SessionPlan, camera: StereoCamera, config: TownConfig,
    workers: int, report: Progress, done: int, total: int, stacks: Sequence[np.ndarray] = (),
) -> int:
    def one(k: int) -> None:
        _render_frame(root, town, plan, camera, config, k, stacks)

    # closing(): an exception in `report` stops the threads before the caller cleans up
    with closing(_in_order(range(len(plan.t)), one, workers)) as frames:
        for _ in frames:
            done += 1
            report(done, total, f"session {plan.name}")
    return done


def render_left_images(
    config: TownConfig, frames: Sequence[int], session: int = 0,
    progress: Progress | None = None, workers: int = 2,
) -> list[np.ndarray]:
    """cam0's images of some frames of one session, in memory, without writing a town.

    Each image is byte-identical to the `sequences/NN/image_0` PNG that `generate_town` writes
    for the same config (same poses, conditions and noise), at a fraction of the cost: no
    other frames, no cam1, no depth, no files. For callers that only learn from the images,
    e.g. the demo's vocabulary.

    Args:
        config: the town.
        frames: frame indices of the session, each in [0, n_frames).
        session: which session (in [0, n_sessions)).
        progress: called as progress(done, total, message) after each image.
        workers: rendering threads (the images do not depend on it).

    Returns:
        One (height, width) uint8 image per frame, in the order given.

    Raises:
        ConfigError: the config does not fit, or a frame or session is out of range.
    """
    if not 0 <= session < config.n_sessions:
        raise ConfigError(f"render_left_images: session {session} not in [0, "
                          f"{config.n_sessions})")
    bad = [k for k in frames if not 0 <= k < config.n_frames]
    if bad:
        raise ConfigError(f"render_left_images: frames {bad[:5]} not in [0, {config.n_frames})")
    report = progress or no_progress
    town = build_town(config)
    plan = plan_sessions(town)[session]
    camera = camera_of(config)

    def one(k: int) -> np.ndarray:
        left, _, _ = render_stereo(town, plan.T_town_cam0[k], camera, plan.conditions,
                                   t=float(plan.t[k]), rng=_rng(config, 0x401E, plan.index, k),
                                   right=False)
        return left

    images: list[np.ndarray] = []
    with closing(_in_order([int(k) for k in frames], one, workers)) as rendered:
        for img in rendered:
            images.append(img)
            report(len(images), len(frames), "images")
    return images


def _write_objects(root: Path, town: Town, plans: list[SessionPlan], camera: StereoCamera,
                   config: TownConfig) -> dict[str, object]:
    """Score images and visibility of the town's objects in every frame (objects opt-in)."""
    static = town.planes
    is_obj = static.kind == KIND_OBJECT
    obj_class = np.array([ob.cls for ob in town.objects])
    seen_frames = {}
    for plan in plans:
        folder = root / "scores" / plan.name
        folder.mkdir(parents=True, exist_ok=True)
        write_text_atomic(folder / "classes.txt", classes_txt())
        rows = ["frame,object,pixels"]
        frames = np.zeros(len(town.objects), np.int64)
        for k in range(len(plan.t)):
            geo = cast_geometry(town, plan.T_town_cam0[k], camera.left, plan.conditions,
                                float(plan.t[k]))
            pl = geo.plane
            ok = (pl >= 0) & (pl < len(static))
            hit = np.where(ok, pl, 0)
            oid = np.where(ok & is_obj[hit], static.owner[hit], -1)
            ids, counts = np.unique(oid[oid >= 0], return_counts=True)
            rows.extend(f"{k},{i},{n}" for i, n in zip(ids, counts, strict=True))
            frames[ids] += 1
            scores = score_maps(_rng(config, 0x5C0E, plan.index, k), oid, obj_class,
                                len(OBJECT_CLASSES))
            rgb = np.clip(scores * 255.0 + 0.5, 0, 255).astype(np.uint8)
            _imwrite(folder / f"{k:06d}.png", np.ascontiguousarray(rgb[:, :, ::-1]))
        write_text_atomic(root / "objects" / f"{plan.name}_visible.csv", "\n".join(rows) + "\n")
        seen_frames[plan.name] = frames.tolist()
    return {
        "classes": [{"name": n, "size_m": w, "height_m": h} for n, w, h in OBJECT_CLASSES],
        "position": "town frame (m): footprint centre at half height",
        "items": [ob.to_json() for ob in town.objects],
        "frames_visible": seen_frames,
        "scores": "scores/NN/%06d.png: RGB = classes 0, 1, 2, score = value / 255",
        "visible": "objects/NN_visible.csv: frame,object,pixels of cam0",
    }


def _write_gps(root: Path, plans: list[SessionPlan], config: TownConfig) -> dict[str, object]:
    rng = _rng(config, 0x6B5)
    T_enu_town = random_T_enu_town(rng)
    sessions = []
    for plan in plans:
        srng = _rng(config, 0x6B5, plan.index)

        def position(t: np.ndarray, plan: SessionPlan = plan) -> np.ndarray:
            xy, _ = plan.route.state(t)
            return np.concatenate([xy, np.full((len(xy), 1), config.camera_height_m)], axis=1)

        track = simulate_gps(
            srng, position, float(plan.t[-1]), T_enu_town, config.gps_rate_hz, config.gps_sigma_m,
            config.gps_bias_walk_m, config.gps_dropout_rate, config.gps_outlier_rate,
        )
        write_enu_csv(root / "gps" / f"{plan.name}_enu.csv", track)
        write_gga(root / "gps" / f"{plan.name}_gga.nmea", track, config.gps_origin, srng)
        sessions.append({
            "session": plan.name,
            "time_offset_s": track.time_offset_s,
            "epochs": int(len(track.receiver_t)),
            "fixes": int(track.valid.sum()),
            "outlier_receiver_times": track.receiver_t[track.outlier].tolist(),
            "dropout_receiver_times": track.receiver_t[~track.valid].tolist(),
        })
    lat, lon, h = config.gps_origin
    truth = {
        "origin": {"lat_deg": lat, "lon_deg": lon, "h_m": h},
        "enu_pipeline": enu_pipeline(*config.gps_origin),
        "T_enu_town": T_enu_town.tolist(),
        "measured_point": "cam0 optical centre",
        "time": "receiver time = sequence time (times.txt) + time_offset_s",
        "altitude": "GGA altitude = ellipsoidal height (WGS84), geoid separation 0",
        "rate_hz": config.gps_rate_hz,
        "sigma_m": {"horizontal": config.gps_sigma_m, "vertical": 2 * config.gps_sigma_m},
        "bias_walk_m_per_sqrt_s": config.gps_bias_walk_m,
        "sessions": sessions,
    }
    write_text_atomic(root / "gps" / "truth.json", json.dumps(truth, indent=2) + "\n")
    return truth


def _write_places(root: Path, plans: list[SessionPlan]) -> dict[str, object]:
    xy = np.concatenate([p.T_town_cam0[:, :2, 3] for p in plans])
    heading = np.concatenate([p.route.state(p.t)[1] for p in plans])
    session = np.concatenate([np.full(len(p.t), p.index) for p in plans])
    frame = np.concatenate([np.arange(len(p.t)) for p in plans])
    travelled = np.concatenate([
        np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p.T_town_cam0[:, :2, 3], axis=0),
                                                        axis=1))])
        for p in plans
    ])
    times = np.concatenate([p.t for p in plans])
    pairs = place_pairs(xy, heading, session, travelled)
    rows = ["global,session,frame,time,image,x,y,heading_deg"]
    for g in range(len(xy)):
        s = f"{session[g]:02d}"
        rows.append(
            f"{g},{s},{frame[g]},{times[g]:.6f},sequences/{s}/image_0/{frame[g]:06d}.png,"
            f"{xy[g, 0]:.6f},{xy[g, 1]:.6f},{np.degrees(heading[g]):.6f}"
        )
    write_text_atomic(root / "places" / "index.csv", "\n".join(rows) + "\n")
    rows = ["i,j,session_i,frame_i,session_j,frame_j,distance_m,heading_deg,revisit"]
    for i, j, d, a, r in zip(pairs.i, pairs.j, pairs.distance_m, pairs.heading_deg,
                             pairs.revisit, strict=True):
        rows.append(f"{i},{j},{session[i]:02d},{frame[i]},{session[j]:02d},{frame[j]},{d:.4f},"
                    f"{a:.4f},{int(r)}")
    write_text_atomic(root / "places" / "pairs.csv", "\n".join(rows) + "\n")
    n = len(xy)
    dense = n <= DENSE_PLACES_MAX
    if dense:
        with open(root / "places" / "truth.npy", "wb") as fh:
            np.save(fh, place_matrix(n, pairs))
    cross = pairs.revisit & (session[pairs.i] != session[pairs.j])
    return {
        "frames": n,
        "pairs": int(len(pairs.i)),
        "revisit_pairs": int(pairs.revisit.sum()),
        "cross_session_pairs": int(cross.sum()),
        "dense_matrix": dense,
    }


def _metadata(town: Town, plans: list[SessionPlan], camera: StereoCamera,
              gps: dict[str, Any], places: dict[str, object]) -> dict[str, object]:
    config = town.config
    cam = camera.left
    sessions = []
    offset = 0
    for p in plans:
        xy = p.T_town_cam0[:, :2, 3]
        cond = {f.name: getattr(p.conditions, f.name) for f in fields(p.conditions)
                if f.name != "movers"}
        sessions.append({
            "name": p.name,
            "frames": len(p.t),
            "first_global_index": offset,
            "duration_s": float(p.t[-1]),
            "path_length_m": float(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum()),
            "start_town_xy": xy[0].tolist(),
            "conditions": cond,
            "movers": len(p.conditions.movers),
            "changed_buildings": list(town.changed_buildings[p.index]),
        })
        offset += len(p.t)
    return {
        "generator": "fabslam synthetic town (sequences.synthetic.generate)",
        "format_version": FORMAT_VERSION,
        "config": config.to_dict(),
        "camera": {
            "width": cam.width, "height": cam.height, "fx": cam.fx, "fy": cam.fy, "cx": cam.cx,
            "cy": cam.cy, "baseline_m": camera.baseline_m,
            "axes": "x right, y down, z forward (KITTI); cam1 = cam0 + baseline along x",
        },
        "town": {
            "frame": "x east, y north, z up (m); ground plane z = 0",
            "extent_m": town.extent_m,
            "street_lines_m": town.lines.tolist(),
            "lane_offset_m": town.lane_offset_m,
            "buildings": town.n_buildings,
            "planes": len(town.planes),
        },
        "depth": (
            f"depth/NN/%06d.png: uint16, depth_m = value / {DEPTH_SCALE:g}, z along cam0's "
            "optical axis, 0 = no depth (sky or >= 256 m)" if config.write_depth else None
        ),
        "global_index": "session-major: global = first_global_index of the session + frame",
        "places": {
            **places,
            "rule": (
                f"same place: cam0 centres < {PLACE_DIST_M:g} m apart and headings < "
                f"{PLACE_HEADING_DEG:g} deg apart; revisit: other session, or >= "
                f"{REVISIT_TRAVEL_M:g} m driven in between"
            ),
        },
        "gps": {"sessions": [s["session"] for s in gps["sessions"]], "truth": "gps/truth.json"},
        "sessions": sessions,
    }

