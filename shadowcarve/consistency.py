"""Does a stack's data fit its own geometry? Checks before any reconstruction.

A file can be valid field by field and still describe no two-bounce shadow capture: a
time axis stored backwards, a window that holds no arrival, spots on the detector wall.
Reconstructing such a stack gives a confident, wrong mesh. :func:`check_consistency`
refuses what would be meaningless (``InputError`` naming the field) and returns notes for
what is merely suspect (:func:`consistency_notes`: the same, the timing note apart);
:func:`shadowcarve.pipeline.reconstruct` runs them first.

The timing check reads a few measurements: in each, the transients with a clear pulse
(its counts well above the transient's own dark level) give a measured arrival (the
centroid of the counts above the dark level) and the geometry a predicted one (the
direct path of the spots on). On a real capture the two rise together across the
detector wall (correlation near +1), offset by any sync delay; a reversed time axis makes
them fall together (near -1).
"""

import numpy as np

from .errors import InputError
from .geometry import SPEED_OF_LIGHT, path_times, radiance_weights
from .response import kernel_table, response_fwhm

__all__ = ["check_consistency", "consistency_notes", "check_setup", "check_window",
           "check_response", "arrival_agreement",
           "MAX_WINDOW_MISS", "PLANE_TOLERANCE", "RESPONSE_WIDTH_RATIO"]

#: a window that misses every possible arrival by more than this (seconds) is refused:
#: no sync delay of a lab setup explains it (coordinates in millimetres, times in ps)
MAX_WINDOW_MISS = 1e-8

#: spots nearer than this (metres) to the plane of the detector points lie on that wall
PLANE_TOLERANCE = 1e-2

#: transients read for the timing check (spread over the measurements)
TIMING_MEASUREMENTS = 8

#: the least number of transients with a clear pulse for the timing check to judge
MIN_PULSES = 20


def check_setup(geometry):
    """Refuse a setup whose segments no hidden object can block: every spot on the
    plane of the detector points. Returns notes (some spots on it).

    Parameters
    ----------
    geometry : Geometry

    Returns
    -------
    notes : list of str
    """
    dp = geometry.detector_points
    if len(dp) < 3:
        return []
    centre = dp.mean(axis=0)
    _, sv, vt = np.linalg.svd(dp - centre, full_matrices=False)
    if sv[1] <= 1e-9 * max(sv[0], 1e-300) or sv[2] > 1e-6 * sv[0]:
        return []                        # the detector points span no single plane
    normal = vt[2]
    dist = np.abs((geometry.laser_points - centre) @ normal)
    on = np.flatnonzero(dist < PLANE_TOLERANCE)
    if on.size == len(dist):
        raise InputError("laser_points", f"every laser spot lies on the plane of the "
                                         f"detector points (within "
                                         f"{PLANE_TOLERANCE * 100:g} cm): the segments run "
                                         f"along that wall and no hidden object can block "
                                         f"them; two-bounce imaging needs the spots on the "
                                         f"facing wall")
    if on.size:
        return [f"{on.size} laser spot(s) (first {on[:5].tolist()}) lie on the plane of the "
                f"detector points: their segments run along that wall and carry no shadow"]
    return []


#: a measured response's FWHM more than this many times the stack's ``irf_fwhm`` (or
#: less than its inverse) is noted
RESPONSE_WIDTH_RATIO = 2.0


