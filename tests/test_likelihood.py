"""The transient likelihood: gradient, forward model against the synthesizer, fits."""

import numpy as np
import pytest

from data_synth import (TwoWallSetup, alpha_for_photons, grouped_patterns, place_in_volume,
                        segment_visibility)
from data_synth.scenes import make_scene
from shadowcarve.carve import carve
from shadowcarve.errors import InputError
from shadowcarve.gating import ShadowRays
from shadowcarve.cleanup import fill_cavities
from shadowcarve.likelihood import (PoissonWorkspace, crop_box, decided_exactly,
                                    fit_occupancy, likelihood_stack, objective,
                                    occupancy_deviance, transient_model, tv_prior)
from shadowcarve.metrics import grid_occupancy, volume_metrics
from shadowcarve.voxels import grid_for_volume


@pytest.fixture(scope="module")
def tiny_geometry():
    return TwoWallSetup(laser_grid=(3, 2), detector_grid=(6, 4)).geometry()


@pytest.fixture(scope="module")
def torus_setup():
    """6 x 4 spots, 16 x 12 detectors and a torus (the tests' own small scene)."""
    geometry = TwoWallSetup(laser_grid=(6, 4), detector_grid=(16, 12)).geometry()
    mesh = place_in_volume(make_scene("torus"), geometry.volume_min, geometry.volume_max,
                           fill=0.5)
    vis = segment_visibility(mesh, geometry.laser_points, geometry.detector_points)
    return geometry, mesh, vis


def _truth_of(geometry, vis):
    """Per-ray visibility of a model's rays (the synthesizer's true geometry)."""
    return lambda model: vis[model.operator.ray_l, model.operator.ray_s].astype(float)


@pytest.mark.parametrize("radius", [0.5, 0.0])
def test_gradient_matches_finite_differences(tiny_geometry, sphere_visibility_tiny, radius,
                                             stack_from_visibility):
    stack = stack_from_visibility(tiny_geometry, sphere_visibility_tiny,
                                  patterns=grouped_patterns(6, 2), alpha=80.0, dark=0.01,
                                  seed=3)
    grid = grid_for_volume(tiny_geometry.volume_min, tiny_geometry.volume_max, 8)
    model = transient_model(stack, grid, 60.0, radius=radius)
    rng = np.random.default_rng(0)
    x = rng.random(grid.n_voxels) * 1.5
    _, grad, grad_a = objective(model, x, 60.0, smoothness=0.7, sparsity=0.1)
    # voxels that some ray sees (the others have the priors' gradient only)
    seen = np.flatnonzero(model.spread(np.ones(model.n_rays)) > 0.05)
    for v in list(rng.choice(seen, 6, replace=False)) + list(rng.choice(grid.n_voxels, 2)):
        e = np.zeros_like(x)
        e[v] = 1e-6
        fd = (objective(model, x + e, 60.0, 0.7, 0.1)[0]
              - objective(model, x - e, 60.0, 0.7, 0.1)[0]) / 2e-6
        assert grad[v] == pytest.approx(fd, rel=1e-4, abs=1e-6)
    fd = (objective(model, x, 60.0 * np.exp(1e-6), 0.7, 0.1)[0]
          - objective(model, x, 60.0 * np.exp(-1e-6), 0.7, 0.1)[0]) / 2e-6
    assert grad_a == pytest.approx(fd, rel=1e-5)


@pytest.fixture(scope="module")
def sphere_visibility_tiny(tiny_geometry):
    mesh = place_in_volume(make_scene("sphere"), tiny_geometry.volume_min,
                           tiny_geometry.volume_max, fill=0.5)
    return segment_visibility(mesh, tiny_geometry.laser_points,
                              tiny_geometry.detector_points)


def test_tv_prior_gradient():
    p = np.random.default_rng(1).random((4, 5, 3))
    value, grad = tv_prior(p, 1.3)
    e = np.zeros_like(p)
    e[1, 2, 1] = 1e-6
    fd = (tv_prior(p + e, 1.3)[0] - tv_prior(p - e, 1.3)[0]) / 2e-6
    assert grad[1, 2, 1] == pytest.approx(fd, rel=1e-5)
    assert tv_prior(np.ones((3, 3, 3)), 1.0)[0] == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("K", [24, 4, 1])
def test_forward_model_is_the_synthesizer(torus_setup, stack_from_visibility, K):
    """With the true visibilities the model's expected counts are the synthesizer's
    (up to the IRF tails beyond the windows when pulses overlap)."""
    geometry, _, vis = torus_setup
    stack = stack_from_visibility(geometry, vis, patterns=grouped_patterns(24, K),
                                  alpha=200.0, dark=0.05)
    grid = grid_for_volume(geometry.volume_min, geometry.volume_max, 16)
    model = transient_model(stack, grid, 200.0, dark=np.full((K, geometry.n_detectors),
                                                                 0.05))
    mu = model.poisson(_truth_of(geometry, vis)(model), 200.0)["mu"]
    # per spot each transient reads its ray's window alone: the same numbers; else a
    # bin can miss a neighbouring pulse's tail beyond its window (< 3e-3 of a pulse)
    photons = 200.0 * model.unit_amps.max()
    tol = 1e-9 if K == 24 else 3e-3
    assert np.max(np.abs(mu - model.counts)) <= tol * photons
    k = 0
    np.testing.assert_allclose(model.dense(mu, k)[:, model.bins[:5]].sum(),
                               model.dense(model.counts, k)[:, model.bins[:5]].sum(),
                               rtol=1e-2)


