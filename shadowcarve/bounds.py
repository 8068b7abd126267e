"""Performance bounds of indirect imaging: the linear-systems analysis of the second paper.

A known volume is voxelised; the transport matrix ``A`` maps voxel albedos (or
occupancies) to time-resolved measurements, ``y = A x``. Its spectrum bounds what any
reconstruction can recover:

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

Transport matrices: :func:`three_bounce_matrix` (laser -> virtual source on the wall ->
voxel -> virtual detector on the wall -> sensor, 1/r^2 falloffs on the two hidden legs)
and the two-bounce shadow operator of :mod:`shadowcarve.backproject`
(``ShadowOperator.to_sparse()``). Time jitter is Gaussian with the sensor's standard
deviation, so each column is a sum of Gaussians at the path times.
"""

import warnings
from dataclasses import dataclass

import numpy as np

from .errors import InputError
from .geometry import SPEED_OF_LIGHT

__all__ = ["SENSORS", "Spectrum", "spectrum", "mutual_coherence", "mse_bound",
           "mutual_information", "matched_filter_localize", "three_bounce_matrix",
           "equalize_rows", "spectrum_task", "localization_task", "photometric_task"]

#: Sensor presets: Gaussian time-jitter standard deviation, seconds (the paper's streak
#: camera, SPAD, ICCD and PMD).
SENSORS = {"streak": 2e-12, "spad": 50e-12, "iccd": 200e-12, "pmd": 1000e-12}


def _dense(A):
    if hasattr(A, "toarray"):
        A = A.toarray()
    A = np.asarray(A)
    if A.ndim != 2:
        raise InputError(f"A: expected a 2D matrix, found shape {A.shape}")
    if not np.all(np.isfinite(A)):
        raise InputError("A: expected finite entries, found NaN/inf")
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
        raise InputError(f"sigma: expected a noise level >= 0, found {sigma}")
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
        raise InputError(f"sigma: expected a noise level > 0, found {sigma}")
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
        raise InputError(f"n_rows: expected at least {m} rows, found {n_rows}")
    reps = int(np.ceil(n_rows / m))
    return np.tile(A, (reps, 1))[:n_rows]


def three_bounce_matrix(voxels, sources, detectors, laser, camera, jitter, bin_width=None):
    """Transient transport matrix of the relay-wall (three-bounce) setup.

    Path: laser -> virtual source s' -> voxel x -> virtual detector d' -> camera, time
    ``(|L - s'| + |s' - x| + |x - d'| + |d' - C|) / c``, amplitude
    ``1 / (|s' - x|^2 |x - d'|^2)``, spread by a Gaussian of standard deviation
    ``jitter`` integrated over each bin.

    Parameters
    ----------
    voxels : (n, 3) float
        Voxel centres, metres.
    sources, detectors : (P, 3), (Q, 3) float
        Virtual sources and detectors on the wall (any shape), metres.
    laser, camera : (3,) float
    jitter : float
        Seconds (standard deviation).
    bin_width : float, optional
        Seconds; default ``jitter / 2``.

    Returns
    -------
    A : (M, n) float
        For each pair (p, q) in order, the bins of that pair's own time window (its path
        times +- 5 jitter); rows that no voxel reaches are dropped.
    """
    from scipy.special import ndtr
    vox = np.asarray(voxels, float)
    src = np.asarray(sources, float)
    det = np.asarray(detectors, float)
    if not jitter > 0:
        raise InputError(f"jitter: expected seconds > 0, found {jitter}")
    bw = jitter / 2 if bin_width is None else float(bin_width)
    d_sx = np.linalg.norm(src[:, None, :] - vox[None], axis=2)            # (P, n)
    d_xd = np.linalg.norm(vox[None] - det[:, None, :], axis=2)            # (Q, n)
    if np.any(d_sx == 0) or np.any(d_xd == 0):
        raise InputError("voxels: a voxel centre coincides with a source or detector")
    first = np.linalg.norm(src - np.asarray(laser, float), axis=1)
    last = np.linalg.norm(det - np.asarray(camera, float), axis=1)
    blocks = []
    for p in range(len(src)):
        for q in range(len(det)):
            t = (first[p] + d_sx[p] + d_xd[q] + last[q]) / SPEED_OF_LIGHT     # (n,)
            amp = 1.0 / (d_sx[p] ** 2 * d_xd[q] ** 2)
            t0 = np.floor((t.min() - 5 * jitter) / bw) * bw
            n_bins = int(np.ceil((t.max() + 5 * jitter - t0) / bw))
            edges = t0 + bw * np.arange(n_bins + 1)
            block = amp[None, :] * np.diff(ndtr((edges[:, None] - t[None, :]) / jitter),
                                           axis=0)
            blocks.append(block[np.any(block > 1e-12 * block.max(), axis=1)])
    return np.vstack(blocks)


