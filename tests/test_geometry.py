import numpy as np
import pytest

from shadowcarve import SPEED_OF_LIGHT, Geometry, InputError, path_times, radiance_weights


def _geometry(**kw):
    base = dict(laser_origin=[0, -1, 0], camera_origin=[0, -1, 1],
                laser_points=[[1, 0, 0], [1, 0, 1]], detector_points=[[-1, 0, 0]])
    base.update(kw)
    return Geometry(**base)


def test_path_time_of_one_pair():
    g = _geometry()
    t = path_times(g)
    # |l-g| = sqrt(2), |s-l| = 2, |s-h| = sqrt(1 + 1 + 1)
    assert t.shape == (2, 1)
    assert t[0, 0] == pytest.approx((np.sqrt(2) + 2 + np.sqrt(3)) / SPEED_OF_LIGHT, rel=1e-14)
    # second spot: |l-g| = sqrt(1+1+1), |s-l| = sqrt(4+1)
    assert t[1, 0] == pytest.approx((np.sqrt(3) + np.sqrt(5) + np.sqrt(3)) / SPEED_OF_LIGHT)


def test_radiance_weights_inverse_square_and_lambertian():
    g = _geometry()
    w = radiance_weights(g)
    np.testing.assert_allclose(w[:, 0], [1 / 4, 1 / 5])
    gl = _geometry(laser_normals=[[-1, 0, 0]] * 2, detector_normals=[[1, 0, 0]],
                   radiance_model="lambertian")
    wl = radiance_weights(gl)
    cos = 2 / np.sqrt(5)  # both cosines of the oblique segment
    np.testing.assert_allclose(wl[:, 0], [1 / 4, cos * cos / 5])


@pytest.mark.parametrize("kw, field", [
    (dict(laser_points=[[1, 0, 0, 0]]), "laser_points"),
    (dict(detector_points=[[np.nan, 0, 0]]), "detector_points"),
    (dict(laser_origin=[0, 0]), "laser_origin"),
    (dict(detector_points=[[1, 0, 0]]), "laser_points'/'detector_points"),
    (dict(detector_grid=[2, 2]), "detector_grid"),
    (dict(volume_min=[0, 0, 0], volume_max=[1, -1, 1]), "volume_max"),
    (dict(volume_min=[0, 0, 0]), "volume_min"),
    (dict(radiance_model="lambertian"), "radiance_model"),
    (dict(laser_normals=[[0, 0, 0], [1, 0, 0]]), "laser_normals"),
])
def test_geometry_validation_names_the_field(kw, field):
    with pytest.raises(InputError, match=field):
        _geometry(**kw)


@pytest.mark.parametrize("n, m", [(1, 1), (3, 200), (60, 4400), (2500, 7)])
def test_the_closest_spot_detector_pair_is_the_brute_force_one(n, m):
    """Points a few metres from the origin, one pair planted 3 mm apart: the distance
    equals the minimum over every pair (to rounding), however the sets compare in size."""
    from shadowcarve.geometry import _min_pair_distance
    rng = np.random.default_rng(n + m)
    a, b = rng.uniform(-2, 2, (n, 3)) + [5, 0, 0], rng.uniform(-2, 2, (m, 3)) + [5, 0, 0]
    b[-1] = a[n // 2] + [0.003, 0.0, 0.0]
    brute = np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(axis=2)).min()
    assert brute <= 0.003 + 1e-12
    assert _min_pair_distance(a, b) == pytest.approx(brute, rel=1e-12, abs=1e-15)
    assert _min_pair_distance(b, a) == pytest.approx(brute, rel=1e-12, abs=1e-15)


def test_segments_blocked_by_a_cube_follow_the_geometry():
    """A unit cube at the origin: a segment is blocked where the straight line between its
    ends passes through the cube, not where it stops short or passes beside it."""
    import trimesh
    from shadowcarve.geometry import segments_blocked
    cube = trimesh.creation.box((1.0, 1.0, 1.0))
    lasers = np.array([[-2.0, 0.0, 0.0], [-2.0, 0.8, 0.0]])
    detectors = np.array([[2.0, 0.0, 0.0], [2.0, 0.8, 0.0], [-0.6, 0.0, 0.0]])
    # (0 -> 0) through; (0 -> 0.8) and (0.8 -> 0) cross x = -0.5 .. 0.5 at |y| <= 0.5;
    # (0.8 -> 0.8) passes at y = 0.8; the third detector stops before the face x = -0.5
    expected = np.array([[True, True, False], [True, False, False]])
    np.testing.assert_array_equal(segments_blocked(cube, lasers, detectors), expected)
    inverted = cube.copy()
    inverted.invert()                    # orientation does not matter to ray casting
    np.testing.assert_array_equal(segments_blocked(inverted, lasers, detectors, 2), expected)
