"""Remove what no evidence supports: occupied fragments that explain no shadow, and the
space no ray constrains.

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

**Unconstrained space.** Behind an object as seen from the laser spots (and in front of it
as seen from the detectors) lies space that every ray through it also crosses the object:
no ray can carve it, so the visual hull carries it as a flare (the umbra), up to tens of
centimetres long. :func:`trim_unconstrained` bounds it by what the shadowed rays pin down:
a shadowed ray that crosses the occupied voxels in a single short run (a grazing ray; it
also crosses a one-voxel dilation of them in one run, so the run is not a remnant of a
rim that thick lit rays cut away) has its blocker in that run. The convex hull of these
pinned voxels, per connected component and within the hull, is the *inner* solid: the
tightest one the rays pin down. It is grown until it blocks the shadowed rays again: a ray
that passes it by more than a voxel pins the voxel of its path nearest to it. A round of
growth takes the nearer pins only (within :data:`GROW_STEP` times their median distance):
a ray whose nearest voxel lies far out in a flare (its rim cut away by thick lit rays) is
often blocked once the nearer pins have grown the solid, and one far pin would otherwise
stretch the convex hull into a wedge to the volume's edge. Between the
inner solid and the visual hull the truth can lie anywhere (a flat plate facing the walls
fills neither flare, a sphere fills part of both); ``midway`` keeps the hull voxels nearer
to the inner solid than to the hull's outside, which halves the worst case of either
guess. A short run is at most ``sqrt(8 R)`` voxels,
R the component's largest inscribed radius in voxels: the chord a ray grazing a ball of
that radius one voxel deep makes.

These rules count in voxels, and the rays do not multiply with the grid: on a grid finer
than :data:`TRIM_SIDE` voxels a side the pins cover the band more sparsely and the result
drifts towards the inner solid (measured in ``benchmarks/run.py --only grids``).
:func:`trim_unconstrained` therefore works on a copy of at most ``TRIM_SIDE``
voxels a side (a coarse voxel is occupied when a fine voxel whose centre it holds is) and
keeps the fine voxels whose coarse voxel it keeps.
"""

import numpy as np
from scipy import ndimage
from scipy.spatial import ConvexHull, QhullError

from ._kernels import first_two_labels, nearest_unblocked, pin_runs
from .errors import InputError
from .voxels import Grid, bounding_box

__all__ = ["component_support", "remove_unsupported", "fill_cavities", "restore_rims",
           "RIM_NEIGHBOURS", "near_surface", "blocked_rays",
           "pinned_voxels",
           "inner_solid", "midway_solid", "coarse_copy", "trim_unconstrained",
           "UNCONSTRAINED", "TRIM_SIDE"]

#: what :func:`trim_unconstrained` keeps of the space no ray constrains
UNCONSTRAINED = ("midway", "inner", "hull")

#: times :func:`trim_unconstrained` grows the inner solid to block the rays it unblocked
MAX_GROWTH = 8

#: ... when at least this many shadowed rays are unblocked (fewer are taken for wrong
#: decisions, as with fragments)
GROW_MIN_RAYS = 3

#: a growth takes the pins of unblocked rays at most this many times the median distance
#: (and at least 2 voxels) from the inner solid; the farther ones wait for the next round
GROW_STEP = 3.0

#: voxels a side of the grid :func:`trim_unconstrained` works on (finer grids: a coarse
#: copy, see the module docstring); the rules' constants hold at this size
TRIM_SIDE = 128


def _rays(occupied, grid, starts, ends):
    occupied = np.asarray(occupied, bool)
    if occupied.shape != grid.shape:
        raise InputError("occupied", f"expected shape {grid.shape}, found {occupied.shape}")
    starts = np.ascontiguousarray(starts, float)
    ends = np.ascontiguousarray(ends, float)
    if starts.ndim != 2 or starts.shape[1:] != (3,) or ends.shape != starts.shape:
        raise InputError("starts", f"expected starts and ends of one shape (N, 3), found "
                                   f"{starts.shape} and {ends.shape}")
    return occupied, starts, ends


