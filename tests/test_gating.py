import numpy as np
import pytest
from scipy.stats import poisson

from data_synth import ground_truth_paths, grouped_patterns
from shadowcarve import Geometry, InputError, read_stack
from shadowcarve.gating import gate_stack, irf_sigma


def test_noiseless_per_spot_decisions_equal_the_true_visibility(noiseless_stack_path):
    stack = read_stack(noiseless_stack_path)
    vis = np.load(ground_truth_paths(noiseless_stack_path)["visibility"])
    rays = gate_stack(stack)
    np.testing.assert_array_equal(rays.state, np.where(vis, 1, -1))
    assert rays.alpha_source == "isolated lit rays"
    # dark is estimated from pulse tails outside the 3-sigma gates: a 1e-4 bias at most
    assert rays.alpha == pytest.approx(float(stack.extra["synth_alpha"]), rel=1e-3)
    assert rays.isolated.all()


def test_single_ray_evidence_is_the_poisson_likelihood_ratio(small_geometry, sphere_visibility,
                                                              stack_from_visibility):
    alpha, dark = 200.0, 0.05
    stack = stack_from_visibility(small_geometry, sphere_visibility, alpha=alpha, dark=dark,
                                  seed=1)
    rays = gate_stack(stack, alpha=alpha)
    # independent recomputation for a few rays with scipy's Poisson pmf
    from data_synth import expected_transient
    from shadowcarve import path_times, radiance_weights
    times, w = path_times(small_geometry), radiance_weights(small_geometry)
    sigma = irf_sigma(stack.irf_fwhm)
    rng = np.random.default_rng(0)
    for l, s in zip(rng.integers(0, stack.n_spots, 12), rng.integers(0, stack.n_detectors, 12)):
        tau = times[l, s]
        a = int(np.floor((tau - 3 * sigma - stack.t0) / stack.bin_width))
        b = int(np.floor((tau + 3 * sigma - stack.t0) / stack.bin_width)) + 1
        pulse = expected_transient([[tau]], [[alpha * w[l, s]]], stack.t0, stack.bin_width,
                                   stack.n_bins, stack.irf_fwhm)[0, a:b]
        n = stack.measurement(l)[s, a:b]
        d = rays.dark[l, s]
        ref = poisson.logpmf(n, d + pulse).sum() - poisson.logpmf(n, d).sum()
        assert rays.evidence[l, s] == pytest.approx(ref, rel=1e-6, abs=1e-6)
    # the dark estimate is the dark rate within its statistical error
    per = stack.n_bins - 40
    assert abs(rays.dark.mean() - dark) < 5 * np.sqrt(dark / (per * rays.dark.size))


def _twin_geometry():
    """Two spots mirror-symmetric about y = 0 and detectors on y = 0: equal arrival times."""
    return Geometry(laser_origin=[0.3, 0.0, -1.5], camera_origin=[-0.3, 0.0, -1.5],
                    laser_points=[[0.6, 0.2, 0.0], [0.6, -0.2, 0.0]],
                    detector_points=[[-0.6, 0.0, z] for z in (-0.1, 0.0, 0.1, 0.2)])


def test_coincident_rays_are_unknown_unless_the_data_decides(stack_from_visibility):
    g = _twin_geometry()
    from shadowcarve import path_times
    t = path_times(g)
    np.testing.assert_allclose(t[0], t[1], rtol=1e-15)
    vis = np.array([[1, 1, 0, 0], [1, 0, 1, 0]], bool)
    stack = stack_from_visibility(g, vis, patterns=np.ones((1, 2)), alpha=500.0, dark=0.01)
    rays = gate_stack(stack, alpha=500.0)
    np.testing.assert_array_equal(rays.state[:, 0], [1, 1])      # both lit: identifiable
    np.testing.assert_array_equal(rays.state[:, 1], [0, 0])      # one of two: unknown
    np.testing.assert_array_equal(rays.state[:, 2], [0, 0])
    np.testing.assert_array_equal(rays.state[:, 3], [-1, -1])    # both dark: identifiable
    assert abs(rays.evidence[0, 1]) < 1e-3 and rays.evidence[0, 0] > 100


