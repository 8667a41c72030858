"""The fast drive: a straight highway between guard rails, driven at 25 m/s under open sky.

The case that breaks a VO tuned on city streets (issue 11): large forward motion per frame
(2.5 m at 10 Hz), few near features (the asphalt, the guard rails and a post now and then),
repeated structure (guard-rail posts every 2 m, lane dashes every 18 m) and most of the image
sky or far scenery with little parallax. It is built from the town's primitives (vertical
textured planes standing on a textured ground, `sequences.synthetic.town`), so the renderer,
the files and the exactness checks are the same as for the town.

Road frame = town frame: x along the road (the drive goes towards +x), y to the left, z up.
Our carriageway is y in [-7.5, 0] (two 3.75 m lanes); the camera drives in the right lane
(y = -5.625) with a slow lateral wander of a few decimetres. Guard rails stand on the right
shoulder (y = -9), in the median (y = +0.8, seen from both sides) and beyond the oncoming
carriageway (y = +10.9). Beyond them: meadow, sparse tree lines and farm buildings 30-250 m
out, and a far ridge ahead (beyond the haze distance, so mostly a faint horizon).
"""

from __future__ import annotations

import cv2
import numpy as np

from fabslam.core.errors import ConfigError
from sequences.synthetic.config import TownConfig
from sequences.synthetic.route import DS_M, Route
from sequences.synthetic.textures import (
    fractal_noise,
    ground_detail,
    mip_levels,
    pack_atlas,
    pole_texture,
)
from sequences.synthetic.town import (
    DETAIL_TILE_PX,
    GROUND_RES,
    KIND_COLUMN,
    KIND_OTHER_FACE,
    KIND_POLE,
    KIND_STREET_FACE,
    POLE_H,
    POLE_W,
    SKY_ROWS,
    Town,
    _planes,
    sky_gradient,
)

# 90 km/h: the speed of the highway clip (1.5-2.5 m per frame at 10 Hz), its top end.
FAST_SPEED_MPS = 25.0
LANE_M = 3.75
# lateral position of the camera: centre of the right lane of a two-lane carriageway
CAMERA_Y_M = -1.5 * LANE_M
RAIL_Y_M = (-9.0, 0.8, 10.9)
RAIL_H_M = 0.75
# W-beam guard rails: a post every 2 m (the common spacing of EN 1317 / AASHTO rails); one
# rail plane is a module of 4 posts, and three module textures alternate at random, so the
# rail repeats exactly every 2 m at the scale a tracker sees and is not globally periodic.
RAIL_POST_SPACING_M = 2.0
RAIL_MODULE_M = 8.0
RAIL_VARIANTS = 3
RAIL_RES = 40.0
# lane dashes: 6 m dash, 12 m gap (German Autobahn markings)
DASH_M, GAP_M = 6.0, 12.0
# how far the road (ground image, rails) extends behind the start and beyond the end (m):
# beyond 300 m a rail is under a pixel tall at the town's focal length
BEHIND_M, AHEAD_M = 60.0, 300.0
GROUND_HALF_WIDTH_M = 40.0
WANDER_AMP_M = (0.15, 0.05)
WANDER_WAVELENGTH_M = (400.0, 90.0)
FOLIAGE_RES = 6.0
RIDGE_DISTANCE_M = 2500.0


