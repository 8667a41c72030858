"""Dense maps: TSDF fusion of exact depth of known geometry, F-scores, voxel score volumes with
known object positions, score-folder and depth errors, the town's opt-in objects, the CLI.

Cohesion: the tests of one package (backend/dense) and of the app and CLI paths into it, which
share one analytic scene (wall, ground, boxes seen from POSES) and one small town fixture.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from backend.dense.evaluate import fscore, match_objects, truth_samples
from backend.dense.fusion import FusionConfig, NaiveCloud, TsdfFusion, backproject, block_count_for
from backend.dense.io import write_ply_cloud, write_ply_mesh
from backend.dense.scores import DetectionConfig, ObjectClass, ScoreVolume, read_score_folder
from fabslam.core.camera import PinholeCamera
from fabslam.core.errors import ConfigError, DatasetError, FabslamError

CAM = PinholeCamera(160.0, 160.0, 79.5, 59.5, 160, 120)
WALL_Z = 6.0  # a wall at world z = 6 m, facing the cameras
GROUND_Y = 1.5  # the ground plane y = 1.5 m (camera y points down)


def _pose(x: float) -> np.ndarray:
    T = np.eye(4)
    T[0, 3] = x
    return T


def _scene_depth(T_w_c: np.ndarray) -> np.ndarray:
    """Exact depth of the wall and the ground seen by a camera translated along x."""
    vv, uu = np.mgrid[0 : CAM.height, 0 : CAM.width].astype(np.float64)
    yn = (vv - CAM.cy) / CAM.fy
    z_wall = np.full_like(yn, WALL_Z - T_w_c[2, 3])
    with np.errstate(divide="ignore"):
        z_ground = np.where(yn > 0, (GROUND_Y - T_w_c[1, 3]) / yn, np.inf)
    return np.minimum(z_wall, z_ground).astype(np.float32)


def _truth_samples(poses: list[np.ndarray], spacing: float = 0.02) -> np.ndarray:
    """The visible wall and ground, sampled analytically (not from the depth images)."""
    xs = [T[0, 3] for T in poses]
    half = WALL_Z * (CAM.width / 2) / CAM.fx
    x = np.arange(min(xs) - half, max(xs) + half, spacing)
    y = np.arange(-WALL_Z * CAM.cy / CAM.fy, GROUND_Y, spacing)
    X, Y = np.meshgrid(x, y)
    wall = np.stack([X.ravel(), Y.ravel(), np.full(X.size, WALL_Z)], 1)
    # the ground is visible from z = GROUND_Y * fy / (H - 1 - cy) to the wall
    z0 = GROUND_Y * CAM.fy / (CAM.height - 1 - CAM.cy)
    z = np.arange(z0, WALL_Z, spacing)
    X, Z = np.meshgrid(x, z)
    ground = np.stack([X.ravel(), np.full(X.size, GROUND_Y), Z.ravel()], 1)
    pts = np.concatenate([wall, ground])
    # keep what at least one camera sees (inside its horizontal field of view)
    seen = np.zeros(len(pts), bool)
    for T in poses:
        seen |= np.abs(pts[:, 0] - T[0, 3]) <= pts[:, 2] * (CAM.width / 2 - 1) / CAM.fx
    return pts[seen]


POSES = [_pose(0.3 * k) for k in range(6)]


def test_fscore_counts_points_within_the_distance() -> None:
    pts = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    truth = np.array([[0.0, 0, 0.05], [5.0, 0, 0]])
    r = fscore(pts, truth, 0.1)
    assert r == {"precision": 0.5, "recall": 0.5, "fscore": 0.5}
    assert fscore(pts, truth, 10.0)["fscore"] == 1.0
    with pytest.raises(FabslamError):
        fscore(np.zeros((0, 3)), truth, 0.1)


def test_fscore_in_region_counts_points_where_their_surface_is() -> None:
    from backend.dense.evaluate import fscore_in_region

    truth = np.array([[0.0, 0, 0], [1.0, 0, 0], [5.0, 0, 0]])
    region = np.array([True, True, False])
    # a point 0.05 m off sample 0, one 0.3 m off sample 1 (wrong, still the region's), one on
    # sample 2 (outside the region: not counted)
    pts = np.array([[0.0, 0.05, 0], [1.0, 0.3, 0], [5.0, 0, 0]])
    r = fscore_in_region(pts, truth, region, 0.1)
    assert r == {"precision": 0.5, "recall": 0.5, "fscore": 0.5, "points": 2}
    assert fscore_in_region(pts, truth, ~region, 0.1)["fscore"] == 1.0
    with pytest.raises(FabslamError, match="region flags"):
        fscore_in_region(pts, truth, region[:2], 0.1)
    with pytest.raises(FabslamError, match="empty"):
        fscore_in_region(pts, truth, np.zeros(3, bool), 0.1)


def test_tsdf_fusion_of_exact_depth_recovers_wall_and_ground() -> None:
    cfg = FusionConfig(voxel_m=0.05, depth_max_m=10.0)
    fusion = TsdfFusion(CAM, cfg, block_count_for(np.array(POSES), cfg))
    img = np.full((CAM.height, CAM.width), 100, np.uint8)
    for T in POSES:
        fusion.integrate(_scene_depth(T), img, T)
    cloud = fusion.cloud()
    truth = _truth_samples(POSES)
    f = fscore(cloud.points, truth, 0.05)
    assert f["precision"] > 0.99 and f["recall"] > 0.97
    on_wall = np.abs(cloud.points[:, 2] - WALL_Z) < 0.1
    assert on_wall.sum() > 1000
    assert abs(np.median(cloud.points[on_wall, 2]) - WALL_Z) < 0.01
    assert np.all(cloud.colors == 100)
    mesh = fusion.mesh()
    assert len(mesh.triangles) > len(mesh.vertices)  # a connected surface, not scattered points


def test_depth_variance_weighting_matches_open3d_and_trusts_the_near_view() -> None:
    import backend.dense.fusion as fusion_mod

    cfg = FusionConfig(voxel_m=0.05, depth_max_m=16.0)
    img = np.full((CAM.height, CAM.width), 100, np.uint8)
    rng = np.random.default_rng(3)
    noisy = [(_scene_depth(T) * (1 + 0.01 * rng.standard_normal((CAM.height, CAM.width)))
              ).astype(np.float32) for T in POSES]

    def fuse(weighting: str, frames: list) -> TsdfFusion:
        f = TsdfFusion(CAM, FusionConfig(voxel_m=cfg.voxel_m, depth_max_m=cfg.depth_max_m,
                                         weighting=weighting), 256)  # type: ignore[arg-type]
        for d, T in frames:
            f.integrate(d, img, T)
        return f

    # with all weights 1 the buffer update is open3d's own, voxel for voxel
    saved = fusion_mod._VARIANCE_POWER
    try:
        fusion_mod._VARIANCE_POWER = 0.0
        a = fuse("uniform", list(zip(noisy, POSES, strict=True)))
        b = fuse("depth_variance", list(zip(noisy, POSES, strict=True)))
    finally:
        fusion_mod._VARIANCE_POWER = saved
    for name in ("weight", "tsdf"):
        # (blocks take buffer slots in hash order, which differs between two volumes)
        assert np.allclose(np.sort(a._vbg.attribute(name).numpy().ravel()),
                           np.sort(b._vbg.attribute(name).numpy().ravel()), atol=1e-5)
    assert len(a.cloud()) == len(b.cloud())
    # the wall seen exactly from 6 m and 0.3 m too far from 12.3 m (a far, noisy stereo view)
    near, far = np.eye(4), _pose(0.0)
    far[2, 3] = -6.0
    d_far = np.where(np.isfinite(_scene_depth(far)), _scene_depth(far) + 0.3, 0).astype(np.float32)
    offsets = {}
    for w in ("uniform", "depth_variance"):
        f = fuse(w, [(_scene_depth(near), near), (d_far, far)])
        p = f.cloud().points
        on = (np.abs(p[:, 2] - WALL_Z) < 0.4) & (np.abs(p[:, 0]) < 1.0) & (p[:, 1] < 0.5)
        offsets[w] = p[on, 2] - WALL_Z
        if w == "depth_variance":
            # weights add up in units of one view at depth_max: (16/12.3)^4 + (16/6)^4
            vbg = f._vbg
            xyz, flat = vbg.voxel_coordinates_and_flattened_indices(
                vbg.hashmap().active_buf_indices())
            xyz, flat = xyz.numpy(), flat.numpy()
            at = flat[(np.abs(xyz[:, 2] - WALL_Z) < 0.01) & (np.abs(xyz[:, 0]) < 0.5)
                      & (np.abs(xyz[:, 1]) < 0.5)]
            wts = vbg.attribute("weight").numpy().reshape(-1)[at]
            assert np.allclose(wts, (16 / 12.3) ** 4 + (16 / 6) ** 4, rtol=1e-3)
    # uniform weights: no point of the true wall is left, only the far view's surface;
    # inverse variance (the near view weighs 18 times more) restores the true wall (measured
    # 2223 of 8346 points within 0.1 m) ...
    assert np.sum(np.abs(offsets["uniform"]) < 0.1) == 0
    assert np.sum(np.abs(offsets["depth_variance"]) < 0.1) > 0.2 * len(offsets["depth_variance"])
    # ... but not the far view's zero crossing in the voxels beyond the near view's truncation
    # band (0.2 m), which no weight reaches: the doubled surface stays, 0.3 m behind
    for w in offsets:
        assert np.sum(np.abs(offsets[w] - 0.3) < 0.05) > 1000
    with pytest.raises(ConfigError, match="weighting"):
        FusionConfig(weighting="count")  # type: ignore[arg-type]


def test_naive_cloud_is_the_downsampled_back_projection() -> None:
    naive = NaiveCloud(CAM, 0.1, 10.0)
    for T in POSES[:2]:
        naive.add(_scene_depth(T), None, T)
    pts = naive.cloud().points
    # one point per 0.1 m voxel, each the mean of exact surface points
    keys = np.floor(pts / 0.1).astype(int)
    assert len(np.unique(keys, axis=0)) == len(pts)
    dist_wall = np.abs(pts[:, 2] - WALL_Z)
    dist_ground = np.abs(pts[:, 1] - GROUND_Y)
    assert np.minimum(dist_wall, dist_ground).max() < 0.06


def test_empty_volume_is_a_clear_error() -> None:
    fusion = TsdfFusion(CAM, FusionConfig())
    with pytest.raises(FabslamError, match="empty"):
        fusion.mesh()
    fusion.integrate(np.zeros((CAM.height, CAM.width), np.float32),
                     np.zeros((CAM.height, CAM.width), np.uint8), np.eye(4))
    with pytest.raises(FabslamError, match="no surface"):
        fusion.cloud()
    with pytest.raises(FabslamError, match="depth"):
        fusion.integrate(np.zeros((10, 10), np.float32), np.zeros((10, 10), np.uint8), np.eye(4))
    with pytest.raises(ConfigError):
        FusionConfig(voxel_m=0.0)


def _box_scene(T_w_c: np.ndarray, centre: np.ndarray, size: float) -> tuple[np.ndarray,
                                                                         np.ndarray]:
    """Depth of the wall plus the front face of a box (size^3, centre given) and its mask."""
    depth = _scene_depth(T_w_c).astype(np.float64)
    vv, uu = np.mgrid[0 : CAM.height, 0 : CAM.width].astype(np.float64)
    zf = centre[2] - size / 2 - T_w_c[2, 3]
    x = (uu - CAM.cx) / CAM.fx * zf + T_w_c[0, 3]
    y = (vv - CAM.cy) / CAM.fy * zf + T_w_c[1, 3]
    mask = (np.abs(x - centre[0]) <= size / 2) & (np.abs(y - centre[1]) <= size / 2)
    depth = np.where(mask, zf, depth)
    return depth.astype(np.float32), mask


def test_score_volume_finds_objects_at_their_centres() -> None:
    rng = np.random.default_rng(0)
    centres = [np.array([0.5, 0.5, 4.0]), np.array([1.0, -0.3, 3.5])]  # seen by all
    size = 0.5
    classes = (ObjectClass("crate", size, size), ObjectClass("post", size, size))
    vol = ScoreVolume(classes, CAM, DetectionConfig(voxel_m=0.05, threshold=1.0, min_frames=3),
                      up=np.array([0.0, -1.0, 0.0]))
    for k, T in enumerate(POSES):
        scores = np.abs(rng.normal(0, 0.02, (CAM.height, CAM.width, 2))).astype(np.float32)
        depth = _scene_depth(T)
        for c, centre in enumerate(centres):
            d, mask = _box_scene(T, centre, size)
            depth = np.where(mask, d, depth)
            scores[mask, c] = 0.9
        if k == 2:  # a false response in one frame only
            scores[10:30, 10:30, 0] = 1.0
        vol.add(scores, depth, T, k)
    det = sorted(vol.detect(), key=lambda d: d.class_index)
    assert [d.class_name for d in det] == ["crate", "post"]
    for d, centre in zip(det, centres, strict=True):
        # votes land half the size behind the front face: at the centre, up to the voxel
        assert np.linalg.norm(d.position - centre) < 0.1
        assert d.frames == len(POSES)
        # about one full view at 0.9 per frame (the box may sit a voxel off the face)
        assert 0.7 * len(POSES) * 0.9 < d.score < 1.05 * len(POSES) * 0.9
    m = match_objects(np.array([d.class_index for d in det]),
                      np.array([d.position for d in det]), np.array([d.score for d in det]),
                      np.array([0, 1]), np.array(centres), 0.3)
    assert (m.true_positives, m.false_positives, m.false_negatives) == (2, 0, 0)


def _box_volume(config: DetectionConfig, repeat: int = 1, baseline_m: float | None = None
                ) -> ScoreVolume:
    """A 0.5 m box at (0.5, 0.5, 4) seen by every pose at score 0.9, each view added `repeat`
    times with weight 1 / repeat."""
    centre, size = np.array([0.5, 0.5, 4.0]), 0.5
    vol = ScoreVolume((ObjectClass("crate", size, size),), CAM, config,
                      up=np.array([0.0, -1.0, 0.0]))
    for k, T in enumerate(POSES):
        d, mask = _box_scene(T, centre, size)
        scores = np.where(mask, 0.9, 0.0).astype(np.float32)[:, :, None]
        for r in range(repeat):
            vol.add(scores, d, T, repeat * k + r, weight=1.0 / repeat, baseline_m=baseline_m)
    return vol


def test_every_frame_votes_with_its_share_of_a_view() -> None:
    """Frames weighed keyframes / frames sum to the same vote as the keyframes alone, so the
    threshold keeps its unit (full views); more frames support the detection."""
    cfg = DetectionConfig(voxel_m=0.05, threshold=1.0, min_frames=3)
    (one,), (three,) = _box_volume(cfg).detect(), _box_volume(cfg, repeat=3).detect()
    assert three.score == pytest.approx(one.score, rel=1e-9)
    assert np.allclose(three.position, one.position)
    assert (one.frames, three.frames) == (len(POSES), 3 * len(POSES))


def test_votes_spread_along_the_ray_by_the_stereo_depth_uncertainty() -> None:
    """disparity_sigma_px spreads each vote over +-2 sigma_z along its ray (sigma_z = z^2
    sigma_d / (f b): 0.088 m at the box's front face 3.75 m away, f 160 px, b 0.5 m, 0.5 px):
    the vote's total and its mean depth stay, its spread in depth grows by sigma_z."""
    base = DetectionConfig(voxel_m=0.02, threshold=1.0, min_frames=3)
    wide = DetectionConfig(voxel_m=0.02, threshold=1.0, min_frames=3, disparity_sigma_px=0.5)
    p0, v0 = _box_volume(base, baseline_m=0.5).volume(0)
    p1, v1 = _box_volume(wide, baseline_m=0.5).volume(0)
    assert v1.sum() == pytest.approx(v0.sum(), rel=1e-9)
    z0, z1 = np.average(p0[:, 2], weights=v0), np.average(p1[:, 2], weights=v1)
    assert abs(z1 - z0) < 0.01
    var0 = np.average((p0[:, 2] - z0) ** 2, weights=v0)
    var1 = np.average((p1[:, 2] - z1) ** 2, weights=v1)
    sigma_z = 3.75**2 * 0.5 / (160.0 * 0.5)
    assert np.sqrt(var1 - var0) == pytest.approx(sigma_z, rel=0.15)
    # without a baseline (depth not from stereo) nothing is spread
    p2, v2 = _box_volume(wide).volume(0)
    assert np.array_equal(p2, p0) and np.allclose(v2, v0)
    (det,) = _box_volume(wide, baseline_m=0.5).detect()
    assert np.linalg.norm(det.position - np.array([0.5, 0.5, 4.0])) < 0.1


def test_detection_config_rejects_bad_frames_and_sigma() -> None:
    with pytest.raises(ConfigError, match="frames must be"):
        DetectionConfig(frames="every")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="disparity_sigma_px"):
        DetectionConfig(disparity_sigma_px=-0.1)


