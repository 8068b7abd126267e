"""The reconstruction pipeline: one function from a stack to a scored-ready result.

Every caller (the ``carve`` and ``backproject`` commands, ``compare``, the benchmarks and
the demo) goes through :func:`reconstruct`::

    stack --calibration--> stack --method--> field on a voxel grid --level--> occupied
    voxels --mesh--> Reconstruction

The calibration (:mod:`shadowcarve.calibration`) is on by default (``calibrate='auto'``):
it estimates the stack's delay, detector offsets, spot positions and bad detector
points from its direct pulses and corrects what beats the written values clearly.

A reconstruction method is one module with a function
``run(stack, *, resolution, volume, tof, progress, **options) -> MethodOutput`` and one
entry in :data:`METHODS`. The pipeline builds nothing a method does not need: the mesh
only when asked for, the exact hull only when the true visibility is given.
"""

import os
import time
from dataclasses import dataclass, replace
from typing import Callable

import numpy as np
from scipy import ndimage
from scipy.special import ndtr
from .progress import progress_bar

from ._kernels import n_chunks
from .auto import run as run_auto
from .backproject import run as run_backproject
from .calibration import (Calibration, apply_calibration, calibrate_stack,
                          measured_response, residuals, summary_lines)
from .carve import run as run_carve, write_evidence, write_voxel_grid
from .carving import auto_footprint, carve
from .cleanup import fill_cavities, remove_unsupported
from .consistency import consistency_notes
from .errors import InputError
from .geometry import irf_sigma
from .gating import (FEW_PHOTONS, ShadowRays, estimate_photon_level, gate_stack,
                     is_photon_counts, photon_level)
from .io import (DEFAULT_COMPRESSION, atomic_path, opens_paths, output_set, read_any,
                 read_irf, stack_format_of, write_irf, write_stack)
from .likelihood import run as run_likelihood, write_fit
from .memory import check_allocation
from .method import MIN_SUPPORT_FRACTION, MethodOutput, method_options
from .mesh import MESH_EXTENSIONS, EmptyVolumeError, volume_mesh, write_mesh
from .voxels import bounding_box, default_volume, grid_for_volume, ray_spacing, rays_in_box

__all__ = ["Method", "MethodOutput", "Reconstruction", "METHODS", "reconstruct",
           "exact_hull", "write_reconstruction", "check_outputs", "check_volume", "summary",
           "reconstruct_file", "check_memory", "empty_cause", "calibrated", "calibrate_file",
           "photon_line", "auto_resolution", "DEFAULT_RESOLUTION"]

#: smoothing before marching cubes (voxels) when none is given
DEFAULT_SMOOTH = {"auto": 1.0, "carve": 1.0, "likelihood": 1.0, "backproject": 0.0}

#: file name endings of the outputs :func:`write_reconstruction` writes, by parameter
OUTPUT_TYPES = {"mesh_path": MESH_EXTENSIONS, "voxels_path": (".ply",),
                "evidence_path": (".npz",), "field_path": (".npy",)}


@dataclass(frozen=True, eq=False)
class Reconstruction(MethodOutput):
    """A :class:`MethodOutput` with its method's name and its mesh.

    Attributes
    ----------
    method : str
    mesh : trimesh.Trimesh or None
        Metres; None when nothing is occupied or the mesh was not asked for.
    notes : tuple of str
        Warnings worth a user's attention (sparse rays, alpha from a weak estimate).
    calibration : Calibration or None
        What the calibration estimated and applied (:mod:`shadowcarve.calibration`).
    empty : (str or None, str, bool) or None
        Where a mesh was asked for and none came out (nothing occupied), why
        (:func:`empty_cause`): the parameter to blame, a sentence, and whether a setting
        (not the scene) is the cause; else None.
    """

    method: str = ""
    mesh: object = None
    notes: tuple = ()
    calibration: object = None
    empty: tuple = None


@dataclass(frozen=True)
class Method:
    """A registered reconstruction method.

    Attributes
    ----------
    name : str
    run : callable
        ``run(stack, *, resolution, volume, tof, progress, **options) -> MethodOutput``.
    summary : str
    command : str
        The command that runs it: ``'carve'`` (one of its ``--method`` choices) or its own.
    bytes_per_voxel : int
        About how much memory the method needs per voxel of the grid, beyond the
        per-thread accumulation volumes (8 bytes per voxel and thread); checked before
        any work starts (:func:`shadowcarve.memory.check_allocation`).
    """

    name: str
    run: Callable
    summary: str
    command: str = "carve"
    bytes_per_voxel: int = 96

    @property
    def options(self):
        """(str, ...) the keyword options ``run`` takes beyond the common ones, from its
        signature (:func:`shadowcarve.method.method_options`)."""
        return method_options(self.run)


#: name -> Method; add a method by adding an entry here. The carve command runs the
#: methods whose ``command`` is ``'carve'`` (its ``--method`` choices).
METHODS = {
    "carve": Method("carve", run_carve,
                    "ToF-gated shadow rays carve the visual hull (exact or robust)"),
    "backproject": Method("backproject", run_backproject,
                          "normalised linear backprojection of the shadow transient",
                          command="backproject"),
    "likelihood": Method("likelihood", run_likelihood,
                         "occupancy fitted to the whole transient (Poisson likelihood)"),
    #: the default: carving, or the likelihood fit where gating leaves rays unsure
    "auto": Method("auto", run_auto,
                   "carve, or likelihood where more than 0.5 % of the rays are unsure"),
}


