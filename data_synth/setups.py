"""Two-wall capture setups and laser patterns.

The default follows the papers' experiment: two parallel walls 1.2 m apart (imaging wall
at x = -0.6 m, illumination wall at x = +0.6 m), a 10 x 6 laser grid on the illumination
wall, an 80 x 55 detector grid on the imaging wall, laser and SPAD about 1.5 m in front
of the gap (y = -1.5 m), 8 ps bins and a 128 ps IRF (FWHM). z is up. Arrival times then
span 11.3-17.8 ns (about 810 bins of 8 ps). Every number can be changed.
"""

from dataclasses import dataclass

import numpy as np

from shadowcarve.geometry import Geometry

__all__ = ["TwoWallSetup", "wall_grid", "per_spot_patterns", "grouped_patterns"]


def wall_grid(x, y_range, z_range, nu, nv):
    """Points of an ``nu x nv`` grid on the wall plane ``x = const``.

    Parameters
    ----------
    x : float
        Wall position, metres.
    y_range, z_range : (2,) float
        Extent of the grid (first and last point), metres.
    nu, nv : int
        Points along y and along z.

    Returns
    -------
    points : (nu * nv, 3) float
        Index ``iu * nv + iv``.
    """
    ys = np.linspace(y_range[0], y_range[1], nu) if nu > 1 else np.array([np.mean(y_range)])
    zs = np.linspace(z_range[0], z_range[1], nv) if nv > 1 else np.array([np.mean(z_range)])
    yy, zz = np.meshgrid(ys, zs, indexing="ij")
    return np.stack([np.full(yy.size, float(x)), yy.ravel(), zz.ravel()], axis=1)


@dataclass(frozen=True)
class TwoWallSetup:
    """A two-wall shadow capture setup (metres, seconds).

    Attributes
    ----------
    wall_gap : float
        Distance between the walls; the imaging wall is at ``x = -wall_gap/2``, the
        illumination wall at ``x = +wall_gap/2``.
    laser_grid, detector_grid : (int, int)
        Points along y and z.
    laser_extent, detector_extent : ((y0, y1), (z0, z1))
        Extents of the two grids on their walls.
    laser_origin, camera_origin : (3,) float
    volume_min, volume_max : (3,) float
        Box that holds the hidden object.
    bin_width, irf_fwhm : float
        Seconds.
    """

    wall_gap: float = 1.2
    laser_grid: tuple = (10, 6)
    detector_grid: tuple = (80, 55)
    laser_extent: tuple = ((-0.4, 0.4), (-0.24, 0.24))
    detector_extent: tuple = ((-0.5, 0.5), (-0.35, 0.35))
    laser_origin: tuple = (0.3, -1.5, 0.0)
    camera_origin: tuple = (-0.3, -1.5, 0.0)
    volume_min: tuple = (-0.4, -0.4, -0.4)
    volume_max: tuple = (0.4, 0.4, 0.4)
    bin_width: float = 8e-12
    irf_fwhm: float = 128e-12

    @classmethod
    def scaled(cls, wall_gap, **changes):
        """The default setup with every length scaled by ``wall_gap / 1.2`` (walls,
        grids' extents, origins and volume), then ``changes`` applied."""
        default = cls()
        k = float(wall_gap) / default.wall_gap
        sc = lambda v: tuple((np.asarray(v, float) * k).tolist())  # noqa: E731
        return cls(wall_gap=float(wall_gap), laser_extent=tuple(map(sc, default.laser_extent)),
                   detector_extent=tuple(map(sc, default.detector_extent)),
                   laser_origin=sc(default.laser_origin),
                   camera_origin=sc(default.camera_origin),
                   volume_min=sc(default.volume_min), volume_max=sc(default.volume_max),
                   **changes)

    def geometry(self, lambertian=False):
        """The :class:`shadowcarve.Geometry` of this setup.

        Parameters
        ----------
        lambertian : bool
            Declare the Lambertian radiance model (wall normals face the gap).
        """
        half = 0.5 * self.wall_gap
        lp = wall_grid(half, *self.laser_extent, *self.laser_grid)
        dp = wall_grid(-half, *self.detector_extent, *self.detector_grid)
        return Geometry(
            laser_origin=self.laser_origin, camera_origin=self.camera_origin,
            laser_points=lp, detector_points=dp,
            detector_grid=np.asarray(self.detector_grid, dtype=np.int64),
            volume_min=self.volume_min, volume_max=self.volume_max,
            laser_normals=np.tile([-1.0, 0.0, 0.0], (len(lp), 1)),
            detector_normals=np.tile([1.0, 0.0, 0.0], (len(dp), 1)),
            radiance_model="lambertian" if lambertian else "inverse_square")


def per_spot_patterns(n_spots):
    """(L, L) uint8 identity: one spot per measurement."""
    return np.eye(n_spots, dtype=np.uint8)


def grouped_patterns(n_spots, n_measurements, order="strided"):
    """Split L spots into K groups, one group on per measurement.

    Parameters
    ----------
    n_spots : int
        L.
    n_measurements : int
        K, between 1 (fully multiplexed) and L (one spot per measurement).
    order : {'strided', 'contiguous'}
        ``'strided'`` puts spots ``k, k+K, k+2K, ...`` in group k (spread over the grid,
        so their arrival times differ); ``'contiguous'`` puts neighbouring spot indices
        together (with the grid index ``iu * nv + iv``: spots along one grid column).

    Returns
    -------
    patterns : (K, L) uint8
    """
    L, K = int(n_spots), int(n_measurements)
    if not 1 <= K <= L:
        raise ValueError(f"multiplex: expected 1 <= K <= L = {L} measurements, found {K}")
    pat = np.zeros((K, L), dtype=np.uint8)
    if order == "strided":
        pat[np.arange(L) % K, np.arange(L)] = 1
    elif order == "contiguous":
        pat[np.arange(L) * K // L, np.arange(L)] = 1
    else:
        raise ValueError(f"order: expected 'strided' or 'contiguous', found {order!r}")
    return pat
