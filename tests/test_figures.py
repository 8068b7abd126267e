import numpy as np
import pytest
import trimesh

from shadowcarve.errors import InputError
from shadowcarve.figures import (decimate, face_shading, mesh_figure, stack_figure,
                                 view, volume_figure)


def _image(path):
    import matplotlib.image as mpimg
    return mpimg.imread(str(path))[..., :3]


def _n_colours(rgb):
    return len(np.unique((rgb * 255).astype(np.uint8).reshape(-1, 3), axis=0))


def test_decimate_keeps_small_meshes_and_simplifies_big_ones():
    big = trimesh.creation.icosphere(subdivisions=5)          # 20480 faces
    small = decimate(big, 2000)
    assert 1000 <= len(small.faces) <= 2000
    # the shape stays: vertices still on the unit sphere, within a few percent
    assert np.allclose(np.linalg.norm(small.vertices, axis=1), 1.0, atol=0.03)
    assert decimate(small, 2000) is small
    with pytest.raises(InputError, match="max_faces"):
        decimate(big, 2)


def test_decimate_clusters_big_meshes_first_and_keeps_their_shape():
    # 81920 faces: vertex clustering to about CLUSTER_FACTOR x 2000, then quadric
    big = trimesh.creation.icosphere(subdivisions=6)
    small = decimate(big, 2000)
    assert 1000 <= len(small.faces) <= 2000 and small.is_watertight
    assert np.allclose(np.linalg.norm(small.vertices, axis=1), 1.0, atol=0.01)
    # a rod about as thin as the clustering's cubes: its extents move by less than the
    # decimated mesh's own edge length
    rod = trimesh.creation.cylinder(radius=0.01, height=1.0, sections=64)
    rod = rod.subdivide_to_size(0.01)
    small = decimate(rod, 300)
    assert len(small.faces) <= 300
    assert np.all(np.abs(small.extents - rod.extents) < small.edges_unique_length.mean())


def test_face_shading_is_lambert_and_faces_the_viewer():
    tri = np.array([[[0, 0, 0], [1, 0, 0], [0, 1, 0]]], dtype=float)   # normal +z
    assert face_shading(tri, [0, 0, 2])[0] == pytest.approx(1.0)
    assert face_shading(tri, [1, 0, 0])[0] == pytest.approx(0.0)
    assert face_shading(tri, [0, 0, -1])[0] == pytest.approx(1.0)     # two-sided
    # seen from below, the face is lit from below and dark from above
    assert face_shading(tri, [0, 0, -1], eye=[0, 0, -1])[0] == pytest.approx(1.0)
    assert face_shading(tri, [0, 0, 1], eye=[0, 0, -1])[0] == pytest.approx(0.0)
    assert face_shading(np.zeros((1, 3, 3)), [0, 0, 1])[0] == 0.0      # degenerate
    with pytest.raises(InputError, match="light"):
        face_shading(tri, [0, 0, 0])
    with pytest.raises(InputError, match="triangles"):
        face_shading(tri[0], [0, 0, 1])


def test_mesh_figure_draws_shaded_meshes_from_two_views(tmp_path, sphere_mesh):
    path = tmp_path / "m.png"
    big = trimesh.creation.icosphere(subdivisions=5, radius=0.1)
    assert mesh_figure({"truth": sphere_mesh, "big": big, "none": None}, str(path),
                       max_faces=3000) == str(path)
    rgb = _image(path)
    assert rgb.shape[1] > rgb.shape[0]                     # three columns, two rows
    # shading: many distinct tones, not one flat colour per mesh
    assert _n_colours(rgb) > 200
    with pytest.raises(InputError, match="meshes"):
        mesh_figure({}, str(tmp_path / "x.png"))


def test_volume_figure(tmp_path):
    truth = np.zeros((8, 9, 10), bool)
    truth[2:6, 3:6, 3:8] = True
    vols = {"a": truth.copy(), "b": np.ones_like(truth)}
    path = tmp_path / "v.png"
    volume_figure(vols, truth, [-0.4] * 3, [0.4] * 3, str(path), hull=truth)
    rgb = _image(path)
    assert rgb.shape[0] > 0.8 * rgb.shape[1]               # three rows of three
    with pytest.raises(InputError, match="volumes"):
        volume_figure({"a": truth[:4]}, truth, [0] * 3, [1] * 3, str(tmp_path / "x.png"))


def test_stack_figure_and_view(tmp_path, noiseless_stack_path, sphere_mesh):
    from shadowcarve import read_stack
    path = tmp_path / "s.png"
    with read_stack(noiseless_stack_path) as stack:
        stack_figure(stack, str(path))
    assert _n_colours(_image(path)) > 100
    out = tmp_path / "v.png"
    assert view(str(noiseless_stack_path), str(out)) == str(out) and out.stat().st_size
    mesh_path = tmp_path / "sphere.obj"
    sphere_mesh.export(mesh_path)
    out = tmp_path / "mesh.png"
    view(str(mesh_path), str(out))
    assert out.stat().st_size > 10_000
    with pytest.raises(InputError, match="png"):
        view(str(mesh_path), str(tmp_path / "mesh.jpg"))
    with pytest.raises(InputError, match="no such file"):
        view(str(tmp_path / "none.ply"), str(out))
    (tmp_path / "bad.ply").write_text("not a mesh")
    with pytest.raises(InputError, match="mesh"):
        view(str(tmp_path / "bad.ply"), str(out))
