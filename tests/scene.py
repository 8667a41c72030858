"""A tiny exact renderer for VO tests: a textured corridor seen by a rectified stereo rig.

The corridor is four axis-aligned planes (walls at x = +-w, floor y = +h, ceiling y = -h in
the world frame, which is the first camera frame: x right, y down, z forward) and an end
wall. Each pixel's ray is intersected with every plane; the nearest hit's texture coordinates
are looked up in a seeded random texture with bilinear interpolation, so images are exact
renderings of known geometry.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from fabslam.core.camera import PinholeCamera, StereoCamera
from fabslam.core.poses_io import write_kitti_poses

WIDTH, HEIGHT = 480, 160
CAMERA = StereoCamera(PinholeCamera(240.0, 240.0, 239.5, 79.5, WIDTH, HEIGHT), 0.5)


def texture(rng: np.random.Generator, size: int = 1024) -> np.ndarray:
    """Multi-scale noise texture, (size, size) float32 in [0, 255]."""
    tex = np.zeros((size, size), np.float32)
    for scale, amp in ((4, 0.5), (16, 0.3), (64, 0.2)):
        small = rng.random((size // scale, size // scale)).astype(np.float32)
        tex += amp * cv2.resize(small, (size, size), interpolation=cv2.INTER_CUBIC)
    tex = (tex - tex.min()) / (tex.max() - tex.min())
    return (tex * 255).astype(np.float32)


def render(T_w_c: np.ndarray, tex: np.ndarray, cam: PinholeCamera,
           half_width: float = 4.0, half_height: float = 2.5, end_z: float = 200.0,
           texels_per_m: float = 60.0) -> np.ndarray:
    """Render the corridor from camera pose T_w_c (4, 4): (H, W) uint8."""
    u, v = np.meshgrid(np.arange(cam.width), np.arange(cam.height))
    d_c = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u, float)], -1)
    d_w = d_c @ T_w_c[:3, :3].T
    o = T_w_c[:3, 3]
    best_t = np.full(u.shape, np.inf)
    s_coord = np.zeros(u.shape)
    t_coord = np.zeros(u.shape)
    planes = ((0, -half_width, 2, 1), (0, half_width, 2, 1), (1, half_height, 0, 2),
              (1, -half_height, 0, 2), (2, end_z, 0, 1))
    for k, (axis, value, a1, a2) in enumerate(planes):
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (value - o[axis]) / d_w[..., axis]
        hit = (t > 1e-6) & (t < best_t)
        p = o + d_w * np.where(hit, t, 0.0)[..., None]
        best_t = np.where(hit, t, best_t)
        # Offset each plane's texture so no two planes show the same pattern.
        s_coord = np.where(hit, p[..., a1] + 37.0 * k, s_coord)
        t_coord = np.where(hit, p[..., a2] + 11.0 * k, t_coord)
    size = tex.shape[0]
    map_x = np.mod(s_coord * texels_per_m, size - 1).astype(np.float32)
    map_y = np.mod(t_coord * texels_per_m, size - 1).astype(np.float32)
    img = cv2.remap(tex, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    return np.clip(img, 0, 255).astype(np.uint8)


def trajectory(n: int, step_m: float = 0.4, yaw_rate_deg: float = 0.6) -> np.ndarray:
    """(n, 4, 4) poses T_w_c driving forward along z with a slow yaw and a slight sway."""
    from fabslam.core.geometry import make_pose, so3_exp

    T = np.empty((n, 4, 4))
    for k in range(n):
        yaw = np.radians(yaw_rate_deg * k) * np.sin(k / 7.0)
        T[k] = make_pose(so3_exp(np.array([0.0, yaw, 0.0])),
                         np.array([0.3 * np.sin(k / 5.0), 0.05 * np.sin(k / 3.0), step_m * k]))
    return T


def stereo_frames(
    T_w_c: np.ndarray, seed: int = 0, camera: StereoCamera = CAMERA, **scene: float
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Rendered (left, right) pairs at the given cam0 poses (scene: `render` keywords)."""
    tex = texture(np.random.default_rng(seed))
    out = []
    for T in T_w_c:
        left = render(T, tex, camera.left, **scene)
        right = render(T @ camera.T_cam0_cam1, tex, camera.left, **scene)
        out.append((left, right))
    return out


def mono_folder(folder: Path, n: int = 3) -> Path:
    """Write the rendered corridor's left images as a monocular image folder (calib.yaml with
    the pinhole intrinsics, no right/)."""
    folder.mkdir()
    for i, (left, _) in enumerate(stereo_frames(trajectory(n))):
        cv2.imwrite(str(folder / f"{i:06d}.png"), left)
    K = CAMERA.left.K
    (folder / "calib.yaml").write_text(f"fx: {K[0, 0]}\nfy: {K[1, 1]}\ncx: {K[0, 2]}\n"
                                       f"cy: {K[1, 2]}\n")
    return folder


def kitti_layout(root: Path, n: int = 12) -> Path:
    """Write the rendered corridor as KITTI odometry: sequences/00 + poses/00.txt."""
    seq = root / "sequences" / "00"
    (seq / "image_0").mkdir(parents=True)
    (seq / "image_1").mkdir()
    T_w_c = trajectory(n)
    for i, (left, right) in enumerate(stereo_frames(T_w_c)):
        cv2.imwrite(str(seq / "image_0" / f"{i:06d}.png"), left)
        cv2.imwrite(str(seq / "image_1" / f"{i:06d}.png"), right)
    K = CAMERA.left.K
    P0 = np.hstack([K, np.zeros((3, 1))])
    P1 = P0.copy()
    P1[0, 3] = -CAMERA.fb
    (seq / "calib.txt").write_text(
        "".join(f"{n}: " + " ".join(f"{v:.12e}" for v in P.ravel()) + "\n"
                for n, P in (("P0", P0), ("P1", P1)))
    )
    (root / "poses").mkdir()
    write_kitti_poses(root / "poses" / "00.txt", T_w_c)
    return seq
