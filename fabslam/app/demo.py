"""`fabslam demo`: the whole system on the built-in synthetic town, no download needed.

Steps (the town and the vocabulary are reused from the user's cache folder, or the data
folder without one, when their settings match; everything after them runs every time):

1. the demo town (2 sessions by default, no depth images: nothing here reads them);
2. a FAB-MAP vocabulary from every third frame of a separate training town (another seed: the
   vocabulary is never learned on the images it is tested on), of which only those cam0
   images are rendered, in memory; made in a thread beside the town's rendering when both
   are to be made;
3. every session through `fabslam run` (VO, FAB-MAP, verification, PCM-robust optimisation),
   in parallel processes when a core is free, each reading the town's image stacks
   (`sequences.stacks`: the PNGs' pixels without decoding them) and writing its own run
   folder and figures in the process that ran it;
4. all sessions into one multi-session map, exported in the common frame (the first
   session's part is its run's graph and loops, `map_from_run`: the map's first addition
   would search the same loops again);
5. evaluation against the town's ground truth and GPS: ATE per session (VO alone, with loops,
   in the joint map frame with one alignment for all sessions, and with the session's GPS
   fused), the trajectory against GPS (clock offset and frame estimated), place recognition
   precision-recall against the town's place truth, and closure correctness against the
   ground-truth relative poses.

Output folder (written atomically):

    report.json            summary + everything measured
    sessions/NN/           the `fabslam run` folder of each session
    map/                   the multi-session map
    export/                its `fabslam export` folder (plots/map.png: all sessions)
    plots/precision_recall.

The figures of step 5 are `fabslam.app.demofigures`' (importable from here too).
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import closing
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from appearance.features import FeatureConfig, extract_descriptors
from appearance.vocabulary import (
    Vocabulary,
    VocabularyConfig,
    load_vocabulary,
    save_vocabulary,
    train_vocabulary,
)
from backend.maps.sessions import Session, SessionMap, save_map, save_session_file
from fabslam.app.demofigures import (
    CLOSURE_TOL_DEG,
    CLOSURE_TOL_M,
    closure_correctness,
    closure_recall,
    gps_figures,
    place_recognition_pr,
    vo_only_ate,
)
from fabslam.app.demoplan import (
    MAP_S_PER_FRAME,
    RENDER_S_PER_FRAME,
    RUN_S_PER_FRAME,
    TRAIN_FRAMES,
    TRAIN_SEED_OFFSET,
    TRAIN_STRIDE,
    VOCAB_BESIDE_TOWN_S,
    VOCAB_S,
    VOCABULARY_WORDS,
    DemoPlan,
    demo_town,
    describe_plan,
    expected_seconds,
    plan_demo,
    recipe_matches,
    training_frames,
    training_town,
    vocabulary_recipe,
)
from fabslam.app.export import write_export
from fabslam.app.multisession import join_sessions, map_from_run, session_from_frontend
from fabslam.app.pipeline import RunConfig, RunResult, write_run
from fabslam.app.sessionruns import (
    IdleSample,
    iter_session_outputs,
    iter_sessions,
    run_sessions,
    session_workers,
)
from fabslam.core.atomic import atomic_directory, check_output_dir, write_text_atomic
from fabslam.core.camera import PinholeCamera, StereoCamera
from fabslam.core.errors import FabslamError, MapError
from fabslam.core.jsonutil import dumps
from fabslam.core.progress import Progress, ProgressFactory
from sequences.base import Sequence
from sequences.stacks import open_with_stacks
from sequences.synthetic.generate import (
    TownConfig,
    ensure_town,
    render_left_images,
)

logger = logging.getLogger(__name__)

def demo_vocabulary(
    path: Path, train: TownConfig, features: FeatureConfig, seed: int, progress: Progress,
    workers: int = 2,
) -> Vocabulary:
    """The vocabulary learned from the training town's cam0 images, reused when its recipe
    matches.

    Only the frames it learns from are rendered (cam0 only, in memory, `workers` threads);
    they are the same images as the training town's PNGs, so the vocabulary is the one a
    rendered training town gives.
    """
    recipe = vocabulary_recipe(train, features, seed)
    if recipe_matches(path, recipe):
        try:
            return load_vocabulary(path)
        except (OSError, ValueError, FabslamError):
            logger.info("%s: unreadable; training again", path)
    frames = training_frames(train)
    n = len(frames)
    images = render_left_images(train, frames, workers=workers,
                                progress=lambda d, t, m="": progress(d, 2 * n, "rendering"))
    sets = []
    for k, img in enumerate(images):
        sets.append(extract_descriptors(img, features))
        progress(n + k + 1, 2 * n, "descriptors")
    vocab = train_vocabulary(sets, VocabularyConfig(n_words=VOCABULARY_WORDS), features.kind,
                             np.random.default_rng(seed))
    save_vocabulary(vocab, path)
    write_text_atomic(path.with_suffix(".json"), json.dumps(recipe, indent=2))
    return vocab


# What a demo results folder written before output markers holds.
_DEMO_LEGACY = ("report.json", "map", "export")


@dataclass(frozen=True)
class DemoReport:
    """What `run_demo` measured (out_dir/report.json is `as_dict()`).

    Attributes:
        town: the town folder.
        training_town: the training town's config (`TownConfig.to_dict`).
        vocabulary: the vocabulary file.
        vocabulary_words: its words.
        sessions: one report entry per session, in order (`_session_summary`).
        skipped: what could not be evaluated, and why.
        reused: {"town": bool, "vocabulary": bool}, whether each came from the cache.
        session_workers: how many sessions ran at once (`session_workers`).
        map: the map's components, closures, metrics, closure correctness and (with place
            truth) inter-session closure recall.
        place_recognition: FAB-MAP precision-recall against the place truth (overall,
            within and across sessions), or None without place truth.
        timings_s: wall seconds of the steps (data, vocabulary, runs, map, total).
        cpu_s: CPU seconds of the same steps (this process and its finished workers).
    """

    town: str
    training_town: dict
    vocabulary: str
    vocabulary_words: int
    sessions: tuple[dict, ...]
    skipped: tuple[str, ...]
    reused: dict
    session_workers: int
    map: dict
    place_recognition: dict | None
    timings_s: dict
    cpu_s: dict

    def __post_init__(self) -> None:
        if self.session_workers < 1:
            raise ValueError(f"session_workers: expected >= 1, found {self.session_workers}")
        if not self.sessions:
            raise ValueError("a demo report needs at least one session")

    def as_dict(self) -> dict:
        """The report.json object (the keys and order of the dict `run_demo` returned
        before this record; "place_recognition" only with place truth)."""
        out: dict = {"town": self.town, "training_town": self.training_town,
                     "vocabulary": self.vocabulary, "vocabulary_words": self.vocabulary_words,
                     "sessions": list(self.sessions), "skipped": list(self.skipped),
                     "reused": self.reused, "session_workers": self.session_workers,
                     "map": self.map}
        if self.place_recognition is not None:
            out["place_recognition"] = self.place_recognition
        out["timings_s"] = self.timings_s
        out["cpu_s"] = self.cpu_s
        return out


def run_demo(
    data_dir: Path,
    out_dir: Path,
    town: TownConfig,
    config: RunConfig,
    progress: ProgressFactory,
    cache_dir: Path | None = None,
    workers: int = 2,
    force: bool = False,
    idle: IdleSample | None = None,
) -> DemoReport:
    """Run the whole demo; returns the report (also written to out_dir/report.json).

    Args:
        data_dir: where the town and vocabulary live when there is no `cache_dir`.
        out_dir: the results folder (written atomically).
        town: the demo town (`demo_town`).
        config: the `fabslam run` settings of every session.
        progress: a progress callback per step, made from the step's name.
        cache_dir: the user's cache folder (`default_cache_dir()`), shared by all demos; the
            town and vocabulary live there, reused whenever their config matches.
        workers: rendering threads and session processes (`run_sessions`); the results do
            not depend on it.
        force: replace `out_dir` even if it holds files fabslam did not write.
        idle: the idle-core sample the choice of session processes reads
            (`session_workers`), started by the caller before its own start-up (the CLI,
            before its imports: the sample's half second then costs no wall time); None:
            one started here.

    Raises:
        OutputError: `out_dir` holds files fabslam did not write (and not `force`).
    """
    idle = idle or IdleSample.start()
    # Refused before the town is rendered, not minutes later.
    check_output_dir(out_dir, "demo", _DEMO_LEGACY, force)
    t0, c0 = time.perf_counter(), _cpu_s()
    plan = plan_demo(data_dir, town, config, cache_dir)
    town_dir, vocab, t_data, c_data = _town_and_vocabulary(plan, town, config, progress,
                                                           workers)
    t_vocab, c_vocab = time.perf_counter(), _cpu_s()
    truth_path = town_dir / "places" / "truth.npy"
    truth = np.load(truth_path) if truth_path.is_file() else None
    summaries: list[dict] = []
    skipped: list[str] = []
    with atomic_directory(out_dir, kind="demo", legacy=_DEMO_LEGACY, force=force) as tmp:
        seq_dirs = sorted((town_dir / "sequences").iterdir())
        n_workers = session_workers(workers, idle)
        (tmp / "sessions").mkdir()
        # The same images as the PNGs, from the town's image stacks (checked against them).
        # Each session's run folder, figures and map session are made by the process that
        # ran it, in parallel (after the last runs, the second session's 2.3 s of CPU were
        # serial), and come back with its result: the session is not built here again.
        outputs = SessionOutputs(tmp / "sessions", town_dir)
        runs = iter_session_outputs(seq_dirs, config, vocab, progress, n_workers,
                                    open_with_stacks, outputs)
        smap: SessionMap | None = None
        place_trace: list = []
        later: list[Session] = []
        camera: StereoCamera | PinholeCamera | None = None
        with closing(runs):
            for k, (result, out) in enumerate(runs):
                summaries.append(out.summary)
                camera = out.camera
                if k == 0 and isinstance(camera, StereoCamera):
                    # The map's first session is the first run: its loops were searched
                    # exactly as the map's first addition searches them (`map_from_run`),
                    # so only the later sessions go through FAB-MAP and verification again
                    # (against the map). Made here, while the other sessions still run.
                    smap = map_from_run(out.session, camera, vocab, result.loops,
                                        result.loop_edges, config)
                    place_trace = list(result.place_trace)
                else:
                    later.append(out.session)
        t_runs, c_runs = time.perf_counter(), _cpu_s()
        if not isinstance(camera, StereoCamera) or smap is None:
            raise MapError(f"{town_dir}: no stereo sequences to build the demo map from")
        if later:
            smap, _ = join_sessions(smap, later, camera, vocab, config, place_trace)
        # The map's zip files (zlib, which releases the GIL) are written beside the export
        # and the evaluation (3.5 of the map step's 11 s CPU, profiled); its sessions' files
        # were compressed where the sessions ran and are linked.
        files = {k: outputs.map_file(d) for k, d in enumerate(seq_dirs)}
        pr = None
        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="save-map") as side:
            saved = side.submit(save_map, tmp / "map", smap, unchanged=files)
            exported = write_export(smap, tmp / "export").as_dict()
            map_entry = {"components": exported["components"],
                         "closures": exported["closures"],
                         "metrics": exported["metrics"],
                         "closure_correctness": closure_correctness(smap)}
            if truth is not None:
                from backend.evaluation.plots import plot_precision_recall

                pr = place_recognition_pr(smap, place_trace, truth)
                (tmp / "plots").mkdir()
                plot_precision_recall(tmp / "plots" / "precision_recall.png", pr.pop("curves"),
                                      title="FAB-MAP on keyframes vs town place truth")
                map_entry["inter_session_recall"] = closure_recall(smap, truth)
            else:
                skipped.append("place recognition PR: no places/truth.npy in the town")
            saved.result()
        for f in files.values():
            f.unlink()
        t_map, c_map = time.perf_counter(), _cpu_s()
        report = DemoReport(
            town=str(town_dir), training_town=training_town(town).to_dict(),
            vocabulary=str(plan.vocab_path), vocabulary_words=vocab.n_words,
            sessions=tuple(summaries), skipped=tuple(skipped),
            reused={"town": not plan.render_town, "vocabulary": not plan.train_vocabulary},
            session_workers=n_workers, map=map_entry, place_recognition=pr,
            timings_s={"data": t_data - t0, "vocabulary": t_vocab - t_data,
                       "runs": t_runs - t_vocab, "map": t_map - t_runs,
                       "total": time.perf_counter() - t0},
            # CPU time (this process and its finished workers) tells a busy machine's
            # story: the wall time grows with the load, the CPU time hardly
            cpu_s={"data": c_data - c0, "vocabulary": c_vocab - c_data,
                   "runs": c_runs - c_vocab, "map": c_map - c_runs, "total": _cpu_s() - c0},
        )
        write_text_atomic(tmp / "report.json", dumps(report.as_dict()))
    return report


class _CancelledError(Exception):
    """The town failed or was interrupted: the vocabulary made beside it stops."""


def _town_and_vocabulary(
    plan: DemoPlan, town: TownConfig, config: RunConfig, progress: ProgressFactory,
    workers: int,
) -> tuple[Path, Vocabulary, float, float]:
    """The demo town and its vocabulary, made side by side when both are to be made.

    The vocabulary (training town, its cam0 images, descriptors, k-means) depends on nothing
    of the demo town, so it runs in a thread beside the town's render threads: the town's
    single-threaded parts (building, planning the drives) and the render threads' Python
    parts leave a core idle that the vocabulary fills. The vocabulary is the one made alone
    (same images, descriptors and seeded k-means; `tests/test_demo.py`).

    Returns:
        The town folder, the vocabulary, and the wall and CPU clocks when the town was done.
    """
    train = training_town(town)
    if not (plan.render_town and plan.train_vocabulary and workers > 1):
        town_dir = ensure_town(plan.town_dir, town, progress=progress("render town"),
                               workers=workers)
        t_data, c_data = time.perf_counter(), _cpu_s()
        vocab = demo_vocabulary(plan.vocab_path, train, config.loops.features, config.seed,
                                progress("vocabulary"), workers=workers)
        return town_dir, vocab, t_data, c_data
    stop = threading.Event()

    def cancellable(done: int, total: int, message: str = "") -> None:
        if stop.is_set():
            raise _CancelledError

    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="vocabulary") as side:
        # one render thread for the vocabulary's images: the town keeps `workers` busy
        future = side.submit(demo_vocabulary, plan.vocab_path, train, config.loops.features,
                             config.seed, cancellable, 1)
        try:
            town_dir = ensure_town(plan.town_dir, town, progress=progress("render town"),
                                   workers=workers)
        except BaseException:
            stop.set()
            raise
        t_data, c_data = time.perf_counter(), _cpu_s()
        bar = progress("vocabulary (made beside the town)")
        bar(0, 1)
        vocab = future.result()
        bar(1, 1)
    return town_dir, vocab, t_data, c_data


@dataclass(frozen=True)
class SessionOutput:
    """What `SessionOutputs` hands back of one session (from its worker process, pickled
    with the run's result: the session shares the result's keyframes and descriptors, so
    they travel once).

    Attributes:
        summary: the session's report.json entry (`_session_summary`).
        session: the session as the map takes it (`session_from_frontend`): the demo's
            main process joins it as it is, without opening the sequence again.
        camera: the sequence's calibration (StereoCamera for stereo sessions).
    """

    summary: dict
    session: Session
    camera: StereoCamera | PinholeCamera


@dataclass(frozen=True)
class SessionOutputs:
    """What the demo makes of each session's run where it ran (`iter_session_outputs`): its
    `fabslam run` folder, sessions_dir/NN, its map session file (`map_file`, until the map
    links it) and its report.json entry (`_session_summary`), returned with the map's
    session (`SessionOutput`). Picklable, for the session worker processes.

    Attributes:
        sessions_dir: the folder of the run folders (the demo's sessions/).
        town_dir: the town (its GPS logs).
    """

    sessions_dir: Path
    town_dir: Path

    def __call__(self, seq_dir: Path, seq: Sequence, result: RunResult) -> SessionOutput:
        write_run(self.sessions_dir / seq_dir.name, seq, result)
        # the session's map file, compressed here, in parallel (`save_map` links it later)
        session = session_from_frontend(seq, result.vo, result.descriptors, result.words)
        save_session_file(self.map_file(seq_dir), session)
        return SessionOutput(_session_summary(seq, result, self.town_dir, seq_dir.name),
                             session, seq.camera)

    def map_file(self, seq_dir: Path) -> Path:
        """Where the session of `seq_dir` waits as a map session file."""
        return self.sessions_dir / f".{seq_dir.name}.map-session.npz"


def _session_summary(seq: Sequence, result: RunResult, town_dir: Path, name: str) -> dict:
    """The report.json entry of one session's run (`name`: its folder, "00", ...)."""
    m = result.report["metrics"] or {}
    c = result.report["counts"]
    summary = {
        "session": name, "name": seq.name, "frames": c["frames"],
        "keyframes": c["keyframes"],
        "segments": c["segments"], "lost_frames": len(c["lost_frames"]),
        "loops_accepted": c["loops_accepted"],
        "ate_vo_only_m": vo_only_ate(seq, result),
        "ate_with_loops_m": m.get("ate_rmse_m"),
        "kitti_t_err_pct": m.get("kitti_t_err_pct"),
        "realtime_factor": result.report["throughput"]["realtime_factor"],
    }
    summary.update(gps_figures(seq, result, town_dir, name))
    return summary


def _cpu_s() -> float:
    """User + system CPU time of this process and of its waited-for children (s)."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def summary_table(report: DemoReport | dict) -> str:
    """The terminal summary of a demo report (the record, or its report.json object)."""
    if isinstance(report, DemoReport):
        report = report.as_dict()
    lines = ["session  frames  kfs  seg  loops  ATE VO (m)  ATE loops (m)  ATE map (m)  "
             "vs GPS (m)  ATE +GPS (m)  x RT"]
    comps = report["map"]["metrics"]["components"]
    joint = {}
    for comp in comps:
        joint.update(comp.get("ate_joint_per_session_m", {}))
    for s in report["sessions"]:
        gps = s.get("gps") or {}
        lines.append(
            f"{s['session']:>7}  {s['frames']:>6}  {s['keyframes']:>3}  {s['segments']:>3}  "
            f"{s['loops_accepted']:>5}  {_f(s['ate_vo_only_m']):>10}  "
            f"{_f(s['ate_with_loops_m']):>13}  {_f(joint.get(s['name'])):>11}  "
            f"{_f(gps.get('vs_gps_rmse_m')):>10}  {_f(gps.get('fused_ate_m')):>12}  "
            f"{_f(s['realtime_factor'], 1):>4}"
        )
    m = report["map"]
    cc = m["closure_correctness"]
    lines.append(f"map: components {m['components']}, closures accepted "
                 f"{m['closures']['accepted']} ({m['closures']['inter_session_accepted']} "
                 f"across sessions), correct {cc['correct']}/{cc['accepted_checked']}")
    if "inter_session_recall" in m:
        r = m["inter_session_recall"]
        lines.append(f"inter-session closure recall: {r['closed']}/{r['positives']}"
                     f" = {_f(r['recall'], 3)}")
    if "place_recognition" in report:
        pr = report["place_recognition"]
        lines.append("FAB-MAP recall at 100% precision: " + ", ".join(
            f"{k} {_f(v['recall_at_100_precision'], 3)}" for k, v in pr.items()))
    for s in report["skipped"]:
        lines.append(f"skipped: {s}")
    cpu = report.get("cpu_s", {}).get("total")
    lines.append(f"total {report['timings_s']['total']:.0f} s"
                 + (f" ({cpu:.0f} s CPU)" if cpu is not None else ""))
    return "\n".join(lines)


def _f(v: float | None, digits: int = 3) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


__all__ = [
    "CLOSURE_TOL_DEG",
    "CLOSURE_TOL_M",
    "DemoPlan",
    "DemoReport",
    "MAP_S_PER_FRAME",
    "RENDER_S_PER_FRAME",
    "RUN_S_PER_FRAME",
    "SessionOutput",
    "SessionOutputs",
    "TRAIN_FRAMES",
    "TRAIN_SEED_OFFSET",
    "TRAIN_STRIDE",
    "VOCABULARY_WORDS",
    "VOCAB_BESIDE_TOWN_S",
    "VOCAB_S",
    "closure_correctness",
    "closure_recall",
    "demo_town",
    "demo_vocabulary",
    "describe_plan",
    "expected_seconds",
    "iter_sessions",
    "place_recognition_pr",
    "plan_demo",
    "run_demo",
    "run_sessions",
    "session_workers",
    "summary_table",
    "training_frames",
    "training_town",
    "vo_only_ate",
    "vocabulary_recipe",
]
