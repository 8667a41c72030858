"""FAB-MAP on real images (`benchmarks/fabmap.py` runs these; `--places-only` alone):

"real_places" (always; alone with --places-only): the issue's real-image protocol. The
vocabulary (5000 words by default, --places-words) is trained on DIR/places/indoor_train only,
each folder one training sequence, so FAB-MAP's calibration comes from there. Then:

- rtabmap_corridor: each frame's best earlier frame, the previous 10 frames excluded, recall
  at 100 % precision and PR area, at FAB-MAP's default threshold and swept
  (appearance.evaluation.evaluate_closures); FAB-MAP as shipped, with its temporal filter
  (FILTER_LENGTH, chosen on the towns), with the mean-field normaliser, and with the published
  rules (fixed detector model and exponent, clipped motion prior, single-place decision);
  the filter at the baseline's length too, for comparison (not selected: "provenance");
  beside it the baseline, single images and with its 10-frame sequence filter.
  "missed_revisits" lists the revisits not accepted correctly (query, candidate, posterior,
  words): the diagnosis of the recall at the threshold.
- indoor_train_revisit: the training data's own revisit (office_d435 comes back to its first
  frames; truth from fundamental-matrix inliers, `REVISIT_MIN_INLIERS`): FAB-MAP over it at
  every filter length of the towns' grid (what real training data select, beside the towns:
  "provenance"), and kappa calibrated with that revisit known, with the corridor at that
  kappa (for comparison: not the default).
- TUM fr2/desk: `fabslam places --verify` (calib.yaml beside the frames): every match FAB-MAP
  accepts is verified, a refuted one founds a new place; the target is exactly 10-1 and 6-5
  accepted and verified (verified: the same place, `Verification.same_place`: 6-5 is a desk
  plane whose pose is two-fold ambiguous, so it gives no loop edge in `fabslam run`).

    .venv/bin/python benchmarks/fabmap.py --places-only [--town DIR --train-town DIR2]
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from appearance.bow_baseline import BowConfig, bow_scores, idf_weights
from appearance.evaluation import best_earlier, evaluate_closures, load_truth
from appearance.fabmap import (
    FabMapConfig,
    calibrated,
    fabmap_from_vocabulary,
    founding_observations,
    run_places,
)
from appearance.features import FeatureConfig, extract_descriptors
from appearance.gist import gist_descriptor
from appearance.recognition import recognise
from appearance.vocabulary import VocabularyConfig, train_vocabulary
from fabslam.app.places import PairVerifier
from sequences.base import list_images, load_gray

# Frame pairs (0-based, later first) that show the same place (data README: verified).
_TUM_TRUE = {(9, 0), (5, 4)}


# The temporal-consistency filter length reported beside the single-image model, chosen on
# the synthetic towns only (issue 10, after the filter was made to follow the route in
# observation time, `FabMap._sequence_ll`): `benchmarks/fabmap.py`'s town protocol (10k words
# trained on town seed 1000, every 2nd frame observed, ignore_recent 25), 2 x 300 and 2 x 600
# frames of seed 0; criterion fixed beforehand: the measure, overall recall at 100 %
# precision, mean of the two towns; grid L in {2, 3, 5, 7, 10, 15}. Measured (2x300 / 2x600):
# L=2 0.862 / 0.692 (mean 0.777), 3 0.830 / 0.308, 5 0.660 / 0.449, 7 0.734 / 0.596,
# 10 0.723 / 0.722 (0.722), 15 0.691 / 0.540; no filter (L=1) 0.883 / 0.833 beats all of them,
# so the towns do not ask for the filter at all; L = 2 is the best filter they select. (Before:
# 3, chosen on 2 x 300 of {1, 3, 5} with the place-index filter.) The corridor was not used.
# Real training data too (issue 10, places13): indoor_train's office_d435 comes back to its
# start (`_indoor_revisit`: 13 revisit queries by geometry, window = the calibration's repeat
# gap, 42 frames). There every filter length of the grid accepts nothing (recall at the
# default threshold 0.0, swept 0.0) against 0.154 (2 of 13, at 100 % precision) without the
# filter: its first pass founds places on its sparsest frames (38-40, ~100 words against a
# median of 276), which draw 0.5-0.85 of the posterior of the 99 queries after them, and a
# filter along the route carries that pull on. Joint criterion (the mean of the two towns and
# office_d435): L = 1 0.623, L = 2 0.518, every longer L lower; the selection stands (L = 2 is
# the best filter, no filter better still). The threshold: the towns keep 100 % precision
# only from 0.997 / 0.9999 up (2 x 300, 5k / 10k words; 2 x 600: 0.9999 / 0.9999999),
# office_d435 above 0.852 (its highest wrong best place, 116 -> 39; its 100 %-precision
# recall 0.154 is reached at 0.921), the corridor would need 0.821 or less (58 -> 16 at
# 0.853, 60 -> 21 at 0.821): the training data ask for a higher threshold, not a lower one,
# so 0.9 stays (office_d435 alone, at just above 0.852, would take 58 by 0.001: chance, and
# the towns refuse it).
FILTER_LENGTH = 2
# The lengths the towns were measured at (and the training revisit, `_indoor_revisit`).
FILTER_GRID = (2, 3, 5, 7, 10, 15)
FILTER_PROVENANCE = {
    "selected_on": "synthetic towns seed 0 (2 x 300 and 2 x 600 frames), vocabulary and "
                   "calibration on town seed 1000; never rtabmap_corridor or TUM",
    "criterion": "overall recall at 100 % precision, mean over the two towns, L in "
                 "{2, 3, 5, 7, 10, 15}",
    "town_recall_2x300_2x600": {"1 (off)": [0.883, 0.833], "2": [0.862, 0.692],
                                "3": [0.830, 0.308], "5": [0.660, 0.449],
                                "7": [0.734, 0.596], "10": [0.723, 0.722],
                                "15": [0.691, 0.540]},
    "selected": 2,
    "note": "the towns prefer no filter (L = 1) to every L > 1",
    "indoor_train_revisit": {
        "sequence": "indoor_train/office_d435, frames 167-175, 192-193 (and 150, 164) return "
                    "to frames 0-20: 166 pairs with >= 60 fundamental-matrix inliers "
                    "(benchmarks/fabmap_real._indoor_revisit, REVISIT_MIN_INLIERS)",
        "recall_at_100_precision_by_L": {"1 (off)": 0.154, "2": 0.0, "3": 0.0, "5": 0.0,
                                         "7": 0.0, "10": 0.0, "15": 0.0},
        "joint_mean_towns_and_office": {"1 (off)": 0.623, "2": 0.518, "3": 0.379,
                                        "5": 0.370, "7": 0.443, "10": 0.482, "15": 0.410},
        "selects": "L = 1 (no filter) like the towns; best filter still 2",
        "threshold_at_100_precision": {"town_2x300_5k": 0.997, "town_2x300_10k": 0.9999,
                                       "town_2x600_5k": 0.9999, "town_2x600_10k": 0.9999999,
                                       "office_d435": "above 0.852 (0.921 swept)"},
        "threshold": "0.9 stays: the training data ask for a higher one, not a lower one",
    },
    "kappa_with_revisit_known": "0.106 (calibrate(same_place=office_d435's revisit); "
                                "shipped 0.0885 takes the revisit for new places); not the "
                                "default: `vocab train` has no geometric labels, and the "
                                "single-image model is unchanged on the corridor (0.886)",
    "calibration": "p_detect, p_false, kappa: learned on the vocabulary's training "
                   "sequences (indoor_train for the real images), appearance.calibration",
    "decision_neighbourhood": "motion_spread 2 (chosen on the town before issue 10); a wider "
                              "one (3, 4, 5) was measured and lowers the 2 x 600 town to "
                              "0.59 / 0.47 / 0.50 overall: not changed",
    "decision_densest_window": "issue 10 (places16), measured and not adopted: the same "
                               "+-2 window placed where the posterior holds the most mass "
                               "(match: the best place inside it) instead of centred on the "
                               "best place. Towns (criterion above, 10k words trained on seed "
                               "1000, today's code): 2 x 300 0.968 -> 0.979, 2 x 600 0.919 -> "
                               "0.899, mean 0.944 -> 0.939 (with filter 2: 0.979 -> 0.989, "
                               "0.909 -> 0.919); office_d435's revisit 0.154 either way: the "
                               "towns keep the centred window (the corridor would reach 0.955)",
    "blank_frames": "issue 10 (places16): a frame without words carries the previous "
                    "query's posterior forward (a dropped observation, no motion step): a "
                    "model rule, no value chosen; the towns and indoor_train have no such "
                    "frame, so their figures are unchanged",
}
# The baseline's sequence filter: the 10 frames of the DBoW measurement.
BASELINE_FILTER = 10


def _tum_pair_table(values: np.ndarray, larger_is_closer: bool) -> dict:
    """How far one pairwise measure separates the true TUM pairs from the closest false pair.

    Args:
        values: (10, 10) symmetric measure between frames 1..10 (index = frame - 1).
        larger_is_closer: True for counts (shared words, matches), False for distances.

    Returns:
        The two true pairs' values and the closest false pair (later frame, earlier frame).
    """
    sign = 1.0 if larger_is_closer else -1.0
    false = [(sign * values[i, j], i + 1, j + 1) for i in range(10) for j in range(i)
             if (i, j) not in _TUM_TRUE]
    _, fi, fj = max(false)
    r = 3 if values.dtype.kind == "f" else None
    return {
        "10-1": round(values[9, 0].item(), r), "6-5": round(values[5, 4].item(), r),
        "closest_false_pair": f"{fi}-{fj}",
        "closest_false": round(values[fi - 1, fj - 1].item(), r),
    }


def _sift_pair_evidence(imgs: list[np.ndarray], pairs: np.ndarray) -> tuple[np.ndarray, ...]:
    """Geometric evidence between image pairs, independent of the visual words.

    Args:
        imgs: grey images.
        pairs: (P, 2) int indices into imgs.

    Returns:
        (P,) int64 SIFT matches passing Lowe's ratio test at 0.8, and (P,) int64 inliers of
        a fundamental matrix fitted to them by MAGSAC at 1 px (no calibration needed; 0 with
        fewer than 8 matches or no model).
    """
    sift = cv2.SIFT_create(1000)
    feats = [sift.detectAndCompute(im, None) for im in imgs]
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    cv2.setRNGSeed(0)
    ratio = np.zeros(len(pairs), dtype=np.int64)
    inliers = np.zeros(len(pairs), dtype=np.int64)
    for k, (i, j) in enumerate(np.asarray(pairs, dtype=np.int64).reshape(-1, 2)):
        (ka, da), (kb, db) = feats[i], feats[j]
        if da is None or db is None or len(da) < 2 or len(db) < 2:
            continue
        good = [m for m, n in matcher.knnMatch(da, db, k=2) if m.distance < 0.8 * n.distance]
        ratio[k] = len(good)
        if len(good) >= 8:
            pa = np.float32([ka[m.queryIdx].pt for m in good])
            pb = np.float32([kb[m.trainIdx].pt for m in good])
            try:
                _, mask = cv2.findFundamentalMat(pa, pb, cv2.USAC_MAGSAC, 1.0, 0.999, 2000)
            except cv2.error:  # degenerate sample sets (all points on a line): no model
                mask = None
            inliers[k] = 0 if mask is None else int(mask.sum())
    return ratio, inliers


def _tum_separation(paths: list[Path], words: list[np.ndarray]) -> dict:
    """Pairwise evidence between the ten frames from four independent cues, each compared
    with the closest false pair: the ceiling any appearance model faces on this scene."""
    imgs = [load_gray(p) for p in paths]
    shared = np.array([[np.intersect1d(a, b).size for b in words] for a in words])
    pairs = np.array([(i, j) for i in range(10) for j in range(i)])
    r, f = _sift_pair_evidence(imgs, pairs)
    ratio = np.zeros((10, 10), dtype=np.int64)
    inliers = np.zeros((10, 10), dtype=np.int64)
    ratio[pairs[:, 0], pairs[:, 1]] = ratio[pairs[:, 1], pairs[:, 0]] = r
    inliers[pairs[:, 0], pairs[:, 1]] = inliers[pairs[:, 1], pairs[:, 0]] = f
    g = np.array([gist_descriptor(im) for im in imgs])
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    gist = np.linalg.norm(g[:, None] - g[None], axis=2)
    return {
        "shared_words": _tum_pair_table(shared, True),
        "sift_ratio_matches": _tum_pair_table(ratio, True),
        "fundamental_inliers": _tum_pair_table(inliers, True),
        "gist_distance": _tum_pair_table(gist, False),
    }


def bench_tum(data: Path, vocab, fcfg: FeatureConfig, train_dirs: list[Path]) -> dict:
    folder = data / "places" / "tum_fr2_desk"
    if not folder.is_dir():
        return {"measured": False, "reason": f"{folder} not found"}
    source = f"{vocab.n_words} words trained on KITTI 06 (not the test images)"
    if train_dirs:
        train = [p for d in train_dirs for p in list_images(d)]
        if len(train) < 2:
            return {"measured": False, "reason": f"--tum-train {train_dirs}: < 2 images"}
        tcfg = FeatureConfig(max_features=fcfg.max_features, max_side=640)
        vocab = train_vocabulary([extract_descriptors(load_gray(p), tcfg) for p in train],
                                 VocabularyConfig(n_words=vocab.n_words), "rootsift",
                                 np.random.default_rng(0))
        source = (f"{vocab.n_words} words trained on {len(train)} images of "
                  f"{', '.join(str(d) for d in train_dirs)}")
    paths = [folder / f"{k}.png" for k in range(1, 11)]
    words = [vocab.observed_words(extract_descriptors(load_gray(p), fcfg)) for p in paths]
    # The default (sampled, tempered) and both normalisers as published (untempered).
    runs = {f"{method}_kappa_{kappa:g}": _tum_run(
                vocab, words, FabMapConfig(new_place=method, likelihood_exponent=kappa))
            for method, kappa in (("sampled", 0.05), ("sampled", 1.0), ("mean_field", 1.0))}
    return {
        "measured": True,
        "vocabulary": source,
        **runs,
        "separation": _tum_separation(paths, words),
        "met": any(run["met"] for run in runs.values()),
    }


def _tum_run(vocab, words: list[np.ndarray], cfg: FabMapConfig) -> dict:
    """FAB-MAP over the ten frames in order, checked against the issue's TUM target."""
    matches = run_places(fabmap_from_vocabulary(vocab, cfg, np.random.default_rng(0)), words)
    # Frames are numbered from 1, -1 stays "none".
    match, cand = (np.where(f >= 0, f + 1, -1) for f in founding_observations(matches))
    rows = [{"frame": k + 1, "match": int(match[k]), "probability": round(m.probability, 4),
             "best_earlier": int(cand[k]), "best_probability": round(m.candidate_probability, 4)}
            for k, m in enumerate(matches)]
    ok_10 = rows[9]["best_earlier"] == 1 and rows[9]["best_probability"] >= 0.9
    ok_6 = rows[5]["best_earlier"] == 5 and rows[5]["best_probability"] >= 0.9
    others = [r for r in rows if r["frame"] not in (6, 10)]
    ok_rest = all(r["best_probability"] <= 0.5 for r in others)
    return {
        "frames": rows,
        "10_matches_1_p>=0.9": ok_10,
        "6_matches_5_p>=0.9": ok_6,
        "no_other_match_p>0.5": ok_rest,
        "met": bool(ok_10 and ok_6 and ok_rest),
    }


