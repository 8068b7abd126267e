"""The fit: occupancy that explains every read bin, under a total-variation prior.

:func:`fit_occupancy` minimises the Poisson deviance of a :class:`TransientModel` plus the
priors (:func:`objective`, exact gradient) with SciPy's L-BFGS-B, alternating with the
maximum-likelihood alpha (:func:`alpha_given_transmittance`); :func:`carving_fit` scores an
occupancy as it is. The model and the fit are described in :mod:`shadowcarve.likelihood`.
"""

from dataclasses import dataclass, field, replace

import numba
import numpy as np
from scipy.optimize import Bounds, minimize

from .._kernels import (alpha_slope, path_depths, path_spread, paths_on, tv_free_terms,
                        tv_terms)
from ..cleanup import fill_cavities
from ..errors import InputError
from ..progress import progress_bar
from .model import PoissonWorkspace, expected_deviance

__all__ = ["LikelihoodFit", "fit_occupancy", "objective", "tv_prior",
           "alpha_given_transmittance", "crop_box", "binary_transmittance", "carving_fit",
           "occupancy_deviance", "occupancy_deviances", "CROP_MARGIN"]

_TV_EPS = 0.05

#: Voxels the crop box of the fit extends beyond the start's occupied voxels on each side
#: (:func:`crop_box`): a voxel more than the fit over the whole grid grows its occupied
#: voxels beyond the carving's box near the object (docs/likelihood.md, "Crop"). Fog the
#: whole-grid fit grows far from the object, which no margin short of the grid would
#: hold, the cropped fit leaves empty.
CROP_MARGIN = 3

#: the levels of p the occupied voxels are chosen among (:func:`occupied_level`), from
#: the fit's own 0.5 down
LEVELS = (0.5, 0.45, 0.4, 0.35, 0.3, 0.25, 0.2)



def tv_prior(p, weight, eps=_TV_EPS, empty_faces=None):
    """Smoothed total variation ``weight * sum (sqrt(dp^2 + eps^2) - eps)`` over the
    6-neighbour pairs of a volume, and its gradient.

    Parameters
    ----------
    p : (nx, ny, nz) float
    weight : float
    eps : float
    empty_faces : (2, 3) bool, optional
        Lower and upper faces of the volume beyond which lies a layer of voxels with
        p = 0 (a crop inside a larger grid, :attr:`TransientModel.empty_faces`): their
        pairs with the face's voxels count too, so the value is that of the larger
        volume (its other pairs, between empty voxels, add 0). Default: none.

    Returns
    -------
    value : float
    grad : (nx, ny, nz) float
    """
    p = np.ascontiguousarray(p, dtype=np.float64)
    if p.ndim != 3:
        raise InputError("p", f"expected a volume (nx, ny, nz), found shape {p.shape}")
    faces = np.zeros((2, 3), bool) if empty_faces is None else np.asarray(empty_faces,
                                                                            bool)
    if faces.shape != (2, 3):
        raise InputError("empty_faces", f"expected shape (2, 3), found {faces.shape}")
    grad = np.empty_like(p)
    if weight == 0:
        grad[...] = 0.0
        return 0.0, grad
    value = tv_terms(p, float(eps), faces[0], faces[1], grad)
    grad *= weight
    return weight * float(value), grad


