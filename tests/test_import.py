"""``shadowcarve import`` and setup files: every bad setup is one line naming its key,
exit status 2 and no output; a good one gives the synthesiser's stack."""

import importlib.util
import json
import os
import shutil

import numpy as np
import ptufile
import pytest
import yaml

from conftest import assert_same_stack
from shadowcarve import read_stack
from shadowcarve.errors import InputError
from shadowcarve.io.files import live_temps
from shadowcarve.io.capture import import_capture
from shadowcarve.io.setupfile import read_setup
from test_hostile import assert_refused, run_cli

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SYNTH_EXTRA = ("import_info", "synth_alpha", "synth_photons", "synth_dark", "synth_seed")


def _setup_data(capture):
    with open(capture["setup"]) as fh:
        return yaml.safe_load(fh)


def _write(tmp_path, data, name="setup.yaml", data_folder=None):
    """``data`` as a setup file in ``tmp_path`` whose files are the capture's."""
    if data_folder is not None:
        data = dict(data, data=str(data_folder))
    path = tmp_path / name
    with open(path, "w") as fh:
        (json.dump if name.endswith(".json") else yaml.safe_dump)(data, fh)
    return str(path)


def _refused(capture, tmp_path, change, *words):
    """The capture's setup changed by ``change(data)`` is refused by the command line
    in one line holding ``words``, and nothing is written."""
    data = _setup_data(capture)
    change(data)
    setup = _write(tmp_path, data, data_folder=capture["folder"])
    out = tmp_path / "out.h5"
    line = assert_refused(["import", setup, "--out", out, "--quiet"], "setup.yaml", *words)
    assert not out.exists() and not live_temps()
    assert not [n for n in os.listdir(tmp_path) if n.startswith(".")]    # no temporaries
    return line


def test_the_command_writes_the_synthesised_stack(capture, tmp_path):
    out = tmp_path / "s.h5"
    status, stdout, err = run_cli(["import", capture["setup"], "--out", out, "--quiet"])
    assert status == 0, err
    assert "wrote" in stdout and "12 measurements" in stdout
    assert_same_stack(read_stack(str(out)), capture["stack"], ignore=SYNTH_EXTRA)
    status, stdout, _ = run_cli(["info", out])
    assert status == 0 and "import_info" in stdout


@pytest.mark.parametrize("key, value, words", [
    ("laser_origin", [300.0, -1500.0, 0.0], ("laser_origin[0]", "millimetres")),
    ("bin_width", 8, ("bin_width", "picoseconds")),
    ("irf_fwhm", 128, ("irf_fwhm", "picoseconds")),
    ("sync_delay", 100, ("sync_delay", "1e-10 s")),
    ("irf_fwhm", "128 ps", ("irf_fwhm", "SI units")),
])
def test_a_value_in_another_unit_is_refused_naming_the_key(capture, tmp_path, key, value,
                                                           words):
    _refused(capture, tmp_path, lambda d: d.update({key: value}), *words)


def test_a_bin_width_in_picoseconds_on_the_command_line_is_refused(capture, tmp_path):
    assert_refused(["import", capture["setup"], "--out", tmp_path / "o.h5", "--bin-width",
                    "16"], "--bin-width", "picoseconds")
    assert not (tmp_path / "o.h5").exists()


def test_a_detector_corner_in_millimetres_is_refused(capture, tmp_path):
    def change(d):
        d["detector_points"] = {"shape": [16, 12], "corner_00": [-600, -500, -350],
                                "corner_10": [-600, 500, -350], "corner_01": [-600, -500, 350]}
    _refused(capture, tmp_path, change, "detector_points.corner_00[0]", "millimetres")


def test_a_missing_spot_is_refused(capture, tmp_path):
    _refused(capture, tmp_path, lambda d: d["measurements"].pop(),
             "measurements", "spot(s) [11] on in no measurement")

    def defaults(d):
        for m in d["measurements"]:
            del m["spots"]
        d["measurements"].pop()
    _refused(capture, tmp_path, defaults, "measurements", "found 11 for 12")


def test_a_file_that_is_not_there_or_not_a_file_is_refused(capture, tmp_path):
    _refused(capture, tmp_path, lambda d: d["measurements"][3].update(file="gone.ptu"),
             "measurements[3].file", "no such file")
    os.mkdir(tmp_path / "folder.ptu")
    _refused(capture, tmp_path, lambda d: d["measurements"][3].update(
        file=str(tmp_path / "folder.ptu")), "measurements[3].file", "relative")


