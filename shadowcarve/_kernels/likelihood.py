"""Numba kernels of the transient likelihood (:mod:`shadowcarve.likelihood`).

Private to the package: :mod:`shadowcarve.likelihood` checks shapes and values and calls
these by their public names. Every kernel is cached (``cache=True``).

- :func:`ray_depths` / :func:`spread_depths`: ``D x`` and ``D^T v`` with ``D`` the
  ray-voxel path matrix in voxel lengths over the voxels the exact DDA of
  :mod:`shadowcarve.voxels` says a segment crosses (:func:`path_weight`: the chord of the
  ball at the voxel centre, or the length inside the cube);
- :func:`path_bounds` / :func:`path_matrix` / :func:`compact_paths` /
  :func:`path_depths` / :func:`path_spread`: the same ``D`` stored (its non-zero entries
  by rays, from one traversal into room for each ray's bound, packed after) and its
  products, for a model that evaluates many times; :func:`paths_on` its entries at some
  voxels, renumbered; :func:`tv_free_terms` the prior at those voxels alone;
- :func:`tv_terms`: the smoothed total variation and its gradient in one pass;
- :func:`window_layout` / :func:`fill_pulses`: the bins each transient reads (the union
  of its rays' windows) and each ray's pulse on its window;
- :func:`poisson_terms`: expected counts, Poisson negative log-likelihood and its
  gradients with respect to every ray's transmittance and to alpha, per transient
  (:func:`saturated_terms`: the data's own part of the deviance);
- :func:`unit_rates` / :func:`alpha_slope`: the expected counts per unit alpha of fixed
  transmittances and the NLL's slope in log alpha, one pass over the bins per alpha;
- :func:`transient_flags`, :func:`gather_windows`, :func:`add_pulses`,
  :func:`pulses_on_bins`: bookkeeping of the read bins (a crop's rays and background,
  the pulses of the rays that miss the grid).
"""

import math

import numba
import numpy as np

from .pulses import TAIL, irf_window, window_mass
from .traversal import axis_setup, center_distance2, clip_box, ray_voxels

__all__ = ["ray_depths", "spread_depths", "path_matrix", "path_depths", "path_spread",
           "tv_terms", "window_layout", "fill_pulses", "poisson_terms", "saturated_terms",
           "unit_rates", "alpha_slope", "transient_flags", "gather_windows", "add_pulses",
           "pulses_on_bins", "ray_zscores", "path_bounds", "compact_paths", "paths_on",
           "tv_free_terms"]


@numba.njit(cache=True, inline="always")
def path_weight(p0, p1, ijk, t0, t1, origin, h, radius, length):
    """Weight of a voxel a segment crosses, in voxel lengths: the chord of the ball of
    ``radius`` (voxels) at the voxel centre, or the length inside the cube when
    ``radius <= 0`` (``length``: the segment's length / h)."""
    if radius <= 0.0:
        return (t1 - t0) * length
    d2 = center_distance2(p0, p1, ijk[0], ijk[1], ijk[2], origin, h) / (h * h)
    e = radius * radius - d2
    return 2.0 * math.sqrt(e) if e > 0.0 else 0.0


@numba.njit(cache=True)
def seg_length(starts, ends, r, h):
    d0 = ends[r, 0] - starts[r, 0]
    d1 = ends[r, 1] - starts[r, 1]
    d2 = ends[r, 2] - starts[r, 2]
    return math.sqrt(d0 * d0 + d1 * d1 + d2 * d2) / h


@numba.njit(cache=True)
def traversal_buffers(nx, ny, nz):
    """Scratch arrays of :func:`shadowcarve.voxels.ray_voxels` for one thread."""
    m = nx + ny + nz + 3
    return (np.empty(m, np.int64), np.empty((m, 3), np.int64), np.empty(m),
            np.empty(m))


@numba.njit(parallel=True, cache=True)
def ray_depths(starts, ends, origin, h, nx, ny, nz, radius, x, out):
    """out[r] = sum over the voxels v ray r crosses of x[v] * path_weight(r, v)."""
    for r in numba.prange(starts.shape[0]):
        bi, bijk, b0, b1 = traversal_buffers(nx, ny, nz)
        n = ray_voxels(starts[r], ends[r], origin, h, nx, ny, nz, bi, bijk, b0, b1)
        length = seg_length(starts, ends, r, h)
        acc = 0.0
        for q in range(n):
            xv = x[bi[q]]
            if xv != 0.0:
                acc += xv * path_weight(starts[r], ends[r], bijk[q], b0[q], b1[q], origin,
                                        h, radius, length)
        out[r] = acc


