"""The transient stack: measured (or synthesised) SPAD histograms with their geometry.

A stack holds, for K measurements (each with a pattern of laser spots on), the photon
counts of S detector points over T time bins, plus the geometry needed to interpret them.
It is read and written as ``.npz`` (uncompressed zip of ``.npy`` members, memory-mapped on
read) and as HDF5 (``.h5``/``.hdf5``, sliced on read). The schema is in ``docs/format.md``.

Times are total path times from the laser, ``(|l-g| + |s-l| + |s-h|) / c``, in seconds;
bin ``i`` covers ``[t0 + i*bin_width, t0 + (i+1)*bin_width)``.
"""

import os
import struct
import zipfile
from dataclasses import dataclass, field

import numpy as np

from .errors import InputError, as_array, as_positive_scalar
from .fileio import new_temp_path, publish
from .geometry import Geometry, path_times

__all__ = ["FORMAT", "TransientStack", "StackWriter", "read_stack", "write_stack",
           "stack_format_of", "ground_truth_paths"]

#: Value of the ``format`` field of every stack file.
FORMAT = "shadowcarve.stack/1"

_GEOMETRY_FIELDS = ("laser_origin", "camera_origin", "laser_points", "detector_points",
                    "detector_grid", "volume_min", "volume_max", "laser_normals",
                    "detector_normals", "radiance_model")
_SCALAR_FIELDS = ("bin_width", "t0", "irf_fwhm")
_KNOWN = set(_GEOMETRY_FIELDS) | set(_SCALAR_FIELDS) | {"format", "patterns", "transients"}
_NPZ = (".npz",)
_H5 = (".h5", ".hdf5")


def _check_patterns(patterns, n_spots):
    pat = as_array("patterns", patterns, shape=(None, n_spots), dtype=None)
    if pat.dtype.kind not in "biuf":
        raise InputError(f"field 'patterns': expected 0/1 numbers, found dtype {pat.dtype}")
    if pat.shape[0] == 0:
        raise InputError("field 'patterns': expected at least one measurement (K >= 1), "
                         "found K = 0")
    if not np.all((pat == 0) | (pat == 1)):
        bad = np.unique(pat[(pat != 0) & (pat != 1)])[:5]
        raise InputError(f"field 'patterns': expected values in {{0, 1}}, found "
                         f"{bad.tolist()}")
    pat = pat.astype(np.uint8)
    never = np.flatnonzero(pat.sum(axis=0) == 0)
    if never.size:
        raise InputError(f"field 'patterns': expected every spot on in some measurement, "
                         f"found spot(s) {never[:10].tolist()} never on (drop them from "
                         f"laser_points)")
    empty = np.flatnonzero(pat.sum(axis=1) == 0)
    if empty.size:
        raise InputError(f"field 'patterns': expected at least one spot on per measurement, "
                         f"found measurement(s) {empty[:10].tolist()} with none")
    pat.flags.writeable = False
    return pat


def _check_transients(transients, n_meas, n_det, scan=True):
    shape = tuple(getattr(transients, "shape", ()))
    dtype = np.dtype(getattr(transients, "dtype", np.float64))
    if len(shape) != 3 or shape[0] != n_meas or shape[1] != n_det or shape[2] < 1:
        raise InputError(f"field 'transients': expected shape (K, S, T) = ({n_meas}, {n_det}, "
                         f"T>=1) from patterns and detector_points, found {shape}")
    if dtype.kind not in "iuf":
        raise InputError(f"field 'transients': expected integer or float counts, "
                         f"found dtype {dtype}")
    if scan and dtype.kind in "if":
        for k in range(n_meas):
            block = np.asarray(transients[k])
            if dtype.kind == "f" and not np.all(np.isfinite(block)):
                n = int(np.count_nonzero(~np.isfinite(block)))
                raise InputError(f"field 'transients': expected finite counts, found {n} "
                                 f"NaN/inf in measurement {k}")
            if np.any(block < 0):
                raise InputError(f"field 'transients': expected counts >= 0, found minimum "
                                 f"{block.min()} in measurement {k}")


