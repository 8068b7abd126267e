"""Instrument-response primitives and the pulse kernels of the shadow operator ``P``.

The response is one float64 array ``irf`` (built by :func:`shadowcarve.response.kernel_table`):

- ``[sigma]``: the Gaussian IRF. A pulse at ``tau`` (seconds) puts into bin ``i``
  (``[t0 + i bw, t0 + (i + 1) bw)``) the mass ``Phi((t0 + (i+1) bw - tau) / sigma) -
  Phi((t0 + i bw - tau) / sigma)``, with ``Phi`` the standard normal CDF;
- ``[t_first, dt, C_0 = 0, ..., C_N = 1]``: a measured response, ``C`` its cumulative
  samples at delays ``t_first + j dt`` (linear in between); the mass in bin ``i`` is
  ``C(t0 + (i+1) bw - tau) - C(t0 + i bw - tau)``.

A window of ``g`` "sigmas" is ``tau +- g sigma`` for the Gaussian and, for a measured
response, the central interval that holds the same mass (``Phi(-g)`` left out on each side).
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
def irf_cdf(x, irf):
    """Cumulative response at delay ``x`` (seconds) of a measured table (``len > 1``)."""
    n = irf.shape[0] - 3            # samples
    u = (x - irf[0]) / irf[1]
    if u <= 0.0:
        return 0.0
    if u >= n:
        return 1.0
    j = int(math.floor(u))
    c0 = irf[2 + j]
    return c0 + (u - j) * (irf[3 + j] - c0)


@numba.njit(cache=True)
def irf_quantile(irf, p):
    """Delay (seconds) at which a measured table's cumulative response reaches ``p``."""
    n = irf.shape[0] - 3
    lo = 0
    hi = n                          # C[lo] <= p < C[hi] (bisection on the edges)
    if p <= 0.0:
        return irf[0]
    if p >= 1.0:
        return irf[0] + n * irf[1]
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if irf[2 + mid] <= p:
            lo = mid
        else:
            hi = mid
    step = irf[3 + lo] - irf[2 + lo]
    frac = (p - irf[2 + lo]) / step if step > 0.0 else 0.0
    return irf[0] + (lo + frac) * irf[1]


@numba.njit(cache=True)
def irf_extent(irf, g):
    """(lo, hi) delays (seconds) of a window of ``g`` sigmas (see the module notes)."""
    if irf.shape[0] == 1:
        return -g * irf[0], g * irf[0]
    q = phi(-g)
    return irf_quantile(irf, q), irf_quantile(irf, 1.0 - q)


@numba.njit(cache=True)
def irf_window(tau, irf, g, t0, bw, nb):
    """Bins ``a:b`` that overlap the window of ``g`` sigmas of a pulse at ``tau``, clipped
    to ``0:nb`` (b may be < a)."""
    if irf.shape[0] == 1:
        sigma = irf[0]
        a = int(math.floor((tau - g * sigma - t0) / bw))
        b = int(math.floor((tau + g * sigma - t0) / bw)) + 1
    else:
        lo, hi = irf_extent(irf, g)
        a = int(math.floor((tau + lo - t0) / bw))
        b = int(math.floor((tau + hi - t0) / bw)) + 1
    if a < 0:
        a = 0
    if b > nb:
        b = nb
    return a, b


@numba.njit(cache=True)
def edge_mass(tau, irf, t0, bw, i):
    """Response mass of a pulse at ``tau`` before the edge ``t0 + i bw`` of bin ``i``."""
    if irf.shape[0] == 1:
        return phi((t0 + i * bw - tau) / irf[0])
    return irf_cdf(t0 + i * bw - tau, irf)


@numba.njit(cache=True)
def window_mass(tau, irf, t0, bw, a, b):
    """Response mass of a pulse at ``tau`` over bins ``a:b`` (one bin: ``b = a + 1``):
    ``edge_mass(b) - edge_mass(a)``, so that bin by bin the edges can be reused."""
    return edge_mass(tau, irf, t0, bw, b) - edge_mass(tau, irf, t0, bw, a)


@numba.njit(parallel=True, cache=True)
def pulses_forward(offsets, taus, amps, irf, t0, bw, out):
    """out[s, :] += amps[r] * IRF_r for the rays r of detector s (CSR ``offsets``)."""
    S, nb = out.shape
    for s in numba.prange(S):
        for r in range(offsets[s], offsets[s + 1]):
            amp = amps[r]
            if amp == 0.0:
                continue
            a, b = irf_window(taus[r], irf, TAIL, t0, bw, nb)
            for i in range(a, b):
                out[s, i] += amp * window_mass(taus[r], irf, t0, bw, i, i + 1)


@numba.njit(parallel=True, cache=True)
def pulses_adjoint(ray_s, taus, weights, y, irf, t0, bw, out):
    """out[r] = w[r] * sum_i y[s(r), i] IRF_r(i): each ray's matched filter."""
    nb = y.shape[1]
    for r in numba.prange(taus.shape[0]):
        a, b = irf_window(taus[r], irf, TAIL, t0, bw, nb)
        s = ray_s[r]
        acc = 0.0
        for i in range(a, b):
            acc += float(y[s, i]) * window_mass(taus[r], irf, t0, bw, i, i + 1)
        out[r] = weights[r] * acc
