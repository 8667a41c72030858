"""The synthetic town's renderer is exact: ray casting against a brute-force reference, and
rendered texture points against the pinhole projection (left image) and f*b/z (right image)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from fabslam.core.camera import PinholeCamera, StereoCamera
from fabslam.core.errors import ConfigError
from fabslam.core.geometry import transform_points
from sequences.synthetic.generate import (
    Conditions,
    TownConfig,
    build_town,
    camera_of,
    cast_geometry,
    plan_sessions,
    render_stereo,
)
from sequences.synthetic.render import GROUND_ID, SKY_ID, scene_planes
from sequences.synthetic.route import level_poses
from sequences.synthetic.textures import pack_atlas
from sequences.synthetic.town import KIND_MOVER, SKY_ROWS, PlaneSet

CONFIG = TownConfig(blocks=3, texture_px_per_m=4.0, n_frames=120, width=160, height=48,
                    changed_facades=2, movers_per_session=4)


@pytest.fixture(scope="module")
def town():
    return build_town(CONFIG)


@pytest.fixture(scope="module")
def plans(town):
    return plan_sessions(town)


def _brute_force(planes: PlaneSet, T: np.ndarray, cam: PinholeCamera, u: int, v: int):
    """Nearest hit of one pixel ray by solving against every plane and the ground (float64)."""
    o = T[:3, 3]
    d = T[:3, :3] @ np.array([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, 1.0])
    best, best_id = (-o[2] / d[2], GROUND_ID) if d[2] < 0 else (np.inf, SKY_ID)
    for k in range(len(planes)):
        p0, p1 = planes.p0[k], planes.p1[k]
        length = np.linalg.norm(p1 - p0)
        e = (p1 - p0) / length
        M = np.array([[d[0], -e[0]], [d[1], -e[1]]])
        if abs(np.linalg.det(M)) < 1e-12:
            continue
        t, s = np.linalg.solve(M, p0 - o[:2])
        z = o[2] + t * d[2]
        front = np.array([e[1], -e[0]]) @ (o[:2] - p0) > 0
        if t > 0.05 and 0 <= s <= length and 0 <= z <= planes.height[k] and (
                front or planes.double_sided[k]) and t < best:
            best, best_id = t, k
    return (best if np.isfinite(best) else 0.0), best_id


def test_cast_matches_brute_force_ray_plane_intersection(town, plans) -> None:
    rng = np.random.default_rng(0)
    cam = PinholeCamera(100.0, 100.0, 79.5, 23.5, 160, 48)
    checked = 0
    for plan in plans:
        for k in rng.choice(len(plan.t), 3, replace=False):
            T, t = plan.T_town_cam0[k], float(plan.t[k])
            geo = cast_geometry(town, T, cam, plan.conditions, t=t)
            planes = scene_planes(town, plan.conditions, t)
            for _ in range(60):
                u, v = int(rng.integers(0, cam.width)), int(rng.integers(0, cam.height))
                z, pid = _brute_force(planes, T, cam, u, v)
                assert geo.depth[v, u] == pytest.approx(z, rel=1e-5, abs=1e-5)
                if geo.plane[v, u] != pid:
                    # the same depth on two planes: a ray through a shared edge
                    assert pid >= 0 and geo.plane[v, u] >= 0
                checked += 1
    assert checked == 2 * 3 * 60


def test_hits_lie_on_their_planes_and_within_them(town, plans) -> None:
    plan = plans[1]
    cam = PinholeCamera(100.0, 100.0, 79.5, 23.5, 160, 48)
    k = len(plan.t) // 2
    T = plan.T_town_cam0[k]
    geo = cast_geometry(town, T, cam, plan.conditions, t=float(plan.t[k]))
    planes = scene_planes(town, plan.conditions, float(plan.t[k]))
    vv, uu = np.mgrid[0 : cam.height, 0 : cam.width]
    ok = geo.depth > 0
    p_cam = cam.backproject(np.stack([uu[ok], vv[ok]], 1).astype(float), geo.depth[ok])
    p_town = transform_points(T, p_cam)
    pid = geo.plane[ok]
    ground = pid == GROUND_ID
    assert np.abs(p_town[ground, 2]).max() < 1e-4
    on = ~ground
    p0, p1 = planes.p0[pid[on]], planes.p1[pid[on]]
    e = (p1 - p0) / np.linalg.norm(p1 - p0, axis=1)[:, None]
    rel = p_town[on, :2] - p0
    off_plane = np.abs(rel[:, 0] * e[:, 1] - rel[:, 1] * e[:, 0])
    along = (rel * e).sum(1)
    assert off_plane.max() < 2e-3
    np.testing.assert_allclose(along, geo.s[ok][on], atol=2e-3)
    assert np.all(p_town[on, 2] > -1e-3)
    assert np.all(p_town[on, 2] <= planes.height[pid[on]] + 1e-3)
    np.testing.assert_allclose(p_town[on, 2], geo.h[ok][on], atol=2e-3)


def test_movers_are_rendered_and_move(town, plans) -> None:
    plan = plans[0]
    assert plan.conditions.movers, "the session should have moving vehicles"
    cam = PinholeCamera(100.0, 100.0, 79.5, 23.5, 160, 48)
    m = plan.conditions.movers[0]
    # look at the first mover from 15 m behind it, along its street
    from sequences.synthetic.town import mover_state

    x, y, psi = mover_state(m, np.array([3.0]))[:, 0]
    back = np.array([x - 15.0 * np.cos(psi), y - 15.0 * np.sin(psi)])
    T = level_poses(back[None], np.array([psi]), 1.65)[0]
    geo = cast_geometry(town, T, cam, plan.conditions, t=3.0)
    planes = scene_planes(town, plan.conditions, 3.0)
    seen = geo.plane[geo.plane >= 0]
    assert np.any(planes.kind[seen] == KIND_MOVER)
    later = cast_geometry(town, T, cam, plan.conditions, t=4.0)
    assert not np.array_equal(geo.depth, later.depth)


def _marker_town(town, marker_s: float, marker_h: float):
    """A town reduced to one dark wall at x = 10 (facing -x) with a bright Gaussian marker
    (smooth, so that its rendered centroid is not biased by pixel sampling)."""
    res = 100.0
    rows, cols = np.mgrid[0:300, 0:400]
    # texel (i, j) centre: s = (j + 0.5) / res, h = 3 - (i + 0.5) / res
    d2 = (cols + 0.5 - marker_s * res) ** 2 + (rows + 0.5 - (3.0 - marker_h) * res) ** 2
    tex = (0.1 + 0.8 * np.exp(-d2 / (2 * 4.0**2))).astype(np.float32)
    sky = np.ones((SKY_ROWS, 8), np.float32)
    atlas = pack_atlas([tex, sky])
    planes = PlaneSet(
        p0=np.array([[10.0, 2.0]]), p1=np.array([[10.0, -2.0]]), height=np.array([3.0]),
        double_sided=np.array([False]), texture=np.array([0]), tex_s0=np.array([0.0]),
        kind=np.array([0], np.int8), owner=np.array([0]),
    )
    return replace(town, planes=planes, atlas=atlas, tex_size_m=np.array([[4.0, 3.0],
                                                                         [8.0, SKY_ROWS]]),
                   sky_texture=1, session_textures=(np.array([0]),))


def _centroid(img: np.ndarray, u: float, v: float, r: int = 7) -> tuple[float, float]:
    u0, v0 = int(round(u)), int(round(v))
    win = img[v0 - r : v0 + r + 1, u0 - r : u0 + r + 1].astype(float)
    w = np.clip(win - np.percentile(win, 20), 0, None)
    vv, uu = np.mgrid[-r : r + 1, -r : r + 1]
    return u0 + (w * uu).sum() / w.sum(), v0 + (w * vv).sum() / w.sum()


@pytest.mark.parametrize("yaw_deg, y0", [(0.0, 0.0), (12.0, 0.4), (-20.0, -0.9)])
def test_marker_projects_where_it_is_rendered_and_disparity_is_fb_over_z(
    town, yaw_deg: float, y0: float
) -> None:
    stereo = StereoCamera(PinholeCamera(480.0, 480.0, 319.5, 143.5, 640, 288), 0.54)
    mtown = _marker_town(town, marker_s=2.3, marker_h=1.9)
    p_town = np.array([10.0, 2.0 - 2.3, 1.9])
    T = level_poses(np.array([[0.0, y0]]), np.radians([yaw_deg]), 1.65)[0]
    cond = Conditions(noise_sigma=0.0, blur_sigma=0.0, haze_m=1e9)
    left, right, depth = render_stereo(mtown, T, stereo, cond)
    p_cam = (np.linalg.inv(T) @ np.append(p_town, 1.0))[:3]
    u, v = stereo.left.project(p_cam[None])[0]
    ul, vl = _centroid(left, u, v)
    assert abs(ul - u) < 0.1 and abs(vl - v) < 0.1
    ur, vr = _centroid(right, u - stereo.fb / p_cam[2], v)
    assert abs((ul - ur) - stereo.fb / p_cam[2]) < 0.1
    assert abs(vr - vl) < 0.1
    # depth of the pixel nearest the marker puts its back-projection on the wall (x = 10)
    pix = np.array([[round(u), round(v)]], float)
    p_hit = T[:3, :3] @ stereo.left.backproject(pix, depth[round(v), round(u)][None])[0]
    assert p_hit[0] + T[0, 3] == pytest.approx(10.0, abs=1e-4)


def test_render_rejects_a_tilted_camera(town) -> None:
    T = level_poses(np.array([[60.0, 49.5]]), np.array([0.0]), 1.65)[0]
    c, s = np.cos(0.05), np.sin(0.05)
    T[:3, :3] = T[:3, :3] @ np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    with pytest.raises(ConfigError, match="level"):
        render_stereo(town, T, camera_of(CONFIG), Conditions())
    with pytest.raises(ConfigError, match="above the ground"):
        render_stereo(town, level_poses(np.zeros((1, 2)), np.zeros(1), -1.0)[0],
                      camera_of(CONFIG), Conditions())


def test_sessions_differ_in_facades_and_photometry(town, plans) -> None:
    assert town.changed_buildings[0] == ()
    assert len(town.changed_buildings[1]) == CONFIG.changed_facades
    changed = town.session_textures[1] != town.session_textures[0]
    assert changed.any() and set(town.planes.owner[changed]) <= set(town.changed_buildings[1])
    assert plans[0].conditions != plans[1].conditions
    assert plans[0].conditions.movers != plans[1].conditions.movers
