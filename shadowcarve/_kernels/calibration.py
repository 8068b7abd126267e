"""Calibration kernels: lag histograms and per-pulse arrival fits.

The model and the estimates are described in :mod:`shadowcarve.calibration`; these are
its hot loops, one detector (or one chunk of detectors, with its own accumulation rows)
per parallel iteration. The response is a measured kernel table
(:func:`shadowcarve.response.kernel_table` of a sampled response, ``len > 1``): the
Gaussian is passed finely sampled, so that one pulse model serves both.
"""

import math

import numba
import numpy as np

from .gating import D_FLOOR, binary_descent
from .traversal import chunk_range

__all__ = ["lag_histograms", "near_profiles", "fit_pulses", "arrival_slopes", "MAX_CLUSTER",
           "shift_scan", "shift_terms", "transient_terms"]

#: Pulses of one transient whose windows overlap are fitted together up to this many;
#: larger clusters (heavily multiplexed measurements) are not fitted.
MAX_CLUSTER = 24


@numba.njit(cache=True, inline="always")
def _cover(diff, x, y, rho):
    """Add ``rho`` per unit over ``[x, y)`` (array units) to the difference array
    ``diff`` (its cumulative sum is the coverage; partial first and last cells)."""
    n = diff.shape[0] - 1
    for pos, sign in ((x, 1.0), (y, -1.0)):
        p = min(max(pos, 0.0), float(n))
        q = int(math.floor(p))
        f = p - q
        diff[q] += sign * rho * (1.0 - f)
        if q + 1 <= n:
            diff[q + 1] += sign * rho * f


@numba.njit(parallel=True, cache=True)
def lag_histograms(counts, taus, use_det, use_spot, level, t0, bw, lag0, dlag, first,
                   hist, var, fine_diff, det, det_diff, spot, spot_diff):
    """Counts of every ray by their lag from its predicted arrival, three ways.

    For ray (j, s) (spot j of those on, detector s) and bin i:

    - fine: the lag of the bin's centre, ``t0 + (i + 1/2) bw - taus[j, s]``, in cells of
      ``dlag`` from ``lag0``: ``hist[c, q] += counts[s, i]``, ``var[c, q]`` the same (c
      the chunk of detectors), and the level ``level[s]`` per bin spread over the lags
      the ray covers into ``fine_diff[c]`` (a difference array: to be subtracted after
      its cumulative sum);
    - by detector and by spot, in whole bins, for the rays ``use_det[j, s]`` and
      ``use_spot[j, s]``: ``q = i -
      floor((taus[j, s] - t0) / bw) - first`` (bin q lies ``(first + q) bw`` after the
      arrival, averaged over sub-bin phases): ``det[s, q]``, ``spot[c, j, q]``, their
      levels in ``det_diff[s]`` and ``spot_diff[c, j]``.
    """
    S, T = counts.shape
    m = taus.shape[0]
    chunks, nlag = hist.shape
    ncoarse = det.shape[1]
    for c in numba.prange(chunks):
        lo, hi = chunk_range(c, chunks, S)
        ic = np.zeros(m, np.int64)
        for s in range(lo, hi):
            for j in range(m):
                ic[j] = int(math.floor((taus[j, s] - t0) / bw)) + first
            for i in range(T):
                n = float(counts[s, i])
                if n == 0.0:
                    continue
                centre = t0 + (i + 0.5) * bw - lag0
                for j in range(m):
                    q = int(math.floor((centre - taus[j, s]) / dlag))
                    if 0 <= q < nlag:
                        hist[c, q] += n
                        var[c, q] += n
                    r = i - ic[j]
                    if 0 <= r < ncoarse:
                        if use_det[j, s]:
                            det[s, r] += n
                        if use_spot[j, s]:
                            spot[c, j, r] += n
            lev = level[s]
            if lev == 0.0:
                continue
            for j in range(m):
                a = (t0 + 0.5 * bw - taus[j, s] - lag0) / dlag
                _cover(fine_diff[c], a, a + T * bw / dlag, lev * dlag / bw)
                r0 = -int(math.floor((taus[j, s] - t0) / bw)) - first
                if use_det[j, s]:
                    _cover(det_diff[s], float(r0), float(r0 + T), lev)
                if use_spot[j, s]:
                    _cover(spot_diff[c, j], float(r0), float(r0 + T), lev)


@numba.njit(parallel=True, cache=True)
def near_profiles(counts, taus, spots, n_on, use_spot, t0, bw, first, lag0, dlag, fine, det,
                  spot):
    """Counts near every ray's predicted arrival, by lag, over B measurements: for ray
    (b, j, s) (spot ``spots[b, j]``, j < ``n_on[b]``, detector s), the bins ``i =
    floor((taus[b, j, s] - t0) / bw) + first + q`` (0 <= q < n) of ``counts[b, s]`` add
    their counts to ``det[s, q]``, to ``spot[c, spots[b, j], q]`` where ``use_spot[b, j,
    s]`` (c the chunk of detectors), and to ``fine[c, f]`` at the lag of the bin's
    centre, ``t0 + (i + 1/2) bw - taus[b, j, s]``, in cells of ``dlag`` from ``lag0``.
    Only these bins are read."""
    B, S, T = counts.shape
    chunks, nfine = fine.shape
    n = det.shape[1]
    for c in numba.prange(chunks):
        lo, hi = chunk_range(c, chunks, S)
        uc = np.uint64(c)
        for s in range(lo, hi):
            us = np.uint64(s)
            for b in range(B):
                ub = np.uint64(b)
                for j in range(n_on[b]):
                    ic = int(math.floor((taus[b, j, s] - t0) / bw)) + first
                    centre = t0 + 0.5 * bw - taus[b, j, s] - lag0
                    row = spots[b, j]
                    use = use_spot[b, j, s]
                    for q in range(max(0, -ic), min(n, T - ic)):
                        v = float(counts[ub, us, np.uint64(ic + q)])
                        if v == 0.0:
                            continue
                        det[us, np.uint64(q)] += v
                        if use:
                            spot[uc, np.uint64(row), np.uint64(q)] += v
                        f = int(math.floor((centre + (ic + q) * bw) / dlag))
                        if 0 <= f < nfine:
                            fine[uc, np.uint64(f)] += v


