"""The synthetic town as geometry: textured vertical rectangles standing on a textured ground.

Town frame: x east, y north, z up (m); the ground is the plane z = 0. Every solid is a set of
vertical rectangles ("planes") whose bottom edge lies on the ground: the faces of box-shaped
buildings, advertising columns and moving boxes (vans, buses), and the crossed pairs of narrow
double-sided planes that make a lamp post. A plane is the segment p0 -> p1 in the ground plane
extruded from z = 0 to z = height; its front side is on the right of p0 -> p1 (boxes list their
edges counter-clockwise, so fronts face out) and its texture runs from s = 0 at p0 to
s = |p1 - p0| at p1, from the ground up.

Layout: `blocks` x `blocks` square blocks of side B separated by streets of width S; street
centre lines at c_k = k (B + S) + B + S / 2. Blocks are ringed by box buildings (corner
buildings plus a row along each side, with random widths, depths, heights and setbacks); the
open ends of the streets at the town border are closed by one building each. Only the streets
between blocks are driven, so faces that can never be seen from them (the outward faces of the
outer ring) are left out. Vehicles drive on the right.

Cohesion (over 500 lines, one piece): the town's geometry (planes, movers, the street
layout, its buildings, furniture and ground) is one seeded construction whose parts draw from
one generator in a fixed order, so that a seed gives one town.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np

from fabslam.core.errors import ConfigError
from sequences.synthetic.config import TownConfig
from sequences.synthetic.objects import (
    OBJECT_CLASSES,
    TownObject,
    object_rows,
    object_texture,
    place_objects,
)
from sequences.synthetic.textures import (
    Atlas,
    Motifs,
    column_texture,
    facade_texture,
    fractal_noise,
    ground_detail,
    make_motifs,
    mip_levels,
    pack_atlas,
    pole_texture,
    random_style,
    vehicle_texture,
)

logger = logging.getLogger(__name__)

SIDEWALK_M = 3.0
# Texel density of the faces that do not face a street (side and courtyard walls), relative to
# the street-facing ones: they are only ever seen from afar or obliquely.
BACK_FACE_RES_RATIO = 0.25
GROUND_RES = 10.0
DETAIL_RES = 100.0
DETAIL_TILE_PX = 400
POLE_W = 0.25
POLE_H = 6.5
MOVER_H_RANGE = (2.6, 3.4)
SKY_ROWS = 256

KIND_STREET_FACE, KIND_OTHER_FACE, KIND_POLE, KIND_COLUMN, KIND_MOVER = range(5)
KIND_OBJECT = 5  # the objects to detect (sequences.synthetic.objects), owner = object index


@dataclass(frozen=True)
class PlaneSet:
    """Vertical textured rectangles standing on the ground, in the town frame.

    Attributes:
        p0, p1: (S, 2) float64 ends of each plane's ground segment (m); front = right of p0->p1.
        height: (S,) float64 top (m).
        double_sided: (S,) bool: seen from both sides (narrow planes of lamp posts).
        texture: (S,) int64 texture index into the town's atlas.
        tex_s0: (S,) float64 texture coordinate (m) at p0.
        kind: (S,) int8 KIND_* code.
        owner: (S,) int64 building (or mover) index, -1 for street furniture.
    """

    p0: np.ndarray
    p1: np.ndarray
    height: np.ndarray
    double_sided: np.ndarray
    texture: np.ndarray
    tex_s0: np.ndarray
    kind: np.ndarray
    owner: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.p0)
        arrays = (self.p1, self.height, self.double_sided, self.texture, self.tex_s0, self.kind,
                  self.owner)
        if any(len(a) != n for a in arrays) or self.p0.shape != (n, 2) or self.p1.shape != (n, 2):
            raise ValueError("PlaneSet: arrays of inconsistent length")

    def __len__(self) -> int:
        return len(self.p0)

    @staticmethod
    def concat(sets: list[PlaneSet]) -> PlaneSet:
        """All planes of several sets, in order."""
        return PlaneSet(*(np.concatenate([getattr(s, f) for s in sets]) for f in _PLANE_FIELDS))

    def with_textures(self, texture: np.ndarray) -> PlaneSet:
        """The same planes with other texture indices."""
        return PlaneSet(self.p0, self.p1, self.height, self.double_sided, np.asarray(texture),
                        self.tex_s0, self.kind, self.owner)


_PLANE_FIELDS = ("p0", "p1", "height", "double_sided", "texture", "tex_s0", "kind", "owner")


def _planes(rows: list[tuple]) -> PlaneSet:
    if not rows:
        return PlaneSet(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0), np.zeros(0, bool),
                        np.zeros(0, np.int64), np.zeros(0), np.zeros(0, np.int8),
                        np.zeros(0, np.int64))
    cols = list(zip(*rows, strict=True))
    return PlaneSet(
        np.array(cols[0], np.float64), np.array(cols[1], np.float64), np.array(cols[2], float),
        np.array(cols[3], bool), np.array(cols[4], np.int64), np.array(cols[5], float),
        np.array(cols[6], np.int8), np.array(cols[7], np.int64),
    )


@dataclass(frozen=True)
class Mover:
    """A box driving back and forth along one street line, in the right-hand lane.

    Attributes:
        axis: 0 drives along x (on the line y = line_c), 1 along y (on x = line_c).
        line_c: the street's centre-line coordinate (m).
        lo, hi: range of the box centre along the street (m).
        lane_m: distance of its lane centre from the street centre line (m).
        speed: m/s; phase: distance travelled at t = 0 (m).
        length, width, height: box size (m).
        textures: (4,) texture indices of the faces: right side, front, left side, back.
        owner: mover index within its session.
    """

    axis: int
    line_c: float
    lo: float
    hi: float
    lane_m: float
    speed: float
    phase: float
    length: float
    width: float
    height: float
    textures: tuple[int, int, int, int]
    owner: int


@dataclass(frozen=True)
class Town:
    """The town model: static planes, textures, ground, and per-session variations.

    Attributes:
        config: the generating config.
        planes: static planes (buildings, columns, lamp posts) with session 0's textures.
        atlas: packed facade / furniture / vehicle textures.
        tex_size_m: (T, 2) width and height (m) each texture spans.
        ground: mip levels of the town-wide ground albedo, uint8; level l has GROUND_RES / 2^l
            px/m; pixel (r, c) of level 0 covers x in ground_origin[0] + [c, c + 1] / GROUND_RES
            and y in ground_origin[1] + [r, r + 1] / GROUND_RES.
        ground_origin: (2,) town xy (m) of the corner of ground pixel (0, 0).
        detail: mip levels of the tileable asphalt grain (float32, zero-mean modulation).
        session_textures: per session, (S,) texture index of every static plane.
        changed_buildings: per session, indices of the buildings re-textured in it.
        vehicles: per session, a (V, 3) array of vehicle sizes and a (V, 4) array of textures.
        sky_texture: index of the sky gradient texture: SKY_ROWS rows spanning normalised image
            coordinates y_n from -1 (top row) to 0 (the horizon).
        lines: (L,) street centre-line coordinates (m), the same along x and y.
        extent_m: town side (m); blocks span [0, extent_m]^2.
        lane_offset_m: lane centre distance from the street centre line (m).
        n_buildings: number of buildings.
        objects: the objects to detect (empty unless `config.objects_per_class`).
    """

    config: TownConfig
    planes: PlaneSet
    atlas: Atlas
    tex_size_m: np.ndarray
    ground: tuple[np.ndarray, ...]
    ground_origin: np.ndarray
    detail: tuple[np.ndarray, ...]
    session_textures: tuple[np.ndarray, ...]
    changed_buildings: tuple[tuple[int, ...], ...]
    vehicles: tuple[tuple[np.ndarray, np.ndarray], ...]
    sky_texture: int
    lines: np.ndarray
    extent_m: float
    lane_offset_m: float
    n_buildings: int
    objects: tuple[TownObject, ...] = ()

    def session_planes(self, session: int) -> PlaneSet:
        """The static planes with the textures of `session`."""
        return self.planes.with_textures(self.session_textures[session])


def street_lines(config: TownConfig) -> np.ndarray:
    """(blocks - 1,) street centre-line coordinates (m)."""
    B, S = config.block_size_m, config.street_width_m
    return np.arange(config.blocks - 1) * (B + S) + B + S / 2


def lane_offset(config: TownConfig) -> float:
    """Distance (m) of a lane centre from its street's centre line."""
    return (config.street_width_m / 2 - SIDEWALK_M) / 2


