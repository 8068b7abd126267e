"""The sensor models: a measured instrument response, pile-up (Coates) and ambient light."""

import warnings

import numpy as np
import pytest
from scipy.special import ndtr

from data_synth import expected_transient, time_window
from shadowcarve import InputError, TransientStack, path_times, radiance_weights, read_stack
from shadowcarve._kernels import irf_extent, pulses_forward
from shadowcarve.operator import shadow_operator
from shadowcarve.gating import ambient_levels, gate_stack, irf_sigma
from shadowcarve.io import read_irf, write_irf, write_stack
from shadowcarve.pileup import PileupWarning, coates, correct_pileup, pileup_histogram
from shadowcarve.response import Response, kernel_table, response_core, response_extent
from shadowcarve.voxels import grid_for_volume

FWHM, BIN = 128e-12, 8e-12
TAIL = Response.spad(FWHM, BIN, 0.3, 200e-12)      # a SPAD with a diffusion tail


# ---------------------------------------------------------------------------------------
# the response

def test_gaussian_response_is_todays_model():
    r = Response.gaussian(FWHM, BIN)
    sigma = irf_sigma(FWHM)
    assert r.samples.sum() == pytest.approx(1.0, abs=1e-12)
    x = np.linspace(-4 * sigma, 4 * sigma, 101)
    # linear between sample edges: exact at the edges, within one sample's curvature
    np.testing.assert_allclose(r.cdf(x), ndtr(x / sigma), atol=2e-3)
    first, masses = r.bin_masses(1e-9, 0.0, 4e-12, 600)
    edges = (first + np.arange(masses.size + 1)) * 4e-12
    np.testing.assert_allclose(masses, np.diff(ndtr((edges - 1e-9) / sigma)), atol=1e-3)
    assert kernel_table(FWHM).tolist() == [sigma]        # no response: the exact Gaussian
    lo, hi = r.extent(3.0)
    assert lo == pytest.approx(-3 * sigma, rel=0.02) and hi == pytest.approx(3 * sigma,
                                                                          rel=0.02)


def test_spad_tail_and_its_extent():
    # mean delay of Gaussian (x) (1 - W) delta + W exp(tau) is W tau
    centres = TAIL.t_first + BIN * (np.arange(TAIL.samples.size) + 0.5)
    assert np.dot(TAIL.samples, centres) == pytest.approx(0.3 * 200e-12, rel=0.01)
    lo, hi = TAIL.extent(3.0)
    assert TAIL.cdf(lo) == pytest.approx(ndtr(-3.0), rel=1e-6)
    assert 1 - TAIL.cdf(hi) == pytest.approx(ndtr(-3.0), rel=1e-6)
    table = kernel_table(None, TAIL)
    for g in (1.0, 3.0, 6.0):           # the numpy and numba extents agree to the bit
        assert response_extent(table, g) == irf_extent(table, g)


def test_the_core_is_the_gaussian_of_the_fwhm_about_the_peak():
    """The Gaussian's core is its window; a sampled Gaussian's within one sample; a SPAD
    response's spans the Gaussian of its FWHM about its peak, while its extent holds the
    tail (the half-maximum points and the peak measured here on a 0.5 ps resampling)."""
    sigma = irf_sigma(FWHM)
    assert response_core(kernel_table(FWHM), 3.0) == response_extent(kernel_table(FWHM), 3.0)
    lo, hi = response_core(kernel_table(None, Response.gaussian(FWHM, 1e-12)), 3.0)
    assert lo == pytest.approx(-3 * sigma, abs=1e-12) and hi == pytest.approx(3 * sigma,
                                                                              abs=1e-12)
    fine = TAIL.resampled(0.5e-12)
    t = fine.t_first + 0.5e-12 * (np.arange(fine.samples.size) + 0.5)
    above = t[fine.samples >= 0.5 * fine.samples.max()]
    fwhm, peak = above[-1] - above[0], t[np.argmax(fine.samples)]
    lo, hi = response_core(kernel_table(None, TAIL), 2.0)
    assert 0.5 * (lo + hi) == pytest.approx(peak, abs=BIN)
    assert (hi - lo) / 4 * 2.3548 == pytest.approx(fwhm, rel=0.05)
    e_lo, e_hi = response_extent(kernel_table(None, TAIL), 2.0)
    assert e_hi - e_lo > 2 * (hi - lo)


