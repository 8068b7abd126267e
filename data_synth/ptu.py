"""A synthesised stack written as a lab's capture: PicoQuant ``.ptu`` files and a setup.

:func:`write_ptu_capture` writes each measurement of a stack as one T3 image-mode
``.ptu`` file with ptufile's own writer (``ptufile.imwrite``: real T3 photon records
with line and frame markers, as a scanned SPAD records them), and the setup file that
``shadowcarve import`` reads back (``docs/capture.md``). The counts survive exactly:
every histogram bin becomes that many photon records.

Times: a photon of total path time ``t`` is written at the TCSPC delay
``t + sync_delay`` of a laser period of ``sync_period`` seconds, so the stack's bin
``i`` is raw delay bin ``round((t0 + sync_delay) / bin_width) + i``; the setup's
``window`` keeps just the stack's bins.
"""

import math
import os

import numpy as np

from shadowcarve.errors import InputError

__all__ = ["write_ptu_capture", "capture_setup"]


def capture_setup(stack, files, sync_delay=0.0, window=True, corners=False):
    """The setup-file mapping of a stack's geometry and a list of files (one per
    measurement, in order).

    Parameters
    ----------
    stack : shadowcarve.TransientStack
        With a detector grid (the image of each file).
    files : list of str
        File names relative to the setup file, one per measurement.
    sync_delay : float
        Seconds.
    window : bool
        Keep just the stack's time window.
    corners : bool
        Give the detector grid by three corners (as surveyed) instead of every point
        (exact to the last bit).

    Returns
    -------
    setup : dict
        YAML/JSON-ready (plain floats and lists).
    """
    g = stack.geometry
    nu, nv = g.detector_grid
    grid = g.detector_points.reshape(nu, nv, 3)
    detectors = {"shape": [nu, nv], "points": g.detector_points.tolist()}
    if corners:
        detectors = {"shape": [nu, nv], "corner_00": grid[0, 0].tolist()}
        if nu > 1:
            detectors["corner_10"] = grid[-1, 0].tolist()
        if nv > 1:
            detectors["corner_01"] = grid[0, -1].tolist()
    setup = {"format": "shadowcarve.setup/1",
             "laser_origin": g.laser_origin.tolist(),
             "camera_origin": g.camera_origin.tolist(),
             "laser_points": g.laser_points.tolist(),
             "detector_points": detectors,
             "irf_fwhm": float(stack.irf_fwhm),
             "sync_delay": float(sync_delay),
             "measurements": [{"file": name, "spots": np.flatnonzero(p).tolist()}
                              for name, p in zip(files, stack.patterns)]}
    for key, normals in (("laser_normal", g.laser_normals), ("detector_normal",
                                                            g.detector_normals)):
        if normals is not None:
            same = np.all(normals == normals[0])
            setup[key] = normals[0].tolist() if same else normals.tolist()
    if g.radiance_model != "inverse_square":
        setup["radiance_model"] = g.radiance_model
    if g.has_volume:
        setup["volume"] = {"min": g.volume_min.tolist(), "max": g.volume_max.tolist()}
    if window:
        setup["window"] = [float(stack.t0), float(stack.t_end)]
    return setup


def _image(counts, grid):
    """(1, nv, nu, 1, T) uint16 image of ``(S, T)`` counts: line y is grid v, x is u."""
    nu, nv = grid
    img = np.asarray(counts).reshape(nu, nv, -1).transpose(1, 0, 2)
    return np.ascontiguousarray(img[None, :, :, None, :]).astype(np.uint16)


def write_ptu_capture(stack, folder, sync_period=20e-9, sync_delay=0.0, name="meas",
                      setup_name="setup.yaml", progress=None, corners=False):
    """Write every measurement of ``stack`` as a T3 image ``.ptu`` file, and the setup.

    Parameters
    ----------
    stack : shadowcarve.TransientStack
        Integer counts, a detector grid (``nu x nv``: file images of ``nv`` lines of
        ``nu`` pixels).
    folder : str
        Existing folder; the files are ``NAME000.ptu``, ... and ``setup_name``.
    sync_period : float
        Seconds between laser pulses (the record's global resolution; 20 ns: 50 MHz).
    sync_delay : float
        Seconds added to every path time (the setup's ``sync_delay``).
    name : str
    setup_name : str
        ``.yaml`` or ``.json``.
    progress : bool
    corners : bool
        Give the detector grid by three corners (:func:`capture_setup`).

    Returns
    -------
    setup_path : str
    """
    import ptufile
    import yaml
    from shadowcarve.progress import progress_bar
    if stack.geometry.detector_grid is None or stack.transients.dtype.kind not in "iu":
        raise InputError("stack", "expected integer counts on a detector grid")
    bw = stack.bin_width
    shift = int(round((stack.t0 + sync_delay) / bw))
    period_bins = int(round(sync_period / bw))
    if shift < 0 or shift + stack.n_bins > min(period_bins, 4096):
        raise InputError("sync_period", f"the stack's bins {shift}-{shift + stack.n_bins} "
                                        f"do not fit a period of {period_bins} bins")
    files = []
    for k in progress_bar(range(stack.n_measurements), desc="ptu", show=progress):
        img = _image(stack.measurement(k), stack.geometry.detector_grid)
        hist = np.zeros(img.shape[:4] + (shift + stack.n_bins,), np.uint16)
        hist[..., shift:] = img
        # one photon per sync period at most: a pixel needs as many periods as photons
        busiest = int(img.sum(axis=-1, dtype=np.int64).max())
        pixel_time = sync_period * max(64, 2 ** math.ceil(math.log2(1.25 * busiest + 1)))
        files.append(f"{name}{k:03d}.ptu")
        ptufile.imwrite(os.path.join(folder, files[-1]), hist, global_resolution=sync_period,
                        tcspc_resolution=bw, pixel_time=pixel_time)
    setup = capture_setup(stack, files, sync_delay, corners=corners)
    path = os.path.join(folder, setup_name)
    with open(path, "w") as fh:
        if path.endswith(".json"):
            import json
            json.dump(setup, fh, indent=1)
        else:
            yaml.safe_dump(setup, fh, sort_keys=False, default_flow_style=None)
    return path
