"""Self-calibration: stacks written with known instrument flaws (data_synth.flaws) and the
flaws recovered from the stacks alone; clean stacks left as they are."""

import numpy as np
import pytest
import trimesh

from data_synth import Flaws, TwoWallSetup, grouped_patterns, place_in_volume, synthesize
from data_synth.scenes import make_scene
from shadowcarve.calibration import (ShiftedTransients, apply_calibration, calibrate_stack,
                                     residuals)
from shadowcarve.errors import InputError
from shadowcarve.gating import gate_stack
from shadowcarve.io import read_stack, write_stack
from shadowcarve.io.stack import bad_detector_mask
from shadowcarve.pipeline import reconstruct
from shadowcarve.response import Response


def _union():
    """Overlapping parts concatenated as they are (a box, a bar through it, a ball)."""
    c = trimesh.creation
    return trimesh.util.concatenate([
        c.box((0.5, 0.4, 0.3)), c.box((0.15, 0.8, 0.15)).apply_translation((0, 0, 0.1)),
        c.icosphere(2, 0.22).apply_translation((0.05, 0.2, 0.22))])


SHAPES = {"capsule": lambda: trimesh.creation.capsule(height=0.5, radius=0.18),
          "union": _union, "torus": lambda: make_scene("torus")}


def _stack(folder, shape, detectors, flaws=None, lasers=(6, 4), measurements=None,
           photons=300.0, seed=1, fill=0.6, response=None):
    """A stack of ``shape`` (one of SHAPES) with ``flaws`` (a Flaws, or a function of
    the geometry giving one), rendered with ``response`` (stored in the stack) where
    given, and the flaws."""
    g = TwoWallSetup(laser_grid=lasers, detector_grid=detectors).geometry()
    mesh = place_in_volume(SHAPES[shape](), g.volume_min, g.volume_max, fill=fill)
    flaws = flaws(g) if callable(flaws) else flaws
    path = folder / f"{shape}_{detectors[0]}_{measurements}_{seed}.npz"
    patterns = None if measurements is None else grouped_patterns(g.n_spots, measurements)
    synthesize(mesh, g, str(path), patterns=patterns, photons=photons, dark=0.002,
               seed=seed, progress=False, flaws=flaws, response=response)
    return read_stack(str(path)), flaws


@pytest.mark.parametrize("shape, detectors, delay, measurements", [
    ("capsule", (24, 16), 3e-9, None), ("union", (20, 14), -3e-9, None),
    ("torus", (24, 16), 300e-12, None), ("capsule", (20, 14), -300e-12, 4)])
def test_a_sync_delay_is_recovered_within_5_ps(tmp_path, shape, detectors, delay,
                                                measurements):
    stack, _ = _stack(tmp_path, shape, detectors, Flaws(sync_delay=delay),
                      measurements=measurements)
    cal = calibrate_stack(stack)
    assert abs(cal.delay - delay) < 5e-12
    assert abs(cal.delay - delay) < 5 * cal.delay_sigma + 1e-12
    assert "delay" in cal.applied
    fixed = apply_calibration(stack, cal)
    assert fixed.t0 == pytest.approx(stack.t0 - cal.delay, abs=1e-18)
    # the corrected stack calibrates to no delay at all
    assert abs(calibrate_stack(fixed).delay) < 5e-12


@pytest.mark.parametrize("shape, photons", [("capsule", 40.0), ("torus", 40.0)])
def test_a_sync_delay_is_recovered_with_a_tailed_response(tmp_path, shape, photons):
    """A SPAD's diffusion tail (stored in the stack) skews the arrivals' errors: weighted
    by their own counts' spread (a late photon widens it), the delay would come out
    early (by 12-14 ps here, with offsets of 7 ps rms made up); the expected counts'
    spread weighs them. No offset or spot move is made up."""
    g = TwoWallSetup(laser_grid=(6, 4), detector_grid=(24, 16)).geometry()
    mesh = place_in_volume(SHAPES[shape](), g.volume_min, g.volume_max)
    path = str(tmp_path / "tail.npz")
    synthesize(mesh, g, path, photons=photons, dark=0.002, seed=2, progress=False,
               flaws=Flaws(sync_delay=200e-12),
               response=Response.spad(128e-12, 8e-12, 0.2, 300e-12))
    with read_stack(path) as stack:
        assert stack.response is not None
        cal = calibrate_stack(stack)
    assert abs(cal.delay - 200e-12) < 4 * cal.delay_sigma + 1e-12
    assert abs(cal.delay - 200e-12) < 8e-12
    assert "offsets" not in cal.applied and "spots" not in cal.applied


