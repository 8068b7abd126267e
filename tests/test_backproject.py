import numpy as np
import pytest

from data_synth import expected_transient, ground_truth_paths, grouped_patterns
from shadowcarve import read_stack
from shadowcarve.backproject import auto_threshold, backproject_stack
from shadowcarve.operator import shadow_operator
from shadowcarve.voxels import grid_for_volume


@pytest.fixture(scope="module")
def small_operator(small_geometry):
    grid = grid_for_volume(small_geometry.volume_min, small_geometry.volume_max, 10)
    pat = grouped_patterns(small_geometry.n_spots, 4)
    return shadow_operator(small_geometry, pat, grid, 300, 1.10e-8, 16e-12, 128e-12)


@pytest.mark.parametrize("tof", [True, False])
def test_adjoint_is_consistent_to_round_off(small_geometry, tof):
    grid = grid_for_volume(small_geometry.volume_min, small_geometry.volume_max, 12)
    pat = grouped_patterns(small_geometry.n_spots, 3)
    op = shadow_operator(small_geometry, pat, grid, 700, 1.08e-8, 10e-12, 128e-12, tof=tof)
    rng = np.random.default_rng(0)
    x = rng.random(grid.n_voxels)
    y = rng.random((op.n_measurements, op.n_detectors, op.n_bins))
    lhs = float(np.sum(op.forward(x) * y))
    rhs = float(np.dot(x, op.adjoint(y)))
    assert lhs == pytest.approx(rhs, rel=1e-11)
    assert abs(lhs) > 1.0