def test_resampling_and_calibration_capture_recover_the_response():
    fine = TAIL.resampled(2e-12)
    x = np.linspace(-0.3e-9, 2e-9, 57)
    np.testing.assert_allclose(fine.cdf(x), TAIL.cdf(x), atol=2e-3)
    # a calibration capture: one pulse, Poisson noise, dark counts, t0 not on the pulse
    rng = np.random.default_rng(0)
    arrival, t0, T = 3.0137e-9, 2.5e-9, 400
    first, masses = TAIL.bin_masses(arrival, t0, BIN, T)
    rate = np.full(T, 0.5)
    rate[first:first + masses.size] += 2e5 * masses
    measured = Response.from_capture(rng.poisson(rate), t0, BIN, arrival)
    np.testing.assert_allclose(measured.cdf(x), TAIL.cdf(x), atol=5e-3)


def test_response_checks():
    with pytest.raises(InputError, match="irf_response"):
        Response(np.array([0.5, -0.1]), BIN, 0.0)
    with pytest.raises(InputError, match="irf_response"):
        Response(np.zeros(3), BIN, 0.0)
    with pytest.raises(InputError, match="tail_weight"):
        Response.spad(FWHM, BIN, 1.0, 1e-10)


def test_measured_gaussian_pulses_match_the_gaussian_kernel():
    taus = np.array([1.0e-9, 1.0123e-9, 1.3e-9])
    amps = np.array([1.0, 2.0, 0.5])
    offs = np.array([0, 3])
    exact, measured = np.zeros((1, 300)), np.zeros((1, 300))
    pulses_forward(offs, taus, amps, kernel_table(FWHM), 0.0, BIN, exact)
    pulses_forward(offs, taus, amps, kernel_table(None, Response.gaussian(FWHM, 1e-12)), 0.0,
                   BIN, measured)
    np.testing.assert_allclose(measured, exact, atol=1e-5)


# ---------------------------------------------------------------------------------------
# files

def test_stack_keeps_sensor_fields_and_old_files_read(tmp_path, small_geometry):
    T = 40
    counts = np.ones((small_geometry.n_spots, small_geometry.n_detectors, T), np.uint16)
    plain = TransientStack(geometry=small_geometry, patterns=np.eye(small_geometry.n_spots),
                           transients=counts, bin_width=BIN, t0=1e-9, irf_fwhm=FWHM)
    sensor = plain.with_transients(counts, response=TAIL, laser_cycles=100_000)
    for ext in ("npz", "h5"):
        write_stack(plain, tmp_path / f"plain.{ext}")
        old = read_stack(tmp_path / f"plain.{ext}")
        assert old.response is None and old.laser_cycles is None
        write_stack(sensor, tmp_path / f"sensor.{ext}")
        back = read_stack(tmp_path / f"sensor.{ext}")
        np.testing.assert_array_equal(back.response.samples, TAIL.samples)
        assert back.response.t_first == TAIL.t_first and back.laser_cycles == 100_000
        assert "irf_response" not in back.extra
        back.close()
    # a response at another bin width is resampled to the stack's
    assert plain.with_response(TAIL.resampled(2e-12)).response.bin_width == BIN
    with pytest.raises(InputError, match="laser_cycles"):
        plain.with_transients(counts, laser_cycles=0.5)


