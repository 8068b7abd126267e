"""``shadowcarve import``: PicoQuant files -> a stack, against reading that stack.

The demo-scale capture (``TwoWallSetup(laser_grid=(10, 6), detector_grid=(80, 55))``,
the mannequin, 1000 photons per segment, dark 0.002; ``--quick``: 5 x 3 spots, 40 x 28
detectors) is synthesised as an ``.h5`` stack (LZ4, as ``shadowcarve synth`` writes it)
and written as one T3 image-mode ``.ptu`` file per measurement with ptufile's own writer
(``data_synth.ptu.write_ptu_capture``: 50 MHz sync, 8 ps bins) plus its setup file, the
detector grid given by three corners as a lab surveys it; a second setup lists every
detector point instead (4400 coordinates of YAML to parse).

Timed, best of ``repeats`` (5) each, alternately, files in the page cache, wall clock and
CPU time (``time.process_time``: both threads of the import, both numba threads of
gating; steadier than the wall clock on a shared machine):

- ``import``: ``shadowcarve.io.capture.import_capture`` (what ``shadowcarve import``
  calls) writing a new ``.h5`` stack (LZ4), the setup with the grid's corners (the
  previous repetition's output is removed before the clock starts);
- ``import over an existing stack``: the same onto the stack the last one wrote (the
  atomic replacement of a file costs more: ext4 allocates and starts writing the new
  file's blocks when a rename replaces one);
- ``import, every point listed``: the setup that lists every point (to a new file);
- ``read``: ``read_any`` of the synthesised ``.h5`` and every measurement read into
  memory (``stack.measurement(k)``): what any use of the stack must pay at least once;
- ``gate``: ``read_any`` and the gating pass (``gate_stack``), the first step of every
  reconstruction;
- ``ptufile``: ``ptufile.PtuFile.decode_image`` of every file, for reference (one run).

The imported stack is checked to hold the synthesised counts exactly.

Usage: python benchmarks/bench_import.py [--quick] [--repeats N]
   or: python benchmarks/run.py --only import [--quick]
"""

import argparse
import os
import shutil
import sys
import tempfile
import time

import numba
import numpy as np
import yaml

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common as C  # noqa: E402

from data_synth import TwoWallSetup, synthesize  # noqa: E402
from data_synth.ptu import capture_setup, write_ptu_capture  # noqa: E402
from shadowcarve.gating import gate_stack  # noqa: E402
from shadowcarve.io import read_any  # noqa: E402
from shadowcarve.io.capture import decoder_threads, import_capture  # noqa: E402

COLUMNS = ["what", "seconds", "ratio_to_read", "ratio_to_gate", "cpu_s", "cpu_ratio_to_read",
           "cpu_ratio_to_gate"]


def _read(path):
    with read_any(path) as stack:
        return sum(int(np.asarray(stack.measurement(k)).sum(dtype=np.int64))
                   for k in range(stack.n_measurements))


def _gate(path):
    with read_any(path) as stack:
        gate_stack(stack)


def _same_counts(a, b):
    with read_any(a) as x, read_any(b) as y:
        return (x.transients.shape == y.transients.shape and x.t0 == y.t0 and all(
            np.array_equal(x.measurement(k), y.measurement(k))
            for k in range(x.n_measurements)))


def _ptufile_decode(folder, n_bins):
    import ptufile
    t = time.perf_counter()
    for name in sorted(os.listdir(folder)):
        if name.endswith(".ptu"):
            with ptufile.PtuFile(os.path.join(folder, name)) as f:
                f.decode_image(channel=0, frame=-1, dtime=n_bins)
    return time.perf_counter() - t


