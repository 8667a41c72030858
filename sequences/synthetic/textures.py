"""Procedural grayscale textures of the synthetic town, and their packing into one atlas.

Textures are float32 images with values in [0, 1] (albedo); row 0 is the top of a facade.
Buildings draw on a shared library of motifs (`Motifs`: wall materials, window styles, a glyph
font, posters), so that two buildings may share a window style or a poster: perceptual
aliasing is part of the design. What makes each building distinct is its own random layout,
tones, sign texts and grime.

All randomness comes from the `numpy.random.Generator` passed in.

Cohesion (over 500 lines, one piece): the texture generator (motifs, noise, facades,
signs, vehicles, ground) and the atlas they are packed into, drawn from one generator in a
fixed order.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

# Mip levels in the atlas (each halves the resolution): level 3 is 1/8 of the texel density,
# enough for facades seen 8x farther than where one texel covers one pixel.
ATLAS_LEVELS = 4
# Atlas width (px). cv2.remap addresses source images with 16-bit coordinates, so both atlas
# sides must stay below 32767.
ATLAS_WIDTH = 8192
ATLAS_MAX_SIDE = 32000
_PAD = 2

MATERIALS = ("plaster", "brick", "stone", "panels", "siding")
GROUND_FLOORS = ("shop", "residential", "garage")


@dataclass(frozen=True)
class WindowStyle:
    """A window design shared by several buildings (sizes in metres, tones in [0, 1])."""

    width_frac: float
    aspect: float
    frame_m: float
    frame_delta: float
    glass_tone: float
    mullions_v: int
    mullions_h: int
    sill: bool
    shutters: bool
    reflect: float


@dataclass(frozen=True)
class Motifs:
    """The town-wide motif library.

    Attributes:
        windows: window styles.
        glyphs: (G, 7, 5) bool bitmaps of a made-up font, for signs and plates.
        posters: float32 images (aspect 2:3) pasted on walls and poster columns.
    """

    windows: tuple[WindowStyle, ...]
    glyphs: np.ndarray
    posters: tuple[np.ndarray, ...]


@dataclass(frozen=True)
class BuildingStyle:
    """How one building looks (sizes in metres, tones in [0, 1])."""

    material: int
    tone: float
    window: int
    floor_h: float
    ground_h: float
    bay_w: float
    ground: int
    cornice: bool
    string_course: bool
    pilasters: bool
    grime: float


def make_motifs(rng: np.random.Generator) -> Motifs:
    """Draw the town's motif library."""
    windows = tuple(
        WindowStyle(
            width_frac=float(rng.uniform(0.38, 0.62)),
            aspect=float(rng.uniform(1.1, 1.9)),
            frame_m=float(rng.uniform(0.05, 0.12)),
            frame_delta=float(rng.choice([-0.3, 0.25, 0.35])),
            glass_tone=float(rng.uniform(0.06, 0.22)),
            mullions_v=int(rng.integers(0, 3)),
            mullions_h=int(rng.integers(0, 2)),
            sill=bool(rng.random() < 0.6),
            shutters=bool(rng.random() < 0.3),
            reflect=float(rng.uniform(0.05, 0.25)),
        )
        for _ in range(10)
    )
    glyphs = rng.random((40, 7, 5)) < 0.45
    glyphs[:, :, 0] |= rng.random((40, 7)) < 0.3
    posters = tuple(_poster(rng, glyphs) for _ in range(12))
    return Motifs(windows, glyphs, posters)


def random_style(rng: np.random.Generator, motifs: Motifs) -> BuildingStyle:
    """Draw the style of one building from the motif library."""
    return BuildingStyle(
        material=int(rng.integers(0, len(MATERIALS))),
        tone=float(rng.uniform(0.3, 0.75)),
        window=int(rng.integers(0, len(motifs.windows))),
        floor_h=float(rng.uniform(3.0, 3.6)),
        ground_h=float(rng.uniform(3.8, 4.6)),
        bay_w=float(rng.uniform(2.6, 4.2)),
        ground=int(rng.choice(len(GROUND_FLOORS), p=[0.55, 0.3, 0.15])),
        cornice=bool(rng.random() < 0.7),
        string_course=bool(rng.random() < 0.5),
        pilasters=bool(rng.random() < 0.35),
        grime=float(rng.uniform(0.04, 0.14)),
    )


