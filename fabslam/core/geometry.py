"""SE(3) and SO(3) helpers on plain numpy arrays.

Poses are float64 4x4 homogeneous matrices ``T_a_b`` that map points expressed in frame ``b``
into frame ``a`` (``p_in_a = T_a_b @ p_in_b``). Batched functions take ``(N, 4, 4)``.
Quaternions are w-first ``(w, x, y, z)`` in memory; file formats that store x y z w convert at
the file edge (see `fabslam.core.poses_io`).
"""

from __future__ import annotations

import numpy as np

from fabslam.core.errors import TrajectoryError

# scipy.spatial.transform is imported in the functions that use it: importing it costs more
# than a 2-D `fabslam optimize` (scipy.spatial pulls in scipy.linalg and qhull), which
# never calls them.

# Orthonormality tolerance for rotations read from text files: KITTI pose files carry 6-9
# significant digits, so |R^T R - I| reaches ~1e-6; 1e-4 still rejects anything not a rotation.
ROTATION_TOL = 1e-4


def make_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Build a 4x4 pose from a rotation and a translation.

    Args:
        R: (3, 3) or (N, 3, 3) rotation matrices.
        t: (3,) or (N, 3) translations, in the target frame's units (m).

    Returns:
        (4, 4) or (N, 4, 4) float64 homogeneous matrices.
    """
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def inverse(T: np.ndarray) -> np.ndarray:
    """Invert rigid transforms exactly (R^T, -R^T t), batched over leading axes.

    Args:
        T: (..., 4, 4) poses T_a_b.

    Returns:
        (..., 4, 4) poses T_b_a.
    """
    T = np.asarray(T, dtype=np.float64)
    R_t = np.swapaxes(T[..., :3, :3], -1, -2)
    t = T[..., :3, 3]
    return make_pose(R_t, -np.einsum("...ij,...j->...i", R_t, t))


def transform_points(T_a_b: np.ndarray, p_in_b: np.ndarray) -> np.ndarray:
    """Apply a pose to points.

    Args:
        T_a_b: (4, 4) pose.
        p_in_b: (N, 3) points in frame b.

    Returns:
        (N, 3) points in frame a.
    """
    p_in_b = np.asarray(p_in_b, dtype=np.float64)
    return p_in_b @ T_a_b[:3, :3].T + T_a_b[:3, 3]


def relative(T_w_a: np.ndarray, T_w_b: np.ndarray) -> np.ndarray:
    """Relative pose T_a_b = inv(T_w_a) @ T_w_b (batched)."""
    return inverse(T_w_a) @ np.asarray(T_w_b, dtype=np.float64)


def consecutive_relative(T_w_c: np.ndarray) -> np.ndarray:
    """Frame-to-frame motions of a trajectory.

    Args:
        T_w_c: (N, 4, 4) poses.

    Returns:
        (N-1, 4, 4) motions T_{i}_{i+1}.
    """
    return relative(T_w_c[:-1], T_w_c[1:])


def chain(T_i_j: np.ndarray, T_w_0: np.ndarray | None = None) -> np.ndarray:
    """Compose relative motions into a trajectory.

    Args:
        T_i_j: (N, 4, 4) motions T_{k}_{k+1}.
        T_w_0: (4, 4) first pose; identity if omitted.

    Returns:
        (N+1, 4, 4) poses T_w_k.
    """
    out = np.empty((len(T_i_j) + 1, 4, 4))
    out[0] = np.eye(4) if T_w_0 is None else T_w_0
    for k, T in enumerate(T_i_j):
        out[k + 1] = out[k] @ T
    return out


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """Geodesic angle of rotation matrices in radians, robust near 0 and pi.

    Args:
        R: (..., 3, 3) rotations.

    Returns:
        (...) angles in [0, pi].
    """
    R = np.asarray(R, dtype=np.float64)
    cos = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.arccos(np.clip(cos, -1.0, 1.0))


def is_rotation(R: np.ndarray, tol: float = ROTATION_TOL) -> bool:
    """True if every (3, 3) block of R is orthonormal with determinant +1 within tol."""
    R = np.asarray(R, dtype=np.float64)
    if R.shape[-2:] != (3, 3) or not np.all(np.isfinite(R)):
        return False
    if np.abs(R).max(initial=0.0) > 2.0:  # no rotation entry exceeds 1 (and R^T R overflows)
        return False
    eye = np.eye(3)
    err = np.abs(np.swapaxes(R, -1, -2) @ R - eye).max(initial=0.0)
    return bool(err <= tol and np.all(np.abs(np.linalg.det(R) - 1.0) <= tol))


def check_poses(T: np.ndarray, what: str = "poses") -> np.ndarray:
    """Validate (N, 4, 4) poses and return them as float64.

    Raises:
        TrajectoryError: wrong shape, non-finite values, bad bottom row or non-rotations.
    """
    T = np.asarray(T, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise TrajectoryError(f"{what}: expected an (N, 4, 4) array, found shape {T.shape}")
    if not np.all(np.isfinite(T)):
        bad = int(np.flatnonzero(~np.isfinite(T).all(axis=(1, 2)))[0])
        raise TrajectoryError(f"{what}: pose {bad} has non-finite values")
    if not np.allclose(T[:, 3, :], [0.0, 0.0, 0.0, 1.0]):
        raise TrajectoryError(f"{what}: bottom row of a pose is not [0 0 0 1]")
    if not is_rotation(T[:, :3, :3]):
        raise TrajectoryError(f"{what}: a rotation block is not orthonormal with det +1")
    return T


def quat_wxyz_from_R(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> unit quaternions (..., 4), w first, w >= 0."""
    from scipy.spatial.transform import Rotation

    q_xyzw = Rotation.from_matrix(np.asarray(R, dtype=np.float64)).as_quat()
    q = np.concatenate([q_xyzw[..., 3:], q_xyzw[..., :3]], axis=-1)
    return np.where(q[..., :1] < 0, -q, q)


