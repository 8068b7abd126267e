"""Kernels of :mod:`shadowcarve.tttr`: PicoQuant TTTR records -> TCSPC histograms.

Each record is one little-endian 32-bit word; the bit layouts are PicoQuant's ("TTTR
Record Format", PicoQuant-Time-Tagged-File-Format-Demos ``doc/apx_tttrrecords.html``):

- PicoHarp T3: channel 4 | dtime 12 | nsync 16 (from the most significant bit); channel
  15 is special: dtime 0 an overflow of 65536 syncs, else marker bits in dtime;
- HydraHarp, TimeHarp 260, MultiHarp T3: special 1 | channel 6 | dtime 15 | nsync 10;
  special with channel 63 an overflow of 1024 syncs (HydraHarp V1: always one; later
  types: ``nsync`` of them, 0 meaning one), special with channel 1-15 marker bits;
- PicoHarp T2: channel 4 | timetag 28; channel 15 special (lower 4 bits 0: an overflow
  of 210698240 ticks, else marker bits); channel 0 is the sync input;
- HydraHarp, TimeHarp 260, MultiHarp T2: special 1 | channel 6 | timetag 25; special
  with channel 63 an overflow of 33552000 ticks (V1: one) or 33554432 ticks times
  ``timetag`` (later types, 0 meaning one), channel 0 a sync, 1-15 marker bits.

Photon channels are returned zero-based (PicoHarp channel codes 1-4 are 0-3, as ptufile
numbers them). Nothing here checks its inputs.
"""

import numba
import numpy as np

from ..tttr import HT2V1, HT3, HT3V1, INVALID, MARKER, OVERFLOW, PHOTON, PT2, PT3, SYNC


@numba.njit(cache=True, inline="always")
def decode(rec, family):
    """``(kind, channel, time, dtime, marker, overflow)`` of one record; ``time`` is
    nsync (T3) or the timetag (T2), ``overflow`` what to add to the running counter."""
    rec = np.uint32(rec)
    if family == PT3:
        code = (rec >> 28) & 0xF
        dtime = (rec >> 16) & 0xFFF
        nsync = rec & 0xFFFF
        if code == 0xF:
            if dtime == 0:
                return OVERFLOW, 0, 0, 0, 0, 65536
            return MARKER, 0, nsync, 0, dtime, 0
        if 1 <= code <= 4:
            return PHOTON, code - 1, nsync, dtime, 0, 0
        return INVALID, 0, 0, 0, 0, 0
    if family == HT3V1 or family == HT3:
        special = rec >> 31
        code = (rec >> 25) & 0x3F
        dtime = (rec >> 10) & 0x7FFF
        nsync = rec & 0x3FF
        if special == 0:
            return PHOTON, code, nsync, dtime, 0, 0
        if code == 0x3F:
            n = 1 if (family == HT3V1 or nsync == 0) else nsync
            return OVERFLOW, 0, 0, 0, 0, 1024 * n
        if 1 <= code <= 15:
            return MARKER, 0, nsync, 0, code, 0
        return INVALID, 0, 0, 0, 0, 0
    if family == PT2:
        code = (rec >> 28) & 0xF
        tag = rec & 0xFFFFFFF
        if code == 0xF:
            if (tag & 0xF) == 0:
                return OVERFLOW, 0, 0, 0, 0, 210698240
            return MARKER, 0, tag, 0, tag & 0xF, 0
        if code == 0:
            return SYNC, 0, tag, 0, 0, 0
        if code <= 4:
            return PHOTON, code - 1, tag, 0, 0, 0
        return INVALID, 0, 0, 0, 0, 0
    # HT2V1, HT2
    special = rec >> 31
    code = (rec >> 25) & 0x3F
    tag = rec & 0x1FFFFFF
    if special == 0:
        return PHOTON, code, tag, 0, 0, 0
    if code == 0x3F:
        if family == HT2V1:
            return OVERFLOW, 0, 0, 0, 0, 33552000
        return OVERFLOW, 0, 0, 0, 0, 33554432 * (1 if tag == 0 else tag)
    if code == 0:
        return SYNC, 0, tag, 0, 0, 0
    if code <= 15:
        return MARKER, 0, tag, 0, code, 0
    return INVALID, 0, 0, 0, 0, 0


@numba.njit(cache=True, inline="always")
def add_photon(flat, at, top):
    """Add one photon to ``flat[at]`` unless that bin holds ``top``; whether added."""
    if flat[at] == top:
        return False
    flat[at] += 1
    return True


