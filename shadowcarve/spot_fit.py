"""Laser spot positions fitted to whole transients, where several spots are on at once.

With several spots on in one measurement, a detector point's transient holds a pulse of
every spot whose segment to it is lit, and the pulses of different spots overlap: the
arrival model of :mod:`shadowcarve.calibration`, fitted to the pulses that stand alone,
sees few pulses of some spots and leaves them centimetres off. Here each measurement's
transients are fitted whole::

    y_s(t) = b_s + sum_l a_ls p(t - tau_ls(x_l)),      0 <= a_ls <= BOX alpha w_ls

with ``p`` the response binned like the counts, ``tau_ls`` the two-bounce arrival
``(|x_l - g| + |s - x_l| + |s - h|) / c`` plus the delay and the point's offset, ``x_l``
the spot on its wall (two coordinates), ``b_s`` the point's dark level (its bins away from
the pulse train) and ``a_ls`` the ray's amplitude: 0 where shadowed, at most ``BOX``
times the radiance model's ``alpha w_ls`` (``alpha`` the measurement's median ratio at the
written spots), so that one pulse cannot take the photons of two.

For given spots the amplitudes are a small bounded least-squares problem per detector
point (coordinate descent); the spots follow by Gauss-Newton steps in the amplitude-
weighted pulse derivatives, at most ``STEP`` response widths each, coarse to fine: the
counts and the response are smoothed to ``LEVELS`` times the response's width (and binned
as coarsely) first, so that spots tens of millimetres off are in reach. These passes weigh
each bin by its inverse count (Neyman's chi-square) and hold each spot near its written
position by a Gaussian prior of ``SPOT_PRIOR`` metres: where the path through a spot is
near stationary, moving the spot along its wall barely changes the arrivals, and without
the prior such a spot may wander to a distant minimum. A last pass at the response's own
width, unweighted and without the prior, places the spots. Two spots of a measurement may
swap places nearly without changing its counts (their pulses trade places too); where the
fitted spots lie nearer to one another's written positions, the reassignment with the
higher posterior (weighted chi-square and the prior) is kept.

A measurement's spots are taken when they explain its counts better than the written ones
by the likelihood-ratio test of :mod:`shadowcarve.calibration` (weighted chi-square, two
degrees of freedom per spot on); each spot's standard deviation is from the inverse of the
weighted normal equations.
"""

import math
import time
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d
from scipy.optimize import linear_sum_assignment
from scipy.spatial.distance import cdist

from ._kernels import transient_terms
from .errors import InputError
from .geometry import SPEED_OF_LIGHT, radiance_weights
from .progress import progress_bar
from .response import response_extent

__all__ = ["SpotFit", "fit_spots", "LEVELS", "SPOT_PRIOR", "BOX"]

#: widths (times the response's) of the passes; the last is the response's own
LEVELS = (4.0, 2.0, 1.0)
#: metres: the prior on each spot's displacement in the weighted passes
SPOT_PRIOR = 0.005
#: an amplitude is at most this many times the radiance model's at the measurement's alpha
BOX = 1.5
#: a Gauss-Newton step moves a spot at most this many response widths (times c)
STEP = 0.3
#: a pass ends when no spot moves more than this many response widths (times c) in a
#: step; the coarse passes need only reach the next one's basin
TOLERANCE, COARSE_TOLERANCE = 0.02, 0.1
#: Gauss-Newton steps per pass at most
MAX_STEPS = 20
#: sweeps of the amplitudes' coordinate descent
SWEEPS = 50
#: relative Levenberg damping of the normal equations
DAMPING = 1e-3


@dataclass(frozen=True, eq=False)
class SpotFit:
    """The spots fitted to whole transients.

    Attributes
    ----------
    laser_points : (L, 3) float
        Metres: the fitted spots (written where no measurement was fitted).
    sigma : (L,) float
        Metres: rms error of each fitted spot (NaN where not fitted).
    chi2_written, chi2_fitted : (K,) float
        Each measurement's weighted chi-square at the written and at the fitted spots
        (NaN where not fitted).
    dof : (K,) int
        Twice the spots on in each measurement.
    seconds : float
    """

    laser_points: np.ndarray
    sigma: np.ndarray
    chi2_written: np.ndarray
    chi2_fitted: np.ndarray
    dof: np.ndarray
    seconds: float