@opens_paths
def reconstruct(stack, method="auto", *, resolution=None, volume=None, tof=True,
                smooth=None, mesh=True, progress=None, calibrate="auto", **options):
    """Calibrate a stack, reconstruct it with one method and mesh the result.

    Parameters
    ----------
    stack : TransientStack
    method : str
        A key of :data:`METHODS`.
    resolution : int, optional
        Voxels along the longest side of the volume; default :func:`auto_resolution`
        (:data:`DEFAULT_RESOLUTION`, coarser on sparse detector grids), and
        :data:`LOW_LIGHT_RESOLUTION` for the methods that fit the likelihood below
        :data:`LOW_LIGHT_PHOTONS` per unoccluded ray; a note says so.
    volume : ((3,) float, (3,) float), optional
        ``(volume_min, volume_max)`` in metres; default
        :func:`shadowcarve.voxels.default_volume`.
    tof : bool
        Use time of flight (False: intensity only).
    smooth : float, optional
        Gaussian smoothing of the field before marching cubes, standard deviation in
        voxels; default :data:`DEFAULT_SMOOTH` of the method (0: none).
    mesh : bool
        Extract the mesh (marching cubes).
    progress : bool or None
        None: on a terminal only (:mod:`shadowcarve.progress`).
    calibrate : {'auto', 'none', 'time', 'full'} or Calibration
        The self-calibration (:func:`shadowcarve.calibration.calibrate_stack`): ``'auto'``
        applies what the data determine clearly, ``'time'`` the delay and detector
        offsets, ``'full'`` also the spot positions, ``'none'`` nothing; or a calibration
        of this stack already estimated. A ``reference`` gets the same correction.
    **options
        The method's own options (``METHODS[method].options``).

    Returns
    -------
    reconstruction : Reconstruction
        ``timings`` holds ``calibration``, the method's stages and ``mesh`` (seconds).
    """
    spec, smooth = _check_call(method, smooth, options)
    asked = resolution
    resolution, chosen = _resolution(stack, spec, resolution, volume, options)
    grid = check_memory(stack, spec, resolution, volume)
    if smooth > max(grid.shape):
        raise InputError("smooth", f"expected voxels <= {max(grid.shape)} (the grid's "
                                   f"longest side), found {smooth}")
    given, found = (stack, dict(options)), consistency_notes(stack)   # unexplained data
    t = time.perf_counter()
    calibration, fixed, options = calibrated(stack, calibrate, options, progress)
    checks, stack = _checks_after(stack, fixed, found, calibration), fixed
    seconds, t = time.perf_counter() - t, time.perf_counter()
    if asked is None:
        resolution, chosen = _low_light_resolution(stack, spec, resolution, tof, options) \
            or (resolution, chosen)
    light = time.perf_counter() - t
    with progress_bar(total=2, desc=f"{method}: reconstruct, mesh", unit="stage",
                      show=progress, leave=False) as stages:
        out = spec.run(stack, resolution=resolution, volume=volume, tof=tof,
                       progress=progress, **options)
        stages.update()
        timings = {"calibration": seconds, **({"photon level": light} if light > 1e-3
                                              else {}), **out.timings}
        surface = _surface(out, smooth, timings) if mesh else None
        stages.update()
    fields = {name: getattr(out, name) for name in MethodOutput.__dataclass_fields__}
    fields.update(timings=timings, settings=dict(
        out.settings, smooth=float(smooth),
        calibration=", ".join(calibration.applied) or "none"))
    empty = empty_cause(out, stack.geometry) if mesh and surface is None else None
    if chosen and empty and empty[0] in ("resolution", "min_support"):   # the grid's fault
        return _on_default_grid(given, method, resolution, calibration, volume=volume,
                                tof=tof, smooth=smooth, progress=progress)
    return Reconstruction(method=method, mesh=surface, calibration=calibration,
                          notes=tuple(checks) + ((chosen,) if chosen else ())
                          + _notes(out, stack.geometry) + tuple(_edge_note(out))
                          + tuple(calibration.notes),
                          empty=empty, **fields)


def _check_call(method, smooth, options):
    """The method's :class:`Method` and the smoothing, once both and the options are
    checked."""
    if method not in METHODS:
        raise InputError("method", f"expected one of {', '.join(METHODS)}, found {method!r}")
    spec = METHODS[method]
    unknown = sorted(set(options) - set(spec.options))
    if unknown:
        raise InputError(unknown[0], f"not an option of the {method} method (it takes "
                                     f"{', '.join(spec.options)})")
    smooth = DEFAULT_SMOOTH.get(method, 0.0) if smooth is None else smooth
    if not (np.isfinite(smooth) and smooth >= 0):
        raise InputError("smooth", f"expected voxels >= 0, found {smooth}")
    return spec, smooth