def _first_two_labels(labels, grid, starts, ends):
    """(N,) int64 twice: the first two distinct labels > 0 each segment crosses (-1
    where there are fewer)."""
    first = np.empty(len(starts), np.int64)
    second = np.empty(len(starts), np.int64)
    first_two_labels(starts, ends, np.ascontiguousarray(labels).ravel(),
                     np.asarray(grid.origin, float), float(grid.voxel_size), *grid.shape,
                     first, second)
    return first, second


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
    occupied, starts, ends = _rays(occupied, grid, starts, ends)
    labels, n = ndimage.label(occupied)      # face-connected: what marching cubes joins
    labels = labels.astype(np.int32)
    first, second = _first_two_labels(labels, grid, starts, ends)
    alone = (first > 0) & (second < 0)
    support = np.bincount(first[alone], minlength=n + 1).astype(np.int64)
    support[0] = 0
    return labels, support


def blocked_rays(occupied, grid, starts, ends):
    """(N,) bool: which segments cross an ``occupied`` voxel (the segment-voxel rule of
    :mod:`shadowcarve.voxels`).

    Parameters
    ----------
    occupied : (nx, ny, nz) bool
    grid : Grid
    starts, ends : (N, 3) float
        Segments (spot, detector point), metres.
    """
    occupied, starts, ends = _rays(occupied, grid, starts, ends)
    box, sub_grid = grid.crop(occupied)    # the same segments, a smaller grid
    if box is None:
        return np.zeros(len(starts), bool)
    return _first_two_labels(occupied[box].astype(np.int32), sub_grid, starts, ends)[0] > 0


def pinned_voxels(occupied, grid, starts, ends):
    """The occupied voxels a shadowed ray pins down: those of every ray that crosses the
    occupied voxels in one run no longer than ``sqrt(8 R)`` voxels (R: the largest
    inscribed radius of the run's component, voxels) and their one-voxel dilation in one
    run too (see the module docstring).

    Parameters
    ----------
    occupied : (nx, ny, nz) bool
    grid : Grid
    starts, ends : (N, 3) float
        The shadowed rays (spot, detector point), metres.

    Returns
    -------
    pinned : (nx, ny, nz) bool
    labels : (nx, ny, nz) int32
        The face-connected components of ``occupied`` (0 outside).
    """
    occupied, starts, ends = _rays(occupied, grid, starts, ends)
    labels, n = ndimage.label(occupied)
    inscribed = ndimage.maximum(ndimage.distance_transform_edt(occupied), labels,
                                np.arange(n + 1))
    max_run = np.ceil(np.sqrt(8.0 * np.asarray(inscribed, float))).astype(np.int64)
    out = np.zeros(occupied.size, np.uint8)
    nx, ny, nz = grid.shape
    pin_runs(starts, ends, occupied.ravel().view(np.uint8),
             ndimage.binary_dilation(occupied).ravel().view(np.uint8),
             max_run[labels].ravel(), np.asarray(grid.origin, float), float(grid.voxel_size),
             nx, ny, nz, out)
    return out.reshape(grid.shape).view(bool) & occupied, labels.astype(np.int32)


_CORNERS = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], float)


def inner_solid(occupied, pinned, labels):
    """(nx, ny, nz) bool: per component of ``labels``, the occupied voxels whose centre
    lies in the convex hull of the pinned voxels (cubes, in voxel units). A component
    with fewer than 4 pinned voxels is kept whole."""
    inner = np.zeros(occupied.shape, bool)
    for c, box in enumerate(ndimage.find_objects(labels), start=1):
        if box is None:
            continue
        comp = labels[box] == c
        pins = np.argwhere(pinned[box] & comp).astype(float)
        if len(pins) < 4:
            inner[box] |= comp
            continue
        try:        # the pins' hull first, then the cubes of its vertices
            pins = pins[ConvexHull(pins).vertices]
        except QhullError:       # coplanar pins: their cubes are not
            pass
        corners = (pins[:, None, :] + _CORNERS[None]).reshape(-1, 3)
        cells = np.argwhere(comp)
        centres = cells + 0.5
        left = np.flatnonzero(np.all((centres >= corners.min(0)) &
                                     (centres <= corners.max(0)), axis=1))
        eq = ConvexHull(corners).equations
        for f in range(0, len(eq), 64):        # facet by facet, on the cells still in
            e = eq[f:f + 64]
            left = left[np.all(centres[left] @ e[:, :3].T + e[:, 3] <= 1e-9, axis=1)]
        inner[box][tuple(cells[left].T)] = True
    return inner & occupied


