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


def test_fuse_gps_sim3_judges_the_loops_before_the_gps() -> None:
    """Sim(3) closures from the second lap to the first (their scale ratio the drift between
    the two) and two wrong ones: the wrong ones are rejected before any GPS factor is added
    (`optimize_sim3`'s chi2 test, as `run --mono --vocab`), the right ones kept."""
    from backend.graph.sim3graph import SimEdge, sim_information
    from fabslam.core.sim3 import sim_inverse

    rng = np.random.default_rng(23)
    _, T_true, _ = _circuit(rng, n_wrong=0)
    n = len(T_true)
    t = 100.0 + np.arange(n, dtype=float)
    graph, m_per_unit = _mono_graph(rng, T_true, t)
    S_true = make_sim(T_true[:, :3, :3], T_true[:, :3, 3], m_per_unit)
    info = sim_information(np.diag(np.r_[np.full(3, 1e-2**-2), np.full(3, 0.02**-2)]),
                           0.02**-2)
    loops = [SimEdge("loop", (0, j - 80), (0, j), sim_inverse(S_true[j - 80]) @ S_true[j],
                     info, 1000 + j) for j in range(80, n, 2)]
    wrong = [SimEdge("loop", (0, a), (0, b), make_sim(so3_exp(np.array([0.0, 0.0, 2.0])),
                                                      np.array([3.0, 1.0, 0.0]), 1.5), info,
                     2000 + a) for a, b in ((5, 60), (20, 90))]
    fixes = _gps(rng, T_true, t, outliers=())
    res = fuse_gps_sim3(graph.add_edges(loops + wrong), fixes, GpsFusionConfig(sigma_m=0.3))
    assert set(res.rejected_edge_ids) == {2005, 2020}
    assert res.graph.kind_mask("loop").sum() == len(loops)
    assert ate(T_true, res.graph.S_w_x[:, :3, 3], "se3").rmse < 0.3