@numba.njit(parallel=True, cache=True)
def spread_depths(starts, ends, origin, h, nx, ny, nz, radius, values, out):
    """out[c, v] += values[r] * path_weight(r, v) (rows c: one per thread, each holding
    a contiguous share of the rays)."""
    share = (starts.shape[0] + out.shape[0] - 1) // out.shape[0]
    for c in numba.prange(out.shape[0]):
        bi, bijk, b0, b1 = traversal_buffers(nx, ny, nz)
        for r in range(c * share, min((c + 1) * share, starts.shape[0])):
            val = values[r]
            if val == 0.0:
                continue
            n = ray_voxels(starts[r], ends[r], origin, h, nx, ny, nz, bi, bijk, b0, b1)
            length = seg_length(starts, ends, r, h)
            for q in range(n):
                out[c, bi[q]] += val * path_weight(starts[r], ends[r], bijk[q], b0[q],
                                                   b1[q], origin, h, radius, length)


@numba.njit(parallel=True, cache=True)
def path_bounds(starts, ends, origin, h, nx, ny, nz, out):
    """``out[r]``: at most the entries ray ``r`` has in :func:`path_matrix`, from the
    voxels of its clipped ends alone (the DDA steps once per boundary it crosses: the
    index differences + 1, and one to spare per axis for rounding), at most
    ``nx + ny + nz + 3`` (the traversal's own cap)."""
    cap = nx + ny + nz + 3
    for r in numba.prange(starts.shape[0]):
        x0, y0, z0 = starts[r, 0], starts[r, 1], starts[r, 2]
        dx, dy, dz = ends[r, 0] - x0, ends[r, 1] - y0, ends[r, 2] - z0
        ox, oy, oz = origin[0], origin[1], origin[2]
        ta, tb = clip_box(x0, y0, z0, dx, dy, dz, ox, oy, oz, ox + nx * h, oy + ny * h,
                          oz + nz * h)
        if ta >= tb:
            out[r] = 0
            continue
        n = 4
        for p, d, o, m in ((x0, dx, ox, nx), (y0, dy, oy, ny), (z0, dz, oz, nz)):
            a = axis_setup(p, d, o, h, m, ta)[0]
            b = axis_setup(p, d, o, h, m, tb)[0]
            n += abs(b - a) + 1
        out[r] = min(n, cap)


@numba.njit(parallel=True, cache=True)
def path_matrix(starts, ends, origin, h, nx, ny, nz, radius, chunks, first, caps, index,
                weight, counts, overflow):
    """The non-zero entries of ``D`` by rays, from the same traversal and weights as
    :func:`ray_depths`, in the order each ray crosses its voxels (parallel over ``chunks``
    shares of the rays): ray ``r``'s ``index`` and ``weight`` from ``first[r]`` on, at
    most ``caps[r]`` of them (:func:`path_bounds`, or the counts themselves), their
    number in ``counts[r]``; ``overflow[c]`` 1 where a ray of share ``c`` had more (then
    the entries are not to be used). With ``index`` empty, only the counts."""
    R = starts.shape[0]
    share = (R + chunks - 1) // chunks
    write = index.shape[0] > 0
    for c in numba.prange(chunks):
        bi, bijk, b0, b1 = traversal_buffers(nx, ny, nz)
        for r in range(c * share, min((c + 1) * share, R)):
            n = ray_voxels(starts[r], ends[r], origin, h, nx, ny, nz, bi, bijk, b0, b1)
            length = seg_length(starts, ends, r, h)
            m = 0
            for q in range(n):
                w = path_weight(starts[r], ends[r], bijk[q], b0[q], b1[q], origin, h,
                                radius, length)
                if w == 0.0:
                    continue
                if write:
                    if m == caps[r]:
                        overflow[c] = 1
                        break
                    index[first[r] + m] = bi[q]
                    weight[first[r] + m] = w
                m += 1
            counts[r] = m


