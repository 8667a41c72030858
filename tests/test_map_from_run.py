"""`map_from_run` takes a run's optimum instead of optimising the same graph again, and only
when the run optimised exactly the graph the map would (`multisession._run_rejections`)."""

from __future__ import annotations

import dataclasses

import numpy as np

from backend.graph.optimize import optimize
from backend.graph.posegraph import Edge, PoseGraph
from fabslam.app.loopclosing import WEAK_GAUGE_INFORMATION, judge_loops, regauge
from fabslam.app.multisession import _run_rejections
from fabslam.app.runconfig import RunConfig
from fabslam.core.geometry import make_pose

INFO = np.diag([1e4] * 3 + [1e2] * 3)


def _square(rng: np.random.Generator) -> tuple[PoseGraph, list[int]]:
    """A drive around a 20 m square (16 poses, noisy odometry), its revisits closed by 3 true
    loops and one wrong one (5 m off): the graph a run hands its optimiser, and the loops'
    edge ids (the wrong one last)."""
    n, side = 16, 4
    T = []
    for k in range(n):
        leg, step = divmod(k, side)
        yaw = -np.pi / 2 * leg  # turn right at every corner
        corner = [np.array([0.0, 0, 0]), np.array([20.0, 0, 0]), np.array([20.0, 0, -20]),
                  np.array([0.0, 0, -20])][leg % 4]
        d = np.array([np.cos(-yaw), 0, np.sin(-yaw)]) * 5.0 * step
        c, s = np.cos(yaw), np.sin(yaw)
        R = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
        T.append(make_pose(R, corner + d))
    T_w = np.stack(T)
    keys = [(0, k) for k in range(n)]
    edges = []
    for k in range(n - 1):
        T_rel = np.linalg.inv(T_w[k]) @ T_w[k + 1]
        T_rel[:3, 3] += rng.normal(0, 0.05, 3)
        edges.append(Edge("odometry", keys[k], keys[k + 1], T_rel, INFO, k))
    edges.append(Edge("prior", keys[0], keys[0], T_w[0], WEAK_GAUGE_INFORMATION, n - 1))
    loops = []
    for a, b in ((0, 15), (1, 15), (0, 14)):
        loops.append(Edge("loop", keys[a], keys[b], np.linalg.inv(T_w[a]) @ T_w[b], INFO,
                          len(edges) + len(loops)))
    wrong = np.linalg.inv(T_w[2]) @ T_w[10]
    wrong[:3, 3] += [5.0, 0, 0]
    loops.append(Edge("loop", keys[2], keys[10], wrong, INFO, len(edges) + len(loops)))
    # the VO's estimate: odometry integrated
    T_est = [T_w[0]]
    for e in edges[: n - 1]:
        T_est.append(T_est[-1] @ e.T_a_b)
    graph = regauge(PoseGraph.empty(3).add_vertices(keys, np.stack(T_est),
                                                    t=np.arange(n, dtype=float)).add_edges(edges))
    return graph.add_edges(loops), [e.id for e in loops]


def test_the_runs_optimum_gives_the_map_the_fresh_optimisation_gives() -> None:
    graph, loop_ids = _square(np.random.default_rng(0))
    config = RunConfig()
    run = optimize(graph, config.backend)  # what process_sequence does
    assert loop_ids[-1] in run.rejected_edge_ids  # the wrong loop
    rejected = _run_rejections(graph, run.graph)
    assert rejected == run.rejected_edge_ids
    # what optimise_and_judge computes again
    fresh = optimize(regauge(graph), config.backend)
    np.testing.assert_array_equal(graph.with_poses(run.graph.T_w_x).T_w_x,
                                  graph.with_poses(fresh.graph.T_w_x).T_w_x)
    assert fresh.rejected_edge_ids == rejected
    assert judge_loops([], rejected) == judge_loops([], fresh.rejected_edge_ids)


def test_another_graph_is_optimised_again() -> None:
    graph, loop_ids = _square(np.random.default_rng(1))
    run = optimize(graph, RunConfig().backend)
    # another measurement of a loop the run kept
    kept = np.flatnonzero(np.isin(graph.edge_id, loop_ids) & np.isin(
        graph.edge_id, run.graph.edge_id))[0]
    T = graph.T_a_b.copy()
    T[kept, :3, 3] += 0.01
    assert _run_rejections(dataclasses.replace(graph, T_a_b=T), run.graph) is None
    # a gauge regauge would change (a weak prior where the tight one belongs)
    info = graph.information.copy()
    info[graph.kind_mask("prior")] = WEAK_GAUGE_INFORMATION
    assert _run_rejections(dataclasses.replace(graph, information=info), run.graph) is None
    # a graph without loops: nothing to reuse (and nothing to optimise)
    no_loops = graph.select_edges(~graph.kind_mask("loop"))
    assert _run_rejections(no_loops, run.graph) is None
