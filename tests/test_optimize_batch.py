"""Batch LM, initialisations, robust options, PCM, iSAM2, divergence and the CLI."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import gtsam
import numpy as np
import pytest

from backend.graph.g2o import read_g2o, write_g2o
from backend.graph.isam import IncrementalOptimizer
from backend.graph.optimize import (
    OptimizationDivergedError,
    OptimizeConfig,
    _check_divergence,
    initial_values,
    odometry_poses,
    optimize,
)
from backend.graph.pcm import PcmConfig, adjoint, pcm_filter
from backend.graph.posegraph import PoseGraph, planar_poses
from fabslam.cli import main as cli
from fabslam.core.errors import ConfigError, GraphError
from fabslam.core.geometry import chain, inverse, make_pose, so3_exp
from tests.conftest import need
from tests.test_graph_synthetic import laps_2d, sphere_3d


def _rmse(T1: np.ndarray, T2: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((T1[:, :3, 3] - T2[:, :3, 3]) ** 2, axis=1))))


def test_lm_square_with_exact_measurements_reaches_truth() -> None:
    """Four poses on a unit square, exact odometry and closure: the optimum is the square."""
    xyt = np.array([[0, 0, 0], [1, 0, np.pi / 2], [1, 1, np.pi], [0, 1, -np.pi / 2]], float)
    T = planar_poses(xyt)
    pairs = [(0, 1), (1, 2), (2, 3), (3, 0)]
    Z = np.stack([inverse(T[i]) @ T[j] for i, j in pairs])
    start = T @ planar_poses(
        np.array([[0, 0, 0], [0.2, -0.1, 0.1], [-0.1, 0.3, -0.2], [0.1, 0.1, 0.2]])
    )
    g = PoseGraph(
        2,
        np.zeros(4),
        np.arange(4),
        start,
        np.array(["odometry"] * 3 + ["loop"]),
        np.array([0, 1, 2, 3]),
        np.array([1, 2, 3, 0]),
        Z,
        np.tile(np.eye(3) * 100, (4, 1, 1)),
        np.arange(4),
    )
    r = optimize(g, OptimizeConfig(init="file"))
    assert r.initial_error > 1.0
    assert r.final_error < 1e-12
    assert np.allclose(r.graph.T_w_x, T, atol=1e-6)
    assert r.converged and r.rejected_edge_ids == ()


@pytest.mark.parametrize("dim", [2, 3])
def test_chordal_initialisation_beats_odometry_on_noisy_loops(dim: int) -> None:
    rng = np.random.default_rng(7)
    if dim == 2:
        g, T_true, _ = laps_2d(rng, laps=3, noise=0.05)
    else:
        g, T_true = sphere_3d(rng, n=80, noise=0.05)
    odo = optimize(g, OptimizeConfig(init="odometry", max_iters=1))
    chordal = optimize(g, OptimizeConfig(init="chordal", max_iters=1))
    assert chordal.initial_error < 0.1 * odo.initial_error
    full_c = optimize(g, OptimizeConfig(init="chordal"))
    full_o = optimize(g, OptimizeConfig(init="odometry"))
    assert full_c.final_error == pytest.approx(full_o.final_error, rel=1e-4)


def test_chordal_start_survives_information_spanning_decades(caplog) -> None:
    """Regression (the demo map, "chordal start skipped: Indeterminate linear system"):
    gtsam's InitializePose3 refuses a well-posed graph whose odometry rotation information is
    1e5-1e8 times the loops'; the chordal start then comes from the unit-information
    relaxation instead of being lost."""
    from dataclasses import replace

    g, _ = sphere_3d(np.random.default_rng(7), n=80, noise=0.05)
    info = g.information.copy()
    info[g.kind_mask("odometry"), :3, :3] *= 1e6
    g = replace(g, information=info)
    with caplog.at_level(logging.INFO, logger="backend.graph.optimize"):
        chordal = optimize(g, OptimizeConfig(init="chordal"))
    assert "used unit information" in caplog.text
    odo = optimize(g, OptimizeConfig(init="odometry"))
    assert chordal.converged
    assert chordal.final_error == pytest.approx(odo.final_error, rel=1e-4)
    auto = optimize(g, OptimizeConfig())
    assert "chordal" in auto.init_errors and not auto.init_notes


def test_odometry_poses_planar_matches_sequential_chain() -> None:
    g, _, _ = laps_2d(np.random.default_rng(8))
    T = odometry_poses(g)
    seq = chain(g.T_a_b[: g.n_vertices - 1], g.T_w_x[0])
    assert np.allclose(T, seq, atol=1e-9)
    # The same on a graph stored with reversed odometry edges.
    rev = g._replace(
        edge_a=np.where(g.kind_mask("odometry"), g.edge_b, g.edge_a),
        edge_b=np.where(g.kind_mask("odometry"), g.edge_a, g.edge_b),
        T_a_b=np.where(g.kind_mask("odometry")[:, None, None], inverse(g.T_a_b), g.T_a_b),
    )
    assert np.allclose(odometry_poses(rev), T, atol=1e-9)


def test_gnc_and_kernels_with_few_wrong_loops() -> None:
    rng = np.random.default_rng(9)
    g, T_true, wrong = laps_2d(rng, laps=3, n_wrong=4)
    clean = optimize(g.without_edges(wrong.tolist()))
    gnc = optimize(g, OptimizeConfig(robust="gnc", init="odometry"))
    assert set(wrong.tolist()) <= set(gnc.rejected_edge_ids)
    assert len(gnc.rejected_edge_ids) <= len(wrong) + 4  # GNC also drops a few true loops
    assert _rmse(gnc.graph.T_w_x, clean.graph.T_w_x) < 0.05
    plain = optimize(g, OptimizeConfig(init="odometry"))
    huber = optimize(g, OptimizeConfig(robust="huber", init="odometry"))
    cauchy = optimize(g, OptimizeConfig(robust="cauchy", init="odometry"))
    e_plain = _rmse(plain.graph.T_w_x, clean.graph.T_w_x)
    assert _rmse(huber.graph.T_w_x, clean.graph.T_w_x) < e_plain
    assert _rmse(cauchy.graph.T_w_x, clean.graph.T_w_x) < e_plain


@pytest.mark.parametrize("n_wrong", [40, 200])
def test_pcm_rejects_injected_wrong_loops_and_keeps_right_ones(n_wrong: int) -> None:
    rng = np.random.default_rng(10)
    g, _, wrong = laps_2d(rng, laps=3, n_wrong=n_wrong)
    true_loops = g.edge_id[g.kind_mask("loop") & ~np.isin(g.edge_id, wrong)]
    r = optimize(g, OptimizeConfig(robust="pcm", init="chordal"))
    assert set(wrong.tolist()) <= set(r.rejected_edge_ids)
    # Stated covariances are the true ones here, so chi2 tests at 0.999 lose a few true loops.
    assert np.isin(true_loops, r.graph.edge_id).mean() >= 0.95
    clean = optimize(g.without_edges(wrong.tolist()))
    assert _rmse(r.graph.T_w_x, clean.graph.T_w_x) < 0.02
    stage = pcm_filter(g, PcmConfig())
    assert not stage.accepted[wrong].any()  # none of the wrong ones passes the pairwise stage
    assert stage.checked_pairs > stage.consistent_pairs > 0


def test_pcm_on_3d_graph_keeps_all_true_loops() -> None:
    g, _ = sphere_3d(np.random.default_rng(11), n=80)
    r = optimize(g, OptimizeConfig(robust="pcm"))
    assert len(r.rejected_edge_ids) <= 1  # of 20 true loops; the chi2 tests run at 0.999


def test_adjoint_matches_gtsam() -> None:
    rng = np.random.default_rng(12)
    T = make_pose(so3_exp(rng.normal(size=3)), rng.normal(size=3))
    assert np.allclose(adjoint(T[None], 3)[0], gtsam.Pose3(T).AdjointMap(), atol=1e-12)
    T2 = planar_poses(np.array([1.0, -2.0, 0.7]))
    assert np.allclose(
        adjoint(T2[None], 2)[0], gtsam.Pose2(1.0, -2.0, 0.7).AdjointMap(), atol=1e-12
    )


@pytest.mark.parametrize("dim", [2, 3])
def test_isam2_matches_batch(dim: int) -> None:
    rng = np.random.default_rng(13)
    g = laps_2d(rng, laps=2)[0] if dim == 2 else sphere_3d(rng, n=50)[0]
    batch = optimize(g, OptimizeConfig(relative_error_tol=1e-10, absolute_error_tol=1e-12))
    inc = IncrementalOptimizer(dim=dim, relinearize_threshold=1e-4)
    edges = list(g.edges())
    for k in range(g.n_vertices):
        guess = g.T_w_x[k]
        new_edges = [e for e in edges if max(e.a[1], e.b[1]) == k]
        inc.update([(0, k)], guess[None], new_edges)
    inc.update([], np.zeros((0, 4, 4)), [], extra_iterations=10)
    assert inc.keys[:3] == ((0, 0), (0, 1), (0, 2))
    assert np.allclose(inc.estimate(), batch.graph.T_w_x, atol=1e-4)


def test_divergence_is_reported() -> None:
    with pytest.raises(OptimizationDivergedError, match="diverged: final cost"):
        _check_divergence(1.0, 2.0, "LM")
    with pytest.raises(OptimizationDivergedError, match="nan"):
        _check_divergence(1.0, float("nan"), "LM")
    _check_divergence(1.0, 1.0, "LM")


def test_cli_optimize_prints_json_and_writes(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    g, _, wrong = laps_2d(np.random.default_rng(14), laps=3, n_wrong=30)
    src = tmp_path / "in.g2o"
    write_g2o(src, g)
    out = tmp_path / "out.g2o"
    code = cli.main(
        ["-q", "optimize", str(src), "--out", str(out), "--robust", "pcm", "--init", "chordal"]
    )
    assert code == 0
    rep = json.loads(capsys.readouterr().out)
    for key in (
        "initial_chi2",
        "final_chi2",
        "initial_gtsam_error",
        "final_gtsam_error",
        "iterations",
        "time_s",
        "n_vertices",
        "n_edges",
        "rejected_edges",
        "converged",
    ):
        assert key in rep
    assert rep["final_chi2"] == pytest.approx(2 * rep["final_gtsam_error"])
    rejected = {e["id"] for e in rep["rejected_edges"]}
    assert all(isinstance(e["reason"], str) and e["reason"] for e in rep["rejected_edges"])
    assert set(wrong.tolist()) <= rejected
    assert rep["init_used"] == "chordal" and set(rep["init_errors"]) == {"chordal"}
    back = read_g2o(out)
    assert back.n_edges == g.n_edges - len(rep["rejected_edges"])
    assert back.n_vertices == g.n_vertices


def test_cli_divergence_exits_1_and_writes_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    g, _, _ = laps_2d(np.random.default_rng(15))
    src = tmp_path / "in.g2o"
    write_g2o(src, g)

    class Worse:
        """An optimiser whose result is worse than its start."""

        def __init__(self, fg, values, params) -> None:  # noqa: ANN001
            self._fg = fg
            self._current = values
            self._values = gtsam.Values(values)
            self._values.update(sorted(values.keys())[5], gtsam.Pose2(100.0, 0.0, 1.0))

        def optimize(self) -> gtsam.Values:
            self._current = self._values
            return self._values

        def iterate(self) -> None:  # the automatic start watches the first iteration
            self._current = self._values

        def values(self) -> gtsam.Values:
            return self._current

        def error(self) -> float:
            return self._fg.error(self._current)

        def iterations(self) -> int:
            return 1

    monkeypatch.setattr(gtsam, "LevenbergMarquardtOptimizer", Worse)
    out = tmp_path / "out.g2o"
    assert cli.main(["-q", "optimize", str(src), "--out", str(out)]) == 1
    assert "diverged" in capsys.readouterr().err
    assert not out.exists()


def test_config_validation() -> None:
    with pytest.raises(ConfigError, match="robust"):
        OptimizeConfig(robust="tukey")
    with pytest.raises(ConfigError, match="init"):
        OptimizeConfig(init="random")
    with pytest.raises(ConfigError, match="window"):
        PcmConfig(window=0)


def test_initial_values_file_roundtrip() -> None:
    g, _ = sphere_3d(np.random.default_rng(16), n=20)
    v = initial_values(g, "file")
    assert np.allclose(v.atPose3(gtsam.symbol("a", 7)).matrix(), g.T_w_x[7])


@pytest.mark.slow
def test_manhattan_reaches_known_optimum(shared_data: Path) -> None:
    g = read_g2o(need(shared_data / "posegraphs" / "manhattanOlson3500.g2o"))
    r = optimize(g, OptimizeConfig(init="chordal"))
    assert r.final_chi2 == pytest.approx(146.1, abs=0.05)


def test_issue13_conservative_covariances_reject_no_true_loop() -> None:
    """Sigmas stated ten times the real ones (as in most benchmark files): the residual check
    with the loops' own information keeps every true loop (the variance-scaled test it
    replaces rejected 20 of parking-garage's loops and 4 of CSAIL's)."""
    g, _, _ = laps_2d(np.random.default_rng(41), laps=3, noise=0.002)
    g = g._replace(information=g.information / 100.0)
    r = optimize(g, OptimizeConfig(robust="pcm"))
    plain = optimize(g)
    assert r.rejected_edge_ids == ()
    assert r.final_error == pytest.approx(plain.final_error, rel=1e-6)


def test_issue13_loop_chi2_uses_the_exact_logarithm() -> None:
    """A loop 0.26 rad off under a strongly correlated information matrix (MIT's loop 815):
    the first-order residual (translation not mapped by V^-1) gave chi2 2085, the exact one
    is gtsam's 2x factor error."""
    from backend.graph.gtsam_convert import build_factor_graph, build_values
    from backend.graph.optimize import loop_chi2

    info = np.array([[6316.8, 31153.1, 0.0], [31153.1, 153684.9, 0.0], [0.0, 0.0, 277.8]])
    T = planar_poses(np.array([[0.0, 0.0, 0.0], [3.0, 1.0, 0.4]]))
    Z = planar_poses(np.array([[3.8, 0.9, 0.14]]))
    g = PoseGraph(
        2,
        np.zeros(2),
        np.array([0, 5]),
        T,
        np.array(["loop"]),
        np.array([0]),
        np.array([1]),
        Z,
        info[None],
        np.arange(1),
    )
    fg, _ = build_factor_graph(g, add_gauge=False)
    assert loop_chi2(g, T)[0] == pytest.approx(2 * fg.error(build_values(g)), rel=1e-9)


@pytest.mark.parametrize("name", ["MIT", "CSAIL", "intel"])
def test_issue13_pcm_keeps_the_loops_of_benchmark_graphs(shared_data: Path, name: str) -> None:
    """The shared graphs hold no wrong loops: `--robust pcm` rejects at most 1 % of them and
    ends at the optimum of `--robust none` (it rejected 18 of MIT's 20 loops and 4 of CSAIL's
    128 before)."""
    g = read_g2o(need(shared_data / "posegraphs" / f"{name}.g2o"))
    plain = optimize(g)
    r = optimize(g, OptimizeConfig(robust="pcm"))
    assert len(r.rejected_edge_ids) <= 0.01 * g.kind_mask("loop").sum()
    assert r.final_error == pytest.approx(plain.final_error, rel=1e-4)


def test_issue13_rejected_loops_carry_a_reason() -> None:
    g, _, wrong = laps_2d(np.random.default_rng(12), laps=3, n_wrong=20)
    r = optimize(g, OptimizeConfig(robust="pcm"))
    assert set(wrong.tolist()) <= set(r.rejected_edge_ids)
    assert set(r.rejected_reasons) == set(r.rejected_edge_ids)
    assert all("residual chi2" in why for why in r.rejected_reasons.values())


def test_issue13_auto_start_reaches_the_optimum_where_the_file_start_is_stuck() -> None:
    """A torus whose stored poses are far off (rotations ~1 rad): LM from the file stops in a
    local minimum; the default start (auto) picks chordal and reaches the optimum, and
    reports every candidate's cost."""
    from backend.graph.outliers import torus_graph

    g, T = torus_graph(np.random.default_rng(0))
    rng = np.random.default_rng(1)
    perturb = make_pose(so3_exp(rng.normal(0, 1.0, (len(T), 3))), rng.normal(0, 1.0, (len(T), 3)))
    g = g.with_poses(T @ perturb)
    stuck = optimize(g, OptimizeConfig(init="file"))
    best = optimize(g, OptimizeConfig(init="chordal"))
    auto = optimize(g, OptimizeConfig())
    assert stuck.final_error > 10 * best.final_error
    assert auto.init_used == "chordal"
    assert set(auto.init_errors) == {"file", "odometry", "chordal"}
    assert auto.init_errors["chordal"] < auto.init_errors["odometry"] < auto.init_errors["file"]
    assert auto.final_error == pytest.approx(best.final_error, rel=1e-6)


def test_issue13_candidate_costs_are_gtsam_errors() -> None:
    """The numpy costs of the candidate starts equal gtsam's error of the same poses."""
    from backend.graph.gtsam_convert import build_factor_graph, build_values
    from backend.graph.posegraph import edge_costs

    for g in (
        laps_2d(np.random.default_rng(3), noise=0.2)[0],
        sphere_3d(np.random.default_rng(4))[0],
    ):
        fg, _ = build_factor_graph(g, add_gauge=False)
        T = odometry_poses(g) @ make_pose(so3_exp(np.zeros((g.n_vertices, 3))), np.ones(3) * 0.1)
        if g.dim == 2:
            T = planar_poses(
                np.column_stack([T[:, 0, 3], T[:, 1, 3], np.arctan2(T[:, 1, 0], T[:, 0, 0])])
            )
        assert edge_costs(g, T).sum() == pytest.approx(fg.error(build_values(g, T)), rel=1e-10)


def test_issue13_disconnected_graph_falls_back_with_a_note(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], caplog: pytest.LogCaptureFixture
) -> None:
    """lago fails on a graph of two parts (map::at): the automatic start falls back with a
    note, each part gets its own gauge, and the CLI exits 0 with the note in its JSON; a
    forced chordal start is a one-line error naming the parts (issue 16). The skipped start
    is logged as one INFO line, no warning (issue 18: the demo printed gtsam's many lines)."""
    g, T, _ = laps_2d(np.random.default_rng(5), noise=0.05)
    h = g.n_vertices // 2
    g = g.select_edges((g.edge_a < h) == (g.edge_b < h))
    with caplog.at_level(logging.INFO, logger="backend.graph.optimize"):
        r = optimize(g, OptimizeConfig(init="auto"))
    skipped = [rec for rec in caplog.records if "chordal start skipped" in rec.getMessage()]
    assert [rec.levelno for rec in skipped] == [logging.INFO]
    assert "\n" not in skipped[0].getMessage() and "2 parts" in skipped[0].getMessage()
    assert r.init_used in ("file", "odometry")
    assert any("chordal start skipped" in n and "2 parts" in n for n in r.init_notes)
    with pytest.raises(GraphError, match="2 parts"):
        optimize(g, OptimizeConfig(init="chordal"))
    src, out = tmp_path / "two.g2o", tmp_path / "out.g2o"
    write_g2o(src, g)
    assert cli.main(["-q", "optimize", str(src), "--out", str(out)]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["init_used"] in ("file", "odometry") and "chordal" in rep["init_notes"][0]
    assert read_g2o(out).n_vertices == g.n_vertices
    assert cli.main(["-q", "optimize", str(src), "--out", str(tmp_path / "o2.g2o"),
                     "--init", "chordal"]) == 1
    assert "2 parts" in capsys.readouterr().err


def test_issue13_progress_callback_sees_every_iteration() -> None:
    g, _, _ = laps_2d(np.random.default_rng(6), noise=0.1)
    calls: list[tuple[int, int, str]] = []
    r = optimize(
        g, OptimizeConfig(init="odometry"), progress=lambda d, t, m="": calls.append((d, t, m))
    )
    assert len(calls) == r.iterations and calls[-1][0] == r.iterations
    assert all(t == 100 and m.startswith("error ") for _, t, m in calls)


def test_loop_runs_groups_loops_stepping_along_both_stretches() -> None:
    """Runs: loops whose ends step by at most `gap` along both chains, in either direction."""
    from backend.graph.pcm import loop_runs

    g, _, _ = laps_2d(np.random.default_rng(20), laps=2, per_lap=40)
    loops = np.flatnonzero(g.kind_mask("loop"))  # (j - 40 -> j), j = 40..79: one run
    assert [len(r) for r in loop_runs(g, loops, gap=1)] == [40]
    # Every third loop: steps of 3 at both ends join at gap 3, not at gap 2.
    sparse = loops[::3]
    assert loop_runs(g, sparse, gap=2) == []
    assert [len(r) for r in loop_runs(g, sparse, gap=3)] == [len(sparse)]
    # Two stretches apart: two runs.
    two = np.r_[loops[:5], loops[20:25]]
    assert sorted(len(r) for r in loop_runs(g, two, gap=2)) == [5, 5]


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4])
def test_pcm_rejects_runs_of_consistent_wrong_loops_under_loose_covariances(seed: int) -> None:
    """Perceptual aliasing on a graph whose stated covariances are ~45x the real errors (as
    manhattan's and intel's): groups of 5 mutually consistent wrong loops with tighter stated
    information than the true ones bend the estimate onto themselves, so that each member's
    residual is small and its own deleted residual is masked by the rest of its run. Main
    before the leave-runs-out test kept 8, 5 and 10 of them on these seeds (RMSE 2.2-5.7 m);
    seeds 1 and 4 kept none before; seed 5 kept 2 (0.11 m) after the test and keeps 1 (0.09 m)
    with the calibrated rounds, a known miss."""
    from dataclasses import replace

    from backend.graph.outliers import add_wrong_loops

    g, _, _ = laps_2d(np.random.default_rng(seed), laps=4, per_lap=60, noise=0.01)
    g = replace(g, information=g.information / 2000.0)
    ref = optimize(g)
    bad, wrong = add_wrong_loops(
        g, 0.5, "clustered", np.random.default_rng(100 + seed), T_ref=ref.graph.T_w_x
    )
    r = optimize(bad, OptimizeConfig(robust="pcm"))
    assert set(wrong.tolist()) <= set(r.rejected_edge_ids)
    assert set(r.rejected_edge_ids) == set(wrong.tolist())  # no true loop lost
    assert _rmse(r.graph.T_w_x, ref.graph.T_w_x) < 1e-3



