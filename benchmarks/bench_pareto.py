"""Run time against error of carving and backprojection (ToF and intensity only).

One axis at a time is varied around a baseline capture (the paper's two-wall setup, 10 x 6
spots, 80 x 55 detectors, K = 15 measurements of 4 spots, 8 ps bins, 128 ps IRF, 1000
photons per unoccluded segment, 0.002 dark counts per bin, mannequin, 128^3):

  resolution    voxels along the longest side, 64 .. 256 (same stack);
  multiplex     number of measurements K = 60 (one spot each) .. 1 (all spots at once);
  temporal      bin width and IRF FWHM, 8 ps .. 1000 ps;
  photons       photons per unoccluded segment, 3 .. 1e4.

Methods: carving with thin rays (ToF and intensity only), carving with thick rays
(``footprint=1``, ToF; what the demo uses), backprojection (ToF and intensity only). For
each stack and method: time of the reconstruction (``carve_stack``: gating and carving;
``backproject_stack``: the whole backprojection), of meshing (cavity fill and marching
cubes), and the errors: Chamfer-L1 and F-score at 10 mm of the mesh to the
ground-truth mesh, IoU of the occupied voxels to the ground truth and to the exact visual
hull of the true visibility (the best any carving of these rays can do). The Pareto front
(time of reconstruction + mesh against Chamfer-L1, and against 1 - IoU) of both methods
together is plotted to ``pareto[_quick].png``.

Each stack is one task of :func:`shadowcarve.sweep.run_sweep` (synthesised into a
temporary folder, reconstructed, scored, deleted). ``--quick``: 20 x 14 detectors, 32^3
and 64^3, two values per axis, 10k surface samples (100k in the full run).
Usage (or through benchmarks/run.py):
  python benchmarks/bench_pareto.py [--quick] [--scheduler sync] [--scene mannequin]
"""

import os
import sys
import tempfile

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common as C  # noqa: E402

#: label -> (pipeline method, time of flight, options). "default" is the command exactly
#: as a newcomer types it (``shadowcarve carve STACK --out MESH``: method auto, every
#: option at its default); "carve" is the carve method as it is (footprint chosen from
#: the rays); thin and thick rays (``--footprint none`` / ``1``) are forced in the others.
RUNS = {"default": ("auto", True, {}),
        "carve": ("carve", True, {}),
        "carve-tof": ("carve", True, {"footprint": None}),
        "carve-int": ("carve", False, {"footprint": None}),
        "carve-tof-thick": ("carve", True, {"footprint": 1.0}),
        "backproject-tof": ("backproject", True, {}),
        "backproject-int": ("backproject", False, {}),
        "likelihood": ("likelihood", True, {})}
#: what the resolution, multiplex, temporal and photons axes run
METHODS = ("default", "carve-tof", "carve-int", "carve-tof-thick", "backproject-tof",
           "backproject-int")
BASE = dict(K=15, bin_ps=8.0, irf_ps=128.0, photons=1000.0)

#: the noise section: every K x photons, the default against carving and the
#: likelihood fit, at NOISE_RESOLUTION
NOISE_K = (60, 15, 4, 1)
NOISE_PHOTONS = (5.0, 30.0, 300.0)
NOISE_METHODS = ("default", "carve", "likelihood")
NOISE_RESOLUTION = 64


def axes(quick):
    """{axis: [stack config overrides]} and the resolutions of the baseline stack."""
    if quick:
        return {"multiplex": [dict(K=k) for k in (60, 15)],
                "temporal": [dict(bin_ps=b, irf_ps=i) for b, i in ((8, 128), (1000, 1000))],
                "photons": [dict(photons=p) for p in (10.0, 1000.0)]}, (32, 64)
    return {"multiplex": [dict(K=k) for k in (60, 15, 8, 4, 1)],
            "temporal": [dict(bin_ps=b, irf_ps=i) for b, i in
                         ((8, 8), (8, 128), (8, 512), (128, 128), (500, 500),
                          (1000, 1000))],
            "photons": [dict(photons=p) for p in (3.0, 10.0, 100.0, 1000.0, 1e4)]}, \
        (64, 96, 128, 192, 256)


