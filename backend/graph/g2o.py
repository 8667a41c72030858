"""g2o pose-graph files: VERTEX_SE2 / EDGE_SE2, VERTEX_SE3:QUAT / EDGE_SE3:QUAT and FIX.

Records (one per line, fields separated by whitespace, ``#`` starts a comment line):

    VERTEX_SE2 id x y theta
    EDGE_SE2 i j x y theta I11 I12 I13 I22 I23 I33            information order (x, y, theta)
    VERTEX_SE3:QUAT id x y z qx qy qz qw
    EDGE_SE3:QUAT i j x y z qx qy qz qw I11 I12 ... I66       21 upper-triangular entries,
                                                              order (tx, ty, tz, rx, ry, rz)
    FIX id [id ...]                                           vertices held fixed (gauge)

SE(3) information is converted to GTSAM's rotation-first order once, in
`backend.graph.gtsam_convert.reorder_information`, and interpreted as gtsam's `readG2o` does: on the
Pose3 logarithm of the error. (g2o itself uses the quaternion's vector part, which halves the
rotation error; the costs reported by SE-Sync and gtsam for these benchmarks follow gtsam.)

A file with edges but no vertices (CSAIL, kitti_00 in the benchmark set) gets its vertices
from the edge ids, initialised by composing the edges in file order as gtsam does. When a file
has vertices, an edge to an undeclared vertex is an error.

Vertex ids map to keys ``(session, index)`` with ``session = id // SESSION_ID_STRIDE``, so a
single-session graph keeps its ids and a multi-session graph round-trips. Edge ids are the
edges' positions in the file (0-based); an edge between consecutive indices of one session
is odometry, every other edge a loop closure. g2o has no prior record here: prior edges are
not written (a warning is logged) and FIX lines carry the gauge.

This is the parser that checks a file and names its bad lines; every graph fabslam reads comes
from here. Once a file has been read here, `fabslam optimize` without a robust stage lets
gtsam.readG2o build the same factors and poses in C++ (`backend.graph.gtsam_convert.
read_factors`, used only when gtsam's reader saw the same numbers of edges and vertices);
otherwise the factors are built from the graph read here (`build_factor_graph`). Parsing is
vectorised (records grouped by one C-level scan per tag, one `numpy.loadtxt` per record type);
only when that fails is the file re-read line by line to name the offending line.

Cohesion (over 500 lines, one piece): one file format, its vectorised parser with the
line-numbered fallback, and its writer.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from backend.graph.gtsam_convert import G2O_SE3_TO_GTSAM, reorder_information
from backend.graph.posegraph import (
    MAX_SESSIONS,
    PD_RTOL,
    SESSION_ID_STRIDE,
    PoseGraph,
    not_positive_definite,
    planar_poses,
    planar_xyt,
)
from fabslam.core.atomic import write_text_atomic
from fabslam.core.errors import GraphError, at
from fabslam.core.geometry import R_from_quat_wxyz, inverse, make_pose, quat_wxyz_from_R
from fabslam.core.limits import MAX_COORDINATE_M, MAX_EXACT_ID

logger = logging.getLogger(__name__)

# Numbers of fields after the tag.
_FIELDS = {"VERTEX_SE2": 4, "EDGE_SE2": 11, "VERTEX_SE3:QUAT": 8, "EDGE_SE3:QUAT": 30}
_DIM = {"VERTEX_SE2": 2, "EDGE_SE2": 2, "VERTEX_SE3:QUAT": 3, "EDGE_SE3:QUAT": 3}


@dataclass(frozen=True)
class G2oFile:
    """A g2o file as read: the graph and the text of each edge record.

    Attributes:
        graph: the pose graph.
        edge_records: the edge lines as they stand in the file, indexed by edge id; writing
            them back verbatim is exact and costs nothing (see `write_g2o`).
        path: the file read, or None.
        quaternion_norm_error: largest deviation of a quaternion's norm from 1 in the file
            (0 for SE2 files); the reader normalises them.
    """

    graph: PoseGraph
    edge_records: tuple[str, ...]
    path: Path | None = None
    quaternion_norm_error: float = 0.0


def read_g2o(path: str | os.PathLike[str]) -> PoseGraph:
    """Read a g2o pose graph (see `load_g2o`)."""
    return load_g2o(path).graph


def load_g2o(path: str | os.PathLike[str]) -> G2oFile:
    """Read a g2o pose graph and keep its edge records.

    Args:
        path: the .g2o file.

    Returns:
        The graph (dim 2 for SE2 records, 3 for SE3:QUAT records; edges in file order, edge id
        = position among the edges) and the edge lines.

    Raises:
        GraphError: unreadable file, unknown record, wrong field count, non-numeric or
            non-finite value, non-integer or duplicate vertex id, edge to an unknown vertex or
            to itself, singular or indefinite information matrix, mixed 2-D/3-D records, no
            edges; the message names the file and line.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise GraphError(f"{at(path)}cannot read: {exc}") from exc
    lines = text.splitlines()
    fast = _group_fast(text, lines)
    if fast is not None:
        try:
            return _parse(path, fast)
        except GraphError:
            pass  # re-parse below with line numbers for the message
    return _parse(path, _group_slow(path, lines))