def test_forward_model_at_the_poisson_level(torus_setup, stack_from_visibility):
    """On a Poisson draw with the true geometry, every segment's residual is N(0, 1)."""
    geometry, _, vis = torus_setup
    stack = stack_from_visibility(geometry, vis, patterns=grouped_patterns(24, 4),
                                  alpha=150.0, dark=0.02, seed=5)
    grid = grid_for_volume(geometry.volume_min, geometry.volume_max, 16)
    model = transient_model(stack, grid, 150.0)
    terms = model.poisson(_truth_of(geometry, vis)(model), 150.0)
    z = model.ray_zscores(terms["mu"])
    lit = _truth_of(geometry, vis)(model) > 0
    # lit rays (about 90 photons each): Gaussian residuals
    assert abs(z[lit].mean()) < 0.1
    assert 0.9 < z[lit].std() < 1.1
    assert np.mean(np.abs(z[lit]) > 4) < 2e-3
    # shadowed rays see the dark counts alone (0.8 per window): skewed, still centred
    assert abs(z[~lit].mean()) < 0.1
    assert 0.7 < z[~lit].std() < 1.3
    # Pearson chi^2 per read bin near 1
    chi2 = np.sum((model.counts - terms["mu"]) ** 2 / terms["mu"]) / len(model.counts)
    assert 0.9 < chi2 < 1.1


def test_voxelised_truth_explains_the_rays(torus_setup, stack_from_visibility):
    """The voxel transmittance of the true shape agrees with the true visibility."""
    geometry, mesh, vis = torus_setup
    stack = stack_from_visibility(geometry, vis, alpha=100.0)
    grid = grid_for_volume(geometry.volume_min, geometry.volume_max, 48)
    model = transient_model(stack, grid, 100.0)
    x = np.where(grid_occupancy(mesh, grid), 8.0, 0.0)
    lit = np.exp(-model.depths(x)) > 0.5
    assert np.mean(lit == _truth_of(geometry, vis)(model).astype(bool)) > 0.95


def test_residuals_flag_a_wrong_segment(torus_setup, stack_from_visibility):
    geometry, _, vis = torus_setup
    grid = grid_for_volume(geometry.volume_min, geometry.volume_max, 16)
    op_rays = transient_model(stack_from_visibility(geometry, vis, alpha=1.0), grid,
                              1.0).operator
    lit = np.flatnonzero(vis[op_rays.ray_l, op_rays.ray_s])
    l, s = op_rays.ray_l[lit[100]], op_rays.ray_s[lit[100]]   # a lit segment in the grid
    wrong = vis.copy()
    wrong[l, s] = False     # the data: segment (l, s) is dark although nothing blocks it
    stack = stack_from_visibility(geometry, wrong, alpha=300.0, dark=0.01, seed=2)
    model = transient_model(stack, grid, 300.0)
    z = model.ray_zscores(model.poisson(_truth_of(geometry, vis)(model), 300.0)["mu"])
    ray = np.flatnonzero((model.operator.ray_l == l) & (model.operator.ray_s == s))
    assert z[ray] < -10 and z[ray] == z.min()
    lit = _truth_of(geometry, vis)(model) > 0
    assert np.sum(np.abs(z[lit]) > 6) == 1     # the others are fine


def _hull(geometry, vis, grid):
    return carve(ShadowRays.from_visibility(geometry, vis), grid, mode="exact").occupied


def test_noiseless_per_spot_is_the_exact_hull(torus_setup, stack_from_visibility):
    """A noiseless per-spot stack: gating decides every ray right, so the likelihood
    method returns the carving, which is the exact hull of the true visibility."""
    geometry, mesh, vis = torus_setup
    stack = stack_from_visibility(geometry, vis, alpha=500.0)
    rays, carving, fit, timings = likelihood_stack(stack, resolution=24, alpha=500.0)
    hull = _hull(geometry, vis, carving.grid)
    assert decided_exactly(stack, rays)
    assert np.array_equal(fit.occupied, hull) and np.array_equal(carving.occupied, hull)
    assert fit.iterations == 0 and fit.params["evaluations"] == 0
    assert fit.ray_residual.shape == (24, 192)
    assert set(timings) == {"gating", "carving", "model"}
    noisy = stack_from_visibility(geometry, vis, alpha=500.0, dark=0.002, seed=1)
    assert not decided_exactly(noisy, rays)          # photon counts: fitted


def test_noiseless_fit_keeps_the_hull(torus_setup, stack_from_visibility):
    """Fitted anyway, without priors and with the carving's radius, the fit keeps the
    visual hull (and adds a few voxels that no ray says are empty)."""
    geometry, mesh, vis = torus_setup
    stack = stack_from_visibility(geometry, vis, alpha=500.0)
    grid = grid_for_volume(geometry.volume_min, geometry.volume_max, 24)
    hull = _hull(geometry, vis, grid)
    model = transient_model(stack, grid, 500.0, dark=np.zeros((24, 192)), radius=0.5)
    fit = fit_occupancy(model, np.where(hull, 1.5, 0.0), smoothness=0.0, iterations=20)
    assert np.all(fit.occupied[hull])
    assert volume_metrics(fit.occupied, hull)["iou"] >= 0.85
    assert fit.probability.min() >= 0 and fit.probability.max() <= 1
    assert fit.alpha == 500.0


def test_multiplexed_noisy_fit_beats_gating(torus_setup, stack_from_visibility):
    """K = 1 at 300 photons, alpha calibrated: the fit keeps the voxels gating drills."""
    geometry, mesh, vis = torus_setup
    alpha = alpha_for_photons(geometry, 300.0)
    stack = stack_from_visibility(geometry, vis, patterns=grouped_patterns(24, 1),
                                  alpha=alpha, dark=0.002, seed=4)
    rays, carving, fit, timings = likelihood_stack(stack, resolution=24, iterations=20)
    assert "alpha" in timings
    # the fit's own 20 iterations from gating's rays (the short fit's 5 apart)
    assert fit.iterations == 20 and fit.params["alpha_history"][0] == rays.alpha
    assert fit.alpha == pytest.approx(alpha, rel=0.05)
    truth = grid_occupancy(mesh, carving.grid)
    ours, theirs = volume_metrics(fit.occupied, truth), volume_metrics(carving.occupied,
                                                                       truth)
    assert ours["recall"] >= theirs["recall"] + 0.03
    assert ours["iou"] >= theirs["iou"] - 0.08    # a coarse grid: a little bloat


