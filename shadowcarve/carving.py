"""Carving a voxel grid with shadow rays: the visual hull of the lit and shadowed rays.

The step shared by the carve method (:mod:`shadowcarve.carve`, which gates a stack and
cleans the result) and by the likelihood fit, which starts from a carving.

Every decided ray is traversed through the grid (exact DDA, numba, parallel over rays;
see :mod:`shadowcarve.voxels` for the segment-voxel rule). Per voxel we keep ``lit`` = the
number of lit rays that carve it and ``shadow`` = the number of shadowed rays that cross
it. Rays marked unknown are never traversed; rays that miss the volume are rejected by
the slab test before any traversal.

Modes
-----
``exact``
    The visual hull: occupied = ``lit == 0 and shadow > 0``; empty = ``lit > 0``.
``robust``
    Probabilistic occupancy in the manner of robust shadow carving (Henley et al.,
    ECCV 2020): with miss probability ``eta`` (a truly shadowed ray decided lit),
    false-alarm probability ``xi`` (a ray through an empty voxel decided shadowed, e.g.
    because it is blocked elsewhere) and prior ``p1``, the log-odds of occupancy is
    ``log(p1/(1-p1)) + lit * log(eta/(1-xi)) + shadow * log((1-eta)/xi)`` and the voxel
    is occupied above ``log(T/(1-T))``. Each lit ray counts with its own confidence: its
    miss probability is ``max(eta, P(shadowed | its evidence))``, so a barely-lit ray
    weighs less than a sure one. With the defaults (eta 0.01, xi 0.85, p1 0.5, T 0.5) one
    sure lit ray outweighs about 18 shadowed rays: a voxel inside the object, crossed by
    tens to hundreds of shadowed rays, survives one wrong "lit" decision, while a voxel
    next to the object, crossed by a few shadowed and a few lit rays, is carved as in
    exact mode.

In both modes a voxel crossed by no decided ray (``lit == 0 and shadow == 0``) is
**unobserved**: it is reported and stored, never called occupied.
"""

from dataclasses import dataclass, field

import numpy as np

from ._kernels import count_thick, count_thin, n_chunks
from .cleanup import fill_cavities
from .errors import InputError
from .voxels import Grid, as_segments, point_spacings, rays_in_box

__all__ = ["Carving", "count_ray_evidence", "carve", "carving_without", "auto_footprint",
           "MODES"]

MODES = ("exact", "robust")

#: ``footprint='auto'`` uses thick rays when voxels are finer than this fraction of the
#: rays' spacing mid-way between the walls (see :func:`auto_footprint`).
AUTO_FOOTPRINT_RATIO = 1.0


@dataclass(frozen=True, eq=False)
class Carving:
    """Result of carving: the evidence each voxel collects from the rays that cross it,
    and what it makes of it (occupied, empty, unobserved) on ``grid`` (a :class:`Grid`).

    Attributes
    ----------
    lit : (nx, ny, nz) float32
        Lit evidence of each voxel: the number of lit rays carving it (exact mode), or
        their summed confidence weights (robust mode, 1 for a sure ray).
    shadow : (nx, ny, nz) uint32
        Shadowed rays crossing each voxel.
    occupied : (nx, ny, nz) bool
    unobserved : (nx, ny, nz) bool
        Crossed by no decided ray.
    log_odds : (nx, ny, nz) float32 or None
        Robust mode only.
    thin_occupied : (nx, ny, nz) bool or None
        Thick rays only: what the same rule calls occupied when each lit ray carves only
        the voxels whose centre lies within ``lit_radius`` voxels of it (the rays' own
        width, not their cones); ``occupied`` less it are the voxels that the cones' rims
        alone carve (see :func:`shadowcarve.cleanup.restore_rims`).
    mode : str
    params : dict
        The parameters used (robust mode: eta, xi, prior, threshold; lit_radius).
    """

    grid: Grid
    lit: np.ndarray
    shadow: np.ndarray
    occupied: np.ndarray
    unobserved: np.ndarray
    log_odds: np.ndarray = None
    thin_occupied: np.ndarray = None
    mode: str = "exact"
    params: dict = field(default_factory=dict)

    def solid(self):
        """(nx, ny, nz) bool: occupied voxels with enclosed cavities filled
        (:func:`shadowcarve.cleanup.fill_cavities`); the mesh is made from this volume."""
        return fill_cavities(self.occupied)

    @property
    def counts(self):
        """Voxel counts: occupied, empty (carved) and unobserved."""
        occ = int(self.occupied.sum())
        unobs = int(self.unobserved.sum())
        return {"occupied": occ, "empty": int(self.occupied.size) - occ - unobs,
                "unobserved": unobs}


