"""TCSPC time-tagged records (PicoQuant TTTR) -> histograms of photon delays.

Plain functions on arrays of raw 32-bit records (as stored in a ``.ptu`` file); the
file itself is read by :mod:`shadowcarve.io.ptu`. The record layouts are PicoQuant's
(``shadowcarve._kernels.tttr`` lists them); :data:`RECORD_TYPES` names the types read.

- T3 records carry a photon's delay after the latest laser sync (``dtime``, in units of
  the file's TCSPC resolution): :func:`t3_image` histograms a scanned image (pixels from
  the line and frame markers), :func:`t3_point` a fixed point per channel;
- T2 records carry absolute time tags: :func:`t2_point` histograms each photon's delay
  after the latest sync at any bin width.

Channels are zero-based input channels (PicoHarp's channel codes 1-4 are channels 0-3,
as ptufile numbers them); a T2 sync is never a channel. Times are in the file's units
(syncs, ticks, TCSPC bins) here; seconds are the caller's.
"""

from dataclasses import dataclass

import numpy as np

from .errors import InputError

__all__ = ["RECORD_TYPES", "RecordType", "record_type", "TttrCounts", "scan_t3",
           "t3_image", "t3_point", "t2_point", "bin_table", "MAX_CHANNELS", "MAX_FRAMES"]

#: the most input channels a record can name
MAX_CHANNELS = 64
#: the most frames whose lines :func:`t3_image` counts
MAX_FRAMES = 1 << 16
#: record layouts (families): PicoHarp T3, HydraHarp V1 T3, later T3 (HydraHarp V2,
#: TimeHarp 260, MultiHarp), and the same for T2
PT3, HT3V1, HT3, PT2, HT2V1, HT2 = 0, 1, 2, 3, 4, 5
#: what a record is
PHOTON, OVERFLOW, MARKER, SYNC, INVALID = 0, 1, 2, 3, 4


@dataclass(frozen=True)
class RecordType:
    """A PicoQuant TTTR record type.

    Attributes
    ----------
    name : str
        PicoQuant's name (ptufile's ``PtuRecordType``).
    code : int
        The ``TTResultFormat_TTTRRecType`` tag.
    mode : {'T2', 'T3'}
    family : int
        Layout: :data:`PT3`, :data:`HT3V1`, :data:`HT3`, :data:`PT2`, :data:`HT2V1` or
        :data:`HT2`.
    dtime_bins : int
        T3: the number of delay values a record can hold (0 for T2).
    """

    name: str
    code: int
    mode: str
    family: int
    dtime_bins: int


def _record_types():
    rows = [("PicoHarpT3", 0x00010303, "T3", PT3, 4096),
            ("PicoHarpT2", 0x00010203, "T2", PT2, 0),
            ("HydraHarpT3", 0x00010304, "T3", HT3V1, 32768),
            ("HydraHarpT2", 0x00010204, "T2", HT2V1, 0),
            ("HydraHarp2T3", 0x01010304, "T3", HT3, 32768),
            ("HydraHarp2T2", 0x01010204, "T2", HT2, 0),
            ("TimeHarp260NT3", 0x00010305, "T3", HT3, 32768),
            ("TimeHarp260NT2", 0x00010205, "T2", HT2, 0),
            ("TimeHarp260PT3", 0x00010306, "T3", HT3, 32768),
            ("TimeHarp260PT2", 0x00010206, "T2", HT2, 0),
            ("TimeHarp260NT3", 0x01010305, "T3", HT3, 32768),
            ("TimeHarp260NT2", 0x01010205, "T2", HT2, 0),
            ("TimeHarp260PT3", 0x01010306, "T3", HT3, 32768),
            ("TimeHarp260PT2", 0x01010206, "T2", HT2, 0),
            ("GenericT3", 0x00010307, "T3", HT3, 32768),
            ("GenericT2", 0x00010207, "T2", HT2, 0)]
    return {code: RecordType(name, code, mode, fam, bins)
            for name, code, mode, fam, bins in rows}