def test_given_rays_skip_the_first_gating_and_change_nothing(torus_setup,
                                                             stack_from_visibility,
                                                             monkeypatch):
    """The rays of the carving that asked for the fit (what method 'auto' passes on): the
    same fit as gating again, with no gating pass; gating runs once (not again at the
    calibrated alpha), and its rays are gate_stack's own."""
    import shadowcarve.likelihood.job as lik
    from shadowcarve.gating import gate_stack
    geometry, _, vis = torus_setup
    stack = stack_from_visibility(geometry, vis, patterns=grouped_patterns(24, 4),
                                  alpha=alpha_for_photons(geometry, 30.0), dark=0.002,
                                  seed=6)
    calls = []
    monkeypatch.setattr(lik, "gate_stack", lambda *a, **k: calls.append(1) or
                        gate_stack(*a, **k))
    rays, carving, fit, _ = likelihood_stack(stack, resolution=16, iterations=8)
    passes_again = len(calls)
    rays2, carving2, fit2, _ = likelihood_stack(stack, resolution=16, iterations=8,
                                                rays=gate_stack(stack))
    assert passes_again == 1 and len(calls) == 1      # alpha recalibrated, not gated again
    assert fit.alpha != rays.alpha and len(fit.params["alpha_history"]) == 3
    np.testing.assert_array_equal(rays.state, gate_stack(stack).state)
    np.testing.assert_array_equal(rays.state, rays2.state)
    np.testing.assert_array_equal(carving.occupied, carving2.occupied)
    np.testing.assert_array_equal(fit.probability, fit2.probability)


def test_given_carving_skips_the_first_carving_and_changes_nothing(
        torus_setup, stack_from_visibility, monkeypatch):
    """The carving of the given rays on this grid in this mode (what method 'auto' passes
    on) starts the fit as the job's own would; one in another mode is carved again."""
    import shadowcarve.likelihood.job as lik
    from shadowcarve.gating import gate_stack
    geometry, _, vis = torus_setup
    stack = stack_from_visibility(geometry, vis, patterns=grouped_patterns(24, 4),
                                  alpha=alpha_for_photons(geometry, 30.0), dark=0.002,
                                  seed=6)
    rays = gate_stack(stack)
    _, _, fit, _ = likelihood_stack(stack, resolution=16, iterations=8, rays=rays)
    start = carve(rays, fit.grid, mode="robust")       # what the job starts from
    calls = []
    monkeypatch.setattr(lik, "carve", lambda *a, **k: calls.append(k["mode"]) or
                        carve(*a, **k))
    _, _, fit2, _ = likelihood_stack(stack, resolution=16, iterations=8, rays=rays,
                                     carving=start)
    assert calls == []                           # not carved at all
    np.testing.assert_array_equal(fit.probability, fit2.probability)
    exact = carve(rays, fit.grid, mode="exact")
    _, _, fit3, _ = likelihood_stack(stack, resolution=16, iterations=8, rays=rays,
                                     carving=exact)
    assert calls == ["robust"]                    # another mode: carved again
    np.testing.assert_array_equal(fit.probability, fit3.probability)


def test_fit_takes_the_alpha_calibrations_crop_of_the_same_box(torus_setup,
                                                               stack_from_visibility,
                                                               monkeypatch):
    """A crop does not depend on alpha: the fit runs on the alpha calibration's crop
    (paths stored once), to the same result as on a crop of its own of the same box."""
    import shadowcarve.likelihood.job as lik
    from shadowcarve.likelihood.model import TransientModel
    geometry, _, vis = torus_setup
    stack = stack_from_visibility(geometry, vis, patterns=grouped_patterns(24, 4),
                                  alpha=alpha_for_photons(geometry, 30.0), dark=0.002,
                                  seed=6)
    crops, crop = [], TransientModel.crop
    monkeypatch.setattr(TransientModel, "crop", lambda self, lo, hi: crops.append(
        (tuple(lo), tuple(hi))) or crop(self, lo, hi))
    _, _, fit, _ = likelihood_stack(stack, resolution=16, iterations=8)
    assert len(crops) == 1
    calibrate = lik._calibrate

    def own_crop(grid, model, rays, carving, fit_options, options, timings):
        out = calibrate(grid, model, rays, carving, fit_options, options, timings)
        fit_options.pop("cropped")
        return out
    monkeypatch.setattr(lik, "_calibrate", own_crop)
    _, _, fresh, _ = likelihood_stack(stack, resolution=16, iterations=8)
    assert len(crops) == 3 and crops[1] == crops[2] == crops[0]
    np.testing.assert_array_equal(fit.probability, fresh.probability)
    assert fit.alpha == fresh.alpha and fit.level == fresh.level


def test_compare_with_is_scored_as_a_whole_model_scores_it(torus_setup,
                                                           stack_from_visibility):
    """The deviances of ``compare_with`` and of an empty volume, scored on the fit's crop
    with its level sets, are those of :func:`occupancy_deviance` on the whole grid's
    model (the fit's alpha and dark levels)."""
    geometry, _, vis = torus_setup
    stack = stack_from_visibility(geometry, vis, patterns=grouped_patterns(24, 4),
                                  alpha=alpha_for_photons(geometry, 30.0), dark=0.002,
                                  seed=6)
    rays, carving, fit, _ = likelihood_stack(stack, resolution=16, iterations=8)
    other = carving.occupied.copy()
    other[tuple(np.argwhere(other)[0])] = False
    rays, carving, fit, _ = likelihood_stack(stack, resolution=16, iterations=8,
                                             compare_with=other)
    model = transient_model(stack, fit.grid, fit.alpha, dark=rays.dark)
    scored = fit.params["deviance"]
    assert scored["compared"] == pytest.approx(occupancy_deviance(model, other), rel=1e-9)
    assert scored["empty"] == pytest.approx(
        occupancy_deviance(model, np.zeros(fit.grid.shape, bool)), rel=1e-9)
    level = fill_cavities(fit.probability >= fit.level)
    assert fit.params["level_deviance"][fit.level] == pytest.approx(
        occupancy_deviance(model, level), rel=1e-9)
    with pytest.raises(InputError, match="^compare_with: "):
        likelihood_stack(stack, resolution=16, compare_with=np.zeros((3, 3, 3), bool))


