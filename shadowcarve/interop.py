"""Other file formats: tal (y-tal) HDF5 captures and the first paper's MATLAB ``.mat`` files.

Both map onto a :class:`~shadowcarve.stack.TransientStack`; the exact field mapping is in
``docs/interop.md``.

- **tal** (``HDF5_TAL``, ``tal.io.NLOSCaptureData``): read and written here with h5py,
  following y-tal 0.20's own on-disk layout (y-tal is not needed). ``H`` holds time on its
  first axis and the times are metres of optical path; ``t_start + i * delta_t`` is the
  start of bin ``i``. A stack written here reads back bit-exactly: the values a metre
  conversion would round are kept in ``scene_info['shadowcarve']``. A tal file read here
  keeps what it needs to be written back unchanged in the extra field ``tal_layout``.
- **mat**: the MATLAB file read by the first paper's code (``scipy.io.loadmat``): ``trans``
  multiplexed transients on a detector grid described by ``img_wall_center`` /
  ``img_wall_size``, ``l_coords`` the spots, ``t_min`` / ``t_res`` metres of path. Import
  only.

Units: metres and seconds in the API; file fields in metres of path are converted with
``c = SPEED_OF_LIGHT``.
"""

import json
import os
import zipfile

import numpy as np

from .errors import InputError
from .fileio import new_temp_path, publish
from .geometry import SPEED_OF_LIGHT, Geometry
from .stack import FORMAT, TransientStack, read_stack, stack_format_of

__all__ = ["FORMATS", "detect_format", "read_any", "read_tal", "write_tal", "read_mat",
           "tal_header", "mat_header", "H_FORMATS", "GRID_FORMATS"]

#: What :func:`detect_format` returns.
FORMATS = ("stack-npz", "stack-h5", "tal", "mat")

#: y-tal's ``HFormat`` and ``GridFormat`` enums (name -> stored integer), tal/enums.py.
H_FORMATS = {"UNKNOWN": 0, "T_Sx_Sy": 1, "T_Lx_Ly_Sx_Sy": 2, "T_Si": 3, "T_Li_Si": 4}
GRID_FORMATS = {"UNKNOWN": 0, "N_3": 1, "X_Y_3": 2}
_VOLUME_FORMATS = {"UNKNOWN": 0, "N_3": 1, "X_Y_Z_3": 2, "X_Y_3": 3}
_ENUMS = {"H_format": H_FORMATS, "sensor_grid_format": GRID_FORMATS,
          "laser_grid_format": GRID_FORMATS, "volume_format": _VOLUME_FORMATS}
#: Every field of an NLOSCaptureData, in y-tal's order (write_capture writes all of them;
#: read_capture rejects any other root key).
TAL_KEYS = ("H", "H_format", "sensor_xyz", "sensor_grid_xyz", "sensor_grid_normals",
            "sensor_grid_format", "laser_xyz", "laser_grid_xyz", "laser_grid_normals",
            "laser_grid_format", "volume_format", "delta_t", "t_start",
            "t_accounts_first_and_last_bounces", "scene_info")
_GEOM_KEYS = ("sensor_xyz", "sensor_grid_xyz", "sensor_grid_normals", "laser_xyz",
              "laser_grid_xyz", "laser_grid_normals")
_H5 = (".h5", ".hdf5")
_ALIGN = ("exact", "nearest")
#: A leg is bin-aligned under ``align='exact'`` when it is within this many bins of a
#: whole number of bins.
ALIGN_TOLERANCE = 1e-6


# ---------------------------------------------------------------------------------------
# detection

def _h5py():
    import h5py
    return h5py


def _mat_version(path):
    """'5' (or 4), '7.3' from the 128-byte MATLAB header, None if there is none."""
    with open(path, "rb") as fh:
        head = fh.read(128)
    if head.startswith(b"MATLAB 7.3 MAT-file"):
        return "7.3"
    if head.startswith(b"MATLAB 5.0 MAT-file"):
        return "5"
    return None


def detect_format(path):
    """Which format a file holds, from its name and its content.

    Parameters
    ----------
    path : str

    Returns
    -------
    fmt : {'stack-npz', 'stack-h5', 'tal', 'mat'}

    Raises
    ------
    InputError
        A missing file, an unknown extension, or a file of none of these formats.
    """
    path = str(path)
    ext = os.path.splitext(path)[1].lower()
    if ext not in (".npz", ".mat") + _H5:
        raise InputError(f"input file '{path}': unknown extension {ext!r}; expected .npz, "
                         f".h5 or .hdf5 (stack or tal capture) or .mat")
    if not os.path.isfile(path):
        raise InputError(f"input file '{path}': no such file")
    if ext == ".npz":
        if not zipfile.is_zipfile(path):
            raise InputError(f"input file '{path}': not a zip (.npz) file, so not a "
                             f"shadowcarve stack")
        return "stack-npz"
    if ext == ".mat":
        if _mat_version(path) is None:
            raise InputError(f"input file '{path}': no MATLAB 5.0 / 7.3 MAT-file header; "
                             f"not a MATLAB .mat file")
        return "mat"
    if ext in _H5:
        h5py = _h5py()
        try:
            f = h5py.File(path, "r")
        except OSError as err:
            raise InputError(f"input file '{path}': not a readable HDF5 file "
                             f"({err})") from None
        with f:
            fmt = f.attrs.get("format")
            if fmt is None and "format" in f and isinstance(f["format"], h5py.Dataset):
                fmt = f["format"][()]
            if isinstance(fmt, bytes):
                fmt = fmt.decode()
            if fmt is not None:
                if str(fmt) != FORMAT:
                    raise InputError(f"input file '{path}': field 'format' is {fmt!r}, "
                                     f"expected {FORMAT!r}")
                return "stack-h5"
            if "H" in f and "H_format" in f:
                return "tal"
            keys = sorted(f.keys())
            if "data" in f and "cameraGridPositions" in f:
                raise InputError(f"input file '{path}': a Z-NLOS (HDF5_ZNLOS) dataset; "
                                 f"convert it to HDF5_TAL with y-tal first "
                                 f"(tal.io.read_capture, then tal.io.write_capture)")
            raise InputError(f"input file '{path}': HDF5 with neither a shadowcarve stack "
                             f"(no 'format' = {FORMAT!r}) nor a tal capture (no 'H' and "
                             f"'H_format'); found {keys[:8]}")
    raise InputError(f"input file '{path}': unknown extension {ext!r}; expected .npz, .h5 "
                     f"or .hdf5 (stack or tal capture) or .mat")