@pytest.mark.parametrize("shape, detectors, measurements, photons", [
    ("union", (24, 16), None, 300.0), ("torus", (20, 14), None, 300.0),
    ("capsule", (24, 16), 4, 300.0)])
def test_detector_skews_are_recovered_within_5_ps_rms(tmp_path, shape, detectors,
                                                      measurements, photons):
    stack, flaws = _stack(tmp_path, shape, detectors,
                          lambda g: Flaws.random(g, 3, skew_rms=60e-12),
                          measurements=measurements, photons=photons)
    cal = calibrate_stack(stack)
    est = np.isfinite(cal.detector_offsets_sigma)
    assert est.mean() > 0.9
    err = cal.detector_offsets[est] - flaws.detector_skew[est]
    assert np.sqrt(np.mean(err ** 2)) < 5e-12
    assert {"delay", "offsets"} <= set(cal.applied) and abs(cal.delay) < 5e-12
    # applied in whole bins: the corrected stack's offsets are within half a bin
    again = calibrate_stack(apply_calibration(stack, cal))
    est = np.isfinite(again.detector_offsets_sigma)
    assert np.max(np.abs(again.detector_offsets[est])) < 0.5 * stack.bin_width + 5e-12


def test_at_one_photon_per_spot_the_delay_comes_from_the_lag_histogram(tmp_path):
    # no pulse holds enough photons to be fitted alone; the lag histogram of all of
    # them still places the delay, and the note says why nothing more was estimated
    # (not the clusters of a multiplexed capture: one spot per measurement)
    stack, _ = _stack(tmp_path, "capsule", (24, 16), Flaws(sync_delay=300e-12),
                      photons=1.0)
    cal = calibrate_stack(stack)
    assert abs(cal.delay - 300e-12) < 5e-12 and cal.applied == ("delay",)
    assert cal.notes == ("too few pulses hold enough photons to be fitted alone: only "
                         "the delay was estimated (from the lag histogram)",)


@pytest.mark.parametrize("shape, detectors, lasers, seed, delay", [
    ("union", (24, 16), (6, 4), 3, 300e-12), ("torus", (20, 14), (8, 5), 4, -3e-9),
    ("capsule", (30, 20), (10, 6), 5, 0.0)])
def test_skews_with_every_spot_on_at_once_are_recovered_within_5_ps_rms(
        tmp_path, shape, detectors, lasers, seed, delay):
    # all spots in one measurement: every transient is one train of overlapping pulses,
    # too few of them alone for arrivals of their own; the shifts come from whole
    # transients (a 30 ps rms skew left in makes the plain command collapse)
    stack, flaws = _stack(tmp_path, shape, detectors,
                          lambda g: Flaws.random(g, seed, skew_rms=40e-12, sync_delay=delay),
                          lasers=lasers, measurements=1)
    cal = calibrate_stack(stack)
    est = np.isfinite(cal.detector_offsets_sigma)
    assert est.mean() > 0.9
    err = cal.detector_offsets[est] - flaws.detector_skew[est]
    assert np.sqrt(np.mean(err ** 2)) < 5e-12
    assert abs(cal.delay - delay) < 5e-12
    assert {"delay", "offsets"} <= set(cal.applied) and "spots" not in cal.estimated
    # the corrected stack (whole bins) needs nothing more
    again = calibrate_stack(apply_calibration(stack, cal))
    assert again.applied == () and abs(again.delay) < 5e-12
    assert not any("chi-square" in n for n in cal.notes + again.notes)


