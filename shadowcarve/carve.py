"""The carve method: gate a stack into shadow rays and carve them (:mod:`shadowcarve.carving`).

The carving mode is chosen from the data (:func:`auto_mode`); the pipeline's ``run``
cleans the carving (:func:`shadowcarve.method.clean_occupancy`). Also the carving's files:
the occupied voxels as an Open3D voxel grid (``.ply``) and the per-voxel evidence
(``.npz``).
"""

import time

import numpy as np

from .carving import MODES, Carving, auto_footprint, carve, count_ray_evidence
from .cleanup import TRIM_SIDE, fill_cavities, restore_rims
from .errors import InputError
from .gating import gate_stack, is_photon_counts
from .io import atomic_path, opens_paths
from .memory import check_allocation
from .method import (MIN_SUPPORT, MethodOutput, check_trim_side, clean_occupancy,
                     passes_options_to)
from .voxels import default_volume, grid_for_volume

__all__ = ["Carving", "count_ray_evidence", "carve", "carve_stack", "auto_footprint", "auto_mode", "to_open3d", "write_voxel_grid",
           "write_evidence", "read_voxel_grid", "is_voxel_grid_file", "run", "carve_output"]


def to_open3d(carving, color=(0.7, 0.7, 0.7)):
    """The occupied voxels as an ``open3d.geometry.VoxelGrid``.

    ``origin`` and ``voxel_size`` are in metres, so voxel centres are
    ``origin + (index + 0.5) * voxel_size``.
    """
    import open3d as o3d

    grid = carving.grid
    idx = np.argwhere(carving.occupied)
    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(grid.origin + (idx + 0.5) * grid.voxel_size)
    pcd.colors = o3d.utility.Vector3dVector(np.tile(np.asarray(color, float), (len(idx), 1)))
    return o3d.geometry.VoxelGrid.create_from_point_cloud_within_bounds(
        pcd, grid.voxel_size, grid.origin, grid.upper)


def write_voxel_grid(carving, path):
    """Write the occupied voxels with ``open3d.io.write_voxel_grid`` (PLY), atomically."""
    import open3d as o3d

    if not str(path).lower().endswith(".ply"):
        raise InputError(f"voxel grid path '{path}': expected a .ply file name")
    vg = to_open3d(carving)
    with atomic_path(path) as tmp:
        if not o3d.io.write_voxel_grid(tmp, vg, write_ascii=False):
            raise OSError(f"could not write the voxel grid to {path}")


def read_voxel_grid(path):
    """The occupied voxels of a ``VoxelGrid`` PLY (as :func:`write_voxel_grid` writes it).

    Returns
    -------
    occupied : (nx, ny, nz) bool
        Over the voxels' bounding box.
    origin : (3,) float
        The corner of voxel (0, 0, 0) of ``occupied``, metres.
    voxel_size : float
        Metres.
    """
    import open3d as o3d
    vg = o3d.io.read_voxel_grid(str(path))
    idx = np.array([v.grid_index for v in vg.get_voxels()], dtype=np.int64).reshape(-1, 3)
    if len(idx) == 0:
        raise InputError("path", f"'{path}': a voxel grid with no voxels")
    lo = idx.min(axis=0)
    size = idx.max(axis=0) - lo + 1
    check_allocation("path", int(np.prod(size)), f"the {tuple(size)} voxels of '{path}'")
    occupied = np.zeros(tuple(size), bool)
    occupied[tuple((idx - lo).T)] = True
    return occupied, np.asarray(vg.origin) + lo * vg.voxel_size, float(vg.voxel_size)


