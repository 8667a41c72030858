"""Sim(3) similarities on plain numpy arrays (monocular pose graphs carry scale).

Convention: a similarity is a float64 4x4 matrix ``S_a_b = [[s R, t], [0, 1]]`` that maps
points of frame b into frame a, ``p_in_a = s R p_in_b + t`` (the g2o/ORB-SLAM ``Sim3`` map);
batched functions take ``(N, 4, 4)``. Composition and inversion are those of 4x4 matrices.
A rigid pose ``T_a_b`` is the similarity with s = 1.

gtsam's ``Similarity3`` stores ``[[R, t/s], [0, 1/s]]``, which is ``S_a_b / s``: the same
projective map, so products and inverses agree; `fabslam`'s tangent order is gtsam's
``(w, u, lambda)``: rotation vector (rad), translation part, log-scale last, with
``Exp(xi) = expm([[hat(w) + lambda I, u], [0, 0]])`` (= s times gtsam's ``Expmap``; computed
in closed form but for the translation's integral, which is a 16-node quadrature).
Perturbations are on the right, ``S * Exp(xi)``, as gtsam's ``retract``.
"""

from __future__ import annotations

import numpy as np

from fabslam.core.errors import GraphError
from fabslam.core.geometry import is_rotation, make_pose, so3_exp, so3_log

#: Tangent dimension of Sim(3): rotation (3), translation (3), log-scale (1).
SIM3_DIM = 7


def make_sim(R: np.ndarray, t: np.ndarray, s: np.ndarray | float) -> np.ndarray:
    """Similarities (..., 4, 4) from rotations (..., 3, 3), translations (..., 3), scales (...,)."""
    T = make_pose(R, t)
    s = np.asarray(s, dtype=np.float64)
    T[..., :3, :3] *= s[..., None, None]
    return T


def sim_from_pose(T_a_b: np.ndarray, s: np.ndarray | float = 1.0) -> np.ndarray:
    """Rigid poses (..., 4, 4) with scales (...,) as similarities [[s R, t], [0, 1]]."""
    T = np.asarray(T_a_b, dtype=np.float64)
    return make_sim(T[..., :3, :3], T[..., :3, 3], np.broadcast_to(s, T.shape[:-2]))


def sim_scale(S: np.ndarray) -> np.ndarray:
    """Scales (...,) of similarities (..., 4, 4): the cube root of det(s R)."""
    return np.cbrt(np.linalg.det(np.asarray(S, dtype=np.float64)[..., :3, :3]))