@numba.njit(cache=True)
def _pulse(t, irf, t0, bw, a, b, mass, slope, off):
    """``mass[off + i - a]``: response mass of a pulse at t in bin i (a <= i < b), from the
    measured table's cumulative response (linear between its samples); ``slope``: the
    mass's derivative with respect to t (the density, piecewise constant, at the bin's
    start less that at its end)."""
    n = irf.shape[0] - 3
    step = bw / irf[1]
    u = (t0 + a * bw - t - irf[0]) / irf[1]
    c0 = d0 = 0.0
    for i in range(a, b + 1):
        if u <= 0.0:
            c1, d1 = 0.0, 0.0
        elif u >= n:
            c1, d1 = 1.0, 0.0
        else:
            j = int(u)
            lo_c = irf[2 + j]
            d1 = irf[3 + j] - lo_c
            c1 = lo_c + (u - j) * d1
            d1 /= irf[1]
        if i > a:
            mass[off + i - 1 - a] = c1 - c0
            slope[off + i - 1 - a] = d0 - d1
        c0, d0 = c1, d1
        u += step


@numba.njit(cache=True, inline="always")
def _bins(t, lo, hi, t0, bw, ra, rb):
    """Bins ``a:b`` overlapping ``[t + lo, t + hi]``, within ``ra:rb`` (empty, at an end
    of it, where the interval lies outside)."""
    a = min(max(int(math.floor((t + lo - t0) / bw)), ra), rb)
    b = min(int(math.floor((t + hi - t0) / bw)) + 1, rb)
    return a, max(a, b)


@numba.njit(cache=True)
def _peak_start(row, t, bound, core_lo, core_hi, t0, bw, ra, rb, cs):
    """The arrival within ``t +- bound`` whose core window holds the most counts of bins
    ``ra:rb`` (``cs``: scratch for the cumulative counts of the bins the windows
    cover)."""
    steps = int(bound / bw)
    tc = t + -steps * bw                # the windows move by a bin a step
    a0 = int(math.floor((tc + core_lo - t0) / bw))
    b0 = int(math.floor((tc + core_hi - t0) / bw)) + 1
    lo = max(a0, ra)
    hi = max(lo, min(b0 + 2 * steps, rb))
    cs[0] = 0.0
    for i in range(lo, hi):
        cs[i - lo + 1] = cs[i - lo] + float(row[i])
    best, best_t = -1.0, t
    for k in range(2 * steps + 1):
        a = min(max(a0 + k, ra), hi)
        b = min(max(a, min(b0 + k, rb)), hi)
        total = cs[b - lo] - cs[a - lo]
        if total > best:
            best, best_t = total, t + (k - steps) * bw
    return best_t


@numba.njit(cache=True)
def _sweeps(row, members, start, t, amp, lam, mass, slope, pa, pb, irf, sup, t0, bw,
            bound, inv_prior, max_step, ra, rb, width, nm, ns, dark):
    """Block-coordinate Fisher scoring of (photons, arrival) of each member, keeping the
    expected counts ``lam`` of bins ``ra:rb`` up to date."""
    c = members.shape[0]
    for _ in range(20):
        change = 0.0
        for q in range(c):
            j = members[q]
            A = amp[j]
            ua = ut = iaa = iat = itt = 0.0
            for i in range(pa[q], pb[q]):
                k = q * width + i - pa[q]
                li = lam[i]
                w = float(row[i]) / li - 1.0
                m_, d_ = mass[k], slope[k]
                ua += w * m_
                ut += w * A * d_
                iaa += m_ * m_ / li
                iat += A * m_ * d_ / li
                itt += A * A * d_ * d_ / li
            ut -= (t[j] - start[j]) * inv_prior
            itt += inv_prior
            det = iaa * itt - iat * iat
            if iaa <= 0.0 or det <= 0.0:
                continue
            if A * A < 9.0 * (A + dark * (pb[q] - pa[q]) + 1.0):
                # a pulse of no significance (a shadowed ray) keeps its start: free, it
                # slides onto a neighbour's counts and biases that one
                nt, na = start[j], A + ua / iaa
            else:
                dt = min(max((iaa * ut - iat * ua) / det, -max_step), max_step)
                nt = min(max(t[j] + dt, start[j] - bound), start[j] + bound)
                na = A + (itt * ua - iat * ut) / det
            if na <= 0.0:
                na, nt = 0.0, start[j]
            a, b = _bins(nt, sup[0], sup[1], t0, bw, ra, rb)
            _pulse(nt, irf, t0, bw, a, b, nm, ns, 0)
            for i in range(pa[q], pb[q]):
                lam[i] -= A * mass[q * width + i - pa[q]]
            for i in range(a, b):
                lam[i] += na * nm[i - a]
            for i in range(min(a, pa[q]), max(b, pb[q])):
                if lam[i] < 1e-9:
                    lam[i] = 1e-9
            pa[q], pb[q] = a, b
            for i in range(b - a):
                mass[q * width + i] = nm[i]
                slope[q * width + i] = ns[i]
            change = max(change, abs(nt - t[j]) / 1e-13, abs(na - A) / (1e-3 * (A + 1.0)))
            t[j], amp[j] = nt, na
        if change < 1.0:
            break


