"""tal (y-tal ``HDF5_TAL``, ``tal.io.NLOSCaptureData``) captures <-> transient stacks.

Read and written with h5py, following y-tal 0.20's own on-disk layout (y-tal is not
needed); the exact field mapping is in ``docs/interop.md``. ``H`` holds time on its first
axis and the times are metres of optical path; ``t_start + i * delta_t`` is the start of
bin ``i``. A stack written here reads back bit-exactly: the values a metre conversion
would round are kept in ``scene_info['shadowcarve']``. A tal file read here keeps what it
needs to be written back unchanged in the extra field ``tal_layout``.

Units: metres and seconds in the API; file fields in metres of path are converted with
``c = SPEED_OF_LIGHT``.
"""

import json
import os

import numpy as np

from ..errors import InputError
from ..geometry import SPEED_OF_LIGHT, Geometry
from ._hdf5_checks import open_h5
from ._tal_fields import (GEOM_KEYS, GRID_FORMATS, H_FORMATS, TAL_KEYS, check_tal_shapes,
                          grid_points, load_scene_info, read_tal_raw, write_tal_fields)
from ._tal_layout import (decode_extras, layout_of, narrow, scene_section, section_of,
                          tal_volume)
from ._tal_transients import TalTransients, outside_windows_zero, write_h
from .files import atomic_path, not_a_file
from .registry import H5_EXTENSIONS, Format, register
from .stack import FORMAT, TransientStack, pattern_kind, sensor_from_fields

__all__ = ["read_tal", "write_tal", "tal_header", "H_FORMATS", "GRID_FORMATS", "TAL_KEYS",
           "ALIGN_TOLERANCE", "TAL_EXTENSIONS"]

#: File name extensions of a tal capture (lower case).
TAL_EXTENSIONS = (".h5", ".hdf5")
_ALIGN = ("exact", "nearest")
#: A leg is bin-aligned under ``align='exact'`` when it is within this many bins of a
#: whole number of bins.
ALIGN_TOLERANCE = 1e-6


def tal_header(path):
    """Lines describing a tal file's own fields (for ``shadowcarve info``)."""
    with open_h5(str(path), "tal file") as f:
        raw = read_tal_raw(f, str(path))
        lines = [f"  tal H        {raw['H_format']} {tuple(raw['H'].shape)} {raw['H'].dtype}"]
    for key in ("sensor_grid_xyz", "laser_grid_xyz"):
        v = raw.get(key)
        fmt = raw.get(key.replace("_xyz", "_format"))
        lines.append(f"  tal {key:<16} {None if v is None else v.shape} ({fmt})")
    for key in ("delta_t", "t_start"):
        v = raw.get(key)
        lines.append(f"  tal {key:<16} {v!r} m of optical path")
    lines.append(f"  tal t_accounts_first_and_last_bounces "
                 f"{raw.get('t_accounts_first_and_last_bounces')}")
    info = load_scene_info(raw.get("scene_info"))
    if info:
        lines.append(f"  tal scene_info keys {sorted(info)}")
    return lines


# ---------------------------------------------------------------------------------------
# tal -> stack