def _checks_after(stack, fixed, found, calibration):
    """The consistency notes of the stack a calibration left (``found``, the
    :func:`~shadowcarve.consistency.consistency_notes` of ``stack``, where it changed
    nothing), with the timing note only where the calibration did not measure the delay
    from the pulses (its summary reports its own estimate)."""
    checks, timing = found if fixed is stack else consistency_notes(fixed)
    return checks + ([timing] if timing and not np.isfinite(calibration.delay_sigma)
                     else [])


def _resolution(stack, spec, resolution, volume, options):
    """The grid side :func:`reconstruct` uses and the note of a choice (None: given, or
    the default): :func:`auto_resolution` where the method's rays may be thick."""
    if resolution is not None:
        return resolution, None
    if "footprint" in spec.options and options.get("footprint", "auto") == "auto":
        return auto_resolution(stack.geometry, volume)
    return DEFAULT_RESOLUTION, None


#: below this many expected photons per unoccluded ray (the mean,
#: :func:`shadowcarve.gating.estimate_photon_level`) the methods that fit the likelihood
#: grid the volume with :data:`LOW_LIGHT_RESOLUTION` voxels a side when none is given:
#: on the lowlight benchmark's stacks (40 x 28 detectors) at 2 and 5 photons per spot the
#: plain command at 128^3 kept the carving (the fit eroded; Chamfer-L1 29-53 mm) where
#: 64^3 fitted (10-23 mm), in a third of the time; at 10 photons both fitted, within 2 mm
LOW_LIGHT_PHOTONS = 10.0
LOW_LIGHT_RESOLUTION = 64


def _low_light_resolution(stack, spec, resolution, tof, options):
    """:data:`LOW_LIGHT_RESOLUTION` and a note where a method that fits the likelihood
    (it takes ``smoothness``) would grid a stack of photon counts with fewer than
    :data:`LOW_LIGHT_PHOTONS` per unoccluded ray finer; else None (also where ``alpha``
    or a ``reference`` is given: the estimate is gating's own)."""
    if not tof or "smoothness" not in spec.options or resolution <= LOW_LIGHT_RESOLUTION \
            or options.get("alpha") is not None or options.get("reference") is not None \
            or not is_photon_counts(stack):
        return None
    photons = estimate_photon_level(stack, options.get("gate_sigmas", 3.0))["mean"]
    if not photons < LOW_LIGHT_PHOTONS:
        return None
    return LOW_LIGHT_RESOLUTION, (
        f"resolution {LOW_LIGHT_RESOLUTION}, not {resolution}: about {photons:.2g} photons "
        f"per unoccluded ray, too few for the likelihood fit on the finer grid, which "
        f"erodes the object there (docs/likelihood.md, low light); give `resolution` to "
        f"choose")


def _on_default_grid(given, method, resolution, calibration, **kwargs):
    """:func:`reconstruct` on :data:`DEFAULT_RESOLUTION` (the calibration reused) where
    the grid :func:`auto_resolution` or :func:`_low_light_resolution` chose left nothing
    to mesh because of its voxels (too coarse, or fragments too small to explain a
    shadow; not where no ray is shadowed or the volume misses the object); a note says
    so."""
    stack, options = given
    rec = reconstruct(stack, method, resolution=DEFAULT_RESOLUTION, calibrate=calibration,
                      **kwargs, **options)
    note = (f"resolution {DEFAULT_RESOLUTION}: on the {resolution} voxels a side chosen for "
            f"the sparse detector grid or the low light nothing was left to mesh (too few "
            f"rays)")
    return replace(rec, notes=(note,) + tuple(n for n in rec.notes
                                              if "a coarser grid did better" not in n))


def _surface(out, smooth, timings):
    """The mesh of a method's output (None where nothing is occupied); its time into
    ``timings['mesh']``."""
    if not out.occupied.any():               # nothing occupied (an empty scene): no mesh
        return None
    t = time.perf_counter()
    try:
        return volume_mesh(_mesh_field(out, smooth), out.grid.origin, out.grid.voxel_size,
                           level=out.level)
    except EmptyVolumeError:
        return None
    finally:
        timings["mesh"] = time.perf_counter() - t


def calibrated(stack, calibrate="auto", options=None, progress=None):
    """The calibration of a stack and the stack (and the method's ``reference`` among
    ``options``) it corrects.

    Parameters
    ----------
    stack : TransientStack
    calibrate : {'auto', 'none', 'time', 'full'} or Calibration
        See :func:`reconstruct`.
    options : dict, optional
        A method's options; a ``reference`` there gets the same correction.
    progress : bool

    Returns
    -------
    calibration : Calibration
    stack : TransientStack
        ``stack`` itself when the calibration changes nothing.
    options : dict
    """
    options = dict(options or {})
    if isinstance(calibrate, Calibration):
        calibration = calibrate
    elif isinstance(calibrate, str):
        calibration = calibrate_stack(stack, calibrate, progress=progress)
    else:
        raise InputError("calibrate", f"expected 'auto', 'none', 'time', 'full' or a "
                                      f"Calibration, found {calibrate!r}")
    if options.get("reference") is not None:
        options["reference"] = apply_calibration(options["reference"], calibration)
    return calibration, apply_calibration(stack, calibration), options


