"""Linear-algebra bounds of a transport matrix ``A`` (``y = A x``, x the voxel albedos or
occupancies): what any reconstruction can recover.

- **mutual coherence** ``max_{i != j} |a_i . a_j| / (|a_i| |a_j|)`` (lower is better for
  localisation; 1 when two voxels are indistinguishable);
- **MSE** of the least-squares albedo estimate under white Gaussian noise of variance
  ``sigma^2``: ``sigma^2 trace((A^T A)^-1) = sigma^2 sum_i 1 / s_i^2`` over the singular
  values ``s_i`` (computed from the SVD, never an explicit inverse);
- **MI** between a Gaussian albedo prior of variance ``sigma_x^2`` and the measurements:
  ``1/2 log det(sigma_x^2 A^T A + sigma^2 I) / det(sigma^2 I)
  = 1/2 sum_i log(1 + sigma_x^2 s_i^2 / sigma^2)``.

Rank deficiency (duplicated columns, voxels no path reaches) has a documented answer:
the MSE is infinite and the numerical rank is reported (with, beside it, the MSE
truncated to the singular values above the rank threshold ``s_max * max(m, n) * eps``);
MI is finite (a null direction carries no information). Nothing returns NaN.

Matrices too tall to hold go through :class:`TallSVD` (block-wise QR) and
:func:`singular_value_bounds`.
"""

import warnings
from dataclasses import dataclass

import numpy as np

from ..errors import InputError

__all__ = ["Spectrum", "spectrum", "mutual_coherence", "mse_bound", "mutual_information",
           "matched_filter_localize", "equalize_rows", "TallSVD", "singular_value_bounds"]


def _dense(A):
    if hasattr(A, "toarray"):
        A = A.toarray()
    A = np.asarray(A)
    if A.ndim != 2:
        raise InputError("A", f"expected a 2D matrix, found shape {A.shape}")
    if not np.all(np.isfinite(A)):
        raise InputError("A", "expected finite entries, found NaN/inf")
    return A.astype(np.float64, copy=False)


@dataclass(frozen=True)
class Spectrum:
    """Singular values of ``A`` and what follows from them.

    Attributes
    ----------
    singular_values : (min(m, n),) float
        Descending.
    rank : int
        Numerical rank: singular values above ``threshold``.
    threshold : float
        ``s_max * max(m, n) * eps(float64)``.
    condition_number : float
        ``s_max / s_min`` over all n columns; ``inf`` when rank-deficient.
    zero_columns : int
        Columns of A that are all zero (voxels no path reaches).
    n_columns : int
    """

    singular_values: np.ndarray
    rank: int
    threshold: float
    condition_number: float
    zero_columns: int
    n_columns: int

    @property
    def full_rank(self):
        return self.rank == self.n_columns


def spectrum(A):
    """Singular values, numerical rank and condition number of ``A`` (dense SVD).

    Parameters
    ----------
    A : (m, n) array or scipy.sparse matrix

    Returns
    -------
    spec : Spectrum
    """
    A = _dense(A)
    m, n = A.shape
    s = np.linalg.svd(A, compute_uv=False) if A.size else np.zeros(0)
    smax = float(s[0]) if s.size else 0.0
    thr = smax * max(m, n) * np.finfo(np.float64).eps
    rank = int(np.count_nonzero(s > thr))
    zero_cols = int(np.count_nonzero(~np.any(A != 0, axis=0)))
    if rank < n:
        cond = np.inf
    else:
        cond = smax / float(s[-1])
    return Spectrum(singular_values=s, rank=rank, threshold=thr, condition_number=cond,
                    zero_columns=zero_cols, n_columns=n)


def mutual_coherence(A):
    """Largest normalised inner product between two different columns of ``A``.

    All-zero columns are left out (with a warning): they have no direction.

    Returns
    -------
    mu : float
        In [0, 1]; 1 when two columns are parallel. 0 for fewer than two columns.
    """
    A = _dense(A)
    norms = np.linalg.norm(A, axis=0)
    keep = norms > 0
    if np.count_nonzero(~keep):
        warnings.warn(f"mutual_coherence: {np.count_nonzero(~keep)} all-zero columns "
                      f"(voxels no path reaches) left out", RuntimeWarning, stacklevel=2)
    U = A[:, keep] / norms[keep]
    if U.shape[1] < 2:
        return 0.0
    G = np.abs(U.T @ U)
    np.fill_diagonal(G, 0.0)
    return float(min(G.max(), 1.0))


def mse_bound(A, sigma, truncate=False):
    """Per-voxel MSE of the least-squares albedo estimate, ``sigma^2 tr((A^T A)^-1) / n``.

    Parameters
    ----------
    A : (m, n) array
    sigma : float
        Noise standard deviation.
    truncate : bool
        For a rank-deficient A, sum only over the singular values above the rank
        threshold (the MSE of the recoverable part) instead of returning ``inf``.

    Returns
    -------
    mse : float
        ``inf`` (with a warning) when A is rank-deficient and ``truncate`` is False.
    spec : Spectrum
    """
    if not (np.isfinite(sigma) and sigma >= 0):
        raise InputError("sigma", f"expected a noise level >= 0, found {sigma}")
    spec = spectrum(A)
    s = spec.singular_values[:spec.rank]
    if spec.rank < spec.n_columns and not truncate:
        warnings.warn(f"mse_bound: A has numerical rank {spec.rank} < {spec.n_columns} "
                      f"columns ({spec.zero_columns} all-zero): the MSE is infinite",
                      RuntimeWarning, stacklevel=2)
        return np.inf, spec
    n = max(spec.rank if truncate else spec.n_columns, 1)
    return float(sigma ** 2 * np.sum(1.0 / s ** 2) / n), spec


