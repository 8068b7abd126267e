"""Shadow carving: the visual hull of ToF-gated shadow rays on a voxel grid.

Every decided ray is traversed through the grid (exact DDA, numba, parallel over rays;
see :mod:`shadowcarve.voxels` for the segment-voxel rule). Per voxel we keep ``lit`` = the
number of lit rays that carve it and ``shadow`` = the number of shadowed rays that cross
it. Rays marked unknown are never traversed; rays that miss the volume are rejected by
the slab test before any traversal.

Modes
-----
``exact``
    The visual hull: occupied = ``lit == 0 and shadow > 0``; empty = ``lit > 0``.
``robust``
    Probabilistic occupancy in the manner of robust shadow carving (Henley et al.,
    ECCV 2020): with miss probability ``eta`` (a truly shadowed ray decided lit),
    false-alarm probability ``xi`` (a ray through an empty voxel decided shadowed, e.g.
    because it is blocked elsewhere) and prior ``p1``, the log-odds of occupancy is
    ``log(p1/(1-p1)) + lit * log(eta/(1-xi)) + shadow * log((1-eta)/xi)`` and the voxel
    is occupied above ``log(T/(1-T))``. Each lit ray counts with its own confidence: its
    miss probability is ``max(eta, P(shadowed | its evidence))``, so a barely-lit ray
    weighs less than a sure one. With the defaults (eta 0.01, xi 0.85, p1 0.5, T 0.5) one
    sure lit ray outweighs about 18 shadowed rays: a voxel inside the object, crossed by
    tens to hundreds of shadowed rays, survives one wrong "lit" decision, while a voxel
    next to the object, crossed by a few shadowed and a few lit rays, is carved as in
    exact mode.

In both modes a voxel crossed by no decided ray (``lit == 0 and shadow == 0``) is
**unobserved**: it is reported and stored, never called occupied.
"""

import math
from dataclasses import dataclass, field

import numba
import numpy as np

from .errors import InputError
from .voxels import Grid, _clip_box_scalar, _clip_to_box, center_distance2, ray_voxels

__all__ = ["Carving", "count_ray_evidence", "carve", "default_volume", "ray_spacing",
           "to_open3d", "write_voxel_grid", "write_evidence"]

MODES = ("exact", "robust")


@dataclass(frozen=True, eq=False)
class Carving:
    """Result of carving.

    Attributes
    ----------
    grid : Grid
    lit : (nx, ny, nz) float32
        Lit evidence of each voxel: the number of lit rays carving it (exact mode), or
        their summed confidence weights (robust mode, 1 for a sure ray).
    shadow : (nx, ny, nz) uint32
        Shadowed rays crossing each voxel.
    occupied : (nx, ny, nz) bool
    unobserved : (nx, ny, nz) bool
        Crossed by no decided ray.
    log_odds : (nx, ny, nz) float32 or None
        Robust mode only.
    mode : str
    params : dict
        The parameters used (robust mode: eta, xi, prior, threshold; lit_radius).
    """

    grid: Grid
    lit: np.ndarray
    shadow: np.ndarray
    occupied: np.ndarray
    unobserved: np.ndarray
    log_odds: np.ndarray = None
    mode: str = "exact"
    params: dict = field(default_factory=dict)

    def solid(self):
        """(nx, ny, nz) bool: occupied voxels with enclosed cavities filled.

        Voxels inside the object that no ray crosses are unobserved, not occupied; a
        cavity of such voxels enclosed by occupied ones would give the mesh an inner
        shell. The mesh is made from this volume instead.
        """
        from scipy.ndimage import label
        space, n = label(~self.occupied)          # components of the non-occupied voxels
        outside = np.zeros(n + 1, bool)          # components that reach the grid border
        for face in (space[0], space[-1], space[:, 0], space[:, -1], space[:, :, 0],
                     space[:, :, -1]):
            outside[face.ravel()] = True
        outside[0] = False                        # label 0: the occupied voxels
        return ~outside[space]

    @property
    def counts(self):
        """Voxel counts: occupied, empty (carved) and unobserved."""
        occ = int(self.occupied.sum())
        unobs = int(self.unobserved.sum())
        return {"occupied": occ, "empty": int(self.occupied.size) - occ - unobs,
                "unobserved": unobs}


