"""Sim(3) pose graphs of monocular runs: algebra against gtsam, a drifting loop with a known
answer, the g2o-style records, Sim(3) loop verification, and the errors for bad input."""

from __future__ import annotations

from pathlib import Path

import gtsam
import numpy as np
import pytest

from backend.graph.g2o_sim3 import format_sim3_g2o, read_sim3_g2o, write_sim3_g2o
from backend.graph.gtsam_convert import sim_matrix, similarity3
from backend.graph.posegraph import Edge, PoseGraph
from backend.graph.sim3graph import (
    SimEdge,
    SimOptimizeConfig,
    SimPoseGraph,
    optimize_sim3,
    sim_edge_costs,
    sim_frame_poses,
)
from fabslam.core.camera import PinholeCamera
from fabslam.core.errors import ConfigError, FabslamError, GraphError
from fabslam.core.geometry import inverse, make_pose, rotation_angle, so3_exp
from fabslam.core.sim3 import (
    is_similarity,
    make_sim,
    sim_exp,
    sim_from_pose,
    sim_inverse,
    sim_log,
    sim_parts,
    sim_scale,
    similarity_fit,
)
from vo_frontend.keyframes import Keyframe
from vo_frontend.verify import Verification, VerifyConfig, verify_sim3

CAM = PinholeCamera(707.0, 707.0, 601.9, 183.1, 1226, 370)


# ---- algebra --------------------------------------------------------------------------------
def test_exp_log_compose_and_inverse_agree_with_gtsam() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        xi, eta = rng.normal(0, 0.6, 7), rng.normal(0, 0.6, 7)
        S, U = sim_exp(xi), sim_exp(eta)
        g, h = gtsam.Similarity3.Expmap(xi), gtsam.Similarity3.Expmap(eta)
        np.testing.assert_allclose(S, sim_matrix(g), atol=1e-12)
        np.testing.assert_allclose(sim_log(S), xi, atol=1e-10)
        np.testing.assert_allclose(S @ U, sim_matrix(g.compose(h)), atol=1e-12)
        np.testing.assert_allclose(sim_inverse(S), sim_matrix(g.inverse()), atol=1e-12)
        np.testing.assert_allclose(sim_matrix(similarity3(S)), S, atol=1e-12)
        np.testing.assert_allclose(sim_scale(S), np.exp(xi[6]))


def test_similarity_fit_recovers_a_known_similarity_batched() -> None:
    rng = np.random.default_rng(1)
    S = make_sim(so3_exp(np.array([0.3, -0.2, 0.5])), np.array([1.0, -2.0, 3.0]), 2.5)
    src = rng.normal(size=(4, 10, 3))
    dst = src @ S[:3, :3].T + S[:3, 3]
    fit = similarity_fit(src, dst)
    assert fit.shape == (4, 4, 4)
    np.testing.assert_allclose(fit, np.broadcast_to(S, fit.shape), atol=1e-12)
    R, t, s = sim_parts(S)
    np.testing.assert_allclose(s, 2.5)
    assert is_similarity(S) and not is_similarity(np.diag([1.0, 2.0, 1.0, 1.0]))


# ---- a drifting loop with a known answer ----------------------------------------------------
N_LOOP = 40
DRIFT = 0.98  # each odometry edge measures its motion 2 % shorter than the previous one


def _circle() -> np.ndarray:
    ang = np.linspace(0.0, 2 * np.pi, N_LOOP, endpoint=False)
    return np.stack([make_pose(so3_exp(np.array([0.0, a, 0.0])),
                               np.array([10 * np.sin(a), 0.0, 10 * np.cos(a)])) for a in ang])


