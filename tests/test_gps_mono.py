"""GPS in a monocular run's Sim(3) graph (`backend.gps.monofusion`): the factor's Jacobians,
the similarity alignment, the metric scale and its drift, bad logs; and `fabslam run --mono
--gps` on the synthetic town beside the stereo run and the monocular run without GPS."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from backend.evaluation.metrics import ate
from backend.gps.align import align_gps
from backend.gps.fusion import GpsFusionConfig
from backend.gps.monofusion import fuse_gps_sim3, metric_sim_graph
from backend.gps.readers import GpsFixes
from backend.graph.posegraph import PoseGraph
from backend.graph.sim3graph import SimPoseGraph, sim_edge_costs
from fabslam.core.errors import GpsError, GraphError
from fabslam.core.geometry import chain, inverse, make_pose, rotation_angle, so3_exp
from fabslam.core.sim3 import make_sim
from tests.test_gps_fusion import SHIFT_TRUE, T_ENU_W_TRUE, _circuit, _gps

# The monocular VO's per-edge log-scale sigma (`MonoVOConfig.scale_sigma_rel`, 5 %).
SCALE_SIGMA = 0.05


def _mono_graph(rng: np.random.Generator, T_true: np.ndarray, t: np.ndarray, unit0: float = 0.2,
                drift: float = 0.004) -> tuple[SimPoseGraph, np.ndarray]:
    """The Sim(3) graph a monocular VO would give of a drive: odometry in VO units whose size
    drifts (step k measured in units of exp(drift k) / unit0 m: +47 % over 96 steps), chained
    from the true first pose, a tight prior on it (the run's gauge), no loops.

    Returns:
        the graph (`SimPoseGraph.from_pose_graph`, every vertex at scale 1) and (n,) the true
        metres per VO unit of each step's measurement.
    """
    n = len(T_true)
    m_per_unit = np.exp(drift * np.arange(n)) / unit0
    Z = []
    for k in range(n - 1):
        rel = inverse(T_true[k]) @ T_true[k + 1]
        R = rel[:3, :3] @ so3_exp(rng.normal(0, 2e-3, 3))
        Z.append(make_pose(R, rel[:3, 3] / m_per_unit[k] + rng.normal(0, 0.002, 3)))
    T_odo = chain(np.stack(Z), T_true[0])
    info = np.diag(np.r_[np.full(3, 2e-3**-2), np.full(3, 0.01**-2)])
    graph = PoseGraph(3, np.zeros(n), np.arange(n), T_odo, np.array(["odometry"] * (n - 1)
                                                                     + ["prior"]),
                      np.r_[np.arange(n - 1), 0], np.r_[np.arange(1, n), 0],
                      np.concatenate([np.stack(Z), T_odo[:1]]),
                      np.concatenate([np.repeat(info[None], n - 1, axis=0),
                                      np.diag([1e6] * 6)[None]]), np.arange(n), t=t)
    return SimPoseGraph.from_pose_graph(graph, SCALE_SIGMA), m_per_unit


def test_sim3_gps_factor_jacobians_match_numeric_ones() -> None:
    """The analytic Jacobians of the GPS factor on two Similarity3 keyframes and the Pose3
    T_enu_w agree with differences of gtsam's own retractions."""
    import gtsam

    from backend.graph.gtsam_convert import T_ENU_W_KEY, similarity3
    from backend.graph.sim3graph import _sim_gps_error

    rng = np.random.default_rng(5)
    S_i = make_sim(so3_exp(rng.normal(size=3)), rng.normal(size=3) * 5, 2.3)
    S_j = make_sim(so3_exp(rng.normal(size=3)), rng.normal(size=3) * 5, 0.7)
    T_ew = make_pose(so3_exp(rng.normal(size=3)), rng.normal(size=3) * 10)
    z = rng.normal(size=3)
    k_i, k_j = gtsam.symbol("a", 0), gtsam.symbol("a", 1)
    keys = [T_ENU_W_KEY, k_i, k_j]
    error = _sim_gps_error(0.3, z)
    values = gtsam.Values()
    values.insert(T_ENU_W_KEY, gtsam.Pose3(T_ew))
    values.insert(k_i, similarity3(S_i))
    values.insert(k_j, similarity3(S_j))
    factor = gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(3, 1.0), keys, error)
    H = [np.zeros((3, 6)), np.zeros((3, 7)), np.zeros((3, 7))]
    r0 = error(factor, values, H)
    p_w = 0.7 * S_i[:3, 3] + 0.3 * S_j[:3, 3]
    np.testing.assert_allclose(r0, T_ew[:3, :3] @ p_w + T_ew[:3, 3] - z, atol=1e-9)
    eps = 1e-6
    for key, dim, H_k in zip(keys, (6, 7, 7), H, strict=True):
        numeric = np.zeros((3, dim))
        for d in range(dim):
            moved = gtsam.Values(values)
            step = np.eye(dim)[d] * eps
            if dim == 6:
                moved.update(key, values.atPose3(key).retract(step))
            else:
                moved.update(key, values.atSimilarity3(key).retract(step))
            numeric[:, d] = (error(factor, moved, None) - r0) / eps
        np.testing.assert_allclose(H_k, numeric, atol=1e-4)


