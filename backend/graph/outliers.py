"""Wrong loop closures for testing robust back-ends, and graph cuts.

* `first_vertices(graph, n)`: the subgraph of the first n vertices (a benchmark graph cut to a
  size), with the edges among them.
* `torus_graph(rng)`: a generated 3-D graph with known truth (a spiral around a torus), the
  family the tests and `benchmarks/posegraph.py` share.
* `add_wrong_loops(graph, fraction, kind, rng)`: wrong loops added so that `fraction` of all
  loops are wrong:

  - "random": each a random vertex pair with a random relative pose (translation uniform in
    +-5 m per axis, z = 0 in 2-D; any rotation: a uniform heading in 2-D, a uniform rotation in
    3-D), information of sigma 0.1 m and 0.05 rad (issue 13's cases);
  - "clustered": perceptual aliasing, groups of `group` loops (i + m, j + m), m = 0..group-1,
    between two random stretches of the trajectory, each group placing stretch j with one
    wrong rigid transform (the first loop of a group is drawn like a random one): mutually
    consistent within the group, so pairwise tests cannot reject them one by one.

Pure numpy; returns new graphs and the ids of the added edges.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from backend.graph.posegraph import PoseGraph, planar_poses, tangent_dim
from fabslam.core.errors import ConfigError
from fabslam.core.geometry import chain, inverse, make_pose, so3_exp

WrongKind = Literal["random", "clustered"]
# Issue 13's wrong closures: offsets within +-5 m, sigma 0.1 m / 0.05 rad.
WRONG_OFFSET_M = 5.0
WRONG_SIGMA_M = 0.1
WRONG_SIGMA_RAD = 0.05


def first_vertices(graph: PoseGraph, n: int) -> PoseGraph:
    """The subgraph of the first `n` vertex rows and the edges among them (ids kept)."""
    if not n > 0:
        raise ConfigError(f"first_vertices: n must be positive, found {n}")
    if n >= graph.n_vertices:
        return graph
    keep = (graph.edge_a < n) & (graph.edge_b < n)
    return PoseGraph(
        graph.dim,
        graph.sessions[:n],
        graph.indices[:n],
        graph.T_w_x[:n],
        graph.edge_kind[keep],
        graph.edge_a[keep],
        graph.edge_b[keep],
        graph.T_a_b[keep],
        graph.information[keep],
        graph.edge_id[keep],
        fixed=graph.fixed[graph.fixed < n],
    )


def torus_graph(
    rng: np.random.Generator,
    rings: int = 12,
    per_ring: int = 30,
    noise_r: float = 0.05,
    noise_t: float = 0.05,
) -> tuple[PoseGraph, np.ndarray]:
    """A spiral around a torus (tube radius 3 m, ring radius 10 m): odometry along the
    spiral, a loop from every vertex to the one a turn of the tube later, all with the true
    (isotropic) noise as their information.

    Args:
        rng: random generator of the measurement noise.
        rings: turns around the ring (the spiral has rings * per_ring vertices).
        per_ring: vertices per turn of the tube.
        noise_r: rotation noise sigma (rad) of every edge.
        noise_t: translation noise sigma (m) of every edge.

    Returns:
        The graph (file poses = chained odometry from the true first pose) and the true
        poses T_w_x (N, 4, 4).
    """
    n = rings * per_ring
    k = np.arange(n)
    u = 2 * np.pi * k / per_ring
    v = 2 * np.pi * k / n
    p = np.column_stack(
        [(10 + 3 * np.cos(u)) * np.cos(v), (10 + 3 * np.cos(u)) * np.sin(v), 3 * np.sin(u)]
    )
    T = make_pose(so3_exp(np.column_stack([u, np.zeros(n), v])), p)
    cov = np.diag([noise_r**2] * 3 + [noise_t**2] * 3)
    pairs = np.array(
        [(i, i + 1) for i in range(n - 1)] + [(i, i + per_ring) for i in range(n - per_ring)]
    )
    a, b = pairs[:, 0], pairs[:, 1]
    # Drawn pair by pair in one call: the same stream as one draw per edge in edge order.
    xi = rng.multivariate_normal(np.zeros(6), cov, len(pairs))
    Z = inverse(T[a]) @ T[b] @ make_pose(so3_exp(xi[:, :3]), xi[:, 3:])
    graph = PoseGraph(
        3,
        np.zeros(n),
        k,
        chain(Z[: n - 1], T[0]),
        np.where(b == a + 1, "odometry", "loop"),
        a,
        b,
        Z,
        np.tile(np.linalg.inv(cov), (len(Z), 1, 1)),
        np.arange(len(Z)),
    )
    return graph, T


def _random_rotations(rng: np.random.Generator, k: int, dim: int) -> np.ndarray:
    if dim == 2:
        th = rng.uniform(-np.pi, np.pi, k)
        return planar_poses(np.column_stack([np.zeros(k), np.zeros(k), th]))[:, :3, :3]
    q = rng.normal(size=(k, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def _random_relative(rng: np.random.Generator, k: int, dim: int) -> np.ndarray:
    t = rng.uniform(-WRONG_OFFSET_M, WRONG_OFFSET_M, (k, 3))
    if dim == 2:
        t[:, 2] = 0.0
    return make_pose(_random_rotations(rng, k, dim), t)


def wrong_information(dim: int) -> np.ndarray:
    """Information (GTSAM order) of a wrong loop: sigma 0.1 m, 0.05 rad."""
    if dim == 2:
        return np.diag([WRONG_SIGMA_M**-2, WRONG_SIGMA_M**-2, WRONG_SIGMA_RAD**-2])
    return np.diag([WRONG_SIGMA_RAD**-2] * 3 + [WRONG_SIGMA_M**-2] * 3)


def add_wrong_loops(
    graph: PoseGraph,
    fraction: float,
    kind: WrongKind,
    rng: np.random.Generator,
    T_ref: np.ndarray | None = None,
    group: int = 5,
) -> tuple[PoseGraph, np.ndarray]:
    """Add wrong loops so that `fraction` of all loops are wrong.

    Args:
        graph: the outlier-free graph.
        fraction: share of wrong loops among all loops after adding, in [0, 1).
        kind: "random" or "clustered" (see the module docstring).
        rng: random generator.
        T_ref: (N, 4, 4) poses that the clustered groups are made consistent with (the
            outlier-free optimum); the graph's poses if None.
        group: loops per clustered group.

    Returns:
        The graph with the wrong loops appended and their edge ids.
    """
    if not 0.0 <= fraction < 1.0:
        raise ConfigError(f"fraction must be in [0, 1), found {fraction}")
    if kind not in ("random", "clustered"):
        raise ConfigError(f"kind must be random or clustered, found {kind!r}")
    n, dim = graph.n_vertices, graph.dim
    n_true = int(graph.kind_mask("loop").sum())
    n_wrong = int(round(n_true * fraction / (1.0 - fraction)))
    if kind == "random":
        a = rng.integers(0, n, n_wrong)
        b = (a + rng.integers(1, n, n_wrong)) % n
        Z = _random_relative(rng, n_wrong, dim)
    else:
        T = graph.T_w_x if T_ref is None else np.asarray(T_ref, dtype=np.float64)
        n_groups = -(-n_wrong // group)
        i0 = rng.integers(0, n - group, n_groups)
        # The second stretch at least 2 groups away from the first, so no loop is odometry.
        j0 = (i0 + 2 * group + rng.integers(0, n - 4 * group, n_groups)) % (n - group)
        D = _random_relative(rng, n_groups, dim)
        a_l, b_l, Z_l = [], [], []
        for g in range(n_groups):
            # G places stretch j so that the first loop of the group reads D.
            G = T[i0[g]] @ D[g] @ inverse(T[j0[g]])
            m = np.arange(group)
            a_l.append(i0[g] + m)
            b_l.append(j0[g] + m)
            Z_l.append(inverse(T[i0[g] + m]) @ G @ T[j0[g] + m])
        a = np.concatenate(a_l)[:n_wrong]
        b = np.concatenate(b_l)[:n_wrong]
        Z = np.concatenate(Z_l)[:n_wrong]
        if dim == 2:
            # Numerically planar (the products above keep z and roll/pitch at rounding level).
            Z = planar_poses(
                np.column_stack([Z[:, 0, 3], Z[:, 1, 3], np.arctan2(Z[:, 1, 0], Z[:, 0, 0])])
            )
    info = np.tile(wrong_information(dim), (n_wrong, 1, 1))
    assert info.shape[-1] == tangent_dim(dim)
    ids = graph.next_edge_id() + np.arange(n_wrong)
    bad = PoseGraph(
        dim,
        graph.sessions,
        graph.indices,
        graph.T_w_x,
        np.r_[graph.edge_kind, np.full(n_wrong, "loop")],
        np.r_[graph.edge_a, a],
        np.r_[graph.edge_b, b],
        np.concatenate([graph.T_a_b, Z]),
        np.concatenate([graph.information, info]),
        np.r_[graph.edge_id, ids],
        fixed=graph.fixed,
    )
    return bad, ids
