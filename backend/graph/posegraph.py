"""A pure-data pose graph: vertices with initial poses, relative-pose edges, optional GPS fixes.

Nothing here touches gtsam: `backend.graph.gtsam_convert` turns a `PoseGraph` into a gtsam factor
graph in one place. Storage is columnar (one array per field over all edges) because a graph
read from a g2o benchmark file holds thousands of edges and per-edge Python objects would cost
more than the optimisation itself; `Edge` is the record used to add and inspect single edges.

Conventions:
    * Vertex keys are ``(session, index)`` pairs; session s maps to the gtsam symbol character
      ``chr(ord('a') + s)`` (`session_char`), handed out per session, never by a counter.
    * Poses are 4x4 float64 ``T_w_x`` (vertex x in the map frame w). 2-D graphs (``dim == 2``)
      keep planar poses: rotation about z, z = 0.
    * Edge measurements are ``T_a_b`` (vertex b in the frame of vertex a). A prior edge has
      ``a == b`` and holds the measured ``T_w_a``.
    * Information matrices are in GTSAM tangent order: 3x3 ``(x, y, theta)`` for 2-D (Pose2),
      6x6 ``(rx, ry, rz, tx, ty, tz)`` for 3-D (Pose3, rotation first).

Cohesion (over 500 lines, one piece): the `PoseGraph` record, whose methods are the
graph's operations, and the pose algebra over its columns (odometry composition, logs, edge
costs).
"""

from __future__ import annotations

import logging
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, ClassVar, Literal, TypeVar, cast, get_args

import numpy as np

from fabslam.core import linalg
from fabslam.core.errors import GraphError
from fabslam.core.geometry import inverse, is_rotation
from fabslam.core.linalg import PD_RTOL, not_positive_definite  # noqa: F401 (g2o imports it here)

logger = logging.getLogger(__name__)

Key = tuple[int, int]
EdgeKind = Literal["odometry", "loop", "prior"]
EDGE_KINDS: tuple[EdgeKind, ...] = get_args(EdgeKind)
MAX_SESSIONS = 26
# File vertex id of key (session, index): session * SESSION_ID_STRIDE + index (g2o files, and
# gtsam's own parse of them).
SESSION_ID_STRIDE = 1_000_000_000
# Huber threshold of a GPS fix, in sigmas of its 3-D residual norm: the 95 % quantile of that
# norm for Gaussian noise (sqrt of chi2(3) at 0.95), so ordinary fixes keep their full weight
# and only jumps (multipath, outliers) are down-weighted.
GPS_HUBER_K = 2.8


def session_char(session: int) -> str:
    """The gtsam symbol character of a session: 'a' for 0, 'b' for 1, ..."""
    if not 0 <= session < MAX_SESSIONS:
        raise GraphError(f"session must be in [0, {MAX_SESSIONS}), found {session}")
    return chr(ord("a") + session)


def tangent_dim(dim: int) -> int:
    """Tangent-space dimension of a pose in a `dim`-D graph (3 for SE(2), 6 for SE(3))."""
    return 3 if dim == 2 else 6


def planar_poses(xyt: np.ndarray) -> np.ndarray:
    """SE(2) poses ``(x, y, theta)`` (..., 3) in m, rad -> planar 4x4 poses (..., 4, 4)."""
    xyt = np.asarray(xyt, dtype=np.float64)
    c, s = np.cos(xyt[..., 2]), np.sin(xyt[..., 2])
    T = np.zeros(xyt.shape[:-1] + (4, 4))
    T[..., 0, 0] = c
    T[..., 0, 1] = -s
    T[..., 1, 0] = s
    T[..., 1, 1] = c
    T[..., 2, 2] = 1.0
    T[..., 3, 3] = 1.0
    T[..., 0, 3] = xyt[..., 0]
    T[..., 1, 3] = xyt[..., 1]
    return T


def planar_xyt(T: np.ndarray) -> np.ndarray:
    """Planar 4x4 poses (..., 4, 4) -> ``(x, y, theta)`` (..., 3) in m, rad."""
    T = np.asarray(T, dtype=np.float64)
    return np.stack([T[..., 0, 3], T[..., 1, 3], np.arctan2(T[..., 1, 0], T[..., 0, 0])], -1)


