"""Fragment removal by evidence and cavity filling, against hand-counted cases."""

import numpy as np
import pytest

from shadowcarve.cleanup import component_support, fill_cavities, remove_unsupported
from shadowcarve.errors import InputError
from shadowcarve.voxels import Grid


@pytest.fixture()
def two_blobs():
    """A 10^3 grid of 1 m voxels with blob A (2^3 at 1..2) and blob B (one voxel at 7)."""
    occ = np.zeros((10, 10, 10), bool)
    occ[1:3, 1:3, 1:3] = True
    occ[7, 7, 7] = True
    return Grid(origin=np.zeros(3), voxel_size=1.0, shape=(10, 10, 10)), occ


def _ray_along_x(j, k):
    return np.array([-1.0, j + 0.5, k + 0.5]), np.array([11.0, j + 0.5, k + 0.5])


def test_support_counts_rays_that_cross_one_component_alone(two_blobs):
    grid, occ = two_blobs
    rays = [_ray_along_x(1, 1), _ray_along_x(2, 2), _ray_along_x(1, 2),   # A alone: 3
            _ray_along_x(7, 7),                                             # B alone: 1
            _ray_along_x(5, 5)]                                             # neither
    # a diagonal ray through both A and B counts for neither
    rays.append((np.array([0.5, 0.5, 0.5]), np.array([9.5, 9.5, 9.5])))
    starts, ends = (np.array(x) for x in zip(*rays))
    labels, support = component_support(occ, grid, starts, ends)
    a, b = labels[1, 1, 1], labels[7, 7, 7]
    assert len(support) == 3 and support[a] == 3 and support[b] == 1 and support[0] == 0
    kept, info = remove_unsupported(occ, grid, starts, ends, min_rays=2)
    np.testing.assert_array_equal(kept, labels == a)
    assert info["removed"] == 1 and info["removed_voxels"] == 1
    assert info["kept_support"] == [3]


def test_the_best_supported_component_always_stays(two_blobs):
    grid, occ = two_blobs
    starts, ends = (np.array(x) for x in zip(_ray_along_x(7, 7)))
    kept, _ = remove_unsupported(occ, grid, starts, ends, min_rays=10)
    assert kept.sum() == 1 and kept[7, 7, 7]


def test_fill_cavities_fills_what_the_border_cannot_reach():
    occ = np.zeros((7, 7, 7), bool)
    occ[1:6, 1:6, 1:6] = True
    occ[2:5, 2:5, 2:5] = False                # a closed hollow shell
    occ[6 - 1, 3, 3] = occ[6 - 1, 3, 3]
    filled = fill_cavities(occ)
    assert filled.sum() == 125 and filled[3, 3, 3]
    occ[5, 3, 3] = False                      # a hole to the outside: still a cavity?
    occ[4, 3, 3] = False
    opened = fill_cavities(occ)
    assert not opened[3, 3, 3]                # no: the inside now reaches the border


def test_bad_inputs_name_the_parameter(two_blobs):
    grid, occ = two_blobs
    with pytest.raises(InputError, match="^occupied"):
        component_support(occ[:5], grid, np.zeros((1, 3)), np.ones((1, 3)))
    with pytest.raises(InputError, match="^starts"):
        component_support(occ, grid, np.zeros((1, 2)), np.ones((1, 2)))
    with pytest.raises(InputError, match="^min_rays"):
        remove_unsupported(occ, grid, np.zeros((1, 3)), np.ones((1, 3)), min_rays=-1)


# --- the space no ray constrains (trim_unconstrained) -----------------------------------

from scipy import ndimage                                          # noqa: E402
from scipy.spatial import Delaunay                                 # noqa: E402

from shadowcarve.cleanup import (inner_solid, midway_solid, pinned_voxels,  # noqa: E402
                                 trim_unconstrained)
from shadowcarve.voxels import segment_voxel_lists                 # noqa: E402