def is_voxel_grid_file(path):
    """True for a PLY file that holds an Open3D ``VoxelGrid`` (not a mesh)."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(512)
    except OSError:
        return False
    return head.startswith(b"ply") and b"element voxel_size" in head


def write_evidence(carving, rays, path, calibration=None):
    """Write the per-voxel evidence (and the per-ray decisions) to ``.npz``, atomically.

    Fields: ``lit``, ``shadow`` (nx, ny, nz) uint32; ``occupied``, ``unobserved``
    (nx, ny, nz) bool; ``log_odds`` (robust mode); ``origin`` (3,), ``voxel_size``;
    ``ray_state`` (L, S) int8 (+1 lit, -1 shadowed, 0 unknown), ``ray_evidence`` (L, S)
    nats, ``alpha``; with a ``calibration``
    (:class:`shadowcarve.calibration.Calibration`) its ``calibration_*`` arrays (delay,
    detector offsets, spot positions, bad points; seconds, metres).
    """
    if not str(path).lower().endswith(".npz"):
        raise InputError(f"evidence path '{path}': expected a .npz file name")
    data = dict(lit=carving.lit, shadow=carving.shadow, occupied=carving.occupied,
                unobserved=carving.unobserved, origin=carving.grid.origin,
                voxel_size=carving.grid.voxel_size, mode=np.array(carving.mode),
                ray_state=rays.state, ray_evidence=rays.evidence, alpha=rays.alpha)
    if carving.log_odds is not None:
        data["log_odds"] = carving.log_odds
    if calibration is not None:
        data.update(calibration.as_arrays())
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **data)


#: ``mode='auto'`` carves robustly when more than this fraction of the rays is unknown or
#: lit with less confidence than a sure ray's (see :func:`auto_mode`)
AUTO_ROBUST_FRACTION = 0.005


def auto_mode(rays, photon_counts, miss_prob=0.01):
    """The carving mode the data call for.

    Expected (noiseless) counts decide every ray right: ``'exact'``. Photon counts may
    not: ``'robust'`` when more than :data:`AUTO_ROBUST_FRACTION` of the rays are unknown
    or lit with evidence below ``log(1/miss_prob - 1)`` nats (a lit ray less sure than the
    robust mode's floor), else ``'exact'``: when every decision is sure, robust carving
    only keeps voxels a sure lit ray rules out.

    Parameters
    ----------
    rays : ShadowRays
    photon_counts : bool
        From :func:`shadowcarve.gating.is_photon_counts`.
    miss_prob : float
    """
    if not photon_counts:
        return "exact"
    sure = np.log(1.0 / miss_prob - 1.0)
    weak = ((rays.state == 0) | ((rays.state > 0) & (rays.evidence < sure)))[rays.considered]
    return "robust" if weak.size and weak.mean() > AUTO_ROBUST_FRACTION else "exact"


@passes_options_to(carve)
@opens_paths
def carve_stack(stack, resolution=128, volume=None, mode="auto", tof=True, alpha=None,
                gate_sigmas=3.0, min_evidence=3.0, reference=None, progress=None,
                ambient=None, **carve_options):
    """Gate a stack into shadow rays and carve them: the main job, as one call.

    Parameters
    ----------
    stack : TransientStack
    resolution : int
        Voxels along the longest side of the volume.
    volume : ((3,) float, (3,) float), optional
        ``(volume_min, volume_max)`` in metres; default :func:`default_volume`.
    mode : {'auto', 'exact', 'robust'}
        ``'auto'``: :func:`auto_mode`, from the data: exact for expected (noiseless) counts
        and for photon counts whose decisions are all sure, robust for photon counts
        (integer-valued transients, whatever their dtype:
        :func:`shadowcarve.gating.is_photon_counts`) with unknown or weak rays.
    tof : bool
        Gate with time of flight (False: intensity only).
    alpha, gate_sigmas, min_evidence, reference, progress, ambient
        See :func:`shadowcarve.gating.gate_stack` (the stack's measured response, if any,
        is used: :meth:`~shadowcarve.io.TransientStack.with_response` sets another).
    **carve_options
        Passed to :func:`carve`.

    Returns
    -------
    rays : ShadowRays
    carving : Carving
    timings : dict
        Seconds spent in gating and carving.
    """
    if mode not in MODES + ("auto",):
        raise InputError("mode", f"expected 'auto', 'exact' or 'robust', found {mode!r}")
    vmin, vmax = default_volume(stack.geometry) if volume is None else volume
    grid = grid_for_volume(vmin, vmax, resolution)
    t = time.perf_counter()
    rays = gate_stack(stack, alpha=alpha, tof=tof, gate_sigmas=gate_sigmas,
                      min_evidence=min_evidence, reference=reference, progress=progress,
                      ambient=ambient)
    t_gate = time.perf_counter() - t
    if mode == "auto":
        mode = auto_mode(rays, is_photon_counts(stack), carve_options.get("miss_prob", 0.01))
    t = time.perf_counter()
    carving = carve(rays, grid, mode=mode, **carve_options)
    t_carve = time.perf_counter() - t
    return rays, carving, {"gating": t_gate, "carving": t_carve}


@passes_options_to(carve_stack)
def run(stack, *, resolution, volume, tof, progress, min_support=MIN_SUPPORT,
        unconstrained="midway", trim_side=TRIM_SIDE, **options):
    """The carve method (:data:`shadowcarve.pipeline.METHODS`): :func:`carve_stack`, then
    the carving cleaned (:func:`carve_output`).

    Parameters
    ----------
    stack, resolution, volume, tof, progress
        As for :func:`carve_stack`.
    min_support, unconstrained, trim_side
        The clean-up (:func:`shadowcarve.method.clean_occupancy`).
    **options
        :func:`carve_stack`'s (and :func:`carve`'s) options.

    Returns
    -------
    output : MethodOutput
    """
    check_trim_side(trim_side)
    rays, carving, timings = carve_stack(stack, resolution=resolution, volume=volume,
                                         tof=tof, progress=progress, **options)
    return carve_output(rays, carving, timings, min_support, unconstrained, trim_side)


def carve_output(rays, carving, timings, min_support, unconstrained, trim_side):
    """The carve method's output: the carving cleaned
    (:func:`shadowcarve.method.clean_occupancy`), and where rays are thick the voxels only
    their rims carved restored in the notches of its surface
    (:func:`shadowcarve.cleanup.restore_rims`)."""
    settings = {"mode": carving.mode, "footprint_m": carving.params["footprint_m"],
                "min_support": int(min_support)}
    occupied = clean_occupancy(carving.occupied, rays, carving.grid, min_support,
                               settings, timings, unconstrained, trim_side=trim_side)
    if carving.thin_occupied is not None:
        occupied, settings["rim_voxels_restored"] = restore_rims(
            occupied, carving.occupied, carving.thin_occupied)
    return MethodOutput(grid=carving.grid, field=fill_cavities(occupied), level=0.5,
                        occupied=occupied, unobserved=carving.unobserved, result=carving,
                        rays=rays, timings=timings, settings=settings)