def R_from_quat_wxyz(q: np.ndarray) -> np.ndarray:
    """Quaternions (..., 4), w first (normalised here) -> rotation matrices (..., 3, 3)."""
    from scipy.spatial.transform import Rotation

    q = np.asarray(q, dtype=np.float64)
    return Rotation.from_quat(np.concatenate([q[..., 1:], q[..., :1]], axis=-1)).as_matrix()


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3) in rad -> rotation matrices (..., 3, 3)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.asarray(w, dtype=np.float64)).as_matrix()


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> rotation vectors (..., 3) in rad."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(np.asarray(R, dtype=np.float64)).as_rotvec()


def interpolate_poses(t_key: np.ndarray, T_w_key: np.ndarray, t_query: np.ndarray) -> np.ndarray:
    """Interpolate poses at query times: slerp on rotation, linear on translation.

    Queries outside [t_key[0], t_key[-1]] are held at the nearest end pose.

    Args:
        t_key: (K,) strictly increasing key times (s).
        T_w_key: (K, 4, 4) poses at those times.
        t_query: (M,) query times (s).

    Returns:
        (M, 4, 4) interpolated poses T_w_query.
    """
    t_key = np.asarray(t_key, dtype=np.float64)
    t_query = np.asarray(t_query, dtype=np.float64)
    T_w_key = np.asarray(T_w_key, dtype=np.float64)
    if len(t_key) == 1:
        return np.repeat(T_w_key[:1], len(t_query), axis=0)
    if np.any(np.diff(t_key) <= 0):
        raise TrajectoryError("interpolate_poses: key times must be strictly increasing")
    tq = np.clip(t_query, t_key[0], t_key[-1])
    from scipy.spatial.transform import Rotation, Slerp

    rot = Slerp(t_key, Rotation.from_matrix(T_w_key[:, :3, :3]))(tq).as_matrix()
    trans = np.stack([np.interp(tq, t_key, T_w_key[:, i, 3]) for i in range(3)], axis=-1)
    return make_pose(rot, trans)
