"""``shadowcarve import``: a setup file and its PicoQuant files -> a transient stack.

:func:`import_capture` reads the setup (:mod:`.setupfile`), the headers of every file
(:mod:`.ptu`), plans the stack (the measurements and their spot patterns, the time
axis, the channel), refuses anything that does not fit before writing, then decodes the
measurements, one per core (at least two) at once in threads, each compressed there
(:meth:`~shadowcarve.io.StackWriter.prepare`) while the main thread writes the one
before into the atomic :class:`~shadowcarve.io.StackWriter`.

Times: raw delay bin 0 of the files starts at their TCSPC ``offset``; the stack's bin
``j`` covers the TCSPC delays ``[offset + (first + j) bw, offset + (first + j + 1) bw)``,
so ``t0 = offset + first bw - sync_delay`` in total path time (``first``: the first bin
the setup's ``window`` keeps). The mapping of every field is in ``docs/capture.md``.
"""

import json
import math
import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..geometry import MAX_BINS
from ..memory import check_allocation
from .codecs import DEFAULT_COMPRESSION
from .ptu import open_tcspc, read_curve, read_records
from .setupfile import SETUP_KEYS, CaptureSetup, check_seconds, read_setup
from .stackfile import StackWriter, stack_format_of

__all__ = ["import_capture", "plan_import", "ImportPlan", "ImportSummary", "DTYPES",
           "decoder_threads"]

#: stored dtypes of the counts an import writes
DTYPES = ("uint16", "uint32")
#: the most measurements decoded (and their chunks compressed) at once, in threads (the
#: kernels and the codec release the GIL) while the main thread writes: one per core the
#: process may use, at least 2, at most this
DECODERS = 8


#: records at the start of the first file whose photons choose the SPAD's channel where
#: the setup names none (every photon of every file is then checked to be in it)
CHANNEL_SCAN = 1 << 20