def test_reference_capture_sets_the_gains(torus_setup, stack_from_visibility):
    """With an empty-scene capture of different brightness, the model's unoccluded counts
    are the reference's (alpha is then the exposure ratio)."""
    geometry, _, vis = torus_setup
    empty = np.ones_like(vis)
    ref = stack_from_visibility(geometry, empty, alpha=400.0, dark=0.0)
    stack = stack_from_visibility(geometry, vis, alpha=200.0, dark=0.0)
    grid = grid_for_volume(geometry.volume_min, geometry.volume_max, 16)
    model = transient_model(stack, grid, 0.5, dark=np.zeros((24, 192)), reference=ref)
    mu = model.poisson(_truth_of(geometry, vis)(model), 0.5)["mu"]
    np.testing.assert_allclose(mu, model.counts, rtol=1e-3, atol=1e-6 * mu.max())


def test_bad_inputs(torus_setup, stack_from_visibility, tiny_geometry,
                    sphere_visibility_tiny):
    geometry, _, vis = torus_setup
    stack = stack_from_visibility(geometry, vis, alpha=100.0)
    grid = grid_for_volume(geometry.volume_min, geometry.volume_max, 8)
    with pytest.raises(InputError, match="^alpha: "):
        transient_model(stack, grid, -1.0)
    with pytest.raises(InputError, match="^radius: "):
        transient_model(stack, grid, 1.0, radius=0.7)
    model = transient_model(stack, grid, 100.0)
    with pytest.raises(InputError, match="^smoothness: "):
        fit_occupancy(model, smoothness=-1)
    with pytest.raises(InputError, match="^crop: "):
        model.crop([0, 0, 0], [9, 1, 1])
    with pytest.raises(InputError, match="^margin: "):
        likelihood_stack(stack, resolution=8, margin=-1)
    with pytest.raises(InputError, match="^rays: "):
        likelihood_stack(stack, resolution=8, rays=ShadowRays.from_visibility(
            tiny_geometry, sphere_visibility_tiny))        # another stack's rays
    with pytest.raises(InputError, match="^x: "):
        model.depths(np.zeros(3))


def test_auto_smoothness_follows_the_photons(torus_setup, stack_from_visibility):
    from dataclasses import replace

    from shadowcarve.likelihood import auto_smoothness
    geometry, _, vis = torus_setup
    stack = stack_from_visibility(geometry, vis, alpha=1.0)
    grid = grid_for_volume(geometry.volume_min, geometry.volume_max, 8)
    model = transient_model(stack, grid, 1.0)
    per_alpha = float(np.mean(model.unit_amps))
    assert auto_smoothness(replace(model, alpha=25.0 / per_alpha)) == pytest.approx(3.0)
    assert auto_smoothness(replace(model, alpha=0.1 / per_alpha)) == 1.0
    assert auto_smoothness(replace(model, alpha=1e4 / per_alpha)) == 6.0


def test_likelihood_method_is_never_worse_on_noiseless_stacks(torus_setup,
                                                              stack_from_visibility):
    """Through the pipeline, the likelihood method on a noiseless per-spot stack gives the
    carve method's voxels (and so its scores)."""
    from shadowcarve.pipeline import reconstruct
    geometry, mesh, vis = torus_setup
    stack = stack_from_visibility(geometry, vis, alpha=500.0)
    ours = reconstruct(stack, "likelihood", resolution=24, alpha=500.0)
    carved = reconstruct(stack, "carve", resolution=24, alpha=500.0)
    assert np.array_equal(ours.occupied, carved.occupied)
    assert ours.occupied.sum() > 50
    np.testing.assert_allclose(ours.mesh.volume, carved.mesh.volume, rtol=0.02)


# ---------------------------------------------------------------------------------------
# the fit on a crop of the grid

def _embed(values, shape, box):
    out = np.zeros(shape)
    inside = tuple(slice(a, b) for a, b in zip(*box))
    out[inside] = np.reshape(values, np.subtract(box[1], box[0]))
    return out


@pytest.mark.parametrize("radius", [0.4, 0.0])
@pytest.mark.parametrize("K", [24, 4])
def test_cropped_objective_is_the_whole_grids(torus_setup, stack_from_visibility, K,
                                              radius):
    """On a crop (x = 0 outside it) the objective, its gradient on the crop's voxels, the
    alpha slope and the expected counts are the whole grid's at the embedded x."""
    geometry, _, vis = torus_setup
    stack = stack_from_visibility(geometry, vis, patterns=grouped_patterns(24, K),
                                  alpha=150.0, dark=0.02, seed=5)
    grid = grid_for_volume(geometry.volume_min, geometry.volume_max, 20)
    model = transient_model(stack, grid, 150.0, radius=radius)
    box = (np.array([4, 6, 0]), np.array([15, 16, 20]))   # interior in x, y; whole in z
    sub = model.crop(*box)
    assert 0 < sub.n_rays < model.n_rays                  # some rays miss the crop
    assert sub.empty_faces.tolist() == [[True, True, False], [True, True, False]]
    xs = np.random.default_rng(1).random(sub.grid.n_voxels) * 2.0
    x = _embed(xs, grid.shape, box).ravel()
    value, grad, grad_a = objective(model, x, 140.0, smoothness=2.0, sparsity=0.3)
    value_c, grad_c, grad_ac = objective(sub, xs, 140.0, smoothness=2.0, sparsity=0.3)
    assert value_c == pytest.approx(value, rel=1e-9)
    inside = grad.reshape(grid.shape)[tuple(slice(a, b) for a, b in zip(*box))].ravel()
    np.testing.assert_allclose(grad_c, inside, rtol=1e-9, atol=1e-9 * np.abs(inside).max())
    assert grad_ac == pytest.approx(grad_a, rel=1e-9)
    mu = model.poisson(np.exp(-model.depths(x)), 140.0)["mu"]
    np.testing.assert_allclose(sub.poisson(np.exp(-sub.depths(xs)), 140.0)["mu"], mu,
                               rtol=1e-12)
    # the stored path matrix gives the traversal's numbers (and is not stored when it
    # would not fit)
    assert sub.with_paths(max_bytes=0).paths is None
    sub = sub.with_paths()
    assert sub.paths is not None
    workspace = PoissonWorkspace()
    assert objective(sub, xs, 140.0, 2.0, 0.3, workspace)[0] == pytest.approx(value_c,
                                                                            rel=1e-13)
    # the next evaluation with the workspace recomputes only the transients whose rays
    # changed: the same numbers as an evaluation without it
    xs[:40] = 0.0
    again = objective(sub, xs, 140.0, 2.0, 0.3, workspace)
    fresh = objective(sub, xs, 140.0, 2.0, 0.3)
    assert again[0] == fresh[0] and again[2] == fresh[2]
    np.testing.assert_array_equal(again[1], fresh[1])


