"""Two-bounce shadow transients of a mesh between two walls.

For every spot l on in a measurement and every detector point s, the segment l -> s is
tested against the mesh by exact ray casting (Open3D ``RaycastingScene``). An unblocked
segment adds a pulse of ``alpha * w(l, s)`` photons (``w = 1/|l-s|^2``, times the
Lambertian cosines when the geometry says so) arriving at
``(|l-g| + |s-l| + |s-h|) / c``, spread by a Gaussian instrument response integrated over
each bin. Dark / ambient counts are a constant rate per bin; noise is Poisson.
"""

import numpy as np
from scipy.special import ndtr

from shadowcarve.geometry import IRF_TAIL, irf_sigma, path_times, radiance_weights
from shadowcarve.io import StackWriter, atomic_path, ground_truth_paths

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
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, dtype=np.float32)),
                        o3d.core.Tensor(np.asarray(mesh.faces, dtype=np.uint32)))
    lp = np.asarray(laser_points, dtype=np.float64)
    dp = np.asarray(detector_points, dtype=np.float64)
    L, S = len(lp), len(dp)
    visible = np.empty((L, S), dtype=bool)
    per = max(1, block_rays // max(S, 1))
    for i in range(0, L, per):
        lpi = lp[i:i + per]
        origin = np.repeat(lpi, S, axis=0)
        direction = (dp[None, :, :] - lpi[:, None, :]).reshape(-1, 3)
        rays = o3d.core.Tensor(np.hstack([origin, direction]).astype(np.float32))
        hit = scene.test_occlusions(rays, tnear=0.0, tfar=1.0).numpy()
        visible[i:i + per] = ~hit.reshape(len(lpi), S)
    return visible


def time_window(times, bin_width, irf_fwhm, margin_bins=2):
    """Start time and bin count that hold every pulse with its IRF tails.

    Parameters
    ----------
    times : array_like of float
        Arrival times, seconds.
    bin_width, irf_fwhm : float
        Seconds.

    Returns
    -------
    t0 : float
        Start of bin 0 (a multiple of ``bin_width``), seconds.
    n_bins : int
    """
    times = np.asarray(times, dtype=float)
    pad = IRF_TAIL * irf_sigma(irf_fwhm) + margin_bins * bin_width
    t0 = np.floor((times.min() - pad) / bin_width) * bin_width
    n_bins = int(np.ceil((times.max() + pad - t0) / bin_width))
    return float(t0), n_bins


def expected_transient(times, amplitudes, t0, bin_width, n_bins, irf_fwhm, out=None):
    """Expected counts of pulses at ``times`` with ``amplitudes`` photons, one row each.

    The Gaussian IRF is integrated exactly over each bin (differences of the normal CDF),
    not sampled at bin centres.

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
    width = min(int(np.ceil(2 * IRF_TAIL * sigma / bin_width)) + 2, n_bins)
    steps = np.arange(width + 1)
    for tau, amp in zip(times, amplitudes):
        rows = np.flatnonzero(amp > 0)
        if rows.size == 0:
            continue
        tau, amp = tau[rows], amp[rows]
        start = np.floor((tau - IRF_TAIL * sigma - t0) / bin_width).astype(np.int64)
        start = np.clip(start, 0, n_bins - width)
        edges = t0 + (start[:, None] + steps[None, :]) * bin_width
        cdf = ndtr((edges - tau[:, None]) / sigma)
        out[rows[:, None], start[:, None] + steps[None, :-1]] += amp[:, None] * np.diff(cdf)
    return out


def alpha_for_photons(geometry, photons):
    """``alpha`` such that the mean unoccluded segment gets ``photons`` expected photons."""
    return float(photons) / float(np.mean(radiance_weights(geometry)))


def _count_dtype(max_rate):
    bound = max_rate + 12.0 * np.sqrt(max_rate) + 20.0
    for dt in (np.uint16, np.uint32):
        if bound < np.iinfo(dt).max:
            return np.dtype(dt)
    return np.dtype(np.uint64)


def synthesize(mesh, geometry, out_path, patterns=None, photons=1000.0, dark=0.0,
               noiseless=False, seed=0, bin_width=8e-12, irf_fwhm=128e-12, dtype=None,
               progress=True, write_ground_truth=True, compression=None):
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
    dark : float
        Expected dark / ambient counts per bin, detector and measurement.
    noiseless : bool
        Write the expected counts (float) instead of a Poisson draw.
    seed : int
        Seed of the Poisson draw.
    bin_width, irf_fwhm : float
        Seconds.
    dtype : numpy dtype, optional
        Stored dtype (default: float32 when noiseless, else the smallest unsigned integer
        that holds the counts).
    progress : bool
        Show a progress bar.
    write_ground_truth : bool
        Also write the mesh (``.gt.ply``) and the visibility ``(L, S)`` bool
        (``.visibility.npy``) beside the stack.
    compression : str, optional
        ``.h5`` only: codec of the counts, a ``shadowcarve.io.COMPRESSIONS`` name (None:
        uncompressed; ``shadowcarve synth`` gives ``shadowcarve.io.DEFAULT_COMPRESSION``).

    Returns
    -------
    info : dict
        ``paths`` (stack, mesh, visibility), ``alpha``, ``t0``, ``n_bins``, ``dtype``,
        ``lit_fraction``.
    """
    from tqdm import tqdm

    L = geometry.n_spots
    patterns = np.eye(L, dtype=np.uint8) if patterns is None else np.asarray(patterns)
    if photons <= 0 or not np.isfinite(photons):
        raise ValueError(f"photons: expected a finite number > 0, found {photons}")
    if dark < 0 or not np.isfinite(dark):
        raise ValueError(f"dark: expected a finite number >= 0, found {dark}")
    visible = segment_visibility(mesh, geometry.laser_points, geometry.detector_points)
    times = path_times(geometry)
    t0, n_bins = time_window(times, bin_width, irf_fwhm)
    alpha = alpha_for_photons(geometry, photons)
    amps = alpha * radiance_weights(geometry) * visible
    if dtype is None:
        peak = float(np.diff(ndtr(np.array([-0.5, 0.5]) * bin_width /
                                  irf_sigma(irf_fwhm)))[0])
        per_meas = max(float(amps[np.flatnonzero(p)].sum(axis=0).max()) for p in patterns)
        dtype = np.float32 if noiseless else _count_dtype(per_meas * peak + dark)
    rng = np.random.default_rng(seed)
    paths = {"stack": str(out_path)}
    extra = {"synth_photons": float(photons), "synth_dark": float(dark),
             "synth_alpha": alpha, "synth_seed": int(seed)}
    with StackWriter(out_path, geometry, patterns, n_bins, bin_width, t0, irf_fwhm, dtype,
                     extra=extra, compression=compression) as writer:
        for k in tqdm(range(len(patterns)), desc="synth", unit="meas", disable=not progress):
            on = np.flatnonzero(patterns[k])
            rate = expected_transient(times[on], amps[on], t0, bin_width, n_bins, irf_fwhm)
            if dark:
                rate += dark
            writer.write(rate if noiseless else rng.poisson(rate))
    if write_ground_truth:
        gt = ground_truth_paths(out_path)
        with atomic_path(gt["mesh"]) as tmp:
            mesh.export(tmp, file_type="ply")
        with atomic_path(gt["visibility"]) as tmp:
            np.save(tmp, visible)
        paths.update(gt)
    return {"paths": paths, "alpha": alpha, "t0": t0, "n_bins": n_bins,
            "dtype": str(np.dtype(dtype)), "lit_fraction": float(visible.mean())}