def test_multiplexed_rays_separated_in_time_are_decided(small_geometry, sphere_visibility,
                                                        stack_from_visibility):
    pat = grouped_patterns(small_geometry.n_spots, 4)
    stack = stack_from_visibility(small_geometry, sphere_visibility, patterns=pat,
                                  alpha=300.0, dark=0.01, seed=2)
    rays = gate_stack(stack)
    decided = rays.state != 0
    truth = np.where(sphere_visibility, 1, -1)
    assert np.all(rays.state[decided] == truth[decided])
    assert decided.mean() > 0.9
    # intensity only cannot tell the spots of one measurement apart: far fewer decided
    # (mostly all-lit or all-dark transients; the amplitudes 1/|l-s|^2 differ a little, so
    # a few are decided from the total at the 3-nat level, with that error rate)
    flat = gate_stack(stack, tof=False)
    assert (flat.state != 0).mean() < decided.mean() - 0.2
    assert np.mean(flat.state[flat.state != 0] != truth[flat.state != 0]) < 0.01


def test_intensity_only_per_spot_equals_visibility(noiseless_stack_path):
    stack = read_stack(noiseless_stack_path)
    vis = np.load(ground_truth_paths(noiseless_stack_path)["visibility"])
    rays = gate_stack(stack, tof=False)
    np.testing.assert_array_equal(rays.state, np.where(vis, 1, -1))
    assert not rays.tof


def test_poisson_noise_with_100_photons_gives_no_wrong_decision(small_geometry,
                                                                sphere_visibility,
                                                                stack_from_visibility):
    from shadowcarve import radiance_weights
    alpha = 100.0 / radiance_weights(small_geometry).mean()
    stack = stack_from_visibility(small_geometry, sphere_visibility, alpha=alpha, dark=0.002,
                                  seed=5)
    rays = gate_stack(stack)
    np.testing.assert_array_equal(rays.state, np.where(sphere_visibility, 1, -1))
    assert rays.alpha == pytest.approx(alpha, rel=0.02)


def test_too_few_photons_leave_rays_unknown(small_geometry, sphere_visibility,
                                            stack_from_visibility):
    stack = stack_from_visibility(small_geometry, sphere_visibility, alpha=0.01, dark=0.0,
                                  seed=None)
    rays = gate_stack(stack, alpha=0.01)
    assert np.all(rays.state == 0)      # |LLR| <= 0.01 photons: nothing decided


def test_window_that_misses_every_arrival_is_an_error(small_geometry, sphere_visibility,
                                                      stack_from_visibility):
    stack = stack_from_visibility(small_geometry, sphere_visibility)
    late = stack.with_transients(stack.transients, t0=stack.t0 + 1e-6)
    with pytest.raises(InputError, match="outside the time window"):
        gate_stack(late)


def test_reference_capture_corrects_detector_gains(small_geometry, sphere_visibility,
                                                   stack_from_visibility):
    pat = grouped_patterns(small_geometry.n_spots, 4)
    S = small_geometry.n_detectors
    gain = np.random.default_rng(4).uniform(0.05, 1.0, S)   # unmodelled detector gains
    kw = dict(patterns=pat, alpha=400.0, dark=0.0)
    clean = stack_from_visibility(small_geometry, sphere_visibility, **kw)
    empty = stack_from_visibility(small_geometry, np.ones_like(sphere_visibility), **kw)
    scaled = clean.with_transients(clean.transients * gain[None, :, None] + 0.2)
    reference = empty.with_transients(empty.transients * gain[None, :, None] + 0.2)
    truth = np.where(sphere_visibility, 1, -1)
    plain = gate_stack(scaled)
    wrong_plain = np.count_nonzero((plain.state != 0) & (plain.state != truth))
    with_ref = gate_stack(scaled, reference=reference)
    assert wrong_plain > 50                   # the model's amplitudes are off by the gains
    np.testing.assert_array_equal(with_ref.state, truth)
    assert with_ref.alpha == pytest.approx(1.0, rel=1e-3)   # same exposure as the reference
    with pytest.raises(InputError, match="reference: expected n_bins"):
        gate_stack(scaled, reference=reference.with_transients(reference.transients[..., :-1]))