# ---------------------------------------------------------------------------------------------
# noise


def value_noise(rng: np.random.Generator, h: int, w: int, cell_px: float) -> np.ndarray:
    """Smooth noise with features about `cell_px` pixels wide: (h, w) float32, zero mean, std ~1."""
    gh = max(2, int(np.ceil(h / cell_px)) + 2)
    gw = max(2, int(np.ceil(w / cell_px)) + 2)
    grid = rng.standard_normal((gh, gw)).astype(np.float32)
    # the grid spans more than (h, w) pixels: two extra cells plus rounding up
    big = cv2.resize(grid, (int(gw * cell_px), int(gh * cell_px)), interpolation=cv2.INTER_CUBIC)
    return big[:h, :w]


def fractal_noise(
    rng: np.random.Generator, h: int, w: int, cells_px: tuple[float, ...], amps: tuple[float, ...]
) -> np.ndarray:
    """Sum of value-noise octaves: (h, w) float32."""
    out = np.zeros((h, w), np.float32)
    for cell, amp in zip(cells_px, amps, strict=True):
        out += np.float32(amp) * value_noise(rng, h, w, max(cell, 1.0))
    return out


def periodic_noise(rng: np.random.Generator, n: int, beta: float) -> np.ndarray:
    """Seamlessly tileable 1/f^beta noise on an (n, n) torus: float32, zero mean, unit std."""
    white = rng.standard_normal((n, n))
    f = np.fft.fftfreq(n)
    rad = np.sqrt(f[:, None] ** 2 + f[None, :] ** 2)
    rad[0, 0] = 1.0
    spec = np.fft.fft2(white) / rad**beta
    spec[0, 0] = 0.0
    out = np.real(np.fft.ifft2(spec))
    return ((out - out.mean()) / (out.std() + 1e-12)).astype(np.float32)


# ---------------------------------------------------------------------------------------------
# drawing on a facade canvas (x in metres from the left edge, h in metres above the ground)


class _Canvas:
    def __init__(self, img: np.ndarray, res: float, height_m: float) -> None:
        self.img = img
        self.res = res
        self.height_m = height_m

    def box(self, x0: float, h0: float, x1: float, h1: float) -> tuple[slice, slice] | None:
        """Pixel slices of the rectangle [x0, x1] x [h0, h1] (m), or None if empty."""
        H, W = self.img.shape
        c0 = int(round(x0 * self.res))
        c1 = int(round(x1 * self.res))
        r0 = int(round((self.height_m - h1) * self.res))
        r1 = int(round((self.height_m - h0) * self.res))
        c0, c1 = max(c0, 0), min(c1, W)
        r0, r1 = max(r0, 0), min(r1, H)
        if c1 <= c0 or r1 <= r0:
            return None
        return slice(r0, r1), slice(c0, c1)

    def fill(self, x0: float, h0: float, x1: float, h1: float, value: float) -> None:
        b = self.box(x0, h0, x1, h1)
        if b is not None:
            self.img[b] = value

    def scale(self, x0: float, h0: float, x1: float, h1: float, factor: float) -> None:
        b = self.box(x0, h0, x1, h1)
        if b is not None:
            self.img[b] *= factor

    def paste(self, x0: float, h0: float, x1: float, h1: float, patch: np.ndarray) -> None:
        b = self.box(x0, h0, x1, h1)
        if b is None:
            return
        rows, cols = b
        hh, ww = rows.stop - rows.start, cols.stop - cols.start
        self.img[b] = cv2.resize(patch, (ww, hh), interpolation=cv2.INTER_AREA)


