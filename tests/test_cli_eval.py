"""`fabslam eval`: JSON output, plot, exit codes, and the evo agreement target on real data."""

from __future__ import annotations

import json
import logging
import re
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from fabslam.cli.main import main
from fabslam.core.errors import TrajectoryError
from fabslam.core.geometry import chain, make_pose, so3_exp
from fabslam.core.poses_io import Trajectory, guess_format, read_tum, write_kitti_poses, write_tum
from tests.conftest import REPO, need

KEYS = (
    "ate_rmse_m",
    "ate_mean_m",
    "ate_median_m",
    "ate_max_m",
    "rpe_trans_rmse_m",
    "rpe_rot_rmse_deg",
    "kitti_t_err_pct",
    "kitti_r_err_deg_per_100m",
    "end_drift_pct",
    "end_drift_definition",
    "path_length_m",
    "n_matched",
    "align",
    "scale",
)


@pytest.fixture(autouse=True)
def _restore_logging() -> Iterator[None]:
    """main() installs its own root handler; put pytest's back afterwards."""
    root = logging.getLogger()
    handlers, level = root.handlers[:], root.level
    yield
    root.handlers[:] = handlers
    root.setLevel(level)


def _path(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    steps = [make_pose(so3_exp(rng.normal(0, 0.03, 3)), np.array([0.0, 0.0, 1.0]))
             for _ in range(n - 1)]
    return chain(np.stack(steps))


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, dict | None, str]:
    rc = main(["-q", "eval", *argv])
    out, err = capsys.readouterr()
    return rc, (json.loads(out) if rc == 0 else None), err


