"""ToF gating: from transients to shadow rays (lit, shadowed or unknown, with evidence).

Model
-----
In measurement k, detector s receives one pulse per spot l that is on, at the arrival
time ``tau(l, s)`` (see :func:`shadowcarve.geometry.path_times`), with expected photons
``alpha * w(l, s) * v(l, s)``: ``w`` is the radiance weight (``1/|l-s|^2``, times the
Lambertian cosines if the stack says so), ``v`` in [0, 1] the visibility of the segment
(1 lit, 0 shadowed). The pulse shape is the instrument response integrated over each
bin: the Gaussian IRF (FWHM ``irf_fwhm``), or a measured response
(:class:`~shadowcarve.response.Response`: the stack's ``irf_response``, or ``response``
given here, which wins); dark / ambient counts add a constant ``d`` per bin. Counts are
Poisson; a stack that records ``laser_cycles`` holds first-photon counts and is corrected
for pile-up first (:func:`shadowcarve.pileup.correct_pileup`, Coates).

Gates
-----
A ray's gate is the bins that overlap ``tau +- gate_sigmas * sigma`` (sigma = FWHM / 2.355;
default 3 sigma, 99.7 % of the pulse); with a measured response, the central interval that
holds the same mass (a diffusion tail makes it longer after ``tau``, so that the tail of
one spot's pulse is modelled where it lands in a later ray's gate). Only bins inside the
union of all gates of a measurement are read (plus nothing else).

Dark counts
-----------
``d`` is estimated per measurement and detector from the read bins that lie outside that
transient's own gates, shrunk towards the measurement's mean (50 pseudo-bins), so that a
detector with few such bins still gets a stable value. Where ambient light differs per
detector, ``ambient='detector'`` uses :func:`ambient_levels` instead: per measurement and
detector, every bin of the transient outside all its pulses, with no shrinkage.

Decisions
---------
The rays of one transient whose gates overlap form a cluster. For a ray alone in its
cluster the evidence is the exact Poisson log-likelihood ratio of the gated counts,
``LLR = sum_i n_i log(lambda1_i / lambda0_i) - (lambda1_i - lambda0_i)`` (lit vs
shadowed). For a cluster of several rays (multiplexing) the counts mix; the evidence of
ray j is the *profile* log-likelihood ratio ``min_{v: v_j=0} F(v) - min_{v: v_j=1} F(v)``
with ``F`` the Poisson negative log-likelihood of the cluster's bins, over binary
visibilities (an opaque object). Up to 12 rays every pattern is enumerated (Gray-code
order). In larger clusters (all spots on at once) a local search finds the minimum: from
every ray lit, single flips, then swaps of two pulses within about two standard deviations
of each other (a pulse moved to its neighbour), each evaluated only where a bound without
logarithms allows it to lower ``F``; ray j's other side is searched again from there with
v_j flipped, over the rays within about four standard deviations of it (those further
away hold the rest, which can only raise the evidence); where that finds a lower ``F``
than the cluster's, it becomes the cluster's and the profiles near the change are taken
again. When the data cannot tell ray j's visibility apart from its neighbours', both
minima are equal and the evidence is zero: such rays are **unknown** and never carve. A ray is lit when its
evidence exceeds ``min_evidence`` (nats), shadowed below ``-min_evidence``, else
unknown; the evidence of a segment seen in several measurements is summed.

alpha
-----
Unless given, ``alpha`` is estimated from the data: first from the per-transient ratios
``(gated counts - dark) / (expected counts per unit alpha)``, which are ``alpha`` times
the lit fraction of the transient and so at most ``alpha``: the median of the top 2 %
(most segments are lit). Then, when at least 200 rays are alone in their gate and decided
lit (always for one spot per measurement), it is refined as the ratio of sums over those
rays, which is unbiased, and the rays are decided again. With a measured response, whose
longer gates seldom leave a ray alone, it is otherwise refined (up to 3 times) as the
ratio of sums over the transients whose rays are all decided: gated counts minus dark over
the expected counts of the rays decided lit. Time information is used for
this estimate also in intensity-only mode: alpha is a property of the setup, so the
baseline gets the same calibration. Heavily multiplexed stacks of a large object have no
isolated rays and may have no fully lit transient: alpha is then underestimated by the
shadowed fraction, so give it (``--alpha``, e.g. from a per-spot calibration capture).

With a ``reference`` capture of the empty scene, the expected unoccluded counts of each
transient are scaled to the reference's; rays of a transient the reference does not see
get no expected signal and stay unknown.

Bad detector points
-------------------
The rays of the detector points the stack's ``bad_detectors`` field lists (dead, hot or
with unreliable timing; :func:`shadowcarve.io.stack.bad_detector_mask`, written by
importers and by :mod:`shadowcarve.calibration`) are unknown, and left out of the
estimate of alpha.

Intensity only (``tof=False``) integrates each transient over the read bins: every ray of a
measurement then shares one "bin", so multiplexed spots cannot be told apart.
"""

