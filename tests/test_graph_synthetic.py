"""Synthetic pose graphs shared by the graph/optimize/g2o tests, and PoseGraph unit tests."""

from __future__ import annotations

import numpy as np
import pytest

from backend.graph.posegraph import Edge, PoseGraph, planar_poses, planar_xyt
from fabslam.core.errors import GraphError
from fabslam.core.geometry import chain, inverse, make_pose, so3_exp


def laps_2d(
    rng: np.random.Generator,
    laps: int = 2,
    per_lap: int = 40,
    noise: float = 0.01,
    n_wrong: int = 0,
) -> tuple[PoseGraph, np.ndarray, np.ndarray]:
    """A robot driving `laps` times around a circle of radius 5 m: odometry, one loop from each
    vertex of a later lap to the same place in the first lap, `n_wrong` random wrong loops.

    Returns:
        graph (file poses = chained noisy odometry), true poses (N, 4, 4), wrong edge ids.
    """
    n = laps * per_lap
    ang = 2 * np.pi * np.arange(n) / per_lap
    xyt = np.column_stack([5 * np.sin(ang), 5 - 5 * np.cos(ang), ang])
    T_true = planar_poses(xyt)
    info_odo = np.diag([1 / noise**2, 1 / noise**2, 1 / (noise / 5) ** 2])
    kinds, a, b, Z, info = [], [], [], [], []

    def add(kind: str, i: int, j: int, T: np.ndarray, inf: np.ndarray, sigma: np.ndarray) -> None:
        d = rng.normal(0, sigma)
        kinds.append(kind)
        a.append(i)
        b.append(j)
        Z.append(T @ planar_poses(d))
        info.append(inf)

    sig_odo = np.array([noise, noise, noise / 5])
    for i in range(n - 1):
        add("odometry", i, i + 1, inverse(T_true[i]) @ T_true[i + 1], info_odo, sig_odo)
    for j in range(per_lap, n):
        i = j % per_lap
        add("loop", i, j, inverse(T_true[i]) @ T_true[j], info_odo, sig_odo)
    wrong_start = len(kinds)
    for _ in range(n_wrong):
        i, j = rng.choice(n, 2, replace=False)
        rel = planar_poses(
            np.array([rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(-np.pi, np.pi)])
        )
        add("loop", int(i), int(j), rel, np.diag([100.0, 100.0, 400.0]), np.zeros(3))
    Z = np.stack(Z)
    odo_T = chain(Z[: n - 1])
    graph = PoseGraph(
        2,
        np.zeros(n),
        np.arange(n),
        odo_T,
        np.array(kinds),
        np.array(a),
        np.array(b),
        Z,
        np.stack(info),
        np.arange(len(kinds)),
    )
    return graph, T_true, np.arange(wrong_start, len(kinds))


def sphere_3d(
    rng: np.random.Generator, n: int = 60, noise: float = 0.01
) -> tuple[PoseGraph, np.ndarray]:
    """A 3-D helix-like trajectory with loops every 20 vertices; anisotropic information."""
    t = np.arange(n)
    R = so3_exp(np.column_stack([0.1 * np.sin(t / 7), 0.2 * np.cos(t / 5), 2 * np.pi * t / 20]))
    T_true = make_pose(
        R,
        np.column_stack([3 * np.cos(2 * np.pi * t / 20), 3 * np.sin(2 * np.pi * t / 20), 0.05 * t]),
    )
    cov = np.diag([1e-4, 2e-4, 4e-4, 1e-3, 2e-3, 5e-4])
    info = np.linalg.inv(cov)
    kinds, a, b, Z = [], [], [], []
    pairs = [(i, i + 1) for i in range(n - 1)] + [(i, i + 20) for i in range(0, n - 20, 3)]
    for i, j in pairs:
        xi = rng.multivariate_normal(np.zeros(6), cov) * noise / 0.01
        kinds.append("odometry" if j == i + 1 else "loop")
        a.append(i)
        b.append(j)
        Z.append(inverse(T_true[i]) @ T_true[j] @ make_pose(so3_exp(xi[:3]), xi[3:]))
    Z = np.stack(Z)
    odo = chain(Z[: n - 1], T_true[0])
    graph = PoseGraph(
        3,
        np.zeros(n),
        t,
        odo,
        np.array(kinds),
        np.array(a),
        np.array(b),
        Z,
        np.tile(info, (len(Z), 1, 1)),
        np.arange(len(Z)),
    )
    return graph, T_true


def test_posegraph_validates_and_operations_return_new_graphs() -> None:
    g, _, _ = laps_2d(np.random.default_rng(0))
    assert g.n_vertices == 80 and g.n_edges == 79 + 40
    sub = g.without_edges([79, 80])
    assert sub.n_edges == g.n_edges - 2 and g.n_edges == 119
    assert not np.isin([79, 80], sub.edge_id).any()
    moved = g.with_poses(g.T_w_x @ planar_poses(np.array([1.0, 0.0, 0.0])))
    assert not np.allclose(moved.T_w_x, g.T_w_x)
    assert g.row((0, 5)) == 5 and g.key(5) == (0, 5)
    e = g.edge(0)
    assert e.kind == "odometry" and e.a == (0, 0) and e.b == (0, 1)
    extra = Edge("loop", (0, 3), (0, 50), np.eye(4), np.eye(3), id=g.next_edge_id())
    assert g.add_edges([extra]).n_edges == g.n_edges + 1


def test_posegraph_rejects_bad_data() -> None:
    g, _, _ = laps_2d(np.random.default_rng(0))
    bad_info = g.information.copy()
    bad_info[3] = np.diag([1.0, 1.0, 0.0])
    with pytest.raises(GraphError, match="not positive definite"):
        g._replace(information=bad_info)
    with pytest.raises(GraphError, match="duplicate vertex keys"):
        g._replace(indices=np.zeros(g.n_vertices))
    with pytest.raises(GraphError, match="out of range"):
        g._replace(edge_b=np.full(g.n_edges, 999))
    with pytest.raises(GraphError, match="kind"):
        Edge("gps", (0, 0), (0, 1), np.eye(4), np.eye(3), 0)
    with pytest.raises(GraphError, match="no vertex"):
        g.row((1, 0))


def test_planar_round_trip_and_chains() -> None:
    rng = np.random.default_rng(1)
    xyt = np.column_stack([rng.normal(size=20), rng.normal(size=20), rng.uniform(-3, 3, 20)])
    assert np.allclose(planar_xyt(planar_poses(xyt)), xyt, atol=1e-12)
    g, _, _ = laps_2d(rng)
    chain, pos = g.odometry_chains()
    assert (chain == 0).all() and np.array_equal(pos, np.arange(g.n_vertices))
    broken = g.without_edges([10])  # odometry 10 -> 11 removed: two chains
    chain, pos = broken.odometry_chains()
    assert chain[10] == 0 and chain[11] == 1 and pos[11] == 0