def _brute_pins(occ, grid, starts, ends):
    """The pinning rule written out ray by ray in plain Python."""
    labels, n = ndimage.label(occ)
    edt = ndimage.distance_transform_edt(occ)
    near = ndimage.binary_dilation(occ).ravel()
    flat, lab = occ.ravel(), labels.ravel()
    offsets, index, _, _ = segment_voxel_lists(starts, ends, grid)
    pins = np.zeros(occ.size, bool)
    for r in range(len(starts)):
        cells = index[offsets[r]:offsets[r + 1]]
        inside, close = flat[cells], near[cells]
        runs = np.count_nonzero(np.diff(np.r_[0, inside.astype(int)]) == 1)
        near_runs = np.count_nonzero(np.diff(np.r_[0, close.astype(int)]) == 1)
        if runs != 1 or near_runs != 1:
            continue
        run = cells[inside]
        radius = edt[labels == lab[run[0]]].max()
        if len(run) <= np.ceil(np.sqrt(8 * radius)):
            pins[run] = True
    return pins.reshape(occ.shape)


def test_pinned_voxels_follow_the_rule_ray_by_ray():
    rng = np.random.default_rng(4)
    grid = Grid(origin=np.zeros(3), voxel_size=1.0, shape=(18, 16, 14))
    occ = np.zeros(grid.shape, bool)
    occ[3:9, 4:12, 3:10] = True                      # a box ...
    occ[12:16, 2:6, 5:9] = True                      # ... a second one
    occ[8:12, 7:9, 6:8] = True                       # ... and a bar joining them
    starts = rng.uniform([-2, -2, -2], [20, 18, 16], (3000, 3))
    ends = rng.uniform([-2, -2, -2], [20, 18, 16], (3000, 3))
    pins, labels = pinned_voxels(occ, grid, starts, ends)
    expected = _brute_pins(occ, grid, starts, ends)
    assert expected.sum() > 50                       # the rule does pin something here
    np.testing.assert_array_equal(pins, expected)
    np.testing.assert_array_equal(labels > 0, occ)


def test_blocked_rays_are_the_segments_that_cross_an_occupied_voxel():
    from shadowcarve.cleanup import blocked_rays
    from shadowcarve.voxels import segment_voxel_lists
    rng = np.random.default_rng(8)
    grid = Grid(origin=[-1.0, 0.5, 0.0], voxel_size=0.5, shape=(16, 12, 10))
    occ = rng.random(grid.shape) < 0.002
    occ[4:7, 3:6, 2:5] = True
    starts = rng.uniform([-3, -1, -2], [9, 8, 7], (2000, 3))
    ends = rng.uniform([-3, -1, -2], [9, 8, 7], (2000, 3))
    offsets, index, _, _ = segment_voxel_lists(starts, ends, grid)
    flat = occ.ravel()
    expected = np.array([flat[index[a:b]].any() for a, b in zip(offsets[:-1], offsets[1:])])
    assert 100 < expected.sum() < 1900
    np.testing.assert_array_equal(blocked_rays(occ, grid, starts, ends), expected)
    assert not blocked_rays(np.zeros(grid.shape, bool), grid, starts, ends).any()


def test_inner_solid_is_the_convex_hull_of_the_pinned_cubes():
    rng = np.random.default_rng(5)
    occ = np.zeros((20, 20, 20), bool)
    occ[2:18, 3:17, 4:16] = True
    pins = np.zeros_like(occ)
    cells = np.argwhere(occ)
    pins[tuple(cells[rng.choice(len(cells), 9, replace=False)].T)] = True
    labels, _ = ndimage.label(occ)
    inner = inner_solid(occ, pins, labels)
    corners = (np.argwhere(pins)[:, None, :] +
               np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
               ).reshape(-1, 3)
    expected = np.zeros_like(occ)
    inside = Delaunay(corners).find_simplex(cells + 0.5, tol=1e-9) >= 0
    expected[tuple(cells[inside].T)] = True
    assert 0 < expected.sum() < occ.sum()
    np.testing.assert_array_equal(inner, expected)
    few = np.zeros_like(occ)
    few[5, 5, 5] = few[9, 9, 9] = True               # under 4 pins: the component stays
    np.testing.assert_array_equal(inner_solid(occ, few, labels), occ)


