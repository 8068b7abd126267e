import numpy as np
import pytest

from conftest import segment_in_boxes
from shadowcarve import InputError
from shadowcarve.voxels import Grid, grid_for_volume, segment_voxel_lists


def brute_force_crossed(a, b, grid, min_length=1e-9):
    """Voxels whose half-open cube the segment a -> b meets over a positive length."""
    lo = grid.centers().reshape(-1, 3) - grid.voxel_size / 2
    hi = lo + grid.voxel_size
    d = b - a
    enter, leave = segment_in_boxes(a, d, lo, hi)
    return set(np.flatnonzero((leave - enter) * np.linalg.norm(d) > min_length).tolist())


def test_dda_matches_brute_force_on_random_segments():
    grid = Grid(origin=[-0.4, -0.3, -0.2], voxel_size=0.1, shape=(8, 6, 5))
    rng = np.random.default_rng(0)
    a = rng.uniform(-0.7, 0.7, (400, 3))
    b = rng.uniform(-0.7, 0.7, (400, 3))
    b[:50] = a[:50] + rng.uniform(-0.05, 0.05, (50, 3))    # short segments, some inside
    off, idx, t0, t1 = segment_voxel_lists(a, b, grid)
    for r in range(len(a)):
        got = idx[off[r]:off[r + 1]]
        assert len(set(got.tolist())) == len(got)            # each voxel once
        assert set(got.tolist()) == brute_force_crossed(a[r], b[r], grid)
        # the pieces tile the clipped part of the segment, in order
        seg_t0, seg_t1 = t0[off[r]:off[r + 1]], t1[off[r]:off[r + 1]]
        assert np.all(np.diff(seg_t0) > 0)
        np.testing.assert_allclose(seg_t0[1:], seg_t1[:-1], atol=1e-12)


def test_ties_follow_the_half_open_rule():
    # voxel size and coordinates exact in binary, so ties are exact
    grid = Grid(origin=[0, 0, 0], voxel_size=0.125, shape=(4, 4, 4))
    nz = ny = 4
    flat = lambda i, j, k: (i * ny + j) * nz + k  # noqa: E731
    cases = [
        # along x in the face y = 0.25 (between j = 1 and j = 2), mid-voxel in z
        ([-0.1, 0.25, 0.0625], [0.6, 0.25, 0.0625], {flat(i, 2, 0) for i in range(4)}),
        # along x on the edge y = 0.25, z = 0.25: the voxel above both faces
        ([-0.1, 0.25, 0.25], [0.6, 0.25, 0.25], {flat(i, 2, 2) for i in range(4)}),
        # through the grid's corners on the main diagonal: only the diagonal voxels
        ([-0.1, -0.1, -0.1], [0.6, 0.6, 0.6], {flat(i, i, i) for i in range(4)}),
        # in the grid's upper face x = 0.5: outside (half-open)
        ([0.5, -0.1, 0.0625], [0.5, 0.6, 0.0625], set()),
        # in the lower face x = 0: inside
        ([0.0, -0.1, 0.0625], [0.0, 0.6, 0.0625], {flat(0, j, 0) for j in range(4)}),
        # a segment that ends exactly on a face crosses nothing beyond it
        ([0.0625, 0.0625, 0.0625], [0.25, 0.0625, 0.0625], {flat(0, 0, 0), flat(1, 0, 0)}),
        # missing the grid
        ([-1, -1, -1], [-0.5, 2, 0], set()),
    ]
    a = np.array([c[0] for c in cases], float)
    b = np.array([c[1] for c in cases], float)
    off, idx, _, _ = segment_voxel_lists(a, b, grid)
    for r, (_, _, want) in enumerate(cases):
        assert set(idx[off[r]:off[r + 1]].tolist()) == want, cases[r]


def test_grid_for_volume():
    g = grid_for_volume([0, 0, 0], [1.0, 0.5, 0.26], 10)
    assert g.voxel_size == pytest.approx(0.1) and g.shape == (10, 5, 3)
    c = g.centers()
    np.testing.assert_allclose(c[0, 0, 0], [0.05, 0.05, 0.05])
    np.testing.assert_allclose(c[9, 4, 2], [0.95, 0.45, 0.25])
    for bad in (0, -3, 2.5):
        with pytest.raises(InputError, match="resolution"):
            grid_for_volume([0, 0, 0], [1, 1, 1], bad)
    with pytest.raises(InputError, match="volume"):
        grid_for_volume([0, 0, 0], [1, 0, 1], 10)


def test_grid_refuses_more_voxels_than_int64_indices():
    with pytest.raises(InputError, match="shape: expected at most 2\\*\\*63 - 1 voxels"):
        Grid(origin=[0, 0, 0], voxel_size=1.0, shape=(2**21, 2**21, 2**21))
    big = Grid(origin=[0, 0, 0], voxel_size=1.0, shape=(2**21, 2**21, 2**20))
    assert big.n_voxels == 2**62 and isinstance(big.n_voxels, int)


def test_segment_lists_check_the_segments():
    grid = Grid(origin=[0, 0, 0], voxel_size=0.25, shape=(4, 4, 4))
    a = np.zeros((5, 3))
    for starts, ends, param in ((a, np.ones((4, 3)), "ends"), (a[:, :2], a[:, :2], "starts"),
                                (a, np.ones(3), "ends"), ([[0, 0, np.nan]], [[1, 1, 1]],
                                                          "starts")):
        with pytest.raises(InputError) as err:
            segment_voxel_lists(starts, ends, grid)
        assert err.value.param == param


def test_bounding_box_and_crop_match_the_extremes_of_the_true_voxels():
    from shadowcarve.voxels import bounding_box
    grid = Grid(origin=[-0.4, -0.3, -0.2], voxel_size=0.1, shape=(9, 7, 6))
    rng = np.random.default_rng(3)
    for margin in (0, 1, 2):
        occ = np.zeros(grid.shape, bool)
        occ[tuple(rng.integers(0, grid.shape, size=(4, 3)).T)] = True
        ijk = np.argwhere(occ)
        lo = np.maximum(ijk.min(0) - margin, 0)
        hi = np.minimum(ijk.max(0) + 1 + margin, grid.shape)
        box, sub = grid.crop(occ, margin)
        assert box == bounding_box(occ, margin)
        assert [(b.start, b.stop) for b in box] == list(zip(lo.tolist(), hi.tolist()))
        assert sub.shape == tuple((hi - lo).tolist()) and sub.voxel_size == grid.voxel_size
        # a voxel's centre is the same point in both grids
        np.testing.assert_allclose(sub.centers()[0, 0, 0], grid.centers()[tuple(lo)])
    assert grid.crop(np.zeros(grid.shape, bool)) == (None, None)
    with pytest.raises(InputError, match="occupied"):
        grid.crop(np.zeros((2, 2, 2), bool))
