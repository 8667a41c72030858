"""g2o-style text files of Sim(3) pose graphs (monocular runs' ``graph.g2o``).

Records (one per line, whitespace-separated, ``#`` starts a comment line):

    VERTEX_SIM3:QUAT id x y z qx qy qz qw s
    EDGE_SIM3:QUAT i j x y z qx qy qz qw s I11 I12 ... I77   28 upper-triangular entries,
                                                             order (rx, ry, rz, tx, ty, tz, log s)
    PRIOR_SIM3:QUAT i x y z qx qy qz qw s I11 ... I77        a prior on vertex i (S_w_i)

A record holds the similarity ``[[s R, t], [0, 1]]`` (`fabslam.core.sim3`): translation,
unit quaternion of R, scale. g2o itself has no quaternion Sim(3) record: its
``types_seven_dof_expmap`` (ORB-SLAM's) registers ``VERTEX_SIM3:EXPMAP`` / ``EDGE_SIM3:EXPMAP``,
which store a 7-vector logarithm of the inverse; the quaternion form here follows
``EDGE_SE3:QUAT`` so that a file is readable by eye (%.17g; values round-trip to ~1e-15, the
rounding of the quaternion conversion). The information order is that of the tangent used
everywhere in fabslam and gtsam's ``Similarity3``, rotation first (g2o's ``Sim3::log`` uses
the same order). Vertex ids are ``session * SESSION_ID_STRIDE + index``; edges between
consecutive indices of one session are odometry, the others loops; edge ids are the records'
positions (priors included).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from backend.graph.g2o import _rows_text, _xyzq
from backend.graph.posegraph import SESSION_ID_STRIDE, check_information
from backend.graph.sim3graph import SimPoseGraph
from fabslam.core.atomic import write_text_atomic
from fabslam.core.errors import GraphError, at
from fabslam.core.geometry import R_from_quat_wxyz
from fabslam.core.sim3 import SIM3_DIM, make_sim, sim_parts

_IU, _JU = np.triu_indices(SIM3_DIM)
# Fields after the tag: id + 8 (vertex); i j + 8 + 28 (edge); i + 8 + 28 (prior).
_FIELDS = {"VERTEX_SIM3:QUAT": 9, "EDGE_SIM3:QUAT": 38, "PRIOR_SIM3:QUAT": 37}
# A quaternion in a file may be off unit norm by rounding; beyond this it is no rotation.
_QUAT_NORM_TOL = 1e-3


def _xyzqs(S: np.ndarray) -> np.ndarray:
    R, t, s = sim_parts(S)
    T = np.zeros(S.shape)
    T[:, :3, :3], T[:, :3, 3], T[:, 3, 3] = R, t, 1.0
    return np.column_stack([_xyzq(T), s])


def format_sim3_g2o(graph: SimPoseGraph) -> str:
    """The text of a Sim(3) graph: vertices, then edges and priors in edge order."""
    ids = graph.sessions * SESSION_ID_STRIDE + graph.indices
    text = _rows_text("VERTEX_SIM3:QUAT", np.column_stack([ids, _xyzqs(graph.S_w_x)]), 1)
    prior = graph.kind_mask("prior")
    upper = graph.information[:, _IU, _JU]
    meas = _xyzqs(graph.S_a_b) if graph.n_edges else np.zeros((0, 8))
    lines = []
    for k in range(graph.n_edges):
        if prior[k]:
            row = np.r_[ids[graph.edge_a[k]], meas[k], upper[k]]
            lines.append(_rows_text("PRIOR_SIM3:QUAT", row[None], 1))
        else:
            row = np.r_[ids[graph.edge_a[k]], ids[graph.edge_b[k]], meas[k], upper[k]]
            lines.append(_rows_text("EDGE_SIM3:QUAT", row[None], 2))
    return text + "".join(lines)


def write_sim3_g2o(path: str | os.PathLike[str], graph: SimPoseGraph) -> None:
    """Write a Sim(3) graph (vertices at `graph.S_w_x`) atomically."""
    write_text_atomic(path, format_sim3_g2o(graph))


def read_sim3_g2o(path: str | os.PathLike[str]) -> SimPoseGraph:
    """Read a file written by `write_sim3_g2o`.

    Raises:
        GraphError: naming the file and line: an unknown tag, a wrong field count, a
            non-number, a quaternion far from unit norm, a scale <= 0, an information that is
            not positive definite, a duplicate vertex or an edge to an undeclared vertex.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise GraphError(f"{at(path)}cannot read: {exc}") from None
    v_ids: list[int] = []
    v_S: list[np.ndarray] = []
    e_kind: list[str] = []
    e_ids: list[tuple[int, int]] = []
    e_S: list[np.ndarray] = []
    e_info: list[np.ndarray] = []
    e_line: list[int] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        fields = line.split()
        if not fields or fields[0].startswith("#"):
            continue
        tag = fields[0]
        if tag not in _FIELDS:
            raise GraphError(f"{at(path, lineno)}unknown record {tag!r} (expected "
                             f"{', '.join(_FIELDS)})")
        if len(fields) - 1 != _FIELDS[tag]:
            raise GraphError(f"{at(path, lineno)}{tag} needs {_FIELDS[tag]} fields, found "
                             f"{len(fields) - 1}")
        try:
            nums = np.array([float(x) for x in fields[1:]])
        except ValueError:
            raise GraphError(f"{at(path, lineno)}{tag}: a field is not a number") from None
        if not np.isfinite(nums).all():
            raise GraphError(f"{at(path, lineno)}{tag}: a field is not finite")
        n_id = {"VERTEX_SIM3:QUAT": 1, "EDGE_SIM3:QUAT": 2, "PRIOR_SIM3:QUAT": 1}[tag]
        if np.any(nums[:n_id] != np.round(nums[:n_id])) or np.any(nums[:n_id] < 0):
            raise GraphError(f"{at(path, lineno)}{tag}: ids must be non-negative integers")
        S = _similarity(path, lineno, nums[n_id:n_id + 8])
        if tag == "VERTEX_SIM3:QUAT":
            v_ids.append(int(nums[0]))
            v_S.append(S)
            continue
        upper = nums[n_id + 8:]
        info = np.zeros((SIM3_DIM, SIM3_DIM))
        info[_IU, _JU] = upper
        info = info + np.triu(info, 1).T
        try:
            check_information(info[None], "information")
        except GraphError as exc:
            raise GraphError(f"{at(path, lineno)}{tag}: {exc}") from None
        a = int(nums[0])
        b = int(nums[1]) if tag == "EDGE_SIM3:QUAT" else a
        e_kind.append("prior" if tag == "PRIOR_SIM3:QUAT" else "")
        e_ids.append((a, b))
        e_S.append(S)
        e_info.append(info)
        e_line.append(lineno)
    if len(set(v_ids)) != len(v_ids):
        raise GraphError(f"{at(path)}duplicate VERTEX_SIM3:QUAT ids")
    row = {v: r for r, v in enumerate(v_ids)}
    ids = np.array(v_ids, dtype=np.int64)
    ses, idx = ids // SESSION_ID_STRIDE, ids % SESSION_ID_STRIDE
    ea, eb = [], []
    for (a, b), lineno in zip(e_ids, e_line, strict=True):
        if a not in row or b not in row:
            raise GraphError(f"{at(path, lineno)}edge {a}-{b} refers to an undeclared vertex")
        ea.append(row[a])
        eb.append(row[b])
    kinds = []
    for k, (a, b) in zip(e_kind, e_ids, strict=True):
        consecutive = a // SESSION_ID_STRIDE == b // SESSION_ID_STRIDE and abs(a - b) == 1
        kinds.append(k or ("odometry" if consecutive else "loop"))
    m = len(kinds)
    return SimPoseGraph(
        ses, idx, np.stack(v_S) if v_S else np.zeros((0, 4, 4)), np.array(kinds, dtype="<U8"),
        np.array(ea, dtype=np.int64), np.array(eb, dtype=np.int64),
        np.stack(e_S) if e_S else np.zeros((0, 4, 4)),
        np.stack(e_info) if e_info else np.zeros((0, SIM3_DIM, SIM3_DIM)), np.arange(m))


def _similarity(path: Path, lineno: int, xyzqs: np.ndarray) -> np.ndarray:
    q_xyzw, s = xyzqs[3:7], xyzqs[7]
    norm = float(np.linalg.norm(q_xyzw))
    if abs(norm - 1.0) > _QUAT_NORM_TOL:
        raise GraphError(f"{at(path, lineno)}quaternion norm {norm:.6g} is not 1")
    if not s > 0:
        raise GraphError(f"{at(path, lineno)}scale must be > 0, found {s:.6g}")
    R = R_from_quat_wxyz(np.r_[q_xyzw[3], q_xyzw[:3]])
    return make_sim(R, xyzqs[:3], s)
