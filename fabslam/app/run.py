"""`fabslam run` as library calls: one sequence into a run folder, or into a map.

    run_sequence(path, out_dir, config)     what `fabslam run SEQ --out DIR` does
    run_into_map(path, map_dir, config)     what `fabslam run SEQ --map MAPDIR` does

Both take paths (the sequence folder, the vocabulary and GPS files) and return a typed
summary whose `as_dict()` is the JSON the command prints. For sequences and vocabularies
already in memory, use `pipeline.process_sequence` and `multisession.add_session`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from appearance.vocabulary import load_vocabulary
from backend.evaluation.metrics import compare
from backend.gps.readers import read_gps
from backend.maps.sessions import SessionMap, calibration_differences, update_map
from fabslam.app.dense import DenseConfig, dense_map, dense_run
from fabslam.app.export import EXPORT_LEGACY, write_export
from fabslam.app.mapreport import MapAccuracy, evaluate_map
from fabslam.app.multisession import MapUpdate, add_session
from fabslam.app.pipeline import (
    RunConfig,
    RunResult,
    is_monocular,
    process_sequence,
    write_run,
)
from fabslam.app.refine import check_refinable, refine_run
from fabslam.core.atomic import check_output_dir
from fabslam.core.camera import StereoCamera
from fabslam.core.config import to_dict
from fabslam.core.errors import ConfigError, MapError
from fabslam.core.poses_io import Trajectory
from fabslam.core.progress import Progress, no_progress
from sequences import open_sequence
from sequences.base import Sequence as ImageSequence

logger = logging.getLogger(__name__)

# What a run folder written before output markers holds.
RUN_LEGACY = ("report.json", "trajectory.kitti.txt")

# The accuracy figures a run's summary shows (all of `compare(...).metrics` is in report.json).
SUMMARY_METRICS = ("ate_rmse_m", "end_drift_pct", "kitti_t_err_pct")


def open_input(path: str | Path, fmt: str | None = None, frames: int | None = None
               ) -> ImageSequence:
    """Open a sequence (format detected unless `fmt` is given), only its first `frames`."""
    seq = open_sequence(path, fmt)
    if frames is not None:
        seq = seq.head(frames)
    logger.info("%s: %d frames (%s)", seq.name, len(seq), seq.fmt)
    return seq


@dataclass(frozen=True)
class GpsSummary:
    """GPS fusion figures of a run: fixes used, RMSE of the fused trajectory against them (m),
    the estimated receiver clock offset (s)."""

    fixes_used: int
    gps_rmse_m: float
    offset_s: float

    def as_dict(self) -> dict[str, Any]:
        return {"fixes_used": self.fixes_used, "gps_rmse_m": self.gps_rmse_m,
                "offset_s": self.offset_s}


@dataclass(frozen=True)
class RunSummary:
    """What `run_sequence` did: the summary `fabslam run --out` prints.

    Attributes:
        out: the run folder (its report.json holds everything, `config` included).
        frames, keyframes, segments: counts (segments: tracking segments, >1 after a loss).
        loops_accepted: loop closures the optimiser kept.
        frames_per_s: VO throughput after the first frame (None for one frame).
        gps: fusion figures when a GPS log was fused.
        metrics: SUMMARY_METRICS against ground truth when the sequence has one.
        config: the resolved run configuration.
    """

    out: Path
    frames: int
    keyframes: int
    segments: int
    loops_accepted: int
    frames_per_s: float | None
    gps: GpsSummary | None
    metrics: dict[str, float | None] | None
    config: RunConfig
    dense: dict[str, Any] | None = None
    refine: dict[str, Any] | None = None

    @classmethod
    def of(cls, out: Path, result: RunResult, config: RunConfig) -> RunSummary:
        report = result.report
        counts = report["counts"]
        gps = report["gps"]
        metrics = report.get("metrics")
        return cls(
            out=out, frames=counts["frames"], keyframes=counts["keyframes"],
            segments=counts["segments"], loops_accepted=counts["loops_accepted"],
            frames_per_s=report["throughput"]["frames_per_s_after_first"],
            gps=None if gps is None else GpsSummary(gps["fixes_used"], gps["gps_rmse_m"],
                                                    gps["offset_s"]),
            metrics={k: metrics[k] for k in SUMMARY_METRICS} if metrics else None,
            config=config,
            refine=refine_summary(report),
        )

    def as_dict(self) -> dict[str, Any]:
        """The printed JSON: out, counts, frames_per_s, gps (if fused), metrics flattened in
        (if ground truth); the configuration is in report.json, not here."""
        out: dict[str, Any] = {
            "out": str(self.out), "frames": self.frames, "keyframes": self.keyframes,
            "segments": self.segments, "loops_accepted": self.loops_accepted,
            "frames_per_s": self.frames_per_s,
        }
        if self.gps is not None:
            out["gps"] = self.gps.as_dict()
        if self.dense is not None:
            out["dense"] = self.dense
        if self.refine is not None:
            out["refine"] = self.refine
        if self.metrics:
            out.update(self.metrics)
        return out


def refine_summary(report: dict[str, Any]) -> dict[str, Any] | None:
    """What the summary shows of a refinement: status (and reason), keyframes registered,
    reprojection error after (px), the stereo check's warning, the VO pass's
    SUMMARY_METRICS; None without one."""
    refine = report.get("refine")
    if refine is None:
        return None
    out = {k: refine[k] for k in ("status", "reason", "keyframes_registered", "points",
                                  "mean_reprojection_px_after", "warning") if k in refine}
    vo_metrics = report.get("vo_pass", {}).get("metrics")
    out["vo"] = {k: vo_metrics[k] for k in SUMMARY_METRICS} if vo_metrics else None
    return out


def run_sequence(
    sequence: str | Path,
    out_dir: str | Path,
    config: RunConfig | None = None,
    *,
    fmt: str | None = None,
    frames: int | None = None,
    vocabulary: str | Path | None = None,
    gps: str | Path | None = None,
    progress: Progress = no_progress,
    force: bool = False,
    dense: DenseConfig | None = None,
    scores: str | Path | None = None,
    dense_progress: Progress = no_progress,
) -> RunSummary:
    """Stereo VO, loop closing and the robust pose graph of one sequence, written into a run
    folder (see `pipeline.write_run`: trajectories, graph, loops, report.json, plots).

    Args:
        sequence: the sequence folder (KITTI, EuRoC, TUM, image folder, synthetic).
        out_dir: the run folder: absent, empty or a previous run folder (replaced
            atomically when complete).
        config: run settings (default `RunConfig()`); stored in report.json under "config".
        fmt: force the sequence format.
        frames: only the first N frames.
        vocabulary: a FAB-MAP vocabulary file for loop closing; without one (or with
            `config.loops.enabled` False) loops are not closed.
        gps: a GPS log to fuse (its frame and clock offset are estimated).
        progress: callback over frames.
        force: replace `out_dir` even if it holds files fabslam did not write.
        dense: dense maps to fuse along the optimised poses (`fabslam.app.dense`), or None.
        scores: with `dense`, the folder of per-frame detector score images.
        dense_progress: callback over the fused keyframes.

    Raises:
        DatasetError, ConfigError, FabslamError: bad input, named; nothing is written.
        OutputError: `out_dir` is a file, or holds files fabslam did not write (and not
            `force`); refused before the run, not after it.
    """
    config = config or RunConfig()
    check_output_dir(out_dir, "run", RUN_LEGACY, force)
    seq = open_input(sequence, fmt, frames)
    # A score folder holds one image per frame of the whole sequence, not only of its head.
    n_all = len(open_sequence(sequence, fmt)) if frames is not None and scores else len(seq)
    # The inputs are checked before any warning, so that a warning never precedes the real
    # error (a monocular sequence used to get "no --vocab" first).
    mono = is_monocular(seq, config)  # raises for stereo asked of a monocular sequence
    if config.refine.enabled:
        check_refinable(seq, mono)
    fixes = read_gps(gps) if gps is not None else None
    vocab = None
    if config.loops.enabled and vocabulary is not None:
        vocab = load_vocabulary(vocabulary)
    elif config.loops.enabled:
        # Monocular runs close loops too (Sim(3) closures), so they get the warning too.
        logger.warning("no --vocab given: loops are not closed (train one with `fabslam vocab "
                       "train` on images of your environment)")
    result = process_sequence(seq, config, vocab, progress=progress, gps=fixes)
    # With "config", what repeats the run: `fabslam run SEQUENCE [--format F] [--frames N]
    # [--vocab V] [--gps G] --config report.json`.
    inputs = {"sequence": str(sequence), "format": fmt, "frames": frames,
              "vocabulary": None if vocabulary is None else str(vocabulary),
              "gps": None if gps is None else str(gps)}
    result = replace(result, report={**result.report, "inputs": inputs})
    vo_pass = None
    if config.refine.enabled:
        vo_pass, result = result, refine_run(seq, result, config.refine)
    dense_result = None
    if dense is not None:
        keyframes = np.array(sorted(kf.frame_index for kf in result.vo.keyframes))
        dense_result = dense_run(seq, result.T_w_frame, keyframes, dense, scores,
                                 progress=dense_progress, sequence_frames=n_all)
    write_run(out_dir, seq, result, force=force, dense=dense_result, vo_pass=vo_pass)
    summary = RunSummary.of(Path(out_dir), result, config)
    return summary if dense_result is None else replace(summary, dense=dense_result.report)


@dataclass(frozen=True)
class MapMetrics:
    """A map's accuracy after an addition (`map_accuracy`).

    Attributes:
        session: SUMMARY_METRICS of the added session alone (SE3 alignment to its ground
            truth); None without its ground truth.
        map: every session alone, every component in one frame (`evaluate_map`).
    """

    session: dict[str, Any] | None
    map: MapAccuracy

    def as_dict(self) -> dict[str, Any]:
        return {"session": self.session, "map": self.map.as_dict()}


@dataclass(frozen=True)
class MapRunReport:
    """What `run_into_map` did: the JSON `fabslam run --map` prints.

    Attributes:
        update: the addition (closures, components, timings).
        map: the map folder.
        export: the export folder, if one was written.
        metrics: when ground truth exists, the new session's and the map's accuracy
            (`MapMetrics`).
        config: the resolved run configuration.
    """

    update: MapUpdate
    map: Path
    export: Path | None
    metrics: MapMetrics | None
    config: RunConfig
    dense: dict[str, Any] | None = None

    def as_dict(self) -> dict[str, Any]:
        out = self.update.as_dict()
        out["map"] = str(self.map)
        if self.export is not None:
            out["export"] = str(self.export)
        if self.metrics is not None:
            out["metrics"] = self.metrics.as_dict()
        out["config"] = {"run": to_dict(self.config)}
        if self.dense is not None:
            out["dense"] = self.dense
        return out


def map_accuracy(smap: SessionMap, session: int) -> MapMetrics | None:
    """Accuracy of one session alone and of the whole map, when any ground truth exists.

    Returns:
        None without any ground truth; else SUMMARY_METRICS of `session` (SE3 alignment,
        None without its ground truth) and `evaluate_map(smap)` (`MapMetrics`).
    """
    if all(s.ground_truth is None for s in smap.sessions):
        return None
    s = smap.sessions[session]
    alone = None
    if s.ground_truth is not None:
        ev = compare(Trajectory(s.timestamps, smap.frame_poses(session)),
                     Trajectory(s.timestamps, s.ground_truth), "se3", by_index=True,
                     est_name="estimate", ref_name="ground truth")
        alone = {k: ev.metrics[k] for k in SUMMARY_METRICS}
    return MapMetrics(alone, evaluate_map(smap))


def run_into_map(
    sequence: str | Path,
    map_dir: str | Path,
    config: RunConfig | None = None,
    *,
    fmt: str | None = None,
    frames: int | None = None,
    vocabulary: str | Path | None = None,
    gps: str | Path | None = None,
    export: str | Path | None = None,
    progress: Progress = no_progress,
    replace_existing: bool = False,
    wait: bool = True,
    force: bool = False,
    dense: DenseConfig | None = None,
    scores: str | Path | None = None,
    dense_progress: Progress = no_progress,
) -> MapRunReport:
    """Create a map from a sequence, or add the sequence to a map as a new session.

    Args:
        sequence: the sequence folder.
        map_dir: the map folder: created (absent or empty), or a map the session joins;
            written atomically.
        config: run settings (default `RunConfig()`).
        fmt: force the sequence format.
        frames: only the first N frames.
        vocabulary: the vocabulary a new map keeps (required then; ignored, with a
            warning, for an existing map, which keeps its own).
        gps: the session's GPS log: read into the map's ENU frame (the first log with GPS
            sets it; `fabslam.app.gpsmap`), its clock estimated, its fixes fused into the
            map's graph and stored with the session; a session without closures to the
            others joins the map's frame through it.
        export: also write the map's export folder here (`export.write_export`).
        progress: callback over frames.
        replace_existing: if the map holds this recording already (recognised by content,
            not path), replace that session instead of refusing.
        wait: another process writing the map (holding its lock): wait for it (logged), or
            fail at once.
        force: replace `export` even if it holds files fabslam did not write.
        dense: with `export`, dense maps of the whole map to fuse along its poses, or None.
        scores: with `dense`, the per-session score folders (one subfolder per session).
        dense_progress: callback over the fused keyframes.

    Raises:
        MapError: `map_dir` is something else than a map, a new map without a vocabulary,
            a calibration that differs from the map's, the same recording as a session of
            the map (and not `replace_existing`). The map on disk is then unchanged.
        GpsError: the GPS log is unreadable, far from the map's (another area), in another
            kind of frame, or its clock cannot be aligned with the sequence; the map on disk
            is then unchanged.
        OutputError: the map is locked by another writer (and not `wait`), or `export`
            holds files fabslam did not write (and not `force`).
    """
    config = config or RunConfig()
    if config.refine.enabled:
        raise ConfigError("--refine (run.refine.enabled) refines one run folder (--out); it "
                          "does not apply to a map (--map)")
    map_dir = Path(map_dir)
    if export is not None:
        check_output_dir(export, "export", EXPORT_LEGACY, force)  # before the run
    seq = open_input(sequence, fmt, frames)
    new_vocab = load_vocabulary(vocabulary) if vocabulary is not None else None

    def add(smap: SessionMap | None) -> tuple[SessionMap, MapUpdate]:
        if smap is not None and isinstance(seq.camera, StereoCamera):
            differences = calibration_differences(seq.camera, smap.camera)
            if differences:
                raise MapError(f"{seq.root}: calibration differs from the map {map_dir}'s: "
                               + ", ".join(differences) + " (sequence vs map)")
        if smap is not None:
            vocab = smap.vocabulary
            if new_vocab is not None:
                logger.warning("--vocab ignored: the map keeps the vocabulary it was built "
                               "with")
        elif new_vocab is not None:
            vocab = new_vocab
        else:
            raise MapError("a new map needs a vocabulary: give --vocab FILE "
                           "(train one with `fabslam vocab train`)")
        fixes, frame = None, None
        if gps is not None:
            from fabslam.app.gpsmap import read_map_gps

            known = [s.gps.p_enu for s in smap.sessions if s.gps is not None] if smap else []
            fixes, frame = read_map_gps(gps, smap.gps_frame if smap else None,
                                        gps_fixes=known)
        return add_session(smap, seq, vocab, config, progress=progress,
                           replace_existing=replace_existing, gps=fixes, gps_frame=frame)

    # The map's lock is held from reading to writing: a concurrent run waits, none is lost.
    new_map, update = update_map(map_dir, add, wait=wait)
    dense_result = None
    if export is not None:
        if dense is not None:
            dense_result = dense_map(new_map, dense, scores, progress=dense_progress)
        write_export(new_map, export, force=force, dense=dense_result)
    return MapRunReport(update, map_dir, None if export is None else Path(export),
                        map_accuracy(new_map, len(new_map.sessions) - 1), config,
                        None if dense_result is None else dense_result.report)