def build_highway(config: TownConfig) -> Town:
    """The highway of a fast-drive config (same config -> identical model).

    Raises:
        ConfigError: `config.drive` is not "fast", or the textures do not fit the atlas.
    """
    if config.drive != "fast":
        raise ConfigError(f"build_highway: needs drive 'fast', found {config.drive!r}")
    root = np.random.SeedSequence([config.seed, 0x41647])
    rng_layout, rng_tex, rng_ground = (np.random.default_rng(s) for s in root.spawn(3))
    drive_m = drive_length_m(config)
    x_lo, x_hi = -BEHIND_M, drive_m + AHEAD_M
    images: list[np.ndarray] = []
    sizes: list[tuple[float, float]] = []

    def add(img: np.ndarray, w: float, h: float) -> int:
        images.append(img)
        sizes.append((w, h))
        return len(images) - 1

    rail_tex = [add(rail_texture(rng_tex, RAIL_MODULE_M, RAIL_H_M, RAIL_RES), RAIL_MODULE_M,
                    RAIL_H_M) for _ in range(RAIL_VARIANTS)]
    rows: list[tuple] = []
    n_mod = int(np.ceil((x_hi - x_lo) / RAIL_MODULE_M))
    for y in RAIL_Y_M:
        # the right rail faces the road (-> front on its +y side), the far rail faces -y; the
        # median rail is seen from both carriageways
        double = abs(y) < 2.0
        for k in range(n_mod):
            xa = x_lo + k * RAIL_MODULE_M
            a, b = np.array([xa, y]), np.array([xa + RAIL_MODULE_M, y])
            p0, p1 = (b, a) if y < 0 else (a, b)
            tex = rail_tex[int(rng_layout.integers(0, RAIL_VARIANTS))]
            rows.append((p0, p1, RAIL_H_M, double, tex, 0.0, KIND_STREET_FACE, -1))
    # emergency-call and kilometre posts: the only near features above the rails, sparse
    pole_tex = add(pole_texture(rng_tex, POLE_W, POLE_H, 40.0), POLE_W, POLE_H)
    x = float(rng_layout.uniform(20.0, 60.0))
    while x < x_hi:
        for y in (-10.5, 12.4):
            if rng_layout.random() < 0.5:
                for ex, ey in ((1.0, 0.0), (0.0, 1.0)):
                    a = np.array((x - ex * POLE_W / 2, y - ey * POLE_W / 2))
                    b = np.array((x + ex * POLE_W / 2, y + ey * POLE_W / 2))
                    rows.append((a, b, POLE_H, True, pole_tex, 0.0, KIND_POLE, -1))
        x += float(rng_layout.uniform(50.0, 110.0))
    # far scenery: tree lines and farm buildings, one or none per 120 m and side
    owner = 0
    x = x_lo
    while x < x_hi:
        for side in (-1.0, 1.0):
            if rng_layout.random() < 0.6:
                dist = float(rng_layout.uniform(30.0, 250.0))
                length = float(rng_layout.uniform(25.0, 90.0))
                height = float(rng_layout.uniform(6.0, 18.0))
                xa = x + float(rng_layout.uniform(0.0, 60.0))
                tree = rng_layout.random() < 0.7
                img = (foliage_texture(rng_tex, length, height, FOLIAGE_RES) if tree
                       else barn_texture(rng_tex, length, height, FOLIAGE_RES))
                tex = add(img, length, height)
                y = side * dist
                a, b = np.array([xa, y]), np.array([xa + length, y])
                # fronts face the road
                p0, p1 = (b, a) if side < 0 else (a, b)
                rows.append((p0, p1, height, True, tex, 0.0, KIND_OTHER_FACE, owner))
                owner += 1
        x += 120.0
    # the ridge ahead, across the whole view
    # wide enough to fill the 90 degree view from the start of the drive
    xr = drive_m + RIDGE_DISTANCE_M
    ridge_w = 3.0 * xr
    ridge = add(foliage_texture(rng_tex, ridge_w, 180.0, 0.25), ridge_w, 180.0)
    rows.append((np.array([xr, ridge_w / 2]), np.array([xr, -ridge_w / 2]), 180.0, False, ridge,
                 0.0, KIND_COLUMN, -1))
    static = _planes(rows)

    sky_texture = add(sky_gradient(), 8.0, float(SKY_ROWS))
    try:
        atlas = pack_atlas(images)
    except ValueError as exc:
        raise ConfigError(f"synthetic fast drive: {exc}") from exc
    ground, origin = highway_ground(rng_ground, x_lo, x_hi)
    detail = mip_levels(ground_detail(rng_ground, DETAIL_TILE_PX), 4)
    no_vehicles = (np.zeros((0, 3)), np.zeros((0, 4), np.int64))
    return Town(
        config=config,
        planes=static,
        atlas=atlas,
        tex_size_m=np.array(sizes, np.float64),
        ground=tuple(ground),
        ground_origin=origin,
        detail=tuple(detail),
        session_textures=tuple(static.texture.copy() for _ in range(config.n_sessions)),
        changed_buildings=tuple(() for _ in range(config.n_sessions)),
        vehicles=tuple(no_vehicles for _ in range(config.n_sessions)),
        sky_texture=sky_texture,
        lines=np.array([0.0]),
        extent_m=float(x_hi - x_lo),
        lane_offset_m=float(-CAMERA_Y_M),
        n_buildings=owner,
    )


