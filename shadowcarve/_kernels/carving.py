"""Carving kernels: per-voxel lit and shadowed evidence of thin and thick rays.

See :func:`shadowcarve.carve.count_ray_evidence` for the rule. Each kernel accumulates
into ``lit_out[c]`` / ``shadow_out[c]``, one row per parallel chunk ``c`` of the rays.
"""

import math

import numba
import numpy as np

from .traversal import center_distance2, chunk_range, dda_scratch, ray_voxels


@numba.njit(parallel=True, cache=True)
def count_thin(starts, ends, lit_weight, origin, h, nx, ny, nz, r_lit, lit_out, shadow_out):
    """Thin rays: a lit ray carves the voxels it crosses within ``r_lit`` (metres) of the
    centre, a shadowed ray marks every voxel it crosses."""
    n_rays = starts.shape[0]
    chunks = lit_out.shape[0]
    for c in numba.prange(chunks):
        bi, bijk, b0, b1 = dda_scratch(nx, ny, nz)
        r2 = r_lit * r_lit
        lo, hi = chunk_range(c, chunks, n_rays)
        for r in range(lo, hi):
            n = ray_voxels(starts[r], ends[r], origin, h, nx, ny, nz, bi, bijk, b0, b1)
            w = lit_weight[r]
            if w > 0.0:
                for q in range(n):
                    if center_distance2(starts[r], ends[r], bijk[q, 0], bijk[q, 1], bijk[q, 2],
                                        origin, h) <= r2:
                        lit_out[c, bi[q]] += w
            else:
                for q in range(n):
                    shadow_out[c, bi[q]] += 1


#: Band (in squared voxels) around the tube's boundary inside which a voxel is decided by
#: the exact segment distance instead of the per-row quadratic (round-off safety).
TUBE_BAND = 1e-6


@numba.njit(cache=True, inline="always")
def segment_reach2(p0, d, dd, i, j, k, origin, h, r0, r1, r_floor):
    """Squared distance from the centre of voxel (i, j, k) to the segment p0 -> p0 + d,
    and the squared radius of a cone ray there: ``max(r0 + (r1 - r0) t, r_floor)``, t the
    parameter of the closest point."""
    c0 = origin[0] + (i + 0.5) * h
    c1 = origin[1] + (j + 0.5) * h
    c2 = origin[2] + (k + 0.5) * h
    ts = ((c0 - p0[0]) * d[0] + (c1 - p0[1]) * d[1] + (c2 - p0[2]) * d[2]) / dd
    if ts < 0.0:
        ts = 0.0
    elif ts > 1.0:
        ts = 1.0
    e0 = p0[0] + ts * d[0] - c0
    e1 = p0[1] + ts * d[1] - c1
    e2 = p0[2] + ts * d[2] - c2
    rad = r0 + (r1 - r0) * ts
    if rad < r_floor:
        rad = r_floor
    return e0 * e0 + e1 * e1 + e2 * e2, rad * rad


@numba.njit(cache=True, inline="always")
def exact_voxel(row, w, flat, p0, d, dd, ijk, ax, i, b1, j, b2, k, origin, h, r0, r1,
                r_floor):
    """Add ``w`` to ``row[flat]`` if the voxel (i along ax, j along b1, k along b2) lies
    within the cone ray's reach (see :func:`segment_reach2`)."""
    ijk[ax] = i
    ijk[b1] = j
    ijk[b2] = k
    dist2, reach2 = segment_reach2(p0, d, dd, ijk[0], ijk[1], ijk[2], origin, h, r0, r1,
                                   r_floor)
    if dist2 <= reach2:
        row[flat] += w


