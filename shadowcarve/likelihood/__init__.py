"""Occupancy from the whole transient: the Poisson likelihood of the stack.

Gating decides each ray alone; here the occupancy of every voxel is fitted to every read
bin of every transient at once, so rays that gating leaves unknown (their pulses overlap
in a multiplexed measurement) still count, and a ray's weak evidence is weighed against
its neighbours' instead of drilling a line through the object.

Model
-----
Voxel v holds an optical depth ``x_v >= 0`` per voxel length (``sigma_v = x_v / h``, h the
voxel size): a segment r = (l -> s) is unoccluded with transmittance
``T_r = exp(-sum_v x_v c_rv)``, ``c_rv`` the chord of r, in voxel lengths, through the ball
of ``radius`` voxels at the centre of each voxel v that r crosses (the exact DDA of
:mod:`shadowcarve.voxels`; ``radius = 0``: the length of r inside the cube). The
occupancy probability of a voxel is ``p_v = 1 - exp(-x_v)`` (the chance that a ray
through its centre is blocked); the mesh is a level set of p (below). The expected counts
of transient (k, s) are THE model of the synthesizer and of :mod:`shadowcarve.gating`::

    mu_ks(t) = sum_{l on in k} alpha g_ks w(l, s) T_ls IRF(t - tau_ls) + d_ks

with ``w`` the radiance weight, IRF the instrument response integrated over each bin (the
Gaussian of ``irf_fwhm``, or the stack's measured response, as in gating), ``d_ks`` the
dark counts per bin (:func:`shadowcarve.gating.dark_levels`) and ``g_ks = 1`` or, with a
reference capture of the empty scene, the reference's counts over the modelled ones (as
in gating). Rays that miss the grid are always lit, and the detector points the stack
lists as bad (``bad_detectors``) are left out. Only the bins inside some ray's window
are read (``tau +- window_sigmas * sigma``, or the central interval of a measured
response holding the same mass: its diffusion tail is inside; the union per transient,
precomputed once), so an evaluation costs O(rays x window), not O(K S T).

Fit
---
Minimise ``sum_bins (mu - n log mu) + smoothness * TV(p) + sparsity * sum p`` (the
data term as the deviance / 2) over ``0 <= x <= max_depth`` with SciPy's L-BFGS-B, started
from the carving (``init_depth`` where it is occupied, 0 elsewhere); alpha is calibrated by
maximum likelihood in alternation (:func:`likelihood_stack`).
``TV(p) = sum over neighbour pairs sqrt((p_u - p_v)^2 + eps^2) - eps``: nats per unit
jump of p across a voxel face, so a wrong "lit" ray drills only when its evidence beats
the surface it would open. The gradient is exact: with ``r_t = 1 - n_t / mu_t``,
``dF/dT_r = alpha g w_r sum_t r_t IRF_r(t)``, ``dT_r / dx_v = -T_r c_rv``, so
``grad_x = D^T (-T * dF/dT)`` with ``D`` the chord matrix (matrix-free, numba).

Crop
----
The fit's free voxels are the bounding box of the start's occupied voxels grown by
``margin`` (:func:`crop_box`, default ``CROP_MARGIN`` = 3); the others stay at x = 0
(empty), where the fit over the whole grid starts them and, on the scenes measured,
leaves them below p = 0.5 but for a little fog far from the object (see
``CROP_MARGIN``). The crop
(:meth:`TransientModel.crop`) keeps every read bin and the rays that enter its box;
the others cross only voxels fixed empty, so they are lit whatever the fit does and
their pulses join the background, like those of the rays that miss the grid. Its
objective and gradient are the whole grid's at x = 0 outside (to round-off): fewer
variables, fewer and shorter rays, the same function. L-BFGS-B's steps, though, depend
on every variable's gradient (its scaling is ``y^T y / s^T y`` over all of them), so
after the same iterations the two fits end a little apart (a few voxels of a thousand).
Inside the box only the voxels that no sure lit ray rules out, and the carving's, grown
by ``margin``, are the optimiser's variables (the ``free`` of :func:`fit_occupancy`);
the rest of the box stays at x = 0: L-BFGS-B's steps cost in proportion to its variables.

Level
-----
The occupied voxels are ``p >= level`` and the mesh is that level set: 0.5, or lower
where a wider solid explains the counts at least as well (:func:`occupied_level`: the
lowest of ``LEVELS``, 0.5 down to 0.2, whose opaque occupancy's Poisson deviance is not
above the 0.5 level set's). With few photons per ray the prior spreads the surface and
the object's voxels settle between 0.2 and 0.5.

Outputs: the occupancy probability field, the occupied voxels ``p >= level``, and per-ray
residuals: the matched-filter z-score of each segment's pulse, about N(0, 1) where the
result explains the data; ``z < -4`` (less light than modelled) or ``z > 4`` on a
segment the fit calls lit flags segments the model explains badly (model mismatch,
calibration, a wrong geometry). On segments the fit calls blocked the expected counts are
the dark counts alone, a few counts per window: there z is skewed (a few dark counts give
z of 3 to 6) and means little.

Modules
-------
``model`` (:class:`TransientModel`, :func:`transient_model`: the read bins, windows and
pulses, the expected counts and Poisson terms), ``fit`` (:func:`objective`, the priors,
:func:`fit_occupancy`, :func:`carving_fit`) and ``job`` (:func:`likelihood_stack`: gate,
carve, calibrate, fit; the method's :func:`run`).
"""

from .fit import (CROP_MARGIN, LEVELS, LikelihoodFit, alpha_given_transmittance, carving_fit,
                  crop_box, fit_occupancy, objective, occupancy_deviance, occupancy_deviances,
                  occupied_level, tv_prior)
from .job import (auto_smoothness, decided_exactly, deviance_ratio, likelihood_stack, run,
                  write_fit)
from .model import (PATHS_MAX_BYTES, PATHS_MEMORY_FRACTION, PoissonWorkspace,
                    TransientModel, expected_deviance, transient_model)

__all__ = ["TransientModel", "transient_model", "PoissonWorkspace", "LikelihoodFit",
           "fit_occupancy", "likelihood_stack", "objective", "alpha_given_transmittance",
           "tv_prior", "crop_box", "auto_smoothness", "write_fit", "decided_exactly",
           "carving_fit", "occupancy_deviance", "occupancy_deviances", "run", "CROP_MARGIN",
           "PATHS_MAX_BYTES", "PATHS_MEMORY_FRACTION", "LEVELS", "occupied_level",
           "expected_deviance", "deviance_ratio"]
