"""The default method: carving, or the likelihood fit where gating leaves rays unsure.

Gating decides each ray alone; when more than :data:`AUTO_LIKELIHOOD_FRACTION` of the rays
are unknown or weakly lit (:func:`shadowcarve.method.unsure_fraction`), the carving is
replaced by the fit of the whole transient (:mod:`shadowcarve.likelihood`), started from
the same rays. Its options are those of both methods.

The fit never replaces a carving that explains the counts as well: both occupancies,
each opaque where it is occupied, are scored by the Poisson deviance of the same model
(:func:`shadowcarve.likelihood.occupancy_deviance`, at the fit's alpha and dark levels),
and the carving (the carve method's result) is kept where the fit's deviance is not
lower (the fit's own 0.5 level set, cavities filled, must be lower too: a fit whose
surface only a lower level (:func:`shadowcarve.likelihood.occupied_level`) brings level
with the carving's counts does not replace it), or where the fit collapsed: fewer than
:data:`COLLAPSE_FRACTION` of the carving's occupied voxels while the carving explains the
counts better than an empty volume (its shadowed rays are real). ``settings['fit_check']``
says which and why.

A fit that is kept gets back the carving's voxels near its surface that it does not rule
out (:func:`keep_carved_surface`): the total-variation prior spreads the fitted surface
over a voxel or two, and where no ray decides a surface voxel (most on the side that
faces the laser wall, which the rays graze) the prior takes it out while the carving,
which keeps every voxel no lit ray crosses, keeps it. Without them the fit holds a few
per cent less of the object than the carving at a few photons per ray.
"""

import time
from dataclasses import replace

import numpy as np

from . import carve, likelihood
from .carve import carve_stack
from .cleanup import TRIM_SIDE, fill_cavities, near_surface
from .errors import InputError
from .likelihood import likelihood_stack
from .method import (MIN_SUPPORT, check_trim_side, method_options, passes_options_to,
                     unsure_fraction)

__all__ = ["run", "AUTO_LIKELIHOOD_FRACTION", "COLLAPSE_FRACTION", "choose_fit",
           "keep_carved_surface", "SURFACE_BAND", "SURFACE_PROBABILITY", "TRIMMED_BAND"]

#: the likelihood is fitted when more than this fraction of the rays is unsure
AUTO_LIKELIHOOD_FRACTION = 0.005

#: a fit with fewer occupied voxels than this fraction of the carving's has collapsed
#: when the carving explains the counts better than an empty volume
COLLAPSE_FRACTION = 0.5

#: :func:`keep_carved_surface`: the carving's voxels within this many face steps of the
#: fit's occupied voxels, where the fit's probability is at least
#: :data:`SURFACE_PROBABILITY`. Measured on three scenes at 1 to 300 photons per ray, per
#: spot and K = 4, 64^3 (``benchmarks/bench_lowlight.py``): with two steps the default's
#: GT recall is at most 0.004 below the carving's wherever it fits (38 stacks; the fit
#: alone up to 0.061 below), Chamfer-L1 2.6 mm lower to 4.4 mm higher than the fit's
#: alone; one step left it up to 0.022 below; with no bound whole slabs of the carving
#: that no ray decides came back (Chamfer up to 9 mm worse than the fit's)
SURFACE_BAND = 2
#: the fit's probability below which it rules a voxel out; 0.2 (the lowest level
#: :func:`shadowcarve.likelihood.occupied_level` tries) added 6-42 % more voxels for at
#: most 0.005 of GT recall (and up to 1.9 mm of Chamfer-L1)
SURFACE_PROBABILITY = 0.3
#: :func:`keep_carved_surface`: face steps within which the fit's voxels that its clean-up
#: trimmed come back. At two (as any other voxel) they regrew the unconstrained space the
#: trim had cut: the blob at 2 photons per ray got 1,500 voxels back of which none was the
#: object's, Chamfer-L1 18.0 mm against 15.4 with one; none at all cost up to 0.03 of GT
#: recall (a blob at 5 photons: 0.989 -> 0.956; one step: 0.979). Measured on 14 stacks of
#: three scenes, per spot and K = 4, 2 to 300 photons, 64^3: Chamfer-L1 0 to 2.6 mm lower
#: than with two steps, GT recall at most 0.010 lower
TRIMMED_BAND = 1


