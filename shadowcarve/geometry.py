"""Scene geometry of a two-bounce shadow setup and the path quantities derived from it.

A laser at ``laser_origin`` (g) lights spots ``l`` on the illumination wall; a SPAD at
``camera_origin`` (h) observes points ``s`` on the imaging wall. The two-bounce path
``g -> l -> s -> h`` arrives at ``t = (|l-g| + |s-l| + |s-h|) / c``; its radiance is
``alpha / |l-s|^2`` (the papers' model), optionally times the Lambertian cosines at both walls.

All lengths are metres, all times seconds.
"""

import math
from dataclasses import dataclass

import numpy as np

from .errors import InputError, as_array, as_points

__all__ = ["SPEED_OF_LIGHT", "IRF_TAIL", "Geometry", "path_times", "segment_lengths",
           "radiance_weights", "irf_sigma", "RADIANCE_MODELS", "wall_grid", "two_wall_geometry",
           "check_timing", "MAX_BINS", "segments_blocked", "TIME_SCALE", "unit_hint",
           "MAX_COORDINATE", "MIN_SPOT_DETECTOR", "TIME_UNITS", "MAX_T0"]

#: The most time bins a window, an IRF or a start time may span (bin indices stay exact
#: integers and per-bin arrays stay allocatable).
MAX_BINS = 2 ** 31

#: Plausible time scales (seconds) of a SPAD/TCSPC capture: bin widths and IRF widths
#: between 0.1 ps and 10 ns. Values outside are refused with the unit they look like
#: (``8`` for 8 ps): the results would be meaningless.
TIME_SCALE = (1e-13, 1e-8)

#: The largest start time of a window, seconds (paths within 1 km take microseconds).
MAX_T0 = 1e-3

#: The largest coordinate (metres) a setup may have: 1 km (millimetres are caught).
MAX_COORDINATE = 1e3

#: The least distance (metres) between a laser spot and a detector point (walls closer
#: than this leave no room for a hidden object).
MIN_SPOT_DETECTOR = 1e-2

#: Speed of light in vacuum, m/s.
SPEED_OF_LIGHT = 299_792_458.0

#: Half-width, in IRF standard deviations, over which a Gaussian pulse is integrated
#: (synthesis and the shadow operator; the mass outside is 2e-9).
IRF_TAIL = 6.0

#: Radiance models a stack can declare: the papers' ``alpha/|l-s|^2`` and the same times
#: the Lambertian cosines at the spot and at the detector point (needs wall normals).
RADIANCE_MODELS = ("inverse_square", "lambertian")


def _readonly(arr):
    arr = np.array(arr, dtype=float, copy=True)
    arr.flags.writeable = False
    return arr