def read_tal(path, irf_fwhm=None, laser_origin=None, camera_origin=None, align="exact"):
    """Read a tal (y-tal ``HDF5_TAL``) capture as a transient stack.

    The file stays open (``H`` is read one measurement at a time); close the stack, or
    use it in a ``with`` block.

    Parameters
    ----------
    path : str
        ``.h5`` / ``.hdf5`` written by ``tal.io.write_capture`` (or :func:`write_tal`).
    irf_fwhm : float, optional
        Seconds. tal has no such field; default: the value a shadowcarve-written file
        recorded, else one bin (``delta_t / c``).
    laser_origin, camera_origin : (3,) float, optional
        Metres; replace ``laser_xyz`` / ``sensor_xyz`` (needed where the file lacks them).
    align : {'exact', 'nearest'}
        Only for files with ``t_accounts_first_and_last_bounces = False``, whose times
        leave out ``|l - g|`` and ``|s - h|``: each transient is moved by those legs, in
        whole bins. ``'exact'`` requires every shift to be a whole number of bins (within
        ``ALIGN_TOLERANCE``); ``'nearest'`` rounds it, a timing error of at most half a bin
        (the largest is kept in the extra field ``tal_align_error``, seconds).

    Returns
    -------
    stack : TransientStack
        With the extra field ``tal_layout`` (JSON) from which :func:`write_tal` writes the
        file back unchanged.
    """
    path = str(path)
    if align not in _ALIGN:
        raise InputError("align", f"expected one of {_ALIGN}, found {align!r}")
    if not os.path.isfile(path):
        raise InputError(f"tal file '{path}': {not_a_file(path)}")
    f = open_h5(path, "tal file")
    try:
        return _stack_from_tal(f, path, irf_fwhm, laser_origin, camera_origin, align)
    except BaseException:
        f.close()
        raise


def _check_tal_times(raw, path):
    """InputError unless H_format, delta_t, t_start and the legs flag are usable."""
    fmt = raw["H_format"]
    if fmt in (None, "UNKNOWN"):
        raise InputError(f"tal file '{path}': field 'H_format': expected one of "
                         f"T_Si, T_Sx_Sy, T_Li_Si, T_Lx_Ly_Sx_Sy, found {fmt}")
    for key in ("delta_t", "t_start"):
        if raw.get(key) is None:
            raise InputError(f"tal file '{path}': field '{key}': missing (metres of "
                             f"optical path)")
    if not (np.isfinite(raw["delta_t"]) and raw["delta_t"] > 0):
        raise InputError(f"tal file '{path}': field 'delta_t': expected metres > 0, found "
                         f"{raw['delta_t']!r}")
    if not np.isfinite(raw["t_start"]):
        raise InputError(f"tal file '{path}': field 't_start': expected a finite number, "
                         f"found {raw['t_start']!r}")
    if raw.get("t_accounts_first_and_last_bounces") is None:
        raise InputError(f"tal file '{path}': field 't_accounts_first_and_last_bounces': "
                         f"missing (whether the times include |l-g| and |s-h|)")


def _tal_grids(raw, path):
    """Spots, detector points and their grid shapes, checked against ``H``."""
    sensors, sensor_shape = grid_points(raw, "sensor_grid_xyz", path)
    lasers, laser_shape = grid_points(raw, "laser_grid_xyz", path)
    if sensors is None or lasers is None:
        missing = "sensor_grid_xyz" if sensors is None else "laser_grid_xyz"
        raise InputError(f"tal file '{path}': field '{missing}': missing")
    check_tal_shapes(raw, len(lasers), len(sensors), sensor_shape, laser_shape, path)
    return lasers, sensors, laser_shape, sensor_shape


def _own_section(info):
    """scene_info['shadowcarve'] of a shadowcarve-written file, else None."""
    section = info.get("shadowcarve") if isinstance(info.get("shadowcarve"), dict) else None
    return section if section is not None and section.get("format") == FORMAT else None


def _tal_patterns(raw, L, sensor_shape, laser_shape, section, path):
    """Per-spot formats are the identity; T_Si / T_Sx_Sy one measurement of all spots."""
    fmt = raw["H_format"]
    if fmt in ("T_Li_Si", "T_Lx_Ly_Sx_Sy"):
        return np.eye(L, dtype=np.uint8)
    if L > 1 and (raw.get("sensor_grid_format") == raw.get("laser_grid_format")
                  and sensor_shape == laser_shape) and section is None:
        raise InputError(f"tal file '{path}': H_format {fmt} with a laser grid shaped "
                         f"like the sensor grid {sensor_shape} is a paired (confocal) "
                         f"capture, one laser point per sensor point; a two-bounce "
                         f"stack needs every detector to see the same spots")
    return np.ones((1, L), dtype=np.uint8)


