"""The whole job: gate, carve, calibrate alpha and fit, and the likelihood method's run.

:func:`likelihood_stack` is the main call (the carving starts the fit, alpha is calibrated
by maximum likelihood after a short fit, then the fit, gating run once); :func:`run`
is the method of :data:`shadowcarve.pipeline.METHODS` (the fit cleaned with the rays it
blocks).
"""

import time
from dataclasses import replace

import numpy as np
from scipy import ndimage

from ..carving import carve, carving_without
from ..cleanup import TRIM_SIDE
from ..errors import InputError
from ..gating import gate_stack, is_photon_counts
from ..io import atomic_path, opens_paths
from ..method import (MIN_SUPPORT, MethodOutput, check_trim_side, clean_occupancy,
                      passes_options_to, sure_lit)
from ..voxels import default_volume, grid_for_volume
from .fit import (CROP_MARGIN, alpha_given_transmittance, binary_transmittance,
                  carving_fit, crop_box, fit_occupancy, occupied_level)
from .model import transient_model

__all__ = ["likelihood_stack", "auto_smoothness", "decided_exactly", "deviance_ratio",
           "write_fit", "run"]



def auto_smoothness(model, scale=0.6, lo=1.0, hi=6.0):
    """The default TV weight: ``scale * sqrt(photons)`` clipped to ``[lo, hi]`` nats per
    face, with ``photons = alpha * mean(unit_amps)`` the mean expected photons of an
    unoccluded ray. The data's evidence grows with the photons; a fixed weight either
    erodes the object at a few photons per ray or lets wrong lit rays drill at hundreds
    (docs/likelihood.md, "Defaults and why")."""
    photons = model.alpha * float(np.mean(model.unit_amps)) if model.n_rays else 0.0
    return float(np.clip(scale * np.sqrt(max(photons, 0.0)), lo, hi))


def _smoothness(model, fit_options):
    """The TV weight of a fit on ``model``: the given one, else :func:`auto_smoothness`."""
    given = fit_options["smoothness"]
    return auto_smoothness(model) if given is None else given


def _gate_and_carve(stack, grid, alpha, options, timings, rays=None, carving=None):
    """Gating (unless ``rays`` are given) and the carving that starts the fit (unless
    ``carving`` is that of ``rays`` on ``grid`` in this mode), and ``timings`` with their
    seconds added."""
    if rays is not None and rays.state.shape != (stack.n_spots, stack.n_detectors):
        raise InputError("rays", f"expected the rays of this stack, ({stack.n_spots}, "
                                 f"{stack.n_detectors}) segments, found {rays.state.shape}")
    if rays is not None and carving is not None and carving.mode == options["mode"] and \
            _same_grid(carving.grid, grid):
        return rays, carving, timings
    if rays is None:
        t = time.perf_counter()
        rays = gate_stack(stack, alpha=alpha, gate_sigmas=options["gate_sigmas"],
                          min_evidence=options["min_evidence"],
                          reference=options["reference"], progress=options["progress"])
        timings["gating"] = timings.get("gating", 0.0) + time.perf_counter() - t
    t = time.perf_counter()
    carving = carve(rays, grid, mode=options["mode"], footprint=options["footprint"],
                    **options["carve_options"])
    timings["carving"] = timings.get("carving", 0.0) + time.perf_counter() - t
    return rays, carving, timings


def _same_grid(a, b):
    """Whether two grids have the same voxels."""
    return tuple(a.shape) == tuple(b.shape) and a.voxel_size == b.voxel_size and \
        np.array_equal(a.origin, b.origin)


def _free_voxels(rays, carving, grid, margin, options):
    """The ``crop`` and ``free`` of :func:`fit_occupancy` for a fit started from
    ``carving`` (:func:`crop_box`, :func:`_free_of`)."""
    return {"crop": None if margin is None else crop_box(carving.occupied, margin),
            "free": _free_of(rays, carving, grid, margin, options)}


def _free_of(rays, carving, grid, margin, options):
    """The fit's free voxels given its start: the voxels no ray gating surely lit rules
    out (:func:`shadowcarve.method.sure_lit`; the carving itself where every lit ray is
    sure) and the carving's, grown by ``margin`` voxels (a cube's neighbourhood). The
    others a sure lit ray crosses, and the fit leaves empty; fewer variables make every
    step of the optimiser cheaper. None (every voxel free) where nothing is occupied."""
    if margin is None or not carving.occupied.any():
        return None
    unsure = (rays.state > 0) & ~sure_lit(rays)
    free = carving.occupied
    if unsure.any():           # the carving of the sure lit rays: less the unsure ones'
        free = free | carving_without(carving, rays, unsure)
    if margin == 0:
        return free
    return ndimage.binary_dilation(free, np.ones((3, 3, 3), bool), iterations=int(margin))


