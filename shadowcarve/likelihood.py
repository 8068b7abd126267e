"""Occupancy from the whole transient: the Poisson likelihood of the stack.

Gating decides each ray alone; here the occupancy of every voxel is fitted to every read
bin of every transient at once, so rays that gating leaves unknown (their pulses overlap
in a multiplexed measurement) still count, and a ray's weak evidence is weighed against
its neighbours' instead of drilling a line through the object.

Model
-----
Voxel v holds an optical depth ``x_v >= 0`` per voxel length (``sigma_v = x_v / h``, h the
voxel size): a segment r = (l -> s) is unoccluded with transmittance
``T_r = exp(-sum_v x_v c_rv)``, ``c_rv`` the chord of r, in voxel lengths, through the ball
of ``radius`` voxels at the centre of each voxel v that r crosses (the exact DDA of
:mod:`shadowcarve.voxels`; ``radius = 0``: the length of r inside the cube). The
occupancy probability of a voxel is ``p_v = 1 - exp(-x_v)`` (the chance that a ray
through its centre is blocked); the mesh is the surface ``p = 0.5``. The expected counts
of transient (k, s) are THE model of the synthesizer and of :mod:`shadowcarve.gating`::

    mu_ks(t) = sum_{l on in k} alpha g_ks w(l, s) T_ls IRF(t - tau_ls) + d_ks

with ``w`` the radiance weight, IRF the instrument response integrated over each bin (the
Gaussian of ``irf_fwhm``, or the stack's measured response, as in gating), ``d_ks`` the
dark counts per bin (:func:`shadowcarve.gating.dark_levels`) and ``g_ks = 1`` or, with a
reference capture of the empty scene, the reference's counts over the modelled ones (as
in gating). Rays that miss the grid are always lit, and the detector points the stack
lists as bad (``bad_detectors``) are left out. Only the bins inside some ray's window
are read (``tau +- window_sigmas * sigma``, or the central interval of a measured
response holding the same mass: its diffusion tail is inside; the union per transient,
precomputed once), so an evaluation costs O(rays x window), not O(K S T).

Fit
---
Minimise ``sum_bins (mu - n log mu) + smoothness * TV(p) + sparsity * sum p`` (the
data term as the deviance / 2) over ``0 <= x <= max_depth`` with SciPy's L-BFGS-B, started
from the carving (``init_depth`` where it is occupied, 0 elsewhere); alpha is calibrated by
maximum likelihood in alternation (:func:`likelihood_stack`).
``TV(p) = sum over neighbour pairs sqrt((p_u - p_v)^2 + eps^2) - eps``: nats per unit
jump of p across a voxel face, so a wrong "lit" ray drills only when its evidence beats
the surface it would open. The gradient is exact: with ``r_t = 1 - n_t / mu_t``,
``dF/dT_r = alpha g w_r sum_t r_t IRF_r(t)``, ``dT_r / dx_v = -T_r c_rv``, so
``grad_x = D^T (-T * dF/dT)`` with ``D`` the chord matrix (matrix-free, numba).

Crop
----
The fit's free voxels are the bounding box of the start's occupied voxels grown by
``margin`` (:func:`crop_box`, default ``CROP_MARGIN`` = 3); the others stay at x = 0
(empty), where the fit over the whole grid starts them and, on the scenes measured,
leaves them below p = 0.5 but for a little fog far from the object (see
``CROP_MARGIN``). The crop
(:meth:`TransientModel.crop`) keeps every read bin and the rays that enter its box;
the others cross only voxels fixed empty, so they are lit whatever the fit does and
their pulses join the background, like those of the rays that miss the grid. Its
objective and gradient are the whole grid's at x = 0 outside (to round-off): fewer
variables, fewer and shorter rays, the same function. L-BFGS-B's steps, though, depend
on every variable's gradient (its scaling is ``y^T y / s^T y`` over all of them), so
after the same iterations the two fits end a little apart (a few voxels of a thousand).

Outputs: the occupancy probability field, the occupied voxels ``p >= 0.5``, and per-ray
residuals: the matched-filter z-score of each segment's pulse, about N(0, 1) where the
result explains the data; ``z < -4`` (less light than modelled) or ``z > 4`` on a
segment the fit calls lit flags segments the model explains badly (model mismatch,
calibration, a wrong geometry). On segments the fit calls blocked the expected counts are
the dark counts alone, a few counts per window: there z is skewed (a few dark counts give
z of 3 to 6) and means little.
"""

