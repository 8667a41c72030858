"""Windowed stereo bundle adjustment (Levenberg-Marquardt with a Schur complement).

A small, dependency-free solver sized for the VO's local window (a handful of keyframes and
a few thousand landmarks): poses are eliminated densely after marginalising the 3x3 landmark
blocks, which is exact and cheap at this size. It stays in numpy so that the frontend does not
depend on gtsam (gtsam types live in backend/ only).

Conventions: the solver works on T_c_w (world -> camera) with a left perturbation
T_c_w <- Exp(delta) T_c_w, delta = (omega, v), rotation first. For a relative pose
T_i_j = T_ci_w inv(T_cj_w) this equals a right perturbation of T_i_j by -delta_j, so the
information of delta_j is directly the information of T_i_j in GTSAM's order.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fabslam.core.camera import StereoCamera
from fabslam.core.errors import ConfigError
from fabslam.core.geometry import make_pose, so3_exp


@dataclass(frozen=True)
class StereoIntrinsics:
    """Rectified stereo intrinsics: fx, fy, cx, cy (px) and baseline b (m)."""

    fx: float
    fy: float
    cx: float
    cy: float
    b: float

    @classmethod
    def from_camera(cls, camera: StereoCamera) -> StereoIntrinsics:
        """The intrinsics of a rectified stereo camera (its left camera and baseline)."""
        c = camera.left
        return cls(c.fx, c.fy, c.cx, c.cy, camera.baseline_m)


@dataclass(frozen=True)
class BAConfig:
    """Settings of the windowed bundle adjustment.

    Attributes:
        sigma_px: pixel noise of an observation (px). LK positions are good to ~0.3 px, but
            errors are correlated between frames; 1 px keeps the edge information honest.
        huber_px: Huber threshold on the whitened residual norm (in sigmas).
        iterations: LM iterations at most.
    """

    sigma_px: float = 1.0
    huber_px: float = 2.0
    iterations: int = 6

    def __post_init__(self) -> None:
        if self.sigma_px <= 0 or self.huber_px <= 0 or self.iterations < 1:
            raise ConfigError("BAConfig: sigma_px, huber_px must be > 0 and iterations >= 1")


@dataclass(frozen=True)
class Observations:
    """Stereo observations of landmarks in keyframes.

    Attributes:
        pose_idx: (n,) int index of the observing pose.
        lm_idx: (n,) int index of the landmark.
        uvr: (n, 3) float64 left u, v and right u (px); right u NaN for a mono observation.
        sqrt_info: optional (n, 3, 3) float64 upper-triangular U with U^T U the relative
            information of (u, v, right u) (dimensionless; `sigma_px` still scales it): the
            residual r is whitened as U r. None: the identity (isotropic pixels).
    """

    pose_idx: np.ndarray
    lm_idx: np.ndarray
    uvr: np.ndarray
    sqrt_info: np.ndarray | None = None

    def take(self, sel: np.ndarray) -> Observations:
        """The observations at index or mask `sel`, landmark indices unchanged."""
        U = None if self.sqrt_info is None else self.sqrt_info[sel]
        return Observations(self.pose_idx[sel], self.lm_idx[sel], self.uvr[sel], U)


def _project(
    T_c_w: np.ndarray, p_w: np.ndarray, obs: Observations, cam: StereoIntrinsics
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Rotations R (n, 3, 3) and points p_c (n, 3) of the observations, 1/depth iz (n,), and
    residuals r (n, 3) (px, 0 where the observation has no value) with their mask valid."""
    R = T_c_w[obs.pose_idx, :3, :3]
    p_c = (R @ p_w[obs.lm_idx][:, :, None])[:, :, 0] + T_c_w[obs.pose_idx, :3, 3]
    x, y = p_c[:, 0], p_c[:, 1]
    iz = 1.0 / np.maximum(p_c[:, 2], 1e-6)
    pred = np.stack(
        [cam.fx * x * iz + cam.cx, cam.fy * y * iz + cam.cy, cam.fx * (x - cam.b) * iz + cam.cx],
        axis=1,
    )
    r = pred - obs.uvr
    valid = np.isfinite(r)
    r = np.where(valid, r, 0.0)
    if obs.sqrt_info is not None:
        r = (obs.sqrt_info @ r[:, :, None])[:, :, 0]
    return R, p_c, iz, r, valid


