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


# -- ground-truth occupancy of any mesh (generalized winding number) -------------------

H = 0.05                                          # lattice spacing, metres
_AXIS = -1 + H / 2 + H * np.arange(int(2 / H))   # cell centres of [-1, 1]: never on a face
LATTICE = np.stack(np.meshgrid(_AXIS, _AXIS, _AXIS, indexing="ij"), -1).reshape(-1, 3)
BOXES = [((-0.5, -0.3, -0.2), (0.5, 0.3, 0.2)),  # faces on lattice planes (multiples of H)
         ((0.2, -0.1, -0.4), (0.8, 0.5, 0.1)),
         ((-0.2, -0.6, -0.1), (0.3, 0.0, 0.6))]


def _box(lo, hi):
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    return trimesh.creation.box(extents=hi - lo,
                                transform=trimesh.transformations.translation_matrix(
                                    (lo + hi) / 2))


def _union_volume(boxes):
    """Inclusion-exclusion over every subset of axis-aligned boxes."""
    from itertools import combinations
    total = 0.0
    for k in range(1, len(boxes) + 1):
        for sub in combinations(boxes, k):
            lo = np.max([b[0] for b in sub], axis=0)
            hi = np.min([b[1] for b in sub], axis=0)
            total += (-1) ** (k + 1) * np.prod(np.clip(hi - lo, 0, None))
    return total


def _lens(r1, r2, d):
    """Volume of the intersection of two balls at distance d (0 < d < r1 + r2)."""
    return (np.pi * (r1 + r2 - d) ** 2
            * (d * d + 2 * d * r2 - 3 * r2 * r2 + 2 * d * r1 + 6 * r1 * r2 - 3 * r1 * r1)
            / (12 * d))


def _lattice_volume(mesh):
    return mesh_occupancy(mesh, LATTICE).sum() * H ** 3


@pytest.mark.parametrize("n", [2, 3])
def test_occupancy_of_overlapping_boxes_is_their_union(n):
    mesh = trimesh.util.concatenate([_box(*b) for b in BOXES[:n]])
    # every lattice cell lies wholly inside or outside each box: the count is exact
    assert _lattice_volume(mesh) == pytest.approx(_union_volume(BOXES[:n]), rel=1e-9)
    inside = np.zeros(len(LATTICE), bool)
    for lo, hi in BOXES[:n]:
        inside |= np.all((LATTICE > lo) & (LATTICE < hi), axis=1)
    np.testing.assert_array_equal(mesh_occupancy(mesh, LATTICE), inside)


def test_occupancy_of_overlapping_spheres_is_their_union():
    r, d = 0.4, 0.5                     # three collinear balls; the outer two do not meet
    balls = [_sphere(r).apply_translation([x, 0.0, 0.0]) for x in (-d, 0.0, d)]
    h = 0.02                            # a finer lattice over [-1, 1] x [-0.45, 0.45]^2
    x, y = -1 + h / 2 + h * np.arange(100), -0.45 + h / 2 + h * np.arange(45)
    pts = np.stack(np.meshgrid(x, y, y, indexing="ij"), -1).reshape(-1, 3)
    ball = 4 / 3 * np.pi * r ** 3
    for n, volume in ((2, 2 * ball - _lens(r, r, d)), (3, 3 * ball - 2 * _lens(r, r, d))):
        mesh = trimesh.util.concatenate(balls[:n])
        assert mesh_occupancy(mesh, pts).sum() * h ** 3 == pytest.approx(volume, rel=0.005)


def _open_box():
    """The unit cube [-0.5, 0.5]^3 without its top face (z = 0.5)."""
    box = _box((-0.5, -0.5, -0.5), (0.5, 0.5, 0.5))
    return trimesh.Trimesh(box.vertices, box.faces[box.face_normals[:, 2] < 0.5],
                           process=False)