def test_midway_keeps_the_voxels_nearer_the_inner_solid_than_the_outside():
    occ = np.zeros((9, 14, 8), bool)
    occ[1:8, 1:6, 1:7] = True                        # the pinned part ...
    occ[2:7, 6:13, 2:6] = True                       # ... and a flare beyond it
    inner = np.zeros_like(occ)
    inner[1:8, 1:6, 1:7] = True
    centres = np.argwhere(np.ones(occ.shape, bool)).astype(float)
    padded = np.pad(occ, 1)                          # outside the grid counts as outside
    out = np.argwhere(~padded).astype(float) - 1.0
    inn = np.argwhere(inner).astype(float)
    d_in = np.sqrt(((centres[:, None] - inn[None]) ** 2).sum(-1)).min(1)
    d_out = np.sqrt(((centres[:, None] - out[None]) ** 2).sum(-1)).min(1)
    expected = occ & (d_in <= d_out).reshape(occ.shape)
    kept = midway_solid(occ, inner)
    np.testing.assert_array_equal(kept, expected)
    assert inner.sum() < kept.sum() < occ.sum()
    with pytest.raises(InputError, match="inner"):
        midway_solid(occ, np.zeros_like(occ))


@pytest.fixture(scope="module")
def convex_hulls():
    """Exact visual hulls (64^3, the default footprint, fragments removed) of three convex
    objects facing a 6 x 4-spot, 40 x 28-detector two-wall setup, their true occupancy
    and their shadowed rays."""
    from data_synth import TwoWallSetup, place_in_volume, segment_visibility
    from data_synth.scenes import make_scene

    from shadowcarve.carve import auto_footprint
    from shadowcarve.metrics import grid_occupancy
    from shadowcarve.pipeline import exact_hull
    from shadowcarve.voxels import grid_for_volume
    g = TwoWallSetup(laser_grid=(6, 4), detector_grid=(40, 28)).geometry()
    grid = grid_for_volume(g.volume_min, g.volume_max, 64)
    footprint = auto_footprint(g.laser_points, g.detector_points, grid.voxel_size)
    out = {}
    for name in ("box", "sphere", "capsule"):
        if name == "capsule":
            import trimesh
            mesh = trimesh.creation.capsule(height=0.5, radius=0.25)
            mesh.apply_transform(trimesh.transformations.rotation_matrix(0.6, [1, 1, 0]))
        else:
            mesh = make_scene(name)
        mesh = place_in_volume(mesh, g.volume_min, g.volume_max, fill=0.45)
        vis = segment_visibility(mesh, g.laser_points, g.detector_points)
        ll, ss = np.nonzero(~vis)
        hull, _ = remove_unsupported(exact_hull(g, vis, grid, footprint), grid,
                                     g.laser_points[ll], g.detector_points[ss], 3, 0.002)
        out[name] = (grid, hull, grid_occupancy(mesh, grid), g.laser_points[ll],
                     g.detector_points[ss])
    return out


def _extent(kept, truth):
    """Farthest kept voxel from the truth (voxels)."""
    return ndimage.distance_transform_edt(~truth)[kept].max()


def _blocked(kept, grid, starts, ends):
    """Per ray: does it cross a ``kept`` voxel (plain CSR lists, no kernel of the rule)."""
    offsets, index, _, _ = segment_voxel_lists(starts, ends, grid)
    counts = np.add.reduceat(np.r_[kept.ravel()[index], 0].astype(int), offsets[:-1])
    return (counts > 0) & (np.diff(offsets) > 0)


@pytest.mark.parametrize("name", ["box", "sphere", "capsule"])
def test_trimming_shortens_the_flares_and_blocks_every_shadowed_ray(convex_hulls, name):
    grid, hull, truth, starts, ends = convex_hulls[name]
    inner, info = trim_unconstrained(hull, grid, starts, ends, keep="inner")
    midway, _ = trim_unconstrained(hull, grid, starts, ends)
    assert info["pinned"] > 20 and info["unblocked"] == 0
    assert (inner <= hull).all() and (midway <= hull).all()
    # the hull's flares reach far beyond the object; midway keeps less than half of
    # them: on a flare's axis its boundary is where the distance to the inner solid
    # equals that to the flare's side, L s / (1 + s) < L / 2 from the inner solid
    assert _extent(hull, truth) > 8
    assert _extent(midway, truth) <= 0.5 * _extent(hull, truth) + 2.0
    # every shadowed ray that crosses the hull still crosses what is kept, or passes
    # within a voxel of it (grazing a rim that thick lit rays cut)
    crossing = _blocked(hull, grid, starts, ends)
    assert crossing.sum() > 500
    assert _blocked(ndimage.binary_dilation(inner), grid, starts, ends)[crossing].all()
    assert _blocked(inner, grid, starts, ends)[crossing].mean() >= 0.99