def test_spots_off_with_every_spot_on_are_flagged(tmp_path):
    # not estimated from whole transients: the counts are left unexplained, and the
    # calibration says so (Pearson's chi-square per bin about 2 against 1 when clean)
    stack, _ = _stack(tmp_path, "union", (24, 16),
                      lambda g: Flaws.random(g, 8, spot_error_rms=0.015), lasers=(10, 6),
                      measurements=1)
    cal = calibrate_stack(stack)
    assert "spots" not in cal.estimated and cal.chi2_reduced > 1.75
    assert any("spots may be off" in n for n in cal.notes)
    # offsets fitted to counts the model does not explain would absorb the spots' errors
    assert "offsets" not in cal.applied


def test_a_skewed_capture_with_every_spot_on_reconstructs_as_the_clean_one(tmp_path):
    flawed, _ = _stack(tmp_path, "capsule", (24, 16),
                       lambda g: Flaws.random(g, 6, skew_rms=40e-12), lasers=(10, 6),
                       measurements=1, seed=2)
    (tmp_path / "clean").mkdir()
    clean, _ = _stack(tmp_path / "clean", "capsule", (24, 16), None, lasers=(10, 6),
                      measurements=1, seed=2)
    fixed = reconstruct(flawed, resolution=32)
    left = reconstruct(flawed, resolution=32, calibrate="none")
    truth = reconstruct(clean, resolution=32)
    assert {"delay", "offsets"} <= set(fixed.calibration.applied)
    wrong, kept = (np.mean(r.occupied != truth.occupied) for r in (fixed, left))
    assert wrong < 0.005 and wrong < 0.3 * kept


@pytest.mark.parametrize("shape, detectors, lasers", [
    ("capsule", (24, 16), (6, 4)), ("union", (30, 20), (5, 4))])
def test_spot_positions_are_recovered_within_2_mm(tmp_path, shape, detectors, lasers):
    stack, flaws = _stack(tmp_path, shape, detectors,
                          lambda g: Flaws.random(g, 5, spot_error_rms=0.01), lasers=lasers)
    cal = calibrate_stack(stack)
    assert "spots" in cal.applied
    moved = np.linalg.norm(flaws.laser_points - stack.geometry.laser_points, axis=1)
    err = np.linalg.norm(cal.laser_points - flaws.laser_points, axis=1)
    assert np.sqrt(np.mean(moved ** 2)) > 0.008          # the flaw is there
    assert np.sqrt(np.mean(err ** 2)) < 2e-3
    # the spots stay on their wall (x = 0.6 m)
    np.testing.assert_allclose(cal.laser_points[:, 0], 0.6, atol=1e-9)
    fixed = apply_calibration(stack, cal)
    np.testing.assert_array_equal(fixed.geometry.laser_points, cal.laser_points)
    before = residuals(cal, stack.geometry, calibrated=False)
    after = residuals(cal, stack.geometry)
    assert np.nanstd(after) < 0.2 * np.nanstd(before)


@pytest.mark.parametrize("shape, error", [("capsule", 0.01), ("union", 0.025)])
def test_spots_on_together_are_moved_towards_their_places_not_offsets(tmp_path, shape,
                                                                      error):
    # several spots per measurement: a detector has a handful of clear pulses, and
    # offsets fitted with the spots used to absorb the spots' errors (tens of ps of
    # offsets on a stack without skew, the spots further off than written)
    stack, flaws = _stack(tmp_path, shape, (30, 20),
                          lambda g: Flaws.random(g, 9, spot_error_rms=error),
                          lasers=(8, 5), measurements=4, photons=30.0)
    cal = calibrate_stack(stack)
    assert "offsets" not in cal.applied and "spots" in cal.applied
    written = np.linalg.norm(flaws.laser_points - stack.geometry.laser_points, axis=1)
    err = np.linalg.norm(cal.laser_points - flaws.laser_points, axis=1)
    assert np.sqrt(np.mean(err ** 2)) < 0.7 * np.sqrt(np.mean(written ** 2))
    # no spot is placed further off than the flaw could put it
    assert err.max() < 4 * error