def _material(
    rng: np.random.Generator, material: int, h: int, w: int, res: float, tone: float
) -> np.ndarray:
    """A wall material: (h, w) float32 albedo around `tone`."""
    yy = np.arange(h, dtype=np.float32)[:, None] / res
    xx = np.arange(w, dtype=np.float32)[None, :] / res
    line = 1.0 / res
    name = MATERIALS[material]
    if name in ("brick", "stone", "panels"):
        bw, bh = {"brick": (0.5, 0.25), "stone": (0.9, 0.45), "panels": (1.6, 1.2)}[name]
        bw *= float(rng.uniform(0.9, 1.15))
        bh *= float(rng.uniform(0.9, 1.15))
        row = np.floor(yy / bh).astype(np.int32)
        # running bond: every other course shifted by half a unit (panels stack straight)
        xs = xx + (row % 2) * (bw / 2) if name != "panels" else np.broadcast_to(xx, (h, w))
        col = np.floor(xs / bw).astype(np.int32)
        table = rng.normal(0.0, 0.08, (int(h / res / bh) + 2, int(w / res / bw) + 3))
        img = tone * (1.0 + table[row, col]).astype(np.float32)
        joint_w = max(line, {"brick": 0.03, "stone": 0.04, "panels": 0.03}[name])
        joint = ((yy % bh) < joint_w) | ((xs % bw) < joint_w)
        joint_tone = tone * (1.25 if name == "brick" else 0.6)
        img = np.where(joint, np.float32(joint_tone), img)
    elif name == "siding":
        ph = float(rng.uniform(0.18, 0.3))
        frac = (yy % ph) / ph
        img = np.broadcast_to(tone * (0.9 + 0.15 * frac), (h, w)).astype(np.float32)
        img = np.where(frac > 1.0 - max(line, 0.03) / ph, np.float32(tone * 0.55), img)
    else:
        img = np.full((h, w), tone, np.float32)
    cells = (2.0 * res, 0.5 * res, max(0.08 * res, 1.0))
    img = img * (1.0 + fractal_noise(rng, h, w, cells, (0.04, 0.03, 0.03)))
    return img.astype(np.float32)


def _text_patch(rng: np.random.Generator, glyphs: np.ndarray, n: int) -> np.ndarray:
    """A word of `n` random glyphs: (7, 6n) float32 with 1 = ink."""
    idx = rng.integers(0, len(glyphs), n)
    cols = [np.pad(glyphs[i].astype(np.float32), ((0, 0), (0, 1))) for i in idx]
    return np.concatenate(cols, axis=1)


