"""Incremental pose-graph optimisation: iSAM2 fed keyframe by keyframe, for online use.

`fabslam run` optimises in batch after the pass (`backend.graph.optimize`); this is the
online alternative, tested against the batch optimum.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gtsam
import numpy as np

from backend.graph.gtsam_convert import (
    GAUGE_SIGMA,
    edge_factor,
    kernel,
    pose2,
    pose3,
    vertex_keys,
)
from backend.graph.posegraph import (
    Edge,
    Key,
    planar_poses,
    tangent_dim,
)
from fabslam.core.errors import ConfigError, GraphError


class IncrementalOptimizer:
    """iSAM2 over a growing pose graph: add keyframes with their factors, read the estimate.

    The first vertex ever added gets the gauge prior. Not a value object: it wraps the stateful
    gtsam.ISAM2 solver.

    Args:
        dim: 2 or 3.
        relinearize_threshold: iSAM2 relinearisation threshold (gtsam default 0.1).
        robust_loops: kernel name for loop factors ("none", "huber", "cauchy").
    """

    def __init__(
        self, dim: int = 3, relinearize_threshold: float = 0.1, robust_loops: str = "none"
    ) -> None:
        if dim not in (2, 3):
            raise ConfigError(f"dim must be 2 or 3, found {dim}")
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(relinearize_threshold)
        self._isam = gtsam.ISAM2(params)
        self._dim = dim
        self._kernel = kernel(robust_loops)
        self._keys: list[Key] = []
        self._known: set[Key] = set()

    @property
    def keys(self) -> tuple[Key, ...]:
        """Vertex keys added so far, in order."""
        return tuple(self._keys)

    def update(
        self,
        new_keys: Sequence[Key],
        T_w_x_guess: np.ndarray,
        edges: Sequence[Edge] = (),
        extra_iterations: int = 0,
    ) -> None:
        """Add vertices (with initial guesses) and edges, and update the estimate.

        Args:
            new_keys: K keys not added before.
            T_w_x_guess: (K, 4, 4) initial poses of the new vertices.
            edges: edges between added or new vertices.
            extra_iterations: further iSAM2 updates without new factors (more relinearisation).
        """
        T = np.asarray(T_w_x_guess, dtype=np.float64).reshape(-1, 4, 4)
        if len(T) != len(new_keys):
            raise GraphError(f"update: {len(new_keys)} keys but {len(T)} poses")
        fg = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        for key, Tk in zip(new_keys, T, strict=True):
            key = (int(key[0]), int(key[1]))
            if key in self._known:
                raise GraphError(f"update: vertex {key} was already added")
            gk = int(vertex_keys(np.array([key[0]]), np.array([key[1]]))[0])
            pose: Any = pose2(Tk) if self._dim == 2 else pose3(Tk)  # Pose2 or Pose3, by dim
            values.insert(gk, pose)
            if not self._keys:
                noise = gtsam.noiseModel.Isotropic.Sigma(tangent_dim(self._dim), GAUGE_SIGMA)
                prior = gtsam.PriorFactorPose2 if self._dim == 2 else gtsam.PriorFactorPose3
                fg.add(prior(gk, pose, noise))
            self._keys.append(key)
            self._known.add(key)
        for e in edges:
            for k in (e.a, e.b):
                if k not in self._known:
                    raise GraphError(f"update: edge {e.id} refers to unknown vertex {k}")
            fg.add(edge_factor(self._dim, e, self._kernel if e.kind == "loop" else None))
        try:
            self._isam.update(fg, values)
            for _ in range(extra_iterations):
                self._isam.update()
        except RuntimeError as exc:
            raise GraphError(f"iSAM2 update failed: {exc}") from exc

    def estimate(self) -> np.ndarray:
        """(K, 4, 4) current poses of all vertices, in the order they were added."""
        est = self._isam.calculateEstimate()
        k = np.asarray(self._keys, dtype=np.int64).reshape(-1, 2)
        gkeys = vertex_keys(k[:, 0], k[:, 1]).tolist()
        if self._dim == 2:
            xyt = np.array([[p.x(), p.y(), p.theta()] for p in (est.atPose2(g) for g in gkeys)])
            return planar_poses(xyt.reshape(-1, 3))
        return np.stack([est.atPose3(g).matrix() for g in gkeys]) if gkeys else np.zeros((0, 4, 4))