def test_tal_keeps_the_response(tmp_path, small_geometry):
    pytest.importorskip("h5py")
    from shadowcarve.io import read_tal, write_tal
    counts = np.ones((small_geometry.n_spots, small_geometry.n_detectors, 30), np.float32)
    stack = TransientStack(geometry=small_geometry, patterns=np.eye(small_geometry.n_spots),
                           transients=counts, bin_width=BIN, t0=1e-9, irf_fwhm=FWHM,
                           response=TAIL, laser_cycles=5000)
    write_tal(stack, tmp_path / "t.hdf5")
    back = read_tal(tmp_path / "t.hdf5")
    np.testing.assert_array_equal(back.response.samples, TAIL.samples)
    assert back.response.t_first == TAIL.t_first and back.laser_cycles == 5000
    back.close()


def test_irf_files(tmp_path):
    write_irf(TAIL, tmp_path / "irf.npz")
    r = read_irf(tmp_path / "irf.npz")
    np.testing.assert_array_equal(r.samples, TAIL.samples)
    assert (r.bin_width, r.t_first) == (TAIL.bin_width, TAIL.t_first)
    np.savez(tmp_path / "bad.npz", response=np.ones((2, 2)), bin_width=BIN, t_first=0.0)
    with pytest.raises(InputError, match="1-D"):
        read_irf(tmp_path / "bad.npz")
    np.savez(tmp_path / "part.npz", response=np.ones(3))
    with pytest.raises(InputError, match="bin_width"):
        read_irf(tmp_path / "part.npz")


# ---------------------------------------------------------------------------------------
# gating with a tail

def _render(geometry, visibility, patterns, response, photons, dark=0.002, seed=0,
            pad=0.0, cycles=None):
    """A Poisson (or piled-up) stack rendered with ``response`` (None: the Gaussian)."""
    times = path_times(geometry)
    w = radiance_weights(geometry)
    alpha = photons / w.mean()
    t0, T = time_window(times, BIN, FWHM, response=response)
    t0, T = t0 - pad, T + int(round(2 * pad / BIN))
    rng = np.random.default_rng(seed)
    dark = np.broadcast_to(np.asarray(dark, float), (geometry.n_detectors,))[:, None]
    rates = np.stack([expected_transient(times[p > 0], (alpha * w * visibility)[p > 0], t0,
                                         BIN, T, FWHM, response=response) + dark
                      for p in patterns])
    counts = rng.poisson(rates) if cycles is None else pileup_histogram(rates, cycles, rng)
    return TransientStack(geometry=geometry, patterns=patterns, transients=counts,
                          bin_width=BIN, t0=t0, irf_fwhm=FWHM, laser_cycles=cycles), rates


def _wrong(rays, visibility):
    """(shadowed rays called lit / shadowed rays, lit rays called shadowed / lit rays)."""
    return (np.sum((rays.state > 0) & ~visibility) / np.sum(~visibility),
            np.sum((rays.state < 0) & visibility) / np.sum(visibility))


@pytest.fixture(scope="module")
def tail_scene():
    from data_synth import TwoWallSetup, place_in_volume, segment_visibility
    from data_synth.scenes import make_scene
    g = TwoWallSetup(laser_grid=(4, 3), detector_grid=(24, 16)).geometry()
    mesh = place_in_volume(make_scene("sphere"), g.volume_min, g.volume_max, fill=0.45)
    return g, segment_visibility(mesh, g.laser_points, g.detector_points)