@pytest.fixture(scope="module")
def gps_town(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Town seed 13, 500 frames (50 s, 50 fixes at 1 Hz, one multipath outlier, no dropout
    at the start: the start alignment's +-2 s assumes the log starts with the drive), GPS
    noise 1 m as in the stereo GPS tests (`tests/test_gps_map.py`)."""
    from sequences.synthetic.generate import TownConfig, ensure_town

    return ensure_town(tmp_path_factory.mktemp("monogps") / "town", TownConfig(
        seed=13, n_sessions=1, n_frames=500, width=480, height=144, write_depth=False,
        gps_sigma_m=1.0))


@pytest.mark.slow
def test_town_monocular_run_with_gps_is_metric(gps_town: Path, tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str],
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    """`run --mono --gps` on the town: SE(3) ATE (no scale) within 3x the stereo run's with
    the same log and far below the monocular run's without GPS (which is in VO units); the
    report marks the scale as fixed by GPS and evaluates in SE(3) and Sim(3)."""
    import fabslam.app.run as run_module
    from fabslam.app.pipeline import process_sequence
    from fabslam.cli.main import main

    seq, log = gps_town / "sequences" / "00", gps_town / "gps" / "00_enu.csv"
    results = {}

    def keep(*args, **kwargs):  # each run's own result, for the VO of the GPS one below
        result = process_sequence(*args, **kwargs)
        results[name] = result
        return result

    monkeypatch.setattr(run_module, "process_sequence", keep)
    runs = {}
    # The monocular run without GPS gives its report's scale: its first 50 frames are
    # enough for that (its whole trajectory is the GPS run's VO, below).
    for name, extra in (("mono", ["--mono", "--frames", "50"]),
                        ("mono_gps", ["--mono", "--gps", str(log)]),
                        ("stereo_gps", ["--gps", str(log)])):
        assert main(["-q", "run", str(seq), "--out", str(tmp_path / name), "--no-loops",
                     *extra]) == 0
        capsys.readouterr()
        runs[name] = json.loads((tmp_path / name / "report.json").read_text())
    mono, fused, stereo = runs["mono"], runs["mono_gps"], runs["stereo_gps"]
    assert fused["scale"] == "metric (fixed by GPS)" and fused["graph"] == "sim3"
    assert mono["scale"].startswith("unknown")
    se3 = fused["metrics"]["ate_rmse_m"]
    assert fused["metrics"]["scale"] == 1.0  # an SE(3) alignment
    assert abs(fused["metrics_sim3"]["scale"] - 1.0) < 0.02  # metres: the scale is right
    assert fused["metrics_sim3"]["ate_rmse_m"] <= se3
    assert se3 <= 3.0 * stereo["metrics"]["ate_rmse_m"]
    assert se3 <= 1.5
    # the monocular run alone is in VO units: rigidly aligned it is nowhere near (a run
    # without loops or GPS is its VO's own trajectory, `VOResult.frame_poses`, and the
    # monocular VO does not depend on the GPS fused after it: the GPS run's VO is that run)
    from backend.evaluation.metrics import compare
    from fabslam.core.poses_io import Trajectory
    from sequences import open_sequence

    s = open_sequence(seq)
    mono_se3 = compare(Trajectory(s.timestamps, results["mono_gps"].vo.frame_poses()),
                       Trajectory(s.timestamps, s.ground_truth), "se3",
                       by_index=True).metrics["ate_rmse_m"]
    assert se3 <= 0.1 * mono_se3
    gps = fused["gps"]
    assert gps["fixes_used"] >= 40 and gps["gps_rmse_m"] < 3.0
    assert gps["offset_s"] == pytest.approx(stereo["gps"]["offset_s"], abs=0.2)
    assert gps["keyframe_scale"]["min"] <= gps["keyframe_scale"]["median"] \
        <= gps["keyframe_scale"]["max"]
    assert (tmp_path / "mono_gps" / "plots" / "errors.png").stat().st_size > 0


@pytest.mark.slow
def test_town_monocular_run_with_a_bad_gps_log_is_one_error_line(
        gps_town: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A log that does not overlap the drive in time, and one of another drive: one line
    `fabslam: error: ...` naming the log, exit 1, nothing written (no run folder, no
    temporary left beside it)."""
    from fabslam.cli.main import main

    seq = gps_town / "sequences" / "00"
    rows = (gps_town / "gps" / "00_enu.csv").read_text().splitlines()
    header, fixes = rows[0], [r.split(",") for r in rows[1:]]
    # two fixes, then nothing for an hour: never 3 fixes inside the drive's 50 s
    gap = tmp_path / "gap.csv"
    gap.write_text("\n".join([header, ",".join(fixes[0]), ",".join(fixes[1]),
                              *(",".join([str(float(f[0]) + 3600.0), *f[1:]])
                                for f in fixes[2:])]) + "\n")
    # another drive: the same receiver times, the positions a random walk (15 m steps)
    walk = np.cumsum(np.random.default_rng(0).normal(0.0, 15.0, (len(fixes), 3)), axis=0)
    other = tmp_path / "other.csv"
    other.write_text("\n".join([header, *(f"{f[0]},{x},{y},{z}"
                                          for f, (x, y, z) in zip(fixes, walk, strict=True))])
                     + "\n")
    out = tmp_path / "run"
    for log, message in ((gap, "fewer than 3 GPS fixes fall inside the trajectory's time"),
                         (other, "the fixes do not follow the trajectory")):
        code = main(["-q", "run", str(seq), "--out", str(out), "--mono", "--no-loops",
                     "--frames", "300", "--gps", str(log)])
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 1
        # one error line, last (the alignment may warn first that its clock offset is at the
        # end of the range searched, as for a stereo run), no traceback
        errors = [line for line in err if line.startswith("fabslam: error:")]
        assert len(errors) == 1 and err[-1] == errors[0], err
        assert errors[0].startswith(f"fabslam: error: {log}: ") and message in errors[0]
        assert not any("Traceback" in line for line in err)
        assert sorted(p.name for p in tmp_path.iterdir()) == ["gap.csv", "other.csv"]
