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
def change_delta(j, sj, j2, s2, H, la, lb, n, lam, loglam, invlam, d, exact):
    """Change of the Poisson NLL when ray j's pulse is added with sign ``sj`` and ray
    j2's with sign ``s2`` (``s2 = 0``: j alone), or, with ``exact`` False, a lower bound
    of it without logarithms: per bin, with ``x = dlam / lam > -1``,
    ``log(1 + x) <= x - x^2 / 2`` for x <= 0 and ``<= x - x^2 / (2 (1 + x))`` for x > 0."""
    lo = la[j]
    hi = lb[j]
    if s2 != 0.0:
        lo = min(lo, la[j2])
        hi = max(hi, lb[j2])
    df = 0.0
    if not exact:       # branch-free: a bin without a change or without counts adds 0
        if s2 == 0.0 and sj < 0.0:      # x <= 0 in every bin: the bound's denominator is 1
            for i in range(lo, hi):
                dl = -H[j, i]
                x = dl * invlam[i]
                df += dl - n[i] * (x - 0.5 * x * x)
            return df
        if s2 == 0.0:
            for i in range(lo, hi):
                dl = sj * H[j, i]
                x = dl * invlam[i]
                df += dl - n[i] * (x - 0.5 * x * x / (1.0 + max(x, 0.0)))
            return df
        for i in range(lo, hi):
            dl = sj * H[j, i] + s2 * H[j2, i]
            x = dl * invlam[i]
            df += dl - n[i] * (x - 0.5 * x * x / (1.0 + max(x, 0.0)))
        return df
    for i in range(lo, hi):
        dl = sj * H[j, i]
        if s2 != 0.0:
            dl += s2 * H[j2, i]
        if dl == 0.0:
            continue
        new = max(lam[i] + dl, d)
        df += new - lam[i]
        if n[i] > 0:
            df -= n[i] * (math.log(new) - loglam[i])
    return df


@numba.njit(cache=True, inline="always")
def apply_flip(j, v, H, la, lb, lam, loglam, invlam, d):
    """Flip v_j and update the bins' expected counts, their logarithms and inverses."""
    sign = 1.0 - 2.0 * v[j]
    for i in range(la[j], lb[j]):
        h = H[j, i]
        if h == 0.0:
            continue
        lam[i] = max(lam[i] + sign * h, d)
        loglam[i] = math.log(lam[i])
        invlam[i] = 1.0 / lam[i]
    v[j] = 1.0 - v[j]


@numba.njit(cache=True, inline="always")
def flip_change(j, v, H, la, lb, n, lam, loglam, invlam, d):
    """Flip v_j as :func:`apply_flip` and return the change of the Poisson NLL as
    :func:`change_delta` (exact) gives it: one logarithm a changed bin for both."""
    sign = 1.0 - 2.0 * v[j]
    df = 0.0
    for i in range(la[j], lb[j]):
        h = H[j, i]
        if h == 0.0:
            continue
        new = max(lam[i] + sign * h, d)
        lognew = math.log(new)
        df += new - lam[i]
        if n[i] > 0:
            df -= n[i] * (lognew - loglam[i])
        lam[i] = new
        loglam[i] = lognew
        invlam[i] = 1.0 / new
    v[j] = 1.0 - v[j]
    return df


@numba.njit(cache=True, inline="always")
def gates_within(j, j2, la, lb, thirds):
    """Whether the gates of rays j and j2 share at least ``thirds`` thirds of the longer
    one: gates span six standard deviations (three either side of the pulse), so 2: the
    pulses lie within about two standard deviations, 1: within about four."""
    ov = min(lb[j], lb[j2]) - max(la[j], la[j2])
    return 3 * ov >= thirds * max(lb[j] - la[j], lb[j2] - la[j2])


@numba.njit(cache=True, inline="always")
def mark_stale(rays, lo, hi, la, lb, clean):
    """Rays of ``rays`` whose gates meet the bins ``lo:hi``: their flips' changes of F
    are no longer known (``clean`` False)."""
    for q in range(rays.shape[0]):
        j = rays[q]
        if la[j] < hi and lb[j] > lo:
            clean[j] = False


