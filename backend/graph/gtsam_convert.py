"""The one place where numpy poses and information matrices meet gtsam types.

* 4x4 ``T_a_b`` <-> ``gtsam.Pose3`` / ``gtsam.Pose2`` (planar 4x4 poses for 2-D graphs).
* Information-matrix orders: g2o stores SE(3) information translation first
  ``(tx, ty, tz, rx, ry, rz)``; GTSAM's Pose3 tangent is rotation first. `G2O_SE3_TO_GTSAM`
  is the permutation between them (it is its own inverse). SE(2) needs none: g2o and Pose2
  both order ``(x, y, theta)``.
* `PoseGraph` -> ``gtsam.NonlinearFactorGraph`` + ``gtsam.Values`` and estimates back; or,
  for a g2o file already read by `backend.graph.g2o`, gtsam.readG2o's own factors and values
  (`read_factors`, keys = the file's ids, `g2o_keys`).

Keys: vertex (session s, index i) is ``gtsam.symbol(chr(ord('a') + s), i)``.

Cohesion (over 500 lines, one piece): the one boundary between numpy poses and gtsam
types, kept in one module so that gtsam stays behind it.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gtsam
import numpy as np

from backend.graph.posegraph import (
    SESSION_ID_STRIDE,
    Edge,
    PoseGraph,
    planar_poses,
    planar_xyt,
    session_char,
)
from fabslam.core.errors import GraphError
from fabslam.core.geometry import make_pose

logger = logging.getLogger(__name__)

# g2o (t, r) <-> GTSAM (r, t) for 6x6 SE(3) information: index k of the result is index
# G2O_SE3_TO_GTSAM[k] of the source. A swap of the two halves, so applying it twice is identity.
G2O_SE3_TO_GTSAM = np.array([3, 4, 5, 0, 1, 2])
# Standard deviation of the gauge prior put on a fixed vertex (m and rad): tight enough that the
# vertex does not move measurably, loose enough for a well-conditioned Cholesky factor.
GAUGE_SIGMA = 1e-6
# gtsam.Symbol packs the character into the top 8 bits of a 64-bit key.
_CHR_SHIFT = 56


def reorder_information(info: np.ndarray) -> np.ndarray:
    """Swap the translation and rotation blocks of (..., 6, 6) information matrices.

    Converts g2o order (translation first) to GTSAM order (rotation first) and back.
    """
    info = np.asarray(info, dtype=np.float64)
    p = G2O_SE3_TO_GTSAM
    return info[..., p, :][..., :, p]


def vertex_keys(sessions: np.ndarray, indices: np.ndarray) -> np.ndarray:
    """gtsam symbol keys (uint64) of vertices, vectorised (equal to `gtsam.symbol`)."""
    sessions = np.asarray(sessions, dtype=np.int64)
    if len(sessions) and not (sessions.min() >= 0 and sessions.max() < 26):
        session_char(int(sessions.max()))  # raises with the message for an invalid session
    chars = (sessions + ord("a")).astype(np.uint64)
    return (chars << np.uint64(_CHR_SHIFT)) | np.asarray(indices, dtype=np.uint64)


def pose3(T: np.ndarray) -> gtsam.Pose3:
    """A 4x4 pose as a gtsam.Pose3."""
    return gtsam.Pose3(np.asarray(T, dtype=np.float64))


def pose2(T: np.ndarray) -> gtsam.Pose2:
    """A planar 4x4 pose as a gtsam.Pose2."""
    x, y, th = planar_xyt(T)
    return gtsam.Pose2(float(x), float(y), float(th))


def matrix(p: gtsam.Pose2 | gtsam.Pose3) -> np.ndarray:
    """A gtsam Pose2/Pose3 as a 4x4 float64 pose."""
    if isinstance(p, gtsam.Pose2):
        return planar_poses(np.array([p.x(), p.y(), p.theta()]))
    return np.asarray(p.matrix(), dtype=np.float64)


class _NoiseCache:
    """Gaussian noise models shared between edges with identical information (benchmark files
    repeat one matrix thousands of times), optionally wrapped in a robust kernel.

    `__call__` takes an information matrix in any memory order; `column_major` takes the
    transpose of one (a row of `_transposed`): pybind hands a column-major array to Eigen
    without the reordering copy, which halves the cost of a model (CSAIL: 1,171 distinct
    matrices, 6.2 -> 3.8 ms). `precisions` makes the diagonal model of a precision vector,
    exactly what gtsam's "smart" `Information` makes of a diagonal matrix."""

    def __init__(self, kernel: gtsam.noiseModel.mEstimator.Base | None) -> None:
        self._kernel = kernel
        self._models: dict[bytes, gtsam.noiseModel.Base] = {}

    def _store(self, key: bytes, model: gtsam.noiseModel.Base) -> gtsam.noiseModel.Base:
        if self._kernel is not None:
            model = gtsam.noiseModel.Robust.Create(self._kernel, model)
        self._models[key] = model
        return model

    def __call__(self, info: np.ndarray) -> gtsam.noiseModel.Base:
        return self.column_major(np.asarray(info, dtype=np.float64).T)

    def column_major(self, info_t: np.ndarray) -> gtsam.noiseModel.Base:
        """The model of the information matrix `info_t.T` ((d, d), column-major view)."""
        key = info_t.tobytes()
        model = self._models.get(key)
        if model is None:
            model = self._store(key, gtsam.noiseModel.Gaussian.Information(info_t.T))
        return model

    def precisions(self, p: np.ndarray) -> gtsam.noiseModel.Base:
        """The diagonal model of precisions `p` (d,) (1 / sigma^2)."""
        key = p.tobytes()
        model = self._models.get(key)
        if model is None:
            model = self._store(key, gtsam.noiseModel.Diagonal.Precisions(p, True))
        return model