def check_response(stack):
    """A note where the stack's measured response (its own or one given) is far wider
    or narrower than its ``irf_fwhm``: more than :data:`RESPONSE_WIDTH_RATIO` times, or
    less than its inverse. The pulses, gates and fits follow the response, so one
    measured with another instrument or bin width, or written in other units, misplaces
    every decision without an error (and a wide one makes gating slow).

    Parameters
    ----------
    stack : TransientStack

    Returns
    -------
    notes : list of str
    """
    if stack.response is None:
        return []
    fwhm = response_fwhm(kernel_table(None, stack.response))[0]
    ratio = fwhm / stack.irf_fwhm
    if 1.0 / RESPONSE_WIDTH_RATIO <= ratio <= RESPONSE_WIDTH_RATIO:
        return []
    return [f"the instrument response's FWHM ({fwhm * 1e12:.0f} ps) is {ratio:.2g} times the "
            f"stack's irf_fwhm ({stack.irf_fwhm * 1e12:.0f} ps): the pulses and gates follow "
            f"the response; check that it was measured with this instrument, in seconds"]


def check_window(stack):
    """Refuse a time window that misses every possible arrival by more than
    :data:`MAX_WINDOW_MISS`; returns notes (it misses them by less: a sync delay, which
    calibration may recover, or part of the arrivals outside the window).

    Parameters
    ----------
    stack : TransientStack

    Returns
    -------
    notes : list of str
    """
    times = path_times(stack.geometry)
    first, last = float(times.min()), float(times.max())
    t0, t_end = stack.t0, stack.t_end
    miss = max(first - t_end, t0 - last, 0.0)
    span = (f"the window {t0 * 1e9:.4g}-{t_end * 1e9:.4g} ns, the direct paths "
            f"{first * 1e9:.4g}-{last * 1e9:.4g} ns")
    if miss > MAX_WINDOW_MISS:
        where = "ends before the first" if first > t_end else "starts after the last"
        path = first * SPEED_OF_LIGHT
        raise InputError("t0", f"the time window {where} possible arrival by "
                               f"{miss * 1e9:.4g} ns ({span}; the shortest path is "
                               f"{path:.4g} m): are t0 and bin_width in seconds, the "
                               f"coordinates in metres?")
    if miss > 0:
        return [f"no direct path arrives inside the time window ({span}): t0 is off by "
                f"at least {miss * 1e9:.3g} ns (a sync delay?)"]
    outside = float(np.mean((times < t0) | (times >= t_end)))
    if outside > 0.01:
        return [f"{100 * outside:.1f} % of the direct paths arrive outside the time window "
                f"({span}): their rays cannot be decided"]
    return []


def arrival_agreement(stack, n_measurements=TIMING_MEASUREMENTS):
    """Measured against predicted arrival times of the transients with a clear pulse.

    Parameters
    ----------
    stack : TransientStack
    n_measurements : int
        Measurements read, spread over the stack.

    Returns
    -------
    agreement : dict
        ``pulses`` (transients used), ``correlation`` (Pearson, measured against
        predicted; None when fewer than :data:`MIN_PULSES` or no spread to judge),
        ``offset_s`` (median measured minus predicted, seconds, or None). A measured
        arrival is the centroid of a transient's counts above its dark level (with one
        spot on, within three FWHM of its brightest bin, less the same centroid of the
        stack's measured response where it has one: a SPAD's tail moves the counts'
        centroid later); several spots on, of all of them, against the mean of their
        arrivals weighted by their light.
    """
    times = path_times(stack.geometry)
    weights = radiance_weights(stack.geometry)
    K, bw = stack.n_measurements, stack.bin_width
    centres = stack.t0 + bw * (np.arange(stack.n_bins) + 0.5)
    reach = _reach(stack)
    own = _response_centroid(stack.response, reach)
    measured, predicted = [], []
    for k in np.unique(np.linspace(0, K - 1, min(K, n_measurements)).round().astype(int)):
        on = stack.spots_on(k)
        x = np.asarray(stack.measurement(k), np.float64)
        dark = np.median(x, axis=1, keepdims=True)
        excess = x - dark
        excess[excess < 3.0 * np.sqrt(dark) + 1.0] = 0.0      # the pulse, not dark noise
        if len(on) == 1:      # one pulse: its counts about its brightest bin only (dark
            # counts far from it, a tail after it, pull the centroid towards the
            # window's middle or later)
            peak = np.argmax(excess, axis=1)[:, None]
            excess[np.abs(np.arange(stack.n_bins)[None, :] - peak) > reach] = 0.0
        total = excess.sum(axis=1)
        pulse = total >= 20.0
        if not pulse.any():
            continue
        measured.append(excess[pulse] @ centres / total[pulse] - (own if len(on) == 1
                                                                  else 0.0))
        w = weights[on][:, pulse]
        predicted.append((times[on][:, pulse] * w).sum(axis=0) / w.sum(axis=0))
    out = {"pulses": int(sum(len(m) for m in measured)), "correlation": None,
           "offset_s": None}
    if out["pulses"] < MIN_PULSES:
        return out
    m, p = np.concatenate(measured), np.concatenate(predicted)
    out["offset_s"] = float(np.median(m - p))
    if np.std(p) > 2.0 * bw and np.std(m) > 0:
        out["correlation"] = float(np.corrcoef(m, p)[0, 1])
    return out