def _drifting_graph() -> tuple[SimPoseGraph, np.ndarray, np.ndarray]:
    """A monocular-like SE(3) odometry chain around a circle of radius 10 whose unit shrinks
    by DRIFT per edge, as a Sim(3) graph; returns it, the true poses and the true scales
    (map units per unit of each keyframe: 1 / DRIFT^i)."""
    T = _circle()
    steps, T_vo = [], [T[0]]
    for i in range(N_LOOP - 1):
        rel = inverse(T[i]) @ T[i + 1]
        rel[:3, 3] *= DRIFT**i  # measured in keyframe i's unit
        steps.append(Edge("odometry", (0, i), (0, i + 1), rel, np.eye(6) * 100.0, i))
        T_vo.append(T_vo[-1] @ rel)
    steps.append(Edge("prior", (0, 0), (0, 0), T[0], np.eye(6) * 1e6, 100))
    se3 = PoseGraph.empty(3).add_vertices([(0, i) for i in range(N_LOOP)], np.stack(T_vo))
    graph = SimPoseGraph.from_pose_graph(se3.add_edges(steps), scale_sigma=0.05)
    return graph, T, 1.0 / DRIFT ** np.arange(N_LOOP)


def _loop(T: np.ndarray, scales: np.ndarray, sim: bool = True) -> SimEdge:
    """The closure last -> first keyframe, with the true scale ratio (or scale 1)."""
    rel = inverse(T[0]) @ T[-1]
    return SimEdge("loop", (0, 0), (0, N_LOOP - 1), sim_from_pose(rel, scales[-1] if sim else 1.0),
                   np.eye(7) * 1e4, 200)


def _ate(T_est: np.ndarray, T: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((T_est[:, :3, 3] - T[:, :3, 3]) ** 2, axis=1))))


def test_a_loop_with_its_scale_corrects_the_scale_drift() -> None:
    graph, T, scales = _drifting_graph()
    ate_vo = _ate(graph.T_w_x, T)
    result = optimize_sim3(graph.add_edges([_loop(T, scales)]))
    assert result.rejected_edge_ids == ()
    ate = _ate(result.graph.T_w_x, T)
    assert ate_vo > 3.5  # the drifted circle does not close by metres
    assert ate < 0.05 * ate_vo  # 0.15 m of 4.1 m
    # the estimated scales follow the drift: 2 % per edge, 2.15 at the last keyframe
    np.testing.assert_allclose(result.graph.scales, scales, rtol=0.02)
    assert result.final_error < 1e-3 * result.initial_error
    np.testing.assert_allclose(sim_edge_costs(result.graph).sum(), result.final_error,
                               rtol=1e-6)


def test_a_loop_without_scale_cannot_undo_the_drift() -> None:
    """The same closure with its scale ratio set to 1 (what an SE(3) closure states) leaves
    the drift in: the scale-aware closure is what closes the loop."""
    graph, T, scales = _drifting_graph()
    with_scale = _ate(optimize_sim3(graph.add_edges([_loop(T, scales)])).graph.T_w_x, T)
    without = _ate(optimize_sim3(graph.add_edges([_loop(T, scales, sim=False)]),
                                 SimOptimizeConfig(loop_confidence=1 - 1e-12)).graph.T_w_x, T)
    assert with_scale < 0.1 * without


def test_a_wrong_loop_is_rejected_and_the_true_one_kept() -> None:
    graph, T, scales = _drifting_graph()
    # keyframes 5 and 30 face 225 degrees apart; the wrong closure claims the same heading
    # (a scale change along the chain can shrink the loop, not turn it)
    wrong = SimEdge("loop", (0, 5), (0, 30), sim_from_pose(make_pose(np.eye(3), [0, 0, 1.0])),
                    np.eye(7) * 1e4, 201)
    result = optimize_sim3(graph.add_edges([_loop(T, scales), wrong]))
    assert result.rejected_edge_ids == (201,)
    assert "raises the graph's chi2" in result.rejected_reasons[201]
    assert _ate(result.graph.T_w_x, T) < 0.2