def _transposed(info: np.ndarray) -> np.ndarray:
    """(M, d, d) C-ordered copy of the transposed matrices: row k's `.T` is information
    matrix k as a column-major view (`_NoiseCache.column_major`)."""
    return np.ascontiguousarray(np.swapaxes(np.asarray(info, dtype=np.float64), 1, 2))


@dataclass(frozen=True)
class FactorIndex:
    """Where the factors of a built gtsam graph came from.

    Attributes:
        edge_rows: (F,) PoseGraph edge row of each factor, -1 for factors that are not edges
            (gauge priors, GPS factors).
        gauge: factor indices of the gauge priors.
        gps: factor indices of the GPS factors.
        keys: (N,) uint64 gtsam key of each vertex row (`vertex_keys`).
        plain: every factor is a Gaussian BetweenFactor/PriorFactor (no robust kernel, no GPS):
            the graph can go to the chordal initialisers as it is.
        roots: `component_roots` of all the graph's edges when the graph was built from all
            of them and they were needed (the gauge of a graph without fixed vertices), else
            None: kept so that the chi2 test and the chordal start need not find them again.
    """

    edge_rows: np.ndarray
    gauge: tuple[int, ...]
    gps: tuple[int, ...]
    keys: np.ndarray
    plain: bool
    roots: np.ndarray | None = None


def kernel(name: str, k: float | None = None) -> gtsam.noiseModel.mEstimator.Base | None:
    """A gtsam robust kernel by name: "none", "huber" (k=1.345) or "cauchy" (k=0.1)."""
    if name == "none":
        return None
    if name == "huber":
        return gtsam.noiseModel.mEstimator.Huber.Create(1.345 if k is None else k)
    if name == "cauchy":
        return gtsam.noiseModel.mEstimator.Cauchy.Create(0.1 if k is None else k)
    raise GraphError(f"unknown robust kernel {name!r} (expected none, huber or cauchy)")