def _box_edges(x0: float, y0: float, x1: float, y1: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """The four edges of an axis-aligned box, counter-clockwise: south, east, north, west."""
    c = [np.array(p, float) for p in ((x0, y0), (x1, y0), (x1, y1), (x0, y1))]
    return [(c[0], c[1]), (c[1], c[2]), (c[2], c[3]), (c[3], c[0])]


class _TextureList:
    def __init__(self) -> None:
        self.images: list[np.ndarray] = []
        self.sizes: list[tuple[float, float]] = []

    def add(self, img: np.ndarray, width_m: float, height_m: float) -> int:
        self.images.append(img)
        self.sizes.append((width_m, height_m))
        return len(self.images) - 1


def build_street_town(config: TownConfig) -> Town:
    """Build the town model that `config` determines (same config -> identical town).

    Raises:
        ConfigError: the textures do not fit the atlas (town too large for the texel density),
            or the config asks for the fast drive (`sequences.synthetic.highway`; the
            generator's `build_town` picks the right model).
    """
    if config.drive != "town":
        raise ConfigError(f"build_street_town: needs drive 'town', found {config.drive!r}")
    root = np.random.SeedSequence([config.seed, 0x70E0])
    rng_layout, rng_tex, rng_ground, rng_sessions = (
        np.random.default_rng(s) for s in root.spawn(4)
    )
    motifs = make_motifs(rng_tex)
    texs = _TextureList()
    B, S = config.block_size_m, config.street_width_m
    P = B + S
    nb = config.blocks
    lines = street_lines(config)
    extent = nb * B + (nb - 1) * S
    cam_lo, cam_hi = lines[0] - S / 2, lines[-1] + S / 2
    res = config.texture_px_per_m

    rows: list[tuple] = []
    styles = []
    boxes = []
    for bi in range(nb):
        for bj in range(nb):
            for box in _block_buildings(rng_layout, bi * P, bj * P, B):
                boxes.append(box)
                styles.append(random_style(rng_layout, motifs))
    boxes.extend(_street_end_buildings(rng_layout, lines, S, extent))
    styles.extend(random_style(rng_layout, motifs) for _ in range(len(boxes) - len(styles)))

    street_face_of: dict[int, list[int]] = {}
    for b, (x0, y0, x1, y1, h, street) in enumerate(boxes):
        for side, (p0, p1) in enumerate(_box_edges(x0, y0, x1, y1)):
            if not _can_be_seen(p0, p1, side, cam_lo, cam_hi):
                continue
            width_m = float(np.linalg.norm(p1 - p0))
            front = street[side]
            r = res if front else res * BACK_FACE_RES_RATIO
            img = facade_texture(rng_tex, motifs, styles[b], width_m, h, r, front)
            tex = texs.add(img, width_m, h)
            kind = KIND_STREET_FACE if front else KIND_OTHER_FACE
            if front:
                street_face_of.setdefault(b, []).append(len(rows))
            rows.append((p0, p1, h, False, tex, 0.0, kind, b))

    rows.extend(_furniture(rng_layout, rng_tex, motifs, texs, lines, B, P, nb, res))
    objects: list[TownObject] = []
    if config.objects_per_class:
        # a generator of its own, so that the rest of the town is the same with or without them
        rng_obj = np.random.default_rng(np.random.SeedSequence([config.seed, 0x0B7EC7]))
        objects = place_objects(rng_obj, lines, B, P, nb, config.objects_per_class)
        obj_tex = [texs.add(object_texture(c, w, h, max(res, 40.0)), w, h)
                   for c, (_, w, h) in enumerate(OBJECT_CLASSES)]
        rows.extend(object_rows(objects, obj_tex, KIND_OBJECT))
    static = _planes(rows)

    session_textures = [static.texture.copy()]
    changed: list[tuple[int, ...]] = [()]
    candidates = sorted(street_face_of)
    for _ in range(1, config.n_sessions):
        tex_ids = static.texture.copy()
        k = min(config.changed_facades, len(candidates))
        picked = sorted(int(b) for b in rng_sessions.choice(candidates, size=k, replace=False))
        for b in picked:
            style = random_style(rng_sessions, motifs)
            for plane in street_face_of[b]:
                width_m = float(np.linalg.norm(static.p1[plane] - static.p0[plane]))
                h = float(static.height[plane])
                img = facade_texture(rng_sessions, motifs, style, width_m, h, res, True)
                tex_ids[plane] = texs.add(img, width_m, h)
        session_textures.append(tex_ids)
        changed.append(tuple(picked))

    vehicles = []
    for _ in range(config.n_sessions):
        sizes = np.zeros((config.movers_per_session, 3))
        vt = np.zeros((config.movers_per_session, 4), np.int64)
        for v in range(config.movers_per_session):
            length = float(rng_sessions.uniform(5.0, 10.0))
            width = float(rng_sessions.uniform(2.2, 2.5))
            height = float(rng_sessions.uniform(*MOVER_H_RANGE))
            body = float(rng_sessions.uniform(0.2, 0.9))
            sizes[v] = (length, width, height)
            for f, (wm, side) in enumerate(((length, True), (width, False)) * 2):
                img = vehicle_texture(rng_sessions, motifs, wm, height, res, side, body)
                vt[v, f] = texs.add(img, wm, height)
        vehicles.append((sizes, vt))

    sky_texture = texs.add(sky_gradient(), 8.0, float(SKY_ROWS))
    try:
        atlas = pack_atlas(texs.images)
    except ValueError as exc:
        raise ConfigError(f"synthetic town: {exc}") from exc
    ground, origin = _ground(rng_ground, lines, B, S, P, nb, extent)
    detail = mip_levels(ground_detail(rng_ground, DETAIL_TILE_PX), 4)
    logger.debug("town: %d planes, %d textures, atlas %s", len(static), len(texs.images),
                 atlas.image.shape)
    return Town(
        config=config,
        planes=static,
        atlas=atlas,
        tex_size_m=np.array(texs.sizes, np.float64),
        ground=tuple(ground),
        ground_origin=origin,
        detail=tuple(detail),
        session_textures=tuple(session_textures),
        changed_buildings=tuple(changed),
        vehicles=tuple(vehicles),
        sky_texture=sky_texture,
        lines=lines,
        extent_m=float(extent),
        lane_offset_m=lane_offset(config),
        n_buildings=len(boxes),
        objects=tuple(objects),
    )


def sky_gradient() -> np.ndarray:
    """The sky texture: (SKY_ROWS, 8) float32, brightest at the horizon (the last row)."""
    yn = np.linspace(-1.0, 0.0, SKY_ROWS, dtype=np.float32)
    return np.repeat((1.0 - 0.45 * np.minimum(1.0, -yn * 1.8))[:, None], 8, axis=1)


def _can_be_seen(p0: np.ndarray, p1: np.ndarray, side: int, lo: float, hi: float) -> bool:
    """False for a box face whose front looks out of the driven area [lo, hi]^2."""
    if side == 0:
        return p0[1] > lo
    if side == 1:
        return p0[0] < hi
    if side == 2:
        return p0[1] < hi
    return p0[0] > lo


def _split(rng: np.random.Generator, length: float, lo: float, hi: float) -> list[float]:
    """Widths (m) summing to `length`, each roughly in [lo, hi]."""
    n = max(1, int(round(length / rng.uniform(lo, hi))))
    w = rng.uniform(0.7, 1.3, n)
    return list(w / w.sum() * length)


def _four_ints(values: np.ndarray) -> tuple[int, int, int, int]:
    """(4,) array -> a 4-tuple of ints (a vehicle's face textures)."""
    a, b, c, d = (int(x) for x in values)
    return a, b, c, d


def _block_buildings(
    rng: np.random.Generator, x0: float, y0: float, B: float
) -> list[tuple[float, float, float, float, float, tuple[bool, bool, bool, bool]]]:
    """Boxes (x0, y0, x1, y1, height, street-facing per side S/E/N/W) ringing one block."""
    x1, y1 = x0 + B, y0 + B
    base_h = rng.uniform(9.0, 18.0)

    def height() -> float:
        return float(np.clip(base_h + rng.normal(0, 4.0), 6.0, 24.0))

    c = rng.uniform(10.0, 14.0, 4)
    out = [
        (x0, y0, x0 + c[0], y0 + c[0], height(), (True, False, False, True)),
        (x1 - c[1], y0, x1, y0 + c[1], height(), (True, True, False, False)),
        (x1 - c[2], y1 - c[2], x1, y1, height(), (False, True, True, False)),
        (x0, y1 - c[3], x0 + c[3], y1, height(), (False, False, True, True)),
    ]
    # (start of the side's free run, its end, street-facing side index)
    runs = (
        (x0 + c[0], x1 - c[1], 0),
        (y0 + c[1], y1 - c[2], 1),
        (x0 + c[3], x1 - c[2], 2),
        (y0 + c[0], y1 - c[3], 3),
    )
    for a, b, side in runs:
        pos = a
        for w in _split(rng, b - a, 9.0, 18.0):
            o = float(rng.uniform(0.4, 2.2)) if rng.random() < 0.55 else 0.0
            d = float(rng.uniform(10.0, 15.0))
            front = (side == 0, side == 1, side == 2, side == 3)
            if side == 0:
                box = (pos, y0 + o, pos + w, y0 + o + d)
            elif side == 1:
                box = (x1 - o - d, pos, x1 - o, pos + w)
            elif side == 2:
                box = (pos, y1 - o - d, pos + w, y1 - o)
            else:
                box = (x0 + o, pos, x0 + o + d, pos + w)
            out.append((*box, height(), front))
            pos += w
    return out


def _street_end_buildings(
    rng: np.random.Generator, lines: np.ndarray, S: float, extent: float
) -> list[tuple[float, float, float, float, float, tuple[bool, bool, bool, bool]]]:
    """One box closing each end of every street at the town border."""
    out = []
    for c in lines:
        a, b = c - S / 2 - 1.0, c + S / 2 + 1.0
        h = [float(rng.uniform(8.0, 20.0)) for _ in range(4)]
        out.append((a, -12.0, b, 0.0, h[0], (False, False, True, False)))
        out.append((a, extent, b, extent + 12.0, h[1], (True, False, False, False)))
        out.append((-12.0, a, 0.0, b, h[2], (False, True, False, False)))
        out.append((extent, a, extent + 12.0, b, h[3], (False, False, False, True)))
    return out


def _furniture(
    rng: np.random.Generator, rng_tex: np.random.Generator, motifs: Motifs, texs: _TextureList,
    lines: np.ndarray, B: float, P: float, nb: int, res: float,
) -> list[tuple]:
    """Lamp posts (crossed narrow double-sided planes) and advertising columns on sidewalks."""
    rows: list[tuple] = []
    pole_tex = texs.add(pole_texture(rng_tex, POLE_W, POLE_H, max(res, 40.0)), POLE_W, POLE_H)
    column_tex = [
        texs.add(column_texture(rng_tex, motifs, 1.3, 3.2, res), 1.3, 3.2) for _ in range(6)
    ]
    lo, hi = lines[0], lines[-1]
    for bi in range(nb):
        for bj in range(nb):
            x0, y0 = bi * P, bj * P
            x1, y1 = x0 + B, y0 + B
            # sidewalk centre lines around the block, and the street centre each one faces
            sides = (
                ((x0, y0 - 2.4), (1.0, 0.0), y0 - (P - B) / 2),
                ((x1 + 2.4, y0), (0.0, 1.0), x1 + (P - B) / 2),
                ((x0, y1 + 2.4), (1.0, 0.0), y1 + (P - B) / 2),
                ((x0 - 2.4, y0), (0.0, 1.0), x0 - (P - B) / 2),
            )
            for (sx, sy), (dx, dy), street_c in sides:
                if not lo - 1e-6 <= street_c <= hi + 1e-6:
                    continue
                pos = float(rng.uniform(3.0, 12.0))
                while pos < B - 3.0:
                    px, py = sx + dx * pos, sy + dy * pos
                    for ex, ey in ((1.0, 0.0), (0.0, 1.0)):
                        a = np.array((px - ex * POLE_W / 2, py - ey * POLE_W / 2))
                        b = np.array((px + ex * POLE_W / 2, py + ey * POLE_W / 2))
                        rows.append((a, b, POLE_H, True, pole_tex, 0.0, KIND_POLE, -1))
                    pos += float(rng.uniform(18.0, 30.0))
                if rng.random() < 0.45:
                    pos = float(rng.uniform(6.0, B - 6.0))
                    cx, cy = sx + dx * pos, sy + dy * pos
                    tex = column_tex[int(rng.integers(0, len(column_tex)))]
                    for p0, p1 in _box_edges(cx - 0.65, cy - 0.65, cx + 0.65, cy + 0.65):
                        rows.append((p0, p1, 3.2, False, tex, 0.0, KIND_COLUMN, -1))
    return rows


def _ground(
    rng: np.random.Generator, lines: np.ndarray, B: float, S: float, P: float, nb: int,
    extent: float,
) -> tuple[list[np.ndarray], np.ndarray]:
    """The ground albedo of the whole town and its mip levels (uint8), plus the image origin."""
    margin = 16.0
    origin = np.array([-margin, -margin])
    n = int(np.ceil((extent + 2 * margin) * GROUND_RES))
    r = GROUND_RES

    def px(v: float) -> int:
        return int(round((v + margin) * r))

    img = 0.4 * (1.0 + fractal_noise(rng, n, n, (40.0, 8.0, 2.0), (0.06, 0.05, 0.05)))
    asphalt = 0.27 * (1.0 + fractal_noise(rng, n, n, (60.0, 15.0, 3.0), (0.08, 0.06, 0.05)))
    is_street = np.zeros((n, n), bool)
    for c in lines:
        is_street[:, px(c - S / 2) : px(c + S / 2)] = True
        is_street[px(c - S / 2) : px(c + S / 2), :] = True
    img = np.where(is_street, asphalt, img).astype(np.float32)
    # sidewalks with slab joints, curbs
    yy, xx = np.mgrid[0:n, 0:n]
    slab = (((xx % 6) == 0) | ((yy % 6) == 0)).astype(np.float32)
    for bi in range(nb):
        for bj in range(nb):
            x0, y0 = bi * P, bj * P
            a0, a1 = px(x0 - SIDEWALK_M), px(x0 + B + SIDEWALK_M)
            b0, b1 = px(y0 - SIDEWALK_M), px(y0 + B + SIDEWALK_M)
            tone = float(rng.uniform(0.45, 0.58))
            region = img[b0:b1, a0:a1]
            inner = (slice(px(y0) - b0, px(y0 + B) - b0), slice(px(x0) - a0, px(x0 + B) - a0))
            keep = region[inner].copy()
            region[:] = tone * (1.0 - 0.25 * slab[b0:b1, a0:a1]) * (0.95 + 0.1 * (
                rng.random(region.shape).astype(np.float32)))
            cv2.rectangle(region, (0, 0), (region.shape[1] - 1, region.shape[0] - 1), 0.72, 2)
            region[inner] = keep * 1.1
    # lane markings, crosswalks, manholes, patches
    ends = [-margin, *list(lines), extent + margin]
    for c in lines:
        for k in range(len(ends) - 1):
            a = ends[k] + (S / 2 + 1.0 if k > 0 else 0.0)
            b = ends[k + 1] - (S / 2 + 1.0 if k + 1 < len(ends) - 1 else 0.0)
            pos = a
            while pos + 3.0 < b:
                cv2.rectangle(img, (px(c - 0.08), px(pos)), (px(c + 0.08), px(pos + 3.0)), 0.85,
                              -1)
                cv2.rectangle(img, (px(pos), px(c - 0.08)), (px(pos + 3.0), px(c + 0.08)), 0.85,
                              -1)
                pos += 9.0
            for _ in range(int(rng.integers(2, 6))):
                u = float(rng.uniform(a, b))
                v = float(c + rng.uniform(-S / 2 + SIDEWALK_M + 0.5, S / 2 - SIDEWALK_M - 0.5))
                pts = (px(v), px(u)) if rng.random() < 0.5 else (px(u), px(v))
                if rng.random() < 0.4:
                    cv2.circle(img, pts, int(0.35 * r), 0.18, -1)
                    cv2.circle(img, pts, int(0.35 * r), 0.5, 1)
                else:
                    d = (rng.uniform(0.8, 3.0, 2) * r).astype(int)
                    tone = float(rng.uniform(0.2, 0.36))
                    cv2.rectangle(img, (pts[0] - d[0], pts[1] - d[1]),
                                  (pts[0] + d[0], pts[1] + d[1]), tone, -1)
                    cv2.rectangle(img, (pts[0] - d[0], pts[1] - d[1]),
                                  (pts[0] + d[0], pts[1] + d[1]), 0.15, 1)
    half = S / 2 - SIDEWALK_M
    for cx in lines:
        for cy in lines:
            if rng.random() < 0.6:
                for arm in range(4):
                    for k in range(int(2 * half / 1.0)):
                        t = -half + 0.25 + k * 1.0
                        d0, d1 = S / 2 + 0.5, S / 2 + 3.5
                        if arm == 0:
                            p, q = (cx + t, cy + d0), (cx + t + 0.5, cy + d1)
                        elif arm == 1:
                            p, q = (cx + t, cy - d1), (cx + t + 0.5, cy - d0)
                        elif arm == 2:
                            p, q = (cx + d0, cy + t), (cx + d1, cy + t + 0.5)
                        else:
                            p, q = (cx - d1, cy + t), (cx - d0, cy + t + 0.5)
                        cv2.rectangle(img, (px(p[0]), px(p[1])), (px(q[0]), px(q[1])), 0.82, -1)
    img = np.clip(img, 0.0, 1.0)
    return mip_levels(np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8), 5), origin