def test_open_box_holds_the_volume_of_the_box():
    from shadowcarve.metrics import winding_numbers
    open_box = _open_box()
    assert len(open_box.faces) == 10 and not open_box.is_watertight
    # at the centre the missing face subtends 1/6 of the sphere: w = 5/6; above the
    # opening w stays below 0.5; the rule w > 0.5 closes a planar hole by its flat cap
    w = winding_numbers(open_box, [[0, 0, 0], [0, 0, 0.45], [0, 0, 0.55], [0, 0, 2]])
    assert w[0] == pytest.approx(5 / 6, abs=1e-4)
    assert w[1] > 0.5 and w[2] < 0.5 and abs(w[3]) < 0.05
    inside = np.all(np.abs(LATTICE) < 0.5, axis=1)
    np.testing.assert_array_equal(mesh_occupancy(open_box, LATTICE), inside)
    flipped = open_box.copy()
    flipped.invert()
    np.testing.assert_array_equal(mesh_occupancy(flipped, LATTICE), inside)


def test_a_scan_with_holes_holds_the_volume_of_the_closed_scan():
    sphere = _sphere(0.6, 4)
    keep = np.random.default_rng(3).random(len(sphere.faces)) > 0.05      # 5 % holes
    scan = trimesh.Trimesh(sphere.vertices, sphere.faces[keep], process=False)
    closed = mesh_occupancy(sphere, LATTICE)
    assert np.sum(mesh_occupancy(scan, LATTICE) != closed) <= 0.002 * closed.sum()


def _flipped(mesh):
    out = mesh.copy()
    out.invert()
    return out


def test_occupancy_ignores_flipped_normals_duplicates_and_degenerate_faces():
    a, b = _box(*BOXES[0]), _box(*BOXES[1])
    truth = mesh_occupancy(trimesh.util.concatenate([a, b]), LATTICE)
    assert truth.sum() * H ** 3 == pytest.approx(_union_volume(BOXES[:2]), rel=1e-9)
    both = trimesh.util.concatenate([a, b])
    soup = trimesh.Trimesh(both.vertices[both.faces].reshape(-1, 3),
                           np.arange(3 * len(both.faces)).reshape(-1, 3), process=False)
    twice = trimesh.Trimesh(both.vertices, np.vstack([both.faces, both.faces[:3]]),
                            process=False)
    degenerate = trimesh.Trimesh(np.vstack([both.vertices, [[0.1, 0, 0], [0.2, 0, 0]]]),
                                 np.vstack([both.faces, [[0, 0, 1], [16, 17, 0]]]),
                                 process=False)
    variants = {"one part flipped": trimesh.util.concatenate([_flipped(a), b]),
                "all flipped": _flipped(both), "triangle soup": soup,
                "some faces twice": twice, "every face twice":
                trimesh.util.concatenate([both, both]), "zero-area faces": degenerate}
    for name, mesh in variants.items():
        np.testing.assert_array_equal(mesh_occupancy(mesh, LATTICE), truth, err_msg=name)


def test_a_shell_inside_a_shell_is_a_cavity_when_wound_opposite():
    outer, inner = _sphere(0.8, 4), _sphere(0.5, 4)
    hollow = trimesh.util.concatenate([outer, _flipped(inner)])
    shell = 4 / 3 * np.pi * (0.8 ** 3 - 0.5 ** 3)
    assert _lattice_volume(hollow) == pytest.approx(shell, rel=0.02)
    assert _lattice_volume(_flipped(hollow)) == pytest.approx(shell, rel=0.02)
    solid = trimesh.util.concatenate([outer, inner])        # same winding: a solid part
    assert _lattice_volume(solid) == pytest.approx(4 / 3 * np.pi * 0.8 ** 3, rel=0.02)


def _capsule(a, b, r):
    a, b = np.asarray(a, float), np.asarray(b, float)
    part = trimesh.creation.capsule(height=np.linalg.norm(b - a), radius=r, count=[24, 24])
    part.apply_transform(trimesh.geometry.align_vectors([0, 0, 1], b - a))
    return part.apply_translation((a + b) / 2)