def mutual_information(A, sigma, sigma_x=1.0):
    """``1/2 log det(sigma_x^2 A^T A + sigma^2 I) / det(sigma^2 I)``, nats.

    Computed from the singular values (``slogdet`` of the Gram matrix would give the
    same); finite for any A: a null direction contributes 0.
    """
    if not (np.isfinite(sigma) and sigma > 0):
        raise InputError("sigma", f"expected a noise level > 0, found {sigma}")
    s = spectrum(A).singular_values
    return float(0.5 * np.sum(np.log1p((sigma_x * s / sigma) ** 2)))


def matched_filter_localize(A, y):
    """Index of the column that best explains ``y`` (normalised matched filter).

    Parameters
    ----------
    A : (m, n) array
    y : (m,) or (m, R) array
        One or R measurement vectors.

    Returns
    -------
    index : int or (R,) int
        ``argmax_i a_i . y / |a_i|`` (all-zero columns never win).
    """
    A = _dense(A)
    norms = np.linalg.norm(A, axis=0)
    score = (A.T @ np.asarray(y, float))
    score = np.where((norms > 0).reshape((-1,) + (1,) * (score.ndim - 1)),
                     score / np.where(norms > 0, norms, 1.0).reshape(
                         (-1,) + (1,) * (score.ndim - 1)), -np.inf)
    return np.argmax(score, axis=0)


def equalize_rows(A, n_rows):
    """Repeat the rows of ``A`` to ``n_rows`` (the paper's fair comparison of setups).

    Repeating a measurement ``r`` times is the same as measuring ``r`` times longer. When
    ``n_rows`` is not a multiple of the number of rows, the last copy is partial.
    """
    A = _dense(A)
    m = A.shape[0]
    if m == 0 or n_rows < m:
        raise InputError("n_rows", f"expected at least {m} rows, found {n_rows}")
    reps = int(np.ceil(n_rows / m))
    return np.tile(A, (reps, 1))[:n_rows]


class TallSVD:
    """Singular values of a tall matrix given block by block of rows.

    ``A = [A_1; A_2; ...]`` is reduced to the triangular factor ``R`` of its QR
    decomposition (``A^T A = R^T R``), a few blocks at a time, so that a matrix of
    millions of rows never exists at once and no Gram matrix squares its condition number:
    the singular values of ``R`` are those of ``A`` to working precision.

    Parameters
    ----------
    n : int
        Columns.
    """

    def __init__(self, n):
        self.n = int(n)
        self.rows = 0
        self._r = np.zeros((0, self.n))
        self._pending = []
        self._pending_rows = 0

    def add(self, block):
        """Append rows: (m_i, n) dense array or scipy.sparse matrix."""
        block = block.toarray() if hasattr(block, "toarray") else np.asarray(block, float)
        if block.ndim != 2 or block.shape[1] != self.n:
            raise InputError("block", f"expected (rows, {self.n}), found {block.shape}")
        self.rows += block.shape[0]
        self._pending.append(block)
        self._pending_rows += block.shape[0]
        if self._pending_rows >= 4 * self.n:
            self._reduce()

    def _reduce(self):
        if self._pending:
            stacked = np.vstack([self._r, *self._pending])
            self._r = np.linalg.qr(stacked, mode="r")
            self._pending, self._pending_rows = [], 0

    @property
    def r(self):
        """(min(rows, n), n) float: the triangular factor."""
        self._reduce()
        return self._r

    def singular_values(self):
        """(min(rows, n),) float, descending."""
        r = self.r
        return np.linalg.svd(r, compute_uv=False) if r.size else np.zeros(0)


def singular_value_bounds(s, rows, n, sigma, sigma_x=None):
    """Rank, condition number, per-voxel MSE and MI from the singular values of ``A``.

    Parameters
    ----------
    s : (k,) float
        Singular values of the (m, n) matrix A (any order; k <= n).
    rows : int
        m, for the rank threshold ``s_max * max(m, n) * eps`` (that of :func:`spectrum`).
    n : int
        Columns.
    sigma : float
        Noise standard deviation of one measurement.
    sigma_x : float, optional
        Prior standard deviation for the MI (default: no MI).

    Returns
    -------
    bounds : dict
        ``rank``, ``condition_number`` (``None`` when rank-deficient: infinite),
        ``mse`` (``None`` when rank-deficient: infinite), ``mse_truncated`` (over the
        ``rank`` recoverable directions) and, with ``sigma_x``, ``mi_nats``.
    """
    s = np.sort(np.asarray(s, float))[::-1]
    smax = float(s[0]) if s.size else 0.0
    thr = smax * max(rows, n) * np.finfo(np.float64).eps
    good = s[s > thr]
    rank = int(good.size)
    trunc = float(sigma ** 2 * np.sum(1.0 / good ** 2) / max(rank, 1))
    out = {"rank": rank, "voxels": int(n), "mse": trunc if rank == n else None,
           "mse_truncated": trunc,
           "condition_number": float(smax / s[-1]) if rank == n else None}
    if sigma_x is not None:
        out["mi_nats"] = float(0.5 * np.sum(np.log1p((sigma_x * s / sigma) ** 2)))
    return out