_Groups = dict[str, tuple[list[int], list[str], list[str]]]


def _group_fast(text: str, lines: list[str]) -> _Groups | None:
    """Records by tag, or None when the file has anything but canonical records (tabs after
    the tag, leading blanks, unknown tags): then `_group_slow` decides. One C-level
    `startswith` scan per tag present in the file (a Python loop with a dict per line costs
    three times as much on the benchmark files). Line numbers are placeholders (record
    order); they are only needed for error messages, which come from `_group_slow`."""
    out: _Groups = {}
    n_records = 0
    for tag in (*_FIELDS, "FIX"):
        prefix = tag + " "
        if prefix not in text:
            continue
        n = len(prefix)
        full = [line for line in lines if line.startswith(prefix)]
        if full:
            out[tag] = (list(range(len(full))), [line[n:] for line in full], full)
            n_records += len(full)
    if n_records != len(lines):
        known = tuple(t + " " for t in out)
        for line in lines:
            if line.startswith(known) or not line or line.isspace() or line.startswith("#"):
                continue
            return None
    return out


def _group_slow(path: Path, lines: list[str]) -> _Groups:
    groups: _Groups = {}
    for lineno, line in enumerate(lines, start=1):
        parts = line.split(None, 1)
        if not parts or parts[0].startswith("#"):
            continue
        tag = parts[0]
        if tag not in _FIELDS and tag != "FIX":
            raise GraphError(
                f"{at(path, lineno)}unsupported record {tag!r} (expected one of "
                f"{', '.join(_FIELDS)} or FIX)"
            )
        linenos, rests, full = groups.setdefault(tag, ([], [], []))
        linenos.append(lineno)
        rests.append(parts[1] if len(parts) > 1 else "")
        full.append(line)
    return groups