def count_ray_evidence(starts, ends, lit_weight, grid, lit_radius=0.5, footprint=None):
    """Traverse segments through a grid and sum lit and shadowed evidence per voxel.

    Parameters
    ----------
    starts, ends : (N, 3) float
        Segment ends (spot, detector point), metres.
    lit_weight : (N,) float or bool
        > 0 for lit rays (their weight, 1 for a sure one), 0 for shadowed rays.
    grid : Grid
    lit_radius : float
        A lit ray carves a voxel it crosses only within this distance of the voxel centre,
        in voxels (0.5: the inscribed sphere; >= 0.87 reproduces the plain cube rule).
    footprint : (float, float), optional
        Thick rays: radius in metres at the start and at the end of each segment (a cone
        in between). A lit ray then carves every voxel whose centre lies within
        ``max(lit_radius * voxel_size, radius)`` of it, a shadowed ray marks the voxels it
        crosses and those whose centre lies within its radius.

    Returns
    -------
    lit : (nx, ny, nz) float32
        Summed weights of the lit rays carving each voxel (a count when all weights are 1).
    shadow : (nx, ny, nz) uint32
        Number of shadowed rays crossing each voxel.
    """
    starts, ends = as_segments(starts, ends)
    weight = np.ascontiguousarray(lit_weight, dtype=np.float32)
    if weight.shape != (len(starts),):
        raise InputError("lit_weight", f"expected shape ({len(starts)},), one per ray, found "
                                       f"{weight.shape}")
    if not np.all(np.isfinite(weight)):
        raise InputError("lit_weight", "expected finite weights, found NaN or inf")
    if not lit_radius > 0:
        raise InputError("lit_radius", f"expected voxels > 0, found {lit_radius}")
    nx, ny, nz = grid.shape
    chunks = n_chunks(len(starts))
    lit_out = np.zeros((chunks, grid.n_voxels), np.float32)
    shadow_out = np.zeros((chunks, grid.n_voxels), np.uint32)
    if len(starts) and footprint is None:
        count_thin(starts, ends, weight, np.asarray(grid.origin, float), grid.voxel_size,
                      nx, ny, nz, lit_radius * grid.voxel_size, lit_out, shadow_out)
    elif len(starts):
        r0, r1 = (float(x) for x in footprint)
        if not (r0 >= 0 and r1 >= 0 and np.isfinite(r0 + r1)):
            raise InputError("footprint", f"expected two radii >= 0 in metres, found "
                             f"{footprint}")
        count_thick(starts, ends, weight, np.asarray(grid.origin, float), grid.voxel_size,
                    np.array(grid.shape, np.int64), lit_radius * grid.voxel_size, r0, r1,
                    lit_out, shadow_out)
    lit = lit_out[0] if chunks == 1 else lit_out.sum(axis=0, dtype=np.float32)
    shadow = shadow_out[0] if chunks == 1 else shadow_out.sum(axis=0, dtype=np.uint32)
    return lit.reshape(grid.shape), shadow.reshape(grid.shape)


