"""Stack files as ``.npz``: an uncompressed zip of ``.npy`` members, memory-mapped on read.

The schema is in ``docs/format.md``.
"""

import math
import os
import struct
import tokenize
import zipfile
import zlib

import numpy as np

from ..errors import InputError
from ..memory import check_allocation
from .stack import check_stack_file, stack_from_fields

__all__ = ["NpzSink", "read_npz", "npz_member_memmap", "member_crc", "DEFLATE_MAX_RATIO"]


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


#: deflate's largest ratio of uncompressed to compressed bytes (258 bytes from ~2 bits)
DEFLATE_MAX_RATIO = 1032
#: bytes read at once by the CRC pass
CRC_BLOCK = 1 << 24
#: what reading a damaged zip member can raise, besides InputError
_ZIP_ERRORS = (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, EOFError, ValueError,
               struct.error, zlib.error, NotImplementedError, RuntimeError, OverflowError,
               UnicodeDecodeError, SyntaxError, KeyError, IndexError, TypeError,
               tokenize.TokenError)


def _npy_header(fh, name):
    """``(shape, fortran, dtype, header bytes)`` of a ``.npy`` stream."""
    try:
        version = np.lib.format.read_magic(fh)
        if version not in ((1, 0), (2, 0), (3, 0)):
            raise ValueError(f"unknown .npy version {version}")
        read = {(1, 0): np.lib.format.read_array_header_1_0}.get(
            version, np.lib.format.read_array_header_2_0)
        shape, fortran, dtype = read(fh, max_header_size=1 << 16)
    except InputError:
        raise
    except Exception as err:  # noqa: BLE001 - numpy parses the header text: any failure
        raise InputError(f"field '{name}': not a readable .npy member "
                         f"({type(err).__name__}: {err})") from None
    return shape, fortran, dtype, fh.tell()


def _check_member(path, info, name, shape, dtype, header):
    """InputError unless the member holds what its header declares (and a deflated one
    no more than deflate can): object arrays, truncated or inflated members."""
    if dtype.hasobject:
        raise InputError(f"field '{name}': object arrays (pickles) are not read, found "
                         f"dtype {dtype}")
    n = math.prod(shape) * dtype.itemsize
    if header + n != info.file_size:
        raise InputError(f"field '{name}': the .npy header declares {n} bytes of data, the "
                         f"member holds {info.file_size - header} (truncated or damaged)")
    if info.compress_type == zipfile.ZIP_STORED:
        end = info.header_offset + info.compress_size
        if info.compress_size != info.file_size or end > os.path.getsize(path):
            raise InputError(f"field '{name}': the stored member declares "
                             f"{info.file_size} bytes, the file holds fewer (truncated)")
    elif info.compress_type == zipfile.ZIP_DEFLATED and \
            info.file_size > DEFLATE_MAX_RATIO * info.compress_size + 1024:
        raise InputError(f"field '{name}': {info.compress_size} deflated bytes claim "
                         f"{info.file_size}, more than deflate can hold (damaged)")
    return n


def _data_offset(path, info, name):
    """File offset of a stored member's first byte (after its local header)."""
    with open(path, "rb") as fh:
        fh.seek(info.header_offset)
        local = fh.read(30)
        if len(local) < 30 or local[:4] != b"PK\x03\x04":
            raise InputError(f"field '{name}': the zip's local header is missing (damaged)")
        n_name, n_extra = struct.unpack("<HH", local[26:30])
        if fh.read(n_name).decode("utf-8", "replace") != info.filename:
            raise InputError(f"field '{name}': the zip's local header names another "
                             f"member (damaged)")
    return info.header_offset + 30 + n_name + n_extra


def member_crc(path, offset, size):
    """CRC-32 of ``size`` bytes of a file from ``offset``, read in blocks."""
    crc = 0
    with open(path, "rb") as fh:
        fh.seek(offset)
        left = size
        while left > 0:
            block = fh.read(min(CRC_BLOCK, left))
            if not block:
                break
            crc = zlib.crc32(block, crc)
            left -= len(block)
    return crc


def npz_member_memmap(path, zf, name, verify=True):
    """Memory-map an uncompressed ``.npy`` member of a zip file; None if compressed.

    The member is checked against its header (:func:`_check_member`) and, with
    ``verify``, its CRC-32 is computed in one streaming pass over the file (the zip's
    own check, which a memory map skips); InputError on any mismatch.
    """
    info = zf.getinfo(name)
    if info.compress_type != zipfile.ZIP_STORED:
        return None
    stem = name[:-4]
    start = _data_offset(path, info, stem)
    with open(path, "rb") as fh:
        fh.seek(start)
        shape, fortran, dtype, end = _npy_header(fh, stem)
    header = end - start
    _check_member(path, info, stem, shape, dtype, header)
    if verify and member_crc(path, start, info.compress_size) != info.CRC:
        raise InputError(f"field '{stem}': CRC-32 mismatch, the stored bytes are damaged "
                         f"(the file was changed or cut after it was written)")
    if math.prod(shape) == 0:
        return np.zeros(shape, dtype)
    return np.memmap(path, dtype=dtype, mode="r", offset=start + header, shape=shape,
                     order="F" if fortran else "C")


def _read_member(path, zf, name):
    """A whole member as an array, checked first (size, dtype, memory); zipfile checks
    its CRC-32 as the last byte is read."""
    info = zf.getinfo(name + ".npy")
    try:
        with zf.open(info) as fh:
            shape, _, dtype, header = _npy_header(fh, name)
            n = _check_member(path, info, name, shape, dtype, header)
            check_allocation(f"field '{name}'", n, f"field '{name}' of {path}")
        with zf.open(info) as fh:
            arr = np.lib.format.read_array(fh, allow_pickle=False)
            fh.read(1)                      # to the end: zipfile checks the CRC-32 there
    except InputError:
        raise
    except _ZIP_ERRORS as err:
        raise InputError(f"field '{name}': unreadable ({type(err).__name__}: "
                         f"{err})") from None
    return arr


def _small_fields(path, zf, names):
    fields = {}
    for name in names:
        if name == "transients":
            continue
        arr = _read_member(path, zf, name)
        fields[name] = arr[()] if arr.ndim == 0 and arr.dtype.kind != "U" else arr
    return fields


def read_npz(path, mmap=True, verify=True):
    """Read a ``.npz`` stack; ``mmap`` memory-maps uncompressed transients, whose CRC-32
    is checked in one streaming pass unless ``verify`` is False (members read whole are
    always checked)."""
    try:
        zf = zipfile.ZipFile(path)
    except _ZIP_ERRORS as err:
        raise InputError(f"stack file '{path}': not a readable .npz file ({err})") from None
    with zf:
        try:
            names = [n[:-4] for n in zf.namelist() if n.endswith(".npy")]
            if len(set(names)) != len(names):
                raise InputError(f"stack file '{path}': a member appears twice (damaged)")
            fields = _small_fields(path, zf, names)
            check_stack_file(fields, "transients" in names, path)
            transients = npz_member_memmap(path, zf, "transients.npy", verify) \
                if mmap else None
            if transients is None:  # compressed member or mmap off: load in its dtype
                transients = _read_member(path, zf, "transients")
        except InputError:
            raise
        except _ZIP_ERRORS as err:
            raise InputError(f"stack file '{path}': unreadable ({type(err).__name__}: "
                             f"{err})") from None
    return stack_from_fields(fields, transients, source=path)