def _tal_origins(raw, laser_origin, camera_origin, path):
    """``laser_origin`` / ``camera_origin`` (3,) metres: given, else the file's."""
    origins = {}
    for name, key, given in (("laser_origin", "laser_xyz", laser_origin),
                             ("camera_origin", "sensor_xyz", camera_origin)):
        value = raw.get(key) if given is None else np.asarray(given, dtype=float)
        if value is None:
            raise InputError(name, f"tal file '{path}': field '{key}': missing; it is "
                             f"needed for the {'first' if key == 'laser_xyz' else 'last'} "
                             f"leg of every path; give it (X Y Z, metres)")
        value = np.asarray(value, dtype=float).reshape(-1)
        if value.shape != (3,):
            raise InputError(f"tal file '{path}': field '{key}': expected (3,), found "
                             f"{value.shape}")
        origins[name] = value
    return origins


def _leg_shifts(raw, lasers, sensors, origins, K, align, path):
    """Whole-bin shifts that add the left-out legs: ``(offsets, n_min, error_s)``.

    ``offsets`` (K, S) int >= 0 place each transient in a window ``offsets.max()`` bins
    longer, starting ``n_min`` bins after the file's ``t_start``; ``error_s`` is the
    largest rounding, seconds.
    """
    dt_m = raw["delta_t"]
    first = np.linalg.norm(lasers - origins["laser_origin"], axis=1)     # (L,)
    last = np.linalg.norm(sensors - origins["camera_origin"], axis=1)    # (S,)
    if K == 1 and len(lasers) > 1:
        spread = float(np.ptp(first))
        if spread > ALIGN_TOLERANCE * dt_m:
            raise InputError(f"tal file '{path}': times leave out the first leg "
                             f"|l-g|, which differs by {spread:.3g} m between the "
                             f"spots of one multiplexed measurement; no single time "
                             f"shift adds it (t_accounts_first_and_last_bounces = "
                             f"False)")
        first = first[:1]
    shift = (first[:, None] + last[None, :]) / dt_m                      # (K, S) bins
    whole = np.rint(shift)
    err = float(np.max(np.abs(shift - whole)))
    if align == "exact" and err > ALIGN_TOLERANCE:
        raise InputError("align", f"tal file '{path}': times leave out |l-g| and |s-h| "
                         f"(t_accounts_first_and_last_bounces = False) and adding them "
                         f"is not a whole number of bins (up to {err:.3f} bins off); "
                         f"use 'nearest' to move each transient by the nearest "
                         f"whole bin, a timing error of at most "
                         f"{err * dt_m / SPEED_OF_LIGHT * 1e12:.3g} ps")
    whole = whole.astype(np.int64)
    n_min = int(whole.min())
    return whole - n_min, n_min, err * dt_m / SPEED_OF_LIGHT


def _tal_seconds(raw, n_min, section):
    """``(bin_width, t0)`` seconds; a shadowcarve-written file's exact values if close."""
    dt_m, ts_m = raw["delta_t"], raw["t_start"]
    bin_width = dt_m / SPEED_OF_LIGHT
    t0 = (ts_m + n_min * dt_m) / SPEED_OF_LIGHT
    if section is not None:
        bw_s, t0_s = section.get("bin_width"), section.get("t0")
        if isinstance(bw_s, float) and abs(bw_s - bin_width) <= 1e-12 * bin_width:
            bin_width = bw_s
        if isinstance(t0_s, float) and abs(t0_s - t0) <= max(1e-9 * bin_width,
                                                            8 * np.spacing(abs(t0))):
            t0 = t0_s
    return bin_width, t0