@pytest.mark.parametrize("shape, detectors, measurements, lasers", [
    ("union", (24, 16), None, (6, 4)), ("torus", (24, 16), 4, (6, 4)),
    ("torus", (20, 14), 1, (10, 6))])
def test_dead_and_hot_points_are_found(tmp_path, shape, detectors, measurements, lasers):
    stack, flaws = _stack(tmp_path, shape, detectors,
                          lambda g: Flaws.random(g, 7, dead_fraction=0.03, hot_fraction=0.03),
                          measurements=measurements, lasers=lasers)
    cal = calibrate_stack(stack)
    np.testing.assert_array_equal(cal.dead, flaws.dead_mask(stack.n_detectors))
    np.testing.assert_array_equal(cal.hot, flaws.extra_dark(stack.n_detectors) > 0)
    # their rays become unknown, and do not push the default towards the fit
    rays = gate_stack(apply_calibration(stack, cal))
    bad = cal.dead | cal.hot
    assert np.all(rays.state[:, bad] == 0)
    np.testing.assert_array_equal(rays.excluded, bad)


@pytest.mark.parametrize("measurements", [None, 4])
def test_hot_points_are_found_under_a_response_tail_the_stack_does_not_hold(tmp_path,
                                                                            measurements):
    """A SPAD's tail (0.3 of the light, 500 ps) the stack does not describe (only its
    Gaussian FWHM): the light after the pulses is no dark level, so the hot points are
    exactly the synthesised ones and no point is taken for dead."""
    g = TwoWallSetup(laser_grid=(6, 4), detector_grid=(24, 16)).geometry()
    mesh = place_in_volume(SHAPES["capsule"](), g.volume_min, g.volume_max)
    flaws = Flaws.random(g, 7, hot_fraction=0.03)
    path = str(tmp_path / "tail.npz")
    patterns = None if measurements is None else grouped_patterns(g.n_spots, measurements)
    synthesize(mesh, g, path, patterns=patterns, photons=300.0, dark=0.002, seed=3,
               progress=False, flaws=flaws, record_response=False,
               response=Response.spad(128e-12, 8e-12, 0.3, 500e-12))
    with read_stack(path) as stack:
        assert stack.response is None
        cal = calibrate_stack(stack)
    np.testing.assert_array_equal(cal.hot, flaws.extra_dark(g.n_detectors) > 0)
    assert not cal.dead.any()


@pytest.mark.parametrize("shape, detectors, measurements, lasers", [
    ("capsule", (24, 16), None, (6, 4)), ("union", (20, 14), None, (6, 4)),
    ("torus", (24, 16), 4, (6, 4)), ("union", (24, 16), 1, (10, 6))])
def test_a_clean_stack_is_left_as_it_is(tmp_path, shape, detectors, measurements, lasers):
    stack, _ = _stack(tmp_path, shape, detectors, None, measurements=measurements,
                      lasers=lasers)
    cal = calibrate_stack(stack)
    assert cal.applied == () and not cal.changes_stack
    assert abs(cal.delay) < 4 * cal.delay_sigma
    assert not (cal.dead.any() or cal.hot.any() or cal.timing_off.any())
    assert apply_calibration(stack, cal) is stack


@pytest.mark.parametrize("shape", ["capsule", "union"])
def test_a_tailed_response_leaves_the_points_of_a_clean_capture_on_time(tmp_path, shape):
    """Every spot on at once, a SPAD response (30 % of the light in a 300 ps tail) in the
    stack and no timing flaw: at most 1 % of the points are excluded as off by more than
    the search's +- 2 FWHM, and the delay is found within a bin. The search steps by a
    sigma of the response's core; the sixth of its 99.73 % window, which the tail makes
    13 FWHM long, gives a grid of three shifts 2.3 FWHM apart, and the points whose
    visibilities trade for a shift end at its edge (2.1 % and 3.1 % of them here)."""
    stack, _ = _stack(tmp_path, shape, (24, 16), None, measurements=1, lasers=(10, 6),
                      photons=100.0, response=Response.spad(128e-12, 8e-12, 0.3, 300e-12))
    cal = calibrate_stack(stack)
    assert cal.excluded.sum() <= 0.01 * stack.n_detectors
    assert abs(cal.delay) < stack.bin_width


