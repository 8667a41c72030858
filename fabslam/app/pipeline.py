"""Wiring of the three packages for one sequence: VO -> place recognition -> verified loops ->
robust pose graph -> outputs and report.

`process_sequence` is the computation (the sequence's lazy image loading is its only input
I/O); `write_run` lays the results out on disk atomically in the documented run folder:

    trajectory.kitti.txt   one 3x4 row per input frame (cam0, frame of cam0 at frame 0)
    trajectory.tum         t x y z qx qy qz qw per input frame
    graph.g2o              the optimised pose graph (VERTEX_SE3:QUAT / EDGE_SE3:QUAT)
    loops.csv              every FAB-MAP candidate, its verification and the optimiser's verdict
    report.json            settings, timings, counts, metrics against ground truth if found
    plots/trajectory.png   top view, ground truth dashed when found, accepted loops drawn
    plots/errors.png       ATE along the path (when ground truth is found)

The per-frame trajectory is exact, not interpolated: every frame keeps its pose relative to
its reference keyframe, so optimised keyframe poses carry the frames with them.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Literal, get_args

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

# GPS fusion and the plots (matplotlib) are imported where they are used, so that a run
# without them does not pay for them (issue 17: scipy.stats alone, pulled in by the GPS
# fusion, cost ~0.5 s CPU of a 51-frame run; matplotlib ~0.3 s, before the trajectory is
# even computed).
from appearance.fabmap import FabMap, FabMapConfig, fabmap_from_vocabulary
from appearance.features import FeatureConfig, extract_descriptors
from backend.evaluation.metrics import apply_alignment, compare
from backend.graph.g2o import write_g2o
from backend.graph.g2o_sim3 import write_sim3_g2o
from backend.graph.optimize import OptimizeConfig, optimize
from backend.graph.posegraph import Edge, PoseGraph
from backend.graph.sim3graph import (
    SimEdge,
    SimOptimizeConfig,
    SimPoseGraph,
    optimize_sim3,
    sim_frame_poses,
)
from backend.maps.loops import LoopCandidate, loops_csv
from backend.refine import RefineConfig
from fabslam.core.atomic import atomic_directory, write_text_atomic
from fabslam.core.camera import PinholeCamera, StereoCamera
from fabslam.core.config import to_dict
from fabslam.core.errors import ConfigError, FabslamError
from fabslam.core.jsonutil import dumps
from fabslam.core.poses_io import Trajectory, write_kitti_poses, write_tum
from fabslam.core.progress import Progress, no_progress
from fabslam.core.sim3 import sim_from_pose, sim_rigid
from sequences import sequence_summary
from sequences.base import Frame
from sequences.base import Sequence as ImageSequence
from vo_frontend.keyframes import Keyframe
from vo_frontend.mono import MonoVO, MonoVOConfig
from vo_frontend.stereo import StereoVO, StereoVOConfig, VOResult
from vo_frontend.threads import frontend_threads
from vo_frontend.verify import ACCEPTED_REASON, Verification, VerifyConfig, verify, verify_sim3

if TYPE_CHECKING:
    from appearance.vocabulary import Vocabulary
    from backend.gps.readers import GpsFixes

if TYPE_CHECKING:
    from fabslam.app.dense import DenseResult

logger = logging.getLogger(__name__)

# Gauge priors. The first keyframe of a map (session 0, first segment) is held tight (1 mm,
# 1e-3 rad): it only fixes the frame, it claims no knowledge. Every other tracking segment and
# session starts with a weak prior (1 m, 1 rad) at its current (pre-aligned) pose: enough to
# keep a part that no closure joins determinate in its own frame -- and its marginal
# covariances computable, which weaker priors (1e-2 and below) broke in gtsam -- and too weak
# against tens of closures at a few centimetres each to bend what they connect.
GAUGE_INFORMATION = np.diag([1e6] * 6)
WEAK_GAUGE_INFORMATION = np.diag([1.0] * 6)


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


@dataclass(frozen=True)
class RunResult:
    """Everything a run produced, in memory.

    Attributes:
        vo: the frontend's keyframes and edges.
        graph: the optimised pose graph over keyframes (session 0), rejected loops removed.
        T_w_frame: (N, 4, 4) per-frame cam0 poses (frame of cam0 at frame 0).
        loops: every loop candidate.
        report: JSON-able report (settings, config, timings, counts, metrics).
        evaluation: per-pose (distance (N,), ATE (N,)) against ground truth, or None.
        descriptors: per keyframe appearance descriptors (empty when loops were not closed).
        words: per keyframe observed word ids of those descriptors (empty likewise).
        sim_graph: a monocular run's optimised Sim(3) graph (keyframe scales, Sim(3) loops),
            or None; `graph` is then its rigid view (`SimPoseGraph.rigid_graph`).
        loop_edges: the loop edges of every verified candidate, before the optimiser's
            verdict (`graph` keeps only the accepted ones); empty without loop closing.
        place_trace: FAB-MAP's best candidate of every keyframe, (query key, candidate key
            or None, its posterior), as `detect_loops` traces it; empty likewise.
    """

    vo: VOResult
    graph: PoseGraph
    T_w_frame: np.ndarray
    loops: tuple[LoopCandidate, ...]
    report: dict
    evaluation: tuple[np.ndarray, np.ndarray] | None = None
    descriptors: tuple[np.ndarray, ...] = ()
    words: tuple[np.ndarray, ...] = ()
    sim_graph: SimPoseGraph | None = None
    loop_edges: tuple[Edge, ...] = ()
    place_trace: tuple[tuple[tuple[int, int], tuple[int, int] | None, float], ...] = ()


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


def vo_pose_graph(vo: VOResult, session: int = 0) -> PoseGraph:
    """The pose graph of one session's VO: keyframe vertices, odometry edges, segment gauges.

    Args:
        vo: the VO result.
        session: session number (gtsam symbol character 'a' + session).

    Returns:
        A 3-D PoseGraph with vertex times; keys (session, keyframe id); a prior on the first
        keyframe of every tracking segment, tight only for session 0's first (see `regauge`).
    """
    kfs = vo.keyframes
    graph = PoseGraph.empty(3).add_vertices(
        [(session, kf.id) for kf in kfs],
        np.stack([kf.T_w_c for kf in kfs]),
        t=np.array([kf.t for kf in kfs]),
    )
    edges = [
        Edge("odometry", (session, e.i), (session, e.j), e.T_i_j, e.information, n)
        for n, e in enumerate(vo.edges)
    ]
    first_of_segment = [
        kf for k, kf in enumerate(kfs) if k == 0 or kfs[k - 1].segment != kf.segment
    ]
    edges += [
        Edge("prior", (session, kf.id), (session, kf.id), kf.T_w_c, WEAK_GAUGE_INFORMATION,
             len(edges) + n)
        for n, kf in enumerate(first_of_segment)
    ]
    return regauge(graph.add_edges(edges))


def regauge(graph: PoseGraph, links: np.ndarray | None = None) -> PoseGraph:
    """One tight gauge per connected part of the graph, every other prior weak.

    Vertices are connected by odometry and loop edges (only the loops where `links` is True,
    when given). In each connected part, the prior on its first vertex (lowest session, then
    index) becomes the tight gauge; all other priors become weak. Priors hold their vertex's
    current pose. A part no closure joins to the rest is thus held in its own frame, which
    keeps the whole problem well conditioned (gtsam's marginals fail on a long chain held only
    by a weak prior).

    Args:
        graph: the pose graph.
        links: (M,) bool over edges; loops that count as connections (default: all).

    Returns:
        The graph with re-weighted priors.
    """
    priors = np.flatnonzero(graph.kind_mask("prior"))
    if len(priors) == 0:
        return graph
    joins = graph.kind_mask("odometry") | graph.kind_mask("loop")
    if links is not None:
        joins &= links | ~graph.kind_mask("loop")
    n = graph.n_vertices
    adjacency = coo_matrix((np.ones(int(joins.sum())), (graph.edge_a[joins], graph.edge_b[joins])),
                           shape=(n, n))
    _, part = connected_components(adjacency, directed=False)
    rows = graph.edge_a[priors]
    order = np.lexsort((graph.indices[rows], graph.sessions[rows]))
    info = graph.information.copy()
    info[priors] = WEAK_GAUGE_INFORMATION
    _, first = np.unique(part[rows[order]], return_index=True)
    info[priors[order[first]]] = GAUGE_INFORMATION
    T = graph.T_a_b.copy()
    T[priors] = graph.T_w_x[rows]
    return dataclasses.replace(graph, information=info, T_a_b=T)


def detect_loops(
    fabmap: FabMap,
    place_keys: list[tuple[int, int]],
    keyframes: dict[tuple[int, int], Keyframe],
    queries: Sequence[tuple[tuple[int, int], np.ndarray]],
    camera: StereoCamera | PinholeCamera,
    config: LoopConfig,
    first_edge_id: int,
    rng: np.random.Generator,
    trace: list[tuple[tuple[int, int], tuple[int, int] | None, float]] | None = None,
    verifier: Verifier = verify,
    sim_edges: list[SimEdge] | None = None,
) -> tuple[list[LoopCandidate], list[Edge]]:
    """Observe keyframes with FAB-MAP in order and verify every match geometrically.

    Verification is part of FAB-MAP's decision: a match it accepts but geometry refutes
    founds a new place instead of being absorbed into one it does not show (the decision of
    `fabslam places --verify`). Candidates below FAB-MAP's threshold but above
    `config.min_probability` are verified too, for closures FAB-MAP was unsure of.

    Args:
        fabmap: the place map (grows: a keyframe that matches nothing founds a new place).
        place_keys: keyframe key of each FAB-MAP place, in place order (appended to here).
        keyframes: keyframes by key, for verification (queries and all mapped places).
        queries: (key, word ids) of the keyframes to observe, in time order.
        camera: stereo camera of the query session.
        config: loop-closing settings.
        first_edge_id: id given to the first loop edge created.
        rng: RANSAC seed source.
        trace: if given, gets (query key, best candidate key or None, its posterior) for
            every query, matched or not: the input of precision-recall curves.
        verifier: the geometric check (`verify`; `verify_sim3` for a monocular Sim(3) run).
        sim_edges: receives the loop edges of Sim(3) verifications (`SimEdge`, S_a_b =
            query in match); needed when `verifier` gives them.

    Returns:
        All candidates (verified or not) and the SE(3) loop edges of the verified ones
        (a = matched keyframe, b = query keyframe, T_a_b = query in match).

    Raises:
        FabslamError: a Sim(3) verification was accepted and `sim_edges` is None.
    """
    candidates: list[LoopCandidate] = []
    edges: list[Edge] = []
    n_sim = 0
    for key, words in queries:
        checked: dict[int, Verification] = {}

        def check(place: int, key: tuple[int, int] = key,
                  checked: dict[int, Verification] = checked) -> bool:
            checked[place] = verifier(keyframes[key], keyframes[place_keys[place]], camera,
                                      config.verify, rng)
            return checked[place].accepted

        decision = fabmap.observe(words, verify=check)
        if trace is not None:
            best = place_keys[decision.candidate] if decision.candidate >= 0 else None
            trace.append((key, best, decision.candidate_probability))
        if decision.match < 0:
            place_keys.append(key)
        if decision.candidate < 0 or decision.candidate_probability < config.min_probability:
            continue
        mkey = place_keys[decision.candidate]
        q, m = keyframes[key], keyframes[mkey]
        v = checked.get(decision.candidate) or verifier(q, m, camera, config.verify, rng)
        edge_id = -1
        if v.accepted:
            assert v.T_a_b is not None and v.information is not None  # set when accepted
            edge_id = first_edge_id + len(edges) + n_sim
            if v.scale is not None:
                if sim_edges is None:
                    raise FabslamError("detect_loops: a Sim(3) verifier needs sim_edges")
                floor = (*config.loop_sigma_floor, config.loop_scale_sigma_floor)
                sim_edges.append(SimEdge("loop", mkey, key, sim_from_pose(v.T_a_b, v.scale),
                                         with_covariance_floor(v.information, floor), edge_id))
                n_sim += 1
            else:
                info = with_covariance_floor(v.information, config.loop_sigma_floor)
                edges.append(Edge("loop", mkey, key, v.T_a_b, info, edge_id))
        candidates.append(
            LoopCandidate(key, mkey, q.frame_index, m.frame_index, decision.candidate_probability,
                          v.inliers, v.accepted, False, v.reason, edge_id)
        )
    return candidates, edges


def with_covariance_floor(
    information: np.ndarray, sigma_floor: np.ndarray | Sequence[float]
) -> np.ndarray:
    """Information of the covariance inv(information) + diag(sigma_floor^2).

    Args:
        information: (6, 6) information, rotation first (or (7, 7) of a Sim(3) closure).
        sigma_floor: (6,) standard deviations added in quadrature (rad, rad, rad, m, m, m);
            (7,) with the log-scale's last.
    """
    cov = np.linalg.inv(information) + np.diag(np.asarray(sigma_floor, dtype=np.float64) ** 2)
    out = np.linalg.inv(cov)
    return 0.5 * (out + out.T)


def judge_loops(
    candidates: list[LoopCandidate], rejected_edge_ids: Sequence[int],
    rejected_reason: str = "rejected by PCM",
) -> tuple[LoopCandidate, ...]:
    """The optimiser's verdict on every verified candidate (an earlier verdict is replaced:
    maps judge all their closures again at every addition); unverified ones keep the
    verification's reason; rejected ones get `rejected_reason`."""
    rejected = set(int(i) for i in rejected_edge_ids)
    out = []
    for c in candidates:
        if not c.verified:
            out.append(dataclasses.replace(c, accepted=False))
        elif c.edge_id in rejected:
            out.append(dataclasses.replace(c, accepted=False, reason=rejected_reason))
        else:
            out.append(dataclasses.replace(c, accepted=True, reason=ACCEPTED_REASON))
    return tuple(out)