from dataclasses import dataclass

import numpy as np
from .progress import progress_bar

from ._kernels import TAIL, gate_evidence, gate_stats
from .errors import InputError
from .io import opens_paths
from .geometry import MAX_BINS, irf_sigma, path_times, radiance_weights
from .io.stack import bad_detector_mask
from .pileup import correct_pileup
from .response import response_extent, stack_response

__all__ = ["is_photon_counts", "ShadowRays", "gate_stack", "dark_levels", "ambient_levels",
           "irf_sigma", "mixture_alpha", "shadow_threshold", "photon_level", "FEW_PHOTONS",
           "SHADOW_EVIDENCE", "estimate_photon_level", "ESTIMATE_MEASUREMENTS"]

_DARK_PSEUDO_BINS = 50.0
#: Below this many expected photons per lit ray a ray's shadowed evidence can no longer reach
#: ``min_evidence`` (no counts give ``-signal`` nats): shadowed is then called below
#: ``-max(SHADOW_EVIDENCE, 0.75 signal)`` nats.
FEW_PHOTONS = 4.0
#: Below this many expected photons per lit ray (by the first estimate, biased up there)
#: alpha is refined by the lit / shadowed mixture (:func:`mixture_alpha`).
MIXTURE_PHOTONS = 10.0
#: Least shadowed evidence (nats, lit : shadowed posterior odds e^-1.5 at an even prior)
#: of a ray called shadowed at a few photons.
SHADOW_EVIDENCE = 1.5
#: gating's default ``min_evidence`` (nats)
DEFAULT_MIN_EVIDENCE = 3.0
_MIN_ISOLATED = 200
#: With a measured response and no isolated rays: passes of the refinement of alpha on
#: the decided rays.
_DECIDED_PASSES = 3
#: Intensity only: every pulse is a narrow Gaussian in the middle of one unit "bin".
_ONE_BIN = np.array([1e-3])
#: The gated bins pass 1 reads are kept for pass 2 up to this many bytes in all (the rest
#: are read again).
_KEEP_BLOCK_BYTES = 256 * 2**20


@dataclass(frozen=True, eq=False)
class ShadowRays:
    """Per-segment gating result for the L x S segments ``l -> s``.

    Attributes
    ----------
    laser_points : (L, 3) float
    detector_points : (S, 3) float
    state : (L, S) int8
        +1 lit, -1 shadowed, 0 unknown (undecided, or in no measurement).
    evidence : (L, S) float
        Summed log-likelihood ratio lit vs shadowed, nats.
    visibility : (L, S) float
        Estimated visibility in [0, 1] (NaN where never measured).
    alpha : float
        Radiance scale used (photons * m^2).
    dark : (K, S) float
        Dark counts per bin estimated for each transient.
    isolated : (L, S) bool
        True where the ray was alone in its gate in every measurement (with ``tof``).
    tof : bool
        Whether time of flight was used.
    alpha_source : str
        ``'given'``, ``'isolated lit rays'`` (refined from rays alone in their gates),
        ``'decided rays'`` (measured response: refined on the decided transients) or
        ``'upper envelope'`` (no such rays: the median of the top 2 % of per-transient
        ratios, low by the shadowed fraction when no transient is fully lit).
    excluded : (S,) bool, optional
        Detector points whose rays are unknown because the stack lists them as bad
        (``bad_detectors``); None: none.
    """

    laser_points: np.ndarray
    detector_points: np.ndarray
    state: np.ndarray
    evidence: np.ndarray
    visibility: np.ndarray
    alpha: float
    dark: np.ndarray
    isolated: np.ndarray
    tof: bool = True
    alpha_source: str = "given"
    excluded: np.ndarray = None

    @classmethod
    def from_visibility(cls, geometry, visibility, evidence=50.0):
        """Rays decided from a known visibility (ground truth, tests, bounds).

        Parameters
        ----------
        geometry : Geometry
        visibility : (L, S) bool
            True where the segment is lit.
        evidence : float
            Evidence (nats) given to every ray, + for lit and - for shadowed.
        """
        vis = np.asarray(visibility, bool)
        if vis.shape != (geometry.n_spots, geometry.n_detectors):
            raise InputError("visibility", f"expected shape ({geometry.n_spots}, "
                             f"{geometry.n_detectors}), found {vis.shape}")
        state = np.where(vis, 1, -1).astype(np.int8)
        return cls(laser_points=geometry.laser_points,
                   detector_points=geometry.detector_points, state=state,
                   evidence=state * float(evidence), visibility=vis.astype(float), alpha=1.0,
                   dark=np.zeros((1, geometry.n_detectors)),
                   isolated=np.ones(vis.shape, bool))

    @property
    def considered(self):
        """(L, S) bool: the rays of the detector points not excluded as bad."""
        keep = np.ones(self.state.shape, bool)
        if self.excluded is not None:
            keep[:, self.excluded] = False
        return keep

    @property
    def counts(self):
        """Dict with the number of lit, shadowed and unknown segments."""
        return {"lit": int(np.sum(self.state > 0)), "shadowed": int(np.sum(self.state < 0)),
                "unknown": int(np.sum(self.state == 0))}


