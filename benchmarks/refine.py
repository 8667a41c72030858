"""Offline refinement (`fabslam run --refine`) beside the VO and pycolmap from scratch;
prints one JSON object.

    .venv/bin/python benchmarks/refine.py [SEQUENCE ...] [--no-pycolmap] [--town SEEDS]
        [--shift PX] [--roll MRAD] [--bow PX]
        (default: $FABSLAM_DATA/kitti/sequences/06)

For each sequence, in the same run and on the same frames:

- `fabslam run` (stereo VO + pose graph), evaluated with SE(3);
- `fabslam run --refine` (the same VO pass, then pycolmap's rig bundle adjustment of the
  keyframes with the fixed stereo baseline), SE(3);
- pycolmap's own incremental mapping from scratch on the left images (SIFT extraction,
  exhaustive matching, incremental mapping with known intrinsics; default options find "no
  good initial image pair" on forward driving, so `init_min_tri_angle=4`), Sim(3): the
  anchor a user would otherwise pick.

Each with ATE RMSE, end drift and CPU seconds per frame (this process's CPU time, all
threads: independent of how loaded the shared machine is). `refine_cpu_ratio_to_pycolmap`
is the whole `--refine` run's CPU time over pycolmap's (target <= 1/3).

A refine row measures the refined trajectory also where the stereo check fails (the default
`refine.on_disagreement: warn` outputs it there too; with `keep_vo` the run would output the
VO pass: `keep_vo_output_ate_rmse_m`; `default_output_ate_rmse_m` is the default's).

`--town 0,1,2` runs the same rows (without pycolmap) on synthetic-town sessions of those
seeds (150 frames, exact truth): where the refinement's parameters were chosen. `--shift PX`
moves the towns' right images by PX px (content at u goes to u + PX, bicubic): a right
camera whose true principal point is PX px off its calibration, which the refinement's
principal-point test (`right_principal_point: test`) should find. `--roll MRAD` moves their
rows in u by MRAD / 1000 * (v - cy) (the u part of a right-camera roll) and `--bow PX` by
PX * ((v - cy) / (H / 2))^2 (top and bottom rows most, the shape of KITTI 06's leftover
stereo error; `shift_right_image_rows`): errors that vary with the row, which no principal point
absorbs and the stereo check after the adjustment is there to detect; where
`on_disagreement`'s default was chosen.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
from dataclasses import replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from _common import add_sequences_argument, cpu_timed
from vo_mono import _metrics, pycolmap_incremental

from backend.refine import RefineConfig
from fabslam.app.pipeline import RunConfig
from fabslam.app.run import run_sequence
from fabslam.app.synth import write_town
from fabslam.core.poses_io import read_kitti_poses
from sequences import open_sequence
from sequences.synthetic.config import TownConfig


def _run_row(path: Path, out: Path, refine: bool, source: str = "sift",
             setting: tuple[str, float | str] | None = None) -> dict:
    # The refined trajectory is what a row measures, also where the stereo check fails and
    # on_disagreement: keep_vo would output the VO pass instead: that output is
    # `keep_vo_output_ate_rmse_m`, the default's `default_output_ate_rmse_m`.
    rc = RefineConfig(enabled=refine, track_source=source,  # type: ignore[arg-type]
                      on_disagreement="warn")
    if setting is not None:
        value = setting[1]
        change: dict[str, Any] = {setting[0]: value if isinstance(value, str)
                                  else type(getattr(rc, setting[0]))(value)}
        rc = replace(rc, **change)
    config = RunConfig(refine=rc)
    summary, cpu, _ = cpu_timed(lambda: run_sequence(path, out, config, force=True))
    report = json.loads((out / "report.json").read_text())
    m = report["metrics"] or {}
    n = summary.frames
    row = {"ate_rmse_m": m.get("ate_rmse_m"), "end_drift_pct": m.get("end_drift_pct"),
           "scale_sim3": None, "keyframes": summary.keyframes, "cpu_s": cpu,
           "cpu_s_per_frame": cpu / n}
    if refine:
        r = report["refine"]
        row["refine"] = {k: r.get(k) for k in (
            "status", "reason", "keyframes_registered", "points", "observations_after",
            "mean_reprojection_px_before", "mean_reprojection_px_after", "cpu_s",
            "disparity_residual_px", "scale_vs_vo", "warning", "right_principal_point_test")}
        row["stereo_check_failed"] = "warning" in r
        row["keep_vo_output_ate_rmse_m"] = (report["vo_pass"]["metrics"] or {}).get(
            "ate_rmse_m") if "warning" in r else row["ate_rmse_m"]
        row["default_output_ate_rmse_m"] = row[
            "keep_vo_output_ate_rmse_m" if RefineConfig().on_disagreement == "keep_vo"
            else "ate_rmse_m"]
    seq = open_sequence(path)
    T = read_kitti_poses(out / "trajectory.kitti.txt")
    sim3 = _metrics(seq, T, "sim3", np.ones(n, bool))
    row["scale_sim3"] = sim3.get("scale")
    row["ate_sim3_m"] = sim3.get("ate_rmse_m")
    return row


def bench(path: Path, with_pycolmap: bool, work: Path, sources: list[str],
          settings: list[tuple[str, float | str] | None]) -> dict:
    seq = open_sequence(path)
    n = len(seq)
    out: dict = {"sequence": str(path), "frames": n,
                 "load_average": os.getloadavg()}
    out["vo"] = _run_row(path, work / "vo", refine=False)
    for source in sources:
        for setting in settings:
            key = "refine" if (source, setting) == (sources[0], settings[0]) else (
                f"refine_{source}" + ("" if setting is None else f"_{setting[0]}={setting[1]}"))
            out[key] = _run_row(path, work / key, True, source, setting)
            out[key]["track_source"] = source
    if with_pycolmap:
        with tempfile.TemporaryDirectory() as tmp:
            (T_c, valid, note), cpu, _ = cpu_timed(lambda: pycolmap_incremental(seq, Path(tmp)))
        entry = {"note": note, "frames_reconstructed": int(valid.sum()), "cpu_s": cpu,
                 "cpu_s_per_frame": cpu / n}
        if valid.sum() >= 3:
            entry.update(_metrics(seq, T_c, "sim3", valid))
        out["pycolmap_incremental"] = entry
        out["refine_cpu_ratio_to_pycolmap"] = out["refine"]["cpu_s"] / cpu
    out["load_average_after"] = os.getloadavg()
    return out


def shift_right_images(sequence: Path, shift_px: float) -> None:
    """Move every right image of a KITTI-layout sequence by `shift_px` in u, in place
    (bicubic; the border repeated): the right camera's true principal point becomes
    cx + shift_px while calib.txt keeps cx."""
    M = np.array([[1.0, 0.0, shift_px], [0.0, 1.0, 0.0]])
    for path in sorted((sequence / "image_1").glob("*.png")):
        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        moved = cv2.warpAffine(image, M, (image.shape[1], image.shape[0]),
                               flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
        cv2.imwrite(str(path), moved)


def shift_rows(image: np.ndarray, du_px: np.ndarray) -> np.ndarray:
    """Move each row of an image by its own amount in u: content at u goes to u + du_px[v].

    Keys' cubic convolution with a = -0.5 (exact on quadratics, so a ramp moves by exactly
    du; OpenCV's INTER_CUBIC uses a = -0.75, which moves a ramp asked for 0.2 px by 0.25 px,
    and quantises the position to 1/32 px), the border repeated, rounded back to the image's
    integer type.

    Args:
        image: (H, W) or (H, W, C) image.
        du_px: (H,) shift of each row (px, + moves content to larger u).

    Returns:
        The moved image, same shape and dtype.
    """
    h, w = image.shape[:2]
    if du_px.shape != (h,):
        raise ValueError(f"shift_rows: du_px must have shape ({h},), found {du_px.shape}")
    src = np.arange(w)[None, :] - du_px[:, None]          # (H, W) source u of each pixel
    base = np.floor(src).astype(np.int64)
    t = src - base                                         # (H, W) in [0, 1)
    img = image.astype(np.float64)
    rows = np.arange(h)[:, None]
    out = np.zeros(img.shape, np.float64)
    for k in (-1, 0, 1, 2):
        x = np.abs(t - k)
        wk = np.where(x <= 1, 1.5 * x**3 - 2.5 * x**2 + 1,
                      np.where(x < 2, -0.5 * x**3 + 2.5 * x**2 - 4 * x + 2, 0.0))
        cols = np.clip(base + k, 0, w - 1)
        taps = img[rows, cols]
        out += (wk[..., None] if img.ndim == 3 else wk) * taps
    if np.issubdtype(image.dtype, np.integer):
        info = np.iinfo(image.dtype)
        return np.clip(np.rint(out), info.min, info.max).astype(image.dtype)
    return out.astype(image.dtype)


def shift_right_image_rows(sequence: Path, roll_mrad: float = 0.0, bow_px: float = 0.0) -> None:
    """Move every right image of a KITTI-layout sequence in u by an amount that depends on
    the row, in place (`shift_rows`): content at (u, v) goes to u + du(v), with

        du(v) = roll_mrad / 1000 * (v - cy) + bow_px * ((v - cy) / (H / 2))^2

    (cy the calibration's principal row, H the image height; calib.txt keeps cy and cx; a
    positive du lowers the disparity u_left - u_right of that row, as `--shift` does).

    The roll term is the u part of a roll of the right camera about its optical axis (a
    true roll also moves v by -theta (u - cx), which the stereo VO's row gate would see).
    The bow term is bow_px larger at the top and bottom rows than at cy, the shape of the
    KITTI 06 clip's leftover stereo error (README, refine16: near matches +0.17 px above
    row 120, -0.28 px at rows 220-270, +0.14 px below 270). Neither is a constant offset,
    so no principal point absorbs them: the stereo check's errors.
    """
    cy = open_sequence(sequence).intrinsics.cy
    for path in sorted((sequence / "image_1").glob("*.png")):
        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        dv = np.arange(image.shape[0], dtype=np.float64) - cy
        du = roll_mrad * 1e-3 * dv + bow_px * (dv / (image.shape[0] / 2)) ** 2
        cv2.imwrite(str(path), shift_rows(image, du))


def _value(text: str) -> float | str:
    """A --sweep value: a number, or a word (e.g. right_principal_point=fixed,test)."""
    try:
        return float(text)
    except ValueError:
        return text


def main() -> dict:
    ap = argparse.ArgumentParser(description=__doc__)
    add_sequences_argument(ap)
    ap.add_argument("--no-pycolmap", action="store_true", help="skip the pycolmap anchor")
    ap.add_argument("--town", default=None,
                    help="comma-separated seeds: synthetic-town sessions instead (no pycolmap)")
    ap.add_argument("--shift", type=float, default=0.0,
                    help="with --town: move the right images by this many px (a true "
                         "right principal-point offset)")
    ap.add_argument("--roll", type=float, default=0.0,
                    help="with --town: shear the right images in u by this many mrad times "
                         "(v - cy) (the u part of a right-camera roll: a row-dependent "
                         "stereo error no principal point absorbs)")
    ap.add_argument("--bow", type=float, default=0.0,
                    help="with --town: move the right images' rows by this many px times "
                         "((v - cy) / (H / 2))^2 (top and bottom rows moved most, as KITTI "
                         "06's leftover stereo error)")
    ap.add_argument("--sources", default="sift",
                    help="comma-separated track sources to refine with (sift, both, landmarks, "
                         "guided, landmarks_sift); "
                         "the first is the 'refine' row")
    ap.add_argument("--sweep", default="",
                    help="FIELD=V1,V2,...: refine rows with each value of that RefineConfig "
                         "field (e.g. loss_scale_px=0.5,1,2 or right_principal_point=fixed,"
                         "test,free); default: the config's")
    args = ap.parse_args()
    sources = args.sources.split(",")
    settings: list[tuple[str, float | str] | None] = [None]
    if args.sweep:
        name, values = args.sweep.split("=", 1)
        settings = [(name, _value(v)) for v in values.split(",")]
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        paths = list(args.sequences)
        with_pycolmap = not args.no_pycolmap
        if args.town:
            paths, with_pycolmap = [], False
            for seed in (int(s) for s in args.town.split(",")):
                town = work / f"town{seed}"
                write_town(town, TownConfig(seed=seed, n_sessions=1, n_frames=150,
                                            write_depth=False), workers=1)
                paths.append(town / "sequences" / "00")
                if args.shift:
                    shift_right_images(paths[-1], args.shift)
                if args.roll or args.bow:
                    shift_right_image_rows(paths[-1], args.roll, args.bow)
        for k, p in enumerate(paths):
            (work / str(k)).mkdir()
            results.append(bench(p, with_pycolmap, work / str(k), sources, settings))
    return {
        "benchmark": "offline refinement (--refine)",
        "targets": {"kitti06_refine_ate_se3_m": 0.02, "refine_cpu_ratio_to_pycolmap": 1 / 3},
        "right_image_shift_px": args.shift if args.town else 0.0,
        "right_image_roll_mrad": args.roll if args.town else 0.0,
        "right_image_bow_px": args.bow if args.town else 0.0,
        "results": results,
    }


if __name__ == "__main__":
    print(json.dumps(main(), indent=1, default=float))