@numba.njit(parallel=True, cache=True)
def _count_kernel(starts, ends, lit_weight, origin, h, nx, ny, nz, r_lit, lit_out, shadow_out):
    n_rays = starts.shape[0]
    chunks = lit_out.shape[0]
    m = nx + ny + nz + 3
    for c in numba.prange(chunks):
        bi = np.empty(m, np.int64)
        bijk = np.empty((m, 3), np.int64)
        b0 = np.empty(m)
        b1 = np.empty(m)
        r2 = r_lit * r_lit
        for r in range(c * n_rays // chunks, (c + 1) * n_rays // chunks):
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
def _count_kernel_thick(starts, ends, lit_weight, origin, h, shape, r_lit, r0, r1, lit_out,
                        shadow_out):
    """Like _count_kernel, for rays of radius r0 + (r1 - r0) t (a cone along the ray).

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
        for r in range(c * n_rays // chunks, (c + 1) * n_rays // chunks):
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
                                ta, tb = _clip_box_scalar(
                                    p0[0], p0[1], p0[2], d[0], d[1], d[2],
                                    origin[0] + idx[0] * h, origin[1] + idx[1] * h,
                                    origin[2] + idx[2] * h, origin[0] + (idx[0] + 1) * h,
                                    origin[1] + (idx[1] + 1) * h, origin[2] + (idx[2] + 1) * h)
                                hit = (tb - ta) * math.sqrt(dd) > 1e-9 * h
                            if hit:
                                shadow_out[c, flat] += 1


@numba.njit(cache=True)
def _hits_box(starts, ends, lo, hi, out):
    d = np.empty(3)
    for r in range(starts.shape[0]):
        for a in range(3):
            d[a] = ends[r, a] - starts[r, a]
        ta, tb = _clip_to_box(starts[r], d, lo, hi)
        out[r] = ta < tb


def count_ray_evidence(starts, ends, lit_weight, grid, lit_radius=0.5, footprint=None):
    """Traverse segments through a grid and sum lit and shadowed evidence per voxel.

    Parameters
    ----------
    starts, ends : (N, 3) float
        Segment ends (spot, detector point), metres.
    lit_weight : (N,) float or bool
        > 0 for lit rays (their weight, 1 for a sure one), 0 for shadowed rays.
    grid : Grid
    lit_radius : float
        A lit ray carves a voxel it crosses only within this distance of the voxel centre,
        in voxels (0.5: the inscribed sphere; >= 0.87 reproduces the plain cube rule).
    footprint : (float, float), optional
        Thick rays: radius in metres at the start and at the end of each segment (a cone
        in between). A lit ray then carves every voxel whose centre lies within
        ``max(lit_radius * voxel_size, radius)`` of it, a shadowed ray marks the voxels it
        crosses and those whose centre lies within its radius.

    Returns
    -------
    lit : (nx, ny, nz) float32
        Summed weights of the lit rays carving each voxel (a count when all weights are 1).
    shadow : (nx, ny, nz) uint32
        Number of shadowed rays crossing each voxel.
    """
    starts = np.ascontiguousarray(starts, dtype=np.float64)
    ends = np.ascontiguousarray(ends, dtype=np.float64)
    weight = np.ascontiguousarray(lit_weight, dtype=np.float32)
    if starts.shape != ends.shape or starts.ndim != 2 or starts.shape[1] != 3:
        raise InputError(f"rays: expected starts and ends of shape (N, 3), found "
                         f"{starts.shape} and {ends.shape}")
    if weight.shape != (len(starts),):
        raise InputError(f"rays: expected lit weights of shape ({len(starts)},), found "
                         f"{weight.shape}")
    if not lit_radius > 0:
        raise InputError(f"lit_radius: expected voxels > 0, found {lit_radius}")
    nx, ny, nz = grid.shape
    chunks = max(1, min(numba.get_num_threads(), len(starts) // 1024 + 1))
    lit_out = np.zeros((chunks, grid.n_voxels), np.float32)
    shadow_out = np.zeros((chunks, grid.n_voxels), np.uint32)
    if len(starts) and footprint is None:
        _count_kernel(starts, ends, weight, np.asarray(grid.origin, float), grid.voxel_size,
                      nx, ny, nz, lit_radius * grid.voxel_size, lit_out, shadow_out)
    elif len(starts):
        r0, r1 = (float(x) for x in footprint)
        if not (r0 >= 0 and r1 >= 0 and np.isfinite(r0 + r1)):
            raise InputError(f"footprint: expected two radii >= 0 in metres, found "
                             f"{footprint}")
        _count_kernel_thick(starts, ends, weight, np.asarray(grid.origin, float),
                            grid.voxel_size, np.array(grid.shape, np.int64),
                            lit_radius * grid.voxel_size, r0, r1, lit_out, shadow_out)
    lit = lit_out[0] if chunks == 1 else lit_out.sum(axis=0, dtype=np.float32)
    shadow = shadow_out[0] if chunks == 1 else shadow_out.sum(axis=0, dtype=np.uint32)
    return lit.reshape(grid.shape), shadow.reshape(grid.shape)


def rays_in_box(starts, ends, lo, hi):
    """(N,) bool: which segments enter the box [lo, hi] (the others are never traversed)."""
    out = np.empty(len(starts), np.bool_)
    _hits_box(np.ascontiguousarray(starts, float), np.ascontiguousarray(ends, float),
              np.asarray(lo, float), np.asarray(hi, float), out)
    return out


def carve(rays, grid, mode="exact", lit_radius=0.5, miss_prob=0.01, false_alarm=0.85,
          prior=0.5, threshold=0.5, footprint=None):
    """Carve a grid with shadow rays.

    Parameters
    ----------
    rays : ShadowRays
        From :func:`shadowcarve.gating.gate_stack`.
    grid : Grid
    mode : {'exact', 'robust'}
        See the module docstring.
    lit_radius : float
        Voxels; see :func:`count_ray_evidence`.
    footprint : float or (float, float), optional
        Thick rays (see :func:`count_ray_evidence`). A single number ``f`` makes each ray
        the cone from its spot to the detector's pixel: radius 0 at the spot and
        ``f`` times half the detector spacing at the detector point, so that the rays of
        one spot cover the volume without gaps (``f = 1``). Use it when the voxels are
        finer than the rays; it rounds thin parts off by up to that radius.
    miss_prob : float
        Robust mode: eta, the smallest probability that a ray decided lit is in fact
        shadowed (a floor for model mismatch; a ray's own evidence can only raise it).
    false_alarm : float
        Robust mode: xi, probability that a ray through an empty voxel is decided
        shadowed. Near the object most rays through an empty voxel are blocked by the
        object itself, so it is high (default 0.85).
    prior : float
        Robust mode: prior probability that a voxel is occupied.
    threshold : float
        Robust mode: posterior probability above which a voxel is occupied.

    Returns
    -------
    carving : Carving
    """
    if mode not in MODES:
        raise InputError(f"mode: expected one of {MODES}, found {mode!r}")
    for name, value in (("miss_prob", miss_prob), ("false_alarm", false_alarm),
                        ("prior", prior), ("threshold", threshold)):
        if not 0 < value < 1:
            raise InputError(f"{name}: expected a probability in (0, 1), found {value}")
    ll, ss = np.nonzero(rays.state != 0)
    starts = rays.laser_points[ll]
    ends = rays.detector_points[ss]
    radii = None
    if footprint is not None:
        if np.ndim(footprint) == 0:
            if not float(footprint) > 0:
                raise InputError(f"footprint: expected a scale > 0, found {footprint}")
            _, det = _spacings(rays.laser_points, rays.detector_points)
            radii = (0.0, 0.5 * float(footprint) * det)
        else:
            radii = tuple(float(x) for x in footprint)
    grow = 0.0 if radii is None else max(radii)     # thick rays reach a little further
    inside = rays_in_box(starts, ends, grid.origin - grow, grid.upper + grow)
    ll, ss, starts, ends = ll[inside], ss[inside], starts[inside], ends[inside]
    is_lit = rays.state[ll, ss] > 0
    eta, xi = float(miss_prob), float(false_alarm)
    w_floor = np.log(eta / (1 - xi))                       # weight of a sure lit ray (< 0)
    if mode == "exact":
        weight = is_lit.astype(np.float32)
    else:
        # a ray's own miss probability: posterior of "shadowed" given its evidence
        ev = np.clip(rays.evidence[ll, ss], -50.0, 50.0)
        eta_ray = np.maximum(1.0 / (1.0 + np.exp(ev)), eta)
        weight = np.where(is_lit, np.clip(np.log(eta_ray / (1 - xi)) / w_floor, 0.0, 1.0),
                          0.0)
    lit, shadow = count_ray_evidence(starts, ends, weight, grid, lit_radius, footprint=radii)
    unobserved = (lit == 0) & (shadow == 0)
    params = {"lit_radius": float(lit_radius), "rays_traversed": int(len(starts)),
              "rays_missing_volume": int((~inside).sum()), "footprint_m": radii}
    log_odds = None
    if mode == "exact":
        occupied = (lit == 0) & (shadow > 0)
    else:
        w_shadow = np.log((1 - eta) / xi)
        log_odds = lit * np.float32(w_floor)
        log_odds += shadow.astype(np.float32) * np.float32(w_shadow)
        log_odds += np.float32(np.log(prior / (1 - prior)))
        occupied = (log_odds > np.log(threshold / (1 - threshold))) & (shadow > 0)
        params.update(miss_prob=eta, false_alarm=xi, prior=float(prior),
                      threshold=float(threshold),
                      shadows_per_lit=float(w_floor / -w_shadow))
    return Carving(grid=grid, lit=lit, shadow=shadow, occupied=occupied,
                   unobserved=unobserved, log_odds=log_odds, mode=mode, params=params)


def default_volume(geometry):
    """The box to reconstruct: the stack's volume, else the space between the walls.

    Returns
    -------
    volume_min, volume_max : (3,) float
    """
    if geometry.has_volume:
        return np.array(geometry.volume_min), np.array(geometry.volume_max)
    pts = np.vstack([geometry.laser_points, geometry.detector_points])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    if np.any(hi - lo <= 0):
        raise InputError("volume: the spots and detector points span no volume (they lie "
                         "in one plane); give --volume xmin ymin zmin xmax ymax zmax")
    return lo, hi


def _spacings(laser_points, detector_points):
    from scipy.spatial import cKDTree

    out = []
    for pts in (laser_points, detector_points):
        if len(pts) < 2:
            out.append(np.inf)
            continue
        d, _ = cKDTree(pts).query(pts, k=2)
        out.append(float(np.median(d[:, 1])))
    return tuple(out)


def ray_spacing(geometry):
    """Median distance between neighbouring spots and between neighbouring detector
    points, metres."""
    return _spacings(geometry.laser_points, geometry.detector_points)


def to_open3d(carving, color=(0.7, 0.7, 0.7)):
    """The occupied voxels as an ``open3d.geometry.VoxelGrid``.

    ``origin`` and ``voxel_size`` are in metres, so voxel centres are
    ``origin + (index + 0.5) * voxel_size``.
    """
    import open3d as o3d

    grid = carving.grid
    idx = np.argwhere(carving.occupied)
    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(grid.origin + (idx + 0.5) * grid.voxel_size)
    pcd.colors = o3d.utility.Vector3dVector(np.tile(np.asarray(color, float), (len(idx), 1)))
    return o3d.geometry.VoxelGrid.create_from_point_cloud_within_bounds(
        pcd, grid.voxel_size, grid.origin, grid.upper)


def write_voxel_grid(carving, path):
    """Write the occupied voxels with ``open3d.io.write_voxel_grid`` (PLY), atomically."""
    import open3d as o3d

    from .io import atomic_path

    if not str(path).lower().endswith(".ply"):
        raise InputError(f"voxel grid path '{path}': expected a .ply file name")
    vg = to_open3d(carving)
    with atomic_path(path) as tmp:
        if not o3d.io.write_voxel_grid(tmp, vg, write_ascii=False):
            raise OSError(f"could not write the voxel grid to {path}")


def write_evidence(carving, rays, path):
    """Write the per-voxel evidence (and the per-ray decisions) to ``.npz``, atomically.

    Fields: ``lit``, ``shadow`` (nx, ny, nz) uint32; ``occupied``, ``unobserved``
    (nx, ny, nz) bool; ``log_odds`` (robust mode); ``origin`` (3,), ``voxel_size``;
    ``ray_state`` (L, S) int8 (+1 lit, -1 shadowed, 0 unknown), ``ray_evidence`` (L, S)
    nats, ``alpha``.
    """
    from .io import atomic_path

    if not str(path).lower().endswith(".npz"):
        raise InputError(f"evidence path '{path}': expected a .npz file name")
    data = dict(lit=carving.lit, shadow=carving.shadow, occupied=carving.occupied,
                unobserved=carving.unobserved, origin=carving.grid.origin,
                voxel_size=carving.grid.voxel_size, mode=np.array(carving.mode),
                ray_state=rays.state, ray_evidence=rays.evidence, alpha=rays.alpha)
    if carving.log_odds is not None:
        data["log_odds"] = carving.log_odds
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **data)


def carve_stack(stack, resolution=128, volume=None, mode="auto", tof=True, alpha=None,
                gate_sigmas=3.0, min_evidence=3.0, reference=None, progress=False,
                **carve_options):
    """Gate a stack into shadow rays and carve them: the main job, as one call.

    Parameters
    ----------
    stack : TransientStack
    resolution : int
        Voxels along the longest side of the volume.
    volume : ((3,) float, (3,) float), optional
        ``(volume_min, volume_max)`` in metres; default :func:`default_volume`.
    mode : {'auto', 'exact', 'robust'}
        ``'auto'``: robust for integer (photon-count) transients, exact for float
        (expected-count) transients.
    tof : bool
        Gate with time of flight (False: intensity only).
    alpha, gate_sigmas, min_evidence, reference, progress
        See :func:`shadowcarve.gating.gate_stack`.
    **carve_options
        Passed to :func:`carve`.

    Returns
    -------
    rays : ShadowRays
    carving : Carving
    timings : dict
        Seconds spent in gating and carving.
    """
    import time

    from .gating import gate_stack
    from .voxels import grid_for_volume

    if mode == "auto":
        mode = "robust" if stack.transients.dtype.kind in "iu" else "exact"
    if mode not in MODES:
        raise InputError(f"mode: expected 'auto', 'exact' or 'robust', found {mode!r}")
    vmin, vmax = default_volume(stack.geometry) if volume is None else volume
    grid = grid_for_volume(vmin, vmax, resolution)
    t = time.perf_counter()
    rays = gate_stack(stack, alpha=alpha, tof=tof, gate_sigmas=gate_sigmas,
                      min_evidence=min_evidence, reference=reference, progress=progress)
    t_gate = time.perf_counter() - t
    t = time.perf_counter()
    carving = carve(rays, grid, mode=mode, **carve_options)
    t_carve = time.perf_counter() - t
    return rays, carving, {"gating": t_gate, "carving": t_carve}
