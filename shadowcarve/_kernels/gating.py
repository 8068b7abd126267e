"""Gating kernels: gate statistics and the lit / shadowed evidence of every ray.

The model and the decisions are described in :mod:`shadowcarve.gating`; these are its
hot loops, one detector per parallel iteration.
"""

import math

import numba
import numpy as np

from .pulses import edge_mass, irf_window, window_mass

#: Clusters of up to this many rays are enumerated exactly (binary visibilities).
MAX_ENUMERATE = 12
#: Floor of the modelled counts per bin (keeps the Poisson likelihood finite).
D_FLOOR = 1e-9

@numba.njit(parallel=True, cache=True)
def gate_stats(counts, taus, weights, irf, g, t0, bw, out_sum, out_n, gate_sum, gate_n,
                  expect, iso, ray_sum, ray_n, ray_mass):
    """Per detector: counts outside / inside the union of its gates, expected mass; per
    ray: whether its gate overlaps no other gate, and its gated counts and mass."""
    S, nb = counts.shape
    m = taus.shape[0]
    for s in numba.prange(S):
        mark = np.zeros(nb, np.bool_)
        ga = np.empty(m, np.int64)
        gb = np.empty(m, np.int64)
        e = 0.0
        for j in range(m):
            a, b = irf_window(taus[j, s], irf, g, t0, bw, nb)
            ga[j] = a
            gb[j] = max(a, b)
            for i in range(a, b):
                mark[i] = True
            mass = 0.0
            if b > a:
                mass = window_mass(taus[j, s], irf, t0, bw, a, b)
            ray_mass[j, s] = weights[j, s] * mass
            e += weights[j, s] * mass
        order = np.argsort(ga)
        prev_hi = -1
        for q in range(m):
            j = order[q]
            alone = ga[j] >= prev_hi and gb[j] > ga[j]
            if q + 1 < m and ga[order[q + 1]] < gb[j]:
                alone = False
            iso[j, s] = alone
            if gb[j] > prev_hi:
                prev_hi = gb[j]
            c = 0.0
            for i in range(ga[j], gb[j]):
                c += float(counts[s, i])
            ray_sum[j, s] = c
            ray_n[j, s] = gb[j] - ga[j]
        so = 0.0
        no = 0
        si = 0.0
        ni = 0
        for i in range(nb):
            c = float(counts[s, i])
            if mark[i]:
                si += c
                ni += 1
            else:
                so += c
                no += 1
        out_sum[s] = so
        out_n[s] = no
        gate_sum[s] = si
        gate_n[s] = ni
        expect[s] = e


@numba.njit(cache=True)
def poisson_nll(n, lam, lo, hi):
    f = 0.0
    for i in range(lo, hi):
        f += lam[i]
        if n[i] > 0:
            f -= n[i] * math.log(lam[i])
    return f


@numba.njit(cache=True)
def coord_newton(j, v, H, ga, gb, n, lam, fixed):
    """Minimise the Poisson NLL over v_j in [0, 1] with the others fixed; updates lam."""
    if fixed[j]:
        return 0.0
    old = v[j]
    x = old
    for _ in range(3):
        d1 = 0.0
        d2 = 0.0
        for i in range(ga[j], gb[j]):
            h = H[j, i]
            if h == 0.0:
                continue
            ratio = n[i] / lam[i]
            d1 += h * (1.0 - ratio)
            d2 += h * h * ratio / lam[i]
        if d2 <= 0.0:
            new = 0.0 if d1 > 0.0 else 1.0
        else:
            new = x - d1 / d2
            if new < 0.0:
                new = 0.0
            elif new > 1.0:
                new = 1.0
        if new != x:
            for i in range(ga[j], gb[j]):
                lam[i] += H[j, i] * (new - x)
                if lam[i] < D_FLOOR:
                    lam[i] = D_FLOOR
        if abs(new - x) < 1e-9:
            x = new
            break
        x = new
    v[j] = x
    return abs(x - old)


