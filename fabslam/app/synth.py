"""`fabslam synth` as a library call: the synthetic town written into a folder, summarised."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from fabslam.core.progress import Progress, no_progress
from sequences.synthetic.generate import TownConfig, ensure_town, generate_town


def write_town(
    out: str | Path,
    config: TownConfig | None = None,
    *,
    reuse: bool = False,
    workers: int = 2,
    progress: Progress = no_progress,
    force: bool = False,
) -> dict[str, Any]:
    """Render the town of `config` into `out` (KITTI layout, world_poses/, depth/, gps/,
    places/, synth.json), atomically; the same config gives byte-identical files.

    Args:
        out: the town folder.
        config: the town (default `TownConfig()`); `TownConfig(drive="fast", n_sessions=1,
            n_frames=300)` is the fast drive of issue 11 (a straight highway at 25 m/s
            between guard rails, `sequences.synthetic.highway`).
        reuse: keep `out` as it is if its synth.json holds the same settings.
        workers: render threads.
        progress: callback over rendered frames.
        force: replace `out` even if it holds files fabslam did not write.

    Returns:
        out, session names, frames per session, image size (px), wall time (s), path lengths
        (m), place-truth pairs and cross-session revisit pairs.

    Raises:
        OutputError: `out` is a file, or a non-empty folder that is not a town fabslam
            wrote (and not `force`).
    """
    config = config or TownConfig()
    start = time.perf_counter()
    make = ensure_town if reuse else generate_town
    folder = make(Path(out), config, progress=progress, workers=workers, force=force)
    seconds = time.perf_counter() - start
    meta = json.loads((folder / "synth.json").read_text())
    return {
        "out": str(folder),
        "sessions": [s["name"] for s in meta["sessions"]],
        "frames_per_session": config.n_frames,
        "size": [config.width, config.height],
        "seconds": round(seconds, 2),
        "path_length_m": [round(s["path_length_m"], 1) for s in meta["sessions"]],
        "place_pairs": meta["places"]["pairs"],
        "cross_session_revisit_pairs": meta["places"]["cross_session_pairs"],
    }
