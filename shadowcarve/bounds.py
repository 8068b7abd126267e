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
           "mutual_information", "TallSVD", "singular_value_bounds", "matched_filter_localize",
           "three_bounce_matrix", "equalize_rows", "place_detectors", "two_wall_geometry",
           "strided_patterns", "spectrum_task", "localization_task", "photometric_task",
           "two_bounce_task", "CLAIMS", "EXPERIMENTS", "experiment", "summarize", "assess"]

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


def _jitter(sensor):
    """Jitter (s) of a sensor preset name or a number of seconds."""
    if isinstance(sensor, str):
        if sensor not in SENSORS:
            raise InputError(f"sensor: expected one of {', '.join(SENSORS)} or a jitter in "
                             f"seconds, found '{sensor}'")
        return SENSORS[sensor]
    jitter = float(sensor)
    if not (np.isfinite(jitter) and jitter > 0):
        raise InputError(f"sensor: expected a jitter in seconds > 0, found {sensor}")
    return jitter


def place_detectors(n_detectors, rng, placement="random", wall=1.0, wall_points=None):
    """Virtual detectors on a relay wall.

    Parameters
    ----------
    n_detectors : int
    rng : numpy.random.Generator
    placement : {"random", "grid"}
        ``random``: uniform on the wall (or a random subset of ``wall_points``);
        ``grid``: the cell centres of a ``ceil(sqrt(n)) x ceil(n / ceil(sqrt(n)))`` grid
        on the ``wall`` x ``wall`` square (the first n in row-major order; exact for a
        square or rectangular n), or ``n`` points of ``wall_points`` evenly spaced in
        their order.
    wall : float
        Side of the square wall at z = 0 centred on the origin, metres.
    wall_points : (N, 3) float, optional
        Any wall shape, given as points (metres): detectors are taken from them.

    Returns
    -------
    detectors : (n_detectors, 3) float
    """
    n = int(n_detectors)
    if n < 1:
        raise InputError(f"n_detectors: expected >= 1, found {n_detectors}")
    if placement not in ("random", "grid"):
        raise InputError(f"placement: expected 'random' or 'grid', found '{placement}'")
    if wall_points is not None:
        pts = np.asarray(wall_points, float)
        if pts.ndim != 2 or pts.shape[1] != 3 or not np.all(np.isfinite(pts)):
            raise InputError(f"wall_points: expected finite (N, 3) metres, found shape "
                             f"{pts.shape}")
        if n > len(pts):
            raise InputError(f"n_detectors: expected at most the {len(pts)} wall points, "
                             f"found {n}")
        if placement == "random":
            return pts[np.sort(rng.choice(len(pts), n, replace=False))]
        return pts[np.round(np.linspace(0, len(pts) - 1, n)).astype(int)]
    if placement == "random":
        return np.column_stack([rng.uniform(-wall / 2, wall / 2, (n, 2)), np.zeros(n)])
    nu = int(np.ceil(np.sqrt(n)))
    nv = int(np.ceil(n / nu))
    u = (np.arange(nu) + 0.5) / nu * wall - wall / 2
    v = (np.arange(nv) + 0.5) / nv * wall - wall / 2
    uu, vv = np.meshgrid(u, v, indexing="ij")
    return np.column_stack([uu.ravel(), vv.ravel(), np.zeros(uu.size)])[:n]


def _relay_setup(sensor, n_detectors, seed, grid, side, distance, wall, placement="random",
                 wall_points=None):
    """Jitter, voxel centres of a ``grid^3`` cube of ``side`` metres ``distance`` from the
    wall (z = 0) and the virtual detectors (:func:`place_detectors`)."""
    jitter = _jitter(sensor)
    rng = np.random.default_rng(seed)
    axis = (np.arange(grid) + 0.5) / grid * side - side / 2
    vox = np.stack(np.meshgrid(axis, axis, axis + distance, indexing="ij"), -1).reshape(-1, 3)
    det = place_detectors(n_detectors, rng, placement, wall, wall_points)
    return jitter, vox, det


_SOURCE = (0.0, 0.0, 0.0)
_LASER = (0.0, 0.0, -1.0)
_CAMERA = (0.1, 0.0, -1.0)