def _reach(stack):
    """Bins either side of a transient's brightest bin that its arrival's centroid takes:
    three FWHM of the response."""
    return int(np.ceil(3.0 * stack.irf_fwhm / stack.bin_width))


def _response_centroid(response, reach):
    """Delay after the arrival (seconds) of a measured response's centroid within
    ``reach`` of its own brightest sample, as :func:`arrival_agreement` takes the
    counts' (0 for the Gaussian: symmetric)."""
    if response is None:
        return 0.0
    s = response.samples
    centres = response.t_first + response.bin_width * (np.arange(s.size) + 0.5)
    near = np.abs(np.arange(s.size) - np.argmax(s)) <= reach
    return float(s[near] @ centres[near] / s[near].sum())


def check_consistency(stack):
    """Refuse a stack whose data cannot come from its own geometry; notes for the suspect.

    Refused (``InputError``): every spot on the detector wall (:func:`check_setup`), a
    window far from every arrival (:func:`check_window`), a time axis stored backwards
    (measured arrivals falling where the geometry's rise: correlation below -0.5).

    Parameters
    ----------
    stack : TransientStack

    Returns
    -------
    notes : list of str
    """
    notes, timing = consistency_notes(stack)
    return notes + ([timing] if timing else [])


def consistency_notes(stack):
    """:func:`check_consistency`'s refusals and notes, the timing note apart.

    Parameters
    ----------
    stack : TransientStack

    Returns
    -------
    notes : list of str
    timing : str or None
        The pulses' median offset from the geometry's arrivals (a sync delay), where it
        is over the IRF's width; to leave out where a self-calibration has measured the
        delay from fitted pulses (its estimate is the one to report: this one is the
        counts' centroids).
    """
    notes = check_setup(stack.geometry) + check_window(stack) + check_response(stack)
    agree = arrival_agreement(stack)
    r = agree["correlation"]
    if r is not None and r < -0.5:
        raise InputError("transients", f"the pulses arrive earlier where the geometry puts "
                                       f"them later (correlation {r:.2f} over "
                                       f"{agree['pulses']} transients): the time axis looks "
                                       f"reversed (bin 0 should be the earliest time, t0)")
    offset, irf, timing = agree["offset_s"], stack.irf_fwhm, None
    if r is not None and r >= 0.5 and abs(offset) > max(irf, 4 * stack.bin_width):
        timing = (f"the pulses arrive {offset * 1e12:+.0f} ps from where the geometry puts "
                  f"them (median over {agree['pulses']} transients; the IRF is "
                  f"{irf * 1e12:.0f} ps wide): a sync delay, or t0 off by that much")
    if r is not None and r < 0.5:
        notes.append(f"the pulses' arrival times follow the geometry poorly (correlation "
                     f"{r:.2f} over {agree['pulses']} transients): check the spots' and "
                     f"detector points' coordinates and the time axis")
    return notes, timing