def _mesh_field(out, smooth):
    """The field marching cubes sees: smoothed (Gaussian, ``smooth`` voxels), without the
    islands the smoothing cuts off that explain no shadow alone (the same rule as
    :func:`shadowcarve.cleanup.remove_unsupported`, with the method's ``min_support``) and
    without the pockets it opens inside the solid (they would be inner shells)."""
    if smooth <= 0:
        return out.field
    # on the box of the field's positive voxels grown by twice the kernel's reach: beyond
    # it the smoothed field stays <= 0, and every cell the level crosses sees the same
    field = np.minimum(np.asarray(out.field, np.float32), 0.0)
    box = bounding_box(out.field > 0, 2 * int(4.0 * smooth + 0.5) + 1)
    if box is not None:
        field[box] = ndimage.gaussian_filter(np.asarray(out.field[box], np.float32), smooth,
                                             mode="constant")
    inside = field > out.level
    min_support = out.settings.get("min_support", 0)
    if out.rays is not None and min_support:
        ll, ss = np.nonzero(out.rays.state < 0)
        kept, _ = remove_unsupported(inside, out.grid, out.rays.laser_points[ll],
                                     out.rays.detector_points[ss], min_support,
                                     MIN_SUPPORT_FRACTION)
        field[inside & ~kept] = min(0.0, out.level - 1.0)
        inside = kept
    field[fill_cavities(inside) & ~inside] = out.level + 1.0    # no inner shells
    return field


def check_memory(stack, method, resolution, volume=None):
    """Refuse (InputError on ``resolution``) a grid whose volumes will not fit in memory.

    Parameters
    ----------
    stack : TransientStack
    method : Method
    resolution : int
    volume : ((3,) float, (3,) float), optional
        Metres; default :func:`shadowcarve.voxels.default_volume`.

    Returns
    -------
    grid : Grid
        The grid the method will build.
    """
    vmin, vmax = default_volume(stack.geometry) if volume is None else volume
    grid = grid_for_volume(vmin, vmax, resolution)
    per_voxel = method.bytes_per_voxel + 8 * n_chunks(1 << 62)
    check_allocation("resolution", grid.n_voxels * per_voxel,
                     f"{method.name} on the {' x '.join(map(str, grid.shape))} voxel grid")
    return grid


def exact_hull(geometry, visibility, grid, footprint=None):
    """The exact visual hull of the true visibility on a grid: the best any carving of
    these rays can reach without a shape prior.

    Parameters
    ----------
    geometry : Geometry
    visibility : (L, S) bool
        True where segment l -> s is unblocked.
    grid : Grid
    footprint : float or (float, float), optional
        Thick rays, as in :func:`shadowcarve.carve.carve`.

    Returns
    -------
    hull : (nx, ny, nz) bool
    """
    rays = ShadowRays.from_visibility(geometry, visibility)
    return carve(rays, grid, mode="exact", footprint=footprint).occupied


def write_reconstruction(rec, mesh_path=None, voxels_path=None, evidence_path=None,
                         field_path=None):
    """Write a reconstruction's outputs together: all of them appear, or none changes
    (:func:`shadowcarve.io.files.output_set`: a failed write restores the old files).

    Parameters
    ----------
    rec : Reconstruction
    mesh_path : str, optional
        The mesh (.ply .obj .stl .glb .off); nothing is written when it is None.
    voxels_path : str, optional
        The occupied voxels as an Open3D ``VoxelGrid`` (.ply).
    evidence_path : str, optional
        Carving only: per-voxel evidence and per-ray decisions (.npz).
    field_path : str, optional
        The field (nx, ny, nz) as float32 ``.npy``.

    Returns
    -------
    written : list of (str, str)
        (path, what) for each file written.
    """
    written = []
    with output_set():
        _write_outputs(rec, written, mesh_path, voxels_path, evidence_path, field_path)
    return written


def _write_outputs(rec, written, mesh_path, voxels_path, evidence_path, field_path):
    """:func:`write_reconstruction`'s writes, appending (path, what) to ``written``."""
    if voxels_path:
        write_voxel_grid(rec, voxels_path)
        written.append((voxels_path, "voxel grid"))
    if evidence_path:
        if rec.rays is None:
            raise InputError("evidence_path", f"the {rec.method} method keeps no ray "
                                              f"evidence")
        # either with the occupancy that was kept (cleaned; a fit's with the carving's
        # surface it keeps), the voxels of the mesh and the voxel grid
        kept = replace(rec.result, occupied=rec.occupied)
        if hasattr(rec.result, "ray_residual"):          # a likelihood fit
            write_fit(kept, rec.rays, evidence_path, rec.calibration)
        else:
            write_evidence(kept, rec.rays, evidence_path, rec.calibration)
        written.append((evidence_path, "evidence"))
    if field_path:
        with atomic_path(field_path) as tmp:
            np.save(tmp, np.asarray(rec.field, np.float32))
        written.append((field_path, "volume f, float32"))
    if mesh_path and rec.mesh is not None:
        write_mesh(rec.mesh, mesh_path)
        written.append((mesh_path, f"mesh, {len(rec.mesh.vertices)} vertices, "
                                   f"{len(rec.mesh.faces)} faces"))


def _file_key(path):
    """What identifies a file: device and inode when it exists (hard links, symbolic
    links), else its real path."""
    try:
        st = os.stat(path)
        return (st.st_dev, st.st_ino)
    except OSError:
        return os.path.realpath(path)


