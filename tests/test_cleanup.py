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