def decoder_threads():
    """Measurements :func:`import_capture` decodes at once on this machine."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:                        # not on Linux
        cores = os.cpu_count() or 1
    return max(2, min(DECODERS, cores))


@dataclass(frozen=True)
class ImportPlan:
    """What an import will write, decided from the setup and the files' headers.

    Attributes
    ----------
    setup : CaptureSetup
    files : dict of str -> TcspcFile
        Every instrument file by path.
    kind : {'image', 'point', 'histogram'}
    patterns : (K, L) uint8
    sources : tuple
        Per measurement: image, ``(path, frame or 'sum')``; point and histogram, a tuple
        of ``(path, {channel or curve: detector})``.
    bin_width, t0 : float
        Seconds.
    n_bins : int
    factor : int
        Raw bins per stack bin (T3 and ``.phu``), 1 for T2.
    first_bin : int
        First stack-width bin kept (the window).
    channel : int or None
        The SPAD's channel (``.ptu``) or curve (``.phu``) where one is meant.
    channel_given : bool
        Whether the setup named it (else every file is checked to have no photons in
        another channel).
    """

    setup: CaptureSetup
    files: dict
    kind: str
    patterns: np.ndarray
    sources: tuple
    bin_width: float
    t0: float
    n_bins: int
    factor: int
    first_bin: int
    channel: int = None
    channel_given: bool = False


@dataclass(frozen=True)
class ImportSummary:
    """What :func:`import_capture` wrote.

    Attributes
    ----------
    path : str
    plan : ImportPlan
    photons : int
        Photons written.
    outside : int
        Photons of the SPAD's channel outside the stack's bins (before the window or
        after the sync period).
    dropped_frames : int
        Incomplete image frames left out (fewer lines than the image has).
    seconds : float
    """

    path: str
    plan: ImportPlan
    photons: int
    outside: int
    dropped_frames: int
    seconds: float

    def lines(self):
        """A short description for the command line."""
        p = self.plan
        K, L = p.patterns.shape
        lines = [f"wrote {self.path}: K = {K} measurements, L = {L} spots, S = "
                 f"{p.setup.geometry.n_detectors} detectors, T = {p.n_bins} bins of "
                 f"{p.bin_width * 1e12:g} ps from t0 = {p.t0 * 1e9:.4f} ns; "
                 f"{self.photons} photons from {len(p.files)} {p.kind} file(s) in "
                 f"{self.seconds:.1f} s"]
        if self.outside:
            lines.append(f"note: {self.outside} photons fell outside the stack's bins "
                         f"(before the window or after the sync period)")
        if self.dropped_frames:
            lines.append(f"note: {self.dropped_frames} incomplete image frame(s) left out")
        return lines


# ---------------------------------------------------------------------------------------
# planning

def _kind_of(files, setup):
    kinds = {f.kind for f in files.values()}
    if len(kinds) > 1:
        raise InputError("measurements", f"files of several kinds ({', '.join(sorted(kinds))}"
                         f"); one capture is all image scans or all point measurements")
    kind = kinds.pop()
    first = next(iter(files.values()))
    for f in files.values():
        for name in ("resolution", "offset", "raw_bins", "sync_period"):
            a, b = getattr(f, name), getattr(first, name)
            if not math.isclose(a, b, rel_tol=1e-9, abs_tol=0.0):
                raise InputError("measurements", f"'{f.path}': {name} {a!r} differs from "
                                 f"'{first.path}' ({b!r}); every file of a capture needs "
                                 f"the same TCSPC settings")
        if (f.record_type and f.record_type.mode) != (first.record_type and
                                                      first.record_type.mode):
            raise InputError("measurements", f"'{f.path}': T2 and T3 files mixed")
    if kind == "image" and setup.geometry.detector_grid is None:
        raise InputError("detector_points", "image files need the detector points as a grid "
                                            "{shape, corner_00, corner_10, corner_01}")
    if kind == "image":
        nu, nv = setup.geometry.detector_grid
        want = (nv, nu) if setup.image_x == "u" else (nu, nv)
        for f in files.values():
            if f.image != want:
                raise InputError("detector_points.shape", f"'{f.path}' holds images of "
                                 f"{f.image[0]} lines x {f.image[1]} pixels; the detector "
                                 f"grid {nu} x {nv} with image_x {setup.image_x} needs "
                                 f"{want[0]} x {want[1]}")
    return kind


def _time_axis(setup, first, kind, bin_width):
    """``(bin_width, factor, total bins, t0 of bin 0)`` before the window."""
    res = first.resolution
    bw = setup.bin_width if bin_width is None else check_seconds(bin_width, "bin_width",
                                                                 "bin_width")
    key = "bin_width" if bin_width is not None else f"{_name(setup)}: bin_width"
    if bw is None:
        bw = res
    if kind == "point" and first.record_type.mode == "T2":
        if bw < res * (1 - 1e-9):
            raise InputError(key, f"expected at least the time-tag resolution "
                                  f"{res * 1e12:g} ps, found {bw * 1e12:g} ps")
        bins = first.sync_period / bw
        if not bins <= MAX_BINS:
            raise InputError("measurements", f"'{first.path}': a sync period of "
                             f"{first.sync_period:g} s (TTResult_SyncRate) is {bins:.3g} "
                             f"bins of {bw:g} s, more than {MAX_BINS}")
        return bw, 1, int(math.ceil(bins - 1e-9)), 0.0
    factor = int(round(bw / res))
    if factor < 1 or abs(factor * res - bw) > 1e-6 * bw:
        raise InputError(key, f"expected a whole multiple of the files' resolution "
                              f"{res * 1e12:g} ps ({res * 1e12:g}, {2 * res * 1e12:g}, ... "
                              f"ps), found {bw * 1e12:g} ps")
    return factor * res, factor, int(math.ceil(first.raw_bins / factor)), first.offset


def _window(setup, bw, n_bins, t0):
    """``(first bin, bins)`` the window keeps (all without one)."""
    if setup.window is None:
        return 0, n_bins
    lo = max(0, int(math.floor((setup.window[0] - t0) / bw + 1e-9)))
    hi = min(n_bins, int(math.ceil((setup.window[1] - t0) / bw - 1e-9)))
    if hi <= lo:
        raise InputError("window", f"[{setup.window[0]:g}, "
                         f"{setup.window[1]:g}] s holds none of the files' bins (they "
                         f"cover {t0:.6g} - {t0 + n_bins * bw:.6g} s of path time)")
    return lo, hi - lo


def _name(setup):
    return os.path.basename(setup.path) if setup.path else "setup"


def _frames_of(tcspc, key):
    """``(first, end)`` records of every complete frame of an image file (one pass)."""
    from ..tttr import scan_t3
    scan = scan_t3(read_records(tcspc, key, mmap=True), tcspc.record_type, tcspc.markers)
    ends = np.append(scan.frame_records[1:], tcspc.n_records)
    complete = scan.lines_per_frame >= tcspc.image[0]
    return [(int(a), int(b)) for a, b in zip(scan.frame_records[complete], ends[complete])]


def _image_sources(setup, files):
    """Per measurement ``(path, frame, key)`` (frame: ``'sum'`` or a frame's record
    range) and its spots (None: default), for image files."""
    sources, spots = [], []
    for e in setup.measurements:
        if e.detector is not None:
            raise InputError(f"{e.key}.detector", "applies to point measurements; an image "
                                                  "file covers every detector point")
        if e.frame == "sum":
            sources.append((e.path, "sum", e.key))
            spots.append(e.spots)
            continue
        frames = _frames_of(files[e.path], f"{e.key}.file")
        if e.frame != "each":
            if e.frame >= len(frames):
                raise InputError(f"{e.key}.frame", f"frame {e.frame} of '{e.path}' is not "
                                 f"there (the file has {len(frames)} complete frames, "
                                 f"0-based)")
            sources.append((e.path, frames[e.frame], e.key))
            spots.append(e.spots)
            continue
        if e.spots is not None and len(e.spots) != len(frames):
            raise InputError(f"{e.key}.spots", f"{len(e.spots)} spot lists for the "
                                               f"{len(frames)} complete frames of '{e.path}'")
        sources += [(e.path, span, e.key) for span in frames]
        spots += list(e.spots) if e.spots is not None else [None] * len(frames)
    return sources, spots


def _point_sources(setup):
    """Per measurement (one per distinct spot pattern) its files and detector rows."""
    S = setup.geometry.n_detectors
    groups, order = {}, []
    for e in setup.measurements:
        if e.frame != "sum":
            raise InputError(f"{e.key}.frame", "applies to image files")
        det = e.detector if e.detector is not None else ({None: 0} if S == 1 else None)
        if det is None:
            raise InputError(f"{e.key}.detector", f"missing: which of the {S} detector "
                                                  f"points this file measured")
        if e.spots is None:
            raise InputError(f"{e.key}.spots", "missing: point measurements are gathered "
                                               "into measurements by their spots")
        if e.spots not in groups:
            groups[e.spots] = []
            order.append(e.spots)
        groups[e.spots].append((e.path, det, e.key))
    sources = []
    for spots in order:
        seen = {}
        for path, det, key in groups[spots]:
            for d in det.values():
                if d in seen:
                    raise InputError(f"{key}.detector", f"detector {d} of spots "
                                     f"{list(spots)} is also given by {seen[d]}")
                seen[d] = key
        missing = sorted(set(range(S)) - set(seen))
        if missing:
            raise InputError("measurements", f"spots {list(spots)}: no file for detector(s) "
                             f"{missing[:10]}{' ...' if len(missing) > 10 else ''} (every "
                             f"detector point needs a histogram in every measurement)")
        sources.append(tuple(groups[spots]))
    return sources, order


def _patterns(spot_lists, setup):
    L = setup.geometry.n_spots
    K = len(spot_lists)
    if any(s is None for s in spot_lists) and K != L:
        raise InputError("measurements", f"{K} measurements (files and frames) with default "
                         f"spots need one per spot: found {K} for {L} laser_points; give "
                         f"each its spots")
    pat = np.zeros((K, L), np.uint8)
    for k, s in enumerate(spot_lists):
        pat[k, list(s) if s is not None else [k]] = 1
    never = np.flatnonzero(pat.sum(0) == 0)
    if never.size:
        raise InputError("measurements", f"spot(s) {never[:10].tolist()} on in no "
                         f"measurement; every laser_points entry must be lit at least once")
    return pat


def _channel(setup, files, kind):
    """The SPAD's channel (curve for ``.phu``) and whether the setup named it (or every
    point entry names its channels itself)."""
    name = "curve" if kind == "histogram" else "channel"
    given = getattr(setup, name)
    if given is not None:
        return given, True
    if kind != "image" and all(e.detector is not None and None not in e.detector
                               for e in setup.measurements):
        return None, True
    first = next(iter(files.values()))
    if kind == "histogram":
        if len(first.curves) != 1:
            raise InputError("curve", f"'{first.path}' holds "
                             f"{len(first.curves)} curves; say which is the SPAD's")
        return 0, False
    from ..tttr import scan_t3, t2_point
    records = read_records(first, "measurements[0].file", mmap=True)
    for part in (records[:CHANNEL_SCAN], records):   # the whole file where the start
        if first.record_type.mode == "T2":           # holds no photon
            counts = t2_point(part, first.record_type, {}, 1.0, 0,
                              np.zeros((1, 1), np.uint8)).channel_counts
        else:
            counts = scan_t3(part, first.record_type).channel_counts
        if counts.any() or part.size == records.size:
            break
    return _only_channel(counts, first.path), False


def _only_channel(counts, path):
    active = np.flatnonzero(counts)
    if active.size > 1:
        raise InputError("channel", f"'{path}' has photons in channels "
                         f"{active.tolist()}; say which is the SPAD")
    return int(active[0]) if active.size else 0


#: parameters of the functions here (not setup keys), left as they are in errors
_PARAMS = ("bin_width", "dtype", "out", "compression")


def _named(err, setup):
    """``err`` with the setup file's name before a setup key."""
    name = _name(setup)
    root = (err.param or "").split(".")[0].split("[")[0]
    if err.param in _PARAMS or root not in SETUP_KEYS or err.param.startswith(name + ":"):
        return err
    return InputError(f"{name}: {err.param}", err.detail)


