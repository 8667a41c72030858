"""Settings of `fabslam run` (`RunConfig`, `LoopConfig`) and the choices they name.

Frozen dataclasses validated in `__post_init__`; `fabslam.app.config` reads and writes them as
the `run:` section of a configuration file.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal, get_args

import numpy as np

from appearance.fabmap import FabMapConfig
from appearance.features import FeatureConfig
from backend.graph.optimize import OptimizeConfig
from backend.graph.sim3graph import SimOptimizeConfig
from backend.refine import RefineConfig
from fabslam.core.camera import PinholeCamera, StereoCamera
from fabslam.core.errors import ConfigError
from sequences.base import Sequence as ImageSequence
from vo_frontend.keyframes import Keyframe
from vo_frontend.mono import MonoVOConfig
from vo_frontend.stereo import StereoVOConfig
from vo_frontend.verify import Verification, VerifyConfig


@dataclass(frozen=True)
class LoopConfig:
    """Appearance-based loop closing inside `fabslam run`.

    Attributes:
        enabled: run FAB-MAP and close loops (needs a vocabulary).
        features: appearance descriptors per keyframe. Images are downscaled to 640 px: SIFT
            at KITTI's full 1226 px costs ~110 ms a frame, at 640 px ~38 ms, with the same
            words once the vocabulary was learned at that scale too.
        fabmap: FAB-MAP settings. `ignore_recent` keeps the last keyframes out of the
            candidates (consecutive keyframes share most words; a "loop" to them is no loop);
            keyframes are a sequence, so the temporal filter is on (L = 3, chosen on the
            synthetic town, see `FabMapConfig.sequence_length`).
        min_probability: FAB-MAP's best place for a keyframe becomes a loop candidate from
            this posterior on, whether or not FAB-MAP itself calls it the same place
            (`fabmap.match_threshold` decides whether the keyframe founds a new place).
            Geometric verification follows, so this trades verification time for recall.
        verify: geometric verification settings.
        loop_sigma_floor: standard deviations (rad x3, m x3) added in quadrature to every
            verified closure's covariance. The verification's pixel-noise model ignores what
            it cannot see (calibration error, correlated feature errors, changed scenes); a
            closure claiming millimetres would make the consistency checks reject true
            closures for the VO's own small inconsistencies. Monocular closures take the
            same values in VO units (the first keyframes' distance is one unit).
        loop_scale_sigma_floor: standard deviation of the log-scale added in quadrature to
            every monocular Sim(3) closure's covariance, for the same reason: the landmarks
            the scale comes from are held exact in the fit. 0.02 (2 % of scale) is below the
            mono VO's per-edge scale uncertainty (`MonoVOConfig.scale_sigma_rel`, 5 %);
            chosen on the synthetic towns of seeds 0 and 3.
    """

    enabled: bool = True
    features: FeatureConfig = field(default_factory=lambda: FeatureConfig(max_side=640))
    fabmap: FabMapConfig = field(
        default_factory=lambda: FabMapConfig(ignore_recent=20, sequence_length=3))
    verify: VerifyConfig = field(default_factory=VerifyConfig)
    loop_sigma_floor: tuple[float, ...] = (0.004, 0.004, 0.004, 0.03, 0.03, 0.03)
    min_probability: float = 0.1
    loop_scale_sigma_floor: float = 0.02

    def __post_init__(self) -> None:
        if not 0 < self.min_probability <= 1:
            raise ConfigError(
                f"LoopConfig.min_probability must be in (0, 1], found {self.min_probability}"
            )
        if len(self.loop_sigma_floor) != 6 or min(self.loop_sigma_floor) < 0:
            raise ConfigError("LoopConfig.loop_sigma_floor: expected 6 non-negative sigmas")
        if not self.loop_scale_sigma_floor >= 0:
            raise ConfigError("LoopConfig.loop_scale_sigma_floor must be >= 0, found "
                              f"{self.loop_scale_sigma_floor}")


#: Which VO runs: "stereo" needs a rectified stereo sequence, "mono" uses the left (or only)
#: camera, "auto" picks stereo when the sequence has it.
CameraMode = Literal["auto", "stereo", "mono"]
CAMERA_MODES: tuple[str, ...] = get_args(CameraMode)
#: A geometric check of a place match: (query, match, camera, settings, rng) -> verdict.
Verifier = Callable[[Keyframe, Keyframe, PinholeCamera | StereoCamera, VerifyConfig | None,
                     np.random.Generator | None], Verification]
#: The pose graph of a monocular run: "sim3" carries each keyframe's scale, so that a loop
#: closure corrects the scale drift; "se3" takes the closures' rigid parts as SE(3) loops
#: (the graph a user without Sim(3) would build; the baseline of `benchmarks/vo_mono.py`).
MonoGraphKind = Literal["sim3", "se3"]
MONO_GRAPHS: tuple[str, ...] = get_args(MonoGraphKind)


def is_monocular(seq: ImageSequence, config: RunConfig) -> bool:
    """Whether `config` runs the monocular VO on `seq`.

    Raises:
        ConfigError: stereo asked of a monocular sequence.
    """
    stereo = isinstance(seq.camera, StereoCamera)
    if config.camera == "stereo" and not stereo:
        raise ConfigError(f"{seq.root}: monocular sequence; the stereo VO needs a rectified "
                          "stereo pair (use the monocular VO)")
    return config.camera == "mono" or not stereo


@dataclass(frozen=True)
class RunConfig:
    """Settings of `fabslam run`.

    Attributes:
        vo: stereo VO settings.
        mono: monocular VO settings.
        camera: which VO runs (`CameraMode`).
        loops: loop-closing settings.
        backend: pose-graph optimisation; PCM first, because the wrong closures that survive
            verification must not be able to bend the map.
        mono_graph: the pose graph of a monocular run (`MonoGraphKind`).
        sim3: optimisation of a monocular run's Sim(3) graph.
        prefetch: frames decoded ahead of the VO in a background thread (image decoding
            releases the GIL, so it overlaps with tracking on a second core).
        seed: seed of every random choice (FAB-MAP samples, RANSAC).
        refine: the offline refinement after the pass (`fabslam.app.refine`; stereo only).
    """

    vo: StereoVOConfig = field(default_factory=StereoVOConfig)
    mono: MonoVOConfig = field(default_factory=MonoVOConfig)
    camera: CameraMode = "auto"
    loops: LoopConfig = field(default_factory=LoopConfig)
    backend: OptimizeConfig = field(default_factory=lambda: OptimizeConfig(robust="pcm"))
    mono_graph: MonoGraphKind = "sim3"
    sim3: SimOptimizeConfig = field(default_factory=SimOptimizeConfig)
    prefetch: int = 3
    seed: int = 0
    refine: RefineConfig = field(default_factory=RefineConfig)

    def __post_init__(self) -> None:
        if self.prefetch < 0:
            raise ConfigError(f"RunConfig.prefetch must be >= 0, found {self.prefetch}")
        if self.camera not in CAMERA_MODES:
            raise ConfigError(f"RunConfig.camera must be one of {CAMERA_MODES}, "
                              f"found {self.camera!r}")
        if self.mono_graph not in MONO_GRAPHS:
            raise ConfigError(f"RunConfig.mono_graph must be one of {MONO_GRAPHS}, "
                              f"found {self.mono_graph!r}")


__all__ = [
    "CAMERA_MODES",
    "CameraMode",
    "LoopConfig",
    "MONO_GRAPHS",
    "MonoGraphKind",
    "RunConfig",
    "Verifier",
    "is_monocular",
]
