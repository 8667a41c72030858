"""Exact ray casting of the synthetic town into a rectified stereo pair and a depth image.

The camera is level (no pitch, no roll: its y axis points straight down), which makes the
casting exact and cheap. Every scene surface is either the ground plane z = 0 or a vertical
rectangle standing on it, so for one image column (a vertical plane of rays):

- each rectangle the column's plane cuts is hit along one vertical line, at one depth t (the
  camera z of the hit) for every row; a pixel row with normalised coordinate y_n = (v - cy) / fy
  sees that rectangle iff the ray's height there, cam_h - y_n t, lies in [0, height], i.e.
  y_n >= lo = (cam_h - height) / t;
- so the rectangles visible in the column are the "records" of the hits sorted by t: the
  nearest hit, then the nearest hit with a smaller lo (it peeks over the first), and so on.
  A pixel sees the record k with lo_k <= y_n < lo_(k-1) — unless the ground (depth
  cam_h / y_n, for y_n > 0) is nearer, or no record covers it (sky, depth 0).

That is computed as a (columns x rectangles) intersection table per camera, after dropping the
rectangles that face away (closed boxes only) or lie outside the horizontal field of view.
Textures are then looked up with `cv2.remap` (bilinear) in a mip-mapped atlas, the ground in a
town-wide image times a tileable grain. Photometry (sun shading per facade orientation, haze,
exposure, gamma, optical blur, sensor noise) is applied last and never moves geometry.

Cohesion (over 500 lines, one algorithm): the column-wise ray casting above and the photometry
applied to its result.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from fabslam.core.camera import PinholeCamera, StereoCamera
from fabslam.core.errors import ConfigError
from sequences.synthetic.textures import ATLAS_LEVELS
from sequences.synthetic.town import (
    DETAIL_RES,
    GROUND_RES,
    KIND_POLE,
    Mover,
    PlaneSet,
    Town,
    mover_planes,
)

NEAR_M = 0.05
# Level-camera tolerance on |cam y axis - town -z|: the casting assumes a level camera; a tilt
# of 1e-6 rad moves a hit 50 m away by 0.05 mm, and poses read back from 9-digit text pass.
LEVEL_TOL = 1e-6
DETAIL_AMPLITUDE = 0.14
SKY_ID, GROUND_ID = -2, -1


@dataclass(frozen=True)
class Conditions:
    """Photometric conditions and dynamic content of one session.

    Attributes:
        session: which session's facade textures to use.
        movers: the moving boxes of the session.
        exposure: gain applied to the albedo before gamma.
        gamma: display gamma (out = in ** (1 / gamma)).
        noise_sigma: sensor noise (grey levels, 1 sigma), independent per camera and pixel.
        right_gain: gain of cam1 relative to cam0.
        sun_azimuth: direction the sunlight comes from (rad, counter-clockwise from +x).
        ambient: brightness of a facade facing away from the sun (sunlit ones reach 1).
        sky: sky brightness at the horizon (albedo units).
        haze_m: distance at which haze halves the contrast (m).
        blur_sigma: optical blur (px, Gaussian sigma); 0 disables it.
    """

    session: int = 0
    movers: tuple[Mover, ...] = ()
    exposure: float = 1.0
    gamma: float = 1.0
    noise_sigma: float = 1.5
    right_gain: float = 1.0
    sun_azimuth: float = 0.7
    ambient: float = 0.6
    sky: float = 0.9
    haze_m: float = 700.0
    blur_sigma: float = 0.5

    def __post_init__(self) -> None:
        for name in ("exposure", "gamma", "right_gain", "haze_m"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ConfigError(f"Conditions: {name} must be positive, found {v}")
        for name in ("noise_sigma", "blur_sigma", "ambient", "sky"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ConfigError(f"Conditions: {name} must be >= 0, found {v}")


@dataclass(frozen=True)
class ViewGeometry:
    """What each pixel of one camera sees.

    Attributes:
        depth: (H, W) float32 camera z of the hit (m); 0 for sky.
        plane: (H, W) int64 index of the plane hit in the plane set rendered, -1 ground,
            -2 sky.
        s: (H, W) float32 texture coordinate along the plane (m from p0), NaN off planes.
        h: (H, W) float32 height of the hit above the ground (m), NaN for sky.
    """

    depth: np.ndarray
    plane: np.ndarray
    s: np.ndarray
    h: np.ndarray


@dataclass(frozen=True)
class _Columns:
    """Per-column records for a strip of image columns: arrays (K + 1, C), last row empty."""

    plane: np.ndarray
    t: np.ndarray
    sp: np.ndarray
    lo: np.ndarray
    n_rec: np.ndarray


def _check_level(T_town_cam: np.ndarray) -> None:
    T = np.asarray(T_town_cam, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ConfigError(f"render: expected a finite 4x4 pose, found shape {T.shape}")
    if np.abs(T[:3, 1] - (0.0, 0.0, -1.0)).max() > LEVEL_TOL:
        raise ConfigError(
            "render: the camera must be level (its y axis pointing down the town's -z); "
            f"found y axis {T[:3, 1].tolist()}"
        )
    if T[2, 3] <= NEAR_M:
        raise ConfigError(f"render: the camera must be above the ground, found z = {T[2, 3]}")


def _cast(
    planes: PlaneSet, origin: np.ndarray, f: np.ndarray, r: np.ndarray, xn: np.ndarray,
    cam_h: float,
) -> _Columns:
    """Visible records of every column of one camera.

    Args:
        planes: the scene's planes.
        origin: (2,) camera centre in the town's ground plane (m).
        f, r: (2,) unit forward and right directions of the camera in the ground plane.
        xn: (C,) normalised x coordinate (u - cx) / fx of each column.
        cam_h: camera height above the ground (m).
    """
    C = len(xn)
    q0 = planes.p0 - origin
    q1 = planes.p1 - origin
    seg = planes.p1 - planes.p0
    length = np.linalg.norm(seg, axis=1)
    e = seg / np.maximum(length, 1e-12)[:, None]
    normal = np.stack([e[:, 1], -e[:, 0]], axis=1)
    facing = (normal * q0).sum(1) < 0.0
    z0, z1 = q0 @ f, q1 @ f
    x0, x1 = q0 @ r, q1 @ r
    tmax = float(np.abs(xn).max()) * 1.001 + 1e-6
    outside = ((x0 > tmax * z0) & (x1 > tmax * z1)) | ((x0 < -tmax * z0) & (x1 < -tmax * z1))
    behind = (z0 <= NEAR_M) & (z1 <= NEAR_M)
    keep = np.flatnonzero((facing | planes.double_sided) & ~outside & ~behind & (length > 0))
    empty = np.full((1, C), -1, np.int64)
    if len(keep) == 0:
        inf = np.full((1, C), np.inf, np.float32)
        return _Columns(empty, inf, np.zeros((1, C), np.float32), -inf, np.zeros(C, np.int64))
    e, q = e[keep], q0[keep]
    a = (e[:, 0] * f[1] - e[:, 1] * f[0]).astype(np.float32)
    b = (e[:, 0] * r[1] - e[:, 1] * r[0]).astype(np.float32)
    g = e[:, 0] * q[:, 1] - e[:, 1] * q[:, 0]
    A = (f[0] * q[:, 1] - f[1] * q[:, 0]).astype(np.float32)
    B = (r[0] * q[:, 1] - r[1] * q[:, 0]).astype(np.float32)
    with np.errstate(divide="ignore"):
        c_lo = np.where(g != 0, (cam_h - planes.height[keep]) / g, 0.0).astype(np.float32)
    L = length[keep].astype(np.float32)
    g = g.astype(np.float32)
    xc = xn.astype(np.float32)[:, None]
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        det = a + xc * b
        inv = 1.0 / det
        t = g * inv
        sp = (A + xc * B) * inv
        valid = (t > NEAR_M) & (sp >= 0.0) & (sp <= L)
    lo = c_lo * det
    tt = np.where(valid, t, np.float32(np.inf))
    cols = np.arange(C)
    cur = np.full(C, np.inf, np.float32)
    recs = []
    active = cols
    sub_tt, sub_lo = tt, lo
    while len(active):
        cand = np.where(sub_lo < cur[active][:, None], sub_tt, np.float32(np.inf))
        j = cand.argmin(axis=1)
        rows = np.arange(len(active))
        tj = cand[rows, j]
        has = np.isfinite(tj)
        if not has.any():
            break
        act, jj = active[has], j[has]
        recs.append((act, jj, tj[has]))
        cur[act] = sub_lo[rows[has], jj]
        active = act
        sub_tt, sub_lo = sub_tt[has], sub_lo[has]
    K = len(recs)
    plane = np.full((K + 1, C), -1, np.int64)
    tk = np.full((K + 1, C), np.inf, np.float32)
    spk = np.zeros((K + 1, C), np.float32)
    lok = np.full((K + 1, C), -np.inf, np.float32)
    n_rec = np.zeros(C, np.int64)
    for k, (act, jj, tj) in enumerate(recs):
        plane[k, act] = keep[jj]
        tk[k, act] = tj
        spk[k, act] = sp[act, jj]
        lok[k, act] = lo[act, jj]
        n_rec[act] = k + 1
    return _Columns(plane, tk, spk, lok, n_rec)


def _stack(parts: list[_Columns]) -> _Columns:
    K = max(p.plane.shape[0] for p in parts)

    def pad(a: np.ndarray, fill: float) -> np.ndarray:
        if a.shape[0] == K:
            return a
        return np.concatenate([a, np.full((K - a.shape[0], a.shape[1]), fill, a.dtype)])

    return _Columns(
        np.concatenate([pad(p.plane, -1) for p in parts], axis=1),
        np.concatenate([pad(p.t, np.inf) for p in parts], axis=1),
        np.concatenate([pad(p.sp, 0.0) for p in parts], axis=1),
        np.concatenate([pad(p.lo, -np.inf) for p in parts], axis=1),
        np.concatenate([p.n_rec for p in parts]),
    )


def _flat_index(cols: _Columns, H: int, cy: float, fy: float) -> np.ndarray:
    """(H, C) int32 flat index k * C + c of the record k each pixel of column c sees.

    k equals the column's record count (an empty record: t = inf) where no record covers the
    pixel. A pixel in row v sees record k = #{records j: v < v_j}, v_j = ceil(cy + fy lo_j),
    counted by a cumulative sum over rows.
    """
    C = cols.plane.shape[1]
    D = np.zeros((H + 1, C), np.int32)
    for k in range(cols.plane.shape[0] - 1):
        ok = np.flatnonzero(k < cols.n_rec)
        if len(ok) == 0:
            break
        # pixel row v is above record k's top iff v < cy + fy * lo_k
        vk = np.clip(np.ceil(cy + fy * cols.lo[k, ok].astype(np.float64)), 0, H).astype(np.int64)
        D[vk, ok] += C
    # the running sum row by row: numpy's cumsum along axis 0 walks each column with a
    # row stride, five times slower here (1.8 vs 0.34 ms for 288 x 1920); same integers
    flat = np.empty((H, C), np.int32)
    np.subtract((cols.n_rec * C + np.arange(C)).astype(np.int32), D[0], out=flat[0])
    for v in range(1, H):
        np.subtract(flat[v - 1], D[v], out=flat[v])
    return flat


def _camera_columns(
    T_town_cam: np.ndarray, cam: PinholeCamera
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
    """A level camera's centre on the ground plane (2,), forward and right unit vectors (2,),
    per-column xn = (u - cx) / fx (W,), and height (m).

    Raises:
        ConfigError: the pose is not level or not above the ground.
    """
    T = np.asarray(T_town_cam, dtype=np.float64)
    _check_level(T)
    f = T[:2, 2] / np.linalg.norm(T[:2, 2])
    r = T[:2, 0] / np.linalg.norm(T[:2, 0])
    xn = (np.arange(cam.width) - cam.cx) / cam.fx
    return T[:2, 3].copy(), f, r, xn, float(T[2, 3])


def _plane_shading(planes: PlaneSet, cond: Conditions) -> np.ndarray:
    seg = planes.p1 - planes.p0
    e = seg / np.maximum(np.linalg.norm(seg, axis=1), 1e-12)[:, None]
    normal = np.stack([e[:, 1], -e[:, 0]], axis=1)
    sun = np.array([np.cos(cond.sun_azimuth), np.sin(cond.sun_azimuth)])
    lit = normal @ sun
    lit = np.where(planes.double_sided, np.abs(lit) * 0.6, np.maximum(lit, 0.0))
    shade = cond.ambient + (1.0 - cond.ambient) * lit
    return np.where(planes.kind == KIND_POLE, 0.85, shade).astype(np.float32)


def scene_planes(town: Town, conditions: Conditions, t: float) -> PlaneSet:
    """The planes rendered at time t (s): the session's static planes plus its movers."""
    static = town.session_planes(conditions.session)
    if not conditions.movers:
        return static
    return PlaneSet.concat([static, mover_planes(conditions.movers, t)])


