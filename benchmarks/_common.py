"""Helpers shared by the benchmark scripts: machine description, tables, JSON output."""

import json
import os
import platform
import subprocess
import sys
import time

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")


def machine():
    """A short description of this machine."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    mem = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    return {"cpu": cpu, "cores": os.cpu_count(), "memory_gib": round(mem, 1),
            "python": platform.python_version(), "platform": platform.platform()}


def table(rows, columns):
    """Print ``rows`` (list of dicts) as a fixed-width table of ``columns``."""
    def fmt(v):
        if isinstance(v, float):
            return f"{v:.4g}"
        return str(v)
    cells = [[fmt(r.get(c, "")) for c in columns] for r in rows]
    widths = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(columns)]
    line = "  ".join(c.rjust(w) for c, w in zip(columns, widths))
    print(line)
    print("-" * len(line))
    for row in cells:
        print("  ".join(v.rjust(w) for v, w in zip(row, widths)))


def _plain(value):
    """JSON for NumPy scalars and arrays (json.dump's ``default``)."""
    if hasattr(value, "tolist"):
        return value.tolist()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def write_json(name, payload, folder=None):
    """Write ``payload`` with the machine description to ``results/NAME.json`` (or to
    ``folder/NAME.json``)."""
    folder = RESULTS if folder is None else folder
    os.makedirs(folder, exist_ok=True)
    payload = dict(payload, machine=machine(), date=time.strftime("%Y-%m-%d %H:%M:%S"))
    path = os.path.join(folder, name + ".json")
    with open(path + ".tmp", "w") as fh:
        json.dump(payload, fh, indent=2, default=_plain)
    os.replace(path + ".tmp", path)
    return path


# VmHWM, not ru_maxrss: Linux carries ru_maxrss over fork + exec, so a child started by
# a large parent would report the parent's size.
_CHILD = ("import sys\n"
          "from shadowcarve.cli import main\n"
          "rc = main(sys.argv[1:])\n"
          "hwm = open('/proc/self/status').read().split('VmHWM:')[1].split()[0]\n"
          "print('__MAXRSS__', hwm)\n"
          "sys.exit(rc)\n")


def run_cli_measured(argv):
    """Run ``shadowcarve ARGV`` in a child process.

    Returns
    -------
    wall : float
        Seconds, including interpreter start and imports.
    peak_mib : float
        Peak resident memory of that child alone (VmHWM), MiB; file pages of a
    memory-mapped stack that were read count in it.
    stdout : str
    """
    t = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", _CHILD] + list(argv), capture_output=True,
                          text=True)
    wall = time.perf_counter() - t
    if proc.returncode != 0:
        sys.stderr.write(proc.stderr)
        raise SystemExit(f"benchmark command failed: shadowcarve {' '.join(argv)}")
    lines = proc.stdout.splitlines()
    peak = [int(x.split()[1]) for x in lines if x.startswith("__MAXRSS__")][0] / 1024.0
    return wall, peak, "\n".join(x for x in lines if not x.startswith("__MAXRSS__"))


# ---------------------------------------------------------------------------------------
# helpers of the trade-off benchmarks (run.py, bench_pareto/scaling/skips/tradeoff)

def load_average():
    """(1, 5, 15)-minute load averages of this machine (os.getloadavg)."""
    return [round(x, 2) for x in os.getloadavg()]


def fit_exponent(x, y):
    """Slope of log(y) against log(x) (least squares, numpy.polyfit): y ~ x^slope."""
    import numpy as np
    x, y = np.asarray(x, float), np.asarray(y, float)
    keep = (x > 0) & (y > 0)
    if keep.sum() < 2:
        return float("nan")
    return float(np.polyfit(np.log(x[keep]), np.log(y[keep]), 1)[0])


def best_time(fn, repeats=3):
    """Smallest wall time of ``repeats`` calls of ``fn()`` and the last result."""
    best, out = float("inf"), None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def peak_traced(fn):
    """Peak of the memory NumPy and Python allocate during ``fn()`` (tracemalloc), MiB.

    Counts arrays and Python objects, not memory-mapped file pages nor numba's small
    per-thread scratch arrays.
    """
    import tracemalloc
    tracemalloc.start()
    try:
        fn()
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    return peak / 2**20


def sweep(function, tasks, scheduler="sync", progress=False):
    """:func:`shadowcarve.sweep.run_sweep` for a function of a benchmark script.

    The benchmark modules are not an installed package, so they are sent to Dask workers
    by value (cloudpickle) rather than by reference.
    """
    import cloudpickle

    from shadowcarve.sweep import run_sweep
    module = sys.modules.get(function.__module__)
    if module is not None and function.__module__ != "__main__":
        cloudpickle.register_pickle_by_value(module)
        cloudpickle.register_pickle_by_value(sys.modules[__name__])
    return run_sweep(function, tasks, scheduler=scheduler, seed=0, progress=progress)


