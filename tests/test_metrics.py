import numpy as np
import pytest
import trimesh

from shadowcarve import InputError
from shadowcarve.metrics import (mesh_occupancy, sample_surface, surface_metrics,
                                 volume_metrics)


def _sphere(r, subdivisions=5):
    return trimesh.creation.icosphere(subdivisions=subdivisions, radius=r)


def test_concentric_spheres_chamfer_is_the_radius_difference():
    m = surface_metrics(_sphere(0.35), _sphere(0.30), n_samples=100_000)
    assert m["accuracy"] == pytest.approx(0.05, rel=0.01)
    assert m["completeness"] == pytest.approx(0.05, rel=0.01)
    assert m["chamfer_l1"] == pytest.approx(0.05, rel=0.01)
    assert m["hausdorff"] == pytest.approx(0.05, rel=0.05)
    assert m["fscore@10mm"] == 0.0 and m["fscore@20mm"] == 0.0
    assert surface_metrics(_sphere(0.35), _sphere(0.3), 20_000,
                           taus=(0.06,))["fscore@60mm"] == 1.0


def test_metrics_equal_a_brute_force_computation():
    a = trimesh.creation.box(extents=(0.3, 0.2, 0.1))
    b = _sphere(0.12, 3).apply_translation([0.02, 0.0, 0.01])
    n = 1500
    m = surface_metrics(a, b, n_samples=n, taus=(0.01, 0.03), seed=4)
    pa, pb = sample_surface(a, n, 4), sample_surface(b, n, 5)
    dist = np.linalg.norm(pa[:, None, :] - pb[None, :, :], axis=2)    # all pairs
    d_ab, d_ba = dist.min(axis=1), dist.min(axis=0)
    assert m["accuracy"] == pytest.approx(d_ab.mean(), rel=1e-12)
    assert m["completeness"] == pytest.approx(d_ba.mean(), rel=1e-12)
    assert m["hausdorff"] == pytest.approx(max(d_ab.max(), d_ba.max()), rel=1e-12)
    p, r = np.mean(d_ab <= 0.03), np.mean(d_ba <= 0.03)
    assert m["fscore@30mm"] == pytest.approx(2 * p * r / (p + r), rel=1e-12)


def test_samples_are_uniform_on_the_surface():
    box = trimesh.creation.box(extents=(2.0, 1.0, 1.0))
    pts = sample_surface(box, 60_000, seed=1)
    # the two 1 x 1 end faces (x = +-1) hold 2 / 10 of the area
    assert np.mean(np.abs(np.abs(pts[:, 0]) - 1.0) < 1e-9) == pytest.approx(0.2, abs=0.01)


def test_degenerate_meshes_are_rejected():
    flat = trimesh.Trimesh(vertices=[[0, 0, 0], [1, 0, 0], [2, 0, 0]], faces=[[0, 1, 2]],
                           process=False)
    with pytest.raises(InputError, match="area > 0"):
        surface_metrics(flat, _sphere(1.0), 100)
    empty = trimesh.Trimesh(vertices=np.zeros((0, 3)), faces=np.zeros((0, 3), int))
    with pytest.raises(InputError, match="triangles"):
        surface_metrics(empty, _sphere(1.0), 100)


def test_volume_metrics_and_occupancy():
    truth = np.zeros((4, 4, 4), bool)
    truth[1:3, 1:3, 1:3] = True                      # 8 voxels
    rec = np.zeros_like(truth)
    rec[1:3, 1:3, 1:4] = True                        # 12 voxels, 8 shared
    m = volume_metrics(rec, truth)
    assert m == {"iou": 8 / 12, "precision": 8 / 12, "recall": 1.0}
    assert volume_metrics(np.zeros_like(truth), np.zeros_like(truth))["iou"] == 1.0
    pts = np.array([[0, 0, 0], [0.29, 0, 0], [0.31, 0, 0], [0, 0, -0.5]])
    np.testing.assert_array_equal(mesh_occupancy(_sphere(0.3), pts),
                                  [True, True, False, False])


def test_grid_occupancy_and_inside_voxels_of_a_box():
    from shadowcarve.metrics import grid_occupancy, inside_voxels
    from shadowcarve.voxels import grid_for_volume
    grid = grid_for_volume([-0.5, -0.5, -0.5], [0.5, 0.5, 0.5], 10)   # 0.1 m voxels
    box = trimesh.creation.box(extents=(0.52, 0.52, 0.52))            # [-0.26, 0.26]^3
    assert grid_occupancy(box, grid).sum() == 6 ** 3      # centres +-0.05, +-0.15, +-0.25
    full = inside_voxels(box, grid)
    assert full.sum() == 4 ** 3                            # cubes within [-0.2, 0.2]
    assert full[3:7, 3:7, 3:7].all()