def _reference_gain(reference, k, taus, weights, irf, gate_sigmas):
    """(S,) reference counts over modelled counts of transient k (0 where it has none)."""
    st = _transient_stats(reference, k, taus, weights, irf, gate_sigmas)
    with np.errstate(divide="ignore", invalid="ignore"):
        gain = (st["gate_sum"] - st["dark"] * st["gate_n"]) / st["expect"]
    return np.where(np.isfinite(gain) & (gain > 0), gain, 0.0)


def _read_range(taus, irf, gate_sigmas, t0, bw, n_bins):
    """Bins ``lo:hi`` that hold every gate of arrivals ``taus`` (``irf``: kernel table)."""
    a, b = response_extent(irf, gate_sigmas)
    lo = int(np.floor((taus.min() + a - t0) / bw))
    hi = int(np.floor((taus.max() + b - t0) / bw)) + 1
    return max(lo, 0), min(max(hi, 0), n_bins)


def _alpha_initial(ratios, signal, counts):
    """Upper-envelope alpha; InputError when the gates hold no signal above the dark.

    ``signal`` is the summed gated counts minus dark of all transients, ``counts`` the
    summed gated counts (its Poisson variance): below 5 sigma there is nothing to see.
    """
    r = ratios[np.isfinite(ratios)]
    if r.size == 0 or np.max(r) <= 0 or signal <= 5.0 * np.sqrt(max(counts, 1.0)):
        raise InputError("alpha", "cannot be estimated: no signal above the dark level in "
                         "the gates (give it, or check the stack's t0, bin_width and "
                         "geometry)")
    return float(np.median(r[r >= np.quantile(r, 0.98)]))


def _transient_stats(stack, k, taus, weights, irf, gate_sigmas, bad=None):
    """Gate statistics of measurement k (see :func:`gate_stats`) and its dark level
    (shrunk towards the mean of the detector points not ``bad``).

    Only the bins inside the union of the measurement's gates are read.
    """
    S, T = stack.n_detectors, stack.n_bins
    m = len(taus)
    lo, hi = _read_range(taus, irf, gate_sigmas, stack.t0, stack.bin_width, T)
    block = np.asarray(stack.transients[k, :, lo:hi]) if hi > lo else \
        np.zeros((S, 1), np.uint8)
    st = {"range": (lo, hi), "out_sum": np.zeros(S), "out_n": np.zeros(S, np.int64),
          "gate_sum": np.zeros(S), "gate_n": np.zeros(S, np.int64), "expect": np.zeros(S),
          "isolated": np.zeros((m, S), np.bool_), "ray_sum": np.zeros((m, S)),
          "ray_n": np.zeros((m, S), np.int64), "ray_mass": np.zeros((m, S))}
    gate_stats(block, np.ascontiguousarray(taus), np.ascontiguousarray(weights), irf,
                  gate_sigmas, stack.t0 + lo * stack.bin_width, stack.bin_width,
                  st["out_sum"], st["out_n"], st["gate_sum"], st["gate_n"], st["expect"],
                  st["isolated"], st["ray_sum"], st["ray_n"], st["ray_mass"])
    st["block"] = block
    # dark: the read bins outside this transient's own gates, shrunk to the mean of k
    good = slice(None) if bad is None or not bad.any() else ~bad
    total_n = st["out_n"][good].sum()
    d_k = st["out_sum"][good].sum() / total_n if total_n else 0.0
    st["dark"] = (st["out_sum"] + _DARK_PSEUDO_BINS * d_k) / (st["out_n"] + _DARK_PSEUDO_BINS)
    return st