def _round(d: dict) -> dict:
    return {k: round(v, 4) if isinstance(v, float) else v for k, v in d.items()}


def _closures_fabmap(vocab, words: list[np.ndarray], truth: np.ndarray, cfg: FabMapConfig,
                     verify=None) -> dict:
    rec = recognise(fabmap_from_vocabulary(vocab, cfg, np.random.default_rng(0)), words,
                    verify=verify)
    rep = evaluate_closures(rec.candidate_image, rec.candidate_probability, truth,
                            cfg.ignore_recent, cfg.match_threshold)
    # The revisits not accepted correctly (the diagnosis: which queries, which candidate,
    # how sure; file k + 1 is image k).
    positive = np.array([truth[i, : max(i - cfg.ignore_recent, 0)].any()
                         for i in range(truth.shape[0])])
    missed = [{"query": int(i), "candidate": int(rep.best[i]), "correct": bool(rep.correct[i]),
               "probability": round(float(rep.score[i]), 3), "words": int(len(words[i]))}
              for i in np.flatnonzero(positive)
              if not (rep.correct[i] and rep.score[i] >= cfg.match_threshold)]
    return {**_round(rep.summary()), "missed_revisits": missed}


def _closures_bow(vocab, ids: list[np.ndarray], truth: np.ndarray, exclude: int,
                  length: int) -> dict:
    s = bow_scores(ids, idf_weights(vocab.training_occurrence()), BowConfig(length))
    return _round(evaluate_closures(*best_earlier(s, exclude), truth, exclude).summary())