def _tal_geometry(raw, origins, lasers, sensors, sensor_shape, info, section, path):
    """The Geometry, and extra ``tal_*_normals`` where the file's normals are not unit."""
    detector_grid = tuple(sensor_shape) if len(sensor_shape) == 2 else None
    if section is not None and "detector_grid" in section:
        g = section["detector_grid"]
        detector_grid = None if g is None else tuple(int(v) for v in g)
    keys = (("laser_normals", "laser_grid_normals"),
            ("detector_normals", "sensor_grid_normals"))
    normals = {name: raw[key].reshape(-1, 3) for name, key in keys
               if raw.get(key) is not None}
    try:
        geometry = Geometry(laser_origin=origins["laser_origin"],
                            camera_origin=origins["camera_origin"], laser_points=lasers,
                            detector_points=sensors, detector_grid=detector_grid,
                            radiance_model=(section or {}).get("radiance_model",
                                                               "inverse_square"),
                            **tal_volume(info, section), **normals)
    except InputError as err:
        raise InputError(f"tal file '{path}': {err}") from None
    extra = {"tal_" + key: np.array(raw[key]) for name, key in keys
             if name in normals and not np.array_equal(getattr(geometry, name),
                                                       normals[name])}
    return geometry, extra


def _counts_dtype(raw, section):
    """The counts' dtype: a shadowcarve-written file's recorded one, else H's."""
    if section is not None and isinstance(section.get("counts_dtype"), str):
        try:
            return np.dtype(section["counts_dtype"])
        except TypeError:
            pass
    return raw["H"].dtype


def _tal_layout_record(raw, sensor_shape, laser_shape, seconds, overridden):
    """What :func:`write_tal` needs to write the file back unchanged (JSON-able)."""
    bin_width, t0, irf_fwhm = seconds
    return {
        "H_format": raw["H_format"], "H_dtype": raw["H"].dtype.str,
        "n_bins": int(raw["H"].shape[0]),
        "sensor_grid_format": raw.get("sensor_grid_format"),
        "laser_grid_format": raw.get("laser_grid_format"),
        "sensor_grid_shape": list(sensor_shape), "laser_grid_shape": list(laser_shape),
        "dtypes": {k: (None if raw.get(k) is None else raw[k].dtype.str)
                   for k in GEOM_KEYS},
        "delta_t": raw["delta_t"], "t_start": raw["t_start"],
        "delta_t_dtype": raw.get("delta_t_dtype"), "t_start_dtype": raw.get("t_start_dtype"),
        "t_accounts_first_and_last_bounces": bool(raw["t_accounts_first_and_last_bounces"]),
        "volume_format": raw.get("volume_format"),
        "absent": raw.get("absent", []),
        "scene_info": raw.get("scene_info"),
        "bin_width": bin_width, "t0": t0, "irf_fwhm": float(irf_fwhm),
        "origins_overridden": list(overridden),
    }


