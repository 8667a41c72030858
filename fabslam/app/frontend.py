"""The frontend pass over one sequence: stereo or monocular VO, each new keyframe's
appearance descriptors and place features computed in a worker thread meanwhile.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from appearance.features import extract_descriptors
from fabslam.app.runconfig import RunConfig, is_monocular
from fabslam.core.camera import StereoCamera
from fabslam.core.progress import Progress, no_progress
from sequences.base import Frame
from sequences.base import Sequence as ImageSequence
from vo_frontend.mono import MonoVO
from vo_frontend.stereo import StereoVO, VOResult
from vo_frontend.threads import frontend_threads


@dataclass(frozen=True)
class Frontend:
    """What one pass over a sequence produces before the backend.

    Attributes:
        vo: keyframes, odometry edges and per-frame poses relative to keyframes.
        descriptors: per keyframe, (N_k, 128) float32 appearance descriptors.
        seconds_after_first_frame: VO wall time from the first frame to the last (s).
        cpu_seconds_after_first_frame: CPU time of the tracking thread over the same span
            (s); image decoding and keyframe description run in other threads.
    """

    vo: VOResult
    descriptors: tuple[np.ndarray, ...]
    seconds_after_first_frame: float
    cpu_seconds_after_first_frame: float = 0.0


def prefetched(seq: ImageSequence, depth: int) -> Iterator[Frame]:
    """Iterate over a sequence's frames, decoding up to `depth` frames ahead in a thread."""
    if depth == 0:
        yield from seq
        return
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="fabslam-load") as pool:
        pending = [pool.submit(seq.__getitem__, i) for i in range(min(depth, len(seq)))]
        for i in range(len(seq)):
            frame = pending.pop(0).result()
            nxt = i + depth
            if nxt < len(seq):
                pending.append(pool.submit(seq.__getitem__, nxt))
            yield frame


def run_frontend(
    seq: ImageSequence,
    config: RunConfig,
    describe: bool,
    progress: Progress = no_progress,
    place_features: bool | None = None,
) -> Frontend:
    """Stereo or monocular VO over a sequence (`is_monocular`); each new keyframe's place
    features and appearance descriptors are computed in a worker thread while tracking goes on
    (OpenCV releases the GIL). OpenCV and BLAS run single-threaded meanwhile
    (`vo_frontend.threads`).

    Args:
        seq: a sequence.
        config: run settings.
        describe: extract appearance descriptors and place features of keyframes (for loop
            closing); without, keyframes carry no place features.
        progress: callback over frames.
        place_features: the keyframes' place features (ORB + stereo points) without the
            appearance descriptors, e.g. for the refinement; None: as `describe`.

    Raises:
        ConfigError: stereo asked of a monocular sequence.
    """
    mono = is_monocular(seq, config)
    jobs: list[Future] = []
    recent: dict[int, np.ndarray] = {}  # monocular: left images of the last frames, by index
    t_first = None
    with frontend_threads(), ThreadPoolExecutor(
        max_workers=1, thread_name_prefix="fabslam-keyframes"
    ) as pool:
        vo: StereoVO | MonoVO
        if mono:
            vo = MonoVO(seq.intrinsics, config.mono)
        else:
            assert isinstance(seq.camera, StereoCamera)  # is_monocular said stereo
            vo = StereoVO(seq.camera, config.vo, executor=pool,
                          describe=describe if place_features is None else place_features)
        for n, frame in enumerate(prefetched(seq, config.prefetch), start=1):
            if t_first is None:
                t_first, c_first = time.perf_counter(), time.thread_time()
            before = vo.n_keyframes
            vo.process(frame)
            if describe and isinstance(vo, MonoVO):
                # A monocular initialisation makes two keyframes at once, the first at the
                # frame it waited from (at most init_max_frames back).
                recent[frame.index] = frame.left
                for k in range(before, vo.n_keyframes):
                    img = recent[vo.keyframe_frame_index(k)]
                    jobs.append(pool.submit(extract_descriptors, img, config.loops.features))
                for old in [i for i in recent
                            if i < frame.index - config.mono.init_max_frames - 1]:
                    del recent[old]
            elif describe and vo.n_keyframes > before:
                jobs.append(pool.submit(extract_descriptors, frame.left, config.loops.features))
            progress(n, len(seq), f"{vo.n_keyframes} keyframes")
        descriptors = tuple(j.result() for j in jobs)
        result = vo.result()
    steady = time.perf_counter() - t_first if t_first is not None else 0.0
    steady_cpu = time.thread_time() - c_first if t_first is not None else 0.0
    return Frontend(result, descriptors, steady, steady_cpu)


__all__ = [
    "Frontend",
    "prefetched",
    "run_frontend",
]
