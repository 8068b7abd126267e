"""Two-wall capture setups and laser patterns.

The geometry and the patterns are built by the library (:func:`shadowcarve.geometry.
two_wall_geometry`, :mod:`shadowcarve.patterns`); this module holds the synthesizer's
setup record and re-exports them.

The default follows the papers' experiment: two parallel walls 1.2 m apart (imaging wall
at x = -0.6 m, illumination wall at x = +0.6 m), a 10 x 6 laser grid on the illumination
wall, an 80 x 55 detector grid on the imaging wall, laser and SPAD about 1.5 m in front
of the gap (y = -1.5 m), 8 ps bins and a 128 ps IRF (FWHM). z is up. Arrival times then
span 11.3-17.8 ns (about 810 bins of 8 ps). Every number can be changed.
"""

from dataclasses import dataclass

import numpy as np

from shadowcarve.geometry import two_wall_geometry, wall_grid
from shadowcarve.patterns import grouped_patterns, per_spot_patterns

__all__ = ["TwoWallSetup", "wall_grid", "per_spot_patterns", "grouped_patterns"]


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
        return two_wall_geometry(self.laser_grid, self.detector_grid, self.wall_gap,
                                 self.laser_extent, self.detector_extent, self.laser_origin,
                                 self.camera_origin, self.volume_min, self.volume_max,
                                 lambertian)
