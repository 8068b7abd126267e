import numpy as np
import pytest
import trimesh

from shadowcarve import InputError
from shadowcarve.mesh import EmptyVolumeError, volume_mesh, write_mesh
from shadowcarve.voxels import grid_for_volume


def test_sphere_mesh_is_watertight_in_world_coordinates():
    grid = grid_for_volume([-0.5, -0.5, -0.5], [0.5, 0.5, 0.5], 64)
    centre, radius = np.array([0.1, -0.05, 0.02]), 0.3
    occ = np.linalg.norm(grid.centers() - centre, axis=-1) < radius
    mesh = volume_mesh(occ, grid.origin, grid.voxel_size)
    assert mesh.is_watertight and mesh.volume > 0
    assert mesh.volume == pytest.approx(4 / 3 * np.pi * radius ** 3, rel=0.03)
    np.testing.assert_allclose(mesh.vertices.mean(axis=0), centre, atol=grid.voxel_size / 4)


def test_full_grid_closes_at_the_grid_boundary():
    grid = grid_for_volume([1.0, 2.0, 3.0], [1.4, 2.2, 3.1], 8)
    mesh = volume_mesh(np.ones(grid.shape, bool), grid.origin, grid.voxel_size)
    assert mesh.is_watertight
    np.testing.assert_allclose(mesh.bounds, [grid.origin, grid.upper], atol=1e-9)


def test_ambiguous_configurations_still_give_a_closed_surface():
    rng = np.random.default_rng(3)
    occ = rng.random((24, 24, 24)) < 0.35   # many touching diagonal voxels
    mesh = volume_mesh(occ, [0, 0, 0], 0.01)
    assert mesh.is_watertight


def test_empty_volume_raises():
    with pytest.raises(EmptyVolumeError):
        volume_mesh(np.zeros((4, 4, 4), bool), [0, 0, 0], 0.1)


@pytest.mark.parametrize("ext", [".ply", ".obj", ".stl", ".glb", ".off"])
def test_write_mesh_by_extension(tmp_path, ext):
    grid = grid_for_volume([0, 0, 0], [1, 1, 1], 12)
    occ = np.linalg.norm(grid.centers() - 0.5, axis=-1) < 0.3
    mesh = volume_mesh(occ, grid.origin, grid.voxel_size)
    path = tmp_path / ("m" + ext)
    write_mesh(mesh, path)
    back = trimesh.load(path, force="mesh")
    np.testing.assert_allclose(back.bounds, mesh.bounds, atol=1e-6)
    assert list(tmp_path.iterdir()) == [path]


def test_write_mesh_rejects_unknown_extensions(tmp_path):
    mesh = trimesh.creation.box()
    with pytest.raises(InputError, match="extension '.xyz'"):
        write_mesh(mesh, tmp_path / "m.xyz")
    with pytest.raises(InputError, match="does not exist"):
        write_mesh(mesh, tmp_path / "no" / "m.ply")
