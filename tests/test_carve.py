import numpy as np
import pytest

from conftest import segment_in_boxes
from data_synth import TwoWallSetup, mannequin, place_in_volume, synthesize
from shadowcarve import InputError, read_stack
from shadowcarve.carve import (carve, carve_stack, count_ray_evidence, to_open3d,
                               write_evidence, write_voxel_grid)
from shadowcarve.gating import ShadowRays
from shadowcarve.metrics import grid_occupancy, inside_voxels
from shadowcarve.voxels import grid_for_volume


def rays_from_visibility(geometry, visibility, evidence=50.0):
    return ShadowRays.from_visibility(geometry, visibility, evidence)


def brute_force_hull(starts, ends, lit, grid, lit_radius=0.5):
    """Independent reference of the documented rule, pair by pair with NumPy."""
    h = grid.voxel_size
    c = grid.centers().reshape(-1, 3)
    lo, hi = c - h / 2, c + h / 2
    carved = np.zeros(len(c), bool)
    shadowed = np.zeros(len(c), bool)
    for a, b, is_lit in zip(starts, ends, lit):
        d = b - a
        enter, leave = segment_in_boxes(a, d, lo, hi)
        crossed = (leave - enter) * np.linalg.norm(d) > 1e-9
        if is_lit:
            t = np.clip((c - a) @ d / (d @ d), 0, 1)
            dist = np.linalg.norm(a + t[:, None] * d - c, axis=1)
            carved |= crossed & (dist <= lit_radius * h)
        else:
            shadowed |= crossed
    return (shadowed & ~carved).reshape(grid.shape), (carved | shadowed).reshape(grid.shape)


def brute_force_thick(starts, ends, weight, grid, lit_radius, r0, r1):
    """Thick rays by the documented rule, every voxel centre against every segment:
    (n_voxels,) lit weights and shadowed-ray counts."""
    c = grid.centers().reshape(-1, 3)
    h = grid.voxel_size
    ref_lit = np.zeros(len(c))
    ref_shadow = np.zeros(len(c))
    for a, b, w in zip(starts, ends, weight):
        d = b - a
        t = np.clip((c - a) @ d / (d @ d), 0, 1)
        dist = np.linalg.norm(a + t[:, None] * d - c, axis=1)
        rad = r0 + (r1 - r0) * t
        if w > 0:
            ref_lit += w * (dist <= np.maximum(rad, lit_radius * h))
        else:
            cube, _ = brute_force_hull(a[None], b[None], [False], grid)
            ref_shadow += (dist <= rad) | cube.ravel()
    return ref_lit, ref_shadow


def test_exact_carving_is_the_brute_force_visual_hull(small_geometry, sphere_visibility):
    g = small_geometry
    grid = grid_for_volume(g.volume_min, g.volume_max, 14)
    rays = rays_from_visibility(g, sphere_visibility)
    result = carve(rays, grid, mode="exact")
    ll, ss = np.nonzero(np.ones_like(sphere_visibility))
    hull, observed = brute_force_hull(g.laser_points[ll], g.detector_points[ss],
                                      sphere_visibility[ll, ss], grid)
    np.testing.assert_array_equal(result.occupied, hull)
    np.testing.assert_array_equal(result.unobserved, ~observed)
    assert result.occupied.sum() > 20
    assert result.counts["occupied"] + result.counts["empty"] + \
        result.counts["unobserved"] == grid.n_voxels


def test_lit_counts_and_shadow_counts_of_one_ray():
    grid = grid_for_volume([0, 0, 0], [1, 1, 1], 4)           # voxels of 0.25 m
    starts = np.array([[-1, 0.125, 0.125], [-1, 0.3, 0.3], [-1.0, 0.5, 0.5]])
    ends = np.array([[2, 0.125, 0.125], [2, 0.3, 0.3], [2.0, 0.5, 0.5]])
    lit, shadow = count_ray_evidence(starts, ends, np.array([1.0, 0.0, 1.0]), grid)
    # ray 0 runs through the centres of the row j = k = 0: carves all 4
    np.testing.assert_array_equal(lit[:, 0, 0], 1)
    # ray 2 runs along the edge shared by four voxels at y = z = 0.5: crosses only the
    # voxels above both faces (j = k = 2) and passes 0.177 m from their centres: no carve
    assert lit.sum() == 4
    # ray 1 is shadowed and crosses the row j = k = 1
    np.testing.assert_array_equal(shadow[:, 1, 1], 1)
    assert shadow.sum() == 4