def test_overlapping_detections_of_any_class_keep_only_the_best() -> None:
    from backend.dense.scores import Detection, _one_object_per_place

    classes = (ObjectClass("bollard", 0.3, 1.0), ObjectClass("cabinet", 1.0, 1.6))
    up = np.array([0.0, -1.0, 0.0])

    def det(c: int, x: float, y: float, score: float) -> Detection:
        return Detection(c, classes[c].name, np.array([x, y, 5.0]), score, 5)

    dets = [det(1, 0.0, 0.0, 9.0),  # a cabinet
            det(0, 0.55, 0.0, 2.0),  # a ghost bollard inside it (boxes overlap: < 0.65 m)
            det(1, 0.9, 0.0, 1.0),  # a second cabinet 0.9 m away (< 1.0 m)
            det(0, 0.7, 0.0, 1.5),  # a bollard just beside it: kept
            det(0, 0.0, -1.4, 1.2)]  # a bollard 1.4 m above its centre (> 1.3 m): kept
    kept = _one_object_per_place(dets, classes, up)
    assert [(d.class_name, float(d.position[0]), float(d.position[1])) for d in kept] == [
        ("cabinet", 0.0, 0.0), ("bollard", 0.7, 0.0), ("bollard", 0.0, -1.4)]


def test_score_volume_rejects_wrong_shapes_and_empty() -> None:
    vol = ScoreVolume((ObjectClass("a"),), CAM)
    with pytest.raises(FabslamError, match="empty"):
        vol.detect()
    with pytest.raises(FabslamError, match="scores are"):
        vol.add(np.zeros((10, 10, 1)), np.zeros((CAM.height, CAM.width)), np.eye(4), 0)