def spectrum_task(sensor, n_detectors, seed, grid=6, n_rows=80_000, side=0.5, distance=1.5,
                  wall=1.0, n_values=50, placement="random", wall_points=None,
                  source=_SOURCE):
    """One run of the paper's Fig. 2: coherence and singular values of ``A``.

    The known volume is a cube of ``side`` metres, ``distance`` metres from a square
    ``wall`` x ``wall`` relay wall (z = 0), voxelised into ``grid^3`` voxels; one virtual
    source at ``source`` (default the wall centre) and ``n_detectors`` virtual detectors
    placed by :func:`place_detectors`; laser and camera 1 m behind the wall. Rows are
    equalised to ``n_rows`` by repetition.

    Parameters
    ----------
    sensor : str or float
        A key of :data:`SENSORS` or a jitter in seconds.
    n_detectors : int
    seed : int
    placement : {"random", "grid"}
    wall_points : (N, 3) float, optional
        Any wall shape, as points to place the detectors on.
    source : (3,) float
        Virtual source, metres.

    Returns
    -------
    result : dict
        ``coherence``, ``condition_number`` (``None`` when infinite), ``rank``,
        ``rows``, ``singular_values`` (the largest ``n_values``, divided by the largest).
    """
    jitter, vox, det = _relay_setup(sensor, n_detectors, seed, grid, side, distance, wall,
                                    placement, wall_points)
    A = three_bounce_matrix(vox, [source], det, _LASER, _CAMERA, jitter)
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
                      wall=1.0, distance=1.5, half_width=10, step=None, placement="random",
                      wall_points=None, source=_SOURCE):
    """One run of the paper's Fig. 3: localisation error of a point scatterer.

    ``n_detectors`` virtual detectors on a ``wall`` x ``wall`` relay wall (z = 0), placed
    by :func:`place_detectors`, one virtual source at ``source`` (default the wall
    centre), the point at ``(0, 0, distance)``. The
    candidate positions are a cube of ``(2 half_width + 1)^3`` points around it with
    spacing ``step`` (default: c * jitter / 400, so the cube spans +- c * jitter / 40,
    the scale of the paper's figures). Picks on the cube's faces mean the volume of
    confusion is larger than the cube: ``saturated`` reports their fraction, and the
    error is then a lower bound. Each realisation adds white Gaussian noise to the
    point's response and picks the candidate with the largest normalised matched filter;
    the error is the RMS distance of the picks to the true point (the "volume of
    confusion").

    SNR is the peak of the point's response over the noise standard deviation of one
    measurement; equalising the rows to ``n_rows`` by repetition is the same as dividing
    the noise by ``sqrt(n_rows / rows)`` (the mean of repeated measurements is sufficient),
    which is what is done.

    Returns
    -------
    result : dict
        ``error_m``, ``rows``, ``step_m``, and the arguments.
    """
    jitter = _jitter(sensor)
    rng = np.random.default_rng(seed)
    step = SPEED_OF_LIGHT * jitter / 400 if step is None else float(step)
    offsets = np.arange(-half_width, half_width + 1) * step
    grid = np.stack(np.meshgrid(offsets, offsets, offsets, indexing="ij"), -1).reshape(-1, 3)
    true = np.array([0.0, 0.0, distance])
    cand = true + grid
    centre = len(cand) // 2
    det = place_detectors(n_detectors, rng, placement, wall, wall_points)
    A = three_bounce_matrix(cand, [source], det, _LASER, _CAMERA, jitter)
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
            raise InputError(f"block: expected (rows, {self.n}), found {block.shape}")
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


