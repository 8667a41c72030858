"""Voxel maps of per-frame detector scores: 3-D objects from 2-D score images (the Hough-volume
method of the thesis chapter in ../shared/references/voxel-hough-object-maps-thesis-ch5.txt).

Every frame's score image (one channel per class) is back-projected with its depth along the
frame's (optimised) pose into a sparse voxel volume per class; the volumes are summed over all
frames, and only at the end thresholded and non-maximum-suppressed with each class's
approximate bounding volume. Unlike the thesis, which spreads each score along the whole ray,
a vote lands at the pixel's depth pushed half the object's size further along the ray: the
centre of a convex object lies about that far behind its visible surface, whichever side the
camera sees.

A vote weighs score x the pixel's footprint at its depth (z^2 / (fx fy), m^2) divided by the
class's frontal area (width x height), so an object's vote per frame is about the detector's
confidence times the share of the object it sees, whatever its distance and size: a summed
score of 3 is about three full views at full confidence.

Score folder layout (`read_score_folder`):

    DIR/classes.txt   optional; one line per class, in channel order: "name width_m
                      [height_m]" (the object's approximate horizontal and vertical extent:
                      the bounding volume of the non-maximum suppression; height = width when
                      absent). Without it: classes class0, class1, ... of 1 m.
    DIR/%06d.npy      one per input frame (file k = frame k): (H, W, C) or (H, W) float scores
                      >= 0; or
    DIR/%06d.png      8-bit grey (one class) or RGB (up to three classes: R = class 0, G = 1,
                      B = 2); score = value / 255.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
from scipy.spatial import cKDTree

from fabslam.core.camera import PinholeCamera
from fabslam.core.errors import ConfigError, DatasetError, FabslamError

_BITS = 21
_CHUNK = 20_000
_OFF = 1 << (_BITS - 1)
# samples of a vote's depth splat: offsets in units of sigma_z (+-2 sigma in steps of 1: sigma_z
# is 0.1-0.25 m at 10-15 m, about the 0.1 m voxel) and their normalised Gaussian weights
_SPLAT_T = np.arange(-2, 3) * 1.0
_SPLAT_W = np.exp(-0.5 * _SPLAT_T**2) / np.exp(-0.5 * _SPLAT_T**2).sum()

VotingFrames = Literal["keyframes", "all"]


@dataclass(frozen=True)
class ObjectClass:
    """A detector class: its name and approximate size.

    Attributes:
        name: one word.
        width_m: horizontal extent (m): votes land half of it behind the visible surface, and
            it is the horizontal diameter of the bounding volume.
        height_m: vertical extent (m) of the bounding volume; `width_m` when None.
    """

    name: str
    width_m: float = 1.0
    height_m: float | None = None

    @property
    def vertical_m(self) -> float:
        """The vertical extent (m): `height_m`, or `width_m` when that is None."""
        return self.width_m if self.height_m is None else self.height_m

    def __post_init__(self) -> None:
        if not self.name or any(c.isspace() for c in self.name):
            raise ConfigError(f"ObjectClass: name must be one word, found {self.name!r}")
        if self.height_m is None:
            object.__setattr__(self, "height_m", self.width_m)
        for v in (self.width_m, self.vertical_m):
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"ObjectClass {self.name}: sizes must be > 0, found {v}")


@dataclass(frozen=True)
class DetectionConfig:
    """Settings of the score volume and its detections.

    Attributes:
        voxel_m: voxel side of the score volumes (m); 0.1 m is a third of the smallest town
            object (0.3 m bollards).
        min_score: pixels scoring below this are not back-projected (noise floor; the town's
            simulated detector has 0.05 pixel noise, so 0.1 drops nearly all of it).
        threshold: minimum summed vote in an object's bounding volume (about the number of
            full views at full confidence, see the module docstring). Chosen on the synthetic
            town seed 1 (never the benchmark's seed 0; SGBM depth, true poses, every 3rd
            frame): 1.0 found 8 of its 9 objects with no false one; 0.5 all 9 with 5 false,
            1.5 6 of 9. Checked again on seeds 3, 4 and 5 (SGBM, optimised poses, issue 12's
            suppression of overlapping boxes): 0.5 and 0.75 find no further object and add 2
            and 1 false ones (seed 5); 1.0 finds 46 of 54 with none false.
        min_frames: a detection must be supported by at least this many frames (false responses
            of a detector are not consistent across views; true objects are).
        depth_max_m: votes deeper than this are dropped (stereo depth error grows as z^2;
            the fusion's 15 m, see FusionConfig: chosen there for the cloud's F-score on town
            seed 1, SGBM median depth error 0.24 m at 10-15 m and 0.30 m at 15-20 m).
        frames: which frames vote. "all" (the thesis's per-frame sum): every frame from the
            first keyframe on, along its own optimised pose (non-keyframes are carried by
            their keyframes in T_w_frame), each weighing keyframes / frames so that the
            summed vote stays in keyframe views; "keyframes": the keyframes alone (weight 1).
            "all" on the training towns (SGBM, optimised poses, `benchmarks/dense.py`'s
            objects): recall seed 3 0.76 -> 0.94, seed 4 0.83 -> 0.94, precision 1.0 on both,
            median error 0.12 -> 0.11 / 0.13 -> 0.10 m: the simulated detector's misses and
            low confidences are drawn per frame, so three times the views average them out
            (a cabinet scored <= 0.27 in its keyframes is scored higher between them). It
            costs depth (SGBM) for every frame, not only the keyframes.
        disparity_sigma_px: stereo disparity error (px) that spreads each vote along its ray
            as a Gaussian of sigma_z = z^2 sigma_d / (fx b) (`ScoreVolume.add`); 0 = every
            vote in one voxel. SGBM's measured sub-pixel accuracy on the training towns is
            0.28 px (robust sigma of fx b / z_sgbm - fx b / z_exact within 15 m, town seed 3;
            0.26-0.28 px at 5-15 m), not its 1/16 px output resolution. Off: with every frame
            voting, 0.28 px found the same objects on town seed 3 (recall 0.94, precision 1.0,
            median error 0.105 m against 0.109 m) with five times the votes to sum.
    """

    voxel_m: float = 0.1
    min_score: float = 0.1
    threshold: float = 1.0
    min_frames: int = 3
    depth_max_m: float = 15.0
    frames: VotingFrames = "all"
    disparity_sigma_px: float = 0.0

    def __post_init__(self) -> None:
        if self.frames not in ("keyframes", "all"):
            raise ConfigError(f"DetectionConfig.frames must be 'keyframes' or 'all', found "
                              f"{self.frames!r}")
        for name in ("voxel_m", "threshold", "depth_max_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"DetectionConfig.{name} must be > 0, found {v}")
        v = self.disparity_sigma_px
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v)
                                                                          and v >= 0):
            raise ConfigError(f"DetectionConfig.disparity_sigma_px must be >= 0, found {v!r}")
        if not (math.isfinite(self.min_score) and self.min_score >= 0):
            raise ConfigError(f"DetectionConfig.min_score must be >= 0, found {self.min_score}")
        if isinstance(self.min_frames, bool) or not isinstance(self.min_frames, int) \
                or self.min_frames < 1:
            raise ConfigError(f"DetectionConfig.min_frames must be an integer >= 1, found "
                              f"{self.min_frames!r}")


@dataclass(frozen=True)
class Detection:
    """One 3-D object.

    Attributes:
        class_index, class_name: its class.
        position: (3,) score-weighted centre of the votes in its bounding volume (map frame, m).
        score: summed vote in the bounding volume (about full views x confidence).
        frames: number of frames that voted inside the bounding volume.
    """

    class_index: int
    class_name: str
    position: np.ndarray
    score: float
    frames: int

    def to_json(self) -> dict:
        return {"class": self.class_name, "class_index": self.class_index,
                "position": [round(float(v), 4) for v in self.position],
                "score": round(self.score, 5), "frames": self.frames}


def _pack(ijk: np.ndarray) -> np.ndarray:
    q = ijk.astype(np.int64) + _OFF
    return (q[:, 0] << (2 * _BITS)) | (q[:, 1] << _BITS) | q[:, 2]


def _unpack(keys: np.ndarray) -> np.ndarray:
    mask = (1 << _BITS) - 1
    return np.stack([(keys >> (2 * _BITS)) & mask, (keys >> _BITS) & mask, keys & mask],
                    axis=1) - _OFF


class ScoreVolume:
    """Sparse per-class voxel volumes of summed detector votes.

    Args:
        classes: the detector's classes, in channel order.
        camera: intrinsics of the score and depth images.
        config: volume and detection settings.
        up: (3,) the map frame's up direction, for the bounding volumes (boxes of the class's
            width and height); None: cubes of the width.
    """

    def __init__(self, classes: tuple[ObjectClass, ...], camera: PinholeCamera,
                 config: DetectionConfig | None = None, up: np.ndarray | None = None) -> None:
        if not classes:
            raise ConfigError("ScoreVolume: no classes")
        self.classes = tuple(classes)
        self.camera = camera
        self.config = config or DetectionConfig()
        self.up = None if up is None else np.asarray(up, np.float64) / np.linalg.norm(up)
        self._keys: list[list[np.ndarray]] = [[] for _ in classes]
        self._votes: list[list[np.ndarray]] = [[] for _ in classes]
        self._frames: list[list[np.ndarray]] = [[] for _ in classes]
        cam = camera
        vv, uu = np.mgrid[0 : cam.height, 0 : cam.width]
        self._xn = ((uu - cam.cx) / cam.fx).astype(np.float64)
        self._yn = ((vv - cam.cy) / cam.fy).astype(np.float64)
        self.n_frames = 0

    def add(self, scores: np.ndarray, depth: np.ndarray, T_w_c: np.ndarray,
            frame: int, weight: float = 1.0, baseline_m: float | None = None) -> None:
        """Vote with one frame.

        Args:
            scores: (H, W, C) float scores >= 0, C = number of classes.
            depth: (H, W) depth z (m) of the same pixels; 0 = none.
            T_w_c: (4, 4) camera pose in the map frame.
            frame: the frame's index (counted per detection).
            weight: the frame's share of a view: its votes are multiplied by it (1 for
                keyframes only; keyframes / frames when every frame votes, so that the
                summed vote stays in units of keyframe views and `threshold` its meaning).
            baseline_m: the stereo baseline (m) the depth came from; with the config's
                `disparity_sigma_px` > 0 each vote is spread along its ray as a Gaussian of
                sigma_z = z^2 sigma_d / (fx b) (5 samples over +-2 sigma) instead of landing
                in one voxel. None: no spread.

        Raises:
            FabslamError: shapes do not match the camera or the classes.
        """
        cam, cfg = self.camera, self.config
        s = np.asarray(scores, np.float32)
        if s.ndim == 2:
            s = s[:, :, None]
        if s.shape != (cam.height, cam.width, len(self.classes)):
            raise FabslamError(f"score volume: scores are {s.shape}, expected "
                               f"({cam.height}, {cam.width}, {len(self.classes)})")
        if np.shape(depth) != (cam.height, cam.width):
            raise FabslamError(f"score volume: depth is {np.shape(depth)}, expected "
                               f"({cam.height}, {cam.width})")
        d = np.asarray(depth, np.float64)
        valid = np.isfinite(d) & (d > 0) & (d <= cfg.depth_max_m)
        T = np.asarray(T_w_c, np.float64)
        spread = baseline_m is not None and cfg.disparity_sigma_px > 0
        for c, cls in enumerate(self.classes):
            ok = valid & (s[:, :, c] > cfg.min_score)
            if not ok.any():
                continue
            z = d[ok]
            ray = np.stack([self._xn[ok], self._yn[ok], np.ones_like(z)], axis=1)
            norm = np.linalg.norm(ray, axis=1)
            area = cls.width_m * cls.vertical_m
            w = weight * s[:, :, c][ok].astype(np.float64) * z**2 / (cam.fx * cam.fy * area)
            if spread:
                assert baseline_m is not None
                sigma_z = z**2 * cfg.disparity_sigma_px / (cam.fx * baseline_m)
                z = (z[None, :] + _SPLAT_T[:, None] * sigma_z[None, :]).reshape(-1)
                w = (_SPLAT_W[:, None] * w[None, :]).reshape(-1)
                ray = np.tile(ray, (len(_SPLAT_T), 1))
                norm = np.tile(norm, len(_SPLAT_T))
            # push the vote half the object's size behind the visible surface, along the ray
            z_c = z + 0.5 * cls.width_m / norm
            p = (ray * z_c[:, None]) @ T[:3, :3].T + T[:3, 3]
            keys = _pack(np.floor(p / cfg.voxel_m))
            uk, inv = np.unique(keys, return_inverse=True)
            self._keys[c].append(uk)
            self._votes[c].append(np.bincount(inv.reshape(-1), weights=w, minlength=len(uk)))
            self._frames[c].append(np.full(len(uk), frame, np.int64))
        self.n_frames += 1

    def volume(self, c: int) -> tuple[np.ndarray, np.ndarray]:
        """Centres (M, 3) of the occupied voxels of class c and their summed votes (M,)."""
        if not self._keys[c]:
            return np.zeros((0, 3)), np.zeros(0)
        keys = np.concatenate(self._keys[c])
        uk, inv = np.unique(keys, return_inverse=True)
        votes = np.bincount(inv.reshape(-1), weights=np.concatenate(self._votes[c]),
                            minlength=len(uk))
        return (_unpack(uk) + 0.5) * self.config.voxel_m, votes

    def detect(self) -> list[Detection]:
        """Threshold and non-maximum suppression of every class's summed volume.

        For each voxel the votes within the class's bounding volume (a box of the class's
        width and height centred on it, its sides along the map axes) are summed; the best
        voxel above the threshold becomes a detection (if enough frames voted in it), every
        candidate within twice the bounding volume is suppressed, and so on; last, where
        detections (of any class) whose bounding boxes overlap only the best one stays.

        Raises:
            FabslamError: no frame was added.
        """
        if self.n_frames == 0:
            raise FabslamError("score volume: empty (no frame was added)")
        cfg = self.config
        out: list[Detection] = []
        for c, cls in enumerate(self.classes):
            if not self._keys[c]:
                continue
            keys = np.concatenate(self._keys[c])
            frames = np.concatenate(self._frames[c])
            uk, inv = np.unique(keys, return_inverse=True)
            inv = inv.reshape(-1)
            votes = np.bincount(inv, weights=np.concatenate(self._votes[c]), minlength=len(uk))
            pos = (_unpack(uk) + 0.5) * cfg.voxel_m
            r = max(0.5 * cls.width_m, cfg.voxel_m)
            q = pos
            if self.up is not None:
                # scale heights so that the bounding box becomes a cube of half-side r
                q = pos + np.outer(pos @ self.up, self.up) * (cls.width_m / cls.vertical_m - 1.0)
            tree = cKDTree(q)
            smooth = np.zeros(len(uk))
            # in chunks: the pairs within a bounding volume of every voxel at once would take
            # gigabytes for a long drive
            for a in range(0, len(uk), _CHUNK):
                sub = cKDTree(q[a : a + _CHUNK])
                near = sub.sparse_distance_matrix(tree, r, p=np.inf, output_type="coo_matrix")
                smooth[a : a + _CHUNK] = np.bincount(near.row, weights=votes[near.col],
                                                     minlength=len(sub.data))
            # candidates in decreasing summed vote; each accepted one suppresses its neighbours
            order = np.argsort(-smooth, kind="stable")
            order = order[smooth[order] >= cfg.threshold]
            # the frames that voted in each voxel, voxel by voxel (CSR): a candidate's frames
            # are then read from its members' slices instead of a pass over every vote
            by_voxel = np.argsort(inv, kind="stable")
            frames_by_voxel = frames[by_voxel]
            start = np.concatenate([[0], np.cumsum(np.bincount(inv, minlength=len(uk)))])
            del by_voxel
            suppressed = np.zeros(len(uk), bool)
            for i in order:
                if suppressed[i]:
                    continue
                members = np.asarray(tree.query_ball_point(q[i], r, p=np.inf), np.int64)
                n_frames = len(np.unique(np.concatenate(
                    [frames_by_voxel[start[m] : start[m + 1]] for m in members])))
                around = tree.query_ball_point(q[i], 2 * r, p=np.inf)
                suppressed[np.asarray(around, np.int64)] = True
                if n_frames < cfg.min_frames:
                    continue
                w = votes[members]
                centre = (pos[members] * w[:, None]).sum(0) / w.sum()
                out.append(Detection(c, cls.name, centre, float(smooth[i]), int(n_frames)))
        return _one_object_per_place(out, self.classes, self.up)


def _one_object_per_place(dets: list[Detection], classes: tuple[ObjectClass, ...],
                          up: np.ndarray | None = None) -> list[Detection]:
    """Non-maximum suppression across detections of all classes: best score first, a
    detection whose bounding box (its class's width and height, centred on it) overlaps one
    already kept is dropped. Two objects cannot take the same space; a detector's confusion
    between classes is consistent across views, so it survives the summing as weaker
    detections of the other classes inside a true object (town seed 6: four "bollards" and a
    second "cabinet" 0.4-0.9 m from a cabinet's centre, all outside the earlier test of
    centres closer than half the larger width)."""
    keep: list[Detection] = []
    for d in sorted(dets, key=lambda d: -d.score):
        cd = classes[d.class_index]
        ok = True
        for k in keep:
            ck = classes[k.class_index]
            delta = k.position - d.position
            if up is None:  # boxes of the widths in every direction
                horiz, vert = float(np.abs(delta).max()), 0.0
                reach_v = np.inf
            else:
                v = float(delta @ up)
                horiz, vert = float(np.linalg.norm(delta - v * up)), abs(v)
                reach_v = 0.5 * (ck.vertical_m + cd.vertical_m)
            if horiz < 0.5 * (ck.width_m + cd.width_m) and vert < reach_v:
                ok = False
                break
        if ok:
            keep.append(d)
    return keep


@dataclass(frozen=True)
class ScoreFolder:
    """A folder of per-frame score images (layout in the module docstring).

    Attributes:
        root: the folder.
        classes: the classes, in channel order.
        paths: one file per frame.
    """

    root: Path
    classes: tuple[ObjectClass, ...]
    paths: tuple[Path, ...]

    def read(self, frame: int, height: int, width: int) -> np.ndarray:
        """(H, W, C) float32 scores of one frame.

        Raises:
            DatasetError: unreadable file, wrong size or wrong number of channels.
        """
        path = self.paths[frame]
        if path.suffix == ".npy":
            try:
                s = np.load(path, allow_pickle=False)
            except (OSError, ValueError) as exc:
                raise DatasetError(f"{path}: cannot read score array ({exc})") from exc
            if s.dtype.kind not in "fiu":
                raise DatasetError(f"{path}: score array has dtype {s.dtype}, expected float")
            s = s.astype(np.float32)
        else:
            img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            if img is None:
                raise DatasetError(f"{path}: cannot read score image")
            if img.dtype != np.uint8:
                raise DatasetError(f"{path}: score image is {img.dtype}, expected 8-bit")
            if img.ndim == 3:
                img = img[:, :, 2::-1] if img.shape[2] >= 3 else img
            s = img.astype(np.float32) / 255.0
        if s.ndim == 2:
            s = s[:, :, None]
        n = len(self.classes)
        if s.ndim != 3 or s.shape[:2] != (height, width):
            raise DatasetError(f"{path}: score image is {s.shape[1] if s.ndim > 1 else '?'}x"
                               f"{s.shape[0]}, the camera is {width}x{height}")
        if path.suffix == ".png" and s.shape[2] == 3 and n < 3:
            s = s[:, :, :n]
        if s.shape[2] != n:
            raise DatasetError(f"{path}: {s.shape[2]} score channel(s), {self.root} has {n} "
                               "class(es)")
        if not np.all(np.isfinite(s)) or s.min() < 0:
            raise DatasetError(f"{path}: scores must be finite and >= 0")
        return s


_FRAME_FILE = re.compile(r"^(\d+)\.(npy|png)$")


def read_score_folder(root: str | Path, n_frames: int,
                      sequence_frames: int | None = None) -> ScoreFolder:
    """The score images of the first `n_frames` frames of a sequence.

    Args:
        root: the folder.
        n_frames: frames used.
        sequence_frames: frames of the whole sequence (when only its first `n_frames` are
            used, e.g. `run --frames`): the folder must hold one file for each of them.

    Raises:
        DatasetError: missing folder, a bad classes.txt, or not exactly one score file per
            frame (named %06d by frame index).
    """
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{root}: score folder not found")
    files: dict[int, Path] = {}
    for p in sorted(root.iterdir()):
        m = _FRAME_FILE.match(p.name)
        if m:
            k = int(m.group(1))
            if k in files:
                raise DatasetError(f"{p}: frame {k} has two score files ({files[k].name})")
            files[k] = p
    total = n_frames if sequence_frames is None else max(sequence_frames, n_frames)
    if len(files) != total or (files and max(files) != total - 1):
        raise DatasetError(f"{root}: {len(files)} score file(s) for {total} frames (expected "
                           f"one per frame, 000000 to {total - 1:06d})")
    classes_txt = root / "classes.txt"
    if classes_txt.is_file():
        classes = []
        for ln, line in enumerate(classes_txt.read_text().splitlines(), 1):
            parts = line.split("#")[0].split()
            if not parts:
                continue
            try:
                if len(parts) > 3:
                    raise ValueError("too many fields")
                sizes = [float(v) for v in parts[1:]]
                classes.append(ObjectClass(parts[0], *sizes))
            except (ValueError, ConfigError) as exc:
                raise DatasetError(f"{classes_txt}:{ln}: expected 'name width_m [height_m]', found "
                                   f"{line!r}") from exc
        if not classes:
            raise DatasetError(f"{classes_txt}: no classes")
    else:
        first = files[0]
        if first.suffix == ".npy":
            shape = np.load(first, mmap_mode="r", allow_pickle=False).shape
            n = 1 if len(shape) == 2 else shape[2]
        else:
            img = cv2.imread(str(first), cv2.IMREAD_UNCHANGED)
            if img is None:
                raise DatasetError(f"{first}: cannot read score image")
            n = 1 if img.ndim == 2 else 3
        classes = [ObjectClass(f"class{k}") for k in range(n)]
    return ScoreFolder(root, tuple(classes), tuple(files[k] for k in range(n_frames)))