@pytest.mark.slow
def test_issue13_a_chance_run_of_ten_wrong_loops_is_left_out(shared_data: Path) -> None:
    """manhattan cut to 2,500 poses, 80 % clustered, seed 2: two aliased groups of 5 that
    overlap at both ends form a run of 10, as long as CORE_CLUSTER, which the left-out run
    test skipped (10 wrong kept, 60 true lost, 35.5 m). Every run holding fewer than half of
    the kept loops is now left out."""
    from backend.graph.outliers import add_wrong_loops, first_vertices

    g = first_vertices(read_g2o(need(shared_data / "posegraphs" / "manhattanOlson3500.g2o")), 2500)
    ref = optimize(g)
    bad, wrong = add_wrong_loops(
        g, 0.8, "clustered", np.random.default_rng(2), T_ref=ref.graph.T_w_x
    )
    r = optimize(bad, OptimizeConfig(robust="pcm"))
    assert set(r.rejected_edge_ids) == set(wrong.tolist())
    assert _rmse(r.graph.T_w_x, ref.graph.T_w_x) < 0.05


def _lap_joined_by_loops_only(keep_loops: int) -> PoseGraph:
    """Three laps of 40 poses: lap 2 follows lap 1 by odometry and revisits it at every pose
    (40 loops), lap 3 has no odometry from lap 2 and revisits lap 1 by `keep_loops`
    consecutive loops only (as a session that joins a map by one revisit); vertex 0 fixed."""
    from dataclasses import replace

    g, _, _ = laps_2d(np.random.default_rng(3), laps=3, per_lap=40)
    loops = g.kind_mask("loop")
    cut = (g.kind_mask("odometry") & (g.edge_a == 79)) | (
        loops & (g.edge_b >= 80 + keep_loops))
    return replace(g.select_edges(~cut), fixed=np.array([0], dtype=np.int64))


