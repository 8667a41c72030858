"""pycolmap's bundle adjustment of a refinement's reconstruction (`colmap`), and the test
whether the data supports a right-camera principal-point offset.

    adjust(rec, options, parts, free_pp)                     one adjustment in place
    check_right_offset(rec, options, parts, sigma_px, chi2)  held vs free principal point
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from fabslam.core.errors import RefineError


def adjust(rec: Any, options: Any, parts: Sequence[int], free_pp: bool) -> Any:
    """One bundle adjustment of `rec` in place: every registered frame, the first of each part
    held, the left camera's intrinsics held, the right camera's principal point free when
    `free_pp`; returns pycolmap's summary.

    Raises:
        RefineError: pycolmap failed or found no usable solution.
    """
    import pycolmap

    ba_cfg = pycolmap.BundleAdjustmentConfig()
    for iid in rec.reg_image_ids():
        ba_cfg.add_image(iid)
    for first in parts:
        ba_cfg.set_constant_rig_from_world_pose(int(first) + 1)
    ba_cfg.set_constant_cam_intrinsics(1)
    if not free_pp:
        ba_cfg.set_constant_cam_intrinsics(2)
    options.refine_principal_point = free_pp
    try:
        summary = pycolmap.create_default_bundle_adjuster(options, ba_cfg, rec).solve()
    except RuntimeError as e:  # pycolmap's failed checks (a degenerate problem)
        raise RefineError(f"refine: pycolmap's bundle adjustment failed: {e}") from e
    finally:
        options.refine_principal_point = False
    if not summary.is_solution_usable():
        raise RefineError("refine: pycolmap's bundle adjustment found no usable solution "
                          f"({summary.termination_type})")
    return summary


def check_right_offset(rec: Any, options: Any, parts: Sequence[int], sigma_px: float,
                      chi2: float) -> tuple[Any, dict[str, Any]]:
    """Whether the data supports a right-camera principal-point offset (a disparity offset):
    the adjustment with the right camera's principal point held at its calibration and with
    it free, both from the adjusted `rec` on the same observations.

    The free fit's horizontal offset c (px) has a statistical standard error from the
    likelihood ratio LR = 2 (cost_held - cost_free) / sigma^2 (Ceres' cost is half the sum
    of the robust squared residuals, sigma^2 the free fit's mean squared residual):
    se = |c| / sqrt(LR). That error assumes independent residuals; the stereo matcher's own
    systematic error, which looks like an offset and a scale to the adjustment, is larger,
    so the test is (c / sqrt(se^2 + sigma_px^2))^2 > `chi2`: an offset
    taken only when it stands out of what an exact calibration shows.

    Returns:
        The reconstruction to keep (the free one when taken, else `rec` after the held
        adjustment) and the test's figures (JSON-able).
    """
    import pycolmap

    free = pycolmap.Reconstruction(rec)
    held = adjust(rec, options, parts, False).ceres_summary
    fit = adjust(free, options, parts, True).ceres_summary
    cost_held, cost_free = float(held.final_cost), float(fit.final_cost)
    n_res = max(int(fit.num_residuals) - int(fit.num_effective_parameters), 1)
    sigma2 = 2.0 * cost_free / n_res
    lr = max(2.0 * (cost_held - cost_free) / sigma2, 0.0) if sigma2 > 0 else 0.0
    pp0 = np.asarray(rec.camera(2).params[2:4], np.float64)
    pp1 = np.asarray(free.camera(2).params[2:4], np.float64)
    c = float(pp1[0] - pp0[0])
    se2 = c * c / lr if lr > 0 else np.inf
    statistic = c * c / (se2 + sigma_px ** 2)
    take = bool(statistic > chi2)
    report = {"statistic": float(statistic), "threshold": chi2, "taken": take,
              "offset_px": [float(x) for x in pp1 - pp0], "likelihood_ratio": float(lr),
              "residual_sigma_px": float(np.sqrt(sigma2)), "cost_held": cost_held,
              "cost_free": cost_free}
    return (free if take else rec), report
