"""Issue 13, random wrong closures on unseen graphs: the readmission of lone loops and the
final leave-half-out check of `backend.graph.optimize.robust` (`_readmit`, `_leave_half_out`)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from backend.graph.g2o import read_g2o
from backend.graph.optimize import OptimizeConfig, loop_chi2, loop_threshold, optimize
from backend.graph.outliers import add_wrong_loops, first_vertices, wrong_information
from backend.graph.posegraph import PoseGraph, planar_poses
from fabslam.core.geometry import inverse
from tests.conftest import need
from tests.test_graph_synthetic import laps_2d


def _rmse(T1: np.ndarray, T2: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((T1[:, :3, 3] - T2[:, :3, 3]) ** 2, axis=1))))


def _with_loop(g: PoseGraph, i: int, j: int, Z: np.ndarray, info: np.ndarray) -> PoseGraph:
    return PoseGraph(
        g.dim, g.sessions, g.indices, g.T_w_x,
        np.r_[g.edge_kind, ["loop"]], np.r_[g.edge_a, i], np.r_[g.edge_b, j],
        np.concatenate([g.T_a_b, Z[None]]), np.concatenate([g.information, info[None]]),
        np.r_[g.edge_id, g.next_edge_id()],
    )


@pytest.mark.parametrize("seed", [0, 1])
def test_a_nearly_consistent_wrong_loop_is_rejected_under_loose_covariances(seed: int) -> None:
    """Four laps whose stated covariances are 2000x the real errors (as intel's and
    manhattan's are loose) and one wrong loop between poses 1.6 m apart, 0.4 m and 0.08 rad
    off the true relative pose: chi2 18.8 at the outlier-free optimum under its own
    information, below the family-wise threshold 27.1, so that every test in stated units
    passes it, while it moves the optimum by 0.15 m RMSE. Main kept it (0.153 m); the
    leave-half-out check at the scale of the verified loops rejects it, and only it."""
    g, _, _ = laps_2d(np.random.default_rng(seed), laps=4, per_lap=60, noise=0.01)
    g = replace(g, information=g.information / 2000.0)
    ref = optimize(g)
    T = ref.graph.T_w_x
    i, j = 10, 10 + 2 * 60 + 4
    Z = inverse(T[i]) @ T[j] @ planar_poses(np.array([0.35, 0.2, 0.08]))
    bad = _with_loop(g, i, j, Z, wrong_information(2))
    wrong = int(bad.edge_id[-1])
    assert loop_chi2(bad, T)[-1] == pytest.approx(18.8, abs=0.1)
    assert loop_chi2(bad, T)[-1] < loop_threshold(bad, 0.999)
    assert _rmse(optimize(bad).graph.T_w_x, T) > 0.1
    r = optimize(bad, OptimizeConfig(robust="pcm"))
    assert r.rejected_edge_ids == (wrong,)
    assert "without half of the kept loops" in r.rejected_reasons[wrong]
    assert _rmse(r.graph.T_w_x, T) < 1e-3


def test_kitti00_keeps_its_lone_loop_among_random_wrong_ones(shared_data: Path) -> None:
    """kitti_00 cut to 2,500 poses has 13 loops: a revisit of 12 and one lone loop,
    2455-400, closing 2,055 odometry steps with no neighbour. The residual rounds reject it
    (innovation chi2 94 with the estimate's covariance scaled by the median loop residual,
    1.27 as stated) and the map is 2.9 m off; the readmission at the verified loops' own
    innovation scale keeps it (50 % random wrong, seed 0)."""
    g = first_vertices(read_g2o(need(shared_data / "posegraphs" / "kitti_00.g2o")), 2500)
    ref = optimize(g)
    bad, wrong = add_wrong_loops(g, 0.5, "random", np.random.default_rng(0), T_ref=ref.graph.T_w_x)
    r = optimize(bad, OptimizeConfig(robust="pcm"))
    assert set(r.rejected_edge_ids) == set(wrong.tolist())
    lone = (g.edge_a == 2455) & (g.edge_b == 400)
    assert np.isin(g.edge_id[lone], r.graph.edge_id).all()
    assert _rmse(r.graph.T_w_x, ref.graph.T_w_x) < 0.01


@pytest.mark.slow
@pytest.mark.parametrize(
    ("name", "fraction", "seed"),
    [("intel", 0.5, 1), ("manhattanOlson3500", 0.5, 3), ("manhattanOlson3500", 0.8, 2)],
)
def test_design_cases_of_random_wrong_loops_are_clean(
    shared_data: Path, name: str, fraction: float, seed: int
) -> None:
    """The design cases (seeds 0-3) that main failed: intel 50 % seed 1 kept a loop of chi2
    21.2 at the optimum (0.20 m), manhattan 50 % seed 3 one of chi2 201 that bent the
    estimate to 1.1 (0.75 m), manhattan 80 % seed 2 one wrong loop (0.10 m) whose rejection
    alone also failed 5 true loops of the stretch it bent. Now every wrong loop goes and no
    true one."""
    g = first_vertices(read_g2o(need(shared_data / "posegraphs" / f"{name}.g2o")), 2500)
    ref = optimize(g)
    bad, wrong = add_wrong_loops(
        g, fraction, "random", np.random.default_rng(seed), T_ref=ref.graph.T_w_x
    )
    r = optimize(bad, OptimizeConfig(robust="pcm"))
    assert set(r.rejected_edge_ids) == set(wrong.tolist())
    assert _rmse(r.graph.T_w_x, ref.graph.T_w_x) < 0.05