def _relay_setup(sensor, n_detectors, seed, grid, side, distance, wall):
    """Jitter, voxel centres of a ``grid^3`` cube of ``side`` metres ``distance`` from the
    wall (z = 0), and ``n_detectors`` virtual detectors at random on the ``wall`` x
    ``wall`` square."""
    jitter = SENSORS[sensor] if isinstance(sensor, str) else float(sensor)
    rng = np.random.default_rng(seed)
    axis = (np.arange(grid) + 0.5) / grid * side - side / 2
    vox = np.stack(np.meshgrid(axis, axis, axis + distance, indexing="ij"), -1).reshape(-1, 3)
    det = np.column_stack([rng.uniform(-wall / 2, wall / 2, (n_detectors, 2)),
                           np.zeros(n_detectors)])
    return jitter, vox, det


def spectrum_task(sensor, n_detectors, seed, grid=6, n_rows=80_000, side=0.5, distance=1.5,
                  wall=1.0, n_values=50):
    """One run of the paper's Fig. 2: coherence and singular values of ``A``.

    The known volume is a cube of ``side`` metres, ``distance`` metres from a square
    ``wall`` x ``wall`` relay wall (z = 0), voxelised into ``grid^3`` voxels; one virtual
    source at the wall centre and ``n_detectors`` virtual detectors placed uniformly at
    random on the wall; laser and camera 1 m behind the wall. Rows are equalised to
    ``n_rows`` by repetition.

    Parameters
    ----------
    sensor : str or float
        A key of :data:`SENSORS` or a jitter in seconds.
    n_detectors : int
    seed : int

    Returns
    -------
    result : dict
        ``coherence``, ``condition_number`` (``None`` when infinite), ``rank``,
        ``rows``, ``singular_values`` (the largest ``n_values``, divided by the largest).
    """
    jitter, vox, det = _relay_setup(sensor, n_detectors, seed, grid, side, distance, wall)
    A = three_bounce_matrix(vox, [[0.0, 0.0, 0.0]], det, [0.0, 0.0, -1.0],
                            [0.1, 0.0, -1.0], jitter)
    if A.shape[0] < n_rows:
        A = equalize_rows(A, n_rows)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        spec = spectrum(A)
        mu = mutual_coherence(A)
    s = spec.singular_values
    return {"sensor": sensor, "jitter_s": jitter, "n_detectors": int(n_detectors),
            "seed": int(seed), "rows": int(A.shape[0]), "voxels": int(A.shape[1]),
            "coherence": mu, "rank": spec.rank,
            "condition_number": None if not np.isfinite(spec.condition_number)
            else float(spec.condition_number),
            "singular_values": (s[:n_values] / s[0]).tolist() if s.size and s[0] > 0
            else []}