#: PicoQuant record-type code -> :class:`RecordType` (PicoHarp 300, HydraHarp V1 and
#: V2, TimeHarp 260 N and P, MultiHarp / PicoHarp 330 "Generic")
RECORD_TYPES = _record_types()


def record_type(code):
    """The :class:`RecordType` of a ``TTResultFormat_TTTRRecType`` code; InputError
    naming the tag for any other."""
    try:
        return RECORD_TYPES[int(code)]
    except (KeyError, TypeError, ValueError):
        known = ", ".join(sorted({r.name for r in RECORD_TYPES.values()}))
        raise InputError("TTResultFormat_TTTRRecType", f"expected a PicoQuant record type "
                         f"({known}), found {code!r}") from None


@dataclass(frozen=True)
class TttrCounts:
    """What a pass over the records found.

    Attributes
    ----------
    counted : int
        Photons added to the histograms.
    outside : int
        Photons of the kept channels whose delay fell outside the bins.
    saturated : int
        Photons not added because a bin had reached the dtype's maximum.
    channel_counts : (64,) int or None
        Photons per input channel, kept or not (not for :func:`t3_image`).
    lines_per_frame : (F,) int or None
        Image scans: line starts of each frame seen.
    frame_records : (F,) int or None
        Image scans: the index of each frame's first record (its first line start).
    syncs : int
        T2: sync records seen.
    others : int
        :func:`t3_image`: photons of the other channels.
    """

    counted: int
    outside: int
    saturated: int
    channel_counts: np.ndarray = None
    lines_per_frame: np.ndarray = None
    frame_records: np.ndarray = None
    syncs: int = 0
    others: int = 0


def _records(records):
    rec = np.asarray(records)
    if rec.ndim != 1 or rec.dtype != np.uint32:
        raise InputError("records", f"expected a 1-D uint32 array, found shape {rec.shape} "
                                    f"dtype {rec.dtype}")
    return np.ascontiguousarray(rec)


def _layout(out, offsets=None, n_rows=None):
    """``(flat, row_offsets, bin_offsets)``: row ``r``, bin ``b`` of the histograms is
    ``flat[row_offsets[r] + bin_offsets[b]]``; ``out`` is 2-D (rows, bins) or, with
    ``offsets = (row_offsets, bin_offsets)``, 1-D."""
    ndim = 2 if offsets is None else 1
    if not isinstance(out, np.ndarray) or out.ndim != ndim or out.dtype.kind != "u" or \
            not out.flags.c_contiguous or not out.flags.writeable:
        raise InputError("out", f"expected a writable C-contiguous {ndim}-D unsigned array"
                                + (" with offsets" if offsets is not None else ""))
    if offsets is None:
        R, T = out.shape
        rows, bins = np.arange(R, dtype=np.int64) * T, np.arange(T, dtype=np.int64)
        out = out.reshape(-1)
    else:
        rows, bins = (np.ascontiguousarray(o, dtype=np.int64) for o in offsets)
        if rows.ndim != 1 or bins.ndim != 1 or not rows.size or not bins.size or \
                min(rows.min(), bins.min()) < 0 or rows.max() + bins.max() >= out.size:
            raise InputError("offsets", f"expected (rows,) and (bins,) offsets >= 0 within "
                                        f"the {out.size} elements of out, found shapes "
                                        f"{rows.shape}, {bins.shape}")
    if n_rows is not None and rows.size < n_rows:
        raise InputError("out", f"expected at least {n_rows} rows, found {rows.size}")
    return out, rows, bins


def _table(bin_of_dtime, rtype, bins):
    """The checked bin of each T3 delay value for ``bins`` bin offsets, as the offset of
    that bin (-1: not kept)."""
    table = np.ascontiguousarray(bin_of_dtime, dtype=np.int64)
    if rtype.mode != "T3" or table.shape != (rtype.dtime_bins,) or \
            table.max() >= bins.size:
        raise InputError("bin_of_dtime", f"expected ({rtype.dtime_bins},) bins below "
                                         f"{bins.size} of T3 records, found "
                                         f"{table.shape} for {rtype.name}")
    return np.where(table >= 0, bins[np.maximum(table, 0)], -1)


