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
