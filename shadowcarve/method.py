"""What a reconstruction method gives the pipeline, and what the methods share.

A method is one module with a function
``run(stack, *, resolution, volume, tof, progress, **options) -> MethodOutput``
(:func:`shadowcarve.carve.run`, :func:`shadowcarve.backproject.run`,
:func:`shadowcarve.likelihood.run`, :func:`shadowcarve.auto.run`), registered in
:data:`shadowcarve.pipeline.METHODS`. Its options are its signature's: the keyword
parameters of ``run`` with a default beyond the common ones (:data:`COMMON`), and, where
``run`` takes ``**options``, those of the functions it passes them to
(:func:`passes_options_to`, read by :func:`method_options`).

The clean-up of an occupancy (:func:`clean_occupancy`) and the sure rays
(:func:`sure_lit`, :func:`unsure_fraction`) are shared by the methods that gate.
"""

import inspect
import time
from dataclasses import dataclass, field

import numpy as np

from .cleanup import TRIM_SIDE, blocked_rays, remove_unsupported, trim_unconstrained
from .errors import InputError
from .gating import ShadowRays
from .voxels import Grid

__all__ = ["MethodOutput", "COMMON", "method_options", "passes_options_to",
           "clean_occupancy", "check_trim_side", "sure_lit", "unsure_fraction",
           "MIN_SUPPORT", "MIN_SUPPORT_FRACTION"]

#: the parameters every method's ``run`` takes from the pipeline (not options)
COMMON = ("stack", "resolution", "volume", "tof", "progress")

#: shadowed rays a connected component of a carving must explain alone to be kept
#: (:func:`shadowcarve.cleanup.remove_unsupported`); 0 keeps every component
MIN_SUPPORT = 3

#: ... and at least this fraction of the support of the best-supported component
MIN_SUPPORT_FRACTION = 0.002


@dataclass(frozen=True, eq=False)
class MethodOutput:
    """What a reconstruction method returns to the pipeline.

    Attributes
    ----------
    grid : Grid
    field : (nx, ny, nz) float or bool
        The scalar field that is meshed at ``level`` (occupancy, f, probability).
    level : float
    occupied : (nx, ny, nz) bool
    unobserved : (nx, ny, nz) bool
        Voxels no ray constrains.
    result : object
        The method's own result (:class:`~shadowcarve.carve.Carving`,
        :class:`~shadowcarve.backproject.Backprojection`, ...).
    rays : ShadowRays or None
        The gated rays, for methods that gate.
    timings : dict
        Seconds per stage of the method.
    settings : dict
        The options as resolved (e.g. a mode chosen automatically).
    """

    grid: Grid
    field: np.ndarray
    level: float
    occupied: np.ndarray
    unobserved: np.ndarray
    result: object
    rays: ShadowRays = None
    timings: dict = field(default_factory=dict)
    settings: dict = field(default_factory=dict)


def passes_options_to(*functions):
    """Declare the functions a function's ``**options`` are passed to, so that
    :func:`method_options` finds the options it takes there."""
    def mark(func):
        func.passes_options_to = functions
        return func
    return mark


def method_options(func, common=COMMON):
    """The keyword options a function takes, from its signature: its parameters that have
    a default, less ``common``, and where it takes ``**options`` those of the functions it
    passes them to (:func:`passes_options_to`), in order, each once.

    Returns
    -------
    options : tuple of str
    """
    names = []

    def add(f):
        for p in inspect.signature(f).parameters.values():
            if p.kind == p.VAR_KEYWORD:
                for inner in getattr(f, "passes_options_to", ()):
                    add(inner)
            elif (p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)
                  and p.default is not p.empty and p.name not in common
                  and p.name not in names):
                names.append(p.name)

    add(func)
    return tuple(names)


def check_trim_side(trim_side):
    if trim_side is not None and not (isinstance(trim_side, (int, np.integer))
                                      and trim_side >= 1):
        raise InputError("trim_side", f"expected voxels a side >= 1 or None, found "
                                      f"{trim_side!r}")


def clean_occupancy(occupied, rays, grid, min_support, settings, timings,
                    unconstrained, fitted=False, trim_side=TRIM_SIDE):
    """``occupied`` less the components that explain no shadow (``min_support`` of gating's
    shadowed rays) and less the space no ray constrains (``unconstrained``, see
    :func:`shadowcarve.cleanup.trim_unconstrained`): given gating's shadowed rays, or, for
    a ``fitted`` occupancy, those of them it blocks (a shadowed ray the fit lets through
    pins nothing). The rays gating leaves unsure or lit pin nothing, even where the fit
    blocks them: every ray through the flares also crosses the object, so the fit leaves
    the flares near their starting depth and blocks the rays through them, lit ones that
    gating left unsure among them; taken as shadows they grow the inner solid back over
    the flares (docs/likelihood.md: with all spots on at 100 photons, 128^3, a union of
    parts at 41.0 mm Chamfer-L1 against 21.8 without them, a hammer 32.8 against 13.0;
    with four on at 300 photons a blob 20.0 against 7.4, the carving's 7.3). The trim
    works on a grid of at most ``trim_side`` voxels a side (None: ``grid``)."""
    if not min_support and unconstrained == "hull":
        return occupied
    t = time.perf_counter()
    ll, ss = np.nonzero(rays.state < 0)
    starts, ends = rays.laser_points[ll], rays.detector_points[ss]
    if min_support:
        occupied, info = remove_unsupported(occupied, grid, starts, ends, min_support,
                                            MIN_SUPPORT_FRACTION)
        settings["removed_fragments"] = info["removed"]
    if fitted and unconstrained != "hull":
        blocked = blocked_rays(occupied, grid, starts, ends)
        starts, ends = starts[blocked], ends[blocked]
    occupied, info = trim_unconstrained(occupied, grid, starts, ends, unconstrained,
                                        trim_side)
    settings["unconstrained"] = unconstrained
    if unconstrained != "hull":
        settings["trim_grid"] = "x".join(str(n) for n in info["trim_shape"])
        settings["pinned_voxels"] = info["pinned"]
    settings["trimmed_voxels"] = info["removed_voxels"]
    timings["cleanup"] = time.perf_counter() - t
    return occupied


def sure_lit(rays, miss_prob=0.01):
    """(L, S) bool: the rays gating calls lit with at least a sure ray's evidence,
    ``log(1/miss_prob - 1)`` nats (see :func:`shadowcarve.carve.auto_mode`)."""
    return (rays.state > 0) & (rays.evidence >= np.log(1.0 / miss_prob - 1.0))


def unsure_fraction(rays, miss_prob=0.01):
    """Fraction of the rays gating leaves unknown or lit with less confidence than a sure
    ray's (evidence below ``log(1/miss_prob - 1)`` nats; see
    :func:`shadowcarve.carve.auto_mode`), among those of detector points not excluded as
    bad (their rays are unknown for another reason)."""
    sure = np.log(1.0 / miss_prob - 1.0)
    weak = (rays.state == 0) | ((rays.state > 0) & (rays.evidence < sure))
    return float(weak[rays.considered].mean()) if rays.considered.any() else 1.0
