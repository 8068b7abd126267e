"""Spots fitted to whole transients (several spots on at once): the arrival derivatives, the
smoothed response, the kernel's normal equations against brute force, and spots off their
written places recovered from multiplexed captures."""

import numpy as np
import pytest
from scipy.optimize import lsq_linear
from scipy.special import ndtr

from data_synth import Flaws, TwoWallSetup, grouped_patterns, place_in_volume, synthesize
from data_synth.scenes import make_scene
from shadowcarve._kernels import transient_terms
from shadowcarve.calibration import _pulse_model, _spot_basis, apply_calibration, calibrate_stack
from shadowcarve.errors import InputError
from shadowcarve.io import read_stack
from shadowcarve.response import Response, kernel_table
from shadowcarve.spot_fit import _blurred, _Measurement, arrivals, fit_spots


def test_arrival_slopes_match_finite_differences():
    g = TwoWallSetup(laser_grid=(3, 2), detector_grid=(5, 4)).geometry()
    basis = _spot_basis(g)
    tau, slopes = arrivals(g.laser_points, g, basis)
    h = 1e-6
    for c in range(2):
        up = arrivals(g.laser_points + h * basis[:, c], g, basis)[0]
        down = arrivals(g.laser_points - h * basis[:, c], g, basis)[0]
        np.testing.assert_allclose(slopes[..., c], (up - down) / (2 * h), rtol=1e-6,
                                   atol=1e-15)


def test_the_smoothed_response_adds_the_variances():
    sigma, extra = 50e-12, 120e-12
    table = kernel_table(None, Response.gaussian(2.3548 * sigma, 1e-12))
    wide = _blurred(table, extra)
    for tab, var in ((table, sigma ** 2), (wide, sigma ** 2 + extra ** 2)):
        t = tab[0] + tab[1] * (np.arange(tab.size - 3) + 0.5)
        mass = np.diff(tab[2:])
        assert mass.sum() == pytest.approx(1.0, abs=1e-12)
        mean = (t * mass).sum()
        assert ((t - mean) ** 2 * mass).sum() == pytest.approx(var, rel=2e-3)


def _one_point(seed=0):
    """One detector point, three overlapping pulses of a Gaussian response (its table
    finely sampled: the kernel's pulse derivatives are the table's cell densities), counts."""
    rng = np.random.default_rng(seed)
    t0, bw, T = 0.0, 8e-12, 200
    sigma = 54e-12
    table = kernel_table(None, Response.gaussian(2.3548 * sigma, bw / 64))
    # mid-way between the table's samples (its cells are 1/64 bin): the model is smooth
    # there, and finite differences within a cell are exact
    tau = np.array([[500.0625e-12], [580.0625e-12], [900.0625e-12]])
    edges = t0 + bw * np.arange(T + 1)
    B = ndtr((edges[None, 1:] - tau) / sigma) - ndtr((edges[None, :-1] - tau) / sigma)
    y = rng.poisson(np.array([30.0, 10.0, 20.0]) @ B + 0.01)[None].astype(float)
    return y, table, tau, t0, bw, B


def _terms(y, table, tau, t0, bw, amax, derivatives, amp=None, weights=None):
    n = tau.shape[0]
    wt = np.ones_like(y) if weights is None else weights
    dark = np.array([0.01])
    sq = (wt * (y - dark[:, None]) ** 2).sum(1)
    G, M = np.zeros((1, n, n)), np.zeros((1, n, n))
    b, grad, chi2 = np.zeros((1, n)), np.zeros((1, n)), np.zeros(1)
    amp = np.zeros((1, n)) if amp is None else amp.copy()
    transient_terms(np.ascontiguousarray(tau), y, wt, dark, sq, t0, bw, table, -4 * 54e-12,
                    4 * 54e-12, amax, amp, G, b, M, grad, chi2, derivatives, 500)
    return G, b, amp, M, grad, chi2


def test_the_amplitudes_are_the_bounded_least_squares_solution():
    y, table, tau, t0, bw, B = _one_point()
    wt = 1.0 / np.maximum(y, 1.0)
    amax = np.array([[1e9, 1e9, 15.0]])
    G, b, amp, *_, chi2 = _terms(y, table, tau, t0, bw, amax, False, weights=wt)
    w = np.sqrt(wt[0])
    # the same up to the mass beyond the pulses' +- 4 sigma supports
    np.testing.assert_allclose(G[0], (B * wt[0]) @ B.T, rtol=0, atol=1e-4 * G.max())
    ref = lsq_linear(B.T * w[:, None], (y[0] - 0.01) * w, bounds=(0, amax[0]))
    np.testing.assert_allclose(amp[0], ref.x, rtol=1e-4, atol=1e-4)
    assert amp[0, 2] == pytest.approx(15.0)        # the bound holds
    resid = (y[0] - 0.01 - amp[0] @ B) * w
    assert chi2[0] == pytest.approx((resid ** 2).sum(), rel=1e-5)


