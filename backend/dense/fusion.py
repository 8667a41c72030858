"""TSDF fusion of depth images along camera poses (open3d's tensor `VoxelBlockGrid`), and the
naive baseline: every back-projected depth point, voxel-downsampled.

Frames: depth images are z along the camera's optical axis (m), in the camera frame c
(x right, y down, z forward); poses are T_w_c (4x4, camera to map frame w). Everything this
module returns is in the map frame w.

open3d notes for the build the project uses (0.20, CPU): `VoxelBlockGrid.extract_point_cloud`
returns no points, so the fused cloud is taken from the mesh's vertices, which are the same
zero crossings of the TSDF along voxel edges; float32 depth must come with float32 colour in
0-255; the block hash map is allocated with `block_count` blocks and grows (by rehashing) when
a frame needs more, so the count is sized up front from the trajectory (`block_count_for`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from fabslam.core.camera import PinholeCamera
from fabslam.core.errors import ConfigError, FabslamError
from fabslam.core.geometry import inverse

if TYPE_CHECKING:
    import open3d.core as o3c

Weighting = Literal["uniform", "depth_variance"]
# exponent of z in the inverse depth variance: stereo sigma_z grows as z^2, its variance as z^4
_VARIANCE_POWER = 4.0


@dataclass(frozen=True)
class FusionConfig:
    """Settings of the TSDF volume.

    Attributes:
        voxel_m: voxel side (m). 0.1 m resolves kerbs and posts in street scenes; 0.2 m is the
            issue's speed reference.
        trunc_voxels: truncation distance of the signed distance, in voxels. 4 voxels (0.4 m
            at 0.1 m) covers SGBM's depth noise within `depth_max_m` (sigma_z ~ 0.1-0.4 m at
            10-20 m on the town's 0.54 m baseline) without merging the two sides of a post.
        depth_max_m: depth beyond which pixels are ignored (m). Stereo depth error grows as
            z^2: on the synthetic town (seed 1, 0.54 m baseline, fx 480 px) SGBM's median error
            is 0.08 m below 10 m, 0.24 m at 10-15 m and 0.30 m at 15-20 m; 15 m gave F 0.91 at
            0.2 m with true poses, 20 m 0.83.
        block_resolution: voxels per block side (open3d's unit of allocation). 8 rather than
            open3d's 16 allocates about a third of the memory for thin street surfaces.
        min_weight: voxels of weight above this are extracted (open3d's test is strict).
            0.5 keeps surfaces seen once: with 1 the recall of exact depth on the synthetic
            town (seed 1, every 6th frame) fell from 0.998 to 0.94 at 0.2 m, precision rose
            only from 0.980 to 0.989. Weights are in units of one observation at
            `depth_max_m` (see `weighting`), so a surface seen once at any depth is kept.
        weighting: weight of one observation of a voxel. "uniform": 1 (open3d's own
            `integrate`); "depth_variance": the inverse of the pixel's expected stereo depth
            variance, sigma_z = z^2 sigma_d / (f b), relative to that at `depth_max_m`:
            w = (depth_max_m / z)^4, so a view from 5 m outweighs one from 15 m 81 times
            instead of being averaged with it (open3d's tensor `integrate` takes no weights:
            this one writes the volume's tsdf/weight/colour buffers itself). Not the default:
            on town seed 4 (SGBM, true poses, 0.1 m; `benchmarks/dense.py`'s two-session
            case) it lowered F at 0.2 m of session 00 from 0.906 to 0.899, of 01 from 0.914
            to 0.912 and of both merged from 0.910 to 0.906. The unit test
            (`tests/test_dense.py`) shows a reason: the weights restore a near view's surface,
            but the voxels beyond its truncation band are reached only by the farther view,
            which keeps its noisy zero crossing there whatever the weights (a doubled
            surface); how much of the town's loss that explains is not measured. CPU per
            keyframe at 0.2 m 48-52 ms against open3d's 11-13 ms (same run, load ~12).
        shared_support: in a block that frames of n > 1 sessions updated (`integrate`'s
            `session`), extract only voxels of weight above n - 0.5 (observed at least n
            times), elsewhere above `min_weight`. Issue 12's merged clouds were less precise
            than either session alone where both saw the surface: of town seed 0's merged
            points there > 0.2 m from the truth, 64 % lie in voxels that only one of the two
            sessions reached, most seen once (46 % of the merged points of weight < 1.5 are
            wrong, 0.5 % of those of weight > 12): each session's single far SGBM
            observations (8-15 m: 18-24 % wrong, against 4 % at 5-8 m) stay beside the
            surface that both sessions confirm. A session alone (and every run) is extracted
            as before. No threshold was fitted: n - 0.5 asks each session's support once;
            measured on training towns 5 and 3 (SGBM, true poses, `benchmarks/dense.py`'s
            two-session part, cached depth): on the surface both see, merged F at 0.2 m 0.925
            -> 0.947 (P 0.878 -> 0.937) against 0.925 / 0.934 alone (seed 5), 0.902 -> 0.914
            (P 0.844 -> 0.914) against 0.923 / 0.746 (seed 3, whose session 01 is poor
            alone). Weights are counts with "uniform" weighting (with "depth_variance" they
            are in units of one view at `depth_max_m`). Extraction CPU 1.5 s for 120
            keyframes at 0.1 m (load ~30).
    """

    voxel_m: float = 0.1
    trunc_voxels: float = 4.0
    depth_max_m: float = 15.0
    block_resolution: int = 8
    min_weight: float = 0.5
    weighting: Weighting = "uniform"
    shared_support: bool = True

    def __post_init__(self) -> None:
        if not isinstance(self.shared_support, bool):
            raise ConfigError(f"FusionConfig.shared_support must be true or false, found "
                              f"{self.shared_support!r}")
        if self.weighting not in ("uniform", "depth_variance"):
            raise ConfigError(f"FusionConfig.weighting must be 'uniform' or 'depth_variance', "
                              f"found {self.weighting!r}")
        for name in ("voxel_m", "trunc_voxels", "depth_max_m", "min_weight"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                    or v <= 0:
                raise ConfigError(f"FusionConfig.{name} must be a positive number, found {v!r}")
        if self.block_resolution not in (4, 8, 16, 32):
            raise ConfigError(f"FusionConfig.block_resolution must be 4, 8, 16 or 32, found "
                              f"{self.block_resolution}")


@dataclass(frozen=True)
class DenseCloud:
    """A coloured point cloud in the map frame.

    Attributes:
        points: (N, 3) float64 positions (m).
        colors: (N, 3) uint8 RGB.
    """

    points: np.ndarray
    colors: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.points)
        if np.shape(self.points) != (n, 3) or np.shape(self.colors) != (n, 3):
            raise ValueError(f"DenseCloud: points {np.shape(self.points)} and colours "
                             f"{np.shape(self.colors)} must both be (N, 3)")

    def __len__(self) -> int:
        return len(self.points)


@dataclass(frozen=True)
class DenseMesh:
    """A coloured triangle mesh in the map frame.

    Attributes:
        vertices: (V, 3) float64 positions (m).
        triangles: (T, 3) int32 vertex indices.
        colors: (V, 3) uint8 RGB per vertex.
    """

    vertices: np.ndarray
    triangles: np.ndarray
    colors: np.ndarray


def _block_keys(coords: np.ndarray) -> np.ndarray:
    """(B,) int64 keys of (B, 3) integer block coordinates (|coordinate| < 2^20)."""
    q = np.asarray(coords, np.int64) + (1 << 20)
    return (q[:, 0] << 42) | (q[:, 1] << 21) | q[:, 2]


def block_count_for(T_w_c: np.ndarray, config: FusionConfig) -> int:
    """Blocks to allocate for fusing the frames at poses T_w_c (K, 4, 4).

    The surfaces a drive sees within `depth_max_m` lie in a strip about 2 depth_max wide along
    the path; ground and facades with their truncation band take about three block layers of
    it. The hash map grows by itself beyond this, so an underestimate costs a rehash, not data.
    """
    T = np.asarray(T_w_c, dtype=np.float64)
    side = config.voxel_m * config.block_resolution
    if len(T) == 0:
        return 256
    path = float(np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1).sum()) if len(T) > 1 else 0.0
    d = config.depth_max_m
    area = (path + 2.0 * d) * 2.0 * d
    return int(min(max(256, math.ceil(3.0 * area / side**2)), 2_000_000))


class TsdfFusion:
    """A TSDF + weight + colour voxel volume that depth images are integrated into.

    Args:
        camera: intrinsics of the depth images (their size must match).
        config: volume settings.
        block_count: blocks allocated up front (see `block_count_for`).
    """

    def __init__(self, camera: PinholeCamera, config: FusionConfig | None = None,
                 block_count: int = 4096) -> None:
        import open3d as o3d
        import open3d.core as o3c

        self._o3d, self._o3c = o3d, o3c
        self.camera = camera
        self.config = config or FusionConfig()
        self._device = o3c.Device("CPU:0")
        self._vbg = o3d.t.geometry.VoxelBlockGrid(
            attr_names=("tsdf", "weight", "color"),
            attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
            attr_channels=(o3c.SizeVector([1]), o3c.SizeVector([1]), o3c.SizeVector([3])),
            voxel_size=float(self.config.voxel_m),
            block_resolution=int(self.config.block_resolution),
            block_count=int(block_count),
            device=self._device,
        )
        self._K = o3c.Tensor.from_numpy(np.ascontiguousarray(camera.K, dtype=np.float64))
        self.frames = 0
        self.frames_without_depth = 0
        # per session, the keys (`_block_keys`) of the blocks its frames updated
        self._session_blocks: dict[int, list[np.ndarray]] = {}

    def integrate(self, depth: np.ndarray, image: np.ndarray, T_w_c: np.ndarray,
                  session: int = 0) -> None:
        """Fuse one depth image.

        Args:
            depth: (H, W) depth z (m) in the camera; 0 or non-finite = no depth.
            image: (H, W) grey or (H, W, 3) RGB uint8 image registered with the depth.
            T_w_c: (4, 4) camera pose in the map frame.
            session: the recording the frame belongs to (see `FusionConfig.shared_support`).

        Raises:
            FabslamError: depth or image do not match the camera.
        """
        o3d, o3c = self._o3d, self._o3c
        cam = self.camera
        if np.shape(depth) != (cam.height, cam.width):
            raise FabslamError(f"fusion: depth is {np.shape(depth)}, camera is "
                               f"{cam.height}x{cam.width}")
        if np.shape(image)[:2] != (cam.height, cam.width):
            raise FabslamError(f"fusion: image is {np.shape(image)}, camera is "
                               f"{cam.height}x{cam.width}")
        d = np.nan_to_num(np.asarray(depth, np.float32), nan=0.0, posinf=0.0, neginf=0.0)
        img = np.asarray(image)
        if img.ndim == 2:
            img = np.repeat(img[:, :, None], 3, axis=2)
        color = np.ascontiguousarray(img, dtype=np.float32)
        dimg = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(d)))
        cimg = o3d.t.geometry.Image(o3c.Tensor(color))
        extrinsic = o3c.Tensor(inverse(np.asarray(T_w_c, np.float64)), o3c.float64)
        c = self.config
        if not np.any((d > 0) & (d <= c.depth_max_m)):
            # open3d aborts on a frame that touches no block; such a frame adds nothing
            self.frames_without_depth += 1
            return
        blocks = self._vbg.compute_unique_block_coordinates(
            dimg, self._K, extrinsic, 1.0, float(c.depth_max_m), float(c.trunc_voxels))
        if c.weighting == "uniform":
            self._vbg.integrate(blocks, dimg, cimg, self._K, self._K, extrinsic, 1.0,
                                float(c.depth_max_m), float(c.trunc_voxels))
        else:
            self._integrate_weighted(blocks, d, color, np.asarray(T_w_c, np.float64))
        if c.shared_support:
            self._session_blocks.setdefault(int(session), []).append(
                _block_keys(blocks.numpy()))
        self.frames += 1

    def _integrate_weighted(self, blocks: o3c.Tensor, depth: np.ndarray, color: np.ndarray,
                            T_w_c: np.ndarray) -> None:
        """open3d's TSDF update (projective signed distance along the optical axis, nearest
        pixel, truncated at `trunc_voxels`, voxels farther than that behind the surface left
        alone; the pixel the voxel projects into, as open3d takes it) with per-pixel weights
        `(depth_max_m / z)^4`, on the volume's own buffers.

        Args:
            blocks: (B, 3) int32 open3d tensor of the block coordinates the frame touches.
            depth: (H, W) float32 depth (m), 0 = none.
            color: (H, W, 3) float32 colour, 0-255.
            T_w_c: (4, 4) camera pose in the map frame.
        """
        cam, c = self.camera, self.config
        hm = self._vbg.hashmap()
        new_idx, new_mask = hm.activate(blocks)
        idx, _ = hm.find(blocks)
        # buffers are taken after activation: a growing hash map reallocates them
        tsdf = self._vbg.attribute("tsdf").numpy().reshape(-1)
        weight = self._vbg.attribute("weight").numpy().reshape(-1)
        col = self._vbg.attribute("color").numpy().reshape(-1, 3)
        r3 = c.block_resolution**3
        fresh = new_idx.numpy()[new_mask.numpy().astype(bool)].astype(np.int64)
        if len(fresh):
            # newly activated blocks hold whatever their buffer slots held before
            v = (fresh[:, None] * r3 + np.arange(r3)).reshape(-1)
            tsdf[v] = 0.0
            weight[v] = 0.0
            col[v] = 0.0
        xyz, flat = self._vbg.voxel_coordinates_and_flattened_indices(idx.to(self._o3c.int32))
        p_w = xyz.numpy()
        flat_np = flat.numpy()
        T_c_w = inverse(np.asarray(T_w_c, np.float64)).astype(np.float32)
        p_c = p_w @ T_c_w[:3, :3].T + T_c_w[:3, 3]
        z = p_c[:, 2]
        front = z > 0
        zf = np.where(front, z, 1.0)
        u = p_c[:, 0] / zf * cam.fx + cam.cx
        v = p_c[:, 1] / zf * cam.fy + cam.cy
        # open3d's pixel: the one the projection falls in (truncation), inside the image
        inside = front & (u >= 0) & (u <= cam.width - 1) & (v >= 0) & (v <= cam.height - 1)
        sel = np.flatnonzero(inside)
        ui, vi = u[sel].astype(np.int64), v[sel].astype(np.int64)
        dz = depth[vi, ui]
        trunc = float(c.trunc_voxels * c.voxel_m)
        sdf = dz - z[sel]
        ok = (dz > 0) & (dz <= c.depth_max_m) & (sdf >= -trunc)
        sel, sdf, dz, ui, vi = sel[ok], sdf[ok], dz[ok], ui[ok], vi[ok]
        obs = np.minimum(sdf / trunc, 1.0).astype(np.float32)
        w_obs = ((c.depth_max_m / dz) ** _VARIANCE_POWER).astype(np.float32)
        f = flat_np[sel]
        w_old = weight[f]
        w_new = w_old + w_obs
        a = (w_obs / w_new).astype(np.float32)
        tsdf[f] += (obs - tsdf[f]) * a
        col[f] += (color[vi, ui] - col[f]) * a[:, None]
        weight[f] = w_new

    @property
    def n_blocks(self) -> int:
        """Blocks in use."""
        return int(self._vbg.hashmap().size())

    @property
    def memory_bytes(self) -> int:
        """Bytes the allocated blocks take (capacity x voxels per block x 5 float32)."""
        r = self.config.block_resolution
        return int(self._vbg.hashmap().capacity()) * r**3 * 5 * 4

    def mesh(self) -> DenseMesh:
        """The zero level set as a triangle mesh (marching cubes).

        Raises:
            FabslamError: nothing was fused, or no voxel reached `min_weight`.
        """
        if self.frames == 0:
            if self.frames_without_depth:
                raise FabslamError(f"fusion: the volume holds no surface: none of the "
                                   f"{self.frames_without_depth} frame(s) has depth within "
                                   f"{self.config.depth_max_m:g} m")
            raise FabslamError("fusion: the volume is empty (no frame was integrated)")
        m = self._extract()
        v = m.vertex.positions.numpy().astype(np.float64)
        if len(v) == 0:
            raise FabslamError(f"fusion: the volume of {self.frames} frame(s) holds no surface "
                               "(no depth within range, or the poses do not see it)")
        tri = m.triangle.indices.numpy().astype(np.int32)
        col = m.vertex.colors.numpy() if "colors" in m.vertex else np.zeros_like(v)
        return DenseMesh(v, tri, np.clip(col + 0.5, 0, 255).astype(np.uint8))

    def _extract(self) -> Any:
        """open3d's marching cubes over the voxels of weight above `min_weight` and, with
        `shared_support`, in a block that frames of n > 1 sessions touched, above n - 0.5
        (the other voxels' weights are zeroed for the extraction and restored)."""
        c = self.config
        if not c.shared_support or len(self._session_blocks) < 2:
            return self._vbg.extract_triangle_mesh(float(c.min_weight))
        hm = self._vbg.hashmap()
        act = hm.active_buf_indices().to(self._o3c.int64).numpy()
        keys = _block_keys(hm.key_tensor().numpy()[act])
        n = np.zeros(len(act), np.int64)
        for touched in self._session_blocks.values():
            n += np.isin(keys, np.unique(np.concatenate(touched)))
        shared = np.flatnonzero(n > 1)
        if len(shared) == 0:
            return self._vbg.extract_triangle_mesh(float(c.min_weight))
        r3 = c.block_resolution**3
        weight = self._vbg.attribute("weight").numpy().reshape(-1, r3)
        rows = act[shared]
        saved = weight[rows]
        # open3d keeps weights > min_weight: zeroed voxels of weight <= n - 0.5 drop out
        weight[rows] = np.where(saved > (n[shared, None] - 0.5), saved, 0.0)
        try:
            return self._vbg.extract_triangle_mesh(float(c.min_weight))
        finally:
            weight[rows] = saved

    def cloud(self) -> DenseCloud:
        """The zero crossings of the TSDF as a point cloud (the mesh's vertices)."""
        m = self.mesh()
        return DenseCloud(m.vertices, m.colors)


def backproject(
    depth: np.ndarray, camera: PinholeCamera, T_w_c: np.ndarray, depth_max_m: float,
    image: np.ndarray | None = None, step: int = 1,
) -> tuple[np.ndarray, np.ndarray]:
    """3-D points of the valid pixels of a depth image.

    Args:
        depth: (H, W) depth z (m); 0 or non-finite = none.
        camera: its intrinsics.
        T_w_c: (4, 4) camera pose in the map frame.
        depth_max_m: pixels deeper than this are dropped.
        image: optional (H, W) or (H, W, 3) uint8 image for colours (grey when None).
        step: take every step-th pixel in both directions.

    Returns:
        points (N, 3) float64 in the map frame, colors (N, 3) uint8.
    """
    d = np.asarray(depth, np.float64)[::step, ::step]
    vv, uu = np.mgrid[0 : depth.shape[0] : step, 0 : depth.shape[1] : step]
    ok = np.isfinite(d) & (d > 0) & (d <= depth_max_m)
    z = d[ok]
    x = (uu[ok] - camera.cx) / camera.fx * z
    y = (vv[ok] - camera.cy) / camera.fy * z
    T = np.asarray(T_w_c, np.float64)
    p = np.stack([x, y, z], axis=1) @ T[:3, :3].T + T[:3, 3]
    if image is None:
        col = np.full((len(z), 3), 128, np.uint8)
    else:
        img = np.asarray(image)[::step, ::step]
        col = img[ok] if img.ndim == 3 else np.repeat(img[ok][:, None], 3, axis=1)
    return p, col.astype(np.uint8)


def voxel_downsample(points: np.ndarray, colors: np.ndarray, voxel_m: float,
                     weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray,
                                                                 np.ndarray]:
    """One point per occupied voxel: the (weighted) mean of the points in it.

    Returns:
        points (M, 3), colors (M, 3) uint8, and the weight (number of points) of each.
    """
    if len(points) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), np.uint8), np.zeros(0)
    w = np.ones(len(points)) if weights is None else np.asarray(weights, np.float64)
    ijk = np.floor(points / voxel_m).astype(np.int64)
    if np.abs(ijk).max() < 1 << 20:
        # one int64 key per voxel: a 1-D unique is many times faster than unique(axis=0)
        q = ijk + (1 << 20)
        _, inv = np.unique((q[:, 0] << 42) | (q[:, 1] << 21) | q[:, 2], return_inverse=True)
    else:
        _, inv = np.unique(ijk, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    n = int(inv.max()) + 1
    tot = np.bincount(inv, weights=w, minlength=n)
    p = np.stack([np.bincount(inv, weights=points[:, k] * w, minlength=n) for k in range(3)], 1)
    c = np.stack([np.bincount(inv, weights=colors[:, k] * w, minlength=n) for k in range(3)], 1)
    return p / tot[:, None], np.clip(c / tot[:, None] + 0.5, 0, 255).astype(np.uint8), tot


class NaiveCloud:
    """The baseline a user would otherwise reach for: every back-projected depth pixel,
    voxel-downsampled (mean per voxel), merged frame by frame so memory stays bounded."""

    def __init__(self, camera: PinholeCamera, voxel_m: float, depth_max_m: float) -> None:
        self.camera, self.voxel_m, self.depth_max_m = camera, voxel_m, depth_max_m
        self._p = np.zeros((0, 3))
        self._c = np.zeros((0, 3), np.uint8)
        self._w = np.zeros(0)
        self.frames = 0

    def add(self, depth: np.ndarray, image: np.ndarray | None, T_w_c: np.ndarray) -> None:
        """Add one depth image (see `backproject`)."""
        p, c = backproject(depth, self.camera, T_w_c, self.depth_max_m, image)
        p, c, w = voxel_downsample(p, c, self.voxel_m)
        self._p, self._c, self._w = voxel_downsample(
            np.concatenate([self._p, p]), np.concatenate([self._c, c]), self.voxel_m,
            np.concatenate([self._w, w]))
        self.frames += 1

    def cloud(self) -> DenseCloud:
        """The merged cloud.

        Raises:
            FabslamError: no point was added.
        """
        if len(self._p) == 0:
            raise FabslamError(f"naive cloud: no depth point in {self.frames} frame(s)")
        return DenseCloud(self._p, self._c)