def test_robust_mode_survives_one_wrong_lit_ray(sphere_mesh):
    setup = TwoWallSetup(laser_grid=(6, 4), detector_grid=(40, 28))
    g = setup.geometry()
    from data_synth import segment_visibility
    vis = segment_visibility(sphere_mesh, g.laser_points, g.detector_points)
    grid = grid_for_volume(g.volume_min, g.volume_max, 32)
    centre = sphere_mesh.bounds.mean(axis=0)
    # the shadowed ray passing closest to the sphere centre, wrongly decided lit
    lp, dp = g.laser_points[:, None, :], g.detector_points[None, :, :]
    d = dp - lp
    t = np.clip(np.einsum("lsk,lsk->ls", centre - lp, d) / np.einsum("lsk,lsk->ls", d, d), 0, 1)
    dist = np.linalg.norm(lp + t[..., None] * d - centre, axis=2)
    l, s = np.unravel_index(np.argmin(dist), dist.shape)
    assert not vis[l, s]
    wrong = vis.copy()
    wrong[l, s] = True
    exact_good = carve(rays_from_visibility(g, vis), grid, mode="exact")
    exact_bad = carve(rays_from_visibility(g, wrong), grid, mode="exact")
    robust_bad = carve(rays_from_visibility(g, wrong), grid, mode="robust")
    drilled = exact_good.occupied & ~exact_bad.occupied     # the hole the wrong ray drills
    assert drilled.sum() >= 5
    assert robust_bad.occupied[drilled].all()               # robust carving keeps them
    robust_good = carve(rays_from_visibility(g, vis), grid, mode="robust")
    np.testing.assert_array_equal(robust_bad.occupied, robust_good.occupied)


def test_voxel_grid_round_trip(tmp_path, small_geometry, sphere_visibility):
    import open3d as o3d
    grid = grid_for_volume(small_geometry.volume_min, small_geometry.volume_max, 20)
    result = carve(rays_from_visibility(small_geometry, sphere_visibility), grid)
    path = tmp_path / "v.ply"
    write_voxel_grid(result, path)
    vg = o3d.io.read_voxel_grid(str(path))
    assert vg.voxel_size == pytest.approx(grid.voxel_size)
    np.testing.assert_allclose(np.asarray(vg.origin), grid.origin)
    idx = np.array([v.grid_index for v in vg.get_voxels()])
    want = np.argwhere(result.occupied)
    assert len(idx) == len(want)
    assert set(map(tuple, idx)) == set(map(tuple, want))
    assert len(to_open3d(result).get_voxels()) == len(want)
    write_evidence(result, rays_from_visibility(small_geometry, sphere_visibility),
                   tmp_path / "e.npz")
    ev = np.load(tmp_path / "e.npz")
    np.testing.assert_array_equal(ev["occupied"], result.occupied)
    np.testing.assert_array_equal(ev["unobserved"], result.unobserved)
    assert ev["ray_state"].shape == sphere_visibility.shape


# ---------------------------------------------------------------------------------------
# paper scale: 60 spots x 4400 detectors x ~900 bins of 8 ps

@pytest.fixture(scope="module")
def paper_scene(tmp_path_factory):
    setup = TwoWallSetup()
    geometry = setup.geometry()
    mesh = place_in_volume(mannequin(), geometry.volume_min, geometry.volume_max, fill=0.8)
    folder = tmp_path_factory.mktemp("paper")
    clean = str(folder / "clean.npz")
    info = synthesize(mesh, geometry, clean, noiseless=True, photons=1000.0, progress=False)
    noisy = str(folder / "noisy.npz")
    synthesize(mesh, geometry, noisy, photons=100.0, dark=0.002, seed=7, progress=False,
               write_ground_truth=False)
    visibility = np.load(info["paths"]["visibility"])
    return geometry, mesh, clean, noisy, visibility


def _occupancy_of_mesh(mesh, grid):
    return grid_occupancy(mesh, grid)