def mover_planes(movers: tuple[Mover, ...], t: float) -> PlaneSet:
    """The faces of the moving boxes at time t (s)."""
    rows = []
    for m in movers:
        x, y, heading = (float(v) for v in mover_state(m, np.array([t]))[:, 0])
        c, s = np.cos(heading), np.sin(heading)
        fwd, left = np.array([c, s]), np.array([-s, c])
        hl, hw = m.length / 2, m.width / 2
        ctr = np.array([x, y])
        corners = [ctr - fwd * hl - left * hw, ctr + fwd * hl - left * hw,
                   ctr + fwd * hl + left * hw, ctr - fwd * hl + left * hw]
        for f in range(4):
            rows.append((corners[f], corners[(f + 1) % 4], m.height, False, m.textures[f], 0.0,
                         KIND_MOVER, m.owner))
    return _planes(rows)


def mover_state(m: Mover, t: np.ndarray) -> np.ndarray:
    """Centre x, y (m, town) and heading (rad, from +x) of a mover at times t (M,) s: (3, M)."""
    t = np.asarray(t, dtype=np.float64)
    span = m.hi - m.lo
    d = (m.phase + m.speed * t) % (2 * span)
    forward = d < span
    pos = np.where(forward, m.lo + d, m.hi - (d - span))
    # right-hand traffic: driving towards +x keeps to y < line_c, towards +y to x > line_c
    sign = np.where(forward, -1.0, 1.0) if m.axis == 0 else np.where(forward, 1.0, -1.0)
    lane = m.line_c + sign * m.lane_m
    if m.axis == 0:
        return np.stack([pos, lane, np.where(forward, 0.0, np.pi)])
    return np.stack([lane, pos, np.where(forward, np.pi / 2, -np.pi / 2)])


