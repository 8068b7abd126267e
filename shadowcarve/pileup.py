"""Pile-up: the Coates correction of first-photon histograms.

A SPAD in TCSPC mode records at most the first photon of each laser cycle, so bright
returns "pile up" early: after a bright bin fewer cycles are left to record anything. With
``N`` cycles per histogram and ``h_i`` first photons in bin ``i`` (bins from the start of
the cycle window), the cycles still waiting in bin ``i`` are ``N_i = N - sum_{j<i} h_j``
and the per-cycle detection probability there is ``p_i = h_i / N_i``; the photons per cycle
are ``lambda_i = -log(1 - p_i)`` (Coates 1968, the maximum-likelihood estimate) and the
un-piled histogram is ``N lambda_i``, the Poisson counts an ideal detector would record.

Where ``p_i`` is near 1 (most remaining cycles fire in one bin), little is left to measure
after it and the estimate is unstable: :func:`coates` warns (:class:`PileupWarning`) when
the largest ``p_i`` exceeds :data:`MAX_DETECTION` or a bin has no cycles left; such ``p_i``
are clipped to ``1 - 0.5 / N_i`` so that the result stays finite.
"""

import warnings

import numpy as np

from .errors import InputError

__all__ = ["PileupWarning", "MAX_DETECTION", "coates", "pileup_histogram", "correct_pileup"]

#: Per-cycle detection probability above which the correction is called unreliable.
MAX_DETECTION = 0.95


class PileupWarning(UserWarning):
    """The detection probability per cycle is too high for a reliable correction."""


def _detection(h, n):
    """Per-cycle detection probabilities ``p`` and cycles left ``N_i`` (both (..., T))."""
    remaining = n - (np.cumsum(h, axis=-1) - h)
    with np.errstate(divide="ignore", invalid="ignore"):
        p = np.where(remaining > 0, h / remaining, np.where(h > 0, 1.0, 0.0))
    return p, remaining


def _warn(worst, exhausted, n, stacklevel):
    if worst > MAX_DETECTION or exhausted:
        more = "; a histogram records more photons than cycles" if exhausted else ""
        warnings.warn(f"pile-up: per-cycle detection probability up to {worst:.3f} (above "
                      f"{MAX_DETECTION}){more}: the Coates correction is unreliable there "
                      f"(lower the flux, or check laser_cycles = {int(n)})", PileupWarning,
                      stacklevel=stacklevel + 1)


def _check_cycles(cycles):
    n = float(cycles)
    if not (np.isfinite(n) and n >= 1):
        raise InputError("laser_cycles", f"expected an integer >= 1, found {cycles!r}")
    return n


def coates(counts, cycles, warn=True):
    """Un-piled histograms from first-photon histograms (see the module notes).

    Parameters
    ----------
    counts : (..., T) int or float
        First-photon counts per bin; bin 0 is the start of the cycle window.
    cycles : int
        Laser cycles per histogram, ``N``.
    warn : bool
        Warn (:class:`PileupWarning`) where the correction is unreliable.

    Returns
    -------
    corrected : (..., T) float64
        ``N lambda_i``: expected photons per bin over the ``N`` cycles without pile-up.
    """
    h = np.asarray(counts, np.float64)
    n = _check_cycles(cycles)
    if h.ndim < 1 or h.shape[-1] < 1:
        raise InputError("counts", f"expected (..., T) counts, found shape {h.shape}")
    p, remaining = _detection(h, n)
    if warn:
        _warn(float(p.max()), bool(np.any(remaining < h)), n, 2)
    p = np.minimum(p, 1.0 - 0.5 / np.maximum(remaining, 1.0))
    return -n * np.log1p(-p)


def pileup_histogram(rates, cycles, rng):
    """A first-photon histogram drawn from expected un-piled counts (simulation, tests).

    Parameters
    ----------
    rates : (..., T) float
        Expected photons per bin over all cycles without pile-up (``N lambda_i``).
    cycles : int
    rng : numpy.random.Generator

    Returns
    -------
    counts : (..., T) int64
        First photons per bin: each cycle records the first bin with a photon, if any.
    """
    lam = np.asarray(rates, np.float64) / float(cycles)
    if np.any(lam < 0) or not np.all(np.isfinite(lam)):
        raise InputError("rates", "expected finite expected counts >= 0")
    survive = np.exp(-(np.cumsum(lam, axis=-1) - lam))
    probs = survive * -np.expm1(-lam)
    flat = probs.reshape(-1, probs.shape[-1])
    out = np.empty(flat.shape, np.int64)
    for r, pr in enumerate(flat):
        pv = np.append(pr, max(1.0 - pr.sum(), 0.0))
        out[r] = rng.multinomial(int(cycles), pv / pv.sum())[:-1]
    return out.reshape(probs.shape)


def correct_pileup(stack):
    """The stack with Coates-corrected float64 counts where it records ``laser_cycles``
    (then ``laser_cycles`` is None in the result); otherwise the stack itself.

    The corrected counts are held in memory. One :class:`PileupWarning` for the whole
    stack where the correction is unreliable.
    """
    cycles = getattr(stack, "laser_cycles", None)
    if cycles is None:
        return stack
    n = _check_cycles(cycles)
    corrected = np.empty((stack.n_measurements, stack.n_detectors, stack.n_bins))
    worst, exhausted = 0.0, False
    for k in range(stack.n_measurements):
        h = np.asarray(stack.measurement(k), np.float64)
        p, remaining = _detection(h, n)
        worst, exhausted = max(worst, float(p.max())), exhausted or bool(np.any(remaining < h))
        corrected[k] = coates(h, n, warn=False)
    _warn(worst, exhausted, n, 2)
    return stack.with_transients(corrected, laser_cycles=None)