@numba.njit(cache=True)
def _inverse(F):
    """Inverse of a small symmetric positive definite matrix (Gauss-Jordan with partial
    pivoting; numba's LAPACK calls would keep the parallel kernel from being cached)."""
    n = F.shape[0]
    a = F.copy()
    inv = np.eye(n)
    for col in range(n):
        piv = col
        for r in range(col + 1, n):
            if abs(a[r, col]) > abs(a[piv, col]):
                piv = r
        if piv != col:
            for k in range(n):
                a[col, k], a[piv, k] = a[piv, k], a[col, k]
                inv[col, k], inv[piv, k] = inv[piv, k], inv[col, k]
        d = a[col, col]
        if d == 0.0:
            d = 1e-300
        for k in range(n):
            a[col, k] /= d
            inv[col, k] /= d
        for r in range(n):
            if r != col and a[r, col] != 0.0:
                f = a[r, col]
                for k in range(n):
                    a[r, k] -= f * a[col, k]
                    inv[r, k] -= f * inv[col, k]
    return inv


@numba.njit(cache=True)
def _fisher(members, amp, lam, mass, slope, pa, pb, width, inv_prior, sig_t, sig_a):
    """Standard deviations of each member's photons and arrival: the inverse Fisher
    information of the cluster (analytic for one pulse)."""
    c = members.shape[0]
    F = np.zeros((2 * c, 2 * c))
    for q in range(c):
        for r in range(q, c):
            a, b = max(pa[q], pa[r]), min(pb[q], pb[r])
            Aq, Ar = amp[members[q]], amp[members[r]]
            for i in range(a, b):
                li = lam[i]
                mq, dq = mass[q * width + i - pa[q]], slope[q * width + i - pa[q]]
                mr, dr = mass[r * width + i - pa[r]], slope[r * width + i - pa[r]]
                F[2 * q, 2 * r] += mq * mr / li
                F[2 * q, 2 * r + 1] += mq * Ar * dr / li
                F[2 * q + 1, 2 * r] += Aq * dq * mr / li
                F[2 * q + 1, 2 * r + 1] += Aq * dq * Ar * dr / li
            if r != q:
                for u in range(2):
                    for v in range(2):
                        F[2 * r + v, 2 * q + u] = F[2 * q + u, 2 * r + v]
        F[2 * q + 1, 2 * q + 1] += inv_prior
        F[2 * q, 2 * q] += 1e-12
    if c == 1:
        det = F[0, 0] * F[1, 1] - F[0, 1] * F[1, 0]
        cov_aa, cov_tt = F[1, 1] / det, F[0, 0] / det
        sig_a[members[0]] = math.sqrt(max(cov_aa, 0.0))
        sig_t[members[0]] = math.sqrt(max(cov_tt, 0.0))
        return
    cov = _inverse(F)
    for q in range(c):
        sig_a[members[q]] = math.sqrt(max(cov[2 * q, 2 * q], 0.0))
        sig_t[members[q]] = math.sqrt(max(cov[2 * q + 1, 2 * q + 1], 0.0))


@numba.njit(cache=True, inline="always")
def _count_sums(row, dark, a, b, bw):
    """Sums over bins ``a:b`` of ``row`` for :func:`_alone` (x: a bin centre's distance
    from bin a's start): of (n - dark) x, n - dark and n."""
    sx = sn = sc = 0.0
    for i in range(a, b):
        x = (i - a + 0.5) * bw          # from the window's start: no cancellation
        n = float(row[i])
        sx += (n - dark) * x
        sn += n - dark
        sc += n
    return sx, sn, sc


@numba.njit(cache=True, inline="always")
def _mass_sums(t, irf, t0, bw, a, b):
    """Sums over bins ``a:b`` of the response mass of a pulse at t (as :func:`_pulse`),
    of it times x and times x^2 (x as :func:`_count_sums`)."""
    n = irf.shape[0] - 3
    step = bw / irf[1]
    u = (t0 + a * bw - t - irf[0]) / irf[1]
    c0 = sm = smx = smxx = 0.0
    for i in range(a, b + 1):
        if u <= 0.0:
            c1 = 0.0
        elif u >= n:
            c1 = 1.0
        else:
            j = int(u)
            lo_c = irf[2 + j]
            c1 = lo_c + (u - j) * (irf[3 + j] - lo_c)
        if i > a:
            x = (i - 1 - a + 0.5) * bw
            sm += c1 - c0
            smx += (c1 - c0) * x
            smxx += (c1 - c0) * x * x
        c0 = c1
        u += step
    return sm, smx, smxx


@numba.njit(cache=True)
def _alone(row, j, start, dark, irf, lo, hi, core, bound, t0, bw, ra, rb, cs, t, amp,
           sig_t, sig_a):
    """One pulse alone in its window: from the peak of its counts, the arrival whose
    modelled centroid over the window's bins matches that of the counts less the dark
    level (a fixed point, exact for any response: the model's centroid is computed over
    the same bins); photons as the window's excess over its modelled mass; the
    variances Poisson, of the counts the model expects (photons times the response's
    mass, plus the dark level, in each bin): the counts' own spread would weigh each
    arrival by its own error (with a response's tail, late photons widen it), and the
    arrival model's fit would lean early. The counts' sums are taken again only where
    the window's bins change."""
    tj = _peak_start(row, start, bound, core[0], core[1], t0, bw, ra, rb, cs)
    t[j], amp[j], sig_t[j], sig_a[j] = tj, 0.0, np.inf, np.inf
    pa = pb = -1
    sx = sn = sc = 0.0
    for _ in range(4):
        a, b = _bins(tj, lo, hi, t0, bw, ra, rb)
        if b - a < 2:
            return
        if a != pa or b != pb:
            sx, sn, sc = _count_sums(row, dark, a, b, bw)
            pa, pb = a, b
        if sn <= 0.0:
            return
        sm, smx, smxx = _mass_sums(tj, irf, t0, bw, a, b)
        if sm <= 0.0:
            return
        c = sx / sn
        shift = c - smx / sm
        new = min(max(tj + shift, start - bound), start + bound)
        photons = sn / sm
        # the centroid's variance: the expected counts' spread about it (the pulse's and
        # the dark level's, bins at x = (i + 1/2) bw, i < m), and where in its bin each
        # count lies
        m = float(b - a)
        spread = photons * (smxx - 2.0 * c * smx + c * c * sm) + dark * bw * bw * (
            m * m * m / 3.0 - m / 12.0 - c / bw * m * m + c * c / (bw * bw) * m)
        var = spread + (photons * sm + dark * m) * bw * bw / 12.0
        t[j], amp[j] = new, photons
        sig_a[j], sig_t[j] = math.sqrt(sc) / sm, math.sqrt(max(var, 0.0)) / sn
        if abs(new - tj) < 1e-13:
            return
        tj = new


