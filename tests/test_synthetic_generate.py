"""`generate_town` / `fabslam synth`: the files on disk, read back with the project's readers,
agree with the town's geometry, with each other and with the GPS and place truth."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pyproj
import pytest

from fabslam.cli.main import main
from fabslam.core.geometry import relative, transform_points
from fabslam.core.poses_io import read_kitti_poses, read_times
from sequences import open_sequence
from sequences.synthetic.generate import (
    DEPTH_SCALE,
    TownConfig,
    build_town,
    ensure_town,
    generate_town,
    plan_sessions,
)
from sequences.synthetic.gps import nmea_checksum
from sequences.synthetic.render import scene_planes

CONFIG = TownConfig(blocks=3, texture_px_per_m=5.0, n_frames=300, width=160, height=48,
                    movers_per_session=2, changed_facades=2)
TINY = TownConfig(blocks=3, texture_px_per_m=5.0, n_frames=5, width=160, height=48)


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return generate_town(tmp_path_factory.mktemp("synth") / "town", CONFIG)


@pytest.fixture(scope="module")
def meta(root: Path) -> dict:
    return json.loads((root / "synth.json").read_text())


def _read_depth(path: Path) -> np.ndarray:
    return cv2.imread(str(path), cv2.IMREAD_UNCHANGED).astype(np.float64) / DEPTH_SCALE


def _bilinear(img: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    return cv2.remap(img.astype(np.float32), u.astype(np.float32)[None],
                     v.astype(np.float32)[None], cv2.INTER_LINEAR)[0]


def test_layout_is_complete(root: Path, meta: dict) -> None:
    for s in ("00", "01"):
        seq = root / "sequences" / s
        assert len(list((seq / "image_0").glob("*.png"))) == CONFIG.n_frames
        assert len(list((seq / "image_1").glob("*.png"))) == CONFIG.n_frames
        assert len(list((root / "depth" / s).glob("*.png"))) == CONFIG.n_frames
        for f in (seq / "calib.txt", seq / "times.txt", root / "poses" / f"{s}.txt",
                  root / "world_poses" / f"{s}.txt", root / "gps" / f"{s}_enu.csv",
                  root / "gps" / f"{s}_gga.nmea"):
            assert f.is_file(), f
    for f in ("gps/truth.json", "places/index.csv", "places/pairs.csv", "places/truth.npy"):
        assert (root / f).is_file(), f
    assert TownConfig.from_dict(meta["config"]) == CONFIG
    assert [s["name"] for s in meta["sessions"]] == ["00", "01"]
    assert [s["first_global_index"] for s in meta["sessions"]] == [0, CONFIG.n_frames]


def test_kitti_reader_reads_a_session_unchanged(root: Path) -> None:
    seq = open_sequence(root / "sequences" / "01", fmt="synthetic")
    assert len(seq) == CONFIG.n_frames and seq.is_stereo
    assert seq.camera.baseline_m == pytest.approx(CONFIG.baseline_m)
    assert seq.intrinsics.fx == pytest.approx(CONFIG.focal_px)
    assert (seq.intrinsics.width, seq.intrinsics.height) == (CONFIG.width, CONFIG.height)
    np.testing.assert_allclose(seq.timestamps, np.arange(CONFIG.n_frames) / 10.0)
    np.testing.assert_allclose(seq.ground_truth, read_kitti_poses(root / "poses" / "01.txt"),
                               atol=1e-9)
    np.testing.assert_array_equal(seq.ground_truth[0], np.eye(4))
    frame = seq[7]
    assert frame.left.shape == (CONFIG.height, CONFIG.width) and frame.right is not None


def test_local_poses_are_world_poses_relative_to_frame_0(root: Path) -> None:
    for s in ("00", "01"):
        world = read_kitti_poses(root / "world_poses" / f"{s}.txt")
        local = read_kitti_poses(root / "poses" / f"{s}.txt")
        np.testing.assert_allclose(local, relative(world[0], world), atol=1e-7)
    w0 = read_kitti_poses(root / "world_poses" / "00.txt")
    w1 = read_kitti_poses(root / "world_poses" / "01.txt")
    assert np.linalg.norm(w0[0, :3, 3] - w1[0, :3, 3]) > 30.0
    # a level camera: its y axis points down the town's z
    np.testing.assert_allclose(w0[:, :3, 1], np.tile([0.0, 0.0, -1.0], (len(w0), 1)), atol=1e-9)


def test_depth_back_projects_onto_the_town_surfaces(root: Path) -> None:
    town = build_town(CONFIG)
    plans = plan_sessions(town)
    for s, plan in zip(("00", "01"), plans, strict=True):
        cam = open_sequence(root / "sequences" / s).intrinsics
        world = read_kitti_poses(root / "world_poses" / f"{s}.txt")
        for k in (0, 150, 299):
            depth = _read_depth(root / "depth" / s / f"{k:06d}.png")
            vv, uu = np.nonzero(depth > 0)
            assert len(vv) > 0.5 * depth.size
            p_cam = cam.backproject(np.stack([uu, vv], 1).astype(float), depth[vv, uu])
            p = p_cam @ world[k][:3, :3].T + world[k][:3, 3]
            planes = scene_planes(town, plan.conditions, float(plan.t[k]))
            dist = np.abs(p[:, 2])
            a, b = planes.p0[None], planes.p1[None]
            e = (b - a) / np.linalg.norm(b - a, axis=2, keepdims=True)
            rel = p[:, None, :2] - a
            along = (rel * e).sum(2)
            across = np.abs(rel[..., 0] * e[..., 1] - rel[..., 1] * e[..., 0])
            length = np.linalg.norm(b - a, axis=2)
            inside = (along > -1e-2) & (along < length + 1e-2) & (p[:, None, 2] > -1e-2) & (
                p[:, None, 2] < planes.height[None] + 1e-2)
            dist = np.minimum(dist, np.where(inside, across, np.inf).min(1))
            # depth is stored in 1/256 m: a point is off by at most half a step along its ray
            assert dist.max() < 4e-3, (s, k, dist.max())


def test_right_image_is_the_left_shifted_by_fb_over_z(root: Path) -> None:
    seq = open_sequence(root / "sequences" / "00")
    fb = seq.camera.fb
    errs, control = [], []
    for k in (10, 120, 250):
        f = seq[k]
        depth = _read_depth(root / "depth" / "00" / f"{k:06d}.png")
        vv, uu = np.nonzero(depth > 2.0)
        d = fb / depth[vv, uu]
        ok = uu - d > 1
        left = f.left[vv[ok], uu[ok]].astype(float)
        right = _bilinear(f.right, uu[ok] - d[ok], vv[ok])
        errs.append(np.median(np.abs(left - right)))
        control.append(np.median(np.abs(left - _bilinear(f.right, uu[ok] - d[ok] + 1.5,
                                                            vv[ok]))))
    assert max(errs) < 4.0, errs
    assert min(control) > 1.5 * max(errs)


def test_next_frame_is_predicted_by_depth_calib_and_poses(root: Path) -> None:
    seq = open_sequence(root / "sequences" / "00")
    cam = seq.intrinsics
    errs, control = [], []
    for k in (5, 100, 200):
        a, b = seq[k], seq[k + 1]
        depth = _read_depth(root / "depth" / "00" / f"{k:06d}.png")
        vv, uu = np.nonzero(depth > 2.0)
        p = cam.backproject(np.stack([uu, vv], 1).astype(float), depth[vv, uu])
        T_b_a = relative(seq.ground_truth[k + 1], seq.ground_truth[k])
        q = transform_points(T_b_a, p)
        front = q[:, 2] > 1.0
        uv = cam.project(q[front])
        inside = (uv[:, 0] > 1) & (uv[:, 0] < cam.width - 2) & (uv[:, 1] > 1) & (
            uv[:, 1] < cam.height - 2)
        src = a.left[vv[front][inside], uu[front][inside]].astype(float)
        dst = _bilinear(b.left, uv[inside, 0], uv[inside, 1])
        errs.append(np.median(np.abs(src - dst)))
        control.append(np.median(np.abs(src - _bilinear(b.left, uv[inside, 0] + 1.5,
                                                         uv[inside, 1]))))
    assert max(errs) < 5.0, errs
    assert min(control) > 1.5 * max(errs)


def _parse_gga(path: Path) -> list[tuple[float, int, float | None, float | None, float | None]]:
    out = []
    for line in path.read_text().splitlines():
        assert line.startswith("$GPGGA,")
        body, cs = line[1:].split("*")
        assert nmea_checksum(body) == cs
        f = body.split(",")
        hh, mm, ss = int(f[1][:2]), int(f[1][2:4]), float(f[1][4:])
        tod = hh * 3600 + mm * 60 + ss
        quality = int(f[6])
        if quality == 0:
            out.append((tod, 0, None, None, None))
            continue
        lat = int(f[2][:2]) + float(f[2][2:]) / 60.0
        lon = int(f[4][:3]) + float(f[4][3:]) / 60.0
        lat = -lat if f[3] == "S" else lat
        lon = -lon if f[5] == "W" else lon
        out.append((tod, quality, lat, lon, float(f[9])))
    return out


def test_gps_csv_and_nmea_parse_back_to_the_truth(root: Path) -> None:
    truth = json.loads((root / "gps" / "truth.json").read_text())
    T_enu_town = np.array(truth["T_enu_town"])
    tr = pyproj.Transformer.from_pipeline(truth["enu_pipeline"])
    sigma = truth["sigma_m"]["horizontal"]
    for sess in truth["sessions"]:
        s = sess["session"]
        csv = np.loadtxt(root / "gps" / f"{s}_enu.csv", delimiter=",", skiprows=1, ndmin=2)
        gga = _parse_gga(root / "gps" / f"{s}_gga.nmea")
        assert len(gga) == sess["epochs"] and len(csv) == sess["fixes"]
        fixes = [g for g in gga if g[1] == 1]
        assert len(fixes) == len(csv)
        np.testing.assert_allclose([g[0] for g in fixes], csv[:, 0] % 86400.0, atol=1e-3)
        e, n, u = tr.transform([g[3] for g in fixes], [g[2] for g in fixes],
                               [g[4] for g in fixes])
        np.testing.assert_allclose(np.stack([e, n, u], 1), csv[:, 1:], atol=2e-3)
        # against the ground truth, with the true clock offset and ENU <- town transform
        t_seq = csv[:, 0] - sess["time_offset_s"]
        assert t_seq.min() >= 0.0 and t_seq.max() <= CONFIG.n_frames / 10.0
        world = read_kitti_poses(root / "world_poses" / f"{s}.txt")
        times = read_times(root / "sequences" / s / "times.txt")
        p = np.stack([np.interp(t_seq, times, world[:, i, 3]) for i in range(3)], 1)
        p_enu = transform_points(T_enu_town, p)
        res = np.linalg.norm((csv[:, 1:] - p_enu)[:, :2], axis=1)
        outlier = np.isin(csv[:, 0], sess["outlier_receiver_times"])
        assert res[~outlier].max() < 6 * sigma + 2.0
        assert np.all(res[outlier] > 5.0)
        assert 0.3 * sigma < np.median(res[~outlier]) < 3 * sigma


def test_places_truth_is_symmetric_and_has_cross_session_revisits(root: Path,
                                                                  meta: dict) -> None:
    m = np.load(root / "places" / "truth.npy")
    n = 2 * CONFIG.n_frames
    assert m.shape == (n, n) and m.dtype == np.uint8
    np.testing.assert_array_equal(m, m.T)
    assert np.all(np.diag(m) == 1)
    cross = m[: CONFIG.n_frames, CONFIG.n_frames :]
    assert (cross == 2).sum() > 100
    assert not np.any(cross == 1)
    pairs = np.loadtxt(root / "places" / "pairs.csv", delimiter=",", skiprows=1, ndmin=2)
    i, j = pairs[:, 0].astype(int), pairs[:, 1].astype(int)
    assert np.all(i < j)
    np.testing.assert_array_equal(m[i, j], np.where(pairs[:, 8] == 1, 2, 1))
    assert (m > 0).sum() == 2 * len(pairs) + n
    assert np.all(pairs[:, 6] < 6.0) and np.all(pairs[:, 7] < 35.0)
    assert meta["places"]["cross_session_pairs"] == int((cross == 2).sum())
    index = (root / "places" / "index.csv").read_text().splitlines()
    assert len(index) == n + 1
    g, s, k, _, image = index[1 + CONFIG.n_frames + 3].split(",")[:5]
    assert (g, s, k) == (str(CONFIG.n_frames + 3), "01", "3")
    assert (root / image).is_file()


def _files(d: Path) -> dict[str, bytes]:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


def test_same_seed_gives_byte_identical_files_and_another_seed_differs(tmp_path: Path) -> None:
    a = _files(generate_town(tmp_path / "a", TINY, workers=2))
    b = _files(generate_town(tmp_path / "b", TINY, workers=1))
    assert a.keys() == b.keys() and len(a) > 40
    assert all(a[k] == b[k] for k in a)
    c = _files(generate_town(tmp_path / "c", TownConfig.from_dict({**TINY.to_dict(),
                                                                   "seed": 1})))
    images = [k for k in a if k.endswith(".png")]
    assert all(a[k] != c[k] for k in images)


def test_interrupted_generation_leaves_no_folder(tmp_path: Path) -> None:
    def stop(done: int, total: int, message: str = "") -> None:
        if done == 3:
            raise RuntimeError("interrupted")

    with pytest.raises(RuntimeError, match="interrupted"):
        generate_town(tmp_path / "town", TINY, progress=stop)
    assert list(tmp_path.iterdir()) == []


def test_ensure_town_reuses_a_matching_folder_and_regenerates_otherwise(tmp_path: Path) -> None:
    out = tmp_path / "town"
    calls: list[tuple[int, int]] = []
    ensure_town(out, TINY, progress=lambda d, t, m="": calls.append((d, t)))
    total = 2 * TINY.n_frames
    assert [d for d, _ in calls] == [0, 0, *range(1, total + 1)]
    assert all(t == total for _, t in calls)
    (out / "keep").write_text("x")
    stamp = (out / "synth.json").stat().st_mtime_ns
    n_calls = len(calls)
    assert ensure_town(out, TINY, progress=lambda d, t, m="": calls.append((d, t))) == out
    assert len(calls) == n_calls and (out / "keep").exists()
    assert (out / "synth.json").stat().st_mtime_ns == stamp
    other = TownConfig.from_dict({**TINY.to_dict(), "n_frames": 3})
    ensure_town(out, other)
    assert not (out / "keep").exists()
    assert json.loads((out / "synth.json").read_text())["config"] == other.to_dict()


@pytest.mark.parametrize(
    "argv",
    [["--frames", "-5"], ["--frames", "0"], ["--sessions", "0"], ["--bogus"], ["--seed", "x"]],
)
def test_cli_bad_arguments_exit_2(tmp_path: Path, argv: list[str],
                                  capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["synth", "--out", str(tmp_path / "t"), *argv])
    assert exc.value.code == 2
    assert "error:" in capsys.readouterr().err
    assert not (tmp_path / "t").exists()


def test_cli_generates_and_reports(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "t"
    assert main(["-q", "synth", "--out", str(out), "--frames", "4", "--width", "64",
                 "--height", "24", "--no-depth", "--movers", "1", "--blocks", "3"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["sessions"] == ["00", "01"] and summary["frames_per_session"] == 4
    assert not (out / "depth").exists()
    assert len(list((out / "sequences" / "01" / "image_1").glob("*.png"))) == 4
    assert main(["synth", "--out", str(tmp_path / "u"), "--width", "8"]) == 1
    assert "width" in capsys.readouterr().err
    assert main(["synth", "--out", str(tmp_path / "u"), "--blocks", "2"]) == 1
    assert "blocks" in capsys.readouterr().err
