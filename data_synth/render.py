"""Two-bounce shadow transients of a mesh between two walls.

For every spot l on in a measurement and every detector point s, the segment l -> s is
tested against the mesh by exact ray casting (Open3D ``RaycastingScene``). An unblocked
segment adds a pulse of ``alpha * w(l, s)`` photons (``w = 1/|l-s|^2``, times the
Lambertian cosines when the geometry says so) arriving at
``(|l-g| + |s-l| + |s-h|) / c``, spread by the instrument response integrated over each
bin: the Gaussian of ``irf_fwhm``, or a measured / SPAD-like
:class:`shadowcarve.response.Response`. Dark / ambient counts are a constant rate per bin
(or one per detector); noise is Poisson, or first-photon counts with pile-up when the
number of laser cycles per histogram is given.
"""

import numpy as np
from scipy.special import ndtr

from shadowcarve.geometry import (IRF_TAIL, irf_sigma, path_times, radiance_weights,
                                  segments_blocked)
from shadowcarve.io import StackWriter, atomic_path, ground_truth_paths, output_set
from shadowcarve.pileup import pileup_histogram

__all__ = ["segment_visibility", "time_window", "fwhm_to_sigma", "expected_transient",
           "alpha_for_photons", "synthesize", "ground_truth_paths"]

#: Standard deviation of a Gaussian with the given FWHM (the library's IRF model).
fwhm_to_sigma = irf_sigma


def segment_visibility(mesh, laser_points, detector_points, block_rays=2_000_000):
    """Which segments ``l -> s`` the mesh leaves unblocked.

    Parameters
    ----------
    mesh : trimesh.Trimesh
    laser_points : (L, 3) float
    detector_points : (S, 3) float
    block_rays : int
        Segments cast at once (bounds memory).

    Returns
    -------
    visible : (L, S) bool
        True where the segment is lit (no intersection strictly between its ends).
    """
    return ~segments_blocked(mesh, laser_points, detector_points, block_rays)


def time_window(times, bin_width, irf_fwhm, margin_bins=2, response=None):
    """Start time and bin count that hold every pulse with its IRF tails.

    Parameters
    ----------
    times : array_like of float
        Arrival times, seconds.
    bin_width, irf_fwhm : float
        Seconds.
    margin_bins : int
    response : Response, optional
        A measured response: the window also holds its support.

    Returns
    -------
    t0 : float
        Start of bin 0 (a multiple of ``bin_width``), seconds.
    n_bins : int
    """
    times = np.asarray(times, dtype=float)
    pad = IRF_TAIL * irf_sigma(irf_fwhm) + margin_bins * bin_width
    before, after = pad, pad
    if response is not None:
        lo, hi = response.support
        before = max(pad, -lo + margin_bins * bin_width)
        after = max(pad, hi + margin_bins * bin_width)
    t0 = np.floor((times.min() - before) / bin_width) * bin_width
    n_bins = int(np.ceil((times.max() + after - t0) / bin_width))
    return float(t0), n_bins


def expected_transient(times, amplitudes, t0, bin_width, n_bins, irf_fwhm, out=None,
                       response=None):
    """Expected counts of pulses at ``times`` with ``amplitudes`` photons, one row each.

    The Gaussian IRF is integrated exactly over each bin (differences of the normal CDF),
    not sampled at bin centres; a measured ``response`` likewise (differences of its
    cumulative response, :meth:`~shadowcarve.response.Response.cdf`).

    Parameters
    ----------
    times : (M, S) float
        Arrival time of pulse m at detector s, seconds.
    amplitudes : (M, S) float
        Expected photons of each pulse (0 for a blocked segment).
    t0, bin_width : float
        Seconds.
    n_bins : int
    irf_fwhm : float
        Seconds.
    out : (S, n_bins) float64, optional
        Accumulated into (pulses are added in the order m = 0, 1, ...).
    response : Response, optional
        Replaces the Gaussian of ``irf_fwhm``.

    Returns
    -------
    counts : (S, n_bins) float64
    """
    times = np.atleast_2d(np.asarray(times, dtype=float))
    amplitudes = np.atleast_2d(np.asarray(amplitudes, dtype=float))
    S = times.shape[1]
    if out is None:
        out = np.zeros((S, n_bins))
    sigma = irf_sigma(irf_fwhm)
    lo, hi = (-IRF_TAIL * sigma, IRF_TAIL * sigma) if response is None else response.support
    width = min(int(np.ceil((hi - lo) / bin_width)) + 2, n_bins)
    cdf_of = (lambda d: ndtr(d / sigma)) if response is None else response.cdf
    steps = np.arange(width + 1)
    for tau, amp in zip(times, amplitudes):
        rows = np.flatnonzero(amp > 0)
        if rows.size == 0:
            continue
        tau, amp = tau[rows], amp[rows]
        start = np.floor((tau + lo - t0) / bin_width).astype(np.int64)
        start = np.clip(start, 0, n_bins - width)
        edges = t0 + (start[:, None] + steps[None, :]) * bin_width
        cdf = cdf_of(edges - tau[:, None])
        out[rows[:, None], start[:, None] + steps[None, :-1]] += amp[:, None] * np.diff(cdf)
    return out