def test_the_inner_solid_of_a_box_facing_the_walls_is_the_box(convex_hulls):
    """Rays that clip its edges pin them; the convex hull of its edges is the box."""
    grid, hull, truth, starts, ends = convex_hulls["box"]
    inner, _ = trim_unconstrained(hull, grid, starts, ends, keep="inner")
    assert (inner & truth).sum() >= 0.99 * (hull & truth).sum()
    assert _extent(inner, truth) <= 4.0 < _extent(hull, truth) / 4


def _twice(occ):
    return np.repeat(np.repeat(np.repeat(occ, 2, 0), 2, 1), 2, 2)


@pytest.mark.parametrize("keep", ["midway", "inner"])
def test_a_finer_grid_is_trimmed_as_its_coarse_copy(convex_hulls, keep):
    """The hull on a grid of half the voxel size: trimmed at side 64 it is the 64^3
    trim, voxel for voxel (the rules count in voxels, the rays do not multiply)."""
    grid, hull, _, starts, ends = convex_hulls["sphere"]
    fine_grid = Grid(grid.origin, grid.voxel_size / 2, tuple(2 * n for n in grid.shape))
    kept, info = trim_unconstrained(_twice(hull), fine_grid, starts, ends, keep,
                                    side=max(grid.shape))
    coarse, coarse_info = trim_unconstrained(hull, grid, starts, ends, keep, side=None)
    assert coarse_info["removed_voxels"] > 1000
    np.testing.assert_array_equal(kept, _twice(coarse))
    assert info["trim_shape"] == grid.shape and info["removed_voxels"] == \
        8 * coarse_info["removed_voxels"]


def test_coarse_copy_holds_each_fine_centre_in_its_coarse_voxel():
    from shadowcarve.cleanup import coarse_copy
    rng = np.random.default_rng(3)
    occ = rng.random((30, 21, 17)) < 0.02
    grid = Grid(np.array([-1.0, 0.5, 2.0]), 0.01, occ.shape)
    coarse, coarse_grid, cells = coarse_copy(occ, grid, 13)
    assert max(coarse.shape) == 13 and coarse_grid.voxel_size == pytest.approx(0.3 / 13)
    expected = np.zeros(coarse.shape, bool)     # brute force: locate every fine centre
    centres = grid.origin + (np.argwhere(occ) + 0.5) * grid.voxel_size
    index = np.floor((centres - coarse_grid.origin) / coarse_grid.voxel_size).astype(int)
    expected[tuple(index.T)] = True
    np.testing.assert_array_equal(coarse, expected)
    np.testing.assert_array_equal(coarse[np.ix_(*cells)] >= occ, True)


def test_hull_keeps_everything_and_bad_keep_is_named(two_blobs):
    grid, occ = two_blobs
    starts, ends = (np.array(x) for x in zip(_ray_along_x(1, 1)))
    kept, info = trim_unconstrained(occ, grid, starts, ends, keep="hull")
    np.testing.assert_array_equal(kept, occ)
    assert info["removed_voxels"] == 0
    with pytest.raises(InputError, match="unconstrained"):
        trim_unconstrained(occ, grid, starts, ends, keep="convex")


def test_fill_cavities_on_the_box_equals_labelling_the_whole_grid():
    from scipy import ndimage
    rng = np.random.default_rng(7)
    for _ in range(20):
        occ = np.zeros((14, 12, 10), bool)
        lo = rng.integers(0, 4, 3)      # a 7^3 block anywhere, touching the border too
        occ[tuple(slice(a, a + 7) for a in lo)] = rng.random((7, 7, 7)) < 0.7
        space, _ = ndimage.label(~occ)          # reference: the whole grid's border
        border = np.unique(np.concatenate([f.ravel() for f in (
            space[0], space[-1], space[:, 0], space[:, -1], space[:, :, 0], space[:, :, -1])]))
        reference = ~np.isin(space, border[border > 0])
        np.testing.assert_array_equal(fill_cavities(occ), reference)



