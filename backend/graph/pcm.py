"""Pairwise consistency maximisation (PCM, Mangelson et al., ICRA 2018) for loop closures.

Two loop closures u = (i -> j, Z_u) and v = (k -> l, Z_v) whose ends lie on the same pair of
odometry chains are consistent when the cycle

    C = Z_u * odo(j -> l) * Z_v^-1 * odo(k -> i)

is the identity within its propagated uncertainty: d^2 = xi^T Sigma_C^-1 xi <= chi2(dof, p),
xi = Log(C). Odometry between any two vertices of a chain comes from prefix products of the
odometry edges; its covariance from prefix sums of the step covariances mapped to the chain's
base frame with the adjoint (Sigma_w(x, y) = Cum[y] - Cum[x], exact to first order, lever
arms included), brought back to the local frame of the segment's end. The four contributions
to Sigma_C are moved into the frame of i with the adjoints of the partial cycle products.

Scale. The test is only informative for pairs whose odometry segments are short: over a long
segment the propagated covariance admits anything (on manhattanOlson3500 a 1000-step segment
has a heading sigma of several radians). PCM would call such pairs consistent; so does this
module, without computing them: only pairs with both segments at most `window` steps long are
checked (found with a k-d tree in Chebyshev distance on the (position_a, position_b) grid,
O(L log L) instead of O(L^2)); every other pair counts as consistent. The maximum clique of
that consistency graph is the maximum independent set of the (sparse) graph of checked,
inconsistent pairs: solved exactly per connected component up to `exact_max` loops, greedily
(drop the loop with most conflicts, fewest supporters first) above.

A loop that no checked pair supports cannot be verified pairwise (a random wrong loop is such
a loop: nothing is near both of its ends); it is set aside here (`unverified`) and left to the
global residual check in `backend.graph.optimize` (which re-admits isolated true loops once the
verified ones have fixed the drift). The cycle residual uses the exact SE(2)/SE(3) logarithm.

`pcm_max_clique` is the classic PCM (maximum clique of the consistency graph and nothing else),
kept as the baseline `benchmarks/posegraph.py` compares with.

Pure numpy/scipy: no gtsam.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from backend.graph.chi2 import chi2_ppf
from backend.graph.posegraph import (
    PoseGraph,
    odometry_poses,
    odometry_steps,
    planar_xyt,
    pose_log,
    tangent_dim,
)
from fabslam.core.errors import ConfigError
from fabslam.core.geometry import inverse, so3_log

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class PcmConfig:
    """PCM settings.

    Attributes:
        window: longest odometry segment (in steps) of a checked pair.
        confidence: chi2 quantile of the pairwise test.
        min_cluster: smallest cluster (connected set of consistent checked pairs) whose loops
            count as verified.
        exact_max: largest conflict component solved exactly.
        residual_confidence: chi2 quantile of the global residual check (backend.graph.optimize).
        rounds: rounds of the global residual check.
    """

    window: int = 10
    confidence: float = 0.99
    min_cluster: int = 3
    exact_max: int = 20
    residual_confidence: float = 0.999
    rounds: int = 6

    def __post_init__(self) -> None:
        if self.window < 1 or self.min_cluster < 1 or self.exact_max < 1 or self.rounds < 0:
            raise ConfigError("PcmConfig: window, min_cluster, exact_max >= 1; rounds >= 0")
        for name in ("confidence", "residual_confidence"):
            if not 0.0 < getattr(self, name) < 1.0:
                raise ConfigError(f"PcmConfig: {name} must be in (0, 1)")


@dataclass(frozen=True)
class PcmResult:
    """Outcome of the pairwise stage.

    Attributes:
        accepted: (M,) True for every non-loop edge and for the loops in the maximum
            consistent set.
        unverified: (M,) loops with no consistent checked partner (neither kept nor judged).
        checked_pairs: pairs of loops tested.
        consistent_pairs: of those, consistent.
        cluster_size: (M,) loops in the cluster of each accepted loop (0 elsewhere).
    """

    accepted: np.ndarray
    unverified: np.ndarray
    checked_pairs: int
    consistent_pairs: int
    cluster_size: np.ndarray | None = None


def se_log(T: np.ndarray, dim: int) -> np.ndarray:
    """First-order logarithm of poses in GTSAM tangent order.

    Args:
        T: (..., 4, 4) poses.
        dim: 2 -> (x, y, theta); 3 -> (rotation vector, translation).

    Returns:
        (..., 3) or (..., 6) tangent vectors (translation not corrected by V^-1: equal to the
        exact logarithm to first order, which is all a consistency test needs).
    """
    if dim == 2:
        return planar_xyt(T)
    return np.concatenate([so3_log(T[..., :3, :3]), T[..., :3, 3]], axis=-1)


def adjoint(T: np.ndarray, dim: int) -> np.ndarray:
    """Adjoint maps of poses in GTSAM tangent order, (..., 3, 3) or (..., 6, 6)."""
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    if dim == 2:
        A = np.zeros(T.shape[:-2] + (3, 3))
        A[..., :2, :2] = R[..., :2, :2]
        A[..., 0, 2] = t[..., 1]
        A[..., 1, 2] = -t[..., 0]
        A[..., 2, 2] = 1.0
        return A
    tx = np.zeros(T.shape[:-2] + (3, 3))
    tx[..., 0, 1], tx[..., 0, 2] = -t[..., 2], t[..., 1]
    tx[..., 1, 0], tx[..., 1, 2] = t[..., 2], -t[..., 0]
    tx[..., 2, 0], tx[..., 2, 1] = -t[..., 1], t[..., 0]
    A = np.zeros(T.shape[:-2] + (6, 6))
    A[..., :3, :3] = R
    A[..., 3:, 3:] = R
    A[..., 3:, :3] = tx @ R
    return A


def _congruence(A: np.ndarray, S: np.ndarray) -> np.ndarray:
    return A @ S @ np.swapaxes(A, -1, -2)


def _oriented_ends(
    chain: np.ndarray, position: np.ndarray, a: np.ndarray, b: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Loop ends (a, b) ordered from the lexicographically smaller (chain, position) end, and
    which loops were swapped, so that pairs of loops on the same two chains line up."""
    swap = (chain[a] > chain[b]) | ((chain[a] == chain[b]) & (position[a] > position[b]))
    return np.where(swap, b, a), np.where(swap, a, b), swap