def carve(rays, grid, mode="exact", lit_radius=0.5, miss_prob=0.01, false_alarm=0.85,
          prior=0.5, threshold=0.5, footprint="auto"):
    """Carve a grid with shadow rays.

    Parameters
    ----------
    rays : ShadowRays
        From :func:`shadowcarve.gating.gate_stack`.
    grid : Grid
    mode : {'exact', 'robust'}
        See the module docstring.
    lit_radius : float
        Voxels; see :func:`count_ray_evidence`.
    footprint : 'auto', float or (float, float), optional
        Thick rays (see :func:`count_ray_evidence`); ``'auto'``: :func:`auto_footprint`
        (thick where the voxels are finer than the rays), None: thin rays. A single
        number ``f`` makes each ray
        the cone from its spot to the detector's pixel: radius 0 at the spot and
        ``f`` times half the detector spacing at the detector point, so that the rays of
        one spot cover the volume without gaps (``f = 1``). Use it when the voxels are
        finer than the rays; it rounds thin parts off by up to that radius.
    miss_prob : float
        Robust mode: eta, the smallest probability that a ray decided lit is in fact
        shadowed (a floor for model mismatch; a ray's own evidence can only raise it).
    false_alarm : float
        Robust mode: xi, probability that a ray through an empty voxel is decided
        shadowed. Near the object most rays through an empty voxel are blocked by the
        object itself, so it is high (default 0.85).
    prior : float
        Robust mode: prior probability that a voxel is occupied.
    threshold : float
        Robust mode: posterior probability above which a voxel is occupied.

    Returns
    -------
    carving : Carving
    """
    if mode not in MODES:
        raise InputError("mode", f"expected one of {MODES}, found {mode!r}")
    for name, value in (("miss_prob", miss_prob), ("false_alarm", false_alarm),
                        ("prior", prior), ("threshold", threshold)):
        if not 0 < value < 1:
            raise InputError(name, f"expected a probability in (0, 1), found {value}")
    ll, ss = np.nonzero(rays.state != 0)
    starts = rays.laser_points[ll]
    ends = rays.detector_points[ss]
    radii = _footprint_radii(rays, footprint, grid)
    grow = 0.0 if radii is None else max(radii)     # thick rays reach a little further
    inside = rays_in_box(starts, ends, grid.origin - grow, grid.upper + grow)
    ll, ss, starts, ends = ll[inside], ss[inside], starts[inside], ends[inside]
    is_lit = rays.state[ll, ss] > 0
    eta, xi = float(miss_prob), float(false_alarm)
    w_floor = np.log(eta / (1 - xi))                       # weight of a sure lit ray (< 0)
    if mode == "exact":
        weight = is_lit.astype(np.float32)
    else:
        weight = _robust_weights(rays.evidence[ll, ss], is_lit, eta, xi)
    lit, shadow = count_ray_evidence(starts, ends, weight, grid, lit_radius, footprint=radii)
    unobserved = (lit == 0) & (shadow == 0)
    params = {"lit_radius": float(lit_radius), "rays_traversed": int(len(starts)),
              "rays_missing_volume": int((~inside).sum()), "footprint_m": radii}
    rule = _exact_rule if mode == "exact" else _robust_rule(eta, xi, prior, threshold)
    occupied, log_odds = rule(lit, shadow)
    thin = None
    if radii is not None:       # the lit rays again, as thin as they are
        thin_lit, _ = count_ray_evidence(starts[is_lit], ends[is_lit], weight[is_lit], grid,
                                         lit_radius)
        thin = rule(thin_lit, shadow)[0]
    if mode == "robust":
        params.update(miss_prob=eta, false_alarm=xi, prior=float(prior),
                      threshold=float(threshold),
                      shadows_per_lit=float(w_floor / -np.log((1 - eta) / xi)))
    return Carving(grid=grid, lit=lit, shadow=shadow, occupied=occupied,
                   unobserved=unobserved, log_odds=log_odds, thin_occupied=thin, mode=mode,
                   params=params)


