"""The one positive-definiteness check, and the information-matrix validation built on it.

Every information matrix (VO odometry edges, loop verifications, pose-graph edges, g2o files)
and every covariance the PCM test inverts is judged here, with one definition: a symmetric
matrix is positive definite when its smallest eigenvalue is above ``rtol`` times its largest
absolute entry.
"""

from __future__ import annotations

import numpy as np

from fabslam.core.errors import FabslamError

# Relative tolerance for matrices the optimiser factorises (pose-graph edges, g2o files): a
# smallest eigenvalue below 1e-12 of the largest entry leaves float64 Cholesky (gtsam's noise
# models) with no correct digit (condition number 1e12 x machine epsilon 2.2e-16 ~ 1e-4, and
# the whitened errors are products of several such factors).
PD_RTOL = 1e-12
# Strictly positive, for records that carry a deliberately tiny eigenvalue: a monocular loop
# verification's information along its unobservable translation direction is 1e-6 against
# entries of ~6e8 (a ratio of ~1.6e-15, measured on tests/test_verify.py's scenes), which is
# positive definite but far below PD_RTOL.
STRICT = 0.0
# Relative asymmetry (largest |A - A^T| over the largest |A|) accepted before symmetrising:
# informations are built symmetric (0.5 (S + S^T)) or read from files that store one triangle,
# so anything above rounding is a bug or a corrupt file.
SYMMETRY_RTOL = 1e-9


def not_positive_definite(
    info: np.ndarray, rtol: float = PD_RTOL
) -> tuple[np.ndarray, np.ndarray]:
    """Which of (M, d, d) symmetric finite matrices are not positive definite.

    A matrix fails when its smallest eigenvalue is not above ``rtol`` times its largest
    absolute entry. One batched Cholesky factorisation of ``info - rtol * scale * I``
    decides the common case where all pass (several times faster than eigenvalues, which
    matters for benchmark files with thousands of edges); eigenvalues are computed only when
    it fails, to decide and to name the offenders.

    Args:
        info: (M, d, d) symmetric matrices.
        rtol: relative tolerance (`PD_RTOL` for matrices the optimiser factorises,
            `STRICT` for a plain > 0).

    Returns:
        rows: (K,) indices of the failing matrices, increasing.
        eig_min: (K,) their smallest eigenvalues.
    """
    info = np.asarray(info, dtype=np.float64)
    if not len(info):
        return np.zeros(0, dtype=np.int64), np.zeros(0)
    scale = np.abs(info).max(axis=(1, 2))
    shifted = info - (rtol * scale)[:, None, None] * np.eye(info.shape[-1])
    try:
        np.linalg.cholesky(shifted)
        return np.zeros(0, dtype=np.int64), np.zeros(0)
    except np.linalg.LinAlgError:
        eig_min = np.linalg.eigvalsh(info)[:, 0]
        bad = np.flatnonzero(~(eig_min > rtol * scale))
        return bad, eig_min[bad]


def is_positive_definite(matrix: np.ndarray, rtol: float = PD_RTOL) -> bool:
    """Whether one symmetric (d, d) matrix is positive definite (see `not_positive_definite`)."""
    m = np.asarray(matrix, dtype=np.float64)
    if not np.all(np.isfinite(m)):
        return False
    return len(not_positive_definite(m[None], rtol)[0]) == 0


def check_information(
    info: np.ndarray,
    what: str,
    rtol: float = PD_RTOL,
    error: type[FabslamError] = FabslamError,
) -> np.ndarray:
    """Validate information matrices: finite, symmetric, positive definite.

    Args:
        info: one (d, d) matrix or a batch (M, d, d).
        what: the name in the message ("Edge 3"); a batch's messages add the failing row.
        rtol: positive-definiteness tolerance (`PD_RTOL` or `STRICT`).
        error: the `FabslamError` subclass raised.

    Returns:
        The matrices as float64, exactly symmetrised, in the shape given.

    Raises:
        error: naming the (first) offending matrix and the problem.
    """
    arr = np.asarray(info, dtype=np.float64)
    single = arr.ndim == 2
    batch = arr[None] if single else arr
    if batch.ndim != 3 or batch.shape[1] != batch.shape[2]:
        raise error(f"{what}: expected (M, d, d) matrices, found shape {arr.shape}")

    def name(k: int) -> str:
        return what if single else f"{what} {k}"

    bad = np.flatnonzero(~np.isfinite(batch).all(axis=(1, 2)))
    if len(bad):
        raise error(f"{name(int(bad[0]))}: non-finite entries")
    scale = np.abs(batch).max(axis=(1, 2), initial=0.0)
    asym = np.abs(batch - np.swapaxes(batch, 1, 2)).max(axis=(1, 2), initial=0.0)
    bad = np.flatnonzero(asym > SYMMETRY_RTOL * np.maximum(scale, 1e-300))
    if len(bad):
        raise error(f"{name(int(bad[0]))}: not symmetric")
    batch = 0.5 * (batch + np.swapaxes(batch, 1, 2))
    bad, eig_min = not_positive_definite(batch, rtol)
    if len(bad):
        k = int(bad[0])
        raise error(
            f"{name(k)}: not positive definite (smallest eigenvalue {eig_min[0]:.3g}, "
            f"largest entry {scale[k]:.3g})"
        )
    return batch[0] if single else batch