def _residuals_jacobians(
    T_c_w: np.ndarray, p_w: np.ndarray, obs: Observations, cam: StereoIntrinsics
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    R, p_c, iz, r, valid = _project(T_c_w, p_w, obs, cam)
    x, y = p_c[:, 0], p_c[:, 1]
    # d(pred)/d(p_c), (n, 3, 3)
    J_pc = np.zeros((len(x), 3, 3))
    J_pc[:, 0, 0] = cam.fx * iz
    J_pc[:, 0, 2] = -cam.fx * x * iz * iz
    J_pc[:, 1, 1] = cam.fy * iz
    J_pc[:, 1, 2] = -cam.fy * y * iz * iz
    J_pc[:, 2, 0] = cam.fx * iz
    J_pc[:, 2, 2] = -cam.fx * (x - cam.b) * iz * iz
    J_pc *= valid[:, :, None]
    if obs.sqrt_info is not None:
        J_pc = obs.sqrt_info @ J_pc
    # d(p_c)/d(delta) = [-[p_c]x, I]; d(p_c)/d(p_w) = R
    skew = np.zeros((len(x), 3, 3))
    skew[:, 0, 1], skew[:, 0, 2] = -p_c[:, 2], p_c[:, 1]
    skew[:, 1, 0], skew[:, 1, 2] = p_c[:, 2], -p_c[:, 0]
    skew[:, 2, 0], skew[:, 2, 1] = -p_c[:, 1], p_c[:, 0]
    J_pose = np.concatenate([J_pc @ -skew, J_pc], axis=2)
    J_lm = J_pc @ R
    return r, J_pose, J_lm, valid


def _weights(r: np.ndarray, cfg: BAConfig) -> np.ndarray:
    """Per-observation IRLS weights: Huber on the whitened residual norm, times 1/sigma^2."""
    e = np.linalg.norm(r, axis=1) / cfg.sigma_px
    w = np.where(e <= cfg.huber_px, 1.0, cfg.huber_px / np.maximum(e, 1e-12))
    return w / cfg.sigma_px**2


def _cost(r: np.ndarray, cfg: BAConfig) -> float:
    e = np.linalg.norm(r, axis=1) / cfg.sigma_px
    k = cfg.huber_px
    return float(np.sum(np.where(e <= k, 0.5 * e * e, k * e - 0.5 * k * k)))


def _retract(T_c_w: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """Left-multiply poses (P, 4, 4) by Exp(delta), delta (P, 6); first-order exp on v."""
    R_d = so3_exp(delta[:, :3])
    return make_pose(R_d, delta[:, 3:]) @ T_c_w


def _normal_equations(
    T_c_w: np.ndarray,
    p_w: np.ndarray,
    obs: Observations,
    cam: StereoIntrinsics,
    cfg: BAConfig,
    free: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
    """Weighted normal equations, landmark blocks kept block-diagonal.

    Returns H_pp (6F, 6F), b_p (6F,), H_ll (M, 3, 3), b_l (M, 3), E (6F, M, 3) and the cost,
    where F counts free poses (their order in `free`, an index map pose -> slot or -1).
    """
    n_free = int(free.max()) + 1 if np.any(free >= 0) else 0
    m = len(p_w)
    r, J_pose, J_lm, _ = _residuals_jacobians(T_c_w, p_w, obs, cam)
    w = _weights(r, cfg)
    slot = free[obs.pose_idx]
    has = slot >= 0
    JlT_W = np.swapaxes(J_lm, 1, 2) * w[:, None, None]
    H_ll = _segment_sum(obs.lm_idx, JlT_W @ J_lm, m)
    b_l = _segment_sum(obs.lm_idx, -(JlT_W @ r[:, :, None])[:, :, 0], m)
    JpT_W = np.swapaxes(J_pose[has], 1, 2) * w[has, None, None]
    H_pp_blocks = _segment_sum(slot[has], JpT_W @ J_pose[has], n_free)
    b_p = _segment_sum(slot[has], -(JpT_W @ r[has][:, :, None])[:, :, 0], n_free)
    H_pp = np.zeros((6 * n_free, 6 * n_free))
    for k in range(n_free):
        H_pp[6 * k : 6 * k + 6, 6 * k : 6 * k + 6] = H_pp_blocks[k]
    # A landmark is observed at most once per pose, so each (pose, landmark) block of E is
    # one observation's: plain assignment, no accumulation.
    E: np.ndarray = np.zeros((n_free, m, 6, 3))
    E[slot[has], obs.lm_idx[has]] = JpT_W @ J_lm[has]
    E = E.transpose(0, 2, 1, 3).reshape(6 * n_free, m, 3)
    return H_pp, b_p.reshape(-1), H_ll, b_l, E, _cost(r, cfg)


def _segment_sum(index: np.ndarray, values: np.ndarray, n: int) -> np.ndarray:
    """Sum rows of `values` (k, ...) into n bins by `index` (k,): a fast np.add.at."""
    flat = values.reshape(len(values), -1)
    out = np.empty((n, flat.shape[1]))
    for c in range(flat.shape[1]):
        out[:, c] = np.bincount(index, weights=flat[:, c], minlength=n)
    return out.reshape((n,) + values.shape[1:])


def _schur_solve(
    H_pp: np.ndarray, b_p: np.ndarray, H_ll: np.ndarray, b_l: np.ndarray, E: np.ndarray, lam: float
) -> tuple[np.ndarray, np.ndarray]:
    m = len(H_ll)
    H_ll_d = H_ll + lam * np.einsum("mii->mi", H_ll)[:, :, None] * np.eye(3) + 1e-9 * np.eye(3)
    H_ll_inv = np.linalg.inv(H_ll_d)
    if len(H_pp):
        n = len(H_pp)
        H_pp_d = H_pp + lam * np.diag(np.diag(H_pp)) + 1e-9 * np.eye(n)
        EHinv = (E.transpose(1, 0, 2) @ H_ll_inv).transpose(1, 0, 2).reshape(n, 3 * m)
        E_flat = E.reshape(n, 3 * m)
        S = H_pp_d - EHinv @ E_flat.T
        rhs = b_p - EHinv @ b_l.reshape(-1)
        dx_p = np.linalg.solve(S, rhs)
        rhs_l = b_l - (E_flat.T @ dx_p).reshape(m, 3)
        dx_l = (H_ll_inv @ rhs_l[:, :, None])[:, :, 0]
    else:
        dx_p = np.zeros(0)
        dx_l = (H_ll_inv @ b_l[:, :, None])[:, :, 0]
    return dx_p, dx_l


def bundle_adjust(
    T_c_w: np.ndarray,
    p_w: np.ndarray,
    obs: Observations,
    cam: StereoIntrinsics,
    fixed: np.ndarray,
    cfg: BAConfig,
) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Refine poses and landmarks by minimising robust stereo reprojection error.

    Args:
        T_c_w: (P, 4, 4) world-to-camera poses.
        p_w: (M, 3) landmark positions in w (m).
        obs: observations indexing into both.
        cam: stereo intrinsics.
        fixed: (P,) bool, poses held constant (at least one, to fix the gauge).
        cfg: solver settings.

    Returns:
        Refined T_c_w (P, 4, 4), refined p_w (M, 3), initial and final robust cost.
    """
    free = np.full(len(T_c_w), -1)
    free[~fixed] = np.arange(int((~fixed).sum()))
    lam = 1e-4
    T, P = T_c_w.copy(), p_w.copy()
    H_pp, b_p, H_ll, b_l, E, cost = _normal_equations(T, P, obs, cam, cfg, free)
    cost0 = cost
    for _ in range(cfg.iterations):
        dx_p, dx_l = _schur_solve(H_pp, b_p, H_ll, b_l, E, lam)
        T_new = T.copy()
        if len(dx_p):
            T_new[~fixed] = _retract(T[~fixed], dx_p.reshape(-1, 6))
        P_new = P + dx_l
        new_cost = _cost(_project(T_new, P_new, obs, cam)[3], cfg)
        if new_cost < cost:
            T, P = T_new, P_new
            lam = max(lam / 10.0, 1e-7)
            converged = cost - new_cost < 1e-6 * cost
            H_pp, b_p, H_ll, b_l, E, cost = _normal_equations(T, P, obs, cam, cfg, free)
            if converged:
                break
        else:
            lam *= 10.0
            if lam > 1e4:
                break
    return T, P, cost0, cost


def pose_information(
    T_c_w: np.ndarray,
    p_w: np.ndarray,
    obs: Observations,
    cam: StereoIntrinsics,
    fixed: np.ndarray,
    cfg: BAConfig,
) -> np.ndarray:
    """Information (6, 6) of the single free pose with all landmarks marginalised out.

    Args:
        T_c_w, p_w, obs, cam, cfg: as for `bundle_adjust`.
        fixed: (P,) bool with exactly one False entry: the pose whose information is wanted.

    Returns:
        (6, 6) information of the left perturbation delta = (omega, v) of that pose.
    """
    free = np.full(len(T_c_w), -1)
    free[~fixed] = 0
    H_pp, _, H_ll, _, E, _ = _normal_equations(T_c_w, p_w, obs, cam, cfg, free)
    H_ll_inv = np.linalg.inv(H_ll + 1e-9 * np.eye(3))
    m = len(p_w)
    EHinv = (E.transpose(1, 0, 2) @ H_ll_inv).transpose(1, 0, 2).reshape(6, 3 * m)
    S = H_pp - EHinv @ E.reshape(6, 3 * m).T
    return 0.5 * (S + S.T)


def pixel_residuals(
    T_c_w: np.ndarray, p_w: np.ndarray, obs: Observations, cam: StereoIntrinsics
) -> np.ndarray:
    """(n, 3) predicted minus observed (u, v, right u) of each observation (px), not
    whitened by `obs.sqrt_info`; NaN where the observation has no value (a mono one's right
    u)."""
    plain = Observations(obs.pose_idx, obs.lm_idx, obs.uvr)
    r, valid = _project(T_c_w, p_w, plain, cam)[3:]
    return np.where(valid, r, np.nan)


def reprojection_errors(
    T_c_w: np.ndarray, p_w: np.ndarray, obs: Observations, cam: StereoIntrinsics
) -> np.ndarray:
    """(n,) norm of each observation's residual (px), mono observations on (u, v) only
    (whitened by `obs.sqrt_info` when it is given)."""
    return np.linalg.norm(_project(T_c_w, p_w, obs, cam)[3], axis=1)

