"""Compression of HDF5 stack files: the codecs, the chunk layout of ``transients`` and
h5py with the codec filters registered.

HDF5 output compresses the counts with one of :data:`COMPRESSIONS`. The Blosc2 and Zstd
filters come from hdf5plugin, which registers them with HDF5 when imported:
:func:`h5py_with_filters` imports it (with h5py) before a file is opened, so every HDF5
reader in :mod:`shadowcarve.io` decodes them. The layout and filter ids are in
``docs/format.md``; ``benchmarks/bench_stack.py`` measures size and gating time of each.

The chunks of the uncompressed and LZ4 codecs can also be encoded here, outside HDF5
(:func:`encode_chunks`: the LZ4 filter's framing with python-lz4, then HDF5's Fletcher-32
checksum), so that several threads compress while one writes them
(``h5py``'s ``write_direct_chunk``); the file is the same to every reader. A measurement
laid out chunk after chunk (:func:`chunk_offsets`) is encoded without copying a chunk.
"""

import struct

import numpy as np

from ..errors import InputError

__all__ = ["COMPRESSIONS", "DEFAULT_COMPRESSION", "CHUNK_BINS", "ENCODED_HERE",
           "check_compression", "h5py_with_filters", "dataset_options", "chunk_shape",
           "codec_text", "chunk_starts", "chunk_offsets", "encode_chunks", "fletcher32"]

#: Codec names of the counts of an HDF5 stack: uncompressed, Blosc2 (LZ4 or Zstd inside,
#: byte-shuffled), plain Zstd and LZ4 (hdf5plugin), and HDF5's own gzip (deflate) and lzf.
COMPRESSIONS = ("none", "blosc2-lz4", "blosc2-zstd", "zstd", "lz4", "gzip", "lzf")

#: The codec ``shadowcarve synth`` and the demo write ``.h5`` stacks with.
DEFAULT_COMPRESSION = "lz4"

#: Codecs whose chunks :func:`encode_chunks` encodes itself.
ENCODED_HERE = ("none", "lz4")

#: Time bins per chunk of ``transients``: gating reads only the bins inside the union of
#: a measurement's gates, so only the chunks that overlap them are decompressed.
CHUNK_BINS = 128

# Largest chunk, bytes (a chunk is decompressed whole).
_CHUNK_BYTES = 2 << 20

# Blosc2 compression levels and hdf5plugin's Zstd level.
_BLOSC2_LEVEL = {"lz4": 5, "zstd": 1}
_ZSTD_LEVEL = 3

# Blosc2 compressor codes in the filter's cd_values[6] (c-blosc2's BLOSC_*).
_BLOSC2_NAMES = {0: "blosclz", 1: "lz4", 2: "lz4hc", 4: "zlib", 5: "zstd"}
_SHUFFLE_NAMES = {0: "no shuffle", 1: "byte shuffle", 2: "bitshuffle"}


def h5py_with_filters():
    """The h5py module, with hdf5plugin's filters (Blosc2, Zstd, ...) registered.

    Both imports are lazy (they are needed only for HDF5 files); every function of
    :mod:`shadowcarve.io` that opens an HDF5 file goes through this one.
    """
    import h5py  # lazy: only HDF5 files need it
    import hdf5plugin  # noqa: F401 - lazy: importing it registers the filters with HDF5
    return h5py


def check_compression(compression):
    """A :data:`COMPRESSIONS` name (None means ``'none'``); InputError otherwise."""
    name = "none" if compression is None else compression
    if name not in COMPRESSIONS:
        raise InputError("compression", f"expected one of {', '.join(COMPRESSIONS)}, "
                         f"found {compression!r}")
    return name