def _sign(
    rng: np.random.Generator, glyphs: np.ndarray, w_px: int, h_px: int, bg: float, ink: float
) -> np.ndarray:
    """A sign board with a text: (h_px, w_px) float32."""
    img = np.full((max(h_px, 1), max(w_px, 1)), bg, np.float32)
    n = int(np.clip(w_px / max(h_px, 1) * 1.2, 2, 12))
    text = _text_patch(rng, glyphs, int(rng.integers(max(2, n // 2), n + 1)))
    th = max(1, int(h_px * 0.7))
    tw = max(1, min(w_px - 2, int(text.shape[1] / text.shape[0] * th)))
    small = cv2.resize(text, (tw, th), interpolation=cv2.INTER_NEAREST)
    r0 = (img.shape[0] - th) // 2
    c0 = max(0, (img.shape[1] - tw) // 2)
    reg = img[r0 : r0 + th, c0 : c0 + tw]
    reg[:] = np.where(small[: reg.shape[0], : reg.shape[1]] > 0.5, ink, reg)
    return img


def _poster(rng: np.random.Generator, glyphs: np.ndarray) -> np.ndarray:
    """A 2:3 poster with shapes and a title: (96, 64) float32."""
    img = np.full((96, 64), float(rng.uniform(0.2, 0.9)), np.float32)
    for _ in range(int(rng.integers(2, 5))):
        c = (int(rng.integers(5, 59)), int(rng.integers(20, 90)))
        tone = float(rng.uniform(0.0, 1.0))
        if rng.random() < 0.5:
            cv2.circle(img, c, int(rng.integers(5, 22)), tone, -1)
        else:
            d = rng.integers(6, 26, 2)
            cv2.rectangle(img, (c[0] - d[0], c[1] - d[1]), (c[0] + d[0], c[1] + d[1]), tone, -1)
    title = _sign(rng, glyphs, 56, 14, float(rng.uniform(0, 1)), float(rng.uniform(0, 1)))
    img[4:18, 4:60] = title
    return img


def _window(
    cv: _Canvas, rng: np.random.Generator, st: WindowStyle, x0: float, h0: float, w: float,
    h: float, wall: float,
) -> None:
    """Draw one window with frame, glass, mullions, sill, shutters and blinds."""
    fr = max(st.frame_m, 1.0 / cv.res)
    cv.fill(x0, h0, x0 + w, h0 + h, float(np.clip(wall + st.frame_delta, 0.02, 0.98)))
    b = cv.box(x0 + fr, h0 + fr, x0 + w - fr, h0 + h - fr)
    if b is not None:
        rows, cols = b
        gh, gw = rows.stop - rows.start, cols.stop - cols.start
        u = np.linspace(0.0, 1.0, gw, dtype=np.float32)[None, :]
        v = np.linspace(0.0, 1.0, gh, dtype=np.float32)[:, None]
        phase = float(rng.uniform(-0.6, 0.6))
        glass = st.glass_tone + st.reflect * np.clip(1.0 - np.abs(u + v - 1.0 - phase) * 3, 0, 1)
        glass = glass + float(rng.normal(0.0, 0.03))
        blind = float(rng.uniform(0.0, 0.8)) if rng.random() < 0.4 else 0.0
        if blind > 0:
            stripes = (np.arange(gh)[:, None] % 3 == 0) * 0.1 + 0.55
            glass = np.where(v < blind, stripes.astype(np.float32), glass)
        if rng.random() < 0.25:
            side = u < 0.3 if rng.random() < 0.5 else u > 0.7
            glass = np.where(side, np.float32(rng.uniform(0.45, 0.7)), glass)
        cv.img[b] = np.clip(glass, 0.0, 1.0)
    bar = max(fr * 0.6, 1.0 / cv.res)
    frame_tone = float(np.clip(wall + st.frame_delta, 0.02, 0.98))
    for k in range(1, st.mullions_v + 1):
        xm = x0 + w * k / (st.mullions_v + 1)
        cv.fill(xm - bar / 2, h0, xm + bar / 2, h0 + h, frame_tone)
    if st.mullions_h:
        hm = h0 + h * 0.68
        cv.fill(x0, hm - bar / 2, x0 + w, hm + bar / 2, frame_tone)
    if st.sill:
        cv.fill(x0 - 0.08, h0 - 0.1, x0 + w + 0.08, h0, float(np.clip(wall * 1.35, 0, 1)))
    if st.shutters:
        sw = w * 0.45
        tone = float(rng.uniform(0.15, 0.8))
        for xs in (x0 - sw - 0.03, x0 + w + 0.03):
            b = cv.box(xs, h0, xs + sw, h0 + h)
            if b is not None:
                slats = (np.arange(b[0].stop - b[0].start)[:, None] % 3 == 0) * -0.12 + tone
                cv.img[b] = slats.astype(np.float32)


def facade_texture(
    rng: np.random.Generator,
    motifs: Motifs,
    style: BuildingStyle,
    width_m: float,
    height_m: float,
    res: float,
    street_facing: bool,
) -> np.ndarray:
    """The albedo of one building face.

    Args:
        rng: randomness for this face's layout, texts and grime.
        motifs: the town's motif library.
        style: the building's style.
        width_m, height_m: face size (m).
        res: texel density (px/m).
        street_facing: draw the ground floor (shops, doors, signs) and posters; courtyard and
            side walls get windows only.

    Returns:
        (round(height_m * res), round(width_m * res)) float32 albedo in [0, 1].
    """
    h = max(2, int(round(height_m * res)))
    w = max(2, int(round(width_m * res)))
    img = _material(rng, style.material, h, w, res, style.tone)
    cv = _Canvas(img, res, height_m)
    wst = motifs.windows[style.window]
    n_bays = max(1, int((width_m - 0.6) // style.bay_w))
    bay = (width_m - 0.6) / n_bays if width_m > 1.2 else width_m
    x_left = (width_m - n_bays * bay) / 2
    top = height_m - (0.7 if style.cornice else 0.3)
    ground_top = style.ground_h if street_facing else style.floor_h
    # upper floors
    base = ground_top
    while base + style.floor_h <= top + 0.2:
        for k in range(n_bays):
            ww = bay * wst.width_frac
            wh = min(ww * wst.aspect, style.floor_h - 1.2)
            if wh < 0.4 or rng.random() < 0.04:
                continue
            xc = x_left + (k + 0.5) * bay
            _window(cv, rng, wst, xc - ww / 2, base + 0.9, ww, wh, style.tone)
        if style.string_course:
            cv.fill(0, base - 0.08, width_m, base + 0.08, float(np.clip(style.tone * 1.3, 0, 1)))
        base += style.floor_h
    if street_facing:
        _ground_floor(cv, rng, motifs, style, width_m, n_bays, bay, x_left)
    else:
        for k in range(n_bays):
            ww = bay * wst.width_frac
            xc = x_left + (k + 0.5) * bay
            _window(cv, rng, wst, xc - ww / 2, 1.0, ww, min(ww * wst.aspect, 1.6), style.tone)
    if style.pilasters:
        for k in range(0, n_bays + 1, 2):
            xp = x_left + k * bay
            cv.scale(xp - 0.2, ground_top, xp + 0.2, top, 1.18)
    if style.cornice:
        cv.fill(0, top, width_m, height_m, float(np.clip(style.tone * 1.25, 0, 1)))
        cv.fill(0, top, width_m, top + 0.12, float(style.tone * 0.5))
    if rng.random() < 0.5:
        xd = width_m - 0.3 if rng.random() < 0.5 else 0.2
        cv.fill(xd, 0, xd + 0.1, height_m, float(style.tone * 0.45))
    grime = fractal_noise(rng, h, w, (4.0 * res, 1.0 * res), (style.grime, style.grime * 0.5))
    streak = value_noise(rng, 4, w, max(0.3 * res, 1.0))[:1]
    fade = np.linspace(0.0, 1.0, h, dtype=np.float32)[:, None] ** 2
    img *= 1.0 + grime - 0.08 * fade - 0.05 * streak * (1.0 - fade)
    return np.clip(img, 0.0, 1.0)


def _ground_floor(
    cv: _Canvas, rng: np.random.Generator, motifs: Motifs, style: BuildingStyle, width_m: float,
    n_bays: int, bay: float, x_left: float,
) -> None:
    kind = GROUND_FLOORS[style.ground]
    gh = style.ground_h
    if kind == "shop":
        k = 0
        while k < n_bays:
            units = min(int(rng.integers(1, 4)), n_bays - k)
            x0 = x_left + k * bay + 0.15
            x1 = x_left + (k + units) * bay - 0.15
            cv.fill(x0 - 0.1, 0.0, x1 + 0.1, gh - 0.3, float(rng.uniform(0.15, 0.8)))
            sign_tone = float(rng.uniform(0.0, 1.0))
            ink = 1.0 - sign_tone if abs(sign_tone - 0.5) > 0.15 else 0.05
            sb = cv.box(x0, gh - 1.2, x1, gh - 0.45)
            if sb is not None:
                rows, cols = sb
                cv.img[sb] = _sign(
                    rng, motifs.glyphs, cols.stop - cols.start, rows.stop - rows.start,
                    sign_tone, ink,
                )
            door_w = 1.1
            door_x = x0 + float(rng.uniform(0.1, max(0.11, x1 - x0 - door_w - 0.1)))
            _shop_window(cv, rng, x0 + 0.05, 0.35, x1 - 0.05, gh - 1.35)
            cv.fill(door_x, 0.0, door_x + door_w, 2.3, float(rng.uniform(0.05, 0.35)))
            cv.fill(door_x + 0.85, 1.0, door_x + 0.95, 1.2, 0.85)
            if rng.random() < 0.4:
                stripes = ((np.arange(40)[None, :] // 5) % 2).astype(np.float32)
                tone = float(rng.uniform(0.2, 0.9))
                awn = np.repeat(stripes * 0.35 + tone * 0.6, 8, axis=0)
                cv.paste(x0, gh - 1.45, x1, gh - 1.2, awn)
            k += units
    elif kind == "residential":
        for k in range(n_bays):
            xc = x_left + (k + 0.5) * bay
            if k % 3 == 1:
                cv.fill(xc - 0.6, 0.0, xc + 0.6, 2.4, float(rng.uniform(0.05, 0.4)))
                cv.fill(xc - 0.7, 2.4, xc + 0.7, 2.55, float(np.clip(style.tone * 1.4, 0, 1)))
                cv.fill(xc + 0.35, 1.0, xc + 0.45, 1.15, 0.9)
            else:
                ww = bay * 0.45
                _window(cv, rng, motifs.windows[style.window], xc - ww / 2, 1.1, ww, 1.5,
                        style.tone)
    else:
        for k in range(n_bays):
            xc = x_left + (k + 0.5) * bay
            b = cv.box(xc - bay * 0.4, 0.0, xc + bay * 0.4, 2.5)
            if b is not None:
                n = b[0].stop - b[0].start
                slats = ((np.arange(n)[:, None] % 4) == 0) * -0.15 + float(rng.uniform(0.3, 0.8))
                cv.img[b] = slats.astype(np.float32)
    if rng.random() < 0.5:
        poster = motifs.posters[int(rng.integers(0, len(motifs.posters)))]
        xp = float(rng.uniform(0.2, max(0.21, width_m - 1.2)))
        cv.paste(xp, 0.7, xp + 0.8, 1.9, poster)
    cv.scale(0.0, 0.0, width_m, 0.35, 0.7)


def _shop_window(cv: _Canvas, rng: np.random.Generator, x0: float, h0: float, x1: float,
                 h1: float) -> None:
    """A display window: dark glass with reflections and a few shapes behind it."""
    b = cv.box(x0, h0, x1, h1)
    if b is None:
        return
    rows, cols = b
    gh, gw = rows.stop - rows.start, cols.stop - cols.start
    u = np.linspace(0.0, 1.0, gw, dtype=np.float32)[None, :]
    v = np.linspace(0.0, 1.0, gh, dtype=np.float32)[:, None]
    glass = 0.12 + 0.15 * np.clip(1.0 - np.abs(u * 0.5 + v - 0.8) * 4, 0, 1)
    glass = np.broadcast_to(glass, (gh, gw)).copy()
    for _ in range(int(rng.integers(1, 5))):
        c = (int(rng.integers(0, gw)), int(rng.integers(gh // 3, gh)))
        cv2.circle(glass, c, max(1, int(rng.integers(1, max(2, gh // 4)))),
                   float(rng.uniform(0.2, 0.6)), -1)
    cv.img[b] = glass


# ---------------------------------------------------------------------------------------------
# street furniture and vehicles


def pole_texture(
    rng: np.random.Generator, width_m: float, height_m: float, res: float
) -> np.ndarray:
    """A lamp post seen from the side: (h, w) float32."""
    h = max(2, int(round(height_m * res)))
    w = max(2, int(round(width_m * res)))
    u = np.linspace(-1.0, 1.0, w, dtype=np.float32)[None, :]
    img = np.broadcast_to(0.28 + 0.12 * (1.0 - u**2), (h, w)).copy()
    cv = _Canvas(img, res, height_m)
    cv.fill(0, height_m - 0.6, width_m, height_m, 0.85)
    cv.fill(0, height_m - 0.7, width_m, height_m - 0.6, 0.1)
    for hb in (0.4, 2.6):
        cv.fill(0, hb, width_m, hb + 0.15, float(rng.uniform(0.5, 0.9)))
    return img


def column_texture(
    rng: np.random.Generator, motifs: Motifs, width_m: float, height_m: float, res: float
) -> np.ndarray:
    """One side of an advertising column with two posters from the shared pool."""
    h = max(2, int(round(height_m * res)))
    w = max(2, int(round(width_m * res)))
    img = np.full((h, w), 0.35, np.float32)
    cv = _Canvas(img, res, height_m)
    for k in range(2):
        poster = motifs.posters[int(rng.integers(0, len(motifs.posters)))]
        x0 = 0.05 + k * width_m / 2
        cv.paste(x0, 0.9, x0 + width_m / 2 - 0.1, height_m - 0.5, poster)
    cv.fill(0, height_m - 0.35, width_m, height_m, 0.2)
    cv.fill(0, 0, width_m, 0.3, 0.15)
    return img


def vehicle_texture(
    rng: np.random.Generator, motifs: Motifs, width_m: float, height_m: float, res: float,
    side: bool, body: float,
) -> np.ndarray:
    """One face of a moving box (van or bus): side with windows and wheels, or front/back."""
    h = max(2, int(round(height_m * res)))
    w = max(2, int(round(width_m * res)))
    img = np.full((h, w), body, np.float32)
    img *= 1.0 + fractal_noise(rng, h, w, (res, 0.3 * res), (0.03, 0.02))
    cv = _Canvas(img, res, height_m)
    dark = 0.08
    if side:
        n = max(1, int(width_m / 1.6))
        for k in range(n):
            x0 = 0.3 + k * (width_m - 0.6) / n
            cv.fill(x0, height_m - 1.2, x0 + (width_m - 0.6) / n - 0.15, height_m - 0.3, dark)
        for xw in (0.9, width_m - 0.9):
            r = int(0.42 * res)
            cv2.circle(img, (int(xw * res), h - 1), max(r, 1), 0.05, -1)
            cv2.circle(img, (int(xw * res), h - 1), max(r // 2, 1), 0.5, -1)
        sb = cv.box(width_m * 0.25, 0.9, width_m * 0.75, 1.4)
        if sb is not None:
            cv.img[sb] = _sign(rng, motifs.glyphs, sb[1].stop - sb[1].start,
                               sb[0].stop - sb[0].start, body, 1.0 - body)
    else:
        cv.fill(0.15, height_m - 1.3, width_m - 0.15, height_m - 0.25, dark)
        for xl in (0.2, width_m - 0.6):
            cv.fill(xl, 0.6, xl + 0.4, 0.85, 0.95)
        cv.fill(width_m / 2 - 0.26, 0.35, width_m / 2 + 0.26, 0.47, 0.9)
        cv.fill(0, 0, width_m, 0.3, 0.1)
    return np.clip(img, 0.0, 1.0)


# ---------------------------------------------------------------------------------------------
# ground


def ground_detail(rng: np.random.Generator, size_px: int) -> np.ndarray:
    """Tileable asphalt grain (zero-mean modulation, std ~1): (size_px, size_px) float32."""
    fine = periodic_noise(rng, size_px, 0.6)
    coarse = periodic_noise(rng, size_px, 1.4)
    speck = (rng.random((size_px, size_px)) < 0.01).astype(np.float32)
    # a 3x3 blur on the torus, so the tile stays seamless
    speck = sum(
        (np.roll(speck, (dy, dx), (0, 1)) for dy in (-1, 0, 1) for dx in (-1, 0, 1)),
        np.zeros_like(speck),
    )
    speck = speck * (6.0 / 9.0)
    out = 0.7 * fine + 0.5 * coarse + speck - speck.mean()
    return ((out - out.mean()) / out.std()).astype(np.float32)


# ---------------------------------------------------------------------------------------------
# atlas


@dataclass(frozen=True)
class Atlas:
    """All facade textures and their mip levels packed into one uint8 image.

    Attributes:
        image: (Ha, Wa) uint8 atlas (albedo * 255).
        x0, y0: (T, L) float64 atlas coordinates of the top-left corner of texel (0, 0) of
            texture t at mip level l (px, corner convention).
        w, h: (T, L) int64 size of that level (px).
    """

    image: np.ndarray
    x0: np.ndarray
    y0: np.ndarray
    w: np.ndarray
    h: np.ndarray


def mip_levels(image: np.ndarray, n: int) -> list[np.ndarray]:
    """The image and n - 1 successive halvings (area averaging; sides floored, at least 1 px)."""
    levels = [image]
    while len(levels) < n:
        prev = levels[-1]
        size = (max(1, prev.shape[1] // 2), max(1, prev.shape[0] // 2))
        levels.append(cv2.resize(prev, size, interpolation=cv2.INTER_AREA))
    return levels


def pack_atlas(textures: list[np.ndarray], width: int = ATLAS_WIDTH) -> Atlas:
    """Pack float textures (values in [0, 1]) and their mip levels into one atlas.

    Shelf packing, tallest first (ties by index, so the layout is deterministic); every level
    is padded by replicated edge texels so that bilinear lookups never bleed across textures.

    Raises:
        ValueError: the atlas would exceed the 16-bit coordinate range of cv2.remap.
    """
    n = len(textures)
    levels = [mip_levels(tex, ATLAS_LEVELS) for tex in textures]
    items = [(t, l) for t in range(n) for l in range(ATLAS_LEVELS)]
    items.sort(key=lambda it: (-levels[it[0]][it[1]].shape[0], it[0], it[1]))
    x0 = np.zeros((n, ATLAS_LEVELS))
    y0 = np.zeros((n, ATLAS_LEVELS))
    ww = np.zeros((n, ATLAS_LEVELS), np.int64)
    hh = np.zeros((n, ATLAS_LEVELS), np.int64)
    cx = cy = shelf_h = 0
    for t, l in items:
        th, tw = levels[t][l].shape
        pw, ph = tw + 2 * _PAD, th + 2 * _PAD
        if pw > width:
            raise ValueError(f"texture {t} is {tw} px wide, wider than the atlas ({width} px)")
        if cx + pw > width:
            cx, cy, shelf_h = 0, cy + shelf_h, 0
        x0[t, l], y0[t, l] = cx + _PAD, cy + _PAD
        ww[t, l], hh[t, l] = tw, th
        cx += pw
        shelf_h = max(shelf_h, ph)
    total_h = cy + shelf_h
    if total_h > ATLAS_MAX_SIDE:
        raise ValueError(
            f"texture atlas would be {total_h} px tall (limit {ATLAS_MAX_SIDE}): lower "
            "texture_px_per_m or the town size"
        )
    image = np.zeros((max(total_h, 1), width), np.uint8)
    for t in range(n):
        for l in range(ATLAS_LEVELS):
            tex = np.clip(levels[t][l] * 255.0 + 0.5, 0, 255).astype(np.uint8)
            padded = cv2.copyMakeBorder(tex, _PAD, _PAD, _PAD, _PAD, cv2.BORDER_REPLICATE)
            xa, ya = int(x0[t, l]) - _PAD, int(y0[t, l]) - _PAD
            image[ya : ya + padded.shape[0], xa : xa + padded.shape[1]] = padded
    return Atlas(image, x0, y0, ww, hh)