@numba.njit(cache=True, inline="always")
def _argsort_small(x, out):
    """``out[:len(x)]``: the order of ``x`` (insertion sort; few items)."""
    m = x.shape[0]
    for i in range(m):
        v = x[i]
        k = i
        while k > 0 and x[out[k - 1]] > v:
            out[k] = out[k - 1]
            k -= 1
        out[k] = i
    return out[:m]


@numba.njit(cache=True)
def _workspace(T, m, lo, hi, sup, bound, bw):
    """Scratch arrays of :func:`_fit_row` for transients of T bins and m pulses."""
    width = int(math.ceil((sup[1] - sup[0]) / bw)) + 3
    c_max = min(m, MAX_CLUSTER) if m > 1 else 0
    n = width + int(math.ceil((hi - lo) / bw)) + 2
    return (np.empty(T if m > 1 else 0), np.empty(c_max * width), np.empty(c_max * width),
            np.empty(n), np.empty(n), np.empty(c_max, np.int64), np.empty(c_max, np.int64),
            np.zeros(int(math.ceil((hi - lo + 2 * bound + sup[1] - sup[0]) / bw)) + 4),
            np.empty(m, np.int64), width)


@numba.njit(cache=True)
def _fit_row(row, st, dark, irf, lo, hi, sup, bound, core, t0, bw, prior, max_step,
             t, amp, sig_t, sig_a, code, ws):
    """Every pulse of one transient (see :func:`fit_pulses`); ``ws``: :func:`_workspace`."""
    T = row.shape[0]
    m = st.shape[0]
    lam, mass, slope, nm, ns, pa, pb, cs, order_buf, width = ws
    order = _argsort_small(st, order_buf)
    inv_prior = 1.0 / (prior * prior)
    q = 0
    while q < m:
        r = q + 1
        reach = st[order[q]] + hi + bound
        while r < m and st[order[r]] + lo - bound < reach:
            reach = max(reach, st[order[r]] + hi + bound)
            r += 1
        ra = max(int(math.floor((st[order[q]] + min(lo, sup[0]) - bound - t0) / bw)), 0)
        far = max(reach, st[order[r - 1]] + sup[1] + bound)
        rb = min(int(math.floor((far - t0) / bw)) + 1, T)
        c = r - q
        if c > MAX_CLUSTER or rb - ra < 3:
            for k in range(q, r):
                code[order[k]] = 3 if c > MAX_CLUSTER else 0
            q = r
            continue
        members = order[q:r]
        if c == 1:
            _alone(row, members[0], st[members[0]], dark, irf, lo, hi, core, bound, t0, bw,
                   ra, rb, cs, t, amp, sig_t, sig_a)
            code[members[0]] = 2
            q = r
            continue
        for i in range(ra, rb):
            lam[i] = dark
        for k in range(c):
            j = members[k]
            t[j] = st[j]
            a, b = _bins(t[j], lo, hi, t0, bw, ra, rb)
            total = 0.0
            for i in range(a, b):
                total += float(row[i]) - dark
            amp[j] = max(total, 1.0)
            pa[k], pb[k] = _bins(t[j], sup[0], sup[1], t0, bw, ra, rb)
            _pulse(t[j], irf, t0, bw, pa[k], pb[k], mass, slope, k * width)
            for i in range(pa[k], pb[k]):
                lam[i] += amp[j] * mass[k * width + i - pa[k]]
        _sweeps(row, members, st, t, amp, lam, mass, slope, pa, pb, irf, sup, t0, bw,
                bound, inv_prior, max_step, ra, rb, width, nm, ns, dark)
        _fisher(members, amp, lam, mass, slope, pa, pb, width, inv_prior, sig_t, sig_a)
        for k in range(q, r):
            code[order[k]] = 1
        q = r


@numba.njit(cache=True)
def _region(st, lo, hi, bound, margin, t0, bw, T, before=1.0):
    """Bins ``ra:rb`` of one transient's region: from ``before`` times ``margin`` seconds
    before its first window to ``margin`` after its last."""
    first, last = st[0], st[0]
    for j in range(st.shape[0]):
        first, last = min(first, st[j]), max(last, st[j])
    return (_bins(first, lo - bound - before * margin, 0.0, t0, bw, 0, T)[0],
            _bins(last, 0.0, hi + bound + margin, t0, bw, 0, T)[1])


#: the dark rate's bins (:func:`fit_pulses`' ``pre_sum``): from this many margins
#: before a transient's first window to it
DARK_BEFORE = 3.0


@numba.njit(cache=True, inline="always")
def _span_sum(counts, b, s, lo, hi):
    """Counts of bins ``lo:hi`` of transient (b, s) (four sums: no chain of dependent
    additions; exact for whole counts)."""
    ub, us = np.uint64(b), np.uint64(s)     # unsigned: no wraparound of the indices
    s0 = s1 = s2 = s3 = 0.0
    i = np.uint64(lo)
    while i + np.uint64(4) <= hi:
        s0 += float(counts[ub, us, i])
        s1 += float(counts[ub, us, i + np.uint64(1)])
        s2 += float(counts[ub, us, i + np.uint64(2)])
        s3 += float(counts[ub, us, i + np.uint64(3)])
        i += np.uint64(4)
    while i < hi:
        s0 += float(counts[ub, us, i])
        i += np.uint64(1)
    return (s0 + s1) + (s2 + s3)