def fit_spots(stack, table, basis, delay=0.0, offsets=None, excluded=None, progress=None):
    """Fit the spots of every measurement with several spots on to its whole transients.

    Parameters
    ----------
    stack : TransientStack
        Its counts (pile-up corrected where it needs it) and geometry.
    table : (N,) float
        The response as a kernel table (:func:`shadowcarve.response.kernel_table` of a
        sampled response; ``len > 1``).
    basis : (L, 2, 3) float
        Unit directions each spot moves in, on its wall.
    delay : float
        Seconds added to every arrival.
    offsets : (S,) float, optional
        Seconds added to each detector point's arrivals.
    excluded : (S,) bool, optional
        Detector points left out.
    progress : bool or None

    Returns
    -------
    fit : SpotFit
    """
    start = time.perf_counter()
    g = stack.geometry
    L, S, K = stack.n_spots, stack.n_detectors, stack.n_measurements
    table = np.ascontiguousarray(table, np.float64)
    if table.ndim != 1 or table.size < 4:
        raise InputError("table", "expected a sampled kernel table (len > 3)")
    basis = np.asarray(basis, np.float64)
    if basis.shape != (L, 2, 3):
        raise InputError("basis", f"expected shape ({L}, 2, 3), found {basis.shape}")
    offsets = np.zeros(S) if offsets is None else np.asarray(offsets, np.float64)
    excluded = np.zeros(S, bool) if excluded is None else np.asarray(excluded, bool)
    if offsets.shape != (S,) or excluded.shape != (S,):
        raise InputError("offsets", f"expected offsets and excluded of shape ({S},)")
    points = np.array(g.laser_points, np.float64)
    sigma = np.full(L, np.nan)
    chi_w, chi_f = np.full(K, np.nan), np.full(K, np.nan)
    dof = 2 * stack.patterns.sum(axis=1).astype(np.int64)
    with progress_bar(total=K, desc="spots", unit="meas", show=progress, leave=False) as bar:
        for k in range(K):
            on = stack.spots_on(k)
            if len(on) > 1:
                fit = _Measurement(stack, k, on, table, basis, delay, offsets, excluded)
                points[on], sigma[on], chi_w[k], chi_f[k] = fit.solve()
            bar.update(1)
    return SpotFit(laser_points=points, sigma=sigma, chi2_written=chi_w, chi2_fitted=chi_f,
                   dof=dof, seconds=time.perf_counter() - start)


def arrivals(points, geometry, basis):
    """Arrival times (n, S) of spots ``points`` (n, 3) at every detector point and their
    derivatives (n, S, 2) along each spot's ``basis`` (n, 2, 3): seconds, seconds per
    metre."""
    to_spot = points - geometry.laser_origin
    first = np.linalg.norm(to_spot, axis=1)
    seg = points[:, None, :] - geometry.detector_points[None]
    length = np.linalg.norm(seg, axis=2)
    last = np.linalg.norm(geometry.detector_points - geometry.camera_origin, axis=1)
    tau = (first[:, None] + length + last[None]) / SPEED_OF_LIGHT
    grad = (to_spot / first[:, None])[:, None, :] + seg / length[..., None]
    return tau, np.einsum("lsx,lcx->lsc", grad, basis) / SPEED_OF_LIGHT


def _blurred(table, sigma):
    """The kernel table convolved with a Gaussian of ``sigma`` seconds."""
    if sigma <= 0:
        return table
    dt = table[1]
    pad = int(math.ceil(4.0 * sigma / dt))
    density = np.concatenate([np.zeros(pad), np.diff(table[2:]), np.zeros(pad)])
    density = gaussian_filter1d(density, sigma / dt, mode="constant")
    cdf = np.concatenate([[0.0], np.cumsum(density)])
    return np.concatenate([[table[0] - pad * dt, dt], cdf / cdf[-1]])


@dataclass(frozen=True, eq=False)
class _Level:
    """The counts and the response at one width: counts (S, T') in bins ``factor`` times
    the stack's, the response smoothed to ``width`` times its own."""

    counts: np.ndarray
    bin_width: float
    table: np.ndarray
    lo: float
    hi: float
    width: float
    factor: int