def localization_task(sensor, n_detectors, snr_db, seed, realizations=200, n_rows=80_000,
                      wall=1.0, distance=1.5, half_width=10, step=None):
    """One run of the paper's Fig. 3: localisation error of a point scatterer.

    ``n_detectors`` virtual detectors at random on a ``wall`` x ``wall`` relay wall
    (z = 0), one virtual source at its centre, the point at ``(0, 0, distance)``. The
    candidate positions are a cube of ``(2 half_width + 1)^3`` points around it with
    spacing ``step`` (default: c * jitter / 400, so the cube spans +- c * jitter / 40,
    the scale of the paper's figures). Picks on the cube's faces mean the volume of
    confusion is larger than the cube: ``saturated`` reports their fraction, and the
    error is then a lower bound. Each realisation adds white Gaussian noise to the point's response and
    picks the candidate with the largest normalised matched filter; the error is the RMS
    distance of the picks to the true point (the "volume of confusion").

    SNR is the peak of the point's response over the noise standard deviation of one
    measurement; equalising the rows to ``n_rows`` by repetition is the same as dividing
    the noise by ``sqrt(n_rows / rows)`` (the mean of repeated measurements is sufficient),
    which is what is done.

    Returns
    -------
    result : dict
        ``error_m``, ``rows``, ``step_m``, and the arguments.
    """
    jitter = SENSORS[sensor] if isinstance(sensor, str) else float(sensor)
    rng = np.random.default_rng(seed)
    step = SPEED_OF_LIGHT * jitter / 400 if step is None else float(step)
    offsets = np.arange(-half_width, half_width + 1) * step
    grid = np.stack(np.meshgrid(offsets, offsets, offsets, indexing="ij"), -1).reshape(-1, 3)
    true = np.array([0.0, 0.0, distance])
    cand = true + grid
    centre = len(cand) // 2
    det = np.column_stack([rng.uniform(-wall / 2, wall / 2, (n_detectors, 2)),
                           np.zeros(n_detectors)])
    A = three_bounce_matrix(cand, [[0.0, 0.0, 0.0]], det, [0.0, 0.0, -1.0],
                            [0.1, 0.0, -1.0], jitter)
    a = A[:, centre]
    reps = max(n_rows / A.shape[0], 1.0)
    sigma = a.max() / 10 ** (snr_db / 20) / np.sqrt(reps)
    y = a[:, None] + sigma * rng.standard_normal((A.shape[0], int(realizations)))
    picks = matched_filter_localize(A, y)
    err = np.sqrt(np.mean(np.sum(grid[picks] ** 2, axis=1)))
    on_face = np.any(np.abs(grid[picks]) >= half_width * step * (1 - 1e-9), axis=1)
    return {"sensor": sensor, "jitter_s": jitter, "n_detectors": int(n_detectors),
            "snr_db": float(snr_db), "seed": int(seed), "rows": int(A.shape[0]),
            "equalized_rows": int(max(n_rows, A.shape[0])), "step_m": step,
            "error_m": float(err), "grid_half_width_m": float(half_width * step),
            "saturated": float(np.mean(on_face))}


def photometric_task(sensor, n_detectors, seed, grid=12, snr=10.0, n_rows=80_000, side=0.5,
                     distance=1.5, wall=1.0):
    """One run of the paper's Fig. 4: per-voxel MSE of least-squares albedos.

    A ``grid^3`` volume (``side`` metres, ``distance`` from the wall), one virtual source
    at the wall centre and ``n_detectors`` at random on it. With white noise, the
    pseudo-inverse estimate ``x_hat = A^+ y`` is unbiased and its error does not depend
    on the albedos, so its expected per-voxel MSE is exactly ``sigma^2 tr((A^T A)^-1) / n``
    (the mean over the paper's 100 realisations of ``x ~ U[0, 1]`` estimates the same
    number); it is computed from the eigenvalues of the Gram matrix, accumulated detector by
    detector. ``sigma`` is the mean measurement of ``x = 0.5`` over ``snr``; equalising to
    ``n_rows`` rows divides the noise variance by ``n_rows / rows``.

    Returns
    -------
    result : dict
        ``mse`` (``None`` when A is rank-deficient: infinite), ``rank``, ``rows``,
        ``mse_truncated`` (over the recoverable part) and the arguments.
    """
    jitter, vox, det = _relay_setup(sensor, n_detectors, seed, grid, side, distance, wall)
    n = len(vox)
    gram = np.zeros((n, n))
    rows = 0
    signal = 0.0
    for q in range(n_detectors):
        A = three_bounce_matrix(vox, [[0.0, 0.0, 0.0]], det[q:q + 1], [0.0, 0.0, -1.0],
                                [0.1, 0.0, -1.0], jitter)
        gram += A.T @ A
        rows += A.shape[0]
        signal += 0.5 * A.sum()
    sigma = signal / rows / snr
    reps = max(n_rows / rows, 1.0)
    lam = np.linalg.eigvalsh(gram) * reps
    lam_max = float(lam[-1])
    # the SVD rank threshold s_max * max(m, n) * eps, on eigenvalues s^2 of the Gram matrix
    thr = lam_max * (max(rows, n) * np.finfo(np.float64).eps) ** 2
    good = lam > thr
    rank = int(np.count_nonzero(good))
    trunc = float(sigma ** 2 * np.sum(1.0 / lam[good]) / max(rank, 1))
    return {"sensor": sensor, "jitter_s": jitter, "n_detectors": int(n_detectors),
            "seed": int(seed), "snr": float(snr), "rows": int(rows),
            "equalized_rows": int(max(rows, n_rows)), "voxels": n, "rank": rank,
            "mse": trunc if rank == n else None, "mse_truncated": trunc,
            "condition_number": float(np.sqrt(lam_max / lam[0])) if rank == n else None}