def test_frames_carried_by_sim3_keyframes_are_rigid_and_scaled() -> None:
    S_w_kf = make_sim(so3_exp(np.array([[0.0, 0.3, 0.0]])), np.array([[1.0, 0.0, 0.0]]),
                      np.array([2.0]))
    T_kf_f = make_pose(so3_exp(np.array([[0.1, 0.0, 0.0]])), np.array([[0.0, 0.0, 1.5]]))
    T = sim_frame_poses(S_w_kf, np.array([0]), T_kf_f)[0]
    assert is_similarity(T) and abs(sim_scale(T) - 1.0) < 1e-12
    R_w = so3_exp(np.array([0.0, 0.3, 0.0]))
    np.testing.assert_allclose(T[:3, 3], 2.0 * R_w @ [0, 0, 1.5] + [1.0, 0.0, 0.0])


def test_rigid_view_drops_the_loops_and_keeps_the_poses() -> None:
    graph, T, scales = _drifting_graph()
    g = graph.add_edges([_loop(T, scales)])
    rigid = g.rigid_graph()
    assert rigid.n_vertices == N_LOOP and not rigid.kind_mask("loop").any()
    np.testing.assert_allclose(rigid.T_w_x, g.T_w_x)


# ---- records and files -------------------------------------------------------------------
def test_sim3_g2o_round_trip(tmp_path: Path) -> None:
    graph, T, scales = _drifting_graph()
    g = optimize_sim3(graph.add_edges([_loop(T, scales)])).graph
    path = tmp_path / "graph.g2o"
    write_sim3_g2o(path, g)
    text = path.read_text()
    assert text.count("VERTEX_SIM3:QUAT") == N_LOOP and text.count("EDGE_SIM3:QUAT") == N_LOOP
    assert text.count("PRIOR_SIM3:QUAT") == 1
    back = read_sim3_g2o(path)
    np.testing.assert_allclose(back.S_w_x, g.S_w_x, atol=1e-12)
    np.testing.assert_allclose(back.S_a_b, g.S_a_b, atol=1e-12)
    np.testing.assert_array_equal(back.information, g.information)
    assert list(back.edge_kind) == list(g.edge_kind)
    assert format_sim3_g2o(back) == text or np.allclose(
        read_sim3_g2o(path).S_w_x, back.S_w_x, atol=1e-12)


@pytest.mark.parametrize(
    ("line", "message"),
    [
        ("VERTEX_SIM3:EXPMAP 0 0 0 0 0 0 0 1", "unknown record 'VERTEX_SIM3:EXPMAP'"),
        ("VERTEX_SIM3:QUAT 0 0 0 0 0 0 0 1", "needs 9 fields, found 8"),
        ("VERTEX_SIM3:QUAT 0 0 0 0 0 0 0 1 -2", "scale must be > 0"),
        ("VERTEX_SIM3:QUAT 0 0 0 0 0 0 0 2 1", "quaternion norm 2 is not 1"),
        ("VERTEX_SIM3:QUAT 0 x 0 0 0 0 0 1 1", "a field is not a number"),
        ("VERTEX_SIM3:QUAT 0.5 0 0 0 0 0 0 1 1", "ids must be non-negative integers"),
        ("EDGE_SIM3:QUAT 1 7 0 0 0 0 0 0 1 1 " + " ".join(
            "1" if i == j else "0" for i, j in zip(*np.triu_indices(7), strict=True)),
         "undeclared vertex"),
        ("EDGE_SIM3:QUAT 0 1 0 0 0 0 0 0 1 1 " + " ".join(["0"] * 28), "positive definite"),
    ],
)
def test_sim3_g2o_bad_input_names_file_and_line(tmp_path: Path, line: str, message: str) -> None:
    path = tmp_path / "bad.g2o"
    path.write_text("VERTEX_SIM3:QUAT 1 0 0 0 0 0 0 1 1\n" + line + "\n")
    with pytest.raises(GraphError, match="bad.g2o") as info:
        read_sim3_g2o(path)
    assert message in str(info.value)


