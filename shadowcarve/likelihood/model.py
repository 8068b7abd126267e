"""The likelihood's data: the read bins of a stack and the rays that light them.

:func:`transient_model` precomputes, once per stack and grid, what every evaluation of
the Poisson likelihood reads (the model is described in :mod:`shadowcarve.likelihood`):
the bins inside some ray's window, each ray's pulse on them, the pulses of the rays that
miss the grid, the dark counts. :class:`TransientModel` evaluates the expected counts and
the Poisson terms of per-ray transmittances, and crops itself to a box of voxels.
"""

import functools
from dataclasses import dataclass, field, replace

import numba
import numpy as np

from .._kernels import (add_pulses, compact_paths, fill_pulses, gather_windows, path_bounds,
                        path_depths, path_matrix, path_spread,
                        poisson_terms, pulses_on_bins, ray_depths, ray_zscores,
                        saturated_terms, spread_depths, transient_flags, unit_rates,
                        window_layout)
from ..errors import InputError
from ..gating import dark_levels
from ..io.stack import bad_detector_mask
from ..memory import available_bytes
from ..operator import shadow_operator
from ..response import response_extent
from ..voxels import Grid, rays_in_box

__all__ = ["TransientModel", "PoissonWorkspace", "transient_model", "expected_deviance",
           "PATHS_MAX_BYTES",
           "PATHS_MEMORY_FRACTION"]

#: Most memory the stored path matrix of a model may take (bytes), and at most this
#: fraction of the available memory; above, every evaluation traverses the rays again.
PATHS_MAX_BYTES = 4 * 2**30
PATHS_MEMORY_FRACTION = 0.25


