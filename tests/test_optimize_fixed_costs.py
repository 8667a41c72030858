"""The shortcuts that keep `fabslam optimize` near bare gtsam (issue 13) give what the long way
gave: the same noise models, the same connected components, the same parsed command line."""

from __future__ import annotations

from dataclasses import replace

import gtsam
import numpy as np
import pytest

from backend.graph.gtsam_convert import build_factor_graph, build_values, component_roots
from backend.graph.optimize import OptimizeConfig, optimize
from backend.graph.optimize.consistency import inconsistent
from fabslam.cli.main import build_parser, command_of
from tests.test_graph_synthetic import laps_2d, sphere_3d


def _correlated(graph, rng: np.random.Generator):  # noqa: ANN001, ANN202 - test helper
    """The graph with a different, correlated (non-diagonal) information matrix per edge."""
    d = graph.information.shape[-1]
    A = rng.normal(size=(graph.n_edges, d, d))
    info = np.einsum("mij,mkj->mik", A, A) + d * np.eye(d)
    return replace(graph, information=info)


@pytest.mark.parametrize("diagonal", [False, True])
def test_noise_models_equal_gtsams_information(diagonal: bool) -> None:
    """Models from column-major views and, for lago, from the precision vectors are exactly
    gtsam's `Information` of the matrix (of its diagonal version for lago), type included."""
    g = _correlated(laps_2d(np.random.default_rng(0))[0], np.random.default_rng(1))
    fg, _ = build_factor_graph(g, diagonal=diagonal)
    info = g.information
    if diagonal:
        sigma = np.sqrt(np.diagonal(np.linalg.inv(info), axis1=1, axis2=2))
        info = np.eye(3) / sigma[:, :, None] ** 2
    for i in range(g.n_edges):
        got, ref = fg.at(i).noiseModel(), gtsam.noiseModel.Gaussian.Information(info[i])
        assert type(got) is type(ref)
        np.testing.assert_array_equal(got.R(), ref.R())


def test_values_by_keyword_hold_the_poses() -> None:
    """`build_values` (Values.insert by keyword) holds every pose, 2-D and 3-D."""
    for g in (laps_2d(np.random.default_rng(2))[0], sphere_3d(np.random.default_rng(3))[0]):
        values = build_values(g)
        assert values.size() == g.n_vertices
        fg, index = build_factor_graph(g)
        # The file poses' cost in gtsam equals the one in numpy of the same poses.
        from backend.graph.optimize.lm import _problem_error
        from backend.graph.posegraph import edge_costs

        assert _problem_error(fg, index, values) == pytest.approx(
            float(np.sum(edge_costs(g, g.T_w_x))), rel=1e-9
        )


def test_factor_index_keeps_the_components_once() -> None:
    """The components found for the gauge are kept (`FactorIndex.roots`) for all the edges,
    not for a subset, and give the chi2 test its redundancy as a fresh search does."""
    g, _, _ = laps_2d(np.random.default_rng(5), noise=0.05)
    h = g.n_vertices // 2
    two = g.select_edges((g.edge_a < h) == (g.edge_b < h))
    _, index = build_factor_graph(two)
    np.testing.assert_array_equal(index.roots, component_roots(two))
    assert len(index.roots) == 2
    _, masked = build_factor_graph(two, edge_mask=np.arange(two.n_edges) < 5)
    assert masked.roots is None
    for e in (0.0, 1e3, 1e9):
        assert inconsistent(two, e, index.roots) == inconsistent(two, e)
    # A fixed vertex is the gauge: no components needed, none kept.
    _, fixed = build_factor_graph(replace(g, fixed=np.array([0])))
    assert fixed.roots is None


def test_automatic_start_unchanged_on_a_graph_with_correlated_information() -> None:
    """lago on the diagonal copy, LM on the full information: auto, chordal and file end at
    the same optimum, and auto reports each candidate's cost."""
    g, _, _ = laps_2d(np.random.default_rng(4), noise=0.02)
    g = _correlated(g, np.random.default_rng(6))
    auto = optimize(g)
    assert set(auto.init_errors) == {"file", "odometry", "chordal"}
    for init in ("chordal", "file"):
        assert optimize(g, OptimizeConfig(init=init)).final_error == pytest.approx(
            auto.final_error, rel=1e-6)


def test_command_of_finds_the_command_word() -> None:
    assert command_of(["-q", "optimize", "g.g2o", "--out", "o.g2o"]) == "optimize"
    assert command_of(["-v", "-v", "eval", "a", "b"]) == "eval"
    assert command_of(["--help"]) is None
    assert command_of(["bogus", "x"]) is None
    assert command_of(["--", "optimize"]) is None
    assert command_of([]) is None


def test_one_command_parser_parses_as_the_full_one() -> None:
    line = ["-q", "optimize", "g.g2o", "--out", "o.g2o", "--init", "chordal", "--max-iters", "7"]
    full = vars(build_parser().parse_args(line))
    one = vars(build_parser("optimize").parse_args(line))
    # Options left out are ConfigDefault markers, new objects per parser: compared by text.
    assert {k: repr(v) for k, v in one.items()} == {k: repr(v) for k, v in full.items()}
    assert one["init"] == "chordal" and one["max_iters"] == 7
