"""The numba kernels of shadowcarve, in one private place (all ``cache=True``).

The public modules wrap them in small functions that check shapes and values first;
nothing here checks its inputs.

- :mod:`.traversal`: slab clipping, the exact 3D DDA (``ray_voxels``), centre distances,
  CSR voxel lists, ``R`` and ``R^T`` of the shadow operator, chunk / scratch helpers;
- :mod:`.carving`: per-voxel lit and shadowed evidence, thin and thick rays;
- :mod:`.pulses`: the instrument response, Gaussian or measured (``phi``, ``irf_cdf``,
  ``irf_quantile``, ``irf_extent``, ``irf_window``, ``window_mass``, ``TAIL``)
  and ``P`` / ``P^T`` of the shadow operator;
- :mod:`.likelihood`: the Poisson fit's ray depths, pulses and terms (:mod:`shadowcarve.likelihood`);
- :mod:`.calibration`: lag histograms, per-pulse arrival fits and whole-transient spot fits
  (:mod:`shadowcarve.calibration`, :mod:`shadowcarve.spot_fit`);
- :mod:`.gating`: gate statistics and the per-ray evidence (Poisson likelihoods, cluster
  enumeration and bounded fits);
- :mod:`.tttr`: PicoQuant TTTR records -> histograms (:mod:`shadowcarve.tttr`);
- :mod:`.codecs`: HDF5's Fletcher-32 chunk checksum (:mod:`shadowcarve.io.codecs`).
"""

from .calibration import (MAX_CLUSTER, arrival_slopes, fit_pulses, lag_histograms,
                          near_profiles, shift_scan, shift_terms, transient_terms)
from .carving import count_thick, count_thin
from .gating import (D_FLOOR, MAX_ENUMERATE, binary_cluster, binary_descent, change_delta,
                     enumerate_cluster, gates_within, other_side, gate_evidence, gate_stats, poisson_term)
from .likelihood import (add_pulses, alpha_slope, compact_paths, fill_pulses, gather_windows,
                         path_bounds, path_depths, path_matrix,
                         path_spread, paths_on, poisson_terms,
                         pulses_on_bins,
                         ray_depths, ray_zscores, saturated_terms, spread_depths,
                         transient_flags, tv_free_terms, tv_terms, unit_rates,
                         window_layout)
from .pulses import (TAIL, irf_cdf, irf_extent, irf_quantile, irf_window, phi, pulses_adjoint,
                     pulses_forward, window_mass)
from .traversal import (RAYS_PER_CHUNK, axis_setup, center_distance2, chunk_range, clip_box,
                        clip_to_box, dda_scratch, first_two_labels, hits_box, n_chunks,
                        nearest_unblocked, pin_runs,
                        ray_spread, ray_sums, ray_voxels, segment_lists, slab)

__all__ = ["MAX_CLUSTER", "arrival_slopes", "fit_pulses", "lag_histograms", "near_profiles",
           "shift_scan", "shift_terms", "transient_terms",
           "add_pulses", "alpha_slope", "fill_pulses", "gather_windows", "path_depths",
           "path_matrix", "path_spread", "paths_on", "path_bounds",
           "compact_paths",
           "poisson_terms", "pulses_on_bins", "ray_depths",
           "ray_zscores", "saturated_terms", "spread_depths", "transient_flags", "tv_free_terms",
           "tv_terms",
           "unit_rates", "window_layout", "count_thick", "count_thin", "D_FLOOR", "MAX_ENUMERATE", "binary_cluster",
           "binary_descent", "change_delta", "enumerate_cluster", "gates_within", "other_side", "gate_evidence", "gate_stats",
           "poisson_term", "TAIL", "irf_cdf", "irf_extent", "irf_quantile",
           "irf_window", "phi", "pulses_adjoint",
           "pulses_forward", "window_mass", "RAYS_PER_CHUNK", "axis_setup",
           "center_distance2", "chunk_range", "clip_box", "clip_to_box", "dda_scratch",
           "first_two_labels", "nearest_unblocked", "pin_runs",
           "hits_box", "n_chunks", "ray_spread", "ray_sums", "ray_voxels", "segment_lists",
           "slab"]
