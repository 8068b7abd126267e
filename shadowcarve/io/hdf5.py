"""Stack files as HDF5 (``.h5`` / ``.hdf5``): chunked transients, sliced on read.

The schema is in ``docs/format.md``, the codecs and chunks in :mod:`.codecs`. h5py (with
hdf5plugin's filters) is imported when a file is opened (it is not needed to import
shadowcarve).
"""

import numpy as np

from ..errors import InputError
from ._hdf5_checks import check_storage, open_h5, read_small
from .codecs import (CHUNK_BINS, ENCODED_HERE, chunk_shape, dataset_options, encode_chunks,
                     h5py_with_filters)
from .stack import FORMAT, check_stack_file, stack_from_fields

__all__ = ["H5Sink", "read_h5"]


class H5Sink:
    """The HDF5 side of :class:`~shadowcarve.io.StackWriter`: the parameters of
    :class:`~shadowcarve.io.npz.NpzSink`, ``compression`` (a
    :data:`~shadowcarve.io.codecs.COMPRESSIONS` name, None for none) of the transients
    dataset and its ``chunk_bins`` (time bins per chunk, see
    :func:`~shadowcarve.io.codecs.chunk_shape`).

    :meth:`encode` compresses a measurement's chunks without HDF5 (in any thread) where
    the codec is one of :data:`~shadowcarve.io.codecs.ENCODED_HERE`; :meth:`write` then
    stores them as they are."""

    def __init__(self, path, fields, dtype, shape, compression=None, chunk_bins=CHUNK_BINS):
        h5py = h5py_with_filters()
        dtype = np.dtype(dtype)
        options = dataset_options(compression)
        chunks = chunk_shape(shape, dtype, chunk_bins)
        self.shape, self.chunks = tuple(shape), chunks
        self.compression = compression or "none"
        self._h5 = h5py.File(path, "w")
        for name, arr in fields.items():
            arr = np.asarray(arr)
            if arr.dtype.kind == "U":
                self._h5.create_dataset(name, data=str(arr.reshape(())) if arr.ndim == 0
                                        else arr.astype(object), dtype=h5py.string_dtype())
            else:
                self._h5.create_dataset(name, data=arr)
        self._h5.attrs["format"] = FORMAT
        # fletcher32: a checksum per chunk, so a changed byte fails the read, never a result
        self._ds = self._h5.create_dataset("transients", shape=tuple(shape), dtype=dtype,
                                           chunks=chunks, fletcher32=True, **options)

    def encode(self, block):
        """``(S, T)`` counts as the chunks to store (a list of ``((row, bin), bytes)``),
        or the block itself where HDF5's own filter is to compress it."""
        if self.compression not in ENCODED_HERE:
            return block
        return encode_chunks(block, self.shape, self.chunks, self.compression)

    def write(self, k, block):
        """Store measurement ``k``: ``(S, T)`` counts or what :meth:`encode` made."""
        if isinstance(block, np.ndarray):
            self._ds[k] = block
            return
        for (row, first), data in block:
            self._ds.id.write_direct_chunk((k, row, first), data)

    def close(self):
        self._h5.close()


def _decoded(value, name):
    """A field's value with its byte strings decoded (UTF-8)."""
    try:
        if isinstance(value, bytes):
            return np.array(value.decode())
        if isinstance(value, np.ndarray) and value.dtype == object:
            return np.array([v.decode() if isinstance(v, bytes) else v for v in
                             value.ravel()]).reshape(value.shape)
    except UnicodeDecodeError as err:
        raise InputError(f"field '{name}': expected UTF-8 text, found bytes that are not "
                         f"({err.reason} at byte {err.start})") from None
    return value


def _stack_of_open_file(f, path):
    h5py = h5py_with_filters()
    fields = {name: _decoded(read_small(ds, name, path), name) for name, ds in f.items()
              if name != "transients" and isinstance(ds, h5py.Dataset)}
    if "format" not in fields and "format" in f.attrs:
        fields["format"] = f.attrs["format"]
    check_stack_file(fields, "transients" in f, path)
    transients = f["transients"]
    if not isinstance(transients, h5py.Dataset):
        raise InputError(f"stack file '{path}': field 'transients' is a group, expected a "
                         f"dataset")
    check_storage(transients, "transients", path)
    return stack_from_fields(fields, transients, source=path, closer=f.close)


def read_h5(path):
    """Read an HDF5 stack; the file stays open until the stack is closed."""
    f = open_h5(path, "stack file")
    try:
        return _stack_of_open_file(f, path)
    except BaseException:
        f.close()
        raise