@numba.njit(cache=True)
def binary_descent(v, H, la, lb, n, lam, loglam, invlam, d, rays, fixed, max_sweeps):
    """Local search over binary visibilities of ``rays`` (not ``fixed``): single flips
    until none lowers F, then swaps of two rays of opposite visibility whose pulses lie
    within about two standard deviations (a pulse moved to its neighbour; pulses further
    apart are told apart by single flips), until neither lowers it. A move is evaluated
    exactly only where a lower bound of its change (:func:`change_delta`) is negative,
    and a single flip is evaluated again only once a move has changed the expected counts
    in its gate (the same moves, in the same order, as evaluating every flip every
    sweep). Returns the change of F."""
    total = 0.0
    k = rays.shape[0]
    clean = np.zeros(H.shape[0], np.bool_)     # flip known not to lower F
    for _ in range(max_sweeps):
        moved = False
        for q in range(k):
            j = rays[q]
            if fixed[j] or clean[j]:
                continue
            sj = 1.0 - 2.0 * v[j]
            clean[j] = True
            if change_delta(j, sj, j, 0.0, H, la, lb, n, lam, loglam, invlam, d,
                            False) >= 0.0:
                continue
            df = change_delta(j, sj, j, 0.0, H, la, lb, n, lam, loglam, invlam, d, True)
            if df < -1e-10:
                apply_flip(j, v, H, la, lb, lam, loglam, invlam, d)
                total += df
                moved = True
                mark_stale(rays, la[j], lb[j], la, lb, clean)
                clean[j] = True         # flipping it back raises F by -df
        if moved:
            continue
        for q in range(k):
            j = rays[q]
            if fixed[j]:
                continue
            for q2 in range(q + 1, k):
                j2 = rays[q2]
                if fixed[j2] or v[j2] == v[j] or not gates_within(j, j2, la, lb, 2):
                    continue
                sj = 1.0 - 2.0 * v[j]
                if change_delta(j, sj, j2, -sj, H, la, lb, n, lam, loglam, invlam, d,
                                False) >= 0.0:
                    continue
                df = change_delta(j, sj, j2, -sj, H, la, lb, n, lam, loglam, invlam, d,
                                  True)
                if df < -1e-10:
                    apply_flip(j, v, H, la, lb, lam, loglam, invlam, d)
                    apply_flip(j2, v, H, la, lb, lam, loglam, invlam, d)
                    total += df
                    moved = True
                    mark_stale(rays, min(la[j], la[j2]), max(lb[j], lb[j2]), la, lb, clean)
        if not moved:
            break
    return total


@numba.njit(cache=True, inline="always")
def other_side(j, members, v, H, la, lb, n, lam, loglam, invlam, d, fixed, near, v2, lam2,
               loglam2, invlam2):
    """F of ray j's other side less the cluster's minimum F (v, lam, ...): v_j flipped
    and the rays within about four standard deviations of it searched again, in the
    scratch ``v2``, ``lam2``, ``loglam2``, ``invlam2`` (only those rays' entries and
    bins are set). Returns the change, the near rays' count (in ``near``) and their
    bins ``blo:bhi``."""
    nn_ = 0
    blo = n.shape[0]
    bhi = 0
    for r2 in range(members.shape[0]):
        j2 = members[r2]
        # pulses further away hold too little of their mass in j's gate to stand in for it
        if gates_within(j, j2, la, lb, 1):
            near[nn_] = j2
            nn_ += 1
            v2[j2] = v[j2]
            blo = min(blo, la[j2])
            bhi = max(bhi, lb[j2])
    for i in range(blo, bhi):   # the near rays' bins: all the search touches
        lam2[i] = lam[i]
        loglam2[i] = loglam[i]
        invlam2[i] = invlam[i]
    df = flip_change(j, v2, H, la, lb, n, lam2, loglam2, invlam2, d)
    fixed[j] = True
    df += binary_descent(v2, H, la, lb, n, lam2, loglam2, invlam2, d, near[:nn_], fixed, 50)
    fixed[j] = False
    return df, nn_, blo, bhi