def sim_parts(S: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rotation (..., 3, 3), translation (..., 3) and scale (...,) of similarities."""
    S = np.asarray(S, dtype=np.float64)
    s = sim_scale(S)
    return S[..., :3, :3] / s[..., None, None], S[..., :3, 3].copy(), s


def sim_rigid(S: np.ndarray) -> np.ndarray:
    """The rigid part [[R, t], [0, 1]] of similarities (..., 4, 4): the scale dropped, the
    translation kept (the pose of frame b in frame a; b's own unit length is what s says)."""
    R, t, _ = sim_parts(S)
    return make_pose(R, t)


def sim_inverse(S: np.ndarray) -> np.ndarray:
    """Inverse similarities: S_b_a from S_a_b, (..., 4, 4)."""
    R, t, s = sim_parts(S)
    Rt = np.swapaxes(R, -1, -2)
    inv_s = 1.0 / s
    return make_sim(Rt, -inv_s[..., None] * np.einsum("...ij,...j->...i", Rt, t), inv_s)


def is_similarity(S: np.ndarray) -> bool:
    """True if every (..., 4, 4) matrix is a finite similarity with positive scale."""
    S = np.asarray(S, dtype=np.float64)
    if S.shape[-2:] != (4, 4) or not np.isfinite(S).all():
        return False
    if not np.allclose(S[..., 3, :], [0.0, 0.0, 0.0, 1.0]):
        return False
    s = sim_scale(S)
    if not np.all(s > 0):
        return False
    return is_rotation(S[..., :3, :3] / s[..., None, None])


def check_similarities(S: np.ndarray, what: str) -> np.ndarray:
    """(..., 4, 4) similarities as float64.

    Raises:
        GraphError: naming `what`, when one is not a finite similarity with positive scale.
    """
    S = np.asarray(S, dtype=np.float64)
    if S.shape[-2:] != (4, 4) or not is_similarity(S):
        raise GraphError(f"{what}: expected finite 4x4 similarities [[s R, t], [0, 1]] with "
                         f"s > 0, found shape {S.shape}")
    return S


# Gauss-Legendre nodes and weights on [0, 1] for W = int_0^1 exp(tau lambda) Exp(tau w) dtau,
# the integrand an entire function: 16 nodes are exact to rounding (~1e-15) for
# |lambda| + |w| up to ~10 (a scale ratio of e^7 with a half-turn), far beyond closures.
_GL_X, _GL_W = np.polynomial.legendre.leggauss(16)
_GL_T, _GL_W = 0.5 * (_GL_X + 1.0), 0.5 * _GL_W


def _translation_map(w: np.ndarray, lam: np.ndarray) -> np.ndarray:
    """(n, 3, 3) matrices W with t = W u in Exp((w, u, lambda)); w (n, 3), lam (n,)."""
    R = so3_exp(_GL_T[None, :, None] * w[:, None, :])  # (n, k, 3, 3)
    weight = _GL_W[None, :] * np.exp(_GL_T[None, :] * lam[:, None])
    return np.einsum("nk,nkij->nij", weight, R)


def sim_exp(xi: np.ndarray) -> np.ndarray:
    """Exponential of tangent vectors (..., 7) ``(w, u, lambda)`` -> similarities (..., 4, 4):
    rotation Exp(w), scale e^lambda, translation W u (`_translation_map`)."""
    xi = np.asarray(xi, dtype=np.float64)
    flat = xi.reshape(-1, SIM3_DIM)
    w, u, lam = flat[:, :3], flat[:, 3:6], flat[:, 6]
    t = np.einsum("nij,nj->ni", _translation_map(w, lam), u)
    out = make_sim(so3_exp(w), t, np.exp(lam))
    return out.reshape(xi.shape[:-1] + (4, 4))


def sim_log(S: np.ndarray) -> np.ndarray:
    """Logarithm of similarities (..., 4, 4) -> tangent vectors (..., 7), inverse of `sim_exp`
    (rotation angles below pi)."""
    R, t, s = sim_parts(S)
    shape = s.shape
    w = so3_log(R).reshape(-1, 3)
    lam = np.log(s).reshape(-1)
    u = np.linalg.solve(_translation_map(w, lam), t.reshape(-1, 3)[..., None])[..., 0]
    return np.concatenate([w, u, lam[:, None]], -1).reshape(shape + (SIM3_DIM,))


def similarity_fit(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Least-squares similarities dst ~ s R src + t of batches of point sets (Umeyama 1991),
    batched over RANSAC hypotheses; no degeneracy checks (a degenerate sample gives a
    meaningless hypothesis that its inlier count then discards).

    Args:
        src: (H, n, 3) or (n, 3) points in frame b.
        dst: same shape, the corresponding points in frame a.

    Returns:
        (H, 4, 4) or (4, 4) similarities S_a_b.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    single = src.ndim == 2
    if single:
        src, dst = src[None], dst[None]
    ms, md = src.mean(1, keepdims=True), dst.mean(1, keepdims=True)
    sc, dc = src - ms, dst - md
    cov = np.einsum("hni,hnj->hij", dc, sc) / src.shape[1]
    U, d, Vt = np.linalg.svd(cov)
    sign = np.sign(np.linalg.det(U) * np.linalg.det(Vt))
    D = np.ones((len(src), 3))
    D[:, 2] = np.where(sign < 0, -1.0, 1.0)
    R = np.einsum("hij,hj,hjk->hik", U, D, Vt)
    var = np.maximum(np.mean(np.sum(sc**2, -1), -1), 1e-300)
    s = np.sum(d * D, -1) / var
    t = md[:, 0] - s[:, None] * np.einsum("hij,hj->hi", R, ms[:, 0])
    out = make_sim(R, t, s)
    return out[0] if single else out


def sim_transform(S_a_b: np.ndarray, p_in_b: np.ndarray) -> np.ndarray:
    """Points (N, 3) of frame b mapped into frame a by one similarity (4, 4)."""
    S = np.asarray(S_a_b, dtype=np.float64)
    return np.asarray(p_in_b, dtype=np.float64) @ S[:3, :3].T + S[:3, 3]