def test_a_far_pin_does_not_stretch_the_inner_solid_into_a_wedge(monkeypatch):
    """A lumpy blob with 20 x 14 detectors: thick lit rays cut its rims, and a few shadowed
    rays then find their nearest hull voxel far out in a flare. Grown in rounds of the
    nearer pins, those rays are blocked without it, and midway keeps less than half the
    flares (as on the convex objects above); taking every pin at once stretched the
    convex hull nearly to the flare's tip."""
    import trimesh
    from data_synth import TwoWallSetup, place_in_volume, segment_visibility

    from shadowcarve import cleanup
    from shadowcarve.carve import auto_footprint
    from shadowcarve.metrics import grid_occupancy
    from shadowcarve.pipeline import exact_hull
    from shadowcarve.voxels import grid_for_volume
    ball = trimesh.creation.icosphere(4, 1.0)
    x, y, z = ball.vertices.T
    lumps = 1 + 0.25 * np.sin(3 * x + 1) * np.cos(2 * y) + 0.15 * np.sin(5 * z)
    g = TwoWallSetup(detector_grid=(20, 14)).geometry()
    blob = place_in_volume(trimesh.Trimesh(ball.vertices * lumps[:, None], ball.faces),
                           g.volume_min, g.volume_max)
    grid = grid_for_volume(g.volume_min, g.volume_max, 64)
    vis = segment_visibility(blob, g.laser_points, g.detector_points)
    ll, ss = np.nonzero(~vis)
    starts, ends = g.laser_points[ll], g.detector_points[ss]
    footprint = auto_footprint(g.laser_points, g.detector_points, grid.voxel_size)
    hull, _ = remove_unsupported(exact_hull(g, vis, grid, footprint), grid, starts, ends,
                                 3, 0.002)
    truth = grid_occupancy(blob, grid)
    midway, info = trim_unconstrained(hull, grid, starts, ends)
    assert info["grown"] >= 1 and info["unblocked"] == 0
    assert _extent(hull, truth) > 15
    assert _extent(midway, truth) <= 0.5 * _extent(hull, truth) + 2.0
    monkeypatch.setattr(cleanup, "GROW_STEP", np.inf)
    wedge, _ = trim_unconstrained(hull, grid, starts, ends)
    assert _extent(wedge, truth) > 0.75 * _extent(hull, truth)


def _brute_rims(occupied, hull, thin, k):
    out = occupied.copy()
    nx, ny, nz = occupied.shape
    for i in range(nx):
        for j in range(ny):
            for m in range(nz):
                if not thin[i, j, m] or hull[i, j, m] or occupied[i, j, m]:
                    continue
                count = 0
                for d in ((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1),
                          (0, 0, -1)):
                    a, b, c = i + d[0], j + d[1], m + d[2]
                    if 0 <= a < nx and 0 <= b < ny and 0 <= c < nz and occupied[a, b, c]:
                        count += 1
                out[i, j, m] = count >= k
    return out


@pytest.mark.parametrize("k", [1, 3, 6])
def test_rims_are_restored_voxel_by_voxel_by_the_rule(k):
    from shadowcarve.cleanup import restore_rims
    rng = np.random.default_rng(k)
    hull = rng.random((9, 8, 7)) < 0.5
    thin = hull | (rng.random(hull.shape) < 0.4)          # thin rays carve less
    occupied = hull & (rng.random(hull.shape) < 0.8)       # the clean-up removes some
    restored, added = restore_rims(occupied, hull, thin, k)
    ref = _brute_rims(occupied, hull, thin, k)
    np.testing.assert_array_equal(restored, ref)
    assert added == int(ref.sum() - occupied.sum())
    # nothing the clean-up removed from the hull comes back
    assert not np.any(restored & hull & ~occupied)


def test_a_notch_is_filled_and_open_space_is_not():
    from shadowcarve.cleanup import restore_rims
    occ = np.zeros((7, 7, 7), bool)
    occ[1:6, 1:6, 1:6] = True
    occ[3, 3, 5] = False                     # a notch in the top face: 5 neighbours
    occ[1, 1, 1] = False                     # a cut corner: 3 neighbours
    hull = occ.copy()
    thin = np.ones_like(occ)                 # thin rays carve nothing
    restored, added = restore_rims(occ, hull, thin)
    assert restored[3, 3, 5] and restored[1, 1, 1]
    assert not restored[3, 3, 6] and not restored[0, 3, 3]     # one face neighbour: open
    assert added == 2
    with pytest.raises(InputError, match="min_neighbours"):
        restore_rims(occ, hull, thin, 7)