def check_information(info: np.ndarray, what: str = "information") -> np.ndarray:
    """Validate (M, d, d) information matrices: finite, symmetric, positive definite to
    `PD_RTOL` (the one check, `fabslam.core.linalg.check_information`).

    Returns:
        The matrices as float64, exactly symmetrised.

    Raises:
        GraphError: naming the first offending matrix (its row in the batch) and the problem.
    """
    info = np.asarray(info, dtype=np.float64)
    if info.ndim != 3 or info.shape[1] != info.shape[2]:
        raise GraphError(f"{what}: expected (M, d, d) matrices, found shape {info.shape}")
    return linalg.check_information(info, what, PD_RTOL, GraphError)


@dataclass(frozen=True)
class Edge:
    """One relative-pose measurement.

    Attributes:
        kind: "odometry", "loop" or "prior".
        a: key of the vertex the measurement is expressed in.
        b: key of the measured vertex (equal to `a` for a prior).
        T_a_b: (4, 4) measured pose of b in a (for a prior: T_w_a).
        information: (3, 3) or (6, 6) information matrix in GTSAM tangent order.
        id: edge identifier, unique in a graph (reported when an edge is rejected).
    """

    kind: EdgeKind
    a: Key
    b: Key
    T_a_b: np.ndarray
    information: np.ndarray
    id: int

    def __post_init__(self) -> None:
        if self.kind not in EDGE_KINDS:
            raise GraphError(
                f"Edge {self.id}: kind must be one of {EDGE_KINDS}, found {self.kind!r}"
            )
        if (self.kind == "prior") != (tuple(self.a) == tuple(self.b)):
            raise GraphError(f"Edge {self.id}: a prior has a == b and only a prior has")
        T = np.asarray(self.T_a_b, dtype=np.float64)
        info = np.asarray(self.information, dtype=np.float64)
        if T.shape != (4, 4) or not is_rotation(T[:3, :3]):
            raise GraphError(f"Edge {self.id}: T_a_b must be a (4, 4) rigid transform")
        if info.shape not in ((3, 3), (6, 6)):
            raise GraphError(f"Edge {self.id}: information must be 3x3 or 6x6, found {info.shape}")
        object.__setattr__(self, "a", (int(self.a[0]), int(self.a[1])))
        object.__setattr__(self, "b", (int(self.b[0]), int(self.b[1])))
        object.__setattr__(self, "T_a_b", T)
        object.__setattr__(self, "information", check_information(info[None], f"Edge {self.id}")[0])


@dataclass(frozen=True)
class GpsFactors:
    """GPS position fixes to fuse as factors on the keyframes around each fix.

    The fixes live in a local ENU frame that differs from the map frame w by an unknown rigid
    transform T_enu_w (estimated as a graph variable), and their receiver clock differs from the
    keyframe clock: a fix at receiver time t belongs to keyframe time ``t + clock_offset_s``.

    Attributes:
        t: (N,) receiver times (s), strictly increasing.
        p_enu: (N, 3) positions in the local ENU frame (m).
        sigma_m: (N,) position standard deviations (m), isotropic.
        clock_offset_s: keyframe time minus receiver time (s).
        huber_k: Huber threshold in sigmas of the 3-D residual norm, against multipath
            outliers (`GPS_HUBER_K`).
    """

    t: np.ndarray
    p_enu: np.ndarray
    sigma_m: np.ndarray
    clock_offset_s: float = 0.0
    huber_k: float = GPS_HUBER_K

    def __post_init__(self) -> None:
        t = np.asarray(self.t, dtype=np.float64)
        p = np.asarray(self.p_enu, dtype=np.float64)
        s = np.broadcast_to(np.asarray(self.sigma_m, dtype=np.float64), t.shape).copy()
        if t.ndim != 1 or p.shape != (len(t), 3):
            raise GraphError(
                f"GpsFactors: expected t (N,) and p_enu (N, 3), found {t.shape}, {p.shape}"
            )
        if not (np.isfinite(t).all() and np.isfinite(p).all() and np.all(s > 0)):
            raise GraphError("GpsFactors: times and positions must be finite, sigmas positive")
        if np.any(np.diff(t) <= 0):
            raise GraphError("GpsFactors: times must be strictly increasing")
        if not self.huber_k > 0:
            raise GraphError(f"GpsFactors: huber_k must be positive, found {self.huber_k}")
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "p_enu", p)
        object.__setattr__(self, "sigma_m", s)
        object.__setattr__(self, "clock_offset_s", float(self.clock_offset_s))