def drive_length_m(config: TownConfig) -> float:
    """Distance the fast drive covers over the config's frames (m)."""
    return FAST_SPEED_MPS * (config.n_frames - 1) / config.rate_hz


def fast_route(rng: np.random.Generator, config: TownConfig) -> Route:
    """The straight drive at `FAST_SPEED_MPS` from x = 0 along +x, in the right lane, with a
    slow lateral wander of a lane-keeping driver (two sinusoids, at most 0.2 m)."""
    length = drive_length_m(config) + 5.0
    n = int(np.ceil(length / DS_M)) + 1
    s = np.arange(n) * DS_M
    phase = rng.uniform(0.0, 2 * np.pi, 2)
    amp, lam = np.array(WANDER_AMP_M), np.array(WANDER_WAVELENGTH_M)
    wander = (amp[None] * np.sin(2 * np.pi * s[:, None] / lam[None] + phase)).sum(1)
    xy = np.stack([s, CAMERA_Y_M + wander - wander[0]], axis=1)
    d = np.gradient(xy, s, axis=0)
    heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    step = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    t = np.concatenate([[0.0], np.cumsum(step)]) / FAST_SPEED_MPS
    return Route(xy, heading, t, (), np.zeros(0))


def rail_texture(rng: np.random.Generator, width_m: float, height_m: float,
                 res: float) -> np.ndarray:
    """A module of W-beam guard rail: the beam (two grooves) on posts every 2 m, meadow seen
    below the beam; (h, w) float32 in [0, 1], row 0 at the top."""
    h, w = max(2, int(round(height_m * res))), max(2, int(round(width_m * res)))
    img = 0.35 + fractal_noise(rng, h, w, (0.5 * res, 0.1 * res), (0.05, 0.04))
    hm = height_m - (np.arange(h) + 0.5) / res  # height of each row (m)
    xm = (np.arange(w) + 0.5) / res
    beam = (hm > 0.42) & (hm < 0.72)
    tone = float(rng.uniform(0.62, 0.75))
    beam_rows = np.where(beam)[0]
    # the W profile: bright crests, darker grooves at 1/3 and 2/3 of the beam
    frac = (hm[beam_rows] - 0.42) / 0.30
    profile = tone * (0.8 + 0.2 * np.cos(2 * np.pi * 2 * frac))
    img[beam_rows] = profile[:, None] * (1.0 + fractal_noise(rng, len(beam_rows), w,
                                                             (0.3 * res,), (0.03,)))
    img[np.abs(hm - 0.42) < 0.5 / res] = 0.12  # shadow under the beam
    for k in range(int(round(width_m / RAIL_POST_SPACING_M))):
        xc = (k + 0.5) * RAIL_POST_SPACING_M
        post = (np.abs(xm - xc) < 0.06)
        img[np.ix_(hm < 0.42, post)] = 0.22
        # the bolt pattern on the beam at each post
        for dx in (-0.05, 0.05):
            bolt = np.abs(xm - xc - dx) < 0.02
            img[np.ix_(np.abs(hm - 0.57) < 0.02, bolt)] = 0.15
    # dirt: a few streaks so that the modules are not identical
    for _ in range(int(rng.integers(2, 6))):
        c0 = int(rng.integers(0, w))
        cw = int(rng.integers(2, max(3, int(0.4 * res))))
        img[:, c0:c0 + cw] *= float(rng.uniform(0.85, 0.95))
    return np.clip(img, 0.0, 1.0).astype(np.float32)


