"""`fabslam places` beyond FAB-MAP itself: the CSV, the loop-closure figures and plots, and
geometric verification of accepted matches.

Loads the matched images, describes them with ORB as the VO does for keyframes, and runs the
monocular verifier (`vo_frontend.verify.verify_mono`, with its dominant-plane path) on each
(query, match) pair with the intrinsics of a calib.yaml (distortion removed first).
"""

from __future__ import annotations

import csv
import io
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from appearance.evaluation import ClosureReport, evaluate_closures
from appearance.fabmap import FabMapConfig
from appearance.recognition import Recognition
from backend.plots import plot_place_matrices, plot_precision_recall
from fabslam.errors import CalibrationError
from vo_frontend.datasets.base import load_gray
from vo_frontend.datasets.folder import find_calib, read_calib_yaml, undistorter
from vo_frontend.features import orb_features
from vo_frontend.keyframes import Keyframe
from vo_frontend.verify import VerifyConfig, verify_mono

# ORB features per image for verification: the multi-scale ORB budget of a VO keyframe
# (`StereoVOConfig.place_features`).
_ORB_FEATURES = 1000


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
        self._camera = None
        self._remap = None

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
        v = verify_mono(b, a, self._camera, self.config, self.rng)
        self.checks.append(PairCheck(query, match, v.accepted, v.inliers, v.reason))
        return v.accepted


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
) -> tuple[dict[str, object], ClosureReport | None]:
    """JSON-ready figures of a `places` run; with truth, the loop-closure protocol with the
    exclusion window `config.ignore_recent` (the window FAB-MAP itself used)."""
    out: dict[str, object] = {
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