def photometric_task(sensor, n_detectors, seed, grid=12, snr=10.0, n_rows=80_000, side=0.5,
                     distance=1.5, wall=1.0, placement="random", wall_points=None,
                     source=_SOURCE):
    """One run of the paper's Fig. 4: per-voxel MSE of least-squares albedos.

    A ``grid^3`` volume (``side`` metres, ``distance`` from the wall), one virtual source
    at ``source`` (default the wall centre) and ``n_detectors`` placed on the wall by
    :func:`place_detectors`. With white noise, the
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
        ``mse_truncated`` (over the recoverable part), ``mi_nats`` (albedo prior of
        variance 1/12, the variance of U[0, 1]) and the arguments.
    """
    jitter, vox, det = _relay_setup(sensor, n_detectors, seed, grid, side, distance, wall,
                                    placement, wall_points)
    n = len(vox)
    svd = TallSVD(n)
    signal = 0.0
    for q in range(n_detectors):
        A = three_bounce_matrix(vox, [source], det[q:q + 1], _LASER, _CAMERA, jitter)
        svd.add(A)
        signal += 0.5 * A.sum()
    rows = svd.rows
    sigma = signal / rows / snr
    reps = max(n_rows / rows, 1.0)
    out = singular_value_bounds(svd.singular_values() * np.sqrt(reps), rows, n, sigma,
                                sigma_x=np.sqrt(1 / 12))
    return {"sensor": sensor, "jitter_s": jitter, "n_detectors": int(n_detectors),
            "seed": int(seed), "snr": float(snr), "rows": int(rows),
            "equalized_rows": int(max(rows, n_rows)), **out}


def two_wall_geometry(spots=(4, 3), detectors=(12, 8), gap=1.2,
                      laser_extent=((-0.4, 0.4), (-0.24, 0.24)),
                      detector_extent=((-0.5, 0.5), (-0.35, 0.35)),
                      laser_origin=(0.3, -1.5, 0.0), camera_origin=(-0.3, -1.5, 0.0)):
    """A two-wall shadow setup (the papers' layout, with fewer spots and detectors).

    Illumination wall at ``x = +gap/2`` with a ``spots`` grid, imaging wall at
    ``x = -gap/2`` with a ``detectors`` grid (points along y and z, first and last on the
    extents), metres.

    Returns
    -------
    geometry : Geometry
    """
    from .geometry import Geometry

    def wall(x, extent, grid):
        ys = np.linspace(*extent[0], grid[0]) if grid[0] > 1 else [np.mean(extent[0])]
        zs = np.linspace(*extent[1], grid[1]) if grid[1] > 1 else [np.mean(extent[1])]
        yy, zz = np.meshgrid(ys, zs, indexing="ij")
        return np.column_stack([np.full(yy.size, float(x)), yy.ravel(), zz.ravel()])

    return Geometry(laser_origin=np.asarray(laser_origin, float),
                    camera_origin=np.asarray(camera_origin, float),
                    laser_points=wall(gap / 2, laser_extent, spots),
                    detector_points=wall(-gap / 2, detector_extent, detectors),
                    detector_grid=tuple(int(v) for v in detectors))


def strided_patterns(n_spots, n_measurements):
    """(K, L) 0/1: spot l is on in measurement ``l mod K`` (K = L: one spot each)."""
    K, L = int(n_measurements), int(n_spots)
    if not 1 <= K <= L:
        raise InputError(f"n_measurements: expected 1 to {L} (the number of spots), "
                         f"found {n_measurements}")
    patterns = np.zeros((K, L), np.uint8)
    patterns[np.arange(L) % K, np.arange(L)] = 1
    return patterns


