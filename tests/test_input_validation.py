"""Inputs validated at the edge: values that once gave a silent wrong answer, a hang or a
traceback now raise a FabslamError naming the file (and line) or the undetermined freedom."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest

from appearance.evaluation import load_truth
from backend.evaluation.metrics import umeyama, umeyama_2d
from backend.gps.align import MAX_OFFSETS, align_gps, offset_grid
from backend.gps.readers import GpsFixes
from backend.graph.g2o import load_g2o
from backend.graph.optimize import OptimizeConfig, optimize
from fabslam.core.camera import PinholeCamera, StereoCamera
from fabslam.core.errors import (
    CalibrationError,
    DatasetError,
    EvaluationError,
    GpsError,
    GraphError,
    TrajectoryError,
)
from fabslam.core.poses_io import read_kitti_poses, read_times, read_tum

EDGE_INFO = "100 0 0 0 0 0 100 0 0 0 0 100 0 0 0 400 0 0 400 0 400"


def test_regression_umeyama_on_infinities_raises_instead_of_hanging() -> None:
    """np.linalg.svd on a matrix of infinities never returned (one 1e308 translation)."""
    rng = np.random.default_rng(0)
    a = rng.normal(size=(20, 3))
    for bad in (1e308, np.inf, np.nan, 2e9):
        b = a.copy()
        b[4, 1] = bad
        with pytest.raises(EvaluationError, match="point 4"):
            umeyama(b, a, False)
        with pytest.raises(EvaluationError, match="destination point 4"):
            umeyama(a, b, False)


def test_degenerate_alignments_name_the_undetermined_freedom(caplog) -> None:
    same = np.tile([[3.0, 4.0, 5.0]], (10, 1))
    line = np.outer(np.arange(10.0), [1.0, 2.0, 0.5])
    rng = np.random.default_rng(1)
    cloud = rng.normal(size=(10, 3))
    with pytest.raises(EvaluationError, match=r"same point.*all 3 rotational degrees"):
        umeyama(cloud, same, False)
    with pytest.raises(EvaluationError, match=r"1 rotational degree of freedom"):
        umeyama_2d(same[:, :2], cloud[:, :2])
    with caplog.at_level(logging.WARNING):
        R, t, _ = umeyama(line, line + [1.0, 0.0, 0.0], False)
    assert "lie on one line" in caplog.text and "1 degree of freedom" in caplog.text
    np.testing.assert_allclose(R @ line[3] + t, line[3] + [1.0, 0.0, 0.0], atol=1e-9)
    # A large but real offset (UTM coordinates) is not degenerate.
    utm = cloud * 50 + [4.5e5, 5.4e6, 100.0]
    R, t, _ = umeyama(utm, utm, False)
    np.testing.assert_allclose(R, np.eye(3), atol=1e-8)


def test_regression_gps_all_fixes_identical_or_on_a_line_is_an_error() -> None:
    """GPS logs with every fix equal, or on one line, gave an alignment and an RMSE."""
    t = np.arange(40.0)
    traj = np.column_stack([10 * np.sin(t / 8), 0.1 * t, 10 * np.cos(t / 8)])
    same = GpsFixes(t, np.tile([[1.0, 2.0, 0.0]], (40, 1)), source="same.csv")
    line = GpsFixes(t, np.outer(t, [1.0, 1.0, 0.0]), source="line.csv")
    with pytest.raises(GpsError, match="same.csv is nearly a straight line"):
        align_gps(t, traj, same, mode="3d")
    with pytest.raises(GpsError, match="line.csv is nearly a straight line"):
        align_gps(t, traj, line, mode="3d")
    with pytest.raises(EvaluationError, match="same point"):
        align_gps(t, traj, same, mode="2d", up_w=np.array([0.0, 1.0, 0.0]))


def test_regression_gps_fix_of_1e308_is_refused_at_the_reader() -> None:
    p = np.zeros((5, 3))
    p[2, 0] = 1e308
    with pytest.raises(GpsError, match=r"log.csv: GPS fix 2 is at 1e\+308 m"):
        GpsFixes(np.arange(5.0), p, source="log.csv")
    with pytest.raises(GpsError, match="beyond 1e\\+10 s"):
        GpsFixes(np.array([0.0, 1e308]), np.zeros((2, 3)), source="log.csv")


def test_regression_offset_search_is_bounded_before_allocating() -> None:
    """--gps-offsets -1e6 1e6 1e-5 tried to allocate 1.46 TiB."""
    with pytest.raises(GpsError, match=f"more than {MAX_OFFSETS}"):
        offset_grid(-1e6, 1e6, 1e-5)
    with pytest.raises(GpsError, match="finite"):
        offset_grid(0.0, np.inf, 0.1)
    np.testing.assert_allclose(offset_grid(-0.2, 0.2, 0.1), [-0.2, -0.1, 0.0, 0.1])


def test_regression_focal_length_of_1e308_is_a_calibration_error() -> None:
    """fx = 1e308 lost every frame and reported an ATE for the identity trajectory."""
    with pytest.raises(CalibrationError, match="focal length"):
        PinholeCamera(1e308, 1e308, 320.0, 240.0, 640, 480)
    with pytest.raises(CalibrationError, match="principal point"):
        PinholeCamera(500.0, 500.0, 1e9, 240.0, 640, 480)
    cam = PinholeCamera(718.856, 718.856, 607.19, 185.22, 1241, 376)  # KITTI 00
    with pytest.raises(CalibrationError, match="baseline"):
        StereoCamera(cam, 1e308)
    assert StereoCamera(cam, 0.537).fb == pytest.approx(718.856 * 0.537)


def test_regression_kitti_calib_with_huge_focal_names_the_file(tmp_path: Path) -> None:
    from sequences import open_sequence

    seq = tmp_path / "00"
    (seq / "image_0").mkdir(parents=True)
    import cv2

    cv2.imwrite(str(seq / "image_0" / "000000.png"), np.zeros((48, 64), np.uint8))
    (seq / "calib.txt").write_text("P0: 1e308 0 32 0 0 1e308 24 0 0 0 1 0\n")
    with pytest.raises(CalibrationError, match="calib.txt: .*focal length"):
        open_sequence(seq)


def test_regression_pose_files_refuse_huge_values_naming_the_line(tmp_path: Path) -> None:
    kitti = tmp_path / "est.txt"
    kitti.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 1e308 0 1 0 0 0 0 1 0\n")
    with pytest.raises(TrajectoryError, match=r"est.txt:2: position 1e\+308 m"):
        read_kitti_poses(kitti)
    tum = tmp_path / "est.tum"
    tum.write_text("0 0 0 0 0 0 0 1\n1e308 0 0 0 0 0 0 1\n")
    with pytest.raises(TrajectoryError, match=r"est.tum:2: timestamp 1e\+308 s"):
        read_tum(tum)
    times = tmp_path / "times.txt"
    times.write_text("0\n1e308\n")
    with pytest.raises(TrajectoryError, match="times.txt:2"):
        read_times(times)
    # A quaternion of 1e308 is a valid direction, not a crash.
    tum.write_text("0 0 0 0 1e308 0 0 1e308\n1 0 0 0 0 0 0 1\n")
    traj = read_tum(tum)
    np.testing.assert_allclose(np.linalg.det(traj.T_w_c[0, :3, :3]), 1.0)


def _g2o(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_regression_g2o_information_of_1e308_is_refused(tmp_path: Path) -> None:
    """An edge information of 1e308 gave 0 iterations and "converged": true."""
    huge = EDGE_INFO.replace("100", "1e308", 1)
    path = _g2o(tmp_path / "g.g2o", f"VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\nVERTEX_SE3:QUAT 1 1 0 0 0 "
                f"0 0 1\nEDGE_SE3:QUAT 0 1 1 0 0 0 0 0 1 {huge}\n")
    with pytest.raises(GraphError, match=r"g.g2o:3: information matrix entry 1e\+308"):
        load_g2o(path)
    skewed = "1e-6 0 0 0 0 0 1e7 0 0 0 0 1e7 0 0 0 1e7 0 0 1e7 0 1e7"
    path.write_text(f"EDGE_SE3:QUAT 0 1 1 0 0 0 0 0 1 {skewed}\n")
    with pytest.raises(GraphError, match=r"g.g2o:1: .*1e-13 of the largest entry"):
        load_g2o(path)


def test_regression_g2o_vertex_id_beyond_int64_is_refused(tmp_path: Path) -> None:
    """An id beyond int64 was written back as -9223372036854775808."""
    path = _g2o(tmp_path / "g.g2o", f"EDGE_SE3:QUAT 0 18446744073709551616 1 0 0 0 0 0 1 "
                f"{EDGE_INFO}\n")
    with pytest.raises(GraphError, match=r"g.g2o:1: vertex id 1.84467e\+19 is beyond 2\^53"):
        load_g2o(path)


def test_regression_chordal_init_of_a_disconnected_graph_is_a_graph_error(tmp_path) -> None:
    """LAGO used to fail with IndexError: map::at."""
    text = "".join(f"VERTEX_SE2 {k} {k} 0 0\n" for k in range(4))
    text += "EDGE_SE2 0 1 1 0 0 100 0 0 100 0 400\nEDGE_SE2 2 3 1 0 0 100 0 0 100 0 400\n"
    graph = load_g2o(_g2o(tmp_path / "split.g2o", text)).graph
    with pytest.raises(GraphError, match="2 parts"):
        optimize(graph, OptimizeConfig(init="chordal"))


def test_regression_zero_byte_truth_file_is_an_error(tmp_path: Path) -> None:
    """A zero-byte truth CSV was read as "0 positives"."""
    path = tmp_path / "truth.csv"
    path.write_text("")
    with pytest.raises(DatasetError, match="truth.csv: no 'i,j' pairs"):
        load_truth(path, 5)
    path.write_text("i,j\n")
    with pytest.raises(DatasetError, match="truth.csv: no 'i,j' pairs"):
        load_truth(path, 5)
    path.write_text("i,j\n3,1\n")
    assert load_truth(path, 5).sum() == 2
