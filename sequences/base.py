"""The sequence interface every reader returns: lazily loaded frames plus calibration.

A reader resolves paths, timestamps, calibration and ground truth up front (so bad input fails
before any work), and loads each image only when its frame is asked for.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import yaml

from fabslam.core.camera import PinholeCamera, StereoCamera
from fabslam.core.errors import CalibrationError, DatasetError, at
from fabslam.core.geometry import interpolate_poses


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


def read_yaml(path: Path, strip_directives: bool = False) -> object:
    """Parse a calibration YAML file.

    Args:
        path: the file.
        strip_directives: blank out "%YAML" directive lines first (OpenCV writes
            "%YAML:1.0", which PyYAML rejects).

    Raises:
        CalibrationError: unreadable file, or invalid YAML (with its line).
    """
    try:
        text = path.read_text()
        if strip_directives:
            text = "\n".join("" if ln.startswith("%YAML") else ln for ln in text.splitlines())
        return yaml.safe_load(text)
    except (OSError, UnicodeDecodeError) as exc:
        raise CalibrationError(f"{path}: cannot read: {exc}") from exc
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        line = mark.line + 1 if mark is not None else None
        # PyYAML's text spans lines (with a caret drawing); its one-line problem suffices.
        problem = " ".join(str(getattr(exc, "problem", None) or exc).split())
        raise CalibrationError(f"{at(path, line)}invalid YAML ({problem})") from exc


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
        img = (np.asarray(img, np.uint16) >> 8).astype(np.uint8)
    return img


# Suffixes cv2.imread decodes that image datasets use; compared lower-case.
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".pgm", ".ppm", ".bmp", ".tif", ".tiff")


def _natural_key(path: Path) -> list[int | str]:
    return [int(s) if s.isdigit() else s.lower() for s in re.split(r"(\d+)", path.name)]


def list_images(folder: Path) -> tuple[Path, ...]:
    """Image files directly inside `folder`, in natural name order (img2 before img10)."""
    files = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES]
    return tuple(sorted(files, key=_natural_key))


@dataclass(frozen=True, eq=False)
class Remap:
    """A precomputed pixel remapping (undistortion / stereo rectification) as an image transform.

    Attributes:
        map1, map2: maps from cv2.initUndistortRectifyMap (output size = map size).
        input_size: (width, height) the raw images must have (px).
    """

    map1: np.ndarray
    map2: np.ndarray
    input_size: tuple[int, int]

    def __call__(self, img: np.ndarray) -> np.ndarray:
        w, h = self.input_size
        if img.shape[:2] != (h, w):
            raise DatasetError(
                f"raw image is {img.shape[1]}x{img.shape[0]}, calibration says {w}x{h}"
            )
        return cv2.remap(img, self.map1, self.map2, cv2.INTER_LINEAR)


@dataclass(frozen=True)
class FrameGroundTruth:
    """Ground truth resampled at frame times, for the frames it covers.

    Attributes:
        first, stop: the covered frames are ``first:stop`` (a contiguous run).
        T_w_c: (stop - first, 4, 4) poses at those frames, in the ground truth's world frame.
        far_inside: frames inside the run whose nearest ground-truth sample is further than
            the association limit (interpolated across a gap in the ground truth).
    """

    first: int
    stop: int
    T_w_c: np.ndarray
    far_inside: int


def ground_truth_for_frames(
    t_frames: np.ndarray, t_gt: np.ndarray, T_w_gt: np.ndarray, max_dt: float
) -> FrameGroundTruth | None:
    """Resample timestamped ground truth at frame times (slerp / linear interpolation).

    A frame is covered when it lies within ``max_dt`` of the ground truth's time span (as in
    TUM's associate.py, which pairs stamps at most 0.02 s apart); just outside the span the
    nearest end pose is used. Uncovered frames can only be leading or trailing ones.

    Args:
        t_frames: (N,) strictly increasing frame times (s).
        t_gt: (K,) strictly increasing ground-truth times (s).
        T_w_gt: (K, 4, 4) ground-truth poses.
        max_dt: association limit (s).

    Returns:
        The covered run, or None when no frame is covered.
    """
    t_frames = np.asarray(t_frames, dtype=np.float64)
    t_gt = np.asarray(t_gt, dtype=np.float64)
    inside = (t_frames >= t_gt[0] - max_dt) & (t_frames <= t_gt[-1] + max_dt)
    if not inside.any():
        return None
    idx = np.flatnonzero(inside)
    first, stop = int(idx[0]), int(idx[-1]) + 1
    t_run = t_frames[first:stop]
    hi = np.clip(np.searchsorted(t_gt, t_run), 0, len(t_gt) - 1)
    lo = np.maximum(hi - 1, 0)
    nearest = np.minimum(np.abs(t_gt[lo] - t_run), np.abs(t_gt[hi] - t_run))
    T = interpolate_poses(t_gt, T_w_gt, t_run)
    return FrameGroundTruth(first, stop, T, int(np.count_nonzero(nearest > max_dt)))


def covered_frames(
    run: FrameGroundTruth | None, n: int, trim: bool, source: str, max_dt: float,
    notes: list[str],
) -> slice | None:
    """The frames a sequence keeps with ground truth, given `ground_truth_for_frames`' run.

    Args:
        run: the covered run, or None (no overlap).
        n: number of frames.
        trim: drop leading/trailing frames the ground truth does not cover; otherwise such a
            sequence gets no ground truth.
        source: the ground truth's name in the notes.
        max_dt: the association limit used (s), for the notes.
        notes: appended with what was decided.

    Returns:
        The frames to keep (all of them when covered), or None: no ground truth.
    """
    if run is None:
        notes.append(f"{source} does not overlap the images in time: no ground truth")
        return None
    if (run.first, run.stop) != (0, n) and not trim:
        notes.append(
            f"{source} covers frames {run.first}..{run.stop - 1} of {n} only: no ground truth "
            "(trimming disabled)"
        )
        return None
    if (run.first, run.stop) != (0, n):
        notes.append(
            f"frames outside {source}'s time span dropped: {run.first} at the start, "
            f"{n - run.stop} at the end"
        )
    if run.far_inside:
        notes.append(
            f"{run.far_inside} frame(s) lie in gaps of {source} longer than {max_dt:g} s: "
            "their ground truth is interpolated across the gap"
        )
    return slice(run.first, run.stop)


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
        left_stack, right_stack: optional (N, H, W) uint8 arrays (memory-mapped
            `sequences.stacks` files) holding the decoded images of `left_paths` and
            `right_paths`: a frame is then a copy of its row instead of a decode of its file
            (the paths stay the recording's identity, e.g. `sequence_fingerprint`).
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
    left_stack: np.ndarray | None = field(default=None, compare=False, repr=False)
    right_stack: np.ndarray | None = field(default=None, compare=False, repr=False)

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
        cam = self.intrinsics
        for side, stack in (("left", self.left_stack), ("right", self.right_stack)):
            if stack is None:
                continue
            if side == "right" and self.right_paths is None:
                raise DatasetError(f"{self.root}: a right image stack but no right images")
            if stack.dtype != np.uint8 or stack.shape != (n, cam.height, cam.width):
                raise DatasetError(
                    f"{self.root}: {side} image stack is {stack.dtype} {stack.shape}, expected "
                    f"uint8 {(n, cam.height, cam.width)}"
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

    def head(self, n: int) -> Sequence:
        """The first `n` frames as a new sequence (all of it when n >= len)."""
        n = min(n, len(self))
        return dataclasses.replace(
            self,
            timestamps=self.timestamps[:n],
            left_paths=self.left_paths[:n],
            right_paths=None if self.right_paths is None else self.right_paths[:n],
            ground_truth=None if self.ground_truth is None else self.ground_truth[:n],
            left_stack=None if self.left_stack is None else self.left_stack[:n],
            right_stack=None if self.right_stack is None else self.right_stack[:n],
        )

    def _load(self, path: Path, transform: ImageTransform | None,
              stack: np.ndarray | None = None, i: int = 0) -> np.ndarray:
        # a stack's row is the file's decoded image (checked in `__post_init__`); copied out
        # of the memory map, so the frame owns its pixels as a decoded one does
        img = load_gray(path) if stack is None else np.array(stack[i])
        if transform is not None:
            try:
                img = transform(img)
            except DatasetError as exc:
                raise DatasetError(f"{path}: {exc}") from exc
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
        left = self._load(self.left_paths[i], self.rectify_left, self.left_stack, i)
        right = None
        if self.right_paths is not None:
            right = self._load(self.right_paths[i], self.rectify_right, self.right_stack, i)
            if right.shape != left.shape:
                raise DatasetError(
                    f"{self.right_paths[i]}: right image {right.shape[::-1]} differs from left "
                    f"{left.shape[::-1]}"
                )
        return Frame(i, float(self.timestamps[i]), left, right)

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]
