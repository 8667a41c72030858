"""Image stacks: a camera's decoded images as one raw (N, H, W) uint8 ``.npy`` file beside its
image folder (``sequences/NN/image_0.npy`` beside ``image_0/``), read memory-mapped.

A PNG of the synthetic town (960 x 288) costs ~2.5 ms of CPU to decode; a stack row is a
copy (~0.1 ms; `benchmarks/image_stacks.py`), which is most of a 2 x 600-frame demo
session's 3.5 s of image loading. The town generator writes stacks when its config asks for
them (`TownConfig.frame_stacks`, the demo's cached town); the PNG folders stay the
recording (other readers, `fabslam run`, fingerprints), the stacks are only a faster way to
the same pixels, and `open_with_stacks` checks that they are (shape, and the first and last
images against their PNGs).
"""

from __future__ import annotations

import dataclasses
from os import PathLike
from pathlib import Path

import numpy as np

from fabslam.core.errors import DatasetError
from sequences import open_sequence
from sequences.base import Sequence, load_gray

# The image folders of a KITTI-layout sequence, cam0 and cam1.
CAMERA_FOLDERS = ("image_0", "image_1")


def stack_path(seq_dir: Path, folder: str) -> Path:
    """Where the stack of `seq_dir`/`folder` (e.g. ``image_0``) lives: ``image_0.npy``."""
    return seq_dir / f"{folder}.npy"


def create_stack(path: Path, n: int, height: int, width: int) -> np.memmap:
    """A new writable (n, height, width) uint8 stack file (zeros), memory-mapped; rows may be
    filled from several threads (each row its own bytes). Flush (or drop) it when done."""
    return np.lib.format.open_memmap(path, mode="w+", dtype=np.uint8,
                                     shape=(n, height, width))


def read_stack(path: Path) -> np.ndarray:
    """A stack, memory-mapped read-only.

    Raises:
        DatasetError: the file is no readable (N, H, W) uint8 .npy.
    """
    try:
        stack = np.load(path, mmap_mode="r", allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{path}: not a readable image stack ({exc})") from exc
    if stack.dtype != np.uint8 or stack.ndim != 3:
        raise DatasetError(f"{path}: image stack is {stack.dtype} {stack.shape}, expected "
                           "uint8 (N, H, W)")
    return stack


def with_stacks(seq: Sequence) -> Sequence:
    """`seq` reading its images from the stacks beside its image folders, when every camera
    has one; unchanged otherwise.

    Raises:
        DatasetError: a stack that does not hold the sequence's images (wrong shape, or its
            first or last image differs from the PNG).
    """
    folders = CAMERA_FOLDERS[:2 if seq.right_paths is not None else 1]
    paths = [stack_path(seq.root, f) for f in folders]
    if not all(p.is_file() for p in paths):
        return seq
    stacks = [read_stack(p) for p in paths]
    files = [seq.left_paths] + ([seq.right_paths] if seq.right_paths is not None else [])
    for path, stack, images in zip(paths, stacks, files, strict=True):
        # The stacks sit beside the PNGs they were written with; a cheap check that nobody
        # changed the PNGs since (the ends of the drive: a truncated or shifted stack fails).
        for i in sorted({0, len(images) - 1}):
            if stack.shape[0] != len(images) or not np.array_equal(stack[i],
                                                                   load_gray(images[i])):
                raise DatasetError(f"{path}: image {i} differs from {images[i]} (a stale "
                                   "image stack; delete it to read the PNGs)")
    return dataclasses.replace(seq, left_stack=stacks[0],
                               right_stack=stacks[1] if len(stacks) > 1 else None)


def open_with_stacks(path: str | PathLike[str]) -> Sequence:
    """`open_sequence(path)` reading its images from stacks where they exist (`with_stacks`);
    module level, so it can be handed to worker processes."""
    return with_stacks(open_sequence(path))


__all__ = ["CAMERA_FOLDERS", "create_stack", "open_with_stacks", "read_stack", "stack_path",
           "with_stacks"]