def is_photon_counts(stack, max_measurements=3):
    """Whether a stack holds photon counts (a Poisson draw) rather than expected counts.

    Decided from the data, not the dtype (tal captures and many pipelines store counts as
    float32): counts are integer-valued. Integer dtypes are counts; for float stacks up to
    ``max_measurements`` measurements (first, middle, last) are read and every value must
    be a non-negative whole number.

    Parameters
    ----------
    stack : TransientStack
    max_measurements : int

    Returns
    -------
    counts : bool
    """
    kind = stack.transients.dtype.kind
    if kind in "iub":
        return True
    if kind != "f":
        return False
    K = stack.n_measurements
    for k in sorted({0, K // 2, K - 1})[:max_measurements]:
        x = np.asarray(stack.measurement(k))
        if np.any(x < 0) or np.any(x != np.round(x)):
            return False
    return True


def dark_levels(stack, gate_sigmas=3.0, response=None):
    """(K, S) dark / ambient counts per bin of every transient (see the module notes);
    ``response`` as in :func:`gate_stack`; pile-up is corrected first (``laser_cycles``)."""
    stack = correct_pileup(stack)
    times = path_times(stack.geometry)
    weights = radiance_weights(stack.geometry)
    irf = stack_response(stack, response)
    return np.stack([_transient_stats(stack, k, times[stack.spots_on(k)],
                                      weights[stack.spots_on(k)], irf, gate_sigmas)["dark"]
                     for k in range(stack.n_measurements)])


def ambient_levels(stack, gate_sigmas=TAIL, response=None):
    """(K, S) ambient (background) counts per bin of every measurement and detector.

    Each is the mean of the detector's bins outside every pulse of the measurement
    (``gate_sigmas`` wide: by default the operator's +- 6 sigma, or all but 2e-9 of a
    measured response, so that no tail leaks in), over the whole transient (not only the
    bins gating reads) and without shrinkage towards other detectors: ambient light
    differs per detector. A detector with no such bin gets its mean over the measurements
    that have some, else the mean of all.

    Parameters
    ----------
    stack : TransientStack
        Corrected for pile-up first when it records ``laser_cycles``.
    gate_sigmas : float
    response : Response, optional
        As in :func:`gate_stack`.
    """
    stack = correct_pileup(stack)
    times, weights = path_times(stack.geometry), radiance_weights(stack.geometry)
    irf = stack_response(stack, response)
    K, S = stack.n_measurements, stack.n_detectors
    sums, n = np.zeros((K, S)), np.zeros((K, S))
    for k in range(K):
        on = stack.spots_on(k)
        block = np.asarray(stack.transients[k])
        st = {name: np.zeros(S) for name in ("out_sum", "gate_sum", "expect")}
        out_n, gate_n = np.zeros(S, np.int64), np.zeros(S, np.int64)
        m = len(on)
        gate_stats(block, np.ascontiguousarray(times[on]), np.ascontiguousarray(weights[on]),
                   irf, gate_sigmas, stack.t0, stack.bin_width, st["out_sum"], out_n,
                   st["gate_sum"], gate_n, st["expect"], np.zeros((m, S), np.bool_),
                   np.zeros((m, S)), np.zeros((m, S), np.int64), np.zeros((m, S)))
        sums[k], n[k] = st["out_sum"], out_n
    with np.errstate(divide="ignore", invalid="ignore"):
        level = sums / n
        per_det = sums.sum(axis=0) / n.sum(axis=0)
        per_meas = sums.sum(axis=1) / n.sum(axis=1)
    per_det = np.where(np.isfinite(per_det), per_det, np.nan_to_num(np.nanmean(per_meas)))
    level = np.where(n > 0, level, per_det[None, :])
    return np.nan_to_num(level)


def _check_reference(stack, reference):
    """Raise InputError unless ``reference`` was captured like ``stack``."""
    for name in ("n_measurements", "n_detectors", "n_bins"):
        a, b = getattr(stack, name), getattr(reference, name)
        if a != b:
            raise InputError("reference", f"expected {name} = {a} as in the stack, found {b}")
    for name in ("bin_width", "t0"):
        a, b = getattr(stack, name), getattr(reference, name)
        if not np.isclose(a, b, rtol=1e-9, atol=1e-15):
            raise InputError("reference", f"expected {name} = {a} s as in the stack, found {b}")
    if not np.array_equal(stack.patterns, reference.patterns):
        raise InputError("reference", "expected the same patterns as the stack")
    for name in ("laser_points", "detector_points", "laser_origin", "camera_origin"):
        a, b = getattr(stack.geometry, name), getattr(reference.geometry, name)
        if a.shape != b.shape or not np.allclose(a, b, rtol=0, atol=1e-6):
            raise InputError("reference", f"expected the same {name} as the stack (within "
                             f"1 um)")


@opens_paths
def gate_stack(stack, alpha=None, tof=True, gate_sigmas=3.0, min_evidence=DEFAULT_MIN_EVIDENCE,
               reference=None, progress=None, response=None, ambient=None):
    """Decide, for every segment l -> s, whether it is lit, shadowed or unknown.

    Parameters
    ----------
    stack : TransientStack
    alpha : float, optional
        Radiance scale (photons m^2 per unit ``w``); estimated from the data if omitted.
    tof : bool
        Use time of flight (gates); False integrates each transient over time.
    gate_sigmas : float
        Gate half-width in IRF standard deviations.
    min_evidence : float
        Log-likelihood ratio (nats) a ray needs to be called lit or shadowed.
    reference : TransientStack, optional
        A capture of the empty scene with the same geometry, patterns and bins. Each
        transient's expected unoccluded counts are then scaled to the reference's (per
        measurement and detector: detector gains, wall albedo and falloff are measured
        instead of modelled); the relative amplitudes of the spots of one transient
        still follow ``w``, and ``alpha`` becomes the exposure ratio stack / reference
        (about 1), estimated the same way.
    progress : bool or None
        Show a progress bar over measurements.
        None: on a terminal only (:mod:`shadowcarve.progress`).
    response : Response, optional
        The instrument response (overrides the stack's measured response; without either,
        the Gaussian of ``irf_fwhm``): the pulses, gates and read bins follow it.
    ambient : {None, 'detector'} or (K, S) float, optional
        The dark / ambient level per bin: None estimates it as in the module notes,
        ``'detector'`` with :func:`ambient_levels` (per detector and measurement, from
        every bin outside the gates), an array gives it.

    Returns
    -------
    rays : ShadowRays
    """
    if not (np.isfinite(gate_sigmas) and gate_sigmas > 0) or \
            gate_sigmas * irf_sigma(stack.irf_fwhm) / stack.bin_width > MAX_BINS:
        raise InputError("gate_sigmas", f"expected a finite number > 0 (IRF standard "
                                        f"deviations; a gate of at most {MAX_BINS} bins), "
                                        f"found {gate_sigmas}")
    if not min_evidence >= 0:
        raise InputError("min_evidence", f"expected >= 0 nats, found {min_evidence}")
    if alpha is not None and not (np.isfinite(alpha) and alpha > 0):
        raise InputError("alpha", f"expected a number > 0, found {alpha}")
    geometry = stack.geometry
    if reference is not None:
        _check_reference(stack, reference)
        reference = correct_pileup(reference)
    stack, model, bad = _prepare(stack, gate_sigmas, response)
    cal = _calibrate(stack, model, reference, tof, progress,
                     _ambient(stack, ambient, gate_sigmas, response), bad)
    alpha_source = "given"
    if alpha is None:
        alpha, alpha_source = _estimate_alpha(cal)
    ev, vis_sum, seen, iso, signal = _decide(stack, model, cal, alpha, tof, progress)
    state = _states(ev, seen, min_evidence, bad, signal)
    measured = model[2].size > 1
    for _ in range(_DECIDED_PASSES if measured and alpha_source == "upper envelope"
                   else 0):
        refined = _alpha_of_decisions(stack, cal, state)
        if refined is None or abs(refined - alpha) < 2e-3 * alpha:
            break
        alpha, alpha_source = refined, "decided rays"
        ev, vis_sum, seen, iso, signal = _decide(stack, model, cal, alpha, tof, progress)
        state = _states(ev, seen, min_evidence, bad, signal)
    with np.errstate(invalid="ignore", divide="ignore"):
        visibility = np.where(seen > 0, vis_sum / np.maximum(seen, 1), np.nan)
    return ShadowRays(laser_points=geometry.laser_points,
                      detector_points=geometry.detector_points, state=state, evidence=ev,
                      visibility=visibility, alpha=float(alpha), dark=cal["dark"],
                      isolated=iso & (seen > 0), tof=bool(tof), alpha_source=alpha_source,
                      excluded=bad if bad.any() else None)


def photon_level(rays):
    """Expected photons of an unoccluded ray (alpha over the squared segment length, the
    radiance weight without Lambertian cosines: an upper bound for stacks that have
    them): the mean over the segments and the brightest; below :data:`FEW_PHOTONS` a single ray's counts
    cannot reach the default evidence for a shadow and the result is limited by the
    light (the decisions are weak, the fit carries it).

    Returns
    -------
    level : dict
        ``mean``, ``max`` (photons).
    """
    return _level(rays.alpha, rays.laser_points, rays.detector_points)


def _level(alpha, laser_points, detector_points):
    """:func:`photon_level` of a radiance scale on these segments."""
    d = laser_points[:, None, :] - detector_points[None, :, :]
    w = 1.0 / np.sum(d * d, axis=-1)
    return {"mean": float(alpha * w.mean()), "max": float(alpha * w.max())}


#: :func:`estimate_photon_level` reads at most this many measurements, evenly spaced
ESTIMATE_MEASUREMENTS = 8


def estimate_photon_level(stack, gate_sigmas=3.0, response=None):
    """:func:`photon_level` of the rays :func:`gate_stack` would decide, from its alpha
    alone, estimated as it does (``alpha=None``: the first pass, no ray decided) on at
    most :data:`ESTIMATE_MEASUREMENTS` measurements evenly spaced: a look at the light
    before a grid is chosen, at a fraction of gating's cost.

    Parameters
    ----------
    stack : TransientStack
    gate_sigmas : float
    response : Response, optional
        As for :func:`gate_stack`.

    Returns
    -------
    level : dict
        ``mean``, ``max`` (photons).
    """
    stack, model, bad = _prepare(stack, gate_sigmas, response)
    K = stack.n_measurements
    only = np.unique(np.rint(np.linspace(0, K - 1, min(K, ESTIMATE_MEASUREMENTS))))
    cal = _calibrate(stack, model, None, True, False, bad=bad, only=only.astype(int))
    return _level(_estimate_alpha(cal)[0], stack.geometry.laser_points,
                  stack.geometry.detector_points)


def _prepare(stack, gate_sigmas, response):
    """The stack with pile-up corrected, the model of :func:`_calibrate` (``(times,
    weights, irf, gate_sigmas)``, its arrivals checked against the bins) and the bad
    detector points."""
    stack = correct_pileup(stack)
    times = path_times(stack.geometry)
    _check_arrivals(stack, times)
    model = (times, radiance_weights(stack.geometry), stack_response(stack, response),
             gate_sigmas)
    return stack, model, bad_detector_mask(stack)


def shadow_threshold(signal, min_evidence):
    """Nats of shadowed evidence a ray needs: ``min_evidence``, or at a few photons, where
    its expected lit counts ``signal`` cannot give the default 3 nats (no counts give
    ``-signal`` nats; ``signal`` below 4), ``max(SHADOW_EVIDENCE, 0.75 signal)``, at most
    ``min_evidence``. A wrong shadow is outvoted by the lit rays that cross its voxels;
    a wrong lit ray drills, so lit keeps ``min_evidence``. A larger ``min_evidence`` is
    kept as asked wherever the photons could give the default."""
    signal = np.asarray(signal, float)
    few = 0.75 * signal < min(min_evidence, DEFAULT_MIN_EVIDENCE)
    return np.where(few, np.minimum(min_evidence, np.maximum(SHADOW_EVIDENCE, 0.75 * signal)),
                    min_evidence)


def _states(ev, seen, min_evidence, bad=None, signal=None):
    """(L, S) int8: +1 lit, -1 shadowed, 0 unknown, never measured or of a bad detector
    point (``bad`` (S,) bool); ``signal`` (L, S): expected lit counts in the gates
    (:func:`shadow_threshold`; None: ``min_evidence``)."""
    state = np.zeros(ev.shape, np.int8)
    state[ev > min_evidence] = 1
    shadow = min_evidence if signal is None else shadow_threshold(signal, min_evidence)
    state[ev < -shadow] = -1
    state[seen == 0] = 0
    if bad is not None:
        state[:, bad] = 0
    return state


def _alpha_of_decisions(stack, cal, state):
    """alpha as the ratio of sums, over the transients whose rays are all decided, of the
    gated counts - dark and of the expected counts per unit alpha of the rays decided lit;
    None with fewer than 200 such transients."""
    excess, mass = [], []
    for k in range(stack.n_measurements):
        st = state[stack.spots_on(k)]
        ok = np.all(st != 0, axis=0) & (cal["expect"][k] > 0)
        excess.append(cal["excess"][k][ok])
        mass.append(np.sum(cal["ray_mass"][k] * (st > 0), axis=0)[ok])
    excess, mass = np.concatenate(excess), np.concatenate(mass)
    if excess.size < _MIN_ISOLATED or not (excess.sum() > 0 and mass.sum() > 0):
        return None
    return float(excess.sum() / mass.sum())


def _check_arrivals(stack, times):
    """Raise InputError when every arrival time lies outside the stack's time window."""
    outside = np.count_nonzero((times < stack.t0) | (times >= stack.t_end))
    if outside == times.size:
        raise InputError("transients", f"every arrival time ({times.min() * 1e9:.3f}-"
                         f"{times.max() * 1e9:.3f} ns) lies outside the time window "
                         f"({stack.t0 * 1e9:.3f}-{stack.t_end * 1e9:.3f} ns); check t0 and "
                         f"bin_width (seconds)")


def _ambient(stack, ambient, gate_sigmas, response):
    """None, or the (K, S) dark levels that ``ambient`` of :func:`gate_stack` asks for."""
    if ambient is None:
        return None
    if isinstance(ambient, str):
        if ambient != "detector":
            raise InputError("ambient", f"expected None, 'detector' or a (K, S) array, "
                                        f"found {ambient!r}")
        return ambient_levels(stack, response=response)
    level = np.asarray(ambient, float)
    want = (stack.n_measurements, stack.n_detectors)
    if level.shape != want or not np.all(np.isfinite(level)) or np.any(level < 0):
        raise InputError("ambient", f"expected finite counts >= 0 of shape {want}, found "
                                    f"shape {level.shape}")
    return level


def _calibrate(stack, model, reference, tof, progress, ambient=None, bad=None, only=None):
    """Pass 1: per transient, the read range, the dark level, the reference gains and
    the statistics that estimate alpha.

    ``model`` is ``(times (L, S), weights (L, S), irf (kernel table), gate_sigmas)``;
    ``ambient`` (K, S), when given, replaces the estimated dark levels; the detector
    points ``bad`` (S,) bool do not count towards alpha; ``only`` (indices) reads those
    measurements alone (the lists hold theirs; the others' rows of the arrays stay as
    they start).
    """
    times, weights, irf, gate_sigmas = model
    K, S, T = stack.n_measurements, stack.n_detectors, stack.n_bins
    cal = {"ranges": [], "dark": np.zeros((K, S)), "gains": np.ones((K, S)), "ratios": [],
           "excess": [], "expect": [], "ray_mass": [], "blocks": [],
           "iso_sig": [], "iso_mass": [], "iso_dark": [], "signal": 0.0, "counts": 0.0}
    kept = 0                     # bytes of the blocks kept for pass 2 (read once, not twice)
    gains, dark = cal["gains"], cal["dark"]    # per transient: reference / modelled counts
    for k in progress_bar(range(K) if only is None else only, desc="gating: dark/alpha",
                          show=progress, unit="meas"):
        on = stack.spots_on(k)
        if reference is not None:
            gains[k] = _reference_gain(reference, k, times[on], weights[on], irf,
                                       gate_sigmas)
        st = _transient_stats(stack, k, times[on], weights[on] * gains[k], irf,
                              gate_sigmas, bad)
        if bad is not None and bad.any():
            st["expect"] = np.where(bad, 0.0, st["expect"])
            st["isolated"][:, bad] = False
        dark[k] = st["dark"] if ambient is None else ambient[k]
        excess = st["gate_sum"] - dark[k] * st["gate_n"]
        cal["signal"] += excess.sum()
        cal["counts"] += st["gate_sum"].sum()
        with np.errstate(divide="ignore", invalid="ignore"):
            cal["ratios"].append(excess / st["expect"])
        cal["excess"].append(excess)
        cal["expect"].append(st["expect"])
        cal["ray_mass"].append(st["ray_mass"])
        cal["iso_sig"].append((st["ray_sum"] - dark[k] * st["ray_n"])[st["isolated"]])
        cal["iso_mass"].append(st["ray_mass"][st["isolated"]])
        cal["iso_dark"].append((dark[k] * st["ray_n"])[st["isolated"]])
        cal["ranges"].append(st["range"] if tof else (0, T))  # intensity only: all bins
        block = st.pop("block")
        keep = tof and kept + block.nbytes <= _KEEP_BLOCK_BYTES
        kept += block.nbytes if keep else 0
        cal["blocks"].append(block if keep else None)
    return cal


def _estimate_alpha(cal):
    """alpha and its source from the statistics of :func:`_calibrate`."""
    alpha = _alpha_initial(np.concatenate(cal["ratios"]), cal["signal"], cal["counts"])
    alpha_source = "upper envelope"
    sig, mass = np.concatenate(cal["iso_sig"]), np.concatenate(cal["iso_mass"])
    for _ in range(3):   # the lit isolated rays: ratio near alpha, not near 0
        with np.errstate(divide="ignore", invalid="ignore"):
            lit = (mass > 0) & (sig > 0.5 * alpha * mass)
        if np.count_nonzero(lit) < _MIN_ISOLATED:
            break
        alpha = float(sig[lit].sum() / mass[lit].sum())
        alpha_source = "isolated lit rays"
    if alpha_source == "isolated lit rays" and alpha * np.median(mass) < MIXTURE_PHOTONS:
        alpha = mixture_alpha(sig + np.concatenate(cal["iso_dark"]),
                              np.concatenate(cal["iso_dark"]), mass, alpha)
    return alpha, alpha_source


def mixture_alpha(counts, dark, mass, alpha, iterations=200):
    """Maximum-likelihood alpha of rays each lit or shadowed, from their gated counts.

    Ray i holds ``counts[i] ~ Poisson(dark[i] + v_i alpha mass[i])`` with ``v_i`` 1 (lit,
    with probability pi) or 0: expectation-maximisation of (alpha, pi) over the
    mixture, from ``alpha``. At a few photons per ray the lit and shadowed rays' counts
    overlap, so the ratio of sums over the rays that look lit is biased up; this is not.

    Parameters
    ----------
    counts, dark, mass : (R,) float
        Gated counts, expected dark counts in the gate, expected lit counts per unit alpha.
    alpha : float
        Start.

    Returns
    -------
    alpha : float
    """
    n, b, m = (np.asarray(a, float) for a in (counts, dark, mass))
    b = np.maximum(b, 1e-12)
    pi = 0.5
    for _ in range(int(iterations)):
        lam = b + alpha * m
        # posterior of lit: pi Pois(n | lam) / (pi Pois(n | lam) + (1 - pi) Pois(n | b))
        log_ratio = n * np.log(lam / b) - alpha * m + np.log(pi / (1.0 - pi))
        r = 0.5 * (1.0 + np.tanh(0.5 * log_ratio))
        new = float(np.sum(r * n * (alpha * m / lam)) / max(np.sum(r * m), 1e-300))
        pi = float(np.clip(r.mean(), 1e-6, 1 - 1e-6))
        if abs(new - alpha) <= 1e-9 * alpha:
            return new
        alpha = new
    return alpha


def _decide(stack, model, cal, alpha, tof, progress):
    """Pass 2: the evidence of every ray, summed over measurements.

    Returns
    -------
    ev, vis_sum : (L, S) float
        Summed evidence and visibility estimates.
    seen : (L, S) int
        Measurements that read the ray.
    isolated : (L, S) bool
        Alone in its gate in every measurement.
    signal : (L, S) float
        Expected lit counts in its gates, summed over the measurements.
    """
    times, weights, irf, gate_sigmas = model
    K, L, S = stack.n_measurements, stack.n_spots, stack.n_detectors
    bw, t0 = stack.bin_width, stack.t0
    dark, gains = cal["dark"], cal["gains"]
    ev = np.zeros((L, S))
    vis_sum = np.zeros((L, S))
    seen = np.zeros((L, S), np.int64)
    iso_all = np.ones((L, S), bool)
    signal = np.zeros((L, S))
    for k in progress_bar(range(K), desc="gating", show=progress, unit="meas"):
        on = stack.spots_on(k)
        lo, hi = cal["ranges"][k]
        m = len(on)
        if hi <= lo:
            continue
        llr, vis = np.zeros((m, S)), np.zeros((m, S))
        isolated = np.zeros((m, S), bool)
        block = cal["blocks"][k] if cal["blocks"][k] is not None else \
            np.asarray(stack.transients[k, :, lo:hi])
        amps = np.ascontiguousarray(alpha * weights[on] * gains[k])
        if tof:
            gate_evidence(block, np.ascontiguousarray(times[on]), amps, dark[k], irf,
                          gate_sigmas, t0 + lo * bw, bw, llr, vis, isolated)
        else:
            total = block.sum(axis=1, dtype=np.float64)[:, None]
            gate_evidence(total, np.full((m, S), 0.5), amps, dark[k] * (hi - lo),
                          _ONE_BIN, gate_sigmas, 0.0, 1.0, llr, vis, isolated)
        ev[on] += llr
        signal[on] += alpha * cal["ray_mass"][k] if tof else amps
        vis_sum[on] += np.nan_to_num(vis)
        seen[on] += 1
        iso_all[on] &= isolated
    return ev, vis_sum, seen, iso_all, signal
