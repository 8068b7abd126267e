"""Reading and writing stack files, ``.npz`` (:mod:`.npz`) or HDF5 (:mod:`.hdf5`).

Times are total path times from the laser, ``(|l-g| + |s-l| + |s-h|) / c``, in seconds;
bin ``i`` covers ``[t0 + i*bin_width, t0 + (i+1)*bin_width)``. The schema is in
``docs/format.md``.
"""

import os

import numpy as np

from ..errors import InputError, as_positive_scalar
from ._hdf5_checks import read_small
from .codecs import CHUNK_BINS, ENCODED_HERE, check_compression, chunk_offsets
from .files import begin, discard, finish, not_a_file
from .hdf5 import H5Sink, read_h5
from .npz import NpzSink, read_npz
from .registry import H5_EXTENSIONS, Format, register
from .stack import FORMAT, check_patterns, header_fields, sensor_fields

__all__ = ["StackWriter", "read_stack", "write_stack", "stack_format_of",
           "ground_truth_paths", "NPZ_EXTENSIONS", "H5_EXTENSIONS"]

#: File name extensions of the two stack formats (lower case).
NPZ_EXTENSIONS = (".npz",)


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
    if ext in NPZ_EXTENSIONS:
        return "npz"
    if ext in H5_EXTENSIONS:
        return "h5"
    raise InputError(f"stack path '{path}': expected a .npz, .h5 or .hdf5 file name, "
                     f"found extension {ext!r}")


def _check_block(counts, shape, dtype):
    """``(S, T)`` counts of one measurement, checked and cast to ``dtype``."""
    K, S, T = shape
    block = np.asarray(counts)
    if block.shape != (S, T):
        raise InputError(f"field 'transients': expected measurement of shape ({S}, {T}), "
                         f"found {block.shape}")
    if dtype.kind in "iu" and block.dtype.kind == "f":
        if not np.all(np.isfinite(block)):
            raise InputError("field 'transients': expected finite counts, found NaN/inf")
    if block.dtype.kind in "if" and block.size and block.min() < 0:
        raise InputError(f"field 'transients': expected counts >= 0, found {block.min()}")
    if dtype.kind in "iu" and block.size and not (block.dtype.kind in "iu" and
                                                  np.can_cast(block.dtype, dtype)):
        top = np.iinfo(dtype).max
        if block.max() > top:
            raise InputError(f"field 'transients': count {block.max()} does not fit "
                             f"{dtype} (max {top})")
    return np.ascontiguousarray(block, dtype=dtype)


