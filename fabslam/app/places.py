"""`fabslam places` as a library call: FAB-MAP over image folders, the matches CSV, the
loop-closure protocol and its figures, and geometric verification of accepted matches.

`recognise_places(dirs, out, config, vocabulary=..., truth=..., plot=..., calib=...)` observes
the images of `dirs` in order (name order within a folder, folders one after another) and
writes one CSV row per image: index,path,match_index,match_path,probability (match_index -1: a
new place; a place is named by the first image that founded it), plus verified,inliers with
`config.verify`.

Verification loads the matched images, describes them with ORB as the VO does for keyframes,
and runs the monocular verifier (`vo_frontend.verify.verify_mono`, with its dominant-plane
path) on each (query, match) pair with the intrinsics of a calib.yaml (distortion removed
first); a match it refutes founds a new place (the decision `fabslam run` makes too). The
question here is "the same place?", not "which relative pose?": a pair whose matches fit one
dominant plane (enough inliers, spread over both images) is verified even when the plane's
homography leaves its pose two-fold ambiguous (`Verification.same_place`), which `fabslam run`
refuses as a loop edge.
"""

from __future__ import annotations

import csv
import io
import logging
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from appearance.evaluation import (
    ClosureReport,
    check_exclude,
    evaluate_closures,
    load_truth,
    precision_recall,
)
from appearance.fabmap import FabMapConfig, calibrated, fabmap_from_vocabulary
from appearance.features import FeatureConfig
from appearance.recognition import Recognition, recognise, with_leave_out_samples
from appearance.vocabulary import DEFAULT_WORDS, VocabularyConfig, load_vocabulary
from backend.evaluation.plots import image_format, plot_place_matrices, plot_precision_recall
from fabslam.app.images import describe_images, image_paths, input_lengths, learn_vocabulary
from fabslam.core.atomic import check_output_file, write_text_atomic
from fabslam.core.camera import PinholeCamera
from fabslam.core.config import to_dict
from fabslam.core.errors import CalibrationError, ConfigError, DatasetError
from fabslam.core.progress import ProgressFactory, no_progress_factory
from sequences.base import Remap, load_gray
from sequences.folder import find_calib, read_calib_yaml, undistorter
from vo_frontend.features import orb_features
from vo_frontend.keyframes import Keyframe
from vo_frontend.verify import VerifyConfig, verify_mono

logger = logging.getLogger(__name__)

# ORB features per image for verification: the multi-scale ORB budget of a VO keyframe
# (`StereoVOConfig.place_features`).
_ORB_FEATURES = 1000


@dataclass(frozen=True)
class PlacesConfig:
    """Settings of `fabslam places`.

    Attributes:
        features: appearance features per image. With a given vocabulary its descriptor kind
            replaces `features.kind` (words only mean something in the descriptor space they
            were learned in). Small images are upscaled to the 640 px of the indoor
            training images (`FeatureConfig.min_side`).
        vocabulary: the vocabulary trained on the inputs when none is given; `n_words` is
            capped at a quarter of the images' descriptors (k-means needs several descriptors
            per word: 10 images x 1000 features train 2500 words, not 10000). Its default is
            the vocabulary size chosen on the synthetic town (`appearance.vocabulary`).
        fabmap: FAB-MAP settings; `fabmap.ignore_recent` is the exclusion window (places of
            the last N images are no candidates, nor counted as revisits against a truth),
            `fabmap.sequence_length` the temporal-consistency filter.
        likelihood_exponent: None: FAB-MAP's tempering comes from the vocabulary's
            calibration on its training sequences (`fabmap.calibration`); a value in (0, 1]
            replaces the calibrated exponent while the learned detector model stays.
        verify: verify each match FAB-MAP accepts geometrically (monocular, ORB); a refuted
            match founds a new place, and the CSV gets the columns verified,inliers.
        verification: the verifier's thresholds.
        seed: seed of k-means, of FAB-MAP's new-place samples and of RANSAC.
    """

    features: FeatureConfig = field(
        default_factory=lambda: FeatureConfig(max_features=1000, min_side=640))
    vocabulary: VocabularyConfig = field(
        default_factory=lambda: VocabularyConfig(n_words=DEFAULT_WORDS))
    fabmap: FabMapConfig = field(default_factory=FabMapConfig)
    likelihood_exponent: float | None = None
    verify: bool = False
    verification: VerifyConfig = field(default_factory=VerifyConfig)
    seed: int = 0

    def __post_init__(self) -> None:
        if self.seed < 0:
            raise ConfigError(f"PlacesConfig.seed must be >= 0, found {self.seed}")
        if self.likelihood_exponent is not None and not 0 < self.likelihood_exponent <= 1:
            raise ConfigError(
                f"likelihood_exponent: expected in (0, 1] or None, found "
                f"{self.likelihood_exponent}"
            )


