"""The checks of a stack against its own geometry: the arrival offset they note (a sync
delay), with a Gaussian or a tailed response, and where the self-calibration reports it."""

import pytest
import trimesh

from data_synth import Flaws, TwoWallSetup, place_in_volume, synthesize
from shadowcarve.consistency import arrival_agreement, check_consistency
from shadowcarve.io import read_stack
from shadowcarve.pipeline import reconstruct
from shadowcarve.response import Response

DELAY = 200e-12


def _delayed(folder, response=None, record_response=True):
    g = TwoWallSetup(laser_grid=(6, 4), detector_grid=(24, 16)).geometry()
    mesh = place_in_volume(trimesh.creation.capsule(height=0.5, radius=0.18),
                           g.volume_min, g.volume_max)
    path = str(folder / "delayed.npz")
    synthesize(mesh, g, path, photons=300.0, dark=0.002, seed=4, progress=False,
               flaws=Flaws(sync_delay=DELAY), response=response,
               record_response=record_response)
    return path


@pytest.mark.parametrize("response", [None, Response.spad(128e-12, 8e-12, 0.3, 500e-12)])
def test_the_arrival_offset_is_the_sync_delay_within_a_bin(tmp_path, response):
    """The counts' centroid about each pulse's brightest bin, less the response's own
    centroid there: the synthesised delay within a bin (8 ps), with a SPAD's 500 ps tail
    too (the whole transient's centroid would be 140 ps later: the tail and the dark
    counts of the window's far end)."""
    with read_stack(_delayed(tmp_path, response)) as stack:
        agree = arrival_agreement(stack)
    assert agree["correlation"] > 0.99
    assert abs(agree["offset_s"] - DELAY) < 8e-12


def test_the_note_gives_way_to_the_calibration_s_delay(tmp_path):
    """Where the self-calibration fits the delay to the pulses, its summary reports it
    and no note repeats the counts' estimate; without calibration the note says it."""
    path = _delayed(tmp_path, Response.spad(128e-12, 8e-12, 0.3, 500e-12))
    with read_stack(path) as stack:
        note = [n for n in check_consistency(stack) if "pulses arrive" in n]
        assert len(note) == 1
        assert abs(int(note[0].split("arrive ")[1].split(" ps")[0]) - 200) <= 8
        rec = reconstruct(stack, resolution=24, progress=False)
        assert "delay" in rec.calibration.applied
        assert abs(rec.calibration.delay - DELAY) < 10e-12
        assert not [n for n in rec.notes if "pulses arrive" in n]
        raw = reconstruct(stack, resolution=24, progress=False, calibrate="none")
        assert [n for n in raw.notes if "pulses arrive" in n]


@pytest.mark.parametrize("fwhm, noted", [(128e-12, False), (200e-12, False),
                                         (400e-12, True), (40e-12, True)])
def test_a_response_far_from_the_stacks_fwhm_is_noted(tmp_path, fwhm, noted):
    """A stack whose irf_fwhm is 128 ps given measured Gaussians of other widths: noted
    beyond a factor 2 either way, with the response's FWHM (within two samples of the
    Gaussian's) and the ratio; a SPAD response of the stack's FWHM with a 300 ps tail
    holding 30 % of the light is not noted (its core is the FWHM's)."""
    from shadowcarve.consistency import check_response
    with read_stack(_delayed(tmp_path)) as stack:
        assert stack.irf_fwhm == pytest.approx(128e-12)
        notes = check_response(stack.with_response(Response.gaussian(fwhm, 1e-12)))
        assert bool(notes) == noted
        if noted:
            said = float(notes[0].split("FWHM (")[1].split(" ps")[0])
            assert said == pytest.approx(fwhm * 1e12, abs=2.0)     # two samples of 1 ps
            assert float(notes[0].split(") is ")[1].split(" times")[0]) == \
                pytest.approx(fwhm / 128e-12, rel=0.06)
        assert check_response(stack.with_response(
            Response.spad(128e-12, 8e-12, 0.3, 300e-12))) == []
        assert check_response(stack) == []