def plan_import(setup, bin_width=None):
    """Check a setup against its files' headers and decide what the stack holds.

    Parameters
    ----------
    setup : CaptureSetup or str
        A checked setup, or the path of a setup file.
    bin_width : float, optional
        Seconds; replaces the setup's ``bin_width`` (T3 and ``.phu``: a whole multiple of
        the files' resolution; T2: at least the time-tag resolution).

    Returns
    -------
    plan : ImportPlan
    """
    setup = setup if isinstance(setup, CaptureSetup) else read_setup(setup)
    try:
        return _plan(setup, bin_width)
    except InputError as err:
        raise _named(err, setup) from None


def _plan(setup, bin_width):
    files = {}
    for e in setup.measurements:
        if e.path not in files:
            files[e.path] = open_tcspc(e.path, f"{e.key}.file")
    kind = _kind_of(files, setup)
    first = next(iter(files.values()))
    bw, factor, total, t_first = _time_axis(setup, first, kind, bin_width)
    first_bin, n_bins = _window(setup, bw, total, t_first - setup.sync_delay)
    if kind == "image":
        sources, spots = _image_sources(setup, files)
    else:
        sources, spots = _point_sources(setup)
    patterns = _patterns(spots, setup)
    channel, given = _channel(setup, files, kind)
    return ImportPlan(setup=setup, files=files, kind=kind, patterns=patterns,
                      sources=tuple(sources), bin_width=bw,
                      t0=t_first + first_bin * bw - setup.sync_delay, n_bins=n_bins,
                      factor=factor, first_bin=first_bin, channel=channel,
                      channel_given=given)