@numba.njit(cache=True)
def fit_visibilities(v, H, ga, gb, n, lam, fixed, members, max_sweeps, tol):
    for _ in range(max_sweeps):
        change = 0.0
        for q in range(members.shape[0]):
            c = coord_newton(members[q], v, H, ga, gb, n, lam, fixed)
            if c > change:
                change = c
        if change < tol:
            break


@numba.njit(cache=True)
def poisson_term(lam, n):
    if n > 0:
        return lam - n * math.log(lam)
    return lam


@numba.njit(cache=True)
def enumerate_cluster(members, H, la, lb, n, d, llr_out, vis_out):
    """Exact binary profile likelihoods of a small cluster (Gray-code enumeration).

    Visibility is binary for an opaque object, so for ray r the evidence is
    ``min_{v in {0,1}^c, v_r = 0} F(v) - min_{v, v_r = 1} F(v)`` with F the Poisson NLL.
    """
    c = members.shape[0]
    width = n.shape[0]
    lam = np.full(width, d)
    f = 0.0
    for i in range(width):
        f += poisson_term(lam[i], n[i])
    best0 = np.full(c, np.inf)
    best1 = np.full(c, np.inf)
    best = np.inf
    best_code = 0
    code = 0
    for step in range(1 << c):
        if step > 0:
            r = 0  # the bit that changes between Gray codes step-1 and step
            while not (step >> r) & 1:
                r += 1
            j = members[r]
            sign = 1.0 if not (code >> r) & 1 else -1.0
            code ^= 1 << r
            for i in range(la[j], lb[j]):
                f -= poisson_term(lam[i], n[i])
                lam[i] += sign * H[j, i]
                if lam[i] < d:
                    lam[i] = d
                f += poisson_term(lam[i], n[i])
        for r in range(c):
            if (code >> r) & 1:
                if f < best1[r]:
                    best1[r] = f
            elif f < best0[r]:
                best0[r] = f
        if f < best:
            best = f
            best_code = code
    for r in range(c):
        llr_out[members[r]] = best0[r] - best1[r]
        vis_out[members[r]] = float((best_code >> r) & 1)


@numba.njit(cache=True, inline="always")
def alone_evidence(counts, s, a, b, A, tau, d, irf, t0, bw):
    """(evidence, visibility) of a ray alone in its gate, bins ``a:b`` of detector s:
    the Poisson log-likelihood ratio of lit (dark ``d`` + ``A`` times the response) to
    shadowed (``d``), and the clipped least-squares visibility (NaN without mass)."""
    ev = 0.0
    num = 0.0
    den = 0.0
    lo = edge_mass(tau, irf, t0, bw, a)
    for i in range(a, b):
        up = edge_mass(tau, irf, t0, bw, i + 1)
        h = up - lo                 # window_mass(tau, irf, t0, bw, i, i + 1)
        lo = up
        lam1 = d + A * h
        nn = float(counts[s, i])
        ev += -(lam1 - d)
        if nn > 0:
            ev += nn * math.log(lam1 / d)
        num += nn - d
        den += A * h
    return ev, (min(max(num / den, 0.0), 1.0) if den > 0 else np.nan)