def place_movers(
    rng: np.random.Generator, town: Town, session: int, cam_xy: np.ndarray, t: np.ndarray,
    clearance_m: float = 1.5,
) -> tuple[Mover, ...]:
    """Put the session's vehicles on the streets so that none ever drives through the camera.

    Args:
        rng: randomness of lines, directions, speeds and phases.
        town: the town (vehicle sizes and textures of `session`).
        session: session index.
        cam_xy: (N, 2) cam0 positions (m) at the frame times `t` (N,) s.
        clearance_m: minimum gap between a vehicle's box and the camera (m).

    Returns:
        The movers; a vehicle that finds no collision-free placement in 40 draws is left out.
    """
    sizes, textures = town.vehicles[session]
    out = []
    for v in range(len(sizes)):
        length, width, height = (float(x) for x in sizes[v])
        lo, hi = length / 2 + 1.0, town.extent_m - length / 2 - 1.0
        for _ in range(40):
            m = Mover(
                axis=int(rng.integers(0, 2)),
                line_c=float(town.lines[int(rng.integers(0, len(town.lines)))]),
                lo=lo, hi=hi, lane_m=town.lane_offset_m,
                speed=float(rng.uniform(4.0, 11.0)), phase=float(rng.uniform(0.0, 2 * (hi - lo))),
                length=length, width=width, height=height,
                textures=_four_ints(textures[v]), owner=v,
            )
            x, y, psi = mover_state(m, t)
            dx, dy = cam_xy[:, 0] - x, cam_xy[:, 1] - y
            along = np.abs(dx * np.cos(psi) + dy * np.sin(psi))
            across = np.abs(-dx * np.sin(psi) + dy * np.cos(psi))
            hit = (along < length / 2 + clearance_m) & (across < width / 2 + clearance_m)
            if not hit.any():
                out.append(m)
                break
    return tuple(out)


def build_town(config: TownConfig) -> Town:
    """The street town of `config` (`build_street_town`; kept under this name for callers
    that build only towns; `sequences.synthetic.generate.build_town` also builds the fast
    drive)."""
    return build_street_town(config)