@numba.njit(cache=True)
def binary_cluster(members, H, la, lb, n, d, llr_out, vis_out):
    """Binary profile likelihoods of a large cluster by local search (see
    :func:`enumerate_cluster` for the exact rule on small ones).

    The cluster's minimum over binary visibilities is searched from all rays lit by
    single flips and swaps (:func:`binary_descent`); ray j's other side by
    :func:`other_side`. Where that finds a lower F than the cluster's, it becomes the
    cluster's (searched again from there), and the profiles of the rays near the change
    are taken again (a few passes at most)."""
    c = members.shape[0]
    m = H.shape[0]
    width = n.shape[0]
    v = np.zeros(m)
    lam = np.full(width, d)
    reach = 0
    for r in range(c):
        j = members[r]
        v[j] = 1.0
        reach = max(reach, lb[j] - la[j])
        for i in range(la[j], lb[j]):
            lam[i] += H[j, i]
    loglam = np.log(lam)
    invlam = 1.0 / lam
    fixed = np.zeros(m, np.bool_)
    binary_descent(v, H, la, lb, n, lam, loglam, invlam, d, members, fixed, 200)
    near = np.empty(c, np.int64)
    v2, lam2, loglam2, invlam2 = v.copy(), lam.copy(), loglam.copy(), invlam.copy()
    v_old = v.copy()
    stale = np.ones(c, np.bool_)
    for sweep in range(4):
        changed = False
        for r in range(c):
            if not stale[r]:
                continue
            stale[r] = False
            j = members[r]
            df, nn_, blo, bhi = other_side(j, members, v, H, la, lb, n, lam, loglam, invlam,
                                           d, fixed, near, v2, lam2, loglam2, invlam2)
            llr_out[j] = df if v[j] == 1.0 else -df
            if not (df < -1e-9 and sweep < 3):
                continue
            # the other side is lower: it becomes the cluster's minimum
            v_old[:] = v
            for r2 in range(nn_):
                v[near[r2]] = v2[near[r2]]
            lam[blo:bhi] = lam2[blo:bhi]
            loglam[blo:bhi] = loglam2[blo:bhi]
            invlam[blo:bhi] = invlam2[blo:bhi]
            binary_descent(v, H, la, lb, n, lam, loglam, invlam, d, members, fixed, 200)
            lo_c = width
            hi_c = 0
            for r2 in range(c):
                j2 = members[r2]
                if v[j2] != v_old[j2]:
                    lo_c = min(lo_c, la[j2])
                    hi_c = max(hi_c, lb[j2])
            # profiles that may have used the old states: near rays of near rays
            for r2 in range(c):
                j2 = members[r2]
                if la[j2] < hi_c + 2 * reach and lb[j2] > lo_c - 2 * reach:
                    stale[r2] = True
            changed = True
        if not changed:
            break
    for r in range(c):
        vis_out[members[r]] = v[members[r]]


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
            H = np.empty((m, width))
            la = np.empty(m, np.int64)
            lb = np.empty(m, np.int64)
            reach = 0
            for r in range(c):
                reach = max(reach, gb[members[r]] - ga[members[r]])
            for r in range(c):
                j = members[r]
                la[j] = ga[j] - lo
                lb[j] = gb[j] - lo
                # zeros where the row is read: its bins and a gate either side (a swap's
                # two pulses lie within a third of a gate of each other); the rest of
                # the (m, width) scratch is never read
                H[j, max(la[j] - reach, 0):min(lb[j] + reach, width)] = 0.0
                tau = taus[j, s]
                e0 = edge_mass(tau, irf, t0, bw, ga[j])
                for i in range(ga[j], gb[j]):
                    e1 = edge_mass(tau, irf, t0, bw, i + 1)
                    H[j, i - lo] = amps[j, s] * (e1 - e0)
                    e0 = e1
            n = np.empty(width)
            for i in range(width):
                n[i] = float(counts[s, lo + i])
            if c <= MAX_ENUMERATE:
                enumerate_cluster(members, H, la, lb, n, d, llr[:, s], vis[:, s])
                for r in range(c):
                    isolated[members[r], s] = False
                continue
            binary_cluster(members, H, la, lb, n, d, llr[:, s], vis[:, s])
            for r in range(c):
                isolated[members[r], s] = False