@dataclass(frozen=True, eq=False)
class TransientModel:
    """The read bins of a stack and the rays that light them, on a grid.

    Transients are ``q = k * S + s``. Flat arrays over the read bins of all transients
    (transient q owns ``bin_offsets[q]:bin_offsets[q + 1]``); rays as in the
    :class:`~shadowcarve.operator.ShadowOperator` (``operator``), ray r's window
    starting at flat position ``ray_pos[r]`` over ``ray_len[r]`` bins.

    Attributes
    ----------
    operator : ShadowOperator
        Rays (segments entering the grid) and the grid.
    bin_offsets : (Q + 1,) int
    bins : (B,) int
        Time bin index of each read bin.
    counts : (B,) float
        Measured counts.
    background : (B,) float
        Per unit alpha: pulses of the rays that miss the grid (always lit).
    dark : (Q,) float
        Dark counts per bin of each transient.
    ray_offsets : (Q + 1,) int
        Rays of transient q: ``ray_offsets[q]:ray_offsets[q + 1]``.
    ray_pos, ray_len, pulse_offsets : (R,) int, (R,) int, (R + 1,) int
    pulses : (P,) float
        IRF mass of ray r in its window bins: ``pulses[pulse_offsets[r]:][:ray_len[r]]``.
    unit_amps : (R,) float
        ``g_ks w(l, s)``: expected photons of each unoccluded ray per unit alpha.
    alpha : float
        Radiance scale the model was built with (a start when it is fitted).
    window_sigmas : float
    radius : float
        Path weights (voxels): a ray crossing a voxel passes through the ball of this
        radius at its centre over a chord; 0: the length inside the cube.
    saturated : (Q,) float
        ``sum n log n - n`` over each transient's read bins (the deviance's constant;
        computed when not given).
    parent : Grid, optional
        For a crop (:meth:`crop`): the whole grid, of which ``grid`` is the voxels
        ``box[0]:box[1]``; the parent's other voxels are fixed empty (x = 0), and the rays
        that miss ``grid`` are in ``background`` (always lit). None: the model's grid is
        the whole volume.
    box : ((3,) int, (3,) int), optional
        The crop's voxel index range in ``parent``.
    paths : ((R + 1,) int, (N,) int, (N,) float), optional
        The stored path matrix ``D`` (:meth:`with_paths`): every ray's voxels and path
        weights; None: every evaluation traverses the grid.
    has_background : (Q,) bool
        Whether each transient has background (derived).
    max_bins : int
        The most read bins of one transient (derived).
    """

    operator: object
    bin_offsets: np.ndarray
    bins: np.ndarray
    counts: np.ndarray
    background: np.ndarray
    dark: np.ndarray
    ray_offsets: np.ndarray
    ray_pos: np.ndarray
    ray_len: np.ndarray
    pulse_offsets: np.ndarray
    pulses: np.ndarray
    unit_amps: np.ndarray
    alpha: float
    window_sigmas: float
    radius: float = 0.4
    saturated: np.ndarray = None
    parent: object = None
    box: tuple = None
    paths: tuple = field(default=None, repr=False)
    has_background: np.ndarray = field(default=None, init=False, repr=False)
    max_bins: int = field(default=0, init=False, repr=False)

    def __post_init__(self):
        # derived once, at construction (the frozen-dataclass idiom)
        if self.saturated is None:
            sat = np.empty(len(self.dark))
            saturated_terms(self.bin_offsets, self.counts, sat)
            object.__setattr__(self, "saturated", sat)
        has = np.empty(len(self.dark), np.bool_)
        most = transient_flags(self.bin_offsets, self.background, has)
        object.__setattr__(self, "has_background", has)
        object.__setattr__(self, "max_bins", int(most))

    @property
    def grid(self):
        return self.operator.grid

    @property
    def empty_faces(self):
        """(2, 3) bool: faces of the grid beyond which lie voxels fixed empty (a crop's
        surroundings in its parent): lower faces, upper faces."""
        if self.box is None:
            return np.zeros((2, 3), bool)
        lo, hi = self.box
        return np.array([np.asarray(lo) > 0, np.asarray(hi) < self.parent.shape])

    @property
    def n_rays(self):
        return len(self.ray_pos)

    def depths(self, x):
        """(R,) optical depth ``sum_v x_v len_rv / h`` of every ray."""
        x = np.ascontiguousarray(np.asarray(x, np.float64).ravel())
        if x.size != self.grid.n_voxels:
            raise InputError("x", f"expected {self.grid.n_voxels} voxels, found {x.size}")
        op, g = self.operator, self.grid
        out = np.empty(self.n_rays)
        paths = self.paths
        if paths is not None:
            path_depths(*paths, x, out)
        else:
            ray_depths(op.starts, op.ends, np.asarray(g.origin, float), g.voxel_size,
                       *g.shape, self.radius, x, out)
        return out

    def spread(self, values):
        """(n_voxels,) ``D^T values``: each ray's value times its length in each voxel / h."""
        values = np.ascontiguousarray(values, dtype=np.float64)
        if values.shape != (self.n_rays,):
            raise InputError("values", f"expected shape ({self.n_rays},), found "
                             f"{values.shape}")
        op, g = self.operator, self.grid
        chunks = max(1, min(numba.get_num_threads(), len(values) // 4096 + 1))
        out = np.zeros((chunks, g.n_voxels))
        paths = self.paths
        if paths is not None:
            path_spread(*paths, values, out)
        else:
            spread_depths(op.starts, op.ends, np.asarray(g.origin, float), g.voxel_size,
                          *g.shape, self.radius, values, out)
        return out[0] if chunks == 1 else out.sum(axis=0)

    def with_paths(self, max_bytes=None):
        """This model with ``D`` stored (the non-zero path weights of every ray, one
        traversal), so that :meth:`depths` and :meth:`spread` read it instead of
        traversing the grid: the same numbers (the same traversal and weights, summed in
        the same order).

        Parameters
        ----------
        max_bytes : float, optional
            Most bytes it may take (default: ``PATHS_MAX_BYTES`` and at most
            ``PATHS_MEMORY_FRACTION`` of the available memory).

        Returns
        -------
        model : TransientModel
            With :attr:`paths`; this model itself when ``D`` is already stored or would
            take more than ``max_bytes`` (then :attr:`paths` stays None).
        """
        if self.paths is not None:
            return self
        op, g = self.operator, self.grid
        args = (op.starts, op.ends, np.asarray(g.origin, float), g.voxel_size, *g.shape,
                self.radius, max(1, min(numba.get_num_threads(), self.n_rays)))
        itype = np.int32 if g.n_voxels < 2**31 else np.int64
        if max_bytes is None:
            avail = available_bytes()
            max_bytes = PATHS_MAX_BYTES if avail is None else min(
                PATHS_MAX_BYTES, PATHS_MEMORY_FRACTION * avail)
        paths = _paths_in_one_traversal(args, itype, max_bytes)
        if paths is None:                 # the bound is too much: count them first
            counts = np.empty(self.n_rays, np.int64)
            path_matrix(*args, counts, counts, np.empty(0, itype), np.empty(0), counts,
                        np.zeros(args[-1], np.int64))
            offsets = np.concatenate([[0], np.cumsum(counts)])
            if offsets[-1] * (8 + np.dtype(itype).itemsize) + offsets.nbytes > max_bytes:
                return self
            paths = (offsets, np.empty(offsets[-1], itype), np.empty(offsets[-1]))
            path_matrix(*args, offsets[:-1], counts, *paths[1:], counts.copy(),
                        np.zeros(args[-1], np.int64))
        return replace(self, paths=paths)

    def poisson(self, transmittance, alpha, mu=True, workspace=None):
        """Expected counts and Poisson terms for per-ray transmittances.

        Parameters
        ----------
        transmittance : (R,) float
        alpha : float
        mu : bool
            Return the expected counts (False: they stay in a per-transient scratch,
            which saves writing B numbers; the objective needs none).
        workspace : PoissonWorkspace, optional
            (With ``mu=False``.) Keep the terms between such calls on this model and
            recompute only the transients whose rays' transmittances changed (the rest
            are the same numbers): the arrays returned are then the workspace's,
            overwritten by its next call.

        Returns
        -------
        terms : dict
            ``mu`` (B,) expected counts on the read bins (with ``mu=True``);
            ``deviance`` (Q,) Poisson deviance of each transient; ``grad_t`` (R,)
            d(deviance / 2) / dT_r; ``grad_log_alpha`` float, its derivative with respect
            to log alpha.
        """
        t = np.ascontiguousarray(transmittance, dtype=np.float64)
        if t.shape != (self.n_rays,):
            raise InputError("transmittance", f"expected shape ({self.n_rays},), found "
                             f"{t.shape}")
        Q, alpha = len(self.dark), float(alpha)
        out = np.empty(len(self.counts) if mu else 0)
        reuse = workspace is not None and not mu
        kept = workspace.terms_of(self) if reuse else None
        if kept is None or kept["alpha"] != alpha:
            kept = {"alpha": alpha, "trans": np.empty(0), "nll": np.empty(Q),
                    "ga": np.empty(Q), "dev": np.empty(Q), "grad_t": np.empty(self.n_rays)}
        poisson_terms(self.bin_offsets, self.counts, self.background, self.has_background,
                      self.dark, self.ray_offsets, self.ray_pos, self.ray_len,
                      self.pulse_offsets, self.pulses, self.unit_amps, alpha, t,
                      self.saturated, self.max_bins, kept["trans"], out, kept["nll"],
                      kept["grad_t"], kept["ga"], kept["dev"])
        if reuse:
            workspace.keep(self, {**kept, "trans": t.copy()})
        terms = {"deviance": kept["dev"], "grad_t": kept["grad_t"],
                 "grad_log_alpha": float(kept["ga"].sum())}
        return {"mu": out, **terms} if mu else terms

    def unit_rates(self, transmittance):
        """(B,) expected counts per unit alpha above the dark counts, ``(mu - dark) /
        alpha``, of per-ray transmittances (R,)."""
        t = np.ascontiguousarray(transmittance, dtype=np.float64)
        if t.shape != (self.n_rays,):
            raise InputError("transmittance", f"expected shape ({self.n_rays},), found "
                             f"{t.shape}")
        out = np.empty(len(self.counts))
        unit_rates(self.bin_offsets, self.background, self.ray_offsets, self.ray_pos,
                   self.ray_len, self.pulse_offsets, self.pulses, self.unit_amps, t, out)
        return out

    def ray_zscores(self, mu):
        """(R,) matched-filter residual of each ray's pulse (see the module notes)."""
        out = np.empty(self.n_rays)
        ray_zscores(self.counts, mu, self.ray_pos, self.ray_len, self.pulse_offsets,
                    self.pulses, out)
        return out

    def dense(self, flat, k):
        """(S, T) transients of measurement k from values on the read bins (0 elsewhere)."""
        op = self.operator
        S, T = op.n_detectors, op.n_bins
        out = np.zeros((S, T))
        lo, hi = self.bin_offsets[k * S], self.bin_offsets[(k + 1) * S]
        rows = np.repeat(np.arange(S), np.diff(self.bin_offsets[k * S:(k + 1) * S + 1]))
        out[rows, self.bins[lo:hi]] = np.asarray(flat)[lo:hi]
        return out

    def crop(self, lo, hi):
        """The model on the voxels ``lo:hi`` of its grid, every other voxel fixed empty.

        The crop keeps every read bin (counts, dark counts, windows: the same data) and
        the rays that enter its box; the rays that miss it cross only voxels fixed at
        x = 0, so they are always lit (T = 1, whatever the fit does), and their pulses
        join ``background`` as those of the rays that miss the grid. So at any x that is
        0 outside the box the crop's expected counts, Poisson terms and (with
        :attr:`empty_faces` in the prior) objective are the whole model's, to round-off.

        Parameters
        ----------
        lo, hi : (3,) int
            Voxel index range (e.g. :func:`crop_box`), ``0 <= lo < hi <= shape``.

        Returns
        -------
        model : TransientModel
            On the sub-grid, with ``parent`` (the whole grid) and ``box``.
        """
        g = self.grid
        lo, hi = np.asarray(lo, np.int64), np.asarray(hi, np.int64)
        if lo.shape != (3,) or hi.shape != (3,) or np.any(lo < 0) or np.any(hi <= lo) \
                or np.any(hi > g.shape):
            raise InputError("crop", f"expected 0 <= lo < hi <= {g.shape}, found "
                             f"{lo.tolist()}, {hi.tolist()}")
        sub = Grid(origin=g.origin + lo * g.voxel_size, voxel_size=g.voxel_size,
                   shape=tuple(hi - lo))
        op = self.operator
        keep = rays_in_box(op.starts, op.ends, sub.origin, sub.upper)
        background = self.background.copy()   # + the dropped rays' pulses, lit
        add_pulses(background, np.flatnonzero(~keep), self.ray_pos, self.ray_len,
                   self.pulse_offsets, self.pulses, self.unit_amps)
        ray_len = self.ray_len[keep]
        pulse_offsets = np.concatenate([[0], np.cumsum(ray_len)])
        pulses = np.empty(pulse_offsets[-1])
        gather_windows(self.pulses, self.pulse_offsets[:-1][keep], ray_len, pulse_offsets,
                       pulses)
        kept = np.concatenate([[0], np.cumsum(keep)])
        base = 0 if self.box is None else np.asarray(self.box[0])
        return replace(
            self, operator=_crop_operator(op, keep, sub), background=background,
            ray_offsets=kept[self.ray_offsets], ray_pos=self.ray_pos[keep],
            ray_len=ray_len, pulse_offsets=pulse_offsets, pulses=pulses,
            unit_amps=self.unit_amps[keep],
            parent=self.grid if self.parent is None else self.parent,
            box=(base + lo, base + hi), paths=None)

class PoissonWorkspace:
    """Scratch of an optimiser's repeated :meth:`TransientModel.poisson` calls on one
    model: the last call's terms, so that the next recomputes only the transients whose
    rays' transmittances changed. The caller owns it (one per run, like an ``out=``
    array); given another model, or another alpha, it starts afresh.
    """

    def __init__(self):
        self._model = None
        self._terms = None

    def terms_of(self, model):
        """The kept terms of ``model`` (None: none kept for it)."""
        return self._terms if self._model is model else None

    def keep(self, model, terms):
        self._model, self._terms = model, terms


def _offsets_of(q, K, S):
    """(K, S + 1) ray offsets of the shadow operator from each ray's transient q = kS + s
    (rays ordered by q)."""
    flat = np.concatenate([[0], np.cumsum(np.bincount(q, minlength=K * S))])
    return flat[np.arange(K)[:, None] * S + np.arange(S + 1)]


def _crop_operator(op, keep, grid):
    """The shadow operator's rays that enter ``grid`` (``keep``); the others join the
    rays that miss it (``outside``)."""
    K, S = op.n_measurements, op.n_detectors
    q = op.ray_k * S + op.ray_s
    drop = ~keep
    q_out, taus, weights = q[drop], op.taus[drop], op.weights[drop]
    if op.outside is not None:
        offsets, t, w = op.outside
        q_old = np.repeat(np.arange(K * S), np.diff(offsets, axis=1).ravel())
        q_out, taus, weights = (np.concatenate([q_old, q_out]), np.concatenate([t, taus]),
                                np.concatenate([w, weights]))
    order = np.argsort(q_out, kind="stable")
    outside = None if len(q_out) == 0 else (
        _offsets_of(q_out[order], K, S), np.ascontiguousarray(taus[order]),
        np.ascontiguousarray(weights[order]))
    return replace(op, grid=grid, starts=np.ascontiguousarray(op.starts[keep]),
                   ends=np.ascontiguousarray(op.ends[keep]), ray_k=op.ray_k[keep],
                   ray_s=op.ray_s[keep], ray_l=op.ray_l[keep],
                   taus=np.ascontiguousarray(op.taus[keep]),
                   weights=np.ascontiguousarray(op.weights[keep]),
                   offsets=_offsets_of(q[keep], K, S), outside=outside)


def _read_counts(stack, bin_offsets, bins, S):
    """Measured counts on the read bins, measurement by measurement."""
    counts = np.empty(len(bins))
    for k in range(stack.n_measurements):
        lo, hi = bin_offsets[k * S], bin_offsets[(k + 1) * S]
        if hi == lo:
            continue
        rows = np.repeat(np.arange(S), np.diff(bin_offsets[k * S:(k + 1) * S + 1]))
        counts[lo:hi] = stack.measurement(k)[rows, bins[lo:hi]]
    return counts


def _outside_background(op, bin_offsets, bins):
    """Pulses (per unit alpha) of the rays that miss the grid, on the read bins (the
    operator's pulses: each over its window of TAIL sigmas)."""
    background = np.zeros(len(bins))
    if op.outside is None:
        return background
    offsets, taus, weights = op.outside
    ray_offsets = np.concatenate([offsets[:, :-1].ravel(), [offsets[-1, -1]]])
    pulses_on_bins(bin_offsets, bins, ray_offsets, taus, weights, op.pulse_table, op.t0,
                   op.bin_width, op.n_bins, background)
    return background


def _layout(op, window_sigmas):
    """Read bins of every transient and each ray's window (see :class:`TransientModel`):
    the window of ``window_sigmas`` of the operator's response (the Gaussian's +- that
    many sigma, or the central interval of a measured response holding the same mass)."""
    K, S, T = op.n_measurements, op.n_detectors, op.n_bins
    ray_offsets = np.concatenate([op.offsets[:, :-1].ravel(), [op.offsets[-1, -1]]])
    lo, hi = response_extent(op.pulse_table, float(window_sigmas))
    R = len(op.taus)
    bin_offsets = np.zeros(K * S + 1, np.int64)
    ray_pos, ray_len = np.zeros(R, np.int64), np.zeros(R, np.int64)
    empty = np.empty(0, np.int64)
    window_layout(ray_offsets, op.taus, lo, hi, op.t0, op.bin_width, T, True, bin_offsets,
                  empty, ray_pos, ray_len)
    bin_offsets = np.cumsum(bin_offsets)
    bins = np.empty(bin_offsets[-1], np.int64)
    window_layout(ray_offsets, op.taus, lo, hi, op.t0, op.bin_width, T, False, bin_offsets,
                  bins, ray_pos, ray_len)
    pulse_offsets = np.concatenate([[0], np.cumsum(ray_len)])
    pulses = np.empty(pulse_offsets[-1])
    fill_pulses(bins, ray_pos, ray_len, pulse_offsets, op.taus, op.pulse_table, op.t0,
                op.bin_width, pulses)
    return ray_offsets, bin_offsets, bins, ray_pos, ray_len, pulse_offsets, pulses


def _reference_gains(reference, layout, op, background, window_sigmas):
    """(Q,) reference counts over modelled counts of every transient (0 without signal)."""
    ray_offsets, bin_offsets, bins, _, _, pulse_offsets, pulses = layout
    S = op.n_detectors
    ref = _read_counts(reference, bin_offsets, bins, S)
    dark = dark_levels(reference, gate_sigmas=window_sigmas,
                       response=reference.response).ravel()
    nb = np.diff(bin_offsets)
    q_of_bin = np.repeat(np.arange(len(nb)), nb)
    measured = np.bincount(q_of_bin, ref, len(nb)) - dark * nb
    mass = np.add.reduceat(pulses, pulse_offsets[:-1]) if len(pulses) else np.zeros(0)
    ray_q = np.repeat(np.arange(len(nb)), np.diff(ray_offsets))
    model = (np.bincount(ray_q, op.weights * mass[:len(ray_q)], len(nb))
             + np.bincount(q_of_bin, background, len(nb)))
    with np.errstate(divide="ignore", invalid="ignore"):
        gain = measured / model
    return np.where(np.isfinite(gain) & (gain > 0), gain, 0.0)


def _paths_in_one_traversal(args, itype, max_bytes):
    """The stored paths (:meth:`TransientModel.with_paths`) from one traversal: each ray's
    entries written into room for at most ``path_bounds`` of them, then packed; None
    where that room (or the packed result beside it) would take more than ``max_bytes``,
    or a ray had more entries than its bound."""
    starts, ends = args[0], args[1]
    caps = np.empty(len(starts), np.int64)
    path_bounds(starts, ends, *args[2:7], caps)
    first = np.concatenate([[0], np.cumsum(caps)])
    if first[-1] * 2 * (8 + np.dtype(itype).itemsize) > max_bytes:
        return None
    index, weight = np.empty(first[-1], itype), np.empty(first[-1])
    counts, overflow = np.empty(len(starts), np.int64), np.zeros(args[-1], np.int64)
    path_matrix(*args, first[:-1], caps, index, weight, counts, overflow)
    if overflow.any():
        return None
    offsets = np.concatenate([[0], np.cumsum(counts)])
    out = (offsets, np.empty(offsets[-1], itype), np.empty(offsets[-1]))
    compact_paths(first[:-1], counts, index, weight, *out)
    return out


#: :func:`expected_deviance` sums the Poisson distribution up to this mean; above it, the
#: expansion ``1 + 1 / (6 mu) + 1 / (6 mu^2)`` holds to better than 1e-5
DEVIANCE_TABLE_MAX = 200.0


def expected_deviance(mu):
    """The mean Poisson deviance ``2 (mu - n + n log(n / mu))`` of a count ``n`` drawn from
    Poisson(mu), per bin: what a model that explains the counts leaves on average.

    Below :data:`DEVIANCE_TABLE_MAX` from the distribution itself (tabulated on 600 means
    spaced evenly in log mu from 1e-12, interpolated in log mu); above, the expansion
    ``1 + 1 / (6 mu) + 1 / (6 mu^2)`` (P. McCullagh and J. A. Nelder, *Generalized Linear
    Models*, 2nd ed., Chapman & Hall, 1989, section 6.2). It is about 1 at many counts (up
    to 10 % more near 3) and about ``-2 mu log mu`` at few: the deviance of counts over
    read bins is to be compared with the sum of this, not with the number of bins.

    Parameters
    ----------
    mu : (B,) float
        Expected counts, > 0 (floored at 1e-12).

    Returns
    -------
    mean : (B,) float
    """
    mu = np.maximum(np.asarray(mu, np.float64), 1e-12)
    log_means, table = _deviance_table()
    high = mu > DEVIANCE_TABLE_MAX
    out = np.interp(np.log(np.minimum(mu, DEVIANCE_TABLE_MAX)), log_means, table)
    out[high] = 1.0 + 1.0 / (6.0 * mu[high]) + 1.0 / (6.0 * mu[high] ** 2)
    return out


@functools.lru_cache(maxsize=1)
def _deviance_table():
    """log mu and the mean Poisson deviance at 600 means up to DEVIANCE_TABLE_MAX (the
    same numbers every call: computed once)."""
    from scipy.special import gammaln, xlogy
    means = np.geomspace(1e-12, DEVIANCE_TABLE_MAX, 600)
    n = np.arange(int(DEVIANCE_TABLE_MAX + 12 * np.sqrt(DEVIANCE_TABLE_MAX) + 30))[:, None]
    unit = 2.0 * (means - n + xlogy(n, n) - xlogy(n, means))
    pmf = np.exp(xlogy(n, means) - means - gammaln(n + 1.0))
    return np.log(means), np.sum(pmf * unit, axis=0)


def transient_model(stack, grid, alpha, dark=None, reference=None, window_sigmas=3.0,
                    radius=0.4):
    """Precompute the likelihood's data: read bins, windows, pulses and amplitudes.

    Parameters
    ----------
    stack : TransientStack
    grid : Grid
    alpha : float
        Radiance scale (photons m^2 per unit radiance weight), e.g. from gating.
    dark : (K, S) float, optional
        Dark counts per bin; default :func:`shadowcarve.gating.dark_levels`.
    reference : TransientStack, optional
        A capture of the empty scene (same geometry, patterns and bins): the expected
        unoccluded counts of each transient are scaled to it, as in gating.
    window_sigmas : float
        Half-width of each ray's window in IRF standard deviations.
    radius : float
        Voxels: a ray's path through a voxel it crosses is its chord of the ball of this
        radius at the voxel centre, so a ray that clips a voxel's corner does not see it
        (0.5 is the inscribed ball, the carving's lit radius; the default 0.4 keeps the
        voxels whose centre lies just inside the surface from being emptied by a lit ray
        passing just outside it; docs/likelihood.md has its measurements); 0: the length
        of the segment inside the cube.

    Returns
    -------
    model : TransientModel
    """
    if not (np.isfinite(alpha) and alpha > 0):
        raise InputError("alpha", f"expected a number > 0, found {alpha}")
    if not window_sigmas > 0:
        raise InputError("window_sigmas", f"expected > 0, found {window_sigmas}")
    if not (np.isfinite(radius) and 0 <= radius <= 0.5):
        raise InputError("radius", f"expected voxels in [0, 0.5], found {radius}")
    op = shadow_operator(stack.geometry, stack.patterns, grid, stack.n_bins, stack.t0,
                         stack.bin_width, stack.irf_fwhm, response=stack.response,
                         exclude=bad_detector_mask(stack))
    K, S = op.n_measurements, op.n_detectors
    dark = dark_levels(stack) if dark is None else np.asarray(dark, float)
    if dark.shape != (K, S):
        raise InputError("dark", f"expected shape ({K}, {S}), found {dark.shape}")
    layout = _layout(op, window_sigmas)
    ray_offsets, bin_offsets, bins, ray_pos, ray_len, pulse_offsets, pulses = layout
    background = _outside_background(op, bin_offsets, bins)
    gains = np.ones(K * S)
    if reference is not None:
        gains = _reference_gains(reference, layout, op, background, window_sigmas)
        nb = np.diff(bin_offsets)
        background = background * np.repeat(gains, nb)
    ray_q = np.repeat(np.arange(K * S), np.diff(ray_offsets))
    return TransientModel(
        operator=op, bin_offsets=bin_offsets, bins=bins,
        counts=_read_counts(stack, bin_offsets, bins, S), background=background,
        dark=np.ascontiguousarray(dark.ravel()), ray_offsets=ray_offsets, ray_pos=ray_pos,
        ray_len=ray_len, pulse_offsets=pulse_offsets, pulses=pulses,
        unit_amps=np.ascontiguousarray(op.weights * gains[ray_q]), alpha=float(alpha),
        window_sigmas=float(window_sigmas), radius=float(radius))
