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


def _stack_from_visibility(geometry, visibility, patterns=None, alpha=1.0, dark=0.0,
                           seed=None, bin_width=8e-12, irf_fwhm=128e-12):
    """A stack whose segments are lit exactly where ``visibility`` says (no mesh needed)."""
    from data_synth import expected_transient, time_window
    from shadowcarve import TransientStack, path_times, radiance_weights

    L = geometry.n_spots
    patterns = np.eye(L, dtype=np.uint8) if patterns is None else np.asarray(patterns)
    times = path_times(geometry)
    amps = alpha * radiance_weights(geometry) * visibility
    t0, T = time_window(times, bin_width, irf_fwhm)
    rng = np.random.default_rng(seed)
    out = []
    for p in patterns:
        on = np.flatnonzero(p)
        rate = expected_transient(times[on], amps[on], t0, bin_width, T, irf_fwhm) + dark
        out.append(rate if seed is None else rng.poisson(rate).astype(np.uint16))
    return TransientStack(geometry=geometry, patterns=patterns, transients=np.stack(out),
                          bin_width=bin_width, t0=t0, irf_fwhm=irf_fwhm)


@pytest.fixture(scope="session")
def stack_from_visibility():
    """Factory: ``stack_from_visibility(geometry, visibility, patterns, alpha, dark, seed)``;
    ``seed=None`` gives expected counts (float), else a Poisson draw (uint16)."""
    return _stack_from_visibility


@pytest.fixture(scope="session")
def sphere_visibility(small_geometry, sphere_mesh):
    from data_synth import segment_visibility
    return segment_visibility(sphere_mesh, small_geometry.laser_points,
                              small_geometry.detector_points)


def assert_same_stack(a, b, ignore=()):
    """Two stacks hold the same geometry, patterns, timing, counts (values and dtype)
    and extra fields (those named in ``ignore`` aside), bit for bit."""
    ga, gb = a.geometry, b.geometry
    for name in ("laser_origin", "camera_origin", "laser_points", "detector_points",
                 "volume_min", "volume_max", "laser_normals", "detector_normals"):
        va, vb = getattr(ga, name), getattr(gb, name)
        assert (va is None) == (vb is None), name
        if va is not None:
            np.testing.assert_array_equal(va, vb, err_msg=name)
    assert ga.detector_grid == gb.detector_grid
    assert ga.radiance_model == gb.radiance_model
    np.testing.assert_array_equal(a.patterns, b.patterns)
    assert (a.bin_width, a.t0, a.irf_fwhm) == (b.bin_width, b.t0, b.irf_fwhm)
    assert a.transients.dtype == b.transients.dtype
    np.testing.assert_array_equal(np.asarray(a.transients), np.asarray(b.transients))
    ka = {k for k in a.extra if k not in ignore}
    assert ka == {k for k in b.extra if k not in ignore}
    for key in ka:
        va, vb = np.asarray(a.extra[key]), np.asarray(b.extra[key])
        assert va.dtype == vb.dtype, key
        np.testing.assert_array_equal(va, vb, err_msg=key)


def segment_in_boxes(a, d, lo, hi):
    """Entry and exit parameters of segments ``a + t d`` (t in [0, 1]) in the half-open
    boxes ``[lo, hi)``, by the slab method (a segment parallel to an axis is inside only
    where ``lo <= a < hi``). Broadcasts over leading axes: (..., 3) -> (...,), (...,).
    The segment meets a box over a positive length where ``leave > enter``."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - a) / d, (hi - a) / d
    par = d == 0
    inside = (a >= lo) & (a < hi)
    tmin = np.where(par, np.where(inside, -np.inf, np.inf), np.minimum(t1, t2))
    tmax = np.where(par, np.where(inside, np.inf, -np.inf), np.maximum(t1, t2))
    return np.maximum(tmin.max(axis=-1), 0.0), np.minimum(tmax.min(axis=-1), 1.0)