def test_kitti_pair_prints_one_json_object_and_writes_plot(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    T_ref = _path(40)
    T_est = T_ref.copy()
    T_est[:, :3, 3] += np.array([0.0, 0.3, 0.4])  # 0.5 m constant offset
    write_kitti_poses(tmp_path / "ref.txt", T_ref)
    write_kitti_poses(tmp_path / "est.txt", T_est)
    plot = tmp_path / "out" / "eval.png"
    rc, res, err = _run(
        capsys,
        str(tmp_path / "est.txt"),
        str(tmp_path / "ref.txt"),
        "--align",
        "none",
        "--plot",
        str(plot),
    )
    assert rc == 0, err
    for key in KEYS:
        assert key in res
    assert res["ate_rmse_m"] == pytest.approx(0.5, abs=1e-6)
    assert res["association"] == "index"
    assert res["format_estimate"] == res["format_reference"] == "kitti"
    assert res["kitti_t_err_pct"] is None  # 39 m: shorter than the 100 m segments
    assert res["end_drift_pct"] == pytest.approx(100 * 0.5 / 39.0, rel=1e-6)
    assert res["plot"] == str(plot)
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert [p.name for p in plot.parent.iterdir()] == ["eval.png"]
    rc, res, _ = _run(capsys, str(tmp_path / "est.txt"), str(tmp_path / "ref.txt"))
    assert rc == 0 and res["ate_rmse_m"] == pytest.approx(0.0, abs=1e-6)  # se3 by default


def test_tum_pair_associated_by_time(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rng = np.random.default_rng(1)
    T = _path(200, seed=1)
    t_ref = 1000.0 + np.arange(200) * 0.01
    write_tum(tmp_path / "gt.tum", Trajectory(t_ref, T))
    pick = np.arange(0, 200, 3)
    T_est = T[pick].copy()
    T_est[:, :3, 3] *= 0.5  # monocular scale
    t_est = t_ref[pick] + rng.uniform(-0.002, 0.002, len(pick))
    write_tum(tmp_path / "est.tum", Trajectory(t_est, T_est))
    rc, res, err = _run(
        capsys,
        str(tmp_path / "est.tum"),
        str(tmp_path / "gt.tum"),
        "--align",
        "sim3",
        "--format",
        "tum",
        "--max-diff",
        "0.004",
    )
    assert rc == 0, err
    assert res["association"] == "time"
    assert res["n_matched"] == len(pick)
    assert res["scale"] == pytest.approx(2.0, rel=1e-6)
    assert res["ate_rmse_m"] == pytest.approx(0.0, abs=1e-5)
    rc, _, err = _run(capsys, str(tmp_path / "est.tum"), str(tmp_path / "gt.tum"), "--offset", "50")
    assert rc == 1 and "no temporal overlap" in err


def test_duplicate_reference_timestamps_are_dropped(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    T = _path(30, seed=2)
    write_tum(tmp_path / "gt.tum", Trajectory(np.arange(30) * 0.1, T))
    lines = (tmp_path / "gt.tum").read_text().splitlines()
    lines.insert(6, lines[5])  # a repeated line, as in the real TUM fr2/desk ground truth
    (tmp_path / "gt.tum").write_text("\n".join(lines) + "\n")
    with pytest.raises(TrajectoryError, match=r"gt\.tum:7: timestamp .* not after previous"):
        read_tum(tmp_path / "gt.tum")
    assert len(read_tum(tmp_path / "gt.tum", drop_duplicate_times=True)) == 30
    write_tum(tmp_path / "est.tum", Trajectory(np.arange(30) * 0.1, T))
    rc, res, err = _run(capsys, str(tmp_path / "est.tum"), str(tmp_path / "gt.tum"))
    assert rc == 0, err
    assert res["n_matched"] == 30
    assert guess_format(tmp_path / "gt.tum") == "tum"


def test_bad_inputs_print_one_line_and_exit_1(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    T = _path(20)
    write_kitti_poses(tmp_path / "ref.txt", T)
    write_kitti_poses(tmp_path / "short.txt", T[:15])
    write_kitti_poses(tmp_path / "two.txt", T[:2])
    write_tum(tmp_path / "est.tum", Trajectory(np.arange(20) * 0.1, T))
    ref, short = str(tmp_path / "ref.txt"), str(tmp_path / "short.txt")
    cases = [
        ((short, ref), r"short\.txt has 15 poses but .*ref\.txt has 20"),
        ((str(tmp_path / "two.txt"), str(tmp_path / "two.txt")), "only 2 matched poses"),
        ((str(tmp_path / "est.tum"), ref, "--format", "kitti"), r"est\.tum:2: expected 12"),
        ((str(tmp_path / "missing.txt"), ref), r"missing\.txt: no such file"),
        ((ref, ref, "--plot", str(tmp_path / "plot.xyz")), r"plot\.xyz: cannot write a figure"),
    ]
    for argv, pattern in cases:
        rc, _, err = _run(capsys, *argv)
        assert rc == 1, argv
        assert err.count("\n") == 1, err
        assert err.startswith("fabslam: error: ")
        assert re.search(pattern, err), err
    assert not (tmp_path / "plot.xyz").exists()


def test_bad_align_is_a_usage_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["eval", "a.txt", "b.txt", "--align", "affine"])
    assert exc.value.code == 2
    assert "invalid choice: 'affine'" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["eval", "a.txt", "b.txt", "--max-diff", "-1"])
    assert exc.value.code == 2
    proc = subprocess.run(
        [sys.executable, "-m", "fabslam.cli.main", "eval", "a", "b", "--align", "x"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2


def test_kitti_00_orb_target(shared_data: Path, capsys: pytest.CaptureFixture[str]) -> None:
    est = need(shared_data / "trajectories" / "KITTI_00_ORB.txt")
    ref = need(shared_data / "kitti" / "poses_full" / "00.txt")
    rc, res, err = _run(capsys, str(est), str(ref), "--align", "se3")
    assert rc == 0, err
    assert res["ate_rmse_m"] == pytest.approx(1.303, abs=1e-3)  # evo_ape on the same pair


def test_tum_fr2_desk_real_pair(
    shared_data: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    est = need(shared_data / "trajectories" / "fr2_desk_ORB.txt")
    ref = need(shared_data / "trajectories" / "fr2_desk_groundtruth.txt")
    rc, res, err = _run(
        capsys, str(est), str(ref), "--align", "sim3", "--plot", str(tmp_path / "fr2.png")
    )
    assert rc == 0, err
    assert res["n_matched"] == 2174
    assert res["ate_rmse_m"] < 0.02
    assert (tmp_path / "fr2.png").is_file()
