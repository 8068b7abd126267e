"""Segment-box clipping, the exact 3D DDA and the kernels built on it.

The segment-voxel rule is described in :mod:`shadowcarve.voxels`: a segment crosses a
voxel when it meets the half-open cube over a positive length. Grids are given as
``origin`` (3,) metres, voxel size ``h`` metres and counts ``nx, ny, nz``; flat index
``(i * ny + j) * nz + k``.
"""

import math

import numba
import numpy as np

#: Rays per parallel chunk below which one more chunk is not worth its scratch volume.
RAYS_PER_CHUNK = 1024


def n_chunks(n_rays):
    """Parallel chunks (per-thread accumulation volumes) for ``n_rays`` rays."""
    return max(1, min(numba.get_num_threads(), n_rays // RAYS_PER_CHUNK + 1))


@numba.njit(cache=True, inline="always")
def chunk_range(c, chunks, n):
    """Items ``lo:hi`` of chunk ``c`` of ``chunks`` over ``n`` items."""
    return c * n // chunks, (c + 1) * n // chunks


@numba.njit(cache=True, inline="always")
def dda_scratch(nx, ny, nz):
    """Output buffers of :func:`ray_voxels` large enough for any segment of the grid."""
    m = nx + ny + nz + 3
    return np.empty(m, np.int64), np.empty((m, 3), np.int64), np.empty(m), np.empty(m)


@numba.njit(cache=True, inline="always")
def slab(p, d, lo, hi, ta, tb):
    """Clip the parameter range [ta, tb] of ``p + t d`` to the slab ``[lo, hi)``."""
    if d == 0.0:
        if p < lo or p >= hi:  # half-open cubes
            return 1.0, 0.0
        return ta, tb
    t1 = (lo - p) / d
    t2 = (hi - p) / d
    if t1 > t2:
        t1, t2 = t2, t1
    return max(ta, t1), min(tb, t2)


@numba.njit(cache=True, inline="always")
def clip_box(x, y, z, dx, dy, dz, lx, ly, lz, hx, hy, hz):
    """Parameter range [ta, tb] of p + t d, t in [0, 1], inside the box; ta >= tb if none."""
    ta, tb = slab(x, dx, lx, hx, 0.0, 1.0)
    if ta < tb:
        ta, tb = slab(y, dy, ly, hy, ta, tb)
    if ta < tb:
        ta, tb = slab(z, dz, lz, hz, ta, tb)
    return ta, tb


@numba.njit(cache=True)
def clip_to_box(p0, d, lo, hi):
    """Array form of :func:`clip_box`."""
    return clip_box(p0[0], p0[1], p0[2], d[0], d[1], d[2], lo[0], lo[1], lo[2],
                    hi[0], hi[1], hi[2])


@numba.njit(cache=True, inline="always")
def axis_setup(p, d, o, h, n, ta):
    """Start index, step and parameter of the first boundary crossing along one axis."""
    i = int(math.floor((p + ta * d - o) / h))
    if i < 0:
        i = 0
    elif i > n - 1:
        i = n - 1
    if d > 0.0:
        return i, 1, (o + (i + 1) * h - p) / d
    if d < 0.0:
        return i, -1, (o + i * h - p) / d
    return i, 0, np.inf


@numba.njit(cache=True)
def ray_voxels(p0, p1, origin, h, nx, ny, nz, out_index, out_ijk, out_t0, out_t1):
    """Voxels a segment crosses, in order, by an exact 3D DDA.

    Parameters
    ----------
    p0, p1 : (3,) float
        Segment ends, metres.
    origin : (3,) float
    h : float
        Voxel size.
    nx, ny, nz : int
    out_index : (nx + ny + nz + 3,) int64
        Flat voxel indices (filled).
    out_ijk : (nx + ny + nz + 3, 3) int64
        The same as (i, j, k) (filled).
    out_t0, out_t1 : (nx + ny + nz + 3,) float
        Segment parameters (0 at p0, 1 at p1) where it enters and leaves each voxel.

    Returns
    -------
    n : int
        Number of voxels crossed (with positive length).
    """
    x0, y0, z0 = p0[0], p0[1], p0[2]
    dx, dy, dz = p1[0] - x0, p1[1] - y0, p1[2] - z0
    ox, oy, oz = origin[0], origin[1], origin[2]
    ta, tb = clip_box(x0, y0, z0, dx, dy, dz, ox, oy, oz, ox + nx * h, oy + ny * h,
                      oz + nz * h)
    if ta >= tb:
        return 0
    t_eps = 1e-9 * h / math.sqrt(dx * dx + dy * dy + dz * dz)
    ix, sx, tmx = axis_setup(x0, dx, ox, h, nx, ta)
    iy, sy, tmy = axis_setup(y0, dy, oy, h, ny, ta)
    iz, sz, tmz = axis_setup(z0, dz, oz, h, nz, ta)
    cap = out_index.shape[0]
    t = ta
    n = 0
    while n < cap:
        if tmx <= tmy and tmx <= tmz:
            axis = 0
            t_next = tmx
        elif tmy <= tmz:
            axis = 1
            t_next = tmy
        else:
            axis = 2
            t_next = tmz
        if t_next > tb:
            t_next = tb
        if t_next - t > t_eps:
            out_index[n] = (ix * ny + iy) * nz + iz
            out_ijk[n, 0] = ix
            out_ijk[n, 1] = iy
            out_ijk[n, 2] = iz
            out_t0[n] = t
            out_t1[n] = t_next
            n += 1
        if t_next >= tb:
            break
        if t_next > t:
            t = t_next
        if axis == 0:
            ix += sx
            if ix < 0 or ix >= nx:
                break
            tmx = (ox + (ix + (1 if sx > 0 else 0)) * h - x0) / dx
        elif axis == 1:
            iy += sy
            if iy < 0 or iy >= ny:
                break
            tmy = (oy + (iy + (1 if sy > 0 else 0)) * h - y0) / dy
        else:
            iz += sz
            if iz < 0 or iz >= nz:
                break
            tmz = (oz + (iz + (1 if sz > 0 else 0)) * h - z0) / dz
    return n


@numba.njit(cache=True, inline="always")
def center_distance2(p0, p1, i, j, k, origin, h):
    """Squared distance from the centre of voxel (i, j, k) to the segment p0 -> p1."""
    c0 = origin[0] + (i + 0.5) * h - p0[0]
    c1 = origin[1] + (j + 0.5) * h - p0[1]
    c2 = origin[2] + (k + 0.5) * h - p0[2]
    d0 = p1[0] - p0[0]
    d1 = p1[1] - p0[1]
    d2 = p1[2] - p0[2]
    t = (c0 * d0 + c1 * d1 + c2 * d2) / (d0 * d0 + d1 * d1 + d2 * d2)
    if t < 0.0:
        t = 0.0
    elif t > 1.0:
        t = 1.0
    e0 = t * d0 - c0
    e1 = t * d1 - c1
    e2 = t * d2 - c2
    return e0 * e0 + e1 * e1 + e2 * e2


@numba.njit(cache=True)
def segment_lists(starts, ends, origin, h, nx, ny, nz, counts_only, offsets, index, t0, t1):
    """CSR voxel lists of segments: first the counts (``offsets[r + 1]``), then the lists
    (``counts_only`` False, ``offsets`` the cumulative sums)."""
    bi, bijk, b0, b1 = dda_scratch(nx, ny, nz)
    for r in range(starts.shape[0]):
        n = ray_voxels(starts[r], ends[r], origin, h, nx, ny, nz, bi, bijk, b0, b1)
        if counts_only:
            offsets[r + 1] = n
        else:
            o = offsets[r]
            for q in range(n):
                index[o + q] = bi[q]
                t0[o + q] = b0[q]
                t1[o + q] = b1[q]


@numba.njit(cache=True)
def hits_box(starts, ends, lo, hi, out):
    """out[r] = whether segment r enters the box [lo, hi]."""
    d = np.empty(3)
    for r in range(starts.shape[0]):
        for a in range(3):
            d[a] = ends[r, a] - starts[r, a]
        ta, tb = clip_to_box(starts[r], d, lo, hi)
        out[r] = ta < tb


@numba.njit(parallel=True, cache=True)
def ray_sums(starts, ends, origin, h, nx, ny, nz, volume, out):
    """out[r] = sum of ``volume`` (flat) over the voxels ray r crosses."""
    for r in numba.prange(starts.shape[0]):
        bi, bijk, b0, b1 = dda_scratch(nx, ny, nz)
        n = ray_voxels(starts[r], ends[r], origin, h, nx, ny, nz, bi, bijk, b0, b1)
        acc = 0.0
        for q in range(n):
            acc += volume[bi[q]]
        out[r] = acc


@numba.njit(parallel=True, cache=True)
def ray_spread(starts, ends, origin, h, nx, ny, nz, values, out):
    """out[c, v] += values[r] for every voxel v that ray r crosses (rows c per thread)."""
    n_rays = starts.shape[0]
    chunks = out.shape[0]
    for c in numba.prange(chunks):
        bi, bijk, b0, b1 = dda_scratch(nx, ny, nz)
        lo, hi = chunk_range(c, chunks, n_rays)
        for r in range(lo, hi):
            val = values[r]
            if val == 0.0:
                continue
            n = ray_voxels(starts[r], ends[r], origin, h, nx, ny, nz, bi, bijk, b0, b1)
            for q in range(n):
                out[c, bi[q]] += val


@numba.njit(parallel=True, cache=True)
def first_two_labels(starts, ends, labels, origin, h, nx, ny, nz, first, second):
    """first[r], second[r] = the first two distinct labels > 0 (flat ``labels``) that ray r
    crosses, in order; -1 where there are fewer."""
    for r in numba.prange(starts.shape[0]):
        bi, bijk, b0, b1 = dda_scratch(nx, ny, nz)
        n = ray_voxels(starts[r], ends[r], origin, h, nx, ny, nz, bi, bijk, b0, b1)
        a = -1
        b = -1
        for q in range(n):
            lab = labels[bi[q]]
            if lab == 0 or lab == a:
                continue
            if a < 0:
                a = lab
            else:
                b = lab
                break
        first[r] = a
        second[r] = b


@numba.njit(parallel=True, cache=True)
def pin_runs(starts, ends, occupied, near, max_run, origin, h, nx, ny, nz, out):
    """out[v] = 1 for the voxels v of every ray that crosses ``occupied`` (flat uint8) in one
    run of at most ``max_run[first voxel of the run]`` voxels and ``near`` (a superset of
    ``occupied``) in one run too; other voxels are left as they are."""
    for r in numba.prange(starts.shape[0]):
        bi, bijk, b0, b1 = dda_scratch(nx, ny, nz)
        n = ray_voxels(starts[r], ends[r], origin, h, nx, ny, nz, bi, bijk, b0, b1)
        runs = 0
        near_runs = 0
        first = -1
        last = -1
        was_in = False
        was_near = False
        for q in range(n):
            v = bi[q]
            is_in = occupied[v] != 0
            is_near = near[v] != 0
            if is_near and not was_near:
                near_runs += 1
            if is_in and not was_in:
                runs += 1
                if first < 0:
                    first = q
            if is_in:
                last = q
            was_in = is_in
            was_near = is_near
        if runs != 1 or near_runs != 1 or last - first + 1 > max_run[bi[first]]:
            continue
        for q in range(first, last + 1):
            out[bi[q]] = 1


@numba.njit(parallel=True, cache=True)
def nearest_unblocked(starts, ends, occupied, kept, dist, origin, h, nx, ny, nz, out):
    """out[r] = the flat index of the ``occupied`` voxel with the least ``dist`` (flat)
    that ray r crosses, where it crosses ``occupied`` but no ``kept`` voxel (flat uint8
    both); -1 elsewhere."""
    for r in numba.prange(starts.shape[0]):
        bi, bijk, b0, b1 = dda_scratch(nx, ny, nz)
        n = ray_voxels(starts[r], ends[r], origin, h, nx, ny, nz, bi, bijk, b0, b1)
        best = -1
        best_d = np.inf
        for q in range(n):
            v = bi[q]
            if kept[v] != 0:
                best = -1
                break
            if occupied[v] != 0 and dist[v] < best_d:
                best = v
                best_d = dist[v]
        out[r] = best