def pareto_task(scene, laser_grid, detector_grid, K, bin_ps, irf_ps, photons, dark,
                resolutions, n_samples, seed, methods=METHODS):
    """Synthesise one stack, reconstruct it with every method (labels of :data:`RUNS`) at
    every resolution, score.

    Returns a list of rows (dicts), one per method and resolution.
    """
    from data_synth import TwoWallSetup, grouped_patterns, synthesize
    from shadowcarve import read_stack
    from shadowcarve.voxels import grid_for_volume
    C.warm_up()
    geometry = TwoWallSetup(laser_grid=tuple(laser_grid),
                            detector_grid=tuple(detector_grid)).geometry()
    mesh = C.scene_mesh(scene, geometry)
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        path = os.path.join(folder, "stack.npz")
        info = synthesize(mesh, geometry, path,
                          patterns=grouped_patterns(geometry.n_spots, K),
                          photons=photons, dark=dark, seed=seed % 2**32,
                          bin_width=bin_ps * 1e-12, irf_fwhm=irf_ps * 1e-12, progress=False)
        visibility = np.load(info["paths"]["visibility"])
        stack = read_stack(path)
        for res in resolutions:
            grid = grid_for_volume(geometry.volume_min, geometry.volume_max, res)
            truth, hull = C.truth_and_hull(mesh, geometry, visibility, grid)
            hulls = {None: hull}
            for label in methods:
                method, tof, options = RUNS[label]
                rec = C.reconstruct(stack, method, tof, res, **options)
                fp = rec["settings"].get("footprint_m")
                if fp not in hulls:     # the exact hull with the rays' own footprint
                    hulls[fp] = C.truth_and_hull(mesh, geometry, visibility, grid,
                                                 footprint=fp)[1]
                hull = hulls[fp]
                hull_iou = float((truth & hull).sum() / max((truth | hull).sum(), 1))
                row = {"method": label, "resolution": res, "K": K,
                       "bin_ps": bin_ps, "irf_ps": irf_ps, "photons": photons,
                       "n_bins": stack.n_bins, "seconds": rec["seconds"],
                       "mesh_s": rec["mesh_s"], "total_s": rec["seconds"] + rec["mesh_s"],
                       "exact_hull_iou": hull_iou,
                       "chosen": rec["settings"].get("method", method)}
                row.update(C.score(rec, truth, hull, mesh, n_samples))
                rows.append(C.rounded(row))
        stack.close()
    return rows


def _miss(row):
    """1 - IoU, or NaN (off every front) for a run that gave no mesh."""
    return 1 - row["iou"] if np.isfinite(row["chamfer_mm"]) else np.nan


def pareto_front(points):
    """Indices of the non-dominated points of (cost, error) pairs (both minimised)."""
    pts = np.asarray(points, float)
    ok = np.all(np.isfinite(pts), axis=1)
    front = []
    for i in np.flatnonzero(ok):
        dominated = np.any(ok & np.all(pts <= pts[i], axis=1)
                           & np.any(pts < pts[i], axis=1))
        if not dominated:
            front.append(int(i))
    return sorted(front, key=lambda i: pts[i, 0])


def _label(row, axis):
    return {"resolution": f"{row['resolution']}^3", "multiplex": f"K={row['K']}",
            "noise": f"K={row['K']} {row['photons']:g} ph",
            "temporal": f"{row['bin_ps']:g}/{row['irf_ps']:g}ps",
            "photons": f"{row['photons']:g} ph"}[axis]


