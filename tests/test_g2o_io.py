"""g2o reading and writing: round trips, information order, bad input."""

from __future__ import annotations

from pathlib import Path

import gtsam
import numpy as np
import pytest

from backend.graph.g2o import load_g2o, read_g2o, write_g2o
from backend.graph.gtsam_convert import build_factor_graph, build_values, reorder_information
from fabslam.core.errors import GraphError
from tests.conftest import need
from tests.test_graph_synthetic import laps_2d, sphere_3d


def _same(g1, g2) -> None:  # noqa: ANN001
    assert g1.dim == g2.dim
    assert np.array_equal(g1.indices, g2.indices) and np.array_equal(g1.sessions, g2.sessions)
    assert np.allclose(g1.T_w_x, g2.T_w_x, atol=1e-12)
    assert np.array_equal(g1.edge_a, g2.edge_a) and np.array_equal(g1.edge_b, g2.edge_b)
    assert np.array_equal(g1.edge_kind, g2.edge_kind)
    assert np.allclose(g1.T_a_b, g2.T_a_b, atol=1e-12)
    assert np.allclose(g1.information, g2.information, rtol=1e-15, atol=0)
    assert np.array_equal(g1.fixed, g2.fixed)


@pytest.mark.parametrize("dim", [2, 3])
def test_write_read_equal(tmp_path: Path, dim: int) -> None:
    rng = np.random.default_rng(2)
    g = laps_2d(rng)[0] if dim == 2 else sphere_3d(rng)[0]
    g = g.with_fixed([(0, 0)])
    path = tmp_path / "g.g2o"
    write_g2o(path, g)
    back = read_g2o(path)
    _same(g, back)
    # Writing again changes no number beyond the last bit (theta <-> rotation matrix).
    write_g2o(tmp_path / "h.g2o", back)
    again = [line.split() for line in (tmp_path / "h.g2o").read_text().splitlines()]
    first = [line.split() for line in path.read_text().splitlines()]
    assert [r[0] for r in again] == [r[0] for r in first]
    for r1, r2 in zip(first[:-1], again[:-1], strict=True):
        assert np.allclose(np.array(r1[1:], float), np.array(r2[1:], float), rtol=1e-14, atol=1e-15)


def test_verbatim_edge_records(tmp_path: Path) -> None:
    g = laps_2d(np.random.default_rng(3))[0]
    write_g2o(tmp_path / "a.g2o", g)
    f = load_g2o(tmp_path / "a.g2o")
    kept = f.graph.without_edges([100, 101])
    write_g2o(tmp_path / "b.g2o", kept, f.edge_records)
    _same(kept, read_g2o(tmp_path / "b.g2o"))
    # Every edge kept (the records written as a whole) and a subset: the file's
    # lines in the graph's edge order, verbatim, after the vertices.
    for graph, ids in ((f.graph, np.arange(g.n_edges)), (kept.select_edges(
            np.arange(kept.n_edges) < 5), kept.edge_id[:5])):
        write_g2o(tmp_path / "c.g2o", graph, f.edge_records)
        lines = (tmp_path / "c.g2o").read_text().splitlines()
        assert lines[graph.n_vertices:] == [f.edge_records[i] for i in ids.tolist()]


def test_information_order_survives_and_gives_gtsam_error(tmp_path: Path) -> None:
    """A known anisotropic covariance (GTSAM order) is written translation-first and gives the
    same gtsam error as gtsam's own reader."""
    rng = np.random.default_rng(4)
    g, _ = sphere_3d(rng, n=30)
    A = rng.normal(size=(6, 6))
    info = A @ A.T + 6 * np.eye(6)
    info[0, 0] *= 50.0  # rotation about x much better known than the rest
    g = g._replace(information=np.tile(info, (g.n_edges, 1, 1)))
    path = tmp_path / "aniso.g2o"
    write_g2o(path, g)
    fields = path.read_text().splitlines()[g.n_vertices].split()
    upper = np.array(fields[10:], dtype=float)
    iu, ju = np.triu_indices(6)
    assert np.allclose(upper, reorder_information(info)[iu, ju], rtol=1e-15)
    assert upper[0] == pytest.approx(info[3, 3])  # g2o's first entry is tx-tx
    back = read_g2o(path)
    assert np.allclose(back.information, info, rtol=1e-15, atol=0)
    fg, _ = build_factor_graph(back, add_gauge=False)
    values = build_values(back)
    ref_fg, ref_values = gtsam.readG2o(str(path), True)
    assert fg.error(values) == pytest.approx(ref_fg.error(ref_values), rel=1e-9)
    assert fg.error(values) > 0


