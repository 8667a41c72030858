"""One exception root for the whole project, with a subclass per area.

A message says what was expected and what was found, and names the file (and line) when the
problem came from a file. The CLI maps every `FabslamError` to a one-line message and exit 1.
"""

from __future__ import annotations

from os import PathLike


class FabslamError(Exception):
    """Root of every error fabslam raises on purpose."""


class DatasetError(FabslamError):
    """A sequence on disk is missing, malformed or inconsistent."""


class CalibrationError(DatasetError):
    """A calibration file or camera model is missing or invalid."""


class TrajectoryError(FabslamError):
    """A pose or trajectory file, or a trajectory array, is malformed."""


class EvaluationError(FabslamError):
    """Two trajectories cannot be compared (no overlap, too few poses, ...)."""


class VocabularyError(FabslamError):
    """A visual vocabulary cannot be trained, loaded or used."""


class GraphError(FabslamError):
    """A pose graph (or a g2o file) is malformed, or optimisation failed."""


class GpsError(FabslamError):
    """A GPS log is malformed or cannot be aligned."""


class MapError(FabslamError):
    """A multi-session map directory is missing, corrupt or of another version."""


class RefineError(FabslamError):
    """An offline refinement (pycolmap) cannot be done: too few points or keyframes."""


class ConfigError(FabslamError):
    """A configuration value or file is invalid."""


def at(path: str | PathLike[str], line: int | None = None) -> str:
    """Format a location prefix for error messages: ``"path:line: "`` or ``"path: "``."""
    return f"{path}:{line}: " if line is not None else f"{path}: "


class OutputError(FabslamError):
    """An output path cannot be written: it holds data fabslam did not write, the folder is
    read-only, the disk is full, or another process holds the path's lock."""


class ClusterError(FabslamError):
    """A compute cluster (a Dask scheduler for `fabslam batch`) cannot be reached or has no
    workers to run on."""