def test_explicit_matrix_equals_the_matrix_free_operator(small_operator):
    op = small_operator
    A = op.to_sparse()
    assert A.shape == op.shape
    rng = np.random.default_rng(1)
    x = rng.random(op.grid.n_voxels)
    y = rng.random(op.shape[0])
    np.testing.assert_allclose(A @ x, op.forward(x).ravel(), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(A.T @ y, op.adjoint(y.reshape(op.n_measurements,
                                                             op.n_detectors, -1)),
                               rtol=1e-10, atol=1e-12)


def test_single_voxel_backprojection_is_its_impulse_response(small_geometry, small_operator):
    op = small_operator
    grid = op.grid
    v = np.ravel_multi_index((5, 4, 5), grid.shape)
    e = np.zeros(grid.n_voxels)
    e[v] = 1.0
    response = op.forward(e)
    # independent: the rays whose segment crosses the voxel cube (slab test), each adding
    # its pulse w(l, s) * IRF at its time of flight to its transient
    lo = grid.origin + np.array(np.unravel_index(v, grid.shape)) * grid.voxel_size
    hi = lo + grid.voxel_size
    from shadowcarve import path_times, radiance_weights
    t, w = path_times(small_geometry), radiance_weights(small_geometry)
    ref = np.zeros_like(response)
    pat = grouped_patterns(small_geometry.n_spots, 4)
    crossing = 0
    for k in range(op.n_measurements):
        for l in np.flatnonzero(pat[k]):
            a = small_geometry.laser_points[l]
            for s in range(small_geometry.n_detectors):
                d = small_geometry.detector_points[s] - a
                with np.errstate(divide="ignore"):
                    t1, t2 = (lo - a) / d, (hi - a) / d
                enter = max(np.minimum(t1, t2).max(), 0.0)
                leave = min(np.maximum(t1, t2).min(), 1.0)
                if leave > enter:
                    crossing += 1
                    ref[k, s] += expected_transient([[t[l, s]]], [[w[l, s]]], op.t0,
                                                    op.bin_width, op.n_bins,
                                                    128e-12)[0]
    assert crossing > 10
    # (both truncate the Gaussian at 6 sigma, with windows that differ by a bin: 1e-9)
    np.testing.assert_allclose(response, ref, rtol=1e-9, atol=1e-8)
    # and its backprojection value against data y is the dot product with that response
    y = np.random.default_rng(2).random(response.shape)
    assert op.adjoint(y)[v] == pytest.approx(float(np.sum(response * y)), rel=1e-10)


def test_noiseless_backprojection_recovers_the_visual_hull(noiseless_stack_path):
    stack = read_stack(noiseless_stack_path)
    vis = np.load(ground_truth_paths(noiseless_stack_path)["visibility"])
    res = backproject_stack(stack, resolution=16)
    assert res.alpha == pytest.approx(float(stack.extra["synth_alpha"]), rel=1e-3)
    from shadowcarve.carve import carve
    from shadowcarve.gating import ShadowRays
    rays = ShadowRays.from_visibility(stack.geometry, vis)
    # f = 1 exactly where every ray through the voxel is shadowed (cube rule for all rays)
    hull = carve(rays, res.grid, mode="exact", lit_radius=0.9).occupied
    np.testing.assert_allclose(res.value[hull], 1.0, atol=1e-6)
    assert np.all(res.value[~hull & ~res.unobserved] < 1 - 1e-6)
    assert res.occupied[hull].all()


def test_auto_threshold_is_relative_to_the_most_shadowed_voxels():
    v = np.concatenate([np.zeros(9000), np.linspace(0, 0.8, 1000)])
    assert auto_threshold(v) == pytest.approx(0.9 * np.percentile(v, 99.9))
    assert auto_threshold(np.zeros(10)) == 0.5


@pytest.mark.parametrize("solver", ["pgd", "lsq"])
def test_bounded_solvers_stay_in_bounds_and_lower_the_residual(noiseless_stack_path, solver):
    from shadowcarve.gating import dark_levels
    stack = read_stack(noiseless_stack_path)
    bp = backproject_stack(stack, resolution=8)
    res = backproject_stack(stack, resolution=8, solver=solver,
                            iterations=15 if solver == "pgd" else 3)
    assert res.value.min() >= 0 and res.value.max() <= 1
    op = shadow_operator(stack.geometry, stack.patterns, res.grid, stack.n_bins, stack.t0,
                         stack.bin_width, stack.irf_fwhm)
    dark = dark_levels(stack)
    y = np.stack([op.pulses(k, np.ones(op.offsets[k, -1] - op.offsets[k, 0]))
                  - (stack.measurement(k) - dark[k][:, None]) / res.alpha
                  for k in range(stack.n_measurements)])

    def residual(v):
        return np.linalg.norm(op.forward(v.ravel()) - y)
    assert residual(res.value) < residual(bp.value)


def test_unoccluded_transient_includes_rays_that_miss_the_grid(small_geometry):
    from data_synth import grouped_patterns
    from shadowcarve.geometry import path_times
    from shadowcarve.voxels import Grid
    patterns = grouped_patterns(small_geometry.n_spots, 3)
    taus = path_times(small_geometry)
    t0, bw = taus.min() - 1e-9, 16e-12
    n_bins = int((np.ptp(taus) + 2e-9) / bw)
    small = Grid(origin=[-0.05, -0.05, -0.05], voxel_size=0.025, shape=(4, 4, 4))
    huge = Grid(origin=[-5.0, -5.0, -5.0], voxel_size=1.0, shape=(10, 10, 10))
    for tof in (True, False):
        a = shadow_operator(small_geometry, patterns, small, n_bins, t0, bw, 128e-12, tof)
        b = shadow_operator(small_geometry, patterns, huge, n_bins, t0, bw, 128e-12, tof)
        assert len(b.taus) == small_geometry.n_spots * small_geometry.n_detectors
        assert len(a.taus) < len(b.taus) and a.outside is not None and b.outside is None
        for k in range(len(patterns)):
            np.testing.assert_allclose(a.unoccluded(k), b.unoccluded(k), rtol=1e-12,
                                       atol=1e-15)


def test_operator_checks_its_inputs(small_geometry, small_operator):
    from shadowcarve import InputError
    op = small_operator
    for call, param in ((lambda: op.ray_backproject(np.ones(1)), "values"),
                        (lambda: op.pulses(0, np.ones(1)), "ray_values"),
                        (lambda: op.pulses(op.n_measurements, np.ones(1)), "k"),
                        (lambda: op.adjoint(np.ones((1, 1, 1))), "transients")):
        with pytest.raises(InputError) as err:
            call()
        assert err.value.param == param
    grid = op.grid
    L = small_geometry.n_spots
    good = dict(patterns=np.eye(L), n_bins=300, t0=1.1e-8, bin_width=16e-12,
                irf_fwhm=128e-12)
    for name, value in (("patterns", np.eye(L)[:, :-1]), ("patterns", np.full((2, L), 0.5)),
                        ("n_bins", 0), ("n_bins", -3), ("bin_width", 0.0),
                        ("irf_fwhm", -1e-12), ("irf_fwhm", 0.0), ("t0", np.nan)):
        kw = dict(good, **{name: value})
        with pytest.raises(InputError) as err:
            shadow_operator(small_geometry, kw["patterns"], grid, kw["n_bins"], kw["t0"],
                            kw["bin_width"], kw["irf_fwhm"])
        assert err.value.param == name


def _level_stack(geometry, visibility, photons, patterns, seed, stack_from_visibility):
    from shadowcarve import radiance_weights
    alpha = photons / radiance_weights(geometry).max()      # the brightest ray's photons
    return stack_from_visibility(geometry, visibility, patterns, alpha=alpha, dark=0.002,
                                 seed=seed)


@pytest.mark.parametrize("measurements", [None, 4])
def test_a_few_photons_per_ray_backproject_the_shape_and_an_empty_scene_nothing(
        small_geometry, sphere_visibility, stack_from_visibility, measurements):
    """At 15 and 8 photons per ray no shadowed ray alone is 5 standard deviations dark,
    but hundreds are beyond 3 or 2 where noise puts a few (and as many brighter): the
    sphere backprojects much as from its noiseless stack (IoU of the occupied voxels
    above 0.8), and the empty scene at 8, 15 and 300 photons to nothing."""
    g = small_geometry
    patterns = None if measurements is None else grouped_patterns(g.n_spots, measurements)
    for photons in (15.0, 8.0):
        clean = backproject_stack(_level_stack(g, sphere_visibility, photons, patterns, None,
                                               stack_from_visibility), resolution=32)
        noisy = backproject_stack(_level_stack(g, sphere_visibility, photons, patterns, 1,
                                               stack_from_visibility), resolution=32)
        assert noisy.shadowed and clean.occupied.sum() > 500
        both = (noisy.occupied & clean.occupied).sum()
        assert both / (noisy.occupied | clean.occupied).sum() > 0.8
    empty = np.ones_like(sphere_visibility)
    for photons in (8.0, 15.0, 300.0):
        for seed in (1, 2):
            res = backproject_stack(_level_stack(g, empty, photons, patterns, seed,
                                                 stack_from_visibility), resolution=32)
            assert not res.shadowed and not res.occupied.any()


def test_the_shadow_rules_count_rays_against_chance_and_against_brighter_rays():
    """2160 rays of 15 expected photons: 3 rays 3.2 deviations dark are chance, 30 are
    not; 60 rays 2.5 deviations (and 65 %) dark against 10 as bright are a shadow, against
    40 as bright noise."""
    from shadowcarve.backproject import shadow_significant
    n, lam = 2160, 15.0
    expected, variance = np.full(n, lam), np.full(n, lam)
    deficit = np.zeros(n)
    deficit[:3] = 3.2 * np.sqrt(lam)
    assert not shadow_significant(deficit, expected, variance)
    deficit[:30] = 3.2 * np.sqrt(lam)
    assert shadow_significant(deficit, expected, variance)
    deficit[:] = 0.0
    deficit[:60] = 2.5 * np.sqrt(lam)
    deficit[-10:] = -2.5 * np.sqrt(lam)
    assert shadow_significant(deficit, expected, variance)
    deficit[-40:] = -2.5 * np.sqrt(lam)
    assert not shadow_significant(deficit, expected, variance)
    deficit[:] = 0.0
    deficit[0] = 5.5 * np.sqrt(lam)                       # one ray alone, far enough
    assert shadow_significant(deficit, expected, variance)