def _capture(folder, quick, scene, progress):
    grids = dict(laser_grid=(5, 3), detector_grid=(40, 28)) if quick else \
        dict(laser_grid=(10, 6), detector_grid=(80, 55))
    geometry = TwoWallSetup(**grids).geometry()
    stack_path = os.path.join(folder, "scene.h5")
    info = synthesize(C.scene_mesh(scene, geometry, 0.6), geometry, stack_path,
                      photons=1000.0, dark=0.002, progress=progress, compression="lz4",
                      write_ground_truth=False)
    with read_any(stack_path) as stack:
        t = time.perf_counter()
        setup = write_ptu_capture(stack, folder, progress=progress, corners=True)
        write_s = time.perf_counter() - t
        shape = stack.transients.shape
        listed = os.path.join(folder, "listed.yaml")
        with open(listed, "w") as fh:
            files = [m["file"] for m in _setup_of(setup)["measurements"]]
            yaml.safe_dump(capture_setup(stack, files), fh, sort_keys=False)
    return stack_path, (setup, listed), write_s, shape, info


def _setup_of(path):
    with open(path) as fh:
        return yaml.safe_load(fh)


def run(quick=False, scheduler="sync", out=None, scene="mannequin", progress=False,
        repeats=None):
    """Time the import against reading; return the JSON payload."""
    del scheduler, out  # one process, serial timings
    repeats = repeats or (2 if quick else 5)
    folder = tempfile.mkdtemp(prefix="bench_import_")
    try:
        stack_path, (setup, listed), write_s, (K, S, T), info = _capture(folder, quick,
                                                                          scene, progress)
        ptu_bytes = sum(os.path.getsize(os.path.join(folder, n)) for n in os.listdir(folder)
                        if n.endswith(".ptu"))
        out_path = os.path.join(folder, "imported.h5")
        photons = import_capture(setup, out_path).photons        # warm kernels and cache
        for path in (setup, listed):
            import_capture(path, out_path)
            if not _same_counts(stack_path, out_path):
                raise SystemExit("the imported stack differs from the synthesised one")
        _gate(stack_path)
        new_path = os.path.join(folder, "new.h5")
        runs = {"import": lambda: import_capture(setup, new_path),
                "read": lambda: _read(stack_path), "gate": lambda: _gate(stack_path),
                "import over an existing stack": lambda: import_capture(setup, out_path),
                "import, every point listed": lambda: import_capture(listed, new_path)}
        best = {name: np.inf for name in runs}
        cpu = dict(best)
        for _ in range(repeats):
            for name, fn in runs.items():
                if os.path.exists(new_path):
                    os.remove(new_path)
                t, c = time.perf_counter(), time.process_time()
                fn()
                best[name] = min(best[name], time.perf_counter() - t)
                cpu[name] = min(cpu[name], time.process_time() - c)
        c = time.process_time()
        best["ptufile decode_image (reference)"] = _ptufile_decode(folder, T)
        cpu["ptufile decode_image (reference)"] = time.process_time() - c
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    rows = [C.rounded({"what": name, "seconds": s, "ratio_to_read": s / best["read"],
                       "ratio_to_gate": s / best["gate"], "cpu_s": cpu[name],
                       "cpu_ratio_to_read": cpu[name] / cpu["read"],
                       "cpu_ratio_to_gate": cpu[name] / cpu["gate"]}, 3)
            for name, s in best.items()]
    print(f"\ncapture K x S x T = {K} x {S} x {T}: {K} .ptu files, {ptu_bytes / 2**20:.0f} "
          f"MiB, {photons} photons (lit fraction {info['lit_fraction']:.3f}); written in "
          f"{write_s:.1f} s by ptufile.imwrite; best of {repeats}, timed alternately")
    C.table(rows, COLUMNS)
    return {"rows": rows, "K": K, "S": S, "T": T, "ptu_mib": ptu_bytes / 2**20,
            "photons": photons, "repeats": repeats, "ptu_write_s": write_s,
            "import_over_read": best["import"] / best["read"],
            "import_over_gate": best["import"] / best["gate"], "target": 2.0,
            "decoder_threads": decoder_threads(), "numba_threads": numba.get_num_threads()}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a small capture")
    ap.add_argument("--repeats", type=int, default=None, help="runs of each (default 5)")
    args = ap.parse_args()
    payload = run(quick=args.quick, repeats=args.repeats)
    print("wrote", C.write_json("import" + ("_quick" if args.quick else ""), payload))


if __name__ == "__main__":
    main()