def _stack_from_tal(f, path, irf_fwhm, laser_origin, camera_origin, align):
    raw = read_tal_raw(f, path)
    _check_tal_times(raw, path)
    lasers, sensors, laser_shape, sensor_shape = _tal_grids(raw, path)
    info = load_scene_info(raw.get("scene_info"))
    section = _own_section(info)
    patterns = _tal_patterns(raw, len(lasers), sensor_shape, laser_shape, section, path)
    K = patterns.shape[0]
    origins = _tal_origins(raw, laser_origin, camera_origin, path)
    offsets, n_bins, n_min = None, None, 0
    if not raw["t_accounts_first_and_last_bounces"]:
        offsets, n_min, align_error = _leg_shifts(raw, lasers, sensors, origins, K, align,
                                                  path)
        n_bins = int(raw["H"].shape[0]) + int(offsets.max())
    bin_width, t0 = _tal_seconds(raw, n_min, section)
    geometry, extra = _tal_geometry(raw, origins, lasers, sensors, sensor_shape, info,
                                    section, path)
    file_irf = (section or {}).get("irf_fwhm")
    if not isinstance(file_irf, float):
        file_irf = bin_width             # tal has no IRF: one bin, unless recorded
    if irf_fwhm is None:
        irf_fwhm = file_irf
    counts_dtype = _counts_dtype(raw, section)
    transients = TalTransients(raw["H"], raw["H_format"], K, len(sensors), n_bins=n_bins,
                               offsets=offsets, dtype=counts_dtype)
    sensor = {}
    if section is not None:
        extra.update(decode_extras(section.get("extra")))
        sensor = decode_extras(section.get("sensor"))
    response, cycles = sensor_from_fields(sensor, bin_width)
    if offsets is not None:
        extra["tal_bin_shift"] = (offsets + n_min).astype(np.int32)
        extra["tal_align_error"] = np.float64(align_error)
    layout = _tal_layout_record(raw, sensor_shape, laser_shape, (bin_width, t0, irf_fwhm),
                                (laser_origin is not None, camera_origin is not None))
    # what writing this stack back must match to reuse scene_info unchanged (an IRF
    # given here, not by the file, is then recorded)
    layout["signature"] = dict(scene_section(geometry, bin_width, t0, irf_fwhm,
                                             counts_dtype, extra, sensor),
                               irf_fwhm=float(file_irf))
    extra["tal_layout"] = np.array(json.dumps(layout))
    return TransientStack(geometry=geometry, patterns=patterns, transients=transients,
                          bin_width=bin_width, t0=t0, irf_fwhm=irf_fwhm, extra=extra,
                          source=path, closer=f.close, response=response,
                          laser_cycles=cycles)


# ---------------------------------------------------------------------------------------
# stack -> tal

def _check_tal_output(stack, path, dtype, compression):
    """The stack's pattern kind (identity or multiplexed) and the dtype of ``H``."""
    if os.path.splitext(path)[1].lower() not in TAL_EXTENSIONS:
        raise InputError(f"tal path '{path}': expected a .h5 or .hdf5 file name")
    if compression not in (None, "gzip", "lzf"):
        raise InputError("compression", f"expected None, 'gzip' or 'lzf', found "
                         f"{compression!r}")
    kind = pattern_kind(stack.patterns)
    if kind not in ("identity", "multiplexed"):
        raise InputError(f"field 'patterns': tal holds one spot per measurement "
                         f"(T_Li_Si) or one measurement (T_Si); this stack has "
                         f"{stack.n_measurements} measurements of several spots each "
                         f"(grouped), which tal cannot hold; keep it as .npz/.h5")
    h_dtype = np.dtype(stack.transients.dtype if dtype is None else dtype)
    if h_dtype.kind not in "iuf":
        raise InputError("dtype", f"expected an integer or float dtype, found {h_dtype}")
    return kind, h_dtype


def _h_layout(stack, kind, lay):
    """``(H_format, sensor grid shape, laser grid shape, H shape after time)``."""
    g, S, L = stack.geometry, stack.n_detectors, stack.n_spots
    fmt = lay.get("H_format")
    if kind == "identity" and stack.n_measurements == 1 and fmt not in ("T_Li_Si",
                                                                       "T_Lx_Ly_Sx_Sy"):
        kind = "multiplexed"  # one spot, one measurement: tal's single-laser T_Sx_Sy / T_Si
    grid2 = g.detector_grid is not None
    if kind == "identity":
        lshape = lay.get("laser_grid_shape") or []
        if not (fmt == "T_Lx_Ly_Sx_Sy" and len(lshape) == 2
                and int(np.prod(lshape)) == L and grid2):
            fmt = "T_Li_Si"
    else:
        fmt = "T_Si" if fmt == "T_Si" or not grid2 else "T_Sx_Sy"
    # grid shapes: a tal file's own (same sizes), else what the H format implies
    sensor_shape = list(g.detector_grid) if fmt in ("T_Sx_Sy", "T_Lx_Ly_Sx_Sy") else [S]
    own = lay.get("sensor_grid_shape")
    if own and int(np.prod(own)) == S and (len(own) == 2 or fmt in ("T_Si", "T_Li_Si")):
        if fmt not in ("T_Sx_Sy", "T_Lx_Ly_Sx_Sy") or list(own) == sensor_shape:
            sensor_shape = list(own)
    laser_shape = [L]
    own = lay.get("laser_grid_shape")
    if own and int(np.prod(own)) == L and (fmt == "T_Lx_Ly_Sx_Sy" or fmt in (
            "T_Si", "T_Sx_Sy") or lay.get("H_format") == fmt):
        laser_shape = list(own)
    h_tail = {"T_Si": [S], "T_Li_Si": [L, S], "T_Sx_Sy": list(sensor_shape)}.get(
        fmt, list(laser_shape) + list(sensor_shape))
    return fmt, sensor_shape, laser_shape, h_tail