def _open3d_hull(geometry, visibility, grid):
    """Reference visual hull from Open3D's ray casting against the voxel cubes."""
    import open3d as o3d
    import trimesh
    idx = np.argwhere(np.ones(grid.shape, bool))
    # cubes shrunk by 1e-5 of a voxel, so that neighbours share no coincident faces
    cube = trimesh.creation.box(extents=(1 - 1e-5,) * 3)
    verts = (grid.origin + (idx[:, None, :] + (cube.vertices + 0.5)[None]) * grid.voxel_size)
    faces = cube.faces[None] + 8 * np.arange(len(idx))[:, None, None]
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(verts.reshape(-1, 3).astype(np.float32)),
                        o3d.core.Tensor(faces.reshape(-1, 3).astype(np.uint32)))
    ll, ss = np.nonzero(np.ones_like(visibility))
    a, b = geometry.laser_points[ll], geometry.detector_points[ss]
    hits = scene.list_intersections(o3d.core.Tensor(np.hstack([a, b - a]).astype(np.float32)))
    ray = hits["ray_ids"].numpy().astype(np.int64)
    vox = hits["primitive_ids"].numpy().astype(np.int64) // 12
    keep = hits["t_hit"].numpy() <= 1.0
    ray, vox = ray[keep], vox[keep]
    lit = visibility[ll, ss][ray]
    c = grid.origin + (idx[vox] + 0.5) * grid.voxel_size
    d = (b - a)[ray]
    t = np.clip(np.einsum("ij,ij->i", c - a[ray], d) / np.einsum("ij,ij->i", d, d), 0, 1)
    near = np.linalg.norm(a[ray] + t[:, None] * d - c, axis=1) <= 0.5 * grid.voxel_size
    carved = np.zeros(len(idx), bool)
    carved[vox[lit & near]] = True
    shadowed = np.zeros(len(idx), bool)
    shadowed[vox[~lit]] = True
    return (shadowed & ~carved).reshape(grid.shape)


def test_paper_scale_noiseless_carving_is_the_exact_visual_hull(paper_scene):
    geometry, _, clean, _, visibility = paper_scene
    stack = read_stack(clean)
    rays, result, _ = carve_stack(stack, resolution=32)
    assert result.mode == "exact"                            # float stack: exact mode
    np.testing.assert_array_equal(rays.state, np.where(visibility, 1, -1))
    reference = _open3d_hull(geometry, visibility, result.grid)
    iou = (reference & result.occupied).sum() / (reference | result.occupied).sum()
    assert iou >= 0.99
    assert reference.sum() > 200


def test_paper_scale_poisson_noise_robust_mode(paper_scene):
    geometry, mesh, _, noisy, visibility = paper_scene
    stack = read_stack(noisy)
    assert stack.transients.dtype.kind == "u"
    # robust mode on photon counts, thin rays (the automatic mode picks exact here: at 1000
    # photons every decision is sure; tests/test_pipeline.py checks that choice)
    rays, result, _ = carve_stack(stack, resolution=128, mode="robust", footprint=None)
    assert result.mode == "robust"
    inside = inside_voxels(mesh, result.grid)  # the voxels a wrong ray would drill
    assert inside.sum() > 10000
    not_carved = result.occupied | result.unobserved
    recall = (not_carved & inside).sum() / inside.sum()      # no holes drilled
    assert recall >= 0.99
    noiseless = carve(rays_from_visibility(geometry, visibility), result.grid, mode="exact",
                      footprint=None)
    iou = (noiseless.occupied & result.occupied).sum() / \
        (noiseless.occupied | result.occupied).sum()
    assert iou >= 0.9


def test_thick_rays_match_brute_force():
    grid = grid_for_volume([-0.3, -0.2, -0.25], [0.3, 0.2, 0.25], 12)
    rng = np.random.default_rng(8)
    n = 60
    starts = np.column_stack([np.full(n, 0.6), rng.uniform(-0.3, 0.3, (n, 2))])
    ends = np.column_stack([np.full(n, -0.6), rng.uniform(-0.3, 0.3, (n, 2))])
    weight = (rng.random(n) < 0.5).astype(np.float32)
    r0, r1 = 0.01, 0.04
    lit, shadow = count_ray_evidence(starts, ends, weight, grid, 0.5, footprint=(r0, r1))
    ref_lit, ref_shadow = brute_force_thick(starts, ends, weight, grid, 0.5, r0, r1)
    np.testing.assert_array_equal(lit.ravel(), ref_lit)
    np.testing.assert_array_equal(shadow.ravel(), ref_shadow)
    # radius zero: the same as the thin traversal
    thin = count_ray_evidence(starts, ends, weight, grid, 0.5)
    thick0 = count_ray_evidence(starts, ends, weight, grid, 0.5, footprint=(0.0, 0.0))
    np.testing.assert_array_equal(thin[0], thick0[0])
    np.testing.assert_array_equal(thin[1], thick0[1])


def test_rays_in_box_and_count_ray_evidence_check_shapes():
    from shadowcarve import InputError
    from shadowcarve.voxels import rays_in_box
    grid = grid_for_volume([0, 0, 0], [1, 1, 1], 4)
    a, b = np.zeros((10, 3)), np.ones((10, 3))
    assert rays_in_box(a, b, grid.origin, grid.upper).all()
    bad = [((np.zeros((10**5, 3)), np.ones((1, 3)), [0, 0, 0], [1, 1, 1]), "ends"),
           ((np.zeros((10, 2)), np.ones((10, 2)), [0, 0], [1, 1]), "starts"),
           ((a, b, [0, 0], [1, 1, 1]), "lo"), ((a, b, [0, 0, 0], [1, 1, np.nan]), "hi")]
    for args, param in bad:
        with pytest.raises(InputError) as err:
            rays_in_box(*args)
        assert err.value.param == param
    for args, param in (((a, b[:3], np.ones(10)), "ends"), ((a, b, np.ones(9)), "lit_weight"),
                        ((a, b, np.full(10, np.nan)), "lit_weight")):
        with pytest.raises(InputError) as err:
            count_ray_evidence(*args, grid)
        assert err.value.param == param


