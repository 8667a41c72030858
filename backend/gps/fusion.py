"""GPS fused into the pose graph: GPS factors at the keyframes, the receiver clock offset
searched around a first alignment, Huber-weighted fixes, the map frame to ENU estimated."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Protocol, TypeVar

import numpy as np

from backend.gps.align import GPS_ALIGN_MODES, GpsAlignMode, align_gps
from backend.gps.readers import GpsFixes
from backend.graph.gtsam_convert import (
    gps_positions_w,
)
from backend.graph.optimize import InitKind, OptimizeConfig, OptimizeResult, RobustKind, optimize
from backend.graph.posegraph import (
    GPS_HUBER_K,
    GpsFactors,
    PoseGraph,
)
from fabslam.core.errors import ConfigError, GraphError
from fabslam.core.geometry import transform_points

logger = logging.getLogger(__name__)

# Clock-offset refinement: parabolic steps until the vertex moves less than OFFSET_TOL_S, far
# below what 1 Hz fixes resolve.
PARABOLA_ITERATIONS = 8
OFFSET_TOL_S = 0.005


@dataclass(frozen=True)
class GpsFusionConfig:
    """Settings of `fuse_gps`.

    Attributes:
        robust: handling of wrong loop closures before the GPS is fused (`OptimizeConfig`).
        init: initial guess of that loop-closure optimisation.
        sigma_m: 1-sigma position noise of a fix (m, isotropic) when the fixes carry none.
        huber_k: Huber threshold of the GPS factors in sigmas of the 3-D residual norm
            (multipath outliers, jumps).
        align_mode: mode of the first alignment (`backend.gps.align.align_gps`): "2d" or "3d".
        offset_window_s: half-width of the clock-offset search around the first alignment (s).
        offset_step_s: grid step of the coarse offset search (s); successive parabolic
            interpolation refines the best grid value.
        max_iters: LM iteration limit of each fused optimisation.
    """

    robust: RobustKind = "pcm"
    init: InitKind = "chordal"
    sigma_m: float = 1.0
    huber_k: float = GPS_HUBER_K
    align_mode: GpsAlignMode = "2d"
    offset_window_s: float = 1.0
    offset_step_s: float = 0.25
    max_iters: int = 100

    def __post_init__(self) -> None:
        OptimizeConfig(robust=self.robust, init=self.init, max_iters=self.max_iters)
        for name in ("sigma_m", "huber_k", "offset_step_s"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"GpsFusionConfig: {name} must be positive")
        if not self.offset_window_s >= 0:
            raise ConfigError("GpsFusionConfig: offset_window_s must be non-negative")
        if self.align_mode not in GPS_ALIGN_MODES:
            raise ConfigError(
                f"GpsFusionConfig: align_mode must be 2d or 3d, found {self.align_mode!r}"
            )


@dataclass(frozen=True)
class GpsFusionResult(OptimizeResult):
    """`OptimizeResult` of the fused graph, with what the GPS fusion estimated.

    The costs, iterations and time are those of the final fused optimisation (`time_s` covers
    the whole fusion); `rejected_edge_ids` are the loops rejected before fusing; `T_enu_w` is
    the estimated pose of the map frame in the GPS's ENU frame.

    Attributes:
        clock_shift_s: estimated keyframe time minus receiver time (s): a fix stamped t
            belongs to keyframe time t + clock_shift_s.
        offset_s: the same relative to starting both logs together (the convention of
            `backend.gps.align.GpsAlignment.offset_s`).
        initial_alignment: the alignment of the loop-closed trajectory that started the search.
        n_fixes: fixes inside the keyframes' time span that became factors.
        n_downweighted: of those, fixes whose final residual is beyond the Huber threshold
            (outliers or multipath: they count linearly, not quadratically).
        gps_rmse_m: RMS of the final 3-D residuals of the other fixes (the inliers, m).
        offsets_searched: (K, 2) clock shifts tried (s) and the final cost at each.
    """

    clock_shift_s: float = 0.0
    offset_s: float = 0.0
    initial_alignment: object = None
    n_fixes: int = 0
    n_downweighted: int = 0
    gps_rmse_m: float = float("nan")
    offsets_searched: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))


def fuse_gps(
    graph: PoseGraph, fixes: GpsFixes, config: GpsFusionConfig | None = None,
    offsets: np.ndarray | None = None,
) -> GpsFusionResult:
    """Fuse GPS fixes into a pose graph, estimating the GPS frame and the receiver clock offset.

    1. The loop closures are judged without GPS (`optimize` with `config.robust`), so that a
       wrong loop cannot hide behind GPS noise and GPS cannot hide a wrong loop.
    2. The loop-closed trajectory is aligned to the fixes (`backend.gps.align.align_gps`): a first
       clock shift and T_enu_w.
    3. For each clock shift on a grid around it, and then in a parabolic refinement of the
       best grid value, the graph with one Huber-robust GPS factor per fix (interpolated
       between the keyframes around it) and the free variable T_enu_w is optimised from the
       loop-closed estimate; the shift with the lowest final cost wins. Only fixes inside the
       keyframes' span at every shift tried are used, so that the costs compare the same
       fixes. Gaps in the GPS (dropouts) simply leave keyframes without GPS factors.

    Args:
        graph: a single-session 3-D pose graph with vertex times `t` (keyframe clock, s).
        fixes: GPS fixes in a local ENU frame (receiver clock); their `sigma_m` when present,
            else `config.sigma_m`.
        config: settings.
        offsets: candidate clock offsets of the first alignment (`align_gps`'s, relative to
            starting both logs together), or None for its default (+-2 s): a session that
            starts inside a longer log needs `backend.gps.sessions.covering_offsets`.

    Returns:
        The fused result (`GpsFusionResult`: an `OptimizeResult` with T_enu_w, the clock shift
        and GPS residual statistics).

    Raises:
        GraphError: no vertex times, not 3-D, several sessions, too few fixes in the span.
        GpsError: the first alignment failed (no overlap in time, straight-line trajectory).
        OptimizationDivergedError: an optimisation diverged.
    """

    config = config or GpsFusionConfig()
    t0 = time.perf_counter()
    if graph.dim != 3 or graph.t is None:
        raise GraphError("fuse_gps needs a 3-D pose graph with vertex times")
    if len(np.unique(graph.sessions)) > 1:
        raise GraphError("fuse_gps: GPS fixes belong to one session; give its subgraph")
    base = graph.with_gps(graph.t, None) if graph.gps is not None else graph
    loops = optimize(base, OptimizeConfig(robust=config.robust, init=config.init))
    closed = loops.graph
    t_closed = closed.t
    assert t_closed is not None  # optimize keeps the vertex times checked above
    order = np.argsort(t_closed, kind="stable")
    t_kf = t_closed[order]
    if np.any(np.diff(t_kf) <= 0):
        raise GraphError("fuse_gps: vertex times must be distinct")
    alignment = align_gps(t_kf, closed.T_w_x[order, :3, 3], fixes, mode=config.align_mode,
                          offsets=offsets)
    shift0 = alignment.clock_shift_s
    w = config.offset_window_s
    t_in, p_in, sigma_in = fixes_in_window(fixes, t_kf[0], t_kf[-1], shift0, config,
                                           "fuse_gps")
    params = OptimizeConfig(init="file", max_iters=config.max_iters)

    def gps_at(shift: float) -> GpsFactors:
        return GpsFactors(t_in, p_in, sigma_in, shift, config.huber_k)

    def fit(shift: float, nearest: OptimizeResult | None) -> OptimizeResult:
        # Warm start from the nearest shift tried: LM then needs two or three iterations.
        start = closed if nearest is None else closed.with_poses(nearest.graph.T_w_x)
        return optimize(start.with_gps(t_closed, gps_at(shift)), params)

    shift, tried = search_clock_shift(fit, shift0, w, config.offset_step_s)
    result = tried[shift]
    fix, p_w = gps_positions_w(closed.with_gps(t_closed, gps_at(shift)), result.graph.T_w_x)
    assert result.T_enu_w is not None  # estimated whenever the graph has GPS factors
    res = np.linalg.norm(transform_points(result.T_enu_w, p_w) - p_in[fix], axis=1)
    inlier, rmse = inlier_rms(res, sigma_in[fix], config.huber_k)
    searched = np.array(sorted((s, r.final_error) for s, r in tried.items()))
    logger.info(
        "GPS fusion: clock shift %.3f s (alignment %.3f s), %d fixes, inlier RMS %.3f m",
        shift,
        shift0,
        len(fix),
        rmse,
    )
    return GpsFusionResult(
        graph=result.graph,
        initial_error=result.initial_error,
        final_error=result.final_error,
        iterations=result.iterations,
        converged=result.converged,
        rejected_edge_ids=loops.rejected_edge_ids,
        time_s=time.perf_counter() - t0,
        T_enu_w=result.T_enu_w,
        clock_shift_s=shift,
        offset_s=alignment.offset_s + (shift - shift0),
        initial_alignment=alignment,
        n_fixes=len(fix),
        n_downweighted=int(np.sum(~inlier)),
        gps_rmse_m=rmse,
        offsets_searched=searched,
    )


def fixes_in_window(
    fixes: GpsFixes, t_first: float, t_last: float, shift0: float, config: GpsFusionConfig,
    where: str,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The fixes inside the keyframes' time span [t_first, t_last] (keyframe clock, s) for
    every clock shift the search may try (within `config.offset_window_s` of `shift0`), as
    (t, p_gps, sigma_m): each fix's own sigma, else `config.sigma_m`.

    Raises:
        GraphError: fewer than 3 such fixes (the message starts with `where`).
    """
    w = config.offset_window_s
    inside = (fixes.t + shift0 - w >= t_first) & (fixes.t + shift0 + w <= t_last)
    if inside.sum() < 3:
        raise GraphError(
            f"{where}: only {int(inside.sum())} GPS fixes fall inside the keyframes' time span "
            f"for every clock shift within {w} s of {shift0:.3f} s"
        )
    sigma = fixes.sigma_m if fixes.sigma_m is not None else np.full(len(fixes), config.sigma_m)
    return fixes.t[inside], fixes.p_gps[inside], sigma[inside]