# ---------------------------------------------------------------------------------------
# decoding, one measurement at a time

@dataclass(frozen=True)
class _Decoded:
    counts: object              # (S, T) counts as StackWriter.prepare made them
    photons: int
    outside: int
    dropped_frames: int


def _check_counts(plan, result, path, used):
    """InputError for saturated bins or, with a defaulted channel, photons in channels
    other than the ``used`` ones."""
    if result.saturated:
        raise InputError("dtype", f"'{path}': {result.saturated} photons in bins already "
                                  f"at the dtype's maximum; store wider counts "
                                  f"(dtype uint32)")
    if not plan.channel_given and plan.kind != "histogram":
        counts = result.channel_counts
        other = [] if counts is None else [int(c) for c in np.flatnonzero(counts)
                                           if c not in used]
        if other or result.others:
            where = f"channels {sorted({plan.channel, *other})}" if other else \
                f"{result.others} photons in channels other than {plan.channel}"
            raise InputError("channel", f"'{path}' has {where} (channel {plan.channel} "
                                        f"was the only one at the start of the first "
                                        f"file); say which is the SPAD")


def _rows_of_pixels(plan, ny, nx):
    """(ny, nx) detector index of each image pixel (line y, column x)."""
    nv = plan.setup.geometry.detector_grid[1]
    y, x = np.mgrid[0:ny, 0:nx]
    return x * nv + y if plan.setup.image_x == "u" else y * nv + x