class Tee:
    """Copy everything printed inside ``with Tee(path):`` to a text file as well."""

    def __init__(self, path):
        self.path = path

    def __enter__(self):
        os.makedirs(os.path.dirname(self.path) or ".", exist_ok=True)
        self._fh = open(self.path + ".tmp", "w")
        self._stdout = sys.stdout
        outer = self

        class _Both:
            def write(self, s):
                outer._stdout.write(s)
                outer._fh.write(s)

            def flush(self):
                outer._stdout.flush()
                outer._fh.flush()

        sys.stdout = _Both()
        return self

    def __exit__(self, *exc):
        sys.stdout = self._stdout
        self._fh.close()
        os.replace(self.path + ".tmp", self.path)


TIMING_NOTE = ("Times are wall-clock seconds measured serially (scheduler 'sync') unless "
               "the scheduler says otherwise; the machine may have been shared with other "
               "work while they were taken: see load_before / load_after (1, 5, 15-minute "
               "load averages; a load above the number of cores means the timings are "
               "inflated and noisy, parallel numba kernels most).")


def section_parser(description, epilog=None):
    """The options every section takes (``--quick``, ``--scheduler``, ``--scene``,
    ``--out``, ``--quiet``), for ``benchmarks/run.py`` and each script run alone."""
    import argparse
    ap = argparse.ArgumentParser(description=description, epilog=epilog,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true",
                    help="small configurations: about a minute in all")
    ap.add_argument("--scheduler", default="sync",
                    help="run_sweep scheduler: sync (default: honest timings), threads, "
                         "processes, local, or a Dask scheduler address")
    ap.add_argument("--scene", default="mannequin",
                    help="scene of pareto/scaling/skips: box, sphere, torus, mannequin or "
                         "a mesh file (tradeoff always uses the box)")
    ap.add_argument("--out", default=RESULTS, help="folder of the results "
                                                   "(default benchmarks/results)")
    ap.add_argument("--quiet", action="store_true",
                    help="no progress bars (they go to stderr, not into the .txt tables)")
    return ap


def run_section(name, run, args, command):
    """Run one section: ``run(quick, scheduler, out, scene, progress)`` with its output
    copied to ``OUT/NAME[_quick].txt`` and its payload, with the machine, the load
    before and after and the command, written to ``OUT/NAME[_quick].json``."""
    import warnings
    warnings.filterwarnings("ignore", message="The TBB threading layer requires")
    os.makedirs(args.out, exist_ok=True)
    suffix = "_quick" if args.quick else ""
    t = time.perf_counter()
    load_before = load_average()
    with Tee(os.path.join(args.out, name + suffix + ".txt")):
        print(f"== {name}{' (quick)' if args.quick else ''}: {command}")
        print(f"machine: {machine()}")
        print(f"scheduler {args.scheduler!r}; load average before {load_before}")
        if args.scheduler != "sync":
            print("note: tasks ran in parallel, so their timings interfere")
        warm_up()
        payload = run(quick=args.quick, scheduler=args.scheduler, out=args.out,
                      scene=args.scene, progress=not args.quiet)
        seconds = time.perf_counter() - t
        load_after = load_average()
        print(f"\nsection time {seconds:.1f} s; load average after {load_after}")
        print(TIMING_NOTE)
    payload = dict(payload, section=name, quick=args.quick, scheduler=args.scheduler,
                   command=command, section_seconds=round(seconds, 1),
                   load_before=load_before, load_after=load_after,
                   timing_note=TIMING_NOTE)
    print("wrote", write_json(name + suffix, payload, args.out), flush=True)


def section_main(name, run, script):
    """A section's script run alone: the options of ``benchmarks/run.py`` (without
    ``--only``), the same output files."""
    args = section_parser(f"the {name} section of benchmarks/run.py").parse_args()
    run_section(name, run, args, " ".join(["python", f"benchmarks/{script}"] + sys.argv[1:]))


_SCENES = {}


def scene_mesh(name, geometry, fill=0.8):
    """A data_synth scene (name or mesh file) placed in the geometry's volume."""
    from data_synth import load_scene, place_in_volume
    if name not in _SCENES:
        _SCENES[name] = load_scene(name)
    return place_in_volume(_SCENES[name], geometry.volume_min, geometry.volume_max,
                           fill=fill)


