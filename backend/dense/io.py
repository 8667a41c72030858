"""Dense maps as files: binary PLY point clouds and meshes (readable by open3d, MeshLab,
CloudCompare, Blender), and a top-view figure of a cloud. Written atomically."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from backend.dense.fusion import DenseCloud, DenseMesh
from fabslam.core.atomic import atomic_file


def _vertex_block(points: np.ndarray, colors: np.ndarray) -> np.ndarray:
    v = np.empty(len(points), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                     ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    for k, name in enumerate("xyz"):
        v[name] = points[:, k]
    for k, name in enumerate(("red", "green", "blue")):
        v[name] = colors[:, k]
    return v


_VERTEX_HEADER = ("property float x\nproperty float y\nproperty float z\n"
                  "property uchar red\nproperty uchar green\nproperty uchar blue\n")


def write_ply_cloud(path: str | os.PathLike[str], cloud: DenseCloud) -> None:
    """Write a coloured point cloud as binary little-endian PLY."""
    header = (f"ply\nformat binary_little_endian 1.0\ncomment fabslam dense cloud\n"
              f"element vertex {len(cloud)}\n{_VERTEX_HEADER}end_header\n")
    with atomic_file(path, "wb") as fh:
        fh.write(header.encode("ascii"))
        fh.write(_vertex_block(cloud.points, cloud.colors).tobytes())


def write_ply_mesh(path: str | os.PathLike[str], mesh: DenseMesh) -> None:
    """Write a triangle mesh with vertex colours as binary little-endian PLY."""
    header = (f"ply\nformat binary_little_endian 1.0\ncomment fabslam dense mesh\n"
              f"element vertex {len(mesh.vertices)}\n{_VERTEX_HEADER}"
              f"element face {len(mesh.triangles)}\nproperty list uchar int vertex_indices\n"
              "end_header\n")
    faces = np.empty(len(mesh.triangles), dtype=[("n", "u1"), ("v", "<i4", (3,))])
    faces["n"] = 3
    faces["v"] = mesh.triangles
    with atomic_file(path, "wb") as fh:
        fh.write(header.encode("ascii"))
        fh.write(_vertex_block(mesh.vertices, mesh.colors).tobytes())
        fh.write(faces.tobytes())


def plot_cloud_top(
    path: str | os.PathLike[str], points: np.ndarray, up: np.ndarray, title: str = "",
    trajectories: Sequence[tuple[str, np.ndarray]] = (), objects: np.ndarray | None = None,
    max_points: int = 200_000,
) -> None:
    """Top view of a point cloud, coloured by height, with trajectories and objects on top.

    Args:
        path: the .png to write.
        points: (N, 3) map-frame points (m).
        up: (3,) unit vector of the map frame's up direction (for a KITTI-style camera frame,
            -y); the view looks down it, and height is the coordinate along it.
        trajectories: (label, (K, 3) positions) drawn as lines.
        objects: optional (D, 3) detections drawn as crosses.
        max_points: a random (seeded) subset of this many points is drawn.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    up = np.asarray(up, np.float64) / np.linalg.norm(up)
    # a right-handed horizontal basis (e1, e2) with e1 x e2 = up
    helper = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
    e1 = helper - up * (helper @ up)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    rng = np.random.default_rng(0)
    pts = np.asarray(points, np.float64)
    if len(pts) > max_points:
        pts = pts[rng.choice(len(pts), max_points, replace=False)]
    h = pts @ up
    lo, hi = np.percentile(h, [2, 98]) if len(h) else (0.0, 1.0)
    order = np.argsort(h)
    fig, ax = plt.subplots(figsize=(8, 8))
    sc = ax.scatter(pts[order] @ e1, pts[order] @ e2, c=h[order], s=0.3, cmap="viridis",
                    vmin=lo, vmax=hi, linewidths=0)
    fig.colorbar(sc, ax=ax, shrink=0.7, label="height (m)")
    for label, xyz in trajectories:
        xyz = np.asarray(xyz)
        ax.plot(xyz @ e1, xyz @ e2, lw=1.0, label=label)
    if objects is not None and len(objects):
        ob = np.asarray(objects)
        ax.scatter(ob @ e1, ob @ e2, marker="x", c="red", s=30, label="objects")
    if trajectories or (objects is not None and len(objects)):
        ax.legend(loc="best", fontsize=8)
    ax.set_aspect("equal")
    ax.set_xlabel("m")
    ax.set_ylabel("m")
    ax.set_title(title or f"{len(points)} points, top view")
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with atomic_file(path, "wb") as fh:
        fig.savefig(fh, format="png", dpi=110)
    plt.close(fig)