def bin_table(n_values, factor, first_bin, n_bins):
    """``(n_values,)`` int64: the histogram bin of each raw delay value ``d``,
    ``d // factor - first_bin``, or -1 where that falls outside ``[0, n_bins)``."""
    if factor < 1 or n_bins < 1 or first_bin < 0:
        raise InputError("bin_width", f"expected a positive bin factor and window, found "
                                      f"factor {factor}, bins {first_bin}-{first_bin + n_bins}")
    table = np.arange(int(n_values), dtype=np.int64) // int(factor) - int(first_bin)
    table[(table < 0) | (table >= n_bins)] = -1
    return table


def scan_t3(records, rtype, markers=None):
    """Photons per channel and, with image ``markers``, line starts per frame (one pass
    over the records, nothing histogrammed).

    Parameters
    ----------
    records : (N,) uint32
    rtype : RecordType
        A T3 type.
    markers : (int, int, int), optional
        Bit masks of the line-start, line-stop and frame markers of an image.

    Returns
    -------
    counts : TttrCounts
    """
    none = np.zeros((1, 1), np.uint8)
    if markers is None:
        return t3_point(records, rtype, {}, np.full(rtype.dtime_bins, -1), none)
    return t3_image(records, rtype, 0, 1, markers, np.zeros(0, bool),
                    np.zeros((1, 1), np.int64), np.full(rtype.dtime_bins, -1), none)


def t3_image(records, rtype, channel, pixel_time, markers, use_frame, row_of_pixel,
             bin_of_dtime, out, offsets=None):
    """Histogram one channel of a T3 image scan into ``out``.

    A line runs from its line-start marker to the next line-stop or frame marker; a
    photon ``s`` syncs after its line's start is in pixel ``x = s // pixel_time`` of
    that line; lines count from 0 after each frame marker, frames from 0 at the first
    line of each.

    Parameters
    ----------
    records : (N,) uint32
    rtype : RecordType
        A T3 type.
    channel : int
        Zero-based input channel.
    pixel_time : int
        Syncs per pixel, >= 1.
    markers : (int, int, int)
        Bit masks of line start, line stop and frame markers (all non-zero, distinct).
    use_frame : (F,) bool
        The frames to add.
    row_of_pixel : (ny, nx) int64
        Row of ``out`` for pixel (line y, column x), in ``[0, out.shape[0])``.
    bin_of_dtime : (rtype.dtime_bins,) int64
        Bin of each delay value (:func:`bin_table`; -1: not kept).
    out : (rows, bins) unsigned int
        Added to; or 1-D with ``offsets``.
    offsets : ((rows,) int, (bins,) int), optional
        Row ``r``, bin ``b`` is ``out[offsets[0][r] + offsets[1][b]]`` (a layout such as
        :func:`shadowcarve.io.codecs.chunk_offsets`).

    Returns
    -------
    counts : TttrCounts
        With ``lines_per_frame``, ``frame_records`` and ``others``.
    """
    from ._kernels import tttr as k
    flat, row_offsets, bins = _layout(out, offsets)
    rows = np.ascontiguousarray(row_of_pixel, dtype=np.int64)
    table = _table(bin_of_dtime, rtype, bins)
    if rows.ndim != 2 or rows.size == 0 or rows.min() < 0 or \
            rows.max() >= row_offsets.size:
        raise InputError("row_of_pixel", f"expected (ny, nx) rows of out (0-"
                                         f"{row_offsets.size - 1}), found shape "
                                         f"{rows.shape}")
    if int(pixel_time) < 1 or len(set(markers)) != 3 or 0 in markers:
        raise InputError("pixel_time", f"expected >= 1 sync per pixel and three distinct "
                                       f"markers, found {pixel_time}, {markers}")
    if not 0 <= int(channel) < MAX_CHANNELS:
        raise InputError("channel", f"expected 0-{MAX_CHANNELS - 1}, found {channel}")
    seen = np.zeros((MAX_FRAMES, 2), np.int64)
    counted, outside, saturated, others, frames = k.t3_image(
        _records(records), rtype.family, int(channel), int(pixel_time), int(markers[0]),
        int(markers[1]), int(markers[2]), np.asarray(use_frame, dtype=np.bool_),
        row_offsets[rows], table, flat, seen)
    if frames > MAX_FRAMES:
        raise InputError("records", f"more than {MAX_FRAMES} frames")
    return TttrCounts(int(counted), int(outside), int(saturated),
                      lines_per_frame=seen[:frames, 0], frame_records=seen[:frames, 1],
                      others=int(others))


