"""`fabslam eval ESTIMATE GPSFILE --gps`: synthetic files, and KITTI 00 against its real GPS."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from backend.gps.geodesy import GeodeticOrigin, enu_to_lla
from backend.gps.readers import nmea_checksum
from fabslam.cli.main import main
from fabslam.core.geometry import make_pose, so3_exp
from fabslam.core.poses_io import Trajectory, write_kitti_poses, write_tum
from tests.conftest import need


def _run(capsys: pytest.CaptureFixture[str], argv: list[str]) -> dict:
    assert main(argv) == 0
    return json.loads(capsys.readouterr().out)


def _drive(t: np.ndarray) -> np.ndarray:
    w = 2 * np.pi / 100.0
    return np.column_stack([120 * np.sin(w * t), 60 * np.sin(2 * w * t), 0.5 * np.sin(3 * w * t)])


def _trajectory(t: np.ndarray, T_w_enu: np.ndarray) -> np.ndarray:
    p_w = _drive(t) @ T_w_enu[:3, :3].T + T_w_enu[:3, 3]
    return make_pose(np.repeat(np.eye(3)[None], len(t), axis=0), p_w)


def _gga(tod: float, lat: float, lon: float, h: float) -> str:
    hh, rem = divmod(tod, 3600)
    mm, ss = divmod(rem, 60)
    la, lo = abs(lat), abs(lon)
    body = (
        f"GPGGA,{int(hh):02d}{int(mm):02d}{ss:05.2f},"
        f"{int(la):02d}{(la - int(la)) * 60:010.7f},N,{int(lo):03d}{(lo - int(lo)) * 60:010.7f},E,"
        f"1,09,0.8,{h:.3f},M,0.0,M,,"
    )
    return f"${body}*{nmea_checksum(body):02X}"


def test_eval_gps_tum_vs_nmea(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    T_w_enu = make_pose(so3_exp(np.array([0.0, 0.0, 1.1])), np.array([5.0, -3.0, 0.0]))
    t = 1000.0 + np.arange(0.0, 100.0, 0.1)
    T = _trajectory(t - 1000.0, T_w_enu)
    est = tmp_path / "est.tum"
    write_tum(est, Trajectory(t, T))
    # Fix k at receiver time 43200 + k happened 0.3 s later on the trajectory's clock.
    k = np.arange(99.0)
    lla = enu_to_lla(_drive(k + 0.3), GeodeticOrigin(49.0, 8.4, 120.0))
    lines = [_gga(43200.0 + kk, *row) for kk, row in zip(k, lla, strict=True)]
    gps = tmp_path / "drive.nmea"
    gps.write_text("\n".join(lines) + "\n")
    plot = tmp_path / "gps.png"
    out = _run(capsys, ["eval", str(est), str(gps), "--gps", "--plot", str(plot)])
    assert out["mode"] == "3d"
    assert out["offset_s"] == pytest.approx(0.3, abs=0.011)
    assert out["rmse_m"] < 0.05  # NMEA's 1e-7 minute precision is 0.2 mm; the rest is interp.
    assert out["n_fixes"] == 99 and out["n_outliers"] == 0
    assert out["gps"]["fmt"] == "nmea"
    # The ENU origin is the first fix, which is _drive(0.3) in the drive's frame.
    T_enu_w = np.array(out["T_enu_w"])
    expected = make_pose(np.eye(3), -_drive(np.array([0.3]))[0])
    np.testing.assert_allclose(T_enu_w @ T_w_enu, expected, atol=0.01)
    assert plot.stat().st_size > 0
    out2 = _run(capsys, ["eval", str(est), str(gps), "--gps", "--align2d", "--gps-format", "nmea"])
    assert out2["mode"] == "2d" and out2["offset_s"] == pytest.approx(0.3, abs=0.011)


def test_eval_gps_kitti_times_beside_or_assumed(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    t = np.arange(0.0, 100.0, 0.1)
    est = tmp_path / "07.txt"
    write_kitti_poses(est, _trajectory(t, np.eye(4)))
    k = np.arange(99.0)
    p = _drive(k - 0.2)
    gps = tmp_path / "g.csv"
    gps.write_text(
        "Time,X,Y,Z\n"
        + "".join(f"{9 + a},{x},{y},{z}\n" for a, (x, y, z) in zip(k, p, strict=True))
    )
    assert main(["eval", str(est), str(gps), "--gps"]) == 0
    captured = capsys.readouterr()
    out = json.loads(captured.out)
    assert out["times"] == "assumed 10 Hz" and "assuming 10.0 Hz" in captured.err
    assert out["offset_s"] == pytest.approx(-0.2, abs=0.011)
    (tmp_path / "07_times.txt").write_text("".join(f"{v + 0.5:.6f}\n" for v in t))
    out = _run(capsys, ["eval", str(est), str(gps), "--gps", "--gps-offsets", "-1", "1", "0.05"])
    assert out["times"] == str(tmp_path / "07_times.txt")
    # A constant shift of the trajectory's clock cancels in the start alignment.
    assert out["offset_s"] == pytest.approx(-0.2, abs=1e-9)


def test_eval_gps_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    est = tmp_path / "e.txt"
    write_kitti_poses(est, _trajectory(np.arange(0.0, 10.0, 0.1), np.eye(4)))
    gps = tmp_path / "g.csv"
    gps.write_text("Time,X,Y\n0,0,0\n")
    assert main(["eval", str(est), str(gps), "--gps"]) == 1
    assert "g.csv: cannot tell the GPS format" in capsys.readouterr().err
    assert main(["eval", str(est), str(gps), "--gps", "--gps-offsets", "1", "0", "0.1"]) == 1
    assert "--gps-offsets: expected MIN < MAX" in capsys.readouterr().err


def test_kitti00_ground_truth_against_real_gps(
    shared_data: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    est = need(shared_data / "kitti" / "poses_full" / "00.txt")
    times = need(shared_data / "kitti" / "poses_full" / "00_times.txt")
    gps = need(shared_data / "kitti" / "gps" / "00_gps_enu.csv")
    base = ["eval", str(est), str(gps), "--gps", "--times", str(times)]
    # Measured: offset -0.59 s in every mode; RMSE 0.673 m (3-D and 2-D on the trajectory's
    # best-fit plane), 0.622 m in 2-D on KITTI's camera x-z plane (the data README's 0.63 m).
    for extra, rmse in (
        ([], 0.673),
        (["--align2d"], 0.673),
        (["--align2d", "--gps-up", "0", "-1", "0"], 0.622),
    ):
        out = _run(capsys, base + extra)
        assert out["offset_s"] == pytest.approx(-0.6, abs=0.05)
        assert out["rmse_m"] == pytest.approx(rmse, abs=0.01)
        assert out["n_fixes"] + out["n_outliers"] == 469
