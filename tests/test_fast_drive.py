"""The synthetic fast drive (issue 11: a straight highway at 25 m/s, guard rails, open sky) and
the stereo VO's tracking at speed: warped LK, the velocity across restarts, re-matching where
the prediction fails."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from backend.evaluation.metrics import anchor_at_start, end_drift_pct
from fabslam.cli.main import main
from fabslam.core.config import apply_dict
from fabslam.core.errors import ConfigError
from fabslam.core.geometry import make_pose, relative, transform_points
from sequences import open_sequence
from sequences.base import Frame
from sequences.synthetic.generate import (
    TownConfig,
    build_town,
    camera_of,
    cast_geometry,
    config_key,
    generate_town,
    plan_sessions,
)
from sequences.synthetic.highway import (
    CAMERA_Y_M,
    FAST_SPEED_MPS,
    RAIL_H_M,
    RAIL_Y_M,
    build_highway,
)
from sequences.synthetic.render import SKY_ID
from sequences.synthetic.town import KIND_STREET_FACE, build_street_town
from vo_frontend.features import (
    TrackerConfig,
    aperture_information,
    patch_affine,
    track,
    track_warped,
)
from vo_frontend.stereo import StereoVO, StereoVOConfig
from vo_frontend.stereo_check import stereo_window_check

SMALL = TownConfig(drive="fast", n_sessions=1, n_frames=30, width=320, height=96)


def test_default_town_keeps_its_config_and_cache_key() -> None:
    # the key of the default town on main before the fast drive existed
    assert config_key(TownConfig()) == "0c5b0c43ef3513e9"
    assert "drive" not in TownConfig().to_dict()
    fast = TownConfig(drive="fast")
    assert fast.to_dict()["drive"] == "fast"
    assert TownConfig.from_dict(fast.to_dict()) == fast
    assert config_key(fast) != config_key(TownConfig())


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"drive": "highway"}, "drive must be one of"),
        ({"drive": "fast", "objects_per_class": 2}, "objects_per_class needs drive 'town'"),
        ({"drive": "fast", "n_frames": 1001}, "at most 1000 frames"),
    ],
)
def test_fast_drive_config_rejects_bad_values(kw: dict, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        TownConfig(**kw)


def test_each_builder_refuses_the_other_drive() -> None:
    with pytest.raises(ConfigError, match="needs drive 'town'"):
        build_street_town(SMALL)
    with pytest.raises(ConfigError, match="needs drive 'fast'"):
        build_highway(TownConfig())


@pytest.fixture(scope="module")
def highway():
    town = build_town(SMALL)
    return town, plan_sessions(town)[0]


def test_fast_drive_is_straight_at_25_mps_in_the_right_lane(highway) -> None:
    _, plan = highway
    T = plan.T_town_cam0
    step = np.linalg.norm(np.diff(T[:, :2, 3], axis=0), axis=1)
    np.testing.assert_allclose(step, FAST_SPEED_MPS / SMALL.rate_hz, rtol=2e-3)
    assert np.abs(T[:, 1, 3] - CAMERA_Y_M).max() < 0.25  # lane keeping: a few decimetres
    assert np.abs(T[:, 2, 3] - SMALL.camera_height_m).max() < 1e-12
    heading = np.arctan2(T[:, 1, 2], T[:, 0, 2])
    assert np.degrees(np.abs(heading)).max() < 0.5
    np.testing.assert_allclose(T[:, :3, 1], np.tile([0.0, 0.0, -1.0], (len(T), 1)),
                               atol=1e-12)


def test_fast_drive_model_is_deterministic(highway) -> None:
    town, plan = highway
    again = build_town(SMALL)
    np.testing.assert_array_equal(town.atlas.image, again.atlas.image)
    np.testing.assert_array_equal(town.ground[0], again.ground[0])
    for f in ("p0", "p1", "height", "texture"):
        np.testing.assert_array_equal(getattr(town.planes, f), getattr(again.planes, f))
    np.testing.assert_array_equal(plan.T_town_cam0, plan_sessions(again)[0].T_town_cam0)


def test_guard_rails_line_the_road_with_posts_every_2_m(highway) -> None:
    town, _ = highway
    rails = (town.planes.kind == KIND_STREET_FACE) & (town.planes.height == RAIL_H_M)
    ys = np.unique(np.round(town.planes.p0[rails, 1], 6))
    np.testing.assert_allclose(ys, sorted(RAIL_Y_M))
    # the post columns of a rail texture (dark, below the beam) repeat every 2 m
    tex = int(town.planes.texture[np.flatnonzero(rails)[0]])
    x0, y0 = int(town.atlas.x0[tex, 0]), int(town.atlas.y0[tex, 0])
    w, h = int(town.atlas.w[tex, 0]), int(town.atlas.h[tex, 0])
    res = w / town.tex_size_m[tex, 0]
    # mean of the rows below the beam (under 0.4 m): the posts are the dark columns
    low = town.atlas.image[y0 + h - int(0.4 * res) : y0 + h, x0 : x0 + w].mean(axis=0)
    assert w / res == pytest.approx(8.0)
    for k in range(4):
        c = int(round((2.0 * k + 1.0) * res))  # a post at 1, 3, 5, 7 m
        side = int(round(0.5 * res))
        assert low[c] < 0.8 * min(low[c - side], low[c + side]), k


def test_fast_drive_view_is_open_sky_rails_and_road(highway) -> None:
    town, plan = highway
    cam = camera_of(SMALL).left
    geo = cast_geometry(town, plan.T_town_cam0[10], cam, plan.conditions, float(plan.t[10]))
    assert (geo.plane == SKY_ID).mean() > 0.3
    # hits lie on their surfaces: rail pixels at a rail's y, ground pixels at z = 0
    vv, uu = np.nonzero(geo.depth > 0)
    p_c = cam.backproject(np.stack([uu, vv], 1).astype(float), geo.depth[vv, uu])
    p = transform_points(plan.T_town_cam0[10], p_c)
    pl = geo.plane[vv, uu]
    on_rail = (pl >= 0) & (town.planes.height[np.maximum(pl, 0)] == RAIL_H_M)
    assert on_rail.sum() > 100
    rail_y = town.planes.p0[pl[on_rail], 1]
    assert np.abs(p[on_rail, 1] - rail_y).max() < 1e-3
    assert np.abs(p[pl == -1, 2]).max() < 1e-3
    # few near features above the road: within 20 m, only the rails stand up
    near = (geo.depth[vv, uu] < 20.0) & (pl >= 0)
    assert np.all(on_rail[near])


def test_fast_drive_files_are_byte_identical_and_read_back(tmp_path: Path) -> None:
    tiny = TownConfig(drive="fast", n_sessions=1, n_frames=4, width=160, height=48)
    a = generate_town(tmp_path / "a", tiny)
    b = generate_town(tmp_path / "b", tiny, workers=1)
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert len(files) > 15
    assert all((a / f).read_bytes() == (b / f).read_bytes() for f in files)
    seq = open_sequence(a / "sequences" / "00")
    assert len(seq) == 4 and seq.is_stereo
    np.testing.assert_allclose(np.linalg.norm(seq.ground_truth[3, :3, 3]), 7.5, rtol=1e-3)
    assert json.loads((a / "synth.json").read_text())["config"]["drive"] == "fast"


def test_cli_synth_drive_fast(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "fast"
    assert main(["-q", "synth", "--out", str(out), "--drive", "fast", "--sessions", "1",
                 "--frames", "3", "--width", "64", "--height", "24", "--no-depth"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["path_length_m"] == [5.0]
    assert main(["synth", "--out", str(tmp_path / "u"), "--drive", "fast", "--frames",
                 "2000"]) == 1
    assert "at most 1000 frames" in capsys.readouterr().err


# ---- tracking at speed ------------------------------------------------------------------


def _texture(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    img = cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0), 1.5)
    img = (img - img.min()) / (img.max() - img.min())
    return (img * 255).astype(np.uint8)


def test_patch_affine_is_the_derivative_of_the_projection() -> None:
    rng = np.random.default_rng(4)
    f = 480.0
    T_b_a = make_pose(cv2.Rodrigues(np.array([0.01, -0.03, 0.005]))[0], [0.3, -0.1, -2.5])
    p_a = np.column_stack([rng.uniform(-5, 5, 20), rng.uniform(-2, 2, 20),
                           rng.uniform(6, 40, 20)])
    A = patch_affine(T_b_a, p_a, f, f)

    def proj(p: np.ndarray) -> np.ndarray:
        return f * p[:, :2] / p[:, 2:]

    eps = 1e-3
    for k in range(2):
        d = np.zeros(3)
        d[k] = eps * p_a[0, 2] / f  # one pixel step of `eps` at the patch's depth
        dp = np.tile(d, (20, 1)) * (p_a[:, 2:] / p_a[0, 2])
        num = (proj(transform_points(T_b_a, p_a + dp)) - proj(transform_points(T_b_a, p_a)))
        np.testing.assert_allclose(A[:, :, k], num / eps, rtol=1e-4, atol=1e-6)
    # pure forward motion: a scale change z_a / z_b
    fwd = make_pose(np.eye(3), [0.0, 0.0, -2.5])
    A = patch_affine(fwd, np.array([[0.0, 0.0, 10.0]]), f, f)
    np.testing.assert_allclose(A[0], np.eye(2) * 10.0 / 7.5, atol=1e-12)


def test_aperture_information_keeps_only_the_direction_across_an_edge() -> None:
    # issue 11: LK slides along an edge (a rail's stripes); the information of a point on a
    # straight edge is across it only, a corner's is isotropic, a flat patch's is the floor
    img = np.full((64, 96), 60, np.uint8)
    img[:, 48:] = 200  # a vertical edge at u = 47.5
    img[:32, 70:] = 60  # and a corner at (70, 32) in the bright half
    img = cv2.GaussianBlur(img, (0, 0), 0.8)
    uv = np.array([[48.0, 50.0], [70.0, 32.0], [20.0, 30.0]], np.float32)
    M = aperture_information(img, uv, 11, 0.01)
    np.testing.assert_allclose(M, np.swapaxes(M, 1, 2), atol=1e-12)
    np.testing.assert_allclose(M[0], np.diag([1.0, 0.01]), atol=1e-6)  # along v: the floor
    assert np.linalg.eigvalsh(M[1]).min() > 0.3
    np.testing.assert_allclose(M[2], 0.01 * np.eye(2), atol=1e-9)
    # a diagonal edge: only the direction across it, (1, -1) / sqrt(2), is kept
    diag = np.where(np.add.outer(np.arange(64), np.arange(96)) < 80, 60, 200).astype(np.uint8)
    Md = aperture_information(diag, np.array([[40.0, 40.0]], np.float32), 11, 0.01)[0]
    n = np.array([1.0, 1.0]) / np.sqrt(2.0)
    assert n @ Md @ n == pytest.approx(1.0, abs=1e-6)
    e = np.array([1.0, -1.0]) / np.sqrt(2.0)
    assert e @ Md @ e == pytest.approx(0.01, abs=1e-6)
    assert aperture_information(img, np.empty((0, 2), np.float32), 11, 0.01).shape == (0, 2, 2)


def test_stereo_window_check_rejects_the_disparity_of_a_stronger_neighbour() -> None:
    # issue 11: far-rail points next to the median rail were matched at the median rail's
    # disparity (LK's window straddles the depth edge and the stronger texture wins); a
    # 5 px patch at the point is its own surface, and its best disparity on the row is not
    # the neighbour's. Weak far texture at disparity 4, a strong near strip at 14.
    rng = np.random.default_rng(0)
    h, w, x0, d_far, d_near = 96, 200, 110, 4, 14
    far = _texture(rng, h, w + 40).astype(np.float32) * (80 / 255) + 60
    near = _texture(rng, h, 40).astype(np.float32)
    left, right = far[:, 20:20 + w].copy(), far[:, 20 + d_far:20 + d_far + w].copy()
    left[:, x0:x0 + 12], right[:, x0 - d_near:x0 - d_near + 12] = near[:, :12], near[:, :12]
    left, right = left.astype(np.uint8), right.astype(np.uint8)
    # far points just right of the strip (visible in both images), and away from it
    uv = np.array([[x0 + 14, 48], [x0 + 15, 40], [x0 + 16, 30], [60, 48], [150, 30]],
                  np.float32)
    for d, want in ((d_far, True), (d_far + 0.4, True), (d_near, False), (d_far + 3, False)):
        np.testing.assert_array_equal(
            stereo_window_check(left, right, uv, uv[:, 0] - d, 5, 12), want)
    strip = np.array([[x0 + 6, 48], [x0 + 5, 20]], np.float32)
    assert stereo_window_check(left, right, strip, strip[:, 0] - d_near, 5, 12).all()
    assert stereo_window_check(left, right, np.empty((0, 2), np.float32), np.empty(0),
                               5, 12).shape == (0,)


def test_vo_config_rejects_bad_aperture_and_stereo_outlier_bounds() -> None:
    with pytest.raises(ConfigError, match="aperture_floor"):
        StereoVOConfig(aperture_floor=0.0)
    with pytest.raises(ConfigError, match="aperture_floor"):
        StereoVOConfig(aperture_floor=1.5)
    with pytest.raises(ConfigError, match="stereo_outlier_px"):
        StereoVOConfig(stereo_outlier_px=-1.0)
    StereoVOConfig(aperture_floor=None, stereo_outlier_px=None)
    for bad in (4, 1):
        with pytest.raises(ConfigError, match="stereo_check_window"):
            StereoVOConfig(stereo_check_window=bad)
    with pytest.raises(ConfigError, match="stereo_check_reach_px"):
        StereoVOConfig(stereo_check_reach_px=0)
    StereoVOConfig(stereo_check_window=None)


def test_regression_plain_lk_loses_points_that_grow_at_speed() -> None:
    # issue 11: at 2.5 m a frame, points 10 m ahead grow by a third from one frame to the
    # next; plain LK loses them even from an exact prediction, warped LK does not
    rng = np.random.default_rng(0)
    a = _texture(rng, 240, 320)
    s, c = 4.0 / 3.0, np.array([160.0, 120.0])
    M = np.array([[s, 0.0, (1 - s) * c[0]], [0.0, s, (1 - s) * c[1]]])
    b = cv2.warpAffine(a, M, (320, 240), flags=cv2.INTER_LINEAR)
    uv_a = np.column_stack([rng.uniform(120, 200, 60), rng.uniform(90, 150, 60)]).astype(
        np.float32)
    truth = (c + s * (uv_a - c)).astype(np.float32)
    cfg = TrackerConfig(cell_px=16)
    uv, ok = track(a, b, uv_a, cfg, uv_b_guess=truth.copy())
    plain_good = ok & (np.linalg.norm(uv - truth, axis=1) < 0.2)
    A = np.tile(np.eye(2) * s, (len(uv_a), 1, 1))
    guess = truth + rng.normal(0.0, 1.0, truth.shape).astype(np.float32)  # a 1 px prediction
    uv_w, ok_w = track_warped(a, b, uv_a, guess, A, cfg)
    warped_good = ok_w & (np.linalg.norm(uv_w - truth, axis=1) < 0.2)
    assert plain_good.mean() < 0.5
    assert warped_good.mean() > 0.9


@pytest.fixture(scope="module")
def fast_frames(tmp_path_factory: pytest.TempPathFactory):
    # seed 7: not one of the drives the tracking parameters were chosen on (seeds 0 and 1)
    config = TownConfig(drive="fast", seed=7, n_sessions=1, n_frames=60)
    root = generate_town(tmp_path_factory.mktemp("fast") / "drive", config)
    seq = open_sequence(root / "sequences" / "00")
    return seq, [seq[i] for i in range(len(seq))]


def _run(seq, frames: list[Frame], config: StereoVOConfig | None = None):
    vo = StereoVO(seq.camera, config, describe=False)
    for f in frames:
        vo.process(f)
    return vo.result()


@pytest.mark.slow
def test_stereo_vo_holds_on_the_fast_drive(fast_frames) -> None:
    seq, frames = fast_frames
    r = _run(seq, frames)
    assert r.lost_frames == () and r.n_segments == 1
    T = r.frame_poses()
    drift = end_drift_pct(seq.ground_truth[:, :3, 3],
                          anchor_at_start(seq.ground_truth, T)[:, :3, 3])
    assert drift < 1.0  # 147.5 m driven


@pytest.mark.slow
def test_regression_first_frame_at_speed_needs_rematching(fast_frames) -> None:
    # issue 11: with no velocity yet, the first frame at speed was lost (the prediction is
    # standing still), and every restart after it too; every other frame of the drive is
    # 5 m a frame (50 m/s), where LK from a standing start fails on this drive
    seq, frames = fast_frames
    no_rematch = apply_dict(StereoVOConfig(), {"rematch": False})
    assert 2 in _run(seq, frames[:20:2], no_rematch).lost_frames
    assert _run(seq, frames[:20:2]).lost_frames == ()


@pytest.mark.slow
def test_regression_plain_lk_loses_the_fast_drive(fast_frames) -> None:
    # issue 11: without the warped patches, tracking is lost again and again at 2.5 m a frame
    seq, frames = fast_frames
    no_warp = apply_dict(StereoVOConfig(), {"tracker": {"warp_min": None}})
    assert len(_run(seq, frames, no_warp).lost_frames) >= 5


@pytest.mark.slow
def test_regression_tracking_resumes_at_speed_after_a_blank_frame(fast_frames) -> None:
    # issue 11: a restart reset the constant-velocity prediction to standing still, which
    # at speed loses the frame after the restart as well
    seq, frames = fast_frames
    blank = Frame(frames[20].index, frames[20].t, np.zeros_like(frames[20].left),
                  np.zeros_like(frames[20].left))
    r = _run(seq, [*frames[:20], blank, *frames[21:40]])
    assert r.lost_frames == (20,)
    # the frames after the gap are tracked: their motion relative to each other is right
    T = r.frame_poses()
    rel = relative(T[25], T[39])
    rel_true = relative(seq.ground_truth[25], seq.ground_truth[39])
    assert np.linalg.norm(rel[:3, 3] - rel_true[:3, 3]) < 0.5


@pytest.mark.slow
def test_regression_standing_start_on_a_sparse_view_is_rematched(
        tmp_path: Path) -> None:
    # issue 11: fast seed 8 lost its first frames (8 of them on the 300-frame drive; 1-3 of
    # this 12-frame one): from a standing start at 2.5 m a frame the prediction fails, and the
    # re-matching of the 60-odd tracks' single-scale descriptors found 2-4 matches. The
    # previous pair's multi-scale ORB features with their stereo depth find the motion.
    config = TownConfig(drive="fast", seed=8, n_sessions=1, n_frames=12)
    seq = open_sequence(generate_town(tmp_path / "drive", config) / "sequences" / "00")
    r = _run(seq, [seq[i] for i in range(len(seq))])
    assert r.lost_frames == () and r.n_segments == 1
    T, truth = r.frame_poses(), seq.ground_truth
    # 27.5 m driven; the standing start's motion is found to a few centimetres
    err = relative(T[0], T[-1])[:3, 3] - relative(truth[0], truth[-1])[:3, 3]
    assert np.linalg.norm(err) < 0.1
