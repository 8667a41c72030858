"""The sequence interface every reader returns: lazily loaded frames plus calibration.

A reader resolves paths, timestamps, calibration and ground truth up front (so bad input fails
before any work), and loads each image only when its frame is asked for.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from fabslam.errors import DatasetError
from vo_frontend.camera import PinholeCamera, StereoCamera


@dataclass(frozen=True)
class Frame:
    """One input frame.

    Attributes:
        index: position in the sequence (0-based).
        t: timestamp (s).
        left: (H, W) uint8 grayscale image of cam0 (rectified for stereo).
        right: (H, W) uint8 grayscale image of cam1, or None for monocular input.
    """

    index: int
    t: float
    left: np.ndarray
    right: np.ndarray | None = None


def load_gray(path: Path) -> np.ndarray:
    """Load an image as (H, W) uint8 grayscale.

    Raises:
        DatasetError: missing or unreadable file.
    """
    if not path.is_file():
        raise DatasetError(f"{path}: image file missing")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DatasetError(f"{path}: cannot decode image (not an image, or corrupt)")
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    return img


ImageTransform = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class Sequence:
    """A camera sequence on disk.

    Attributes:
        name: short name (e.g. "kitti-06").
        root: the folder it was read from.
        fmt: reader that produced it ("kitti", "euroc", "tum", "folder").
        camera: StereoCamera for rectified stereo input, PinholeCamera for monocular.
        timestamps: (N,) strictly increasing frame times (s).
        left_paths: N image paths of cam0.
        right_paths: N image paths of cam1 (stereo) or None.
        ground_truth: (N, 4, 4) T_w_cam0 per frame, w = cam0 at frame 0, or None.
        notes: assumptions the reader made (e.g. "times.txt absent: assumed 10 Hz").
        rectify_left, rectify_right: optional per-image transforms applied after loading
            (EuRoC rectification maps); identity when None.
    """

    name: str
    root: Path
    fmt: str
    camera: StereoCamera | PinholeCamera
    timestamps: np.ndarray
    left_paths: tuple[Path, ...]
    right_paths: tuple[Path, ...] | None = None
    ground_truth: np.ndarray | None = None
    notes: tuple[str, ...] = ()
    rectify_left: ImageTransform | None = field(default=None, compare=False)
    rectify_right: ImageTransform | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        n = len(self.left_paths)
        if n == 0:
            raise DatasetError(f"{self.root}: sequence has no frames")
        ts = np.asarray(self.timestamps, dtype=np.float64)
        object.__setattr__(self, "timestamps", ts)
        if ts.shape != (n,):
            raise DatasetError(f"{self.root}: {n} images but {ts.shape[0]} timestamps")
        if n > 1 and np.any(np.diff(ts) <= 0):
            raise DatasetError(f"{self.root}: timestamps are not strictly increasing")
        if self.right_paths is not None and len(self.right_paths) != n:
            raise DatasetError(
                f"{self.root}: {n} left images but {len(self.right_paths)} right images"
            )
        if self.ground_truth is not None and self.ground_truth.shape != (n, 4, 4):
            raise DatasetError(
                f"{self.root}: ground truth has {self.ground_truth.shape[0]} poses for {n} frames"
            )

    @property
    def is_stereo(self) -> bool:
        return self.right_paths is not None

    @property
    def intrinsics(self) -> PinholeCamera:
        """Intrinsics of cam0."""
        return self.camera.left if isinstance(self.camera, StereoCamera) else self.camera

    def __len__(self) -> int:
        return len(self.left_paths)

    def _load(self, path: Path, transform: ImageTransform | None) -> np.ndarray:
        img = load_gray(path)
        if transform is not None:
            img = transform(img)
        cam = self.intrinsics
        if img.shape != (cam.height, cam.width):
            raise DatasetError(
                f"{path}: image is {img.shape[1]}x{img.shape[0]}, calibration says "
                f"{cam.width}x{cam.height}"
            )
        return img

    def __getitem__(self, i: int) -> Frame:
        if not -len(self) <= i < len(self):
            raise IndexError(i)
        i %= len(self)
        left = self._load(self.left_paths[i], self.rectify_left)
        right = None
        if self.right_paths is not None:
            right = self._load(self.right_paths[i], self.rectify_right)
            if right.shape != left.shape:
                raise DatasetError(
                    f"{self.right_paths[i]}: right image {right.shape[::-1]} differs from left "
                    f"{left.shape[::-1]}"
                )
        return Frame(i, float(self.timestamps[i]), left, right)

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]
