"""Stack files as ``.npz``: an uncompressed zip of ``.npy`` members, memory-mapped on read.

The schema is in ``docs/format.md``.
"""

import struct
import zipfile

import numpy as np

from ..errors import InputError
from .stack import check_stack_file, stack_from_fields

__all__ = ["NpzSink", "read_npz", "npz_member_memmap"]


class NpzSink:
    """The ``.npz`` side of :class:`~shadowcarve.io.StackWriter`: the small fields first,
    then ``transients.npy`` streamed measurement by measurement.

    Parameters
    ----------
    path : str
        The (temporary) file to write.
    fields : dict of ndarray
        Every field but the transients.
    dtype : numpy dtype
    shape : (K, S, T) tuple of int
    """

    def __init__(self, path, fields, dtype, shape):
        self._zip = zipfile.ZipFile(path, "w", compression=zipfile.ZIP_STORED,
                                    allowZip64=True)
        for name, arr in fields.items():
            with self._zip.open(name + ".npy", "w") as fh:
                np.lib.format.write_array(fh, np.asarray(arr), allow_pickle=False)
        self._fh = self._zip.open("transients.npy", "w", force_zip64=True)
        np.lib.format.write_array_header_2_0(self._fh, {
            "descr": np.lib.format.dtype_to_descr(np.dtype(dtype)),
            "fortran_order": False, "shape": tuple(shape)})

    def write(self, k, block):
        """Append measurement ``k`` (the next one), C-contiguous ``(S, T)`` counts."""
        self._fh.write(memoryview(block).cast("B"))

    def close(self):
        self._fh.close()
        self._zip.close()


def npz_member_memmap(path, zf, name):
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


def _small_fields(zf, names):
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
    return fields


def read_npz(path, mmap=True):
    """Read a ``.npz`` stack; ``mmap`` memory-maps uncompressed transients."""
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as err:
        raise InputError(f"stack file '{path}': not a readable .npz file ({err})") from None
    with zf:
        names = [n[:-4] for n in zf.namelist() if n.endswith(".npy")]
        fields = _small_fields(zf, names)
        check_stack_file(fields, "transients" in names, path)
        transients = npz_member_memmap(path, zf, "transients.npy") if mmap else None
        if transients is None:  # compressed member or mmap off: load in its stored dtype
            with zf.open("transients.npy") as fh:
                transients = np.lib.format.read_array(fh, allow_pickle=False)
    return stack_from_fields(fields, transients, source=path)