@dataclass(frozen=True)
class PlacesSummary:
    """What `recognise_places` did (the JSON `fabslam places` prints, `as_dict`).

    Attributes:
        out: the matches CSV.
        images: images observed; matches: matches FAB-MAP accepted (those verification
            refuted included).
        config: the resolved settings.
        figures: the settings FAB-MAP used (threshold, decision, exclusion window, detector
            model, exponent), places founded; with a truth "closures" (the loop-closure
            protocol); with verification "verified" and "rejected_by_verification".
        vocabulary: where the vocabulary and the new-place samples came from.
        calibration: where the detector model and exponent came from.
        images_without_features: images that gave no feature.
        precision_recall: with a truth, the swept curve over each image's best place.
        plots: the precision-recall figure and the posterior matrix beside the truth.
        note: why the result is empty (a single image), else None.
    """

    out: Path
    images: int
    matches: int
    config: PlacesConfig
    figures: dict[str, Any] = field(default_factory=dict)
    vocabulary: str | None = None
    calibration: str | None = None
    images_without_features: tuple[str, ...] = ()
    precision_recall: dict[str, Any] | None = None
    plots: tuple[Path, ...] = ()
    note: str | None = None

    def __post_init__(self) -> None:
        if self.images < 0 or not 0 <= self.matches <= self.images:
            raise ConfigError(f"places summary: {self.matches} matches of {self.images} images")

    @property
    def closures(self) -> dict[str, Any] | None:
        """The loop-closure protocol's figures (with a truth), else None."""
        return self.figures.get("closures")

    def as_dict(self) -> dict[str, Any]:
        """The printed JSON, the resolved configuration under "config"."""
        out: dict[str, Any] = {"out": str(self.out)}
        if self.note is not None:
            out.update(images=self.images, matches=self.matches, note=self.note)
        else:
            out.update(self.figures)
            out.update(vocabulary=self.vocabulary, calibration=self.calibration,
                       images_without_features=list(self.images_without_features))
        if self.precision_recall is not None:
            out["precision_recall"] = self.precision_recall
        if self.plots:
            out["plot"] = str(self.plots[0])
            out["plots"] = [str(p) for p in self.plots]
        out["config"] = {"places": to_dict(self.config)}
        return out