def dataset_options(compression):
    """``h5py.Group.create_dataset`` keywords of codec ``compression``: ``compression``
    (and ``compression_opts``), nothing for ``'none'``. Blosc2 shuffles by the dataset's
    item size, which HDF5 passes to the filter."""
    name = check_compression(compression)
    if name == "none":
        return {}
    if name in ("gzip", "lzf"):
        return {"compression": name}
    import hdf5plugin  # lazy: only compressed HDF5 output needs it
    if name == "zstd":
        return dict(hdf5plugin.Zstd(clevel=_ZSTD_LEVEL))
    if name == "lz4":
        return dict(hdf5plugin.LZ4())
    # byte shuffle: smaller and faster to undo than bitshuffle on the demo's uint16 counts
    # (benchmarks/bench_stack.py), float counts alike
    cname = name.split("-", 1)[1]
    return dict(hdf5plugin.Blosc2(cname=cname, clevel=_BLOSC2_LEVEL[cname],
                                  filters=hdf5plugin.Blosc2.SHUFFLE))


def chunk_shape(shape, dtype, bins=CHUNK_BINS):
    """Chunks of ``(K, S, T)`` transients: ``(1, rows, min(T, bins))``, one measurement
    and ``bins`` time bins, rows = S split evenly so that a chunk holds at most 2 MiB.

    Parameters
    ----------
    shape : (K, S, T) tuple of int
    dtype : numpy dtype
    bins : int
        Time bins per chunk (T: whole transients).

    Returns
    -------
    chunks : (3,) tuple of int
    """
    _, S, T = (int(n) for n in shape)
    if int(bins) < 1:
        raise InputError("chunk_bins", f"expected an integer >= 1, found {bins}")
    width = min(T, int(bins))
    row_bytes = max(width * np.dtype(dtype).itemsize, 1)
    parts = -(-S * row_bytes // _CHUNK_BYTES)
    return (1, max(1, -(-S // max(parts, 1))), width)


def _filter_text(fid, values, name):
    if fid == 32026 and len(values) > 6:
        cname = _BLOSC2_NAMES.get(values[6], f"compressor {values[6]}")
        return (f"blosc2 ({cname}, {_SHUFFLE_NAMES.get(values[5], 'shuffle ?')}, level "
                f"{values[4]})")
    if fid == 32015:
        return f"zstd (level {values[0]})" if values else "zstd"
    if fid == 32004:
        return "lz4"
    if fid == 1:
        return f"gzip (level {values[0]})" if values else "gzip"
    if fid == 2:
        return "byte shuffle"
    if fid == 32000:
        return "lzf"
    return name or f"filter {fid}"


#: HDF5's id of the Fletcher-32 checksum filter
_FLETCHER32 = 3


def codec_text(dataset):
    """How an HDF5 dataset is stored, e.g. ``'blosc2 (zstd, byte shuffle, level 1), chunks
    (1, 4400, 128)'``; ``'uncompressed'`` (with its chunks if chunked)."""
    plist = dataset.id.get_create_plist()
    filters, checksum = [], False
    for i in range(plist.get_nfilters()):
        fid, _, values, name = plist.get_filter(i)
        if fid == _FLETCHER32:
            checksum = True
            continue
        filters.append(_filter_text(fid, tuple(values), name.decode(errors="replace")))
    text = " + ".join(filters) if filters else "uncompressed"
    return text + (f", chunks {tuple(dataset.chunks)}" if dataset.chunks else "") + \
        (", Fletcher-32 checksums" if checksum else "")


def chunk_starts(shape, chunks):
    """``(row, bin)`` start of every chunk of one measurement, ``(S, T)`` of
    ``shape = (K, S, T)`` in ``chunks = (1, rows, bins)``, rows first."""
    _, S, T = shape
    return [(r, b) for r in range(0, S, chunks[1]) for b in range(0, T, chunks[2])]


def fletcher32(data):
    """HDF5's Fletcher-32 checksum (``H5_checksum_fletcher32``) of a bytes-like
    ``data``, as the uint32 the Fletcher-32 filter appends (little-endian)."""
    from .._kernels import codecs as k
    return int(k.fletcher32(np.frombuffer(data, dtype=np.uint8)))


def _lz4_frame(raw):
    """``raw`` bytes as HDF5's LZ4 filter (id 32004) stores a chunk: the size (8 bytes,
    big-endian), the block size (4; one block), the block's compressed size (4) and the
    LZ4 block, or the raw bytes where compressing does not make them smaller."""
    import lz4.block  # lazy: only direct chunk writes need it
    n = len(raw)
    packed = lz4.block.compress(raw, mode="default", store_size=False)
    if len(packed) >= n:
        packed = bytes(raw)
    return struct.pack(">QII", n, n, len(packed)) + packed


def chunk_offsets(shape, chunks):
    """Where the counts of one measurement lie when its chunks are laid out one after
    another (:func:`chunk_starts` order, edge chunks padded to the full chunk): count
    ``(s, b)`` is element ``row_offsets[s] + bin_offsets[b]`` of a flat buffer of
    ``size`` elements, and chunk ``i`` is elements ``[i n, (i + 1) n)``, ``n = rows bins``.

    Parameters
    ----------
    shape : (K, S, T) tuple of int
    chunks : (1, rows, bins) tuple of int

    Returns
    -------
    row_offsets : (S,) int64
    bin_offsets : (T,) int64
    size : int
    """
    _, S, T = (int(n) for n in shape)
    _, rows, bins = (int(n) for n in chunks)
    per_row_of_chunks = -(-T // bins) * rows * bins
    s, b = np.arange(S, dtype=np.int64), np.arange(T, dtype=np.int64)
    row_offsets = (s // rows) * per_row_of_chunks + (s % rows) * bins
    bin_offsets = (b // bins) * (rows * bins) + b % bins
    return row_offsets, bin_offsets, _chunked_size(shape, chunks)


def _chunked_size(shape, chunks):
    """Elements of one measurement laid out chunk by chunk (edge chunks padded)."""
    _, S, T = (int(n) for n in shape)
    _, rows, bins = (int(n) for n in chunks)
    return -(-S // rows) * -(-T // bins) * rows * bins


def _chunk_bytes(block, shape, chunks):
    """The raw bytes of each chunk of ``block`` (``(S, T)``, or flat in the layout of
    :func:`chunk_offsets`), in :func:`chunk_starts` order, one at a time."""
    _, rows, bins = chunks
    n = rows * bins
    for i, (r, b) in enumerate(chunk_starts(shape, chunks)):
        if block.ndim == 1:
            yield block[i * n:(i + 1) * n].data.cast("B")
            continue
        part = block[r:r + rows, b:b + bins]
        if part.shape != (rows, bins):
            part = np.pad(part, ((0, rows - part.shape[0]), (0, bins - part.shape[1])))
        yield np.ascontiguousarray(part).data.cast("B")


def encode_chunks(block, shape, chunks, compression):
    """The stored bytes of every chunk of one measurement, as HDF5 writes them with
    codec ``compression`` (:data:`ENCODED_HERE`) and Fletcher-32 checksums.

    Parameters
    ----------
    block : (S, T) array or (size,) array
        Counts in the dataset's dtype, or the same laid out chunk by chunk
        (:func:`chunk_offsets`; no chunk is copied then).
    shape : (K, S, T) tuple of int
    chunks : (1, rows, bins) tuple of int
        The dataset's chunks (:func:`chunk_shape`); edge chunks are padded with zeros
        (HDF5's fill value) to the full chunk.
    compression : str

    Returns
    -------
    encoded : list of ((row, bin), bytes)
        In :func:`chunk_starts` order. Needs no HDF5 (safe in any thread; python-lz4
        and the checksum kernel release the GIL).
    """
    name = check_compression(compression)
    if name not in ENCODED_HERE:
        raise InputError("compression", f"expected one of {', '.join(ENCODED_HERE)} to "
                                        f"encode chunks here, found {compression!r}")
    block = np.asarray(block)
    if block.ndim == 1 and block.size != _chunked_size(shape, chunks):
        raise InputError("block", f"expected {_chunked_size(shape, chunks)} counts laid "
                                  f"out chunk by chunk, found {block.size}")
    out = []
    for start, raw in zip(chunk_starts(shape, chunks), _chunk_bytes(block, shape, chunks)):
        data = _lz4_frame(raw) if name == "lz4" else bytes(raw)
        out.append((start, data + struct.pack("<I", fletcher32(data))))
    return out