@dataclass(frozen=True, eq=False)
class Geometry:
    """Geometry of a two-wall shadow setup (SI units, metres).

    Parameters
    ----------
    laser_origin : (3,) float
        Laser / galvo position g.
    camera_origin : (3,) float
        SPAD / galvo position h.
    laser_points : (L, 3) float
        Illuminated spots l on the illumination wall.
    detector_points : (S, 3) float
        Observed points s on the imaging wall.
    detector_grid : (int, int), optional
        ``(nu, nv)`` when the detectors form a grid; ``S = nu * nv`` and detector index
        ``= iu * nv + iv``.
    volume_min, volume_max : (3,) float, optional
        Corners of a box known to hold the hidden object.
    laser_normals : (L, 3) float, optional
        Unit normals of the illumination wall at the spots (towards the scene).
    detector_normals : (S, 3) float, optional
        Unit normals of the imaging wall at the detector points (towards the scene).
    radiance_model : {'inverse_square', 'lambertian'}
        How the unoccluded radiance of a segment depends on geometry.
    """

    laser_origin: np.ndarray
    camera_origin: np.ndarray
    laser_points: np.ndarray
    detector_points: np.ndarray
    detector_grid: tuple = None
    volume_min: np.ndarray = None
    volume_max: np.ndarray = None
    laser_normals: np.ndarray = None
    detector_normals: np.ndarray = None
    radiance_model: str = "inverse_square"

    def __post_init__(self):
        put = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731
        put("laser_origin", _readonly(as_array("laser_origin", self.laser_origin, (3,))))
        put("camera_origin", _readonly(as_array("camera_origin", self.camera_origin, (3,))))
        lp = as_points("laser_points", self.laser_points)
        dp = as_points("detector_points", self.detector_points)
        if len(lp) == 0:
            raise InputError("field 'laser_points': expected at least one spot, found 0")
        if len(dp) == 0:
            raise InputError("field 'detector_points': expected at least one point, found 0")
        put("laser_points", _readonly(lp))
        put("detector_points", _readonly(dp))
        if self.detector_grid is not None:
            grid = as_array("detector_grid", self.detector_grid, (2,), dtype=None)
            if grid.dtype.kind not in "iu" or np.any(grid <= 0):
                raise InputError(f"field 'detector_grid': expected two positive integers "
                                 f"(nu, nv), found {grid.tolist()}")
            if int(grid[0]) * int(grid[1]) != len(dp):
                raise InputError(f"field 'detector_grid': expected nu * nv = S = {len(dp)}, "
                                 f"found {int(grid[0])} x {int(grid[1])}")
            put("detector_grid", (int(grid[0]), int(grid[1])))
        if (self.volume_min is None) != (self.volume_max is None):
            raise InputError("fields 'volume_min'/'volume_max': expected both or neither")
        if self.volume_min is not None:
            vmin = as_array("volume_min", self.volume_min, (3,))
            vmax = as_array("volume_max", self.volume_max, (3,))
            if np.any(vmax <= vmin):
                raise InputError(f"field 'volume_max': expected > volume_min on every axis, "
                                 f"found min {vmin.tolist()} max {vmax.tolist()}")
            put("volume_min", _readonly(vmin))
            put("volume_max", _readonly(vmax))
        for name, n in (("laser_normals", len(lp)), ("detector_normals", len(dp))):
            value = getattr(self, name)
            if value is not None:
                nrm = as_points(name, value, n)
                length = np.linalg.norm(nrm, axis=1)
                if np.any(length < 1e-12):
                    raise InputError(f"field '{name}': expected non-zero normals, "
                                     f"found {int(np.sum(length < 1e-12))} zero vectors")
                unit = nrm / length[:, None]
                # normals already unit to rounding (a file's own) are kept bit-exact:
                # dividing by their length would move the last bit of some of them
                put(name, _readonly(nrm if np.max(np.abs(unit - nrm)) <= 4e-16 else unit))
        if self.radiance_model not in RADIANCE_MODELS:
            raise InputError(f"field 'radiance_model': expected one of {RADIANCE_MODELS}, "
                             f"found {self.radiance_model!r}")
        if self.radiance_model == "lambertian" and (self.laser_normals is None
                                                    or self.detector_normals is None):
            raise InputError("field 'radiance_model': 'lambertian' needs laser_normals and "
                             "detector_normals, found them missing")
        for name in ("laser_origin", "camera_origin", "laser_points", "detector_points",
                     "volume_min", "volume_max"):
            value = getattr(self, name)
            if value is not None and np.max(np.abs(value)) > MAX_COORDINATE:
                raise InputError(f"field '{name}': expected metres within "
                                 f"{MAX_COORDINATE:g} m of the origin, found "
                                 f"{np.max(np.abs(value)):.4g} (millimetres?)")
        # walls this close leave no room for an object (and |l - s| = 0 makes the radiance
        # alpha/|l-s|^2 infinite)
        dmin = _min_pair_distance(lp, dp)
        if dmin < MIN_SPOT_DETECTOR:
            raise InputError(f"fields 'laser_points'/'detector_points': expected every spot "
                             f"at least {100 * MIN_SPOT_DETECTOR:g} cm from every detector "
                             f"point, found a pair {dmin:.3g} m apart")

    @property
    def n_spots(self):
        """Number of laser spots L."""
        return len(self.laser_points)

    @property
    def n_detectors(self):
        """Number of detector points S."""
        return len(self.detector_points)

    @property
    def has_volume(self):
        return self.volume_min is not None


