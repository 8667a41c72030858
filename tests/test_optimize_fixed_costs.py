"""The shortcuts that keep `fabslam optimize` near bare gtsam (issue 13) give what the long way
gave: the same noise models, the same connected components, the same parsed command line."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import gtsam
import numpy as np
import pytest

from backend.graph.g2o import load_g2o, write_g2o
from backend.graph.gtsam_convert import (
    build_factor_graph,
    build_values,
    component_labels,
    component_roots,
    extract_poses,
    g2o_keys,
    kernel,
    read_factors,
)
from backend.graph.optimize import CAUCHY_K, OptimizeConfig, choose_start, optimize
from backend.graph.optimize.consistency import inconsistent
from backend.graph.optimize.lm import _first_iteration, _lm_params, cauchy_loops, colamd
from backend.graph.posegraph import _compose_tree, edge_costs, odometry_poses
from fabslam.app.optimize import optimize_file
from fabslam.cli.main import build_parser, command_of
from fabslam.core.geometry import chain, inverse, make_pose, so3_exp
from tests.conftest import need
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


def _file(tmp_path: Path, graph, name: str = "g.g2o") -> Path:  # noqa: ANN001 - test helper
    path = tmp_path / name
    write_g2o(path, graph)
    return path


@pytest.mark.parametrize("dim", [2, 3])
def test_gtsam_read_factors_pose_our_problem(tmp_path: Path, dim: int) -> None:
    """`read_factors` (gtsam.readG2o in C++) gives the factor graph `build_factor_graph` builds
    from our parse, gauge included, keyed by the file ids: the same error at any poses, and
    the file's poses as values."""
    rng = np.random.default_rng(40 + dim)
    g = _correlated(laps_2d(rng)[0] if dim == 2 else sphere_3d(rng)[0], rng)
    f = load_g2o(_file(tmp_path, g))
    ff = read_factors(f.path, f.graph)
    assert ff is not None
    assert np.array_equal(ff.index.keys, g2o_keys(f.graph))
    assert ff.index.plain and np.array_equal(ff.index.roots, [0])
    assert np.array_equal(ff.index.edge_rows, np.r_[np.arange(f.graph.n_edges), -1])
    ours, index = build_factor_graph(f.graph, keys=ff.index.keys)
    assert ff.fg.size() == ours.size() == f.graph.n_edges + 1 and ff.index.gauge == index.gauge
    T = f.graph.T_w_x @ make_pose(so3_exp(rng.normal(0, 0.05, (g.n_vertices, 3)) * (
        [0, 0, 1] if dim == 2 else 1)), rng.normal(0, 0.05, (g.n_vertices, 3)) * (
        [1, 1, 0] if dim == 2 else 1))
    values = build_values(f.graph, T, keys=ff.index.keys)
    assert ff.fg.error(values) == pytest.approx(ours.error(values), rel=1e-12)
    np.testing.assert_allclose(extract_poses(f.graph, ff.values, ff.index.keys), f.graph.T_w_x,
                               atol=1e-12)


def test_gtsam_reader_that_stops_early_is_not_used(tmp_path: Path) -> None:
    """gtsam.readG2o stops at a comment line: fewer factors than our parse, so `read_factors`
    declines and `optimize_file` builds the factors itself, with the same result."""
    g = laps_2d(np.random.default_rng(44))[0]
    plain = _file(tmp_path, g)
    lines = plain.read_text().splitlines()
    lines.insert(g.n_vertices + 5, "# a comment between the edges")
    commented = tmp_path / "c.g2o"
    commented.write_text("\n".join(lines) + "\n")
    f = load_g2o(commented)
    assert f.graph.n_edges == g.n_edges and read_factors(commented, f.graph) is None
    a = optimize_file(plain, tmp_path / "a.g2o")
    b = optimize_file(commented, tmp_path / "b.g2o")
    assert a.final_gtsam_error == pytest.approx(b.final_gtsam_error, rel=1e-12)
    assert a.init_errors == pytest.approx(b.init_errors, rel=1e-12)
    assert a.init_used == b.init_used and a.iterations == b.iterations


