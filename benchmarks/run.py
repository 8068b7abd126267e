"""shadowcarve benchmarks: one entry point for what each method costs and what it gets.

Sections (default: pareto noise scaling skips tradeoff defaults unseen grids sparse
twins calibration lowlight):
  pareto       run time against error (Chamfer-L1, F-score, IoU to the ground truth and
               to the exact visual hull) of the default command, carving (thin and thick
               rays) and backprojection, ToF and intensity only, over resolution, number
               of measurements, temporal resolution (bins, IRF) and photon budget; the
               Pareto front as a plot (bench_pareto.py).
  noise        the same for every number of measurements K in {60, 15, 4, 1} and photons
               {5, 30, 300}: the default against the carve method and the likelihood fit,
               at 64^3 (bench_pareto.py run_noise).
  scaling      time and peak memory against voxels, rays and time bins, with fitted
               exponents; carving separated from gating and meshing (bench_scaling.py).
  skips        each "skip what the scene does not need" measure on and off: time and
               whether the result is the same (bench_skips.py).
  tradeoff     the first paper's supplement Figs. 2 (measurements against temporal
               resolution, 128^3) and 3 (spatial against temporal resolution, 8
               measurements) for a box scene, as panel figures and metric heat maps
               (bench_tradeoff.py).
  defaults     the default carve against every setting of its options (footprint, mode,
               fragment removal, smoothing, unconstrained space) on scenes it was not tuned on: a multi-part
               figure, a blob, a thin ring, two objects, at 80 x 55 and 40 x 28 detectors
               (bench_defaults.py).
  unseen       the default command on eight shapes built with trimesh (capsule, cone,
               two overlapping spheres, an open shell, a turned box, an L, a tilted torus,
               three objects), each with another capture (detectors, K, photons), beside
               the two other priors of unconstrained space (bench_unseen.py).
  grids        the default command at 96^3 to 256^3 on six of those shapes, against
               trimming unconstrained space on the fine grid itself (bench_unseen.py
               run_grids).
  sparse       the default command and the other two priors on seven shapes with sparse
               detector grids (30 x 20, 20 x 14), where thick rays cut the rims
               (bench_unseen.py run_sparse).
  twins        pairs of objects that give the same stack (a ball and its zone, a coin
               and the coin with a lens) or nearly (a ball and a coin): the three priors
               of unconstrained space on each (bench_twins.py).
  calibration  captures as an instrument records them (sync delays, detector skews,
               spots off their written positions, dead and hot points, a measured
               response): the default command before and after the self-calibration,
               three scenes, per spot and K = 4 (bench_calibration.py).
  lowlight     photons per ray from 300 down to 1, per spot and K = 4, three scenes:
               the plain command, --method carve and --method likelihood, Chamfer, GT
               recall and time, with a plot of error against photons (bench_lowlight.py).
  speed        compare (the plain command) against the sum of its rows' own
               reconstructions and the default carve (bench_speed.py); not run by
               default.
  spad         the plain command from 40 x 28 detectors to a SPAD array's 256 x 256
               (3.9 million rays): memory estimated first, time and peak memory
               (bench_scaling.py run_spad); not run by default.
  stack        size, write, gating and read-all time of the demo stack in each storage
               codec (.npz uncompressed / deflate, .h5 none, gzip, lzf, zstd, Blosc2
               LZ4 / Zstd) and chunk width (bench_stack.py); not run by default.
  import       `shadowcarve import` of the demo-scale capture written as 60 PicoQuant
               .ptu files, against reading and gating the same stack from .h5
               (bench_import.py); not run by default.
  sensitivity  what survey errors cost: spot and detector positions off, a sync delay,
               the laser and camera origins off, on two scenes at 40 x 28 detectors,
               128^3 (bench_sensitivity.py); not run by default.
  carve, backproject, synth
               the older per-stage scripts (bench_carve.py, bench_backproject.py,
               bench_synth.py), run as they are in a child process with --quick passed
               on; they write their own JSON.

Each section prints its tables and writes OUT/NAME.json and OUT/NAME.txt (NAME with a
_quick suffix in quick mode), plus its PNG figures. The JSON holds the machine, the load
average before and after (os.getloadavg) and the scheduler.

Timing: the parameter sweeps go through shadowcarve.sweep.run_sweep. The default
scheduler is "sync": tasks run one after another in this process, so each timing has the
machine to itself (as far as other users allow: see the load). Parallel schedulers
("threads", "processes", "local", a scheduler address) finish sooner but tasks timed side
by side on the same cores slow each other down, so their timings are not comparable.

Usage:
  python benchmarks/run.py --quick                 # ~30 s on 2 cores (load ~1.5)
  python benchmarks/run.py                         # the full run, ~15 minutes
  python benchmarks/run.py --only scaling skips --out /tmp/bench
  python benchmarks/run.py --only stack --quick
"""