@dataclass(frozen=True, eq=False)
class LikelihoodFit:
    """What :func:`fit_occupancy` found: occupancy, alpha and the per-ray residuals.

    Attributes
    ----------
    grid : Grid
        The voxels (as the carving's).
    probability : (nx, ny, nz) float
        Occupancy probability ``p = 1 - exp(-x)``.
    depth : (nx, ny, nz) float
        Optical depth per voxel length x (``sigma = depth / voxel_size``, 1/m).
    occupied : (nx, ny, nz) bool
        ``probability >= level``.
    alpha : float
        Radiance scale (fitted or given).
    ray_residual : (L, S) float
        Matched-filter z-score of each segment's pulse, combined over the measurements
        it is on in (``sum z / sqrt(n)``); NaN for segments never on or missing the grid.
    transient_deviance : (K, S) float
        Poisson deviance of each transient over its read bins.
    read_bins : (K, S) int
        Read bins of each transient (the deviance's degrees of freedom, about).
    objective : float
        Final value: deviance / 2 + priors.
    iterations : int
    params : dict
        The settings used, the optimiser's message and ``expected_deviance``: the
        deviance counts the fit explains would leave on average over the read bins
        (:func:`~shadowcarve.likelihood.model.expected_deviance`; compare
        ``transient_deviance.sum()``).
    level : float
        The level of ``probability`` that bounds the occupied voxels and the surface
        (0.5, or :func:`occupied_level`'s choice).
    """

    grid: object
    probability: np.ndarray
    depth: np.ndarray
    occupied: np.ndarray
    alpha: float
    ray_residual: np.ndarray
    transient_deviance: np.ndarray
    read_bins: np.ndarray
    objective: float
    iterations: int
    params: dict = field(default_factory=dict)
    level: float = 0.5

    def solid(self):
        """(nx, ny, nz) bool: occupied voxels with enclosed cavities filled."""
        return fill_cavities(self.occupied)

    def mesh_field(self):
        """(nx, ny, nz) float: the probability with enclosed cavities set to 1; its
        ``level`` set (:func:`shadowcarve.mesh.volume_mesh`) is the result's surface."""
        return np.where(self.solid() & ~self.occupied, 1.0, self.probability)


def objective(model, x, alpha, smoothness=3.0, sparsity=0.0, workspace=None):
    """The fit's objective and its exact gradient.

    Parameters
    ----------
    model : TransientModel
        The whole model, or a crop (:meth:`TransientModel.crop`): then the value and the
        gradient are the whole model's at x embedded in the parent grid with 0 elsewhere.
    x : (n_voxels,) float
        Optical depth per voxel length, >= 0.
    alpha : float
    smoothness, sparsity : float
        See :func:`fit_occupancy`.
    workspace : PoissonWorkspace, optional
        An optimiser's scratch for repeated calls on ``model``
        (:meth:`TransientModel.poisson`); the numbers are the same without it.

    Returns
    -------
    value : float
        Poisson deviance / 2 over the read bins + smoothness * TV(p) + sparsity * sum p.
    grad_x : (n_voxels,) float
    grad_log_alpha : float
        Derivative with respect to log alpha (the data term alone).
    """
    x = np.asarray(x, np.float64).ravel()
    trans = np.exp(-model.depths(x))
    terms = model.poisson(trans, alpha, mu=False, workspace=workspace)
    value = 0.5 * float(terms["deviance"].sum())
    grad = model.spread(-terms["grad_t"] * trans)
    decay = np.exp(-x)
    p = (1.0 - decay).reshape(model.grid.shape)
    tv, g_tv = tv_prior(p, smoothness, empty_faces=model.empty_faces)
    value += tv + sparsity * float(p.sum())
    grad += (g_tv.ravel() + sparsity) * decay
    return value, grad, terms["grad_log_alpha"]


def alpha_given_transmittance(model, transmittance, alpha, steps=30):
    """Maximum-likelihood alpha for fixed per-ray transmittances: the root of the NLL's
    derivative with respect to log alpha (one root: the NLL is convex in alpha),
    bracketed, then found by Newton's method in log alpha safeguarded by bisection.

    The expected counts are ``dark + alpha * rates`` with the rates per unit alpha
    (:meth:`TransientModel.unit_rates`) computed once, so each step is one pass over the
    read bins, not a Poisson evaluation.

    Parameters
    ----------
    model : TransientModel
    transmittance : (R,) float
    alpha : float
        Start.
    steps : int
        Precision: the root to within the bracket's width (log 1.5) / 2**steps (30 give
        4e-10 relative, as many bisection steps would; Newton needs about 5).

    Returns
    -------
    alpha : float
    """
    rates = model.unit_rates(transmittance)

    def slope(y):
        return alpha_slope(model.bin_offsets, model.counts, rates, model.dark,
                           float(np.exp(y)))

    lo = hi = float(np.log(alpha))
    at_lo = at_hi = slope(lo)
    step = np.log(1.5) if at_lo[0] < 0 else -np.log(1.5)   # the NLL falls towards larger
    for _ in range(20):                                     # alpha if g < 0: bracket
        hi = lo + step
        at_hi = slope(hi)
        if (at_hi[0] < 0) != (at_lo[0] < 0):
            break
        lo, at_lo = hi, at_hi
    else:
        return float(np.exp(hi))
    (a, ga), (b, gb) = sorted(((lo, at_lo), (hi, at_hi)))     # g(a) < 0 < g(b)
    tol = (b - a) / 2.0 ** int(steps)
    y, (gy, dg) = (a, ga) if abs(ga[0]) < abs(gb[0]) else (b, gb)   # Newton from the
    for _ in range(int(steps) + 1):                                  # end nearer the root
        newton = y - gy / dg if dg > 0 else np.nan
        if abs(newton - y) <= tol:
            return float(np.exp(newton))
        nxt = newton if a < newton < b else 0.5 * (a + b)
        if b - a <= tol:
            return float(np.exp(nxt))
        y = nxt
        gy, dg = slope(y)
        if gy < 0:
            a = y
        else:
            b = y
    return float(np.exp(y))