@numba.njit(parallel=True, cache=True)
def compact_paths(first, counts, index, weight, offsets, out_index, out_weight):
    """The entries ``index[first[r]:first[r] + counts[r]]`` (and ``weight``) of every
    ray, one after another (``offsets``: their cumulative counts)."""
    for r in numba.prange(first.shape[0]):
        o = offsets[r]
        for j in range(counts[r]):
            out_index[o + j] = index[first[r] + j]
            out_weight[o + j] = weight[first[r] + j]


@numba.njit(parallel=True, cache=True)
def paths_on(offsets, index, weight, place, counts_only, out_offsets, out_index,
             out_weight):
    """The entries of stored paths (CSR by rays) at the voxels with ``place[v] >= 0``,
    their index replaced by that place, in the same order: first the counts per ray
    (``out_offsets[r + 1]``, ``counts_only``), then (``out_offsets`` cumulative) the
    entries (parallel over rays)."""
    R = offsets.shape[0] - 1
    for r in numba.prange(R):
        m = 0
        o = 0 if counts_only else out_offsets[r]
        for j in range(offsets[r], offsets[r + 1]):
            q = place[index[j]]
            if q < 0:
                continue
            if not counts_only:
                out_index[o + m] = q
                out_weight[o + m] = weight[j]
            m += 1
        if counts_only:
            out_offsets[r + 1] = m


@numba.njit(parallel=True, cache=True)
def path_depths(offsets, index, weight, x, out):
    """out[r] = sum_j x[index[j]] * weight[j] over ray r's entries (:func:`ray_depths`)."""
    for r in numba.prange(out.shape[0]):
        acc = 0.0
        for j in range(offsets[r], offsets[r + 1]):
            acc += x[index[j]] * weight[j]
        out[r] = acc


@numba.njit(parallel=True, cache=True)
def path_spread(offsets, index, weight, values, out):
    """out[c, index[j]] += values[r] * weight[j] (rows c: one per thread, each holding a
    contiguous share of the rays, as :func:`spread_depths`)."""
    R = offsets.shape[0] - 1
    share = (R + out.shape[0] - 1) // out.shape[0]
    for c in numba.prange(out.shape[0]):
        for r in range(c * share, min((c + 1) * share, R)):
            val = values[r]
            if val == 0.0:
                continue
            for j in range(offsets[r], offsets[r + 1]):
                out[c, index[j]] += val * weight[j]


@numba.njit(parallel=True, cache=True)
def tv_free_terms(p, lower, upper, eps, empty_lo, empty_hi, grad):
    """:func:`tv_terms` of a volume that is 0 but at some voxels, from those alone:
    ``p`` (n,) their values, ``lower`` / ``upper`` (n, 3) their neighbour along each axis
    (its position in ``p``; -1 a voxel at 0 inside the volume, -2 beyond its face: a
    pair where ``empty_lo[a]`` / ``empty_hi[a]``). Every pair that holds one of them
    counts once (pairs of two voxels at 0 add 0); ``grad`` (n,) the gradient at them."""
    n = p.shape[0]
    e2 = eps * eps
    total = 0.0
    for u in numba.prange(n):
        v = p[u]
        g = 0.0
        acc = 0.0
        for a in range(3):
            lo = lower[u, a]
            if lo >= -1 or empty_lo[a]:         # the pair with the lower neighbour
                d = v - (p[lo] if lo >= 0 else 0.0)
                r = math.sqrt(d * d + e2)
                acc += r - eps
                g += d / r
            hi = upper[u, a]
            if hi >= 0:                         # counted at that neighbour
                d = p[hi] - v
                g -= d / math.sqrt(d * d + e2)
            elif hi == -1 or empty_hi[a]:       # its pair counts here
                r = math.sqrt(v * v + e2)
                acc += r - eps
                g += v / r
        grad[u] = g
        total += acc
    return total