def test_information_reorder_is_an_involution() -> None:
    M = np.arange(36.0).reshape(6, 6)
    assert np.array_equal(reorder_information(reorder_information(M)), M)
    assert reorder_information(M)[0, 0] == M[3, 3] and reorder_information(M)[0, 3] == M[3, 0]


def test_file_without_vertices_is_composed_from_edges(tmp_path: Path) -> None:
    p = tmp_path / "edges.g2o"
    p.write_text(
        "EDGE_SE2 0 1 1 0 0 1 0 0 1 0 1\n"
        "EDGE_SE2 1 2 1 0 1.5707963267948966 1 0 0 1 0 1\n"
        "EDGE_SE2 2 3 1 0 0 1 0 0 1 0 1\n"
    )
    g = read_g2o(p)
    assert g.n_vertices == 4
    assert np.allclose(g.T_w_x[3, :2, 3], [2.0, 1.0])


_GOOD_V = "VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 0\n"
# The upper triangle of a 6x6 identity information matrix, row by row (g2o EDGE_SE3:QUAT).
_UNIT_INFO_SE3 = "1 0 0 0 0 0 1 0 0 0 0 1 0 0 0 1 0 0 1 0 1"
_BAD = {
    "wrong field count": (
        _GOOD_V + "EDGE_SE2 0 1 1 0 0 1 0 0 1 0 1 7\n",
        r"bad\.g2o:3: EDGE_SE2 expects 11 fields after the tag, found 12",
    ),
    "non-numeric": (
        _GOOD_V + "EDGE_SE2 0 1 1 x 0 1 0 0 1 0 1\n",
        r"bad\.g2o:3: EDGE_SE2 field 4: non-numeric value 'x'",
    ),
    "missing information": (
        _GOOD_V + "EDGE_SE2 0 1 1 0 0\n",
        r"bad\.g2o:3: .*found 5 \(missing information matrix\)",
    ),
    "unknown vertex": (
        _GOOD_V + "EDGE_SE2 0 7 1 0 0 1 0 0 1 0 1\n",
        r"bad\.g2o:3: refers to unknown vertex 7",
    ),
    "singular information": (
        _GOOD_V + "EDGE_SE2 0 1 1 0 0 1 0 0 1 0 0\n",
        r"bad\.g2o:3: information matrix is singular",
    ),
    "indefinite information": (
        _GOOD_V + "EDGE_SE2 0 1 1 0 0 1 2 0 1 0 1\n",
        r"bad\.g2o:3: information matrix is singular or not positive definite",
    ),
    "duplicate vertex": (
        "VERTEX_SE2 0 0 0 0\nVERTEX_SE2 0 1 0 0\nEDGE_SE2 0 1 1 0 0 1 0 0 1 0 1\n",
        r"bad\.g2o:2: duplicate vertex id 0",
    ),
    "unsupported record": (
        _GOOD_V + "EDGE_SE2_XY 0 1 1 0 1 0 1\n",
        r"bad\.g2o:3: unsupported record 'EDGE_SE2_XY'",
    ),
    "non-finite": (
        _GOOD_V + "EDGE_SE2 0 1 nan 0 0 1 0 0 1 0 1\n",
        r"bad\.g2o:3: EDGE_SE2 field 3: non-finite",
    ),
    "self edge": (
        _GOOD_V + "EDGE_SE2 1 1 1 0 0 1 0 0 1 0 1\n",
        r"bad\.g2o:3: edge from a vertex to itself",
    ),
    "non-integer id": (
        _GOOD_V + "EDGE_SE2 0 1.5 1 0 0 1 0 0 1 0 1\n",
        r"bad\.g2o:3: vertex id 1.5",
    ),
    "fix unknown": (
        _GOOD_V + "EDGE_SE2 0 1 1 0 0 1 0 0 1 0 1\nFIX 9\n",
        r"bad\.g2o:4: refers to unknown vertex 9",
    ),
    "no edges": (_GOOD_V, r"bad\.g2o: no EDGE_SE2 records"),
    "mixed": (_GOOD_V + "VERTEX_SE3:QUAT 2 0 0 0 0 0 0 1\n", r"bad\.g2o: mixes SE2 and SE3"),
    "zero quaternion": (
        "VERTEX_SE3:QUAT 0 0 0 0 0 0 0 0\nVERTEX_SE3:QUAT 1 0 0 0 0 0 0 1\n"
        "EDGE_SE3:QUAT 0 1 1 0 0 0 0 0 1 "
        + _UNIT_INFO_SE3
        + "\n",
        r"bad\.g2o:1: quaternion of zero length",
    ),
}


