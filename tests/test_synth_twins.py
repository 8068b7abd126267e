"""data_synth.twins: objects that block the same segments, and so give the same stack."""

import numpy as np
import pytest

from data_synth import TwoWallSetup, synthesize
from data_synth.twins import ball_zone, coin, disc_lens, max_tilt
from shadowcarve import read_stack
from shadowcarve.geometry import segments_blocked


@pytest.fixture(scope="module")
def geometry():
    return TwoWallSetup(laser_grid=(5, 3), detector_grid=(24, 16)).geometry()


def _blocked(mesh, g):
    return segments_blocked(mesh, g.laser_points, g.detector_points)


def test_max_tilt_is_the_angle_of_the_segments_passing_near():
    lasers = np.array([[0.6, 0.0, 0.0], [0.6, 0.3, 0.0]])
    detectors = np.array([[-0.6, 0.3, 0.4], [-0.6, 0.3, 0.0]])
    # segment 0 -> 0 passes through (0, 0.15, 0.2): 0.5 m across over 1.2 m
    assert max_tilt(lasers, detectors, (0.0, 0.15, 0.2), 0.01) == pytest.approx(
        np.arctan2(0.5, 1.2))
    # every segment within 1 m: the steepest is 0 -> 0
    assert max_tilt(lasers, detectors, (0.0, 0.0, 0.0), 1.0) == pytest.approx(
        np.arctan2(0.5, 1.2))
    assert max_tilt(lasers, detectors, (0.0, 5.0, 5.0), 0.1) == 0.0


def test_a_ball_and_its_zone_give_the_same_stack(geometry, tmp_path):
    g, radius = geometry, 0.18
    tilt = max_tilt(g.laser_points, g.detector_points, (0, 0, 0), radius)
    assert np.radians(30) < tilt < np.radians(50)
    ball = ball_zone(radius, radius * (1 - 1e-9), subdivisions=5)
    zone = ball_zone(radius, radius * np.sin(tilt), subdivisions=5)
    blocked = _blocked(ball, g)
    assert 0.2 < blocked.mean() < 0.8
    np.testing.assert_array_equal(_blocked(zone, g), blocked)
    # a zone much thinner misses rays (on this sparse grid 0.6 of the bound still does not)
    assert (_blocked(ball_zone(radius, 0.3 * radius * np.sin(tilt)), g) < blocked).any()
    paths = [str(tmp_path / f"{n}.npz") for n in ("ball", "zone")]
    for mesh, path in zip((ball, zone), paths):
        synthesize(mesh, g, path, photons=100.0, dark=0.002, seed=5, progress=False)
    with read_stack(paths[0]) as a, read_stack(paths[1]) as b:
        np.testing.assert_array_equal(np.asarray(a.transients), np.asarray(b.transients))


def test_a_disc_and_its_lens_block_the_same_segments(geometry):
    g, radius = geometry, 0.2
    tilt = max_tilt(g.laser_points, g.detector_points, (0, 0, 0), radius)
    disc = coin(radius, 0.03)
    lens = disc_lens(radius, 0.03, np.pi / 2 - tilt - np.radians(3))
    assert lens.volume > 2 * disc.volume     # summed over both parts
    blocked = _blocked(disc, g)
    assert 0.2 < blocked.mean() < 0.8
    np.testing.assert_array_equal(_blocked(lens, g), blocked)
    # a rim much steeper than 90 degrees - tilt pokes out of the disc's shadows
    steep = disc_lens(radius, 0.03, np.pi / 2 - tilt + np.radians(40))
    assert (_blocked(steep, g) > blocked).any()


@pytest.mark.parametrize("call", [lambda: ball_zone(0.1, 0.2), lambda: disc_lens(0.1, 0.01, 2.0)])
def test_twins_name_a_bad_parameter(call):
    with pytest.raises(ValueError, match="half_width|rim_angle"):
        call()