def plot(rows, path, title):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FormatStrFormatter, LogLocator, NullFormatter
    style = {"default": ("k", "*", True), "carve": ("tab:purple", "D", True),
             "likelihood": ("tab:red", "P", True),
             "carve-tof": ("tab:blue", "o", True), "carve-int": ("tab:blue", "o", False),
             "carve-tof-thick": ("tab:green", "s", True),
             "backproject-tof": ("tab:orange", "^", True),
             "backproject-int": ("tab:orange", "^", False)}
    fig, axes_ = plt.subplots(1, 2, figsize=(11, 4.4))
    for ax, key, ylabel in ((axes_[0], "chamfer_mm", "Chamfer-L1 to ground truth (mm)"),
                            (axes_[1], "one_minus_iou", "1 - IoU to ground truth")):
        vals = [(r["total_s"], r["chamfer_mm"] if key == "chamfer_mm" else _miss(r))
                for r in rows]
        for name, (color, marker, filled) in style.items():
            sel = [v for v, r in zip(vals, rows) if r["method"] == name]
            if sel:
                x, y = zip(*sel)
                ax.scatter(x, y, s=28, marker=marker, label=name,
                           facecolors=color if filled else "none", edgecolors=color)
        front = pareto_front(vals)
        fx, fy = zip(*[vals[i] for i in front])
        ax.step(fx, fy, where="post", color="k", lw=1.2, label="Pareto front (all methods)")
        for i in front:
            ax.annotate(_label(rows[i], rows[i]["axis"]), vals[i], fontsize=6,
                        xytext=(3, 3), textcoords="offset points")
        ax.set_xscale("log")
        # ticks at 1, 2, 5 times the decades, as plain numbers (matplotlib's minor labels
        # run together over a decade or two)
        ax.xaxis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
        ax.xaxis.set_major_formatter(FormatStrFormatter("%g"))
        ax.xaxis.set_minor_formatter(NullFormatter())
        if key == "chamfer_mm":     # intensity-only backprojection errs by 100+ mm
            ax.set_yscale("log")
        ax.set_xlabel("time: reconstruction + mesh (s)")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    axes_[0].legend(fontsize=7)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path + ".tmp.png", dpi=90)
    os.replace(path + ".tmp.png", path)
    plt.close(fig)


def run(quick=False, scheduler="sync", out=C.RESULTS, scene="mannequin", progress=False):
    """The pareto section: rows per axis, the front, the plot. Returns the JSON payload."""
    detector_grid = (20, 14) if quick else (80, 55)
    base = dict(BASE, scene=scene, laser_grid=(10, 6), detector_grid=detector_grid,
                dark=0.002, n_samples=10_000 if quick else 100_000)
    ax, resolutions = axes(quick)
    ref_res = 64 if quick else 128
    configs = {}                      # unique stacks -> their task
    key = lambda t: (t["K"], t["bin_ps"], t["irf_ps"], t["photons"])  # noqa: E731
    configs[key(base)] = dict(base, resolutions=list(resolutions))
    for changes in ax.values():
        for c in changes:
            t = dict(base, **c)
            configs.setdefault(key(t), dict(t, resolutions=[ref_res]))
    tasks = list(configs.values())
    results = C.sweep(pareto_task, tasks, scheduler=scheduler, progress=progress)
    by_stack = {key(t): r for t, r in zip(tasks, results)}
    rows = []
    for axis, changes in [("resolution", [{}])] + list(ax.items()):
        for c in changes:
            for r in by_stack[key(dict(base, **c))]:
                if axis == "resolution" or r["resolution"] == ref_res:
                    rows.append(dict(r, axis=axis))
    cols = ["axis", "method", "resolution", "K", "bin_ps", "irf_ps", "photons", "seconds",
            "mesh_s", "chamfer_mm", "fscore_10mm", "iou", "iou_hull", "exact_hull_iou"]
    for axis in ["resolution"] + list(ax):
        print(f"\n-- {axis} (baseline: K={base['K']}, {base['bin_ps']:g} ps bins, "
              f"{base['irf_ps']:g} ps IRF, {base['photons']:g} photons, {ref_res}^3) --")
        C.table([r for r in rows if r["axis"] == axis], cols)
    # the front over distinct configurations (the baseline appears on every axis)
    seen, distinct = set(), []
    for r in rows:
        k = (r["method"], r["resolution"], r["K"], r["bin_ps"], r["irf_ps"], r["photons"])
        if k not in seen:
            seen.add(k)
            distinct.append(r)
    front = [distinct[i] for i in pareto_front([(r["total_s"], r["chamfer_mm"])
                                                for r in distinct])]
    front_iou = [distinct[i] for i in pareto_front([(r["total_s"], _miss(r))
                                                    for r in distinct])]
    print("\n-- Pareto front, time (reconstruction + mesh) against Chamfer-L1 --")
    C.table(front, ["method", "axis", "resolution", "K", "bin_ps", "irf_ps", "photons",
                    "total_s", "chamfer_mm", "iou"])
    print("\n-- Pareto front, time against 1 - IoU --")
    C.table(front_iou, ["method", "axis", "resolution", "K", "bin_ps", "irf_ps", "photons",
                        "total_s", "chamfer_mm", "iou"])
    name = "pareto_quick" if quick else "pareto"
    png = os.path.join(out, name + ".png")
    plot(distinct, png, f"{scene}, {detector_grid[0]}x{detector_grid[1]} detectors, 10x6 "
                        f"spots: every configuration of the sweep (filled: ToF, hollow: "
                        f"intensity only)")
    print(f"\nplot: {png}")
    return {"baseline": {k: v for k, v in base.items()}, "rows": rows,
            "pareto_chamfer": front, "pareto_iou": front_iou,
            "figure": os.path.basename(png),
            "columns": {"seconds": "carve_stack (gating + carving) or backproject_stack, "
                                   "s", "mesh_s": "cavity fill + marching cubes, s",
                        "total_s": "seconds + mesh_s",
                        "chamfer_mm": "Chamfer-L1 = 0.5 (accuracy + completeness), mm",
                        "fscore_10mm": "F-score at 10 mm", "iou": "IoU to the ground truth",
                        "iou_hull": "IoU to the exact visual hull of the true visibility "
                                    "(thick rays for carve-tof-thick)",
                        "exact_hull_iou": "IoU of that exact hull to the ground truth"}}