def choose_fit(deviance, voxels, collapse_fraction=COLLAPSE_FRACTION):
    """Whether the fit replaces the carving, and why (one line).

    Parameters
    ----------
    deviance : dict
        Poisson deviances of the counts given the ``'fit'``, the ``'carving'`` and an
        ``'empty'`` volume (:func:`shadowcarve.likelihood.occupancy_deviance`), and
        optionally ``'fit_half'``, the fit's 0.5 level set's.
    voxels : dict
        Occupied voxels of the ``'fit'`` and the ``'carving'``.
    collapse_fraction : float

    Returns
    -------
    keep_fit : bool
    reason : str
    """
    fit, carving, empty = deviance["fit"], deviance["carving"], deviance["empty"]
    if voxels["fit"] < collapse_fraction * voxels["carving"] and carving < empty:
        return False, (f"the fit collapsed to {voxels['fit']} occupied voxels against the "
                       f"carving's {voxels['carving']}, whose shadows the counts hold "
                       f"(deviance {carving:.1f} against {empty:.1f} for an empty volume)")
    half = deviance.get("fit_half", fit)
    if fit < carving and not half < carving:
        return False, (f"the fit explains the counts better than the carving at its chosen "
                       f"level but not at 0.5 (Poisson deviance {fit:.1f} and {half:.1f}, "
                       f"against {carving:.1f}): too close a call to replace it")
    if not fit < carving:
        return False, (f"the fit explains the counts no better than the carving (Poisson "
                       f"deviance {fit:.1f}, {half:.1f} at its 0.5 level, against "
                       f"{carving:.1f})")
    return True, (f"the fit explains the counts better than the carving (Poisson deviance "
                  f"{fit:.1f} against {carving:.1f})")


def keep_carved_surface(fit, carved, band=SURFACE_BAND, probability=SURFACE_PROBABILITY,
                        trimmed_band=TRIMMED_BAND):
    """The likelihood method's output with the carving's voxels near its surface that it
    does not rule out added: those of ``carved.occupied`` within ``band`` face steps of
    ``fit.occupied`` (:func:`shadowcarve.cleanup.near_surface`) inside the fit's solid at
    ``probability`` (:func:`shadowcarve.cleanup.fill_cavities` of the probability at least
    that). Of the fit's own voxels that its clean-up took out (``fit.result.occupied`` but
    not ``fit.occupied``: space no ray constrains, parts that explain no shadow) only those
    within ``trimmed_band`` face steps come back: the carving keeps that space for want of a
    lit ray, which is no reason to grow it back; one step restores the voxel the cut
    through it rounds off. Each is opaque in the field the mesh is drawn from (1, as in the
    carving's).

    Parameters
    ----------
    fit, carved : MethodOutput
        The likelihood method's (its ``result`` a LikelihoodFit, whose ``occupied`` is
        the fit's before the clean-up) and the carve method's, on one grid.
    band, trimmed_band : int
        Face steps, >= 0 (``trimmed_band`` at most ``band``).
    probability : float
        In (0, 1).

    Returns
    -------
    output : MethodOutput
        ``settings['carving_voxels_kept']``: how many were added.
    """
    if not 0 < probability < 1:
        raise InputError("probability", f"expected a probability in (0, 1), found "
                                        f"{probability!r}")
    near = near_surface(fit.occupied, carved.occupied, band)
    if near.any():
        near &= fill_cavities(fit.result.probability >= probability)
        trimmed = near & fit.result.occupied & ~fit.occupied
        if trimmed.any() and trimmed_band < band:
            near &= ~trimmed | near_surface(fit.occupied, carved.occupied, trimmed_band)
    field = np.array(fit.field, dtype=np.float32)
    field[near] = 1.0
    return replace(fit, occupied=fit.occupied | near, field=field,
                   settings={**fit.settings, "carving_voxels_kept": int(near.sum())})