def midway_solid(occupied, inner, to_inner=None, to_outside=None):
    """(nx, ny, nz) bool: the ``occupied`` voxels whose centre is no farther from the
    nearest ``inner`` voxel's centre than from the nearest centre outside ``occupied``
    (beyond the grid counts as outside). ``inner`` must be non-empty; ``to_inner`` and
    ``to_outside``, the two distance transforms (voxels), are computed when not given."""
    occupied = np.asarray(occupied, bool)
    inner = np.asarray(inner, bool) & occupied
    if not inner.any():
        raise InputError("inner", "expected at least one voxel of the inner solid")
    if to_inner is None:
        to_inner = ndimage.distance_transform_edt(~inner)
    if to_outside is None:
        to_outside = _to_outside(occupied)
    return occupied & (to_inner <= to_outside)


def _to_outside(occupied):
    """Distance (voxels) of each centre to the nearest centre outside ``occupied``, the
    space beyond the grid included."""
    return ndimage.distance_transform_edt(np.pad(occupied, 1))[1:-1, 1:-1, 1:-1]


def coarse_copy(occupied, grid, side):
    """``occupied`` on a grid of at most ``side`` voxels a side over the same volume.

    Parameters
    ----------
    occupied : (nx, ny, nz) bool
    grid : Grid
    side : int
        Voxels along the longest side of the coarse grid (>= 1).

    Returns
    -------
    coarse : (mx, my, mz) bool
        A coarse voxel is occupied when a fine voxel whose centre it holds is.
    coarse_grid : Grid
        Same origin, voxel ``grid.voxel_size * max(grid.shape) / side`` metres.
    cells : tuple of three (nx,), (ny,), (nz,) int
        The coarse index holding each fine index, per axis: ``coarse[np.ix_(*cells)]``
        is the coarse occupancy on the fine grid.
    """
    occupied = np.asarray(occupied, bool)
    side = int(side)
    if side < 1:
        raise InputError("side", f"expected voxels >= 1, found {side}")
    size = grid.voxel_size * max(grid.shape) / side
    cells = tuple(np.minimum(np.floor((np.arange(n) + 0.5) * grid.voxel_size / size)
                             .astype(np.int64), side - 1) for n in grid.shape)
    coarse = occupied
    for axis, c in enumerate(cells):      # the fine indices of a coarse one are a run
        coarse = np.logical_or.reduceat(coarse, np.flatnonzero(np.r_[True, np.diff(c) > 0]),
                                        axis=axis)
    return coarse, Grid(grid.origin, size, coarse.shape), cells