import os
import subprocess
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common as C  # noqa: E402

NEW = ("pareto", "noise", "scaling", "skips", "tradeoff", "defaults", "unseen", "grids",
       "sparse", "twins", "calibration", "lowlight")
EXTRA = ("stack", "import", "sensitivity", "speed", "spad")  # sections run only when asked for
OLD = {"carve": "bench_carve.py", "backproject": "bench_backproject.py",
       "synth": "bench_synth.py"}

def _module(name):
    import importlib
    if name == "noise":
        from types import SimpleNamespace
        return SimpleNamespace(run=importlib.import_module("bench_pareto").run_noise)
    if name == "spad":
        from types import SimpleNamespace
        return SimpleNamespace(run=importlib.import_module("bench_scaling").run_spad)
    if name in ("grids", "sparse"):
        from types import SimpleNamespace
        return SimpleNamespace(run=getattr(importlib.import_module("bench_unseen"),
                                           f"run_{name}"))
    return importlib.import_module({"pareto": "bench_pareto", "scaling": "bench_scaling",
                                    "skips": "bench_skips",
                                    "tradeoff": "bench_tradeoff",
                                    "defaults": "bench_defaults",
                                    "unseen": "bench_unseen",
                                    "twins": "bench_twins",
                                    "calibration": "bench_calibration",
                                    "lowlight": "bench_lowlight",
                                    "stack": "bench_stack",
                                    "import": "bench_import",
                                    "sensitivity": "bench_sensitivity",
                                    "speed": "bench_speed"}[name])


def main(argv=None):
    ap = C.section_parser(__doc__.splitlines()[0], __doc__.split("\n", 1)[1])
    ap.add_argument("--only", nargs="+", choices=list(NEW) + list(EXTRA) + list(OLD),
                    default=list(NEW), metavar="SECTION",
                    help=f"sections to run: {' '.join(NEW)} (default) and "
                         f"{' '.join(EXTRA + tuple(OLD))}")
    args = ap.parse_args(argv)
    command = " ".join(["python", "benchmarks/run.py"] + (argv if argv is not None
                                                          else sys.argv[1:]))
    m = C.machine()
    print(f"shadowcarve benchmarks ({'quick' if args.quick else 'full'}), scheduler "
          f"{args.scheduler!r}; machine: {m['cpu']}, {m['cores']} cores; load average "
          f"{C.load_average()}")
    start = time.perf_counter()
    for name in args.only:
        if name in OLD:
            script = os.path.join(os.path.dirname(os.path.abspath(__file__)), OLD[name])
            print(f"\n== {name} ({OLD[name]}, its own JSON) ==", flush=True)
            subprocess.run([sys.executable, script] + (["--quick"] if args.quick else []),
                           check=True)
            continue
        C.run_section(name, _module(name).run, args, command)
    print(f"\nall sections: {time.perf_counter() - start:.1f} s; load average "
          f"{C.load_average()}")


if __name__ == "__main__":
    main()