def _calibrate(grid, model, rays, carving, fit_options, options, timings):
    """alpha by maximum likelihood: given the carving's transmittances, then after a
    short fit (``iterations // 4``). Gating and carving are not run again with it: their
    decisions only start the fit and bound its free voxels, and the fit from the rays
    gated at the estimated alpha explains the counts as well (docs/likelihood.md). The
    short fit's free voxels and crop (its paths stored; neither depends on alpha) are
    left in ``fit_options['free']`` and ``fit_options['cropped']`` for the fit."""
    t = time.perf_counter()
    x0 = np.where(carving.occupied, fit_options["init_depth"], 0.0)
    free = _free_voxels(rays, carving, grid, fit_options["margin"], options)
    cropped = None if free["crop"] is None else model.crop(*free["crop"]).with_paths()
    pre = fit_occupancy(model, x0, smoothness=_smoothness(model, fit_options),
                        sparsity=fit_options["sparsity"],
                        iterations=max(1, fit_options["iterations"] // 4), fit_alpha=True,
                        alpha_rounds=0, max_depth=fit_options["max_depth"],
                        progress=options["progress"], cropped=cropped, **free)
    fit_options.update(free=free, cropped=cropped)
    alpha = alpha_given_transmittance(model, binary_transmittance(model, pre.depth),
                                      pre.alpha)
    timings["alpha"] = time.perf_counter() - t
    return replace(model, alpha=alpha), [model.alpha, pre.alpha, alpha]


def _check_job(stack, init_depth, max_depth, margin, mode, volume, resolution,
               compare_with):
    """The carving's mode, the grid and ``compare_with`` as a bool array, once the fit's
    options are checked."""
    if not (np.isfinite(init_depth) and 0 <= init_depth <= max_depth):
        raise InputError("init_depth", f"expected a number in [0, max_depth = "
                         f"{max_depth}], found {init_depth}")
    if margin is not None and (int(margin) != margin or margin < 0):
        raise InputError("margin", f"expected an integer >= 0 or None, found {margin}")
    grid = grid_for_volume(*(default_volume(stack.geometry) if volume is None else volume),
                           resolution)
    if compare_with is not None:
        compare_with = np.asarray(compare_with, bool)
        if compare_with.shape != tuple(grid.shape):
            raise InputError("compare_with", f"expected an occupancy of the grid's shape "
                             f"{tuple(grid.shape)}, found {compare_with.shape}")
    if mode == "auto":
        mode = "robust" if is_photon_counts(stack) else "exact"
    return mode, grid, compare_with


@passes_options_to(carve)
@opens_paths
def likelihood_stack(stack, resolution=128, volume=None, alpha=None, reference=None,
                     smoothness=None, sparsity=0.0, iterations=60, init_depth=1.5,
                     max_depth=5.0, fit_alpha=None, window_sigmas=3.0, radius=0.4,
                     mode="auto", footprint="auto", gate_sigmas=3.0, min_evidence=3.0,
                     progress=False, margin=CROP_MARGIN, rays=None, carving=None,
                     compare_with=None, **carve_options):
    """Gate, carve and fit the occupancy to the whole transient: the main job, as one call.

    Parameters
    ----------
    stack : TransientStack
    resolution, volume
        The grid, as for :func:`shadowcarve.carve.carve_stack` (voxels along the longest
        side; ``(volume_min, volume_max)`` in metres, default the stack's).
    alpha : float, optional
        Radiance scale; default: estimated (see ``fit_alpha``).
    reference : TransientStack, optional
        Empty-scene capture (see :func:`shadowcarve.gating.gate_stack`).
    smoothness : float, optional
        See :func:`fit_occupancy`. Default :func:`auto_smoothness` (calibrated alpha).
    sparsity, iterations, max_depth
        See :func:`fit_occupancy`.
    init_depth : float
        Start x of the voxels the carving calls occupied (0 elsewhere).
    fit_alpha : bool, optional
        Calibrate alpha (default: when not given; gating's is biased when multiplexed and
        at a few photons, docs/likelihood.md): the maximum-likelihood alpha given the
        carving's rays, after a fit of ``iterations // 4`` (gating runs once).
    window_sigmas, radius : float
        See :func:`transient_model`.
    mode, footprint, gate_sigmas, min_evidence, **carve_options
        The carving that starts the fit (:func:`shadowcarve.carve.carve_stack`).
    progress : bool or None
    margin : int, optional
        Voxels: the fits are free inside the carving's box grown by this many
        (:func:`crop_box`), every other voxel empty; None: every voxel free (slower).
    rays, carving : ShadowRays and Carving, optional
        This stack gated with these ``alpha``, ``gate_sigmas``, ``min_evidence``,
        ``reference``, and those rays carved with these ``footprint``, ``carve_options``
        (e.g. by the carve method): the first gating and carving are skipped (the same
        rays and carving; one carved in another ``mode`` or on another grid is redone).
    compare_with : (nx, ny, nz) bool, optional
        Scored with the fit's level sets (:func:`occupied_level`'s ``also``), e.g. the
        carve method's result: ``fit.params['deviance']`` holds its Poisson deviance
        (``'compared'``) and an empty volume's (``'empty'``).

    Returns
    -------
    rays, carving : ShadowRays and Carving
        The rays and the carving the fit started from.
    fit : LikelihoodFit
        At the level :func:`occupied_level` chooses; the carving (:func:`carving_fit`)
        when the stack is noiseless and gating decided every ray (:func:`decided_exactly`).
    timings : dict
        Seconds: gating, carving, model (precomputation), alpha (calibration, when
        fitted), fit (when fitted).
    """
    mode, grid, compare_with = _check_job(stack, init_depth, max_depth, margin, mode, volume,
                                          resolution, compare_with)
    options = {"gate_sigmas": gate_sigmas, "min_evidence": min_evidence,
               "reference": reference, "progress": progress, "mode": mode,
               "footprint": footprint, "carve_options": carve_options}
    fit_options = {"smoothness": smoothness, "sparsity": sparsity, "iterations": iterations,
                   "init_depth": float(init_depth), "max_depth": max_depth, "margin": margin,
                   "compare_with": compare_with}
    rays, carving, timings = _gate_and_carve(stack, grid, alpha, options, {}, rays, carving)
    t = time.perf_counter()
    model = transient_model(stack, grid, rays.alpha, dark=rays.dark, reference=reference,
                            window_sigmas=window_sigmas, radius=radius)
    timings["model"], history = time.perf_counter() - t, [model.alpha]
    if decided_exactly(stack, rays):     # nothing to fit: the carving (see there)
        return rays, carving, carving_fit(model, carving.occupied, max_depth,
                                          stack.n_spots), timings
    if alpha is None if fit_alpha is None else fit_alpha:
        model, history = _calibrate(grid, model, rays, carving, fit_options, options,
                                    timings)
    t = time.perf_counter()
    fit = _fit(model, rays, carving, grid, fit_options, options, stack.n_spots)
    timings["fit"] = time.perf_counter() - t
    return rays, carving, replace(fit, params={**fit.params, "alpha_history": history}), timings


def _fit(model, rays, carving, grid, fit_options, options, n_spots):
    """The fit from the carving at the level :func:`occupied_level` chooses, scored on the
    crop it ran on (one traversal of its rays for both), with ``compare_with`` (of
    ``fit_options``) and an empty volume where given; the free voxels are the alpha
    calibration's (:func:`_calibrate`: the same rays and carving), and so is the crop
    where it has the same box."""
    free = fit_options.pop("free", None) or \
        _free_voxels(rays, carving, grid, fit_options["margin"], options)
    reuse = fit_options.pop("cropped", None)         # the alpha calibration's, if any
    if reuse is not None and free["crop"] is not None and \
            np.array_equal(np.asarray(reuse.box), np.asarray(free["crop"])):
        cropped = replace(reuse, alpha=model.alpha)
    else:
        reuse = None                                 # dropped before another is built
        cropped = None if free["crop"] is None else model.crop(*free["crop"]).with_paths()
    fit = fit_occupancy(model, np.where(carving.occupied, fit_options["init_depth"], 0.0),
                        smoothness=_smoothness(model, fit_options),
                        sparsity=fit_options["sparsity"],
                        iterations=fit_options["iterations"],
                        max_depth=fit_options["max_depth"], n_spots=n_spots,
                        progress=options["progress"], cropped=cropped, **free)
    compare_with = fit_options.get("compare_with")
    also = None if compare_with is None else {"compared": compare_with,
                                               "empty": np.zeros(grid.shape, bool)}
    return occupied_level(model, fit, fit_options["max_depth"], scorer=cropped, also=also)


def decided_exactly(stack, rays):
    """Whether gating decided every ray of a noiseless stack: expected counts
    (:func:`shadowcarve.gating.is_photon_counts` is False) and no ray unknown.

    Then every decision is right (there is no noise to get one wrong) and the carving is
    the largest occupancy consistent with them all; the likelihood holds nothing more,
    only its own discretisation (a ray's path as chords through balls at voxel centres),
    and fitting it anyway moves the result away from the truth (lower IoU to the truth
    and to the exact hull, with or without the TV prior; ``benchmarks/bench_likelihood.py``).
    So :func:`likelihood_stack` returns the carving there (:func:`carving_fit`).
    """
    return not is_photon_counts(stack) and not np.any(rays.state[rays.considered] == 0)


def deviance_ratio(fit):
    """The Poisson deviance a fit leaves over its read bins, in units of what counts it
    explains would leave on average (``params['expected_deviance']``,
    :func:`shadowcarve.likelihood.model.expected_deviance`): about 1 where the model holds
    what is in the counts, more where something in them is not in it (a response other
    than the stack's, spots off their written positions, echoes). None without the
    expectation (no read bins)."""
    expected = float(fit.params.get("expected_deviance", np.nan))
    if not expected > 0:
        return None
    return round(float(np.nansum(fit.transient_deviance)) / expected, 4)


def write_fit(fit, rays, path, calibration=None):
    """Write a fit's fields and per-ray residuals to ``.npz``, atomically.

    Fields: ``probability``, ``depth`` (nx, ny, nz) float32; ``occupied`` bool (the fit's
    ``occupied``: a reconstruction writes the voxels it kept); ``origin``
    (3,), ``voxel_size`` (metres); ``ray_residual`` (L, S) float32 (z-scores: segments the
    fit explains badly have |z| > 4); ``transient_deviance`` (K, S); ``ray_state`` (L, S)
    int8 (gating's decisions that started the fit); ``alpha``; ``level`` (the level of
    ``probability`` the fit's own occupancy is taken at); with a ``calibration`` its
    ``calibration_*`` arrays (:meth:`shadowcarve.calibration.Calibration.as_arrays`).
    """
    if not str(path).lower().endswith(".npz"):
        raise InputError("evidence_path", f"expected a .npz file name, found '{path}'")
    data = dict(probability=fit.probability.astype(np.float32),
                depth=fit.depth.astype(np.float32), occupied=fit.occupied,
                origin=fit.grid.origin, voxel_size=fit.grid.voxel_size,
                ray_residual=fit.ray_residual.astype(np.float32),
                transient_deviance=fit.transient_deviance, ray_state=rays.state,
                alpha=fit.alpha, level=fit.level)
    if calibration is not None:
        data.update(calibration.as_arrays())
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **data)