def trim_unconstrained(occupied, grid, starts, ends, keep="midway", side=TRIM_SIDE):
    """``occupied`` less the space the shadowed rays leave unconstrained (module docstring).

    Parameters
    ----------
    occupied : (nx, ny, nz) bool
        A carving (the visual hull of the rays) or a fitted occupancy.
    grid : Grid
    starts, ends : (N, 3) float
        The shadowed rays, metres.
    keep : {'midway', 'inner', 'hull'}
        midway: the voxels nearer to the inner solid than to the outside of ``occupied``;
        inner: the inner solid; hull: everything (no trimming).
    side : int or None
        On a grid with more voxels a side, trim a coarse copy of this many
        (:func:`coarse_copy`) and keep the fine voxels whose coarse voxel is kept; None:
        trim on ``grid`` itself.

    Returns
    -------
    kept : (nx, ny, nz) bool
    info : dict
        ``pinned`` (voxels the rays pin), ``grown`` (times the inner solid grew to block
        rays), ``unblocked`` (shadowed rays it still does not block), ``removed_voxels``,
        ``trim_shape`` (the shape of the grid it was trimmed on).
    """
    if keep not in UNCONSTRAINED:
        raise InputError("unconstrained", f"expected one of {', '.join(UNCONSTRAINED)}, "
                                          f"found {keep!r}")
    occupied, starts, ends = _rays(occupied, grid, starts, ends)
    if keep == "hull" or not occupied.any():
        return occupied, {"pinned": 0, "grown": 0, "unblocked": 0, "removed_voxels": 0,
                          "trim_shape": grid.shape}
    if side is not None and max(grid.shape) > int(side):
        coarse, coarse_grid, cells = coarse_copy(occupied, grid, side)
        kept, info = trim_unconstrained(coarse, coarse_grid, starts, ends, keep, None)
        kept = occupied & kept[np.ix_(*cells)]
        return kept, dict(info, removed_voxels=int(occupied.sum() - kept.sum()))
    box, sub_grid = grid.crop(occupied)    # the same rays, a smaller grid
    sub = occupied[box]
    pinned, labels = pinned_voxels(sub, sub_grid, starts, ends)
    n_pinned = int(pinned.sum())
    to_outside = _to_outside(sub) if keep == "midway" else None
    for grown in range(MAX_GROWTH + 1):
        inner = inner_solid(sub, pinned, labels)
        to_inner = ndimage.distance_transform_edt(~inner)
        kept_sub = midway_solid(sub, inner, to_inner, to_outside) if keep == "midway" \
            else inner
        # a shadowed ray that passes the trimmed solid by more than a voxel: its blocker
        # is in the part removed; pin the voxel of its path nearest the inner solid and
        # grow. (Passing within a voxel, it grazes a rim thick lit rays cut away; a
        # handful of such rays are taken for wrong decisions, as with fragments.)
        missed = np.empty(len(starts), np.int64)
        nearest_unblocked(starts, ends, sub.ravel().view(np.uint8),
                          ndimage.binary_dilation(kept_sub).ravel().view(np.uint8),
                          to_inner.ravel(),
                          np.asarray(sub_grid.origin, float), float(grid.voxel_size),
                          *sub.shape, missed)
        missed = missed[missed >= 0]
        if len(missed) < GROW_MIN_RAYS or grown == MAX_GROWTH:
            break
        far = to_inner.ravel()[missed]
        pinned.ravel()[missed[far <= max(2.0, GROW_STEP * np.median(far))]] = True
    kept = np.zeros_like(occupied)
    kept[box] = kept_sub
    return kept, {"pinned": n_pinned, "grown": grown, "unblocked": int(len(missed)),
                  "removed_voxels": int(occupied.sum() - kept.sum()),
                  "trim_shape": grid.shape}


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
    occupied, starts, ends = _rays(occupied, grid, starts, ends)
    box, sub_grid = grid.crop(occupied)    # the same rays, a smaller grid
    if box is None:
        return occupied.copy(), {"components": 0, "removed": 0, "removed_voxels": 0,
                                 "kept_support": []}
    labels, support = component_support(occupied[box], sub_grid, starts, ends)
    n = len(support) - 1
    keep = (support >= min_rays) & (support >= min_fraction * support.max())
    keep[0] = False
    if n and not keep.any():
        keep[1 + int(np.argmax(support[1:]))] = True
    kept = np.zeros_like(occupied)
    kept[box] = keep[labels]
    info = {"components": int(n), "removed": int(n - keep.sum()),
            "removed_voxels": int(np.count_nonzero(occupied) - np.count_nonzero(kept)),
            "kept_support": sorted((int(s) for s in support[keep]), reverse=True)}
    return kept, info


#: face neighbours (of 6) in the cleaned occupancy that a voxel carved by the rims of thick
#: lit rays alone needs to be restored (:func:`restore_rims`)
RIM_NEIGHBOURS = 3