import time
from dataclasses import dataclass, field, replace

import numba
import numpy as np
from scipy.optimize import Bounds, minimize
from .progress import progress_bar

from ._kernels import (add_pulses, alpha_slope, fill_pulses, gather_windows, path_depths,
                       path_matrix, path_spread, poisson_terms, pulses_on_bins, ray_depths,
                       ray_zscores, saturated_terms, spread_depths, transient_flags,
                       tv_terms, unit_rates, window_layout)
from .carving import carve
from .operator import shadow_operator
from .cleanup import TRIM_SIDE, fill_cavities
from .errors import InputError
from .io import atomic_path, opens_paths
from .io.stack import bad_detector_mask
from .gating import dark_levels, gate_stack, is_photon_counts
from .memory import available_bytes
from .method import (MIN_SUPPORT, MethodOutput, check_trim_side, clean_occupancy,
                     passes_options_to)
from .response import response_extent
from .voxels import Grid, default_volume, grid_for_volume, rays_in_box

__all__ = ["TransientModel", "transient_model", "LikelihoodFit", "fit_occupancy",
           "likelihood_stack", "objective", "alpha_given_transmittance", "tv_prior",
           "crop_box", "auto_smoothness", "write_fit", "decided_exactly", "carving_fit",
           "occupancy_deviance", "run"]

_TV_EPS = 0.05

#: Voxels the crop box of the fit extends beyond the start's occupied voxels on each side
#: (:func:`crop_box`): a voxel more than the fit over the whole grid grows its occupied
#: voxels beyond the carving's box near the object (docs/likelihood.md, "Crop"). Fog the
#: whole-grid fit grows far from the object, which no margin short of the grid would
#: hold, the cropped fit leaves empty.
CROP_MARGIN = 3

#: Most memory the stored path matrix of a model may take (bytes), and at most this
#: fraction of the available memory; above, every evaluation traverses the rays again.
PATHS_MAX_BYTES = 4 * 2**30
PATHS_MEMORY_FRACTION = 0.25


