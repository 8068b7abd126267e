"""Remove what no evidence supports: occupied fragments that explain no shadow.

A carving (or any occupancy volume) keeps every voxel that no lit ray rules out. Where the
rays are sparse, e.g. near the volume's edges, that leaves fragments: small groups of
voxels that every shadowed ray through them also crosses the object itself. Such a
fragment explains no measurement; removing it changes no ray's predicted state.

The rule, per connected component (face-connected) of the occupied voxels: its **support**
is the number of shadowed rays that cross it and no other component. A component with
support below ``min_rays`` is removed. A second object in the scene casts shadows of its
own (rays blocked by it alone), so it keeps its support and stays; a cavity-free object
cut into two by a sliver of unobserved voxels also keeps both halves when each half alone
blocks some rays. Rays are traversed with the exact segment-voxel rule
(:mod:`shadowcarve.voxels`).
"""

import numpy as np
from scipy import ndimage

from ._kernels import first_two_labels
from .errors import InputError

__all__ = ["component_support", "remove_unsupported", "fill_cavities"]


def component_support(occupied, grid, starts, ends):
    """Label the occupied components and count the rays that cross exactly one of them.

    Parameters
    ----------
    occupied : (nx, ny, nz) bool
    grid : Grid
    starts, ends : (N, 3) float
        The shadowed rays (spot, detector point), metres.

    Returns
    -------
    labels : (nx, ny, nz) int32
        0 outside, 1..n the components (face-connected, 6-neighbourhood: voxels that touch
        only at an edge or a corner give separate surfaces in marching cubes).
    support : (n + 1,) int64
        ``support[c]``: rays that cross component c and no other; ``support[0] = 0``.
    """
    occupied = np.asarray(occupied, bool)
    if occupied.shape != grid.shape:
        raise InputError("occupied", f"expected shape {grid.shape}, found {occupied.shape}")
    starts = np.ascontiguousarray(starts, float)
    ends = np.ascontiguousarray(ends, float)
    if starts.ndim != 2 or starts.shape[1:] != (3,) or ends.shape != starts.shape:
        raise InputError("starts", f"expected starts and ends of one shape (N, 3), found "
                                   f"{starts.shape} and {ends.shape}")
    labels, n = ndimage.label(occupied)      # face-connected: what marching cubes joins
    labels = labels.astype(np.int32)
    first = np.empty(len(starts), np.int64)
    second = np.empty(len(starts), np.int64)
    nx, ny, nz = grid.shape
    first_two_labels(starts, ends, labels.ravel(), np.asarray(grid.origin, float),
                float(grid.voxel_size), nx, ny, nz, first, second)
    alone = (first > 0) & (second < 0)
    support = np.bincount(first[alone], minlength=n + 1).astype(np.int64)
    support[0] = 0
    return labels, support


def remove_unsupported(occupied, grid, starts, ends, min_rays=3, min_fraction=0.0):
    """Drop the occupied components that fewer than ``min_rays`` shadowed rays need, or
    fewer than ``min_fraction`` of the rays the best-supported component needs.

    Parameters
    ----------
    occupied : (nx, ny, nz) bool
    grid : Grid
    starts, ends : (N, 3) float
        Shadowed rays, metres.
    min_rays : int
        Support a component needs to stay (see the module docstring). The best-supported
        component always stays.
    min_fraction : float
        Support relative to the best-supported component's that a component needs too
        (e.g. 0.002: a second object explains its own shadows by the thousand; a sliver of
        the hull that thick lit rays cut off the object explains a handful).

    Returns
    -------
    kept : (nx, ny, nz) bool
    info : dict
        ``components`` (before), ``removed``, ``removed_voxels``, ``kept_support`` (the
        support of each kept component, largest first).
    """
    if not (np.isfinite(min_rays) and min_rays >= 0):
        raise InputError("min_rays", f"expected a count >= 0, found {min_rays}")
    if not (np.isfinite(min_fraction) and 0 <= min_fraction <= 1):
        raise InputError("min_fraction", f"expected a fraction in [0, 1], found {min_fraction}")
    labels, support = component_support(occupied, grid, starts, ends)
    n = len(support) - 1
    keep = (support >= min_rays) & (support >= min_fraction * support.max())
    keep[0] = False
    if n and not keep.any():
        keep[1 + int(np.argmax(support[1:]))] = True
    kept = keep[labels]
    info = {"components": int(n), "removed": int(n - keep.sum()),
            "removed_voxels": int(np.count_nonzero(occupied) - np.count_nonzero(kept)),
            "kept_support": sorted((int(s) for s in support[keep]), reverse=True)}
    return kept, info


def fill_cavities(occupied):
    """(nx, ny, nz) bool: ``occupied`` with enclosed cavities filled.

    Voxels inside an object that no ray crosses are unobserved, not occupied; a cavity of
    such voxels enclosed by occupied ones would give the mesh an inner shell.
    """
    space, n = ndimage.label(~np.asarray(occupied, bool))   # components of the rest
    outside = np.zeros(n + 1, bool)          # components that reach the grid border
    for face in (space[0], space[-1], space[:, 0], space[:, -1], space[:, :, 0],
                 space[:, :, -1]):
        outside[face.ravel()] = True
    outside[0] = False                        # label 0: the occupied voxels
    return ~outside[space]