def test_tv_prior_with_empty_faces():
    """A crop's TV with its empty faces is the TV of the crop embedded in zeros."""
    rng = np.random.default_rng(2)
    p = rng.random((5, 4, 6))
    faces = np.array([[True, False, True], [False, True, True]])
    big = np.zeros((6, 5, 8))        # zeros beyond: lower x, upper y, both z
    big[1:6, 0:4, 1:7] = p           # (no neighbour above x nor below y)
    value, grad = tv_prior(p, 1.7, empty_faces=faces)
    value_big, grad_big = tv_prior(big, 1.7)
    assert value == pytest.approx(value_big, rel=1e-12)
    np.testing.assert_allclose(grad, grad_big[1:6, 0:4, 1:7], rtol=1e-12, atol=1e-14)


def test_crop_box_is_the_dilated_bounding_box():
    from scipy.ndimage import binary_dilation
    from shadowcarve.likelihood import crop_box
    occ = np.zeros((12, 10, 9), bool)
    occ[3:5, 6:8, 2] = True
    occ[9, 9, 4] = True
    lo, hi = crop_box(occ, 2)
    grown = np.argwhere(binary_dilation(occ, iterations=2))
    assert lo.tolist() == grown.min(axis=0).tolist()
    assert hi.tolist() == (grown.max(axis=0) + 1).tolist()     # clipped to the grid
    assert crop_box(np.zeros((3, 3, 3), bool)) is None


def test_alpha_is_the_root_of_the_poisson_slope(torus_setup, stack_from_visibility):
    """alpha_given_transmittance finds the zero of the Poisson terms' d/d log alpha."""
    from scipy.optimize import brentq

    from shadowcarve.likelihood import alpha_given_transmittance
    geometry, _, vis = torus_setup
    stack = stack_from_visibility(geometry, vis, patterns=grouped_patterns(24, 4),
                                  alpha=150.0, dark=0.02, seed=5)
    model = transient_model(stack, grid_for_volume(geometry.volume_min,
                                                   geometry.volume_max, 12), 100.0)
    t = _truth_of(geometry, vis)(model)
    want = np.exp(brentq(lambda y: model.poisson(t, np.exp(y))["grad_log_alpha"],
                         np.log(50.0), np.log(400.0), xtol=1e-12))
    for start in (30.0, 150.0, 900.0):
        assert alpha_given_transmittance(model, t, start) == pytest.approx(want, rel=1e-8)
    assert want == pytest.approx(150.0, rel=0.02)


def test_cropped_fit_is_the_whole_grids(torus_setup, stack_from_visibility):
    """The fit on the crop of the carving finds the fit over the whole grid: no voxel
    outside the crop is occupied in the latter; the occupied voxels agree but for a
    handful (L-BFGS-B's steps depend on every variable's gradient, so its 60 iterations
    end a little apart: measured 0 to 13 of 450 to 1300 voxels on these scenes), and
    every segment has its residual, from the lit model outside the crop."""
    geometry, mesh, vis = torus_setup
    alpha = alpha_for_photons(geometry, 300.0)
    stack = stack_from_visibility(geometry, vis, patterns=grouped_patterns(24, 4),
                                  alpha=alpha, dark=0.002, seed=4)
    _, carving, fit, _ = likelihood_stack(stack, resolution=24, alpha=alpha)
    _, carving_all, whole, _ = likelihood_stack(stack, resolution=24, alpha=alpha,
                                                margin=None)
    assert np.array_equal(carving.occupied, carving_all.occupied)
    assert whole.params["crop"] is None and fit.params["crop"] is not None
    box = fit.params["crop"]
    assert fit.params["crop_voxels"] == np.prod(np.subtract(box[1], box[0]))
    assert 0 < fit.params["free_voxels"] < fit.params["crop_voxels"]
    outside = _embed(np.ones(fit.params["crop_voxels"]), fit.grid.shape, box) == 0
    assert outside.any() and not whole.occupied[outside].any()
    assert np.all(fit.depth[outside] == 0)
    assert fit.probability.shape == whole.probability.shape == carving.grid.shape
    assert np.sum(fit.occupied != whole.occupied) <= 0.02 * whole.occupied.sum()
    assert fit.objective == pytest.approx(whole.objective, rel=1e-3)
    assert np.array_equal(np.isnan(fit.ray_residual), np.isnan(whole.ray_residual))
    # the residuals are the whole model's at the fitted volume
    model = transient_model(stack, fit.grid, alpha, radius=0.4)
    z = model.ray_zscores(model.poisson(np.exp(-model.depths(fit.depth)), alpha)["mu"])
    op = model.operator
    resid = np.full_like(fit.ray_residual, np.nan)
    resid[op.ray_l, op.ray_s] = 0.0
    np.add.at(resid, (op.ray_l, op.ray_s), z)
    n = np.zeros_like(resid)
    np.add.at(n, (op.ray_l, op.ray_s), 1.0)
    np.testing.assert_allclose(fit.ray_residual, resid / np.sqrt(n), rtol=1e-9, atol=1e-9)