def carving_without(carving, rays, drop):
    """The occupied voxels :func:`carve` gives when the lit rays ``drop`` are left out
    (their state 0), from ``carving`` (:func:`carve` of ``rays``) less their own evidence:
    one traversal of those rays alone, not of all.

    Parameters
    ----------
    carving : Carving
        Of ``rays``, with its settings (mode, lit radius, footprint, robust parameters).
    rays : ShadowRays
    drop : (L, S) bool
        Segments to leave out; only the lit ones change the lit evidence (a shadowed one
        left out would change the shadowed counts: not taken).

    Returns
    -------
    occupied : (nx, ny, nz) bool
        As ``carve`` of the rays without them: exactly in the exact mode (weights of 1,
        whole numbers in float32); in the robust mode to the rounding of the float32 sums
        (a remaining lit evidence within 1e-5 of what the voxel had is taken as none: its
        log-odds move by less than 3e-5 of that evidence).
    """
    drop = np.asarray(drop, bool)
    if drop.shape != rays.state.shape:
        raise InputError("drop", f"expected the rays' shape {rays.state.shape}, found "
                                 f"{drop.shape}")
    if (drop & (rays.state < 0)).any():
        raise InputError("drop", "expected lit rays only (a shadowed ray left out changes "
                                 "the shadowed counts)")
    p, grid = carving.params, carving.grid
    ll, ss = np.nonzero(drop & (rays.state > 0))
    starts, ends = rays.laser_points[ll], rays.detector_points[ss]
    radii = p["footprint_m"]
    grow = 0.0 if radii is None else max(radii)
    inside = rays_in_box(starts, ends, grid.origin - grow, grid.upper + grow)
    ll, ss, starts, ends = ll[inside], ss[inside], starts[inside], ends[inside]
    if carving.mode == "exact":
        weight, rule = np.ones(len(ll), np.float32), _exact_rule
    else:
        eta, xi = p["miss_prob"], p["false_alarm"]
        weight = _robust_weights(rays.evidence[ll, ss], np.ones(len(ll), bool), eta, xi)
        rule = _robust_rule(eta, xi, p["prior"], p["threshold"])
    gone, _ = count_ray_evidence(starts, ends, weight, grid, p["lit_radius"], footprint=radii)
    lit = carving.lit - gone
    lit[(gone > 0) & (lit <= 1e-5 * carving.lit)] = 0.0        # nothing of theirs left
    return rule(lit, carving.shadow)[0]


def _exact_rule(lit, shadow):
    """(occupied, None): the visual hull of the lit and shadowed evidence."""
    return (lit == 0) & (shadow > 0), None


def _robust_rule(eta, xi, prior, threshold):
    """The robust mode's rule: lit and shadowed evidence -> (occupied, log-odds)."""
    def rule(lit, shadow):
        log_odds = lit * np.float32(np.log(eta / (1 - xi)))
        log_odds += shadow.astype(np.float32) * np.float32(np.log((1 - eta) / xi))
        log_odds += np.float32(np.log(prior / (1 - prior)))
        return (log_odds > np.log(threshold / (1 - threshold))) & (shadow > 0), log_odds
    return rule


def auto_footprint(laser_points, detector_points, voxel_size):
    """The footprint scale the rays need on a grid: 1 (thick rays) where the voxels are
    finer than the spacing of the rays mid-way between the walls, else None (thin rays).

    Parameters
    ----------
    laser_points : (L, 3) float
    detector_points : (S, 3) float
    voxel_size : float
        Metres.
    """
    spot, det = point_spacings(laser_points, detector_points)
    if not np.isfinite(det):     # one detector point: no spacing to size thick rays by
        return None
    fan = 0.5 * min(spot, det)   # spacing of the rays of one spot / detector mid-way
    return 1.0 if voxel_size < AUTO_FOOTPRINT_RATIO * fan else None


def _footprint_radii(rays, footprint, grid):
    """(r_start, r_end) in metres of the thick rays, or None (see :func:`carve`)."""
    if isinstance(footprint, str):
        if footprint != "auto":
            raise InputError("footprint", f"expected 'auto', a scale > 0 or None, found "
                                          f"{footprint!r}")
        footprint = auto_footprint(rays.laser_points, rays.detector_points, grid.voxel_size)
    if footprint is None:
        return None
    if np.ndim(footprint) == 0:
        if not float(footprint) > 0:
            raise InputError("footprint", f"expected a scale > 0, found {footprint}")
        _, det = point_spacings(rays.laser_points, rays.detector_points)
        if not np.isfinite(det):
            raise InputError("footprint", "thick rays are sized by the detector spacing, and "
                                          "this stack has one detector point; use none")
        return (0.0, 0.5 * float(footprint) * det)
    return tuple(float(x) for x in footprint)


def _robust_weights(evidence, is_lit, eta, xi):
    """Confidence weight of each lit ray in [0, 1] (0 for shadowed rays): the log-odds
    weight of its own miss probability, the posterior of "shadowed" given its evidence
    (at least ``eta``), relative to a sure lit ray's."""
    w_floor = np.log(eta / (1 - xi))
    ev = np.clip(evidence, -50.0, 50.0)
    eta_ray = np.maximum(1.0 / (1.0 + np.exp(ev)), eta)
    return np.where(is_lit, np.clip(np.log(eta_ray / (1 - xi)) / w_floor, 0.0, 1.0), 0.0)