@dataclass(frozen=True, eq=False)
class TransientStack:
    """K measurements of S detector transients of T bins, with their geometry.

    Parameters
    ----------
    geometry : Geometry
        Spots, detector points, laser and camera positions (metres).
    patterns : (K, L) uint8
        1 where spot l is on during measurement k.
    transients : (K, S, T) array_like of int or float
        Photon counts. May be a ``numpy.memmap`` or an ``h5py.Dataset``: only
        ``transients[k]`` is ever read at once.
    bin_width : float
        Width of a time bin, seconds.
    t0 : float
        Start time of bin 0, seconds.
    irf_fwhm : float
        Full width at half maximum of the instrument response, seconds.
    extra : dict
        Unknown fields of the file, kept for writing back unchanged.
    """

    geometry: Geometry
    patterns: np.ndarray
    transients: object
    bin_width: float
    t0: float
    irf_fwhm: float
    extra: dict = field(default_factory=dict)
    source: str = None
    _handle: object = field(default=None, repr=False)

    def __post_init__(self):
        if not isinstance(self.geometry, Geometry):
            raise InputError("field 'geometry': expected a shadowcarve.Geometry")
        put = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731
        put("patterns", _check_patterns(self.patterns, self.geometry.n_spots))
        put("bin_width", as_positive_scalar("bin_width", self.bin_width))
        put("irf_fwhm", as_positive_scalar("irf_fwhm", self.irf_fwhm))
        t0 = as_array("t0", self.t0, shape=())
        put("t0", float(t0))
        if not isinstance(self.transients, np.ndarray) and not hasattr(self.transients,
                                                                       "shape"):
            put("transients", np.asarray(self.transients))
        _check_transients(self.transients, self.patterns.shape[0], self.geometry.n_detectors)

    # sizes -------------------------------------------------------------------------------
    @property
    def n_measurements(self):
        """K."""
        return self.patterns.shape[0]

    @property
    def n_spots(self):
        """L."""
        return self.geometry.n_spots

    @property
    def n_detectors(self):
        """S."""
        return self.geometry.n_detectors

    @property
    def n_bins(self):
        """T."""
        return int(self.transients.shape[2])

    @property
    def bin_edges(self):
        """(T + 1,) float: bin edges, seconds."""
        return self.t0 + self.bin_width * np.arange(self.n_bins + 1)

    @property
    def t_end(self):
        """End of the last bin, seconds."""
        return self.t0 + self.bin_width * self.n_bins

    def measurement(self, k):
        """Counts of measurement ``k``, ``(S, T)`` in the stored dtype."""
        return np.asarray(self.transients[k])

    def spots_on(self, k):
        """Indices of the spots on during measurement ``k``."""
        return np.flatnonzero(self.patterns[k])

    def arrival_times(self):
        """(L, S) float: arrival time of every segment l -> s, seconds."""
        return path_times(self.geometry)

    def close(self):
        """Close the file behind a lazily read stack (HDF5); harmless otherwise."""
        if self._handle is not None:
            self._handle.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def with_transients(self, transients, **changes):
        """A copy with other transients (and optionally other fields)."""
        kw = dict(geometry=self.geometry, patterns=self.patterns, transients=transients,
                  bin_width=self.bin_width, t0=self.t0, irf_fwhm=self.irf_fwhm,
                  extra=dict(self.extra))
        kw.update(changes)
        return TransientStack(**kw)


# ---------------------------------------------------------------------------------------
# fields <-> objects

def _header_fields(stack_or_parts):
    """The small fields of a stack (everything but transients) as a dict of arrays."""
    geom, patterns, bw, t0, irf, extra = stack_or_parts
    out = {"format": np.array(FORMAT)}
    for name in _GEOMETRY_FIELDS:
        value = getattr(geom, name)
        if value is None or (name == "radiance_model" and value == "inverse_square"):
            continue
        if name == "detector_grid":
            value = np.asarray(value, dtype=np.int64)
        elif name == "radiance_model":
            value = np.array(value)
        out[name] = np.asarray(value)
    out["patterns"] = np.asarray(patterns, dtype=np.uint8)
    out["bin_width"] = np.float64(bw)
    out["t0"] = np.float64(t0)
    out["irf_fwhm"] = np.float64(irf)
    for name, value in extra.items():
        if name in _KNOWN:
            continue
        arr = np.asarray(value)
        if arr.dtype == object:
            raise InputError(f"field '{name}': extra fields must be numbers or strings, "
                             f"found {type(value).__name__}")
        out[name] = arr
    return out