@pytest.mark.parametrize("K", [4, 1])
def test_tail_stack_with_its_response_gates_like_gaussian(tail_scene, K):
    """12 spots, 384 detectors, 300 photons: K = 4 (3 spots at once, alpha estimated) and
    K = 1 (all 12 at once, alpha given: few transients and no isolated ray)."""
    from data_synth import grouped_patterns
    g, vis = tail_scene
    patterns = grouped_patterns(g.n_spots, K)
    gauss, _ = _render(g, vis, patterns, None, 300.0, seed=1)
    tail, _ = _render(g, vis, patterns, TAIL, 300.0, seed=1)
    alpha = None if K > 1 else 300.0 / radiance_weights(g).mean()
    wl_gauss, ws_gauss = _wrong(gate_stack(gauss, alpha=alpha), vis)
    wl_tail, ws_tail = _wrong(gate_stack(tail, alpha=alpha, response=TAIL), vis)
    assert wl_tail <= 1e-3 and wl_gauss <= 1e-3
    assert ws_tail <= 1e-3 + ws_gauss
    if K == 1:       # tails land in later rays' gates under the Gaussian model
        assert _wrong(gate_stack(tail, alpha=alpha), vis)[0] > 0.01
    else:            # the stack's own response is used without being given
        assert _wrong(gate_stack(tail.with_response(TAIL), alpha=alpha), vis) == \
            (wl_tail, ws_tail)


def test_shadow_operator_with_a_response_is_adjoint(small_geometry):
    grid = grid_for_volume(small_geometry.volume_min, small_geometry.volume_max, 8)
    times = path_times(small_geometry)
    t0, T = time_window(times, BIN, FWHM, response=TAIL)
    op = shadow_operator(small_geometry, np.eye(small_geometry.n_spots), grid, T, t0, BIN,
                         FWHM, response=TAIL)
    rng = np.random.default_rng(0)
    x = rng.random(grid.n_voxels)
    y = rng.random((op.n_measurements, op.n_detectors, T))
    assert np.vdot(op.forward(x), y) == pytest.approx(np.vdot(x, op.adjoint(y)), rel=1e-9)
    np.testing.assert_allclose(op.to_sparse() @ x, op.forward(x).ravel(), rtol=1e-9,
                               atol=1e-12)
    # the pulses are the response's: each unoccluded transient holds the rays' weights
    assert op.unoccluded(0).sum() == pytest.approx(
        radiance_weights(small_geometry)[0].sum(), rel=1e-6)


# ---------------------------------------------------------------------------------------
# pile-up

def test_coates_recovers_the_unpiled_histogram():
    rng = np.random.default_rng(3)
    T, S, cycles = 120, 400, 20_000
    t = np.arange(T)
    rate = 2.0 + 3000.0 * np.exp(-0.5 * ((t - 40) / 3.0) ** 2)    # ~0.4 photons / cycle
    piled = pileup_histogram(np.broadcast_to(rate, (S, T)), cycles, rng)
    corrected = coates(piled, cycles)
    survive = np.exp(-(np.cumsum(rate) - rate) / cycles)
    err = np.sqrt(rate / survive / S)          # Poisson error of the mean, per bin
    assert np.all(np.abs(corrected.mean(axis=0) - rate) < 4.5 * err)
    assert np.abs(piled.mean(axis=0) - rate).max() > 20 * err.max()    # pile-up is real
    totals = corrected.sum(axis=1)
    assert abs(totals.mean() - rate.sum()) < 4.5 * np.sqrt(rate.sum() / survive[-1] / S)
    # per histogram: within the Poisson spread of the un-piled counts
    z = (corrected - rate) / np.sqrt(rate / survive)
    assert abs(z.std() - 1.0) < 0.1 and abs(z.mean()) < 0.05


def test_pileup_warns_when_too_high_to_correct():
    rng = np.random.default_rng(0)
    rate = np.zeros(50)
    rate[10] = 4.0 * 1000                          # 4 photons per cycle in one bin
    piled = pileup_histogram(rate[None], 1000, rng)
    with pytest.warns(PileupWarning, match="detection probability"):
        out = coates(piled, 1000)
    assert np.all(np.isfinite(out))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        coates(np.array([[1, 2, 3]]), 1000)          # low flux: no warning


def test_piled_stack_gates_after_correction(tail_scene):
    g, vis = tail_scene
    patterns = np.eye(g.n_spots, dtype=np.uint8)
    stack, rates = _render(g, vis, patterns, None, 3000.0, cycles=10_000, seed=2)
    corrected = correct_pileup(stack)
    assert corrected.laser_cycles is None
    np.testing.assert_allclose(corrected.transients.sum(), rates.sum(), rtol=0.01)
    assert np.asarray(stack.transients).sum() < 0.9 * rates.sum()
    wl, ws = _wrong(gate_stack(stack), vis)
    assert wl <= 1e-3 and ws <= 1e-3


