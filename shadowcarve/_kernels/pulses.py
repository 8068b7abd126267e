"""Gaussian IRF primitives and the pulse kernels of the shadow operator ``P``.

A pulse at ``tau`` (seconds) with IRF standard deviation ``sigma`` puts into bin ``i``
(``[t0 + i bw, t0 + (i + 1) bw)``) the mass ``Phi((t0 + (i+1) bw - tau) / sigma) -
Phi((t0 + i bw - tau) / sigma)``, with ``Phi`` the standard normal CDF.
"""

import math

import numba

from ..geometry import IRF_TAIL

#: Half-width, in IRF standard deviations, over which the operator's pulses are
#: integrated (the mass outside is 2e-9).
TAIL = IRF_TAIL


@numba.njit(cache=True)
def phi(x):
    """The standard normal CDF."""
    return 0.5 * math.erfc(-x * 0.7071067811865476)


@numba.njit(cache=True)
def irf_window(tau, sigma, g, t0, bw, nb):
    """Bins ``a:b`` that overlap ``tau +- g sigma``, clipped to ``0:nb`` (b may be < a)."""
    a = int(math.floor((tau - g * sigma - t0) / bw))
    b = int(math.floor((tau + g * sigma - t0) / bw)) + 1
    if a < 0:
        a = 0
    if b > nb:
        b = nb
    return a, b


@numba.njit(cache=True)
def window_mass(tau, sigma, t0, bw, a, b):
    """IRF mass of a pulse at ``tau`` over bins ``a:b`` (one bin: ``b = a + 1``)."""
    return phi((t0 + b * bw - tau) / sigma) - phi((t0 + a * bw - tau) / sigma)


@numba.njit(parallel=True, cache=True)
def pulses_forward(offsets, taus, amps, sigma, t0, bw, out):
    """out[s, :] += amps[r] * IRF_r for the rays r of detector s (CSR ``offsets``)."""
    S, nb = out.shape
    for s in numba.prange(S):
        for r in range(offsets[s], offsets[s + 1]):
            amp = amps[r]
            if amp == 0.0:
                continue
            a, b = irf_window(taus[r], sigma, TAIL, t0, bw, nb)
            for i in range(a, b):
                out[s, i] += amp * window_mass(taus[r], sigma, t0, bw, i, i + 1)


@numba.njit(parallel=True, cache=True)
def pulses_adjoint(ray_s, taus, weights, y, sigma, t0, bw, out):
    """out[r] = w[r] * sum_i y[s(r), i] IRF_r(i): each ray's matched filter."""
    nb = y.shape[1]
    for r in numba.prange(taus.shape[0]):
        a, b = irf_window(taus[r], sigma, TAIL, t0, bw, nb)
        s = ray_s[r]
        acc = 0.0
        for i in range(a, b):
            acc += float(y[s, i]) * window_mass(taus[r], sigma, t0, bw, i, i + 1)
        out[r] = weights[r] * acc
