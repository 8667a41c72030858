"""The initial estimate of a batch optimisation: the file poses, odometry chaining or the
chordal relaxation, or automatically the one with the lowest cost (`choose_start`)."""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import gtsam
import numpy as np

from backend.graph.gtsam_convert import (
    T_ENU_W_KEY,
    FactorIndex,
    build_factor_graph,
    build_values,
    component_roots,
    extract_poses,
    initial_T_enu_w,
    pose3,
)
from backend.graph.optimize.lm import _problem_error
from backend.graph.optimize.records import INIT_CHOICES, InitKind
from backend.graph.posegraph import PoseGraph, edge_costs, odometry_chained
from fabslam.core.errors import ConfigError, GraphError

logger = logging.getLogger(__name__)

# Poses closer than this (m, and rotation-matrix entries) are one start: rounding of the same
# compositions in another order (gtsam's walk over CSAIL's and kitti_00's edges and our
# chaining agree to 1e-13 and 4e-12), far below any measurement (sigmas >= 1e-6, MAX_INFORMATION).
SAME_POSE_ATOL = 1e-9


@dataclass(frozen=True)
class Start:
    """The initial estimate chosen by `choose_start`.

    Attributes:
        values: gtsam.Values of every vertex (and T_enu_w with GPS).
        used: "file", "odometry" or "chordal".
        errors: candidate -> Gaussian cost (0.5 chi2 over the graph's edges, no kernels, no
            gauge or GPS) of that start; only the candidates evaluated.
        notes: why a candidate was not available (e.g. chordal failed on a disconnected graph).
        optimizer: an LM optimizer on `fg` from `values` already built, when the cost of the
            start used was LM's own initial error (`choose_start`'s `lm`), else None.
        T_w_x_odometry: (N, 4, 4) the odometry start's poses when they were computed (for
            the Cauchy restart from the odometry), else None.
    """

    values: gtsam.Values
    used: str
    errors: dict[str, float]
    notes: tuple[str, ...] = ()
    optimizer: Any = None
    T_w_x_odometry: np.ndarray | None = None


