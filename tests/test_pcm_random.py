"""Issue 13, random wrong closures on unseen graphs: the readmission of lone loops
(`backend.graph.optimize.robust._readmit`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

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