def _cast_both(
    planes: PlaneSet, T_town_cam0: np.ndarray, stereo: StereoCamera, right: bool = True
) -> tuple[_Columns, np.ndarray, np.ndarray, float]:
    """Records of cam0's columns then (if `right`) cam1's, with each column's origin and ray
    direction."""
    o0, f, r, xn, cam_h = _camera_columns(T_town_cam0, stereo.left)
    origins = [o0, o0 + stereo.baseline_m * r] if right else [o0]
    parts = [_cast(planes, o, f, r, xn, cam_h) for o in origins]
    cols = _stack(parts)
    W = len(xn)
    origin_c = np.concatenate([np.repeat(o[None], W, 0) for o in origins])
    wdir = f[None, :] + xn[:, None] * r[None, :]
    return cols, origin_c, np.concatenate([wdir] * len(origins)), cam_h


def cast_geometry(
    town: Town, T_town_cam: np.ndarray, camera: PinholeCamera, conditions: Conditions | None = None,
    t: float = 0.0,
) -> ViewGeometry:
    """The exact hit of every pixel ray of one level camera (no texturing).

    Args:
        town: the town.
        T_town_cam: (4, 4) pose of the camera in the town frame (level: y axis = town -z).
        camera: its intrinsics.
        conditions: session (facade variant) and movers; session 0 without movers if None.
        t: time (s) for the movers.

    Raises:
        ConfigError: the pose is not level or not above the ground.
    """
    cond = conditions or Conditions()
    planes = scene_planes(town, cond, t)
    origin, f, r, xn, cam_h = _camera_columns(T_town_cam, camera)
    yn = ((np.arange(camera.height) - camera.cy) / camera.fy).astype(np.float32)
    cols = _cast(planes, origin, f, r, xn, cam_h)
    flat = _flat_index(cols, camera.height, camera.cy, camera.fy)
    tp = np.take(cols.t, flat)
    zg = _ground_depth(yn, cam_h)
    facade = tp < zg[:, None]
    ground = ~facade & (yn[:, None] > 0)
    depth = np.where(facade, tp, np.where(ground, zg[:, None], 0.0)).astype(np.float32)
    plane = np.where(facade, np.take(cols.plane, flat), np.where(ground, GROUND_ID, SKY_ID))
    s = np.where(facade, np.take(cols.sp, flat), np.nan).astype(np.float32)
    h = np.where(facade | ground, cam_h - yn[:, None] * depth, np.nan).astype(np.float32)
    h = np.where(ground, 0.0, h).astype(np.float32)
    return ViewGeometry(depth, plane, s, h)