def keyframe_words(vocab: Vocabulary, descriptors: Sequence[np.ndarray]) -> list[np.ndarray]:
    """Observed word ids of each keyframe."""
    return [vocab.observed_words(d) for d in descriptors]


def process_sequence(
    seq: ImageSequence,
    config: RunConfig | None = None,
    vocabulary: Vocabulary | None = None,
    progress: Progress = no_progress,
    gps: GpsFixes | None = None,
) -> RunResult:
    """VO, loop closing (when a vocabulary is given) and robust optimisation of a sequence,
    evaluated against its ground truth when there is one.

    Args:
        seq: an opened stereo sequence (see `sequences.open_sequence`).
        config: run settings.
        vocabulary: the visual vocabulary for FAB-MAP; loop closing is skipped without one.
        progress: callback(done, total, message) over frames.
        gps: GPS fixes to fuse (their frame and clock offset are estimated), or None.

    Returns:
        The run's result. Its keyframes carry place features (for verification and maps)
        only when loops were closed: computing them costs more than tracking (issue 17).
    """
    config = config or RunConfig()
    mono = is_monocular(seq, config)
    notes = list(seq.notes)
    if mono and gps is not None:
        # GPS factors tie positions in metres to the map; a monocular map's unit drifts, so
        # they would need a Sim(3) graph with GPS factors on scaled poses (not built yet).
        raise ConfigError(f"{seq.root}: GPS fusion of a monocular run needs GPS factors in "
                          "the Sim(3) graph, which are not implemented yet (run without --gps, "
                          "or with the stereo VO)")
    skip_loops = None
    if not config.loops.enabled:
        skip_loops = "disabled"
    elif vocabulary is None:
        skip_loops = "no vocabulary"
    close_loops = skip_loops is None
    if mono:
        notes.append("monocular: the scale is unknown; poses are in VO units (the first two "
                     "keyframes are 1 unit apart) and metrics use a Sim(3) alignment")
    t_start = time.perf_counter()
    # The refinement matches the keyframes' place features (their tracked corners with
    # descriptors and stereo points).
    front = run_frontend(seq, config, close_loops, progress,
                         place_features=close_loops or config.refine.enabled)
    vo = front.vo
    t_vo = time.perf_counter()
    graph = vo_pose_graph(vo)
    candidates: list[LoopCandidate] = []
    words: list[np.ndarray] = []
    sim_loops: list[SimEdge] = []
    loop_edges: list[Edge] = []
    trace: list[tuple[tuple[int, int], tuple[int, int] | None, float]] = []
    if close_loops:
        assert vocabulary is not None  # close_loops implies a vocabulary
        rng = np.random.default_rng(config.seed)
        fabmap = fabmap_from_vocabulary(vocabulary, config.loops.fabmap, rng)
        words = keyframe_words(vocabulary, front.descriptors)
        kf_by_key = {(0, kf.id): kf for kf in vo.keyframes}
        camera: StereoCamera | PinholeCamera = seq.intrinsics if mono else seq.camera
        candidates, loop_edges = detect_loops(
            fabmap, [], kf_by_key, [((0, kf.id), w) for kf, w in zip(vo.keyframes, words,
                                                                    strict=True)],
            camera, config.loops, graph.next_edge_id(), rng, trace,
            verifier=verify_sim3 if mono else verify, sim_edges=sim_loops,
        )
        graph = graph.add_edges(loop_edges)
    else:
        notes.append(f"loop closing skipped: {skip_loops}")
    t_loops = time.perf_counter()
    rejected: tuple[int, ...] = ()
    rejected_reason = "rejected by PCM"
    gps_report = None
    sim_graph = None
    if mono and close_loops and config.mono_graph == "sim3":
        # Sim(3): each keyframe carries its scale, odometry states that consecutive
        # keyframes share it (to the VO's per-edge scale uncertainty).
        sim_graph = SimPoseGraph.from_pose_graph(graph, config.mono.scale_sigma_rel)
        sim_graph = sim_graph.add_edges(sim_loops)
        if sim_loops:
            sopt = optimize_sim3(sim_graph, config.sim3)
            sim_graph, rejected = sopt.graph, sopt.rejected_edge_ids
            rejected_reason = "rejected by the Sim(3) residual check"
        graph = sim_graph.rigid_graph()
        notes.append("monocular Sim(3) pose graph: loop closures correct the scale drift")
    elif mono and sim_loops:
        # The SE(3) baseline: each closure's rigid part (translation in the match's unit).
        graph = graph.add_edges([Edge("loop", e.a, e.b, sim_rigid(e.S_a_b), e.information[:6, :6],
                                      e.id) for e in sim_loops])
        notes.append("monocular closures used as SE(3) loops (mono_graph: se3): their scale "
                     "is ignored")
    if sim_graph is not None:
        pass  # optimised above
    elif gps is not None:
        from backend.gps.fusion import GpsFusionConfig, fuse_gps

        fused = fuse_gps(graph, gps, GpsFusionConfig(robust=config.backend.robust, init="file"))
        graph, rejected = fused.graph, fused.rejected_edge_ids
        gps_report = {
            "source": gps.source, "fixes_used": fused.n_fixes,
            "fixes_downweighted": fused.n_downweighted, "gps_rmse_m": fused.gps_rmse_m,
            "clock_shift_s": fused.clock_shift_s, "offset_s": fused.offset_s,
            "T_enu_w": fused.T_enu_w,
        }
    elif graph.kind_mask("loop").any():
        opt = optimize(graph, config.backend)
        graph, rejected = opt.graph, opt.rejected_edge_ids
    loops = judge_loops(candidates, rejected, rejected_reason)
    t_end = time.perf_counter()
    if sim_graph is not None:
        T_w_frame = sim_frame_poses(sim_graph.S_w_x, vo.frame_keyframe, vo.T_kf_frame)
    else:
        T_w_frame = vo.frame_poses(graph.T_w_x)
    n = len(seq)
    duration = float(seq.timestamps[-1] - seq.timestamps[0]) if n > 1 else 0.0
    steady = front.seconds_after_first_frame
    report: dict = {
        "sequence": sequence_summary(seq),
        "vo": "mono" if mono else "stereo",
        "scale": "unknown (monocular, VO units)" if mono else "metric (stereo baseline)",
        "graph": "sim3" if sim_graph is not None else "se3",
        "settings": dataclasses.asdict(config),
        # The same settings as a configuration file's section: `fabslam run --config` with
        # this block (JSON is YAML) repeats the run.
        "config": {"run": to_dict(config)},
        "counts": {
            "frames": n,
            "keyframes": len(vo.keyframes),
            "odometry_edges": len(vo.edges),
            "segments": vo.n_segments,
            "lost_frames": list(vo.lost_frames),
            "loop_candidates": len(loops),
            "loops_verified": sum(c.verified for c in loops),
            "loops_accepted": sum(c.accepted for c in loops),
            "loops_rejected_by_optimiser": len(rejected),
        },
        "timings_s": {
            "total": t_end - t_start,
            "frontend": t_vo - t_start,
            "vo_stages": vo.timings_s,
            "vo_profile": vo.profile,
            "place_recognition_and_verification": t_loops - t_vo,
            "optimisation": t_end - t_loops,
        },
        "throughput": {
            "frames_per_s_after_first": (n - 1) / steady if steady > 0 else None,
            "realtime_factor": duration / steady if steady > 0 and duration > 0 else None,
            # The tracking thread's CPU seconds over the same frames: what the wall figures
            # would be with a core to itself, and unlike them independent of the machine's
            # load (the machine this is measured on is shared).
            "tracking_thread_cpu_s_after_first": front.cpu_seconds_after_first_frame,
        },
        "notes": notes,
        "gps": gps_report,
    }
    report["metrics"], evaluation = evaluate_frames(seq, T_w_frame, mono)
    return RunResult(vo, graph, T_w_frame, loops, report, evaluation, front.descriptors,
                     tuple(words), sim_graph, tuple(loop_edges), tuple(trace))