def _parity(mesh, points):
    """Open3D ray parity: right for one watertight part."""
    import open3d as o3d
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))
    return scene.compute_occupancy(o3d.core.Tensor(points.astype(np.float32))).numpy() > 0.5


def test_a_mannequin_of_overlapping_capsules_is_the_union_of_its_parts():
    # data_synth's mannequin is one watertight surface (marching cubes of the union of
    # capsule distance fields); here its parts are separate, overlapping meshes
    parts = [_capsule(a, b, r) for a, b, r in [             # (end, end, radius), metres
        ((0, 0, 0.05), (0, 0, 0.25), 0.11), ((0, 0, -0.02), (0, 0, 0.02), 0.095),
        ((-0.06, 0, -0.02), (-0.07, 0, -0.48), 0.05),
        ((0.06, 0, -0.02), (0.07, 0, -0.48), 0.05),
        ((-0.14, 0, 0.29), (-0.22, 0, 0.02), 0.035),
        ((0.14, 0, 0.29), (0.22, 0, 0.02), 0.035),
        ((-0.13, 0, 0.29), (0.13, 0, 0.29), 0.045), ((0, 0, 0.32), (0, 0, 0.36), 0.035)]]
    parts.append(_sphere(0.08, 3).apply_translation([0, 0, 0.44]))
    figure = trimesh.util.concatenate(parts)
    pts = np.random.default_rng(5).uniform([-0.3, -0.15, -0.55], [0.3, 0.15, 0.55],
                                           (60_000, 3))
    reference = np.zeros(len(pts), bool)
    for part in parts:
        assert part.is_watertight
        reference |= _parity(part, pts)
    assert 0.05 < reference.mean() < 0.5
    np.testing.assert_array_equal(mesh_occupancy(figure, pts), reference)
    assert np.mean(_parity(figure, pts) != reference) > 0.001   # ray parity gets it wrong


def test_occupancy_of_the_synthesizer_mannequin_and_bad_points():
    from data_synth import make_scene
    figure = make_scene("mannequin")
    pts = np.random.default_rng(6).uniform(-0.5, 0.5, (30_000, 3))
    np.testing.assert_array_equal(mesh_occupancy(figure, pts), _parity(figure, pts))
    with pytest.raises(InputError, match="points"):
        mesh_occupancy(figure, np.zeros((4, 2)))


# -- why a Hausdorff distance is large ---------------------------------------------------

def test_a_far_fragment_explains_the_hausdorff_distance():
    from shadowcarve.metrics import explain_hausdorff
    truth = _sphere(1.0)
    fragment = trimesh.creation.box(extents=(0.05, 0.05, 0.05)).apply_translation([3, 0, 0])
    rec = trimesh.util.concatenate([truth, fragment])
    e = explain_hausdorff(rec, truth, n_samples=50_000)
    assert e["hausdorff_mm"] == pytest.approx(1e3 * surface_metrics(rec, truth,
                                                                    50_000)["hausdorff"])
    assert e["hausdorff_mm"] == pytest.approx(2025, abs=5)   # the fragment's far face
    assert e["farthest_on"] == "reconstruction"
    assert (e["components"], e["fragments"], e["fragment_faces"]) == (2, 1, 12)
    assert e["hausdorff_without_fragments_mm"] < 50           # sample spacing only
    assert e["cause"] == "fragments" and "1 small fragment" in e["summary"]
    assert [c["fragment"] for c in e["components_by_distance"]] == [True, False]