def crop_box(occupied, margin=CROP_MARGIN):
    """The voxels a fit started from ``occupied`` leaves free: the bounding box of
    ``binary_dilation(occupied, margin)`` (the occupied voxels' box grown by ``margin``
    voxels on each side), inside the grid.

    Parameters
    ----------
    occupied : (nx, ny, nz) bool
    margin : int
        Voxels, >= 0.

    Returns
    -------
    box : ((3,) int, (3,) int) or None
        ``lo, hi``: the voxels ``lo:hi``; None when nothing is occupied.
    """
    occ = np.asarray(occupied, bool)
    if occ.ndim != 3:
        raise InputError("occupied", f"expected a volume (nx, ny, nz), found shape "
                         f"{occ.shape}")
    if int(margin) != margin or margin < 0:
        raise InputError("margin", f"expected an integer >= 0, found {margin}")
    if not occ.any():
        return None
    lo = np.array([np.flatnonzero(occ.any(axis=tuple(b for b in range(3) if b != a)))[0]
                   for a in range(3)])
    hi = np.array([np.flatnonzero(occ.any(axis=tuple(b for b in range(3) if b != a)))[-1]
                   for a in range(3)]) + 1
    return np.maximum(lo - int(margin), 0), np.minimum(hi + int(margin), occ.shape)


def binary_transmittance(model, x):
    """(R,) float: rays lit (1) or blocked (0) by the volume x: what alpha is fitted on. The object is
    opaque; the partial transmittances of the rays that graze a soft surface would bias
    alpha up, most at a few photons per ray."""
    return (model.depths(x) < np.log(2.0)).astype(np.float64)


#: L-BFGS-B's settings: corrections kept, tolerances of the objective's relative change
#: and of the projected gradient, line-search steps at most
LBFGSB = {"maxcor": 10, "ftol": 1e-10, "gtol": 1e-8, "maxls": 20}


def lbfgsb(fun, x0, lower, upper, iterations, callback=None):
    """Minimise ``fun`` (value and gradient of a (n,) float) over ``lower <= x <= upper``
    (the same bounds for every variable) with L-BFGS-B, :data:`LBFGSB`.

    SciPy's own routine (``scipy.optimize.minimize(method='L-BFGS-B')``: the same steps,
    the same result, number for number), driven here without ``minimize``'s setup of the
    bounds, a Python loop over the variables (about 2 s a run at 0.3 M voxels) that equal
    bounds do not need; where SciPy's routine takes other arguments (other releases),
    ``minimize`` itself.

    Returns
    -------
    result : scipy.optimize.OptimizeResult
        ``x``, ``fun``, ``nit``, ``nfev``, ``message``.
    """
    from scipy.optimize import OptimizeResult
    from scipy.optimize import _lbfgsb_py as scipy_lbfgsb  # its routine and messages
    n, m = x0.size, LBFGSB["maxcor"]
    x = np.clip(np.array(x0, np.float64), lower, upper)
    low, up, nbd = np.full(n, float(lower)), np.full(n, float(upper)), np.full(n, 2, np.int32)
    f, g = np.array(0.0), np.zeros(n)
    wa = np.zeros(2 * m * n + 5 * n + 11 * m * m + 8 * m)
    iwa, task, ln_task = np.zeros(3 * n, np.int32), np.zeros(2, np.int32), np.zeros(2, np.int32)
    lsave, isave, dsave = np.zeros(4, np.int32), np.zeros(44, np.int32), np.zeros(29)
    factr = LBFGSB["ftol"] / np.finfo(float).eps
    nit = nfev = 0
    while True:
        g = g.astype(np.float64)
        try:
            scipy_lbfgsb._lbfgsb.setulb(m, x, low, up, nbd, f, g, factr, LBFGSB["gtol"], wa,
                                        iwa, task, lsave, isave, dsave, LBFGSB["maxls"],
                                        ln_task)
        except TypeError:                 # another release's routine: minimize drives it
            if nfev:
                raise
            return minimize(fun, x, jac=True, method="L-BFGS-B",
                            bounds=Bounds(lower, upper),
                            callback=None if callback is None else lambda _: callback(),
                            options={"maxiter": int(iterations), **{
                                k: LBFGSB[k] for k in ("maxcor", "ftol", "gtol", "maxls")}})
        if task[0] == 3:                   # the value and gradient at x
            f, g = fun(x)
            nfev += 1
        elif task[0] == 1:                 # a new iterate
            nit += 1
            if callback is not None:
                callback()
            if nit >= iterations:
                task[0], task[1] = 5, 504
        else:
            break
    message = scipy_lbfgsb.status_messages[task[0]] + ": " + \
        scipy_lbfgsb.task_messages[task[1]]
    return OptimizeResult(x=x, fun=float(f), nit=nit, nfev=nfev, message=message,
                          success=bool(task[0] == 4))