@numba.njit(cache=True, nogil=True)
def t3_image(records, family, channel, pixel_time, line_start, line_stop, frame_bit,
             use_frame, offset_of_pixel, offset_of_dtime, flat, frames_seen):
    """Add the photons of ``channel`` in the frames where ``use_frame`` is True to the
    histograms in ``flat`` (1-D): a photon at ``s`` syncs after the start of line ``y``
    falls in pixel ``x = s // pixel_time`` (``0 <= x < nx``) and goes to element
    ``offset_of_pixel[y, x] + offset_of_dtime[dtime]`` (``offset_of_dtime`` -1: outside
    the bins). A line is open from its start
    marker to the next line-stop, frame or line-start marker; a photon timed before the
    marker of its line is not counted (markers are coarser than photons). Photons are in
    time order among themselves. Line starts of frame ``f`` are counted into
    ``frames_seen[f, 0]`` and the index of its first record (its first line-start
    marker) is ``frames_seen[f, 1]`` (while ``f`` is below its size). Only differences
    of times within a line matter, so a slice of the records that starts at a frame's
    first record decodes that frame alone.

    Returns ``(counted, outside, saturated, others, frames)``: photons added, photons of
    the channel in open lines whose delay falls outside the bins, additions that would
    have overflowed ``flat``'s dtype (not made), photons of other channels, and the
    frames seen.
    """
    ny, nx = offset_of_pixel.shape
    n = records.shape[0]
    top = flat.dtype.type(np.iinfo(flat.dtype).max)
    step, one, nxu = np.uint64(pixel_time), np.uint64(1), np.uint64(nx)
    line_bits = line_start | line_stop | frame_bit
    ovf = np.uint64(0)
    frame, line = -1, -1
    counted, outside, saturated, others = 0, 0, 0, 0
    # unsigned indices of records and flat: no negative-index wraparound in the hot loop
    # (an eighth of its time)
    n, i, next_ = np.uint64(n), np.uint64(0), np.uint64(1)
    while i < n:                                   # between lines: markers, overflows
        kind, ch, nsync, _, marker, inc = decode(records[i], family)
        i += next_
        if kind == PHOTON:
            others += ch != channel
        elif kind == OVERFLOW:
            ovf += np.uint64(inc)
        elif kind == MARKER:
            if marker & frame_bit:
                line = -1
            if not marker & line_start:
                continue
            line += 1
            if line == 0:
                frame += 1
                if frame < frames_seen.shape[0]:
                    frames_seen[frame, 1] = np.int64(i) - 1
            if frame < frames_seen.shape[0]:
                frames_seen[frame, 0] += 1
            if not (frame < use_frame.shape[0] and use_frame[frame] and line < ny):
                continue
            start = ovf + np.uint64(nsync)
            edge, x = start + step, np.uint64(0)        # end of pixel x
            pixels = offset_of_pixel[line]
            base = np.uint64(pixels[0])                  # flat index of (x, bin 0)
            while i < n:                           # in a line: its photons
                kind, ch, nsync, dtime, marker, inc = decode(records[i], family)
                if kind == MARKER and marker & line_bits:
                    break                          # the outer loop takes it
                i += next_
                if kind == OVERFLOW:
                    ovf += np.uint64(inc)
                    continue
                if kind != PHOTON:
                    continue
                if ch != channel:
                    others += 1
                    continue
                t = ovf + np.uint64(nsync)
                if t < start:                      # timed before its line's marker
                    continue
                if t >= edge:                      # photons come in time order
                    while t >= edge and x < nxu:
                        x += one
                        edge += step
                    if x >= nxu:
                        continue
                    base = np.uint64(pixels[int(x)])
                b = offset_of_dtime[dtime]
                if b < 0:
                    outside += 1
                else:
                    at = base + np.uint64(b)
                    if flat[at] == top:
                        saturated += 1
                    else:
                        flat[at] += 1
                        counted += 1
    return counted, outside, saturated, others, frame + 1


@numba.njit(cache=True, nogil=True)
def t3_point(records, family, offset_of_channel, offset_of_dtime, flat, channel_counts):
    """Add T3 photons to the histograms in ``flat`` (1-D): channel ``c`` goes to element
    ``offset_of_channel[c] + offset_of_dtime[dtime]`` (-1 in either: not kept, outside
    the bins); photons of every channel are counted into ``channel_counts`` (64,).

    Returns ``(counted, outside, saturated)`` as :func:`t3_image`.
    """
    top = flat.dtype.type(np.iinfo(flat.dtype).max)
    counted, outside, saturated = 0, 0, 0
    for i in range(records.shape[0]):
        kind, ch, _, dtime, _, _ = decode(records[i], family)
        if kind != PHOTON:
            continue
        channel_counts[ch] += 1
        if offset_of_channel[ch] < 0:
            continue
        b = offset_of_dtime[dtime]
        if b < 0:
            outside += 1
            continue
        if add_photon(flat, offset_of_channel[ch] + b, top):
            counted += 1
        else:
            saturated += 1
    return counted, outside, saturated


@numba.njit(cache=True, nogil=True)
def t2_point(records, family, offset_of_channel, ticks_per_bin, first_bin,
             offset_of_bin, flat, channel_counts):
    """Histogram T2 photons by their delay after the latest sync: a photon ``d`` ticks
    after it is in bin ``b = floor(d / ticks_per_bin) - first_bin`` (kept where ``0 <= b
    < offset_of_bin.size``) and goes to element ``offset_of_channel[c] +
    offset_of_bin[b]`` of ``flat`` (1-D) for its channel ``c`` (-1: not kept); photons
    before the first sync are not counted. Photons per channel are added to
    ``channel_counts`` (64,).

    Returns ``(counted, outside, saturated, syncs)``.
    """
    n_bins = offset_of_bin.shape[0]
    top = flat.dtype.type(np.iinfo(flat.dtype).max)
    ovf = np.uint64(0)
    last = np.uint64(0)
    syncs, counted, outside, saturated = 0, 0, 0, 0
    for i in range(records.shape[0]):
        kind, ch, tag, _, _, inc = decode(records[i], family)
        if kind == OVERFLOW:
            ovf += np.uint64(inc)
        elif kind == SYNC:
            last = ovf + np.uint64(tag)
            syncs += 1
        elif kind == PHOTON:
            channel_counts[ch] += 1
            if syncs == 0 or offset_of_channel[ch] < 0:
                continue
            delay = ovf + np.uint64(tag) - last
            b = int(np.floor(delay / ticks_per_bin)) - first_bin
            if b < 0 or b >= n_bins:
                outside += 1
                continue
            if add_photon(flat, offset_of_channel[ch] + offset_of_bin[b], top):
                counted += 1
            else:
                saturated += 1
    return counted, outside, saturated, syncs