def row_patterns(laser_grid, n_measurements):
    """(K, L) uint8: K groups of spots taken along the rows of the laser grid.

    Spot ``iu * nv + iv`` sits at column iu (along y, horizontal) and row iv (z); the
    spots are ordered row by row and cut into K consecutive groups, so the spots on
    together are horizontal neighbours, as in the first paper's multiplexed captures.
    """
    import numpy as np
    nu, nv = laser_grid
    L, K = nu * nv, int(n_measurements)
    order = np.array([iu * nv + iv for iv in range(nv) for iu in range(nu)])
    pat = np.zeros((K, L), np.uint8)
    pat[np.arange(L) * K // L, order] = 1
    return pat


_WARM = []


def warm_up():
    """Run the calibration and every reconstruction once on tiny stacks (one spot, a few
    and every spot per measurement), so that numba's cached kernels are loaded before
    anything is timed (once per process)."""
    if _WARM:
        return
    import tempfile

    import numpy as np
    from data_synth import TwoWallSetup, grouped_patterns, synthesize
    from shadowcarve import read_stack
    from shadowcarve.backproject import backproject_stack
    from shadowcarve.calibration import calibrate_stack
    from shadowcarve.carve import carve_stack
    from shadowcarve.mesh import volume_mesh
    setup = TwoWallSetup(laser_grid=(4, 3), detector_grid=(8, 6))
    g = setup.geometry()
    mesh = scene_mesh("sphere", g, 0.4)
    with tempfile.TemporaryDirectory() as folder:
        for K, noiseless in ((12, False), (3, False), (12, True), (1, False)):
            path = os.path.join(folder, f"w{K}{noiseless}.npz")
            synthesize(mesh, g, path, patterns=grouped_patterns(12, K), photons=200.0,
                       dark=0.01, noiseless=noiseless, progress=False,
                       dtype=np.float64 if noiseless else None)
            stack = read_stack(path)
            calibrate_stack(stack)
            if K == 1:          # every spot on at once: its calibration's kernels only
                stack.close()
                continue
            for tof in (True, False):
                _, c, _ = carve_stack(stack, resolution=16, tof=tof)
                backproject_stack(stack, resolution=16, tof=tof)
            volume_mesh(c.solid(), c.grid.origin, c.grid.voxel_size)
            stack.close()
    _WARM.append(True)


def reconstruct(stack, method, tof, resolution, **options):
    """:func:`shadowcarve.pipeline.reconstruct` of a stack, as the benchmark tables need it.

    Returns
    -------
    out : dict
        ``grid``, ``occupied`` (bool volume), ``mesh`` (trimesh or None when nothing is
        occupied), ``seconds`` (the method: gating and carving, or the whole
        backprojection), ``mesh_s`` (cavity fill and marching cubes), ``settings`` (as
        the pipeline resolved them), and for carving ``unknown_rays``, ``gating_s``, ``carving_s``.
    """
    from shadowcarve.pipeline import reconstruct as run
    t = time.perf_counter()
    rec = run(stack, method, resolution=resolution, tof=tof, **options)
    total = time.perf_counter() - t
    mesh_s = rec.timings.get("mesh", 0.0)
    extra = {}
    if rec.rays is not None:
        tm = rec.timings       # every pass ('carve gating' where the default fits too)
        extra = {"unknown_rays": int((rec.rays.state == 0).sum()),
                 "gating_s": sum(v for k, v in tm.items() if k.endswith("gating")),
                 "carving_s": sum(v for k, v in tm.items() if k.endswith("carving"))}
    return dict(extra, grid=rec.grid, occupied=rec.occupied, mesh=rec.mesh,
                seconds=total - mesh_s, mesh_s=mesh_s, settings=rec.settings)


def score(rec, truth, hull, gt_mesh, n_samples):
    """Scores of a :func:`reconstruct` result: Chamfer-L1 (mm), F@10mm, IoU to the truth
    and to the exact visual hull (see shadowcarve.report for the conventions)."""
    from shadowcarve.metrics import surface_metrics, volume_metrics
    out = {"iou": volume_metrics(rec["occupied"], truth)["iou"],
           "iou_hull": volume_metrics(rec["occupied"], hull)["iou"]}
    if rec["mesh"] is None or len(rec["mesh"].faces) == 0:
        out.update(chamfer_mm=float("nan"), fscore_10mm=0.0)
    else:
        m = surface_metrics(rec["mesh"], gt_mesh, n_samples=n_samples)
        out.update(chamfer_mm=1e3 * m["chamfer_l1"], fscore_10mm=m["fscore@10mm"])
    return out


def truth_and_hull(mesh, geometry, visibility, grid, footprint=None):
    """Ground-truth occupancy of voxel centres and the exact visual hull of the true
    visibility on ``grid`` (:func:`shadowcarve.pipeline.exact_hull`, with thick rays when
    ``footprint`` is given, as ``shadowcarve compare`` does)."""
    from shadowcarve.metrics import grid_occupancy
    from shadowcarve.pipeline import exact_hull
    return grid_occupancy(mesh, grid), exact_hull(geometry, visibility, grid, footprint)


def rounded(row, digits=4):
    """A copy of a dict with its floats rounded (for tables and JSON)."""
    return {k: (round(v, digits) if isinstance(v, float) else v) for k, v in row.items()}