def edge_factor(
    dim: int, edge: Edge, robust: gtsam.noiseModel.mEstimator.Base | None = None
) -> gtsam.NonlinearFactor:
    """The gtsam factor of one edge record (BetweenFactor, or PriorFactor when a == b)."""
    keys = vertex_keys(np.array([edge.a[0], edge.b[0]]), np.array([edge.a[1], edge.b[1]]))
    noise = _NoiseCache(robust)(edge.information)
    a, b = int(keys[0]), int(keys[1])
    if dim == 2:
        meas2 = pose2(edge.T_a_b)
        if a == b:
            return gtsam.PriorFactorPose2(a, meas2, noise)
        return gtsam.BetweenFactorPose2(a, b, meas2, noise)
    meas3 = pose3(edge.T_a_b)
    if a == b:
        return gtsam.PriorFactorPose3(a, meas3, noise)
    return gtsam.BetweenFactorPose3(a, b, meas3, noise)


def _measurements(T: np.ndarray, planar: bool) -> list:
    """(M, 4, 4) poses as gtsam Pose2/Pose3 objects. Pose3 from a Rot3 of nine floats and a
    translation costs a third of Pose3 from the 4x4 matrix (pybind's conversion of numpy
    matrices dominates)."""
    if planar:
        return [gtsam.Pose2(x, y, th) for x, y, th in planar_xyt(T).tolist()]
    R = T[:, :3, :3].reshape(-1, 9).tolist()
    t = np.ascontiguousarray(T[:, :3, 3])
    Rot3, Pose3 = gtsam.Rot3, gtsam.Pose3
    return [Pose3(Rot3(*r), p) for r, p in zip(R, t, strict=True)]


def _noise_models(
    info: np.ndarray,
    robust: gtsam.noiseModel.mEstimator.Base | None,
    robust_mask: np.ndarray | None,
    diagonal: bool = False,
) -> list:
    """One Gaussian noise model per distinct information matrix of `info` (M, d, d)
    (benchmark files repeat a few matrices thousands of times; a dict on the matrix bytes
    finds them faster than np.unique), wrapped in `robust` where `robust_mask` is set; (M,)
    list. `diagonal`: the diagonal models with the marginal standard deviations of `info`
    (the models gtsam's lago accepts), made from the precision vectors directly: the same
    models as gtsam's "smart" `Information` of the diagonal matrices."""
    if diagonal:
        sigma = np.sqrt(np.diagonal(np.linalg.inv(info), axis1=1, axis2=2))
        rows = np.ascontiguousarray(1.0 / sigma**2)
    else:
        rows = _transposed(info)

    def maker(cache: _NoiseCache) -> Callable[[np.ndarray], gtsam.noiseModel.Base]:
        return cache.precisions if diagonal else cache.column_major

    make = maker(_NoiseCache(None))
    models = [make(r) for r in rows]
    if robust is None or robust_mask is None or not robust_mask.any():
        return models
    make_robust = maker(_NoiseCache(robust))
    flags = robust_mask.tolist()
    return [make_robust(r) if f else n for r, n, f in zip(rows, models, flags, strict=True)]