def read_any(path, fmt=None, **options):
    """Read a stack, a tal capture or a ``.mat`` file as a :class:`TransientStack`.

    Parameters
    ----------
    path : str
    fmt : {None, 'stack', 'tal', 'mat'}
        Format to read; None detects it (:func:`detect_format`).
    **options
        Passed to :func:`read_tal` or :func:`read_mat` (``irf_fwhm``, ``laser_origin``,
        ``camera_origin``, ``align``); a stack takes none of them.

    Returns
    -------
    stack : TransientStack
    """
    kind = detect_format(path) if fmt is None else fmt
    options = {k: v for k, v in options.items() if v is not None}
    if kind.startswith("stack"):
        given = sorted(k for k, v in options.items() if v is not None)
        if given:
            raise InputError(f"options {given}: a shadowcarve stack holds these itself; "
                             f"they apply to tal and .mat inputs only")
        return read_stack(path)
    if kind == "tal":
        return read_tal(path, **options)
    if kind == "mat":
        options.pop("align", None)
        return read_mat(path, **options)
    raise InputError(f"format: expected one of stack, tal, mat, found {fmt!r}")


# ---------------------------------------------------------------------------------------
# YAML of tal's scene_info: read with a safe loader that decodes numpy arrays and scalars
# (y-tal dumps them with python/object tags) without executing anything.

def _yaml_loader():
    import yaml

    class Loader(yaml.SafeLoader):
        pass

    def construct(loader, suffix, node):
        if isinstance(node, yaml.MappingNode):
            data = loader.construct_mapping(node, deep=True)
        elif isinstance(node, yaml.SequenceNode):
            data = loader.construct_sequence(node, deep=True)
        else:
            data = loader.construct_scalar(node)
        return _decode_python_tag(suffix, data)

    Loader.add_multi_constructor("tag:yaml.org,2002:python/", construct)
    return Loader


def _np_dtype(obj):
    """numpy dtype from a decoded ``numpy.dtype`` apply-node, or None."""
    if not isinstance(obj, dict) or "args" not in obj:
        return None
    try:
        code = str(obj["args"][0])
        order = obj.get("state", [None, "|"])[1]
        dt = np.dtype((order if order in "<>" else "") + code)
    except (TypeError, ValueError, IndexError, KeyError):
        return None
    return dt if dt.kind in "biufc" else None


def _decode_python_tag(suffix, data):
    if suffix.startswith("tuple"):
        return list(data) if isinstance(data, (list, tuple)) else data
    if suffix.startswith("name:"):
        return suffix[5:]
    if suffix.startswith("object/apply:numpy") and suffix.endswith("dtype"):
        return {"args": data.get("args") if isinstance(data, dict) else data,
                "state": data.get("state") if isinstance(data, dict) else None}
    if suffix.startswith("object/apply:numpy") and suffix.endswith("_reconstruct"):
        try:
            state = data["state"]
            shape, dt, fortran, raw = state[1], _np_dtype(state[2]), state[3], state[4]
            if dt is not None and isinstance(raw, bytes):
                arr = np.frombuffer(raw, dtype=dt).reshape(shape, order="F" if fortran
                                                           else "C")
                return arr.tolist()
        except (KeyError, IndexError, TypeError, ValueError):
            pass
    if suffix.startswith("object/apply:numpy") and suffix.endswith("scalar"):
        try:
            dt, raw = _np_dtype(data[0]), data[1]
            if dt is not None and isinstance(raw, bytes):
                return np.frombuffer(raw, dtype=dt)[0].item()
        except (IndexError, TypeError, ValueError):
            pass
    return f"<unsupported YAML python/{suffix}>"


def _load_scene_info(text):
    """scene_info YAML -> dict (empty if none or unreadable); never runs code."""
    import yaml
    if text is None:
        return {}
    try:
        out = yaml.load(text, Loader=_yaml_loader())  # noqa: S506 - safe loader subclass
    except yaml.YAMLError:
        return {}
    return out if isinstance(out, dict) else {}


# ---------------------------------------------------------------------------------------
# tal: raw fields

def _read_tal_raw(f, path):
    """The fields of an open tal file: arrays, enum names, floats, scene_info text."""
    h5py = _h5py()
    raw = {"path": path}
    unknown = [k for k in f.keys() if k not in TAL_KEYS]
    raw["unknown_keys"] = unknown
    for key in TAL_KEYS:
        if key == "H":
            continue
        if key not in f:
            raw[key] = None
            raw.setdefault("absent", []).append(key)
            continue
        ds = f[key]
        if not isinstance(ds, h5py.Dataset):
            raise InputError(f"tal file '{path}': field '{key}' is a group, expected a "
                             f"dataset")
        value = ds[()]
        if isinstance(value, h5py.Empty) or ds.shape is None:
            raw[key] = None
            continue
        if key in _ENUMS:
            raw[key] = _enum_name(key, ds, value, path)
        elif key == "scene_info":
            raw[key] = value.decode() if isinstance(value, bytes) else str(value)
        elif key == "t_accounts_first_and_last_bounces":
            raw[key] = bool(np.asarray(value).reshape(-1)[0])
        elif key in ("delta_t", "t_start"):
            arr = np.asarray(value)
            if arr.size != 1 or arr.dtype.kind not in "iuf":
                raise InputError(f"tal file '{path}': field '{key}': expected one number "
                                 f"(metres of optical path), found {arr.shape} {arr.dtype}")
            raw[key] = float(arr.reshape(()))
            raw[key + "_dtype"] = arr.dtype.str
        else:
            arr = np.asarray(value)
            if arr.dtype.kind not in "iuf":
                raise InputError(f"tal file '{path}': field '{key}': expected numbers, "
                                 f"found dtype {arr.dtype}")
            raw[key] = arr
    if "H" not in f or not isinstance(f["H"], h5py.Dataset):
        raise InputError(f"tal file '{path}': field 'H' missing")
    raw["H"] = f["H"]
    return raw