@pytest.mark.parametrize("init", ["auto", "file", "odometry", "chordal"])
@pytest.mark.parametrize("dim", [2, 3])
def test_optimize_from_gtsams_factors_equals_our_build(tmp_path: Path, init: str, dim: int) -> None:
    """`optimize(..., factors=read_factors(...))` reaches what `optimize` reaches from the
    factors it builds itself: the same start, candidate costs, iterations, final cost and
    poses; a forced start's cost (LM's initial error) is the numpy cost of those poses."""
    rng = np.random.default_rng(50 + dim)
    g = laps_2d(rng)[0] if dim == 2 else sphere_3d(rng)[0]
    f = load_g2o(_file(tmp_path, g))
    cfg = OptimizeConfig(init=init)  # type: ignore[arg-type]
    ours = optimize(f.graph, cfg)
    fast = optimize(f.graph, cfg, factors=read_factors(f.path, f.graph))
    assert fast.init_used == ours.init_used and fast.iterations == ours.iterations
    assert set(fast.init_errors) == set(ours.init_errors)
    # gtsam's InitializePose3 amplifies rounding: measurements 1e-15 rad apart move its
    # estimate's cost by up to 2e-4 (relative) on this graph; LM then ends at one optimum.
    chordal_rtol = 1e-3 if dim == 3 else 1e-9
    for k, v in ours.init_errors.items():
        assert fast.init_errors[k] == pytest.approx(v, rel=chordal_rtol if k == "chordal" else 1e-9)
    assert fast.final_error == pytest.approx(ours.final_error, rel=1e-7)
    # The file poses as gtsam parses them differ from ours by rounding (Pose2 from the written
    # angle, ours through cos/sin): LM ends within its tolerance of the same optimum.
    np.testing.assert_allclose(fast.graph.T_w_x, ours.graph.T_w_x, atol=1e-6)
    if init in ("file", "odometry"):
        T0 = f.graph.T_w_x if init == "file" else odometry_poses(f.graph)
        assert fast.init_errors[init] == pytest.approx(edge_costs(f.graph, T0).sum(), rel=1e-9)


def test_odometry_chaining_3d_matches_the_sequential_chain() -> None:
    """Pointer-jumping composition (`_compose_tree`) equals composing one step after another,
    on two chains (one of them stored with reversed edges) and a vertex without odometry."""
    rng = np.random.default_rng(60)
    n = 37
    T_a_b = make_pose(so3_exp(rng.normal(0, 0.3, (n, 3))), rng.normal(0, 1.0, (n, 3)))
    start = make_pose(so3_exp(rng.normal(0, 1.0, (n, 3))), rng.normal(0, 5.0, (n, 3)))
    child = np.r_[np.arange(1, 20), np.arange(21, 36)]
    parent = child - 1
    T = _compose_tree(start, child, parent, T_a_b[child])
    ref = start.copy()
    for c, p in zip(child.tolist(), parent.tolist(), strict=True):
        ref[c] = ref[p] @ T_a_b[c]
    np.testing.assert_allclose(T, ref, atol=1e-9)
    assert np.array_equal(T[[0, 20, 36]], start[[0, 20, 36]])  # roots and the lone vertex
    # The 3-D graph's own odometry: the same as the sequential chain, edges reversed too.
    g = sphere_3d(np.random.default_rng(61))[0]
    odo = g.kind_mask("odometry")
    seq = chain(g.T_a_b[odo][np.argsort(g.edge_a[odo])], g.T_w_x[0])
    np.testing.assert_allclose(odometry_poses(g), seq, atol=1e-9)
    rev = g._replace(
        edge_a=np.where(odo, g.edge_b, g.edge_a),
        edge_b=np.where(odo, g.edge_a, g.edge_b),
        T_a_b=np.where(odo[:, None, None], inverse(g.T_a_b), g.T_a_b),
    )
    np.testing.assert_allclose(odometry_poses(rev), seq, atol=1e-9)


def test_odometry_start_of_a_file_without_vertices_is_the_file_start(tmp_path: Path) -> None:
    """Without vertices the file's poses are the odometry chained (the edges in file order,
    odometry first): the forced odometry start reuses gtsam's values of them and reaches what
    the start built from our chaining reaches; the automatic start reports the odometry
    start with the file start's cost (not costed once more)."""
    g = laps_2d(np.random.default_rng(45))[0]
    path = _file(tmp_path, g)
    edges_only = tmp_path / "edges.g2o"
    edges_only.write_text("".join(line + "\n" for line in path.read_text().splitlines()
                                  if line.startswith("EDGE_SE2 ")))
    f = load_g2o(edges_only)
    assert np.allclose(odometry_poses(f.graph), f.graph.T_w_x, rtol=0.0, atol=1e-9)
    ff = read_factors(f.path, f.graph)
    assert ff is not None
    cfg = OptimizeConfig(init="odometry")
    fast = optimize(f.graph, cfg, factors=ff)
    ours = optimize(f.graph, cfg)
    assert fast.init_used == ours.init_used == "odometry" and fast.iterations == ours.iterations
    assert fast.init_errors["odometry"] == pytest.approx(
        edge_costs(f.graph, odometry_poses(f.graph)).sum(), rel=1e-9)
    assert fast.final_error == pytest.approx(ours.final_error, rel=1e-9)
    auto = optimize(f.graph, factors=read_factors(f.path, f.graph))
    assert auto.init_errors["odometry"] == auto.init_errors["file"] == pytest.approx(
        fast.init_errors["odometry"], rel=1e-9)