def _offset_of_channel(rows, row_offsets):
    """(64,) int64 offset of each channel's row from a dict ``{channel: row}`` (-1: not
    kept)."""
    table = np.full(MAX_CHANNELS, -1, np.int64)
    for ch, row in rows.items():
        if not 0 <= int(ch) < MAX_CHANNELS:
            raise InputError("channel", f"expected 0-{MAX_CHANNELS - 1}, found {ch}")
        table[int(ch)] = row_offsets[int(row)]
    return table


def t3_point(records, rtype, rows, bin_of_dtime, out, offsets=None):
    """Histogram T3 photons of fixed points: channel ``c`` into row ``rows[c]``.

    Parameters
    ----------
    records : (N,) uint32
    rtype : RecordType
        A T3 type.
    rows : dict of int -> int
        Channel -> row of ``out``.
    bin_of_dtime : (rtype.dtime_bins,) int64
        :func:`bin_table`.
    out : (rows, bins) unsigned int
        Added to; or 1-D with ``offsets``.
    offsets : ((rows,) int, (bins,) int), optional
        As :func:`t3_image`'s.

    Returns
    -------
    counts : TttrCounts
        With ``channel_counts``.
    """
    from ._kernels import tttr as k
    flat, row_offsets, bins = _layout(out, offsets, max(rows.values(), default=-1) + 1)
    table = _table(bin_of_dtime, rtype, bins)
    counts = np.zeros(MAX_CHANNELS, np.int64)
    counted, outside, saturated = k.t3_point(_records(records), rtype.family,
                                             _offset_of_channel(rows, row_offsets), table,
                                             flat, counts)
    return TttrCounts(int(counted), int(outside), int(saturated), counts)


def t2_point(records, rtype, rows, ticks_per_bin, first_bin, out, offsets=None):
    """Histogram T2 photons by their delay after the latest sync.

    A photon ``d`` time-tag ticks after the latest sync goes to bin
    ``floor(d / ticks_per_bin) - first_bin`` of row ``rows[c]`` of its channel ``c``
    (kept where ``0 <= bin < out.shape[1]``); photons before the first sync are not
    counted.

    Parameters
    ----------
    records : (N,) uint32
    rtype : RecordType
        A T2 type.
    rows : dict of int -> int
        Channel -> row of ``out``.
    ticks_per_bin : float
        Bin width over the time-tag resolution, >= 1.
    first_bin : int
        Bin of the first column of ``out``.
    out : (rows, bins) unsigned int
        Added to; or 1-D with ``offsets``.
    offsets : ((rows,) int, (bins,) int), optional
        As :func:`t3_image`'s.

    Returns
    -------
    counts : TttrCounts
        With ``channel_counts`` and ``syncs``.
    """
    from ._kernels import tttr as k
    flat, row_offsets, bins = _layout(out, offsets, max(rows.values(), default=-1) + 1)
    if rtype.mode != "T2":
        raise InputError("records", f"expected T2 records, found {rtype.name}")
    if not (np.isfinite(ticks_per_bin) and ticks_per_bin >= 1) or int(first_bin) < 0:
        raise InputError("bin_width", f"expected at least one time-tag tick per bin, found "
                                      f"{ticks_per_bin}")
    counts = np.zeros(MAX_CHANNELS, np.int64)
    counted, outside, saturated, syncs = k.t2_point(
        _records(records), rtype.family, _offset_of_channel(rows, row_offsets),
        float(ticks_per_bin), int(first_bin), bins, flat, counts)
    return TttrCounts(int(counted), int(outside), int(saturated), counts, int(syncs))