def build_factor_graph(
    graph: PoseGraph,
    edge_mask: np.ndarray | None = None,
    robust: gtsam.noiseModel.mEstimator.Base | None = None,
    robust_mask: np.ndarray | None = None,
    add_gauge: bool = True,
    with_gps: bool = True,
    diagonal: bool = False,
    keys: np.ndarray | None = None,
    roots: np.ndarray | None = None,
) -> tuple[gtsam.NonlinearFactorGraph, FactorIndex]:
    """Build the gtsam factor graph of a PoseGraph.

    Args:
        graph: the pose graph.
        edge_mask: (M,) edges to include; all if None.
        robust: kernel wrapped around the noise model of edges in `robust_mask`.
        robust_mask: (M,) edges that get the kernel; loops only if None.
        add_gauge: add a tight prior on the fixed vertices, or on the first vertex when none
            is fixed and the graph has no prior edge (otherwise the problem has a gauge
            freedom). GPS factors do not anchor the map frame: T_enu_w is a variable, and
            moving it and all poses by one rigid transform leaves every factor unchanged.
        with_gps: add the graph's GPS factors (if it has fixes).
        diagonal: replace each information matrix by the diagonal one with the same marginal
            standard deviations (gtsam's 2-D chordal initialiser, lago, accepts no other).
        keys: (N,) gtsam key of each vertex row; `vertex_keys` if None.
        roots: `component_roots(graph)` when known (`FactorIndex.roots` of a graph built
            from the same edges); used only with `edge_mask` None.

    Returns:
        The factor graph and the origin of each factor.
    """
    key_array = (
        vertex_keys(graph.sessions, graph.indices)
        if keys is None
        else np.asarray(keys, dtype=np.uint64)
    )
    key_list: list[int] = key_array.tolist()
    rows = np.flatnonzero(np.ones(graph.n_edges, bool) if edge_mask is None else edge_mask)
    if robust_mask is None:
        robust_mask = graph.kind_mask("loop")
    fg = gtsam.NonlinearFactorGraph()
    planar = graph.dim == 2
    # Any: the factor classes are Pose2 or Pose3 together, by `planar`.
    between: Any = gtsam.BetweenFactorPose2 if planar else gtsam.BetweenFactorPose3
    prior: Any = gtsam.PriorFactorPose2 if planar else gtsam.PriorFactorPose3
    add = fg.add
    noises = _noise_models(
        graph.information[rows], robust, robust_mask[rows] if robust is not None else None,
        diagonal,
    )
    ka = key_array[graph.edge_a[rows]].tolist()
    kb = key_array[graph.edge_b[rows]].tolist()
    meas_all = _measurements(graph.T_a_b[rows], planar)
    for meas, a, b, noise in zip(meas_all, ka, kb, noises, strict=True):
        add(prior(a, meas, noise) if a == b else between(a, b, meas, noise))
    edge_rows: list[int] = rows.tolist()
    gauge: list[int] = []
    gps_present = with_gps and graph.gps is not None
    if edge_mask is not None:
        roots = None  # those of all the edges: not these
    if add_gauge:
        has_anchor = bool(np.any(graph.edge_kind[rows] == "prior"))
        if not len(graph.fixed) and not has_anchor and graph.n_vertices and roots is None:
            roots = component_roots(graph, rows)
        gauge = _add_gauge(fg, graph, key_list, has_anchor, roots)
        edge_rows.extend([-1] * len(gauge))
    gps: list[int] = []
    if gps_present:
        gps = add_gps_factors(fg, graph, key_list)
        edge_rows.extend([-1] * len(gps))
    robust_used = robust is not None and bool(np.any(robust_mask[rows]))
    return fg, FactorIndex(
        np.asarray(edge_rows, dtype=np.int64),
        tuple(gauge),
        tuple(gps),
        key_array,
        plain=not robust_used and not gps_present,
        roots=roots if edge_mask is None else None,
    )


def g2o_keys(graph: PoseGraph) -> np.ndarray:
    """(N,) uint64 keys equal to the vertices' g2o ids (session * SESSION_ID_STRIDE + index),
    the keys gtsam.readG2o gives them; they sort as `vertex_keys` do (session, then index), so
    gtsam orders the variables of both alike."""
    return (graph.sessions * SESSION_ID_STRIDE + graph.indices).astype(np.uint64)


@dataclass(frozen=True)
class FileFactors:
    """A g2o file's factor graph and poses as gtsam.readG2o built them in C++ (`read_factors`).

    Attributes:
        fg: one factor per edge in file order, then the gauge (as `build_factor_graph`).
        index: its `FactorIndex` (keys: `g2o_keys`).
        values: the file's poses (for a file without vertices, gtsam's composition of the
            edges in file order, which `backend.graph.g2o` reproduces).
    """

    fg: gtsam.NonlinearFactorGraph
    index: FactorIndex
    values: gtsam.Values


