"""GPS fused into a monocular run's Sim(3) graph: the fixes set the metric scale.

A monocular VO knows its trajectory up to a scale that drifts. `fuse_gps_sim3` mirrors the
stereo path (`backend.gps.fusion.fuse_gps`) with the scale as one more unknown:

1. the loop closures are judged without GPS (`optimize_sim3`'s chi2 test), so that GPS cannot
   hide a wrong loop;
2. the keyframes' positions are aligned to the fixes by a robust *similarity*
   (`align_gps(..., with_scale=True)`): the first clock shift, T_enu_w and the metres per VO
   unit;
3. the graph is rescaled to metres (`metric_sim_graph`: its priors then hold pose but hardly
   scale) and, for each clock shift on a grid around the first and a parabolic refinement
   of the best, optimised with one Huber-robust GPS factor per fix on the interpolated
   keyframe positions and T_enu_w free (`optimize_sim3_gps`); the lowest final cost wins.
   Every keyframe keeps its own scale, so the scale may drift between fixes and the fixes
   pull it back.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

from backend.gps.align import GpsAlignment, align_gps
from backend.gps.fusion import GpsFusionConfig, fixes_in_window, inlier_rms, search_clock_shift
from backend.gps.readers import GpsFixes
from backend.graph.posegraph import GpsFactors
from backend.graph.sim3graph import (
    SimGpsOptimizeResult,
    SimOptimizeConfig,
    SimPoseGraph,
    optimize_sim3,
    optimize_sim3_gps,
)
from fabslam.core.errors import GpsError, GraphError

logger = logging.getLogger(__name__)

# Information (1 / sigma^2) of log-scale in the priors of a rescaled graph: sigma 1 (a factor
# e), the weak gauge's one unit (`fabslam.app.loopclosing.WEAK_GAUGE_INFORMATION`). The
# similarity alignment has already set the scale to a few per cent; tens of fixes at ~1 m
# over a drive of hundreds of metres pin it ~100 times tighter, so the prior only keeps a
# segment without fixes determinate.
PRIOR_SCALE_INFORMATION = 1.0

# Two checks that a log follows the trajectory (and is not another drive's, or aligned at a
# wrong clock offset), since a similarity can always be fitted:
# - before fusing, the best similarity alignment's inlier RMS residual over the fixes' own
#   spread (RMS horizontal distance from their centroid) must stay below this. Measured on
#   town seed 13 (monocular VO, no loops, 1 m GPS): 0.039 over 300 frames, 0.10 over 500 (the
#   VO's drift, 2.7 m after Sim(3), over a 31 m spread); fixes of a random walk beside the same
#   drive 0.75-0.93; town seed 11, whose log starts with a 9 s dropout so that the +-2 s
#   search misses its clock, 0.47-0.50; the same log in reverse order 0.22 (passes). 0.3:
#   three times the largest honest value.
MAX_RESIDUAL_SPREAD_RATIO = 0.3
# - after fusing, at most this share of the fixes may end beyond the Huber threshold (2.8
#   sigma, the 95 % quantile of an honest fix's 3-D residual). Measured on town seed 13, 300
#   frames: 4 of 27 (the log's 2 m vertical noise against the 1 m isotropic sigma), the
#   reversed log 13 of 27 (passes), a random walk 27 of 27.
MAX_DOWNWEIGHTED_SHARE = 0.5


@dataclass(frozen=True)
class SimGpsFusionResult:
    """What `fuse_gps_sim3` estimated.

    Attributes:
        graph: the fused Sim(3) graph in metres (map frame w: the first keyframe's camera
            frame), rejected loops removed; its `scales` are metres per VO unit per keyframe.
        T_enu_w: (4, 4) rigid pose of w in the GPS's ENU frame.
        rejected_edge_ids: loops rejected before fusing (the Sim(3) chi2 test).
        rejected_reasons: rejected edge id -> why.
        clock_shift_s: keyframe time minus receiver time (s), as `GpsFusionResult`.
        offset_s: the same relative to starting both logs together.
        initial_alignment: the similarity alignment of the loop-closed trajectory that
            started the search (`GpsAlignment.scale`: its metres per VO unit).
        n_fixes: fixes inside the keyframes' span that became factors.
        n_downweighted: of those, fixes beyond the Huber threshold at the result.
        gps_rmse_m: RMS of the other fixes' final 3-D residuals (m).
        offsets_searched: (K, 2) clock shifts tried (s) and the final cost at each.
        final_error: gtsam error (0.5 chi2) of the chosen shift's optimisation.
        iterations: its LM iterations.
        time_s: wall time of the whole fusion (s).
    """

    graph: SimPoseGraph
    T_enu_w: np.ndarray
    rejected_edge_ids: tuple[int, ...]
    rejected_reasons: dict[int, str]
    clock_shift_s: float
    offset_s: float
    initial_alignment: GpsAlignment
    n_fixes: int
    n_downweighted: int
    gps_rmse_m: float
    offsets_searched: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    final_error: float = float("nan")
    iterations: int = 0
    time_s: float = 0.0


def metric_sim_graph(graph: SimPoseGraph, scale: float,
                     prior_scale_information: float = PRIOR_SCALE_INFORMATION) -> SimPoseGraph:
    """The graph with its map frame's unit multiplied by `scale` (VO units -> metres).

    Vertices become diag(s, s, s, 1) S_w_x; relative edges are unchanged (a similarity of
    the map frame cancels in S_a^-1 S_b); priors hold their vertex's new similarity, with
    their rotation and translation information as before and `prior_scale_information` on
    log-scale (the fixes, not the gauge, set the scale).

    Raises:
        GraphError: scale not finite and positive.
    """
    if not (np.isfinite(scale) and scale > 0):
        raise GraphError(f"metric_sim_graph: scale must be finite and positive, found {scale}")
    S = graph.S_w_x.copy()
    S[:, :3, :] *= scale
    prior = np.flatnonzero(graph.kind_mask("prior"))
    S_a_b = graph.S_a_b.copy()
    S_a_b[prior] = S[graph.edge_a[prior]]
    info = graph.information.copy()
    info[prior, 6, :] = 0.0
    info[prior, :, 6] = 0.0
    info[prior, 6, 6] = prior_scale_information
    return graph._replace(S_w_x=S, S_a_b=S_a_b, information=info)


def fuse_gps_sim3(
    graph: SimPoseGraph, fixes: GpsFixes, config: GpsFusionConfig | None = None,
    sim_config: SimOptimizeConfig | None = None, offsets: np.ndarray | None = None,
) -> SimGpsFusionResult:
    """Fuse GPS fixes into a monocular Sim(3) graph: metric scale, GPS frame, clock offset.

    Args:
        graph: a single-session Sim(3) graph in VO units with vertex times (keyframe clock,
            s): odometry, priors and the verified loops to judge.
        fixes: GPS fixes in a local ENU frame (receiver clock); their `sigma_m` when present,
            else `config.sigma_m`.
        config: the stereo fusion's settings (`sigma_m`, `huber_k`, `align_mode`, the clock
            search's `offset_window_s` and `offset_step_s`, `max_iters`); `robust` and `init`
            do not apply (loops are judged by `optimize_sim3`).
        sim_config: the loop test and LM settings of the Sim(3) optimisations.
        offsets: candidate clock offsets of the first alignment (`align_gps`'s), or None for
            its default (+-2 s).

    Returns:
        The fused result.

    Raises:
        GraphError: no vertex times, several sessions, too few fixes in the span.
        GpsError: the first alignment failed (no overlap in time, straight-line trajectory),
            or the fixes do not follow the trajectory (`MAX_RESIDUAL_SPREAD_RATIO`,
            `MAX_DOWNWEIGHTED_SHARE`).
    """
    config = config or GpsFusionConfig()
    sim_config = sim_config or SimOptimizeConfig()
    t0 = time.perf_counter()
    if graph.t is None:
        raise GraphError("fuse_gps_sim3 needs a Sim(3) graph with vertex times")
    if len(np.unique(graph.sessions)) > 1:
        raise GraphError("fuse_gps_sim3: GPS fixes belong to one session; give its subgraph")
    rejected: tuple[int, ...] = ()
    reasons: dict[int, str] = {}
    closed = graph
    if graph.kind_mask("loop").any():
        loops = optimize_sim3(graph, sim_config)
        closed, rejected, reasons = loops.graph, loops.rejected_edge_ids, loops.rejected_reasons
    t_kf = np.asarray(closed.t)
    order = np.argsort(t_kf, kind="stable")
    if np.any(np.diff(t_kf[order]) <= 0):
        raise GraphError("fuse_gps_sim3: vertex times must be distinct")
    alignment = align_gps(t_kf[order], closed.S_w_x[order, :3, 3], fixes,
                          mode=config.align_mode, offsets=offsets, with_scale=True)
    p_fit = fixes.p_gps[alignment.fix_index[alignment.inliers]]
    planar = config.align_mode == "2d"  # the alignment's residuals are horizontal in 2-D
    d = p_fit - p_fit.mean(axis=0)
    spread = float(np.sqrt(np.mean(np.sum(d[:, :2] ** 2 if planar else d**2, axis=1))))
    if not alignment.rmse_m <= MAX_RESIDUAL_SPREAD_RATIO * spread:  # (NaN fails too)
        raise GpsError(
            f"{fixes.source or 'GPS'}: the fixes do not follow the trajectory: after the best "
            f"similarity alignment their residuals are {alignment.rmse_m:.1f} m RMS over a "
            f"spread of {spread:.1f} m (more than {MAX_RESIDUAL_SPREAD_RATIO:g} of it: "
            "another drive?)")
    metric = metric_sim_graph(closed, alignment.scale)
    shift0 = alignment.clock_shift_s
    t_in, p_in, sigma_in = fixes_in_window(fixes, t_kf[order[0]], t_kf[order[-1]], shift0,
                                           config, fixes.source or "fuse_gps_sim3")
    fit_config = SimOptimizeConfig(sim_config.loop_confidence, config.max_iters,
                                   sim_config.relative_error_tol)

    def fit(shift: float, nearest: SimGpsOptimizeResult | None) -> SimGpsOptimizeResult:
        gps = GpsFactors(t_in, p_in, sigma_in, shift, config.huber_k)
        if nearest is None:
            return optimize_sim3_gps(metric, gps, alignment.T_enu_w, fit_config)
        # Warm start from the nearest shift tried: LM then needs a few iterations.
        return optimize_sim3_gps(metric.with_poses(nearest.graph.S_w_x), gps, nearest.T_enu_w,
                                 fit_config)

    shift, tried = search_clock_shift(fit, shift0, config.offset_window_s,
                                      config.offset_step_s)
    best = tried[shift]
    inlier, rmse = inlier_rms(best.residuals_m, sigma_in[best.fix_index], config.huber_k)
    if np.sum(~inlier) > MAX_DOWNWEIGHTED_SHARE * len(inlier):
        raise GpsError(
            f"{fixes.source or 'GPS'}: the fixes do not follow the trajectory: after fusing, "
            f"{int(np.sum(~inlier))} of {len(inlier)} are beyond {config.huber_k:g} sigma "
            f"(more than {MAX_DOWNWEIGHTED_SHARE:g} of them: another drive?)")
    searched = np.array(sorted((s, r.final_error) for s, r in tried.items()))
    logger.info("GPS fusion (Sim(3)): %.4g m per VO unit at the alignment, clock shift %.3f s "
                "(alignment %.3f s), %d fixes, inlier RMS %.3f m", alignment.scale, shift,
                shift0, len(best.fix_index), rmse)
    return SimGpsFusionResult(
        graph=best.graph, T_enu_w=best.T_enu_w, rejected_edge_ids=rejected,
        rejected_reasons=reasons, clock_shift_s=shift,
        offset_s=alignment.offset_s + (shift - shift0), initial_alignment=alignment,
        n_fixes=len(best.fix_index), n_downweighted=int(np.sum(~inlier)), gps_rmse_m=rmse,
        offsets_searched=searched, final_error=best.final_error, iterations=best.iterations,
        time_s=time.perf_counter() - t0,
    )


__all__ = [
    "MAX_DOWNWEIGHTED_SHARE",
    "MAX_RESIDUAL_SPREAD_RATIO",
    "PRIOR_SCALE_INFORMATION",
    "SimGpsFusionResult",
    "fuse_gps_sim3",
    "metric_sim_graph",
]