class GraphRecords:
    """The queries `PoseGraph` and the Sim(3) graph (`backend.graph.sim3graph`) share: both
    hold vertices as (session, index) keys in rows and edges as parallel arrays."""

    __dataclass_fields__: ClassVar[dict[str, Any]]
    sessions: np.ndarray
    indices: np.ndarray
    edge_kind: np.ndarray
    edge_id: np.ndarray

    def _replace(self: _G, **changes: object) -> _G:
        """A copy with `changes`, validated again by the class's `__post_init__`."""
        fields = {name: getattr(self, name) for name in self.__dataclass_fields__}
        fields.update(changes)
        return type(self)(**fields)

    @property
    def n_vertices(self) -> int:
        return len(self.sessions)

    @property
    def n_edges(self) -> int:
        return len(self.edge_kind)

    def key(self, row: int) -> Key:
        """(session, index) key of a vertex row."""
        return int(self.sessions[row]), int(self.indices[row])

    def kind_mask(self, kind: EdgeKind) -> np.ndarray:
        """(M,) True where the edge is of the given kind."""
        return self.edge_kind == kind

    def next_edge_id(self) -> int:
        """An id no edge of this graph uses."""
        return int(self.edge_id.max()) + 1 if self.n_edges else 0


_G = TypeVar("_G", bound=GraphRecords)