def two_bounce_task(sensor, n_measurements, seed, grid=8, snr=10.0, n_rows=80_000,
                    side=0.4, spots=(10, 6), detectors=(20, 14), geometry=None, center=None):
    """What the two-wall shadow setup can recover: the shadow operator's bounds.

    The transport matrix is the shadow operator ``A = P R`` of
    :mod:`shadowcarve.backproject` (the light a voxel blocks on each ray l -> s, spread by
    the sensor's Gaussian jitter at the ray's time of flight, with the ``1/|l - s|^2``
    radiance), on a ``grid^3`` cube of ``side`` metres centred between the walls, with the
    laser spots multiplexed into ``n_measurements`` strided patterns. ``sensor="intensity"``
    drops the time axis (one bin per transient). Rows are equalised to ``n_rows``.

    ``sigma`` is the mean of ``A 1`` (the light a full volume would block) over the rows
    it reaches, divided by ``snr``, so that setups compare at the same signal level.

    Parameters
    ----------
    sensor : str or float
        A key of :data:`SENSORS`, a jitter in seconds, or ``"intensity"``.
    n_measurements : int
        K, 1 (all spots on) to L (one spot per measurement).
    seed : int
        Unused (the setup is deterministic); kept for the sweep runner.
    geometry : Geometry, optional
        Your own setup (e.g. ``read_stack(path).geometry``); default
        :func:`two_wall_geometry` with ``spots`` and ``detectors``.
    center : (3,) float, optional
        Centre of the analysed cube, metres (default the geometry's volume centre, or the
        midpoint between the two walls' centroids).

    Returns
    -------
    result : dict
        ``rank`` (voxels the data can tell apart), ``zero_columns`` (voxels no ray
        crosses), ``coherence``, ``mse`` / ``mse_truncated`` of occupancy per voxel,
        ``mi_nats`` (prior variance 1/4), ``rays``, ``rows``.
    """
    from .backproject import shadow_operator
    from .geometry import path_times
    from .voxels import Grid

    tof = sensor != "intensity"
    jitter = _jitter(sensor) if tof else None
    g = geometry if geometry is not None else two_wall_geometry(spots, detectors)
    if center is None:
        center = (0.5 * (g.volume_min + g.volume_max) if g.has_volume else
                  0.5 * (g.laser_points.mean(0) + g.detector_points.mean(0)))
    h = float(side) / int(grid)
    grid_ = Grid(origin=np.asarray(center, float) - side / 2, voxel_size=h,
                 shape=(int(grid),) * 3)
    patterns = strided_patterns(g.n_spots, n_measurements)
    if tof:
        times = path_times(g)
        bw = jitter / 2
        t0 = np.floor((times.min() - 6 * jitter) / bw) * bw
        n_bins = int(np.ceil((times.max() + 6 * jitter - t0) / bw))
        op = shadow_operator(g, patterns, grid_, n_bins, t0, bw,
                             jitter * np.sqrt(8 * np.log(2)), tof=True)
    else:
        op = shadow_operator(g, patterns, grid_, 1, 0.0, 1.0, 1e-9, tof=False)
    A = op.to_sparse()
    A = A[np.flatnonzero(A.getnnz(axis=1))]             # rows that some voxel reaches
    rows = A.shape[0]
    svd = TallSVD(grid_.n_voxels)
    for i in range(0, rows, 8 * grid_.n_voxels):
        svd.add(A[i:i + 8 * grid_.n_voxels])
    signal = float(np.asarray(A.sum(axis=1)).mean()) if rows else 0.0
    sigma = signal / snr if signal > 0 else 1.0
    reps = max(n_rows / max(rows, 1), 1.0)
    out = singular_value_bounds(svd.singular_values() * np.sqrt(reps), max(rows, 1),
                                grid_.n_voxels, sigma, sigma_x=0.5)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        out["coherence"] = mutual_coherence(svd.r)         # R has A's inner products
    out["zero_columns"] = int(np.count_nonzero(A.getnnz(axis=0) == 0))
    return {"sensor": sensor, "jitter_s": jitter, "n_measurements": int(n_measurements),
            "seed": int(seed), "snr": float(snr), "rays": int(len(op.taus)),
            "rows": int(rows), "equalized_rows": int(max(rows, n_rows)),
            "voxel_size_m": h, **out}


# ---------------------------------------------------------------------------------------
# experiments: the paper's figures as sweeps, with the paper's claims checked

#: What the second paper (and, for ``two-bounce``, the first paper) claims per experiment.
CLAIMS = {
    "spectrum": "mutual coherence falls and the spectrum flattens as the temporal "
                "resolution or the number of virtual detectors grows (the paper's Fig. 2)",
    "localization": "temporal resolution improves localisation far more than SNR; quoted "
                    "figures: streak ~10 um, SPAD 100-500 um, PMD ~1 mm (Fig. 3a)",
    "detectors": "more detectors help with diminishing returns, less than SNR (Fig. 3b)",
    "photometric": "for a given albedo MSE a SPAD needs far fewer detectors than an ICCD; at "
                   "SNR 10 more than 500 SPAD detectors bring little, MSE < 0.05 (Fig. 4)",
    "two-bounce": "time of flight lets fewer, multiplexed measurements recover what one "
                  "spot per measurement does; intensity alone cannot separate the spots of "
                  "a multiplexed measurement (first paper, Sec. 4 and supplement Fig. 2)",
}