def _from_fields(fields, transients, source=None, handle=None):
    fmt = fields.get("format")
    if fmt is None:
        raise InputError("field 'format': missing (expected 'shadowcarve.stack/1'); "
                         "this is not a shadowcarve stack (a tal or .mat capture? "
                         "'shadowcarve convert' turns it into one)")
    fmt = str(np.asarray(fmt).reshape(()))
    if fmt != FORMAT:
        raise InputError(f"field 'format': expected {FORMAT!r}, found {fmt!r}")
    for name in ("laser_origin", "camera_origin", "laser_points", "detector_points",
                 "patterns") + _SCALAR_FIELDS:
        if name not in fields:
            raise InputError(f"field '{name}': missing from the stack file")
    geo = {name: fields[name] for name in _GEOMETRY_FIELDS if name in fields}
    if "radiance_model" in geo:
        geo["radiance_model"] = str(np.asarray(geo["radiance_model"]).reshape(()))
    geometry = Geometry(**geo)
    extra = {k: v for k, v in fields.items() if k not in _KNOWN}
    return TransientStack(geometry=geometry, patterns=fields["patterns"],
                          transients=transients, bin_width=fields["bin_width"],
                          t0=fields["t0"], irf_fwhm=fields["irf_fwhm"], extra=extra,
                          source=source, _handle=handle)


def ground_truth_paths(stack_path):
    """Where ground truth lives beside a stack (written by ``shadowcarve synth``).

    ``scene.npz`` -> ``{"mesh": "scene.gt.ply", "visibility": "scene.visibility.npy"}``;
    the visibility is (L, S) bool, True where the segment l -> s is lit.
    """
    stem = os.path.splitext(str(stack_path))[0]
    return {"mesh": stem + ".gt.ply", "visibility": stem + ".visibility.npy"}


def stack_format_of(path):
    """``'npz'`` or ``'h5'`` from the file name; InputError for anything else."""
    ext = os.path.splitext(str(path))[1].lower()
    if ext in _NPZ:
        return "npz"
    if ext in _H5:
        return "h5"
    raise InputError(f"stack path '{path}': expected a .npz, .h5 or .hdf5 file name, "
                     f"found extension {ext!r}")


# ---------------------------------------------------------------------------------------
# writing