def _oriented_loops(
    graph: PoseGraph, loops: np.ndarray, chain: np.ndarray, position: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The loops `loops` (edge rows) oriented by `_oriented_ends`: ends a, b, (L, 4, 4)
    measurements Z_a_b and their (L, d, d) covariances, a swapped loop as Z^-1."""
    a, b, swap = _oriented_ends(chain, position, graph.edge_a[loops], graph.edge_b[loops])
    Z = graph.T_a_b[loops]
    Sigma = np.linalg.inv(graph.information[loops])
    # A swapped loop Z^-1 with right perturbation -Ad(Z) xi: same covariance in the new frame.
    Sigma = np.where(swap[:, None, None], _congruence(adjoint(Z, graph.dim), Sigma), Sigma)
    Z = np.where(swap[:, None, None], inverse(Z), Z)
    return a, b, Z, Sigma


def pcm_filter(graph: PoseGraph, config: PcmConfig | None = None) -> PcmResult:
    """Pairwise-consistency stage over the loop closures of a graph.

    Args:
        graph: the pose graph; edges of kind "loop" are judged, all others kept.
        config: settings.

    Returns:
        Which loops form the maximum consistent set, and which could not be verified.
    """
    from scipy.sparse import coo_matrix  # here: `optimize` without PCM never needs it
    from scipy.sparse.csgraph import connected_components

    config = config or PcmConfig()
    dim = graph.dim
    d = tangent_dim(dim)
    loops = np.flatnonzero(graph.kind_mask("loop"))
    accepted = ~graph.kind_mask("loop")
    unverified = np.zeros(graph.n_edges, dtype=bool)
    if len(loops) == 0:
        return PcmResult(accepted, unverified, 0, 0, np.zeros(graph.n_edges, dtype=np.int64))
    chain, position = graph.odometry_chains()
    P, cum = _chain_frames(graph, chain, position)

    a, b, Z, Sigma = _oriented_loops(graph, loops, chain, position)

    pairs = _local_pairs(chain[a], chain[b], position[a], position[b], config.window)
    n_checked = len(pairs)
    consistent = np.zeros(0, dtype=bool)
    if n_checked:
        u, v = pairs[:, 0], pairs[:, 1]
        d2 = _cycle_mahalanobis(
            dim, P, cum, position, a[u], b[u], a[v], b[v], Z[u], Z[v], Sigma[u], Sigma[v]
        )
        consistent = d2 <= chi2_ppf(config.confidence, d)
    n = len(loops)
    good = pairs[consistent] if n_checked else np.zeros((0, 2), dtype=np.int64)
    conflicts = pairs[~consistent] if n_checked else np.zeros((0, 2), dtype=np.int64)
    support = np.bincount(good.ravel(), minlength=n)
    candidate = support >= 1
    keep = _max_independent_set(candidate, conflicts, support, config.exact_max)
    # Clusters: connected components of the consistent pairs among the kept loops. A wrong loop
    # can find one chance partner (another wrong loop near both of its ends); chains of
    # `min_cluster` mutually near wrong loops are rare, so smaller clusters stay unverified.
    both = keep[good[:, 0]] & keep[good[:, 1]]
    g = coo_matrix((np.ones(int(both.sum())), (good[both, 0], good[both, 1])), shape=(n, n))
    _, label = connected_components(g, directed=False)
    size = np.bincount(label, minlength=n)[label]
    candidate = keep & (size >= config.min_cluster)
    keep = candidate
    accepted[loops[keep]] = True
    unverified[loops[~candidate]] = True
    logger.info(
        "PCM: %d loops, %d pairs checked (%d consistent), %d kept, %d unverified",
        n,
        n_checked,
        int(consistent.sum()),
        int(keep.sum()),
        int((~candidate).sum()),
    )
    cluster_size = np.zeros(graph.n_edges, dtype=np.int64)
    cluster_size[loops[keep]] = size[keep]
    return PcmResult(accepted, unverified, n_checked, int(consistent.sum()), cluster_size)


def loop_runs(graph: PoseGraph, rows: np.ndarray, gap: int) -> list[np.ndarray]:
    """Runs of loop closures: connected sets of the loops `rows` whose ends step along the
    same pair of odometry chains by at most `gap` vertices at both ends (a revisit matched
    keyframe after keyframe, or an aliased stretch matched to another; RRR's temporal
    clusters, Latif et al. 2013). Only runs of two or more loops are returned.

    Args:
        graph: the pose graph.
        rows: (K,) edge rows of loops.
        gap: largest step between neighbouring loops of a run, at each end (vertices).

    Returns:
        Edge rows per run.
    """
    from scipy.sparse import coo_matrix  # here: `optimize` without PCM never needs it
    from scipy.sparse.csgraph import connected_components

    if len(rows) < 2:
        return []
    chain, position = graph.odometry_chains()
    a, b, _ = _oriented_ends(chain, position, graph.edge_a[rows], graph.edge_b[rows])
    pairs = _local_pairs(chain[a], chain[b], position[a], position[b], gap)
    if not len(pairs):
        return []
    n = len(rows)
    g = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, label = connected_components(g, directed=False)
    size = np.bincount(label)
    return [rows[label == c] for c in np.flatnonzero(size >= 2).tolist()]


def _chain_frames(
    graph: PoseGraph, chain: np.ndarray, position: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Odometry-chained poses P (N, 4, 4) per chain (first vertex at the identity) and the
    prefix sums Cum (N, d, d) of the step covariances in the chain's base frame."""
    dim = graph.dim
    d = tangent_dim(dim)
    base = graph.with_poses(np.tile(np.eye(4), (graph.n_vertices, 1, 1)))
    P = odometry_poses(base, (chain, position))
    odo, child, forward = odometry_steps(graph, chain, position)
    step_cov = np.linalg.inv(graph.information[odo])
    # A step stored against the chain direction has the covariance of its inverse, which to
    # first order is Ad(Z) S Ad(Z)^T; in the world frame both are Ad(P_child) S' Ad(P_child)^T.
    step_cov = np.where(
        ~forward[:, None, None], _congruence(adjoint(graph.T_a_b[odo], dim), step_cov), step_cov
    )
    W = np.zeros((graph.n_vertices, d, d))
    _, first = np.unique(child, return_index=True)
    W[child[first]] = _congruence(adjoint(P[child[first]], dim), step_cov[first])
    order = np.lexsort((position, chain))
    cum_sorted = np.cumsum(W[order], axis=0)
    # Restart the sums at every chain: subtract the running total before each chain's root.
    ch = chain[order]
    starts = np.flatnonzero(np.r_[True, ch[1:] != ch[:-1]])
    seg = np.cumsum(np.r_[True, ch[1:] != ch[:-1]]) - 1
    before = np.concatenate([np.zeros((1, d, d)), cum_sorted])[starts]
    cum = np.empty_like(cum_sorted)
    cum[order] = cum_sorted - before[seg]
    return P, cum


def _local_pairs(
    ca: np.ndarray, cb: np.ndarray, pa: np.ndarray, pb: np.ndarray, window: int
) -> np.ndarray:
    """(K, 2) index pairs (u < v) of loops on the same chain pair with |pa_u - pa_v| <= window
    and |pb_u - pb_v| <= window."""
    from scipy.spatial import cKDTree  # imported here: `optimize` without PCM never needs it

    groups: dict[tuple[int, int], list[int]] = {}
    for idx, key in enumerate(zip(ca.tolist(), cb.tolist(), strict=True)):
        groups.setdefault(key, []).append(idx)
    out = []
    for members in groups.values():
        if len(members) < 2:
            continue
        m = np.asarray(members)
        tree = cKDTree(np.column_stack([pa[m], pb[m]]).astype(np.float64))
        pr = tree.query_pairs(r=window + 0.5, p=np.inf, output_type="ndarray")
        if len(pr):
            out.append(m[pr])
    if not out:
        return np.zeros((0, 2), dtype=np.int64)
    pairs = np.concatenate(out)
    return np.sort(pairs, axis=1)


def _cycle_mahalanobis(
    dim: int,
    P: np.ndarray,
    cum: np.ndarray,
    position: np.ndarray,
    i: np.ndarray,
    j: np.ndarray,
    k: np.ndarray,
    l: np.ndarray,
    Z_u: np.ndarray,
    Z_v: np.ndarray,
    S_u: np.ndarray,
    S_v: np.ndarray,
) -> np.ndarray:
    """Squared Mahalanobis distance of the cycle Z_u odo(j->l) Z_v^-1 odo(k->i), batched."""
    P_inv = inverse(P)
    A = P_inv[j] @ P[l]  # odo(j -> l)
    B = P_inv[k] @ P[i]  # odo(k -> i)
    # Segment covariances: world (chain base) frame -> left perturbation in frame j resp. k.
    S_A = _congruence(adjoint(P_inv[j], dim), _segment(cum, position, j, l))
    S_B = _congruence(adjoint(P_inv[k], dim), _segment(cum, position, k, i))
    Zv_inv = inverse(Z_v)
    ZuA = Z_u @ A
    ZuAZv = ZuA @ Zv_inv
    C = ZuAZv @ B
    Ad_Zu = adjoint(Z_u, dim)
    # Right perturbation of Z_u at the front is a left one in frame i after Ad(Z_u); Z_v^-1
    # carries its (right) perturbation on the left, in frame l.
    S_C = (
        _congruence(Ad_Zu, S_u + S_A)
        + _congruence(adjoint(ZuA, dim), S_v)
        + _congruence(adjoint(ZuAZv, dim), S_B)
    )
    xi = pose_log(C, dim)
    sol = np.linalg.solve(S_C, xi[..., None])[..., 0]
    return np.einsum("...i,...i->...", xi, sol)


def _segment(cum: np.ndarray, position: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """World-frame covariance of the odometry between vertices x and y of one chain."""
    forward = (position[y] >= position[x])[:, None, None]
    return np.where(forward, cum[y] - cum[x], cum[x] - cum[y])


def _max_independent_set(
    keep: np.ndarray, conflicts: np.ndarray, support: np.ndarray, exact_max: int
) -> np.ndarray:
    """Largest subset of `keep` with no conflict pair: exact per small component, greedy else."""
    from scipy.sparse import coo_matrix  # here: `optimize` without PCM never needs it
    from scipy.sparse.csgraph import connected_components

    keep = keep.copy()
    if not len(conflicts):
        return keep
    n = len(keep)
    adj = coo_matrix((np.ones(len(conflicts)), (conflicts[:, 0], conflicts[:, 1])), shape=(n, n))
    adj = (adj + adj.T).tocsr()
    involved = np.unique(conflicts)
    _, label = connected_components(adj[involved][:, involved], directed=False)
    # Each component's dense conflict matrix from the conflict pairs grouped by component
    # (one sort), not by slicing the sparse matrix per component (sphere2500 at 80 % wrong:
    # 2,000 components, 1.7 s of slicing).
    comp_of = np.full(n, -1)
    comp_of[involved] = label
    pair_comp = comp_of[conflicts[:, 0]]
    by_comp = np.argsort(pair_comp, kind="stable")
    bounds = np.searchsorted(pair_comp[by_comp], np.arange(label.max() + 2))
    members = np.argsort(label, kind="stable")
    node_bounds = np.searchsorted(label[members], np.arange(label.max() + 2))
    for comp in range(label.max() + 1):
        nodes = involved[members[node_bounds[comp] : node_bounds[comp + 1]]]
        pc = conflicts[by_comp[bounds[comp] : bounds[comp + 1]]]
        u, v = np.searchsorted(nodes, pc[:, 0]), np.searchsorted(nodes, pc[:, 1])
        sub = np.zeros((len(nodes), len(nodes)), dtype=bool)
        sub[u, v] = True
        sub[v, u] = True
        chosen = (
            _exact_mis(sub, support[nodes])
            if len(nodes) <= exact_max
            else _greedy_mis(sub, support[nodes])
        )
        keep[nodes[~chosen]] = False
    return keep


def _greedy_mis(adj: np.ndarray, support: np.ndarray) -> np.ndarray:
    alive = np.ones(len(adj), dtype=bool)
    deg = adj.sum(axis=1).astype(np.int64)
    while True:
        live_deg = np.where(alive, deg, -1)
        if live_deg.max() <= 0:
            return alive
        worst = np.flatnonzero(live_deg == live_deg.max())
        drop = worst[np.argmin(support[worst])]
        alive[drop] = False
        deg -= adj[drop].astype(np.int64)


def _exact_mis(adj: np.ndarray, support: np.ndarray) -> np.ndarray:
    """Maximum independent set by branch and bound (largest size, then most support)."""
    n = len(adj)
    nbr = [int(sum(1 << j for j in np.flatnonzero(adj[i]))) for i in range(n)]
    best = [0, -1, 0]  # size, support, mask

    def weight(mask: int) -> int:
        return int(sum(support[i] for i in range(n) if mask >> i & 1))

    def rec(cand: int, chosen: int, size: int) -> None:
        if size + bin(cand).count("1") < best[0]:
            return
        if cand == 0:
            w = weight(chosen)
            if size > best[0] or (size == best[0] and w > best[1]):
                best[:] = [size, w, chosen]
            return
        # Branch on the candidate with most conflicts among the candidates.
        v = max((i for i in range(n) if cand >> i & 1), key=lambda i: bin(nbr[i] & cand).count("1"))
        if nbr[v] & cand == 0:
            rec(cand & ~(1 << v), chosen | (1 << v), size + 1)
            return
        rec(cand & ~(1 << v) & ~nbr[v], chosen | (1 << v), size + 1)
        rec(cand & ~(1 << v), chosen, size)

    rec((1 << n) - 1, 0, 0)
    return np.array([bool(best[2] >> i & 1) for i in range(n)])


def pcm_max_clique(
    graph: PoseGraph, window: int = 100, confidence: float = 0.99
) -> tuple[np.ndarray, int]:
    """Classic PCM (Mangelson et al. 2018) as a baseline: the loops of a maximum clique of the
    pairwise-consistency graph, nothing else (no clusters, no residual check).

    Pairs are tested as in `pcm_filter` (cycle through the odometry, propagated covariance,
    chi2(d) at `confidence`) for every loop pair whose odometry segments are both at most
    `window` steps long; longer pairs count as consistent, which is what the original's test
    of all pairs finds for them (O(L^2): 26 million pairs for 7,000 loops, minutes in numpy,
    and over segments of hundreds of steps the propagated covariance admits nearly anything).
    The maximum clique of the consistency graph is the maximum independent set of the graph
    of inconsistent pairs: exact per small component, greedy above (`_max_independent_set`).

    Returns:
        (M,) accepted edges (all non-loops and the clique's loops), and the number of pairs
        tested.
    """
    dim = graph.dim
    d = tangent_dim(dim)
    loops = np.flatnonzero(graph.kind_mask("loop"))
    accepted = ~graph.kind_mask("loop")
    if len(loops) == 0:
        return accepted, 0
    chain, position = graph.odometry_chains()
    P, cum = _chain_frames(graph, chain, position)
    a, b, Z, Sigma = _oriented_loops(graph, loops, chain, position)
    pairs = _local_pairs(chain[a], chain[b], position[a], position[b], window)
    n = len(loops)
    ok = [np.zeros(0, dtype=bool)]
    for lo in range(0, len(pairs), 200_000):
        u, v = pairs[lo : lo + 200_000, 0], pairs[lo : lo + 200_000, 1]
        d2 = _cycle_mahalanobis(
            dim, P, cum, position, a[u], b[u], a[v], b[v], Z[u], Z[v], Sigma[u], Sigma[v]
        )
        ok.append(d2 <= chi2_ppf(confidence, d))
    consistent = np.concatenate(ok)
    support = np.bincount(pairs[consistent].ravel(), minlength=n) if len(pairs) else np.zeros(n)
    keep = _max_independent_set(np.ones(n, dtype=bool), pairs[~consistent], support, 20)
    accepted[loops[keep]] = True
    return accepted, len(pairs)
