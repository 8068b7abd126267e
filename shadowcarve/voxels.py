"""The voxel grid and the segment-voxel rule shared by carving and backprojection.

**Grid.** A regular grid of cubic voxels of side ``voxel_size`` (metres) starting at
``origin``; voxel ``(i, j, k)`` is the cube ``origin + [i, i+1) x [j, j+1) x [k, k+1) *
voxel_size`` with centre ``origin + (index + 0.5) * voxel_size`` (Open3D's convention).
Flat index = ``(i * ny + j) * nz + k``.

**Segment-voxel rule.** A segment *crosses* a voxel when it meets the half-open cube
``[i, i+1) x [j, j+1) x [k, k+1)`` over a positive length (exact 3D DDA, Amanatides & Woo
1987). A segment that only touches an edge or a corner crosses nothing there; one lying
exactly in a face between two voxels crosses the voxel on the upper side of that face. For carving, a *lit* segment carves a voxel only when
it also passes within ``lit_radius`` of the voxel centre (default half a voxel: the
inscribed sphere), so a lit ray that clips a voxel's corner does not eat a thin part of
the object; a *shadowed* segment marks every voxel it crosses.
"""

import math
from dataclasses import dataclass

import numba
import numpy as np

from .errors import InputError, as_array

__all__ = ["Grid", "grid_for_volume", "ray_voxels", "segment_voxel_lists"]


@dataclass(frozen=True, eq=False)
class Grid:
    """A regular voxel grid.

    Parameters
    ----------
    origin : (3,) float
        Corner of voxel (0, 0, 0), metres.
    voxel_size : float
        Side of a voxel, metres.
    shape : (3,) int
        Voxels along x, y, z.
    """

    origin: np.ndarray
    voxel_size: float
    shape: tuple

    def __post_init__(self):
        origin = as_array("origin", self.origin, (3,)).copy()
        origin.flags.writeable = False
        object.__setattr__(self, "origin", origin)
        h = float(self.voxel_size)
        if not (np.isfinite(h) and h > 0):
            raise InputError(f"field 'voxel_size': expected metres > 0, found {h}")
        object.__setattr__(self, "voxel_size", h)
        shape = tuple(int(n) for n in self.shape)
        if len(shape) != 3 or min(shape) < 1:
            raise InputError(f"field 'shape': expected three voxel counts >= 1, found {shape}")
        object.__setattr__(self, "shape", shape)

    @property
    def n_voxels(self):
        return int(np.prod(self.shape))

    @property
    def upper(self):
        """(3,) float: the far corner of the grid, metres."""
        return self.origin + self.voxel_size * np.asarray(self.shape)

    def centers(self):
        """(nx, ny, nz, 3) float: voxel centres, metres."""
        axes = [self.origin[a] + (np.arange(n) + 0.5) * self.voxel_size
                for a, n in enumerate(self.shape)]
        return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)

    def index_of(self, points):
        """(N, 3) int: voxel index of each point (may lie outside the grid)."""
        return np.floor((np.asarray(points, float) - self.origin) / self.voxel_size).astype(
            np.int64)


def grid_for_volume(volume_min, volume_max, resolution):
    """The grid with ``resolution`` voxels along the longest side of a box.

    Parameters
    ----------
    volume_min, volume_max : (3,) float
        The box, metres.
    resolution : int
        Voxels along the longest side; the other sides get ``ceil(extent / voxel_size)``
        voxels, so the grid covers the box (it may overhang by less than a voxel).

    Returns
    -------
    grid : Grid
    """
    vmin = as_array("volume_min", volume_min, (3,))
    vmax = as_array("volume_max", volume_max, (3,))
    extent = vmax - vmin
    if np.any(extent <= 0):
        raise InputError(f"volume: expected max > min on every axis, found min "
                         f"{vmin.tolist()} max {vmax.tolist()}")
    if int(resolution) != resolution or resolution < 1:
        raise InputError(f"resolution: expected an integer >= 1, found {resolution}")
    h = float(extent.max()) / int(resolution)
    shape = np.maximum(np.ceil(extent / h - 1e-9), 1).astype(int)
    return Grid(origin=vmin, voxel_size=h, shape=tuple(shape))


# ---------------------------------------------------------------------------------------
# kernels

@numba.njit(cache=True, inline="always")
def _slab(p, d, lo, hi, ta, tb):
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
def _clip_box_scalar(x, y, z, dx, dy, dz, lx, ly, lz, hx, hy, hz):
    """Parameter range [ta, tb] of p + t d, t in [0, 1], inside the box; ta >= tb if none."""
    ta, tb = _slab(x, dx, lx, hx, 0.0, 1.0)
    if ta < tb:
        ta, tb = _slab(y, dy, ly, hy, ta, tb)
    if ta < tb:
        ta, tb = _slab(z, dz, lz, hz, ta, tb)
    return ta, tb


@numba.njit(cache=True)
def _clip_to_box(p0, d, lo, hi):
    """Array form of :func:`_clip_box_scalar`."""
    return _clip_box_scalar(p0[0], p0[1], p0[2], d[0], d[1], d[2], lo[0], lo[1], lo[2],
                            hi[0], hi[1], hi[2])


@numba.njit(cache=True, inline="always")
def _axis_setup(p, d, o, h, n, ta):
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
    ta, tb = _clip_box_scalar(x0, y0, z0, dx, dy, dz, ox, oy, oz, ox + nx * h, oy + ny * h,
                              oz + nz * h)
    if ta >= tb:
        return 0
    t_eps = 1e-9 * h / math.sqrt(dx * dx + dy * dy + dz * dz)
    ix, sx, tmx = _axis_setup(x0, dx, ox, h, nx, ta)
    iy, sy, tmy = _axis_setup(y0, dy, oy, h, ny, ta)
    iz, sz, tmz = _axis_setup(z0, dz, oz, h, nz, ta)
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
def _lists_kernel(starts, ends, origin, h, nx, ny, nz, counts_only, offsets, index, t0, t1):
    m = nx + ny + nz + 3
    bi = np.empty(m, np.int64)
    bijk = np.empty((m, 3), np.int64)
    b0 = np.empty(m)
    b1 = np.empty(m)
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


def segment_voxel_lists(starts, ends, grid):
    """Voxels crossed by each segment (CSR lists), for tests and small problems.

    Parameters
    ----------
    starts, ends : (N, 3) float
        Segment ends, metres.
    grid : Grid

    Returns
    -------
    offsets : (N + 1,) int64
        Segment r crosses ``index[offsets[r]:offsets[r+1]]``.
    index : (M,) int64
        Flat voxel indices.
    t0, t1 : (M,) float
        Entry and exit parameters along each segment (0 at start, 1 at end).
    """
    starts = np.ascontiguousarray(as_array("starts", starts, (None, 3)))
    ends = np.ascontiguousarray(as_array("ends", ends, (len(starts), 3)))
    nx, ny, nz = grid.shape
    origin = np.asarray(grid.origin, float)
    offsets = np.zeros(len(starts) + 1, np.int64)
    empty_i, empty_f = np.empty(0, np.int64), np.empty(0)
    _lists_kernel(starts, ends, origin, grid.voxel_size, nx, ny, nz, True, offsets, empty_i,
                  empty_f, empty_f)
    offsets = np.cumsum(offsets)
    index = np.empty(offsets[-1], np.int64)
    t0 = np.empty(offsets[-1])
    t1 = np.empty(offsets[-1])
    _lists_kernel(starts, ends, origin, grid.voxel_size, nx, ny, nz, False, offsets, index,
                  t0, t1)
    return offsets, index, t0, t1