#: Sweep parameters per experiment: (task function name, keys that define a
#: configuration, headline metric).
EXPERIMENTS = {
    "spectrum": ("spectrum_task", ("sensor", "n_detectors"), "coherence"),
    "localization": ("localization_task", ("sensor", "snr_db"), "error_m"),
    "detectors": ("localization_task", ("n_detectors", "snr_db"), "error_m"),
    "photometric": ("photometric_task", ("sensor", "n_detectors"), "mse_truncated"),
    "two-bounce": ("two_bounce_task", ("sensor", "n_measurements"), "mse_truncated"),
}

#: Parameters a sweep may vary; a summary row has each one its configurations hold.
SWEPT = ("sensor", "n_detectors", "snr_db", "n_measurements")

#: Options each experiment's task accepts besides the swept keys.
_OPTIONS = {
    "spectrum": ("grid", "n_rows", "side", "distance", "wall", "placement", "wall_points",
                 "source"),
    "localization": ("realizations", "n_rows", "wall", "distance", "placement",
                     "wall_points", "source"),
    "photometric": ("grid", "snr", "n_rows", "side", "distance", "wall", "placement",
                    "wall_points", "source"),
    "two-bounce": ("grid", "snr", "n_rows", "side", "spots", "detectors", "geometry"),
}
_OPTIONS["detectors"] = _OPTIONS["localization"]


def experiment(name, quick=False, sensors=None, detector_counts=None, snrs_db=None,
               measurements=None, **options):
    """The task function and the configurations of one experiment.

    Parameters
    ----------
    name : str
        A key of :data:`EXPERIMENTS`.
    quick : bool
        A small sweep (seconds).
    sensors : list of (str or float), optional
        Sensor presets or jitters in seconds (default: every preset; SPAD and ICCD for
        ``photometric``; every preset and ``"intensity"`` for ``two-bounce``).
    detector_counts, snrs_db, measurements : list, optional
        Override the swept detector counts, SNRs (dB) and numbers of measurements K.
    **options
        Passed to every task (e.g. ``grid``, ``placement``, ``wall_points``,
        ``geometry``); see each task function.

    Returns
    -------
    function : callable
    configs : list of dict
    keys : tuple of str
    metric : str
    """
    if name not in EXPERIMENTS:
        raise InputError(f"experiment: expected one of {', '.join(EXPERIMENTS)}, found "
                         f"'{name}'")
    fname, keys, metric = EXPERIMENTS[name]
    unknown = sorted(set(k for k, v in options.items() if v is not None)
                     - set(_OPTIONS[name]))
    if unknown:
        raise InputError(f"{unknown[0]}: not an option of the {name} experiment (options: "
                         f"{', '.join(_OPTIONS[name])})")
    extra = {k: v for k, v in options.items() if v is not None}
    for s in sensors or ():
        if s != "intensity" or name != "two-bounce":
            _jitter(s)
    if name == "spectrum":
        sensors = sensors or list(SENSORS)
        counts = detector_counts or ((4, 16) if quick else (4, 16, 64))
        if quick:
            extra = {"grid": 4, "n_rows": 8000, **extra}
        configs = [dict(sensor=s, n_detectors=n) for s in sensors for n in counts]
    elif name in ("localization", "detectors"):
        snrs = snrs_db or ((0.0, 20.0) if quick else (0.0, 10.0, 20.0, 30.0, 40.0))
        if quick:
            extra = {"realizations": 50, "half_width": 6, **extra}
        if name == "localization":
            sensors = sensors or list(SENSORS)
            counts = detector_counts or (16,)
            configs = [dict(sensor=s, n_detectors=n, snr_db=float(x)) for s in sensors
                       for n in counts for x in snrs]
        else:
            sensors = sensors or ["spad"]
            counts = detector_counts or ((4, 16) if quick else (4, 8, 16, 32, 64, 128))
            configs = [dict(sensor=s, n_detectors=n, snr_db=float(x)) for s in sensors
                       for n in counts for x in snrs]
    elif name == "photometric":
        sensors = sensors or ["spad", "iccd"]
        counts = detector_counts or ((8, 32) if quick else (16, 32, 64, 128, 256))
        if quick:
            extra = {"grid": 6, **extra}
        configs = [dict(sensor=s, n_detectors=n) for s in sensors for n in counts]
    else:
        sensors = sensors or [*SENSORS, "intensity"]
        if quick:
            extra = {"grid": 5, "spots": (4, 3), "detectors": (12, 8), **extra}
        geometry = extra.get("geometry")
        spots = extra.get("spots", (10, 6))
        n_spots = geometry.n_spots if geometry is not None else int(np.prod(spots))
        ks = measurements or [k for k in (60, 30, 15, 8, 4, 2, 1) if k <= n_spots]
        if n_spots not in ks and not measurements:
            ks = [n_spots] + ks
        for k in ks:
            strided_patterns(n_spots, k)             # a clear error before the sweep
        configs = [dict(sensor=s, n_measurements=int(k)) for s in sensors for k in ks]
    for c in configs:
        c.update(extra)
    return globals()[fname], configs, keys, metric


