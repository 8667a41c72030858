"""The wrong-closure generator of the robustness benchmark (backend.graph.outliers)."""

from __future__ import annotations

import numpy as np
import pytest

from backend.graph.outliers import add_wrong_loops, first_vertices, torus_graph, wrong_information
from fabslam.core.errors import ConfigError
from fabslam.core.geometry import inverse
from tests.test_graph_synthetic import laps_2d


@pytest.mark.parametrize("fraction", [0.5, 0.8])
def test_random_wrong_loops_make_the_asked_fraction(fraction: float) -> None:
    g, T, _ = laps_2d(np.random.default_rng(0), laps=3)
    bad, ids = add_wrong_loops(g, fraction, "random", np.random.default_rng(1))
    n_loops = int(bad.kind_mask("loop").sum())
    assert len(ids) / n_loops == pytest.approx(fraction, abs=0.01)
    rows = np.isin(bad.edge_id, ids)
    assert np.all(np.abs(bad.T_a_b[rows][:, :2, 3]) <= 5.0)
    assert np.allclose(bad.information[rows], wrong_information(2))
    assert np.all(bad.edge_a[rows] != bad.edge_b[rows])


def test_clustered_wrong_loops_are_mutually_consistent() -> None:
    """Within a group the cycle Z_m odo(b_m -> b_0) Z_0^-1 odo(a_0 -> a_m) is the identity at
    the reference poses: pairwise tests cannot tell them apart."""
    g, T = torus_graph(np.random.default_rng(2))
    bad, ids = add_wrong_loops(g, 0.5, "clustered", np.random.default_rng(3), T_ref=T, group=5)
    rows = np.flatnonzero(np.isin(bad.edge_id, ids))[:5]
    a, b, Z = bad.edge_a[rows], bad.edge_b[rows], bad.T_a_b[rows]
    assert np.array_equal(a - a[0], np.arange(5)) and np.array_equal(b - b[0], np.arange(5))
    for m in range(1, 5):
        C = Z[m] @ inverse(T[b[m]]) @ T[b[0]] @ inverse(Z[0]) @ inverse(T[a[0]]) @ T[a[m]]
        assert np.allclose(C, np.eye(4), atol=1e-9)
    # ... and wrong: far from the true relative pose.
    assert np.linalg.norm((inverse(T[a[0]]) @ T[b[0]])[:3, 3] - Z[0][:3, 3]) > 0.5


def test_first_vertices_and_bad_arguments() -> None:
    g, _, _ = laps_2d(np.random.default_rng(4), laps=3)
    cut = first_vertices(g, 50)
    assert cut.n_vertices == 50 and cut.edge_a.max() < 50 and cut.edge_b.max() < 50
    with pytest.raises(ConfigError):
        add_wrong_loops(g, 1.0, "random", np.random.default_rng(0))
    with pytest.raises(ConfigError):
        add_wrong_loops(g, 0.5, "aliased", np.random.default_rng(0))  # type: ignore[arg-type]


def test_torus_graph_has_the_stated_structure_and_noise() -> None:
    """12 x 30 vertices, 359 odometry steps and 330 loops a tube turn long; the measurements
    deviate from the truth by the stated 0.05 sigma (sample std within 10 %)."""
    from backend.graph.posegraph import pose_log

    g, T = torus_graph(np.random.default_rng(0))
    assert g.n_vertices == 360
    assert int(g.kind_mask("odometry").sum()) == 359
    loops = g.kind_mask("loop")
    assert int(loops.sum()) == 330
    assert np.all(g.edge_b[loops] - g.edge_a[loops] == 30)
    err = pose_log(inverse(g.T_a_b) @ inverse(T[g.edge_a]) @ T[g.edge_b], 3)
    assert np.std(err) == pytest.approx(0.05, rel=0.1)
    np.testing.assert_allclose(g.T_w_x[0], T[0])