def _decode_image(plan, source, out, offsets):
    """One image measurement: every complete frame of a file, or one frame's records."""
    from ..tttr import MAX_FRAMES, bin_table, t3_image
    path, frame, entry = source
    f = plan.files[path]
    key = f"{entry}.file"
    ny = f.image[0]
    rows = _rows_of_pixels(plan, *f.image)
    table = bin_table(f.record_type.dtime_bins, plan.factor, plan.first_bin, plan.n_bins)
    records = read_records(f, key, mmap=True)     # mapped: no copy of the file's records
    if frame == "sum":
        use = np.ones(MAX_FRAMES, bool)
    else:                                      # the frame's records: frame 0 of them
        records, use = records[frame[0]:frame[1]], np.ones(1, bool)
    args = (records, f.record_type, plan.channel, f.pixel_time, f.markers)
    result = t3_image(*args, use, rows, table, out, offsets)
    complete = result.lines_per_frame >= ny
    dropped = 0
    if frame == "sum" and not complete.all():          # incomplete frames: leave them out
        dropped = int((~complete).sum())
        out[:] = 0
        result = t3_image(*args, complete, rows, table, out, offsets)
    _check_counts(plan, result, path, {plan.channel})
    return result.counted, result.outside, dropped


def _decode_points(plan, source, out, offsets):
    from ..tttr import bin_table, t2_point, t3_point
    photons = outside = 0
    for path, detectors, entry in source:
        f = plan.files[path]
        rows = {plan.channel if ch is None else ch: det for ch, det in detectors.items()}
        records = read_records(f, f"{entry}.file", mmap=True)   # mapped: no copy
        if f.record_type.mode == "T2":
            result = t2_point(records, f.record_type, rows, plan.bin_width / f.resolution,
                              plan.first_bin, out, offsets)
        else:
            table = bin_table(f.record_type.dtime_bins, plan.factor, plan.first_bin,
                              plan.n_bins)
            result = t3_point(records, f.record_type, rows, table, out, offsets)
        _check_counts(plan, result, path, set(rows))
        photons, outside = photons + result.counted, outside + result.outside
    return photons, outside, 0


