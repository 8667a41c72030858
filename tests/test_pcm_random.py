"""Issue 13, random wrong closures on unseen graphs: the readmission of lone loops
(`backend.graph.optimize.robust._readmit`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from backend.graph.g2o import read_g2o
from backend.graph.optimize import OptimizeConfig, optimize
from backend.graph.outliers import add_wrong_loops, first_vertices
from tests.conftest import need


def _rmse(T1: np.ndarray, T2: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((T1[:, :3, 3] - T2[:, :3, 3]) ** 2, axis=1))))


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


def test_full_kitti00_keeps_every_loop(shared_data: Path) -> None:
    """The whole kitti_00 (no wrong loops, 137 true): nothing rejected, the optimum of
    `--robust none`. A final leave-half-out check at the 0.99-quantile scale of the verified
    loops was tried for issue 13 and removed: it rejected the true 3370-2425 here (innovation
    8.65 against a cut of 5.14, optimum moved 9 %) and 3 of parking-garage's loops."""
    g = read_g2o(need(shared_data / "posegraphs" / "kitti_00.g2o"))
    plain = optimize(g)
    r = optimize(g, OptimizeConfig(robust="pcm"))
    assert r.rejected_edge_ids == ()
    assert abs(r.final_error - plain.final_error) <= 1e-4 * plain.final_error


def _one_wrong_loop_in_a_revisit(seed: int, dx: float, dth: float) -> tuple:
    """laps_2d (4 laps of 60 poses, stated covariances 2000x the real noise's, as loose as
    manhattan's and intel's) with one wrong loop inside the revisit of lap 3 to lap 1:
    between poses 3 steps apart of the two laps, its measurement the true relative pose off by
    `dx` m and `dth` rad, information of issue 13's wrong loops (sigma 0.1 m / 0.05 rad)."""
    from dataclasses import replace

    from backend.graph.outliers import wrong_information
    from backend.graph.posegraph import Edge, planar_poses
    from fabslam.core.geometry import inverse
    from tests.test_graph_synthetic import laps_2d

    g, T, _ = laps_2d(np.random.default_rng(seed), laps=4, per_lap=60, noise=0.01)
    g = replace(g, information=g.information / 2000.0)
    a, b = 130, 13
    Z = inverse(T[a]) @ T[b] @ planar_poses(np.array([dx, 0.0, dth]))
    e = Edge("loop", g.key(a), g.key(b), Z, wrong_information(2), g.next_edge_id())
    return g, g.add_edges([e]), e.id


@pytest.mark.parametrize("seed", [0, 1])
def test_a_wrong_loop_inside_a_revisit_is_rejected_beyond_the_true_tail(seed: int) -> None:
    """Issue 13 (pcm16): manhattan 50 % random seed 3's 90-186 (1.4 m off, in a PCM cluster of
    10 with true loops) passed every test under the loose stated covariances (deleted
    residual 13.4 against 32.9; the map bent 0.75 m): its deleted residual is 15x the cut at
    the verified loops' tail scale. Here one wrong loop 0.2 m and 0.15 rad off (chi2 13 at the
    truth, under the threshold 27) inside a revisit: `_gross_check` rejects it and keeps every
    true loop (all loops above the cut at once took 1-4 true neighbours with it)."""
    g, bad, wrong_id = _one_wrong_loop_in_a_revisit(seed, 0.2, 0.15)
    ref = optimize(g)
    r = optimize(bad, OptimizeConfig(robust="pcm"))
    assert r.rejected_edge_ids == (wrong_id,)
    assert "tail scale" in r.rejected_reasons[wrong_id]
    assert _rmse(r.graph.T_w_x, ref.graph.T_w_x) < 1e-3
    # Without it nothing is rejected: the true loops' tail stays under the cut.
    assert optimize(g, OptimizeConfig(robust="pcm")).rejected_edge_ids == ()