def test_the_derivative_terms_match_finite_differences():
    y, table, tau, t0, bw, _ = _one_point(1)
    amax = np.full((1, 3), np.inf)
    amp = np.array([[25.0, 12.0, 18.0]])
    _, _, _, M, grad, chi2 = _terms(y, table, tau, t0, bw, amax, True, amp=amp)

    def resid(shift):
        t = tau.copy()
        t[:, 0] += shift
        edges = t0 + bw * np.arange(y.shape[1] + 1)
        sigma = 54e-12
        B = ndtr((edges[None, 1:] - t) / sigma) - ndtr((edges[None, :-1] - t) / sigma)
        return y[0] - 0.01 - amp[0] @ B

    assert chi2[0] == pytest.approx((resid(np.zeros(3)) ** 2).sum(), rel=1e-4)
    h = 1e-14
    for l in range(3):
        e = np.zeros(3)
        e[l] = h
        # d(chi2)/d(tau_l) = -2 amp_l grad_l
        numeric = ((resid(e) ** 2).sum() - (resid(-e) ** 2).sum()) / (2 * h)
        assert -2 * amp[0, l] * grad[0, l] == pytest.approx(numeric, rel=2e-3)
        d_r = (resid(e) - resid(-e)) / (2 * h) / -amp[0, l]     # the pulse's derivative
        assert M[0, l, l] == pytest.approx((d_r ** 2).sum(), rel=2e-3)


def test_bad_arguments_are_refused():
    g = TwoWallSetup(laser_grid=(2, 2), detector_grid=(3, 3)).geometry()
    stack = type("S", (), dict(geometry=g, n_spots=4, n_detectors=9, n_measurements=1,
                               patterns=np.ones((1, 4), bool)))()
    table = kernel_table(None, Response.gaussian(128e-12, 1e-12))
    with pytest.raises(InputError, match="table"):
        fit_spots(stack, np.array([54e-12]), _spot_basis(g))
    with pytest.raises(InputError, match="basis"):
        fit_spots(stack, table, np.zeros((4, 3, 3)))


def _capture(folder, scene, error, seed, photons, lasers=(8, 5), detectors=(30, 20)):
    g = TwoWallSetup(laser_grid=lasers, detector_grid=detectors).geometry()
    mesh = place_in_volume(make_scene(scene), g.volume_min, g.volume_max)
    flaws = Flaws.random(g, seed, spot_error_rms=error)
    path = folder / f"{scene}_{error}_{photons}.npz"
    synthesize(mesh, g, str(path), patterns=grouped_patterns(g.n_spots, 4), photons=photons,
               dark=0.002, seed=seed, progress=False, flaws=flaws)
    return read_stack(str(path)), flaws


@pytest.mark.parametrize("scene, error, photons, bound", [
    ("blob", 0.025, 30.0, 3e-3), ("torus", 0.01, 300.0, 1e-3)])
def test_spots_on_together_are_placed_by_their_transients(tmp_path, scene, error, photons,
                                                          bound):
    stack, flaws = _capture(tmp_path, scene, error, 9, photons)
    cal = calibrate_stack(stack)
    assert "spots" in cal.applied and "offsets" not in cal.applied
    err = np.linalg.norm(cal.laser_points - flaws.laser_points, axis=1)
    assert np.sqrt(np.mean(err ** 2)) < bound
    # the reported uncertainties are of the size of the errors
    assert 0.3 < np.sqrt(np.mean(err ** 2)) / np.sqrt(np.mean(cal.spot_sigma ** 2)) < 3.0
    # the corrected stack has its spots where they are: nothing more to move
    again = calibrate_stack(apply_calibration(stack, cal))
    assert np.sqrt(np.mean(np.linalg.norm(again.laser_points - cal.laser_points,
                                          axis=1) ** 2)) < bound


def test_a_clean_multiplexed_capture_keeps_its_spots(tmp_path):
    stack, _ = _capture(tmp_path, "blob", 0.0, 4, 30.0)
    cal = calibrate_stack(stack)
    assert "spots" not in cal.applied
    np.testing.assert_array_equal(cal.laser_points, stack.geometry.laser_points)


def test_two_spots_that_swapped_places_are_reassigned(tmp_path):
    stack, flaws = _capture(tmp_path, "torus", 0.01, 3, 300.0)
    g = stack.geometry
    on = stack.spots_on(0)
    fit = _Measurement(stack, 0, on, _pulse_model(stack, None).table, _spot_basis(g), 0.0,
                       np.zeros(stack.n_detectors), np.zeros(stack.n_detectors, bool))
    truth = flaws.laser_points[on]
    assert fit.unswap(truth) is truth            # each spot nearest its own written place
    swapped = truth.copy()
    swapped[[2, 5]] = truth[[5, 2]]
    back = fit.unswap(swapped)
    # where the polish from the true places goes (within the noise of the true places)
    polished = fit.descend(truth, fit.levels[1.0], weighted=False, prior=None,
                           tolerance=0.02)
    assert np.linalg.norm(back - polished, axis=1).max() < 3e-4
    assert np.linalg.norm(back - truth, axis=1).max() < 3e-3