@dataclass(frozen=True)
class PoseGraph(GraphRecords):
    """Vertices, edges and (optionally) GPS fixes; every operation returns a new graph.

    Attributes:
        dim: 2 (SE(2) graph, planar poses) or 3.
        sessions: (N,) session of each vertex.
        indices: (N,) index of each vertex within its session; (session, index) is unique.
        T_w_x: (N, 4, 4) initial (or estimated) poses.
        edge_kind: (M,) edge kinds (strings from EDGE_KINDS).
        edge_a: (M,) vertex row (into the vertex arrays) of each edge's frame vertex.
        edge_b: (M,) vertex row of each edge's measured vertex (== edge_a for priors).
        T_a_b: (M, 4, 4) measurements.
        information: (M, d, d) information matrices, GTSAM order, d = 3 (2-D) or 6 (3-D).
        edge_id: (M,) unique edge ids.
        fixed: (F,) vertex rows held fixed (gauge), e.g. from g2o FIX lines.
        t: (N,) vertex times (s, keyframe clock) or None; needed for GPS factors.
        gps: GPS fixes to fuse, or None.
    """

    dim: int
    sessions: np.ndarray
    indices: np.ndarray
    T_w_x: np.ndarray
    edge_kind: np.ndarray
    edge_a: np.ndarray
    edge_b: np.ndarray
    T_a_b: np.ndarray
    information: np.ndarray
    edge_id: np.ndarray
    fixed: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    t: np.ndarray | None = None
    gps: GpsFactors | None = None

    def __post_init__(self) -> None:
        if self.dim not in (2, 3):
            raise GraphError(f"PoseGraph: dim must be 2 or 3, found {self.dim}")
        d = tangent_dim(self.dim)
        ses = np.asarray(self.sessions, dtype=np.int64).reshape(-1)
        idx = np.asarray(self.indices, dtype=np.int64).reshape(-1)
        T = np.asarray(self.T_w_x, dtype=np.float64).reshape(-1, 4, 4)
        n = len(ses)
        if len(idx) != n or len(T) != n:
            raise GraphError(
                f"PoseGraph: sessions, indices and T_w_x lengths differ: {n}, {len(idx)}, {len(T)}"
            )
        if n and (ses.min() < 0 or ses.max() >= MAX_SESSIONS or idx.min() < 0):
            raise GraphError("PoseGraph: sessions must be in [0, 26) and indices non-negative")
        if len(np.unique(self._packed(ses, idx))) != n:
            raise GraphError("PoseGraph: duplicate vertex keys")
        if not is_rotation(T[:, :3, :3]) or not np.isfinite(T).all():
            raise GraphError("PoseGraph: a vertex pose is not a finite rigid transform")
        kind = np.asarray(self.edge_kind).astype("<U8").reshape(-1)
        ea = np.asarray(self.edge_a, dtype=np.int64).reshape(-1)
        eb = np.asarray(self.edge_b, dtype=np.int64).reshape(-1)
        Tab = np.asarray(self.T_a_b, dtype=np.float64).reshape(-1, 4, 4)
        info = np.asarray(self.information, dtype=np.float64).reshape(-1, d, d)
        eid = np.asarray(self.edge_id, dtype=np.int64).reshape(-1)
        m = len(kind)
        if not (len(ea) == len(eb) == len(Tab) == len(info) == len(eid) == m):
            raise GraphError("PoseGraph: edge arrays have different lengths")
        if m and (min(ea.min(), eb.min()) < 0 or max(ea.max(), eb.max()) >= n):
            raise GraphError("PoseGraph: an edge refers to a vertex row out of range")
        if not np.isin(kind, EDGE_KINDS).all():
            raise GraphError(f"PoseGraph: edge kinds must be in {EDGE_KINDS}")
        if np.any((kind == "prior") != (ea == eb)):
            raise GraphError("PoseGraph: priors (and only priors) have edge_a == edge_b")
        if len(np.unique(eid)) != m:
            raise GraphError("PoseGraph: duplicate edge ids")
        if not is_rotation(Tab[:, :3, :3]) or not np.isfinite(Tab).all():
            raise GraphError("PoseGraph: an edge measurement is not a finite rigid transform")
        info = check_information(info, "PoseGraph: information of edge row")
        fixed = np.asarray(self.fixed, dtype=np.int64).reshape(-1)
        if len(fixed) and (fixed.min() < 0 or fixed.max() >= n):
            raise GraphError("PoseGraph: a fixed vertex row is out of range")
        t = None
        if self.t is not None:
            t = np.asarray(self.t, dtype=np.float64).reshape(-1)
            if len(t) != n or not np.isfinite(t).all():
                raise GraphError(f"PoseGraph: t must be (N,) finite times, found {t.shape}")
        if self.gps is not None and t is None:
            raise GraphError("PoseGraph: GPS factors need vertex times t")
        for name, val in (
            ("sessions", ses),
            ("indices", idx),
            ("T_w_x", T),
            ("edge_kind", kind),
            ("edge_a", ea),
            ("edge_b", eb),
            ("T_a_b", Tab),
            ("information", info),
            ("edge_id", eid),
            ("fixed", np.unique(fixed)),
            ("t", t),
        ):
            object.__setattr__(self, name, val)

    @staticmethod
    def _packed(
        sessions: np.ndarray | np.integer, indices: np.ndarray | np.integer
    ) -> np.ndarray:
        return (np.asarray(sessions, dtype=np.int64) << 40) + np.asarray(indices, dtype=np.int64)

    # ----------------------------------------------------------------------------- building

    @classmethod
    def empty(cls, dim: int) -> PoseGraph:
        """A graph with no vertices and no edges."""
        d = tangent_dim(dim)
        return cls(
            dim,
            np.zeros(0),
            np.zeros(0),
            np.zeros((0, 4, 4)),
            np.zeros(0, "<U8"),
            np.zeros(0),
            np.zeros(0),
            np.zeros((0, 4, 4)),
            np.zeros((0, d, d)),
            np.zeros(0),
        )

    def add_vertices(
        self, keys: Sequence[Key], T_w_x: np.ndarray, t: np.ndarray | None = None
    ) -> PoseGraph:
        """New graph with vertices appended.

        Args:
            keys: K new (session, index) keys.
            T_w_x: (K, 4, 4) initial poses.
            t: (K,) times (s); required if the graph has times, else must be None.
        """
        k = np.asarray(keys, dtype=np.int64).reshape(-1, 2)
        if (self.t is None) != (t is None) and self.n_vertices:
            raise GraphError("add_vertices: give times exactly when the graph has times")
        new_t = None if t is None else np.concatenate([self.t if self.t is not None else [], t])
        return self._replace(
            sessions=np.concatenate([self.sessions, k[:, 0]]),
            indices=np.concatenate([self.indices, k[:, 1]]),
            T_w_x=np.concatenate(
                [self.T_w_x, np.asarray(T_w_x, dtype=np.float64).reshape(-1, 4, 4)]
            ),
            t=new_t,
        )

    def add_edges(self, edges: Sequence[Edge]) -> PoseGraph:
        """New graph with edges appended (their vertices must exist; ids must be new)."""
        if not edges:
            return self
        d = tangent_dim(self.dim)
        for e in edges:
            if e.information.shape != (d, d):
                raise GraphError(f"Edge {e.id}: a {self.dim}-D graph needs {d}x{d} information")
        return self._replace(
            edge_kind=np.concatenate([self.edge_kind, [e.kind for e in edges]]),
            edge_a=np.concatenate([self.edge_a, [self.row(e.a) for e in edges]]),
            edge_b=np.concatenate([self.edge_b, [self.row(e.b) for e in edges]]),
            T_a_b=np.concatenate([self.T_a_b, np.stack([e.T_a_b for e in edges])]),
            information=np.concatenate(
                [self.information, np.stack([e.information for e in edges])]
            ),
            edge_id=np.concatenate([self.edge_id, [e.id for e in edges]]),
        )

    def select_edges(self, mask: np.ndarray) -> PoseGraph:
        """New graph keeping the edges where the (M,) boolean mask is True."""
        mask = np.asarray(mask, dtype=bool).reshape(-1)
        if mask.shape != (self.n_edges,):
            raise GraphError(
                f"select_edges: mask must have shape ({self.n_edges},), found {mask.shape}"
            )
        if mask.all():
            return self
        # A subset of valid edges is valid: no need to check the matrices again.
        return self._derive(
            edge_kind=self.edge_kind[mask],
            edge_a=self.edge_a[mask],
            edge_b=self.edge_b[mask],
            T_a_b=self.T_a_b[mask],
            information=self.information[mask],
            edge_id=self.edge_id[mask],
        )

    def without_edges(self, ids: Sequence[int]) -> PoseGraph:
        """New graph without the edges whose ids are listed."""
        return self.select_edges(~np.isin(self.edge_id, np.asarray(ids, dtype=np.int64)))

    def with_poses(self, T_w_x: np.ndarray) -> PoseGraph:
        """New graph with the vertex poses replaced by (N, 4, 4) `T_w_x`."""
        T = np.asarray(T_w_x, dtype=np.float64)
        if T.shape != self.T_w_x.shape:
            raise GraphError(f"with_poses: expected shape {self.T_w_x.shape}, found {T.shape}")
        if not np.isfinite(T).all() or not is_rotation(T[:, :3, :3]):
            raise GraphError("with_poses: a pose is not a finite rigid transform")
        return self._derive(T_w_x=T)

    def with_fixed(self, keys: Sequence[Key]) -> PoseGraph:
        """New graph holding the listed vertices fixed (gauge)."""
        return self._replace(fixed=np.array([self.row(k) for k in keys], dtype=np.int64))

    def with_gps(self, t: np.ndarray, gps: GpsFactors | None) -> PoseGraph:
        """New graph with vertex times `t` (N,) and GPS fixes to fuse (or None)."""
        return self._replace(t=t, gps=gps)

    @classmethod
    def _trusted(cls, **fields: object) -> PoseGraph:
        """A graph from fields that the caller has built and checked exactly as `__post_init__`
        would (dtypes included): the g2o reader, whose own checks name the file and line."""
        out = object.__new__(cls)
        for name in cls.__dataclass_fields__:
            object.__setattr__(out, name, fields[name])
        return out

    def _derive(self, **changes: object) -> PoseGraph:
        """Copy with fields replaced that the caller has already validated (skips the
        full check, which costs as much as the optimisation on benchmark-size graphs)."""
        out = object.__new__(PoseGraph)
        for name in self.__dataclass_fields__:
            object.__setattr__(out, name, changes.get(name, getattr(self, name)))
        return out

    # ----------------------------------------------------------------------------- queries

    @cached_property
    def _row_of(self) -> dict[int, int]:
        return {int(p): r for r, p in enumerate(self._packed(self.sessions, self.indices))}

    def row(self, key: Key) -> int:
        """Vertex row of a (session, index) key."""
        try:
            return self._row_of[int(self._packed(np.int64(key[0]), np.int64(key[1])))]
        except KeyError:
            raise GraphError(f"no vertex with key {tuple(key)}") from None

    def edge_row(self, edge_id: int) -> int:
        """Row of the edge with the given id.

        Raises:
            GraphError: no edge has that id.
        """
        rows = np.flatnonzero(self.edge_id == edge_id)
        if len(rows) == 0:
            raise GraphError(f"no edge with id {edge_id}")
        return int(rows[0])

    def edge(self, k: int) -> Edge:
        """The k-th edge (row, not id) as a record."""
        return Edge(
            cast(EdgeKind, str(self.edge_kind[k])),  # checked in __post_init__
            self.key(self.edge_a[k]),
            self.key(self.edge_b[k]),
            self.T_a_b[k],
            self.information[k],
            int(self.edge_id[k]),
        )

    def edges(self) -> Iterator[Edge]:
        """All edges as records, in row order."""
        return (self.edge(k) for k in range(self.n_edges))

    def odometry_chains(self) -> tuple[np.ndarray, np.ndarray]:
        """Split the vertices into odometry chains (consecutive indices joined by odometry).

        Returns:
            chain: (N,) chain id of each vertex row (chains of one vertex included).
            position: (N,) position of the vertex along its chain (0, 1, ...).
        """
        order = np.lexsort((self.indices, self.sessions))
        linked = np.zeros(self.n_vertices, dtype=bool)  # vertex (in `order`) linked to previous
        odo = self.kind_mask("odometry")
        a, b = self.edge_a[odo], self.edge_b[odo]
        rank = np.empty(self.n_vertices, dtype=np.int64)
        rank[order] = np.arange(self.n_vertices)
        lo, hi = np.minimum(rank[a], rank[b]), np.maximum(rank[a], rank[b])
        consecutive = (hi == lo + 1) & (self.sessions[a] == self.sessions[b])
        linked[hi[consecutive]] = True
        start = np.cumsum(~linked) - 1
        chain = np.empty(self.n_vertices, dtype=np.int64)
        chain[order] = start
        first = np.flatnonzero(~linked)
        pos_sorted = np.arange(self.n_vertices) - first[start]
        position = np.empty(self.n_vertices, dtype=np.int64)
        position[order] = pos_sorted
        return chain, position


