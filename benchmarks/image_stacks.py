"""Image loading of a town session: PNG decoding (what `fabslam run` does) against its image
stack (`sequences.stacks`, what the demo's sessions read), the same frames in one run.

    python benchmarks/image_stacks.py TOWN [--session 00] [--frames 300]

TOWN: a town written with `TownConfig(frame_stacks=True)`, e.g. the demo's cached one
(`fabslam demo` prints its folder). Prints one JSON object: CPU ms per stereo frame each way,
their ratio, and whether every frame was identical.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np
from _common import cpu_timed, load_1min

from sequences import open_sequence
from sequences.stacks import with_stacks


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("town", type=Path)
    ap.add_argument("--session", default="00")
    ap.add_argument("--frames", type=int, default=300)
    args = ap.parse_args()
    cv2.setNumThreads(1)  # as in a demo session
    plain = open_sequence(args.town / "sequences" / args.session)
    stacked = with_stacks(plain)
    if stacked.left_stack is None:
        raise SystemExit(f"{args.town}: no image stacks (TownConfig.frame_stacks)")
    n = min(args.frames, len(plain))
    png, png_cpu, _ = cpu_timed(lambda: [plain[i] for i in range(n)])
    raw, raw_cpu, _ = cpu_timed(lambda: [stacked[i] for i in range(n)])
    same = all(np.array_equal(a.left, b.left) and np.array_equal(a.right, b.right)
               for a, b in zip(png, raw, strict=True))
    print(json.dumps({
        "frames": n, "png_decode_ms_per_frame": round(1000 * png_cpu / n, 3),
        "stack_ms_per_frame": round(1000 * raw_cpu / n, 3),
        "stack_over_png": round(raw_cpu / png_cpu, 3), "identical": same,
        "load_1min": load_1min(),
    }))


if __name__ == "__main__":
    main()