@pytest.mark.parametrize("init", ["chordal", "file"])
@pytest.mark.parametrize("dim", [2, 3])
def test_first_iteration_alone_then_the_rest_is_gtsams_run(init: str, dim: int) -> None:
    """LM's first iteration made on its own (`_first_iteration`, as `optimize` watches it) and
    then `optimize()`: the same iterations, hook calls, final error and estimate as gtsam's
    uninterrupted run; a run that stops after one iteration is reported as stopped."""
    g = (laps_2d(np.random.default_rng(70), noise=0.05)[0] if dim == 2
         else sphere_3d(np.random.default_rng(71))[0])
    fg, index = build_factor_graph(g)
    start = choose_start(g, init, fg, index).values
    for max_iters in (1, 2, 100):
        runs = []
        for split in (False, True):
            calls: list[tuple[int, float]] = []
            params = _lm_params(OptimizeConfig(max_iters=max_iters),
                                lambda i, n, msg, c=calls: c.append((i, msg)))
            opt = gtsam.LevenbergMarquardtOptimizer(fg, start, params)
            done = _first_iteration(opt, params) if split else False
            result = opt.values() if done else opt.optimize()
            runs.append((opt.iterations(), fg.error(result), calls,
                         extract_poses(g, result, index.keys)))
            if split:  # stopped after one iteration: by the limit or by convergence
                assert done == (opt.iterations() == 1)
        (it_a, e_a, calls_a, T_a), (it_b, e_b, calls_b, T_b) = runs
        assert it_a == it_b and e_a == e_b and calls_a == calls_b
        np.testing.assert_array_equal(T_a, T_b)


def test_cauchy_loops_wrap_only_the_loop_factors() -> None:
    """`cauchy_loops` gives the Cauchy graph `build_factor_graph` builds (the same error at
    any poses) and leaves the factor graph it copies untouched."""
    g = laps_2d(np.random.default_rng(72), noise=0.05)[0]
    fg, index = build_factor_graph(g)
    ref, _ = build_factor_graph(g, robust=kernel("cauchy", CAUCHY_K))
    robust = cauchy_loops(g, fg, index)
    loops = set(np.flatnonzero(g.kind_mask("loop")).tolist())
    for i in range(fg.size()):
        wrapped = isinstance(robust.at(i).noiseModel(), gtsam.noiseModel.Robust)
        assert wrapped == (i in loops)
        assert not isinstance(fg.at(i).noiseModel(), gtsam.noiseModel.Robust)
    values = build_values(g, odometry_poses(g))
    assert robust.error(values) == pytest.approx(ref.error(values), rel=1e-12)
    assert robust.error(values) < fg.error(values)


def _stuck_laps():  # noqa: ANN202 - test helper
    """A 2-D graph (laps_2d seed 1, noise 0.5, 3 laps of 40) where LM from the chordal start
    ends in a local minimum that fails the chi2 test (8.4x its threshold after the first
    iteration) and the Cauchy restart reaches one that passes."""
    return laps_2d(np.random.default_rng(1), laps=3, per_lap=40, noise=0.5)[0]