def trained_words(config: VocabularyConfig, n_descriptors: int) -> int:
    """Words of a vocabulary trained on the evaluated images: at most a quarter of their
    descriptors."""
    return min(config.n_words, max(2, n_descriptors // 4))


def recognise_places(
    dirs: Sequence[str | Path],
    out: str | Path,
    config: PlacesConfig | None = None,
    *,
    vocabulary: str | Path | None = None,
    truth: str | Path | None = None,
    plot: str | Path | None = None,
    calib: str | Path | None = None,
    progress: ProgressFactory = no_progress_factory,
) -> PlacesSummary:
    """FAB-MAP over the images of `dirs`; the matches CSV written to `out` atomically.

    Args:
        dirs: folders of images, observed in order.
        out: the matches CSV.
        config: settings (default `PlacesConfig()`).
        vocabulary: a vocabulary file (.npz); None: train one on the inputs (optimistically
            biased; a warning says so), each query's new-place term then leaves out its own
            image and its neighbours.
        truth: ground truth (CSV of index pairs i,j or a square 0/1 .npy matrix).
        plot: precision-recall figure (.png/.pdf/.svg), needs `truth`; the posterior matrix
            beside the truth goes to NAME_matrix with the same suffix.
        calib: calib.yaml for `config.verify` (default: the one beside the images).
        progress: progress of the stages "features", "vocabulary", "FAB-MAP".

    Returns:
        The summary (`PlacesSummary`). A single image gives a stated empty result (matches 0
        and a note).

    Raises:
        ConfigError: a plot without truth, an unsupported plot format, an exclusion window
            as long as the sequence, invalid settings.
        CalibrationError: verification without intrinsics, or with invalid ones.
        DatasetError: a folder is missing or holds no images, or no image has features.
        EvaluationError: a truth file that does not fit the images.
        OutputError: `out` or `plot` is a folder (refused before any work).
    """
    config = config or PlacesConfig()
    if plot is not None and truth is None:
        raise ConfigError("--plot draws the precision-recall curve and needs --truth")
    if plot is not None:
        image_format(Path(plot))
    check_output_file(out)
    if plot is not None:
        check_output_file(plot)
    dir_paths = [Path(d) for d in dirs]
    paths = image_paths(dir_paths, dirs_only=True)
    calib_path = (find_calibration(None if calib is None else Path(calib), dir_paths)
                  if config.verify else None)
    fcfg = config.fabmap
    if len(paths) > 1:
        check_exclude(fcfg.ignore_recent, len(paths))
    truth_matrix = load_truth(truth, len(paths)) if truth is not None else None
    vocab = load_vocabulary(vocabulary) if vocabulary is not None else None
    features = config.features
    if vocab is not None:
        features = replace(features, kind=vocab.descriptor)
    descs, gists = describe_images(paths, features, fcfg.hybrid, progress("features"))
    empty = [str(p) for p, d in zip(paths, descs, strict=True) if d.shape[0] == 0]
    if len(empty) == len(paths):
        raise DatasetError(f"{dir_paths[0]}: no features in any of the {len(paths)} images")
    if len(paths) < 2:
        write_text_atomic(out, "index,path,match_index,match_path,probability\n"
                          f"0,{paths[0]},-1,,1.000000\n")
        return PlacesSummary(Path(out), images=1, matches=0, config=config,
                             note="a single image: no earlier place to match")
    if vocab is None:
        words = trained_words(config.vocabulary, sum(d.shape[0] for d in descs))
        logger.warning("no --vocab: training a %d-word vocabulary on the %d images being "
                       "evaluated; each query's new-place term leaves out its own image and "
                       "its neighbours, but not its revisits, so posteriors come out low "
                       "(train one on other sequences with `fabslam vocab train`)",
                       words, len(paths))
        # Calibrated on the same images' frame order (no labels: consecutive frames as
        # revisits, frames beyond the repeat gap as new places), as a vocabulary trained with
        # `fabslam vocab train` is on its training sequences; without it FAB-MAP's default
        # tempering accepts no match on real images (rtabmap_corridor: 0 of 44 revisits).
        vocab = learn_vocabulary(descs, gists, replace(config.vocabulary, n_words=words),
                                 features.kind, config.seed, progress("vocabulary"),
                                 sequence_lengths=input_lengths(dir_paths))
        vocab = with_leave_out_samples(vocab, len(paths))
        words_per_image = [vocab.training_words(i) for i in range(len(descs))]
        source = (f"trained on the {len(paths)} evaluated images (optimistic); new-place "
                  f"samples: the same images, each query's own and its +-"
                  f"{max(fcfg.ignore_recent, 1)} neighbours left out")
    else:
        words_per_image = [vocab.observed_words(d) for d in descs]
        source = f"{vocabulary}; new-place samples: its {vocab.n_training_images} training images"
    if config.likelihood_exponent is not None:
        # The learned detector model stays; only the exponent is the user's.
        fcfg = replace(calibrated(fcfg, vocab), likelihood_exponent=config.likelihood_exponent,
                       calibration="fixed")
    fm = fabmap_from_vocabulary(vocab, fcfg, np.random.default_rng(config.seed))
    verifier = (PairVerifier(paths, calib_path, config.verification, seed=config.seed)
                if calib_path is not None else None)
    rec = recognise(fm, words_per_image, gists, progress=progress("FAB-MAP"), verify=verifier)
    checks = verifier.checks if verifier is not None else None
    write_text_atomic(out, places_csv(paths, rec, checks))
    cal = vocab.stats.get("calibration")
    figures, report = places_summary(rec, calibrated(fcfg, vocab), truth_matrix, checks)
    calibration = ("none in the vocabulary: FabMapConfig defaults" if not cal else
                   ("the evaluated images' frame order (no labels; biased low: their "
                    "revisits are among the new-place samples)" if vocabulary is None
                    else "the vocabulary's training sequences") +
                   (" (exponent from --likelihood-exponent)"
                    if config.likelihood_exponent is not None else ""))
    pr_summary = None
    plots: tuple[Path, ...] = ()
    if truth_matrix is not None:
        predictions = [(k, int(rec.candidate_image[k]), float(rec.candidate_probability[k]))
                       for k in range(len(paths))]
        pr_summary = precision_recall(predictions, truth_matrix).summary()
        if plot is not None and report is not None:
            plots = (Path(plot), plot_places(Path(plot), report, rec, truth_matrix))
    return PlacesSummary(
        Path(out), images=len(paths), matches=int(figures["matches"]), config=config,
        figures=figures, vocabulary=source, calibration=calibration,
        images_without_features=tuple(empty), precision_recall=pr_summary, plots=plots,
    )


@dataclass(frozen=True)
class PairCheck:
    """Verification of one accepted match (query image, matched image)."""

    query: int
    match: int
    verified: bool
    inliers: int
    reason: str


def find_calibration(calib: Path | None, dirs: Sequence[Path]) -> Path:
    """The calib.yaml to use: --calib, else the one beside the images of the first folder.

    Raises:
        CalibrationError: none given and none found.
    """
    if calib is not None:
        if not calib.is_file():
            raise CalibrationError(f"{calib}: calibration file not found")
        return calib
    for d in dirs:
        found = find_calib(d)
        if found is not None:
            return found
    raise CalibrationError(
        f"--verify needs intrinsics: give --calib FILE or put a calib.yaml in {dirs[0]}"
    )


class PairVerifier:
    """Verifies (query, match) image pairs geometrically (monocular, scale-free), keeping
    every check; ORB features of each image are computed once.

    Args:
        paths: all images (indices refer to them).
        calib_path: calib.yaml (fx fy cx cy, optional width height distortion); images are
            undistorted with it first.
        config: verification thresholds.
        seed: RANSAC seed.

    Raises (on call):
        CalibrationError: the calibration is invalid or disagrees with the image size.
    """

    def __init__(self, paths: Sequence[Path], calib_path: Path,
                 config: VerifyConfig | None = None, seed: int = 0) -> None:
        self.paths = list(paths)
        self.calib_path = calib_path
        self.calib = read_calib_yaml(calib_path)
        self.config = config
        self.rng = np.random.default_rng(seed)
        self.checks: list[PairCheck] = []
        self._frames: dict[int, Keyframe] = {}
        self._camera: PinholeCamera | None = None
        self._remap: Remap | None = None

    def _keyframe(self, i: int) -> Keyframe:
        if i not in self._frames:
            img = load_gray(self.paths[i])
            if self._camera is None:
                self._camera = self.calib.camera(img.shape[1], img.shape[0])
                self._remap = undistorter(self.calib, self._camera)
            elif img.shape != (self._camera.height, self._camera.width):
                raise CalibrationError(
                    f"{self.paths[i]}: {img.shape[1]}x{img.shape[0]}, the first verified image "
                    f"is {self._camera.width}x{self._camera.height} ({self.calib_path})"
                )
            if self._remap is not None:
                img = self._remap(img)
            uv, des = orb_features(img, _ORB_FEATURES)
            self._frames[i] = Keyframe(i, i, 0.0, np.eye(4), 0, uv, des)
        return self._frames[i]

    def __call__(self, query: int, match: int) -> bool:
        b, a = self._keyframe(query), self._keyframe(match)
        assert self._camera is not None  # set by the first _keyframe
        v = verify_mono(b, a, self._camera, self.config, self.rng)
        same = bool(v.same_place)
        reason = (f"same place, no unique pose: {v.reason}" if same and not v.accepted
                  else v.reason)
        self.checks.append(PairCheck(query, match, same, v.inliers, reason))
        return same


def places_csv(
    paths: Sequence[Path], rec: Recognition, checks: Sequence[PairCheck] | None = None
) -> str:
    """The matches CSV: index,path,match_index,match_path,probability, plus verified,inliers
    when FAB-MAP's accepted matches were verified (empty for rows without a match). A match
    that failed verification keeps FAB-MAP's match_index with verified 0 (the image then
    founded a new place)."""
    by_query = {c.query: c for c in checks or ()}
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    head = ["index", "path", "match_index", "match_path", "probability"]
    writer.writerow(head + (["verified", "inliers"] if checks is not None else []))
    for k, m in enumerate(rec.matches):
        j = int(rec.candidate_image[k] if m.rejected else rec.match_image[k])
        p = m.candidate_probability if m.rejected else m.probability
        row = [k, paths[k], j, paths[j] if j >= 0 else "", f"{p:.6f}"]
        if checks is not None:
            c = by_query.get(k)
            row += ["", ""] if c is None else [int(c.verified), c.inliers]
        writer.writerow(row)
    return buf.getvalue()


def places_summary(
    rec: Recognition,
    config: FabMapConfig,
    truth: np.ndarray | None,
    checks: Sequence[PairCheck] | None = None,
) -> tuple[dict[str, Any], ClosureReport | None]:
    """JSON-ready figures of a `places` run; with truth, the loop-closure protocol with the
    exclusion window `config.ignore_recent` (the window FAB-MAP itself used)."""
    out: dict[str, Any] = {
        "images": len(rec.matches),
        "places": rec.n_places,
        "matches": int(np.sum(rec.match_image >= 0)) + sum(m.rejected for m in rec.matches),
        "threshold": config.match_threshold,
        "decision": config.decision,
        "exclude_recent": config.ignore_recent,
        "sequence_length": config.sequence_length,
        "p_detect": config.p_detect,
        "p_false": config.p_false,
        "likelihood_exponent": config.likelihood_exponent,
    }
    if checks is not None:
        out["verified"] = [[c.query, c.match] for c in checks if c.verified]
        out["rejected_by_verification"] = [[c.query, c.match, c.reason] for c in checks
                                           if not c.verified]
    report = None
    if truth is not None:
        report = evaluate_closures(rec.candidate_image, rec.candidate_probability, truth,
                                   config.ignore_recent, config.match_threshold)
        out["closures"] = report.summary()
    return out, report


def plot_places(path: Path, report: ClosureReport, rec: Recognition, truth: np.ndarray) -> Path:
    """The precision-recall curve at `path`, and the posterior matrix beside the truth at
    `path` with the suffix `_matrix` (same format); returns the second path."""
    plot_precision_recall(path, [("FAB-MAP", report.swept.precision, report.swept.recall)],
                          title="FAB-MAP place recognition")
    second = path.with_name(f"{path.stem}_matrix{path.suffix}")
    plot_place_matrices(second, rec.posteriors, truth, "FAB-MAP posterior",
                        title="posterior (row: query, column: founding image) and truth")
    return second