@numba.njit(cache=True, inline="always")
def tube(row, w, p0, d, dd, ijk, origin, h, nn, strides, r0, r1, r_floor, r_max):
    """Add ``w`` to every voxel whose centre lies within ``max(r_floor, r0 + (r1 - r0) t)``
    of the segment p0 -> p0 + d (see :func:`count_thick`); ``r_max`` bounds that radius.

    Slice by slice along the ray's dominant axis, the squared distance of a voxel centre
    to the *line* is a quadratic form of its offset in the slice (an ellipse), so each
    row of the slice holds the candidates in one chord, found with one square root; the
    radius is bounded over the slice (its centres' closest points lie within ``dt`` of
    the slice's ``t``). A voxel is in for sure where that distance is below the smallest
    radius by :data:`TUBE_BAND`, out above the largest; the few in between, and every
    candidate of a slice whose closest points may fall beyond an end of the segment
    (where the distance to the segment exceeds that to the line), are decided by
    :func:`segment_reach2`. So the voxels and their order of summation are those of the
    per-voxel test. Coordinates below are in voxels (voxel k's centre at k).
    """
    ax = 0
    if abs(d[1]) > abs(d[ax]):
        ax = 1
    if abs(d[2]) > abs(d[ax]):
        ax = 2
    # rows along the other axis the ray moves most along (the ellipse's long axis)
    b1 = (ax + 1) % 3
    b2 = (ax + 2) % 3
    if abs(d[b1]) > abs(d[b2]):
        b1, b2 = b2, b1
    norm = math.sqrt(dd)
    u_ax, u1, u2 = d[ax] / norm, d[b1] / norm, d[b2] / norm
    # squared distance to the line in a slice: qc v1^2 - 2 u1 u2 v1 v2 + qa v2^2
    qa = 1.0 - u2 * u2
    qc = 1.0 - u1 * u1
    inv_qa = 1.0 / qa
    qm = u1 * u2 * inv_qa               # the chord of row v1 is centred at v2 = qm v1
    ua2 = u_ax * u_ax
    e1 = math.sqrt(1.0 + u1 * u1 / ua2) * (1.0 + 1e-9)   # half-extent of the ellipse in v1
    inv_h = 1.0 / h
    # |t - t_slice| of a centre within r_max of the line (the ellipse in t), with a margin
    dt = r_max * math.sqrt(max(1.0 - ua2, 0.0)) / (abs(u_ax) * norm) * (1.0 + 1e-9) + 1e-12
    slope = r1 - r0
    n1, n2 = nn[b1], nn[b2]
    s_ax, s1, s2 = strides[ax], strides[b1], strides[b2]
    lo_x = min(p0[ax], p0[ax] + d[ax]) - r_max - 1e-9 * h
    hi_x = max(p0[ax], p0[ax] + d[ax]) + r_max + 1e-9 * h
    i_lo = max(int(math.ceil((lo_x - origin[ax]) * inv_h - 0.5)), 0)
    i_hi = min(int(math.floor((hi_x - origin[ax]) * inv_h - 0.5)), nn[ax] - 1)
    if i_lo > i_hi:
        return
    # the line at the centre plane of slice i_lo, and its steps per slice
    t = (origin[ax] + (i_lo + 0.5) * h - p0[ax]) / d[ax]
    t_step = h / d[ax]
    c1 = (p0[b1] - origin[b1]) * inv_h - 0.5      # voxel-centre coordinates
    c2 = (p0[b2] - origin[b2]) * inv_h - 0.5
    m1 = d[b1] * inv_h
    m2 = d[b2] * inv_h
    for i in range(i_lo, i_hi + 1):
        ta = t - dt
        tb = t + dt
        exact_all = ta < 0.0 or tb > 1.0
        ra = r0 + slope * min(max(ta, 0.0), 1.0)
        rb = r0 + slope * min(max(tb, 0.0), 1.0)
        r_out = max(max(ra, rb), r_floor) * inv_h
        hi2 = r_out * r_out + TUBE_BAND
        r_in = max(min(ra, rb), r_floor) * inv_h
        lo2 = r_in * r_in - TUBE_BAND
        q1 = c1 + t * m1
        q2 = c2 + t * m2
        t += t_step
        if r_out <= 0.0:
            continue
        ext = (r_out + 1e-6) * e1
        j_lo = max(int(math.ceil(q1 - ext)), 0)
        j_hi = min(int(math.floor(q1 + ext)), n1 - 1)
        for j in range(j_lo, j_hi + 1):
            v1 = j - q1
            # in row j, f(v) = qa (v - vmid)^2 + qc v1^2 - qa vmid^2: the chord f <= hi2
            vmid = qm * v1
            f0 = qc * v1 * v1
            f1 = -2.0 * qa * vmid
            arg = (hi2 - f0) * inv_qa + vmid * vmid
            if arg < 0.0:
                continue
            half = math.sqrt(arg)
            x = q2 + vmid
            ka = max(int(math.ceil(x - half)), 0)
            kb = min(int(math.floor(x + half)), n2 - 1)
            if ka > kb:
                continue
            base = i * s_ax + j * s1
            if not exact_all:
                # f is convex along the row: the voxels from the ends inwards with
                # lo2 < f <= hi2 (if any) are decided exactly, the rest are in
                while ka <= kb:
                    v = ka - q2
                    if (qa * v + f1) * v + f0 <= lo2:
                        break
                    exact_voxel(row, w, base + ka * s2, p0, d, dd, ijk, ax, i, b1, j, b2, ka,
                                origin, h, r0, r1, r_floor)
                    ka += 1
                while kb > ka:
                    v = kb - q2
                    if (qa * v + f1) * v + f0 <= lo2:
                        break
                    exact_voxel(row, w, base + kb * s2, p0, d, dd, ijk, ax, i, b1, j, b2, kb,
                                origin, h, r0, r1, r_floor)
                    kb -= 1
                for k in range(ka, kb + 1):
                    row[base + k * s2] += w
            else:
                for k in range(ka, kb + 1):
                    exact_voxel(row, w, base + k * s2, p0, d, dd, ijk, ax, i, b1, j, b2, k,
                                origin, h, r0, r1, r_floor)