def foliage_texture(rng: np.random.Generator, width_m: float, height_m: float,
                    res: float) -> np.ndarray:
    """A tree line (or a wooded ridge) seen from afar: blotchy dark foliage, (h, w) float32."""
    h, w = max(2, int(round(height_m * res))), max(2, int(round(width_m * res)))
    img = 0.22 + fractal_noise(rng, h, w, (4.0 * res, 1.0 * res, 0.3 * res), (0.06, 0.05, 0.04))
    # a ragged crown: the top rows fade to the sky tone
    crown = (fractal_noise(rng, 1, w, (2.0 * res,), (0.25,))[0] + 0.3) * res
    rows = np.arange(h)[:, None]
    img = np.where(rows < np.clip(crown, 0, h - 1)[None, :], 0.75, img)
    return np.clip(img, 0.0, 1.0).astype(np.float32)


def barn_texture(rng: np.random.Generator, width_m: float, height_m: float,
                 res: float) -> np.ndarray:
    """A farm building seen from afar: a wall with a few doors and a dark roof band."""
    h, w = max(2, int(round(height_m * res))), max(2, int(round(width_m * res)))
    img = float(rng.uniform(0.45, 0.7)) + fractal_noise(rng, h, w, (2.0 * res,), (0.03,))
    img[: max(1, h // 4)] = 0.2
    for _ in range(int(rng.integers(1, 4))):
        c0 = int(rng.integers(0, max(1, w - int(3 * res))))
        img[h - int(3.5 * res):, c0:c0 + int(3 * res)] = 0.12
    return np.clip(img, 0.0, 1.0).astype(np.float32)


def highway_ground(
    rng: np.random.Generator, x_lo: float, x_hi: float
) -> tuple[list[np.ndarray], np.ndarray]:
    """The road and the meadow around it as mip levels of one uint8 image at `GROUND_RES`
    px/m covering x in [x_lo, x_hi], y in [-40, 40] m; and the image origin (2,)."""
    r = GROUND_RES
    origin = np.array([x_lo, -GROUND_HALF_WIDTH_M])
    nx = int(np.ceil((x_hi - x_lo) * r))
    ny = int(np.ceil(2 * GROUND_HALF_WIDTH_M * r))
    y = origin[1] + (np.arange(ny) + 0.5) / r  # row -> y (m)
    x = origin[0] + (np.arange(nx) + 0.5) / r
    # meadow: patches of grass and soil down to tufts of a few decimetres (1-3 px here; the
    # asphalt-grain detail modulates everything finer)
    meadow = 0.42 * (1.0 + fractal_noise(rng, ny, nx, (80.0, 20.0, 4.0, 1.5),
                                         (0.08, 0.08, 0.10, 0.12)))
    asphalt = 0.27 * (1.0 + fractal_noise(rng, ny, nx, (60.0, 15.0, 3.0), (0.06, 0.05, 0.05)))
    road = ((y > -9.0) & (y < 0.0)) | ((y > 1.6) & (y < 10.6))
    img = np.where(road[:, None], asphalt, meadow).astype(np.float32)
    # tar repairs and cracks on the asphalt, one every ~15 m of road: most near texture of a
    # real carriageway is of this kind
    for _ in range(int((x_hi - x_lo) / 15.0)):
        cx = float(rng.uniform(x_lo, x_hi))
        cy = float(rng.uniform(-9.0, 10.6))
        if 0.0 < cy < 1.6:
            continue
        c, r_ = int((cx - origin[0]) * r), int((cy - origin[1]) * r)
        if rng.random() < 0.5:
            d = (rng.uniform(0.3, 2.0, 2) * r).astype(int)
            cv2.rectangle(img, (c - d[0], r_ - d[1]), (c + d[0], r_ + d[1]),
                          float(rng.uniform(0.14, 0.22)), -1)
        else:
            pts = np.cumsum(rng.normal(0.0, 0.4 * r, (6, 2)), axis=0) + (c, r_)
            cv2.polylines(img, [pts.astype(np.int32)], False, 0.12, 1)
    line = 0.15  # marking width (m)

    def mark(yc: float, dashed: bool) -> None:
        rows = np.abs(y - yc) < line / 2
        cols = ((x % (DASH_M + GAP_M)) < DASH_M) if dashed else np.ones(nx, bool)
        img[np.ix_(rows, cols)] = 0.85

    for yc in (-7.5, 0.0, 1.6, 9.1):
        mark(yc, False)
    for yc in (-LANE_M, 1.6 + LANE_M):
        mark(yc, True)
    img = np.clip(img, 0.0, 1.0)
    return mip_levels(np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8), 5), origin