def inlier_rms(residuals_m: np.ndarray, sigma_m: np.ndarray,
               huber_k: float) -> tuple[np.ndarray, float]:
    """Fixes within the Huber threshold (`huber_k` sigma) and the RMS of their 3-D residuals
    (m; NaN when none is)."""
    inlier = residuals_m <= huber_k * sigma_m
    rmse = float(np.sqrt(np.mean(residuals_m[inlier] ** 2))) if inlier.any() else float("nan")
    return inlier, rmse


class _Costed(Protocol):
    """A fused optimisation's outcome, as the clock search compares them."""

    @property
    def final_error(self) -> float: ...


_R = TypeVar("_R", bound=_Costed)


def search_clock_shift(
    fit: Callable[[float, _R | None], _R], shift0: float, window_s: float, step_s: float,
) -> tuple[float, dict[float, _R]]:
    """The clock shift whose fused optimisation ends at the lowest cost.

    Every shift on the grid shift0 + k step_s within `window_s` of shift0 is fitted, then the
    best is refined by successive parabolic interpolation (`_parabolic_refine`).

    Args:
        fit: the fused optimisation at a shift (s), given the result of the nearest shift
            tried so far (a warm start), or None for the first.
        shift0: the first alignment's clock shift (s).
        window_s: half-width of the grid (s).
        step_s: its step (s).

    Returns:
        The best shift (s) and every shift tried with its result.
    """
    tried: dict[float, _R] = {}

    def fused(shift: float) -> _R:
        if shift not in tried:
            nearest = tried[min(tried, key=lambda s: abs(s - shift))] if tried else None
            tried[shift] = fit(shift, nearest)
        return tried[shift]

    n_grid = int(np.floor(window_s / step_s + 1e-9))
    for s in shift0 + step_s * np.arange(-n_grid, n_grid + 1):
        fused(float(s))
    _parabolic_refine(lambda s: fused(s).final_error, tried)
    return min(tried, key=lambda s: tried[s].final_error), tried