def _parse(path: Path, groups: _Groups) -> G2oFile:
    dims = {_DIM[t] for t in groups if t in _DIM}
    if len(dims) > 1:
        raise GraphError(f"{at(path)}mixes SE2 and SE3 records")
    edge_tag = "EDGE_SE2" if dims == {2} else "EDGE_SE3:QUAT"
    vert_tag = "VERTEX_SE2" if dims == {2} else "VERTEX_SE3:QUAT"
    if edge_tag not in groups:
        raise GraphError(f"{at(path)}no {edge_tag} records: not a pose graph")
    dim = 2 if dims == {2} else 3
    e_lines, e_rests, e_full = groups[edge_tag]
    e = _table(path, edge_tag, e_lines, e_rests)
    ids_a = _ids(path, e[:, 0], e_lines)
    ids_b = _ids(path, e[:, 1], e_lines)
    self_loop = np.flatnonzero(ids_a == ids_b)
    if len(self_loop):
        raise GraphError(f"{at(path, e_lines[self_loop[0]])}edge from a vertex to itself")
    q_err = 0.0
    if dim == 2:
        T_a_b = planar_poses(e[:, 2:5])
        info = _symmetric(e[:, 5:11], 3)
    else:
        T_a_b, q_err = _se3(path, e[:, 2:9], e_lines)
        info = _symmetric(e[:, 9:30], 6, G2O_SE3_TO_GTSAM)
    _check_pd(path, info, e_lines)
    _check_translations(path, T_a_b, e_lines, "edge")

    if vert_tag in groups:
        v_lines, v_rests, _ = groups[vert_tag]
        v = _table(path, vert_tag, v_lines, v_rests)
        vid = _ids(path, v[:, 0], v_lines)
        order = np.argsort(vid, kind="stable")
        dup = np.flatnonzero(np.diff(vid[order]) == 0)
        if len(dup):
            k = order[dup[0] + 1]
            raise GraphError(f"{at(path, v_lines[k])}duplicate vertex id {vid[k]}")
        if dim == 2:
            T_w_x = planar_poses(v[:, 1:4])
        else:
            T_w_x, q_err_v = _se3(path, v[:, 1:8], v_lines)
            q_err = max(q_err, q_err_v)
        _check_translations(path, T_w_x, v_lines, "vertex")
        row_a = _rows_of(path, vid, order, ids_a, e_lines)
        row_b = _rows_of(path, vid, order, ids_b, e_lines)
    else:
        vid, inverse_ab = np.unique(np.concatenate([ids_a, ids_b]), return_inverse=True)
        row_a, row_b = inverse_ab[: len(ids_a)], inverse_ab[len(ids_a) :]
        T_w_x = _compose_edges(len(vid), row_a, row_b, T_a_b, dim == 2)
        order = np.arange(len(vid))

    fixed = np.zeros(0, dtype=np.int64)
    if "FIX" in groups:
        f_lines, f_rests, _ = groups["FIX"]
        fixed_rows = []
        for lineno, rest in zip(f_lines, f_rests, strict=True):
            toks = rest.split()
            if not toks:
                raise GraphError(f"{at(path, lineno)}FIX needs at least one vertex id")
            try:
                ids = np.array([int(t) for t in toks])
            except ValueError as exc:
                raise GraphError(f"{at(path, lineno)}FIX: non-integer vertex id ({exc})") from exc
            fixed_rows.append(_rows_of(path, vid, order, ids, [lineno] * len(ids)))
        fixed = np.concatenate(fixed_rows)

    sessions, indices = np.divmod(vid, SESSION_ID_STRIDE)
    if len(vid) and sessions.max() >= MAX_SESSIONS:
        raise GraphError(
            f"{at(path)}vertex id {vid.max()} is in session {sessions.max()} (id // "
            f"{SESSION_ID_STRIDE}); at most {MAX_SESSIONS} sessions"
        )
    consecutive = (sessions[row_a] == sessions[row_b]) & (
        np.abs(indices[row_a] - indices[row_b]) == 1
    )
    # Everything PoseGraph checks has been checked above with the file's line numbers
    # (rotations are built from normalised quaternions or angles, information matrices are
    # symmetric by construction): build it without repeating the checks.
    graph = PoseGraph._trusted(
        dim=dim,
        sessions=sessions.astype(np.int64),
        indices=indices.astype(np.int64),
        T_w_x=T_w_x,
        edge_kind=np.where(consecutive, "odometry", "loop").astype("<U8"),
        edge_a=np.asarray(row_a, dtype=np.int64),
        edge_b=np.asarray(row_b, dtype=np.int64),
        T_a_b=T_a_b,
        information=info,
        edge_id=np.arange(len(e), dtype=np.int64),
        fixed=np.unique(fixed).astype(np.int64),
        t=None,
        gps=None,
    )
    return G2oFile(graph, tuple(e_full), path, q_err)


def _table(path: Path, tag: str, linenos: list[int], rests: list[str]) -> np.ndarray:
    """Parse the fields of all records of one tag into an (n, fields) float array."""
    n_fields = _FIELDS[tag]
    try:
        table = np.loadtxt(rests, dtype=np.float64, ndmin=2, comments=None)
    except ValueError:
        table = None
    if table is None or table.shape != (len(rests), n_fields) or not np.isfinite(table).all():
        _diagnose(path, tag, linenos, rests)
        raise GraphError(f"{at(path)}cannot parse the {tag} records")  # _diagnose found nothing
    return table