@numba.njit(cache=True, inline="always")
def _outside(counts, b, s, st, lo, hi, bound, t0, bw, ra, rb, early, order_buf):
    """Counts and bins of transient (b, s)'s region ``ra:rb`` outside every window; the
    same from ``early`` (<= ``ra``) to its first window; and its counts in the region
    (``order_buf``: scratch of ``len(st)`` ints); each bin read once."""
    T = counts.shape[2]
    order = _argsort_small(st, order_buf)
    before = _span_sum(counts, b, s, early, ra)
    out = inside = 0.0
    pre, n_pre = -1.0, 0
    n, end = rb - ra, ra    # the windows' union, sorted: each merged run's bins apart
    for q in range(st.shape[0]):
        a, e = _bins(st[order[q]], lo - bound, hi + bound, t0, bw, 0, T)
        a = max(a, end)
        if e > a:
            out += _span_sum(counts, b, s, end, a)
            if pre < 0.0:                      # the bins before the first window
                pre, n_pre = before + out, a - early
            inside += _span_sum(counts, b, s, a, e)
            n -= e - a
            end = e
    out += _span_sum(counts, b, s, end, rb)
    if pre < 0.0:
        pre, n_pre = before + out, rb - early
    return out, n, pre, n_pre, out + inside


@numba.njit(parallel=True, cache=True)
def fit_pulses(counts, starts, n_on, lo, hi, sup_lo, sup_hi, bound, core_lo, core_hi, irf,
               t0, bw, prior, max_step, margin, t_out, st_out, a_out, sa_out, flag, out_sum,
               out_n, pre_sum, pre_n, region_sum, region_n):
    """Fit every pulse of B measurements: arrival (seconds) and photons.

    ``counts`` (B, S, T); measurement b has ``n_on[b]`` pulses per detector, starting at
    ``starts[b, :n_on[b], s]``; the outputs are (B, M, S) like ``starts`` and (B, S).
    First, per transient, within its region (the bins from ``margin`` seconds before the
    first window to as much after the last: ``region_sum``, ``region_n``) the counts and
    bins outside every window ``[start + lo - bound, start + hi + bound]`` (``out_sum``,
    ``out_n``), and from :data:`DARK_BEFORE` margins before the first window to it
    (``pre_sum``, ``pre_n``: the dark rate alone, where neither a response's tail nor
    the object's echoes have come; these and the region are the only bins read); the
    dark level of a transient's fits is the ratio outside shrunk towards its
    measurement's (50 pseudo-bins). Then the pulses stay within ``+- bound`` of their
    starts; those whose windows overlap form a cluster and are fitted together by
    Poisson maximum likelihood over those windows' bins, each pulse over its response's
    support ``[t + sup_lo, t + sup_hi]``;
    a pulse alone by its centroid (:func:`_alone`), from the peak of its counts within
    ``+- bound`` (box sums over ``[core_lo, core_hi]`` after the arrival). ``prior``:
    standard deviation (seconds) of a weak prior on each arrival at its start, so that a
    pulse without photons keeps it. ``flag``: 1 fitted in a cluster, 2 fitted alone, 3
    in a cluster of more than :data:`MAX_CLUSTER`, 0 with its window outside the
    histogram.
    """
    B, S, T = counts.shape
    M = starts.shape[1]
    chunks = min(B * S, 64)
    # the bins a fit reads are copied into each thread's own buffer, and so is the
    # response table: the reference counts of shared arrays are atomic, and threads
    # passing them contend
    span = np.empty((B, S, 2), np.int64)
    for c in numba.prange(chunks):
        q0, q1 = chunk_range(c, chunks, B * S)
        st, order_buf = np.empty(M), np.empty(M, np.int64)
        for q in range(q0, q1):
            b, s = q // S, q % S
            m = n_on[b]
            for j in range(m):
                st[j] = starts[b, j, s]
            ra, rb = _region(st[:m], lo, hi, bound, margin, t0, bw, T)
            early = _region(st[:m], lo, hi, bound, margin, t0, bw, T, DARK_BEFORE)[0]
            (out_sum[b, s], out_n[b, s], pre_sum[b, s], pre_n[b, s],
             region_sum[b, s]) = _outside(
                counts, b, s, st[:m], lo, hi, bound, t0, bw, ra, rb, early, order_buf)
            region_n[b, s] = rb - ra
            # the bins the fits read (:func:`_fit_row`'s clusters'), a bin either side
            span[b, s, 0], span[b, s, 1] = _region(st[:m], min(lo, sup_lo), max(hi, sup_hi),
                                                   bound, bw, t0, bw, T)
    d = np.empty(B)
    for b in range(B):
        d[b] = out_sum[b].sum() / max(out_n[b].sum(), 1.0)
    sup, core = np.empty(2), np.empty(2)
    sup[0], sup[1], core[0], core[1] = sup_lo, sup_hi, core_lo, core_hi
    for c in numba.prange(chunks):
        ws = _workspace(T, M, lo, hi, sup, bound, bw)
        table = irf.copy()
        row = np.zeros(T, counts.dtype)
        st, t, amp = np.empty(M), np.empty(M), np.empty(M)
        sig_t, sig_a, code = np.empty(M), np.empty(M), np.empty(M, np.int8)
        q0, q1 = chunk_range(c, chunks, B * S)
        for q in range(q0, q1):
            b, s = q // S, q % S
            m = n_on[b]
            for j in range(m):
                st[j] = starts[b, j, s]
                t[j], amp[j], sig_t[j], sig_a[j], code[j] = 0.0, 0.0, np.inf, np.inf, 0
            dark = (out_sum[b, s] + 50.0 * d[b]) / (out_n[b, s] + 50.0)
            ub, us = np.uint64(b), np.uint64(s)
            for i in range(np.uint64(span[b, s, 0]), np.uint64(span[b, s, 1])):
                row[i] = counts[ub, us, i]
            _fit_row(row, st[:m], dark, table, lo, hi, sup, bound, core, t0, bw, prior,
                     max_step, t[:m], amp[:m], sig_t[:m], sig_a[:m], code[:m], ws)
            for j in range(m):
                inside = st[j] + lo >= t0 and st[j] + hi <= t0 + T * bw
                t_out[b, j, s], st_out[b, j, s] = t[j], sig_t[j]
                a_out[b, j, s], sa_out[b, j, s] = amp[j], sig_a[j]
                flag[b, j, s] = code[j] if inside else 0