def read_factors(path: str | Path, graph: PoseGraph) -> FileFactors | None:
    """gtsam.readG2o of a g2o file that `backend.graph.g2o.load_g2o` has read (and checked)
    into `graph`: the factor graph of `build_factor_graph(graph, keys=g2o_keys(graph))` and
    the file's poses as Values, built in C++ instead of factor by factor from Python (CSAIL:
    3 ms against 9 ms; the same measurements, noise models and keys, so the same costs).

    Returns None when gtsam's reader saw another graph than ours (it stops at the first line
    it cannot parse, e.g. a comment: fewer factors or vertices), or the graph is not one
    readG2o can hold (prior edges, GPS fixes); the caller then builds the factors itself.
    """
    if graph.gps is not None or bool(np.any(graph.edge_kind == "prior")):
        return None
    try:
        fg, values = gtsam.readG2o(str(path), graph.dim == 3)
    except RuntimeError:  # our reader accepted the file: gtsam's refusal means "build it"
        return None
    keys = g2o_keys(graph)
    if fg.size() != graph.n_edges or values.size() != graph.n_vertices or not np.array_equal(
        np.sort(keys), np.asarray(values.keys(), dtype=np.uint64)
    ):
        return None
    roots = None
    if not len(graph.fixed) and graph.n_vertices:
        roots = component_roots(graph)
    gauge = _add_gauge(fg, graph, keys.tolist(), False, roots)
    edge_rows = np.concatenate([np.arange(graph.n_edges), np.full(len(gauge), -1)])
    index = FactorIndex(edge_rows.astype(np.int64), tuple(gauge), (), keys, plain=True,
                        roots=roots)
    return FileFactors(fg, index, values)


def _add_gauge(
    fg: gtsam.NonlinearFactorGraph,
    graph: PoseGraph,
    keys: list[int],
    has_anchor: bool,
    roots: np.ndarray | None,
) -> list[int]:
    """Tight priors on the fixed vertices (or, when nothing else anchors the graph, on the first
    vertex of every connected component of the edges, `roots` (`component_roots`): a
    disconnected graph is then determinate, each part in its own frame) at their poses in
    `graph`; returns their factor indices."""
    fixed = graph.fixed.tolist()
    if not fixed and not has_anchor and graph.n_vertices:
        assert roots is not None  # build_factor_graph found them
        fixed = roots.tolist()
    planar = graph.dim == 2
    prior: Any = gtsam.PriorFactorPose2 if planar else gtsam.PriorFactorPose3  # as `meas`
    gauge_noise = gtsam.noiseModel.Isotropic.Sigma(3 if planar else 6, GAUGE_SIGMA)
    gauge = []
    for v in fixed:
        meas = pose2(graph.T_w_x[v]) if planar else pose3(graph.T_w_x[v])
        gauge.append(fg.size())
        fg.add(prior(keys[v], meas, gauge_noise))
    return gauge


def component_roots(graph: PoseGraph, rows: np.ndarray | None = None) -> np.ndarray:
    """First vertex row of every connected component of the graph's edges `rows` (all if
    None), increasing; [0] for a connected graph."""
    n_comp, label = component_labels(graph, rows)
    if n_comp == 1:
        return np.zeros(1, dtype=np.int64)
    _, first = np.unique(label, return_index=True)
    return np.sort(first).astype(np.int64)