def test_the_default_reconstruction_of_a_clean_stack_is_unchanged(tmp_path):
    stack, _ = _stack(tmp_path, "union", (24, 16), None)
    on = reconstruct(stack, resolution=32)
    off = reconstruct(stack, resolution=32, calibrate="none")
    assert on.settings["calibration"] == "none" and "calibration" in on.timings
    np.testing.assert_array_equal(on.occupied, off.occupied)
    np.testing.assert_array_equal(on.mesh.vertices, off.mesh.vertices)


def test_a_calibrated_reconstruction_is_the_clean_one(tmp_path):
    """Sync delay 500 ps (refused before: no signal in the gates): the default finds it,
    and carves what the flawless stack carves."""
    flawed, _ = _stack(tmp_path, "capsule", (24, 16), Flaws(sync_delay=500e-12))
    clean, _ = _stack(tmp_path, "capsule", (24, 16), None, seed=1)
    with pytest.raises(InputError):
        reconstruct(flawed, resolution=32, calibrate="none")
    fixed = reconstruct(flawed, resolution=32)
    truth = reconstruct(clean, resolution=32, calibrate="none")
    assert fixed.calibration.applied == ("delay",)
    assert np.mean(fixed.occupied != truth.occupied) < 1e-3


def test_modes(tmp_path):
    stack, flaws = _stack(tmp_path, "capsule", (24, 16),
                          lambda g: Flaws.random(g, 2, spot_error_rms=0.01, skew_rms=40e-12))
    none = calibrate_stack(stack, "none")
    assert none.estimated == () and none.applied == ()
    time_only = calibrate_stack(stack, "time")
    assert "spots" not in time_only.estimated
    np.testing.assert_array_equal(time_only.laser_points, stack.geometry.laser_points)
    full = calibrate_stack(stack, "full")
    assert set(full.applied) == {"delay", "offsets", "spots"}
    with pytest.raises(InputError, match="calibrate"):
        calibrate_stack(stack, "spots")


def test_shifted_transients_move_each_detector_by_whole_bins():
    base = np.arange(2 * 3 * 5, dtype=np.uint16).reshape(2, 3, 5)
    view = ShiftedTransients(base, [0, 1, -2])
    np.testing.assert_array_equal(view[1], [base[1, 0], np.roll(base[1, 1], -1),
                                            np.roll(base[1, 2], 2)])
    np.testing.assert_array_equal(view[0, :, 1:3], view[0][:, 1:3])
    np.testing.assert_array_equal(np.asarray(view), np.stack([view[0], view[1]]))
    assert view.shape == base.shape and view.dtype == base.dtype


def test_a_calibrated_stack_is_written_with_its_bad_points(tmp_path):
    stack, flaws = _stack(tmp_path, "union", (20, 14),
                          lambda g: Flaws.random(g, 4, skew_rms=50e-12, dead_fraction=0.05))
    cal = calibrate_stack(stack)
    fixed = apply_calibration(stack, cal)
    write_stack(fixed, str(tmp_path / "fixed.h5"))
    back = read_stack(str(tmp_path / "fixed.h5"))
    np.testing.assert_array_equal(bad_detector_mask(back), cal.excluded)
    np.testing.assert_array_equal(back.extra["calibration_detector_shifts"], cal.shifts())
    for k in (0, back.n_measurements - 1):
        np.testing.assert_array_equal(back.measurement(k), fixed.measurement(k))