def _diagnose(path: Path, tag: str, linenos: list[int], rests: list[str]) -> None:
    """Line-by-line check of one tag's records; raises GraphError at the first bad line."""
    n_fields = _FIELDS[tag]
    for lineno, rest in zip(linenos, rests, strict=True):
        toks = rest.split()
        if len(toks) != n_fields:
            what = (
                "missing information matrix"
                if tag.startswith("EDGE") and len(toks) < n_fields
                else ""
            )
            raise GraphError(
                f"{at(path, lineno)}{tag} expects {n_fields} fields after the tag, found "
                f"{len(toks)}" + (f" ({what})" if what else "")
            )
        for k, tok in enumerate(toks, start=1):
            try:
                val = float(tok)
            except ValueError:
                raise GraphError(
                    f"{at(path, lineno)}{tag} field {k}: non-numeric value {tok!r}"
                ) from None
            if not np.isfinite(val):
                raise GraphError(f"{at(path, lineno)}{tag} field {k}: non-finite value {tok!r}")


def _ids(path: Path, col: np.ndarray, linenos: list[int]) -> np.ndarray:
    bad = np.flatnonzero((col != np.round(col)) | (col < 0))
    if len(bad):
        raise GraphError(
            f"{at(path, linenos[bad[0]])}vertex id {float(col[bad[0]]):g} is not a "
            "non-negative integer"
        )
    big = np.flatnonzero(col > MAX_EXACT_ID)
    if len(big):
        # Parsed as float64: beyond 2**53 ids are not exact, and beyond int64 they used to be
        # written back as -9223372036854775808.
        raise GraphError(
            f"{at(path, linenos[big[0]])}vertex id {float(col[big[0]]):.6g} is beyond 2^53 "
            f"({MAX_EXACT_ID}): ids must be exact integers"
        )
    return col.astype(np.int64)


def _rows_of(
    path: Path, vid: np.ndarray, order: np.ndarray, ids: np.ndarray, linenos: list[int]
) -> np.ndarray:
    """Vertex rows of ids (vid sorted by `order`); error at the first unknown id."""
    sorted_ids = vid[order]
    pos = np.clip(np.searchsorted(sorted_ids, ids), 0, max(len(vid) - 1, 0))
    unknown = np.flatnonzero(sorted_ids[pos] != ids) if len(vid) else np.arange(len(ids))
    if len(unknown):
        k = unknown[0]
        raise GraphError(f"{at(path, linenos[k])}refers to unknown vertex {ids[k]}")
    return order[pos]


def _check_translations(path: Path, T: np.ndarray, linenos: list[int], what: str) -> None:
    bad = np.flatnonzero(~(np.abs(T[:, :3, 3]).max(axis=1, initial=0.0) <= MAX_COORDINATE_M))
    if len(bad):
        raise GraphError(f"{at(path, linenos[bad[0]])}{what} translation "
                         f"{np.abs(T[bad[0], :3, 3]).max():.3g} is beyond {MAX_COORDINATE_M:g}")


def _symmetric(upper: np.ndarray, d: int, perm: np.ndarray | None = None) -> np.ndarray:
    """Row-major upper triangles (n, d(d+1)/2) -> symmetric (n, d, d) matrices, with rows and
    columns permuted by `perm` (out[k, l] = full[perm[k], perm[l]]) if given: one gather."""
    iu, ju = np.triu_indices(d)
    pos = np.empty((d, d), dtype=np.int64)
    pos[iu, ju] = np.arange(len(iu))
    pos[ju, iu] = pos[iu, ju]
    if perm is not None:
        pos = pos[perm][:, perm]
    return np.ascontiguousarray(upper[:, pos.ravel()]).reshape(-1, d, d)


# Information entries beyond this are numerically meaningless: 1e12 is a standard deviation of
# 1e-6 (m or rad). The benchmark graphs in $FABSLAM_DATA/posegraphs reach at most 4e8 (CSAIL;
# their condition numbers at most 2.7e9, parking-garage, below the 1e12 PD_RTOL allows). An
# information of 1e308 used to give 0 iterations and "converged": true.
MAX_INFORMATION = 1e12


