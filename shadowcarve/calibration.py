"""Self-calibration of a capture from its own direct pulses.

An instrument does not record what its description says: the sync delay between the
laser trigger and the TCSPC is known to within nanoseconds at best, each SPAD pixel has
its own timing skew, galvo-steered spots land millimetres to centimetres off their
nominal positions, and a few pixels are dead or hot. The direct pulses of the lit rays
over-determine all of it: a lit segment l -> s arrives at

    t(l, s) = (|l - g| + |s - l| + |s - h|) / c + delay + offset_s

in the written time frame (seconds), with the spots l on their wall. This module
estimates ``delay`` (searched over the whole window and at least +- 5 ns), one
``offset_s`` per detector point (zero mean over the detectors that measure it: their
mean *is* the delay) and each spot's position within its wall (the detector points are
taken as surveyed), and finds the bad detector points.

Estimates
---------
1. The delay: every ray's counts are histogrammed by their lag from its predicted
   arrival (less the transient's mean level); the histogram, matched-filtered with the
   response, peaks at the delay (:func:`~shadowcarve._kernels.delay_histogram`).
2. Coarse offsets: the same, aligned on each ray's predicted arrival plus the delay,
   summed per detector and per spot within +- ``COARSE_WINDOW``.
3. Arrivals: each ray's pulse is fitted (arrival and photons, Poisson maximum
   likelihood with the response's own shape, Gaussian or measured); pulses of one
   transient whose windows overlap (several spots on at once) are fitted together, and
   each arrival's variance is the inverse Fisher information of its cluster.
4. The model: weighted least squares of the arrivals of the rays with a clear pulse
   (photons at least ``MIN_PULSE_Z`` standard deviations), Gauss-Newton in the spot
   positions, the offsets eliminated by their Schur complement; rays more than 5 robust
   standard deviations off are dropped. Steps 3 and 4 run twice, the second time from
   the first model's predictions. Where several spots are on at once a detector has only
   a handful of clear pulses, and offsets fitted together with the spots absorb the
   spots' errors (a capture without skew then gets offsets of tens of picoseconds and
   spots further off than written): the first model has either the offsets or the
   spots, whichever has the lower Bayesian information criterion; the second has both.
5. Where too few pulses stand alone for offsets (every spot on at once): each detector
   point's shift fitted to its whole transients, binary visibilities profiled out
   (:func:`_transient_shifts`); the spots are not estimated, and where the model leaves
   the counts unexplained (Pearson's chi-square per bin over ``MAX_PEARSON``) the
   offsets are not applied (``'auto'``) and the calibration says so.

A common shift of every spot along the wall partly trades against the offsets (both
change every arrival); the offsets are not constrained beyond their zero mean, and a
weak prior (``SPOT_PRIOR`` metres) keeps the spots' system regular where few rays see a
spot. Where a spot has fewer than ``MIN_SPOT_RAYS`` clear pulses it keeps its written
position; a detector with fewer than ``MIN_DETECTOR_RAYS`` keeps offset 0.

Applying an estimate
--------------------
``mode='auto'`` applies each part (delay, offsets, spots) where dropping it loses a
clear likelihood margin: a likelihood-ratio test of the arrival times at a false-alarm
probability of ``FALSE_ALARM`` (the chi-square statistic scaled by the fit's reduced
chi-square when above 1), and where it changes the predicted arrivals by at least
``MIN_EFFECT`` of the response's FWHM rms (spots: or move them by ``MIN_SPOT_MOVE``
rms). ``'time'`` applies the delay and the offsets, ``'full'`` also the spots, whatever
the test says; ``'none'`` estimates nothing. Applying gives a new stack
(:func:`apply_calibration`): ``t0`` less the delay (exact), each detector's transient
moved by its offset in whole bins (the remainder, at most half a bin, is left), the
spots at their estimated positions.

Bad detector points (every mode but ``'none'``): dead (no counts where the dark level
alone predicts many, or, without dark counts, no lit ray where the neighbours see
light), hot (a dark rate over ``HOT_FACTOR`` times their neighbours'), and points whose
timing is off by more than the response's FWHM and not corrected, or erratic (their
arrivals scatter over ``ERRATIC_SCALE`` times their uncertainty). Their rays become
unknown (the stack field ``bad_detectors``, with those the file already lists).

It cannot work without lit rays (an empty capture gives no pulse) or for a delay beyond
the window (no pulse left inside it); where every pulse overlaps, the spots stay as
written.
"""

import math
import time
from dataclasses import dataclass, field, replace

import numba
import numpy as np
from scipy import ndimage
from scipy.stats import chi2
from threadpoolctl import ThreadpoolController

from ._kernels import (MAX_CLUSTER, arrival_slopes, fit_pulses, lag_histograms, n_chunks,
                       near_profiles, shift_scan, shift_terms)
from .errors import InputError
from .geometry import SPEED_OF_LIGHT, path_times, radiance_weights
from .io.stack import bad_detector_mask
from .pileup import correct_pileup
from .response import (Response, aligned_pulse_sums, kernel_table, response_core,
                       response_extent, stack_response)
from .progress import progress_bar
from .spot_fit import fit_spots

__all__ = ["MODES", "Calibration", "calibrate_stack", "apply_calibration",
           "summary_lines", "ShiftedTransients", "residuals", "measured_response",
           "RESPONSE_SPAN"]

#: ``calibrate`` values: estimate and apply from the data, nothing, time only, all
MODES = ("auto", "none", "time", "full")
#: the parts of a calibration
PARTS = ("delay", "offsets", "spots")

#: seconds: the delay is searched over at least +- this (and the whole window)
MIN_SEARCH = 5e-9
#: seconds: coarse offsets are searched within +- this of the delay's arrivals (4 FWHM
#: where several spots are on at once)
COARSE_WINDOW = 1e-9
#: photons of a pulse over their standard deviation for its arrival to count
MIN_PULSE_Z = 4.0
#: FWHM to the nearest other pulse of the transient for its arrival to count
MIN_GAP = 1.0
MIN_DETECTOR_RAYS = 3
MIN_SPOT_RAYS = 10
#: metres: weak prior on each spot's displacement
SPOT_PRIOR = 0.2
#: false-alarm probability of the likelihood-ratio test of each part
FALSE_ALARM = 1e-6
#: least effect of a part applied in ``auto`` (rms change of the arrivals over FWHM)
MIN_EFFECT = 0.05
#: metres: or the spots' rms move
MIN_SPOT_MOVE = 1e-3
#: the reduced chi-square of the arrival model above which nothing is applied
MAX_CHI2 = 3.0
HOT_FACTOR = 10.0
#: seconds: the bins read around the pulses' windows for the dark level (at least 4 FWHM)
DARK_MARGIN = 0.5e-9
ERRATIC_SCALE = 4.0
#: dead by dark counts: the detector recorded under this share of the dark counts
#: expected, where those are at least ``DEAD_MIN_DARK``
DEAD_SHARE, DEAD_MIN_DARK = 0.05, 20.0


@dataclass(frozen=True, eq=False)
class Calibration:
    """What :func:`calibrate_stack` estimated from a stack, and what it applies.

    Attributes
    ----------
    mode : str
        The mode asked for (:data:`MODES`).
    estimated, applied : tuple of str
        The parts (:data:`PARTS`) the data determined, and those applied.
    delay, delay_sigma : float
        Seconds: the global delay (arrivals appear this much later than the written
        description predicts) and its standard deviation.
    detector_offsets, detector_offsets_sigma : (S,) float
        Seconds, zero mean over the detectors estimated; NaN sigma where not estimated.
    laser_points : (L, 3) float
        Metres: the spots as estimated (written where not estimated).
    written_laser_points : (L, 3) float
    spot_sigma : (L,) float
        Metres: rms error of each estimated spot position (NaN where not estimated).
    dead, hot, timing_off, known_bad : (S,) bool
        Detector points found dead, hot, off by more than the FWHM (or erratic), and
        those the stack's ``bad_detectors`` field lists.
    excluded : (S,) bool
        Detector points whose rays become unknown.
    gains : dict
        Nats: log-likelihood of the arrival times gained by each estimated part (the
        full model against it without the part).
    log_likelihood_gain : float
        Nats: the applied model against the written values.
    chi2_reduced : float
        Of the arrival model; fitted to whole transients, Pearson's chi-square of the
        counts per bin (bins expecting at least one count).
    rays : int
        Clear pulses the model was fitted to (after outliers were dropped).
    search : (float, float)
        Seconds: the range of delays searched.
    arrival, arrival_sigma : (L, S) float
        Seconds: each segment's fitted arrival in the written frame (NaN where none).
    notes : tuple of str
    seconds : float
    fitted_to : str
        ``'pulses'``: the arrivals of clear pulses; ``'transients'``: whole transients
        (every pulse overlapping; ``rays`` counts the rays found lit there).
    """

    mode: str
    estimated: tuple
    applied: tuple
    delay: float
    delay_sigma: float
    detector_offsets: np.ndarray
    detector_offsets_sigma: np.ndarray
    laser_points: np.ndarray
    written_laser_points: np.ndarray
    spot_sigma: np.ndarray
    dead: np.ndarray
    hot: np.ndarray
    timing_off: np.ndarray
    known_bad: np.ndarray
    excluded: np.ndarray
    gains: dict = field(default_factory=dict)
    log_likelihood_gain: float = 0.0
    chi2_reduced: float = float("nan")
    rays: int = 0
    search: tuple = (0.0, 0.0)
    arrival: np.ndarray = None
    arrival_sigma: np.ndarray = None
    notes: tuple = ()
    seconds: float = 0.0
    bin_width: float = 0.0
    fitted_to: str = "pulses"

    @property
    def changes_stack(self):
        """Whether applying it changes the stack (a part applied or a point excluded
        beyond those the stack lists)."""
        return bool(self.applied) or bool(np.any(self.excluded & ~self.known_bad))

    def shifts(self):
        """(S,) int: the whole bins each detector's transient is moved earlier."""
        if "offsets" not in self.applied:
            return np.zeros(len(self.detector_offsets), np.int64)
        return np.rint(self.detector_offsets / self.bin_width).astype(np.int64)

    def as_dict(self):
        """A JSON-ready summary (seconds, metres)."""
        est = np.isfinite(self.detector_offsets_sigma)
        move = np.linalg.norm(self.laser_points - self.written_laser_points, axis=1)
        return {"mode": self.mode, "estimated": list(self.estimated),
                "applied": list(self.applied), "delay_s": self.delay,
                "delay_sigma_s": self.delay_sigma,
                "detector_offsets_rms_s": _rms(self.detector_offsets[est]),
                "detector_offsets_max_s": float(np.max(np.abs(self.detector_offsets[est]),
                                                       initial=0.0)),
                "detectors_estimated": int(est.sum()),
                "spot_move_rms_m": _rms(move),
                "spot_sigma_median_m": _median(self.spot_sigma),
                "dead": int(self.dead.sum()), "hot": int(self.hot.sum()),
                "timing_off": int(self.timing_off.sum()),
                "known_bad": int(self.known_bad.sum()),
                "excluded": int(self.excluded.sum()),
                "log_likelihood_gain_nats": self.log_likelihood_gain,
                "gains_nats": dict(self.gains), "chi2_reduced": self.chi2_reduced,
                "rays": self.rays, "fitted_to": self.fitted_to,
                "search_s": list(self.search),
                "notes": list(self.notes), "seconds": round(self.seconds, 3)}

    def as_arrays(self):
        """The calibration as ``calibration_*`` arrays (for ``.npz`` evidence files)."""
        return {"calibration_applied": np.array(",".join(self.applied)),
                "calibration_delay": np.float64(self.delay),
                "calibration_delay_sigma": np.float64(self.delay_sigma),
                "calibration_detector_offsets": self.detector_offsets,
                "calibration_detector_offsets_sigma": self.detector_offsets_sigma,
                "calibration_laser_points": self.laser_points,
                "calibration_written_laser_points": self.written_laser_points,
                "calibration_spot_sigma": self.spot_sigma,
                "calibration_dead": self.dead, "calibration_hot": self.hot,
                "calibration_timing_off": self.timing_off,
                "calibration_excluded": self.excluded,
                "calibration_log_likelihood_gain": np.float64(self.log_likelihood_gain)}