def test_forward_model_follows_a_measured_response(tmp_path, torus_setup):
    """With a SPAD-like response (a 30 % / 200 ps diffusion tail) the model's pulses are
    the response's, as the synthesizer renders them (the Gaussian of irf_fwhm would miss
    the tail): per spot, every read bin to round-off."""
    from data_synth import synthesize
    from shadowcarve.io import read_stack
    from shadowcarve.response import Response
    geometry, mesh, vis = torus_setup
    response = Response.spad(128e-12, 8e-12, 0.3, 200e-12)
    path = str(tmp_path / "tail.npz")
    synthesize(mesh, geometry, path, photons=200.0, dark=0.0, noiseless=True,
               dtype=np.float64, progress=False, response=response)
    stack = read_stack(path)
    grid = grid_for_volume(geometry.volume_min, geometry.volume_max, 16)
    model = transient_model(stack, grid, float(stack.extra["synth_alpha"]),
                            dark=np.zeros((stack.n_measurements, geometry.n_detectors)))
    mu = model.poisson(_truth_of(geometry, vis)(model), model.alpha)["mu"]
    assert np.max(np.abs(mu - model.counts)) <= 1e-9 * model.counts.max()
    # the windows hold the tail: the read bins reach a nanosecond after the arrivals
    lo, hi = response.extent(3.0)
    assert hi > 1e-9 and model.ray_len.max() >= int((hi - lo) / stack.bin_width)


def test_the_default_is_as_good_as_carving_with_a_measured_response(tmp_path):
    """12 spots on at once, 300 photons, the response given with the stack (as --irf):
    the fit uses it as gating does, so the default (the fit here) keeps the object as
    carving does (with the Gaussian in the fit: GT recall 0.74 against carving's 0.91)."""
    from data_synth import synthesize
    from shadowcarve.io import read_stack
    from shadowcarve.pipeline import reconstruct
    from shadowcarve.response import Response
    geometry = TwoWallSetup(laser_grid=(6, 4), detector_grid=(24, 16)).geometry()
    mesh = place_in_volume(make_scene("figure"), geometry.volume_min, geometry.volume_max)
    response = Response.spad(128e-12, 8e-12, 0.3, 200e-12)
    path = str(tmp_path / "tail2.npz")
    synthesize(mesh, geometry, path, patterns=grouped_patterns(24, 2), photons=300.0,
               dark=0.002, seed=2, progress=False, response=response,
               record_response=False)
    stack = read_stack(path).with_response(response)
    recall = {}
    for method in ("carve", "auto"):
        rec = reconstruct(stack, method, resolution=32, mesh=False)
        recall[method] = volume_metrics(rec.occupied, grid_occupancy(mesh, rec.grid))["recall"]
        if method == "auto":
            assert rec.settings["method"].startswith("likelihood")
    assert recall["auto"] >= recall["carve"] - 0.01


def test_occupancy_deviance_is_the_poisson_deviance(torus_setup, stack_from_visibility):
    """An empty volume on an all-lit Poisson draw: the deviance of the counts against the
    synthesizer's expected counts, summed over the model's read bins."""
    from scipy.special import xlogy
    from shadowcarve.likelihood import occupancy_deviance
    geometry, _, vis = torus_setup
    lit = np.ones_like(vis)
    kw = dict(patterns=grouped_patterns(24, 4), alpha=40.0, dark=0.01)
    draw = stack_from_visibility(geometry, lit, seed=3, **kw)
    rate = stack_from_visibility(geometry, lit, **kw).transients
    grid = grid_for_volume(geometry.volume_min, geometry.volume_max, 12)
    model = transient_model(draw, grid, 40.0, dark=np.full((4, geometry.n_detectors), 0.01))
    q = np.repeat(np.arange(model.bin_offsets.size - 1), np.diff(model.bin_offsets))
    k, s = np.divmod(q, geometry.n_detectors)
    mu, n = rate[k, s, model.bins], draw.transients[k, s, model.bins].astype(float)
    expected = 2.0 * np.sum(mu - n + xlogy(n, n) - xlogy(n, mu))
    got = occupancy_deviance(model, np.zeros(grid.shape, bool))
    assert got == pytest.approx(expected, rel=1e-2)
    # a solid volume blocks every ray crossing it: the lit counts then explain worse
    assert occupancy_deviance(model, np.ones(grid.shape, bool)) > got


def test_the_occupied_level_widens_to_the_solid_the_counts_hold(torus_setup,
                                                               stack_from_visibility):
    """A fit whose object voxels sit at p = 0.35 and its eroded core at 0.6: the 0.5 level
    set is the core, which leaves the rays through the outer layer lit against their
    counts; the level chosen takes the whole object, and the same field with the object
    at 0.6 keeps 0.5."""
    from dataclasses import replace
    from scipy import ndimage
    from shadowcarve.likelihood import LikelihoodFit, occupancy_deviance, occupied_level
    geometry, mesh, vis = torus_setup
    stack = stack_from_visibility(geometry, vis, patterns=grouped_patterns(24, 4),
                                  alpha=alpha_for_photons(geometry, 30.0), dark=0.002,
                                  seed=5)
    grid = grid_for_volume(geometry.volume_min, geometry.volume_max, 24)
    model = transient_model(stack, grid, alpha_for_photons(geometry, 30.0),
                            dark=np.full((4, geometry.n_detectors), 0.002))
    truth = grid_occupancy(mesh, grid)
    core = ndimage.binary_erosion(truth)
    assert core.any() and (truth & ~core).any()
    p = np.where(core, 0.6, np.where(truth, 0.35, 0.0))
    fit = LikelihoodFit(grid=grid, probability=p, depth=-np.log1p(-p), occupied=p >= 0.5,
                        alpha=model.alpha, ray_residual=None, transient_deviance=None,
                        read_bins=None, objective=0.0, iterations=1)
    assert occupancy_deviance(model, truth) < occupancy_deviance(model, core)
    wide = occupied_level(model, fit)
    assert wide.level <= 0.35
    np.testing.assert_array_equal(wide.occupied, truth)
    # each level's deviance recorded; the chosen one no worse than the 0.5 level set's
    dev = wide.params["level_deviance"]
    assert dev[wide.level] <= dev[0.5]
    assert dev[0.5] == pytest.approx(occupancy_deviance(model, core))
    sharp = occupied_level(model, replace(fit, probability=np.where(truth, 0.6, 0.0)))
    assert sharp.level == 0.5
    np.testing.assert_array_equal(sharp.occupied, truth)
    with pytest.raises(InputError, match="levels"):
        occupied_level(model, fit, levels=(0.3, 0.5))