class _Prepared:
    """A measurement :meth:`StackWriter.prepare` checked (and perhaps encoded)."""

    __slots__ = ("data",)

    def __init__(self, data):
        self.data = data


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
    compression : {None, 'none', 'blosc2-lz4', 'blosc2-zstd', 'zstd', 'lz4', 'gzip', 'lzf'}
        HDF5 only: codec of the transients dataset (:mod:`~shadowcarve.io.codecs`; None:
        uncompressed). ``.npz`` is always stored uncompressed so that it can be
        memory-mapped: any other codec is an error there.
    chunk_bins : int
        HDF5 only: time bins per chunk of the transients (default
        :data:`~shadowcarve.io.codecs.CHUNK_BINS`).
    response : shadowcarve.response.Response, optional
        A measured instrument response (stored as ``irf_response``, ``irf_t_first``;
        resampled to ``bin_width``).
    laser_cycles : int, optional
        Laser cycles per histogram (stored as ``laser_cycles``).

    Examples
    --------
    >>> with StackWriter("s.npz", geom, patterns, 512, 8e-12, 1e-8, 1.28e-10,
    ...                  np.uint16) as w:                             # doctest: +SKIP
    ...     for k in range(K):
    ...         w.write(counts_of_measurement_k)
    """

    def __init__(self, path, geometry, patterns, n_bins, bin_width, t0, irf_fwhm, dtype,
                 extra=None, compression=None, response=None, laser_cycles=None,
                 chunk_bins=CHUNK_BINS):
        self.path = str(path)
        self.kind = stack_format_of(path)
        self.compression = check_compression(compression)
        if self.kind == "npz" and self.compression != "none":
            raise InputError("compression", f"a .npz stack is stored uncompressed (to be "
                             f"memory-mapped); write a .h5 file for {self.compression!r}")
        self.dtype = np.dtype(dtype)
        if self.dtype.kind not in "iuf":
            raise InputError(f"field 'transients': expected an integer or float dtype, "
                             f"found {self.dtype}")
        patterns = check_patterns(patterns, geometry.n_spots)
        bin_width = as_positive_scalar("bin_width", bin_width)
        if response is not None and not np.isclose(response.bin_width, bin_width,
                                                   rtol=1e-9, atol=0):
            response = response.resampled(bin_width)
        self.fields = header_fields((geometry, patterns, bin_width, float(t0),
                                     as_positive_scalar("irf_fwhm", irf_fwhm), extra or {},
                                     sensor_fields(response, laser_cycles)))
        if int(n_bins) < 1:
            raise InputError(f"field 'transients': expected T >= 1 bins, found {n_bins}")
        self.shape = (patterns.shape[0], geometry.n_detectors, int(n_bins))
        self._k = 0
        self._tmp = begin(self.path)
        try:
            self._sink = (NpzSink(self._tmp, self.fields, self.dtype, self.shape)
                          if self.kind == "npz" else
                          H5Sink(self._tmp, self.fields, self.dtype, self.shape,
                                 compression=self.compression, chunk_bins=chunk_bins))
        except BaseException:
            discard(self._tmp)
            raise

    def chunk_offsets(self):
        """Where :meth:`prepare` takes a measurement laid out chunk by chunk, so that no
        chunk is copied: ``(row_offsets, bin_offsets, size)`` of
        :func:`~shadowcarve.io.codecs.chunk_offsets` for an HDF5 file whose codec is
        encoded here, else None (pass ``(S, T)`` counts)."""
        if not self._takes_chunks:
            return None
        return chunk_offsets(self.shape, self._sink.chunks)

    @property
    def _takes_chunks(self):
        return self.kind == "h5" and self._sink.compression in ENCODED_HERE

    def prepare(self, counts):
        """``(S, T)`` counts (or, where :meth:`chunk_offsets` says so, the flat counts in
        that layout) checked and, for an HDF5 file, compressed chunk by chunk where the
        codec allows (:func:`~shadowcarve.io.codecs.encode_chunks`): work for any
        thread, no file touched. Pass the result to :meth:`write`."""
        if np.ndim(counts) == 1 and self._takes_chunks:
            block = np.asarray(counts)
            if block.dtype != self.dtype:
                raise InputError(f"field 'transients': expected {self.dtype} counts laid "
                                 f"out chunk by chunk, found {block.dtype}")
            return _Prepared(self._sink.encode(block))
        block = _check_block(counts, self.shape, self.dtype)
        return _Prepared(self._sink.encode(block) if self.kind == "h5" else block)

    def write(self, counts):
        """Append measurement ``k`` (the next one): ``(S, T)`` counts, or what
        :meth:`prepare` made of them."""
        K = self.shape[0]
        if self._k >= K:
            raise InputError(f"field 'transients': all {K} measurements already written")
        block = counts.data if isinstance(counts, _Prepared) else \
            _check_block(counts, self.shape, self.dtype)
        self._sink.write(self._k, block)
        self._k += 1

    def close(self):
        """Finish the file and move it into place."""
        K = self.shape[0]
        if self._k != K:
            self.abort()
            raise InputError(f"field 'transients': {self._k} of {K} measurements written")
        try:
            self._sink.close()
        except BaseException:
            discard(self._tmp)
            raise
        finish(self._tmp, self.path)

    def abort(self):
        """Drop the temporary file."""
        try:
            self._sink.close()
        except Exception:  # noqa: BLE001 - the file is being thrown away
            pass
        discard(self._tmp)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.close()
        else:
            self.abort()


def write_stack(stack, path, compression=None, progress=None, chunk_bins=CHUNK_BINS):
    """Write ``stack`` to ``path`` (``.npz`` or ``.h5``), atomically.

    Parameters
    ----------
    stack : TransientStack
    path : str
    compression : {None, 'none', 'blosc2-lz4', 'blosc2-zstd', 'zstd', 'lz4', 'gzip', 'lzf'}
        HDF5 codec of the transients (None: uncompressed; see :class:`StackWriter`).
    progress : bool or None
        Show a progress bar over measurements.
        None: on a terminal only (:mod:`shadowcarve.progress`).
    chunk_bins : int
        HDF5 time bins per chunk.
    """
    from ..progress import progress_bar
    with StackWriter(path, stack.geometry, stack.patterns, stack.n_bins, stack.bin_width,
                     stack.t0, stack.irf_fwhm, stack.transients.dtype, extra=stack.extra,
                     compression=compression, response=stack.response,
                     laser_cycles=stack.laser_cycles, chunk_bins=chunk_bins) as w:
        for k in progress_bar(range(stack.n_measurements), desc="stack", unit="meas",
                      show=progress):
            w.write(stack.measurement(k))


def read_stack(path, mmap=True, verify=True):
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
    verify : bool
        Check the CRC-32 of memory-mapped ``.npz`` transients in one streaming pass
        (about 0.1 s per 100 MB from the page cache); False skips it (damaged counts then
        go unnoticed). Members read whole are always checked.

    Returns
    -------
    stack : TransientStack
    """
    path = str(path)
    kind = stack_format_of(path)
    if not os.path.isfile(path):
        raise InputError(f"stack file '{path}': {not_a_file(path)}")
    return read_npz(path, mmap, verify) if kind == "npz" else read_h5(path)


# ---------------------------------------------------------------------------------------
# the two stack formats in the registry of input formats

def _claims_npz(path, h5):
    import zipfile
    if not zipfile.is_zipfile(path):
        raise InputError(f"input file '{path}': not a zip (.npz) file, so not a "
                         f"shadowcarve stack")
    return True


def _claims_h5(path, f):
    """An HDF5 file whose ``format`` (attribute, or dataset) is this format's name; one
    that names another format is refused."""
    import h5py  # lazy: only HDF5 files need it
    try:
        fmt = f.attrs.get("format")
    except (OSError, ValueError, TypeError) as err:
        raise InputError(f"input file '{path}': attribute 'format' unreadable "
                         f"({err})") from None
    if fmt is None and "format" in f and isinstance(f["format"], h5py.Dataset):
        fmt = read_small(f["format"], "format", path)
    if isinstance(fmt, bytes):
        fmt = fmt.decode(errors="backslashreplace")
    if fmt is None:
        return False
    if str(fmt) != FORMAT:
        raise InputError(f"input file '{path}': field 'format' is {fmt!r}, expected "
                         f"{FORMAT!r}")
    return True


def _read(path, verify, options):
    return read_stack(path, verify=verify)


def _write(stack, path, compression, dtype, progress):
    write_stack(stack, path, compression=compression, progress=progress)


register(Format(name="stack-npz", family="stack", label="shadowcarve stack (.npz)",
                noun="shadowcarve stack", extensions=(".npz",), claims=_claims_npz,
                read=_read, write=_write))
register(Format(name="stack-h5", family="stack", label="shadowcarve stack (HDF5)",
                noun="shadowcarve stack", extensions=H5_EXTENSIONS, claims=_claims_h5,
                read=_read, write=_write))
