"""FAB-MAP benchmark: quantisation and inference speed, dense/inverted agreement, real images,
synthetic-town precision-recall.

Prints ONE JSON object. Speeds are medians over repeated calls, reported with a baseline
measured in the same run (exact quantisation; the dense FAB-MAP 1.0 form at 1k places;
quantisation without the library's single-thread BLAS guard), since the machine is shared and
absolute times drift.

    .venv/bin/python benchmarks/fabmap.py [--data DIR] [--town DIR --train-town DIR2]
        [--town-step K] [--tum-train DIR...] [--quick]

TUM fr2/desk (DIR/places/tum_fr2_desk, frames 1..10): the issue's target is 10 -> 1 and
6 -> 5 at posterior >= 0.9 and no other frame's best earlier place above 0.5. Reported for the
default model (sampled new-place term, tempered) and for both published normalisers
untempered, with a vocabulary of 10k words trained on KITTI 06 or, with --tum-train, on the
images of the given folders. "separation" compares the two true pairs with the closest false
pair under four cues (shared words, SIFT ratio-test matches, fundamental-matrix inliers,
GIST distance): how much any appearance model has to work with on this scene.

--town DIR --train-town DIR2: two synthetic towns written by `fabslam synth` (layout in
vo_frontend/datasets/synthetic.py) with different seeds. The vocabulary (and FAB-MAP's
new-place samples) are learned on every 3rd frame of DIR2 with the features `fabslam run`
uses (FeatureConfig(max_side=640)); FAB-MAP then observes every K-th frame of DIR's sessions
in order (session 0, then 1, ...; keyframes of `fabslam run` are about every 2.5 frames), with
`ignore_recent` covering the same ~50 frames the run's 20 keyframes do. Ground truth is
DIR/places/truth.npy restricted to the observed frames. The convention (decided here):

- a query is a positive when an earlier observed frame is a revisit of it (truth == 2: the
  same place, seen again after >= 30 m of driving or in another session);
- a query's prediction is its best place (regardless of the threshold), represented by the
  frame that founded the place, with that place's posterior; it is correct iff truth == 2
  (same-pass neighbours, truth == 1, are wrong: `ignore_recent` keeps them out anyway);
- recall at 100 % precision and AP are computed over all queries ("overall"), over the
  queries of the first session ("within_session": its map holds only that session), and over
  the queries of the later sessions ("across_sessions": their revisits are of the earlier
  session; a correct match to a revisited place of the same later session also counts).

Without --train-town the town is not measured: a vocabulary learned on the test images would
flatter the result. On the town the DBoW-style baseline (appearance/bow_baseline.py: tf-idf,
L1 score, same vocabulary, same window) is reported beside FAB-MAP, and the vocabulary is
calibrated on the training town (one drive: its detector model and likelihood exponent).

"real_places" (always; alone with --places-only) and TUM fr2/desk: the real-image protocols
of `benchmarks/fabmap_real.py`, described there.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import resource
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from _common import data_dir, load_1min
from fabmap_real import FILTER_LENGTH, FILTER_PROVENANCE, bench_real_places, bench_tum

from appearance.bow_baseline import bow_scores, idf_weights
from appearance.evaluation import (
    best_earlier,
    precision_recall,
)
from appearance.fabmap import (
    FabMap,
    FabMapConfig,
    fabmap_from_vocabulary,
    founding_observations,
    run_places,
)
from appearance.features import FeatureConfig, extract_descriptors
from appearance.vocabulary import VocabularyConfig, train_vocabulary
from sequences.base import list_images, load_gray


def _rss_mb() -> float:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def _times_ms(fn, repeats: int) -> np.ndarray:
    """(repeats,) wall time of each call of fn (ms)."""
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return np.array(ts) * 1e3


def _median_ms(fn, repeats: int) -> float:
    return float(np.median(_times_ms(fn, repeats)))


def _kitti_images(data: Path, quick: bool) -> list[Path]:
    seq = data / "kitti" / "sequences" / "06"
    paths = list(list_images(seq / "image_0"))
    if not quick:
        paths += list(list_images(seq / "image_1"))
    return paths


def bench_quantise(descs: list[np.ndarray], rng: np.random.Generator, quick: bool) -> tuple:
    cfg = VocabularyConfig(n_words=10000)
    t0 = time.perf_counter()
    vocab = train_vocabulary(descs, cfg, "rootsift", rng)
    train_s = time.perf_counter() - t0
    allx = np.concatenate(descs)
    q = allx[rng.choice(allx.shape[0], 1000, replace=False)]
    reps = 10 if quick else 40
    approx_ts = _times_ms(lambda: vocab.quantise(q), reps)
    approx, approx_p90 = float(np.median(approx_ts)), float(np.percentile(approx_ts, 90))
    # The same search without the single-thread BLAS guard (the library before the fix).
    unguarded_ts = _times_ms(lambda: vocab._quantise_index(q, None), reps)
    unguarded, unguarded_p90 = (float(np.median(unguarded_ts)),
                                float(np.percentile(unguarded_ts, 90)))
    exact = _median_ms(lambda: vocab.quantise(q, exact=True), max(3, reps // 4))
    return vocab, {
        "vocabulary_words": vocab.n_words,
        "vocabulary_cells": vocab.n_cells,
        "n_probe": vocab.n_probe,
        "training_images": vocab.n_training_images,
        "training_descriptors": int(allx.shape[0]),
        "train_seconds_incl_chow_liu": round(train_s, 2),
        "quantise_1000_ms_median": round(approx, 2),
        "quantise_1000_ms_p90": round(approx_p90, 2),
        "quantise_1000_ms_median_without_blas_guard": round(unguarded, 2),
        "quantise_1000_ms_p90_without_blas_guard": round(unguarded_p90, 2),
        "quantise_1000_exact_ms_median": round(exact, 2),
        "speedup_vs_exact": round(exact / approx, 2),
        "index_agreement_with_exact": vocab.agreement(q),
        "target_quantise_ms": 10.0,
        "met": approx <= 10.0,
    }


def bench_inference(vocab, rng: np.random.Generator, quick: bool) -> dict:
    v, w = vocab.n_words, 300
    samples = [vocab.training_words(i) for i in range(vocab.n_training_images)]
    cfg = FabMapConfig(n_samples=100)
    out: dict[str, object] = {"words_per_image": w, "vocabulary_words": v}
    gc.collect()
    rss0 = _rss_mb()
    fm = FabMap(vocab.chow_liu, samples, cfg, np.random.default_rng(0))
    sizes = (1000, 10000) if quick else (1000, 10000, 100000)
    reps = 15 if quick else 31
    for n in sizes:
        t0 = time.perf_counter()
        while fm.n_places < n:
            k = min(10000, n - fm.n_places)
            fm.add_places([np.sort(rng.choice(v, w, replace=False)).astype(np.int32)
                           for _ in range(k)])
        build = time.perf_counter() - t0
        queries = [rng.choice(v, w, replace=False) for _ in range(reps)]
        it = iter(queries)
        ms = _median_ms(lambda it=it: fm.observe(next(it)), reps)
        out[f"places_{n}"] = {
            "query_and_update_ms_median": round(ms, 2),
            "build_seconds": round(build, 1),
            "map_rss_mb": round(_rss_mb() - rss0, 0),
        }
    # Baseline in the same run: the dense FAB-MAP 1.0 form at 1k places.
    dense = FabMap(vocab.chow_liu, samples, FabMapConfig(n_samples=100, inference="dense"),
                   np.random.default_rng(0))
    dense.add_places([rng.choice(v, w, replace=False) for _ in range(1000)])
    qs = iter([rng.choice(v, w, replace=False) for _ in range(5)])
    out["dense_places_1000_ms_median"] = round(_median_ms(lambda: dense.observe(next(qs)), 5), 1)
    out["peak_rss_mb_process"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
    top = out.get("places_100000")
    out["target_ms_at_100k"] = 25.0
    out["met"] = None if top is None else bool(top["query_and_update_ms_median"] <= 25.0)
    return out


def bench_agreement(vocab, rng: np.random.Generator) -> dict:
    v = vocab.n_words
    samples = [vocab.training_words(i) for i in range(vocab.n_training_images)]
    protos = [samples[int(i)] for i in rng.choice(len(samples), 15)]
    maps = [FabMap(vocab.chow_liu, samples, FabMapConfig(n_samples=40, inference=inf),
                   np.random.default_rng(3)) for inf in ("dense", "inverted")]
    max_diff, same = 0.0, True
    for k in range(60):
        p = protos[k % 15]
        words = np.unique(np.r_[p[rng.random(p.size) < 0.7], rng.choice(v, 20)])
        a, b = (m.posterior(words) for m in maps)
        max_diff = max(max_diff, float(np.abs(a.places - b.places).max(initial=0.0)),
                       abs(a.new - b.new))
        ma, mb = (m.observe(words) for m in maps)
        same &= (ma.match, ma.place) == (mb.match, mb.place)
    return {"observations": 60, "max_abs_posterior_difference": max_diff,
            "same_decisions": bool(same), "places": maps[0].n_places}


def _town_frames(town: Path) -> tuple[list[Path], np.ndarray]:
    """cam0 images of every session of a town in global (session-major) order, and the
    session of each."""
    sessions = sorted(p for p in (town / "sequences").glob("*/image_0") if p.is_dir())
    paths: list[Path] = []
    session: list[int] = []
    for s, folder in enumerate(sessions):
        imgs = list(list_images(folder))
        paths += imgs
        session += [s] * len(imgs)
    return paths, np.array(session, dtype=np.int64)


def _town_pr(preds: np.ndarray, revisit: np.ndarray, queries: np.ndarray) -> dict:
    """Precision-recall of the predictions of some queries (truth restricted to them)."""
    truth = revisit.copy()
    truth[~queries] = False
    keep = queries[preds[:, 0].astype(np.int64)]
    return precision_recall(preds[keep], truth).summary()


def _town_eval(vocab, words: list[np.ndarray], cfg: FabMapConfig, revisit: np.ndarray,
               sess: np.ndarray) -> dict:
    """FAB-MAP over the observed town frames in order; precision-recall of its best places."""
    fm = fabmap_from_vocabulary(vocab, cfg, np.random.default_rng(0))
    t1 = time.perf_counter()
    matches = run_places(fm, words)
    run_s = time.perf_counter() - t1
    p = np.column_stack([np.arange(len(matches)), founding_observations(matches)[1],
                         [m.candidate_probability for m in matches]])
    qi, qj = p[:, 0].astype(np.int64), p[:, 1].astype(np.int64)
    has = qj >= 0
    correct = np.zeros(len(p), dtype=bool)
    correct[has] = revisit[qi[has], qj[has]]
    above = has & (p[:, 2] >= cfg.match_threshold)
    within = _town_pr(p, revisit, sess == 0)
    across = _town_pr(p, revisit, sess > 0)
    overall = _town_pr(p, revisit, np.ones(len(words), dtype=bool))
    return {
        "overall": overall, "within_session": within, "across_sessions": across,
        f"matches_p>={cfg.match_threshold}": {"correct": int((above & correct).sum()),
                                              "wrong": int((above & ~correct).sum())},
        "places": fm.n_places, "fabmap_ms_per_image": round(run_s / len(words) * 1e3, 2),
        "met": bool(min(r["recall_at_100_precision"] for r in (within, across, overall)
                        if r["positives"]) >= 0.8),
    }


def bench_town(town: Path | None, train_town: Path | None, step: int, quick: bool) -> dict:
    if town is None or train_town is None:
        return {"measured": False, "reason": "needs --town and --train-town (another seed)"}
    paths, session = _town_frames(town)
    train_paths, _ = _town_frames(train_town)
    truth_npy = town / "places" / "truth.npy"
    if not paths or not train_paths or not truth_npy.is_file():
        return {"measured": False,
                "reason": f"{town} or {train_town}: sequences/NN/image_0 or places/truth.npy "
                          "missing"}
    truth = np.load(truth_npy)
    if truth.shape != (len(paths), len(paths)):
        return {"measured": False,
                "reason": f"{truth_npy}: shape {truth.shape}, {len(paths)} images"}
    fcfg = FeatureConfig(max_side=640)  # as LoopConfig.features in `fabslam run`
    t0 = time.perf_counter()
    train = [extract_descriptors(load_gray(p), fcfg) for p in train_paths[::3]]
    idx = np.arange(0, len(paths), step)
    descs = [extract_descriptors(load_gray(paths[i]), fcfg) for i in idx]
    feature_s = time.perf_counter() - t0
    revisit = truth[np.ix_(idx, idx)] == 2
    sess = session[idx]
    # `fabslam run`: ignore_recent = 20 keyframes of ~2.5 frames each.
    cfg = FabMapConfig(ignore_recent=round(50 / step))
    out: dict[str, object] = {
        "measured": True, "test_town": str(town), "train_town": str(train_town),
        "frames": len(paths), "sessions": int(session.max()) + 1, "frame_step": step,
        "observed": len(idx), "training_images": len(train),
        "fabmap": {"likelihood_exponent": cfg.likelihood_exponent,
                   "ignore_recent": cfg.ignore_recent, "update_on_match": cfg.update_on_match,
                   "p_new_place": cfg.p_new_place, "match_threshold": cfg.match_threshold,
                   "filter_length": FILTER_LENGTH},
        "provenance": FILTER_PROVENANCE,
        "feature_seconds": round(feature_s, 1),
    }
    sizes = (10000,) if quick else (2000, 5000, 10000)
    for n_words in sizes:
        # The training town is one drive observed every 3rd frame: one calibration sequence.
        vocab = train_vocabulary(train, VocabularyConfig(n_words=n_words), fcfg.kind,
                                 np.random.default_rng(0), sequence_lengths=[len(train)])
        words = [vocab.observed_words(d) for d in descs]
        s = bow_scores([vocab.quantise(d) for d in descs],
                       idf_weights(vocab.training_occurrence()))
        bj, bs = best_earlier(s, cfg.ignore_recent)
        bow = np.column_stack([np.arange(len(descs)), bj, bs])
        out[f"words_{n_words}"] = {
            "mean_words_per_image": round(float(np.mean([len(w) for w in words])), 1),
            "calibration": vocab.stats["calibration"],
            **_town_eval(vocab, words, cfg, revisit, sess),
            f"filter_{FILTER_LENGTH}": _town_eval(
                vocab, words, replace(cfg, sequence_length=FILTER_LENGTH), revisit, sess),
            "baseline_bow": {
                "overall": _town_pr(bow, revisit, np.ones(len(descs), dtype=bool)),
                "within_session": _town_pr(bow, revisit, sess == 0),
                "across_sessions": _town_pr(bow, revisit, sess > 0),
            },
            # The published rules (fixed detector model and exponent, clipped motion prior,
            # single-place decision), for comparison.
            "published_rules": _town_eval(
                vocab, words, replace(cfg, calibration="fixed", motion_model="clipped",
                                      decision="place"), revisit, sess),
        }
    out["target_recall_at_100_precision"] = 0.8
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path,
                    default=data_dir())
    ap.add_argument("--town", type=Path, default=None, help="synthetic test town")
    ap.add_argument("--train-town", type=Path, default=None,
                    help="synthetic town of another seed, for the vocabulary")
    ap.add_argument("--town-step", type=int, default=2, help="observe every k-th frame")
    ap.add_argument("--tum-train", type=Path, nargs="+", default=[],
                    help="image folders to train the TUM vocabulary and new-place samples on "
                         "(default: KITTI 06)")
    ap.add_argument("--quick", action="store_true", help="fewer images and sizes")
    ap.add_argument("--places-only", action="store_true",
                    help="only the real-image place-recognition protocol (and the town if given)")
    ap.add_argument("--places-words", type=int, nargs="+", default=[5000],
                    help="vocabulary sizes for the real-image protocol (default: 5000, the "
                         "issue's baseline setting)")
    args = ap.parse_args()
    if args.places_only:
        result = {"load_average_1min": load_1min(),
                  "real_places": bench_real_places(args.data, tuple(args.places_words)),
                  "synthetic_town": bench_town(args.town, args.train_town, args.town_step,
                                               args.quick)}
        print(json.dumps(result, indent=2))
        return
    rng = np.random.default_rng(0)
    fcfg = FeatureConfig(max_features=1000)
    t0 = time.perf_counter()
    kitti = _kitti_images(args.data, args.quick)
    descs = [extract_descriptors(load_gray(p), fcfg) for p in kitti]
    result: dict[str, object] = {
        "blas_threads_env": os.environ.get("OPENBLAS_NUM_THREADS", "unset"),
        "load_average_1min": load_1min(),
        "feature_extraction_s_per_image": round((time.perf_counter() - t0) / max(1, len(kitti)),
                                                3),
    }
    vocab, result["quantisation"] = bench_quantise(descs, rng, args.quick)
    result["inverted_vs_dense"] = bench_agreement(vocab, rng)
    result["inference"] = bench_inference(vocab, rng, args.quick)
    result["tum_fr2_desk"] = bench_tum(args.data, vocab, fcfg, args.tum_train)
    result["real_places"] = bench_real_places(args.data, tuple(args.places_words))
    result["synthetic_town"] = bench_town(args.town, args.train_town, args.town_step,
                                          args.quick)
    result["exactness"] = ("FAB-MAP 1.0 and 2.0 posteriors (tempered or not) equal a "
                           "brute-force enumeration of the hidden e-vectors to 1e-9: "
                           "tests/test_appearance_fabmap.py")
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