def check_outputs(inputs, outputs):
    """Check every output path before any work starts.

    Parameters
    ----------
    inputs : dict of str -> str or None
        Parameter name -> input path (None: not given).
    outputs : dict of str -> str or (str, tuple of str) or None
        Parameter name -> output path, or (path, allowed endings); the endings default to
        :data:`OUTPUT_TYPES` for the parameter.

    Raises
    ------
    InputError
        An output with the wrong ending, in a folder that does not exist, equal to an
        input (it would be overwritten) or to another output.
    """
    seen = {_file_key(p): name for name, p in inputs.items() if p}
    for name, value in outputs.items():
        path, endings = value if isinstance(value, tuple) else (value, OUTPUT_TYPES.get(name))
        if not path:
            continue
        if endings and not str(path).lower().endswith(tuple(endings)):
            ext = os.path.splitext(str(path))[1].lower()
            raise InputError(name, f"expected a file name ending in {', '.join(endings)}, "
                                   f"found '{path}' (extension {ext!r})")
        folder = os.path.dirname(os.path.abspath(path))
        if not os.path.isdir(folder):
            raise InputError(name, f"folder {folder} does not exist")
        if os.path.isdir(path):
            raise InputError(name, f"'{path}' is a folder, expected a file name")
        real = _file_key(path)
        if real in seen:
            raise InputError(name, f"'{path}' is also given as {seen[real]}; refusing to "
                                   f"overwrite it")
        seen[real] = name


def check_volume(volume):
    """``(volume_min, volume_max)`` from six numbers ``xmin ymin zmin xmax ymax zmax``
    (metres) or a pair of 3-vectors; None stays None."""
    if volume is None:
        return None
    v = np.asarray(volume, float).reshape(-1)
    with np.errstate(over="ignore", invalid="ignore"):
        span = v[3:] - v[:3] if v.size == 6 else v
    if v.size != 6 or not np.all(np.isfinite(v)) or np.any(v[3:] <= v[:3]) or \
            not np.all(np.isfinite(span)):
        raise InputError("volume", f"expected xmin ymin zmin xmax ymax zmax (metres) with "
                                   f"max > min on every axis, found {v.tolist()}")
    return v[:3], v[3:]


#: voxels along the volume's longest side where the detector grid does not call for fewer
DEFAULT_RESOLUTION = 128
#: where the voxel of :data:`DEFAULT_RESOLUTION` (or the one given, in :func:`_notes`) is
#: finer than this share of the thick rays' mid-way radius, the grid whose voxel is that
#: radius, at most SPARSE_RESOLUTION, is used (the best of the grids measured on sparse
#: detector grids, docs/carving.md)
RIM_CUT_RATIO = 0.8
SPARSE_RESOLUTION = 64


def auto_resolution(geometry, volume=None):
    """The grid :func:`reconstruct` uses when none is given, and why, for a note.

    :data:`DEFAULT_RESOLUTION` voxels along the volume's longest side; where the detector
    points are so sparse that the thick rays (``footprint='auto'``) are wider mid-way than
    the voxels by more than ``1 / RIM_CUT_RATIO``, they cut the object's rims, and the
    grid whose voxel is their mid-way radius (at most :data:`SPARSE_RESOLUTION`) does
    better.

    Parameters
    ----------
    geometry : Geometry
    volume : ((3,) float, (3,) float), optional
        Metres; default :func:`shadowcarve.voxels.default_volume`.

    Returns
    -------
    resolution : int
    note : str or None
        Why a coarser grid was chosen (None: the default).
    """
    vmin, vmax = default_volume(geometry) if volume is None else volume
    side = float(np.max(np.asarray(vmax, float) - np.asarray(vmin, float)))
    voxel = side / DEFAULT_RESOLUTION
    if not np.isfinite(side) or auto_footprint(geometry.laser_points,
                                               geometry.detector_points, voxel) is None:
        return DEFAULT_RESOLUTION, None           # thin rays on the default grid
    det = ray_spacing(geometry)[1]
    mid = 0.25 * det          # thick rays: 0 at the spot, half a detector spacing at the wall
    if voxel >= RIM_CUT_RATIO * mid:
        return DEFAULT_RESOLUTION, None
    n = _sparse_side(side, mid)
    return n, (f"resolution {n}, not {DEFAULT_RESOLUTION}: the detector points are "
               f"{det * 1e3:.3g} mm apart, so the thick rays are {2e3 * mid:.2g} mm wide "
               f"mid-way and would cut the object's rims on the finer grid (docs/carving.md, "
               f"sparse detector grids); give `resolution` to choose")


def _sparse_side(side, mid):
    """Voxels a side of the grid whose voxel is the thick rays' mid-way radius ``mid``
    (metres; ``side`` the volume's longest side), at most :data:`SPARSE_RESOLUTION`."""
    return max(min(SPARSE_RESOLUTION, int(side / mid)), 1)


#: :func:`_notes`: a fit whose deviance is more than this many times what counts it explains
#: would leave (:func:`shadowcarve.likelihood.deviance_ratio`) gets a note. Measured with the
#: plain command at 64^3 on 30 stacks data_synth renders with the stack's own response (six
#: shapes, per spot to K = 1, 1 to 300 photons, with and without delays, skews, bad points
#: and echoes): 1.006-1.17; a response with a 300 ps tail holding 30 % of the photons where
#: the stack gives only the Gaussian's FWHM: 1.16 (K = 4, 30 photons) and 1.37 (K = 1,
#: 100 photons); spots 1 cm off with every spot on: 3.1
DEVIANCE_RATIO_NOTE = 1.3


