"""Carving kernels: per-voxel lit and shadowed evidence of thin and thick rays.

See :func:`shadowcarve.carve.count_ray_evidence` for the rule. Each kernel accumulates
into ``lit_out[c]`` / ``shadow_out[c]``, one row per parallel chunk ``c`` of the rays.
"""

import math

import numba
import numpy as np

from .traversal import center_distance2, chunk_range, clip_box, dda_scratch, ray_voxels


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


@numba.njit(parallel=True, cache=True)
def count_thick(starts, ends, lit_weight, origin, h, shape, r_lit, r0, r1, lit_out,
                        shadow_out):
    """Like count_thin, for rays of radius r0 + (r1 - r0) t (a cone along the ray).

    Candidate voxels are visited slice by slice along the ray's dominant axis, so each
    voxel is considered once per ray. A lit ray carves a voxel whose centre lies within
    max(r_lit, radius) of it; a shadowed ray marks a voxel it crosses or whose centre lies
    within its radius.
    """
    n_rays = starts.shape[0]
    chunks = lit_out.shape[0]
    r_max = max(r0, r1, r_lit)
    ny = shape[1]
    nz = shape[2]
    for c in numba.prange(chunks):
        p0 = np.empty(3)
        d = np.empty(3)
        lo = np.empty(3, np.int64)
        hi = np.empty(3, np.int64)
        idx = np.empty(3, np.int64)
        r_lo, r_hi = chunk_range(c, chunks, n_rays)
        for r in range(r_lo, r_hi):
            dd = 0.0
            for q in range(3):
                p0[q] = starts[r, q]
                d[q] = ends[r, q] - starts[r, q]
                dd += d[q] * d[q]
            if dd == 0.0:
                continue
            # the segment's bounding box grown by r_max + h, in voxel indices
            empty = False
            for q in range(3):
                a = min(p0[q], p0[q] + d[q]) - r_max - h
                b = max(p0[q], p0[q] + d[q]) + r_max + h
                lo[q] = max(int(math.floor((a - origin[q]) / h)), 0)
                hi[q] = min(int(math.floor((b - origin[q]) / h)), shape[q] - 1)
                if lo[q] > hi[q]:
                    empty = True
            if empty:
                continue
            ax = 0
            if abs(d[1]) > abs(d[ax]):
                ax = 1
            if abs(d[2]) > abs(d[ax]):
                ax = 2
            b1 = (ax + 1) % 3
            b2 = (ax + 2) % 3
            w = lit_weight[r]
            for i in range(lo[ax], hi[ax] + 1):
                plane = origin[ax] + (i + 0.5) * h
                t = (plane - p0[ax]) / d[ax]
                if t < 0.0:
                    t = 0.0
                elif t > 1.0:
                    t = 1.0
                q1 = p0[b1] + t * d[b1]
                q2 = p0[b2] + t * d[b2]
                # the radius over this slab (the ray advances h / |d_ax| in t across it)
                dt = h / abs(d[ax])
                reach = max(r0 + (r1 - r0) * min(t + dt, 1.0),
                            r0 + (r1 - r0) * max(t - dt, 0.0), r_lit) + h
                j_lo = max(lo[b1], int(math.floor((q1 - reach - origin[b1]) / h)))
                j_hi = min(hi[b1], int(math.floor((q1 + reach - origin[b1]) / h)))
                k_lo = max(lo[b2], int(math.floor((q2 - reach - origin[b2]) / h)))
                k_hi = min(hi[b2], int(math.floor((q2 + reach - origin[b2]) / h)))
                idx[ax] = i
                for j in range(j_lo, j_hi + 1):
                    idx[b1] = j
                    for k in range(k_lo, k_hi + 1):
                        idx[b2] = k
                        # closest point of the segment to the voxel centre
                        dot = 0.0
                        for q in range(3):
                            dot += (origin[q] + (idx[q] + 0.5) * h - p0[q]) * d[q]
                        ts = dot / dd
                        if ts < 0.0:
                            ts = 0.0
                        elif ts > 1.0:
                            ts = 1.0
                        dist2 = 0.0
                        for q in range(3):
                            e = p0[q] + ts * d[q] - (origin[q] + (idx[q] + 0.5) * h)
                            dist2 += e * e
                        rad = r0 + (r1 - r0) * ts
                        flat = (idx[0] * ny + idx[1]) * nz + idx[2]
                        if w > 0.0:
                            reach = rad if rad > r_lit else r_lit
                            if dist2 <= reach * reach:
                                lit_out[c, flat] += w
                        else:
                            hit = dist2 <= rad * rad
                            if not hit:
                                ta, tb = clip_box(
                                    p0[0], p0[1], p0[2], d[0], d[1], d[2],
                                    origin[0] + idx[0] * h, origin[1] + idx[1] * h,
                                    origin[2] + idx[2] * h, origin[0] + (idx[0] + 1) * h,
                                    origin[1] + (idx[1] + 1) * h, origin[2] + (idx[2] + 1) * h)
                                hit = (tb - ta) * math.sqrt(dd) > 1e-9 * h
                            if hit:
                                shadow_out[c, flat] += 1