def _tal_times_out(stack, lay):
    """``(accounts, offsets, T_out, delta_t, t_start)``: restore a tal file's own times
    (legs left out) where the stack still holds them, else include the legs (metres)."""
    K, S, T = stack.n_measurements, stack.n_detectors, stack.n_bins
    shift = stack.extra.get("tal_bin_shift")
    if (lay.get("t_accounts_first_and_last_bounces") is False and shift is not None
            and np.shape(shift) == (K, S)):
        shift = np.asarray(shift, dtype=np.int64)
        offsets = shift - int(shift.min())
        T_out = int(lay.get("n_bins", T - int(offsets.max())))
        if T_out >= 1 and T_out + int(offsets.max()) == T and \
                outside_windows_zero(stack, offsets, T_out):
            return False, offsets, T_out, lay["delta_t"], lay["t_start"]
    dt_m = stack.bin_width * SPEED_OF_LIGHT
    ts_m = stack.t0 * SPEED_OF_LIGHT
    if lay and lay.get("t_accounts_first_and_last_bounces") and \
            lay.get("bin_width") == stack.bin_width and lay.get("t0") == stack.t0:
        dt_m, ts_m = lay["delta_t"], lay["t_start"]
    return True, None, T, dt_m, ts_m


def _scene_info_text(stack, lay, accounts, dtype):
    """A tal file's own scene_info when nothing it records changed, else with a new
    ``shadowcarve`` section (YAML)."""
    import yaml  # lazy: only tal files need it
    section = section_of(stack)
    info_text = lay.get("scene_info")
    if lay.get("signature") != section or not accounts == \
            lay.get("t_accounts_first_and_last_bounces", True) or dtype is not None:
        info = load_scene_info(info_text)
        info["shadowcarve"] = section
        info_text = yaml.safe_dump(info)
    return info_text


def _grid_fmt(shape):
    return "X_Y_3" if len(shape) == 2 else "N_3"


def _tal_normals(stack, name, key, shape, dtypes):
    """A geometry's normals as a tal grid: the file's own values when they are these."""
    value = getattr(stack.geometry, name)
    if value is None:
        return None
    raw = stack.extra.get("tal_" + key)
    if raw is not None:
        raw = np.asarray(raw)
        flat = raw.reshape(-1, 3).astype(float)
        if flat.shape == value.shape and np.array_equal(
                flat / np.linalg.norm(flat, axis=1)[:, None], value):
            return raw.reshape(list(shape) + [3])
    return narrow(np.asarray(value, dtype=float), dtypes.get(key)).reshape(list(shape) + [3])