def test_an_unconstrained_region_explains_the_hausdorff_distance():
    from shadowcarve.metrics import explain_hausdorff
    from shadowcarve.voxels import grid_for_volume
    truth = _box((-0.5, -0.5, -0.5), (0.5, 0.5, 0.5))
    rec = _box((-0.5, -0.5, -0.5), (0.5, 0.5, 1.5))       # 1 m too long along +z
    grid = grid_for_volume([-1, -1, -1], [1, 1, 2], 30)
    unobserved = grid.centers()[..., 2] > 0.6
    e = explain_hausdorff(rec, truth, n_samples=20_000)
    assert e["hausdorff_mm"] == pytest.approx(1000, abs=5)
    assert e["cause"] == "shape" and e["fragments"] == 0 and e["components"] == 1
    e = explain_hausdorff(rec, truth, n_samples=20_000, unobserved=unobserved, grid=grid)
    assert e["farthest_unconstrained"] == 1.0 and e["cause"] == "unconstrained region"
    e = explain_hausdorff(rec, truth, n_samples=20_000, unobserved=~unobserved, grid=grid)
    assert e["farthest_unconstrained"] == 0.0 and e["cause"] == "shape"
    with pytest.raises(InputError, match="grid"):
        explain_hausdorff(rec, truth, 1000, unobserved=unobserved)
    with pytest.raises(InputError, match="unobserved"):
        explain_hausdorff(rec, truth, 1000, unobserved=unobserved[1:], grid=grid)


def test_grid_occupancy_equals_the_occupancy_of_the_voxel_centres():
    from shadowcarve.metrics import grid_occupancy
    from shadowcarve.voxels import grid_for_volume
    grid = grid_for_volume([-0.9, -0.7, -0.8], [0.9, 0.8, 0.7], 47)
    centres = grid.centers().reshape(-1, 3)
    hollow = trimesh.util.concatenate([_sphere(0.6, 3), _flipped(_sphere(0.3, 3))])
    for mesh in (hollow, _open_box(), trimesh.util.concatenate([_box(*b) for b in BOXES])):
        occ = grid_occupancy(mesh, grid)      # closed meshes: evaluated block by block
        assert 0 < occ.sum() < grid.n_voxels
        np.testing.assert_array_equal(occ.ravel(), mesh_occupancy(mesh, centres))



def test_a_shared_reference_and_pair_give_the_same_scores(sphere_mesh):
    """surface_metrics and explain_hausdorff from one surface_pair (the truth sampled once
    by surface_reference) equal what each computes alone: the same samples."""
    import trimesh
    from shadowcarve.metrics import explain_hausdorff, surface_pair, surface_reference
    gt = sphere_mesh
    rec = trimesh.util.concatenate([trimesh.creation.icosphere(3, 0.9 * 0.5 * gt.extents[0])
                                    .apply_translation(gt.centroid + 0.01),
                                    trimesh.creation.box((0.01,) * 3)
                                    .apply_translation(gt.centroid + gt.extents)])
    ref = surface_reference(gt, 4000)
    pair = surface_pair(rec, gt, 4000, reference=ref)
    assert surface_metrics(rec, gt, 4000, pair=pair) == surface_metrics(rec, gt, 4000)
    alone = explain_hausdorff(rec, gt, 4000)
    shared = explain_hausdorff(rec, gt, 4000, pair=pair)
    assert shared == alone and alone["fragments"] == 1     # the far little box


def test_nearest_points_are_the_brute_force_nearest():
    """Distances to the nearest of a point set equal the brute-force minimum over all
    pairs, for queries on the set, near it and far from it; no query, no distances."""
    from shadowcarve.metrics import NearestPoints
    rng = np.random.default_rng(5)
    points = rng.normal(size=(700, 3))
    query = np.concatenate([points[:50], rng.normal(size=(200, 3)),
                            rng.normal(size=(100, 3)) * 0.01 + 40.0])
    want = np.sqrt(((query[:, None, :] - points[None]) ** 2).sum(-1)).min(axis=1)
    np.testing.assert_allclose(NearestPoints(points).distances(query), want, rtol=1e-12,
                               atol=1e-12)
    assert NearestPoints(points).distances(np.zeros((0, 3))).shape == (0,)
    with pytest.raises(InputError, match="points"):
        NearestPoints(np.zeros((0, 3)))