def summarize(name, runs, configs):
    """One row per configuration: the mean of the headline metric over its runs, and the
    worst rank / full-rank count where the experiment has them.

    Parameters
    ----------
    name : str
    runs : list of dict
        Task results.
    configs : list of dict
        As returned by :func:`experiment`.

    Returns
    -------
    summary : list of dict
    """
    _, _, metric = EXPERIMENTS[name]
    keys = [k for k in SWEPT if k in configs[0]]
    summary = []
    for c in configs:
        sel = [r for r in runs if all(r[k] == c[k] for k in keys)]
        if not sel:
            continue
        row = {k: c[k] for k in keys}
        row[metric] = float(np.mean([r[metric] for r in sel]))
        if "rank" in sel[0]:
            row["min_rank"] = int(min(r["rank"] for r in sel))
            row["voxels"] = sel[0]["voxels"]
            row["full_rank_runs"] = sum(r["rank"] == r["voxels"] for r in sel)
            conds = [r["condition_number"] for r in sel]
            row["median_condition_number"] = None if None in conds else float(
                np.median(conds))
        for extra in ("coherence", "mi_nats", "saturated"):
            if extra in sel[0] and extra != metric:
                row[extra] = float(np.mean([r[extra] for r in sel]))
        summary.append(row)
    return summary


def _finite(v):
    return v is not None and np.isfinite(v)


def _series(summary, key, value, x, metric):
    rows = sorted((r for r in summary if r[key] == value), key=lambda r: r[x])
    return [r[x] for r in rows], [r[metric] for r in rows]


def _check(claim, agrees, evidence):
    return {"claim": claim, "agrees": None if agrees is None else bool(agrees),
            "evidence": evidence}


def _log_range(values):
    v = np.asarray([x for x in values if _finite(x) and x > 0], float)
    return float(np.log10(v.max() / v.min())) if v.size > 1 else 0.0


def _sensor_order(summary):
    """Sensors present, finest first (``intensity`` last)."""
    names = list(dict.fromkeys(r["sensor"] for r in summary))
    return sorted(names, key=lambda s: np.inf if s == "intensity" else _jitter(s))


