"""Linear backprojection of the shadow transient, ``f = A^T I_s`` (the first paper).

The operator
------------
``A = P R``, matrix-free (:mod:`shadowcarve.operator`): column ``x`` is the space-time
impulse response of voxel ``x``, the light it would block in every transient whose
segment crosses it.

Reconstruction
--------------
The shadow transient is ``I_s = alpha * I0_hat - (I - dark)``, with ``I0_hat`` the
unoccluded transient per unit alpha (geometry alone) and the dark level estimated as in
:mod:`shadowcarve.gating`. As in the paper, ``A^T I0_hat`` and ``A^T (I - dark)`` are
computed separately and alpha is tuned in backprojected space: a voxel whose rays are all
lit has ``A^T (I - dark) = alpha A^T I0_hat``, and most voxels are such, so alpha is the
75th percentile of the per-voxel ratio (unless given). The backprojection is normalised
by ``A^T (alpha I0_hat)``, the radiance-weighted number of rays through each voxel::

    f = A^T I_s / A^T (alpha I0_hat) = 1 - A^T (I - dark) / (alpha A^T I0_hat)

is the fraction of the light through the voxel that is missing: 1 where every ray through
it is shadowed (the visual hull), 0 where every ray is lit. Voxels that no ray crosses are
unobserved (f = 0 there). The occupancy threshold is 0.9 times the 99.9th percentile of
the observed voxels' f (f near 1 on the hull for one spot per measurement, lower when
multiplexed pulses mix), unless given.

Iterative solvers (:func:`solve_bounded`) minimise ``||A x - I_s / alpha||^2`` over
``x in [0, 1]`` by projected gradient (``pgd``) or by SciPy's bounded least squares on the
:class:`scipy.sparse.linalg.LinearOperator` (``lsq``).
"""

import time
from dataclasses import dataclass

import numpy as np

from .errors import InputError
from .io import opens_paths
from .gating import dark_levels, is_photon_counts
from .io.stack import bad_detector_mask
from .method import MethodOutput, passes_options_to
from .pileup import correct_pileup
from .operator import shadow_operator
from .voxels import default_volume, grid_for_volume

__all__ = ["Backprojection", "backproject_stack",
           "solve_bounded", "auto_threshold", "shadow_significant", "run"]

# ---------------------------------------------------------------------------------------
# reconstruction

@dataclass(frozen=True, eq=False)
class Backprojection:
    """Result of :func:`backproject_stack`.

    Attributes
    ----------
    grid : Grid
    value : (nx, ny, nz) float
        Normalised backprojection f in [0, 1] (or the solver's x).
    b0, b1 : (nx, ny, nz) float
        ``A^T I0_hat`` and ``A^T (I - dark)``.
    alpha : float
    threshold : float
    occupied, unobserved : (nx, ny, nz) bool
    solver : str
    alpha_source : str
    shadowed : bool
        Whether the rays miss light beyond their noise (:func:`shadow_significant`);
        False leaves nothing occupied (an empty scene, or too few photons per ray).
    """

    grid: object
    value: np.ndarray
    b0: np.ndarray
    b1: np.ndarray
    alpha: float
    threshold: float
    occupied: np.ndarray
    unobserved: np.ndarray
    solver: str = "bp"
    alpha_source: str = "backprojected space"
    shadowed: bool = True


def auto_threshold(values, fraction=0.9, quantile=99.9):
    """``fraction`` times the ``quantile``-th percentile of ``values``.

    The most shadowed voxels have f near 1 for one spot per measurement and lower when
    multiplexed pulses mix; a threshold relative to them keeps the voxels within 10 % of
    the most shadowed, whatever the multiplexing.
    """
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return 0.5
    top = float(np.percentile(v, quantile))
    return fraction * top if top > 0 else 0.5


def _peak_mass(op):
    """The largest fraction of a pulse in one bin (1 for intensity only)."""
    return min(1.0, op.bin_width / (op.sigma * np.sqrt(2 * np.pi))) if op.tof else 1.0


def _data_terms(op, stack, dark, progress):
    """Per ray: matched filters of I0_hat and of (I - dark), and the dark part of the
    Poisson variance of the latter (``w * max bin mass * matched filter of the dark``;
    the signal's part is added once alpha is known)."""
    from .progress import progress_bar
    m0 = np.empty(len(op.taus))
    m1 = np.empty(len(op.taus))
    var = np.empty(len(op.taus))
    peak = _peak_mass(op)
    for k in progress_bar(range(op.n_measurements), desc="backprojection", show=progress,
                  unit="meas"):
        sl = op._rays_of(k)
        n = sl.stop - sl.start
        if n == 0:
            continue
        m0[sl] = op.matched_filter(k, op.unoccluded(k))
        counts = stack.measurement(k)
        if op.tof:
            m1[sl] = op.matched_filter(k, counts)
            ones = op.matched_filter(k, np.ones((op.n_detectors, op.n_bins)))
        else:
            total = counts.sum(axis=1, dtype=np.float64)[:, None]
            m1[sl] = op.matched_filter(k, total)
            ones = op.matched_filter(k, np.full((op.n_detectors, 1), float(stack.n_bins)))
        m1[sl] -= dark[k][op.ray_s[sl]] * ones
        var[sl] = op.weights[sl] * peak * (dark[k][op.ray_s[sl]] * ones)
    return m0, m1, var