def component_labels(graph: PoseGraph, rows: np.ndarray | None = None) -> tuple[int, np.ndarray]:
    """Connected components of the graph's edges `rows` (all if None): their number and the
    (N,) component of every vertex row."""
    n = graph.n_vertices
    rows = np.arange(graph.n_edges) if rows is None else np.asarray(rows)
    # Most graphs are joined by an edge between every pair of neighbouring vertex rows (the
    # odometry chain of one session): one part then, found in numpy without the sparse
    # matrix and its graph search (1 ms of a 45 ms `fabslam optimize` of CSAIL).
    a, b = graph.edge_a[rows], graph.edge_b[rows]
    lo = np.minimum(a, b)
    linked = np.zeros(max(n - 1, 0), dtype=bool)
    linked[lo[np.abs(a - b) == 1]] = True
    if n and linked.all():
        return 1, np.zeros(n, dtype=np.int32)
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    adj = coo_matrix((np.ones(len(rows)), (a, b)), shape=(n, n))
    n_comp, label = connected_components(adj, directed=False)
    return int(n_comp), label


def build_values(
    graph: PoseGraph, T_w_x: np.ndarray | None = None, keys: np.ndarray | None = None
) -> gtsam.Values:
    """gtsam.Values holding the vertex poses (the graph's own, or (N, 4, 4) `T_w_x`) under
    `keys` ((N,) gtsam key of each vertex row, `FactorIndex.keys`; `vertex_keys` if None)."""
    T = graph.T_w_x if T_w_x is None else np.asarray(T_w_x, dtype=np.float64)
    key_list: list[int] = (
        vertex_keys(graph.sessions, graph.indices) if keys is None else np.asarray(keys)
    ).tolist()
    values = gtsam.Values()
    insert = values.insert
    # By keyword: pybind tries Values.insert's ~40 overloads in turn, and with positional
    # arguments it first attempts the numpy-array ones on every pose; the keyword names
    # select the Pose2/Pose3 overload at once (3,500 poses: 35 -> 20 ms).
    if graph.dim == 2:
        for k, p in zip(key_list, _measurements(T, True), strict=True):
            insert(j=k, pose2=p)
    else:
        for k, p in zip(key_list, _measurements(T, False), strict=True):
            insert(j=k, pose3=p)
    return values


def extract_poses(
    graph: PoseGraph, values: gtsam.Values, keys: np.ndarray | None = None
) -> np.ndarray:
    """The (N, 4, 4) vertex poses of `graph` held in `values` (in the graph's vertex order).

    Args:
        graph: the pose graph.
        values: an estimate holding every vertex (and possibly other poses, e.g. T_enu_w).
        keys: (N,) gtsam key of each vertex row (`FactorIndex.keys`); `vertex_keys` if None.
    """
    keys = vertex_keys(graph.sessions, graph.indices) if keys is None else keys
    keys = np.asarray(keys, dtype=np.uint64)
    # extractPose2/3 return every pose in Values in increasing key order (Values.keys order).
    all_keys = np.asarray(values.keys(), dtype=np.uint64)
    flat = (
        gtsam.utilities.extractPose2(values)
        if graph.dim == 2
        else gtsam.utilities.extractPose3(values)
    )
    pos = np.minimum(np.searchsorted(all_keys, keys), max(len(all_keys) - 1, 0))
    if len(flat) != len(all_keys) or not np.array_equal(all_keys[pos], keys):
        raise GraphError(
            f"estimate holds {len(flat)} poses of {len(all_keys)} values; the graph needs "
            f"{len(keys)} vertices"
        )
    flat = flat[pos]
    if graph.dim == 2:
        return planar_poses(flat)
    return make_pose(flat[:, :9].reshape(-1, 3, 3), flat[:, 9:])


# The GPS frame's pose variable: gtsam.symbol('G', 0), outside the session characters a-z.
T_ENU_W_KEY = int(gtsam.symbol("G", 0))