def _rms(x):
    x = np.asarray(x, float)
    return float(np.sqrt(np.mean(x ** 2))) if x.size else 0.0


def _median(x):
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return float(np.median(x)) if x.size else None


def _scaled(value, scale, unit, spec=".1f"):
    """``value * scale`` formatted with its unit, or ``'unknown'`` for None (no finite
    value)."""
    return "unknown" if value is None else f"{format(value * scale, spec)} {unit}"


# ---------------------------------------------------------------------------------------
# the response as the calibration kernels take it

@dataclass(frozen=True)
class _Pulse:
    """The response for the fits: a kernel table (the Gaussian finely sampled), the
    window ``lo, hi`` (3 sigmas' mass), the core (1 sigma's), the support a pulse is
    modelled over (4 sigmas': all but 6e-5 of it), the FWHM and the step of the shift
    search (a sigma of the response's core, :func:`~shadowcarve.response.response_core`:
    for a measured response the Gaussian of its FWHM; a long tail holds mass but not the
    pulse's position, and the window's sixth would step by several FWHM) (seconds)."""

    table: np.ndarray
    lo: float
    hi: float
    core: tuple
    support: tuple
    fwhm: float
    step: float

    @property
    def sigma(self):
        return (self.hi - self.lo) / 6.0


def _pulse_model(stack, response):
    table = stack_response(stack, response)
    gaussian = table.size == 1
    if gaussian:             # the Gaussian: sampled at an eighth of a bin for the fits
        table = kernel_table(None, Response.gaussian(stack.irf_fwhm, stack.bin_width / 8))
    lo, hi = response_extent(table, 3.0)
    core = (lo, hi) if gaussian else response_core(table, 3.0)
    return _Pulse(table, lo, hi, response_extent(table, 1.0), response_extent(table, 4.0),
                  float(stack.irf_fwhm), (core[1] - core[0]) / 6.0)


def _density_on(pulse, lags):
    """The response density at delays ``lags`` (seconds)."""
    t = pulse.table
    n = t.size - 3
    u = (np.asarray(lags, float) - t[0]) / t[1]
    j = np.clip(np.floor(u).astype(np.int64), 0, n - 1)
    d = (t[3 + j] - t[2 + j]) / t[1]
    return np.where((u >= 0) & (u < n), d, 0.0)


#: bytes of counts one kernel call reads at most where the stack is read in batches
BATCH_BYTES = 64 * 2**20
#: bytes of counts held in memory whole: a stack's counts up to this size are read once
#: and shared by every pass; larger ones are read again by each pass, in batches
HOLD_BYTES = 512 * 2**20