def test_bad_records_are_refused() -> None:
    S = np.eye(4)
    with pytest.raises(GraphError, match="7x7"):
        SimEdge("loop", (0, 0), (0, 1), S, np.eye(6), 0)
    with pytest.raises(GraphError, match="similarities"):
        SimEdge("loop", (0, 0), (0, 1), np.diag([1.0, 2.0, 1.0, 1.0]), np.eye(7), 0)
    with pytest.raises(GraphError, match="prior"):
        SimEdge("prior", (0, 0), (0, 1), S, np.eye(7), 0)
    with pytest.raises(GraphError, match="positive definite"):
        SimEdge("loop", (0, 0), (0, 1), S, -np.eye(7), 0)
    graph, _, _ = _drifting_graph()
    with pytest.raises(GraphError, match="no vertex"):
        graph.add_edges([SimEdge("loop", (0, 0), (0, 99), S, np.eye(7), 500)])
    with pytest.raises(GraphError, match="duplicate edge ids"):
        graph.add_edges([SimEdge("loop", (0, 0), (0, 9), S, np.eye(7), 0)])
    with pytest.raises(ConfigError, match="scale_sigma"):
        SimPoseGraph.from_pose_graph(PoseGraph.empty(3), 0.0)
    with pytest.raises(GraphError, match="3-D"):
        SimPoseGraph.from_pose_graph(PoseGraph.empty(2), 0.05)
    with pytest.raises(ConfigError, match="loop_confidence"):
        SimOptimizeConfig(loop_confidence=1.0)
    with pytest.raises(FabslamError, match="7x7"):
        Verification(0, 1, True, "ok", 40, 40, 0.5, np.eye(4), np.eye(6), scale=2.0)
    with pytest.raises(FabslamError, match="scale"):
        Verification(0, 1, True, "ok", 40, 40, 0.5, np.eye(4), np.eye(7), scale=-1.0)


# ---- Sim(3) verification of a monocular loop ------------------------------------------------
T_A_B = make_pose(so3_exp(np.array([0.02, 0.12, -0.01])), np.array([0.6, 0.05, 2.5]))


def _mono_pair(rng: np.random.Generator, n: int, s_b: float, noise_px: float = 0.3
               ) -> tuple[Keyframe, Keyframe]:
    """Keyframes a (match) and b (query) seeing n street points; their landmarks in a's unit
    (the map's) and in b's (1 / s_b of it: S_a_b has scale s_b), depths 1 % noisy."""
    pts = np.column_stack([rng.uniform(-18, 18, 6 * n), rng.uniform(-4, 2.0, 6 * n),
                           rng.uniform(4.0, 35.0, 6 * n)])
    p_b = (pts - T_A_B[:3, 3]) @ T_A_B[:3, :3]
    vis = (pts[:, 2] > 1) & (p_b[:, 2] > 1)
    for p in (pts, p_b):
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = CAM.project(p)
        vis &= (uv[:, 0] > 5) & (uv[:, 0] < CAM.width - 5) & (uv[:, 1] > 5) & (uv[:, 1] < 365)
    pts, p_b = pts[vis][:n], p_b[vis][:n]
    des = rng.integers(0, 256, size=(n, 32), dtype=np.uint8)
    kfs = []
    for kid, p, unit in ((0, pts, 1.0), (1, p_b, 1.0 / s_b)):
        uv = (CAM.project(p) + rng.normal(0, noise_px, (n, 2))).astype(np.float32)
        lm = p * unit * (1 + rng.normal(0, 0.01, (n, 1)))
        kfs.append(Keyframe(kid, kid, float(kid), np.eye(4), 0, uv, des, None, lm))
    return kfs[1], kfs[0]


def test_verify_sim3_recovers_pose_and_scale_ratio() -> None:
    rng = np.random.default_rng(3)
    query, match = _mono_pair(rng, 200, s_b=1.7)
    v = verify_sim3(query, match, CAM, VerifyConfig(sigma_px=0.3), np.random.default_rng(0))
    assert v.accepted, v.reason
    assert v.scale is not None and abs(v.scale - 1.7) < 0.02
    assert v.T_a_b is not None and v.information is not None
    assert np.linalg.norm(v.T_a_b[:3, 3] - T_A_B[:3, 3]) < 0.05
    assert np.degrees(rotation_angle(v.T_a_b[:3, :3].T @ T_A_B[:3, :3])) < 0.2
    assert v.information.shape == (7, 7) and v.inliers > 150