def _score_folder(root: Path, n: int, shape=(CAM.height, CAM.width, 3)) -> Path:
    root.mkdir()
    for k in range(n):
        cv2.imwrite(str(root / f"{k:06d}.png"), np.zeros(shape, np.uint8))
    return root


def test_score_folder_layout_and_errors(tmp_path: Path) -> None:
    folder = _score_folder(tmp_path / "s", 3)
    (folder / "classes.txt").write_text("bollard 0.3 1.0\nbin 0.7\ncabinet 1 1.6\n")
    sf = read_score_folder(folder, 3)
    assert [c.name for c in sf.classes] == ["bollard", "bin", "cabinet"]
    assert sf.classes[1].height_m == 0.7
    img = np.zeros((CAM.height, CAM.width, 3), np.uint8)
    img[5, 7] = (10, 20, 255)  # BGR on disk: R (class 0) = 255, B (class 2) = 10
    cv2.imwrite(str(folder / "000001.png"), img)
    s = sf.read(1, CAM.height, CAM.width)
    assert s.shape == (CAM.height, CAM.width, 3)
    assert s[5, 7].tolist() == pytest.approx([1.0, 20 / 255, 10 / 255])
    with pytest.raises(DatasetError, match=r"2 score file\(s\) for 3 frames"):
        read_score_folder(_score_folder(tmp_path / "few", 2), 3)
    with pytest.raises(DatasetError, match="000000.png: score image is 8x4"):
        read_score_folder(_score_folder(tmp_path / "small", 1, (4, 8, 3)), 1).read(
            0, CAM.height, CAM.width)
    (folder / "classes.txt").write_text("bollard x\n")
    with pytest.raises(DatasetError, match="classes.txt:1"):
        read_score_folder(folder, 3)
    # two classes in an RGB image: the third channel is unused
    (folder / "classes.txt").write_text("a\nb\n")
    assert read_score_folder(folder, 3).read(1, CAM.height, CAM.width).shape[2] == 2
    npy = tmp_path / "npy"
    npy.mkdir()
    for k in range(2):
        np.save(npy / f"{k:06d}.npy", np.zeros((CAM.height, CAM.width, 2), np.float32))
    (npy / "classes.txt").write_text("a 1\nb 1\nc 1\n")
    with pytest.raises(DatasetError, match="000001.npy: 2 score channel"):
        read_score_folder(npy, 2).read(1, CAM.height, CAM.width)
    with pytest.raises(DatasetError, match="not found"):
        read_score_folder(tmp_path / "missing", 3)


