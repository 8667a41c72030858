"""`fabslam synth` as a library call: the synthetic town written into a folder, summarised."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fabslam.core.progress import Progress, no_progress
from sequences.synthetic.generate import TownConfig, ensure_town, generate_town


@dataclass(frozen=True)
class TownSummary:
    """What `write_town` wrote (the JSON `fabslam synth` prints, `as_dict`).

    Attributes:
        out: the town folder.
        sessions: session names ("00", "01", ...).
        frames_per_session: frames of every session.
        size: image (width, height) (px).
        seconds: wall time of the call (s).
        path_length_m: each session's path length (m, rounded to 0.1 m).
        place_pairs: place-truth pairs in places/ (revisits of one place).
        cross_session_revisit_pairs: those between different sessions.
    """

    out: Path
    sessions: tuple[str, ...]
    frames_per_session: int
    size: tuple[int, int]
    seconds: float
    path_length_m: tuple[float, ...]
    place_pairs: int
    cross_session_revisit_pairs: int

    def as_dict(self) -> dict[str, Any]:
        return {
            "out": str(self.out),
            "sessions": list(self.sessions),
            "frames_per_session": self.frames_per_session,
            "size": list(self.size),
            "seconds": self.seconds,
            "path_length_m": list(self.path_length_m),
            "place_pairs": self.place_pairs,
            "cross_session_revisit_pairs": self.cross_session_revisit_pairs,
        }


def write_town(
    out: str | Path,
    config: TownConfig | None = None,
    *,
    reuse: bool = False,
    workers: int = 2,
    progress: Progress = no_progress,
    force: bool = False,
) -> TownSummary:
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
        (m), place-truth pairs and cross-session revisit pairs (`TownSummary`).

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
    return TownSummary(
        out=folder,
        sessions=tuple(s["name"] for s in meta["sessions"]),
        frames_per_session=config.n_frames,
        size=(config.width, config.height),
        seconds=round(seconds, 2),
        path_length_m=tuple(round(s["path_length_m"], 1) for s in meta["sessions"]),
        place_pairs=meta["places"]["pairs"],
        cross_session_revisit_pairs=meta["places"]["cross_session_pairs"],
    )