def gps_brackets(graph: PoseGraph) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Keyframes around each GPS fix.

    Returns:
        fix: (K,) indices of the fixes inside the keyframes' time span (keyframe clock).
        row_i, row_j: (K,) vertex rows of the keyframes before and after each fix.
        alpha: (K,) interpolation weight of row_j, in [0, 1].
    """
    gps = graph.gps
    if gps is None or graph.t is None:
        raise GraphError("graph has no GPS fixes or no vertex times")
    order = np.argsort(graph.t, kind="stable")
    t_kf = graph.t[order]
    tq = gps.t + gps.clock_offset_s
    fix = np.flatnonzero((tq >= t_kf[0]) & (tq <= t_kf[-1]))
    hi = np.clip(np.searchsorted(t_kf, tq[fix], side="right"), 1, len(t_kf) - 1)
    lo = hi - 1
    span = t_kf[hi] - t_kf[lo]
    alpha = np.where(span > 0, (tq[fix] - t_kf[lo]) / np.where(span > 0, span, 1.0), 0.0)
    return fix, order[lo], order[hi], np.clip(alpha, 0.0, 1.0)


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _gps_error(alpha: float, z_enu: np.ndarray):  # noqa: ANN202 - gtsam callback
    """Residual T_enu_w * p_w(alpha) - z of a fix between two keyframes, with Jacobians in
    gtsam's Pose3 retraction (rotation first: d(R p + t)/d(w, v) = [-R [p]x, R])."""

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list | None) -> np.ndarray:
        k_ew, k_i, k_j = this.keys()
        T_ew = values.atPose3(k_ew)
        X_i, X_j = values.atPose3(k_i), values.atPose3(k_j)
        p_w = (1.0 - alpha) * X_i.translation() + alpha * X_j.translation()
        R_ew = T_ew.rotation().matrix()
        r = R_ew @ p_w + T_ew.translation() - z_enu
        if H is not None:
            H[0] = np.hstack([-R_ew @ _skew(p_w), R_ew])
            H[1] = (1.0 - alpha) * np.hstack([np.zeros((3, 3)), R_ew @ X_i.rotation().matrix()])
            H[2] = alpha * np.hstack([np.zeros((3, 3)), R_ew @ X_j.rotation().matrix()])
        return r

    return error


def add_gps_factors(fg: gtsam.NonlinearFactorGraph, graph: PoseGraph, keys: list[int]) -> list[int]:
    """Add one Huber-robust position factor per GPS fix inside the keyframes' time span.

    Each factor ties the T_enu_w variable (`T_ENU_W_KEY`) and the two keyframes around the fix
    (position linearly interpolated at the fix time). 3-D graphs only.

    Returns:
        Indices of the added factors in `fg`.
    """
    if graph.dim != 3:
        raise GraphError("GPS factors need a 3-D pose graph")
    gps = graph.gps
    fix, row_i, row_j, alpha = gps_brackets(graph)
    assert gps is not None  # gps_brackets raised GraphError otherwise
    added = []
    for f, i, j, al in zip(
        fix.tolist(), row_i.tolist(), row_j.tolist(), alpha.tolist(), strict=True
    ):
        noise = gtsam.noiseModel.Robust.Create(
            gtsam.noiseModel.mEstimator.Huber.Create(gps.huber_k),
            gtsam.noiseModel.Isotropic.Sigma(3, float(gps.sigma_m[f])),
        )
        added.append(fg.size())
        fg.add(
            gtsam.CustomFactor(noise, [T_ENU_W_KEY, keys[i], keys[j]], _gps_error(al, gps.p_enu[f]))
        )
    return added


