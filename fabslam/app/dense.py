"""Dense maps of a run or of a multi-session map: depth per keyframe (stereo SGBM, or the exact
depth images a sequence ships, e.g. the synthetic town's), fused along the optimised keyframe
poses into a TSDF volume, and per-frame detector scores summed into voxel volumes (3-D
objects). Always computed from the poses as they are now, so a map whose poses changed (a new
session, a merge) is re-fused on its next export.

Files (`write_dense`, into a run or export folder):

    cloud.ply         the fused surface points (map frame, m), RGB from cam0's grey levels
    mesh.ply          (with mesh) the fused triangle mesh
    objects.json      (with score images) detections: class, position (map frame), score,
                      frames that saw it; plus classes and settings
    plots/cloud.png   top view of the cloud coloured by height, trajectories and objects

A map with sessions in several components (not joined by closures) has no common frame: the
component of the first session is written as above, every other one as cloud_<k>.ply etc.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np

from backend.dense.fusion import DenseCloud, DenseMesh, FusionConfig, TsdfFusion, block_count_for
from backend.dense.io import plot_cloud_top, write_ply_cloud, write_ply_mesh
from backend.dense.scores import (
    Detection,
    DetectionConfig,
    ObjectClass,
    ScoreFolder,
    ScoreVolume,
    read_score_folder,
)
from backend.maps.sessions import SessionMap
from fabslam.core.atomic import write_text_atomic
from fabslam.core.camera import StereoCamera
from fabslam.core.errors import DatasetError
from fabslam.core.jsonutil import dumps
from fabslam.core.progress import Progress, no_progress
from sequences import open_sequence
from sequences.base import Sequence
from vo_frontend.depth import SgbmConfig, StereoDepth

DepthSource = Literal["sgbm", "exact"]
# the synthetic town's depth images: uint16, m = value / 256 (sequences.synthetic.generate)
EXACT_DEPTH_SCALE = 256.0


@dataclass(frozen=True)
class DenseConfig:
    """What to build and how.

    Attributes:
        cloud: fuse a TSDF volume and extract its cloud.
        mesh: also extract the triangle mesh.
        depth: "sgbm" (stereo matching) or "exact" (depth images beside the sequence:
            `<root>/../../depth/<name>/%06d.png`, the synthetic town's layout).
        fusion, sgbm, detection: component settings.
    """

    cloud: bool = True
    mesh: bool = False
    depth: DepthSource = "sgbm"
    fusion: FusionConfig = field(default_factory=FusionConfig)
    sgbm: SgbmConfig = field(default_factory=SgbmConfig)
    detection: DetectionConfig = field(default_factory=DetectionConfig)

    def __post_init__(self) -> None:
        if self.depth not in ("sgbm", "exact"):
            raise DatasetError(f"DenseConfig.depth must be 'sgbm' or 'exact', found {self.depth!r}")


@dataclass(frozen=True)
class DenseComponent:
    """The dense map of one frame (a run, or one component of a map).

    Attributes:
        sessions: the map sessions fused into it (0 for a run).
        cloud, mesh: the fused surface (None when not asked).
        objects: detections (None without score images).
        classes: the detector's classes.
        trajectories: (label, (K, 3) keyframe positions) for the figure.
        up: (3,) up direction of the frame (mean of the cameras' -y axes).
    """

    sessions: tuple[int, ...]
    cloud: DenseCloud | None
    mesh: DenseMesh | None
    objects: tuple[Detection, ...] | None
    classes: tuple[ObjectClass, ...]
    trajectories: tuple[tuple[str, np.ndarray], ...]
    up: np.ndarray


@dataclass(frozen=True)
class DenseResult:
    """Dense maps and the report of how they were made."""

    components: tuple[DenseComponent, ...]
    report: dict


def exact_depth_paths(seq: Sequence) -> list[Path] | None:
    """Depth images beside a sequence in the synthetic town's layout, or None."""
    folder = seq.root.parent.parent / "depth" / seq.root.name
    if not folder.is_dir():
        return None
    paths = [folder / p.with_suffix(".png").name for p in seq.left_paths]
    return paths if all(p.is_file() for p in paths) else None


def _read_exact_depth(path: Path, seq: Sequence) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    cam = seq.intrinsics
    if img is None or img.dtype != np.uint16:
        raise DatasetError(f"{path}: cannot read a 16-bit depth image")
    if img.shape != (cam.height, cam.width):
        raise DatasetError(f"{path}: depth image is {img.shape[1]}x{img.shape[0]}, calibration "
                           f"says {cam.width}x{cam.height}")
    return img.astype(np.float32) / np.float32(EXACT_DEPTH_SCALE)


class _Depth:
    """Depth of a sequence's frames from the chosen source."""

    def __init__(self, seq: Sequence, config: DenseConfig) -> None:
        self.seq = seq
        self.paths = exact_depth_paths(seq) if config.depth == "exact" else None
        self.sgbm = None
        if config.depth == "exact" and self.paths is None:
            raise DatasetError(f"{seq.root}: --depth exact needs depth images in "
                               f"{seq.root.parent.parent / 'depth' / seq.root.name}; none found")
        if config.depth == "sgbm":
            if not (seq.is_stereo and isinstance(seq.camera, StereoCamera)):
                hint = (" (its depth images could be used with --depth exact)"
                        if exact_depth_paths(seq) else "")
                raise DatasetError(f"{seq.root}: monocular sequence without depth images: no "
                                   f"dense cloud can be made{hint}")
            self.sgbm = StereoDepth(seq.camera, config.sgbm)

    def __call__(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(depth (H, W) m, left image (H, W) uint8) of frame k."""
        frame = self.seq[k]
        if self.sgbm is not None:
            assert frame.right is not None  # a StereoDepth is made for stereo sequences only
            return self.sgbm(frame.left, frame.right), frame.left
        assert self.paths is not None  # without stereo, the depth images were found
        return _read_exact_depth(self.paths[k], self.seq), frame.left


def _fuse(
    parts: list[tuple[int, str, Sequence, np.ndarray, np.ndarray, ScoreFolder | None]],
    config: DenseConfig, progress: Progress, timing: dict,
) -> DenseComponent:
    """Fuse the keyframes of one or more sessions that share a frame.

    parts: (session, label, sequence, per-frame poses (N, 4, 4), keyframe frame indices,
    score folder or None).
    """
    cam = parts[0][2].intrinsics
    all_T = np.concatenate([T[frames] for _, _, _, T, frames, _ in parts])
    up = -all_T[:, :3, 1].mean(axis=0)
    up /= np.linalg.norm(up)
    fusion = None
    if config.cloud:
        fusion = TsdfFusion(cam, config.fusion, block_count_for(all_T, config.fusion))
    folders = [p[5] for p in parts if p[5] is not None]
    volume = None
    if folders:
        classes = folders[0].classes
        for f in folders[1:]:
            if f.classes != classes:
                raise DatasetError(f"{f.root}: classes {[c.name for c in f.classes]} differ "
                                   f"from {folders[0].root}'s {[c.name for c in classes]}")
        volume = ScoreVolume(classes, cam, config.detection, up=up)
    every_frame = volume is not None and config.detection.frames == "all"

    def voting(seq: Sequence, frames: np.ndarray, scores: ScoreFolder | None) -> np.ndarray:
        """The frames a session processes: its keyframes, or with `frames: all` (and score
        images) every frame from its first keyframe on (each carried by its keyframe's
        optimised pose in T_w_frame)."""
        if every_frame and scores is not None and len(frames):
            return np.arange(int(frames[0]), len(seq))
        return frames

    total = sum(len(voting(p[2], p[4], p[5])) for p in parts)
    done = 0
    progress(0, total, "dense")
    trajectories = []
    for session, label, seq, T, frames, scores in parts:
        depth = _Depth(seq, config)
        trajectories.append((label, T[frames, :3, 3]))
        keyframes = set(int(k) for k in frames)
        todo = voting(seq, frames, scores)
        # every frame's votes weigh keyframes / frames: the summed vote stays in units of
        # keyframe views, as DetectionConfig.threshold was chosen
        share = len(frames) / max(len(todo), 1)
        baseline = seq.camera.baseline_m if isinstance(seq.camera, StereoCamera) else None
        for k in todo:
            t0 = time.perf_counter()
            d, img = depth(int(k))
            t1 = time.perf_counter()
            is_key = int(k) in keyframes
            if fusion is not None and is_key:
                fusion.integrate(d, img, T[k], session=session)
            t2 = time.perf_counter()
            if volume is not None and scores is not None:
                volume.add(scores.read(int(k), cam.height, cam.width), d, T[k],
                           frame=session * 1_000_000 + int(k), weight=share,
                           baseline_m=baseline if config.depth == "sgbm" else None)
            t3 = time.perf_counter()
            timing["depth_s"] += t1 - t0
            timing["fusion_s"] += t2 - t1
            timing["scores_s"] += t3 - t2
            timing["keyframes"] += int(is_key)
            timing["frames"] += 1
            done += 1
            progress(done, total, "dense")
    cloud = mesh = None
    if fusion is not None:
        t0 = time.perf_counter()
        mesh = fusion.mesh()
        cloud = DenseCloud(mesh.vertices, mesh.colors)
        timing["extract_s"] += time.perf_counter() - t0
        timing["blocks"] += fusion.n_blocks
        timing["volume_bytes"] += fusion.memory_bytes
        # the volume (about 0.5 GB for a 600-frame drive at 0.1 m) is released before the
        # detection's own arrays are built, so that the two do not add up in the peak
        fusion = None
        if not config.mesh:
            mesh = None
    objects = None
    if volume is not None:
        t0 = time.perf_counter()
        objects = tuple(volume.detect())
        timing["detect_s"] += time.perf_counter() - t0
    return DenseComponent(tuple(p[0] for p in parts), cloud, mesh, objects,
                          volume.classes if volume is not None else (), tuple(trajectories), up)


def _timing() -> dict:
    return {"keyframes": 0, "frames": 0, "depth_s": 0.0, "fusion_s": 0.0, "scores_s": 0.0,
            "extract_s": 0.0, "detect_s": 0.0, "blocks": 0, "volume_bytes": 0}


def _report(components: tuple[DenseComponent, ...], config: DenseConfig, timing: dict) -> dict:
    n = max(timing["keyframes"], 1)
    rep = {
        "depth": config.depth,
        "voxel_m": config.fusion.voxel_m,
        "depth_max_m": config.fusion.depth_max_m,
        "keyframes_fused": timing["keyframes"],
        "frames_processed": timing["frames"],
        "seconds": {k: round(timing[k], 3) for k in ("depth_s", "fusion_s", "scores_s",
                                                        "extract_s", "detect_s")},
        # each time over the frames it is spent on: only keyframes are fused, while depth
        # and votes are computed for every frame processed (with score images and
        # detection.frames "all" every frame from the first keyframe on, else the keyframes)
        "ms_per_keyframe_fused": {"fusion": round(1e3 * timing["fusion_s"] / n, 1)},
        "ms_per_frame_processed": {
            k: round(1e3 * timing[f"{k}_s"] / max(timing["frames"], 1), 1)
            for k in ("depth", "scores")},
        "blocks": timing["blocks"],
        "volume_mb": round(timing["volume_bytes"] / 2**20, 1),
        "components": [],
    }
    if any(c.objects is not None for c in components):
        d = config.detection
        rep["detection"] = {"voxel_m": d.voxel_m, "min_score": d.min_score,
                            "threshold": d.threshold, "min_frames": d.min_frames,
                            "depth_max_m": d.depth_max_m, "frames": d.frames,
                            "disparity_sigma_px": d.disparity_sigma_px}
    for i, c in enumerate(components):
        entry: dict[str, Any] = {"sessions": list(c.sessions), "files": _names(i)}
        if c.cloud is not None:
            entry["points"] = len(c.cloud)
        if c.mesh is not None:
            entry["triangles"] = len(c.mesh.triangles)
        if c.objects is not None:
            entry["objects"] = len(c.objects)
        rep["components"].append(entry)
    return rep


def _names(i: int) -> dict[str, str]:
    sfx = "" if i == 0 else f"_{i}"
    return {"cloud": f"cloud{sfx}.ply", "mesh": f"mesh{sfx}.ply", "objects": f"objects{sfx}.json",
            "plot": f"plots/cloud{sfx}.png"}


def dense_run(
    seq: Sequence, T_w_frame: np.ndarray, keyframe_frames: np.ndarray, config: DenseConfig,
    scores: str | Path | None = None, progress: Progress | None = None,
    sequence_frames: int | None = None,
) -> DenseResult:
    """Dense map of one run.

    Args:
        seq: the sequence.
        T_w_frame: (N, 4, 4) optimised per-frame cam0 poses.
        keyframe_frames: (K,) frame indices to fuse (the keyframes).
        config: what to build.
        scores: folder of per-frame score images (backend.dense.scores layout), or None.
        progress: called per fused keyframe.
        sequence_frames: frames of the whole sequence when `seq` is its head (the score
            folder holds one file for each).

    Raises:
        DatasetError: no depth can be had (monocular, no depth images), bad score images.
        FabslamError: the volume holds no surface.
    """
    folder = None
    if scores is not None:
        folder = read_score_folder(scores, len(seq), sequence_frames)
    timing = _timing()
    comp = _fuse([(0, seq.name, seq, np.asarray(T_w_frame), np.asarray(keyframe_frames),
                   folder)], config, progress or no_progress, timing)
    return DenseResult((comp,), _report((comp,), config, timing))


def dense_map(
    smap: SessionMap, config: DenseConfig, scores: str | Path | None = None,
    progress: Progress | None = None,
) -> DenseResult:
    """Dense maps of a multi-session map in its components' common frames, from the map's
    current poses. Each session's sequence is re-read from its source folder.

    Args:
        scores: a folder with one score folder per session, named by session index (00, 01,
            ...); a session without one contributes no votes.

    Raises:
        DatasetError: a session's sequence cannot be read or gives no depth; bad score images.
    """
    comps = []
    timing = _timing()
    if scores is not None:
        if not Path(scores).is_dir():
            raise DatasetError(f"{scores}: score folder not found")
        if not any((Path(scores) / f"{s:02d}").is_dir() for s in range(len(smap.sessions))):
            raise DatasetError(f"{scores}: no score folder for any session (expected "
                               f"{scores}/00, {scores}/01, ...)")
    for members in smap.components():
        parts = []
        for s in members:
            sess = smap.sessions[s]
            try:
                seq = open_sequence(Path(sess.source))
            except DatasetError as exc:
                raise DatasetError(f"session {s} ({sess.name}): its sequence cannot be read "
                                   f"for the dense map: {exc}") from exc
            n, n_all = len(sess.timestamps), len(seq)
            if n_all < n:
                raise DatasetError(f"{sess.source}: {n_all} frames, the map's session {s} "
                                   f"has {n}")
            seq = seq.head(n)
            folder = None
            if scores is not None:
                sub = Path(scores) / f"{s:02d}"
                folder = read_score_folder(sub, n, n_all) if sub.is_dir() else None
            frames = np.array(sorted(kf.frame_index for kf in sess.vo.keyframes), np.int64)
            parts.append((s, f"{s}: {sess.name}", seq, smap.frame_poses(s), frames, folder))
        comps.append(_fuse(parts, config, progress or no_progress, timing))
    comps_t = tuple(comps)
    return DenseResult(comps_t, _report(comps_t, config, timing))


def write_dense(folder: Path, result: DenseResult) -> list[str]:
    """Write the dense files into `folder` (an atomic output folder being built).

    Returns:
        The files written, relative to `folder`.
    """
    written = []
    for i, c in enumerate(result.components):
        names = _names(i)
        if c.cloud is not None:
            write_ply_cloud(folder / names["cloud"], c.cloud)
            written.append(names["cloud"])
        if c.mesh is not None:
            write_ply_mesh(folder / names["mesh"], c.mesh)
            written.append(names["mesh"])
        if c.objects is not None:
            doc = {
                "frame": "the map frame of the trajectories (m)",
                "classes": [{"name": k.name, "width_m": k.width_m, "height_m": k.height_m}
                            for k in c.classes],
                "settings": result.report.get("detection"),
                "objects": [d.to_json() for d in c.objects],
            }
            write_text_atomic(folder / names["objects"], dumps(doc))
            written.append(names["objects"])
        if c.cloud is not None:
            pos = np.array([d.position for d in c.objects]) if c.objects else None
            plot_cloud_top(folder / names["plot"], c.cloud.points, c.up,
                           title=f"{len(c.cloud)} points, sessions {list(c.sessions)}",
                           trajectories=list(c.trajectories), objects=pos)
            written.append(names["plot"])
    return written