def test_thick_rays_match_brute_force_wide_cones_and_ends_inside():
    """Every voxel centre against every segment: wide cones (up to 4 voxels), segments
    that start or end inside the grid, axis-parallel rays, other lit radii."""
    grid = grid_for_volume([-0.3, -0.2, -0.25], [0.3, 0.2, 0.25], 14)
    h = grid.voxel_size
    rng = np.random.default_rng(12)
    n = 80
    starts = rng.uniform(-0.5, 0.5, (n, 3))
    ends = rng.uniform(-0.5, 0.5, (n, 3))
    ends[:20] = starts[:20] + rng.uniform(-0.15, 0.15, (20, 3))     # short, some inside
    ends[20:25, 1:] = starts[20:25, 1:]                               # parallel to x
    weight = (rng.random(n) < 0.6).astype(np.float32)
    for r0, r1, lit_radius in ((0.0, 4 * h, 0.5), (3 * h, 0.5 * h, 0.87), (h, h, 1.5)):
        lit, shadow = count_ray_evidence(starts, ends, weight, grid, lit_radius,
                                         footprint=(r0, r1))
        ref_lit, ref_shadow = brute_force_thick(starts, ends, weight, grid, lit_radius, r0,
                                                r1)
        np.testing.assert_array_equal(lit.ravel(), ref_lit)
        np.testing.assert_array_equal(shadow.ravel(), ref_shadow)


def test_the_thin_carving_is_the_lit_rays_without_their_cones(tmp_path):
    # thick rays: thin_occupied is the visual hull with each lit ray carving only within
    # lit_radius of it, against the thick rays' shadowed evidence
    g = TwoWallSetup(laser_grid=(4, 3), detector_grid=(20, 14)).geometry()
    mesh = place_in_volume(mannequin(), g.volume_min, g.volume_max)
    path = tmp_path / "m.npz"
    synthesize(mesh, g, str(path), noiseless=True, progress=False)
    with read_stack(str(path)) as stack:
        rays, thick, _ = carve_stack(stack, resolution=48, footprint=1.0, mode="exact")
        _, thin, _ = carve_stack(stack, resolution=48, footprint=None, mode="exact")
    assert thick.params["footprint_m"] is not None and thin.thin_occupied is None
    np.testing.assert_array_equal(thick.thin_occupied, (thin.lit == 0) & (thick.shadow > 0))
    assert np.all(thick.thin_occupied >= thick.occupied)      # cones carve more
    assert np.any(thick.thin_occupied & ~thick.occupied)


@pytest.mark.parametrize("mode", ["exact", "robust"])
@pytest.mark.parametrize("footprint", [None, 1.0])
def test_a_carving_without_some_lit_rays_is_their_carving_left_out(
        small_geometry, sphere_visibility, stack_from_visibility, mode, footprint):
    """carving_without (the carving less the evidence of the rays dropped) gives the
    occupancy carve gives of the rays with those left out, voxel for voxel: thin and
    thick rays, both modes, a gated low-photon stack (rays of every confidence)."""
    from dataclasses import replace

    from shadowcarve.carving import carving_without
    from shadowcarve.gating import gate_stack
    from shadowcarve.method import sure_lit
    stack = stack_from_visibility(small_geometry, sphere_visibility, alpha=4.0, dark=0.002,
                                  seed=3)
    rays = gate_stack(stack, alpha=4.0)
    grid = grid_for_volume(small_geometry.volume_min, small_geometry.volume_max, 24)
    carving = carve(rays, grid, mode=mode, footprint=footprint)
    for drop in ((rays.state > 0) & ~sure_lit(rays),
                 (rays.state > 0) & (np.random.default_rng(1).random(rays.state.shape) < 0.3)):
        assert drop.any()
        kept = rays.state.copy()
        kept[drop] = 0
        want = carve(replace(rays, state=kept), grid, mode=mode, footprint=footprint).occupied
        got = carving_without(carving, rays, drop)
        assert np.array_equal(got, want) and got.sum() >= carving.occupied.sum()
    with pytest.raises(InputError, match="drop"):
        carving_without(carving, rays, rays.state < 0)