def _notes(out, geometry):
    """Warnings worth a user's attention: sparse rays, alpha from a weak estimate."""
    notes, grid = [], out.grid
    fitted_alpha = len(getattr(out.result, "params", {}).get("alpha_history", ())) > 1
    if out.rays is not None and out.rays.alpha_source == "upper envelope" and \
            not fitted_alpha:         # a likelihood fit's own is the maximum-likelihood one
        notes.append("fewer than 200 lit rays are alone in their gates, so alpha comes from "
                     "the brightest transients and is low if none is fully lit; give `alpha` if "
                     "it is known")
    spot, det = ray_spacing(geometry)
    fan = 0.5 * min(spot, det)   # spacing of the rays of one spot / detector mid-way
    if out.rays is not None and grid.voxel_size < 0.75 * fan and \
            out.settings.get("footprint_m", 0) is None:
        notes.append(f"voxels ({grid.voxel_size * 1e3:.2g} mm) are finer than the rays "
                     f"(about {fan * 1e3:.2g} mm apart mid-way): expect holes and unobserved "
                     f"voxels; use " + ("`footprint` (thick rays) or " if np.isfinite(det)
                                        else "") + "a lower `resolution`")
    radii = out.settings.get("footprint_m")
    if radii is not None and out.rays is not None and \
            grid.voxel_size < RIM_CUT_RATIO * 0.5 * (radii[0] + radii[1]):
        mid = 0.5 * (radii[0] + radii[1])
        coarser = _sparse_side(max(grid.shape) * grid.voxel_size, mid)
        notes.append(f"the thick rays are {2e3 * mid:.2g} mm wide mid-way, "
                     f"{2 * mid / grid.voxel_size:.1f} voxels: they cut the object's rims, and "
                     f"the rays that lose their blocker pin and keep flares instead; with "
                     f"detectors this sparse a coarser grid did better (docs/carving.md, "
                     f"sparse detector grids): try `resolution` {coarser}")
    if out.rays is not None and photon_level(out.rays)["mean"] < FEW_PHOTONS:
        notes.append(f"about {photon_level(out.rays)['mean']:.2g} photons per unoccluded ray: "
                     f"too few for one ray's counts to show a shadow surely, so the result "
                     f"is limited by the light (a longer exposure helps most)")
    if str(out.settings.get("method", "")).startswith("carve (the likelihood fit not"):
        notes.append(f"the carving was kept: {out.settings['fit_check']}")
    ratio = out.settings.get("deviance_ratio")
    if ratio is not None and ratio > DEVIANCE_RATIO_NOTE:
        notes.append(f"the fit leaves {ratio:.2f} times the Poisson deviance that counts it "
                     f"explained would leave (about 1 to {DEVIANCE_RATIO_NOTE} where the "
                     f"model holds what is in them): something in the counts is not in the "
                     f"model, most often a response other than the stack's (a SPAD's "
                     f"diffusion tail where the stack gives only its FWHM: give the measured "
                     f"response, `irf`, e.g. what `shadowcarve calibrate SURVEY --out OUT "
                     f"--irf-out IRF.npz` measures from a capture with one spot per "
                     f"measurement) or spots off their written positions; expect a poor "
                     f"reconstruction")
    if out.settings.get("pinned_voxels") == 0 and out.occupied.any():
        notes.append("no shadowed ray grazes the occupied voxels in a short run, so nothing "
                     "bounds the space no ray constrains and all of it is kept: the mesh is "
                     "the visual hull, flares included (more laser spots, or a volume that "
                     "ends nearer the object, bound them)")
    return tuple(notes)


#: grids with fewer voxels a side are blamed first when nothing survives
COARSE_GRID = 16