@passes_options_to(likelihood_stack)
def run(stack, *, resolution, volume, tof, progress, min_support=MIN_SUPPORT,
        unconstrained="midway", trim_side=TRIM_SIDE, **options):
    """The likelihood method (:data:`shadowcarve.pipeline.METHODS`):
    :func:`likelihood_stack` (its options), the fit cleaned with the rays it blocks
    (:func:`shadowcarve.method.clean_occupancy`).

    Returns
    -------
    output : MethodOutput
    """
    check_trim_side(trim_side)
    if not tof:
        raise InputError("tof", "the likelihood method fits the transients themselves: it "
                                "needs time of flight")
    rays, carving, fit, timings = likelihood_stack(stack, resolution=resolution,
                                                   volume=volume, progress=progress,
                                                   **options)
    settings = {"mode": carving.mode, "footprint_m": carving.params["footprint_m"],
                "min_support": int(min_support), "alpha": round(fit.alpha, 6),
                "smoothness": round(float(fit.params.get("smoothness", 0.0)), 3),
                "deviance_ratio": deviance_ratio(fit)}
    occupied = clean_occupancy(fit.occupied, rays, fit.grid, min_support, settings,
                               timings, unconstrained, fitted=True, trim_side=trim_side)
    field = np.where(occupied, fit.mesh_field(), np.minimum(fit.probability, 0.0))
    return MethodOutput(grid=fit.grid, field=field, level=fit.level, occupied=occupied,
                        unobserved=carving.unobserved, result=fit, rays=rays,
                        timings=timings, settings=settings)