def test_the_bad_detectors_field_is_read_as_a_mask_or_as_indices(tmp_path):
    stack, _ = _stack(tmp_path, "capsule", (20, 14), None)
    S = stack.n_detectors
    mask = np.zeros(S, bool)
    mask[[3, 17, 200]] = True
    for value in (mask, np.array([3, 17, 200]), mask.astype(np.uint8)):
        listed = stack.with_transients(stack.transients,
                                       extra=dict(stack.extra, bad_detectors=value))
        np.testing.assert_array_equal(bad_detector_mask(listed), mask)
        rays = gate_stack(listed)
        assert np.all(rays.state[:, mask] == 0) and np.any(rays.state[:, ~mask] != 0)
        assert calibrate_stack(listed).known_bad.sum() == 3
    for bad in (np.array([S]), np.zeros(S - 1, bool), np.array([0.5])):
        listed = stack.with_transients(stack.transients,
                                       extra=dict(stack.extra, bad_detectors=bad))
        with pytest.raises(InputError, match="bad_detectors"):
            bad_detector_mask(listed)


def test_synthesised_flaws_have_the_asked_sizes():
    g = TwoWallSetup(laser_grid=(10, 6), detector_grid=(40, 28)).geometry()
    f = Flaws.random(g, 0, skew_rms=60e-12, spot_error_rms=0.01, dead_fraction=0.02,
                     hot_fraction=0.02)
    assert abs(f.detector_skew.mean()) < 1e-20
    assert np.std(f.detector_skew) == pytest.approx(60e-12, rel=0.1)
    step = f.laser_points - g.laser_points
    np.testing.assert_allclose(step[:, 0], 0.0, atol=1e-15)       # within the wall x = 0.6
    assert np.sqrt(np.mean(np.sum(step ** 2, axis=1))) == pytest.approx(0.01, rel=0.25)
    assert f.dead.sum() == 22 and (f.hot_rate > 0).sum() == 22
    assert not np.any(f.dead & (f.hot_rate > 0))