def test_paths_out_of_the_data_folder_are_refused(capture, tmp_path):
    outside = tmp_path / "outside"
    outside.mkdir()
    shutil.copy(os.path.join(capture["folder"], "meas000.ptu"), outside / "x.ptu")
    data_folder = tmp_path / "data"
    shutil.copytree(capture["folder"], data_folder)
    os.symlink(outside / "x.ptu", data_folder / "link.ptu")
    for name in ("../outside/x.ptu", "link.ptu"):
        data = dict(_setup_data(capture), data="data")
        data["measurements"][0]["file"] = name
        line = assert_refused(["import", _write(tmp_path, data), "--out",
                               tmp_path / "o.h5"], "measurements[0].file")
        assert "out of the data folder" in line


def test_a_frame_count_that_does_not_match_the_spots_is_refused(tmp_path):
    """A file of three frames: `frame: each` needs three spot lists; frame 3 is none;
    each frame is its own measurement (frame f has f + 1 photons per pixel in bin f)."""
    h = np.zeros((3, 2, 2, 1, 8), np.uint16)
    for f in range(3):
        h[f, ..., f] = f + 1
    ptufile.imwrite(str(tmp_path / "f.ptu"), h, global_resolution=8 * 8e-12,
                    tcspc_resolution=8e-12, pixel_time=1e-6)
    data = {"format": "shadowcarve.setup/1", "laser_origin": [0.3, -1.5, 0],
            "camera_origin": [-0.3, -1.5, 0], "irf_fwhm": 1.28e-10,
            "laser_points": [[0.6, -0.1, 0], [0.6, 0.1, 0], [0.6, 0.0, 0.1]],
            "detector_points": {"shape": [2, 2], "corner_00": [-0.6, -0.1, -0.1],
                                "corner_10": [-0.6, 0.1, -0.1],
                                "corner_01": [-0.6, -0.1, 0.1]},
            "measurements": [{"file": "f.ptu", "frame": "each", "spots": [[0], [1]]}]}
    assert_refused(["import", _write(tmp_path, data), "--out", tmp_path / "o.h5"],
                   "measurements[0].spots", "2 spot lists for the 3 complete frames")
    data["measurements"] = [{"file": "f.ptu", "frame": 3, "spots": [0, 1, 2]}]
    assert_refused(["import", _write(tmp_path, data), "--out", tmp_path / "o.h5"],
                   "measurements[0].frame", "frame 3")
    data["measurements"] = [{"file": "f.ptu", "frame": "each"}]        # default spots
    status, _, err = run_cli(["import", _write(tmp_path, data), "--out",
                              tmp_path / "o.npz", "--quiet"])
    assert status == 0, err
    stack = read_stack(str(tmp_path / "o.npz"))
    np.testing.assert_array_equal(stack.patterns, np.eye(3))
    for f in range(3):
        want = np.zeros((4, 8), np.uint16)
        want[:, f] = f + 1
        np.testing.assert_array_equal(stack.measurement(f), want)
    data["measurements"] = [{"file": "f.ptu", "frame": 1, "spots": [0, 1, 2]},
                            {"file": "f.ptu", "spots": [0]}]               # frame 1; all
    import_capture(_write(tmp_path, data), str(tmp_path / "p.npz"))
    stack = read_stack(str(tmp_path / "p.npz"))
    assert stack.measurement(0)[:, 1].tolist() == [2] * 4
    assert int(stack.measurement(0).sum()) == 8
    assert stack.measurement(1)[:, :3].tolist() == [[1, 2, 3]] * 4


@pytest.mark.parametrize("change, words", [
    (lambda d: d.update(lasr_origin=[0, 0, 0]), ("lasr_origin", "unknown key")),
    (lambda d: d.pop("irf_fwhm"), ("irf_fwhm", "missing")),
    (lambda d: d.update(format="shadowcarve.setup/9"), ("format",)),
    (lambda d: d["measurements"][0].update(spots=[12]), ("measurements[0].spots[0]",
                                                          "0-11")),
    (lambda d: d["measurements"][0].update(detector=3), ("measurements[0].detector",
                                                          "point measurements")),
    (lambda d: d.update(bad_detectors=[500]), ("bad_detectors[0]", "0-191")),
    (lambda d: d.update(window=[2e-8, 1e-8]), ("window", "start < stop")),
    (lambda d: d.update(window=[1e-6, 2e-6]), ("window", "holds none")),
    (lambda d: d["detector_points"].update(shape=[12, 16]), ("detector_points.shape",
                                                             "12 lines x 16 pixels")),
])
def test_bad_setups_are_refused_naming_the_key(capture, tmp_path, change, words):
    _refused(capture, tmp_path, change, *words)