def bench_real_places(data: Path, sizes: tuple[int, ...]) -> dict:
    """The issue's real-image protocol: a vocabulary trained on places/indoor_train only (each
    folder one training sequence: FAB-MAP's detector model and exponent are calibrated on
    it), then rtabmap_corridor (each frame's best earlier frame, the previous 10 excluded)
    with FAB-MAP and the DBoW-style baseline side by side, and TUM fr2/desk through
    FAB-MAP + geometric verification (its calib.yaml)."""
    places = data / "places"
    train_dirs = [places / "indoor_train" / "office_d435", places / "indoor_train" /
                  "tum_fr3_office"]
    rtab, tum = places / "rtabmap_corridor", places / "tum_fr2_desk"
    if not all(d.is_dir() for d in (*train_dirs, rtab, tum)):
        return {"measured": False, "reason": f"{places}: indoor_train, rtabmap_corridor or "
                                             "tum_fr2_desk missing"}
    fcfg = FeatureConfig(min_side=640)  # as `fabslam places` and `vocab train`
    train_paths = [list_images(d) for d in train_dirs]
    t0 = time.perf_counter()
    train = [extract_descriptors(load_gray(p), fcfg) for ps in train_paths for p in ps]
    rtab_paths, tum_paths = list_images(rtab), list_images(tum)
    rtab_d = [extract_descriptors(load_gray(p), fcfg) for p in rtab_paths]
    tum_d = [extract_descriptors(load_gray(p), fcfg) for p in tum_paths]
    truth = load_truth(rtab / "truth.npy", len(rtab_paths))
    out: dict[str, object] = {
        "measured": True, "training_images": len(train),
        "feature_seconds": round(time.perf_counter() - t0, 1),
        "rtabmap_frames": len(rtab_paths),
        "rtabmap_frames_without_features": [p.name for p, d in zip(rtab_paths, rtab_d,
                                                                    strict=True) if not len(d)],
        "exclude_recent": 10, "fabmap_filter_length": FILTER_LENGTH,
        "baseline_filter_length": BASELINE_FILTER, "provenance": FILTER_PROVENANCE,
    }
    for n_words in sizes:
        vocab = train_vocabulary(train, VocabularyConfig(n_words=n_words), fcfg.kind,
                                 np.random.default_rng(0),
                                 sequence_lengths=[len(p) for p in train_paths])
        words = [vocab.observed_words(d) for d in rtab_d]
        ids = [vocab.quantise(d) for d in rtab_d]
        base = FabMapConfig(ignore_recent=10)
        cal = calibrated(base, vocab)
        res: dict[str, object] = {
            "calibration": _round(vocab.stats["calibration"]),
            "fabmap": _closures_fabmap(vocab, words, truth, base),
            f"fabmap_filter_{FILTER_LENGTH}": _closures_fabmap(
                vocab, words, truth, replace(base, sequence_length=FILTER_LENGTH)),
            # The baseline's own length, for comparison only: not selected (see provenance).
            f"fabmap_filter_{BASELINE_FILTER}_not_selected": _closures_fabmap(
                vocab, words, truth, replace(base, sequence_length=BASELINE_FILTER)),
            "fabmap_mean_field": _closures_fabmap(vocab, words, truth,
                                                  replace(base, new_place="mean_field")),
            "fabmap_published_rules": _closures_fabmap(
                vocab, words, truth, replace(base, calibration="fixed", motion_model="clipped",
                                             decision="place")),
            "baseline_bow": _closures_bow(vocab, ids, truth, 10, 1),
            f"baseline_bow_filter_{BASELINE_FILTER}": _closures_bow(vocab, ids, truth, 10,
                                                                    BASELINE_FILTER),
        }
        r = res["fabmap"]["recall_at_threshold"]
        rf = res[f"fabmap_filter_{FILTER_LENGTH}"]["recall_at_threshold"]
        res["rtabmap_target"] = {
            "fabmap_recall_at_threshold_100_precision": r
            if res["fabmap"]["precision_at_threshold"] == 1.0 else 0.0,
            "target": 0.95, "met": bool(r >= 0.95 and res["fabmap"]["precision_at_threshold"]
                                        == 1.0),
            "filtered_recall_at_threshold": rf, "filtered_target": 1.0,
            "filtered_met": bool(rf >= 1.0),
        }
        res["indoor_train_revisit"] = _indoor_revisit(
            vocab, train_paths[0], [len(p) for p in train_paths], [vocab.observed_words(d)
                                                                   for d in train], words, truth)
        res["tum_fr2_desk"] = _tum_verified(vocab, tum_paths, tum_d, tum / "calib.yaml")
        res["fabmap_config"] = {k: getattr(cal, k) for k in (
            "p_detect", "p_false", "likelihood_exponent", "p_new_place", "motion_model",
            "motion_spread", "motion_weight", "decision", "match_threshold")}
        out[f"words_{n_words}"] = res
    return out