@numba.njit(parallel=True, cache=True)
def arrival_slopes(points, origin, detectors, camera, l, s, basis, c, times, slopes):
    """Arrival time ``(|p_l - g| + |d_s - p_l| + |d_s - h|) / c`` of each segment (l[n],
    s[n]) and its derivatives along spot l's ``basis[l]`` (D, 3) directions."""
    D = basis.shape[1]
    for n in numba.prange(l.shape[0]):
        j, k = l[n], s[n]
        gx, gy, gz = (points[j, 0] - origin[0], points[j, 1] - origin[1],
                      points[j, 2] - origin[2])
        dx, dy, dz = (points[j, 0] - detectors[k, 0], points[j, 1] - detectors[k, 1],
                      points[j, 2] - detectors[k, 2])
        hx, hy, hz = (detectors[k, 0] - camera[0], detectors[k, 1] - camera[1],
                      detectors[k, 2] - camera[2])
        first = math.sqrt(gx * gx + gy * gy + gz * gz)
        seg = math.sqrt(dx * dx + dy * dy + dz * dz)
        times[n] = (first + seg + math.sqrt(hx * hx + hy * hy + hz * hz)) / c
        ux, uy, uz = gx / first + dx / seg, gy / first + dy / seg, gz / first + dz / seg
        for a in range(D):
            slopes[n, a] = (ux * basis[j, a, 0] + uy * basis[j, a, 1] + uz * basis[j, a, 2]) / c


# ---------------------------------------------------------------------------------------
# one time shift per detector from transients whose pulses all overlap

@numba.njit(cache=True)
def _shift_pulses(taus, w, m, s, shift, irf, glo, ghi, t0, bw, lo, up, amp, H, dH, la,
                  lb):
    """Rows ``H[j]`` (bins ``la[j]:lb[j]`` of the range ``lo:up``) of the pulses of
    detector s's m rays at ``taus[j, s] + shift``, amplitude ``amp * w[j, s]``, within
    their gates ``[tau + glo, tau + ghi]``; ``dH`` their derivatives by the shift."""
    for j in range(m):
        t = taus[j, s] + shift
        a, b = _bins(t, glo, ghi, t0, bw, lo, up)
        la[j] = a - lo
        lb[j] = b - lo
        if b > a:
            _pulse(t, irf, t0, bw, a, b, H[j], dH[j], a - lo)
            for i in range(a - lo, b - lo):
                H[j, i] *= amp * w[j, s]
                dH[j, i] *= amp * w[j, s]


@numba.njit(cache=True)
def _shift_workspace(counts, s, lo, width, M):
    """Detector s's counts over bins ``lo:lo + width`` (float) and the scratch of the
    shift fits: pulse rows and their derivatives (M, width), their bins, and the rates,
    their logarithms and inverses."""
    n = np.empty(width)
    for i in range(width):
        n[i] = float(counts[s, lo + i])
    return (n, np.zeros((M, width)), np.zeros((M, width)), np.zeros(M, np.int64),
            np.zeros(M, np.int64), np.empty(width), np.empty(width), np.empty(width))


@numba.njit(cache=True)
def _rates(v, H, la, lb, m, d, width, lam):
    """lam = d + sum_j v_j H_j over the range (at least d)."""
    for i in range(width):
        lam[i] = d
    for j in range(m):
        if v[j] == 0.0:
            continue
        for i in range(la[j], lb[j]):
            lam[i] += H[j, i]


@numba.njit(cache=True)
def _nll(lam, n, width):
    f = 0.0
    for i in range(width):
        f += lam[i]
        if n[i] > 0.0:
            f -= n[i] * math.log(lam[i])
    return f