def _torus_model(torus_setup, stack_from_visibility, photons, seed, resolution):
    """The torus at K = 4 (dark 0.002) and its model on a grid of ``resolution`` voxels a
    side, at the stack's own alpha; and the torus's occupancy on that grid."""
    geometry, mesh, vis = torus_setup
    alpha = alpha_for_photons(geometry, photons)
    stack = stack_from_visibility(geometry, vis, patterns=grouped_patterns(24, 4),
                                  alpha=alpha, dark=0.002, seed=seed)
    grid = grid_for_volume(geometry.volume_min, geometry.volume_max, resolution)
    return transient_model(stack, grid, alpha, radius=0.4), grid_occupancy(mesh, grid)


def test_only_the_free_voxels_are_fitted(torus_setup, stack_from_visibility):
    """A fit whose free voxels are every voxel is the plain fit, number for number; with
    fewer, the others stay empty and the objective it reports is the model's own at its
    result (the same function, fewer variables); no free voxel is refused."""
    from scipy import ndimage

    model, truth = _torus_model(torus_setup, stack_from_visibility, 300.0, 4, 16)
    grid = model.grid
    x0 = np.where(ndimage.binary_dilation(truth), 1.5, 0.0)
    plain = fit_occupancy(model, x0, iterations=15)
    every = fit_occupancy(model, x0, iterations=15, free=np.ones(grid.shape, bool))
    assert np.array_equal(plain.depth, every.depth)
    free = ndimage.binary_dilation(truth, iterations=2)
    some = fit_occupancy(model, x0, iterations=15, free=free)
    assert np.all(some.depth[~free] == 0) and some.params["free_voxels"] == free.sum()
    assert np.any(some.depth[free] != x0[free])
    value, _, _ = objective(model, some.depth.ravel(), some.alpha, 3.0)
    assert some.objective == pytest.approx(value, rel=1e-9)
    with pytest.raises(InputError, match="free"):
        fit_occupancy(model, x0, free=np.zeros(grid.shape, bool))


@pytest.mark.parametrize("cropped", [False, True])
def test_the_objective_on_the_free_voxels_is_the_whole_objective(torus_setup,
                                                                 stack_from_visibility,
                                                                 cropped):
    """The optimiser's objective on the free voxels alone (their path entries, their
    neighbours for the prior) is :func:`objective` at x = 0 elsewhere: value and
    gradient at the free voxels, to round-off, on the grid and on a crop of it (free
    voxels on its faces, whose outer neighbours are fixed empty)."""
    from scipy import ndimage

    from shadowcarve.likelihood.fit import _free_objective, _free_voxels_of
    model, truth = _torus_model(torus_setup, stack_from_visibility, 300.0, 4, 16)
    if cropped:
        lo, hi = crop_box(truth, 0)
        model, truth = model.crop(lo, hi), truth[tuple(map(slice, lo, hi))]
    model = model.with_paths()
    at = np.flatnonzero(ndimage.binary_dilation(truth, iterations=1).ravel())
    free = _free_voxels_of(model, at)
    assert 0 < len(free.paths[1]) < len(model.paths[1])
    if cropped:
        assert (free.lower == -2).any() and (free.upper == -2).any() and model.empty_faces.any()
    rng = np.random.default_rng(2)
    z = rng.uniform(0, 3, at.size)
    x = np.zeros(model.grid.n_voxels)
    x[at] = z
    for smoothness, sparsity in ((3.0, 0.0), (0.0, 0.5), (1.5, 0.2)):
        want, grad, _ = objective(model, x, model.alpha, smoothness, sparsity)
        value, g = _free_objective(model, free, z, model.alpha, smoothness, sparsity, None)
        assert value == pytest.approx(want, rel=1e-12)
        np.testing.assert_allclose(g, grad[at], rtol=1e-10, atol=1e-10 * np.abs(grad).max())
    assert _free_voxels_of(model, None) is None