def restore_rims(occupied, hull, thin, min_neighbours=RIM_NEIGHBOURS):
    """``occupied`` with the voxels that only the rims of thick lit rays carved restored
    where they fill a notch of its surface.

    A thick ray is a cone (the detector's pixel seen from the spot) so that the rays of a
    spot cover the volume without gaps; a lit cone grazing the object also carves the
    voxels just inside it whose centres lie within its radius, which erodes the surface
    by up to that radius. A voxel carved by the cones but not by the rays as thin as they
    are (outside ``hull``, inside ``thin``) is restored when at least ``min_neighbours``
    of its six face neighbours are occupied: one voxel deep, where the erosion left a
    step or a notch, not where the cones carve open space.

    Parameters
    ----------
    occupied : (nx, ny, nz) bool
        The cleaned occupancy (a subset of ``hull``).
    hull : (nx, ny, nz) bool
        The carving with thick rays (:attr:`shadowcarve.carving.Carving.occupied`).
    thin : (nx, ny, nz) bool
        The carving with the lit rays thin (:attr:`~shadowcarve.carving.Carving.thin_occupied`).
    min_neighbours : int
        1 to 6.

    Returns
    -------
    restored : (nx, ny, nz) bool
    added : int
    """
    if not 1 <= int(min_neighbours) <= 6:
        raise InputError("min_neighbours", f"expected 1 to 6 face neighbours, found "
                                           f"{min_neighbours}")
    occupied = np.asarray(occupied, bool)
    cross = ndimage.generate_binary_structure(3, 1).astype(np.int8)
    cross[1, 1, 1] = 0
    neighbours = ndimage.convolve(occupied.astype(np.int8), cross, mode="constant")
    add = np.asarray(thin, bool) & ~np.asarray(hull, bool) & ~occupied & (
        neighbours >= int(min_neighbours))
    return occupied | add, int(add.sum())


def near_surface(occupied, candidates, width):
    """The ``candidates`` outside ``occupied`` within ``width`` face steps of it.

    A voxel is ``d`` face steps from ``occupied`` when the shortest path of face
    neighbours from an occupied voxel to it has ``d`` steps (the L1 distance between voxel
    indices, on a grid with no obstacles): ``width`` dilations by the six-neighbour cross.

    Parameters
    ----------
    occupied, candidates : (nx, ny, nz) bool
    width : int
        >= 0 (0: none).

    Returns
    -------
    near : (nx, ny, nz) bool
        Inside ``candidates``, outside ``occupied``.
    """
    occupied, candidates = np.asarray(occupied, bool), np.asarray(candidates, bool)
    if occupied.shape != candidates.shape or occupied.ndim != 3:
        raise InputError("candidates", f"expected a 3D mask of the shape of occupied "
                                       f"{occupied.shape}, found {candidates.shape}")
    if int(width) != width or width < 0:
        raise InputError("width", f"expected a whole number of voxels >= 0, found {width!r}")
    if width == 0 or not occupied.any():
        return np.zeros_like(occupied)
    box = bounding_box(occupied, int(width))
    grown = np.zeros_like(occupied)
    grown[box] = ndimage.binary_dilation(occupied[box], iterations=int(width))
    return grown & candidates & ~occupied


def fill_cavities(occupied):
    """(nx, ny, nz) bool: ``occupied`` with enclosed cavities filled.

    Voxels inside an object that no ray crosses are unobserved, not occupied; a cavity of
    such voxels enclosed by occupied ones would give the mesh an inner shell.
    """
    occupied = np.asarray(occupied, bool)
    box = bounding_box(occupied)   # grown by one voxel: all beyond it is outside
    filled = occupied.copy()
    if box is None:
        return filled
    space, n = ndimage.label(~occupied[box])   # components of the rest
    outside = np.zeros(n + 1, bool)          # components that reach the box's border
    for face in (space[0], space[-1], space[:, 0], space[:, -1], space[:, :, 0],
                 space[:, :, -1]):
        outside[face.ravel()] = True
    outside[0] = False                        # label 0: the occupied voxels
    filled[box] = ~outside[space]
    return filled