class _Counts:
    """A stack's counts as the calibration's passes read them: blocks of consecutive
    measurements, views where the counts are an array already (in memory or a memory
    map), else read into one buffer, reused by every batch (and kept for every later
    pass, where the whole stack fits in ``HOLD_BYTES``)."""

    def __init__(self, stack):
        self.stack = stack
        tr = stack.transients
        K, S, T = stack.n_measurements, stack.n_detectors, stack.n_bins
        self.size = max(S * T * np.dtype(tr.dtype).itemsize, 1)
        self.held = tr if isinstance(tr, np.ndarray) and tr.flags.c_contiguous else None
        self.hold = K * self.size <= HOLD_BYTES
        self.buffer = None

    def blocks(self):
        """(k0, k1, counts (k1 - k0, S, T)) of consecutive measurements, all of them."""
        stack = self.stack
        K = stack.n_measurements
        if self.held is not None:
            yield 0, K, self.held
            return
        per = K if self.hold else max(1, int(BATCH_BYTES // self.size))
        if self.buffer is None:
            self.buffer = np.empty((per, stack.n_detectors, stack.n_bins),
                                   stack.transients.dtype)
        for k0 in range(0, K, per):
            k1 = min(K, k0 + per)
            for k in range(k0, k1):
                self.buffer[k - k0] = stack.transients[k]
            yield k0, k1, self.buffer[:k1 - k0]
        if self.hold:
            self.held = self.buffer


def _measurements(counts, progress, desc):
    """(k, counts (S, T)) of every measurement of :class:`_Counts` ``counts``."""
    with progress_bar(total=counts.stack.n_measurements, desc=desc, unit="meas",
                      show=progress, leave=False) as bar:
        for k0, k1, block in counts.blocks():
            for k in range(k0, k1):
                yield k, block[k - k0]
                bar.update(1)


def _batches(counts, times, progress, desc):
    """(k0, k1, counts (B, S, T), starts (B, M, S), spots (B, M) int, n_on (B,) int) of
    the blocks of :class:`_Counts` ``counts``; ``times`` (L, S) are the starts of each
    spot's pulses (padded with 0 beyond ``n_on``)."""
    stack = counts.stack
    S = stack.n_detectors
    M = int(stack.patterns.sum(axis=1).max())
    with progress_bar(total=stack.n_measurements, desc=desc, unit="meas", show=progress,
                      leave=False) as bar:
        for k0, k1, block in counts.blocks():
            spots = np.full((k1 - k0, M), -1, np.int64)
            starts = np.zeros((k1 - k0, M, S))
            n_on = np.zeros(k1 - k0, np.int64)
            for b, k in enumerate(range(k0, k1)):
                on = stack.spots_on(k)
                n_on[b], spots[b, :len(on)], starts[b, :len(on)] = len(on), on, times[on]
            yield k0, k1, block, starts, spots, n_on
            bar.update(k1 - k0)


# ---------------------------------------------------------------------------------------
# 1. and 2. the delay and the coarse shifts, in one pass

def _coarse_half(stack, pulse):
    """Seconds: the coarse profiles' half-width (``COARSE_WINDOW``, or 4 FWHM where
    several spots are on at once)."""
    return COARSE_WINDOW if stack.patterns.sum(axis=1).max() == 1 else 4.0 * pulse.fwhm


def _spot_rays(stack, taus, pulse):
    """(m, S) bool: which of one measurement's rays (arrivals ``taus`` (m, S)) a spot's
    coarse profile sums: those with no other pulse of their transient near enough to
    make a second peak in it (spots on together keep their time differences over many
    detectors; a detector's profile sums all its rays: there the others' pulses fall at
    lags that differ from ray to ray)."""
    return _gaps(taus) >= 2.0 * _coarse_half(stack, pulse) + pulse.hi - pulse.lo


def _peak_of(H, V, lags, pulse):
    """The matched-filter peak of a lag histogram ``H`` (Poisson variance ``V``): the
    delay its centroid gives and the peak's z."""
    dlag = lags[1] - lags[0]
    kernel = _density_on(pulse, np.arange(pulse.core[0], pulse.core[1], dlag))
    # Hf[q] sums H over lags[q] + (the response's core) weighted by the response: it
    # peaks where the core's start lies at lags[q] (the core, not the whole window: a
    # diffusion tail's would take in the pulses of other spots)
    Hf = np.correlate(H, kernel, "full")[kernel.size - 1:]
    Vf = np.correlate(V, kernel ** 2, "full")[kernel.size - 1:]
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(Vf > 0, Hf / np.sqrt(Vf), 0.0)
    q = int(np.argmax(z))
    return _parabola_peak(Hf, lags, q) - pulse.core[0], float(z[q])


def _lag_pass(counts, times, pulse, progress):
    """The delay and the coarse shifts of each detector and spot beyond it.

    With one spot per measurement first near the predicted arrivals only
    (:func:`_near_pass`); where no peak there holds half the stack's signal, and with
    several spots on at once (whose pulses leave no bins near them to tell the dark
    level by), over every lag the window allows and at least ``MIN_SEARCH``
    (:func:`_wide_pass`).

    Returns
    -------
    delay : float or None
        Seconds (None where no peak stands out).
    z : float
        Of its peak.
    searched : (float, float)
        Seconds: the delays searched.
    detector_shifts, spot_shifts : (S,), (L,) float
        Seconds beyond the delay (NaN where no peak stands out).
    """
    if counts.stack.patterns.sum(axis=1).max() == 1:
        near = _near_pass(counts, times, pulse, progress)
        if near is not None:
            return near
    return _wide_pass(counts, times, pulse, progress)


def _near_pass(counts, times, pulse, progress):
    """:func:`_lag_pass` within +- the coarse window of the predicted arrivals (reading
    only those bins; one spot per measurement), or None where its peak is weak, at its
    edge or holds under half of the counts there above the baseline (the dark level)."""
    stack = counts.stack
    bw, t0 = stack.bin_width, stack.t0
    half = _coarse_half(stack, pulse)
    steps = int(math.ceil(half / bw))
    first, n = -steps, 2 * steps + 1
    dlag = bw / 4.0
    lag0 = first * bw - bw
    nfine = int(math.ceil((n + 2) * bw / dlag))
    chunks = n_chunks(1 << 62)
    fine = np.zeros((chunks, nfine))
    det = np.zeros((stack.n_detectors, n))
    spot = np.zeros((chunks, stack.n_spots, n))
    for _, _, block, starts, spots, n_on in _batches(counts, times, progress,
                                                      "calibration: delay"):
        use = np.zeros(starts.shape, bool)
        for b, m in enumerate(n_on):
            use[b, :m] = _spot_rays(stack, starts[b, :m], pulse)
        near_profiles(block, starts, spots, n_on, use, t0, bw, first, lag0, dlag, fine,
                      det, spot)
    spot = spot.sum(axis=0)
    H = fine.sum(axis=0)
    lags = lag0 + (np.arange(nfine) + 0.5) * dlag
    base = float(np.median(H))
    delay, z = _peak_of(H - base, H, lags, pulse)
    window = (lags >= delay + pulse.lo) & (lags <= delay + pulse.hi)
    captured = float(np.sum(H[window] - base))
    signal = float(np.sum(H - base))
    inside = abs(delay) <= half - (pulse.hi - pulse.lo)
    if not (z > 10.0 and inside and signal > 0 and captured >= 0.5 * signal):
        return None
    coarse = (first + np.arange(n)) * bw
    shifts = [_profile_peaks(p - np.median(p, axis=1, keepdims=True), p, coarse, pulse) -
              delay for p in (det, spot)]
    return delay, z, (-half, half), shifts[0], shifts[1]


def _wide_pass(counts, times, pulse, progress):
    """:func:`_lag_pass` over every lag: the lag histograms of every ray
    (:func:`~shadowcarve._kernels.lag_histograms`), summed and by detector and spot."""
    stack = counts.stack
    bw, t0 = stack.bin_width, stack.t0
    lo = min(t0 - times.max(), -MIN_SEARCH) + pulse.lo
    hi = max(stack.t_end - times.min(), MIN_SEARCH) + pulse.hi
    dlag = bw / 4.0
    nlag = int(math.ceil((hi - lo) / dlag))
    ic = np.floor((times - t0) / bw).astype(np.int64)
    first = -int(ic.max())
    ncoarse = stack.n_bins - int(ic.min()) - first
    chunks = n_chunks(1 << 62)
    hist, var, fine = (np.zeros((chunks, nlag)), np.zeros((chunks, nlag)),
                       np.zeros((chunks, nlag + 1)))
    det = np.zeros((stack.n_detectors, ncoarse), np.float32)
    det_diff = np.zeros((stack.n_detectors, ncoarse + 1), np.float32)
    spot = np.zeros((stack.n_spots, ncoarse))
    spot_diff = np.zeros((stack.n_spots, ncoarse + 1))
    for k, block in _measurements(counts, progress, "calibration: delay (wide)"):
        on = stack.spots_on(k)
        out, out_diff = (np.zeros((chunks, len(on), ncoarse)),
                         np.zeros((chunks, len(on), ncoarse + 1)))
        lag_histograms(block, np.ascontiguousarray(times[on]),
                       np.ones((len(on), stack.n_detectors), bool),
                       _spot_rays(stack, times[on], pulse),
                       block.mean(axis=1, dtype=np.float64), t0, bw, lo, dlag, first, hist,
                       var, fine, det, det_diff, out, out_diff)
        spot[on] += out.sum(axis=0)
        spot_diff[on] += out_diff.sum(axis=0)
    H = hist.sum(axis=0) - np.cumsum(fine.sum(axis=0))[:-1]
    lags = lo + (np.arange(nlag) + 0.5) * dlag
    delay, z = _peak_of(H, var.sum(axis=0), lags, pulse)
    searched = (lo - pulse.lo, hi - pulse.hi)
    if not z > 10.0:
        return None, z, searched, None, None
    coarse = (first + np.arange(ncoarse)) * bw
    near = np.abs(coarse - delay) <= _coarse_half(stack, pulse)
    det_net = det[:, near] - np.cumsum(det_diff, axis=1, dtype=np.float64)[:, :-1][:, near]
    spot_net = spot[:, near] - np.cumsum(spot_diff, axis=1)[:, :-1][:, near]
    return (delay, z, searched,
            _profile_peaks(det_net, det[:, near], coarse[near], pulse) - delay,
            _profile_peaks(spot_net, spot[:, near], coarse[near], pulse) - delay)


def _parabola_peak(f, lags, q):
    """The lag of the maximum of the parabola through ``f`` at ``q - 1, q, q + 1`` (the
    matched filter's peak between samples; ``lags`` evenly spaced)."""
    if q <= 0 or q >= len(f) - 1:
        return float(lags[q])
    a, b, c = f[q - 1], f[q], f[q + 1]
    den = a - 2.0 * b + c
    step = 0.5 * (a - c) / den if den < 0 else 0.0
    return float(lags[q] + np.clip(step, -0.5, 0.5) * (lags[1] - lags[0]))


def _profile_peaks(profiles, raw, lags, pulse, min_z=6.0):
    """Per row of ``profiles`` (R, n) over ``lags`` (n,) seconds: the arrival of its
    matched-filter peak (the response's core; between samples by a parabola; NaN where
    the peak is under ``min_z``
    standard deviations of its Poisson noise, from the raw counts ``raw`` (R, n), or at
    the edge of the lags)."""
    if len(lags) < 3:               # bins as wide as the search: no peak to place
        return np.full(len(profiles), np.nan)
    dt = lags[1] - lags[0]
    kernel = _density_on(pulse, pulse.core[0] + dt * np.arange(int(math.ceil(
        (pulse.core[1] - pulse.core[0]) / dt))))
    origin = -(kernel.size // 2)
    filt = ndimage.correlate1d(profiles, kernel, axis=1, mode="constant", origin=origin)
    noise = ndimage.correlate1d(np.clip(raw, 0.0, None), kernel ** 2, axis=1,
                                mode="constant", origin=origin)
    q = np.argmax(filt, axis=1)
    rows = np.arange(len(profiles))
    with np.errstate(invalid="ignore", divide="ignore"):
        z = np.where(noise[rows, q] > 0, filt[rows, q] / np.sqrt(noise[rows, q]), 0.0)
    qa, qc = np.clip(q - 1, 0, filt.shape[1] - 1), np.clip(q + 1, 0, filt.shape[1] - 1)
    a, b, c = filt[rows, qa], filt[rows, q], filt[rows, qc]
    den = a - 2.0 * b + c
    with np.errstate(invalid="ignore", divide="ignore"):
        step = np.where(den < 0, np.clip(0.5 * (a - c) / den, -0.5, 0.5), 0.0)
    shift = lags[q] + step * dt - pulse.core[0]
    centre, half = 0.5 * (lags[0] + lags[-1]), 0.5 * (lags[-1] - lags[0])
    return np.where((z >= min_z) & (np.abs(shift - centre) < 0.9 * half), shift, np.nan)


# ---------------------------------------------------------------------------------------
# 3. the arrival of every pulse

_OBS = ("k", "l", "s", "t", "sig_t", "amp", "sig_a", "flag", "start", "gap")


def _gaps(starts):
    """(m, S) seconds from each pulse's start to the nearest other start at its detector
    (inf for one pulse)."""
    m = starts.shape[0]
    if m == 1:
        return np.full(starts.shape, np.inf)
    order = np.argsort(starts, axis=0)
    st = np.take_along_axis(starts, order, axis=0)
    d = np.diff(st, axis=0)
    inf = np.full((1, starts.shape[1]), np.inf)
    near = np.minimum(np.vstack([inf, d]), np.vstack([d, inf]))
    out = np.empty_like(near)
    np.put_along_axis(out, order, near, axis=0)
    return out


def _fit_arrivals(counts, pred, pulse, bound, progress):
    """Every pulse of every measurement fitted from ``pred`` (L, S) within ``+- bound``
    seconds: observation arrays (:data:`_OBS`) and per-transient statistics (counts and
    bins outside the pulses' windows; before the first window, the dark rate's: a
    response's tail and the object's echoes come after the pulses; and in the windows
    and ``DARK_MARGIN`` around them; (K, S) each)."""
    stack = counts.stack
    K, S = stack.n_measurements, stack.n_detectors
    obs = {name: [] for name in _OBS}
    stats = {name: np.zeros((K, S)) for name in ("out_sum", "out_n", "pre_sum", "pre_n",
                                                 "total", "bins")}
    for k0, k1, block, starts, spots, n_on in _batches(counts, pred, progress,
                                                        "calibration: pulses"):
        res = {name: np.zeros(starts.shape) for name in ("t", "sig_t", "amp", "sig_a")}
        flag = np.zeros(starts.shape, np.int8)
        with numba.parallel_chunksize(1):   # its 64 chunks to whichever thread is free
            fit_pulses(block, starts, n_on, pulse.lo, pulse.hi, pulse.support[0],
                       pulse.support[1], bound, pulse.core[0], pulse.core[1], pulse.table,
                       stack.t0, stack.bin_width, 3.0 * pulse.fwhm, 0.5 * pulse.sigma,
                       max(DARK_MARGIN, 4.0 * pulse.fwhm), res["t"], res["sig_t"],
                       res["amp"], res["sig_a"], flag, stats["out_sum"][k0:k1],
                       stats["out_n"][k0:k1], stats["pre_sum"][k0:k1], stats["pre_n"][k0:k1],
                       stats["total"][k0:k1], stats["bins"][k0:k1])
        for b, m in enumerate(n_on):
            rows = {name: v[b, :m] for name, v in res.items()}
            rows.update(flag=flag[b, :m], start=starts[b, :m], gap=_gaps(starts[b, :m]),
                        k=np.full((m, S), k0 + b), l=np.repeat(spots[b, :m, None], S, axis=1),
                        s=np.repeat(np.arange(S)[None, :], m, axis=0))
            for name in _OBS:
                obs[name].append(np.asarray(rows[name]).ravel())
    return {name: np.concatenate(v) for name, v in obs.items()}, stats


def _clear(obs, pulse, bound, excluded):
    """Observations with a clear pulse: fitted, photons over MIN_PULSE_Z standard
    deviations, arrival better than the response's sigma and not at its bound, and no
    other pulse of the transient within MIN_GAP FWHM (closer ones are fitted together,
    but the arrivals of pulses that close are biased towards each other)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        z = obs["amp"] / obs["sig_a"]
    return (np.isin(obs["flag"], (1, 2)) & (z >= MIN_PULSE_Z)
            & (obs["gap"] >= MIN_GAP * pulse.fwhm)
            & (obs["sig_t"] < pulse.sigma) & (np.abs(obs["t"] - obs["start"]) < 0.98 * bound)
            & ~excluded[obs["s"]])


# ---------------------------------------------------------------------------------------
# 4. the model of the arrivals

def _spot_basis(geometry):
    """(L, D, 3): directions each spot may move in: its wall (laser_normals, else the
    plane of the spots when they lie in one), else any (D = 3)."""
    lp, L = geometry.laser_points, geometry.n_spots
    normals = geometry.laser_normals
    if normals is None and L >= 3:
        centred = lp - lp.mean(axis=0)
        _, sv, vt = np.linalg.svd(centred, full_matrices=False)
        if sv[-1] <= 1e-6 * max(sv[0], 1e-300) and sv[1] > 1e-6 * sv[0]:
            normals = np.tile(vt[-1], (L, 1))
    if normals is None:
        return np.tile(np.eye(3), (L, 1, 1))
    ref = np.where(np.abs(normals[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    e1 = np.cross(normals, ref)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(normals, e1)
    return np.stack([e1, e2], axis=1)


def _times_and_slopes(geometry, points, l, s, basis):
    """Arrival times (n,) of segments (l, s) with spots at ``points`` and their
    derivatives (n, D) along each spot's ``basis`` (seconds, seconds per metre)."""
    l = np.ascontiguousarray(l, np.int64)
    s = np.ascontiguousarray(s, np.int64)
    times, slopes = np.empty(len(l)), np.empty((len(l), basis.shape[1]))
    arrival_slopes(np.ascontiguousarray(points, np.float64), geometry.laser_origin,
                   geometry.detector_points, geometry.camera_origin, l, s,
                   np.ascontiguousarray(basis, np.float64), SPEED_OF_LIGHT, times, slopes)
    return times, slopes


def _normal_equations(y, w, l, s, J, S, L, parts, prior):
    """The weighted least squares of y = o_s (offsets) + d (delay, without offsets) +
    J . x_l (spots): the offsets' diagonal ``D`` and right side, the rest's matrix ``C``,
    its right side and the coupling ``B`` (S, n_rest)."""
    dims = J.shape[1]
    n_d = 1 if ("delay" in parts and "offsets" not in parts) else 0
    n_rest = n_d + (dims * L if "spots" in parts else 0)
    C, b = np.zeros((n_rest, n_rest)), np.zeros(n_rest)
    B = np.zeros((S, n_rest))
    if n_d:
        C[0, 0], b[0] = w.sum(), np.sum(w * y)
    if "spots" in parts:
        wJ = w[:, None] * J
        base = n_d + dims * np.arange(L)
        for a in range(dims):
            for c in range(dims):
                C[base + a, base + c] += np.bincount(l, wJ[:, a] * J[:, c], L)
            b[base + a] += np.bincount(l, wJ[:, a] * y, L)
            if n_d:
                C[0, base + a] = C[base + a, 0] = np.bincount(l, wJ[:, a], L)
            if "offsets" in parts:
                B[:, base + a] = np.bincount(s * L + l, wJ[:, a], S * L).reshape(S, L)
        diag = np.arange(n_d, n_rest)
        C[diag, diag] += prior
    D = np.bincount(s, w, S) if "offsets" in parts else None
    b_o = np.bincount(s, w * y, S) if "offsets" in parts else None
    return D, b_o, C, b, B, n_d


def _least_squares(y, w, l, s, J, S, L, parts, prior, shift=None):
    """Solve :func:`_normal_equations` (the offsets by their Schur complement): the
    offsets (S,) and their variances, the rest (delay and spot steps) and its
    covariance, the model's values (n,) and chi-square. ``shift`` (n_rest,): the rest's
    prior mean is ``-shift`` (the spots' displacement so far); ``prior`` (L * D,): the
    inverse variance of each spot coordinate's prior."""
    D, b_o, C, b, B, n_d = _normal_equations(y, w, l, s, J, S, L, parts, prior)
    if shift is not None and "spots" in parts:
        b[n_d:] -= prior * shift
    if D is not None:
        Dinv = np.where(D > 0, 1.0 / np.where(D > 0, D, 1.0), 0.0)
        BD = B * Dinv[:, None]
        M = C - B.T @ BD
        rhs = b - BD.T @ b_o
    else:
        Dinv, BD, M, rhs = None, None, C, b
    cov = np.linalg.inv(M) if len(M) else np.zeros((0, 0))
    x = cov @ rhs
    model = np.zeros_like(y)
    if n_d:
        model += x[0]
    if "spots" in parts:
        dims = J.shape[1]
        xs = x[n_d:].reshape(L, dims)
        model += np.einsum("nd,nd->n", J, xs[l])
    o = var_o = None
    if D is not None:
        o = Dinv * (b_o - B @ x) if len(x) else Dinv * b_o
        var_o = Dinv + ((BD @ cov) * BD).sum(axis=1) if len(x) else Dinv.copy()
        model += o[s]
    chi = float(np.sum(w * (y - model) ** 2))
    return {"o": o, "var_o": var_o, "x": x, "cov": cov, "BD": BD, "Dinv": Dinv,
            "model": model, "chi2": chi, "n_d": n_d}


def _fit_model(data, geometry, basis, parts, spot_free, rounds=5, start=None):
    """The arrival model with ``parts`` fitted to observations ``data`` (``l``, ``s``,
    ``t`` seconds, ``w`` inverse variances): Gauss-Newton in the spot positions.

    Returns
    -------
    fit : dict
        ``points`` (L, 3), ``level`` (S,) seconds added to every arrival of a detector
        (delay and offset), ``delay``, ``offsets`` (S,) zero mean over the detectors with
        ``MIN_DETECTOR_RAYS``, ``offsets_sigma``, ``delay_sigma``, ``spot_sigma`` (L,),
        ``chi2``, ``p`` (parameters), ``rays`` (S,) observations per detector.
    start : (L, 3) float, optional
        Spot positions to start the Gauss-Newton steps from (default: the written).
    """
    L, S = geometry.n_spots, geometry.n_detectors
    l, s, t, w = data["l"], data["s"], data["t"], data["w"]
    dims = basis.shape[1]
    points = np.array(geometry.laser_points if start is None or "spots" not in parts
                      else start, float)
    disp = np.einsum("lk,ldk->ld", points - geometry.laser_points, basis)
    prior = np.where(np.repeat(spot_free, dims), SPOT_PRIOR ** -2, 1e12)
    for _ in range(rounds if "spots" in parts else 1):
        tau, J = _times_and_slopes(geometry, points, l, s, basis)
        sol = _least_squares(t - tau, w, l, s, J, S, L, parts, prior, disp.ravel())
        if "spots" not in parts:
            break
        step = sol["x"][sol["n_d"]:].reshape(L, dims)
        disp += step
        points += np.einsum("ld,ldk->lk", step, basis)
        if np.max(np.abs(step)) < 1e-7:
            break
    rays = np.bincount(s, minlength=S)
    est = rays >= MIN_DETECTOR_RAYS
    fit = {"points": points, "rays": rays, "spot_sigma": np.full(L, np.nan),
           "offsets": np.zeros(S), "offsets_sigma": np.full(S, np.nan),
           "delay": 0.0, "delay_sigma": float("nan")}
    if sol["o"] is not None:
        o = sol["o"]
        delay = float(o[est].mean()) if est.any() else float(o[rays > 0].mean())
        fit["level"] = np.where(rays > 0, o, delay)
        fit["offsets"] = np.where(rays > 0, o - delay, 0.0)
        fit["offsets_sigma"] = np.where(rays > 0, np.sqrt(sol["var_o"]), np.nan)
        fit["delay"], fit["delay_sigma"] = delay, _delay_sigma(sol, est)
    else:
        delay = float(sol["x"][0]) if sol["n_d"] else 0.0
        fit["level"] = np.full(S, delay)
        fit["delay"] = delay
        fit["delay_sigma"] = float(np.sqrt(sol["cov"][0, 0])) if sol["n_d"] else float("nan")
    if "spots" in parts:
        blocks = np.diagonal(sol["cov"][sol["n_d"]:, sol["n_d"]:]).reshape(L, dims)
        fit["spot_sigma"] = np.where(spot_free, np.sqrt(blocks.sum(axis=1)), np.nan)
    resid = t - _times_and_slopes(geometry, points, l, s, basis)[0] - fit["level"][s]
    fit["chi2"] = float(np.sum(w * resid ** 2))
    fit["p"] = int((rays > 0).sum() if "offsets" in parts else ("delay" in parts)) + \
        (dims * int(spot_free.sum()) if "spots" in parts else 0)
    return fit


def _delay_sigma(sol, est):
    """Standard deviation of the mean offset over the detectors ``est``."""
    n = est.sum()
    if n == 0:
        return float("nan")
    var = sol["Dinv"][est].sum()
    if sol["BD"] is not None and sol["BD"].shape[1]:
        v = sol["BD"][est].sum(axis=0)
        var += v @ sol["cov"] @ v
    return float(np.sqrt(var) / n)


def _predict(fit, geometry, basis, l, s):
    """Arrivals (seconds) the fitted model predicts for segments (l, s)."""
    return _times_and_slopes(geometry, fit["points"], l, s, basis)[0] + fit["level"][s]


def _robust_fit(data, geometry, basis, parts, spot_free, rounds=3, start=None):
    """:func:`_fit_model` dropping observations over 5 robust standard deviations off:
    the fit, the inliers (bool over ``data``) and the robust scale of the normalised
    residuals."""
    keep = np.ones(len(data["t"]), bool)
    fit = None
    for _ in range(rounds):
        fit = _fit_model(_subset(data, keep), geometry, basis, parts, spot_free,
                         start=start if fit is None else fit["points"])
        rn = (data["t"] - _predict(fit, geometry, basis, data["l"], data["s"])) * \
            np.sqrt(data["w"])
        scale = 1.4826 * float(np.median(np.abs(rn[keep]))) if keep.any() else 1.0
        new = np.abs(rn) <= 5.0 * max(scale, 1.0)
        if np.array_equal(new, keep) or not new.any():
            break
        keep = new
    return fit, keep, scale


def _subset(data, keep):
    return {k: v[keep] for k, v in data.items()}


# ---------------------------------------------------------------------------------------
# bad detector points

def _neighbours(geometry, k=8):
    """(S, k) int: each detector point's neighbours (the 8 around it on the detector
    grid, else the k nearest; -1 pads)."""
    S = geometry.n_detectors
    if geometry.detector_grid is not None:
        nu, nv = geometry.detector_grid
        iu, iv = np.divmod(np.arange(S), nv)
        out = np.full((S, 8), -1)
        q = 0
        for du in (-1, 0, 1):
            for dv in (-1, 0, 1):
                if du == dv == 0:
                    continue
                u, v = iu + du, iv + dv
                ok = (u >= 0) & (u < nu) & (v >= 0) & (v < nv)
                out[:, q] = np.where(ok, u * nv + v, -1)
                q += 1
        return out
    from scipy.spatial import cKDTree
    k = min(k, S - 1)
    if k < 1:
        return np.full((S, 1), -1)
    _, idx = cKDTree(geometry.detector_points).query(geometry.detector_points, k + 1)
    return idx[:, 1:]


def _neighbour_median(values, nb):
    """(S,) median of ``values`` over each point's neighbours (NaN and -1 skipped)."""
    v = np.where(nb >= 0, values[np.maximum(nb, 0)], np.nan)
    with np.errstate(all="ignore"):
        import warnings
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            return np.nanmedian(v, axis=1)


def _hot(out_sum, out_n, known, nb):
    """(S,) bool hot points from their counts ``out_sum`` in ``out_n`` bins before
    the pulses (a dark rate over HOT_FACTOR times their neighbours' median, by a clear
    Poisson margin), and the median dark rate per bin."""
    with np.errstate(invalid="ignore", divide="ignore"):
        rate = np.where(out_n > 0, out_sum / out_n, np.nan)
    good = ~known & np.isfinite(rate)
    ref = float(np.median(rate[good])) if good.any() else 0.0
    base = _neighbour_median(np.where(known, np.nan, rate), nb)
    base = np.where(np.isfinite(base), base, ref)
    base = np.maximum(base, 1.0 / max(float(out_n.max()), 1.0))
    expect = HOT_FACTOR * base * out_n
    return good & (rate > HOT_FACTOR * base) & \
        (out_sum > expect + 5.0 * np.sqrt(expect) + 10.0), ref


def _dead_and_hot(stack, stats, obs, weights, known):
    """(S,) bool dead and hot detector points (see the module notes)."""
    S = stack.n_detectors
    nb = _neighbours(stack.geometry)
    # the rate before the pulses: after them a response's tail the stack may not hold
    # (and the object's echoes) would raise every point's, and hide the hot ones
    hot, ref = _hot(stats["pre_sum"].sum(axis=0), stats["pre_n"].sum(axis=0), known, nb)
    total = stats["total"].sum(axis=0)
    dark_expect = ref * stats["bins"].sum(axis=0)
    if np.median(dark_expect) >= DEAD_MIN_DARK:
        return (~known & (dark_expect >= DEAD_MIN_DARK) &
                (total < DEAD_SHARE * dark_expect)), hot
    # too few dark counts to tell: far fewer counts than the neighbours, which see a
    # fifth or more of the light a detector would if nothing were in the way
    w = weights[obs["l"], obs["s"]]
    with np.errstate(invalid="ignore", divide="ignore"):
        z = obs["amp"] / obs["sig_a"]
        ratio = obs["amp"] / w
    clear = np.isin(obs["flag"], (1, 2)) & (z >= MIN_PULSE_Z)
    alpha = float(np.median(ratio[clear])) if clear.any() else 0.0
    full = alpha * np.bincount(obs["s"], w, S) + dark_expect
    around = _neighbour_median(np.where(known, np.nan, total), nb)
    return ~known & (around >= DEAD_MIN_DARK) & (total < DEAD_SHARE * around) & \
        (around >= 0.2 * full), hot


def _erratic(data, fit, keep, geometry, basis, min_rays=5):
    """(S,) bool: detector points whose arrivals scatter over ERRATIC_SCALE times their
    uncertainty (the median absolute normalised residual, robust; times the scale of all
    residuals where that is above 1), or are mostly outliers. None where that would be
    over a tenth of the points: then the model, not the points, is off."""
    S = geometry.n_detectors
    rn = np.abs(data["t"] - _predict(fit, geometry, basis, data["l"], data["s"])) * \
        np.sqrt(data["w"])
    order = np.lexsort((rn, data["s"]))
    n = np.bincount(data["s"], minlength=S)
    first = np.concatenate([[0], np.cumsum(n)[:-1]])
    mid = rn[order][np.clip(first + (n - 1) // 2, 0, max(len(rn) - 1, 0))] if len(rn) else \
        np.zeros(S)
    outliers = np.bincount(data["s"], ~keep, S)
    overall = max(1.0, 1.4826 * float(np.median(rn[keep]))) if keep.any() else 1.0
    out = (n >= min_rays) & ((1.4826 * mid > ERRATIC_SCALE * overall) | (outliers > 0.5 * n))
    return out if out.sum() <= 0.1 * max((n >= min_rays).sum(), 1) else np.zeros(S, bool)


# ---------------------------------------------------------------------------------------
# the whole estimate

def _observations(obs, sel, bin_width):
    """The clear pulses as the model takes them: spot, detector, arrival (seconds) and
    inverse variance (the fit's, with a floor of a sixteenth of a bin added)."""
    sig = np.hypot(obs["sig_t"][sel], bin_width / 16.0)
    return {"l": obs["l"][sel], "s": obs["s"][sel], "t": obs["t"][sel], "w": sig ** -2.0}


def _estimable(data, stack, excluded, mode):
    """The parts the observations determine (see the module notes) and which spots are
    free."""
    rays_det = np.bincount(data["s"], minlength=stack.n_detectors)
    rays_spot = np.bincount(data["l"], minlength=stack.n_spots)
    spot_free = rays_spot >= MIN_SPOT_RAYS
    parts = ["delay"]
    if (rays_det >= MIN_DETECTOR_RAYS).sum() >= 0.5 * max((~excluded).sum(), 1):
        parts.append("offsets")
    if mode != "time" and spot_free.sum() >= 0.5 * stack.n_spots:
        parts.append("spots")
    return parts, spot_free


def _material(part, fit, data, geometry, basis, fwhm, bin_width):
    """Whether a part changes the predicted arrivals enough to matter (module notes)."""
    if part == "delay":
        return abs(fit["delay"]) >= MIN_EFFECT * fwhm
    if part == "offsets":
        est = fit["rays"] >= MIN_DETECTOR_RAYS
        o = fit["offsets"][est]
        return _rms(o) >= MIN_EFFECT * fwhm and bool(np.any(np.rint(o / bin_width) != 0))
    move = np.linalg.norm(fit["points"] - geometry.laser_points, axis=1)
    change = _times_and_slopes(geometry, fit["points"], data["l"], data["s"], basis)[0] - \
        _times_and_slopes(geometry, geometry.laser_points, data["l"], data["s"], basis)[0]
    return _rms(change) >= MIN_EFFECT * fwhm or _rms(move) >= MIN_SPOT_MOVE


def _decide(data, full, parts, spot_free, mode, stack, basis, fwhm):
    """The parts applied and each part's log-likelihood gain (nats): a likelihood-ratio
    test of the full model against it without the part (the delay: its Wald statistic),
    scaled by the reduced chi-square when above 1; in ``'auto'`` a part too small to
    matter is not tested (gain None)."""
    geometry = stack.geometry
    scale = max(1.0, full["chi2"] / max(len(data["t"]) - full["p"], 1))
    gains, passed = {}, []
    for part in parts:
        material = _material(part, full, data, geometry, basis, fwhm, stack.bin_width)
        if not material and mode == "auto":     # not applied whatever its likelihood
            gains[part] = None
            continue
        if part == "delay":
            stat, dof = (full["delay"] / full["delay_sigma"]) ** 2 / scale, 1
        else:
            reduced = _fit_model(data, geometry, basis, [q for q in parts if q != part],
                                 spot_free, start=full["points"])
            stat = (reduced["chi2"] - full["chi2"]) / scale
            dof = max(full["p"] - reduced["p"], 1)
        gains[part] = round(0.5 * float(stat), 3)
        if stat > chi2.isf(FALSE_ALARM, dof) and material:
            passed.append(part)
    applied = list(parts) if mode in ("time", "full") else passed
    if "offsets" in applied and "delay" not in applied:   # their mean is the delay
        applied.insert(0, "delay")
    return tuple(applied), gains


def _model_pass(obs, sel, stack, basis, mode, excluded, one_of=False, start=None):
    """The observations, the parts they determine and the full model fitted to them
    (Gauss-Newton from spots ``start``, default the written); with ``one_of`` either
    the offsets or the spots, whichever explains the arrivals better (the lower Bayesian
    information criterion, chi-square plus parameters times the log of the
    observations); None with fewer than 10 clear pulses."""
    if np.count_nonzero(sel) < 10:
        return None
    data = _observations(obs, sel, stack.bin_width)
    parts, spot_free = _estimable(data, stack, excluded, mode)
    if one_of and "offsets" in parts and "spots" in parts:
        fits = [(p, _robust_fit(data, stack.geometry, basis, p, spot_free, start=start))
                for p in ([q for q in parts if q != "spots"],
                          [q for q in parts if q != "offsets"])]
        # each observation the robust fit dropped counts as one 5 standard deviations off
        n = len(data["t"])
        parts, (fit, keep, scale) = min(fits, key=lambda f: f[1][0]["chi2"] + 25.0 * (
            n - f[1][1].sum()) + f[1][0]["p"] * np.log(max(n, 2)))
        return {"data": data, "parts": parts, "spot_free": spot_free, "fit": fit,
                "keep": keep, "scale": scale}
    fit, keep, scale = _robust_fit(data, stack.geometry, basis, parts, spot_free, start=start)
    return {"data": data, "parts": parts, "spot_free": spot_free, "fit": fit, "keep": keep,
            "scale": scale}


def calibrate_stack(stack, mode="auto", response=None, progress=None):
    """Estimate a stack's delay, detector offsets, spot positions and bad detector points
    from its own direct pulses (see the module notes).

    Parameters
    ----------
    stack : TransientStack
    mode : {'auto', 'none', 'time', 'full'}
        What to estimate and apply: ``'auto'`` each part where the data determine it and
        it beats the written values by a clear likelihood margin; ``'time'`` the delay and
        the offsets; ``'full'`` also the spots; ``'none'`` nothing (the stack's own
        ``bad_detectors`` still count).
    response : Response, optional
        The instrument response (default: the stack's, else its Gaussian ``irf_fwhm``).
    progress : bool or None
        None: on a terminal only (:mod:`shadowcarve.progress`).

    Returns
    -------
    calibration : Calibration
        Apply it with :func:`apply_calibration`.
    """
    if mode not in MODES:
        raise InputError("calibrate", f"expected one of {', '.join(MODES)}, found {mode!r}")
    start = time.perf_counter()
    known = bad_detector_mask(stack)
    if mode == "none":
        return _unchanged(stack, mode, known, (), start)
    # the model's small dense solves: BLAS threads only contend with numba's
    with _blas().limit(limits=1, user_api="blas"):
        calibration = _calibrate(stack, mode, response, progress, known, start)
        return _transient_spots(stack, calibration, response, progress, start)


_CONTROLLER = []


def _blas():
    """The process's thread pools (found once: looking them up takes milliseconds)."""
    if not _CONTROLLER:
        _CONTROLLER.append(ThreadpoolController())
    return _CONTROLLER[0]


def _calibrate(stack, mode, response, progress, known, start):
    """:func:`calibrate_stack` once the mode is checked."""
    counts = _Counts(correct_pileup(stack))
    pulse = _pulse_model(stack, response)
    times = path_times(stack.geometry)
    delay0, z0, searched, det0, spot0 = _lag_pass(counts, times, pulse, progress)
    if delay0 is None:
        return _unchanged(stack, mode, known, (
            f"no direct pulse stands out at any delay from {searched[0] * 1e9:+.3g} to "
            f"{searched[1] * 1e9:+.3g} ns (the best {z0:.1f} standard deviations): "
            f"nothing was estimated",), start, searched)
    det0, spot0 = np.nan_to_num(det0), np.nan_to_num(spot0)
    bound = 2.0 * pulse.fwhm
    weights, basis = radiance_weights(stack.geometry), _spot_basis(stack.geometry)
    obs, stats = _fit_arrivals(counts, times + delay0 + det0[None, :] + spot0[:, None],
                               pulse, bound, progress)
    dead, hot = _dead_and_hot(stack, stats, obs, weights, known)
    multiplexed = stack.patterns.sum(axis=1).max() > 1
    # spots on together: a handful of clear pulses per detector, and offsets per detector
    # fitted with the spots absorb the spots' errors: the first model has the offsets or
    # the spots, whichever explains the arrivals better
    first = _model_pass(obs, _clear(obs, pulse, bound, known | dead | hot), stack, basis,
                        mode, known | dead | hot, one_of=multiplexed)
    if first is None:
        if multiplexed:          # every pulse in a large cluster: whole transients
            return _whole_transients(counts, times + delay0, weights, pulse, stack, mode,
                                     known, dead, hot, delay0, z0, searched, progress,
                                     start)
        return _histogram_only(stack, mode, known, dead, hot, delay0, z0, searched, pulse,
                               start)
    final = first
    if multiplexed:              # clusters: again from the model's arrivals
        f = first["fit"]
        pred = _times_and_slopes(stack.geometry, f["points"], *_all_segments(stack),
                                 basis)[0]
        pred = pred.reshape(stack.n_spots, stack.n_detectors) + f["level"][None, :]
        resid = first["data"]["t"] - _predict(f, stack.geometry, basis, first["data"]["l"],
                                              first["data"]["s"])
        bound = float(np.clip(6.0 * 1.4826 * np.median(np.abs(resid[first["keep"]])),
                              0.5 * pulse.fwhm, bound))
        obs, stats = _fit_arrivals(counts, pred, pulse, bound, progress)
        dead, hot = _dead_and_hot(stack, stats, obs, weights, known)
        final = _model_pass(obs, _clear(obs, pulse, bound, known | dead | hot), stack,
                            basis, mode, known | dead | hot, start=f["points"]) or first
        if "offsets" not in final["parts"]:     # too few pulses alone: whole transients
            return _whole_transients(counts, times + delay0, weights, pulse, stack, mode,
                                     known, dead, hot, delay0, z0, searched, progress,
                                     start)
    return _finish(stack, mode, final, obs, known, dead, hot, basis, pulse, searched, start)


#: spots on at once up to this many are placed by their whole transients
#: (:mod:`shadowcarve.spot_fit`)
MAX_SPOTS_TOGETHER = 24


def _transient_spots(stack, cal, response, progress, start):
    """``cal`` with the spots placed by their whole transients where several are on at
    once (not all: with every spot on, the points' offsets and the spots both move whole
    trains of pulses), each spot in one measurement, in modes 'auto' and 'full'
    (:func:`shadowcarve.spot_fit.fit_spots`; its notes). A measurement's spots are taken
    where they explain its counts better than the written ones by the likelihood-ratio
    test (``FALSE_ALARM``), each spot ('auto') where it moved by at least twice its
    standard deviation; they replace the arrival model's."""
    together = stack.patterns.sum(axis=1)
    basis = _spot_basis(stack.geometry)
    if (cal.mode not in ("auto", "full") or together.max() <= 1 or
            together.max() > MAX_SPOTS_TOGETHER or stack.n_measurements < 2 or
            basis.shape[1] != 2 or np.any(stack.patterns.sum(axis=0) != 1)):
        return cal
    fit = fit_spots(correct_pileup(stack), _pulse_model(stack, response).table, basis,
                    delay=cal.delay if "delay" in cal.applied else 0.0,
                    offsets=cal.detector_offsets if "offsets" in cal.applied else None,
                    excluded=cal.excluded, progress=progress)
    gain = np.nan_to_num(fit.chi2_written - fit.chi2_fitted)
    accepted = gain > chi2.isf(FALSE_ALARM, np.maximum(fit.dof, 1))
    spot_ok = accepted[np.argmax(stack.patterns, axis=0)]
    written = cal.written_laser_points
    move = np.linalg.norm(fit.laser_points - written, axis=1)
    keep = spot_ok & (True if cal.mode == "full" else
                      np.nan_to_num(move >= 2.0 * fit.sigma) & (move >= MIN_SPOT_MOVE))
    applied = tuple(p for p in cal.applied if p != "spots") + (("spots",) if keep.any()
                                                               else ())
    notes = tuple(n for n in cal.notes if not n.startswith("too few spots"))
    notes += (f"spots on together: {int(keep.sum())} of {stack.n_spots} placed by their "
              f"whole transients ({int(accepted.sum())} of {stack.n_measurements} "
              f"measurements explained better than by the written spots)",)
    return replace(cal, estimated=tuple(p for p in PARTS if p in cal.estimated or
                                        p == "spots"), applied=applied,
                   laser_points=np.where(keep[:, None], fit.laser_points, written),
                   spot_sigma=np.where(spot_ok, fit.sigma, np.nan),
                   gains=dict(cal.gains, spots_whole_transients=round(
                       0.5 * float(gain[accepted].sum()), 3)),
                   notes=notes, seconds=time.perf_counter() - start)


def _all_segments(stack):
    """Spot and detector index of every segment, (L * S,) each, spot-major."""
    l, s = np.divmod(np.arange(stack.n_spots * stack.n_detectors), stack.n_detectors)
    return l, s


def _finish(stack, mode, final, obs, known, dead, hot, basis, pulse, searched, start):
    """The Calibration of the final model pass: erratic points dropped, the parts
    decided, the applied model fitted."""
    data, parts, spot_free = final["data"], final["parts"], final["spot_free"]
    geometry = stack.geometry
    full, keep = final["fit"], final["keep"]
    erratic = _erratic(data, full, keep, geometry, basis) & ~(known | dead | hot)
    if erratic.any():
        kept = ~erratic[data["s"]]
        data = _subset(data, kept)
        full, keep, _ = _robust_fit(data, geometry, basis, parts, spot_free)
    data = _subset(data, keep)
    applied, gains = _decide(data, full, parts, spot_free, mode, stack, basis, pulse.fwhm)
    reduced = full["chi2"] / max(len(data["t"]) - full["p"], 1)
    notes = []
    if reduced > MAX_CHI2:
        notes.append(f"the arrival model does not explain the pulses (reduced chi-square "
                     f"{reduced:.1f}): nothing was applied (is the response right?)")
        applied = ()
    result = full if not applied or set(applied) == set(parts) else _fit_model(
        data, geometry, basis, applied, spot_free, start=full["points"])
    est = full["rays"] >= MIN_DETECTOR_RAYS
    timing_off = (est & (np.abs(full["offsets"]) > pulse.fwhm)) | erratic
    corrected = ("offsets" in applied) & (full["offsets_sigma"] < 0.25 * pulse.fwhm)
    excluded = known | dead | hot | erratic | (timing_off & ~corrected)
    chi_0 = float(np.sum(data["w"] * (data["t"] - _times_and_slopes(
        geometry, geometry.laser_points, data["l"], data["s"], basis)[0]) ** 2))
    pick = lambda name: result if name in applied else full  # noqa: E731
    arrival, arrival_sigma = _segment_arrivals(stack, obs, pulse)
    if "offsets" not in parts:
        notes.append("too few detector points have clear pulses of their own (spots on at "
                     "once overlap): no offset per point was estimated")
    if mode != "time" and "spots" not in parts:
        notes.append("too few spots have clear pulses: their positions were not estimated")
    return Calibration(
        mode=mode, estimated=tuple(parts), applied=applied,
        delay=float(pick("delay")["delay"]), delay_sigma=float(full["delay_sigma"]),
        detector_offsets=pick("offsets")["offsets"],
        detector_offsets_sigma=full["offsets_sigma"],
        laser_points=_moved_spots(pick("spots"), full, spot_free, geometry, mode)
        if "spots" in parts else np.array(geometry.laser_points),
        written_laser_points=np.array(geometry.laser_points),
        spot_sigma=full["spot_sigma"], dead=dead, hot=hot, timing_off=timing_off,
        known_bad=known, excluded=excluded, gains=gains,
        log_likelihood_gain=0.5 * (chi_0 - result["chi2"]) if applied else 0.0,
        chi2_reduced=reduced,
        rays=int(len(data["t"])), search=searched, arrival=arrival,
        arrival_sigma=arrival_sigma, notes=tuple(notes),
        seconds=time.perf_counter() - start, bin_width=stack.bin_width)


def _moved_spots(fit, full, spot_free, geometry, mode):
    """(L, 3) metres: the fitted spots that moved by at least twice their uncertainty
    (``'full'``: every spot the data determine), the written ones elsewhere."""
    move = np.linalg.norm(fit["points"] - geometry.laser_points, axis=1)
    keep = spot_free & (True if mode == "full" else
                        np.nan_to_num(move >= 2.0 * full["spot_sigma"]))
    return np.where(keep[:, None], fit["points"], geometry.laser_points)


def _segment_arrivals(stack, obs, pulse):
    """(L, S) arrival and its standard deviation of every segment with a clear pulse
    (the inverse-variance mean over the measurements it is on in), NaN elsewhere."""
    L, S = stack.n_spots, stack.n_detectors
    sel = _clear(obs, pulse, np.inf, np.zeros(S, bool)) & (obs["sig_t"] > 0)
    idx = obs["l"][sel] * S + obs["s"][sel]
    w = obs["sig_t"][sel] ** -2.0
    wsum = np.bincount(idx, w, L * S)
    tsum = np.bincount(idx, w * obs["t"][sel], L * S)
    with np.errstate(invalid="ignore", divide="ignore"):
        t = np.where(wsum > 0, tsum / wsum, np.nan)
        sig = np.where(wsum > 0, wsum ** -0.5, np.nan)
    return t.reshape(L, S), sig.reshape(L, S)


def _unchanged(stack, mode, known, notes, start, searched=(0.0, 0.0), dead=None,
               hot=None, delay=0.0, delay_sigma=float("nan"), applied=()):
    """A Calibration that estimated little or nothing."""
    S = stack.n_detectors
    lp = np.array(stack.geometry.laser_points)
    dead = np.zeros(S, bool) if dead is None else dead
    hot = np.zeros(S, bool) if hot is None else hot
    return Calibration(
        mode=mode, estimated=("delay",) if np.isfinite(delay_sigma) else (),
        applied=applied, delay=float(delay), delay_sigma=float(delay_sigma),
        detector_offsets=np.zeros(S), detector_offsets_sigma=np.full(S, np.nan),
        laser_points=lp, written_laser_points=lp.copy(),
        spot_sigma=np.full(stack.n_spots, np.nan), dead=dead, hot=hot,
        timing_off=np.zeros(S, bool), known_bad=known, excluded=known | dead | hot,
        search=searched, notes=tuple(notes), seconds=time.perf_counter() - start,
        bin_width=stack.bin_width)


def _histogram_only(stack, mode, known, dead, hot, delay, z, searched, pulse, start):
    """Where no pulse can be fitted alone (every measurement's pulses overlap in large
    clusters, or too few photons stand in any one): the delay of the lag histogram, its
    standard deviation taken as the response's sigma over the peak's signal-to-noise
    ratio."""
    sigma = pulse.sigma / max(z, 1.0)
    apply = mode in ("time", "full") or (
        abs(delay) >= MIN_EFFECT * pulse.fwhm and
        (delay / sigma) ** 2 > chi2.isf(FALSE_ALARM, 1))
    why = (f"the pulses of the spots on at once overlap in clusters of more than "
           f"{MAX_CLUSTER}" if stack.patterns.sum(axis=1).max() > 1 else
           "too few pulses hold enough photons to be fitted alone")
    return _unchanged(stack, mode, known, (
        f"{why}: only the delay was estimated (from the lag histogram)",), start,
        searched, dead, hot, delay, sigma, ("delay",) if apply else ())


# ---------------------------------------------------------------------------------------
# 5. where every pulse overlaps: one shift per detector point from its whole transients

#: FWHM: where every pulse overlaps, each detector point's shift is searched within +-
#: this of the delay's arrivals
SHIFT_SEARCH = 2.0
#: sweeps of the visibility search at each shift of the scan; Newton steps after it
SCAN_SWEEPS = 5
SHIFT_ITERATIONS = 6
#: a detector point's Newton steps end once one moves its shift less than this many
#: standard deviations of the response (the others go on)
SHIFT_TOLERANCE = 1e-3
#: Pearson's chi-square per bin (bins expecting a count or more) of the whole-transient
#: model above which the command warns (about 1.0-1.5 on flawless and corrected stacks,
#: 2.0 with spots 1 cm off)
MAX_PEARSON = 1.75


def _newton_shifts(terms, shift, vis, amp, step, grid):
    """Newton steps of :func:`_transient_shifts` from ``shift`` (S,) seconds, each at most
    half a ``step``, within ``grid``; a point's end once one moves it by less than
    ``SHIFT_TOLERANCE`` steps (``terms(shift, vis, search, amp)``: a zero amplitude skips
    a point)."""
    moving = amp > 0
    for _ in range(SHIFT_ITERATIONS):
        grad, info, _ = terms(shift, vis, True, np.where(moving, amp, 0.0))
        with np.errstate(invalid="ignore", divide="ignore"):
            move = np.clip(np.where(info > 0, grad / info, 0.0), -0.5 * step, 0.5 * step)
        shift = np.clip(shift - move, grid[0], grid[-1])
        moving &= np.abs(move) > SHIFT_TOLERANCE * step
        if not moving.any():
            break
    return shift


def _transient_shifts(counts, taus, weights, pulse, excluded, progress):
    """Each detector point's time shift fitted to its whole transients.

    The model: pulses at ``taus`` (L, S) seconds plus the point's shift, ``alpha``
    photons per unit of the radiance ``weights`` (L, S) where lit, on the point's dark
    level; binary visibilities profiled out. ``alpha`` is one for the stack (the median
    of each point's own at no shift: a point's own trades against its visibilities, and
    with them its shift). The shift: a grid a standard deviation of the response apart
    within +- ``SHIFT_SEARCH`` FWHM (:func:`~shadowcarve._kernels.shift_scan`), then
    Newton steps, the visibilities searched again at each
    (:func:`~shadowcarve._kernels.shift_terms`), until a step moves the point's shift by
    less than ``SHIFT_TOLERANCE`` standard deviations of the response.

    Returns
    -------
    shift, sigma : (S,) float
        Seconds (sigma from the shift's Fisher information); NaN where not estimated:
        ``excluded``, no signal, the best shift at the search's edge, or no better
        likelihood than at no shift.
    gain : (S,) float
        Nats: the log-likelihood at the shift against none (0 where not estimated).
    lit : (S,) int
        Rays found lit.
    edge : (S,) bool
        The best shift at the search's edge (timing off by more than it).
    out_sum, out_n : (S,) float
        Counts and bins away from every pulse, for the dark rates.
    pearson : float
        Pearson's chi-square per bin (bins expecting a count or more) of the fit.
    """
    stack = counts.stack
    K, S = stack.n_measurements, stack.n_detectors
    step = pulse.step
    n = int(math.ceil(SHIFT_SEARCH * pulse.fwhm / step))
    grid = np.arange(-n, n + 1) * step
    t0, bw = stack.t0, stack.bin_width
    per, out_sum, out_n = _transient_windows(counts, taus, weights, pulse, grid, excluded,
                                             progress)
    block_of = {}

    def scan(shifts, amp, fit_amp, vis, nll):
        for (k, tk, wk, lo, up, dark), v in zip(per, vis):
            shift_scan(_one(counts, k, block_of), tk, wk, tk.shape[0], dark, pulse.table,
                       pulse.lo, pulse.hi, t0, bw, shifts, lo, up, amp[k], fit_amp, v, nll,
                       SCAN_SWEEPS)

    fit = np.zeros((S, 2))

    def terms(shift, vis, search, amp):
        grad, info, f = np.zeros(S), np.zeros(S), np.zeros(S)
        fit[:] = 0.0
        for (k, tk, wk, lo, up, dark), v in zip(per, vis):
            shift_terms(_one(counts, k, block_of), tk, wk, tk.shape[0], dark, pulse.table,
                        pulse.lo, pulse.hi, t0, bw, shift, lo, up, amp, v, search, grad,
                        info, f, fit)
        return grad, info, f

    vis = [np.zeros(p[1].shape) for p in per]
    amps = np.zeros((K, S))
    scan(np.zeros(1), amps, True, vis, np.zeros((S, 1)))
    good = amps.min(axis=0) > 0
    alpha = float(np.median(amps[:, good])) if good.any() else 0.0
    amp = np.where(good, alpha, 0.0)
    nll = np.zeros((S, grid.size))
    scan(grid, np.repeat(amp[None, :], K, axis=0), False, vis, nll)
    g, shift = _grid_minimum(nll, grid)
    shift = _newton_shifts(terms, shift, vis, amp, step, grid)
    _, info, f = terms(shift, vis, False, amp)
    with np.errstate(invalid="ignore", divide="ignore"):
        sigma = np.where(info > 0, 1.0 / np.sqrt(info), np.nan)
    gain = nll[:, grid.size // 2] - f
    edge = ~excluded & good & ((g == 0) | (g == grid.size - 1))
    est = ~excluded & good & ~edge & (sigma < 0.25 * pulse.fwhm) & (gain > 0)
    lit = sum(v.sum(axis=0) for v in vis).astype(np.int64)
    pearson = float(fit[est, 1].sum() / max(fit[est, 0].sum(), 1.0))
    return (np.where(est, shift, np.nan), np.where(est, sigma, np.nan),
            np.where(est, gain, 0.0), lit, edge, out_sum, out_n, pearson)


def _grid_minimum(nll, grid):
    """Per row of ``nll`` (S, G) over the evenly spaced ``grid`` (G,): the index of its
    minimum and the vertex of the parabola through it and its neighbours (within a
    step of it; the grid point where a neighbour was not evaluated, inf)."""
    rows = np.arange(nll.shape[0])
    g = np.argmin(nll, axis=1)
    q = np.clip(g, 1, grid.size - 2)
    f0, f1, f2 = nll[rows, q - 1], nll[rows, q], nll[rows, q + 1]
    den = f0 - 2.0 * f1 + f2
    with np.errstate(invalid="ignore", divide="ignore"):
        frac = np.where((den > 0) & np.isfinite(den),
                        np.clip(0.5 * (f0 - f2) / den, -1.0, 1.0), 0.0)
    return g, grid[q] + frac * (grid[1] - grid[0])


def _transient_windows(counts, taus, weights, pulse, grid, excluded, progress):
    """Per measurement of :func:`_transient_shifts`: (k, its rays' arrivals (m, S) and
    weights (m, S), each point's bins ``lo:up`` (all its pulses at every shift of
    ``grid``; empty where ``excluded``), its dark level per bin from the rest); and each
    point's counts and bins in the rest, summed over the measurements."""
    stack = counts.stack
    S, t0, bw, T = stack.n_detectors, stack.t0, stack.bin_width, stack.n_bins
    rows = np.arange(S)
    per, out_sum, out_n = [], np.zeros(S), np.zeros(S)
    for k, block in _measurements(counts, progress, "calibration: transients"):
        on = stack.spots_on(k)
        tk, wk = np.ascontiguousarray(taus[on]), np.ascontiguousarray(weights[on])
        lo = np.clip(np.floor((tk.min(axis=0) + pulse.lo + grid[0] - t0) / bw), 0, T)
        up = np.clip(np.floor((tk.max(axis=0) + pulse.hi + grid[-1] - t0) / bw) + 1, 0, T)
        lo, up = lo.astype(np.int64), up.astype(np.int64)
        cs = np.zeros((S, T + 1))
        np.cumsum(block, axis=1, out=cs[:, 1:])
        rest = T - (up - lo)
        out = cs[:, -1] - cs[rows, up] + cs[rows, lo]
        out_sum, out_n = out_sum + out, out_n + rest
        with np.errstate(invalid="ignore", divide="ignore"):
            dark = np.where(rest > 0, out / rest, 0.0)
        up[excluded] = lo[excluded]
        per.append((k, tk, wk, lo, up, dark))
    return per, out_sum, out_n


def _one(counts, k, cache):
    """Measurement k's counts (S, T) of :class:`_Counts` ``counts`` (every measurement's
    kept where they are held in memory; else read again)."""
    if counts.held is not None:
        return counts.held[k]
    if k not in cache:
        cache.clear()
        cache[k] = np.asarray(counts.stack.transients[k])
    return cache[k]


def _whole_transients(counts, taus, weights, pulse, stack, mode, known, dead, hot, delay0,
                      z0, searched, progress, start):
    """The Calibration where too few pulses stand alone for offsets of their own (every
    spot on at once): the delay of the lag histogram refined, and an offset per
    detector point, from its whole transients
    (:func:`_transient_shifts`, at arrivals ``taus`` (L, S) that include the histogram's
    delay). Spots are not estimated: their errors cannot be told apart from the points'
    offsets without pulses of their own. The offsets are applied where a likelihood-ratio
    test (all points together) and their size (``MIN_EFFECT``) say so; the delay as in
    :func:`_histogram_only`."""
    shift, sigma, gain, lit, edge, out_sum, out_n, pearson = _transient_shifts(
        counts, taus, weights, pulse, known | dead, progress)
    # hot points again, from bins away from the whole pulse train (the windows of the
    # pulse fits leave too few such bins where every pulse overlaps)
    hot = _hot(out_sum, out_n, known | dead, _neighbours(stack.geometry))[0]
    bad = known | dead | hot
    sigma = np.where(hot, np.nan, sigma)
    shift, gain = np.where(hot, np.nan, shift), np.where(hot, 0.0, gain)
    edge = edge & ~bad
    est = np.isfinite(sigma)
    if est.sum() < max(MIN_DETECTOR_RAYS, 0.5 * (~bad).sum()):
        return _histogram_only(stack, mode, known, dead, hot, delay0, z0, searched, pulse,
                               start)
    level = float(np.mean(shift[est]))
    delay = delay0 + level
    delay_sigma = float(np.sqrt(np.mean(sigma[est] ** 2) / est.sum()))
    offsets = np.where(est, shift - level, 0.0)
    material = (_rms(offsets[est]) >= MIN_EFFECT * pulse.fwhm and
                bool(np.any(np.rint(offsets[est] / stack.bin_width) != 0)))
    total = float(gain[est].sum())
    gains = {"delay": round(0.5 * (delay / delay_sigma) ** 2, 3),
             "offsets": round(total, 3) if material or mode != "auto" else None}
    applied = []
    if mode in ("time", "full") or (abs(delay) >= MIN_EFFECT * pulse.fwhm and
                                    (delay / delay_sigma) ** 2 > chi2.isf(FALSE_ALARM, 1)):
        applied.append("delay")
    # offsets fitted where the model does not explain the counts absorb whatever is
    # wrong (spots off their written places): then not applied, as in _finish
    explained = pearson <= MAX_PEARSON
    if mode in ("time", "full") or (material and explained and
                                    2.0 * total > chi2.isf(FALSE_ALARM, int(est.sum()))):
        applied.append("offsets")
        if "delay" not in applied:             # their mean is the delay
            applied.insert(0, "delay")
    corrected = "offsets" in applied
    timing_off = (est & (np.abs(offsets) > pulse.fwhm)) | edge
    excluded = bad | (timing_off & ~(est & corrected))
    notes = ["the pulses of the spots on at once overlap: too few stand alone, so the "
             "delay and one offset per detector point were fitted to whole transients "
             "(spot positions cannot be told apart from the offsets there and were not "
             "estimated)"]
    if pearson > MAX_PEARSON:
        notes.append(f"the whole-transient model leaves Pearson's chi-square at "
                     f"{pearson:.2f} per bin (about 1 expected): the spots may be off their "
                     f"written positions (with every spot on at once they are not "
                     f"estimated: survey them with one spot per measurement), or the "
                     f"response may not be the stack's (give it with --irf; `shadowcarve "
                     f"calibrate SURVEY --out OUT --irf-out IRF.npz` measures it from a "
                     f"capture with one spot per measurement); the offsets were not "
                     f"applied; expect a poor reconstruction")
    if edge.any():
        notes.append(f"{int(edge.sum())} detector points are off by more than the "
                     f"+-{SHIFT_SEARCH * pulse.fwhm * 1e12:.0f} ps searched: their rays "
                     f"are unknown")
    return Calibration(
        mode=mode, estimated=("delay", "offsets"), applied=tuple(applied),
        delay=float(delay), delay_sigma=delay_sigma,
        detector_offsets=offsets,
        detector_offsets_sigma=sigma, laser_points=np.array(stack.geometry.laser_points),
        written_laser_points=np.array(stack.geometry.laser_points),
        spot_sigma=np.full(stack.n_spots, np.nan), dead=dead, hot=hot,
        timing_off=timing_off, known_bad=known, excluded=excluded, gains=gains,
        log_likelihood_gain=total if corrected else gains["delay"] if applied else 0.0,
        chi2_reduced=pearson, rays=int(lit[est].sum()), search=searched, notes=tuple(notes),
        seconds=time.perf_counter() - start, bin_width=stack.bin_width,
        fitted_to="transients")


# ---------------------------------------------------------------------------------------
# applying a calibration

class ShiftedTransients:
    """Transients of a stack with each detector's row moved earlier by whole bins, read
    lazily (one measurement at a time, as the stack's own): ``out[k, s, i] =
    base[k, s, (i + shift[s]) mod T]`` (the bins moved out at one end come back at the
    other: dark counts, where the window has its margins).

    Parameters
    ----------
    base : (K, S, T) array_like
        The stack's transients (an array, memory map or HDF5 dataset).
    shifts : (S,) int
        Bins each detector's transient moves earlier.
    """

    def __init__(self, base, shifts):
        self.base = base
        self.shifts = np.asarray(shifts, np.int64)
        self.shape = tuple(base.shape)
        self.dtype = np.dtype(base.dtype)
        self.ndim = 3
        T = self.shape[2]
        self._index = (np.arange(T)[None, :] + self.shifts[:, None]) % T

    def _measurement(self, k):
        block = np.asarray(self.base[k])
        return np.take_along_axis(block, self._index, axis=1)

    def __getitem__(self, key):
        key = key if isinstance(key, tuple) else (key,)
        first, rest = key[0], key[1:]
        if isinstance(first, (int, np.integer)):
            return self._measurement(int(first))[rest]
        ks = range(self.shape[0])[first]
        return np.stack([self._measurement(k) for k in ks])[(slice(None),) + rest]

    def __len__(self):
        return self.shape[0]

    def __array__(self, dtype=None, copy=None):
        out = self[:]
        return out if dtype is None else out.astype(dtype)


def apply_calibration(stack, calibration):
    """The stack as the calibration corrects it (a new stack; the file behind the old one
    is read lazily and not closed by it).

    ``t0`` less the delay (when applied), each detector's transient moved earlier by its
    offset in whole bins (when applied; not for first-photon counts, whose bin 0 must
    stay the cycle's start), the spots at their estimated positions (when applied), and
    the field ``bad_detectors`` the (S,) bool mask of :attr:`Calibration.excluded`; the
    extra fields ``calibration_delay`` (seconds), ``calibration_detector_shifts`` (bins)
    and ``calibration_written_laser_points`` (metres) say what was changed.

    Parameters
    ----------
    stack : TransientStack
    calibration : Calibration
        Of this stack (:func:`calibrate_stack`).

    Returns
    -------
    stack : TransientStack
        ``stack`` itself when the calibration changes nothing.
    """
    if not isinstance(calibration, Calibration):
        raise InputError("calibration", "expected a shadowcarve.calibration.Calibration")
    if calibration.detector_offsets.shape != (stack.n_detectors,) or \
            calibration.laser_points.shape != (stack.n_spots, 3):
        raise InputError("calibration", f"expected a calibration of this stack ("
                         f"{stack.n_spots} spots, {stack.n_detectors} detectors)")
    if not calibration.changes_stack:
        return stack
    applied = calibration.applied
    extra = dict(stack.extra, bad_detectors=calibration.excluded.copy())
    changes = {}
    if "delay" in applied:
        changes["t0"] = stack.t0 - calibration.delay
        extra["calibration_delay"] = np.float64(calibration.delay)
    shifts = calibration.shifts()
    transients = stack.transients
    if np.any(shifts) and stack.laser_cycles is None:
        transients = ShiftedTransients(stack.transients, shifts)
        extra["calibration_detector_shifts"] = shifts
    if "spots" in applied:
        changes["geometry"] = replace(stack.geometry, laser_points=calibration.laser_points)
        extra["calibration_written_laser_points"] = calibration.written_laser_points
    return stack.with_transients(transients, extra=extra, **changes)


def residuals(calibration, geometry, calibrated=True):
    """(L, S) seconds: each segment's fitted arrival less its prediction; NaN where the
    segment had no clear pulse.

    Parameters
    ----------
    calibration : Calibration
    geometry : Geometry
        The written geometry of the stack it was estimated from.
    calibrated : bool
        Predict with the estimates (spots, delay and offsets, whether applied or not);
        False: with the written values.
    """
    if calibration.arrival is None:
        raise InputError("calibration", "holds no arrivals (nothing was estimated)")
    if not calibrated:
        return calibration.arrival - path_times(geometry)
    moved = replace(geometry, laser_points=calibration.laser_points)
    level = calibration.delay + calibration.detector_offsets
    return calibration.arrival - path_times(moved) - level[None, :]


def summary_lines(calibration):
    """What a calibration estimated and applied, as lines of text (ps, mm)."""
    c = calibration
    if c.mode == "none":
        lines = ["calibration: none (as written)"]
    elif not c.estimated:
        lines = [f"calibration ({c.mode}): nothing estimated"]
    else:
        done = lambda part: "applied" if part in c.applied else "not applied"  # noqa: E731
        fitted = (f"{c.rays} clear pulses" if c.fitted_to == "pulses" else
                  f"whole transients, {c.rays} rays lit")
        lines = [f"calibration ({c.mode}, {fitted}, delay searched "
                 f"{c.search[0] * 1e9:+.3g} to {c.search[1] * 1e9:+.3g} ns, "
                 f"{c.seconds:.2f} s): delay {c.delay * 1e12:+.1f} +- "
                 f"{c.delay_sigma * 1e12:.2g} ps ({done('delay')})"]
        est = np.isfinite(c.detector_offsets_sigma)
        if "offsets" in c.estimated and est.any():
            lines.append(f"  detector offsets of {int(est.sum())} points: rms "
                         f"{_rms(c.detector_offsets[est]) * 1e12:.1f} ps, largest "
                         f"{np.abs(c.detector_offsets[est]).max() * 1e12:.1f} ps, median "
                         f"uncertainty {_scaled(_median(c.detector_offsets_sigma), 1e12, 'ps')}"
                         f" ({done('offsets')})")
        elif "offsets" in c.estimated:
            lines.append(f"  detector offsets: none with a finite uncertainty "
                         f"({done('offsets')})")
        if "spots" in c.estimated:
            move = np.linalg.norm(c.laser_points - c.written_laser_points, axis=1)
            lines.append(f"  spot positions: moved rms {_rms(move) * 1e3:.1f} mm, largest "
                         f"{move.max() * 1e3:.1f} mm, median uncertainty "
                         f"{_scaled(_median(c.spot_sigma), 1e3, 'mm', '.2f')} "
                         f"({done('spots')})")
        if c.gains:
            lines.append("  log-likelihood gain of each part (nats): " + ", ".join(
                f"{k} {'-' if v is None else format(v, '.3g')}" for k, v in c.gains.items()) +
                f"; applied against written {c.log_likelihood_gain:.3g}" +
                (f"; reduced chi-square {c.chi2_reduced:.2f}"
                 if np.isfinite(c.chi2_reduced) else ""))
    found = [f"{int(m.sum())} {name}" for name, m in (
        ("dead", c.dead), ("hot", c.hot),
        ("off by more than the FWHM and corrected", c.timing_off & ~c.excluded),
        ("with timing off or erratic, not corrected", c.timing_off & c.excluded),
        ("listed bad in the stack", c.known_bad))]
    if c.mode != "none" or c.known_bad.any():
        lines.append(f"  bad detector points: {', '.join(found)}; rays unknown at "
                     f"{int(c.excluded.sum())} of {len(c.excluded)}")
    return lines + [f"  note: {n}" for n in c.notes]


#: seconds after the arrival :func:`measured_response` measures (a SPAD's diffusion tail
#: has fallen to a few 1e-3 of its peak within 2 ns)
RESPONSE_SPAN = 2e-9


def measured_response(stack, calibration, span=RESPONSE_SPAN, floor=1e-3, progress=None):
    """The instrument response measured from a stack's own clear pulses: a capture with
    one spot on per measurement (a survey), each of its lit segments' transient holding
    one pulse, aligned on the pulse's arrival as the calibration fitted it.

    Each transient's dark level (the mean of its bins from 4 FWHM before the pulse
    back) is subtracted, its counts are placed at their delay from the arrival
    (:func:`shadowcarve.response.aligned_pulse_sums`) and the mean over the transients is
    the response (:meth:`shadowcarve.response.Response.from_aligned`), from 4 FWHM before
    the arrival to ``span`` after it. Its origin is the arrival the calibration fitted
    with the stack's own response, so a tail the stack lacks moves it by a few
    picoseconds; with the measured response given the calibration's delay takes that up.
    The object's echoes arrive after the direct pulse and add to the tail (0.2-0.4 % of
    the direct photons at an albedo of 0.5, docs/calibration.md).

    Parameters
    ----------
    stack : TransientStack
        One spot on in each measurement.
    calibration : Calibration
        Of ``stack`` (:func:`calibrate_stack`): its ``arrival`` (clear pulses) and
        ``excluded`` detector points.
    span : float
        Seconds after the arrival, > 0.
    floor : float
        See :meth:`~shadowcarve.response.Response.from_aligned`.
    progress : bool or None

    Returns
    -------
    response : Response
        Sampled at the stack's bin width.
    pulses : int
        The clear pulses it was measured from.
    """
    if np.any(stack.patterns.sum(axis=1) != 1):
        raise InputError("stack", "expected one spot on per measurement (a survey capture), "
                                  f"found up to {int(stack.patterns.sum(axis=1).max())} on at "
                                  "once: their pulses overlap")
    if calibration.arrival is None or calibration.arrival.shape != (stack.n_spots,
                                                                   stack.n_detectors):
        raise InputError("calibration", "expected the calibration of this stack, with its "
                                        "clear pulses' arrivals")
    if not (np.isfinite(span) and span > 0):
        raise InputError("span", f"expected seconds > 0, found {span}")
    bw, fwhm = float(stack.bin_width), float(stack.irf_fwhm)
    n_before = int(math.ceil(4.0 * fwhm / bw))
    t_first, n = -n_before * bw, n_before + int(math.ceil(span / bw))
    sums, covered, pulses = np.zeros(n), np.zeros(n), 0
    counts = correct_pileup(stack)
    centres = stack.t0 + (np.arange(stack.n_bins) + 0.5) * bw
    for k, block in _measurements(_Counts(counts), progress, "response"):
        tau = calibration.arrival[int(np.argmax(stack.patterns[k]))]
        rows = np.flatnonzero(np.isfinite(tau) & ~calibration.excluded)
        if not rows.size:
            continue
        before = centres[None, :] < tau[rows, None] + t_first
        dark = np.sum(np.where(before, block[rows], 0.0), axis=1) / \
            np.maximum(before.sum(axis=1), 1)
        a, c = aligned_pulse_sums(block[rows], stack.t0, bw, tau[rows], dark, t_first, n)
        sums, covered, pulses = sums + a, covered + c, pulses + rows.size
    if not pulses:
        raise InputError("stack", "no clear pulse to measure the response from")
    return Response.from_aligned(sums, covered, bw, t_first, floor=floor), pulses