def _enum_name(key, ds, value, path):
    h5py = _h5py()
    names = _ENUMS[key]
    mapping = h5py.check_enum_dtype(ds.dtype)
    arr = np.asarray(value)
    if arr.dtype.kind in "SUO":
        name = arr.reshape(-1)[0]
        name = name.decode() if isinstance(name, bytes) else str(name)
        name = name.split(".")[-1]
    else:
        if arr.size != 1:
            raise InputError(f"tal file '{path}': field '{key}': expected one enum value, "
                             f"found shape {arr.shape}")
        number = int(arr.reshape(-1)[0])
        by_value = {v: k for k, v in (mapping or names).items()}
        name = by_value.get(number)
        if name is None:
            raise InputError(f"tal file '{path}': field '{key}': unknown value {number} "
                             f"(expected one of {names})")
    if name not in names:
        raise InputError(f"tal file '{path}': field '{key}': expected one of "
                         f"{list(names)}, found {name!r}")
    return name


def tal_header(path):
    """Lines describing a tal file's own fields (for ``shadowcarve info``)."""
    h5py = _h5py()
    with h5py.File(str(path), "r") as f:
        raw = _read_tal_raw(f, str(path))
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
    info = _load_scene_info(raw.get("scene_info"))
    if info:
        lines.append(f"  tal scene_info keys {sorted(info)}")
    return lines


# ---------------------------------------------------------------------------------------
# tal -> stack

def _grid(raw, key, path):
    """(N, 3) points of a tal grid and its (leading) grid shape."""
    arr = raw.get(key)
    if arr is None:
        return None, None
    fmt = raw.get(key.replace("_xyz", "_format").replace("_normals", "_format"))
    if arr.ndim < 2 or arr.shape[-1] != 3:
        raise InputError(f"tal file '{path}': field '{key}': expected (N, 3) or (X, Y, 3), "
                         f"found shape {arr.shape}")
    if fmt == "N_3" and arr.ndim != 2:
        raise InputError(f"tal file '{path}': field '{key}': grid format N_3 expects "
                         f"(N, 3), found {arr.shape}")
    if fmt == "X_Y_3" and arr.ndim != 3:
        raise InputError(f"tal file '{path}': field '{key}': grid format X_Y_3 expects "
                         f"(X, Y, 3), found {arr.shape}")
    return arr.reshape(-1, 3), tuple(arr.shape[:-1])


class _TalTransients:
    """``(K, S, T)`` view of a tal ``H`` dataset, read one measurement at a time.

    ``offsets`` (K, S) int, optional: each transient is placed ``offsets[k, s]`` bins
    later in a longer window of ``n_bins`` bins (legs added to the times).
    """

    def __init__(self, H, h_format, K, S, n_bins=None, offsets=None, dtype=None):
        self.H, self.h_format, self.offsets = H, h_format, offsets
        self.T_in = int(H.shape[0])
        self.shape = (K, S, self.T_in if n_bins is None else int(n_bins))
        self.dtype = np.dtype(H.dtype if dtype is None else dtype)
        self._grid = tuple(H.shape[1:3]) if h_format == "T_Lx_Ly_Sx_Sy" else None

    def _raw(self, k, tsel):
        H, fmt = self.H, self.h_format
        if fmt in ("T_Si", "T_Sx_Sy"):
            block = H[tsel]
        elif fmt == "T_Li_Si":
            block = H[tsel, k]
        else:
            ix, iy = divmod(k, self._grid[1])
            block = H[tsel, ix, iy]
        block = np.asarray(block)
        return block.reshape(block.shape[0], -1).T          # (S, T)

    def _measurement(self, k, tsel=slice(None)):
        K, S, T = self.shape
        if not 0 <= k < K:
            raise IndexError(f"measurement {k} out of range 0..{K - 1}")
        if self.offsets is None:
            out = self._raw(k, tsel)
        else:
            raw = self._raw(k, slice(None))
            out = np.zeros((S, T), dtype=raw.dtype)
            off = self.offsets[k]
            rows = np.arange(S)[:, None]
            out[rows, off[:, None] + np.arange(self.T_in)[None, :]] = raw
            out = out[:, tsel]
        if out.dtype != self.dtype:
            cast = out.astype(self.dtype)
            if not np.array_equal(cast, out):
                raise InputError(f"field 'transients': the counts of measurement {k} are "
                                 f"not exactly representable as {self.dtype} (recorded in "
                                 f"scene_info)")
            out = cast
        return out

    def __len__(self):
        return self.shape[0]

    def __getitem__(self, key):
        if isinstance(key, (int, np.integer)):
            return self._measurement(int(key))
        if isinstance(key, tuple) and key and isinstance(key[0], (int, np.integer)):
            rest = key[1:]
            if (len(rest) == 2 and rest[0] == slice(None) and isinstance(rest[1], slice)
                    and self.offsets is None):
                return self._measurement(int(key[0]), rest[1])
            return self._measurement(int(key[0]))[rest]
        raise TypeError("tal transients are read one measurement at a time: "
                        "transients[k] or transients[k, :, a:b]")

    def __array__(self, dtype=None, copy=None):
        out = np.stack([self._measurement(k) for k in range(self.shape[0])])
        return out if dtype is None else out.astype(dtype)


def _check_tal_shapes(raw, L, S, sensor_shape, laser_shape, path):
    fmt = raw["H_format"]
    shape = tuple(raw["H"].shape)
    want = {"T_Si": (S,), "T_Sx_Sy": sensor_shape, "T_Li_Si": (L, S),
            "T_Lx_Ly_Sx_Sy": tuple(laser_shape) + tuple(sensor_shape)}[fmt]
    if (fmt in ("T_Sx_Sy", "T_Lx_Ly_Sx_Sy") and
            (len(sensor_shape) != 2 or (fmt == "T_Lx_Ly_Sx_Sy" and len(laser_shape) != 2))):
        raise InputError(f"tal file '{path}': H_format {fmt} needs X_Y_3 grids, found "
                         f"sensor grid {sensor_shape} and laser grid {laser_shape}")
    if len(shape) != 1 + len(want) or shape[1:] != tuple(want) or shape[0] < 1:
        raise InputError(f"tal file '{path}': field 'H': H_format {fmt} expects shape "
                         f"(T, {', '.join(map(str, want))}) from the grids, found {shape}")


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
    h5py = _h5py()
    path = str(path)
    if align not in _ALIGN:
        raise InputError(f"align: expected one of {_ALIGN}, found {align!r}")
    if not os.path.isfile(path):
        raise InputError(f"tal file '{path}': no such file")
    try:
        f = h5py.File(path, "r")
    except OSError as err:
        raise InputError(f"tal file '{path}': not a readable HDF5 file ({err})") from None
    try:
        return _stack_from_tal(f, path, irf_fwhm, laser_origin, camera_origin, align)
    except BaseException:
        f.close()
        raise