def empty_cause(rec, geometry):
    """Why a reconstruction holds nothing, for the user: the setting to blame and why.

    Parameters
    ----------
    rec : MethodOutput
        One with nothing occupied.
    geometry : Geometry

    Returns
    -------
    param : str or None
        The parameter to change (``volume``, ``resolution``, ``min_support``, ...), or
        None where the data hold no shadow (an empty scene).
    text : str
        One sentence; parameters in backticks.
    bad_input : bool
        True where a setting, not the scene, leaves the result empty.
    """
    g, grid = geometry, rec.grid
    lo, hi = grid.origin, grid.upper
    ll, ss = (i.ravel() for i in np.indices((g.n_spots, g.n_detectors)))
    box = (f"[{', '.join(f'{x:.3g}' for x in lo)}] to [{', '.join(f'{x:.3g}' for x in hi)}]"
           f" m")
    if not rays_in_box(g.laser_points[ll], g.detector_points[ss], lo, hi).any():
        return ("volume", f"no segment from a spot to a detector point crosses the volume "
                          f"{box}, so no ray sees into it", True)
    if rec.rays is None and not getattr(rec.result, "shadowed", True):
        return (None, "no ray misses light beyond its noise: an empty scene, or too few "
                      "photons per ray for backprojection (carving decides ray by ray)",
                False)
    if rec.rays is None:
        return ("threshold", "no voxel reaches the threshold (`threshold`)", False)
    shadowed = rec.rays.state < 0
    if not shadowed.any():
        lit, unknown = rec.rays.counts["lit"], rec.rays.counts["unknown"]
        why = ("most rays undecided: with intensity only, the spots on together add up to "
               "one number per detector point, which tells few lit rays from shadowed "
               "ones (time of flight tells them apart)"
               if unknown > lit and not rec.rays.tof else
               "an empty scene, or shadows too faint for `min_evidence`")
        return (None, f"gating found no shadowed ray ({lit} lit, {unknown} unknown): {why}",
                False)
    ll, ss = np.nonzero(shadowed)
    crossing = int(rays_in_box(g.laser_points[ll], g.detector_points[ss], lo, hi).sum())
    if crossing == 0:
        return ("volume", f"none of the {len(ll)} shadowed rays crosses the volume {box}: "
                          f"the object is outside it", True)
    raw = getattr(rec.result, "occupied", None)
    if raw is not None and np.any(raw) and max(grid.shape) >= COARSE_GRID:
        return ("min_support", f"{int(np.sum(raw))} voxels were carved, in fragments each "
                               f"explaining fewer shadows than `min_support` (0 keeps them)",
                False)
    if raw is not None and np.any(raw):
        return ("resolution", f"only {int(np.sum(raw))} voxels of {grid.voxel_size * 1e3:.3g} "
                              f"mm were carved, each explaining fewer shadows than "
                              f"`min_support`: the voxels are too coarse; raise `resolution`",
                True)
    return ("resolution", f"every voxel the {crossing} shadowed rays cross is crossed by a "
                          f"lit ray too: voxels of {grid.voxel_size * 1e3:.3g} mm are wider "
                          f"than the shadows; raise `resolution`", True)


def _edge_note(out):
    """A note when the occupied voxels reach a face of the volume that no flare of the
    visual hull explains: the object may go on beyond it."""
    occ = out.occupied
    if not occ.any():
        return []
    faces = []
    for axis, name in enumerate("xyz"):
        for end, side in ((0, "min"), (-1, "max")):
            face = np.take(occ, end, axis=axis)
            if face.sum() >= max(4, 0.02 * occ.sum() ** (2 / 3)):
                faces.append(f"{name}{side}")
    if not faces:
        return []
    return [f"the reconstruction reaches the volume's {', '.join(faces)} face"
            f"{'s' if len(faces) > 1 else ''}: the object may go on beyond it (a larger "
            f"`volume`)"]


def _setting_text(key, value):
    if key == "footprint_m":
        return "thin rays" if value is None else (f"thick rays (radius up to "
                                                  f"{1e3 * max(value):.3g} mm)")
    return f"{key.replace('_', ' ')} {value}"


def summary(rec):
    """What a reconstruction found, as lines of text: rays (for methods that gate), the
    method's own numbers, voxels and settings (its warnings are ``rec.notes``)."""
    grid, lines = rec.grid, []
    if rec.calibration is not None:
        lines += summary_lines(rec.calibration)
    if rec.rays is not None:
        c, r = rec.rays.counts, rec.rays
        lines.append(f"rays: {c['lit']} lit, {c['shadowed']} shadowed, {c['unknown']} unknown "
                     f"({'time of flight' if r.tof else 'intensity only'}, alpha = "
                     f"{r.alpha:.6g} from {r.alpha_source})")
        level = photon_level(r)
        lines.append(f"photon level: {level['mean']:.3g} expected photons per unoccluded "
                     f"ray (brightest {level['max']:.3g})")
    if rec.method == "backproject":
        res = rec.result
        lines.append(f"backprojection ({res.solver}): alpha = {res.alpha:.6g} "
                     f"({res.alpha_source}), threshold {res.threshold:.3f}")
    shape = "x".join(map(str, grid.shape))
    lines.append(f"voxels ({shape}, {grid.voxel_size * 1e3:.3g} mm, {rec.method}"
                 + "".join(", " + _setting_text(k, v) for k, v in rec.settings.items()
                           if k not in ("calibration", "fit_check"))
                 + f"): {int(rec.occupied.sum())} occupied, {int(rec.unobserved.sum())} "
                   f"unobserved")
    return lines


def reconstruct_file(path, method="auto", *, reference=None, response=None, verify=True,
                     **kwargs):
    """:func:`reconstruct` of a file of any format :func:`shadowcarve.io.read_any` reads.

    Parameters
    ----------
    path : str
    method : str
    reference : str, optional
        An empty-scene capture's file (carving's ``reference``).
    response : Response or str, optional
        A measured instrument response (or its ``.npz`` file, :func:`shadowcarve.io.read_irf`)
        that replaces the stack's (:meth:`TransientStack.with_response`).
    verify : bool
        Check the stored counts' CRC (see :func:`shadowcarve.io.read_any`).
    **kwargs
        :func:`reconstruct`'s.

    Returns
    -------
    reconstruction : Reconstruction
        ``timings`` start with ``load`` (seconds to open the files).
    """
    t = time.perf_counter()
    response = read_irf(response) if isinstance(response, (str, os.PathLike)) else response
    with read_any(path, verify=verify) as raw:
        stack = raw if response is None else raw.with_response(response)
        try:
            ref = read_any(reference, verify=verify) if reference else None
        except InputError as err:                  # say which file: the reference
            raise InputError("reference", str(err)) from None
        load = time.perf_counter() - t
        try:
            rec = reconstruct(stack, method, **kwargs,
                              **({"reference": ref} if reference else {}))
        finally:
            if ref is not None:
                ref.close()
    return replace(rec, timings={"load": load, **rec.timings})