@numba.njit(parallel=True, cache=True)
def shift_scan(counts, taus, w, n_on, dark, irf, glo, ghi, t0, bw, shifts, lo, up, amp,
               fit_amp, vis, nll, sweeps):
    """Profile likelihood of a time shift per detector, over a grid.

    For each detector s (``counts[s]``, the rays' arrivals ``taus[:n_on, s]``, their
    radiance weights ``w``): at the grid's shift nearest 0, every ray lit, and where
    ``fit_amp`` the amplitude ``amp[s]`` (photons per unit weight; 0: from the counts)
    and binary visibilities fitted by turns (visibilities by
    :func:`~.gating.binary_descent`, the amplitude by Newton steps); then at each shift
    ``shifts[g]``, outwards from there, the visibilities searched again (at most
    ``sweeps`` sweeps) from the neighbouring shift's, the amplitude held, and the
    Poisson NLL over the bins ``lo[s]:up[s]`` (the dark level ``dark[s]`` outside the
    pulses) added to ``nll[s, g]``; a side's walk ends where the NLL has risen at two
    shifts in a row (the shifts beyond get inf). On return ``amp[s]`` is the amplitude
    and ``vis[:, s]`` the visibilities at the best shift."""
    S = counts.shape[0]
    M = taus.shape[0]
    G = shifts.shape[0]
    m = n_on
    g0 = 0
    for g in range(G):
        if abs(shifts[g]) < abs(shifts[g0]):
            g0 = g
    for s in numba.prange(S):
        width = up[s] - lo[s]
        if width <= 0:
            continue
        d = max(dark[s], D_FLOOR)
        n, H, dH, la, lb, lam, loglam, invlam = _shift_workspace(counts, s, lo[s], width, M)
        total = 0.0
        for i in range(width):
            total += n[i]
        v = np.ones(M)
        v0 = np.ones(M)
        rays = np.arange(m)
        fixed = np.zeros(M, np.bool_)
        _shift_pulses(taus, w, m, s, shifts[g0], irf, glo, ghi, t0, bw, lo[s], up[s], 1.0,
                      H, dH, la, lb)
        unit = 0.0
        for j in range(m):
            for i in range(la[j], lb[j]):
                unit += H[j, i]
        a = amp[s] if amp[s] > 0.0 else max(total - d * width, 0.0) / max(unit, 1e-300)
        for _ in range(2 if fit_amp else 0):
            if a <= 0.0:
                break
            _descend(v, H, la, lb, m, n, d, width, a, lam, loglam, invlam, rays, fixed,
                     sweeps)
            a = _amplitude(v, H, la, lb, m, n, d, width, a)
        amp[s] = a
        if a <= 0.0:
            continue
        for j in range(m):
            v0[j] = v[j]
        best = np.inf
        f0 = np.inf
        seen = np.zeros(G, np.bool_)
        for side in range(2):
            for j in range(m):
                v[j] = v0[j]
            g = g0 if side == 0 else g0 + 1
            prev = np.inf if side == 0 else f0
            rises = 0
            while 0 <= g < G and rises < 2:
                _shift_pulses(taus, w, m, s, shifts[g], irf, glo, ghi, t0, bw, lo[s], up[s],
                              a, H, dH, la, lb)
                f = _descend(v, H, la, lb, m, n, d, width, 1.0, lam, loglam, invlam, rays,
                             fixed, sweeps)
                nll[s, g] += f
                seen[g] = True
                if g == g0:
                    f0 = f
                rises = rises + 1 if f > prev else 0
                prev = f
                if f < best:
                    best = f
                    for j in range(m):
                        vis[j, s] = v[j]
                g = g - 1 if side == 0 else g + 1
        for g in range(G):      # beyond two rises in a row on either side: not searched
            if not seen[g]:
                nll[s, g] = np.inf


@numba.njit(cache=True)
def _descend(v, H, la, lb, m, n, d, width, a, lam, loglam, invlam, rays, fixed, sweeps):
    """Visibilities ``v`` searched from where they are (at most ``SCAN_SWEEPS`` sweeps)
    for pulses ``a H``; the NLL."""
    if a != 1.0:
        for j in range(m):
            for i in range(la[j], lb[j]):
                H[j, i] *= a
    _rates(v, H, la, lb, m, d, width, lam)
    for i in range(width):
        loglam[i] = math.log(lam[i])
        invlam[i] = 1.0 / lam[i]
    binary_descent(v, H, la, lb, n, lam, loglam, invlam, d, rays, fixed, sweeps)
    _rates(v, H, la, lb, m, d, width, lam)
    if a != 1.0:
        for j in range(m):
            for i in range(la[j], lb[j]):
                H[j, i] /= a
    return _nll(lam, n, width)


@numba.njit(cache=True)
def _amplitude(v, H, la, lb, m, n, d, width, a):
    """Newton steps on the amplitude ``a`` (``H`` per unit of it), visibilities held."""
    u = np.zeros(width)
    for j in range(m):
        if v[j] == 0.0:
            continue
        for i in range(la[j], lb[j]):
            u[i] += H[j, i]
    for _ in range(20):
        g = 0.0
        h = 0.0
        for i in range(width):
            if u[i] == 0.0:
                continue
            lam_i = d + a * u[i]
            g += u[i] * (1.0 - n[i] / lam_i)
            h += n[i] * u[i] * u[i] / (lam_i * lam_i)
        if h <= 0.0:
            return 0.0
        step = g / h
        new = a - step
        if new <= 0.5 * a:
            new = 0.5 * a
        if abs(new - a) <= 1e-9 * a:
            return new
        a = new
    return a


@numba.njit(parallel=True, cache=True)
def shift_terms(counts, taus, w, n_on, dark, irf, glo, ghi, t0, bw, shift, lo, up, amp,
                vis, search, grad, info, nll, fit):
    """At each detector's shift ``shift[s]`` (amplitude ``amp[s]``): its visibilities
    ``vis[:, s]`` searched again from where they are (where ``search``), then the
    Poisson NLL, its derivative by the shift and the shift's expected Fisher
    information added to ``nll[s]``, ``grad[s]`` and ``info[s]`` (the bins and dark
    levels as in :func:`shift_scan`); over the bins expecting at least one count, their
    number and Pearson's statistic sum((n - lam)^2 / lam) added to ``fit[s]``."""
    S = counts.shape[0]
    M = taus.shape[0]
    m = n_on
    for s in numba.prange(S):
        width = up[s] - lo[s]
        if width <= 0 or amp[s] <= 0.0:
            continue
        d = max(dark[s], D_FLOOR)
        n, H, dH, la, lb, lam, loglam, invlam = _shift_workspace(counts, s, lo[s], width, M)
        v = np.empty(M)
        for j in range(m):
            v[j] = vis[j, s]
        rays = np.arange(m)
        fixed = np.zeros(M, np.bool_)
        _shift_pulses(taus, w, m, s, shift[s], irf, glo, ghi, t0, bw, lo[s], up[s], amp[s],
                      H, dH, la, lb)
        _rates(v, H, la, lb, m, d, width, lam)
        if search:
            for i in range(width):
                loglam[i] = math.log(lam[i])
                invlam[i] = 1.0 / lam[i]
            binary_descent(v, H, la, lb, n, lam, loglam, invlam, d, rays, fixed, 100)
            _rates(v, H, la, lb, m, d, width, lam)
        dt = np.zeros(width)     # d lam / d shift
        for j in range(m):
            vis[j, s] = v[j]
            if v[j] == 0.0:
                continue
            for i in range(la[j], lb[j]):
                dt[i] += dH[j, i]
        for i in range(width):
            grad[s] += (1.0 - n[i] / lam[i]) * dt[i]
            info[s] += dt[i] * dt[i] / lam[i]
            if lam[i] >= 1.0:
                fit[s, 0] += 1.0
                fit[s, 1] += (n[i] - lam[i]) ** 2 / lam[i]
        nll[s] += _nll(lam, n, width)