def _stack_from_tal(f, path, irf_fwhm, laser_origin, camera_origin, align):
    raw = _read_tal_raw(f, path)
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
    accounts = raw.get("t_accounts_first_and_last_bounces")
    if accounts is None:
        raise InputError(f"tal file '{path}': field 't_accounts_first_and_last_bounces': "
                         f"missing (whether the times include |l-g| and |s-h|)")
    sensors, sensor_shape = _grid(raw, "sensor_grid_xyz", path)
    lasers, laser_shape = _grid(raw, "laser_grid_xyz", path)
    if sensors is None or lasers is None:
        missing = "sensor_grid_xyz" if sensors is None else "laser_grid_xyz"
        raise InputError(f"tal file '{path}': field '{missing}': missing")
    L, S = len(lasers), len(sensors)
    _check_tal_shapes(raw, L, S, sensor_shape, laser_shape, path)
    info = _load_scene_info(raw.get("scene_info"))
    section = info.get("shadowcarve") if isinstance(info.get("shadowcarve"), dict) else None
    if section is not None and section.get("format") != FORMAT:
        section = None

    # patterns: per-spot formats are the identity; T_Si / T_Sx_Sy one measurement
    if fmt in ("T_Li_Si", "T_Lx_Ly_Sx_Sy"):
        patterns = np.eye(L, dtype=np.uint8)
    else:
        if L > 1 and (raw.get("sensor_grid_format") == raw.get("laser_grid_format")
                      and sensor_shape == laser_shape) and section is None:
            raise InputError(f"tal file '{path}': H_format {fmt} with a laser grid shaped "
                             f"like the sensor grid {sensor_shape} is a paired (confocal) "
                             f"capture, one laser point per sensor point; a two-bounce "
                             f"stack needs every detector to see the same spots")
        patterns = np.ones((1, L), dtype=np.uint8)
    K = patterns.shape[0]

    # origins
    origins = {}
    for name, key, given in (("laser_origin", "laser_xyz", laser_origin),
                             ("camera_origin", "sensor_xyz", camera_origin)):
        value = raw.get(key) if given is None else np.asarray(given, dtype=float)
        if value is None:
            flag = "--laser-origin" if name == "laser_origin" else "--camera-origin"
            raise InputError(f"tal file '{path}': field '{key}': missing; it is needed "
                             f"for the {'first' if key == 'laser_xyz' else 'last'} leg of "
                             f"every path (give it with {flag} X Y Z)")
        value = np.asarray(value, dtype=float).reshape(-1)
        if value.shape != (3,):
            raise InputError(f"tal file '{path}': field '{key}': expected (3,), found "
                             f"{value.shape}")
        origins[name] = value

    dt_m, ts_m = raw["delta_t"], raw["t_start"]
    T_in = int(raw["H"].shape[0])
    offsets, n_bins, align_error, n_min = None, None, 0.0, 0
    if not accounts:
        first = np.linalg.norm(lasers - origins["laser_origin"], axis=1)     # (L,)
        last = np.linalg.norm(sensors - origins["camera_origin"], axis=1)    # (S,)
        if K == 1 and L > 1:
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
            raise InputError(f"tal file '{path}': times leave out |l-g| and |s-h| "
                             f"(t_accounts_first_and_last_bounces = False) and adding them "
                             f"is not a whole number of bins (up to {err:.3f} bins off); "
                             f"use align='nearest' (--align nearest) to move each "
                             f"transient by the nearest whole bin, a timing error of at "
                             f"most {err * dt_m / SPEED_OF_LIGHT * 1e12:.3g} ps")
        align_error = err * dt_m / SPEED_OF_LIGHT
        whole = whole.astype(np.int64)
        n_min = int(whole.min())
        offsets = whole - n_min
        n_bins = T_in + int(offsets.max())
    t0_m = ts_m + n_min * dt_m
    bin_width = dt_m / SPEED_OF_LIGHT
    t0 = t0_m / SPEED_OF_LIGHT
    if section is not None:   # the exact values of a shadowcarve-written file
        bw_s, t0_s = section.get("bin_width"), section.get("t0")
        if isinstance(bw_s, float) and abs(bw_s - bin_width) <= 1e-12 * bin_width:
            bin_width = bw_s
        if isinstance(t0_s, float) and abs(t0_s - t0) <= max(1e-9 * bin_width,
                                                            8 * np.spacing(abs(t0))):
            t0 = t0_s

    detector_grid = tuple(sensor_shape) if len(sensor_shape) == 2 else None
    if section is not None and "detector_grid" in section:
        g = section["detector_grid"]
        detector_grid = None if g is None else tuple(int(v) for v in g)
    volume = _tal_volume(info, section)
    radiance = (section or {}).get("radiance_model", "inverse_square")
    normals = {}
    extra = {}
    for name, key in (("laser_normals", "laser_grid_normals"),
                      ("detector_normals", "sensor_grid_normals")):
        nrm = raw.get(key)
        if nrm is not None:
            normals[name] = nrm.reshape(-1, 3)
    try:
        geometry = Geometry(laser_origin=origins["laser_origin"],
                            camera_origin=origins["camera_origin"], laser_points=lasers,
                            detector_points=sensors, detector_grid=detector_grid,
                            radiance_model=radiance, **volume, **normals)
    except InputError as err:
        raise InputError(f"tal file '{path}': {err}") from None
    for name, key in (("laser_normals", "laser_grid_normals"),
                      ("detector_normals", "sensor_grid_normals")):
        if name in normals:
            _keep_unit_normals(geometry, name, normals[name])
            if not np.array_equal(getattr(geometry, name), normals[name]):
                extra["tal_" + key] = np.array(raw[key])

    file_irf = (section or {}).get("irf_fwhm")
    if not isinstance(file_irf, float):
        file_irf = bin_width             # tal has no IRF: one bin, unless recorded
    if irf_fwhm is None:
        irf_fwhm = file_irf
    counts_dtype = raw["H"].dtype
    if section is not None and isinstance(section.get("counts_dtype"), str):
        try:
            counts_dtype = np.dtype(section["counts_dtype"])
        except TypeError:
            pass
    transients = _TalTransients(raw["H"], fmt, K, S, n_bins=n_bins, offsets=offsets,
                                dtype=counts_dtype)
    if section is not None:
        extra.update(_decode_extras(section.get("extra")))
    if offsets is not None:
        extra["tal_bin_shift"] = (offsets + n_min).astype(np.int32)
        extra["tal_align_error"] = np.float64(align_error)
    layout = {
        "H_format": fmt, "H_dtype": raw["H"].dtype.str, "n_bins": T_in,
        "sensor_grid_format": raw.get("sensor_grid_format"),
        "laser_grid_format": raw.get("laser_grid_format"),
        "sensor_grid_shape": list(sensor_shape), "laser_grid_shape": list(laser_shape),
        "dtypes": {k: (None if raw.get(k) is None else raw[k].dtype.str)
                   for k in _GEOM_KEYS},
        "delta_t": dt_m, "t_start": ts_m,
        "delta_t_dtype": raw.get("delta_t_dtype"), "t_start_dtype": raw.get("t_start_dtype"),
        "t_accounts_first_and_last_bounces": bool(accounts),
        "volume_format": raw.get("volume_format"),
        "absent": raw.get("absent", []),
        "scene_info": raw.get("scene_info"),
        "bin_width": bin_width, "t0": t0, "irf_fwhm": float(irf_fwhm),
        "origins_overridden": [laser_origin is not None, camera_origin is not None],
    }
    extra["tal_layout"] = np.array(json.dumps(layout))
    stack = TransientStack(geometry=geometry, patterns=patterns, transients=transients,
                           bin_width=bin_width, t0=t0, irf_fwhm=irf_fwhm, extra=extra,
                           source=path, _handle=f)
    # what writing this stack back must match to reuse scene_info unchanged (an IRF
    # given here, not by the file, is then recorded)
    layout["signature"] = dict(_section(stack), irf_fwhm=float(file_irf))
    stack.extra["tal_layout"] = np.array(json.dumps(layout))
    return stack