def _level(counts, table, sigma, bin_width, width):
    """The counts (S, T) and the response at ``width`` times the response's ``sigma``."""
    extra = sigma * math.sqrt(max(width ** 2 - 1.0, 0.0))
    f = max(int(width), 1)
    T = counts.shape[1] // f          # binned, then smoothed (in the coarse bins)
    y = counts[:, :T * f].reshape(len(counts), T, f).sum(axis=2)
    if extra > 0:
        y = gaussian_filter1d(y, extra / (bin_width * f), axis=1, mode="constant")
    y = np.ascontiguousarray(y)
    tab = _blurred(table, extra)
    lo, hi = response_extent(tab, 4.0)
    return _Level(y, bin_width * f, tab, lo, hi, width, f)


class _Measurement:
    """One measurement's fit (module notes): its spots, counts and model."""

    def __init__(self, stack, k, on, table, basis, delay, offsets, excluded):
        g = stack.geometry
        self.geometry, self.on, self.t0 = g, on, float(stack.t0)
        self.basis, self.shift = basis[on], delay + offsets
        self.written = np.array(g.laser_points[on], np.float64)
        counts = np.asarray(stack.measurement(k), np.float64)
        self.sigma = (response_extent(table, 1.0)[1] - response_extent(table, 1.0)[0]) / 2
        self.keep = ~excluded
        self.cache = {}
        self.steps = 0
        self.levels = {w: _level(counts, table, self.sigma, stack.bin_width, w)
                       for w in LEVELS + (1.0,)}
        tau = arrivals(self.written, g, self.basis)[0] + self.shift[None]
        lo, hi = response_extent(table, 4.0)
        bins = self.t0 + stack.bin_width * np.arange(counts.shape[1])
        margin = 0.3e-9
        away = ((bins[None] < (tau.min(0) + lo - margin)[:, None]) |
                (bins[None] > (tau.max(0) + hi + margin)[:, None]))
        self.dark = (counts * away).sum(1) / np.maximum(away.sum(1), 1)
        self.amax = np.full((len(self.keep), len(on)), np.inf)
        a = self.terms(self.levels[1.0], tau, weighted=False)[1]
        w = radiance_weights(g, on).T
        alpha = float(np.median((a / w)[a > 0])) if np.any(a > 0) else 0.0
        self.amax = np.ascontiguousarray(BOX * alpha * w * self.keep[:, None])

    def weights(self, lvl, weighted):
        """(weights (S, T'), dark (S,), weighted square of the counts less dark (S,)) at
        level ``lvl``: the inverse counts (at least 1) or 1; 0 at excluded points."""
        key = (lvl.width, weighted)
        if key not in self.cache:
            y = lvl.counts
            wt = 1.0 / np.maximum(y, 1.0) if weighted else np.ones_like(y)
            wt = np.ascontiguousarray(wt * self.keep[:, None])
            dark = self.dark * lvl.factor
            self.cache[key] = wt, dark, (wt * (y - dark[:, None]) ** 2).sum(1)
        return self.cache[key]

    def terms(self, lvl, tau, weighted, amp=None):
        """(chi2, amplitudes, M, grad) of the counts at level ``lvl`` for arrivals
        ``tau``; with ``amp`` given, the derivatives' terms at those amplitudes."""
        y = lvl.counts
        S, n = y.shape[0], tau.shape[0]
        wt, dark, sq = self.weights(lvl, weighted)
        G, M = np.zeros((S, n, n)), np.zeros((S, n, n))
        b, grad, chi2 = np.zeros((S, n)), np.zeros((S, n)), np.zeros(S)
        derivatives = amp is not None
        amp = np.zeros((S, n)) if amp is None else amp
        transient_terms(np.ascontiguousarray(tau), y, wt, dark, sq,
                        self.t0, lvl.bin_width, lvl.table, lvl.lo, lvl.hi, self.amax, amp,
                        G, b, M, grad, chi2, derivatives, SWEEPS)
        return float(chi2.sum()), amp, M, grad

    def solve(self):
        """(points (n, 3), sigma (n,), chi2 written, chi2 fitted)."""
        points = self.written.copy()
        for w in LEVELS:
            points = self.descend(points, self.levels[w], weighted=True, prior=SPOT_PRIOR,
                                  tolerance=TOLERANCE if w == LEVELS[-1] else
                                  COARSE_TOLERANCE)
        points = self.descend(points, self.levels[1.0], weighted=False, prior=None,
                              tolerance=TOLERANCE)
        points = self.unswap(points)
        chi_w, H, _ = self.normal(self.written, self.levels[1.0])
        chi_f, H, _ = self.normal(points, self.levels[1.0])
        n = len(self.on)
        try:
            cov = np.linalg.inv(H)
            sigma = np.sqrt(np.maximum(cov[np.arange(0, 2 * n, 2), np.arange(0, 2 * n, 2)] +
                                       cov[np.arange(1, 2 * n, 2), np.arange(1, 2 * n, 2)],
                                       0.0))
        except np.linalg.LinAlgError:
            sigma = np.full(n, np.nan)
        return points, sigma, chi_w, chi_f

    def unswap(self, points):
        """``points`` or, where the fitted spots lie nearer to one another's written
        positions, the same positions reassigned (and polished) if that has the higher
        posterior: spots that swap places change the counts little (their pulses trade
        places too), and the prior decides."""
        order = linear_sum_assignment(cdist(points, self.written, "sqeuclidean"))[1]
        if np.array_equal(order, np.arange(len(order))):
            return points
        swapped = np.empty_like(points)
        swapped[order] = points
        swapped = self.descend(swapped, self.levels[1.0], weighted=False, prior=None,
                               tolerance=TOLERANCE)

        def posterior(p):
            return (self.normal(p, self.levels[1.0])[0] +
                    float(((p - self.written) ** 2).sum()) / SPOT_PRIOR ** 2)

        return swapped if posterior(swapped) < posterior(points) else points

    def normal(self, points, lvl, weighted=True):
        """Weighted chi-square, normal matrix (2n, 2n) and gradient (2n,) at ``points``."""
        tau, slopes = arrivals(points, self.geometry, self.basis)
        tau = tau + self.shift[None]
        chi2, amp, _, _ = self.terms(lvl, tau, weighted)
        chi2, amp, M, grad = self.terms(lvl, tau, weighted, amp)
        E = np.ascontiguousarray((amp.T[:, :, None] * slopes).transpose(1, 2, 0))
        n = len(self.on)
        H = np.empty((n, 2, n, 2))
        for c in range(2):
            for d in range(2):
                H[:, c, :, d] = np.einsum("sl,slm,sm->lm", E[:, c], M, E[:, d])
        return chi2, H.reshape(2 * n, 2 * n), np.einsum("sl,slc->lc", grad,
                                                        E.transpose(0, 2, 1)).reshape(-1)

    def descend(self, points, lvl, weighted, prior, tolerance):
        """Gauss-Newton steps at one level from ``points`` (n, 3); a step that does not
        lower the objective is halved (down to an eighth), else the pass ends."""
        n = len(self.on)
        reach = STEP * self.sigma * lvl.width * SPEED_OF_LIGHT

        def objective(p):
            tau = arrivals(p, self.geometry, self.basis)[0] + self.shift[None]
            chi2 = self.terms(lvl, tau, weighted)[0]
            if prior:
                chi2 += float(((p - self.written) ** 2).sum()) / prior ** 2
            return chi2

        current = objective(points)
        for _ in range(MAX_STEPS):
            _, H, grad = self.normal(points, lvl, weighted)
            if prior:
                disp = np.einsum("lx,lcx->lc", points - self.written, self.basis).reshape(-1)
                H = H + np.eye(2 * n) / prior ** 2
                grad = grad - disp / prior ** 2
            step = np.linalg.solve(H + DAMPING * np.diag(np.diag(H)) +
                                   1e-300 * np.eye(2 * n), grad).reshape(n, 2)
            size = np.linalg.norm(step, axis=1, keepdims=True)
            step *= np.minimum(1.0, reach / np.maximum(size, 1e-300))
            move = np.einsum("lc,lcx->lx", step, self.basis)
            for scale in (1.0, 0.5, 0.25, 0.125):
                trial = objective(points + scale * move)
                if trial < current:
                    break
            else:
                break
            points, current = points + scale * move, trial
            self.steps += 1
            if scale * size.max() < tolerance * self.sigma * lvl.width * SPEED_OF_LIGHT:
                break
        return points
