"""Stack storage: file size, write time, gating time and read-all time of each codec.

The demo's stack (``shadowcarve synth`` defaults: mannequin, 10 x 6 spots, 80 x 55
detectors, ~900 bins of 8 ps, uint16 Poisson counts; ``--quick``: 5 x 3 spots, 40 x 28
detectors) is synthesised once as an uncompressed ``.npz`` and written again as

- ``.npz``: uncompressed (memory-mapped on read) and deflate (``savez_compressed``-like,
  loaded whole on read);
- ``.h5`` with each codec of ``shadowcarve.io.COMPRESSIONS`` in the default chunks
  ``(1, S, 128 bins)``, and the default codec in other chunk widths (whole transients
  ``(1, S, T)``, as before, and 64 bins).

For each: size (MiB), write time (``write_stack`` from the memory-mapped source), gating
time (``shadowcarve.gating.gate_stack`` on the stack as read), read-all time (every
measurement into memory) and ``gate_reads_s``: reading just what gating reads (each
measurement's gate range, twice: its two passes), the part of gating that the codec
changes. Gating is timed against the uncompressed ``.npz`` in the same
round, alternately, ``repeats`` times: ``gate_ratio`` is the best time over the best
uncompressed time, wall clock and CPU time (``time.process_time``), the latter steadier
on a shared machine. The gating kernels run in ``threads`` numba threads (default 1:
decompression is one thread too, and on a loaded machine the CPU time of parallel
kernels counts their waiting). All files are in the page cache (the timings are of
decoding, not of the disk).

Usage: python benchmarks/bench_stack.py [--quick] [--repeats N] [--keep DIR]
   or: python benchmarks/run.py --only stack [--quick]
"""

import argparse
import os
import shutil
import sys
import tempfile
import time
import zipfile

import numba
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common as C  # noqa: E402

from data_synth.cli import synth_from_options  # noqa: E402
from shadowcarve.gating import gate_stack  # noqa: E402
from shadowcarve.geometry import irf_sigma, path_times  # noqa: E402
from shadowcarve.io import COMPRESSIONS, DEFAULT_COMPRESSION, read_stack, write_stack  # noqa: E402
from shadowcarve.io.codecs import CHUNK_BINS  # noqa: E402

COLUMNS = ["file", "codec", "chunk_bins", "size_mib", "ratio", "write_s", "gate_s",
           "gate_ratio", "gate_cpu_ratio", "gate_reads_s", "read_all_s"]


def _variants(n_bins):
    """(label, extension, compression, chunk_bins) of every stored form."""
    rows = [("npz", ".npz", "none", None), ("npz", ".npz", "deflate", None)]
    rows += [("h5", ".h5", name, CHUNK_BINS) for name in COMPRESSIONS]
    rows += [("h5", ".h5", DEFAULT_COMPRESSION, bins) for bins in (n_bins, 64)]
    return rows


def _deflated_copy(src, dst):
    """``src`` (.npz) with every member deflated, as ``numpy.savez_compressed`` writes."""
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w", zipfile.ZIP_DEFLATED,
                                                      allowZip64=True) as zout:
        for info in zin.infolist():
            with zin.open(info) as fin, zout.open(info.filename, "w",
                                                  force_zip64=True) as fout:
                shutil.copyfileobj(fin, fout, 1 << 22)


def _write(source, path, codec, chunk_bins):
    t = time.perf_counter()
    if codec == "deflate":
        _deflated_copy(source.source, path)
    else:
        write_stack(source, path, compression=codec,
                    **({} if chunk_bins is None else {"chunk_bins": chunk_bins}))
    return time.perf_counter() - t


def _timed_gate(path):
    """(wall, cpu) seconds of reading ``path`` and gating it."""
    w, c = time.perf_counter(), time.process_time()
    with read_stack(path) as stack:
        gate_stack(stack)
    return time.perf_counter() - w, time.process_time() - c


def _read_all(path):
    t = time.perf_counter()
    with read_stack(path) as stack:
        total = sum(int(np.asarray(stack.measurement(k)).sum(dtype=np.int64))
                    for k in range(stack.n_measurements))
    return time.perf_counter() - t, total


def _gate_ranges(stack, gate_sigmas=3.0):
    """Per measurement, the bins gating reads: the union of its rays' 3-sigma gates."""
    times, sigma = path_times(stack.geometry), irf_sigma(stack.irf_fwhm)
    out = []
    for k in range(stack.n_measurements):
        taus = times[stack.spots_on(k)]
        lo = int(np.floor((taus.min() - gate_sigmas * sigma - stack.t0) / stack.bin_width))
        hi = int(np.floor((taus.max() + gate_sigmas * sigma - stack.t0) / stack.bin_width))
        out.append((max(lo, 0), min(hi + 1, stack.n_bins)))
    return out


