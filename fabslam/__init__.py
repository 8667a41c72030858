"""fabslam: visual SLAM from camera sequences to trajectories and maps.

Layers, bottom up: `fabslam.core` (errors, SE(3), cameras, pose files), `sequences`,
`vo_frontend` and `appearance`, `backend` (graph, gps, maps, evaluation), `fabslam.app`
(what the commands do, callable from Python) and `fabslam.cli` (the commands).

This module only names the exception classes and the version; it imports nothing heavy.
"""

from fabslam.core import __version__
from fabslam.core.errors import (
    CalibrationError,
    ConfigError,
    DatasetError,
    EvaluationError,
    FabslamError,
    GpsError,
    GraphError,
    MapError,
    TrajectoryError,
    VocabularyError,
)

__all__ = [
    "CalibrationError",
    "ConfigError",
    "DatasetError",
    "EvaluationError",
    "FabslamError",
    "GpsError",
    "GraphError",
    "MapError",
    "TrajectoryError",
    "VocabularyError",
    "__version__",
]