def choose_start(
    graph: PoseGraph,
    mode: str,
    fg: gtsam.NonlinearFactorGraph,
    index: FactorIndex,
    extra: dict[str, gtsam.Values] | None = None,
    file_values: gtsam.Values | None = None,
    forced_cost: bool = True,
    lm: Callable[[gtsam.Values], Any] | None = None,
) -> Start:
    """The initial estimate for `fg` (built from `graph` with `index`).

    "auto" evaluates the file poses, odometry chaining and the chordal relaxation (gtsam lago
    for 2-D, InitializePose3 for 3-D) and starts from the one with the lowest cost. The costs
    of the file and odometry poses are computed in numpy (`edge_costs`), so only the chosen
    start is turned into gtsam values; the chordal start, gtsam values already, is costed on
    `fg` itself when that holds just the graph's Gaussian edges and the gauge. Why the lowest
    cost: the chordal start is a global estimate, the file and odometry starts are local; a
    start with a lower cost is closer to the optimum's basin on every shared benchmark graph
    (benchmarks/posegraph.py measures the final error from each start beside it), and a file
    that is already optimised keeps its own poses. When the chordal relaxation fails (e.g. a
    graph the initialiser cannot handle) the remaining candidates are used and the failure is
    noted. A forced chordal start that cannot be made (a disconnected graph) is a
    `GraphError`: the user asked for it, and the message names the parts and the other
    starts. `extra` adds candidates (name -> values of every vertex), e.g. the Cauchy
    estimate of the PCM residual rounds. `file_values`: the graph's own poses as values keyed
    by `index.keys` when gtsam has built them already (`FileFactors.values`): the file start
    is then costed on `fg` and not built again. `forced_cost` False: a forced start is not
    costed (`errors` empty), for a caller that takes its cost from the optimiser's own
    initial error instead. `lm`: builds the LM optimizer on `fg` from given values; with it
    the chordal start of "auto" is costed by that optimizer's own initial error (gtsam's
    ``fg.error`` of the same values, so the same number), and the optimizer is returned in
    `Start.optimizer` when that start is used, not built again (the chordal start is the
    one used on every shared benchmark graph; otherwise it was one more graph error).
    """
    if mode not in INIT_CHOICES:
        raise ConfigError(f"init must be one of {INIT_CHOICES}, found {mode!r}")
    notes: list[str] = []
    errors: dict[str, float] = {}
    poses: dict[str, np.ndarray] = {}
    chordal_values = None
    built: dict[str, Any] = {}  # candidate -> LM optimizer from it (`lm`)
    in_gtsam = _costs_in_gtsam(graph, index)
    # The candidates that are gtsam values already (costed on `fg` when `in_gtsam`).
    ready: dict[str, gtsam.Values] = {} if file_values is None else {"file": file_values}
    want = ("file", "odometry", "chordal") if mode == "auto" else (mode,)
    costed = mode == "auto" or forced_cost
    for cand in want:
        if cand == "chordal":
            try:
                chordal_values = _chordal(graph, fg, index)
            except GraphError as exc:
                if mode != "auto":
                    raise
                notes.append(f"chordal start skipped: {exc}; started from the best other start")
                # Not a warning: the automatic choice has other starts. gtsam's message runs
                # over many lines (its first paragraph says what failed, the rest where to
                # read about it): one line of it here, the report's notes keep it whole.
                logger.info("chordal start skipped: %s; started from the best other start",
                            " ".join(str(exc).split("\n\n")[0].split()))
                continue
            ready[cand] = chordal_values
            if not costed:
                continue
            if in_gtsam:
                total = None
                if lm is not None and mode == "auto":
                    try:
                        built[cand] = lm(chordal_values)
                        total = built[cand].error()
                    except RuntimeError:  # costed below; LM's own run reports the failure
                        built.pop(cand, None)
                errors[cand] = _problem_error(fg, index, chordal_values, total)
                continue
            poses[cand] = extract_poses(graph, chordal_values, index.keys)
        elif cand == "odometry":
            if not graph.kind_mask("odometry").any():
                notes.append("odometry start: the graph has no odometry edges")
                continue
            poses[cand], steps = odometry_chained(graph)
            if "file" in ready and np.allclose(poses[cand], graph.T_w_x, rtol=0.0,
                                               atol=SAME_POSE_ATOL):
                # The file's poses are the odometry chained (a file without vertices whose
                # walk over the edges places each vertex by its odometry edge: CSAIL,
                # kitti_00): gtsam's values of them are this start, not built again, and
                # their cost is this start's (CSAIL: the two agreed to 4e-17 relative).
                ready[cand] = ready["file"]
                if "file" in errors:
                    errors[cand] = errors["file"]
                    continue
            if costed:
                # The composed steps hold at these poses (`odometry_chained`: their cost is
                # rounding, <= 1.2e-20 in all on the shared graphs): only the other edges
                # are costed (kitti_00: 137 of 4,677; manhattan 2,099 of 5,598).
                rest = np.ones(graph.n_edges, dtype=bool)
                rest[steps] = False
                errors[cand] = float(np.sum(edge_costs(graph, poses[cand], np.flatnonzero(rest))))
            continue
        else:
            poses[cand] = graph.T_w_x
            if cand in ready and in_gtsam and costed:
                errors[cand] = _problem_error(fg, index, ready[cand])
                continue
        if costed:
            errors[cand] = float(np.sum(edge_costs(graph, poses[cand])))
    if not costed and (mode in ready or mode in poses):
        # A forced start that exists: its cost is the optimiser's initial error.
        values = (ready[mode] if mode in ready
                  else build_values(graph, poses[mode], keys=index.keys))
        if graph.gps is not None:
            T_w_x = poses[mode] if mode in poses else extract_poses(graph, values, index.keys)
            values.insert(T_ENU_W_KEY, pose3(initial_T_enu_w(graph, T_w_x)))
        return Start(values, mode, errors, tuple(notes))
    extra_values = dict(extra or {})
    for cand, vals in extra_values.items():
        poses[cand] = extract_poses(graph, vals, index.keys)
        errors[cand] = float(np.sum(edge_costs(graph, poses[cand])))
    if not errors:
        poses["file"] = graph.T_w_x
        errors["file"] = float(np.sum(edge_costs(graph, graph.T_w_x)))
    finite = {c: e for c, e in errors.items() if math.isfinite(e)}
    used = min(finite, key=lambda c: finite[c]) if finite else next(iter(errors))
    values = ready[used] if used in ready else build_values(graph, poses[used], keys=index.keys)
    optimizer = built.get(used)
    if graph.gps is not None:
        values.insert(T_ENU_W_KEY, pose3(initial_T_enu_w(graph, poses[used])))
        optimizer = None  # built without T_enu_w (never: a graph with GPS is not `in_gtsam`)
    if mode == "auto":
        logger.info(
            "start: %s (cost %s)",
            used,
            ", ".join(f"{c} {e:.6g}" for c, e in errors.items()),
        )
    return Start(values, used, errors, tuple(notes), optimizer, poses.get("odometry"))