def gps_positions_w(graph: PoseGraph, T_w_x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions in w interpolated at the GPS fixes inside the keyframes' span.

    Returns:
        fix: (K,) fix indices; p_w: (K, 3) interpolated positions (m).
    """
    fix, row_i, row_j, alpha = gps_brackets(graph)
    p = (1.0 - alpha[:, None]) * T_w_x[row_i, :3, 3] + alpha[:, None] * T_w_x[row_j, :3, 3]
    return fix, p


def initial_T_enu_w(graph: PoseGraph, T_w_x: np.ndarray) -> np.ndarray:
    """Rigid least-squares fit of the interpolated positions to the fixes: the initial T_enu_w."""
    from backend.evaluation.metrics import umeyama
    from fabslam.core.geometry import make_pose

    fix, p_w = gps_positions_w(graph, T_w_x)
    assert graph.gps is not None  # gps_brackets raised GraphError otherwise
    if len(fix) < 3:
        raise GraphError(f"only {len(fix)} GPS fixes fall inside the keyframes' time span")
    R, t, _ = umeyama(p_w, graph.gps.p_enu[fix], with_scale=False)
    return make_pose(R, t)


# ---- Sim(3) graphs (monocular runs; `backend.graph.sim3graph`) -----------------------------
def similarity3(S: np.ndarray) -> gtsam.Similarity3:
    """A 4x4 similarity [[s R, t], [0, 1]] (`fabslam.core.sim3`) as a gtsam.Similarity3
    (which stores [[R, t / s], [0, 1 / s]], the same map)."""
    from fabslam.core.sim3 import sim_parts

    R, t, s = sim_parts(S)
    return gtsam.Similarity3(gtsam.Rot3(R), t / s, float(s))


def sim_matrix(g: gtsam.Similarity3) -> np.ndarray:
    """A gtsam.Similarity3 as a 4x4 similarity [[s R, t], [0, 1]]."""
    out = np.asarray(g.matrix(), dtype=np.float64) * g.scale()
    out[3] = [0.0, 0.0, 0.0, 1.0]
    return out


def sim3_factor_graph(graph: Any) -> gtsam.NonlinearFactorGraph:
    """BetweenFactorSimilarity3 / PriorFactorSimilarity3 of every edge of a `SimPoseGraph`,
    plus a tight prior (`GAUGE_SIGMA`, scale included) on the first vertex when no edge is a
    prior (the 7-dof gauge)."""
    keys = vertex_keys(graph.sessions, graph.indices).tolist()
    fg = gtsam.NonlinearFactorGraph()
    noise = _NoiseCache(None)
    for k in range(graph.n_edges):
        a, b = keys[graph.edge_a[k]], keys[graph.edge_b[k]]
        meas = similarity3(graph.S_a_b[k])
        model = noise(graph.information[k])
        if a == b:
            fg.add(gtsam.PriorFactorSimilarity3(a, meas, model))
        else:
            fg.add(gtsam.BetweenFactorSimilarity3(a, b, meas, model))
    if graph.n_vertices and not np.any(graph.edge_kind == "prior"):
        fg.add(gtsam.PriorFactorSimilarity3(keys[0], similarity3(graph.S_w_x[0]),
                                            gtsam.noiseModel.Isotropic.Sigma(7, GAUGE_SIGMA)))
    return fg


def sim3_optimize(graph: Any, fg: gtsam.NonlinearFactorGraph, max_iters: int,
                  relative_error_tol: float) -> tuple[np.ndarray, float, int]:
    """LM from the graph's own similarities.

    Returns:
        (N, 4, 4) optimised S_w_x, final error (0.5 chi2), iterations.

    Raises:
        GraphError: the cost at the result is not finite.
    """
    keys = vertex_keys(graph.sessions, graph.indices).tolist()
    values = gtsam.Values()
    for k, S in zip(keys, graph.S_w_x, strict=True):
        values.insert(k, similarity3(S))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iters)
    params.setRelativeErrorTol(relative_error_tol)
    opt = gtsam.LevenbergMarquardtOptimizer(fg, values, params)
    result = opt.optimize()
    err = float(fg.error(result))
    if not np.isfinite(err):
        raise GraphError(f"Sim(3) optimisation diverged: final cost {err}")
    S_out = np.stack([sim_matrix(result.atSimilarity3(k)) for k in keys])
    return S_out, err, int(opt.iterations())