def _parabolic_refine(f: Callable[[float], float], tried: Mapping[float, _Costed]) -> None:
    """Successive parabolic interpolation of the minimum of f over the shifts in `tried`
    (which `f` extends): the parabola through the best shift and its two neighbours, until
    its vertex is within `OFFSET_TOL_S` of a shift tried or the best lies at an end."""
    for _ in range(PARABOLA_ITERATIONS):
        shifts = np.array(sorted(tried))
        costs = np.array([tried[s].final_error for s in shifts])
        k = int(np.argmin(costs))
        if k == 0 or k == len(shifts) - 1:
            return
        x, y = shifts[k - 1 : k + 2], costs[k - 1 : k + 2]
        denom = (x[0] - x[1]) * (x[0] - x[2]) * (x[1] - x[2])
        a = (x[2] * (y[1] - y[0]) + x[1] * (y[0] - y[2]) + x[0] * (y[2] - y[1])) / denom
        b = (x[2] ** 2 * (y[0] - y[1]) + x[1] ** 2 * (y[2] - y[0]) + x[0] ** 2 * (y[1] - y[2]))
        if not a > 0:
            return
        vertex = float(np.clip(b / denom / (-2.0 * a), x[0], x[2]))
        if np.min(np.abs(shifts - vertex)) < OFFSET_TOL_S:
            return
        f(vertex)