def test_ply_files_open_in_open3d(tmp_path: Path) -> None:
    import open3d as o3d

    cfg = FusionConfig(voxel_m=0.1, depth_max_m=10.0)
    fusion = TsdfFusion(CAM, cfg)
    for T in POSES[:2]:
        fusion.integrate(_scene_depth(T), np.full((CAM.height, CAM.width), 200, np.uint8), T)
    cloud, mesh = fusion.cloud(), fusion.mesh()
    write_ply_cloud(tmp_path / "c.ply", cloud)
    write_ply_mesh(tmp_path / "m.ply", mesh)
    pc = o3d.io.read_point_cloud(str(tmp_path / "c.ply"))
    assert np.allclose(np.asarray(pc.points), cloud.points, atol=1e-5)
    assert np.allclose(np.asarray(pc.colors), 200 / 255, atol=1e-6)
    m = o3d.io.read_triangle_mesh(str(tmp_path / "m.ply"))
    assert np.array_equal(np.asarray(m.triangles), mesh.triangles)


def test_backproject_inverts_the_projection() -> None:
    T = _pose(0.7)
    d = _scene_depth(T)
    p, _ = backproject(d, CAM, T, 100.0)
    pc = p - T[:3, 3]
    u = CAM.fx * pc[:, 0] / pc[:, 2] + CAM.cx
    assert u.min() == pytest.approx(0.0, abs=1e-6) and u.max() == pytest.approx(CAM.width - 1)


