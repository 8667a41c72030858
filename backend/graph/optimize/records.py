"""The records of a batch optimisation: its settings (`OptimizeConfig`), its outcome
(`OptimizeResult`) and the error a diverging optimisation raises."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, get_args

import numpy as np

from backend.graph.pcm import PcmConfig
from backend.graph.posegraph import PoseGraph
from fabslam.core.errors import ConfigError, GraphError

RobustKind = Literal["none", "huber", "cauchy", "gnc", "pcm"]
InitKind = Literal["auto", "file", "odometry", "chordal"]
# The runtime choices, derived from the types so there is one list.
ROBUST_CHOICES: tuple[RobustKind, ...] = get_args(RobustKind)
INIT_CHOICES: tuple[InitKind, ...] = get_args(InitKind)
# Cauchy kernel width (sigmas) with 95 % efficiency on Gaussian residuals.
CAUCHY_K = 2.3849


class OptimizationDivergedError(GraphError):
    """The optimiser ended with a non-finite cost or a cost above the initial one."""


@dataclass(frozen=True)
class OptimizeConfig:
    """Settings of a batch optimisation.

    Attributes:
        robust: "none", "huber", "cauchy", "gnc" or "pcm".
        init: "auto" (the candidate start with the lowest cost, `choose_start`), "file",
            "odometry" or "chordal".
        max_iters: LM iteration limit (gtsam default 100).
        kernel_k: Huber/Cauchy threshold in sigmas (defaults: 1.345 / 2.3849, the usual 95 %
            efficiency constants).
        pcm: PCM settings (robust == "pcm").
        gnc_after_pcm: run GNC instead of plain LM on the PCM survivors.
        relative_error_tol: LM relative cost decrease that stops (gtsam default).
        absolute_error_tol: LM absolute cost decrease that stops (gtsam default).
    """

    robust: RobustKind = "none"
    init: InitKind = "auto"
    max_iters: int = 100
    kernel_k: float | None = None
    pcm: PcmConfig = field(default_factory=PcmConfig)
    gnc_after_pcm: bool = False
    relative_error_tol: float = 1e-5
    absolute_error_tol: float = 1e-5

    def __post_init__(self) -> None:
        if self.robust not in ROBUST_CHOICES:
            raise ConfigError(f"robust must be one of {ROBUST_CHOICES}, found {self.robust!r}")
        if self.init not in INIT_CHOICES:
            raise ConfigError(f"init must be one of {INIT_CHOICES}, found {self.init!r}")
        if self.max_iters < 1:
            raise ConfigError(f"max_iters must be positive, found {self.max_iters}")
        if self.kernel_k is not None and not self.kernel_k > 0:
            raise ConfigError(f"kernel_k must be positive, found {self.kernel_k}")


@dataclass(frozen=True)
class OptimizeResult:
    """Outcome of `optimize`.

    Attributes:
        graph: the input graph with the optimised poses and without the rejected edges.
        initial_error: gtsam error (0.5 chi2) at the initial guess.
        final_error: gtsam error at the result.
        iterations: LM iterations (for GNC: the GNC outer iterations are not exposed by gtsam,
            the count is that of the final LM run on the inliers).
        converged: stopped by the tolerances, not by the iteration limit.
        rejected_edge_ids: ids of the loop closures judged wrong.
        time_s: wall time of initialisation and optimisation (s).
        T_enu_w: (4, 4) estimated GPS-frame pose of the map frame, when GPS was fused.
        init_used: the start LM ran from ("file", "odometry" or "chordal").
        init_errors: Gaussian cost (0.5 chi2) of every candidate start evaluated.
        init_notes: why a candidate start was unavailable, if one was.
        rejected_reasons: rejected edge id -> why it was rejected.
    """

    graph: PoseGraph
    initial_error: float
    final_error: float
    iterations: int
    converged: bool
    rejected_edge_ids: tuple[int, ...]
    time_s: float
    T_enu_w: np.ndarray | None = None
    init_used: str = "file"
    init_errors: dict[str, float] = field(default_factory=dict)
    init_notes: tuple[str, ...] = ()
    rejected_reasons: dict[int, str] = field(default_factory=dict)

    @property
    def initial_chi2(self) -> float:
        return 2.0 * self.initial_error

    @property
    def final_chi2(self) -> float:
        return 2.0 * self.final_error