def _costs_in_gtsam(graph: PoseGraph, index: FactorIndex) -> bool:
    """The factor graph of `index` holds each of the graph's edges once, Gaussian, plus the
    gauge and nothing else: its error without the gauge is the candidates' cost (the same
    0.5 chi2 as `edge_costs`, to rounding), without turning values back into poses."""
    return index.plain and len(index.edge_rows) == graph.n_edges + len(index.gauge) and bool(
        np.array_equal(index.edge_rows[: graph.n_edges], np.arange(graph.n_edges)))


def initial_values(graph: PoseGraph, mode: InitKind) -> gtsam.Values:
    """Initial estimate as gtsam.Values.

    Args:
        graph: the pose graph.
        mode: "auto" (the lowest-cost of the others: `choose_start`), "file" (graph.T_w_x),
            "odometry" (compose the odometry edges along each chain from the chain's first
            pose) or "chordal" (gtsam lago / InitializePose3 on the pose factors: the graph's
            edges and gauge).

    Returns:
        Values for every vertex (and T_enu_w when the graph has GPS factors), keyed by
        `vertex_keys`.
    """
    fg, index = build_factor_graph(graph, with_gps=False)
    return choose_start(graph, mode, fg, index).values


def _chordal(
    graph: PoseGraph, fg: gtsam.NonlinearFactorGraph | None, index: FactorIndex
) -> gtsam.Values:
    """Chordal relaxation (gtsam lago for 2-D, InitializePose3 for 3-D) on the pose factors.

    `fg` goes to the initialiser as it is when it holds only Gaussian pose factors (and, for
    lago, only diagonal noise models, as gtsam's "smart" noise models are for a diagonal
    information matrix); otherwise the pose factors are rebuilt from the graph's arrays
    without kernels and GPS factors, 2-D ones with the diagonal of their covariance.
    """
    planar = graph.dim == 2
    _require_connected(graph, index.roots)
    info = graph.information
    diagonal = bool(np.all(info == np.einsum("mii->mi", info)[:, :, None] * np.eye(info.shape[-1])))
    if fg is None or not index.plain or (planar and not diagonal):
        fg, _ = build_factor_graph(
            graph, with_gps=False, diagonal=planar and not diagonal, keys=index.keys,
            roots=index.roots,
        )
    try:
        return _relax(fg, planar)
    except (RuntimeError, IndexError, ValueError) as exc:
        # gtsam's initialisers raise std::out_of_range ("map::at", IndexError here) on graphs
        # they cannot relax, e.g. one without a spanning tree from the anchor.
        first = exc
    # InitializePose3 also refuses well-posed graphs whose information spans many decades (the
    # demo map: odometry rotation information up to 1e8 beside loop closures near 1e2;
    # "Indeterminate linear system" in its position step): the relaxation with unit
    # information (the unweighted chordal relaxation) is still a global start, and the
    # automatic choice compares it by its cost under the true information like any other.
    unit = replace(graph, information=np.broadcast_to(
        np.eye(info.shape[-1]), info.shape).copy())
    fg_unit, _ = build_factor_graph(unit, with_gps=False, keys=index.keys, roots=index.roots)
    try:
        values = _relax(fg_unit, planar)
    except (RuntimeError, IndexError, ValueError):
        raise GraphError(
            f"chordal initialisation failed ({type(first).__name__}: {first})") from first
    logger.info("chordal relaxation with the graph's information failed (%s); used unit "
                "information", " ".join(str(first).split("\n\n")[0].split()))
    return values


def _relax(fg: gtsam.NonlinearFactorGraph, planar: bool) -> gtsam.Values:
    """gtsam's chordal relaxation of `fg`: lago in 2-D, InitializePose3 in 3-D."""
    if planar:
        return gtsam.lago.initialize(fg)
    return gtsam.InitializePose3.initialize(fg)


def _require_connected(graph: PoseGraph, roots: np.ndarray | None = None) -> None:
    """Chordal relaxation solves for all rotations at once: it needs one connected graph
    (gtsam's lago used to fail with `IndexError: map::at` on a disconnected one).

    Args:
        graph: the pose graph.
        roots: `component_roots(graph)` when known (`FactorIndex.roots`).

    Raises:
        GraphError: the edges leave the vertices in more than one part.
    """
    if roots is None:
        roots = component_roots(graph)
    if len(roots) > 1:
        # roots are the first vertex of each part, increasing: roots[1] is the first vertex
        # outside the part of vertex 0.
        raise GraphError(
            f"chordal initialisation needs a connected graph; the edges leave "
            f"{graph.n_vertices} vertices in {len(roots)} parts (vertex {graph.key(0)} and "
            f"vertex {graph.key(int(roots[1]))} are not linked): use --init file or --init "
            "odometry"
        )
