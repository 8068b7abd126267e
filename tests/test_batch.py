"""Many stacks in one command: each mesh as the one-stack command writes it, whatever
the scheduler; bad input refused before any work, a failed stack reported."""

import json
import shutil

import numpy as np
import pytest
import trimesh

from data_synth import place_in_volume, synthesize
from shadowcarve.batch import batch_outputs, reconstruct_files
from shadowcarve.cli import main
from shadowcarve.errors import InputError
from shadowcarve.pipeline import reconstruct_file


@pytest.fixture(scope="module")
def two_stacks(tmp_path_factory, small_geometry):
    folder = tmp_path_factory.mktemp("batch")
    g = small_geometry
    paths = []
    for name, mesh in (("capsule", trimesh.creation.capsule(height=0.4, radius=0.15)),
                       ("box", trimesh.creation.box((0.4, 0.3, 0.25)))):
        path = folder / f"{name}.h5"
        synthesize(place_in_volume(mesh, g.volume_min, g.volume_max, fill=0.5), g,
                   str(path), photons=300.0, dark=0.002, seed=2, progress=False,
                   compression="lz4")
        paths.append(str(path))
    return paths


@pytest.mark.parametrize("scheduler", ["sync", "threads"])
def test_each_mesh_is_what_one_stack_gives(tmp_path, two_stacks, scheduler):
    rows = reconstruct_files(two_stacks, tmp_path, resolution=32, scheduler=scheduler,
                             progress=False)
    assert [r["error"] for r in rows] == [None, None]
    for path, row in zip(two_stacks, rows):
        alone = reconstruct_file(path, resolution=32, progress=False).mesh
        got = trimesh.load(row["mesh"], process=False)
        assert got.vertices.shape == alone.vertices.shape
        np.testing.assert_allclose(got.vertices, alone.vertices, atol=1e-6)
    listed = json.loads((tmp_path / "carve.json").read_text())
    assert [r["stack"] for r in listed["stacks"]] == two_stacks


def test_the_outputs_are_checked_before_any_work(tmp_path, two_stacks):
    with pytest.raises(InputError, match="existing folder"):
        batch_outputs(two_stacks, tmp_path / "missing")
    twin = tmp_path / "other"
    twin.mkdir()
    shutil.copy(two_stacks[0], twin / "capsule.h5")
    with pytest.raises(InputError, match="would both write"):
        batch_outputs([two_stacks[0], str(twin / "capsule.h5")], tmp_path)
    with pytest.raises(InputError, match="given twice"):
        batch_outputs([two_stacks[0], two_stacks[0]], tmp_path)


def test_the_command_reports_each_stack_and_a_failed_one(tmp_path, two_stacks, capsys):
    broken = tmp_path / "broken.h5"
    broken.write_bytes(b"not an HDF5 file")
    out = tmp_path / "meshes"
    out.mkdir()
    code = main(["carve", two_stacks[0], str(broken), "-o", str(out), "--resolution", "24",
                 "-q"])
    printed = capsys.readouterr().out
    assert code == 1                              # one stack gave nothing
    assert f"wrote {out / 'capsule.ply'}" in printed and "broken.h5: " in printed
    assert (out / "capsule.ply").exists() and not (out / "broken.ply").exists()
    assert main(["carve", *two_stacks, "-o", str(out), "--evidence", "e.npz", "-q"]) == 2
    assert "--evidence" in capsys.readouterr().err