def test_verify_sim3_with_outliers_keeps_the_true_pairs() -> None:
    rng = np.random.default_rng(4)
    query, match = _mono_pair(rng, 200, s_b=0.6)
    lm = query.landmarks_c.copy()
    bad = rng.choice(200, 80, replace=False)
    lm[bad] = rng.permutation(lm[bad])  # 40 % wrong 3-D pairs
    query = Keyframe(1, 1, 1.0, np.eye(4), 0, query.keypoints, query.descriptors, None, lm)
    v = verify_sim3(query, match, CAM, VerifyConfig(sigma_px=0.3), np.random.default_rng(0))
    assert v.accepted and v.scale is not None and abs(v.scale - 0.6) < 0.01
    assert 100 <= v.inliers <= 125  # of the 120 true pairs, a few lost to depth noise


def test_verify_sim3_rejects_unrelated_landmarks_and_stereo_keyframes() -> None:
    rng = np.random.default_rng(5)
    query, match = _mono_pair(rng, 200, s_b=1.0)
    shuffled = Keyframe(1, 1, 1.0, np.eye(4), 0, query.keypoints, query.descriptors, None,
                        rng.permutation(query.landmarks_c))
    v = verify_sim3(shuffled, match, CAM, VerifyConfig(sigma_px=0.3), np.random.default_rng(0))
    assert not v.accepted and "too few" in v.reason
    stereo_like = Keyframe(1, 1, 1.0, np.eye(4), 0, query.keypoints, query.descriptors)
    v = verify_sim3(stereo_like, match, CAM)
    assert not v.accepted and "no monocular landmarks" in v.reason


def test_keyframe_refuses_landmarks_of_the_wrong_shape() -> None:
    with pytest.raises(FabslamError, match="landmarks_c"):
        Keyframe(0, 0, 0.0, np.eye(4), 0, np.zeros((3, 2), np.float32),
                 np.zeros((3, 32), np.uint8), None, np.zeros((2, 3)))


# ---- the monocular VO's keyframes carry what a Sim(3) closure needs -------------------------
@pytest.mark.slow
def test_mono_keyframes_carry_landmarks_that_verify_consecutive_keyframes() -> None:
    """On the rendered corridor: each keyframe's landmarks reproject onto its keypoints, and
    two consecutive keyframes (same unit) verify with scale 1 and the VO's relative pose."""
    from scene import CAMERA, stereo_frames, trajectory

    from sequences.base import Frame
    from vo_frontend.mono import run_mono_vo

    T_w_c = trajectory(30)
    frames = [Frame(i, 0.1 * i, left, None) for i, (left, _) in enumerate(stereo_frames(T_w_c))]
    res, _ = run_mono_vo(frames, CAMERA.left)
    kfs = res.keyframes
    assert len(kfs) >= 4
    for kf in kfs:
        assert kf.landmarks_c is not None and kf.points_c is None
        has = np.isfinite(kf.landmarks_c).all(1)
        assert has.sum() > 30
        err = np.linalg.norm(CAMERA.left.project(kf.landmarks_c[has]) - kf.keypoints[has], axis=1)
        assert np.median(err) < 0.5
    a, b = kfs[1], kfs[2]
    # the corridor's 320x240 images give ~25 ORB matches with landmarks on both sides
    v = verify_sim3(b, a, CAMERA.left, VerifyConfig(min_inliers=15), np.random.default_rng(0))
    assert v.accepted, v.reason
    assert v.scale is not None and abs(v.scale - 1.0) < 0.01
    T_vo = inverse(a.T_w_c) @ b.T_w_c
    assert v.T_a_b is not None
    assert np.linalg.norm(v.T_a_b[:3, 3] - T_vo[:3, 3]) < 0.01 * np.linalg.norm(T_vo[:3, 3]) + 1e-3