def test_an_uneven_grid_and_yaml_aliases_are_refused(capture, tmp_path):
    def skew(d):
        pts = np.array(d["detector_points"]["points"]).reshape(16, 12, 3)
        d["detector_points"] = {"shape": [16, 12], "corner_00": pts[0, 0].tolist(),
                                "corner_10": pts[-1, 0].tolist(),
                                "corner_01": pts[0, -1].tolist(),
                                "corner_11": (pts[-1, -1] + [0, 0, 0.02]).tolist()}
    _refused(capture, tmp_path, skew, "detector_points.corner_11", "parallelogram")
    text = open(capture["setup"]).read().replace("laser_origin:", "x: &o [0, 0, 0]\n"
                                                 "laser_origin:", 1)
    path = tmp_path / "alias.yaml"
    path.write_text(text + "camera_origin_2: *o\n")
    assert_refused(["import", path, "--out", tmp_path / "o.h5"], "aliases")


def test_corners_give_the_synthesiser_s_grid_and_json_reads_the_same(capture, tmp_path):
    from data_synth.ptu import capture_setup
    stack = capture["stack"]
    files = [m["file"] for m in _setup_data(capture)["measurements"]]
    data = capture_setup(stack, files, corners=True)
    setup = read_setup(_write(tmp_path, data, "s.json", capture["folder"]))
    np.testing.assert_allclose(setup.geometry.detector_points,
                               stack.geometry.detector_points, atol=1e-12, rtol=0)
    assert setup.geometry.detector_grid == stack.geometry.detector_grid
    np.testing.assert_array_equal(setup.geometry.detector_normals,
                                  stack.geometry.detector_normals)


def test_bad_detectors_are_stored_as_a_mask(capture, tmp_path):
    data = dict(_setup_data(capture), bad_detectors=[3, 7, 3])
    import_capture(_write(tmp_path, data, data_folder=capture["folder"]),
                   str(tmp_path / "s.npz"))
    mask = read_stack(str(tmp_path / "s.npz")).extra["bad_detectors"]
    assert mask.dtype == bool and mask.shape == (192,)
    assert np.flatnonzero(mask).tolist() == [3, 7]


def _one_image_setup(tmp_path, h):
    """A 2 x 2 image file of histograms ``h`` (T, Y, X, C, H) and its setup data."""
    ptufile.imwrite(str(tmp_path / "c.ptu"), h, global_resolution=16 * 8e-12,
                    tcspc_resolution=8e-12, pixel_time=1e-6)
    return {"format": "shadowcarve.setup/1", "laser_origin": [0.3, -1.5, 0],
            "camera_origin": [-0.3, -1.5, 0], "irf_fwhm": 1.28e-10,
            "laser_points": [[0.6, 0.0, 0.0]],
            "detector_points": {"shape": [2, 2], "corner_00": [-0.6, -0.1, -0.1],
                                "corner_10": [-0.6, 0.1, -0.1],
                                "corner_01": [-0.6, -0.1, 0.1]},
            "measurements": [{"file": "c.ptu"}]}


def test_the_spad_channel_must_be_named_when_several_have_photons(tmp_path):
    rng = np.random.default_rng(6)
    h = rng.poisson(1.0, size=(1, 2, 2, 2, 16)).astype(np.uint16)
    data = _one_image_setup(tmp_path, h)
    assert_refused(["import", _write(tmp_path, data), "--out", tmp_path / "o.h5"],
                   "setup.yaml: channel", "[0, 1]")
    import_capture(_write(tmp_path, dict(data, channel=1)), str(tmp_path / "o.npz"))
    counts = read_stack(str(tmp_path / "o.npz")).measurement(0)
    for iu in range(2):
        for iv in range(2):                       # pixel (line iv, column iu)
            np.testing.assert_array_equal(counts[iu * 2 + iv], h[0, iv, iu, 1])