# --- the town's opt-in objects and the command line -------------------------------------

TOWN = {"blocks": 3, "texture_px_per_m": 5.0, "n_frames": 16, "width": 480, "height": 144,
        "n_sessions": 1, "movers_per_session": 0}


def test_objects_are_opt_in_and_leave_the_town_unchanged() -> None:
    from sequences.synthetic.config import TownConfig
    from sequences.synthetic.town import KIND_OBJECT, build_town

    plain = TownConfig(**TOWN)
    assert "objects_per_class" not in plain.to_dict()
    with_obj = TownConfig(objects_per_class=4, **TOWN)
    assert TownConfig.from_dict(with_obj.to_dict()) == with_obj
    a, b = build_town(plain), build_town(with_obj)
    n = len(a.planes)
    assert np.array_equal(a.planes.p0, b.planes.p0[:n])
    assert np.array_equal(a.planes.texture, b.planes.texture[:n])
    assert (b.planes.kind[n:] == KIND_OBJECT).all() and len(b.planes) == n + 4 * 12
    assert len(b.objects) == 12 and a.objects == ()


@pytest.fixture(scope="module")
def town(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from sequences.synthetic.generate import TownConfig, generate_town

    return generate_town(tmp_path_factory.mktemp("dense") / "town",
                         TownConfig(objects_per_class=8, **TOWN))


def test_town_writes_scores_and_truth(town: Path) -> None:
    meta = json.loads((town / "synth.json").read_text())
    items = meta["objects"]["items"]
    assert len(items) == 24 and {o["class"] for o in items} == {"bollard", "bin", "cabinet"}
    sf = read_score_folder(town / "scores" / "00", TOWN["n_frames"])
    assert [c.name for c in sf.classes] == ["bollard", "bin", "cabinet"]
    s = sf.read(0, TOWN["height"], TOWN["width"])
    assert s.shape == (TOWN["height"], TOWN["width"], 3) and s.min() >= 0 and s.max() <= 1


@pytest.mark.slow
def test_cli_run_cloud_and_objects(town: Path, tmp_path: Path) -> None:
    import open3d as o3d

    from fabslam.cli.main import main

    out = tmp_path / "run"
    rc = main(["-q", "run", str(town / "sequences" / "00"), "--out", str(out), "--no-loops",
               "--cloud", "--mesh", "--depth", "exact", "--voxel", "0.1",
               "--scores", str(town / "scores" / "00")])
    assert rc == 0
    for name in ("cloud.ply", "mesh.ply", "objects.json", "plots/cloud.png"):
        assert (out / name).is_file(), name
    report = json.loads((out / "report.json").read_text())
    assert report["dense"]["keyframes_fused"] >= 3
    assert len(o3d.io.read_point_cloud(str(out / "cloud.ply")).points) == \
        report["dense"]["components"][0]["points"]
    objs = json.loads((out / "objects.json").read_text())
    assert [c["name"] for c in objs["classes"]] == ["bollard", "bin", "cabinet"]


@pytest.mark.slow
def test_cli_export_cloud_of_a_map(town: Path, tmp_path: Path) -> None:
    """`export MAP --cloud` fuses every session of a map along its optimised poses (the
    path `run --cloud` does not take: keyframes read back from the map folder)."""
    import open3d as o3d

    from fabslam.cli.main import main

    mapdir, out, vocab = tmp_path / "map", tmp_path / "export", tmp_path / "v.npz"
    assert main(["-q", "vocab", "train", str(town / "sequences" / "00" / "image_0"), "--out",
                 str(vocab), "--words", "200", "--features", "300"]) == 0
    assert main(["-q", "run", str(town / "sequences" / "00"), "--map", str(mapdir),
                 "--vocab", str(vocab), "--no-loops"]) == 0
    assert main(["-q", "export", str(mapdir), "--out", str(out), "--cloud", "--depth",
                 "exact", "--voxel", "0.1"]) == 0
    for name in ("cloud.ply", "plots/cloud.png", "report.json"):
        assert (out / name).is_file(), name
    dense = json.loads((out / "report.json").read_text())["dense"]
    assert dense["keyframes_fused"] >= 3
    points = len(o3d.io.read_point_cloud(str(out / "cloud.ply")).points)
    assert points > 1000 and points == sum(c["points"] for c in dense["components"])


@pytest.mark.slow
def test_cli_export_cloud_of_a_two_session_map_in_the_common_frame(town: Path,
                                                                   tmp_path: Path) -> None:
    """Two runs into one map (the drive's first 10 frames, then all 16), joined by their
    closures: `export --cloud` fuses both sessions' keyframes into one volume along the map's
    optimised poses, in the first session's frame. The second session drives over the first
    one's street, so its keyframes add a surface where the first one's is: no doubled one."""
    import open3d as o3d
    from scipy.spatial import cKDTree

    from fabslam.cli.main import main

    mapdir, vocab = tmp_path / "map", tmp_path / "v.npz"
    seq = str(town / "sequences" / "00")
    assert main(["-q", "vocab", "train", str(town / "sequences" / "00" / "image_0"), "--out",
                 str(vocab), "--words", "200", "--features", "300"]) == 0
    assert main(["-q", "run", seq, "--frames", "10", "--map", str(mapdir), "--vocab",
                 str(vocab)]) == 0
    assert main(["-q", "export", str(mapdir), "--out", str(tmp_path / "one"), "--cloud",
                 "--depth", "exact", "--voxel", "0.1"]) == 0
    assert main(["-q", "run", seq, "--map", str(mapdir)]) == 0
    assert main(["-q", "export", str(mapdir), "--out", str(tmp_path / "two"), "--cloud",
                 "--depth", "exact", "--voxel", "0.1"]) == 0
    rep = json.loads((tmp_path / "two" / "report.json").read_text())
    assert rep["components"] == [[0, 1]]
    dense = rep["dense"]
    assert [c["sessions"] for c in dense["components"]] == [[0, 1]]
    assert not (tmp_path / "two" / "cloud_1.ply").exists()
    one = np.asarray(o3d.io.read_point_cloud(str(tmp_path / "one" / "cloud.ply")).points)
    two = np.asarray(o3d.io.read_point_cloud(str(tmp_path / "two" / "cloud.ply")).points)
    # the first session's surface is in the merged cloud where it was (same frame) ...
    d, _ = cKDTree(two).query(one)
    assert np.median(d) < 0.05 and np.mean(d < 0.2) > 0.95
    # ... and the second's lies on the true surface too (the map's frame is the first
    # session's first keyframe, the ground truth's origin): a session fused off its place
    # would put a second surface beside the first
    from backend.dense.evaluate import fscore, truth_samples
    from fabslam.app.dense import _read_exact_depth, exact_depth_paths
    from sequences import open_sequence

    s = open_sequence(town / "sequences" / "00")
    paths = exact_depth_paths(s)
    assert paths is not None and s.ground_truth is not None
    truth = truth_samples([_read_exact_depth(p, s) for p in paths], s.intrinsics,
                          s.ground_truth, 15.0, 0.03)
    p_one, p_two = (fscore(c, truth, 0.2)["precision"] for c in (one, two))
    assert p_two > 0.95 and p_two > p_one - 0.02, (p_one, p_two)


def test_every_frame_votes_along_its_pose(town: Path) -> None:
    """detection.frames 'all': every frame from the first keyframe on gets depth and votes
    (with its share of a view), only the keyframes are fused."""
    from fabslam.app.dense import DenseConfig, dense_run
    from sequences import open_sequence

    seq = open_sequence(town / "sequences" / "00")
    T = seq.ground_truth
    assert T is not None
    keyframes = np.arange(0, len(seq), 4)
    res = {}
    for frames in ("keyframes", "all"):
        cfg = DenseConfig(cloud=False, depth="exact", detection=DetectionConfig(frames=frames))
        res[frames] = dense_run(seq, T, keyframes, cfg, scores=town / "scores" / "00").report
    assert res["keyframes"]["frames_processed"] == len(keyframes)
    assert res["all"]["frames_processed"] == len(seq)
    assert res["all"]["keyframes_fused"] == len(keyframes)
    assert res["all"]["detection"]["frames"] == "all"


def test_report_times_each_step_per_frame_it_runs_on(town: Path) -> None:
    """Fusion runs on keyframes, depth and votes on every frame processed: each time in the
    report is divided by the count of its own frames (issue 12: the depth and score times of
    every voting frame were reported per keyframe, 4x too high here)."""
    from fabslam.app.dense import DenseConfig, dense_run
    from sequences import open_sequence

    seq = open_sequence(town / "sequences" / "00")
    T = seq.ground_truth
    assert T is not None
    keyframes = np.arange(0, len(seq), 4)
    rep = dense_run(seq, T, keyframes, DenseConfig(depth="exact"),
                    scores=town / "scores" / "00").report
    assert (rep["keyframes_fused"], rep["frames_processed"]) == (len(keyframes), len(seq))
    assert set(rep["ms_per_keyframe_fused"]) == {"fusion"}
    assert set(rep["ms_per_frame_processed"]) == {"depth", "scores"}
    assert "ms_per_keyframe" not in rep
    sec = rep["seconds"]
    # the report rounds seconds to 1 ms and per-frame times to 0.1 ms: both roundings allowed
    assert rep["ms_per_keyframe_fused"]["fusion"] == pytest.approx(
        1e3 * sec["fusion_s"] / len(keyframes), abs=0.05 + 0.5 / len(keyframes))
    for step in ("depth", "scores"):
        assert rep["ms_per_frame_processed"][step] == pytest.approx(
            1e3 * sec[f"{step}_s"] / len(seq), abs=0.05 + 0.5 / len(seq))


def test_cli_bad_dense_input(town: Path, tmp_path: Path, capsys) -> None:
    from fabslam.cli.main import main

    scores = _score_folder(tmp_path / "few", 3, (TOWN["height"], TOWN["width"], 3))
    rc = main(["-q", "run", str(town / "sequences" / "00"), "--out", str(tmp_path / "o"),
               "--no-loops", "--scores", str(scores)])
    assert rc == 1 and not (tmp_path / "o").exists()
    assert "3 score file(s) for 16 frames" in capsys.readouterr().err


def test_monocular_sequence_gives_no_cloud(tmp_path: Path) -> None:
    from fabslam.app.dense import DenseConfig, dense_run
    from sequences.base import Sequence

    paths = []
    for k in range(2):
        p = tmp_path / f"{k:06d}.png"
        cv2.imwrite(str(p), np.zeros((CAM.height, CAM.width), np.uint8))
        paths.append(p)
    seq = Sequence("mono", tmp_path, "folder", CAM, np.arange(2.0), tuple(paths))
    with pytest.raises(DatasetError, match="no dense cloud can be made"):
        dense_run(seq, np.stack([np.eye(4)] * 2), np.array([0, 1]), DenseConfig())


def _stereo_pair_with_step(fb: float, cam: PinholeCamera, z_fg: float, z_bg: float,
                           seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Left/right images of a textured background plane at z_bg with a fronto-parallel strip
    at z_fg in front of its middle (x in [-1, 1] m), and the left camera's exact depth."""
    rng = np.random.default_rng(seed)
    tex = cv2.GaussianBlur(rng.uniform(0, 255, (400, 1200)).astype(np.float32), (0, 0), 1.0)
    b = fb / cam.fx
    vv, uu = np.mgrid[0 : cam.height, 0 : cam.width].astype(np.float32)

    def render(x_cam: float) -> tuple[np.ndarray, np.ndarray]:
        x_fg = x_cam + (uu - cam.cx) * z_fg / cam.fx
        fg = np.abs(x_fg) <= 1.0
        z = np.where(fg, z_fg, z_bg).astype(np.float32)
        x = x_cam + (uu - cam.cx) * z / cam.fx
        y = (vv - cam.cy) * z / cam.fy
        # 50 texels per metre, the strip's texture offset from the background's
        mx = (x * 50.0 + 600.0 + np.where(fg, 37.0, 0.0)).astype(np.float32)
        my = (y * 50.0 + 200.0).astype(np.float32)
        return cv2.remap(tex, mx, my, cv2.INTER_LINEAR).astype(np.uint8), z

    left, depth = render(0.0)
    right, _ = render(b)
    return left, right, depth


def test_sgbm_edge_and_median_filters_remove_wrong_depths_at_a_step() -> None:
    from fabslam.core.camera import StereoCamera
    from vo_frontend.depth import SgbmConfig, StereoDepth

    cam = PinholeCamera(200.0, 200.0, 159.5, 59.5, 320, 120)
    stereo = StereoCamera(cam, 0.5)
    left, right, exact = _stereo_pair_with_step(stereo.fb, cam, 4.0, 8.0)
    wrong, mixed = {}, {}
    for name, cfg in (("off", SgbmConfig(edge_px=0.0, median=0)), ("edge", SgbmConfig(median=0)),
                      ("default", SgbmConfig())):
        d = StereoDepth(stereo, cfg)(left, right)
        ok = d > 0
        assert ok.mean() > 0.85  # (measured 0.90-0.91)
        wrong[name] = int((ok & (np.abs(d - exact) > 0.3)).sum())
        # depths more than 0.3 m from both planes: mixtures at the strip's edges
        mixed[name] = int((ok & (np.abs(d - 4.0) > 0.3) & (np.abs(d - 8.0) > 0.3)).sum())
    # measured: wrong 484 / 359 / 272, mixed 235 / 220 / 143 pixels of 38,400
    assert wrong["edge"] < 0.85 * wrong["off"]
    assert wrong["default"] < 0.7 * wrong["off"]
    assert mixed["default"] < 0.75 * mixed["off"]


def test_sgbm_config_rejects_bad_values() -> None:
    from vo_frontend.depth import SgbmConfig

    for kw in ({"mode": "fast"}, {"p1": 40, "p2": 32}, {"edge_px": -1.0}, {"edge_window": 4},
               {"median": 7}, {"block_size": 6}):
        with pytest.raises(ConfigError):
            SgbmConfig(**kw)  # type: ignore[arg-type]


def test_merged_sessions_doubled_surface_is_dropped_by_shared_support() -> None:
    """Issue 12's merged-precision bug: a session that sees a wall once from 12.3 m, 0.3 m too
    far (SGBM's far noise), keeps its wrong surface in a merge with a session that sees the
    wall exactly from 6 m six times: the voxels beyond the near views' truncation band are
    reached only by the far view (a doubled surface). Where frames of two sessions touched a
    block, `shared_support` extracts only voxels observed more than 1.5 times: the echo goes,
    while each session alone (one session: nothing changes) is extracted as before."""
    img = np.full((CAM.height, CAM.width), 100, np.uint8)
    rng = np.random.default_rng(12)
    near = [(_scene_depth(T), T) for T in POSES]
    T_far = np.eye(4)
    T_far[2, 3] = -6.0
    d_far = _scene_depth(T_far) + 0.3 + 0.02 * rng.standard_normal((CAM.height, CAM.width))
    far = [(np.where(np.isfinite(d_far), d_far, 0).astype(np.float32), T_far)]
    exact = [_scene_depth(T) for T in POSES] + [_scene_depth(T_far)]
    poses = np.array(POSES + [T_far])
    truth_near = truth_samples(exact[:-1], CAM, poses[:-1], 16.0, 0.02)
    truth_far = truth_samples(exact[-1:], CAM, poses[-1:], 16.0, 0.02)
    truth_both = truth_samples(exact, CAM, poses, 16.0, 0.02)

    def cloud(sessions: list[list], shared: bool) -> np.ndarray:
        f = TsdfFusion(CAM, FusionConfig(voxel_m=0.05, depth_max_m=16.0,
                                         shared_support=shared), 512)
        for s, frames in enumerate(sessions):
            for d, T in frames:
                f.integrate(d, img, T, session=s)
        return f.cloud().points

    def echo(p: np.ndarray) -> int:
        """Points of the wall's doubled surface 0.3 m behind it, where the near views see."""
        return int(np.sum((np.abs(p[:, 2] - WALL_Z - 0.3) < 0.05) & (np.abs(p[:, 0]) < 1.0)
                          & (p[:, 1] < 0.5)))

    alone = {}
    for shared in (False, True):
        alone[shared] = (cloud([near], shared), cloud([far], shared))
    def rows(p: np.ndarray) -> np.ndarray:  # (the volume's block order is the hash map's)
        return p[np.lexsort(p.T)]

    for a, b in zip(alone[False], alone[True], strict=True):
        assert np.array_equal(rows(a), rows(b))  # one session: extracted as before
    f_near = fscore(alone[True][0], truth_near, 0.1)
    f_far = fscore(alone[True][1], truth_far, 0.1)
    before = cloud([near, far], shared=False)
    after = cloud([near, far], shared=True)
    f_before, f_after = fscore(before, truth_both, 0.1), fscore(after, truth_both, 0.1)
    # the far session alone is its echo (6566 points of it here, precision 0.04 at 0.1 m),
    # the near one exact (precision 1.0)
    assert f_near["precision"] == 1.0 and f_far["precision"] < 0.05
    assert echo(alone[True][1]) > 6000
    # merged as before: the whole echo stays, precision 0.20 (measured 6566 points, 0.197)
    assert echo(before) == echo(alone[True][1])
    assert f_before["precision"] < 0.21
    # shared support: less than half of it is left (2759), precision 0.31, recall 0.68 -> 0.67
    assert echo(after) < 0.45 * echo(before)
    assert f_after["precision"] > 0.30 and f_after["recall"] > f_before["recall"] - 0.02
    assert f_after["fscore"] > f_before["fscore"] + 0.1
    # the same frames as one session: no block is shared, nothing is dropped
    assert np.array_equal(rows(cloud([near + far], shared=True)), rows(before))