def test_deviances_on_the_crop_are_the_whole_models(torus_setup, stack_from_visibility):
    """Several occupancies scored together on the crop around them (its paths stored)
    have the deviances the whole model gives each by traversal, to round-off; nothing
    occupied scores on the whole model."""
    from shadowcarve.likelihood import occupancy_deviance, occupancy_deviances
    model, truth = _torus_model(torus_setup, stack_from_visibility, 30.0, 5, 20)
    grid = model.grid
    half = truth.copy()
    half[: grid.shape[0] // 2] = False
    empty = np.zeros(grid.shape, bool)
    together = occupancy_deviances(model, {"truth": truth, "half": half, "empty": empty})
    for name, occ in (("truth", truth), ("half", half), ("empty", empty)):
        assert together[name] == pytest.approx(occupancy_deviance(model, occ), rel=1e-9)
    assert together["truth"] < together["half"] < together["empty"]
    assert occupancy_deviances(model, {"e": empty})["e"] == occupancy_deviance(model, empty)
    # on a crop given (a fit's), larger than their box, or one that misses part of them
    # (a crop of their own is then made): the same deviances
    lo, hi = crop_box(truth, 2)
    for scorer in (model.crop(lo, hi).with_paths(), model.crop(lo, lo + 2)):
        given = occupancy_deviances(model, {"truth": truth, "half": half}, scorer=scorer)
        for name in ("truth", "half"):
            assert given[name] == pytest.approx(together[name], rel=1e-9)


def test_a_fit_on_a_crop_built_before_is_the_same_fit(torus_setup, stack_from_visibility):
    """fit_occupancy on the crop passed in (``cropped``) gives the fit it makes itself,
    number for number; a crop of another box is refused."""
    model, truth = _torus_model(torus_setup, stack_from_visibility, 300.0, 4, 16)
    x0 = np.where(truth, 1.5, 0.0)
    box = crop_box(truth, 2)
    own = fit_occupancy(model, x0, iterations=10, crop=box)
    given = fit_occupancy(model, x0, iterations=10, crop=box,
                          cropped=model.crop(*box).with_paths())
    assert np.array_equal(own.depth, given.depth) and own.objective == given.objective
    with pytest.raises(InputError, match="cropped"):
        fit_occupancy(model, x0, iterations=1, crop=box,
                      cropped=model.crop(box[0], box[1] - 1))


@pytest.mark.parametrize("iterations", [0, 7, 200])
def test_lbfgsb_takes_scipys_steps(iterations):
    """The fit's L-BFGS-B driver gives scipy.optimize.minimize's result number for number
    (a bounded problem where some variables end on their bounds): the same iterate,
    value, iterations and evaluations."""
    from scipy.optimize import Bounds, minimize

    from shadowcarve.likelihood.fit import LBFGSB, lbfgsb
    rng = np.random.default_rng(9)
    n = 300
    a = rng.normal(size=(n, n)) / np.sqrt(n)
    h = a @ a.T + 0.1 * np.eye(n)
    b = rng.normal(size=n) * 3.0

    def fun(x):
        r = x - 1.0
        return float(0.5 * x @ h @ x - b @ x + 0.25 * np.sum(r ** 4)), h @ x - b + r ** 3

    x0 = rng.uniform(0, 2, n)
    want = minimize(fun, x0, jac=True, method="L-BFGS-B", bounds=Bounds(0.0, 2.0),
                    options={"maxiter": iterations, **{k: LBFGSB[k] for k in LBFGSB}})
    calls = []
    got = lbfgsb(fun, x0, 0.0, 2.0, iterations, lambda: calls.append(1))
    assert np.array_equal(got.x, want.x) and got.fun == want.fun
    assert (got.nit, got.nfev, len(calls)) == (want.nit, want.nfev, want.nit)
    assert got.message == want.message
    assert np.any(got.x == 0.0) and np.any(got.x == 2.0) or iterations < 200


def test_paths_stored_in_one_traversal_are_the_counted_ones(torus_setup,
                                                            stack_from_visibility):
    """with_paths writes each ray's entries into room for its bound and packs them: the
    same offsets, voxels and weights as counting first and filling after, on the grid
    and on a crop; too little memory for the room falls back to counting (the same)."""
    import numba

    from shadowcarve._kernels import path_matrix
    model, truth = _torus_model(torus_setup, stack_from_visibility, 300.0, 4, 16)
    for m in (model, model.crop(*crop_box(truth, 1))):
        op, g = m.operator, m.grid
        args = (op.starts, op.ends, np.asarray(g.origin, float), g.voxel_size, *g.shape,
                m.radius, max(1, min(numba.get_num_threads(), m.n_rays)))
        counts, flag = np.empty(m.n_rays, np.int64), np.zeros(args[-1], np.int64)
        path_matrix(*args, counts, counts, np.empty(0, np.int32), np.empty(0), counts, flag)
        offsets = np.concatenate([[0], np.cumsum(counts)])
        want = (offsets, np.empty(offsets[-1], np.int32), np.empty(offsets[-1]))
        path_matrix(*args, offsets[:-1], counts, *want[1:], counts.copy(), flag)
        need = offsets[-1] * 12 + offsets.nbytes
        for max_bytes in (None, need + 16):        # one traversal; counting first
            got = m.with_paths(max_bytes=max_bytes).paths
            assert all(np.array_equal(a, b) for a, b in zip(got, want))
        assert m.with_paths(max_bytes=need - 1).paths is None


@pytest.mark.parametrize("mu", [1e-3, 0.05, 0.7, 3.0, 40.0, 150.0, 800.0])
def test_expected_deviance_is_the_mean_deviance_of_poisson_counts(mu):
    """The tabulated mean (and above the table its expansion) against the mean deviance
    of 400k Poisson draws: within 5 standard errors."""
    from scipy.special import xlogy
    from shadowcarve.likelihood import expected_deviance
    n = np.random.default_rng(3).poisson(mu, 400_000).astype(float)
    d = 2.0 * (mu - n + xlogy(n, n) - n * np.log(mu))
    assert abs(expected_deviance(np.array([mu]))[0] - d.mean()) < 5 * d.std() / np.sqrt(n.size)


def test_expected_deviance_meets_its_expansion_at_the_table_edge():
    """Either side of DEVIANCE_TABLE_MAX the table and 1 + 1/(6 mu) + 1/(6 mu^2) agree to
    1e-5, and at few counts the mean tends to -2 mu log mu (the n = 1 term)."""
    from shadowcarve.likelihood import expected_deviance
    from shadowcarve.likelihood.model import DEVIANCE_TABLE_MAX as top
    below, above = expected_deviance(np.array([top * (1 - 1e-9), top * (1 + 1e-9)]))
    assert abs(below - above) < 1e-5
    mu = 1e-7
    assert expected_deviance(np.array([mu]))[0] == pytest.approx(-2 * mu * np.log(mu), rel=0.1)
