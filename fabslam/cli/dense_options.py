"""The dense-map options shared by `run` and `export` (--cloud, --mesh, --voxel, --depth,
--scores), and the DenseConfig they mean."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

from fabslam.cli.common import positive_float

if TYPE_CHECKING:  # the app layer (and open3d behind it) is imported only when asked for
    from fabslam.app.dense import DenseConfig


def add_dense_arguments(p: argparse.ArgumentParser) -> None:
    """Add the dense-map options to a command's parser."""
    g = p.add_argument_group("dense map")
    g.add_argument("--cloud", action="store_true",
                   help="fuse stereo depth of the keyframes along the optimised poses (TSDF): "
                   "cloud.ply and plots/cloud.png")
    g.add_argument("--mesh", action="store_true", help="with --cloud: also mesh.ply")
    g.add_argument("--voxel", type=positive_float, default=0.1,
                   help="TSDF voxel size in m")
    g.add_argument("--depth", choices=("sgbm", "exact"), default="sgbm",
                   help="depth per keyframe: stereo matching (sgbm), or the depth images "
                   "shipped beside the sequence (the synthetic town's depth/NN/)")
    g.add_argument("--scores", type=Path, default=None, metavar="DIR",
                   help="per-frame detector score images (%%06d.npy|png, classes.txt; "
                   "for export one subfolder per session, 00, 01, ...): 3-D objects in "
                   "objects.json")


def dense_config(args: argparse.Namespace) -> DenseConfig | None:
    """The DenseConfig of the parsed options, or None when no dense output was asked."""
    if not (args.cloud or args.scores is not None):
        return None
    from backend.dense.fusion import FusionConfig
    from fabslam.app.dense import DenseConfig

    return DenseConfig(cloud=args.cloud, mesh=args.mesh, depth=args.depth,
                       fusion=FusionConfig(voxel_m=args.voxel))