@pytest.mark.parametrize("width", [0, 1, 2, 3])
def test_near_surface_holds_the_candidates_within_width_face_steps(width):
    """Brute force: a voxel is within ``width`` face steps of the occupied ones when its
    index is within L1 distance ``width`` of one of theirs (a grid with no obstacles)."""
    from shadowcarve.cleanup import near_surface
    rng = np.random.default_rng(width)
    occupied = np.zeros((9, 8, 7), bool)
    occupied[3:5, 2:6, 3] = True
    occupied[0, 0, 0] = True                     # reaches the corner of the array
    candidates = rng.random(occupied.shape) < 0.6
    idx = np.indices(occupied.shape).reshape(3, -1).T
    d = np.abs(idx[:, None, :] - np.argwhere(occupied)[None]).sum(axis=2).min(axis=1)
    want = (d.reshape(occupied.shape) <= width) & candidates & ~occupied
    np.testing.assert_array_equal(near_surface(occupied, candidates, width), want)
    assert not near_surface(np.zeros_like(occupied), candidates, width).any()


def test_near_surface_names_its_bad_inputs():
    from shadowcarve.cleanup import near_surface
    occupied = np.ones((3, 3, 3), bool)
    with pytest.raises(InputError, match="width"):
        near_surface(occupied, occupied, 1.5)
    with pytest.raises(InputError, match="candidates"):
        near_surface(occupied, occupied[:2], 1)


def test_a_fitted_occupancy_is_trimmed_by_gatings_shadowed_rays_alone(convex_hulls):
    """Lit rays near the sphere that gating left unsure keep their voxels in the hull,
    which blocks them; the trim of a fitted occupancy is the same whether they are unsure
    or decided (they pin nothing), while taken as shadows they would grow it."""
    from dataclasses import replace

    from data_synth import TwoWallSetup, place_in_volume, segment_visibility
    from data_synth.scenes import make_scene

    from shadowcarve.carve import auto_footprint
    from shadowcarve.cleanup import blocked_rays
    from shadowcarve.gating import ShadowRays
    from shadowcarve.method import clean_occupancy
    from shadowcarve.pipeline import exact_hull
    grid, _, truth, _, _ = convex_hulls["sphere"]
    g = TwoWallSetup(laser_grid=(6, 4), detector_grid=(40, 28)).geometry()
    mesh = place_in_volume(make_scene("sphere"), g.volume_min, g.volume_max, fill=0.45)
    vis = segment_visibility(mesh, g.laser_points, g.detector_points)
    ll, ss = (i.ravel() for i in np.indices(vis.shape))
    starts, ends = g.laser_points[ll], g.detector_points[ss]
    near = blocked_rays(ndimage.binary_dilation(truth, iterations=3), grid, starts, ends)
    unsure = (near & vis.ravel()).reshape(vis.shape)
    unsure &= np.random.default_rng(0).random(vis.shape) < 0.3
    footprint = auto_footprint(g.laser_points, g.detector_points, grid.voxel_size)
    occupied = exact_hull(g, vis & ~unsure, grid, footprint)     # the unsure ones uncarved
    decided = ShadowRays.from_visibility(g, vis)
    gated = replace(decided, state=np.where(unsure, 0, decided.state).astype(np.int8))
    kept = {}
    for name, rays in (("decided", decided), ("gated", gated)):
        kept[name] = clean_occupancy(occupied, rays, grid, 3, {}, {}, "midway", fitted=True)
    blocked = blocked_rays(occupied, grid, starts, ends)
    assert blocked[unsure.ravel()].sum() > 200
    np.testing.assert_array_equal(kept["gated"], kept["decided"])
    # the same rays taken as shadows pin the hull's rim and keep more of the flares
    shadows = (~vis | unsure).ravel() & blocked
    grown, _ = trim_unconstrained(occupied, grid, starts[shadows], ends[shadows])
    assert grown.sum() > kept["gated"].sum() + 50
