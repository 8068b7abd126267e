"""Small shared fixtures: a two-wall setup with few spots and detectors, and scenes."""

import numpy as np
import pytest

from data_synth import TwoWallSetup, place_in_volume, synthesize
from data_synth.scenes import make_scene


@pytest.fixture(scope="session")
def small_setup():
    """The default two-wall layout with 4 x 3 spots and 16 x 12 detectors."""
    return TwoWallSetup(laser_grid=(4, 3), detector_grid=(16, 12))


@pytest.fixture(scope="session")
def small_geometry(small_setup):
    return small_setup.geometry()


@pytest.fixture(scope="session")
def sphere_mesh(small_geometry):
    """A sphere of diameter 0.3 m at the volume centre."""
    mesh = make_scene("sphere")
    return place_in_volume(mesh, small_geometry.volume_min, small_geometry.volume_max,
                           fill=0.3 / 0.8)


@pytest.fixture(scope="session")
def noiseless_stack_path(tmp_path_factory, small_geometry, sphere_mesh):
    """A noiseless per-spot float64 stack of the sphere, with its ground truth beside it."""
    path = tmp_path_factory.mktemp("stacks") / "sphere.npz"
    synthesize(sphere_mesh, small_geometry, str(path), photons=500.0, dark=0.0,
               noiseless=True, dtype=np.float64, progress=False)
    return path
