"""GPS fusion (`backend.gps.fusion.fuse_gps`): frame, clock offset, dropouts, outliers, KITTI 00."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from backend.evaluation.metrics import ate
from backend.gps.fusion import GpsFusionConfig, GpsFusionResult, fuse_gps
from backend.gps.readers import GpsFixes
from backend.graph.optimize import OptimizeConfig, optimize
from backend.graph.posegraph import GpsFactors, PoseGraph
from fabslam.core.errors import ConfigError, GpsError, GraphError
from fabslam.core.geometry import (
    chain,
    inverse,
    make_pose,
    rotation_angle,
    so3_exp,
    transform_points,
)
from tests.conftest import benchmark_module, need

SHIFT_TRUE = -5000.37  # keyframe time minus receiver time (s)
T_ENU_W_TRUE = make_pose(so3_exp(np.array([0.02, -0.01, 1.1])), np.array([120.0, -40.0, 3.0]))


def _circuit(
    rng: np.random.Generator, n: int = 96, per_lap: int = 80, n_wrong: int = 3
) -> tuple[PoseGraph, np.ndarray, np.ndarray]:
    """A car driving 1.2 laps of an 80 m x 40 m figure eight at one keyframe per second, with
    drifting
    odometry (yaw bias 1 mrad per step, 0.3 % scale), loops from the second lap to the first and
    `n_wrong` random wrong loops.

    Returns:
        graph (file poses: chained odometry from the true first pose, vertex times), true
        poses (n, 4, 4), wrong edge ids.
    """
    u = 2 * np.pi * np.arange(n) / per_lap
    # A figure eight: the curvature changes along the path (on a circle a clock offset would
    # be a rotation about the centre, which the free T_enu_w absorbs).
    p = np.column_stack([40 * np.sin(u), 20 * np.sin(2 * u), 2 * np.sin(3 * u)])
    heading = np.arctan2(40 * np.cos(2 * u), 40 * np.cos(u))
    T_true = np.stack(
        [make_pose(so3_exp(np.array([0.0, 0.0, h])), q) for h, q in zip(heading, p, strict=True)]
    )
    t = 100.0 + np.arange(n, dtype=float)
    sig_t, sig_r = 0.05, 2e-3
    info_odo = np.diag(np.r_[np.full(3, sig_r**-2), np.full(3, sig_t**-2)])
    Z, a, b, info = [], [], [], []
    for k in range(n - 1):
        rel = inverse(T_true[k]) @ T_true[k + 1]
        R = rel[:3, :3] @ so3_exp(np.array([0.0, 0.0, 1e-3]) + rng.normal(0, sig_r, 3))
        Z.append(make_pose(R, 1.003 * rel[:3, 3] + rng.normal(0, sig_t, 3)))
        a.append(k)
        b.append(k + 1)
        info.append(info_odo)
    info_loop = np.diag(np.r_[np.full(3, 1e-2**-2), np.full(3, 0.1**-2)])
    for j in range(per_lap, n):
        i = j - per_lap
        rel = inverse(T_true[i]) @ T_true[j]
        Z.append(make_pose(rel[:3, :3], rel[:3, 3] + rng.normal(0, 0.05, 3)))
        a.append(i)
        b.append(j)
        info.append(info_loop)
    n_edges = len(Z)
    for _ in range(n_wrong):
        i, j = rng.choice(n, 2, replace=False)
        yaw = rng.uniform(-np.pi, np.pi)
        Z.append(make_pose(so3_exp(np.array([0, 0, yaw])), rng.uniform(-5, 5, 3)))
        a.append(int(i))
        b.append(int(j))
        info.append(info_loop)
    T_odo = chain(np.stack(Z[: n - 1]), T_true[0])
    m = len(Z)
    kinds = ["odometry"] * (n - 1) + ["loop"] * (m - n + 1)
    graph = PoseGraph(
        3,
        np.zeros(n),
        np.arange(n),
        T_odo,
        np.array(kinds),
        np.array(a),
        np.array(b),
        np.stack(Z),
        np.stack(info),
        np.arange(m),
        t=t,
    )
    return graph, T_true, np.arange(n_edges, m)


def _gps(
    rng: np.random.Generator, T_true: np.ndarray, t_kf: np.ndarray, outliers: tuple[int, ...]
) -> GpsFixes:
    """1 Hz fixes (phase 0.37 s off the keyframes) of the true positions in ENU, 0.3 m noise,
    a 10 s dropout and 20 m jumps at the listed fixes; receiver clock = keyframe clock - shift."""
    t_kf_fix = np.arange(t_kf[0] + 0.37, t_kf[-1], 1.0)
    p_w = np.column_stack([np.interp(t_kf_fix, t_kf, T_true[:, i, 3]) for i in range(3)])
    p_enu = transform_points(T_ENU_W_TRUE, p_w) + rng.normal(0, 0.3, p_w.shape)
    p_enu[list(outliers), 0] += 20.0
    keep = np.ones(len(t_kf_fix), dtype=bool)
    keep[30:40] = False  # dropout
    return GpsFixes(t_kf_fix[keep] - SHIFT_TRUE, p_enu[keep])


def test_fuse_gps_recovers_clock_frame_and_trajectory() -> None:
    rng = np.random.default_rng(21)
    graph, T_true, wrong = _circuit(rng)
    fixes = _gps(rng, T_true, graph.t, outliers=(10, 50, 70))
    res = fuse_gps(graph, fixes, GpsFusionConfig(sigma_m=0.3))
    assert isinstance(res, GpsFusionResult)
    assert res.clock_shift_s == pytest.approx(SHIFT_TRUE, abs=0.05)
    dR = res.T_enu_w[:3, :3].T @ T_ENU_W_TRUE[:3, :3]
    assert np.degrees(rotation_angle(dR)) < 1.0
    assert np.linalg.norm(res.T_enu_w[:3, 3] - T_ENU_W_TRUE[:3, 3]) < 1.0
    assert set(wrong.tolist()) <= set(res.rejected_edge_ids)
    assert ate(T_true, res.graph.T_w_x).rmse < 0.3
    assert ate(T_true, graph.T_w_x).rmse > 1.0  # the odometry alone drifts
    assert res.n_downweighted >= 3  # the three 20 m jumps
    assert 70 <= res.n_fixes <= len(fixes)
    assert res.gps_rmse_m < 0.8  # inliers: 0.3 m per axis, about 0.5 m in 3-D
    assert res.offsets_searched.shape[1] == 2 and len(res.offsets_searched) >= 9
    assert res.final_chi2 == pytest.approx(2 * res.final_error)


def test_gps_factors_fix_drift_without_loops() -> None:
    """With no loop closures at all, the GPS alone removes the odometry drift."""
    rng = np.random.default_rng(22)
    graph, T_true, _ = _circuit(rng, n=60, per_lap=80, n_wrong=0)
    fixes = _gps(rng, T_true, graph.t, outliers=())
    res = fuse_gps(graph, fixes, GpsFusionConfig(robust="none", init="file", sigma_m=0.3))
    assert res.rejected_edge_ids == ()
    assert ate(T_true, res.graph.T_w_x).rmse < 0.3 < ate(T_true, graph.T_w_x).rmse


def test_optimize_with_gps_factors_has_a_gauge_and_returns_t_enu_w() -> None:
    """GPS factors with a free T_enu_w leave the map frame to the gauge prior: the first
    vertex stays where it was and T_enu_w carries the frame."""
    rng = np.random.default_rng(23)
    graph, T_true, _ = _circuit(rng, n=40, n_wrong=0)
    fixes = _gps(rng, T_true, graph.t, outliers=())
    g = graph.with_gps(graph.t, GpsFactors(fixes.t, fixes.p_gps, 0.3, SHIFT_TRUE))
    res = optimize(g, OptimizeConfig())
    assert np.allclose(res.graph.T_w_x[0], graph.T_w_x[0], atol=1e-5)
    assert res.T_enu_w is not None
    assert np.linalg.norm(res.T_enu_w[:3, 3] - T_ENU_W_TRUE[:3, 3]) < 1.0


def test_fuse_gps_bad_input() -> None:
    rng = np.random.default_rng(24)
    graph, T_true, _ = _circuit(rng, n=40, n_wrong=0)
    fixes = _gps(rng, T_true, graph.t, outliers=())
    with pytest.raises(GraphError, match="vertex times"):
        fuse_gps(graph._replace(t=None), fixes)
    two = graph._replace(sessions=np.r_[np.zeros(20), np.ones(20)])
    with pytest.raises(GraphError, match="one session"):
        fuse_gps(two, fixes)
    with pytest.raises(GpsError, match="at least 3"):
        fuse_gps(graph, GpsFixes(fixes.t[:2], fixes.p_gps[:2]), GpsFusionConfig(robust="none"))
    with pytest.raises(ConfigError, match="sigma_m"):
        GpsFusionConfig(sigma_m=0.0)
    with pytest.raises(ConfigError, match="align_mode"):
        GpsFusionConfig(align_mode="4d")
    with pytest.raises(ConfigError, match="robust"):
        GpsFusionConfig(robust="tukey")


@pytest.mark.slow
def test_kitti00_gps_fusion_ate_below_one_metre(shared_data: Path) -> None:
    """The benchmark's KITTI 00 problem at every 20th frame: ATE <= 1 m, offset near -0.6 s."""
    need(shared_data / "kitti" / "gps" / "00_gps_enu.csv")
    need(shared_data / "kitti" / "poses_full" / "00.txt")
    prob = benchmark_module("posegraph_gps").kitti_gps_problem(np.random.default_rng(1), step=20)
    assert prob is not None
    res = fuse_gps(prob["graph"], prob["fixes"])
    assert ate(prob["T_gt"], res.graph.T_w_x).rmse <= 1.0
    assert res.offset_s == pytest.approx(-0.6, abs=0.15)
    assert set(prob["wrong_ids"].tolist()) <= set(res.rejected_edge_ids)
