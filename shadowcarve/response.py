"""The instrument response: Gaussian (``irf_fwhm``) or measured, and the pulse of an arrival.

A :class:`Response` is the timing response of the sensor to a photon arriving at delay 0:
``samples[j]`` is the probability that it is recorded at a delay in
``[t_first + j bin_width, t_first + (j + 1) bin_width)`` (seconds; ``t_first`` < 0 where the
response starts before the true arrival). Between sample edges the cumulative response is
linear (the response is flat within a sample), so the mass of a pulse at ``tau`` in a bin of
any width and offset is a difference of the cumulative response at the bin's edges.

Models that take a response (gating, the shadow operator, the synthesizer) pass it to the
numba kernels as one float64 array, :func:`kernel_table`: ``[sigma]`` for the Gaussian of
``irf_fwhm`` (today's exact model, normal CDF differences) or ``[t_first, bin_width,
C_0 = 0, C_1, ..., C_N = 1]`` (the cumulative samples) for a measured response.
"""

import math
from dataclasses import dataclass

import numpy as np
from scipy.special import ndtr

from .errors import InputError, as_array, as_positive_scalar
from .geometry import IRF_TAIL, TIME_SCALE, TIME_UNITS, irf_sigma, unit_hint
from .memory import check_allocation

__all__ = ["Response", "kernel_table", "response_core", "response_fwhm", "response_extent",
           "stack_response", "MAX_SPAN", "aligned_pulse_sums"]

#: The longest a response may reach from the arrival, seconds (1 us: a SPAD's diffusion
#: tail lasts nanoseconds; longer means a unit slip, and a window that cannot be held).
MAX_SPAN = 1e-6