def render_stereo(
    town: Town,
    T_town_cam0: np.ndarray,
    camera: StereoCamera,
    conditions: Conditions,
    t: float = 0.0,
    rng: np.random.Generator | None = None,
    right: bool = True,
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """Render the rectified stereo pair and cam0's depth at one pose.

    Args:
        town: the town.
        T_town_cam0: (4, 4) pose of cam0 in the town frame; must be level (y axis = town -z).
            cam1 sits at +baseline along cam0's x axis with the same orientation.
        camera: the rectified stereo camera (both cameras share `camera.left`'s intrinsics).
        conditions: session textures, movers and photometry.
        t: time (s) for the movers.
        rng: source of sensor noise; None renders noise-free images.
        right: also render cam1. Without it cam1 is neither cast nor textured (half the
            work, for callers that need cam0 only, e.g. vocabulary training); cam0's image is
            the same either way, because cam0's noise is drawn from `rng` first.

    Returns:
        left, right: (H, W) uint8 images of cam0 and cam1 (right is None if not `right`).
        depth: (H, W) float32 camera z of what each cam0 pixel sees (m); 0 for sky.

    Raises:
        ConfigError: the pose is not level or not above the ground.
    """
    cam = camera.left
    H, W = cam.height, cam.width
    planes = scene_planes(town, conditions, t)
    cols, origin_c, wdir, cam_h = _cast_both(planes, T_town_cam0, camera, right)
    yn = ((np.arange(H) - cam.cy) / cam.fy).astype(np.float32)

    # per column-layer texture parameters
    valid = cols.plane >= 0
    pid = np.where(valid, cols.plane, 0)
    tex = planes.texture[pid]
    seg = planes.p1[pid] - planes.p0[pid]
    length = np.maximum(np.linalg.norm(seg, axis=-1), 1e-12)
    normal = np.stack([seg[..., 1], -seg[..., 0]], axis=-1) / length[..., None]
    wnorm = np.linalg.norm(wdir, axis=1)
    cos_inc = np.abs((normal * wdir[None]).sum(-1)) / wnorm[None]
    tw, th = town.tex_size_m[tex, 0], town.tex_size_m[tex, 1]
    res_x0 = town.atlas.w[tex, 0] / tw
    res_y0 = town.atlas.h[tex, 0] / th
    tcol = np.where(valid, cols.t, 1.0).astype(np.float64)
    tpp_h = tcol * wnorm[None] / (cam.fx * np.maximum(cos_inc, 0.25)) * res_x0
    tpp_v = tcol / cam.fy * res_y0
    level = np.clip(np.floor(np.log2(np.maximum(np.sqrt(tpp_h * tpp_v), 1.0))), 0,
                    ATLAS_LEVELS - 1).astype(np.int64)
    ax0 = town.atlas.x0[tex, level]
    ay0 = town.atlas.y0[tex, level]
    rx = town.atlas.w[tex, level] / tw
    ry = town.atlas.h[tex, level] / th
    U = (ax0 - 0.5 + (planes.tex_s0[pid] + cols.sp) * rx).astype(np.float32)
    A0 = (ay0 - 0.5 + (th - cam_h) * ry).astype(np.float32)
    Bm = (tcol * ry).astype(np.float32)
    shade = (_plane_shading(planes, conditions)[pid] * np.float32(1.0 / 255.0)).astype(np.float32)

    # empty records show the sky: the sky texture is addressed like a facade, linearly in y_n
    sky = town.sky_texture
    U = np.where(valid, U, np.float32(town.atlas.x0[sky, 0] + 3.5))
    sky_rows = town.atlas.h[sky, 0]
    A0 = np.where(valid, A0, np.float32(town.atlas.y0[sky, 0] + (sky_rows - 1)))
    Bm = np.where(valid, Bm, np.float32(sky_rows - 1))
    shade = np.where(valid, shade, np.float32(conditions.sky / 255.0))

    flat = _flat_index(cols, H, cam.cy, cam.fy)
    tp = np.take(cols.t, flat)
    zg = _ground_depth(yn, cam_h)
    facade = tp < zg[:, None]
    map_x = np.take(U, flat)
    # in place, in the same float32 operations as A0 + yn Bm (the images stay identical)
    map_y = np.take(Bm, flat)
    map_y *= yn[:, None]
    map_y += np.take(A0, flat)
    albedo = cv2.remap(town.atlas.image, map_x, map_y, cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_REPLICATE) * np.take(shade, flat)
    depth = np.where(facade, tp, np.float32(0.0))
    v0 = int(np.floor(cam.cy)) + 1
    if v0 < H:
        ground_alb = _ground(town, origin_c, wdir, zg[v0:], cam_h, cam.fx, cam.fy)
        gsl = slice(v0, H)
        gmask = ~facade[gsl]
        albedo[gsl] = np.where(gmask, ground_alb, albedo[gsl])
        depth[gsl] = np.where(gmask, zg[gsl, None], depth[gsl])
    # haze: blend towards the horizon sky with weight depth / (depth + haze_m); sky has depth 0
    hm = np.float32(conditions.haze_m)
    haze_tone = np.float32(conditions.sky * 0.85)
    # haze_tone + (albedo - haze_tone) * (hm / (depth + hm)), in place
    img = depth + hm
    np.divide(hm, img, out=img)
    np.subtract(albedo, haze_tone, out=albedo)
    img *= albedo
    img += haze_tone
    lut = np.clip(255.0 * np.linspace(0.0, 1.0, 256) ** (1.0 / conditions.gamma) + 0.5, 0,
                  255).astype(np.uint8)
    out: list[np.ndarray | None] = [None, None]
    gains = (conditions.exposure, conditions.exposure * conditions.right_gain)
    for k, gain in enumerate(gains[: 2 if right else 1]):
        half: np.ndarray = img[:, k * W : (k + 1) * W]
        if conditions.blur_sigma > 0:
            half = cv2.GaussianBlur(half, (0, 0), conditions.blur_sigma)
        grey = cv2.LUT(cv2.convertScaleAbs(half, alpha=255.0 * gain), lut)
        if rng is not None and conditions.noise_sigma > 0:
            # triangular noise (sum of two uniforms) with the requested sigma: a close stand-in
            # for Gaussian read noise at a fifth of the cost
            hw = (int(grey.shape[0]), int(grey.shape[1]))
            u = rng.random(hw, dtype=np.float32) + rng.random(hw, np.float32)
            noise = (u - np.float32(1.0)) * np.float32(conditions.noise_sigma * 6**0.5)
            grey = cv2.add(grey, noise, dtype=cv2.CV_8U)
        out[k] = grey
    assert out[0] is not None  # the left image is always rendered
    return out[0], out[1], np.ascontiguousarray(depth[:, :W])


def _ground_depth(yn: np.ndarray, cam_h: float) -> np.ndarray:
    """(H,) float32 depth of the ground seen in each row; inf at and above the horizon."""
    with np.errstate(divide="ignore"):
        return np.where(yn > 0, cam_h / yn.astype(np.float64), np.inf).astype(np.float32)


def _ground(
    town: Town, origin_c: np.ndarray, wdir: np.ndarray, zg: np.ndarray, cam_h: float, fx: float,
    fy: float,
) -> np.ndarray:
    """Ground albedo of the rows below the horizon (x all columns), given their ground depth
    zg (`_ground_depth`).

    The ground point of pixel (row, column) is origin_c + zg(row) * wdir(column), so each
    texture coordinate is an outer product plus a per-column offset.
    """
    n_rows, C = len(zg), len(origin_c)
    out = np.empty((n_rows, C), np.float32)
    lateral = zg / fx
    forward = zg.astype(np.float64) ** 2 / (fy * cam_h)
    fp = np.sqrt(lateral * forward)
    g_lv = np.clip(np.floor(np.log2(np.maximum(fp * GROUND_RES, 1.0))), 0,
                   len(town.ground) - 1).astype(np.int64)
    d_lv = np.minimum(np.floor(np.log2(np.maximum(fp * DETAIL_RES, 1.0))).astype(np.int64),
                      len(town.detail))
    key = g_lv * 100 + d_lv
    starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    ends = np.r_[starts[1:], n_rows]
    n_detail = town.detail[0].shape[0]
    for a, b in zip(starts, ends, strict=True):
        z = zg[a:b, None]
        gimg = town.ground[int(g_lv[a])]
        scale = gimg.shape[1] / town.ground[0].shape[1] * GROUND_RES
        off = (origin_c - town.ground_origin) * scale - 0.5
        gx = z * (wdir[:, 0] * scale).astype(np.float32) + off[:, 0].astype(np.float32)
        gy = z * (wdir[:, 1] * scale).astype(np.float32) + off[:, 1].astype(np.float32)
        alb = cv2.remap(gimg, gx, gy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        dl = int(d_lv[a])
        if dl < len(town.detail):
            dimg = town.detail[dl]
            n = dimg.shape[0]
            dscale = n / n_detail * DETAIL_RES
            # offsets reduced modulo the tile keep the coordinates small (cv2.remap works in
            # 16-bit fixed point); BORDER_WRAP tiles the rest
            doff = np.mod(origin_c * dscale, n) - 0.5
            dx = z * (wdir[:, 0] * dscale).astype(np.float32) + doff[:, 0].astype(np.float32)
            dy = z * (wdir[:, 1] * dscale).astype(np.float32) + doff[:, 1].astype(np.float32)
            det = cv2.remap(dimg, dx, dy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
            amp = DETAIL_AMPLITUDE * (0.5 if dl == len(town.detail) - 1 else 1.0)
            out[a:b] = alb * (det * np.float32(amp / 255.0) + np.float32(1.0 / 255.0))
        else:
            out[a:b] = alb * np.float32(1.0 / 255.0)
    return out