@pytest.mark.parametrize("case", sorted(_BAD))
def test_bad_input_names_file_and_line(tmp_path: Path, case: str) -> None:
    text, pattern = _BAD[case]
    p = tmp_path / "bad.g2o"
    p.write_text(text)
    with pytest.raises(GraphError, match=pattern):
        read_g2o(p)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(GraphError, match="cannot read"):
        read_g2o(tmp_path / "nope.g2o")


def test_tabs_and_comments_take_the_slow_path(tmp_path: Path) -> None:
    p = tmp_path / "tabs.g2o"
    p.write_text(
        "# comment\nVERTEX_SE2\t0 0 0 0\n  VERTEX_SE2 1 1 0 0\n\nEDGE_SE2 0 1 1 0 0 1 0 0 1 0 1\n"
    )
    g = read_g2o(p)
    assert g.n_vertices == 2 and g.n_edges == 1 and g.edge_kind[0] == "odometry"


def test_real_benchmark_file_matches_gtsam_reader(shared_data: Path) -> None:
    path = need(shared_data / "posegraphs" / "intel.g2o")
    g = read_g2o(path)
    fg, _ = build_factor_graph(g, add_gauge=False)
    ref_fg, ref_values = gtsam.readG2o(str(path), False)
    assert g.n_vertices == ref_values.size() and g.n_edges == ref_fg.size()
    assert fg.error(build_values(g)) == pytest.approx(ref_fg.error(ref_values), rel=1e-9)


def _perturbed(graph, rng: np.random.Generator) -> np.ndarray:  # noqa: ANN001
    """(N, 4, 4) poses a little off the graph's (a problem where every factor has an error)."""
    from fabslam.core.geometry import make_pose, so3_exp

    d = rng.normal(0, 0.05, (graph.n_vertices, 6))
    if graph.dim == 2:
        d[:, [0, 1, 5]] = 0.0  # planar: rotation about z, translation in x, y
    dT = np.stack([make_pose(so3_exp(r), t) for r, t in zip(d[:, :3], d[:, 3:], strict=True)])
    return graph.T_w_x @ dT


@pytest.mark.parametrize("dim", [2, 3])
def test_our_factors_pose_the_problem_gtsam_reads(tmp_path: Path, dim: int) -> None:
    """The factor graph built from our parse and gtsam.readG2o's of the same file give the
    same error at any poses (`optimize_file` uses gtsam's reader when nothing is robust:
    `backend.graph.gtsam_convert.read_factors`)."""
    rng = np.random.default_rng(30 + dim)
    g = laps_2d(rng)[0] if dim == 2 else sphere_3d(rng)[0]
    path = tmp_path / "g.g2o"
    write_g2o(path, g)
    f = load_g2o(path)
    fg_gt, _ = gtsam.readG2o(str(path), dim == 3)
    fg_ours, index = build_factor_graph(f.graph, add_gauge=False)
    T = _perturbed(f.graph, rng)
    ours = build_values(f.graph, T)
    theirs = gtsam.Values()
    for k, v in zip(f.graph.indices.tolist(), index.keys.tolist(), strict=True):
        theirs.insert(k, ours.atPose2(v) if dim == 2 else ours.atPose3(v))
    assert fg_gt.error(theirs) == pytest.approx(fg_ours.error(ours), rel=1e-9)
    assert fg_gt.size() == fg_ours.size() == f.graph.n_edges