# ---------------------------------------------------------------------------------------
# the model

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
    cache: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self):
        if self.saturated is None:
            sat = np.empty(len(self.dark))
            saturated_terms(self.bin_offsets, self.counts, sat)
            object.__setattr__(self, "saturated", sat)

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
        paths = self.cache.get("paths")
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
        paths = self.cache.get("paths")
        if paths is not None:
            path_spread(*paths, values, out)
        else:
            spread_depths(op.starts, op.ends, np.asarray(g.origin, float), g.voxel_size,
                          *g.shape, self.radius, values, out)
        return out[0] if chunks == 1 else out.sum(axis=0)

    def store_paths(self, max_bytes=None):
        """Store ``D`` (the non-zero path weights of every ray, one traversal), so that
        :meth:`depths` and :meth:`spread` read it instead of traversing the grid: the same
        numbers (the same traversal and weights, summed in the same order).

        Parameters
        ----------
        max_bytes : float, optional
            Most bytes it may take (default: ``PATHS_MAX_BYTES`` and at most
            ``PATHS_MEMORY_FRACTION`` of the available memory); larger: not stored.

        Returns
        -------
        stored : bool
        """
        if "paths" in self.cache:
            return True
        op, g = self.operator, self.grid
        args = (op.starts, op.ends, np.asarray(g.origin, float), g.voxel_size, *g.shape,
                self.radius, max(1, min(numba.get_num_threads(), self.n_rays)))
        offsets = np.zeros(self.n_rays + 1, np.int64)
        path_matrix(*args, True, offsets, np.empty(0, np.int32), np.empty(0))
        offsets = np.cumsum(offsets)
        itype = np.int32 if g.n_voxels < 2**31 else np.int64
        need = offsets[-1] * (8 + np.dtype(itype).itemsize) + offsets.nbytes
        if max_bytes is None:
            avail = available_bytes()
            max_bytes = PATHS_MAX_BYTES if avail is None else min(
                PATHS_MAX_BYTES, PATHS_MEMORY_FRACTION * avail)
        if need > max_bytes:
            return False
        index, weight = np.empty(offsets[-1], itype), np.empty(offsets[-1])
        path_matrix(*args, False, offsets, index, weight)
        self.cache["paths"] = (offsets, index, weight)
        return True

    def poisson(self, transmittance, alpha, mu=True, reuse=False):
        """Expected counts and Poisson terms for per-ray transmittances.

        Parameters
        ----------
        transmittance : (R,) float
        alpha : float
        mu : bool
            Return the expected counts (False: they stay in a per-transient scratch,
            which saves writing B numbers; the objective needs none).
        reuse : bool
            (With ``mu=False``.) Keep the terms between such calls and recompute only the
            transients whose rays' transmittances changed (the rest are the same numbers):
            the arrays returned are then the model's own, overwritten by the next call.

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
        kept = self.cache.get("terms") if reuse and not mu else None
        if kept is None or kept["alpha"] != alpha:
            kept = {"alpha": alpha, "trans": np.empty(0), "nll": np.empty(Q),
                    "ga": np.empty(Q), "dev": np.empty(Q), "grad_t": np.empty(self.n_rays)}
        has_background, max_bins = self._bin_layout()
        poisson_terms(self.bin_offsets, self.counts, self.background, has_background,
                      self.dark, self.ray_offsets, self.ray_pos, self.ray_len,
                      self.pulse_offsets, self.pulses, self.unit_amps, alpha, t,
                      self.saturated, max_bins, kept["trans"], out, kept["nll"],
                      kept["grad_t"], kept["ga"], kept["dev"])
        if reuse and not mu:
            self.cache["terms"] = {**kept, "trans": t.copy()}
        terms = {"deviance": kept["dev"], "grad_t": kept["grad_t"],
                 "grad_log_alpha": float(kept["ga"].sum())}
        return {"mu": out, **terms} if mu else terms

    def _bin_layout(self):
        """(Q,) whether each transient has background, and the most bins of one."""
        if "bin_layout" not in self.cache:
            has = np.empty(len(self.dark), np.bool_)
            most = transient_flags(self.bin_offsets, self.background, has)
            self.cache["bin_layout"] = (has, int(most))
        return self.cache["bin_layout"]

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
            box=(base + lo, base + hi))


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


# ---------------------------------------------------------------------------------------
# priors and the fit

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
        ``probability >= 0.5``.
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
        The settings used and the optimiser's message.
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

    def solid(self):
        """(nx, ny, nz) bool: occupied voxels with enclosed cavities filled."""
        return fill_cavities(self.occupied)

    def mesh_field(self):
        """(nx, ny, nz) float: the probability with enclosed cavities set to 1; its 0.5
        level set (:func:`shadowcarve.mesh.volume_mesh`) is the result's surface."""
        return np.where(self.solid() & ~self.occupied, 1.0, self.probability)


def objective(model, x, alpha, smoothness=3.0, sparsity=0.0):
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
    terms = model.poisson(trans, alpha, mu=False, reuse=True)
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


def _binary_transmittance(model, x):
    """Rays lit (1) or blocked (0) by the volume x: what alpha is fitted on. The object is
    opaque; the partial transmittances of the rays that graze a soft surface would bias
    alpha up, most at a few photons per ray."""
    return (model.depths(x) < np.log(2.0)).astype(np.float64)


def _lbfgsb(model, x, alpha, smoothness, sparsity, iterations, max_depth, state):
    """One L-BFGS-B run over x in [0, max_depth] at fixed alpha (a tqdm bar of its
    iterations when ``state['progress']``)."""
    def fun(z):
        value, grad, _ = objective(model, z, alpha, smoothness, sparsity)
        state["evaluations"] += 1
        return value, grad

    # Bounds, not a list of n pairs: SciPy converts the list to arrays and back (seconds
    # at a million voxels); the bounds are the same
    with progress_bar(total=int(iterations), desc="likelihood fit", unit="iteration", leave=False,
              show=state.get("progress")) as bar:
        return minimize(fun, x, jac=True, method="L-BFGS-B",
                        bounds=Bounds(0.0, float(max_depth)),
                        callback=lambda _: bar.update(),
                        options={"maxiter": int(iterations), "maxcor": 10, "ftol": 1e-10,
                                 "gtol": 1e-8})