def assess(name, summary):
    """Check the paper's claims on this sweep's summary.

    Each check is computed from the numbers (not quoted): ``agrees`` is True or False, or
    None where the sweep lacks what the check needs (e.g. a single sensor).

    Returns
    -------
    checks : list of dict
        ``claim``, ``agrees``, ``evidence`` (the numbers behind the verdict).
    """
    checks = []
    if name == "spectrum":
        sensors = _sensor_order(summary)
        counts = sorted(set(r["n_detectors"] for r in summary))
        mu = {(r["sensor"], r["n_detectors"]): r["coherence"] for r in summary}
        if len(sensors) > 1:
            ok = all(mu[(a, n)] <= mu[(b, n)] + 1e-9 for n in counts
                     for a, b in zip(sensors, sensors[1:]))
            checks.append(_check("coherence falls with finer temporal resolution", ok,
                                 "; ".join(f"{n} detectors: " + ", ".join(
                                     f"{s} {mu[(s, n)]:.4g}" for s in sensors)
                                     for n in counts)))
        if len(counts) > 1:
            ok = all(mu[(s, b)] <= mu[(s, a)] + 1e-9 for s in sensors
                     for a, b in zip(counts, counts[1:]))
            checks.append(_check("coherence falls with more detectors", ok, "; ".join(
                f"{s}: " + " -> ".join(f"{mu[(s, n)]:.4g}" for n in counts)
                for s in sensors)))
    elif name == "localization":
        sensors = _sensor_order(summary)
        snrs = sorted(set(r["snr_db"] for r in summary))
        err = {(r["sensor"], r["snr_db"]): r["error_m"] for r in summary}
        if len(sensors) > 1:
            ok = all(err[(a, x)] <= err[(b, x)] for x in snrs
                     for a, b in zip(sensors, sensors[1:]))
            checks.append(_check("finer temporal resolution localises better at every SNR",
                                 ok, "; ".join(f"{x:g} dB: " + ", ".join(
                                     f"{s} {err[(s, x)] * 1e6:.3g} um" for s in sensors)
                                     for x in snrs)))
        if len(sensors) > 1 and len(snrs) > 1:
            x_mid = snrs[len(snrs) // 2]
            by_time = _log_range([err[(s, x_mid)] for s in sensors])
            by_snr = float(np.median([_log_range([err[(s, x)] for x in snrs])
                                      for s in sensors]))
            j = [_jitter(s) for s in sensors]
            checks.append(_check(
                "temporal resolution matters more than SNR", by_time > by_snr,
                f"sensors {sensors[0]} -> {sensors[-1]} ({max(j) / min(j):.0f}x jitter) at "
                f"{x_mid:g} dB change the error by 10^{by_time:.2f}; SNR "
                f"{snrs[0]:g} -> {snrs[-1]:g} dB by 10^{by_snr:.2f} (median over sensors)"))
        quoted = {"streak": (5e-6, 20e-6), "spad": (100e-6, 500e-6), "pmd": (0.5e-3, 2e-3)}
        for s, (lo, hi) in quoted.items():
            if s not in sensors:
                continue
            xs, es = _series(summary, "sensor", s, "snr_db", "error_m")
            inside = [x for x, e in zip(xs, es) if lo <= e <= hi]
            checks.append(_check(
                f"{s} reaches the quoted {lo * 1e6:g}-{hi * 1e6:g} um", bool(inside),
                f"{s}: " + ", ".join(f"{x:g} dB {e * 1e6:.3g} um" for x, e in zip(xs, es))
                + (f" (in range at {', '.join(f'{x:g}' for x in inside)} dB)" if inside
                   else " (never in range over these SNRs)")))
    elif name == "detectors":
        counts = sorted(set(r["n_detectors"] for r in summary))
        snrs = sorted(set(r["snr_db"] for r in summary))
        err = {(r["n_detectors"], r["snr_db"]): r["error_m"] for r in summary}
        unsat = [x for x in snrs
                 if all(r.get("saturated", 0) < 0.05 for r in summary if r["snr_db"] == x)]
        if len(counts) > 2 and unsat:
            x = unsat[0]
            es = [err[(n, x)] for n in counts]
            half = len(counts) // 2
            first = np.log10(es[0] / es[half]) / np.log10(counts[half] / counts[0])
            last = np.log10(es[half] / es[-1]) / np.log10(counts[-1] / counts[half])
            checks.append(_check(
                "more detectors help, with diminishing returns",
                es[-1] < es[0] and last < first,
                f"{x:g} dB: " + ", ".join(f"{n}: {e * 1e6:.3g} um" for n, e in
                                          zip(counts, es))
                + f"; log-log slope {first:.2f} below {counts[half]} detectors, "
                  f"{last:.2f} above"))
        if len(counts) > 1 and len(snrs) > 1:
            n_mid = counts[len(counts) // 2]
            by_snr = _log_range([err[(n_mid, x)] for x in snrs])
            by_det = float(np.median([_log_range([err[(n, x)] for n in counts])
                                      for x in unsat or snrs]))
            checks.append(_check(
                "SNR matters more than the number of detectors", by_snr > by_det,
                f"SNR {snrs[0]:g} -> {snrs[-1]:g} dB at {n_mid} detectors changes the error "
                f"by 10^{by_snr:.2f}; detectors {counts[0]} -> {counts[-1]} by "
                f"10^{by_det:.2f} (median over unsaturated SNRs)"))
    elif name == "photometric":
        sensors = _sensor_order(summary)
        mse = {(r["sensor"], r["n_detectors"]): (r["mse_truncated"]
               if r["min_rank"] == r["voxels"] else np.inf) for r in summary}
        counts = sorted(set(r["n_detectors"] for r in summary))
        if len(sensors) > 1:
            fine, coarse = sensors[0], sensors[-1]
            ok = all(mse[(fine, n)] < mse[(coarse, n)] for n in counts)
            checks.append(_check(
                f"{fine} needs fewer detectors than {coarse} for a given MSE", ok,
                "; ".join(f"{n}: {fine} {mse[(fine, n)]:.3g}, {coarse} "
                          f"{mse[(coarse, n)]:.3g}" for n in counts)
                + " (inf: rank-deficient in some placement)"))
        if len(counts) > 2:
            for s in sensors:
                m = [mse[(s, n)] for n in counts]
                if not all(np.isfinite(m)):
                    continue
                early = m[0] / m[1]
                late = m[-2] / m[-1]
                checks.append(_check(
                    f"{s}: diminishing returns in detectors", late < early,
                    f"MSE falls {early:.3g}x from {counts[0]} to {counts[1]} detectors and "
                    f"{late:.3g}x from {counts[-2]} to {counts[-1]}"))
        for s in sensors:
            row = max((r for r in summary if r["sensor"] == s),
                      key=lambda r: r["n_detectors"])
            if row["min_rank"] < row["voxels"]:
                continue
            snr = row.get("snr", 10.0)
            equivalent = snr * np.sqrt(row["mse_truncated"] / 0.05)
            checks.append(_check(
                f"{s}: MSE below the paper's 0.05 with many detectors at SNR 10",
                row["mse_truncated"] < 0.05,
                f"MSE {row['mse_truncated']:.3g} at {row['n_detectors']} detectors; MSE "
                f"scales as 1/SNR^2, so 0.05 needs SNR {equivalent:.3g} "
                f"({20 * np.log10(equivalent):.1f} dB) with this SNR convention (sigma = "
                f"mean measurement of albedo 0.5 / SNR)"))
    elif name == "two-bounce":
        sensors = _sensor_order(summary)
        ks = sorted(set(r["n_measurements"] for r in summary), reverse=True)
        mse = {(r["sensor"], r["n_measurements"]): (r["mse_truncated"]
               if r["min_rank"] == r["voxels"] else np.inf) for r in summary}
        rank = {(r["sensor"], r["n_measurements"]): r["min_rank"] for r in summary}
        tofs = [s for s in sensors if s != "intensity"]
        if len(ks) > 1 and tofs:
            k_full = ks[0]
            lines = [f"{s}: " + ", ".join(f"K={k} rank {rank[(s, k)]} MSE "
                                          f"{mse[(s, k)]:.3g}" for k in ks)
                     for s in sensors]
            ok = np.isfinite(mse[(tofs[0], ks[-1])])
            checks.append(_check(
                "with time of flight the fully multiplexed system still recovers every "
                "voxel", ok, "; ".join(lines)))
            if "intensity" in sensors:
                checks.append(_check(
                    "intensity alone cannot separate multiplexed spots",
                    rank[("intensity", ks[-1])] < rank[("intensity", k_full)] or
                    mse[("intensity", ks[-1])] > 10 * mse[(tofs[0], ks[-1])],
                    f"intensity K={ks[-1]}: rank {rank[('intensity', ks[-1])]} of "
                    f"{summary[0]['voxels']}, MSE {mse[('intensity', ks[-1])]:.3g}; "
                    f"{tofs[0]} K={ks[-1]}: rank {rank[(tofs[0], ks[-1])]}, MSE "
                    f"{mse[(tofs[0], ks[-1])]:.3g}"))
            if len(tofs) > 1:
                ordered = all(mse[(a, k)] <= mse[(b, k)] * (1 + 1e-6) for k in ks
                              for a, b in zip(tofs, tofs[1:]))
                with np.errstate(invalid="ignore", divide="ignore"):
                    gain_full = mse[(tofs[-1], k_full)] / mse[(tofs[0], k_full)]
                    gain_mux = mse[(tofs[-1], ks[-1])] / mse[(tofs[0], ks[-1])]
                checks.append(_check(
                    "the more spots are multiplexed, the more temporal resolution counts",
                    ordered and gain_mux > gain_full,
                    f"MSE {tofs[-1]} / MSE {tofs[0]}: {gain_full:.3g} at K={k_full}, "
                    f"{gain_mux:.3g} at K={ks[-1]}"))
    return checks