def _check_fit(fit, carved):
    """:func:`choose_fit` of the likelihood method's output ``fit`` against the carve
    method's ``carved``, from the deviances the fit's level choice scored on its own crop
    (the fit's level sets, ``carved`` as its ``compare_with`` and an empty volume)."""
    result = fit.result
    levels, scored = result.params["level_deviance"], result.params["deviance"]
    deviance = {"fit": levels[result.level], "carving": scored["compared"],
                "empty": scored["empty"], "fit_half": levels.get(0.5, levels[result.level])}
    return choose_fit(deviance, {"fit": int(fit.occupied.sum()),
                                 "carving": int(carved.occupied.sum())})


@passes_options_to(carve_stack, likelihood_stack)
def run(stack, *, resolution, volume, tof, progress, min_support=MIN_SUPPORT,
        unconstrained="midway", trim_side=TRIM_SIDE, **options):
    """Carving; the likelihood fit instead where gating leaves rays unsure and the fit
    explains the counts better than the carving (:func:`choose_fit`).

    Parameters
    ----------
    stack, resolution, volume, tof, progress, min_support, unconstrained, trim_side
        As for :func:`shadowcarve.carve.run`.
    **options
        Options of :func:`shadowcarve.carve.carve_stack` (they go to the carving) and of
        :func:`shadowcarve.likelihood.likelihood_stack` (they go to the fit).

    Returns
    -------
    output : MethodOutput
        ``settings['method']`` says which method ran.
    """
    check_trim_side(trim_side)
    carving_options = method_options(carve_stack)
    rays, carving, timings = carve_stack(stack, resolution=resolution, volume=volume,
                                         tof=tof, progress=progress,
                                         **{k: v for k, v in options.items()
                                            if k in carving_options})
    unsure = unsure_fraction(rays)
    carved = carve.carve_output(rays, carving, dict(timings), min_support, unconstrained,
                                trim_side)
    if not tof or unsure <= AUTO_LIKELIHOOD_FRACTION:
        return replace(carved, settings={"method": "carve", **carved.settings})
    fit_options = method_options(likelihood_stack)
    opts = {k: v for k, v in options.items() if k in fit_options}
    opts.update(min_support=min_support, unconstrained=unconstrained, trim_side=trim_side)
    if options.get("ambient") is None:   # the fit's own first gating and carving: the same
        opts.update(rays=rays, carving=carving)
    opts["compare_with"] = carved.occupied        # scored with the fit's level sets
    fit = likelihood.run(stack, resolution=resolution, volume=volume, tof=tof,
                         progress=progress, **opts)
    t = time.perf_counter()
    keep, why = (True, "not fitted") if fit.result.iterations == 0 else \
        _check_fit(fit, carved)
    if keep and fit.result.iterations:
        fit = keep_carved_surface(fit, carved)
    timings = {f"carve {k}": v for k, v in carved.timings.items()}
    timings.update(fit.timings, **{"fit check": time.perf_counter() - t})
    unsure_text = f"{100 * unsure:.1f} % of the rays unsure"
    if not keep:
        return replace(carved, timings=timings,
                       settings={"method": f"carve (the likelihood fit not kept; "
                                           f"{unsure_text})",
                                 "fit_check": why,
                                 "deviance_ratio": fit.settings.get("deviance_ratio"),
                                 **carved.settings})
    return replace(fit, timings=timings,
                   settings={"method": f"likelihood ({unsure_text})", "fit_check": why,
                             **fit.settings})