def _check_pd(path: Path, info: np.ndarray, linenos: list[int]) -> None:
    big = np.flatnonzero(~(np.abs(info).reshape(len(info), -1).max(axis=1, initial=0.0)
                           <= MAX_INFORMATION))
    if len(big):
        raise GraphError(
            f"{at(path, linenos[big[0]])}information matrix entry "
            f"{np.abs(info[big[0]]).max():.3g} is beyond {MAX_INFORMATION:g} (a standard "
            "deviation below 1e-6): not a measurement uncertainty"
        )
    # Conditioning: the smallest eigenvalue must exceed PD_RTOL (1e-12) times the largest
    # entry, so the condition number stays below about 1e12.
    bad, eig_min = not_positive_definite(info)
    if len(bad):
        scale = float(np.abs(info[bad[0]]).max())
        raise GraphError(
            f"{at(path, linenos[bad[0]])}information matrix is singular or not positive definite "
            f"(smallest eigenvalue {eig_min[0]:.3g}, {eig_min[0] / scale:.3g} of the largest "
            f"entry; at least {PD_RTOL:g} is needed)"
        )


# Largest |component| of a g2o quaternion accepted (then normalised, its norm error reported).
MAX_QUATERNION_COMPONENT = 1e6


def _se3(path: Path, xyzq: np.ndarray, linenos: list[int]) -> tuple[np.ndarray, float]:
    """(n, 7) x y z qx qy qz qw -> (n, 4, 4) poses (quaternions normalised) and the largest
    deviation of a quaternion norm from 1."""
    q = xyzq[:, [6, 3, 4, 5]]
    # g2o quaternions are unit quaternions written to a few decimals: a component beyond
    # MAX_QUATERNION_COMPONENT is a corrupt field, not rounding (1e300 used to overflow the
    # norm and reach scipy). Below it the norm cannot overflow.
    q_max = np.abs(q).max(axis=1, initial=0.0)
    huge = np.flatnonzero(q_max > MAX_QUATERNION_COMPONENT)
    if len(huge):
        raise GraphError(f"{at(path, linenos[huge[0]])}quaternion component "
                         f"{q_max[huge[0]]:.3g} is beyond {MAX_QUATERNION_COMPONENT:g}: not a "
                         "unit quaternion")
    norm = np.linalg.norm(q, axis=1)
    bad = np.flatnonzero(~(norm > 1e-9))
    if len(bad):
        raise GraphError(f"{at(path, linenos[bad[0]])}quaternion of zero length")
    err = float(np.abs(norm - 1.0).max(initial=0.0))
    return make_pose(R_from_quat_wxyz(q / norm[:, None]), xyzq[:, :3]), err


def _compose_edges(
    n: int, row_a: np.ndarray, row_b: np.ndarray, T_a_b: np.ndarray, planar: bool
) -> np.ndarray:
    """Initial poses for a file without vertices, as a walk over the edges in file order would
    place them: the first vertex of a new component at the origin, each unplaced end by
    composition with the other end.

    In that walk every vertex is placed by the first edge it appears in, from the other end of
    that edge (or at the origin when both ends appear first there, for the frame end). So each
    vertex has a parent and a relative pose, and the poses follow by pointer jumping over the
    parent forest: log2(depth) batched compositions instead of a Python loop per edge.
    """
    m = len(row_a)
    first = np.full(n, m, dtype=np.int64)
    np.minimum.at(first, row_a, np.arange(m))
    np.minimum.at(first, row_b, np.arange(m))
    parent = np.arange(n)
    rel = np.tile(np.eye(4), (n, 1, 1))
    # b first appears at edge e: placed from a (a placed before, or the root of a new tree).
    e_b = first[row_b] == np.arange(m)
    parent[row_b[e_b]] = row_a[e_b]
    rel[row_b[e_b]] = T_a_b[e_b]
    # a first appears at e while b was placed earlier: placed from b by the inverse edge.
    e_a = (first[row_a] == np.arange(m)) & (first[row_b] < np.arange(m))
    parent[row_a[e_a]] = row_b[e_a]
    rel[row_a[e_a]] = inverse(T_a_b[e_a])
    if planar:
        # Rotations about z commute: headings add, translations rotate by the parent heading.
        xyt = planar_xyt(rel)
        while np.any(parent[parent] != parent):
            c, s = np.cos(xyt[parent, 2]), np.sin(xyt[parent, 2])
            xyt = np.column_stack(
                [
                    xyt[parent, 0] + c * xyt[:, 0] - s * xyt[:, 1],
                    xyt[parent, 1] + s * xyt[:, 0] + c * xyt[:, 1],
                    xyt[parent, 2] + xyt[:, 2],
                ]
            )
            parent = parent[parent]
        return planar_poses(xyt)
    T_w_x = rel
    while np.any(parent[parent] != parent):
        T_w_x = T_w_x[parent] @ T_w_x
        parent = parent[parent]
    return T_w_x