@numba.njit(parallel=True, cache=True)
def gate_evidence(counts, taus, amps, dark, irf, g, t0, bw, llr, vis, isolated):
    """Evidence and visibility of every ray of one measurement (see module docstring)."""
    S, nb = counts.shape
    m = taus.shape[0]
    for s in numba.prange(S):
        d = max(dark[s], D_FLOOR)
        if m == 1:              # one spot per measurement: no clusters to find
            a, b = irf_window(taus[0, s], irf, g, t0, bw, nb)
            llr[0, s], vis[0, s] = alone_evidence(counts, s, a, max(a, b), amps[0, s],
                                                  taus[0, s], d, irf, t0, bw)
            isolated[0, s] = True
            continue
        order = np.argsort(taus[:, s])
        ga = np.empty(m, np.int64)
        gb = np.empty(m, np.int64)
        for j in range(m):
            a, b = irf_window(taus[j, s], irf, g, t0, bw, nb)
            ga[j] = a
            gb[j] = max(a, b)
        q = 0
        while q < m:
            # cluster: consecutive rays (in time order) whose gates overlap
            start = q
            hi = gb[order[q]]
            q += 1
            while q < m and ga[order[q]] < hi:
                if gb[order[q]] > hi:
                    hi = gb[order[q]]
                q += 1
            members = order[start:q]
            c = members.shape[0]
            if c == 1:
                j = members[0]
                llr[j, s], vis[j, s] = alone_evidence(counts, s, ga[j], gb[j], amps[j, s],
                                                      taus[j, s], d, irf, t0, bw)
                isolated[j, s] = True
                continue
            # several rays share bins: bounded Poisson fit with profile likelihoods
            lo = nb
            up = 0
            for r in range(c):
                lo = min(lo, ga[members[r]])
                up = max(up, gb[members[r]])
            width = up - lo
            H = np.zeros((m, width))
            la = np.empty(m, np.int64)
            lb = np.empty(m, np.int64)
            for r in range(c):
                j = members[r]
                la[j] = ga[j] - lo
                lb[j] = gb[j] - lo
                for i in range(ga[j], gb[j]):
                    tau = taus[j, s]
                    H[j, i - lo] = amps[j, s] * window_mass(tau, irf, t0, bw, i, i + 1)
            n = np.empty(width)
            for i in range(width):
                n[i] = float(counts[s, lo + i])
            if c <= MAX_ENUMERATE:
                enumerate_cluster(members, H, la, lb, n, d, llr[:, s], vis[:, s])
                for r in range(c):
                    isolated[members[r], s] = False
                continue
            fixed = np.zeros(m, np.bool_)
            v = np.zeros(m)
            for r in range(c):
                v[members[r]] = 1.0
            lam = np.full(width, d)
            for r in range(c):
                j = members[r]
                for i in range(la[j], lb[j]):
                    lam[i] += H[j, i]
            fit_visibilities(v, H, la, lb, n, lam, fixed, members, 100, 1e-5)
            for r in range(c):
                j = members[r]
                vis[j, s] = v[j]
                isolated[j, s] = False
            vglob = v.copy()
            lamglob = lam.copy()
            # profiles: the rays whose gates overlap j's gate are re-fitted
            for r in range(c):
                j = members[r]
                near = np.empty(c, np.int64)
                nn_ = 0
                for r2 in range(c):
                    j2 = members[r2]
                    if lb[j2] > la[j] and la[j2] < lb[j]:
                        near[nn_] = j2
                        nn_ += 1
                near = near[:nn_]
                # bins that the near rays touch: elsewhere both hypotheses give the same lam
                blo = width
                bhi = 0
                for r2 in range(nn_):
                    blo = min(blo, la[near[r2]])
                    bhi = max(bhi, lb[near[r2]])
                f = np.empty(2)
                for hyp in range(2):
                    if vglob[j] == hyp:   # the global fit holds j there: its own minimum
                        f[hyp] = poisson_nll(n, lamglob, blo, bhi)
                        continue
                    v2 = vglob.copy()
                    lam2 = lamglob.copy()
                    for i in range(la[j], lb[j]):
                        lam2[i] += H[j, i] * (hyp - v2[j])
                        if lam2[i] < D_FLOOR:
                            lam2[i] = D_FLOOR
                    v2[j] = float(hyp)
                    fixed[j] = True
                    fit_visibilities(v2, H, la, lb, n, lam2, fixed, near, 20, 1e-4)
                    fixed[j] = False
                    f[hyp] = poisson_nll(n, lam2, blo, bhi)
                llr[j, s] = f[0] - f[1]