def odometry_steps(
    graph: PoseGraph, chain: np.ndarray, position: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The odometry edges that link neighbours along a chain (`PoseGraph.odometry_chains`).

    Args:
        graph: the graph.
        chain, position: (N,) its `odometry_chains()`.

    Returns:
        odo: (S,) rows of those edges; child: (S,) the later of each edge's two vertices along
        the chain; forward: (S,) bool, the edge points along the chain (edge_b is the child).
    """
    odo = np.flatnonzero(graph.kind_mask("odometry"))
    a, b = graph.edge_a[odo], graph.edge_b[odo]
    along = (chain[a] == chain[b]) & (np.abs(position[a] - position[b]) == 1)
    odo, a, b = odo[along], a[along], b[along]
    forward = position[b] == position[a] + 1
    return odo, np.where(forward, b, a), forward


def odometry_poses(
    graph: PoseGraph, chains: tuple[np.ndarray, np.ndarray] | None = None
) -> np.ndarray:
    """Poses from composing the odometry edges along each chain.

    Each chain starts at its first vertex's pose in `graph.T_w_x`; vertices without odometry
    keep their own pose.

    Args:
        graph: the graph.
        chains: its `odometry_chains()`, when the caller has them already.

    Returns:
        (N, 4, 4) poses T_w_x.
    """
    return odometry_chained(graph, chains)[0]


def odometry_chained(
    graph: PoseGraph, chains: tuple[np.ndarray, np.ndarray] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """`odometry_poses` and the edges it composed.

    Args:
        graph: the graph.
        chains: its `odometry_chains()`, when the caller has them already.

    Returns:
        T_w_x: (N, 4, 4) the poses of `odometry_poses`.
        steps: (S,) rows of the odometry edges composed (one per vertex placed from its
            predecessor along its chain). At these poses each of them holds to rounding (its
            cost, `edge_costs`, at most 1.6e-23 on the shared benchmark graphs, all of them
            together 1.2e-20), so the cost of the start is that of the other edges.
    """
    chain, position = graph.odometry_chains() if chains is None else chains
    odo, child, forward = odometry_steps(graph, chain, position)
    T = graph.T_w_x.copy()
    if not len(odo):
        return T, odo
    # One step per child (the first wins), then composed in (chain, position) order.
    _, first = np.unique(child, return_index=True)
    odo, child, forward = odo[first], child[first], forward[first]
    order = np.lexsort((position[child], chain[child]))
    odo, child, forward = odo[order], child[order], forward[order]
    parent = np.where(forward, graph.edge_a[odo], graph.edge_b[odo])
    step = np.where(forward[:, None, None], graph.T_a_b[odo], inverse(graph.T_a_b[odo]))
    if graph.dim == 2:
        return _compose_planar(T, chain, position, child, step), odo
    return _compose_tree(T, child, parent, step), odo


def _compose_tree(
    T: np.ndarray, child: np.ndarray, parent: np.ndarray, step: np.ndarray
) -> np.ndarray:
    """Poses along a forest without a Python loop per vertex: T[child] = T[parent] @ step,
    the roots (vertices that are no child) keeping their pose in `T` (N, 4, 4).

    Pointer jumping: each vertex holds its pose relative to an ancestor, and each round
    composes it with that ancestor's (halving the distance to the root), so a chain of n
    vertices takes log2(n) batched products (sphere2500: 12 instead of 2,499 matmuls from
    Python). The products associate differently from the chain order: equal to rounding."""
    n = len(T)
    up = np.arange(n)
    up[child] = parent
    rel = T.copy()
    rel[child] = step
    pending = up != np.arange(n)
    while pending.any():
        idx = np.flatnonzero(pending)
        p = up[idx]
        rel[idx] = rel[p] @ rel[idx]
        # A vertex whose ancestor was absolute (a root or done) is now absolute itself.
        p_done = up[p] == p
        up[idx] = np.where(p_done, idx, up[p])
        pending[idx] = ~p_done
    return rel


def _compose_planar(
    T: np.ndarray, chain: np.ndarray, position: np.ndarray, child: np.ndarray, step: np.ndarray
) -> np.ndarray:
    """Planar chaining without a Python loop: along a chain the heading is the cumulative sum of
    the step angles and the position the cumulative sum of the rotated step translations.

    `child` (S,) lists the non-root vertices sorted by (chain, position), `step` (S, 4, 4) the
    motion from each one's predecessor."""
    xyt = planar_xyt(T)
    s = planar_xyt(step)
    root_of_chain = np.zeros(chain.max() + 1, dtype=np.int64)
    roots = np.flatnonzero(position == 0)
    root_of_chain[chain[roots]] = roots
    ch = chain[child]
    seg_start = np.flatnonzero(np.r_[True, ch[1:] != ch[:-1]])
    seg = np.cumsum(np.r_[True, ch[1:] != ch[:-1]]) - 1
    root = root_of_chain[ch]

    def seg_cumsum(v: np.ndarray) -> np.ndarray:
        c = np.cumsum(v)
        return c - np.r_[0.0, c][seg_start][seg]

    theta = xyt[root, 2] + seg_cumsum(s[:, 2])
    theta_parent = theta - s[:, 2]
    c, sn = np.cos(theta_parent), np.sin(theta_parent)
    out = xyt.copy()
    out[child, 0] = xyt[root, 0] + seg_cumsum(c * s[:, 0] - sn * s[:, 1])
    out[child, 1] = xyt[root, 1] + seg_cumsum(sn * s[:, 0] + c * s[:, 1])
    out[child, 2] = theta
    return planar_poses(out)


def pose_log(T: np.ndarray, dim: int) -> np.ndarray:
    """Exact logarithm of poses in GTSAM tangent order (gtsam Pose2/Pose3 ``Logmap``).

    Args:
        T: (..., 4, 4) poses (planar for dim 2).
        dim: 2 -> (x, y, theta) with the translation mapped by V^-1 of SE(2); 3 -> (rotation
            vector, V^-1 t) of SE(3).

    Returns:
        (..., 3) or (..., 6) tangent vectors, equal to gtsam's to rounding.
    """
    from fabslam.core.geometry import so3_log

    T = np.asarray(T, dtype=np.float64)
    t = T[..., :3, 3]
    if dim == 2:
        th = np.arctan2(T[..., 1, 0], T[..., 0, 0])
        c1, s = np.cos(th) - 1.0, np.sin(th)
        det = c1 * c1 + s * s
        small = np.abs(th) < 1e-10
        # gtsam Pose2::Logmap: v = th / det * R(pi/2) (R^T t - t).
        ut = np.stack(
            [
                T[..., 0, 0] * t[..., 0] + T[..., 1, 0] * t[..., 1],
                T[..., 0, 1] * t[..., 0] + T[..., 1, 1] * t[..., 1],
            ],
            -1,
        ) - t[..., :2]
        k = np.where(small, 0.0, th / np.where(small, 1.0, det))
        v = np.stack([-ut[..., 1], ut[..., 0]], -1) * k[..., None]
        v = np.where(small[..., None], t[..., :2], v)
        return np.concatenate([v, th[..., None]], -1)
    w = so3_log(T[..., :3, :3])
    th = np.linalg.norm(w, axis=-1)
    small = th < 1e-10
    th_safe = np.where(small, 1.0, th)
    W = w / th_safe[..., None]
    WT = np.cross(W, t)
    WWT = np.cross(W, WT)
    # gtsam Pose3::Logmap: u = t - (th/2) [W] t + (1 - th / (2 tan(th/2))) [W]^2 t.
    c = 1.0 - th_safe / (2.0 * np.tan(0.5 * th_safe))
    u = t - (0.5 * th_safe)[..., None] * WT + c[..., None] * WWT
    u = np.where(small[..., None], t, u)
    return np.concatenate([w, u], -1)


def edge_costs(
    graph: PoseGraph, T_w_x: np.ndarray, rows: np.ndarray | None = None
) -> np.ndarray:
    """(M,) gtsam factor error (0.5 chi2, Gaussian) of every edge at the poses (N, 4, 4):
    0.5 r^T I r with r = Log(Z^-1 T_a^-1 T_b) (a prior edge: Log(Z^-1 T_a)), as gtsam's
    BetweenFactor/PriorFactor evaluate it, without building gtsam values. `rows`: only these
    edge rows ((K,) costs, in that order)."""
    T_w_x = np.asarray(T_w_x, dtype=np.float64)
    if rows is None:
        T_a_b, a, b, info = graph.T_a_b, graph.edge_a, graph.edge_b, graph.information
        prior = graph.kind_mask("prior")
    else:
        T_a_b, a, b = graph.T_a_b[rows], graph.edge_a[rows], graph.edge_b[rows]
        info, prior = graph.information[rows], graph.kind_mask("prior")[rows]
    Z_inv = inverse(T_a_b)
    T_a, T_b = T_w_x[a], T_w_x[b]
    r = pose_log(Z_inv @ np.where(prior[:, None, None], T_a, inverse(T_a) @ T_b), graph.dim)
    return 0.5 * np.einsum("mi,mij,mj->m", r, info, r)