@numba.njit(parallel=True, cache=True)
def tv_terms(p, eps, empty_lo, empty_hi, grad):
    """Smoothed TV ``sum (sqrt(d^2 + eps^2) - eps)`` over the 6-neighbour pairs of ``p``
    (nx, ny, nz) and, where ``empty_lo[a]`` / ``empty_hi[a]``, over the pairs with a
    voxel of p = 0 beyond the lower / upper face along axis a; ``grad`` (nx, ny, nz) its
    gradient. Returns the value (parallel over x-slices, no temporaries)."""
    nx, ny, nz = p.shape
    e2 = eps * eps
    total = 0.0
    for i in numba.prange(nx):
        acc = 0.0
        for j in range(ny):
            for k in range(nz):
                v = p[i, j, k]
                g = 0.0
                for a in range(3):
                    n_a = nx if a == 0 else (ny if a == 1 else nz)
                    c = i if a == 0 else (j if a == 1 else k)
                    if c > 0:       # the pair with the lower neighbour (counted here)
                        u = p[i - 1, j, k] if a == 0 else (p[i, j - 1, k] if a == 1
                                                           else p[i, j, k - 1])
                        d = v - u
                        r = math.sqrt(d * d + e2)
                        acc += r - eps
                        g += d / r
                    elif empty_lo[a]:
                        r = math.sqrt(v * v + e2)
                        acc += r - eps
                        g += v / r
                    if c < n_a - 1:  # the pair with the upper neighbour (counted there)
                        w = p[i + 1, j, k] if a == 0 else (p[i, j + 1, k] if a == 1
                                                           else p[i, j, k + 1])
                        d = w - v
                        g -= d / math.sqrt(d * d + e2)
                    elif empty_hi[a]:
                        r = math.sqrt(v * v + e2)
                        acc += r - eps
                        g += v / r
                grad[i, j, k] = g
        total += acc
    return total


@numba.njit(cache=True)
def _window(tau, lo, hi, t0, bw, nb):
    a = int(math.floor((tau + lo - t0) / bw))
    b = int(math.floor((tau + hi - t0) / bw)) + 1
    return max(a, 0), max(min(b, nb), max(a, 0))


@numba.njit(cache=True)
def window_layout(offsets, taus, lo, hi, t0, bw, nb, counts_only, bin_offsets, bins,
                  ray_pos, ray_len):
    """Union of the rays' windows ``[tau + lo, tau + hi]`` of each transient (flat, CSR).

    offsets : (Q + 1,) rays of transient q are ``offsets[q]:offsets[q + 1]``.
    counts_only : first pass: ``bin_offsets[q + 1]`` = number of bins of q.
    Second pass (``bin_offsets`` cumulative): ``bins`` (flat bin indices of each
    transient, ascending), ``ray_pos[r]`` (position of ray r's first bin in ``bins``)
    and ``ray_len[r]``.
    """
    for q in range(offsets.shape[0] - 1):
        r0, r1 = offsets[q], offsets[q + 1]
        mark = np.zeros(nb, np.bool_)
        for r in range(r0, r1):
            a, b = _window(taus[r], lo, hi, t0, bw, nb)
            for i in range(a, b):
                mark[i] = True
        if counts_only:
            bin_offsets[q + 1] = np.count_nonzero(mark)
            continue
        pos = np.full(nb, -1, np.int64)
        p = bin_offsets[q]
        for i in range(nb):
            if mark[i]:
                bins[p] = i
                pos[i] = p
                p += 1
        for r in range(r0, r1):
            a, b = _window(taus[r], lo, hi, t0, bw, nb)
            ray_pos[r] = pos[a] if b > a else bin_offsets[q]
            ray_len[r] = b - a


@numba.njit(parallel=True, cache=True)
def fill_pulses(bins, ray_pos, ray_len, pulse_offsets, taus, irf, t0, bw, out):
    """out[pulse_offsets[r] + j]: the response mass of ray r in its j-th window bin
    (``irf``: the kernel table, Gaussian or measured)."""
    for r in numba.prange(taus.shape[0]):
        p = pulse_offsets[r]
        for j in range(ray_len[r]):
            i = bins[ray_pos[r] + j]
            out[p + j] = window_mass(taus[r], irf, t0, bw, i, i + 1)