# Geometric truth of the training route's revisit (office_d435 comes back to its first frames;
# issue 10, places13): a pair farther apart than the calibration's repeat gap shows the same
# place when a fundamental matrix explains >= 60 of its SIFT ratio-test matches. Where 60
# comes from: pairs 60-70 frames apart, which share no view, have at most 23 inliers at the
# 99th percentile (fitting F to random matches in an office of repeated lights and monitors
# finds 15-25); the returns 167-175 -> 0-20 have 60-200. Measured on office_d435 only.
REVISIT_MIN_INLIERS = 60


def _training_revisits(paths: list[Path], occurrence: np.ndarray, gap: int) -> np.ndarray:
    """(K, 2) pairs (later, earlier) of one training sequence farther apart than `gap` that
    show the same place by geometry (`REVISIT_MIN_INLIERS`).

    Only pairs sharing more words than the median pair beyond the gap are checked (the
    words only bound the work, the geometry decides): the median leaves out half the
    pairs, and every verified revisit shares at least 3 times as many.
    """
    z = np.asarray(occurrence, dtype=np.float64)
    size = np.maximum(z.sum(axis=1), 1.0)
    cos = (z @ z.T) / np.sqrt(size[:, None] * size[None, :])
    n = z.shape[0]
    i, j = np.tril_indices(n, -gap - 1)
    keep = cos[i, j] > np.median(cos[i, j])
    pairs = np.column_stack([i[keep], j[keep]])
    _, inliers = _sift_pair_evidence([load_gray(p) for p in paths], pairs)
    return pairs[inliers >= REVISIT_MIN_INLIERS]