@numba.njit(parallel=True, cache=True)
def count_thick(starts, ends, lit_weight, origin, h, shape, r_lit, r0, r1, lit_out,
                shadow_out):
    """Like count_thin, for rays of radius ``r0 + (r1 - r0) t`` (a cone along the ray).

    A lit ray carves the voxels whose centre lies within ``max(r_lit, radius)`` of it; a
    shadowed ray marks the voxels whose centre lies within its radius and those it crosses
    (the DDA, as thin rays). The radius is taken at the closest point of the segment, so
    the result is that of testing every voxel centre against every segment
    (:func:`segment_reach2`); :func:`tube` finds those voxels without visiting the others.
    """
    n_rays = starts.shape[0]
    chunks = lit_out.shape[0]
    nn = (shape[0], shape[1], shape[2])
    strides = (shape[1] * shape[2], shape[2], 1)
    r_big = max(r0, r1)
    for c in numba.prange(chunks):
        bi, bijk, b0, b1_ = dda_scratch(shape[0], shape[1], shape[2])
        p0 = np.empty(3)
        d = np.empty(3)
        ijk = np.empty(3, np.int64)
        r_lo, r_hi = chunk_range(c, chunks, n_rays)
        for r in range(r_lo, r_hi):
            dd = 0.0
            for q in range(3):
                p0[q] = starts[r, q]
                d[q] = ends[r, q] - starts[r, q]
                dd += d[q] * d[q]
            if dd == 0.0:
                continue
            w = lit_weight[r]
            if w > 0.0:
                tube(lit_out[c], w, p0, d, dd, ijk, origin, h, nn, strides, r0, r1, r_lit,
                     max(r_big, r_lit))
            else:
                # the voxels it crosses that the tube below leaves out, then the tube
                n = ray_voxels(starts[r], ends[r], origin, h, shape[0], shape[1], shape[2],
                               bi, bijk, b0, b1_)
                for q in range(n):
                    dist2, reach2 = segment_reach2(p0, d, dd, bijk[q, 0], bijk[q, 1],
                                                   bijk[q, 2], origin, h, r0, r1, 0.0)
                    if not dist2 <= reach2:
                        shadow_out[c, bi[q]] += 1
                if r_big > 0.0:
                    tube(shadow_out[c], np.uint32(1), p0, d, dd, ijk, origin, h, nn, strides,
                         r0, r1, 0.0, r_big)