def _lbfgsb(model, x, alpha, smoothness, sparsity, iterations, max_depth, state):
    """One L-BFGS-B run over x in [0, max_depth] at fixed alpha (a tqdm bar of its
    iterations when ``state['progress']``); only the voxels ``state['free']`` (indices,
    their :class:`_FreeVoxels`, or None: all) are its variables, the others keep their
    values in ``x`` (0 with :class:`_FreeVoxels`). Returns the optimiser's result and the
    whole x."""
    free, full = state.get("free"), np.array(x, np.float64)
    compact = isinstance(free, _FreeVoxels)
    at = free.at if compact else free

    def fun(z):
        state["evaluations"] += 1
        if compact:
            return _free_objective(model, free, z, alpha, smoothness, sparsity,
                                   state["workspace"])
        if at is not None:
            full[at] = z
        value, grad, _ = objective(model, z if at is None else full, alpha, smoothness,
                                   sparsity, state["workspace"])
        return value, grad if at is None else grad[at]

    with progress_bar(total=int(iterations), desc="likelihood fit", unit="iteration",
                      leave=False, show=state.get("progress")) as bar:
        res = lbfgsb(fun, full if at is None else full[at], 0.0, float(max_depth),
                     int(iterations), lambda: bar.update())
    if at is None:
        return res, res.x
    full[at] = res.x
    return res, full