def _echoes(mesh, true, flaws, seed, t0, bin_width, irf_fwhm, response):
    """The object's echoes (:class:`data_synth.echoes.EchoModel`) and the response per
    bin about a bin's centre, or None without them."""
    if flaws is None or not flaws.echo_albedo:
        return None
    from .echoes import EchoModel
    sigma = irf_sigma(irf_fwhm)
    lo, hi = (-IRF_TAIL * sigma, IRF_TAIL * sigma) if response is None else response.support
    h = int(np.ceil(max(-lo, hi) / bin_width)) + 1
    kernel = expected_transient([[t0 + (h + 0.5) * bin_width]], [[1.0]], t0, bin_width,
                                2 * h + 1, irf_fwhm, response=response)[0]
    return EchoModel(mesh, true, flaws.echo_albedo, seed=seed), kernel


def alpha_for_photons(geometry, photons):
    """``alpha`` such that the mean unoccluded segment gets ``photons`` expected photons."""
    return float(photons) / float(np.mean(radiance_weights(geometry)))


def _peak_rate(amps, patterns, bin_width, irf_fwhm):
    """Largest expected counts of one bin (all pulses of a transient at once, Gaussian)."""
    peak = float(np.diff(ndtr(np.array([-0.5, 0.5]) * bin_width / irf_sigma(irf_fwhm)))[0])
    return max(float(amps[np.flatnonzero(p)].sum(axis=0).max()) for p in patterns) * peak


def _count_dtype(max_rate):
    bound = max_rate + 12.0 * np.sqrt(max_rate) + 20.0
    for dt in (np.uint16, np.uint32):
        if bound < np.iinfo(dt).max:
            return np.dtype(dt)
    return np.dtype(np.uint64)


def _checked_inputs(photons, dark, n_detectors, response, bin_width):
    """``dark`` as an array (scalar or (S,)) once it and ``photons`` are checked, and the
    response at ``bin_width`` (or None)."""
    if photons <= 0 or not np.isfinite(photons):
        raise ValueError(f"photons: expected a finite number > 0, found {photons}")
    dark_arr = np.asarray(dark, float)
    if np.any(dark_arr < 0) or not np.all(np.isfinite(dark_arr)) or \
            dark_arr.shape not in ((), (n_detectors,)):
        raise ValueError(f"dark: expected finite numbers >= 0, one or one per detector, "
                         f"found {dark}")
    if response is not None and not np.isclose(response.bin_width, bin_width, rtol=1e-9):
        response = response.resampled(bin_width)
    return dark_arr, response


def _write_ground_truth(mesh, visible, out_path):
    """Write the mesh and the visibility beside the stack; their paths."""
    gt = ground_truth_paths(out_path)
    with atomic_path(gt["mesh"]) as tmp:
        mesh.export(tmp, file_type="ply")
    with atomic_path(gt["visibility"]) as tmp:
        np.save(tmp, visible)
    return gt