def _residuals(model, fit_model, x, alpha, shape_ls):
    """Per-segment z-scores and per-transient deviances of a fitted volume x (on
    ``fit_model``, the model or its crop: the same read bins, so the crop's expected
    counts give every segment of ``model`` its z-score, the rays outside the crop lit)."""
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
            np.diff(model.bin_offsets).reshape(K, S), terms)


def _fit_rounds(model, x, alpha, smoothness, sparsity, iterations, fit_alpha, alpha_rounds,
                max_depth, progress=False):
    """The alternation of :func:`fit_occupancy` on one model: (x, alpha, last L-BFGS-B
    result, iterations, alpha history, evaluations)."""
    state = {"evaluations": 0, "progress": progress}
    nit, history = 0, [alpha]
    for r in range(1 + (int(alpha_rounds) if fit_alpha else 0)):
        if fit_alpha:   # maximum-likelihood alpha given the current transmittances
            alpha = alpha_given_transmittance(model, _binary_transmittance(model, x), alpha)
            history.append(alpha)
        res = _lbfgsb(model, x, alpha, float(smoothness), float(sparsity),
                      iterations if r == 0 else max(1, iterations // 4), max_depth, state)
        x, nit = res.x, nit + int(res.nit)
    return x, alpha, res, nit, history, state["evaluations"]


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
                  progress=False):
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
    progress : bool or None
        A bar of the L-BFGS-B iterations (None: on a terminal only).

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
    if crop is None:
        fit_model, xs = model, x
    else:
        fit_model = model.crop(*crop)
        box = tuple(slice(a, b) for a, b in zip(*fit_model.box))
        xs = x.reshape(grid.shape)[box].ravel()
    stored = fit_model.store_paths()
    xs, alpha, res, nit, history, evaluations = _fit_rounds(
        fit_model, xs, model.alpha, smoothness, sparsity, iterations, fit_alpha,
        alpha_rounds, max_depth, progress)
    if crop is None:
        x = xs
    else:
        x = np.zeros(grid.shape)
        x[box] = xs.reshape(fit_model.grid.shape)
    op = model.operator
    L = int(op.ray_l.max()) + 1 if n_spots is None and len(op.ray_l) else int(n_spots or 1)
    resid, dev, nbins, _ = _residuals(model, fit_model, xs, alpha, (L, op.n_detectors))
    prob = (1.0 - np.exp(-x)).reshape(grid.shape)
    params = {"smoothness": float(smoothness), "sparsity": float(sparsity),
              "max_depth": float(max_depth), "fit_alpha": bool(fit_alpha),
              "alpha_history": history,
              "window_sigmas": model.window_sigmas, "evaluations": evaluations,
              "message": str(res.message), "read_bins": int(len(model.counts)),
              "rays": model.n_rays, "free_voxels": fit_model.grid.n_voxels,
              "free_rays": fit_model.n_rays, "stored_paths": stored,
              "crop": None if crop is None else [np.asarray(c).tolist()
                                                 for c in fit_model.box]}
    return LikelihoodFit(grid=grid, probability=prob, depth=x.reshape(grid.shape),
                         occupied=prob >= 0.5, alpha=alpha, ray_residual=resid,
                         transient_deviance=dev, read_bins=nbins, objective=float(res.fun),
                         iterations=nit, params=params)


# ---------------------------------------------------------------------------------------
# the whole job

def auto_smoothness(model, scale=0.6, lo=1.0, hi=6.0):
    """The default TV weight: ``scale * sqrt(photons)`` clipped to ``[lo, hi]`` nats per
    face, with ``photons = alpha * mean(unit_amps)`` the mean expected photons of an
    unoccluded ray. The data's evidence grows with the photons; a fixed weight either
    erodes the object at a few photons per ray or lets wrong lit rays drill at hundreds
    (docs/likelihood.md, "Defaults and why")."""
    photons = model.alpha * float(np.mean(model.unit_amps)) if model.n_rays else 0.0
    return float(np.clip(scale * np.sqrt(max(photons, 0.0)), lo, hi))


def _gate_and_carve(stack, grid, alpha, options, timings, rays=None):
    """Gating (unless ``rays`` are given) and the carving that starts the fit, and
    ``timings`` with their seconds added."""
    if rays is not None and rays.state.shape != (stack.n_spots, stack.n_detectors):
        raise InputError("rays", f"expected the rays of this stack, ({stack.n_spots}, "
                                 f"{stack.n_detectors}) segments, found {rays.state.shape}")
    if rays is None:
        t = time.perf_counter()
        rays = gate_stack(stack, alpha=alpha, gate_sigmas=options["gate_sigmas"],
                          min_evidence=options["min_evidence"],
                          reference=options["reference"], progress=options["progress"])
        timings["gating"] = timings.get("gating", 0.0) + time.perf_counter() - t
    t = time.perf_counter()
    carving = carve(rays, grid, mode=options["mode"], footprint=options["footprint"],
                    **options["carve_options"])
    timings["carving"] = timings.get("carving", 0.0) + time.perf_counter() - t
    return rays, carving, timings


def _crop_of(carving, margin):
    """The fit's free voxels given its start (None: all of them)."""
    return None if margin is None else crop_box(carving.occupied, margin)


def _calibrate(stack, grid, model, carving, fit_options, options, timings):
    """alpha by maximum likelihood: given the carving's transmittances, then after a
    short fit; then gating and carving again with it (their decisions depend on it)."""
    t = time.perf_counter()
    x0 = np.where(carving.occupied, fit_options["init_depth"], 0.0)
    pre = fit_occupancy(model, x0, smoothness=fit_options["smoothness"],
                        sparsity=fit_options["sparsity"],
                        iterations=max(1, fit_options["iterations"] // 4), fit_alpha=True,
                        alpha_rounds=0, max_depth=fit_options["max_depth"],
                        crop=_crop_of(carving, fit_options["margin"]),
                        progress=options["progress"])
    alpha = alpha_given_transmittance(model, _binary_transmittance(model, pre.depth),
                                      pre.alpha)
    timings["alpha"] = time.perf_counter() - t
    rays, carving, _ = _gate_and_carve(stack, grid, alpha, options, timings)
    rays = replace(rays, alpha_source="maximum likelihood")
    return replace(model, alpha=alpha), rays, carving, [model.alpha, pre.alpha, alpha]


def _check_job(stack, init_depth, max_depth, margin, mode, volume, resolution):
    """The carving's mode and the grid, once the fit's options are checked."""
    if not (np.isfinite(init_depth) and 0 <= init_depth <= max_depth):
        raise InputError("init_depth", f"expected a number in [0, max_depth = "
                         f"{max_depth}], found {init_depth}")
    if margin is not None and (int(margin) != margin or margin < 0):
        raise InputError("margin", f"expected an integer >= 0 or None, found {margin}")
    grid = grid_for_volume(*(default_volume(stack.geometry) if volume is None else volume),
                           resolution)
    if mode == "auto":
        return ("robust" if is_photon_counts(stack) else "exact"), grid
    return mode, grid


@passes_options_to(carve)
@opens_paths
def likelihood_stack(stack, resolution=128, volume=None, alpha=None, reference=None,
                     smoothness=None, sparsity=0.0, iterations=60, init_depth=1.5,
                     max_depth=5.0, fit_alpha=None, window_sigmas=3.0, radius=0.4,
                     mode="auto", footprint="auto", gate_sigmas=3.0, min_evidence=3.0,
                     progress=False, margin=CROP_MARGIN, rays=None, **carve_options):
    """Gate, carve and fit the occupancy to the whole transient: the main job, as one call.

    Parameters
    ----------
    stack : TransientStack
    resolution, volume
        The grid, as for :func:`shadowcarve.carve.carve_stack` (voxels along the longest
        side; ``(volume_min, volume_max)`` in metres, default the stack's).
    alpha : float, optional
        Radiance scale; default: estimated (see ``fit_alpha``).
    reference : TransientStack, optional
        Empty-scene capture (see :func:`shadowcarve.gating.gate_stack`).
    smoothness : float, optional
        See :func:`fit_occupancy`. Default :func:`auto_smoothness` of the photons of an
        unoccluded ray (with the calibrated alpha).
    sparsity, iterations, max_depth
        See :func:`fit_occupancy`.
    init_depth : float
        Start x of the voxels the carving calls occupied (0 elsewhere).
    fit_alpha : bool, optional
        Calibrate alpha (default: when it is not given; gating's estimate is biased
        under multiplexing and at a few photons per ray, see docs/likelihood.md): the
        maximum-likelihood alpha given the carving's rays, a fit of a quarter of
        ``iterations``, the same given its rays; gating and carving again, the fit.
    window_sigmas, radius : float
        See :func:`transient_model`.
    mode, footprint, gate_sigmas, min_evidence, **carve_options
        The carving that starts the fit (:func:`shadowcarve.carve.carve_stack`).
    progress : bool or None
    margin : int, optional
        Voxels: the fits are free inside the carving's bounding box grown by this many
        (:func:`crop_box`, ``CROP_MARGIN``), every other voxel empty; None (or an empty
        carving): every voxel is free (slower).
    rays : ShadowRays, optional
        This stack gated with these ``alpha``, ``gate_sigmas``, ``min_evidence``,
        ``reference`` (e.g. by a carving): the first gating is skipped (same rays).

    Returns
    -------
    rays : ShadowRays
    carving : Carving
        The start.
    fit : LikelihoodFit
        The carving itself (:func:`carving_fit`, not fitted) when the stack is noiseless
        and gating decided every ray (:func:`decided_exactly`).
    timings : dict
        Seconds: gating, carving, model (precomputation), alpha (calibration, when
        fitted; gating and carving include their second pass), fit (when fitted).
    """
    mode, grid = _check_job(stack, init_depth, max_depth, margin, mode, volume, resolution)
    options = {"gate_sigmas": gate_sigmas, "min_evidence": min_evidence,
               "reference": reference, "progress": progress, "mode": mode,
               "footprint": footprint, "carve_options": carve_options}
    fit_options = {"smoothness": smoothness, "sparsity": sparsity, "iterations": iterations,
                   "init_depth": float(init_depth), "max_depth": max_depth, "margin": margin}
    rays, carving, timings = _gate_and_carve(stack, grid, alpha, options, {}, rays)
    t = time.perf_counter()
    model = transient_model(stack, grid, rays.alpha, dark=rays.dark, reference=reference,
                            window_sigmas=window_sigmas, radius=radius)
    timings["model"], history = time.perf_counter() - t, [model.alpha]
    if decided_exactly(stack, rays):     # nothing to fit: the carving (see there)
        return rays, carving, carving_fit(model, carving.occupied, max_depth,
                                          stack.n_spots), timings
    fit_options["smoothness"] = auto_smoothness(model) if smoothness is None else smoothness
    if alpha is None if fit_alpha is None else fit_alpha:
        model, rays, carving, history = _calibrate(stack, grid, model, carving, fit_options,
                                                   options, timings)
    smoothness = auto_smoothness(model) if smoothness is None else smoothness
    t = time.perf_counter()
    fit = fit_occupancy(model, np.where(carving.occupied, float(init_depth), 0.0),
                        smoothness=smoothness, sparsity=sparsity, iterations=iterations,
                        max_depth=max_depth, n_spots=stack.n_spots,
                        crop=_crop_of(carving, margin), progress=progress)
    timings["fit"] = time.perf_counter() - t
    return rays, carving, replace(fit, params={**fit.params, "alpha_history": history}), timings


def decided_exactly(stack, rays):
    """Whether gating decided every ray of a noiseless stack: expected counts
    (:func:`shadowcarve.gating.is_photon_counts` is False) and no ray unknown.

    Then every decision is right (there is no noise to get one wrong) and the carving is
    the largest occupancy consistent with them all; the likelihood holds nothing more,
    only its own discretisation (a ray's path as chords through balls at voxel centres),
    and fitting it anyway moves the result away from the truth (lower IoU to the truth
    and to the exact hull, with or without the TV prior; ``benchmarks/bench_likelihood.py``).
    So :func:`likelihood_stack` returns the carving there (:func:`carving_fit`).
    """
    return not is_photon_counts(stack) and not np.any(rays.state[rays.considered] == 0)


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
    resid, dev, nbins, _ = _residuals(model, model, x, model.alpha, (L, op.n_detectors))
    value = 0.5 * float(dev.sum())
    params = {"smoothness": 0.0, "sparsity": 0.0, "max_depth": float(max_depth),
              "fit_alpha": False, "alpha_history": [model.alpha],
              "window_sigmas": model.window_sigmas, "evaluations": 0,
              "message": "not fitted: noiseless stack with every ray decided (its "
                         "likelihood ranks no consistent occupancy above the carving)",
              "read_bins": int(len(model.counts)), "rays": model.n_rays}
    return LikelihoodFit(grid=model.grid, probability=(1.0 - np.exp(-x)),
                         depth=x, occupied=occupied.copy(), alpha=model.alpha,
                         ray_residual=resid, transient_deviance=dev, read_bins=nbins,
                         objective=value, iterations=0, params=params)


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
    return float(carving_fit(model, occupied, max_depth).transient_deviance.sum())


def write_fit(fit, rays, path, calibration=None):
    """Write a fit's fields and per-ray residuals to ``.npz``, atomically.

    Fields: ``probability``, ``depth`` (nx, ny, nz) float32; ``occupied`` bool; ``origin``
    (3,), ``voxel_size`` (metres); ``ray_residual`` (L, S) float32 (z-scores: segments the
    fit explains badly have |z| > 4); ``transient_deviance`` (K, S); ``ray_state`` (L, S)
    int8 (gating's decisions that started the fit); ``alpha``; with a ``calibration`` its
    ``calibration_*`` arrays (:meth:`shadowcarve.calibration.Calibration.as_arrays`).
    """
    if not str(path).lower().endswith(".npz"):
        raise InputError("evidence_path", f"expected a .npz file name, found '{path}'")
    data = dict(probability=fit.probability.astype(np.float32),
                depth=fit.depth.astype(np.float32), occupied=fit.occupied,
                origin=fit.grid.origin, voxel_size=fit.grid.voxel_size,
                ray_residual=fit.ray_residual.astype(np.float32),
                transient_deviance=fit.transient_deviance, ray_state=rays.state,
                alpha=fit.alpha)
    if calibration is not None:
        data.update(calibration.as_arrays())
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **data)


@passes_options_to(likelihood_stack)
def run(stack, *, resolution, volume, tof, progress, min_support=MIN_SUPPORT,
        unconstrained="midway", trim_side=TRIM_SIDE, **options):
    """The likelihood method (:data:`shadowcarve.pipeline.METHODS`):
    :func:`likelihood_stack` (its options), the fit cleaned with the rays it blocks
    (:func:`shadowcarve.method.clean_occupancy`).

    Returns
    -------
    output : MethodOutput
    """
    check_trim_side(trim_side)
    if not tof:
        raise InputError("tof", "the likelihood method fits the transients themselves: it "
                                "needs time of flight")
    rays, carving, fit, timings = likelihood_stack(stack, resolution=resolution,
                                                   volume=volume, progress=progress,
                                                   **options)
    settings = {"mode": carving.mode, "footprint_m": carving.params["footprint_m"],
                "min_support": int(min_support), "alpha": round(fit.alpha, 6),
                "smoothness": round(float(fit.params.get("smoothness", 0.0)), 3)}
    occupied = clean_occupancy(fit.occupied, rays, fit.grid, min_support, settings,
                               timings, unconstrained, fitted=True, trim_side=trim_side)
    field = np.where(occupied, fit.mesh_field(), np.minimum(fit.probability, 0.0))
    return MethodOutput(grid=fit.grid, field=field, level=0.5, occupied=occupied,
                        unobserved=carving.unobserved, result=fit, rays=rays,
                        timings=timings, settings=settings)