def evaluate_frames(
    seq: ImageSequence, T_w_frame: np.ndarray, mono: bool
) -> tuple[dict | None, tuple[np.ndarray, np.ndarray] | None]:
    """A run's per-frame poses against the sequence's ground truth, if it has one.

    Args:
        seq: the sequence.
        T_w_frame: (N, 4, 4) per-frame cam0 poses.
        mono: align with Sim(3) (monocular, VO units) instead of SE(3).

    Returns:
        The metrics (`compare(...).metrics`) and (distance (N,) m, ATE (N,) m), or
        (None, None) without ground truth.
    """
    if seq.ground_truth is None:
        return None, None
    ev = compare(
        Trajectory(seq.timestamps, T_w_frame), Trajectory(seq.timestamps, seq.ground_truth),
        "sim3" if mono else "se3", by_index=True, est_name="estimate", ref_name="ground truth",
    )
    return ev.metrics, (ev.distance_m, ev.ate_errors_m)


def loop_segments(
    loops: Sequence[LoopCandidate], graph: PoseGraph, accepted: bool = True
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Positions of both ends of every accepted loop (or, with `accepted=False`, of every
    loop verified but rejected by the optimiser), from the graph's poses."""
    return [
        (graph.T_w_x[graph.row(c.match), :3, 3], graph.T_w_x[graph.row(c.query), :3, 3])
        for c in loops if c.verified and c.accepted == accepted
    ]


def write_run(
    out_dir: str | Path, seq: ImageSequence, result: RunResult, force: bool = False,
    dense: DenseResult | None = None,
    vo_pass: RunResult | None = None,
) -> Path:
    """Write a run's files into `out_dir` atomically (built aside, renamed when complete).

    Args:
        out_dir: the run folder: absent, empty, or a previous run folder.
        seq: the sequence that was run.
        result: what `process_sequence` returned.
        force: replace whatever `out_dir` holds.
        dense: dense maps of the run (`fabslam.app.dense.dense_run`), written beside the
            trajectory (cloud.ply, ...) and reported under "dense".
        vo_pass: the run before its refinement (`fabslam.app.refine`), whose trajectories
            and graph go into `out_dir/vo/` (the same files); `result` is then the refined run.

    Returns:
        The output folder.

    Raises:
        OutputError: `out_dir` holds files fabslam did not write (and not `force`).
    """
    from backend.evaluation.plots import plot_errors_over_distance, plot_trajectories_top

    out_dir = Path(out_dir)
    with atomic_directory(out_dir, kind="run", legacy=("report.json", "trajectory.kitti.txt"),
                          force=force) as tmp:
        write_kitti_poses(tmp / "trajectory.kitti.txt", result.T_w_frame)
        write_tum(tmp / "trajectory.tum", Trajectory(seq.timestamps, result.T_w_frame))
        if result.sim_graph is not None:
            write_sim3_g2o(tmp / "graph.g2o", result.sim_graph)
        else:
            write_g2o(tmp / "graph.g2o", result.graph)
        write_text_atomic(tmp / "loops.csv", loops_csv(result.loops))
        if vo_pass is not None:
            (tmp / "vo").mkdir()
            write_kitti_poses(tmp / "vo" / "trajectory.kitti.txt", vo_pass.T_w_frame)
            write_tum(tmp / "vo" / "trajectory.tum", Trajectory(seq.timestamps, vo_pass.T_w_frame))
            write_g2o(tmp / "vo" / "graph.g2o", vo_pass.graph)
        plots = tmp / "plots"
        plots.mkdir()
        reference = None
        T_plot, label = result.T_w_frame, "fabslam"
        metrics = result.report.get("metrics")
        if seq.ground_truth is not None:
            reference = ("ground truth", seq.ground_truth[:, :3, 3])
            if result.report.get("vo") == "mono" and metrics:
                # A monocular estimate is in VO units: drawn beside the ground truth only
                # after its Sim(3) alignment.
                T_plot = apply_alignment(np.asarray(metrics["T_ref_est"]), metrics["scale"],
                                         T_plot)
                label = "fabslam (mono, Sim3-aligned)"
        plot_trajectories_top(
            plots / "trajectory.png", [(label, T_plot[:, :3, 3])],
            loops=loop_segments(result.loops, result.graph),
            rejected=loop_segments(result.loops, result.graph, accepted=False),
            title=f"{seq.name}: top view", plane="xz", reference=reference,
        )
        if result.evaluation is not None:
            dist, err = result.evaluation
            aligned = "Sim3" if result.report.get("vo") == "mono" else "SE3"
            plot_errors_over_distance(
                plots / "errors.png", dist, err, title=f"{seq.name}: ATE ({aligned}-aligned)"
            )
        report = dict(result.report)
        if dense is not None:
            from fabslam.app.dense import write_dense

            write_dense(tmp, dense)
            report["dense"] = dense.report
        report["outputs"] = sorted(
            str(p.relative_to(tmp)) for p in tmp.rglob("*") if p.is_file()
        ) + ["report.json"]
        write_text_atomic(tmp / "report.json", dumps(report))
    return out_dir