def _gate_reads(path, ranges, repeats):
    """Best time of reading what gating reads (each range twice: its two passes)."""
    best = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        with read_stack(path) as stack:
            for _ in range(2):
                for k, (lo, hi) in enumerate(ranges):
                    np.asarray(stack.transients[k, :, lo:hi]).sum(dtype=np.int64)
        best = min(best, time.perf_counter() - t)
    return best


def _measure(base_path, path, repeats):
    """Best (wall, cpu) gating of ``path`` and of the baseline, alternating."""
    best = {"base": [np.inf, np.inf], "this": [np.inf, np.inf]}
    for _ in range(repeats):
        for key, p in (("base", base_path), ("this", path)):
            w, c = _timed_gate(p)
            best[key] = [min(best[key][0], w), min(best[key][1], c)]
    return best["base"], best["this"]


def _source_options(quick):
    return dict(laser_grid=(5, 3), detector_grid=(40, 28)) if quick else {}


def run(quick=False, scheduler="sync", out=None, scene="mannequin", progress=False,
        repeats=None, keep=None, threads=1):
    """Measure every variant; return the JSON payload (rows, source sizes)."""
    del scheduler, out  # one process, serial timings: nothing to schedule
    repeats = repeats or (2 if quick else 3)
    threads_before = numba.get_num_threads()
    numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
    try:
        return _run(quick, scene, progress, repeats, keep, numba.get_num_threads())
    finally:
        numba.set_num_threads(threads_before)


def _run(quick, scene, progress, repeats, keep, threads):
    folder = keep or tempfile.mkdtemp(prefix="bench_stack_")
    os.makedirs(folder, exist_ok=True)
    try:
        base = os.path.join(folder, "source.npz")
        info = synth_from_options(base, progress=progress, scene=scene,
                                  **_source_options(quick))
        with read_stack(base) as src:
            K, S, T = src.transients.shape
            dtype = str(src.transients.dtype)
            _timed_gate(base)  # compile / warm the kernels and the page cache
            raw = os.path.getsize(base)
            rows, checksum = [], _read_all(base)[1]
            ranges = _gate_ranges(src)
            for i, (kind, ext, codec, bins) in enumerate(_variants(T)):
                path = base if codec == "none" and kind == "npz" else \
                    os.path.join(folder, f"v{i}_{codec}_{bins}{ext}")
                write_s = 0.0 if path == base else _write(src, path, codec, bins)
                (bw, bc), (gw, gc) = _measure(base, path, repeats)
                read_s, total = _read_all(path)
                reads_s = _gate_reads(path, ranges, repeats)
                if total != checksum:
                    raise SystemExit(f"{path}: counts differ from the source")
                size = os.path.getsize(path)
                rows.append(C.rounded({
                    "file": kind, "codec": codec, "chunk_bins": bins or "",
                    "size_mib": size / 2**20, "ratio": raw / size, "write_s": write_s,
                    "gate_s": gw, "gate_ratio": gw / bw, "gate_cpu_ratio": gc / bc,
                    "gate_reads_s": reads_s, "read_all_s": read_s, "base_gate_s": bw}, 3))
                print(f"  {kind} {codec} {bins or ''}: {rows[-1]['size_mib']} MiB, gate "
                      f"{gw:.2f} s ({gw / bw:.2f}x wall, {gc / bc:.2f}x cpu)", flush=True)
                if path != base and keep is None:
                    os.unlink(path)
    finally:
        if keep is None:
            shutil.rmtree(folder, ignore_errors=True)
    print(f"\nstack K x S x T = {K} x {S} x {T} {dtype}; gate_ratio: best of {repeats} "
          f"against the uncompressed .npz timed alternately; {threads} numba thread(s)")
    C.table(rows, COLUMNS)
    return {"rows": rows, "K": K, "S": S, "T": T, "dtype": dtype, "repeats": repeats,
            "default_compression": DEFAULT_COMPRESSION, "chunk_bins": CHUNK_BINS,
            "lit_fraction": info["lit_fraction"], "numba_threads": threads}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a small stack")
    ap.add_argument("--repeats", type=int, default=None,
                    help="gating runs per variant (default 3, quick 2)")
    ap.add_argument("--keep", metavar="DIR", help="keep the files in DIR")
    ap.add_argument("--threads", type=int, default=1,
                    help="numba threads of the gating kernels (default 1)")
    args = ap.parse_args()
    C.warm_up()
    load_before = C.load_average()
    payload = run(quick=args.quick, repeats=args.repeats, keep=args.keep,
                  threads=args.threads)
    payload.update(load_before=load_before, load_after=C.load_average(),
                   command=" ".join(["python", "benchmarks/bench_stack.py"] + sys.argv[1:]))
    print("wrote", C.write_json("stack" + ("_quick" if args.quick else ""), payload))


if __name__ == "__main__":
    main()