class StackWriter:
    """Write a stack measurement by measurement, atomically.

    The file appears at ``path`` only when the writer closes without error; until then
    it is a temporary file in the same folder, removed on failure.

    Parameters
    ----------
    path : str
        ``.npz`` or ``.h5`` / ``.hdf5``.
    geometry : Geometry
    patterns : (K, L) int
    n_bins : int
        T.
    bin_width, t0, irf_fwhm : float
        Seconds.
    dtype : numpy dtype
        Stored dtype of the counts.
    extra : dict, optional
        Extra fields to store.
    compression : {None, 'gzip', 'lzf'}
        HDF5 only: compression of the transients dataset (``.npz`` is always stored
        uncompressed so that it can be memory-mapped).

    Examples
    --------
    >>> with StackWriter("s.npz", geom, patterns, 512, 8e-12, 1e-8, 1.28e-10,
    ...                  np.uint16) as w:                             # doctest: +SKIP
    ...     for k in range(K):
    ...         w.write(counts_of_measurement_k)
    """

    def __init__(self, path, geometry, patterns, n_bins, bin_width, t0, irf_fwhm, dtype,
                 extra=None, compression=None):
        self.path = str(path)
        self.kind = stack_format_of(path)
        self.dtype = np.dtype(dtype)
        if self.dtype.kind not in "iuf":
            raise InputError(f"field 'transients': expected an integer or float dtype, "
                             f"found {self.dtype}")
        patterns = _check_patterns(patterns, geometry.n_spots)
        self.fields = _header_fields((geometry, patterns, as_positive_scalar(
            "bin_width", bin_width), float(t0), as_positive_scalar("irf_fwhm", irf_fwhm),
            extra or {}))
        if int(n_bins) < 1:
            raise InputError(f"field 'transients': expected T >= 1 bins, found {n_bins}")
        self.shape = (patterns.shape[0], geometry.n_detectors, int(n_bins))
        self.compression = compression
        self._k = 0
        self._tmp = new_temp_path(self.path)
        try:
            self._open()
        except BaseException:
            os.unlink(self._tmp)
            raise

    def _open(self):
        if self.kind == "npz":
            self._zip = zipfile.ZipFile(self._tmp, "w", compression=zipfile.ZIP_STORED,
                                        allowZip64=True)
            for name, arr in self.fields.items():
                with self._zip.open(name + ".npy", "w") as fh:
                    np.lib.format.write_array(fh, np.asarray(arr), allow_pickle=False)
            self._fh = self._zip.open("transients.npy", "w", force_zip64=True)
            np.lib.format.write_array_header_2_0(self._fh, {
                "descr": np.lib.format.dtype_to_descr(self.dtype),
                "fortran_order": False, "shape": self.shape})
        else:
            import h5py
            self._h5 = h5py.File(self._tmp, "w")
            for name, arr in self.fields.items():
                arr = np.asarray(arr)
                if arr.dtype.kind == "U":
                    self._h5.create_dataset(name, data=str(arr.reshape(())) if arr.ndim == 0
                                            else arr.astype(object),
                                            dtype=h5py.string_dtype())
                else:
                    self._h5.create_dataset(name, data=arr)
            self._h5.attrs["format"] = FORMAT
            K, S, T = self.shape
            rows = max(1, min(S, (1 << 20) // max(T * self.dtype.itemsize, 1)))
            self._ds = self._h5.create_dataset("transients", shape=self.shape,
                                               dtype=self.dtype, chunks=(1, rows, T),
                                               compression=self.compression)

    def write(self, counts):
        """Append measurement ``k`` (the next one), ``(S, T)`` counts."""
        K, S, T = self.shape
        if self._k >= K:
            raise InputError(f"field 'transients': all {K} measurements already written")
        block = np.asarray(counts)
        if block.shape != (S, T):
            raise InputError(f"field 'transients': expected measurement of shape ({S}, {T}), "
                             f"found {block.shape}")
        if self.dtype.kind in "iu" and block.dtype.kind == "f":
            if not np.all(np.isfinite(block)):
                raise InputError("field 'transients': expected finite counts, found NaN/inf")
        if block.dtype.kind in "if" and block.size and block.min() < 0:
            raise InputError(f"field 'transients': expected counts >= 0, found {block.min()}")
        if self.dtype.kind in "iu" and block.size:
            top = np.iinfo(self.dtype).max
            if block.max() > top:
                raise InputError(f"field 'transients': count {block.max()} does not fit "
                                 f"{self.dtype} (max {top})")
        block = np.ascontiguousarray(block, dtype=self.dtype)
        if self.kind == "npz":
            self._fh.write(memoryview(block).cast("B"))
        else:
            self._ds[self._k] = block
        self._k += 1

    def close(self):
        """Finish the file and move it into place."""
        K = self.shape[0]
        if self._k != K:
            self.abort()
            raise InputError(f"field 'transients': {self._k} of {K} measurements written")
        if self.kind == "npz":
            self._fh.close()
            self._zip.close()
        else:
            self._h5.close()
        publish(self._tmp, self.path)

    def abort(self):
        """Drop the temporary file."""
        try:
            if self.kind == "npz":
                self._fh.close()
                self._zip.close()
            else:
                self._h5.close()
        except Exception:  # noqa: BLE001 - the file is being thrown away
            pass
        if os.path.exists(self._tmp):
            os.unlink(self._tmp)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.close()
        else:
            self.abort()


def write_stack(stack, path, compression=None):
    """Write ``stack`` to ``path`` (``.npz`` or ``.h5``), atomically.

    Parameters
    ----------
    stack : TransientStack
    path : str
    compression : {None, 'gzip', 'lzf'}
        HDF5 compression of the transients.
    """
    with StackWriter(path, stack.geometry, stack.patterns, stack.n_bins, stack.bin_width,
                     stack.t0, stack.irf_fwhm, stack.transients.dtype, extra=stack.extra,
                     compression=compression) as w:
        for k in range(stack.n_measurements):
            w.write(stack.measurement(k))


# ---------------------------------------------------------------------------------------
# reading

def _npz_member_memmap(path, zf, name):
    """Memory-map an uncompressed ``.npy`` member of a zip file; None if compressed."""
    info = zf.getinfo(name)
    if info.compress_type != zipfile.ZIP_STORED:
        return None
    with open(path, "rb") as fh:
        fh.seek(info.header_offset)
        local = fh.read(30)
        if local[:4] != b"PK\x03\x04":
            return None
        n_name, n_extra = struct.unpack("<HH", local[26:30])
        fh.seek(info.header_offset + 30 + n_name + n_extra)
        version = np.lib.format.read_magic(fh)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(fh)
        else:
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(fh)
        offset = fh.tell()
    if dtype.hasobject:
        return None
    return np.memmap(path, dtype=dtype, mode="r", offset=offset, shape=shape,
                     order="F" if fortran else "C")


def _read_npz(path, mmap):
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as err:
        raise InputError(f"stack file '{path}': not a readable .npz file ({err})") from None
    with zf:
        names = [n[:-4] for n in zf.namelist() if n.endswith(".npy")]
        fields = {}
        for name in names:
            if name == "transients":
                continue
            with zf.open(name + ".npy") as fh:
                try:
                    arr = np.lib.format.read_array(fh, allow_pickle=False)
                except ValueError as err:
                    raise InputError(f"field '{name}': unreadable ({err})") from None
            fields[name] = arr[()] if arr.ndim == 0 and arr.dtype.kind != "U" else arr
        if "format" not in fields:
            raise InputError(f"stack file '{path}': field 'format' missing (expected "
                             f"{FORMAT!r}); this is not a shadowcarve stack (a tal "
                             "or .mat capture? 'shadowcarve convert' turns it into one)")
        if "transients" not in names:
            raise InputError(f"stack file '{path}': field 'transients' missing")
        transients = _npz_member_memmap(path, zf, "transients.npy") if mmap else None
        if transients is None:  # compressed member or mmap off: load in its stored dtype
            with zf.open("transients.npy") as fh:
                transients = np.lib.format.read_array(fh, allow_pickle=False)
    return _from_fields(fields, transients, source=path)


def _read_h5(path):
    import h5py
    try:
        f = h5py.File(path, "r")
    except OSError as err:
        raise InputError(f"stack file '{path}': not a readable HDF5 file ({err})") from None
    try:
        fields = {}
        for name, ds in f.items():
            if name == "transients" or not isinstance(ds, h5py.Dataset):
                continue
            value = ds[()]
            if isinstance(value, bytes):
                value = np.array(value.decode())
            elif isinstance(value, np.ndarray) and value.dtype == object:
                value = np.array([v.decode() if isinstance(v, bytes) else v for v in
                                  value.ravel()]).reshape(value.shape)
            fields[name] = value
        if "format" not in fields and "format" in f.attrs:
            fields["format"] = f.attrs["format"]
        if "format" not in fields:
            raise InputError(f"stack file '{path}': field 'format' missing (expected "
                             f"{FORMAT!r}); this is not a shadowcarve stack (a tal "
                             "or .mat capture? 'shadowcarve convert' turns it into one)")
        if "transients" not in f:
            raise InputError(f"stack file '{path}': field 'transients' missing")
        return _from_fields(fields, f["transients"], source=path, handle=f)
    except BaseException:
        f.close()
        raise


def read_stack(path, mmap=True):
    """Read and validate a stack file.

    Integer counts stay in their stored dtype; ``.npz`` transients are memory-mapped
    (when stored uncompressed) and HDF5 transients are read one measurement at a time,
    so a stack larger than memory can be processed measurement by measurement.

    Parameters
    ----------
    path : str
        ``.npz``, ``.h5`` or ``.hdf5``.
    mmap : bool
        Memory-map ``.npz`` transients (default) instead of loading them.

    Returns
    -------
    stack : TransientStack
    """
    path = str(path)
    kind = stack_format_of(path)
    if not os.path.isfile(path):
        raise InputError(f"stack file '{path}': no such file")
    return _read_npz(path, mmap) if kind == "npz" else _read_h5(path)