def test_the_channel_found_at_the_start_of_the_file_is_checked_in_all_of_it(tmp_path,
                                                                          monkeypatch):
    """The channel is chosen from the first records (here 6): a second channel's photons
    after them are still refused; where the first records hold no photon, the whole file
    chooses."""
    import shadowcarve.io.capture as capture
    from shadowcarve.io.capture import plan_import
    monkeypatch.setattr(capture, "CHANNEL_SCAN", 6)
    h = np.zeros((1, 2, 2, 2, 16), np.uint16)
    h[0, 0, 0, 0, 3] = 8                        # line 0: channel 0 only
    h[0, 1, 1, 1, 5] = 2                        # line 1: channel 1 too
    data = _one_image_setup(tmp_path, h)
    with pytest.raises(InputError, match=r"channel: .*2 photons in channels other than 0"):
        import_capture(_write(tmp_path, data), str(tmp_path / "o.npz"))
    assert not (tmp_path / "o.npz").exists()
    h[0, 0, 0, 0, 3] = 0                        # nothing at the start: channel 1 alone
    data = _one_image_setup(tmp_path, h)
    assert plan_import(_write(tmp_path, data)).channel == 1
    import_capture(_write(tmp_path, data), str(tmp_path / "o.npz"))
    assert read_stack(str(tmp_path / "o.npz")).measurement(0)[1 * 2 + 1, 5] == 2


def test_outputs_that_are_inputs_are_refused(capture, tmp_path):
    first = os.path.join(capture["folder"], "meas000.ptu")
    before = open(first, "rb").read()
    os.symlink(first, tmp_path / "out.h5")                # an output that is an input
    with pytest.raises(InputError, match="input of the import") as err:
        import_capture(capture["setup"], str(tmp_path / "out.h5"))
    assert err.value.param == "out"
    assert_refused(["import", capture["setup"], "--out", tmp_path / "out.h5"], "--out")
    assert open(first, "rb").read() == before


def test_the_ptu_example_runs_and_round_trips(tmp_path):
    spec = importlib.util.spec_from_file_location(
        "ptu_capture", os.path.join(ROOT, "examples", "ptu_capture.py"))
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    scores = example.main(str(tmp_path), resolution=64, quiet=True)
    assert scores["chamfer_l1"] < 0.02                      # the torus, within 2 cm


def test_the_setup_examples_of_the_capture_guide_read(tmp_path):
    """The YAML blocks of docs/capture.md are valid setup files (their files made empty)."""
    import re
    text = open(os.path.join(ROOT, "docs", "capture.md")).read()
    blocks = re.findall(r"```yaml\n(.*?)```", text, re.S)
    assert len(blocks) == 2
    for i, block in enumerate(blocks):
        data = yaml.safe_load(block)
        if "format" not in data:                          # the point-mode fragment
            data = dict(yaml.safe_load(blocks[0]), data=".", **data)
            data.pop("image_x"), data.pop("bad_detectors")
        folder = tmp_path / str(i) / data.get("data", ".")
        folder.mkdir(parents=True)
        for m in data["measurements"]:
            (folder / m["file"]).touch()
        path = tmp_path / str(i) / "setup.yaml"
        path.write_text(yaml.safe_dump(data))
        setup = read_setup(str(path))
        assert len(setup.measurements) == len(data["measurements"])


def test_a_wrong_sync_delay_is_told_by_how_much(capture, tmp_path):
    """The guide's recipe: a setup 300 ps off in sync_delay gives a stack whose pulses
    arrive 300 ps from the geometry's prediction, and the consistency note says so."""
    from shadowcarve.consistency import check_consistency
    data = dict(_setup_data(capture), sync_delay=-3e-10)
    data.pop("window")
    import_capture(_write(tmp_path, data, data_folder=capture["folder"]),
                   str(tmp_path / "off.h5"))
    notes = check_consistency(read_stack(str(tmp_path / "off.h5")))
    offset = [int(n.split("arrive ")[1].split(" ps")[0]) for n in notes if "arrive" in n]
    assert len(offset) == 1 and abs(offset[0] - 300) <= 8          # within one bin
    data["sync_delay"] = -3e-10 + offset[0] * 1e-12
    import_capture(_write(tmp_path, data, data_folder=capture["folder"]),
                   str(tmp_path / "on.h5"))
    assert not [n for n in check_consistency(read_stack(str(tmp_path / "on.h5")))
                if "arrive" in n]