# ---------------------------------------------------------------------------------------
# whole transients of spots on together: amplitudes and the spots' normal equations

@numba.njit(cache=True, inline="always")
def _cdf_density(x, table):
    """Cumulative response and its density at delay ``x`` of a kernel table."""
    n = table.shape[0] - 3
    u = (x - table[0]) / table[1]
    if u <= 0.0:
        return 0.0, 0.0
    if u >= n:
        return 1.0, 0.0
    j = int(math.floor(u))
    c0 = table[2 + j]
    step = table[3 + j] - c0
    return c0 + (u - j) * step, step / table[1]


@numba.njit(cache=True)
def _bounded_amplitudes(G, b, amax, a, s, sweeps):
    """Coordinate descent on ``0.5 a'Ga - b'a`` with ``0 <= a <= amax`` (row ``s``), at
    most ``sweeps`` sweeps."""
    n = G.shape[1]
    for l in range(n):
        a[s, l] = min(max(b[s, l], 0.0) / max(G[s, l, l], 1e-300), amax[s, l])
    for _ in range(sweeps):
        change, size = 0.0, 0.0
        for l in range(n):
            d = G[s, l, l]
            if d <= 0.0:
                a[s, l] = 0.0
                continue
            num = b[s, l]
            for m in range(n):
                if m != l:
                    num -= G[s, l, m] * a[s, m]
            new = min(max(num / d, 0.0), amax[s, l])
            change = max(change, abs(new - a[s, l]))
            size = max(size, new)
            a[s, l] = new
        if change <= 1e-6 * size:       # converged to a millionth of the largest
            break


@numba.njit(parallel=True, cache=True)
def transient_terms(tau, counts, weights, dark, sq, t0, bin_width, table, lo, hi, amax,
                    amp, G, b, M, grad, chi2, derivatives, sweeps):
    """Pulses ``B_l`` at arrivals ``tau`` (n, S) binned on ``counts`` (S, T) over each
    pulse's support ``[tau + lo, tau + hi)``, and, per detector point ``s`` (weighted
    by ``weights`` (S, T)):

    - ``derivatives`` False: ``G = B'WB``, ``b = B'W(y - dark)``, the bounded amplitudes
      ``amp`` (``0 <= amp <= amax``, coordinate descent, ``sweeps``) and ``chi2`` = the
      weighted squared residual (``sq`` = the weighted square of ``y - dark``);
    - True, with ``amp`` given: ``M = D'WD`` (``D_l = dB_l / dtau``), ``grad = D'W r``
      (r the residual) and ``chi2`` (of every bin, as above).
    """
    n, S = tau.shape
    T = counts.shape[1]
    for s in numba.prange(S):
        j0 = np.empty(n, np.int64)
        j1 = np.empty(n, np.int64)
        first, last, width = T, 0, 1
        for l in range(n):
            j0[l] = min(max(int(math.floor((tau[l, s] + lo - t0) / bin_width)), 0), T)
            j1[l] = max(min(int(math.ceil((tau[l, s] + hi - t0) / bin_width)), T), j0[l])
            first, last = min(first, j0[l]), max(last, j1[l])
            width = max(width, j1[l] - j0[l])
        B = np.empty((n, width))       # B[l, i]: bin j0[l] + i
        D = np.empty((n, width))
        for l in range(n):
            c0, d0 = _cdf_density(t0 + j0[l] * bin_width - tau[l, s], table)
            for j in range(j0[l], j1[l]):
                c1, d1 = _cdf_density(t0 + (j + 1) * bin_width - tau[l, s], table)
                B[l, j - j0[l]] = c1 - c0
                D[l, j - j0[l]] = d0 - d1
                c0, d0 = c1, d1
        if not derivatives:
            for l in range(n):
                acc = 0.0
                for j in range(j0[l], j1[l]):
                    acc += weights[s, j] * B[l, j - j0[l]] * (counts[s, j] - dark[s])
                b[s, l] = acc
                for m in range(l, n):
                    g = 0.0
                    for j in range(max(j0[l], j0[m]), min(j1[l], j1[m])):
                        g += weights[s, j] * B[l, j - j0[l]] * B[m, j - j0[m]]
                    G[s, l, m] = g
                    G[s, m, l] = g
            _bounded_amplitudes(G, b, amax, amp, s, sweeps)
            f = sq[s]
            for l in range(n):
                f -= 2.0 * amp[s, l] * b[s, l]
                for m in range(n):
                    f += amp[s, l] * G[s, l, m] * amp[s, m]
            chi2[s] = f
            continue
        r = np.empty(max(last - first, 0))
        for j in range(first, last):
            r[j - first] = counts[s, j] - dark[s]
        for l in range(n):
            if amp[s, l] != 0.0:
                for j in range(j0[l], j1[l]):
                    r[j - first] -= amp[s, l] * B[l, j - j0[l]]
        f = sq[s]          # the bins beyond every pulse as in sq, the rest replaced
        for j in range(first, last):
            e = counts[s, j] - dark[s]
            f += weights[s, j] * (r[j - first] * r[j - first] - e * e)
        chi2[s] = f
        for l in range(n):
            acc = 0.0
            for j in range(j0[l], j1[l]):
                acc += weights[s, j] * D[l, j - j0[l]] * r[j - first]
            grad[s, l] = acc
            for m in range(l, n):
                mm = 0.0
                for j in range(max(j0[l], j0[m]), min(j1[l], j1[m])):
                    mm += weights[s, j] * D[l, j - j0[l]] * D[m, j - j0[m]]
                M[s, l, m] = mm
                M[s, m, l] = mm
