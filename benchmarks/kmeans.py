"""k-means benchmark: the vocabulary's own k-means against cv2.kmeans and scipy's kmeans2.

Prints ONE JSON object. The data are real RootSIFT descriptors (FeatureConfig defaults, up to
--features per image) of the indoor training images (DIR/places/indoor_train/office_d435,
never a test set), the first --n of them in a fixed shuffle. All three methods get the same
points, the same number of clusters and the same number of Lloyd iterations (k-means++
seeding for ours and cv2, random points for scipy unless --scipy-init ++; ours with tol=0 so it
does not stop early), and are scored by one function:
the final inertia (mean squared distance of a point to its nearest final centre, computed by
`appearance.kmeans.assign_nearest`). Times are wall-clock seconds measured in the same run, on
the same (shared) machine: compare them as ratios.

    .venv/bin/python benchmarks/kmeans.py [--data DIR] [--n 50000] [--k 2000] [--iters 20]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np
from _common import data_dir
from scipy.cluster.vq import kmeans2

from appearance.features import FeatureConfig, extract_descriptors
from appearance.kmeans import assign_nearest, kmeans, kmeans_pp
from sequences.base import list_images, load_gray


def descriptors(folder: Path, n: int, per_image: int, seed: int) -> np.ndarray:
    cfg = FeatureConfig(max_features=per_image)
    d = np.concatenate([extract_descriptors(load_gray(p), cfg) for p in list_images(folder)])
    rng = np.random.default_rng(seed)
    return np.ascontiguousarray(d[rng.permutation(len(d))[:n]], dtype=np.float32)


def inertia(x: np.ndarray, centres: np.ndarray) -> float:
    return float(assign_nearest(x, np.ascontiguousarray(centres, dtype=np.float32))[1].mean())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=data_dir())
    ap.add_argument("--n", type=int, default=50_000)
    ap.add_argument("--k", type=int, default=2000)
    ap.add_argument("--iters", type=int, default=20)
    ap.add_argument("--features", type=int, default=400, help="RootSIFT per image")
    ap.add_argument("--seed", type=int, default=0)
    # scipy's k-means++ seeding recomputes distances to every chosen centre at each step
    # (26 s for 5000 x 200 here, where cv2 needed 0.6 s for seeding and 5 iterations), so at
    # full size it would run for hours: random points seed it unless asked otherwise.
    ap.add_argument("--scipy-init", choices=("points", "++"), default="points")
    args = ap.parse_args()

    x = descriptors(args.data / "places" / "indoor_train" / "office_d435", args.n,
                    args.features, args.seed)
    out: dict[str, object] = {
        "points": int(len(x)), "dim": int(x.shape[1]), "clusters": args.k,
        "iterations": args.iters, "descriptor": "rootsift (indoor_train/office_d435)",
    }

    t0 = time.perf_counter()
    c_ours, _, _ = kmeans(x, args.k, np.random.default_rng(args.seed), args.iters, tol=0.0)
    t_ours = time.perf_counter() - t0
    out["fabslam_kmeans"] = {"seconds": round(t_ours, 2), "inertia": inertia(x, c_ours)}

    cv2.setRNGSeed(args.seed)
    criteria = (cv2.TERM_CRITERIA_MAX_ITER, args.iters, 0.0)
    t0 = time.perf_counter()
    _, _, c_cv = cv2.kmeans(x, args.k, None, criteria, 1, cv2.KMEANS_PP_CENTERS)
    t_cv = time.perf_counter() - t0
    out["cv2_kmeans"] = {"seconds": round(t_cv, 2), "inertia": inertia(x, c_cv),
                         "threads": cv2.getNumThreads()}

    t0 = time.perf_counter()
    c_sp, _ = kmeans2(x, args.k, iter=args.iters, minit=args.scipy_init, seed=args.seed)
    t_sp = time.perf_counter() - t0
    out["scipy_kmeans2"] = {"seconds": round(t_sp, 2), "inertia": inertia(x, c_sp),
                            "init": args.scipy_init}

    # Lloyd alone, apples to apples: our k-means++ seeds (same seeding as inside `kmeans`, on
    # all points when n <= 64 k) handed to scipy's Lloyd iterations.
    t0 = time.perf_counter()
    seeds = kmeans_pp(x, args.k, np.random.default_rng(args.seed + 1))
    t_seed = time.perf_counter() - t0
    t0 = time.perf_counter()
    c_sm, _ = kmeans2(x, seeds.copy(), iter=args.iters, minit="matrix")
    t_sm = time.perf_counter() - t0
    out["fabslam_seeding_seconds"] = round(t_seed, 2)
    out["scipy_kmeans2_lloyd_from_our_seeds"] = {"seconds": round(t_sm, 2),
                                                 "inertia": inertia(x, c_sm)}
    out["time_ratio_cv2_over_ours"] = round(t_cv / t_ours, 2)
    out["time_ratio_scipy_over_ours"] = round(t_sp / t_ours, 2)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