def test_fast_and_slow_grouping_read_the_same_graph(tmp_path: Path) -> None:
    """A comment between the edges and blank lines (the fast grouping) and a tab after a tag
    (the line-by-line path) give the same graph and the same edge records."""
    g = laps_2d(np.random.default_rng(33))[0]
    path = tmp_path / "c.g2o"
    write_g2o(path, g)
    lines = path.read_text().splitlines()
    lines.insert(g.n_vertices + 5, "# a comment between the edges")
    lines.insert(3, "")
    fast = tmp_path / "fast.g2o"
    fast.write_text("\n".join(lines) + "\n")
    slow = tmp_path / "slow.g2o"
    slow.write_text("\n".join(lines).replace("EDGE_SE2 ", "EDGE_SE2\t", 1) + "\n")
    a, b = load_g2o(fast), load_g2o(slow)
    _same(a.graph, g)
    _same(b.graph, g)
    assert a.edge_records[1:] == b.edge_records[1:] and len(a.edge_records) == g.n_edges


def test_quaternions_are_normalised(tmp_path: Path) -> None:
    q = tmp_path / "q.g2o"
    q.write_text(
        "VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\nVERTEX_SE3:QUAT 1 1 0 0 0 0 0 2\n"
        "EDGE_SE3:QUAT 0 1 1 0 0 0 0 0 1 "
        + _UNIT_INFO_SE3
        + "\n"
    )
    fq = load_g2o(q)
    assert fq.quaternion_norm_error == pytest.approx(1.0)
    assert np.allclose(fq.graph.T_w_x[1][:3, :3], np.eye(3))


@pytest.mark.parametrize("dim", [2, 3])
def test_vertexless_file_poses_follow_the_edge_walk(tmp_path: Path, dim: int) -> None:
    """Without vertex records the poses are those of walking the edges in file order (each
    unplaced end composed from the other), here against a plain sequential walk."""
    rng = np.random.default_rng(34 + dim)
    g = laps_2d(rng)[0] if dim == 2 else sphere_3d(rng)[0]
    path = tmp_path / "e.g2o"
    write_g2o(path, g)
    edges = [line for line in path.read_text().splitlines() if line.startswith("EDGE")]
    order = rng.permutation(len(edges))
    path.write_text("\n".join(edges[k] for k in order) + "\n")
    back = read_g2o(path)
    T = {}
    for k in order.tolist():
        a, b = int(g.edge_a[k]), int(g.edge_b[k])
        if a not in T and b not in T:
            T[a] = np.eye(4)
        if a in T and b not in T:
            T[b] = T[a] @ g.T_a_b[k]
        elif b in T and a not in T:
            T[a] = T[b] @ np.linalg.inv(g.T_a_b[k])
    expected = np.stack([T[int(i)] for i in back.indices])
    assert np.allclose(back.T_w_x, expected, atol=1e-9)


def test_not_positive_definite_names_the_bad_matrices() -> None:
    from backend.graph.posegraph import not_positive_definite

    good = np.tile(np.diag([1.0, 2.0, 3.0]), (5, 1, 1))
    rows, eig = not_positive_definite(good)
    assert len(rows) == 0 and len(eig) == 0
    bad = good.copy()
    bad[1] = np.diag([1.0, 1e-14, 1.0])  # below PD_RTOL of its scale
    bad[3] = np.diag([1.0, -1.0, 1.0])
    rows, eig = not_positive_definite(bad)
    assert rows.tolist() == [1, 3]
    assert eig[0] == pytest.approx(1e-14) and eig[1] == pytest.approx(-1.0)