def calibrate_file(path, out, png=None, mode="auto", progress=None, verify=True,
                   irf_out=None):
    """Calibrate a stack file (:func:`shadowcarve.calibration.calibrate_stack`) and write
    the corrected stack (:func:`shadowcarve.calibration.apply_calibration`), a figure
    of the arrival-time residuals per spot before and after, and the instrument response
    measured from its clear pulses (:func:`shadowcarve.calibration.measured_response`).

    Parameters
    ----------
    path : str
        Any format :func:`shadowcarve.io.read_any` reads.
    out : str
        ``.npz`` or ``.h5`` (compressed with ``DEFAULT_COMPRESSION``).
    png : str, optional
        The residual figure (:func:`shadowcarve.figures.calibration_figure`).
    mode : {'auto', 'none', 'time', 'full'}
    progress, verify : bool
    irf_out : str, optional
        ``.npz``: the response measured from a capture with one spot on per measurement
        (:func:`shadowcarve.io.write_irf`; what ``irf`` reads for the other captures of the
        same instrument).

    Returns
    -------
    lines : list of str
        What was estimated and applied, and the files written.
    """
    check_outputs({"stack_path": path}, {"out": (out, (".npz", ".h5", ".hdf5")),
                                         "png": (png, (".png",)),
                                         "irf_out": (irf_out, (".npz",))})
    with read_any(path, verify=verify) as stack:
        if irf_out is not None and np.any(stack.patterns.sum(axis=1) > 1):
            raise InputError("irf_out", f"expected a capture with one spot on per "
                                        f"measurement (a survey), found up to "
                                        f"{int(stack.patterns.sum(axis=1).max())} on at "
                                        f"once: their pulses overlap")
        calibration = calibrate_stack(stack, mode, progress=progress)
        if png and calibration.arrival is None:
            raise InputError("png", "no pulse was fitted, so there are no residuals to plot")
        measured = None if irf_out is None else _measured_response(stack, calibration,
                                                                   progress)
        fixed = apply_calibration(stack, calibration)
        codec = DEFAULT_COMPRESSION if stack_format_of(out) == "h5" else None
        with output_set():                          # every file written, or none
            write_stack(fixed, out, compression=codec, progress=progress)
            if measured is not None:
                write_irf(measured[0], irf_out)
        what = ("corrected: " + ", ".join(calibration.applied) if calibration.applied
                else "timing and spots as written")
        if calibration.excluded.any():
            what += f"; bad_detectors lists {int(calibration.excluded.sum())} points"
        lines = summary_lines(calibration) + [f"wrote {out} ({what})"]
        if png:
            from .figures import calibration_figure
            calibration_figure(residuals(calibration, stack.geometry, calibrated=False),
                               residuals(calibration, stack.geometry),
                               stack.geometry.detector_points, png)
            lines.append(f"wrote {png} (arrival-time residuals per spot)")
        if measured is not None:
            lines.append(f"wrote {irf_out} (the instrument response measured from "
                         f"{measured[1]} clear pulses: {measured[2]})")
    return lines


def _measured_response(stack, calibration, progress):
    """:func:`shadowcarve.calibration.measured_response` (what it refuses refused as
    ``irf_out``, which asked for it), the pulses it is measured from and a line on its
    shape."""
    if calibration.arrival is None:
        raise InputError("irf_out", "the response is measured from the pulses the "
                                    "calibration fits, and it fitted none (`calibrate` none?)")
    try:
        response, pulses = measured_response(stack, calibration, progress=progress)
    except InputError as err:
        raise InputError("irf_out", err.detail) from None
    c = response.samples
    t = response.t_first + (np.arange(c.size) + 0.5) * response.bin_width
    half = t[c >= 0.5 * c.max()]
    late = float(c[t > t[np.argmax(c)] + 3.0 * irf_sigma(stack.irf_fwhm)].sum())
    return response, pulses, (f"FWHM {1e12 * (half[-1] - half[0] + response.bin_width):.0f} "
                              f"ps, {100 * late:.1f} % of it more than 3 sigma of the "
                              f"stack's irf_fwhm after its peak, against "
                              f"{100 * (1 - ndtr(3.0)):.1f} % for a Gaussian")


def photon_line(path, verify=False, **options):
    """One line on a stack file's photon level (:func:`shadowcarve.gating.photon_level`,
    from gating's alpha), or why it has none; ``options``: :func:`shadowcarve.io.read_any`'s."""
    try:
        with read_any(path, verify=verify, **options) as stack:
            level = photon_level(gate_stack(stack, progress=False))
    except InputError as err:
        return f"photon level: unknown ({err})"
    return (f"photon level: {level['mean']:.3g} expected photons per unoccluded ray "
            f"(brightest {level['max']:.3g})")