def _indoor_revisit(vocab, paths: list[Path], lengths: list[int], words: list[np.ndarray],
                    rtab_words: list[np.ndarray], rtab_truth: np.ndarray) -> dict:
    """The training data's own revisit (indoor_train/office_d435, the first training
    sequence): what it selects, and the calibration with its revisit known.

    - FAB-MAP over office_d435 in order, with the vocabulary it trained (each query's own
      frame and those within the exclusion window left out of the new-place samples), the
      window the calibration's repeat gap (frames closer are one view), truth the geometric
      revisits above: recall at 100 % precision at the default threshold and swept, for
      every filter length of the towns' grid.
    - kappa calibrated with those revisits known (`calibrate(same_place=...)`): before, the
      calibration took them for new places; and the corridor at that kappa (comparison).
    """
    from appearance.calibration import calibrate

    cal = vocab.stats["calibration"]
    gap, n = int(cal["gap"]), lengths[0]
    occ = vocab.training_occurrence().toarray()[:n] > 0
    t0 = time.perf_counter()
    revisits = _training_revisits(paths, occ, gap)
    lag = np.abs(np.arange(n)[:, None] - np.arange(n)[None, :])
    truth = lag <= gap
    truth[revisits[:, 0], revisits[:, 1]] = truth[revisits[:, 1], revisits[:, 0]] = True
    frames = np.full(vocab.n_training_images, -1, dtype=np.int64)
    frames[:n] = np.arange(n)
    own = replace(vocab, stats={**vocab.stats, "sample_frames": frames.tolist()})
    by_length = {}
    for length in (1, *FILTER_GRID):
        cfg = FabMapConfig(ignore_recent=gap, sequence_length=length)
        rec = recognise(fabmap_from_vocabulary(own, cfg, np.random.default_rng(0)),
                        words[:n])
        rep = evaluate_closures(rec.candidate_image, rec.candidate_probability, truth, gap,
                                cfg.match_threshold).summary()
        by_length[str(length)] = {k: rep[k] for k in (
            "recall_at_threshold", "precision_at_threshold", "swept_recall_at_100_precision",
            "swept_threshold_at_100_precision")}
    known = calibrate(vocab.chow_liu, vocab.training_occurrence(), lengths,
                      same_place=revisits)
    base = FabMapConfig(ignore_recent=10, calibration="fixed", p_detect=known.p_detect,
                        p_false=known.p_false, likelihood_exponent=known.likelihood_exponent)
    return {
        "sequence": str(paths[0].parent), "frames": n, "exclude_recent": gap,
        "revisit_pairs": int(revisits.shape[0]),
        "revisit_queries": sorted({int(i) for i in revisits[:, 0]}),
        "min_inliers": REVISIT_MIN_INLIERS,
        "by_filter_length": {k: _round(v) for k, v in by_length.items()},
        "kappa_with_revisits_known": round(known.likelihood_exponent, 4),
        "kappa_as_shipped": round(float(cal["likelihood_exponent"]), 4),
        "rtabmap_at_that_kappa_not_selected": {
            f"filter_{length}": {k: v for k, v in _closures_fabmap(
                vocab, rtab_words, rtab_truth, replace(base, sequence_length=length)).items()
                if k in ("recall_at_threshold", "precision_at_threshold",
                         "swept_recall_at_100_precision")}
            for length in (1, FILTER_LENGTH)},
        "seconds": round(time.perf_counter() - t0, 1),
    }


def _tum_verified(vocab, paths: list[Path], descs: list[np.ndarray], calib: Path) -> dict:
    """`fabslam places tum_fr2_desk --verify`: FAB-MAP's accepted matches, each verified
    (a rejected one founds a new place); target: exactly 10-1 and 6-5 accepted and verified."""
    words = [vocab.observed_words(d) for d in descs]
    verifier = PairVerifier(paths, calib)
    rec = recognise(fabmap_from_vocabulary(vocab, FabMapConfig(), np.random.default_rng(0)),
                    words, verify=verifier)
    name = {i: p.stem for i, p in enumerate(paths)}
    checks = [{"pair": f"{name[c.query]}-{name[c.match]}", "verified": c.verified,
               "inliers": c.inliers, "reason": c.reason} for c in verifier.checks]
    good = {f"{name[c.query]}-{name[c.match]}" for c in verifier.checks if c.verified}
    best = [f"{name[k]}-{name[int(j)]}" if j >= 0 else f"{name[k]}-none"
            for k, j in enumerate(rec.candidate_image)]
    return {"accepted_and_checked": checks, "best_earlier": best,
            "met": good == {"10-1", "6-5"}}