# ---------------------------------------------------------------------------------------
# ambient light

def test_per_detector_ambient_is_recovered(tail_scene):
    from data_synth import grouped_patterns
    g, vis = tail_scene
    rng = np.random.default_rng(5)
    ambient = rng.uniform(10.0, 40.0, g.n_detectors)   # counts per bin, per detector
    stack, _ = _render(g, vis, grouped_patterns(g.n_spots, 2), None, 2000.0, dark=ambient,
                       pad=4e-9, seed=4)          # a TCSPC window longer than the arrivals
    level = ambient_levels(stack)
    assert level.shape == (2, g.n_detectors)
    assert np.max(np.abs(level / ambient[None, :] - 1)) < 0.05
    rays = gate_stack(stack, ambient="detector")
    np.testing.assert_array_equal(rays.dark, level)
    with pytest.raises(InputError, match="ambient"):
        gate_stack(stack, ambient=np.ones(3))


def _late_mass(response, after):
    """The response's mass more than ``after`` seconds past its peak sample."""
    t = response.t_first + (np.arange(response.samples.size) + 0.5) * response.bin_width
    return float(response.samples[t > t[np.argmax(response.samples)] + after].sum())


def test_pulses_aligned_on_their_arrivals_give_the_response_back():
    """Expected counts of 300 pulses of the tailed response at arbitrary sub-bin arrivals,
    plus dark counts: aligned and averaged they give its mean delay back to within a
    picosecond, its tail (mass beyond 3 sigma) to 1 %, its variance plus one bin's
    (bw^2 / 12 of the binning, bw^2 / 12 of the placement) to 2 %."""
    from shadowcarve.response import aligned_pulse_sums
    rng = np.random.default_rng(4)
    n_bins, t0 = 400, 1e-9
    taus = t0 + rng.uniform(0.4e-9, 1.2e-9, 300)
    dark = rng.uniform(0.0, 0.5, taus.size)
    rows = np.zeros((taus.size, n_bins))
    for row, tau in zip(rows, taus):
        first, masses = TAIL.bin_masses(tau, t0, BIN, n_bins)
        row[first:first + masses.size] = 200.0 * masses
    t_first, n = -40 * BIN, 40 + int(np.ceil(1.8e-9 / BIN))
    sums, covered = aligned_pulse_sums(rows + dark[:, None], t0, BIN, taus, dark, t_first, n)
    got = Response.from_aligned(sums, covered, BIN, t_first, floor=1e-9)

    def moments(r):
        t = r.t_first + (np.arange(r.samples.size) + 0.5) * r.bin_width
        mean = float(np.sum(t * r.samples))
        return mean, float(np.sum((t - mean) ** 2 * r.samples))
    (m_got, v_got), (m_true, v_true) = moments(got), moments(TAIL)
    assert abs(m_got - m_true) < 1e-12
    assert v_got == pytest.approx(v_true + BIN ** 2 / 6, rel=0.02)
    sigma = FWHM / 2.3548
    assert _late_mass(got, 3 * sigma) == pytest.approx(_late_mass(TAIL, 3 * sigma), rel=0.01)


def test_aligned_pulse_sums_checks_its_arrays():
    from shadowcarve.response import aligned_pulse_sums
    with pytest.raises(InputError) as err:
        aligned_pulse_sums(np.ones((3, 10)), 0.0, BIN, np.zeros(2), np.zeros(3), 0.0, 5)
    assert "arrivals" in str(err.value)
    with pytest.raises(InputError) as err:
        Response.from_aligned(np.zeros(5), np.ones(5), BIN, 0.0)
    assert err.value.param == "counts"
