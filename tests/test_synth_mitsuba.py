"""Physically based synthesis with Mitsuba 3 + mitransient (optional extra; skipped without).

Checked against predictions that do not come from Mitsuba: the path time
``(|l-g| + |s-l| + |s-h|) / c``, the Lambertian radiance ``cos cos / r^2`` of two facing
diffuse walls, exact ray casting for a blocked segment, and the Gaussian IRF integrated
over bins.
"""

import importlib.util
import subprocess
import sys
import textwrap

import numpy as np
import pytest

pytest.importorskip("mitsuba")
if importlib.util.find_spec("mitransient") is None:   # importing it needs a variant set
    pytest.skip("mitransient not installed", allow_module_level=True)

from data_synth import TwoWallSetup, expected_transient, segment_visibility  # noqa: E402
from data_synth.scenes import make_scene, place_in_volume  # noqa: E402
from shadowcarve import path_times, radiance_weights  # noqa: E402


def _mitsuba():
    from data_synth.mitsuba import load_mitsuba
    try:
        return load_mitsuba()
    except ImportError as err:        # e.g. no LLVM library on this machine
        pytest.skip(f"Mitsuba installed but unusable: {err}")


@pytest.fixture(scope="module")
def tiny_setup():
    # one spot off-centre (oblique angles at both walls), 6 x 4 detectors, 16 ps bins
    return TwoWallSetup(laser_grid=(1, 1), detector_grid=(6, 4),
                        laser_extent=((0.25, 0.25), (0.1, 0.1)), bin_width=16e-12)


def test_irf_from_subbins_matches_analytic_pulses():
    from data_synth.mitsuba import irf_from_subbins

    rng = np.random.default_rng(3)
    osf, bw, T, t0, irf = 4, 8e-12, 200, 1e-9, 128e-12
    j = rng.integers(40 * osf, 160 * osf, 30)
    hist = np.zeros((30, (T + 5) * osf))
    hist[np.arange(30), j] = rng.uniform(1, 5, 30)
    tau = t0 + (j + 0.5) * bw / osf                     # sub-bin centres
    ref = expected_transient(tau[None], hist[np.arange(30), j][None], t0, bw, T, irf)
    out = irf_from_subbins(hist, t0, bw, osf, T, irf)
    np.testing.assert_allclose(out, ref, rtol=0, atol=1e-8 * ref.max())


def test_direct_pulse_time_and_lambertian_falloff(tiny_setup):
    """No object: every pulse sits where the path time says, with cos cos / r^2."""
    _mitsuba()
    from data_synth.mitsuba import render_mitsuba

    stack, info = render_mitsuba(None, tiny_setup, photons=1000.0, noiseless=True, spp=4,
                                 max_depth=3, time_oversampling=8, progress=False)
    geo = stack.geometry
    assert geo.radiance_model == "lambertian"
    counts = np.asarray(stack.transients[0])
    tau = path_times(geo)[0]
    # arrival: the centroid of each transient is the path time (to a sub-bin)
    centers = stack.t0 + (np.arange(stack.n_bins) + 0.5) * stack.bin_width
    centroid = counts @ centers / counts.sum(axis=1)
    np.testing.assert_allclose(centroid, tau, rtol=0, atol=stack.bin_width / 8)
    # the peak bin is the one holding tau (where tau is not within a sub-bin of an edge)
    pos = (tau - stack.t0) / stack.bin_width
    clear = np.abs(pos - np.round(pos)) > 1 / 8
    assert clear.sum() >= 12
    np.testing.assert_array_equal(np.argmax(counts, axis=1)[clear], np.floor(pos[clear]))
    # intensity: alpha * cos_l cos_s / |l-s|^2, computed here from the points
    lp, dp = geo.laser_points[0], geo.detector_points
    d = dp - lp
    r = np.linalg.norm(d, axis=1)
    w = (d @ np.array([-1.0, 0, 0]) / r) * (-d @ np.array([1.0, 0, 0]) / r) / r ** 2
    np.testing.assert_allclose(counts.sum(axis=1), info["alpha"] * w, rtol=1e-4)
    # and not the inverse-square law: the cosines vary over these detectors
    assert np.ptp(w * r ** 2) > 0.2
    # the full pulse shape equals the analytic synthesizer's Gaussian pulse
    ref = expected_transient(tau[None], info["alpha"] * radiance_weights(geo), stack.t0,
                             stack.bin_width, stack.n_bins, stack.irf_fwhm)
    np.testing.assert_allclose(counts, ref, rtol=0, atol=0.02 * ref.max())