def _tal_values(stack, lay, sensor_shape, laser_shape, times, info_text):
    """Every tal field but ``H`` and ``H_format``, as written."""
    g, dtypes = stack.geometry, lay.get("dtypes", {})
    accounts, dt_m, ts_m = times

    def grid(points, shape, key):
        arr = narrow(np.asarray(points, dtype=float), dtypes.get(key))
        return arr.reshape(list(shape) + [3])

    return {
        "sensor_xyz": narrow(g.camera_origin, dtypes.get("sensor_xyz")),
        "sensor_grid_xyz": grid(g.detector_points, sensor_shape, "sensor_grid_xyz"),
        "sensor_grid_normals": _tal_normals(stack, "detector_normals",
                                            "sensor_grid_normals", sensor_shape, dtypes),
        "sensor_grid_format": _grid_fmt(sensor_shape),
        "laser_xyz": narrow(g.laser_origin, dtypes.get("laser_xyz")),
        "laser_grid_xyz": grid(g.laser_points, laser_shape, "laser_grid_xyz"),
        "laser_grid_normals": _tal_normals(stack, "laser_normals", "laser_grid_normals",
                                           laser_shape, dtypes),
        "laser_grid_format": _grid_fmt(laser_shape),
        "volume_format": lay.get("volume_format"),
        "delta_t": np.dtype(lay.get("delta_t_dtype") or "<f8").type(dt_m),
        "t_start": np.dtype(lay.get("t_start_dtype") or "<f8").type(ts_m),
        "t_accounts_first_and_last_bounces": np.bool_(accounts),
        "scene_info": info_text,
    }


def write_tal(stack, path, dtype=None, compression=None, progress=None):
    """Write a stack as a tal (y-tal ``HDF5_TAL``) capture, atomically.

    Per-spot stacks (identity patterns) become ``T_Li_Si`` (or ``T_Lx_Ly_Sx_Sy`` when
    read from such a file), one-measurement stacks ``T_Si`` / ``T_Sx_Sy`` (the laser grid
    holds every spot that is on); grouped patterns have no tal form and are refused. The
    times include the first and last legs, with ``laser_xyz`` / ``sensor_xyz`` the
    origins, unless the stack was read from a tal file without them (then the file's own
    times are restored). The exact seconds, the IRF, the volume and the extra fields go
    in ``scene_info['shadowcarve']``, which y-tal ignores.

    Parameters
    ----------
    stack : TransientStack
    path : str
        ``.h5`` or ``.hdf5``.
    dtype : numpy dtype, optional
        Stored dtype of ``H`` (default: the counts' dtype; y-tal's reconstructions expect
        ``float32``). Integer counts stored as float are restored on reading.
    compression : {None, 'gzip', 'lzf'}
        HDF5 compression of ``H``.
    progress : bool or None
        Show a progress bar over measurements.
        None: on a terminal only (:mod:`shadowcarve.progress`).
    """
    import h5py  # lazy: only HDF5 files need it
    path = str(path)
    kind, h_dtype = _check_tal_output(stack, path, dtype, compression)
    lay = layout_of(stack) or {}
    fmt, sensor_shape, laser_shape, h_tail = _h_layout(stack, kind, lay)
    accounts, offsets, T_out, dt_m, ts_m = _tal_times_out(stack, lay)
    info_text = _scene_info_text(stack, lay, accounts, dtype)
    values = _tal_values(stack, lay, sensor_shape, laser_shape, (accounts, dt_m, ts_m),
                         info_text)
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        H = f.create_dataset("H", shape=[T_out] + h_tail, dtype=h_dtype,
                             compression=compression, chunks=True if compression else None)
        write_h(stack, H, fmt, h_tail, offsets, T_out, h_dtype, progress)
        write_tal_fields(f, fmt, values, absent=set(lay.get("absent", [])))


# ---------------------------------------------------------------------------------------
# in the registry of input formats

def _claims(path, f):
    return "H" in f and "H_format" in f


def _read(path, verify, options):
    return read_tal(path, **options)


def _write(stack, path, compression, dtype, progress):
    write_tal(stack, path, dtype=dtype, progress=progress,
              compression=None if compression == "none" else compression)


register(Format(name="tal", family="tal",
                label="tal capture (y-tal HDF5_TAL), shown as the stack it converts to",
                noun="tal capture", extensions=H5_EXTENSIONS, claims=_claims, read=_read,
                options=("irf_fwhm", "laser_origin", "camera_origin", "align"),
                header=tal_header, write=_write, write_dtype=True))