def test_a_start_far_from_any_consistent_optimum_restarts_after_one_iteration(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """With the factor lowered below this graph's 8.4x the automatic start restarts after one
    LM iteration, and ends where the full run from the chordal start followed by the
    restart ends (the default factor, 10, lets the run finish here): the same cost, poses,
    iterations and start; the note says which way was taken."""
    import backend.graph.optimize as optimize_module

    g = _stuck_laps()
    full = optimize(g)
    assert full.init_used == "chordal, then Cauchy restart"
    assert "failed the chi2 test" in full.init_notes[-1]
    assert not inconsistent(g, full.final_error)
    monkeypatch.setattr(optimize_module, "STUCK_FACTOR", 3.0)
    early = optimize(g)
    assert early.init_used == full.init_used and early.iterations == full.iterations
    assert "after one iteration, over 3x the threshold" in early.init_notes[-1]
    assert early.final_error == full.final_error and early.init_errors == full.init_errors
    np.testing.assert_array_equal(early.graph.T_w_x, full.graph.T_w_x)


@pytest.mark.parametrize("case", ["restart fails the test", "optimum fails the test"])
def test_a_restart_that_fails_the_test_lets_the_first_run_finish(
    monkeypatch: pytest.MonkeyPatch, case: str
) -> None:
    """Where the cost after one iteration is over 10x the threshold but the restart does not
    pass the chi2 test either, the first run is finished and the lower of the two is kept,
    as without the shortcut: laps_2d seed 1 at noise 0.5 over 4 laps (21x; the restart is
    lower, 815 against 4830) and a sphere whose information is 10x too tight (62x; nothing
    passes, the chordal start's optimum is kept)."""
    import backend.graph.optimize as optimize_module

    g = (laps_2d(np.random.default_rng(1), laps=4, per_lap=40, noise=0.5)[0]
         if case == "restart fails the test" else sphere_3d(np.random.default_rng(0), noise=0.1)[0])
    watched = optimize(g)
    monkeypatch.setattr(optimize_module, "STUCK_FACTOR", float("inf"))
    plain = optimize(g)
    assert watched.init_used == plain.init_used == (
        "chordal, then Cauchy restart" if case == "restart fails the test" else "chordal")
    assert watched.final_error == plain.final_error and watched.iterations == plain.iterations
    assert watched.init_notes == plain.init_notes
    np.testing.assert_array_equal(watched.graph.T_w_x, plain.graph.T_w_x)


def test_mit_restarts_after_one_iteration_and_reaches_its_optimum(
    shared_data: Path, tmp_path: Path
) -> None:
    """MIT: LM from the chordal start is 193x the chi2 threshold after one iteration; the
    automatic start goes to the Cauchy restart then and ends at the optimum (20.6035, which
    the chordal and file starts miss at 385.12), without the rest of the chordal run."""
    r = optimize_file(need(shared_data / "posegraphs" / "MIT.g2o"), tmp_path / "mit.g2o")
    assert r.init_used == "chordal, then Cauchy restart"
    assert "after one iteration" in r.init_notes[-1]
    assert r.final_gtsam_error == pytest.approx(20.6034735, rel=1e-8)
    assert (tmp_path / "mit.g2o").is_file()


def test_components_of_a_chained_graph_without_the_graph_search() -> None:
    """The shortcut for graphs whose neighbouring vertex rows are all linked gives what the
    sparse graph search gives, and graphs with a gap in the chain still go to the search:
    one part bridged by a loop over the gap, two parts without it, a few edges."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    def search(graph, rows):  # noqa: ANN001, ANN202 - the reference
        n = graph.n_vertices
        adj = coo_matrix((np.ones(len(rows)), (graph.edge_a[rows], graph.edge_b[rows])),
                         shape=(n, n))
        return connected_components(adj, directed=False)

    g = laps_2d(np.random.default_rng(73))[0]
    gap = int(np.flatnonzero(g.edge_a == 10)[0])  # the odometry edge 10 -> 11
    cases = [np.arange(g.n_edges), np.delete(np.arange(g.n_edges), gap),
             np.flatnonzero(g.kind_mask("odometry") & (g.edge_a != 10)), np.arange(3)]
    for rows in cases:
        n, label = component_labels(g, rows)
        n_ref, label_ref = search(g, rows)
        assert n == n_ref
        np.testing.assert_array_equal(label, label_ref)
    assert component_labels(g, cases[2])[0] == 2  # the gap splits the chain without loops
    assert component_labels(g, cases[1])[0] == 1  # a loop bridges it


def test_chi2_test_of_the_whole_graph_decides_as_the_quantile_does() -> None:
    """`inconsistent` passes a chi2 at or below factor x r without the quantile (which lies
    above the mean r): the same verdict as the 0.999 quantile of chi2(r) on every cost around
    the mean, the quantile and 10x both, NaN included."""
    from scipy.stats import chi2

    g = laps_2d(np.random.default_rng(74))[0]
    r = 3 * (g.n_edges - g.n_vertices + 1)
    q = float(chi2.isf(1e-3, r))
    assert q > r
    for factor in (1.0, 10.0):
        for c in (0.0, 0.5 * r, r, 0.5 * (r + q), q * (1 - 1e-9), q * (1 + 1e-9), 2 * q, 11 * q):
            e = factor * c / 2.0
            assert inconsistent(g, e, factor=factor) == (2.0 * e > factor * q), (factor, c)
    assert not inconsistent(g, float("nan"))


@pytest.mark.parametrize("dim", [2, 3])
def test_odometry_start_is_costed_by_the_edges_it_does_not_compose(dim: int) -> None:
    """The steps `odometry_chained` composes hold at its poses (their cost is rounding), so
    the automatic start's odometry cost, taken over the other edges, is the cost of all the
    edges; duplicate odometry edges (not composed) are costed, and the poses are
    `odometry_poses`'."""
    from backend.graph.posegraph import odometry_chained

    g = (laps_2d(np.random.default_rng(80), noise=0.05)[0] if dim == 2
         else sphere_3d(np.random.default_rng(81))[0])
    # A second, disagreeing odometry edge between vertices 3 and 4: not a composed step.
    k = int(np.flatnonzero((g.edge_a == 3) & (g.edge_b == 4))[0])
    moved = g.T_a_b[k].copy()
    moved[:3, 3] += 0.3
    g = replace(g, edge_kind=np.append(g.edge_kind, "odometry"),
                edge_a=np.append(g.edge_a, 3), edge_b=np.append(g.edge_b, 4),
                T_a_b=np.concatenate([g.T_a_b, moved[None]]),
                information=np.concatenate([g.information, g.information[k][None]]),
                edge_id=np.append(g.edge_id, g.n_edges))
    T, steps = odometry_chained(g)
    np.testing.assert_array_equal(T, odometry_poses(g))
    assert g.n_edges - 1 not in steps and k in steps
    costs = edge_costs(g, T)
    assert costs[steps].max() < 1e-18
    assert float(costs[g.n_edges - 1]) > 1.0
    rest = np.setdiff1d(np.arange(g.n_edges), steps)
    np.testing.assert_array_equal(edge_costs(g, T, rest), costs[rest])
    fg, index = build_factor_graph(g)
    start = choose_start(g, "auto", fg, index)
    assert start.errors["odometry"] == pytest.approx(float(costs.sum()), rel=1e-12)
    np.testing.assert_array_equal(start.T_w_x_odometry, T)


def test_chordal_start_costed_by_lms_own_initial_error() -> None:
    """With `lm` the automatic start costs the chordal start by the optimizer it builds on it
    (the same number as the graph error) and hands that optimizer on when the start is
    used; `optimize` ends where LM built afresh from the chosen values (its own ordering)
    ends: the same error, iterations and poses."""
    g = laps_2d(np.random.default_rng(82), noise=0.05)[0]
    fg, index = build_factor_graph(g)
    plain = choose_start(g, "auto", fg, index)
    params = _lm_params(OptimizeConfig(), ordering=colamd(fg))
    built = choose_start(g, "auto", fg, index,
                         lm=lambda v: gtsam.LevenbergMarquardtOptimizer(fg, v, params))
    assert plain.used == built.used == "chordal" and plain.optimizer is None
    assert built.errors == plain.errors
    assert built.optimizer is not None
    ref = gtsam.LevenbergMarquardtOptimizer(fg, plain.values, _lm_params(OptimizeConfig()))
    result_ref = ref.optimize()
    result = built.optimizer.optimize()
    assert built.optimizer.iterations() == ref.iterations()
    assert fg.error(result) == fg.error(result_ref)
    np.testing.assert_array_equal(extract_poses(g, result, index.keys),
                                  extract_poses(g, result_ref, index.keys))
    res = optimize(g)
    assert res.init_used == "chordal" and res.iterations == ref.iterations()
    assert res.init_errors == plain.errors


def test_restart_notes_say_what_the_restart_reached_once(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Both restart notes (stuck after one iteration; optimum failing the chi2 test) say why,
    then the restart's one sentence, once."""
    import backend.graph.optimize as optimize_module

    g = _stuck_laps()
    late = optimize(g).init_notes[-1]
    monkeypatch.setattr(optimize_module, "STUCK_FACTOR", 3.0)
    early = optimize(g).init_notes[-1]
    sentence = "LM with a Cauchy kernel from the odometry, then without, reached"
    for note, why in ((late, "failed the chi2 test"), (early, "after one iteration")):
        assert note.count(sentence) == 1 and why in note
        assert note.index(why) < note.index(sentence)