def _decode_curves(plan, source, out, offsets):
    photons = outside = 0
    top = np.iinfo(out.dtype).max
    for path, detectors, entry in source:
        f = plan.files[path]
        for curve, det in detectors.items():
            raw = read_curve(f, plan.channel if curve is None else curve, f"{entry}.file")
            n = -(-raw.size // plan.factor) * plan.factor
            binned = np.pad(raw.astype(np.uint64), (0, n - raw.size)).reshape(
                -1, plan.factor).sum(axis=1)
            kept = binned[plan.first_bin:plan.first_bin + plan.n_bins]
            if kept.size and kept.max() > top:
                raise InputError("dtype", f"'{path}': a bin holds {int(kept.max())} counts, "
                                          f"more than {out.dtype} holds; store wider "
                                          f"counts (dtype uint32)")
            out[offsets[0][det] + offsets[1][:kept.size]] = kept
            photons += int(kept.sum())
            outside += int(raw.sum(dtype=np.uint64)) - int(kept.sum())
    return photons, outside, 0


def _layout(plan, writer):
    """``(row_offsets, bin_offsets, size, chunked)`` of the counts a measurement is
    decoded into: the writer's chunks where it takes them
    (:meth:`~shadowcarve.io.StackWriter.chunk_offsets`), else ``(S, T)`` row by row."""
    chunked = writer.chunk_offsets()
    if chunked is not None:
        return (*chunked, True)
    S, T = plan.setup.geometry.n_detectors, plan.n_bins
    return np.arange(S, dtype=np.int64) * T, np.arange(T, dtype=np.int64), S * T, False


def _decode(plan, k, dtype, writer, layout):
    """Measurement ``k`` decoded into ``layout`` (:func:`_layout`) as ``writer`` prepares
    it (checked and compressed: work for this thread, not the one that writes)."""
    out = np.zeros(layout[2], dtype)
    decode = {"image": _decode_image, "point": _decode_points,
              "histogram": _decode_curves}[plan.kind]
    photons, outside, dropped = decode(plan, plan.sources[k], out, layout[:2])
    counts = out if layout[3] else out.reshape(plan.setup.geometry.n_detectors, plan.n_bins)
    return _Decoded(writer.prepare(counts), photons, outside, dropped)


def _extra(plan):
    setup = plan.setup
    info = {"setup": os.path.basename(setup.path), "kind": plan.kind,
            "files": len(plan.files), "sync_delay": setup.sync_delay,
            "resolution": next(iter(plan.files.values())).resolution,
            "channel": plan.channel}
    rtype = next(iter(plan.files.values())).record_type
    if rtype is not None:
        info["record_type"] = rtype.name
    extra = {"import_info": np.array(json.dumps(info))}
    if setup.bad_detectors is not None:
        extra["bad_detectors"] = setup.bad_detectors.astype(bool)
    return extra


def _check_output(out_path, plan):
    stack_format_of(out_path)
    real = os.path.realpath(out_path)
    for path in [plan.setup.path, *plan.files]:
        if path and os.path.realpath(path) == real:
            raise InputError("out", f"'{out_path}' is an input of the import (the setup or "
                                    f"an instrument file); refusing to overwrite it")


def import_capture(setup, out_path, bin_width=None, compression=None, dtype="uint16",
                   progress=None):
    """Build a stack from a setup file and the PicoQuant files it names.

    Parameters
    ----------
    setup : str or CaptureSetup
        A setup file (``docs/capture.md``) or one already read.
    out_path : str
        ``.npz`` or ``.h5`` / ``.hdf5``, written atomically (nothing is left on error).
    bin_width : float, optional
        Seconds; replaces the setup's (:func:`plan_import`).
    compression : str, optional
        HDF5 codec of the counts (default :data:`~shadowcarve.io.DEFAULT_COMPRESSION`
        for ``.h5``; ``.npz`` is stored uncompressed).
    dtype : {'uint16', 'uint32'}
        Stored dtype of the counts; a bin that would overflow it is an error.
    progress : bool
        Show a progress bar over measurements.

    Returns
    -------
    summary : ImportSummary
    """
    start = time.perf_counter()
    if dtype not in DTYPES:
        raise InputError("dtype", f"expected one of {', '.join(DTYPES)}, found {dtype!r}")
    plan = plan_import(setup, bin_width)
    _check_output(str(out_path), plan)
    if compression is None:
        compression = "none" if stack_format_of(out_path) == "npz" else DEFAULT_COMPRESSION
    S = plan.setup.geometry.n_detectors
    n = decoder_threads()      # the records are memory-mapped: the page cache holds them
    check_allocation("bin_width", (n + 1) * S * plan.n_bins * np.dtype(dtype).itemsize,
                     f"{n + 1} measurements of {S} x {plan.n_bins} counts")
    try:
        totals = _write(plan, out_path, dtype, compression, progress, n)
    except InputError as err:
        raise _named(err, plan.setup) from None
    return ImportSummary(str(out_path), plan, *totals, time.perf_counter() - start)


def _write(plan, out_path, dtype, compression, progress, threads):
    """Decode and write every measurement; ``(photons, outside, dropped frames)``."""
    from ..progress import progress_bar
    K = plan.patterns.shape[0]
    photons = outside = dropped = 0
    g = plan.setup
    with ThreadPoolExecutor(max_workers=threads) as pool, \
            StackWriter(out_path, g.geometry, plan.patterns, plan.n_bins, plan.bin_width,
                        plan.t0, g.irf_fwhm, dtype, extra=_extra(plan),
                        compression=compression) as writer:
        layout = _layout(plan, writer)
        pending = [pool.submit(_decode, plan, k, dtype, writer, layout)
                   for k in range(min(threads, K))]
        for k in progress_bar(range(K), desc="import", unit="meas", show=progress):
            block = pending.pop(0).result()
            if k + threads < K:                   # decode ahead while this one is written
                pending.append(pool.submit(_decode, plan, k + threads, dtype, writer,
                                           layout))
            writer.write(block.counts)
            photons += block.photons
            outside += block.outside
            dropped += block.dropped_frames
    return photons, outside, dropped