def _fix_text(graph: PoseGraph) -> str:
    if not len(graph.fixed):
        return ""
    ids = graph.sessions[graph.fixed] * SESSION_ID_STRIDE + graph.indices[graph.fixed]
    return "FIX " + " ".join(str(int(i)) for i in ids) + "\n"


def format_g2o(graph: PoseGraph, edges: bool = True) -> str:
    """The g2o text of a graph: vertices, then (if `edges`) the non-prior edges and FIX."""
    ids = graph.sessions * SESSION_ID_STRIDE + graph.indices
    keep = ~graph.kind_mask("prior")
    if not keep.all():
        logger.info("g2o has no prior record: %d prior edges not written", int((~keep).sum()))
    ea, eb = ids[graph.edge_a[keep]], ids[graph.edge_b[keep]]
    if graph.dim == 2:
        iu, ju = np.triu_indices(3)
        v_tab = np.column_stack([ids, planar_xyt(graph.T_w_x)])
        e_tab = np.column_stack(
            [ea, eb, planar_xyt(graph.T_a_b[keep]), graph.information[keep][:, iu, ju]]
        )
        v_tag, e_tag = "VERTEX_SE2", "EDGE_SE2"
    else:
        iu, ju = np.triu_indices(6)
        info = reorder_information(graph.information[keep])
        v_tab = np.column_stack([ids, _xyzq(graph.T_w_x)])
        e_tab = np.column_stack([ea, eb, _xyzq(graph.T_a_b[keep]), info[:, iu, ju]])
        v_tag, e_tag = "VERTEX_SE3:QUAT", "EDGE_SE3:QUAT"
    if not edges:
        return _rows_text(v_tag, v_tab, 1)
    return _rows_text(v_tag, v_tab, 1) + _rows_text(e_tag, e_tab, 2) + _fix_text(graph)


def write_g2o(
    path: str | os.PathLike[str], graph: PoseGraph, edge_records: tuple[str, ...] | None = None
) -> None:
    """Write a graph as a g2o file, atomically (the vertices hold `graph.T_w_x`).

    Args:
        path: output file.
        graph: the graph.
        edge_records: the `G2oFile.edge_records` the graph's edges came from: the records of
            its edge ids are copied verbatim instead of formatted (exact, and formatting
            thousands of 30-number records costs more than an LM iteration).
    """
    if edge_records is None:
        text = format_g2o(graph)
    else:
        if graph.n_edges and graph.edge_id.max() >= len(edge_records):
            raise GraphError("write_g2o: edge ids beyond the given edge records")
        ids = graph.edge_id
        # Every edge of the file in its order (nothing rejected): the records as they are,
        # without picking them one by one (manhattan: 5,598 lookups in Python).
        whole = len(ids) == len(edge_records) and bool(np.array_equal(ids, np.arange(len(ids))))
        records = edge_records if whole else [edge_records[i] for i in ids.tolist()]
        text = format_g2o(graph, edges=False) + "\n".join([*records, ""]) + _fix_text(graph)
    write_text_atomic(path, text)


def _xyzq(T: np.ndarray) -> np.ndarray:
    q = quat_wxyz_from_R(T[:, :3, :3])
    return np.column_stack([T[:, :3, 3], q[:, 1:], q[:, :1]])


def _rows_text(tag: str, table: np.ndarray, n_int: int) -> str:
    """Format rows with one `%` over the whole table (a Python loop per row costs ~10x more);
    %.17g round-trips float64 exactly."""
    if not len(table):
        return ""
    n_float = table.shape[1] - n_int
    line = tag + " %d" * n_int + " %.17g" * n_float + "\n"
    return (line * len(table)) % tuple(table.ravel().tolist())
