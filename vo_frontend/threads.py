"""Thread counts for the frontend: its own threads, not OpenCV's and BLAS's, use the cores.

The frontend already runs three threads of its own (tracking, image prefetch, keyframe work),
each busy with small problems: LK on a few hundred points, a bundle adjustment over 6
keyframes and ~800 landmarks (matrices of 30 x 2400). Splitting such calls across OpenBLAS's
or OpenCV's thread pools costs more in hand-over than it gains, and on a shared 2-core machine
the pools' threads wait for cores held by other processes. Measured on the KITTI 06 clip
(2-core Xeon, load 8-12, issue 17): the windowed BA took 41 ms of CPU per keyframe with
OpenBLAS's default 2 threads and 18 ms with 1; the whole frontend 1.7 s of CPU against 1.0 s.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import cv2


@contextmanager
def opencv_threads(n: int) -> Iterator[None]:
    """OpenCV's thread pool limited to `n` threads (`cv2.setNumThreads`, process-wide) while
    the block runs; the count before is restored on exit."""
    before = cv2.getNumThreads()
    cv2.setNumThreads(n)
    try:
        yield
    finally:
        cv2.setNumThreads(before)


@contextmanager
def frontend_threads(opencv: int = 1, blas: int = 1) -> Iterator[None]:
    """Limit OpenCV's and BLAS's thread pools while the frontend runs; restored on exit.

    Both limits are process-wide (OpenCV and OpenBLAS have no per-thread setting), so other
    threads of the process calling them meanwhile run with the same limits.

    Args:
        opencv: threads OpenCV may use (`cv2.setNumThreads`; 0 would mean none at all).
        blas: threads BLAS/LAPACK may use (via threadpoolctl).
    """
    from threadpoolctl import threadpool_limits

    with opencv_threads(opencv), threadpool_limits(limits=blas, user_api="blas"):
        yield