def test_align_gps_with_scale_recovers_metres_per_unit_and_clock() -> None:
    rng = np.random.default_rng(31)
    graph, T_true, _ = _circuit(rng, n_wrong=0)
    fixes = _gps(rng, T_true, graph.t, outliers=(10, 50))
    p_units = T_true[:, :3, 3] / 4.0  # a trajectory in units of 4 m
    for mode in ("2d", "3d"):
        al = align_gps(graph.t, p_units, fixes, mode=mode, with_scale=True)
        assert al.scale == pytest.approx(4.0, rel=0.01)
        assert al.clock_shift_s == pytest.approx(SHIFT_TRUE, abs=0.1)
        assert al.n_outliers >= 2 and al.rmse_m < 0.6
    rigid = align_gps(graph.t, p_units, fixes, mode="3d")
    assert rigid.scale == 1.0 and rigid.rmse_m > 10.0  # without the scale nothing fits


def test_fuse_gps_sim3_makes_a_drifting_monocular_graph_metric() -> None:
    """A 96 s figure eight in VO units whose size drifts by 47 %: the fused graph is metric
    (SE(3) ATE below 0.3 m: no scale alignment), the
    keyframe scales follow the drift, and the clock and frame are those of the log."""
    rng = np.random.default_rng(21)
    _, T_true, _ = _circuit(rng, n_wrong=0)
    t = 100.0 + np.arange(len(T_true), dtype=float)
    graph, m_per_unit = _mono_graph(rng, T_true, t)
    fixes = _gps(rng, T_true, t, outliers=(10, 50, 70))
    res = fuse_gps_sim3(graph, fixes, GpsFusionConfig(sigma_m=0.3))
    # 0.1 s: the scale is one more unknown than in the stereo test (0.05 s there)
    assert res.clock_shift_s == pytest.approx(SHIFT_TRUE, abs=0.1)
    dR = res.T_enu_w[:3, :3].T @ T_ENU_W_TRUE[:3, :3]
    assert np.degrees(rotation_angle(dR)) < 1.5
    assert np.linalg.norm(res.T_enu_w[:3, 3] - T_ENU_W_TRUE[:3, 3]) < 1.0
    # SE(3) ATE: a rigid alignment, no scale (the one-degree error of T_enu_w's tilt, from
    # 2 m of height variation, would otherwise move the far end by 0.7 m)
    assert ate(T_true, res.graph.S_w_x[:, :3, 3], "se3").rmse < 0.3
    # a single similarity (the alignment alone) cannot follow the drift
    assert ate(T_true, graph.S_w_x[:, :3, 3], "sim3").rmse > 1.0
    np.testing.assert_allclose(res.graph.scales[5:-5], m_per_unit[5:-5], rtol=0.05)
    assert res.initial_alignment.scale == pytest.approx(np.median(m_per_unit), rel=0.15)
    assert res.n_downweighted >= 3 and res.gps_rmse_m < 0.8
    assert len(res.offsets_searched) >= 9 and res.rejected_edge_ids == ()


def test_metric_sim_graph_keeps_relative_edges_and_frees_the_prior_scale() -> None:
    rng = np.random.default_rng(3)
    _, T_true, _ = _circuit(rng, n=20, n_wrong=0)
    graph, _ = _mono_graph(rng, T_true, np.arange(20.0))
    metric = metric_sim_graph(graph, 5.0)
    np.testing.assert_allclose(metric.S_w_x[:, :3, 3], 5.0 * graph.S_w_x[:, :3, 3])
    np.testing.assert_allclose(metric.scales, 5.0 * graph.scales)
    odo = graph.kind_mask("odometry")
    np.testing.assert_allclose(sim_edge_costs(metric)[odo], sim_edge_costs(graph)[odo],
                               atol=1e-9)
    prior = metric.kind_mask("prior")
    assert sim_edge_costs(metric)[prior] == pytest.approx(0.0, abs=1e-9)
    assert metric.information[prior][0, 6, 6] == 1.0
    with pytest.raises(GraphError, match="scale must be finite and positive"):
        metric_sim_graph(graph, 0.0)


def test_fuse_gps_sim3_bad_logs_are_named_errors() -> None:
    rng = np.random.default_rng(22)
    _, T_true, _ = _circuit(rng, n_wrong=0)
    t = 100.0 + np.arange(len(T_true), dtype=float)
    graph, _ = _mono_graph(rng, T_true, t)
    fixes = _gps(rng, T_true, t, outliers=())
    # no overlap in time: the log is an hour later than the start alignment allows for
    late = GpsFixes(fixes.t + 3600.0, fixes.p_gps, source="late.csv")
    with pytest.raises(GpsError, match="late.csv: fewer than 3 GPS fixes fall inside"):
        fuse_gps_sim3(graph, late, GpsFusionConfig(sigma_m=0.3),
                      offsets=np.arange(-200, 200) / 100.0 + 3600.0)
    # another drive: the same times, positions of a random walk
    walk = GpsFixes(fixes.t, np.cumsum(rng.normal(0, 15.0, fixes.p_gps.shape), axis=0),
                    source="other.csv")
    with pytest.raises(GpsError, match="other.csv: the fixes do not follow the trajectory"):
        fuse_gps_sim3(graph, walk, GpsFusionConfig(sigma_m=0.3))
    with pytest.raises(GraphError, match="vertex times"):
        fuse_gps_sim3(graph._replace(t=None), fixes)