@numba.njit(parallel=True, cache=True)
def poisson_terms(bin_offsets, counts, background, has_background, dark, ray_offsets,
                  ray_pos, ray_len, pulse_offsets, pulses, unit_amps, alpha, trans,
                  saturated, max_bins, previous, mu, nll, grad_t, grad_alpha, deviance):
    """Expected counts and Poisson terms of every transient q (parallel over shares of q).

    ``mu = dark + alpha * background + sum_r (alpha * unit_amps[r]) * trans[r] * pulse_r``
    on q's read bins (floored at 1e-12; ``background`` read only where
    ``has_background[q]``); ``nll[q] = sum mu - n log mu``; ``grad_t[r] = d nll /
    d trans[r]``; ``grad_alpha[q] = sum (1 - n / mu) (mu - dark)`` (the derivative with
    respect to log alpha); ``deviance[q] = 2 sum (mu - n + n log(n / mu)) = 2 (nll[q] +
    saturated[q])`` with ``saturated[q] = sum n log n - n`` (one logarithm per bin).
    Each transient's counts are built in a scratch of ``max_bins`` (its most bins) and
    copied to ``mu`` (B,) only when ``mu`` is not empty. ``previous`` (R,), when not
    empty: the transmittances the outputs hold the terms of (at this alpha); the
    transients none of whose rays' transmittance differs keep them.
    """
    Q = bin_offsets.shape[0] - 1
    store = mu.shape[0] > 0
    reuse = previous.shape[0] > 0
    shares = min(Q, 256)
    for c in numba.prange(shares):
        w = np.empty(max(max_bins, 1))
        resid = np.empty(max(max_bins, 1))      # 1 - n / mu of each bin
        for q in range(c * Q // shares, (c + 1) * Q // shares):
            if reuse:
                same = True
                for r in range(ray_offsets[q], ray_offsets[q + 1]):
                    if trans[r] != previous[r]:
                        same = False
                        break
                if same:
                    continue
            a, b = bin_offsets[q], bin_offsets[q + 1]
            d = dark[q]
            if has_background[q]:
                for i in range(b - a):
                    w[i] = d + alpha * background[a + i]
            else:
                for i in range(b - a):
                    w[i] = d
            for r in range(ray_offsets[q], ray_offsets[q + 1]):
                s = (alpha * unit_amps[r]) * trans[r]
                if s == 0.0:
                    continue
                p0 = pulse_offsets[r]
                b0 = ray_pos[r] - a
                for j in range(ray_len[r]):
                    w[b0 + j] += s * pulses[p0 + j]
            f = 0.0
            ga = 0.0
            for i in range(b - a):
                m = w[i]
                if m < 1e-12:
                    m = 1e-12
                    w[i] = m
                n = counts[a + i]
                f += m
                if n > 0.0:
                    f -= n * math.log(m)
                e = 1.0 - n / m
                resid[i] = e
                ga += e * (m - d)
            nll[q] = f
            grad_alpha[q] = ga
            deviance[q] = 2.0 * (f + saturated[q])
            if store:
                for i in range(b - a):
                    mu[a + i] = w[i]
            for r in range(ray_offsets[q], ray_offsets[q + 1]):
                p0 = pulse_offsets[r]
                b0 = ray_pos[r] - a
                acc = 0.0
                for j in range(ray_len[r]):
                    acc += resid[b0 + j] * pulses[p0 + j]
                grad_t[r] = alpha * unit_amps[r] * acc


@numba.njit(parallel=True, cache=True)
def saturated_terms(bin_offsets, counts, out):
    """out[q] = sum over q's read bins of ``n log n - n`` (0 log 0 = 0)."""
    for q in numba.prange(bin_offsets.shape[0] - 1):
        acc = 0.0
        for i in range(bin_offsets[q], bin_offsets[q + 1]):
            n = counts[i]
            if n > 0.0:
                acc += n * math.log(n) - n
        out[q] = acc


@numba.njit(parallel=True, cache=True)
def unit_rates(bin_offsets, background, ray_offsets, ray_pos, ray_len, pulse_offsets,
               pulses, unit_amps, trans, out):
    """out = ``(mu - dark) / alpha`` on the read bins: ``background + sum_r unit_amps[r]
    trans[r] pulse_r``, the expected counts per unit alpha above the dark counts."""
    for q in numba.prange(bin_offsets.shape[0] - 1):
        for i in range(bin_offsets[q], bin_offsets[q + 1]):
            out[i] = background[i]
        for r in range(ray_offsets[q], ray_offsets[q + 1]):
            s = unit_amps[r] * trans[r]
            if s == 0.0:
                continue
            p0 = pulse_offsets[r]
            b0 = ray_pos[r]
            for j in range(ray_len[r]):
                out[b0 + j] += s * pulses[p0 + j]


@numba.njit(parallel=True, cache=True)
def alpha_slope(bin_offsets, counts, rates, dark, alpha):
    """``g = sum (1 - n / mu) (mu - dark)`` with ``mu = max(dark + alpha * rates, 1e-12)``:
    the derivative of the NLL with respect to log alpha (as :func:`poisson_terms`), and
    ``dg / d log alpha = sum (n / mu^2) (mu - dark)^2 + (1 - n / mu) (mu - dark)``.
    Returns (g, dg)."""
    total = 0.0
    curve = 0.0
    for q in numba.prange(bin_offsets.shape[0] - 1):
        d = dark[q]
        acc = 0.0
        acc2 = 0.0
        for i in range(bin_offsets[q], bin_offsets[q + 1]):
            m = d + alpha * rates[i]
            if m < 1e-12:
                m = 1e-12
            e = m - d
            r = counts[i] / m
            acc += (1.0 - r) * e
            acc2 += (r / m) * e * e + (1.0 - r) * e
        total += acc
        curve += acc2
    return total, curve


@numba.njit(parallel=True, cache=True)
def transient_flags(bin_offsets, background, has_background):
    """has_background[q]: whether any of q's read bins has background; returns the most
    read bins of one transient."""
    Q = bin_offsets.shape[0] - 1
    most = 0
    for q in numba.prange(Q):
        flag = False
        for i in range(bin_offsets[q], bin_offsets[q + 1]):
            if background[i] != 0.0:
                flag = True
                break
        has_background[q] = flag
        most = max(most, bin_offsets[q + 1] - bin_offsets[q])
    return most


@numba.njit(parallel=True, cache=True)
def gather_windows(src, starts, lengths, out_offsets, out):
    """out[out_offsets[i] + j] = src[starts[i] + j] for j < lengths[i]."""
    for i in numba.prange(starts.shape[0]):
        o, a = out_offsets[i], starts[i]
        for j in range(lengths[i]):
            out[o + j] = src[a + j]


@numba.njit(cache=True)
def add_pulses(out, rays, ray_pos, ray_len, pulse_offsets, pulses, amps):
    """out[ray_pos[r] + j] += amps[r] * pulses[pulse_offsets[r] + j] for the rays r in
    ``rays`` (in order)."""
    for r in rays:
        p0, b0, amp = pulse_offsets[r], ray_pos[r], amps[r]
        for j in range(ray_len[r]):
            out[b0 + j] += amp * pulses[p0 + j]


@numba.njit(parallel=True, cache=True)
def pulses_on_bins(bin_offsets, bins, ray_offsets, taus, amps, irf, t0, bw, nb, out):
    """out[i] = sum over the rays r of transient q of ``amps[r]`` times their pulse's mass
    in read bin ``bins[i]`` of q (each pulse over its window of TAIL sigmas, as
    :func:`~shadowcarve._kernels.pulses.pulses_forward`); ``out`` starts at 0."""
    for q in numba.prange(bin_offsets.shape[0] - 1):
        lo, hi = bin_offsets[q], bin_offsets[q + 1]
        if hi == lo:
            continue
        for r in range(ray_offsets[q], ray_offsets[q + 1]):
            amp = amps[r]
            if amp == 0.0:
                continue
            a, b = irf_window(taus[r], irf, TAIL, t0, bw, nb)
            for i in range(lo, hi):
                k = bins[i]
                if a <= k < b:
                    out[i] += amp * window_mass(taus[r], irf, t0, bw, k, k + 1)


@numba.njit(parallel=True, cache=True)
def ray_zscores(counts, mu, ray_pos, ray_len, pulse_offsets, pulses, out):
    """out[r] = sum_j g_j (n_j - mu_j) / sqrt(sum_j g_j^2 mu_j) over ray r's window:
    the matched-filter residual of its pulse, about N(0, 1) where the model fits."""
    for r in numba.prange(ray_pos.shape[0]):
        p0 = pulse_offsets[r]
        b0 = ray_pos[r]
        num = 0.0
        var = 0.0
        for j in range(ray_len[r]):
            g = pulses[p0 + j]
            num += g * (counts[b0 + j] - mu[b0 + j])
            var += g * g * mu[b0 + j]
        out[r] = num / math.sqrt(var) if var > 0.0 else 0.0