def _min_pair_distance(a, b):
    """Smallest distance between a point of ``a`` (N, 3) and one of ``b`` (M, 3): each
    point of ``a``'s nearest in ``b`` by ``|b|^2 - 2 a.b`` (in blocks; outer products,
    no BLAS threads), its distance then taken exactly."""
    if not len(a) or not len(b):
        return np.inf
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    b2 = (b * b).sum(axis=1)
    best = np.inf
    block = max(1, 1_000_000 // len(b))
    for i in range(0, len(a), block):
        part = a[i:i + block]
        score = b2 - 2.0 * np.multiply.outer(part[:, 0], b[:, 0])
        for j in (1, 2):
            score -= 2.0 * np.multiply.outer(part[:, j], b[:, j])
        nearest = np.argmin(score, axis=1)
        best = min(best, float(np.linalg.norm(part - b[nearest], axis=1).min()))
    return best


def segment_lengths(laser_points, detector_points):
    """Lengths ``|l - s|`` of every spot-to-detector segment.

    Parameters
    ----------
    laser_points : (L, 3) float
    detector_points : (S, 3) float

    Returns
    -------
    lengths : (L, S) float, metres
    """
    lp = np.asarray(laser_points, dtype=float)
    dp = np.asarray(detector_points, dtype=float)
    return np.linalg.norm(lp[:, None, :] - dp[None, :, :], axis=2)


def path_times(geometry, spots=None):
    """Two-bounce arrival times ``(|l-g| + |s-l| + |s-h|) / c``.

    Parameters
    ----------
    geometry : Geometry
    spots : (M,) int, optional
        Indices of the spots to compute (default: all L).

    Returns
    -------
    times : (M, S) float, seconds
    """
    lp = geometry.laser_points if spots is None else geometry.laser_points[spots]
    dp = geometry.detector_points
    first = np.linalg.norm(lp - geometry.laser_origin, axis=1)
    last = np.linalg.norm(dp - geometry.camera_origin, axis=1)
    return (first[:, None] + segment_lengths(lp, dp) + last[None, :]) / SPEED_OF_LIGHT


def radiance_weights(geometry, spots=None):
    """Unoccluded radiance of each segment per unit ``alpha``.

    ``1 / |l - s|^2`` for ``radiance_model='inverse_square'``; times
    ``max(0, n_l . (s-l)/|s-l|) * max(0, n_s . (l-s)/|l-s|)`` for ``'lambertian'``.

    Parameters
    ----------
    geometry : Geometry
    spots : (M,) int, optional

    Returns
    -------
    weights : (M, S) float, m^-2
    """
    idx = np.arange(geometry.n_spots) if spots is None else np.asarray(spots)
    lp = geometry.laser_points[idx]
    dp = geometry.detector_points
    diff = dp[None, :, :] - lp[:, None, :]
    dist = np.linalg.norm(diff, axis=2)
    w = 1.0 / dist ** 2
    if geometry.radiance_model == "lambertian":
        unit = diff / dist[..., None]
        cos_l = np.einsum("msk,mk->ms", unit, geometry.laser_normals[idx])
        cos_s = -np.einsum("msk,sk->ms", unit, geometry.detector_normals)
        w = w * np.clip(cos_l, 0.0, None) * np.clip(cos_s, 0.0, None)
    return w


def wall_grid(x, y_range, z_range, nu, nv):
    """Points of an ``nu x nv`` grid on the wall plane ``x = const``.

    Parameters
    ----------
    x : float
        Wall position, metres.
    y_range, z_range : (2,) float
        Extent of the grid (first and last point), metres.
    nu, nv : int
        Points along y and along z (one point: the middle of the extent).

    Returns
    -------
    points : (nu * nv, 3) float
        Index ``iu * nv + iv``.
    """
    ys = np.linspace(y_range[0], y_range[1], nu) if nu > 1 else np.array([np.mean(y_range)])
    zs = np.linspace(z_range[0], z_range[1], nv) if nv > 1 else np.array([np.mean(z_range)])
    yy, zz = np.meshgrid(ys, zs, indexing="ij")
    return np.stack([np.full(yy.size, float(x)), yy.ravel(), zz.ravel()], axis=1)


def two_wall_geometry(laser_grid=(10, 6), detector_grid=(80, 55), wall_gap=1.2,
                      laser_extent=((-0.4, 0.4), (-0.24, 0.24)),
                      detector_extent=((-0.5, 0.5), (-0.35, 0.35)),
                      laser_origin=(0.3, -1.5, 0.0), camera_origin=(-0.3, -1.5, 0.0),
                      volume_min=None, volume_max=None, lambertian=False):
    """The papers' two-wall shadow setup as a :class:`Geometry` (metres).

    Illumination wall at ``x = +wall_gap/2`` with a ``laser_grid`` of spots, imaging wall
    at ``x = -wall_gap/2`` with a ``detector_grid`` of points (:func:`wall_grid`: first
    and last point on the extents); wall normals face the gap.

    Parameters
    ----------
    laser_grid, detector_grid : (int, int)
        Points along y and z.
    wall_gap : float
        Distance between the walls, metres.
    laser_extent, detector_extent : ((y0, y1), (z0, z1))
        Extents of the two grids, metres.
    laser_origin, camera_origin : (3,) float
        Metres.
    volume_min, volume_max : (3,) float, optional
        Box known to hold the hidden object (default: none).
    lambertian : bool
        Declare the Lambertian radiance model instead of ``inverse_square``.

    Returns
    -------
    geometry : Geometry
    """
    half = 0.5 * wall_gap
    lp = wall_grid(half, *laser_extent, *laser_grid)
    dp = wall_grid(-half, *detector_extent, *detector_grid)
    return Geometry(laser_origin=laser_origin, camera_origin=camera_origin,
                    laser_points=lp, detector_points=dp,
                    detector_grid=tuple(int(v) for v in detector_grid),
                    volume_min=volume_min, volume_max=volume_max,
                    laser_normals=np.tile([-1.0, 0.0, 0.0], (len(lp), 1)),
                    detector_normals=np.tile([1.0, 0.0, 0.0], (len(dp), 1)),
                    radiance_model="lambertian" if lambertian else "inverse_square")


def unit_hint(value, lo, hi, units):
    """``" (in ps? 8 ps is 8e-12 s)"``: the first of ``units`` ((name, factor) pairs) that
    brings ``value`` into ``[lo, hi]``, as a hint for an error message; "" if none."""
    if not abs(value) >= 0.5:            # a slip of unit writes whole numbers: 8, 128
        return ""
    for name, factor in units:
        if lo <= abs(value) * factor <= hi:
            return f" (in {name}? {value:g} {name} is {value * factor:g} s)"
    return ""


#: Units a time is often given in by mistake, for :func:`unit_hint`.
TIME_UNITS = (("ps", 1e-12), ("ns", 1e-9), ("us", 1e-6), ("fs", 1e-15))


def check_timing(bin_width, t0, irf_fwhm, n_bins=1):
    """InputError unless the times are finite, ``bin_width`` and ``irf_fwhm`` within
    :data:`TIME_SCALE` (0.1 ps to 10 ns), and the IRF, the start time and the window each
    span at most :data:`MAX_BINS` bins (seconds).
    """
    lo, hi = TIME_SCALE
    for name, value in (("bin_width", bin_width), ("irf_fwhm", irf_fwhm)):
        if not (np.isfinite(value) and value > 0):
            raise InputError(name, f"expected seconds > 0, found {value}")
        if not lo <= value <= hi:
            raise InputError(name, f"expected seconds between {lo:g} and {hi:g} (0.1 ps to "
                                   f"10 ns), found {value:g}"
                                   f"{unit_hint(value, lo, hi, TIME_UNITS)}")
    if not (np.isfinite(t0) and abs(t0) <= MAX_T0):
        raise InputError("t0", f"expected the start of bin 0 in seconds of total path time, "
                               f"within {MAX_T0:g} s, found {t0:g}")
    spans = {"irf_fwhm": irf_fwhm / bin_width, "t0": abs(t0) / bin_width, "n_bins": n_bins}
    for name, bins in spans.items():
        if not bins <= MAX_BINS:
            raise InputError(name, f"expected at most {MAX_BINS} bins of {bin_width:g} s, "
                                   f"found {bins:.3g}")


def irf_sigma(irf_fwhm):
    """Standard deviation of the Gaussian IRF with FWHM ``irf_fwhm`` (seconds)."""
    return irf_fwhm / (2.0 * math.sqrt(2.0 * math.log(2.0)))


def segments_blocked(mesh, laser_points, detector_points, block_rays=2_000_000):
    """Which segments ``l -> s`` a mesh blocks, by exact ray casting (Open3D
    ``RaycastingScene.test_occlusions``): any intersection strictly between the ends.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        Metres; need not be watertight or consistently oriented.
    laser_points : (L, 3) float
    detector_points : (S, 3) float
        Metres.
    block_rays : int
        Segments cast at once (bounds memory).

    Returns
    -------
    blocked : (L, S) bool
    """
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, dtype=np.float32)),
                        o3d.core.Tensor(np.asarray(mesh.faces, dtype=np.uint32)))
    lp = np.asarray(laser_points, dtype=np.float64)
    dp = np.asarray(detector_points, dtype=np.float64)
    L, S = len(lp), len(dp)
    blocked = np.empty((L, S), dtype=bool)
    per = max(1, block_rays // max(S, 1))
    for i in range(0, L, per):
        lpi = lp[i:i + per]
        origin = np.repeat(lpi, S, axis=0)
        direction = (dp[None, :, :] - lpi[:, None, :]).reshape(-1, 3)
        rays = o3d.core.Tensor(np.hstack([origin, direction]).astype(np.float32))
        blocked[i:i + per] = scene.test_occlusions(rays, tnear=0.0, tfar=1.0).numpy() \
            .reshape(len(lpi), S)
    return blocked