@dataclass(frozen=True, eq=False)
class Response:
    """A sampled instrument response (see the module notes).

    Attributes
    ----------
    samples : (N,) float
        Probability per sample, >= 0, unit sum.
    bin_width : float
        Width of a sample, seconds.
    t_first : float
        Delay of the start of sample 0 from the true arrival, seconds.
    """

    samples: np.ndarray
    bin_width: float
    t_first: float

    def __post_init__(self):
        s = as_array("irf_response", self.samples, shape=(None,))
        if s.size < 1:
            raise InputError("irf_response", "expected at least one sample, found none")
        if np.any(s < 0):
            raise InputError("irf_response", f"expected samples >= 0, found minimum "
                                             f"{s.min()}")
        peak = float(s.max())
        if not peak > 0:
            raise InputError("irf_response", "expected a positive sum, found 0")
        total = float((s / peak).sum()) * peak         # no overflow for samples near 1e308
        if abs(total - 1.0) > 1e-12:                   # stored samples stay as they are
            s = s / peak / float((s / peak).sum())
        else:
            s = s.copy()
        s.flags.writeable = False
        put = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731  (own fields)
        put("samples", s)
        bw = as_positive_scalar("bin_width", self.bin_width)
        lo, hi = TIME_SCALE
        if not lo <= bw <= hi:
            raise InputError("irf_bin_width", f"expected seconds between {lo:g} and {hi:g} "
                                              f"(0.1 ps to 10 ns), found {bw:g}"
                                              f"{unit_hint(bw, lo, hi, TIME_UNITS)}")
        put("bin_width", bw)
        t_first = float(as_array("irf_t_first", self.t_first, shape=()))
        span = max(abs(t_first), abs(t_first + bw * s.size))
        if not span <= MAX_SPAN:
            raise InputError("irf_t_first" if abs(t_first) > MAX_SPAN else "irf_response",
                             f"expected a response within {MAX_SPAN * 1e6:g} us of the "
                             f"arrival, found one reaching {span:.3g} s (t_first "
                             f"{t_first:.3g} s, {s.size} samples of {bw:.3g} s)")
        put("t_first", t_first)

    # constructors ------------------------------------------------------------------------
    @classmethod
    def gaussian(cls, fwhm, bin_width, tail=IRF_TAIL):
        """The Gaussian of FWHM ``fwhm`` sampled at ``bin_width`` over +- ``tail`` sigma
        (seconds), centred on the arrival (the library's model when no response is given).
        """
        sigma = irf_sigma(as_positive_scalar("irf_fwhm", fwhm))
        bw = as_positive_scalar("bin_width", bin_width)
        n = int(math.ceil(tail * sigma / bw))
        check_allocation("irf_fwhm", 4 * 8 * (2 * n + 2), f"a Gaussian of {2 * n + 1} "
                                                         f"samples")
        edges = (np.arange(-n, n + 1)) * bw
        return cls(np.diff(ndtr(edges / sigma)), bw, -n * bw)

    @classmethod
    def spad(cls, fwhm, bin_width, tail_weight, tail_tau, tail_tausigma=12.0):
        """A SPAD-like response: the Gaussian of ``fwhm`` convolved with ``(1 - W) delta +
        W exp(-t / tau) / tau`` (``W = tail_weight`` in [0, 1), ``tau = tail_tau`` seconds,
        the diffusion tail), sampled at ``bin_width`` up to ``tail_tausigma`` tau.
        """
        w = float(tail_weight)
        if not 0 <= w < 1:
            raise InputError("tail_weight", f"expected a fraction in [0, 1), found {w}")
        tau = as_positive_scalar("tail_tau", tail_tau)
        if not tail_tausigma * tau <= MAX_SPAN:
            raise InputError("tail_tau", f"expected a tail of at most "
                                         f"{MAX_SPAN / tail_tausigma * 1e9:.3g} ns (it is "
                                         f"sampled over {tail_tausigma:g} tau), found "
                                         f"{tau:.3g} s")
        g = cls.gaussian(fwhm, bin_width)
        bw = g.bin_width
        n_tail = int(math.ceil(tail_tausigma * tau / bw))
        # the tail's mass around each whole-sample shift j bw: over [(j - 1/2) bw,
        # (j + 1/2) bw) (from 0 for j = 0), so that its mean stays tau
        e = np.diff(-np.exp(-np.clip(np.arange(n_tail + 1) - 0.5, 0, None) * bw / tau))
        kernel = w * e
        kernel[0] += 1.0 - w
        return cls(np.convolve(g.samples, kernel), bw, g.t_first)

    @classmethod
    def from_capture(cls, counts, t0, bin_width, arrival, dark=None, floor=1e-4):
        """A response measured from a calibration capture: one pulse arriving at ``arrival``.

        Parameters
        ----------
        counts : (T,) float
            The histogram of the calibration pulse (one detector, or several summed after
            aligning them), bins ``[t0 + i bin_width, ...)``.
        t0, bin_width, arrival : float
            Seconds; ``arrival`` is the true arrival time of the pulse.
        dark : float, optional
            Background counts per bin (default: the median of the histogram's first and
            last tenth).
        floor : float
            Samples are kept from the first to the last bin above ``floor`` times the peak.

        Returns
        -------
        response : Response
        """
        h = as_array("counts", counts, shape=(None,))
        bw = as_positive_scalar("bin_width", bin_width)
        if h.size < 3:
            raise InputError("counts", f"expected a histogram of >= 3 bins, found {h.size}")
        if dark is None:
            edge = max(1, h.size // 10)
            dark = float(np.median(np.concatenate([h[:edge], h[-edge:]])))
        sig = np.clip(h - float(dark), 0.0, None)
        if not sig.max() > 0:
            raise InputError("counts", "no pulse above the dark level")
        a, b = _above_floor(sig, floor)
        return cls(sig[a:b], bw, float(t0) + a * bw - float(arrival))

    @classmethod
    def from_aligned(cls, sums, covered, bin_width, t_first, floor=1e-3):
        """A response measured from many pulses aligned on their arrivals
        (:func:`aligned_pulse_sums`): the mean dark-subtracted count of each delay sample
        over the pulses whose transient covers it, clipped at 0, kept from the first to
        the last sample above ``floor`` times the peak.

        Parameters
        ----------
        sums, covered : (N,) float
            Per delay sample: the summed dark-subtracted counts, and the pulses covering it.
        bin_width, t_first : float
            Seconds: the samples' width and the first one's start from the arrival.
        floor : float

        Returns
        -------
        response : Response
        """
        sums = as_array("sums", sums, shape=(None,))
        covered = as_array("covered", covered, shape=(sums.size,))
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = np.clip(np.where(covered > 0, sums / covered, 0.0), 0.0, None)
        if not mean.max() > 0:
            raise InputError("counts", "no pulse above the dark level")
        a, b = _above_floor(mean, floor)
        return cls(mean[a:b], bin_width, float(t_first) + a * float(bin_width))

    # the response as a function -------------------------------------------------------
    @property
    def cumulative(self):
        """(N + 1,) float: the cumulative response at the sample edges, 0 ... 1."""
        c = np.minimum(np.concatenate([[0.0], np.cumsum(self.samples)]), 1.0)
        c[-1] = 1.0
        return c

    @property
    def support(self):
        """(start, end) delays (seconds) outside which the response is 0."""
        return self.t_first, self.t_first + self.bin_width * self.samples.size

    def cdf(self, delay):
        """Cumulative response at ``delay`` (seconds, any shape): linear between edges."""
        edges = self.t_first + self.bin_width * np.arange(self.samples.size + 1)
        return np.interp(np.asarray(delay, float), edges, self.cumulative)

    def quantile(self, p):
        """The delay (seconds) at which the cumulative response reaches ``p`` in [0, 1]."""
        c = self.cumulative
        edges = self.t_first + self.bin_width * np.arange(c.size)
        p = np.clip(np.asarray(p, float), 0.0, 1.0)
        j = np.clip(np.searchsorted(c, p, side="right") - 1, 0, c.size - 2)
        step = c[j + 1] - c[j]
        with np.errstate(divide="ignore", invalid="ignore"):
            frac = np.where(step > 0, (p - c[j]) / step, 0.0)
        return edges[j] + frac * self.bin_width

    def extent(self, gate_sigmas):
        """(lo, hi) delays (seconds) of a gate of ``gate_sigmas``: the central interval
        holding the mass of a Gaussian's +- ``gate_sigmas`` sigma (99.7 % for 3)."""
        return response_extent(kernel_table(None, self), gate_sigmas)

    def bin_masses(self, arrival, t0, bin_width, n_bins):
        """The pulse of an arrival integrated over the bins of a histogram.

        Parameters
        ----------
        arrival : float
            True arrival time, seconds.
        t0, bin_width : float
            Start of bin 0 and bin width of the histogram, seconds.
        n_bins : int

        Returns
        -------
        first : int
            Index of the first bin of ``masses`` (>= 0).
        masses : (M,) float
            Mass of the response in bins ``first, first + 1, ...``, clipped to bins
            ``0:n_bins`` (empty when the pulse misses the histogram).
        """
        lo, hi = self.support
        a = max(int(math.floor((arrival + lo - t0) / bin_width)), 0)
        b = min(int(math.floor((arrival + hi - t0) / bin_width)) + 1, int(n_bins))
        if b <= a:
            return a, np.zeros(0)
        edges = t0 + np.arange(a, b + 1) * bin_width - arrival
        return a, np.diff(self.cdf(edges))

    def resampled(self, bin_width):
        """The same response sampled at another ``bin_width`` (seconds), same start."""
        bw = as_positive_scalar("bin_width", bin_width)
        lo, hi = self.support
        n = max(int(math.ceil((hi - lo) / bw - 1e-9)), 1)
        check_allocation("irf", 4 * 8 * (n + 1), f"the response at {bw:.3g} s bins")
        return Response(np.clip(np.diff(self.cdf(lo + bw * np.arange(n + 1))), 0.0, None),
                        bw, lo)


def _above_floor(samples, floor):
    """``a, b``: the samples ``a:b`` from the first to the last at least ``floor`` times
    the peak."""
    keep = np.flatnonzero(samples >= floor * samples.max())
    return keep[0], keep[-1] + 1


def aligned_pulse_sums(counts, t0, bin_width, arrivals, dark, t_first, n_samples):
    """Transients of one pulse each, aligned on their arrivals: the counts less the dark
    level summed per delay sample (bin centre minus arrival, in samples of ``bin_width``
    from ``t_first``), and the transients covering each sample.

    Parameters
    ----------
    counts : (P, T) float
        One pulse per row; bins ``[t0 + i bin_width, ...)``, seconds.
    t0, bin_width : float
    arrivals : (P,) float
        Seconds: each pulse's arrival.
    dark : (P,) float
        Dark counts per bin of each row.
    t_first : float
        Seconds from the arrival where the first sample starts (< 0: before it).
    n_samples : int

    Returns
    -------
    sums, covered : (n_samples,) float
    """
    counts = np.asarray(counts, np.float64)
    if counts.ndim != 2:
        raise InputError("counts", f"expected (pulses, bins), found shape {counts.shape}")
    arrivals = as_array("arrivals", arrivals, shape=(counts.shape[0],))
    dark = as_array("dark", dark, shape=(counts.shape[0],))
    bw = as_positive_scalar("bin_width", bin_width)
    centres = float(t0) + (np.arange(counts.shape[1]) + 0.5) * bw
    j = np.floor((centres[None, :] - arrivals[:, None] - float(t_first)) / bw).astype(np.int64)
    inside = (j >= 0) & (j < int(n_samples))
    sums = np.bincount(j[inside], (counts - dark[:, None])[inside], int(n_samples))
    return sums, np.bincount(j[inside], minlength=int(n_samples)).astype(np.float64)


def kernel_table(irf_fwhm=None, response=None):
    """The response as the kernels take it (see the module notes): float64 array.

    ``response`` (a :class:`Response`) wins; without it, ``[sigma]`` of the Gaussian of
    ``irf_fwhm`` seconds.
    """
    if response is None:
        return np.array([irf_sigma(as_positive_scalar("irf_fwhm", irf_fwhm))])
    return np.ascontiguousarray(np.concatenate([[response.t_first, response.bin_width],
                                                response.cumulative]), dtype=np.float64)


def response_extent(table, gate_sigmas):
    """(lo, hi) delays (seconds) that a gate of ``gate_sigmas`` covers for a kernel table:
    ``+- gate_sigmas sigma`` for the Gaussian, the same central mass for a measured one
    (the arithmetic of the kernels' ``irf_extent``, so that both agree to the bit). A
    plain number is taken as the Gaussian's sigma."""
    table = np.atleast_1d(np.asarray(table, np.float64))
    g = float(gate_sigmas)
    if table.size == 1:
        return -g * float(table[0]), g * float(table[0])
    q = 0.5 * math.erfc(g * 0.7071067811865476)      # Phi(-g)
    return _table_quantile(table, q), _table_quantile(table, 1.0 - q)


def response_fwhm(table):
    """(fwhm, peak) of a kernel table, seconds: the Gaussian's FWHM and 0 for ``[sigma]``;
    for a measured table the width at half its peak density (the crossings linear between
    the samples' centres) and the centre of its peak sample."""
    table = np.atleast_1d(np.asarray(table, np.float64))
    if table.size == 1:
        return float(table[0]) / irf_sigma(1.0), 0.0
    density = np.diff(table[2:])
    peak = int(np.argmax(density))
    half = 0.5 * density[peak]
    left = peak
    while left > 0 and density[left - 1] >= half:
        left -= 1
    right = peak
    while right < density.size - 1 and density[right + 1] >= half:
        right += 1
    lo_cross = left - (density[left] - half) / (density[left] - density[left - 1]) \
        if left > 0 else 0.0
    hi_cross = right + (density[right] - half) / (density[right] - density[right + 1]) \
        if right < density.size - 1 else float(density.size - 1)
    return (float(max(hi_cross - lo_cross, 1.0) * table[1]),
            float(table[0] + (peak + 0.5) * table[1]))


def response_core(table, gate_sigmas):
    """(lo, hi) delays (seconds) of the response's core: ``+- gate_sigmas sigma`` for the
    Gaussian, and for a measured table its peak ``+- gate_sigmas`` times the sigma of a
    Gaussian of its FWHM (:func:`response_fwhm`). For the Gaussian the core is the window
    :func:`response_extent` gives; for a response with a long tail it is far shorter
    (the tail holds mass, not the pulse's position)."""
    table = np.atleast_1d(np.asarray(table, np.float64))
    g = float(gate_sigmas)
    if table.size == 1:
        return -g * float(table[0]), g * float(table[0])
    fwhm, centre = response_fwhm(table)
    sigma = irf_sigma(fwhm)
    return float(centre - g * sigma), float(centre + g * sigma)


def _table_quantile(table, p):
    """Delay at which a measured kernel table's cumulative response reaches ``p``."""
    c = table[2:]
    n = c.size - 1
    if p <= 0.0:
        return float(table[0])
    if p >= 1.0:
        return float(table[0] + n * table[1])
    lo = min(int(np.searchsorted(c, p, side="right")) - 1, n - 1)
    step = c[lo + 1] - c[lo]
    frac = (p - c[lo]) / step if step > 0.0 else 0.0
    return float(table[0] + (lo + frac) * table[1])


def stack_response(stack, response=None):
    """The kernel table of a stack: ``response`` if given, else the stack's measured
    response (``stack.response``), else its Gaussian ``irf_fwhm``. The measured response
    is resampled to the stack's bin width when it has another one."""
    response = response if response is not None else getattr(stack, "response", None)
    if response is not None and not np.isclose(response.bin_width, stack.bin_width,
                                               rtol=1e-9, atol=0):
        response = response.resampled(stack.bin_width)
    return kernel_table(stack.irf_fwhm, response)