def test_blocks_kept_from_pass_one_give_the_decisions_of_reading_twice(
        small_geometry, sphere_visibility, stack_from_visibility, monkeypatch):
    import shadowcarve.gating as gating
    stack = stack_from_visibility(small_geometry, sphere_visibility, alpha=3e3, dark=0.01,
                                  seed=2)
    kept = gate_stack(stack)
    monkeypatch.setattr(gating, "_KEEP_BLOCK_BYTES", 0)      # every block read again
    read = gate_stack(stack)
    np.testing.assert_array_equal(kept.state, read.state)
    np.testing.assert_array_equal(kept.evidence, read.evidence)
    assert kept.alpha == read.alpha


def test_decisions_at_one_photon_are_the_exact_poisson_posterior(stack_from_visibility):
    """One spot per measurement, about one photon per lit ray, alpha and the dark level
    given: each ray's evidence is the log posterior odds lit : shadowed (even prior) of
    the counts in its gate, computed here with scipy.stats.poisson from the Gaussian
    IRF's mass in each bin; lit above min_evidence, shadowed below -shadow_threshold."""
    from scipy.stats import norm, poisson
    from data_synth import TwoWallSetup
    from shadowcarve import path_times, radiance_weights
    from shadowcarve.gating import gate_stack, irf_sigma, shadow_threshold
    geometry = TwoWallSetup(laser_grid=(3, 2), detector_grid=(12, 8)).geometry()
    rng = np.random.default_rng(4)
    vis = rng.random((geometry.n_spots, geometry.n_detectors)) < 0.6
    w = radiance_weights(geometry)
    for photons in (1.0, 2.0, 3.0):
        alpha, dark = photons / w.mean(), 0.002
        stack = stack_from_visibility(geometry, vis, alpha=alpha, dark=dark, seed=7)
        K, S = stack.n_measurements, stack.n_detectors
        rays = gate_stack(stack, alpha=alpha, ambient=np.full((K, S), dark))
        tau, sigma, bw = path_times(geometry), irf_sigma(stack.irf_fwhm), stack.bin_width
        edges = stack.t0 + bw * np.arange(stack.n_bins + 1)
        for l in range(geometry.n_spots):
            for s in range(S):
                inside = (edges[1:] > tau[l, s] - 3 * sigma) & \
                         (edges[:-1] < tau[l, s] + 3 * sigma)
                mass = np.diff(norm.cdf(edges, tau[l, s], sigma))[inside]
                n = stack.transients[l, s][inside]
                lit = alpha * w[l, s] * mass + dark
                llr = np.sum(poisson.logpmf(n, lit) - poisson.logpmf(n, dark))
                assert rays.evidence[l, s] == pytest.approx(llr, abs=1e-6)
                want = 1 if llr > 3.0 else \
                    -1 if llr < -shadow_threshold(alpha * w[l, s] * mass.sum(), 3.0) else 0
                assert rays.state[l, s] == want
        if photons >= 2.0:    # no counts in the gate of a ray lit with 2 photons: shadowed
            assert np.any(rays.state < 0)


def test_mixture_alpha_is_unbiased_at_two_photons():
    """Rays lit (60 %) or shadowed at 2 photons: the mixture's alpha is the true one
    (standard error about 1 %), where the ratio of sums over the rays with counts above
    half the lit expectation is biased up by the truncation."""
    from shadowcarve.gating import mixture_alpha
    rng = np.random.default_rng(2)
    m = rng.uniform(0.8, 1.2, 20000)
    b = np.full(m.size, 0.05)
    lit = rng.random(m.size) < 0.6
    n = rng.poisson(b + 2.0 * m * lit).astype(float)
    assert mixture_alpha(n, b, m, 4.0) == pytest.approx(2.0, rel=0.04)
    top = n - b > 0.5 * 2.0 * m
    assert (n - b)[top].sum() / m[top].sum() > 2.2


