"""Shared core of fabslam: errors, SE(3) algebra, pose-file formats and atomic output.

The three packages (`vo_frontend`, `appearance`, `backend`) all import from here and from
nothing else of each other except as ARCHITECTURE.md allows (backend may import the other two).
Keeping the exception root and the pose algebra in one small dependency-free package is what
lets `vo_frontend` and `appearance` stay independent of each other.
"""

from fabslam.errors import (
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

__version__ = "0.1.0"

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