def test_occluded_segment_is_dark_and_object_reflects(tiny_setup):
    """A sphere on some segments: those are dark in their gates; the rest unchanged."""
    _mitsuba()
    from data_synth.mitsuba import render_mitsuba

    geo = tiny_setup.geometry(lambertian=True)
    l, s = geo.laser_points[0], geo.detector_points[9]
    mesh = place_in_volume(make_scene("sphere"), geo.volume_min, geo.volume_max, fill=0.3)
    mesh.apply_translation(0.5 * (l + s) - mesh.bounds.mean(axis=0))   # on segment l -> s
    visible = segment_visibility(mesh, geo.laser_points, geo.detector_points)[0]
    assert not visible[9] and visible.sum() >= 4
    direct, info = render_mitsuba(mesh, tiny_setup, noiseless=True, spp=1, max_depth=2,
                                  progress=False)
    full, _ = render_mitsuba(mesh, tiny_setup, noiseless=True, spp=256, max_depth=3,
                             tail=2e-9, progress=False)
    d, f = (np.asarray(x.transients[0]) for x in (direct, full))
    expect = info["alpha"] * radiance_weights(geo)[0]
    tot = d.sum(axis=1)
    np.testing.assert_allclose(tot[visible], expect[visible], rtol=1e-4)
    assert np.all(tot[~visible] <= 1e-6 * expect.max())
    # the object's own reflections only add light, and only after the direct arrival
    extra = f - d
    assert np.all(extra >= -1e-4 * d.max())
    assert extra.sum() > 0
    sigma = tiny_setup.irf_fwhm / 2.3548
    tau = path_times(geo)[0]
    early = np.arange(full.n_bins)[None, :] * full.bin_width + full.t0 + full.bin_width \
        < (tau - 6 * sigma)[:, None]
    assert np.all(extra[early] <= 1e-6 * d.max())


def test_patterns_sum_spots_and_poisson_counts():
    _mitsuba()
    from data_synth.mitsuba import render_mitsuba

    setup = TwoWallSetup(laser_grid=(2, 1), detector_grid=(3, 2), bin_width=16e-12)
    single, _ = render_mitsuba(None, setup, noiseless=True, spp=1, max_depth=2,
                               progress=False)
    both, _ = render_mitsuba(None, setup, patterns=np.ones((1, 2), np.uint8),
                             noiseless=True, spp=1, max_depth=2, progress=False)
    np.testing.assert_allclose(np.asarray(both.transients[0]),
                               np.asarray(single.transients).sum(axis=0), rtol=1e-9,
                               atol=1e-12 * float(np.max(single.transients)))
    drawn, _ = render_mitsuba(None, setup, photons=200.0, spp=1, max_depth=2, seed=5,
                              progress=False)
    assert drawn.transients.dtype.kind == "u"
    lam = np.asarray(single.transients) * 200.0 / 1000.0
    # Poisson: total counts within 5 sigma of the expected total
    assert abs(drawn.transients.sum() - lam.sum()) < 5 * np.sqrt(lam.sum())


def test_bad_input_is_a_clear_error(tiny_setup):
    _mitsuba()
    from data_synth.mitsuba import render_mitsuba

    with pytest.raises(ValueError, match="wall_albedo"):
        render_mitsuba(None, tiny_setup, wall_albedo=1.5, progress=False)
    with pytest.raises(ValueError, match="max_depth"):
        render_mitsuba(None, tiny_setup, max_depth=1, progress=False)


def test_module_skips_without_the_extra(tmp_path):
    """Without mitsuba importable, this file is skipped (not failed) and data_synth works."""
    code = textwrap.dedent(f"""
        import sys
        sys.modules['mitsuba'] = None
        sys.modules['mitransient'] = None
        import data_synth, data_synth.mitsuba
        try:
            data_synth.mitsuba.load_mitsuba()
        except ImportError as err:
            assert "shadowcarve[mitsuba]" in str(err) and "LLVM" in str(err), err
        else:
            raise SystemExit("expected ImportError")
        import pytest
        sys.exit(pytest.main(["-q", "-p", "no:cacheprovider", "-p", "no:dash", "-rs",
                              {__file__!r}]))
    """)
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=str(tmp_path), timeout=120)
    assert res.returncode == 5 or "skipped" in res.stdout, res.stdout + res.stderr
    assert "1 skipped" in res.stdout and "passed" not in res.stdout, res.stdout