#: the chance that a standard normal exceeds 3 (the tail that :func:`shadow_significant`
#: counts rays in)
_TAIL_3 = 0.0013498980316301


def shadow_significant(deficit, expected, variance, z=5.0, fraction=0.1):
    """Whether the rays miss light beyond noise: one ray with a deficit of more than
    ``z`` Poisson standard deviations, or more rays beyond 3 standard deviations than
    noise puts there (their count above ``n p + z sqrt(n p) + z``, ``p`` the normal tail
    beyond 3: a few photons per ray leave no ray alone significant, while thousands
    together are), each also missing more than ``fraction`` of its expected light.

    Parameters
    ----------
    deficit, expected, variance : (R,) float
        Per ray: expected minus measured (matched filters), expected, variance (0 for
        expected counts without noise: then only ``fraction`` decides).

    Returns
    -------
    significant : bool
        False for a stack of an empty scene (noiseless or noisy): nothing is occupied.
    """
    deficit = np.asarray(deficit, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        zs = deficit / np.sqrt(np.asarray(variance, float))
        frac = deficit / np.asarray(expected, float)
    dark = frac > fraction
    if np.any(dark & (zs > z)):
        return True
    chance = deficit.size * _TAIL_3
    if np.sum(dark & (zs > 3.0)) > chance + z * np.sqrt(chance) + z:
        return True
    # beyond 2 deviations and a quarter of the light: noise (and a calibration's errors)
    # make rays brighter as often as darker, a shadow only darker
    darker = np.sum((zs > 2.0) & (frac > 0.25))
    brighter = np.sum((zs < -2.0) & (frac < -0.25))
    return bool(darker > 2 * brighter + z * np.sqrt(brighter) + z)


def _check_options(solver, alpha, threshold, iterations):
    if solver not in ("bp", "pgd", "lsq"):
        raise InputError("solver", f"expected 'bp', 'pgd' or 'lsq', found {solver!r}")
    if alpha is not None and not (np.isfinite(alpha) and alpha > 0):
        raise InputError("alpha", f"expected a number > 0, found {alpha}")
    if threshold is not None and not 0 < threshold < 1:
        raise InputError("threshold", f"expected a fraction of f in (0, 1), found "
                                      f"{threshold}")
    if int(iterations) != iterations or iterations < 1:
        raise InputError("iterations", f"expected an integer >= 1, found {iterations}")


@opens_paths
def backproject_stack(stack, resolution=128, volume=None, tof=True, alpha=None,
                      threshold=None, solver="bp", iterations=20, progress=None,
                      response=None):
    """Backproject a stack's shadow transient and threshold it.

    Parameters
    ----------
    stack : TransientStack
    resolution : int
        Voxels along the longest side of the volume.
    volume : ((3,), (3,)), optional
        Box in metres; default as for carving.
    tof : bool
        False: intensity only.
    alpha : float, optional
        Radiance scale; tuned in backprojected space if omitted.
    threshold : float, optional
        Occupancy threshold on f; :func:`auto_threshold` if omitted.
    solver : {'bp', 'pgd', 'lsq'}
        Plain normalised backprojection, or bounded least squares started from it.
    iterations : int
        Iterations of the iterative solvers.
    progress : bool or None
        None: on a terminal only (:mod:`shadowcarve.progress`).
    response : Response, optional
        Overrides the stack's measured response (default: the stack's, else the Gaussian
        of ``irf_fwhm``). Counts are corrected for pile-up first when the stack records
        ``laser_cycles``.

    Returns
    -------
    result : Backprojection
    """

    _check_options(solver, alpha, threshold, iterations)
    vmin, vmax = default_volume(stack.geometry) if volume is None else volume
    grid = grid_for_volume(vmin, vmax, resolution)
    stack = correct_pileup(stack)
    response = response if response is not None else stack.response
    op = shadow_operator(stack.geometry, stack.patterns, grid, stack.n_bins, stack.t0,
                         stack.bin_width, stack.irf_fwhm, tof=tof, response=response,
                         exclude=bad_detector_mask(stack))
    dark = dark_levels(stack, response=response)
    m0, m1, var = _data_terms(op, stack, dark, progress)
    b0 = op.ray_backproject(m0)
    b1 = op.ray_backproject(m1)
    observed = b0 > 1e-12 * max(b0.max(), 1e-300)
    source = "given"
    if alpha is None:
        if not observed.any():
            raise InputError("volume", "no ray crosses the reconstruction volume")
        alpha = float(np.percentile(b1[observed] / b0[observed], 75))
        source = "backprojected space"
        if not alpha > 0:
            raise InputError("alpha", "cannot be tuned: no signal in the backprojection "
                                      "(give it)")
    f = np.zeros(grid.n_voxels)
    f[observed] = np.clip(1.0 - b1[observed] / (alpha * b0[observed]), 0.0, 1.0)
    value = f
    if solver != "bp":
        value = solve_bounded(op, stack, dark, alpha, x0=f, method=solver,
                              iterations=iterations, progress=progress)
    thr = auto_threshold(value[observed]) if threshold is None else float(threshold)
    shape = grid.shape
    occupied = (value >= thr) & observed
    poisson = is_photon_counts(stack)                # counts, else expected counts
    peak = _peak_mass(op)
    var = var + op.weights * peak * alpha * m0 if poisson else np.zeros_like(var)
    shadowed = shadow_significant(alpha * m0 - m1, alpha * m0, var)
    if not shadowed:
        occupied[:] = False      # no ray is darker than its noise: an empty scene
    return Backprojection(grid=grid, value=value.reshape(shape), b0=b0.reshape(shape),
                          b1=b1.reshape(shape), alpha=alpha, threshold=thr,
                          occupied=occupied.reshape(shape),
                          unobserved=~observed.reshape(shape), solver=solver,
                          alpha_source=source, shadowed=shadowed)


def solve_bounded(op, stack, dark, alpha, x0=None, method="pgd", iterations=20,
                  progress=False):
    """Least squares ``min ||A x - I_s / alpha||^2`` over ``x in [0, 1]``.

    Parameters
    ----------
    op : ShadowOperator
    stack : TransientStack
    dark : (K, S) float
    alpha : float
    x0 : (n_voxels,) float, optional
        Start (default 0).
    method : {'pgd', 'lsq'}
        Projected gradient with step 1 / ||A||^2 (power iteration), or
        ``scipy.optimize.lsq_linear`` (trf + lsmr) on the LinearOperator.
    iterations : int

    Returns
    -------
    x : (n_voxels,) float
    """
    from .progress import progress_bar

    K = op.n_measurements

    def shadow_transient(k):
        i0 = op.unoccluded(k)
        counts = stack.measurement(k).astype(np.float64)
        if not op.tof:
            counts = counts.sum(axis=1, keepdims=True)
            d = dark[k][:, None] * stack.n_bins
        else:
            d = dark[k][:, None]
        return i0 - (counts - d) / alpha

    # A^T y is needed every iteration: keep y's matched filters per ray instead of y
    aty = op.ray_backproject(np.concatenate([op.matched_filter(k, shadow_transient(k))
                                             for k in range(K)]))
    n = op.grid.n_voxels
    x = np.zeros(n) if x0 is None else np.clip(np.asarray(x0, float).ravel(), 0, 1)

    def normal(v):       # A^T A v, measurement by measurement
        sums = op.ray_sums(v)
        vals = np.concatenate([op.matched_filter(k, op.pulses(k, sums[op._rays_of(k)]))
                               for k in range(K)])
        return op.ray_backproject(vals)

    if method == "lsq":
        from scipy.optimize import lsq_linear
        y = np.concatenate([shadow_transient(k).ravel() for k in range(K)])
        # each outer iteration solves its subproblem with at most 10 LSMR steps (one
        # forward and one adjoint each): the cost stays ~ 20 x iterations operator calls
        res = lsq_linear(op.as_linear_operator(), y, bounds=(0.0, 1.0), method="trf",
                         lsmr_tol="auto", max_iter=iterations, lsmr_maxiter=10, verbose=0)
        return res.x
    # projected gradient: step from the largest eigenvalue of A^T A (power iteration)
    v = np.random.default_rng(0).random(n)
    lam = 1.0
    for _ in range(8):
        w = normal(v)
        lam = float(np.linalg.norm(w) / max(np.linalg.norm(v), 1e-300))
        v = w / max(np.linalg.norm(w), 1e-300)
    step = 1.0 / max(lam * 1.05, 1e-300)
    for _ in progress_bar(range(iterations), desc="pgd", show=progress):
        x = np.clip(x - step * (normal(x) - aty), 0.0, 1.0)
    return x


@passes_options_to(backproject_stack)
def run(stack, *, resolution, volume, tof, progress, **options):
    """The backprojection method (:data:`shadowcarve.pipeline.METHODS`):
    :func:`backproject_stack` (its options), meshed at its threshold.

    Returns
    -------
    output : MethodOutput
    """
    t = time.perf_counter()
    res = backproject_stack(stack, resolution=resolution, volume=volume, tof=tof,
                            progress=progress, **options)
    return MethodOutput(grid=res.grid, field=res.value, level=res.threshold,
                        occupied=res.occupied, unobserved=res.unobserved, result=res,
                        timings={"backprojection": time.perf_counter() - t},
                        settings={"solver": res.solver, "threshold": res.threshold})