def test_pcm_keeps_the_only_run_that_joins_a_part() -> None:
    """Regression (issue 13/14): once runs of 10 loops or more were left out too, a session
    joined to the map by one run of 15 loops was left out with it, held by nothing, and
    gtsam's marginals failed ('Indeterminate linear system'; the 8-session batch benchmark's
    map join stopped with a GraphError). Such a run has nothing to be judged against and
    stays kept."""
    from backend.graph.optimize.robust import _not_bridging

    g = _lap_joined_by_loops_only(15)
    join = np.flatnonzero(g.kind_mask("loop") & (g.edge_b >= 80))
    revisit = np.flatnonzero(g.kind_mask("loop") & (g.edge_b < 80))
    assert len(join) == 15 and len(revisit) == 40
    kept = np.ones(g.n_edges, dtype=bool)
    assert _not_bridging(g, kept, [join]) == []
    out = _not_bridging(g, kept, [revisit[:20], join])
    assert len(out) == 1 and np.array_equal(out[0], revisit[:20])
    # Half of the joining run can be left out: the other half still holds lap 3.
    out = _not_bridging(g, kept, [join[:7]])
    assert len(out) == 1 and np.array_equal(out[0], join[:7])
    r = optimize(g, OptimizeConfig(robust="pcm"))
    assert r.rejected_edge_ids == () or not np.isin(g.edge_id[join], r.rejected_edge_ids).any()
    assert np.isin(g.edge_id[join], r.graph.edge_id).all()