def test_the_calibrate_command_writes_a_corrected_stack_and_its_figure(tmp_path, capsys):
    from shadowcarve.cli import main
    stack_path = tmp_path / "flawed.npz"
    assert main(["synth", "--out", str(stack_path), "--scene", "sphere", "--laser-grid", "5",
                 "4", "--detector-grid", "20", "14", "--photons", "300", "--fill", "0.4",
                 "--sync-delay", "-2e-9", "--dead", "0.03", "--quiet"]) == 0
    out, png = tmp_path / "fixed.h5", tmp_path / "residuals.png"
    assert main(["calibrate", str(stack_path), "--out", str(out), "--png", str(png),
                 "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "delay -2000" in text and "8 dead" in text and f"wrote {out}" in text
    fixed, flawed = read_stack(str(out)), read_stack(str(stack_path))
    assert fixed.t0 == pytest.approx(flawed.t0 + 2e-9, abs=5e-12)
    assert bad_detector_mask(fixed).sum() == 8 and png.stat().st_size > 10_000
    # every reconstruction command takes the flag; a bad value is refused by the parser
    assert main(["carve", str(out), "--out", str(tmp_path / "m.ply"), "--resolution", "24",
                 "--calibrate", "none", "--quiet"]) == 0
    assert "calibration: none" in capsys.readouterr().out
    with pytest.raises(SystemExit) as err:
        main(["calibrate", str(stack_path), "--out", str(out), "--calibrate", "spots"])
    assert err.value.code == 2
    assert main(["calibrate", str(stack_path), "--out", str(tmp_path / "x.txt")]) == 2


@pytest.mark.parametrize("field, value", [("bin_width", 3e-12), ("bin_width", 1e-8),
                                          ("irf_fwhm", 1e-8)])
def test_timing_fields_at_their_limits_give_an_estimate_or_nothing(tmp_path, field, value):
    """A stack whose bins or response span the whole window (or whose pulses fall off
    its end once the bins shrink): the calibration returns, with finite estimates where
    it applies any, and never reads or writes outside the histogram (a kernel that
    did crashed the process)."""
    import dataclasses
    stack, _ = _stack(tmp_path, "capsule", (8, 6), lasers=(3, 2))
    odd = dataclasses.replace(stack, **{field: value})
    cal = calibrate_stack(odd)
    assert np.isfinite(cal.delay) or not cal.applied
    assert set(cal.applied) <= {"delay", "offsets", "spots"}


def test_the_summary_says_unknown_where_no_uncertainty_is_finite(tmp_path):
    """Spots placed from whole transients may carry no finite uncertainty, and so may
    every detector offset: the summary's lines say so, and give the moves and medians
    where there are numbers."""
    from dataclasses import replace

    from shadowcarve.calibration import summary_lines
    stack, _ = _stack(tmp_path, "torus", (24, 16), None, measurements=4)
    cal = calibrate_stack(stack)
    L, S = stack.geometry.n_spots, stack.geometry.n_detectors
    moved = cal.written_laser_points + np.array([0.003, 0.0, 0.004])     # 5 mm each
    blind = replace(cal, estimated=("delay", "offsets", "spots"), laser_points=moved,
                    spot_sigma=np.full(L, np.nan),
                    detector_offsets_sigma=np.full(S, np.nan))
    text = "\n".join(summary_lines(blind))
    assert "spot positions: moved rms 5.0 mm, largest 5.0 mm, median uncertainty " \
           "unknown" in text
    assert "detector offsets: none with a finite uncertainty" in text
    sigma = np.linspace(1e-3, 3e-3, L)
    text = "\n".join(summary_lines(replace(blind, spot_sigma=sigma, delay_sigma=2.14e-14)))
    assert f"median uncertainty {np.median(sigma) * 1e3:.2f} mm" in text
    assert "+- 0.021 ps" in text                 # a small uncertainty keeps its digits


def test_the_response_measured_from_a_survey_holds_its_tail(tmp_path, capsys):
    """A capture with one spot per measurement rendered with a SPAD response whose tail
    the stack does not hold (only its FWHM): ``calibrate --irf-out`` writes the response
    measured from its clear pulses, whose mass more than 3 sigma past the peak is the
    rendering response's to 5 % and whose FWHM is its to a bin; a Gaussian capture's
    holds under 0.5 % there; with several spots on at once the flag is refused before
    anything is written."""
    from shadowcarve.cli import main
    from shadowcarve.io import read_irf
    base = ["--scene", "sphere", "--laser-grid", "4", "3", "--detector-grid", "16", "12",
            "--photons", "300", "--quiet"]
    truth, sigma = Response.spad(128e-12, 8e-12, 0.3, 3e-10), 128e-12 / 2.3548

    def late_and_fwhm(r):
        t = r.t_first + (np.arange(r.samples.size) + 0.5) * r.bin_width
        half = t[r.samples >= 0.5 * r.samples.max()]
        return (float(r.samples[t > t[np.argmax(r.samples)] + 3 * sigma].sum()),
                half[-1] - half[0] + r.bin_width)
    measured = {}
    for name, extra in (("tail", ["--irf-tail", "0.3", "3e-10", "--hide-irf"]),
                        ("gauss", [])):
        assert main(["synth", "--out", str(tmp_path / f"{name}.npz")] + base + extra) == 0
        assert main(["calibrate", str(tmp_path / f"{name}.npz"), "--out",
                     str(tmp_path / f"{name}_cal.npz"), "--irf-out",
                     str(tmp_path / f"{name}_irf.npz"), "--quiet"]) == 0
        assert "the instrument response measured from" in capsys.readouterr().out
        measured[name] = late_and_fwhm(read_irf(tmp_path / f"{name}_irf.npz"))
    late, fwhm = late_and_fwhm(truth)
    assert measured["tail"][0] == pytest.approx(late, rel=0.05)
    assert abs(measured["tail"][1] - fwhm) <= 8e-12 and measured["gauss"][0] < 0.005
    assert main(["synth", "--out", str(tmp_path / "k2.npz"), "--measurements", "2"] + base) == 0
    capsys.readouterr()
    assert main(["calibrate", str(tmp_path / "k2.npz"), "--out", str(tmp_path / "k2c.npz"),
                 "--irf-out", str(tmp_path / "k2_irf.npz"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--irf-out" in err and "one spot" in err
    assert not (tmp_path / "k2c.npz").exists() and not (tmp_path / "k2_irf.npz").exists()