def synthesize(mesh, geometry, out_path, patterns=None, photons=1000.0, dark=0.0,
               noiseless=False, seed=0, bin_width=8e-12, irf_fwhm=128e-12, dtype=None,
               progress=None, write_ground_truth=True, response=None, record_response=True,
               laser_cycles=None, compression=None, flaws=None):
    """Render and write the transient stack of ``mesh`` seen by ``geometry``.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        The hidden object, metres.
    geometry : shadowcarve.Geometry
    out_path : str
        ``.npz`` or ``.h5``.
    patterns : (K, L) uint8, optional
        Spots on per measurement (default: one spot per measurement).
    photons : float
        Expected photons of the mean unoccluded segment (sets ``alpha``).
    dark : float or (S,) float
        Expected dark / ambient counts per bin, detector and measurement (one per
        detector: ambient light that differs per detector).
    noiseless : bool
        Write the expected counts (float) instead of a Poisson draw.
    seed : int
        Seed of the Poisson draw.
    bin_width, irf_fwhm : float
        Seconds.
    dtype : numpy dtype, optional
        Stored dtype (default: float32 when noiseless, else the smallest unsigned integer
        that holds the counts).
    progress : bool or None
        Show a progress bar.
        None: on a terminal only (:mod:`shadowcarve.progress`).
    write_ground_truth : bool
        Also write the mesh (``.gt.ply``) and the visibility ``(L, S)`` bool
        (``.visibility.npy``) beside the stack.
    response : shadowcarve.response.Response, optional
        Render with this instrument response instead of the Gaussian of ``irf_fwhm``.
    record_response : bool
        Store ``response`` in the stack (False: it says only ``irf_fwhm``, uncalibrated).
    laser_cycles : int, optional
        First-photon histograms of this many laser cycles (pile-up) instead of Poisson.
    compression : str, optional
        ``.h5`` only: codec of the counts, a ``shadowcarve.io.COMPRESSIONS`` name (None:
        uncompressed; ``shadowcarve synth`` gives ``shadowcarve.io.DEFAULT_COMPRESSION``).
    flaws : data_synth.flaws.Flaws, optional
        Render as an uncalibrated instrument records: at the true spot positions, with
        each detector's skew, dead and hot detectors and the object's echoes
        (:mod:`data_synth.echoes`); write ``geometry`` as it is and
        ``t0`` off by the sync delay (the flaws are kept as ``synth_flaw_*`` fields).

    Returns
    -------
    info : dict
        ``paths`` (stack, mesh, visibility), ``alpha``, ``t0``, ``n_bins``, ``dtype``,
        ``lit_fraction``.
    """
    from shadowcarve.progress import progress_bar

    patterns = np.eye(geometry.n_spots, dtype=np.uint8) if patterns is None else \
        np.asarray(patterns)
    dark_arr, response = _checked_inputs(photons, dark, geometry.n_detectors, response,
                                         bin_width)
    S = geometry.n_detectors
    true = geometry if flaws is None else flaws.true_geometry(geometry)
    visible = segment_visibility(mesh, true.laser_points, true.detector_points)
    times = path_times(true)
    if flaws is not None:
        times = times + flaws.arrival_shift(S)[None, :]
        if np.any(flaws.extra_dark(S)):
            dark_arr = dark_arr + flaws.extra_dark(S)
    t0, n_bins = time_window(times, bin_width, irf_fwhm, response=response)
    alpha = alpha_for_photons(geometry, photons)
    amps = alpha * radiance_weights(true) * visible
    if dtype is None:
        dtype = np.float32 if noiseless else _count_dtype(
            _peak_rate(amps, patterns, bin_width, irf_fwhm) + dark_arr.max())
    rng, paths = np.random.default_rng(seed), {"stack": str(out_path)}
    extra = {"synth_photons": float(photons), "synth_dark": float(dark_arr.mean()),
             "synth_alpha": alpha, "synth_seed": int(seed)}
    if dark_arr.ndim:
        extra["synth_dark_per_detector"] = dark_arr
    alive = np.ones(S)
    if flaws is not None:
        extra.update(flaws.record())
        alive = (~flaws.dead_mask(S)).astype(float)
    draw = (lambda r: r) if noiseless else rng.poisson if laser_cycles is None else \
        (lambda r: pileup_histogram(r, laser_cycles, rng))
    echo = _echoes(mesh, true, flaws, seed, t0, bin_width, irf_fwhm, response)
    written_t0 = t0 if flaws is None else t0 + float(flaws.sync_delay)
    with output_set():       # the stack and its ground truth appear together, or none
        with StackWriter(out_path, geometry, patterns, n_bins, bin_width, written_t0,
                         irf_fwhm, dtype, extra=extra,
                         response=response if record_response else None,
                         laser_cycles=laser_cycles, compression=compression) as writer:
            for k in progress_bar(range(len(patterns)), desc="synth", unit="meas",
                                  show=progress):
                on = np.flatnonzero(patterns[k])
                rate = expected_transient(times[on], amps[on], t0, bin_width, n_bins,
                                          irf_fwhm, response=response)
                if echo is not None:
                    model, kernel = echo
                    rate += model.rate(on, alpha, t0, bin_width, n_bins, kernel,
                                       shift=flaws.arrival_shift(S))
                counts = draw(rate + (dark_arr[:, None] if dark_arr.ndim else dark_arr)
                              if np.any(dark_arr) else rate)
                writer.write(counts if alive.all() else
                             counts * alive[:, None].astype(np.asarray(counts).dtype))
        if write_ground_truth:
            paths.update(_write_ground_truth(mesh, visible, out_path))
    return {"paths": paths, "alpha": alpha, "t0": written_t0, "n_bins": n_bins,
            "dtype": str(np.dtype(dtype)), "lit_fraction": float(visible.mean())}