def _residuals(model, fit_model, x, alpha, shape_ls):
    """Per-segment z-scores and per-transient deviances of a fitted volume x (on
    ``fit_model``, the model or its crop: the same read bins, so the crop's expected
    counts give every segment of ``model`` its z-score, the rays outside the crop lit),
    the bins per transient, the Poisson terms and the deviance counts so explained would
    leave on average (:func:`expected_deviance`)."""
    op = model.operator
    terms = fit_model.poisson(np.exp(-fit_model.depths(x)), alpha)
    z = model.ray_zscores(terms["mu"])
    L, S = shape_ls
    zsum = np.zeros((L, S))
    n = np.zeros((L, S))
    np.add.at(zsum, (op.ray_l, op.ray_s), z)
    np.add.at(n, (op.ray_l, op.ray_s), 1.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        resid = np.where(n > 0, zsum / np.sqrt(n), np.nan)
    K = op.n_measurements
    return (resid, terms["deviance"].reshape(K, S),
            np.diff(model.bin_offsets).reshape(K, S), terms,
            float(expected_deviance(terms["mu"]).sum()))


def _fit_rounds(model, x, alpha, smoothness, sparsity, iterations, fit_alpha, alpha_rounds,
                max_depth, progress=False, free=None):
    """The alternation of :func:`fit_occupancy` on one model (``free``: the indices of its
    voxels the fit may change or their :class:`_FreeVoxels`, None: all): (x, alpha, last
    L-BFGS-B result, iterations, alpha history, evaluations)."""
    state = {"evaluations": 0, "progress": progress, "workspace": PoissonWorkspace(),
             "free": free}
    nit, history = 0, [alpha]
    for r in range(1 + (int(alpha_rounds) if fit_alpha else 0)):
        if fit_alpha:   # maximum-likelihood alpha given the current transmittances
            alpha = alpha_given_transmittance(model, binary_transmittance(model, x), alpha)
            history.append(alpha)
        res, x = _lbfgsb(model, x, alpha, float(smoothness), float(sparsity),
                         iterations if r == 0 else max(1, iterations // 4), max_depth, state)
        nit += int(res.nit)
    return x, alpha, res, nit, history, state["evaluations"]


def _sizes(model, fit_model, free_at, crop):
    """What a fit worked on: read bins, rays, the crop's voxels and rays, free voxels."""
    return {"window_sigmas": model.window_sigmas, "read_bins": int(len(model.counts)),
            "rays": model.n_rays, "crop_voxels": fit_model.grid.n_voxels,
            "free_voxels": fit_model.grid.n_voxels if free_at is None else int(free_at.size),
            "free_rays": fit_model.n_rays, "stored_paths": fit_model.paths is not None,
            "crop": None if crop is None else np.asarray(fit_model.box).tolist()}


def _free_indices(free, grid, box, x):
    """The flat indices (in the crop ``box``, or the grid) of the voxels ``free`` (None:
    None, every voxel free) and the start ``x`` (on the same voxels) 0 at the others."""
    if free is None:
        return None, x
    free = np.asarray(free, bool)
    if free.shape != grid.shape:
        raise InputError("free", f"expected a volume of the grid's shape {grid.shape}, "
                                 f"found {free.shape}")
    at = np.flatnonzero((free if box is None else free[box]).ravel())
    if not at.size:
        raise InputError("free", "expected at least one free voxel (in the crop), found "
                                 "none")
    start = np.zeros_like(x)
    start[at] = x[at]
    return at, start


def _cropped(model, x, crop, cropped):
    """The model a fit runs on (``cropped``, or the model cropped to ``crop``, or the
    model itself), its box as slices of the grid (None: the whole grid) and x on it."""
    if crop is None:
        return model, None, x
    fit_model = model.crop(*crop) if cropped is None else cropped
    if cropped is not None and not (cropped.parent == model.grid and np.array_equal(
            cropped.box, np.asarray(crop))):
        raise InputError("cropped", f"expected the model cropped to {crop}")
    box = tuple(slice(a, b) for a, b in zip(*fit_model.box))
    return fit_model, box, x.reshape(model.grid.shape)[box].ravel()


@dataclass(frozen=True, eq=False)
class _FreeVoxels:
    """A fit's free voxels as its optimiser's variables, on a model with stored paths:
    the entries of the paths at free voxels, renumbered to their place among them
    (``paths``), and each one's 6 neighbours (``lower``, ``upper`` (n, 3): the
    neighbour's place, -1 a fixed voxel, -2 beyond the crop's face): what the objective
    needs at x = 0 elsewhere (:func:`_free_objective`)."""

    at: np.ndarray
    paths: tuple
    lower: np.ndarray
    upper: np.ndarray
    faces: np.ndarray


def _free_voxels_of(model, free_at):
    """:class:`_FreeVoxels` of the flat indices ``free_at`` (None where every voxel is
    free or the paths are not stored: the dense objective, :func:`objective`)."""
    if free_at is None or model.paths is None or free_at.size == model.grid.n_voxels:
        return None
    offsets, index, weight = model.paths
    place = np.full(model.grid.n_voxels, -1, index.dtype)
    place[free_at] = np.arange(free_at.size)
    counts = np.zeros_like(offsets)
    paths_on(offsets, index, weight, place, True, counts, index[:0], weight[:0])
    kept = np.cumsum(counts)
    paths = (kept, np.empty(kept[-1], index.dtype), np.empty(kept[-1]))
    paths_on(offsets, index, weight, place, False, *paths)
    shape = model.grid.shape
    ijk = np.stack(np.unravel_index(free_at, shape), axis=1)
    lower, upper = (np.empty((free_at.size, 3), np.int64) for _ in range(2))
    for axis in range(3):
        for step, out in ((-1, lower), (1, upper)):
            nb = ijk.copy()
            nb[:, axis] += step
            inside = (nb[:, axis] >= 0) & (nb[:, axis] < shape[axis])
            flat = np.ravel_multi_index(tuple(np.where(inside[:, None], nb, 0).T), shape)
            out[:, axis] = np.where(inside, place[flat], -2)
    return _FreeVoxels(free_at, paths, lower, upper, model.empty_faces)


def _free_objective(model, free, z, alpha, smoothness, sparsity, workspace):
    """:func:`objective` at x = z on the free voxels (:class:`_FreeVoxels`), 0 elsewhere:
    the value and the gradient at the free voxels, the same terms (summed in another
    order: equal to round-off), in work proportional to the free voxels and their paths
    rather than the crop's box."""
    z = np.ascontiguousarray(z, dtype=np.float64)
    offsets, index, weight = free.paths
    depth = np.empty(model.n_rays)
    path_depths(offsets, index, weight, z, depth)
    trans = np.exp(-depth)
    terms = model.poisson(trans, alpha, mu=False, workspace=workspace)
    value = 0.5 * float(terms["deviance"].sum())
    chunks = max(1, min(numba.get_num_threads(), model.n_rays // 4096 + 1))
    spread = np.zeros((chunks, z.size))
    path_spread(offsets, index, weight, -terms["grad_t"] * trans, spread)
    grad = spread[0] if chunks == 1 else spread.sum(axis=0)
    decay = np.exp(-z)
    p = 1.0 - decay
    if smoothness:
        g_tv = np.empty_like(p)
        value += smoothness * float(tv_free_terms(p, free.lower, free.upper, _TV_EPS,
                                                  free.faces[0], free.faces[1], g_tv))
        grad += smoothness * g_tv * decay
    value += sparsity * float(p.sum())
    grad += sparsity * decay
    return value, grad


def _check_fit_options(smoothness, sparsity, max_depth, iterations):
    for name, value in (("smoothness", smoothness), ("sparsity", sparsity)):
        if not (np.isfinite(value) and value >= 0):
            raise InputError(name, f"expected a number >= 0, found {value}")
    if not (np.isfinite(max_depth) and max_depth > 0):
        raise InputError("max_depth", f"expected a number > 0, found {max_depth}")
    if int(iterations) != iterations or iterations < 0:
        raise InputError("iterations", f"expected an integer >= 0, found {iterations}")


def fit_occupancy(model, x0=None, smoothness=3.0, sparsity=0.0, iterations=60,
                  fit_alpha=False, alpha_rounds=1, max_depth=5.0, n_spots=None, crop=None,
                  free=None, progress=False, cropped=None):
    """Fit the optical depth of every voxel to the stack (see the module notes).

    Parameters
    ----------
    model : TransientModel
    x0 : (nx, ny, nz) float, optional
        Start (optical depth per voxel length; default 0: all empty).
    smoothness : float
        Weight of the total-variation prior on p, nats per unit jump across a face.
    sparsity : float
        Weight of ``sum p``, nats per occupied voxel.
    iterations : int
        L-BFGS-B iterations at most (of the first round; later rounds half as many).
    fit_alpha : bool
        Refit alpha: before the fit and ``alpha_rounds`` times after it, the
        maximum-likelihood alpha given the current rays, each lit (T > 0.5) or blocked
        (:func:`alpha_given_transmittance`), each time followed by a fit of x from where
        it was (later rounds: a quarter of the iterations). (A joint fit is degenerate: a
        larger alpha with a thin fog along every ray explains the data as well.) False:
        keep ``model.alpha``.
    alpha_rounds : int
    max_depth : float
        Upper bound of x (p <= 1 - exp(-max_depth)).
    n_spots : int, optional
        L, for the shape of the per-segment residuals (default: the largest spot index
        of the rays + 1).
    crop : ((3,) int, (3,) int), optional
        Free voxels ``lo:hi`` (:func:`crop_box` of the start); every other voxel is fixed
        at x = 0 (empty; x0 there is ignored). The fit runs on
        :meth:`TransientModel.crop`, whose objective and gradient are the whole model's
        at x = 0 outside the box, over fewer voxels and rays; the result is on the whole
        grid, with every segment's residual. Default: every voxel is free.
    free : (nx, ny, nz) bool, optional
        The voxels the fit may change (in ``crop``), the optimiser's only variables; the
        others stay at x = 0 (x0 there is ignored). Default: every voxel (of the crop).
    progress : bool or None
        A bar of the L-BFGS-B iterations (None: on a terminal only).
    cropped : TransientModel, optional
        ``model.crop(*crop)``, perhaps with its paths stored, when already built (to
        score the result on it too, :func:`occupancy_deviances`).

    Returns
    -------
    fit : LikelihoodFit
    """
    _check_fit_options(smoothness, sparsity, max_depth, iterations)
    grid = model.grid
    n = grid.n_voxels
    x = np.zeros(n) if x0 is None else np.clip(np.asarray(x0, float).ravel(), 0, max_depth)
    if x.size != n:
        raise InputError("x0", f"expected {n} voxels, found {x.size}")
    fit_model, box, xs = _cropped(model, x, crop, cropped)
    free_at, xs = _free_indices(free, grid, box, xs)
    fit_model = fit_model.with_paths()
    xs, alpha, res, nit, history, evaluations = _fit_rounds(
        fit_model, xs, model.alpha, smoothness, sparsity, iterations, fit_alpha,
        alpha_rounds, max_depth, progress, _free_voxels_of(fit_model, free_at) or free_at)
    if crop is None:
        x = xs
    else:
        x = np.zeros(grid.shape)
        x[box] = xs.reshape(fit_model.grid.shape)
    op = model.operator
    L = int(op.ray_l.max()) + 1 if n_spots is None and len(op.ray_l) else int(n_spots or 1)
    resid, dev, nbins, _, expected = _residuals(model, fit_model, xs, alpha,
                                                (L, op.n_detectors))
    prob = (1.0 - np.exp(-x)).reshape(grid.shape)
    params = {"smoothness": float(smoothness), "sparsity": float(sparsity),
              "max_depth": float(max_depth), "fit_alpha": bool(fit_alpha),
              "alpha_history": history, "evaluations": evaluations,
              "expected_deviance": expected,
              "message": str(res.message), **_sizes(model, fit_model, free_at, crop)}
    return LikelihoodFit(grid=grid, probability=prob, depth=x.reshape(grid.shape),
                         occupied=prob >= 0.5, alpha=alpha, ray_residual=resid,
                         transient_deviance=dev, read_bins=nbins, objective=float(res.fun),
                         iterations=nit, params=params)


def carving_fit(model, occupied, max_depth=5.0, n_spots=None):
    """A :class:`LikelihoodFit` of the occupancy ``occupied`` itself: optical depth
    ``max_depth`` in its voxels, 0 elsewhere; the residuals and deviances are those of
    its rays, each lit or blocked.

    Parameters
    ----------
    model : TransientModel
    occupied : (nx, ny, nz) bool
    max_depth : float
    n_spots : int, optional
        L (see :func:`fit_occupancy`).

    Returns
    -------
    fit : LikelihoodFit
        ``iterations`` 0; ``params['message']`` says the fit was not run.
    """
    occupied = np.asarray(occupied, bool)
    if occupied.shape != model.grid.shape:
        raise InputError("occupied", f"expected shape {model.grid.shape}, found "
                         f"{occupied.shape}")
    x = np.where(occupied, float(max_depth), 0.0)
    op = model.operator
    L = int(op.ray_l.max()) + 1 if n_spots is None and len(op.ray_l) else int(n_spots or 1)
    resid, dev, nbins, _, expected = _residuals(model, model, x, model.alpha,
                                                (L, op.n_detectors))
    value = 0.5 * float(dev.sum())
    params = {"smoothness": 0.0, "sparsity": 0.0, "max_depth": float(max_depth),
              "expected_deviance": expected,
              "fit_alpha": False, "alpha_history": [model.alpha],
              "window_sigmas": model.window_sigmas, "evaluations": 0,
              "message": "not fitted: noiseless stack with every ray decided (its "
                         "likelihood ranks no consistent occupancy above the carving)",
              "read_bins": int(len(model.counts)), "rays": model.n_rays}
    return LikelihoodFit(grid=model.grid, probability=(1.0 - np.exp(-x)),
                         depth=x, occupied=occupied.copy(), alpha=model.alpha,
                         ray_residual=resid, transient_deviance=dev, read_bins=nbins,
                         objective=value, iterations=0, params=params)


def occupied_level(model, fit, max_depth=5.0, levels=LEVELS, scorer=None, also=None):
    """The fit at the lowest of ``levels`` whose occupied voxels explain the counts at
    least as well as at the first.

    The total-variation prior spreads the fitted surface over a voxel or two, and with
    few photons per ray the object's voxels settle between p = 0.2 and 0.5: a wider
    solid explains the counts as well as or better than the 0.5 level set, whose voxels
    then leave out part of the object. Each level set, cavities filled, is scored as an
    opaque occupancy by the Poisson deviance of the counts (:func:`occupancy_deviance`);
    the lowest level whose deviance is not above the first level's is kept (the highest
    level of the same solid, where several give it), so that the result is the largest
    of these solids the counts do not speak against (a carving keeps every voxel no lit
    ray crosses, in the same spirit).

    Parameters
    ----------
    model : TransientModel
        The fit's model (its alpha and dark levels).
    fit : LikelihoodFit
    max_depth : float
    levels : sequence of float
        Decreasing, in (0, 1).
    scorer : TransientModel, optional
        See :func:`occupancy_deviances` (e.g. the crop the fit ran on).
    also : dict of str -> (nx, ny, nz) bool, optional
        Other occupancies to score in the same pass (e.g. the carving the fit is checked
        against), their deviances in ``params['deviance']``.

    Returns
    -------
    fit : LikelihoodFit
        ``fit`` with ``level``, ``occupied`` (and ``params['level_deviance']``, each
        level's deviance) at the chosen level.
    """
    levels = [float(v) for v in levels]
    if not levels or any(not 0 < v < 1 for v in levels) or levels != sorted(levels)[::-1]:
        raise InputError("levels", f"expected decreasing levels in (0, 1), found {levels}")
    also = {str(k): v for k, v in (also or {}).items()}
    solids = {v: fill_cavities(fit.probability >= v) for v in levels}
    scored = occupancy_deviances(model, {**solids, **also}, max_depth, scorer)
    deviance = {v: scored[v] for v in levels}
    level = min(v for v in levels if deviance[v] <= deviance[levels[0]])
    # the highest level of the same solid: no lower than the voxels need
    level = next(v for v in levels if np.array_equal(solids[v], solids[level]))
    extra = {"deviance": {k: scored[k] for k in also}} if also else {}
    return replace(fit, level=level, occupied=fit.probability >= level,
                   params={**fit.params, "level_deviance": deviance, **extra})


def occupancy_deviances(model, occupancies, max_depth=5.0, scorer=None):
    """:func:`occupancy_deviance` of several occupancies, scored on one crop of the model
    to the box around them all with its path matrix stored (the crop's deviances are the
    whole model's to round-off, from fewer rays and one traversal for them all).

    Parameters
    ----------
    model : TransientModel
    occupancies : dict of key -> (nx, ny, nz) bool
    max_depth : float
    scorer : TransientModel, optional
        A crop of ``model`` (:meth:`TransientModel.crop`, its paths best stored) to score
        on where its box holds every occupied voxel, instead of a new crop.

    Returns
    -------
    deviances : dict of key -> float
    """
    occupancies = {k: np.asarray(v, bool) for k, v in occupancies.items()}
    if any(v.shape != model.grid.shape for v in occupancies.values()):
        raise InputError("occupied", f"expected shape {model.grid.shape}, found "
                         f"{[v.shape for v in occupancies.values()]}")
    union = np.logical_or.reduce(list(occupancies.values()))
    given, scorer, box = scorer, model, (slice(None),) * 3
    if union.any():
        lo, hi = crop_box(union, 0)
        if given is not None and given.parent == model.grid and \
                np.all(np.asarray(given.box[0]) <= lo) and \
                np.all(hi <= np.asarray(given.box[1])):
            scorer, box = given, tuple(map(slice, *given.box))
        else:
            scorer, box = model.crop(lo, hi).with_paths(), tuple(map(slice, lo, hi))
    return {k: occupancy_deviance(scorer, v[box], max_depth)
            for k, v in occupancies.items()}


def occupancy_deviance(model, occupied, max_depth=5.0):
    """The Poisson deviance of the model's read bins given an opaque occupancy: depth
    ``max_depth`` in the voxels ``occupied``, 0 elsewhere (the data term of
    :func:`objective`, times 2, with no prior); lower explains the counts better.

    Parameters
    ----------
    model : TransientModel
    occupied : (nx, ny, nz) bool
    max_depth : float

    Returns
    -------
    deviance : float
    """
    occupied = np.asarray(occupied, bool)
    if occupied.shape != model.grid.shape:
        raise InputError("occupied", f"expected shape {model.grid.shape}, found "
                         f"{occupied.shape}")
    x = np.where(occupied, float(max_depth), 0.0)
    terms = model.poisson(np.exp(-model.depths(x)), model.alpha, mu=False)
    return float(terms["deviance"].sum())