@pytest.mark.parametrize("tail", [None, (0.3, 3e-10)])
def test_evidence_in_a_large_cluster_is_the_binary_profile_likelihood_ratio(
        stack_from_visibility, tail):
    """All 16 spots on at once, more pulses overlapping than are enumerated: each ray's
    evidence is min_{v_j = 0} F - min_{v_j = 1} F over binary visibilities, F the Poisson
    NLL of the cluster's gated bins, and its visibility is that of the cluster's minimum;
    reference: every one of the 2^16 visibility patterns evaluated. The search for ray j's
    other side holds the rays whose gates share less than a third of its own, which can
    only make the evidence larger: here exact wherever it is below 20 nats (decisions and
    weights are made below 5), at most 5 % larger above; so too with a SPAD response of
    30 % of its mass in a 300 ps tail (gates of its central 99.73 %, 13 times its
    FWHM)."""
    from data_synth import TwoWallSetup, expected_transient
    from shadowcarve import path_times, radiance_weights
    from shadowcarve._kernels import MAX_ENUMERATE
    from shadowcarve.response import Response, kernel_table, response_extent
    geometry = TwoWallSetup(laser_grid=(4, 4), detector_grid=(3, 2)).geometry()
    L, S = geometry.n_spots, geometry.n_detectors
    assert L > MAX_ENUMERATE
    response = None if tail is None else Response.spad(128e-12, 8e-12, *tail)
    checked = 0
    for seed in (3, 5, 9):
        vis = np.random.default_rng(seed).random((L, S)) < 0.7
        alpha, dark = 2e2, 0.01
        stack = stack_from_visibility(geometry, vis, patterns=np.ones((1, L), np.uint8),
                                      alpha=alpha, dark=dark, seed=seed + 1,
                                      response=response)
        rays = gate_stack(stack, alpha=alpha, ambient=np.full((1, S), dark),
                          min_evidence=1e-9, response=response)
        times, w = path_times(geometry), alpha * radiance_weights(geometry)
        g_lo, g_hi = response_extent(kernel_table(stack.irf_fwhm, response), 3.0)
        codes = (np.arange(2 ** L)[:, None] >> np.arange(L)) & 1     # every pattern
        for s in range(S):
            lo = np.floor((times[:, s] + g_lo - stack.t0) / stack.bin_width).astype(int)
            hi = np.floor((times[:, s] + g_hi - stack.t0) / stack.bin_width).astype(int) + 1
            order = np.argsort(lo)
            if np.any(lo[order][1:] >= np.maximum.accumulate(hi[order])[:-1]):
                continue                      # not one cluster
            a, b = lo.min(), hi.max()
            H = np.zeros((L, b - a))
            for j in range(L):
                pulse = expected_transient([[times[j, s]]], [[w[j, s]]], stack.t0,
                                           stack.bin_width, stack.n_bins, stack.irf_fwhm,
                                           response=response)[0]
                H[j, lo[j] - a:hi[j] - a] = pulse[lo[j]:hi[j]]
            n = stack.measurement(0)[s, a:b].astype(float)
            lam = dark + codes @ H
            F = np.sum(lam - n * np.log(lam), axis=1)
            for j in range(L):
                on = codes[:, j] == 1
                ref = F[~on].min() - F[on].min()
                got = rays.evidence[j, s]
                if abs(ref) < 20.0:
                    assert got == pytest.approx(ref, abs=1e-6)
                else:
                    assert np.sign(got) == np.sign(ref)
                    assert abs(ref) - 1e-6 <= abs(got) <= 1.05 * abs(ref)
            np.testing.assert_array_equal(rays.visibility[:, s], codes[np.argmin(F)])
            checked += 1
    assert checked >= 4                    # detectors whose 16 pulses form one cluster


@pytest.mark.parametrize("photons, patterns", [(2.0, None), (30.0, None), (30.0, 3)])
def test_the_photon_estimate_is_the_photon_level_of_the_stack(small_geometry, sphere_mesh,
                                                              tmp_path, photons, patterns):
    """The synthesiser's ``photons`` is the mean unoccluded ray's expectation: the
    estimate from a few measurements gives it within 10 %, and gating's own level (all
    measurements, rays decided) within 5 %."""
    from data_synth import synthesize
    from shadowcarve.gating import ESTIMATE_MEASUREMENTS, estimate_photon_level, photon_level
    assert small_geometry.n_spots > ESTIMATE_MEASUREMENTS     # a subset is read
    path = tmp_path / "s.npz"
    synthesize(sphere_mesh, small_geometry, str(path), photons=photons, dark=0.002,
               seed=3, progress=False, patterns=None if patterns is None else
               grouped_patterns(small_geometry.n_spots, patterns))
    stack = read_stack(path)
    level = estimate_photon_level(stack)
    assert level["mean"] == pytest.approx(photons, rel=0.1)
    assert level["mean"] == pytest.approx(photon_level(gate_stack(stack))["mean"], rel=0.05)
    assert level["max"] > level["mean"]