def run_noise(quick=False, scheduler="sync", out=C.RESULTS, scene="mannequin",
              progress=False):
    """The noise section: for every K in :data:`NOISE_K` and photons in
    :data:`NOISE_PHOTONS` (the baseline otherwise), the default, the carve method and the
    likelihood fit at :data:`NOISE_RESOLUTION`; tables, the Pareto fronts, the plot."""
    detector_grid = (20, 14) if quick else (80, 55)
    res = 32 if quick else NOISE_RESOLUTION
    ks, photons = ((60, 4), (5.0, 300.0)) if quick else (NOISE_K, NOISE_PHOTONS)
    tasks = [dict(BASE, scene=scene, laser_grid=(10, 6), detector_grid=detector_grid,
                  dark=0.002, n_samples=10_000 if quick else 100_000, K=k, photons=p,
                  resolutions=[res], methods=NOISE_METHODS)
             for k in ks for p in photons]
    results = C.sweep(pareto_task, tasks, scheduler=scheduler, progress=progress)
    rows = [dict(r, axis="noise") for rr in results for r in rr]
    print(f"\n-- noise: K x photons ({scene}, {detector_grid[0]}x{detector_grid[1]} "
          f"detectors, 10x6 spots, {BASE['bin_ps']:g} ps bins, {BASE['irf_ps']:g} ps IRF, "
          f"{res}^3) --")
    C.table(rows, ["method", "chosen", "K", "photons", "seconds", "mesh_s", "chamfer_mm",
                   "fscore_10mm", "iou", "iou_hull", "exact_hull_iou"])
    fronts = {}
    for key, err in (("chamfer", lambda r: r["chamfer_mm"]), ("iou", _miss)):
        fronts[key] = [rows[i] for i in pareto_front([(r["total_s"], err(r))
                                                      for r in rows])]
        print(f"\n-- Pareto front, time (reconstruction + mesh) against "
              f"{'Chamfer-L1' if key == 'chamfer' else '1 - IoU'} --")
        C.table(fronts[key], ["method", "K", "photons", "total_s", "chamfer_mm", "iou"])
    name = "noise_quick" if quick else "noise"
    png = os.path.join(out, name + ".png")
    plot(rows, png, f"{scene}, {detector_grid[0]}x{detector_grid[1]} detectors, 10x6 "
                    f"spots, {res}^3: K measurements x photons per unoccluded segment")
    print(f"\nplot: {png}")
    return {"baseline": dict(BASE, scene=scene, detector_grid=detector_grid,
                             resolution=res), "K": list(ks), "photons": list(photons),
            "rows": rows, "pareto_chamfer": fronts["chamfer"], "pareto_iou": fronts["iou"],
            "figure": os.path.basename(png),
            "columns": {"chosen": "the method the default (auto) chose",
                        "seconds": "the pipeline's method (gating, carving, fit, ...), s",
                        "mesh_s": "smoothing + marching cubes, s",
                        "iou_hull": "IoU to the exact visual hull of the true visibility "
                                    "(the rays' own footprint)"}}


def main():
    """Run this section alone (the options of benchmarks/run.py, the same files)."""
    C.section_main("pareto", run, "bench_pareto.py")


if __name__ == "__main__":
    main()