def _keep_unit_normals(geometry, name, raw):
    """Keep file normals that are already unit to rounding bit-exact (Geometry divides
    every normal by its length, which moves the last bit of about a third of them)."""
    raw = np.asarray(raw, dtype=float)
    got = getattr(geometry, name)
    if np.array_equal(got, raw):
        return
    if np.max(np.abs(got - raw)) <= 4e-16:
        fixed = raw.copy()
        fixed.flags.writeable = False
        object.__setattr__(geometry, name, fixed)


def _tal_volume(info, section):
    def vec(v):
        try:
            arr = np.asarray(v, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            return None
        return arr if arr.size in (1, 3) and np.all(np.isfinite(arr)) else None

    if section is not None and "volume_min" in section:
        lo, hi = vec(section["volume_min"]), vec(section["volume_max"])
        return {} if lo is None or hi is None else {"volume_min": lo, "volume_max": hi}
    vol = info.get("volume") if isinstance(info.get("volume"), dict) else {}
    if "minimal_pos" in vol and "maximal_pos" in vol:
        lo, hi = vec(vol["minimal_pos"]), vec(vol["maximal_pos"])
    elif "center" in vol and "size" in vol:
        rot = vec(vol.get("rotation", [0, 0, 0]))
        centre, size = vec(vol["center"]), vec(vol["size"])
        if rot is None or np.any(rot != 0) or centre is None or size is None \
                or centre.size != 3:
            return {}
        lo, hi = centre - size / 2, centre + size / 2
    else:
        return {}
    if lo is None or hi is None or lo.size != 3 or hi.size != 3 or np.any(hi <= lo):
        return {}
    return {"volume_min": lo, "volume_max": hi}


# ---------------------------------------------------------------------------------------
# stack -> tal

def _encode_extras(extra):
    out = {}
    for name, value in extra.items():
        if name.startswith("tal_"):
            continue
        arr = np.asarray(value)
        if arr.dtype.kind not in "biufU":
            raise InputError(f"field '{name}': extra fields must be numbers or strings, "
                             f"found dtype {arr.dtype}")
        out[name] = {"dtype": arr.dtype.str, "shape": list(arr.shape),
                     "data": arr.ravel().tolist()}
    return out


def _decode_extras(encoded):
    out = {}
    if not isinstance(encoded, dict):
        return out
    for name, item in encoded.items():
        try:
            arr = np.array(item["data"], dtype=np.dtype(item["dtype"]))
            out[name] = arr.reshape(item["shape"])
        except (KeyError, TypeError, ValueError):
            continue
    return out


def _section(stack):
    """``scene_info['shadowcarve']``: the stack's fields tal cannot hold exactly."""
    g = stack.geometry
    sec = {"format": FORMAT, "bin_width": float(stack.bin_width), "t0": float(stack.t0),
           "irf_fwhm": float(stack.irf_fwhm), "radiance_model": g.radiance_model,
           "detector_grid": None if g.detector_grid is None else list(g.detector_grid),
           "counts_dtype": np.dtype(stack.transients.dtype).str,
           "extra": _encode_extras(stack.extra)}
    if g.has_volume:
        sec["volume_min"] = [float(v) for v in g.volume_min]
        sec["volume_max"] = [float(v) for v in g.volume_max]
    return sec


def _narrow(arr, dtype):
    """``arr`` in ``dtype`` when that is exact, else unchanged (float64)."""
    if dtype is None:
        return arr
    cast = arr.astype(np.dtype(dtype))
    return cast if np.array_equal(cast.astype(arr.dtype), arr) else arr


def _tal_layout(stack):
    text = stack.extra.get("tal_layout")
    if text is None:
        return None
    try:
        layout = json.loads(str(np.asarray(text).reshape(())))
    except (ValueError, TypeError):
        return None
    return layout if isinstance(layout, dict) else None


def _pattern_kind(patterns):
    K, L = patterns.shape
    if K == L and np.array_equal(patterns, np.eye(L, dtype=patterns.dtype)):
        return "identity"
    if K == 1:
        return "all"
    return "grouped"


def write_tal(stack, path, dtype=None, compression=None, progress=False):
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
    progress : bool
        Show a progress bar over measurements.
    """
    import yaml
    h5py = _h5py()
    path = str(path)
    if os.path.splitext(path)[1].lower() not in _H5:
        raise InputError(f"tal path '{path}': expected a .h5 or .hdf5 file name")
    if compression not in (None, "gzip", "lzf"):
        raise InputError(f"compression: expected None, 'gzip' or 'lzf', found "
                         f"{compression!r}")
    kind = _pattern_kind(stack.patterns)
    if kind == "grouped":
        raise InputError(f"field 'patterns': tal holds one spot per measurement "
                         f"(T_Li_Si) or one measurement (T_Si); this stack has "
                         f"{stack.n_measurements} measurements of several spots each "
                         f"(grouped), which tal cannot hold; keep it as .npz/.h5")
    g = stack.geometry
    K, S, T = stack.n_measurements, stack.n_detectors, stack.n_bins
    L = stack.n_spots
    lay = _tal_layout(stack) or {}
    h_dtype = np.dtype(stack.transients.dtype if dtype is None else dtype)
    if h_dtype.kind not in "iuf":
        raise InputError(f"dtype: expected an integer or float dtype, found {h_dtype}")
    fmt = lay.get("H_format")
    if kind == "identity" and stack.n_measurements == 1 and fmt not in ("T_Li_Si",
                                                                       "T_Lx_Ly_Sx_Sy"):
        kind = "all"       # one spot, one measurement: tal's single-laser T_Sx_Sy / T_Si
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
    dtypes = lay.get("dtypes", {})

    # times: restore a tal file's own times (legs left out), else include the legs
    shift = stack.extra.get("tal_bin_shift")
    accounts = True
    offsets = None
    T_out = T
    if (lay.get("t_accounts_first_and_last_bounces") is False and shift is not None
            and np.shape(shift) == (K, S)):
        shift = np.asarray(shift, dtype=np.int64)
        n_min = int(shift.min())
        offsets = shift - n_min
        T_out = int(lay.get("n_bins", T - int(offsets.max())))
        if T_out >= 1 and T_out + int(offsets.max()) == T and \
                _outside_windows_zero(stack, offsets, T_out):
            accounts = False
        else:
            offsets, T_out = None, T
    if accounts:
        dt_m = stack.bin_width * SPEED_OF_LIGHT
        ts_m = stack.t0 * SPEED_OF_LIGHT
        if lay and lay.get("t_accounts_first_and_last_bounces") and \
                lay.get("bin_width") == stack.bin_width and lay.get("t0") == stack.t0:
            dt_m, ts_m = lay["delta_t"], lay["t_start"]
    else:
        dt_m, ts_m = lay["delta_t"], lay["t_start"]

    section = _section(stack)
    info_text = lay.get("scene_info")
    if lay.get("signature") != section or not accounts == \
            lay.get("t_accounts_first_and_last_bounces", True) or dtype is not None:
        info = _load_scene_info(info_text)
        info["shadowcarve"] = section
        info_text = yaml.safe_dump(info)
    elif info_text is None:
        info_text = None

    def grid(points, shape, key):
        arr = _narrow(np.asarray(points, dtype=float), dtypes.get(key))
        return arr.reshape(list(shape) + [3])

    def normals(name, key, shape):
        value = getattr(g, name)
        if value is None:
            return None
        raw = stack.extra.get("tal_" + key)
        if raw is not None:
            raw = np.asarray(raw)
            flat = raw.reshape(-1, 3).astype(float)
            if flat.shape == value.shape and np.array_equal(
                    flat / np.linalg.norm(flat, axis=1)[:, None], value):
                return raw.reshape(list(shape) + [3])
        return grid(value, shape, key)

    grid_fmt = lambda shape: "X_Y_3" if len(shape) == 2 else "N_3"  # noqa: E731
    values = {
        "sensor_xyz": _narrow(g.camera_origin, dtypes.get("sensor_xyz")),
        "sensor_grid_xyz": grid(g.detector_points, sensor_shape, "sensor_grid_xyz"),
        "sensor_grid_normals": normals("detector_normals", "sensor_grid_normals",
                                       sensor_shape),
        "sensor_grid_format": lay.get("sensor_grid_format") or grid_fmt(sensor_shape),
        "laser_xyz": _narrow(g.laser_origin, dtypes.get("laser_xyz")),
        "laser_grid_xyz": grid(g.laser_points, laser_shape, "laser_grid_xyz"),
        "laser_grid_normals": normals("laser_normals", "laser_grid_normals", laser_shape),
        "laser_grid_format": lay.get("laser_grid_format") or grid_fmt(laser_shape),
        "volume_format": lay.get("volume_format"),
        "delta_t": np.dtype(lay.get("delta_t_dtype") or "<f8").type(dt_m),
        "t_start": np.dtype(lay.get("t_start_dtype") or "<f8").type(ts_m),
        "t_accounts_first_and_last_bounces": np.bool_(accounts),
        "scene_info": info_text,
    }
    for key in ("sensor_grid_format", "laser_grid_format"):
        shape = sensor_shape if key.startswith("sensor") else laser_shape
        if values[key] != grid_fmt(shape):
            values[key] = grid_fmt(shape)
    if fmt == "T_Li_Si" or fmt == "T_Si":
        h_tail = [S] if fmt == "T_Si" else [L, S]
    elif fmt == "T_Sx_Sy":
        h_tail = list(sensor_shape)
    else:
        h_tail = list(laser_shape) + list(sensor_shape)
    absent = set(lay.get("absent", []))

    tmp = new_temp_path(path)
    try:
        with h5py.File(tmp, "w") as f:
            H = f.create_dataset("H", shape=[T_out] + h_tail, dtype=h_dtype,
                                 compression=compression,
                                 chunks=True if compression else None)
            _write_h(stack, H, fmt, h_tail, offsets, T_out, h_dtype, progress)
            for key in TAL_KEYS[1:]:
                if key in absent:
                    continue
                value = fmt if key == "H_format" else values[key]
                if key in _ENUMS:
                    names = _ENUMS[key]
                    dt = h5py.enum_dtype(dict(names), basetype="i")
                    if value is None and key == "volume_format":
                        f[key] = h5py.Empty(float)
                        continue
                    ds = f.create_dataset(key, (1,), dtype=dt)
                    ds[0] = names[value]
                elif value is None:
                    f[key] = h5py.Empty(float)
                elif key == "scene_info":
                    f[key] = value
                else:
                    f[key] = value
        publish(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _outside_windows_zero(stack, offsets, T_out):
    """True when every transient is zero outside its own window of T_out bins."""
    for k in range(stack.n_measurements):
        block = stack.measurement(k)
        mask = np.ones(block.shape, dtype=bool)
        cols = offsets[k][:, None] + np.arange(T_out)[None, :]
        mask[np.arange(block.shape[0])[:, None], cols] = False
        if np.any(block[mask] != 0):
            return False
    return True


def _write_h(stack, H, fmt, h_tail, offsets, T_out, h_dtype, progress):
    from tqdm import tqdm
    K = stack.n_measurements
    S = stack.n_detectors
    for k in tqdm(range(K), desc="tal H", unit="meas", disable=not progress):
        block = stack.measurement(k)                       # (S, T)
        if offsets is not None:
            rows = np.arange(S)[:, None]
            block = block[rows, offsets[k][:, None] + np.arange(T_out)[None, :]]
        cast = block.astype(h_dtype)
        if cast.dtype != block.dtype and not np.array_equal(cast, block):
            raise InputError(f"dtype: the counts of measurement {k} are not exactly "
                             f"representable as {h_dtype}")
        data = cast.T                                       # (T, S)
        if fmt == "T_Si":
            H[...] = data
        elif fmt == "T_Sx_Sy":
            H[...] = data.reshape([T_out] + h_tail)
        elif fmt == "T_Li_Si":
            H[:, k, :] = data
        else:
            ix, iy = divmod(k, h_tail[1])
            H[:, ix, iy] = data.reshape([T_out] + h_tail[2:])


# ---------------------------------------------------------------------------------------
# the first paper's .mat

_MAT_FIELDS = ("trans", "H", "W", "t_min", "t_res", "img_wall_center", "img_wall_size",
               "l_coords")


def _load_mat(path):
    """The variables of a MATLAB file (v5 via scipy, v7.3 via h5py), MATLAB shapes."""
    import scipy.io
    try:
        return scipy.io.loadmat(path), "5"
    except NotImplementedError:            # v7.3: HDF5 with MATLAB's column-major arrays
        h5py = _h5py()
        try:
            f = h5py.File(path, "r")
        except OSError as err:
            raise InputError(f"mat file '{path}': not readable as MATLAB v7.3 "
                             f"({err})") from None
        out = {}
        with f:
            for name in _MAT_FIELDS:
                if name in f and isinstance(f[name], h5py.Dataset):
                    out[name] = np.asarray(f[name][()]).T
        return out, "7.3"
    except (ValueError, TypeError, OSError, EOFError) as err:
        raise InputError(f"mat file '{path}': not a readable MATLAB file ({err})") from None


def mat_header(path):
    """Lines describing a ``.mat`` file's own fields (for ``shadowcarve info``)."""
    data, version = _load_mat(str(path))
    lines = [f"  mat version  {version}"]
    for name in _MAT_FIELDS:
        v = data.get(name)
        desc = "missing" if v is None else (f"{np.ravel(v)[:3].tolist()}" if np.size(v) <= 3
                                            else f"{np.shape(v)} {np.asarray(v).dtype}")
        lines.append(f"  mat {name:<16} {desc}")
    return lines


def _mat_scalar(data, name, path, integer=False):
    v = np.asarray(data[name])
    if v.size != 1 or v.dtype.kind not in "iuf":
        raise InputError(f"mat file '{path}': field '{name}': expected one number, found "
                         f"shape {v.shape} dtype {v.dtype}")
    x = float(v.reshape(()))
    if not np.isfinite(x):
        raise InputError(f"mat file '{path}': field '{name}': expected a finite number, "
                         f"found {x}")
    if integer:
        if x != int(x) or x < 1:
            raise InputError(f"mat file '{path}': field '{name}': expected a whole "
                             f"number >= 1, found {x}")
        return int(x)
    return x


def read_mat(path, irf_fwhm=None, laser_origin=None, camera_origin=None):
    """Read the first paper's MATLAB ``.mat`` (as its code loads it) as a stack.

    The layout is that of the authors' loader (``scipy.io.loadmat``; see
    ``docs/interop.md``): ``trans`` is one multiplexed measurement, every ``l_coords``
    spot on (patterns = one row of ones); the detectors lie on the plane
    ``x = img_wall_center[0]``, ``W`` of them along y from ``+size/2`` down to
    ``-size/2`` and ``H`` along z from ``-size/2`` up to ``+size/2`` about the centre
    (edges included), and ``trans[a, b]`` is the detector ``(y_a, z_b)``, so ``trans``
    must be ``(W, H, T)`` (the same as ``(H, W, T)`` when ``H == W``); the code rounds
    ``(path - t_min) / t_res`` to the nearest bin, so bin ``i`` is centred on
    ``t_min + i * t_res``.

    Parameters
    ----------
    path : str
        MATLAB v5 (``scipy.io.savemat``) or v7.3 (HDF5) file.
    irf_fwhm : float, optional
        Seconds; the file has none. Default one bin (``t_res / c``).
    laser_origin, camera_origin : (3,) float, optional
        Metres; default ``(0, 0, 0)``, where the authors' code puts both.

    Returns
    -------
    stack : TransientStack
        ``(1, W*H, T)`` counts in the stored dtype, detector index ``a * H + b``
        (``detector_grid = (W, H)``); extra fields ``mat_*`` keep the file's values.
    """
    path = str(path)
    if not os.path.isfile(path):
        raise InputError(f"mat file '{path}': no such file")
    data, version = _load_mat(path)
    missing = [n for n in _MAT_FIELDS if n not in data]
    if missing:
        raise InputError(f"mat file '{path}': field '{missing[0]}' missing (expected "
                         f"{', '.join(_MAT_FIELDS)}); not the first paper's format")
    n_v = _mat_scalar(data, "H", path, integer=True)      # detectors along z
    n_u = _mat_scalar(data, "W", path, integer=True)      # detectors along y
    t_min = _mat_scalar(data, "t_min", path)
    t_res = _mat_scalar(data, "t_res", path)
    if t_res <= 0:
        raise InputError(f"mat file '{path}': field 't_res': expected metres > 0, found "
                         f"{t_res}")
    trans = np.asarray(data["trans"])
    if trans.ndim != 3 or trans.shape[:2] != (n_u, n_v) or trans.shape[2] < 1:
        raise InputError(f"mat file '{path}': field 'trans': expected shape (W, H, T) = "
                         f"({n_u}, {n_v}, T) (the authors' loader pairs trans[a, b] with "
                         f"the detector at y_a, z_b; H x W only when H == W), found "
                         f"{trans.shape}")
    if trans.dtype.kind not in "iuf":
        raise InputError(f"mat file '{path}': field 'trans': expected numbers, found dtype "
                         f"{trans.dtype}")
    centre = np.asarray(data["img_wall_center"], dtype=float).reshape(-1)
    if centre.shape != (3,):
        raise InputError(f"mat file '{path}': field 'img_wall_center': expected 3 "
                         f"numbers, found shape {np.shape(data['img_wall_center'])}")
    size = np.asarray(data["img_wall_size"], dtype=float).reshape(-1)
    if size.size not in (1, 2) or not np.all(size > 0):
        raise InputError(f"mat file '{path}': field 'img_wall_size': expected one size "
                         f"> 0 (metres; or two, along y and z), found {size.tolist()}")
    size_y, size_z = (size[0], size[0]) if size.size == 1 else (size[0], size[1])
    spots = np.asarray(data["l_coords"], dtype=float)
    if spots.ndim != 2 or spots.shape[1] != 3:
        raise InputError(f"mat file '{path}': field 'l_coords': expected (L, 3), found "
                         f"{spots.shape}")
    # exactly the authors' construction (linspace edge to edge, y flipped)
    y_locs = np.flip(np.linspace(centre[1] - size_y / 2, centre[1] + size_y / 2, n_u))
    z_locs = np.linspace(centre[2] - size_z / 2, centre[2] + size_z / 2, n_v)
    det_z, det_y = np.meshgrid(z_locs, y_locs)                       # (W, H)
    detectors = np.stack([np.full((n_u, n_v), centre[0]), det_y, det_z], axis=2)
    detectors = detectors.reshape(-1, 3)
    normals = {}
    side = np.sign(np.mean(spots[:, 0]) - centre[0])
    if side != 0:
        normals["detector_normals"] = np.tile([side, 0.0, 0.0], (len(detectors), 1))
        if np.all(spots[:, 0] == spots[0, 0]):
            normals["laser_normals"] = np.tile([-side, 0.0, 0.0], (len(spots), 1))
    origin = lambda v: np.zeros(3) if v is None else np.asarray(v, float)  # noqa: E731
    try:
        geometry = Geometry(laser_origin=origin(laser_origin),
                            camera_origin=origin(camera_origin), laser_points=spots,
                            detector_points=detectors, detector_grid=(n_u, n_v), **normals)
    except InputError as err:
        raise InputError(f"mat file '{path}': {err}") from None
    bin_width = t_res / SPEED_OF_LIGHT
    t0 = (t_min - t_res / 2) / SPEED_OF_LIGHT
    extra = {"mat_t_min": np.float64(t_min), "mat_t_res": np.float64(t_res),
             "mat_img_wall_center": centre, "mat_img_wall_size": size,
             "mat_version": np.array(version)}
    return TransientStack(geometry=geometry, patterns=np.ones((1, len(spots)), np.uint8),
                          transients=trans.reshape(1, n_u * n_v, trans.shape[2]),
                          bin_width=bin_width, t0=t0,
                          irf_fwhm=bin_width if irf_fwhm is None else irf_fwhm,
                          extra=extra, source=path)


# ---------------------------------------------------------------------------------------
# conversion

def convert(src, dst, from_fmt=None, to_fmt=None, compression=None, dtype=None,
            progress=False, **options):
    """Read ``src`` in any format and write ``dst`` as a stack or a tal capture.

    Parameters
    ----------
    src, dst : str
    from_fmt : {None, 'stack', 'tal', 'mat'}
        None: detected (:func:`detect_format`).
    to_fmt : {None, 'stack', 'tal'}
        None: ``.npz`` -> stack; ``.h5`` / ``.hdf5`` -> stack when ``src`` is tal or mat,
        and an error asking for ``to_fmt`` when ``src`` is a stack (both are HDF5).
    compression : {None, 'gzip', 'lzf'}
        HDF5 compression of the counts.
    dtype : numpy dtype, optional
        tal only: stored dtype of ``H``.
    **options
        :func:`read_tal` / :func:`read_mat` options.

    Returns
    -------
    info : dict
        ``from``, ``to`` and the stack's sizes.
    """
    src, dst = str(src), str(dst)
    if os.path.abspath(src) == os.path.abspath(dst):
        raise InputError(f"output '{dst}': the same file as the input")
    kind = detect_format(src) if from_fmt is None else from_fmt
    if from_fmt == "stack":
        stack_format_of(src)
    ext = os.path.splitext(dst)[1].lower()
    if to_fmt is None:
        if ext == ".npz":
            to_fmt = "stack"
        elif ext == ".mat":
            to_fmt = "mat"
        elif ext in _H5:
            if kind.startswith("stack"):
                raise InputError(f"output '{dst}': an HDF5 file can be a shadowcarve stack "
                                 f"or a tal capture; say which with --to stack or --to tal")
            to_fmt = "stack"
        else:
            raise InputError(f"output '{dst}': unknown extension {ext!r}; expected .npz, "
                             f".h5 or .hdf5")
    if to_fmt == "mat":
        raise InputError(f"output '{dst}': the first paper's .mat is read only (import); "
                         f"write a .npz/.h5 stack or a tal capture")
    if to_fmt == "tal" and ext not in _H5:
        raise InputError(f"output '{dst}': a tal capture is HDF5; expected a .h5 or .hdf5 "
                         f"file name, found {ext!r}")
    if to_fmt == "stack":
        stack_format_of(dst)
    if to_fmt not in ("stack", "tal"):
        raise InputError(f"--to: expected stack or tal, found {to_fmt!r}")
    if to_fmt == "stack" and dtype is not None:
        raise InputError("--dtype: applies to tal output only")
    from .stack import StackWriter
    with read_any(src, None if from_fmt is None else kind, **options) as stack:
        if to_fmt == "tal":
            write_tal(stack, dst, dtype=dtype, compression=compression, progress=progress)
        else:
            from tqdm import tqdm
            with StackWriter(dst, stack.geometry, stack.patterns, stack.n_bins,
                             stack.bin_width, stack.t0, stack.irf_fwhm,
                             stack.transients.dtype, extra=stack.extra,
                             compression=compression) as w:
                for k in tqdm(range(stack.n_measurements), desc="stack", unit="meas",
                              disable=not progress):
                    w.write(stack.measurement(k))
        return {"from": kind, "to": to_fmt, "K": stack.n_measurements, "L": stack.n_spots,
                "S": stack.n_detectors, "T": stack.n_bins,
                "dtype": str(stack.transients.dtype)}
