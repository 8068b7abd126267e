"""What compare costs beside the reconstructions it reports.

``shadowcarve compare STACK --gt MESH --report DIR`` (the plain command) runs the
default reconstruction (what ``shadowcarve carve STACK`` writes) and carving and
backprojection with time of flight and intensity only, each once, then scores each
mesh (100k surface samples a surface), draws the figures and writes the report. Timed
in this process after a warm-up (numba compiled), wall clock:

- ``compare``: the whole :func:`shadowcarve.report.compare`;
- ``rows``: the sum of its rows' own reconstructions and meshes (``timings`` of each
  row) and the one self-calibration they share: what running those commands one by one
  would cost at least;
- ``carve``: :func:`shadowcarve.pipeline.reconstruct` as ``shadowcarve carve`` runs it.

Then the multiplexed capture (:func:`multiplex_rows`): the plain command on the same scene
captured one spot at a time and with all 60 spots on at once (K = 1), at paper scale
(80 x 55 detectors, 128^3).

The target: ``compare`` at most 1.1 x ``rows``. Stacks: the figure scene between the
walls (data_synth), 10 x 6 spots, dark 0.002; per spot at 300 photons on 30 x 20 and
40 x 28 detectors, and K = 4 at 30 photons (the default fits the likelihood there).

Usage: python benchmarks/run.py --only speed [--quick]
"""

import os
import tempfile
import time

import _common as C

#: (label, detectors, measurements K or None, photons, resolution)
CASES = (("30 x 20, per spot", (30, 20), None, 300.0, 64),
         ("40 x 28, per spot", (40, 28), None, 300.0, 128),
         ("40 x 28, K = 4, 30 photons", (40, 28), 4, 30.0, 64))
QUICK = (("20 x 14, per spot", (20, 14), None, 300.0, 32),)
TARGET = 1.1


def compare_task(label, detectors, measurements, photons, resolution, n_samples, seed=3):
    """One stack: compare's wall time against its rows' and the default carve's."""
    from data_synth import TwoWallSetup, grouped_patterns, load_scene, place_in_volume, \
        synthesize
    from shadowcarve.io import read_any
    from shadowcarve.pipeline import reconstruct
    from shadowcarve.report import compare
    g = TwoWallSetup(detector_grid=tuple(detectors)).geometry()
    gt = place_in_volume(load_scene("figure"), g.volume_min, g.volume_max)
    patterns = None if measurements is None else grouped_patterns(g.n_spots, measurements)
    with tempfile.TemporaryDirectory() as folder:
        path = os.path.join(folder, "s.npz")
        synthesize(gt, g, path, patterns=patterns, photons=photons, dark=0.002, seed=seed,
                   progress=False)
        t = time.perf_counter()
        report = compare(path, path[:-4] + ".gt.ply", os.path.join(folder, "rep"),
                         resolution=resolution, n_samples=n_samples, progress=False)
        wall = time.perf_counter() - t
        with read_any(path) as stack:
            t = time.perf_counter()
            rec = reconstruct(stack, resolution=resolution, progress=False)
            carve = time.perf_counter() - t
    rows = sum(sum(r["timings"].values()) for r in report["methods"])
    calibration = report.get("calibration", {}).get("seconds", 0.0)
    return {"stack": label, "resolution": resolution, "rows": len(report["methods"]),
            "first_row": report.get("command_row"),
            "compare_s": round(wall, 2), "rows_s": round(rows + calibration, 2),
            "ratio": round(wall / (rows + calibration), 3), "carve_s": round(carve, 2),
            "carve_method": rec.settings.get("method"),
            "compare_to_carve": round(wall / carve, 2)}


#: the multiplexed capture against the per-spot one: (detectors, resolution); the quick
#: run on a smaller grid
MULTIPLEX = ((80, 55), 128)
QUICK_MULTIPLEX = ((40, 28), 64)
#: the targets: the plain command and its gating on the K = 1 capture at most this many
#: times the per-spot capture's, the likelihood fit at most this many seconds
MULTIPLEX_RATIO = 2.0
FIT_SECONDS = 10.0


def multiplex_rows(detectors, resolution, n_samples, seed=3):
    """The plain command (``shadowcarve carve STACK --out MESH``: the library call it
    makes) on the figure scene captured one spot at a time and with all 60 spots on at
    once (K = 1), 300 photons, dark 0.002, the same run: wall time, its gating (every
    gating pass it makes), the likelihood fit where the default fits, and the scores."""
    import trimesh

    from data_synth import TwoWallSetup, grouped_patterns, load_scene, place_in_volume, \
        synthesize
    from shadowcarve.io import read_any
    from shadowcarve.metrics import grid_occupancy, surface_metrics, volume_metrics
    from shadowcarve.pipeline import reconstruct
    g = TwoWallSetup(detector_grid=tuple(detectors)).geometry()
    gt = place_in_volume(load_scene("figure"), g.volume_min, g.volume_max)
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        for label, K in (("per spot", None), ("K = 1", 1)):
            path = os.path.join(folder, f"s{K}.h5")
            patterns = None if K is None else grouped_patterns(g.n_spots, K)
            synthesize(gt, g, path, patterns=patterns, photons=300.0, dark=0.002,
                       seed=seed, progress=False)
            with read_any(path) as stack:
                t = time.perf_counter()
                rec = reconstruct(stack, resolution=resolution, progress=False)
                wall = time.perf_counter() - t
            truth = grid_occupancy(trimesh.load(path[:-3] + ".gt.ply"), rec.grid)
            m = surface_metrics(rec.mesh, gt, n_samples=n_samples)
            vm = volume_metrics(rec.occupied, truth)
            tm = rec.timings
            rows.append({"capture": f"{detectors[0]} x {detectors[1]}, {label}",
                         "method": str(rec.settings.get("method")).split(" ")[0],
                         "wall_s": round(wall, 2),
                         "gating_s": round(sum(v for k, v in tm.items() if "gating" in k), 2),
                         "alpha_s": round(tm.get("alpha", 0.0), 2),
                         "fit_s": round(tm.get("fit", 0.0), 2),
                         "chamfer_mm": round(1e3 * m["chamfer_l1"], 2),
                         "iou": round(vm["iou"], 4), "recall": round(vm["recall"], 4)})
    base = rows[0]
    for r in rows:
        r["wall_ratio"] = round(r["wall_s"] / base["wall_s"], 2)
        r["gating_ratio"] = round(r["gating_s"] / base["gating_s"], 2)
    return rows


#: carve of several stacks: (stacks, detectors, resolution) and the schedulers timed
BATCH = (6, (30, 20), 64)
QUICK_BATCH = (3, (16, 12), 32)
BATCH_SCHEDULERS = ("sync", "threads", "local")


def batch_rows(n_stacks, detectors, resolution):
    """``shadowcarve carve S1 ... Sn --out FOLDER --scheduler X`` (the library call it
    makes) for each of :data:`BATCH_SCHEDULERS` (``local``: a Dask LocalCluster of two
    worker processes), against the sum of the one-stack commands; the meshes compared
    vertex for vertex."""
    import numpy as np
    import trimesh
    from data_synth import TwoWallSetup, load_scene, place_in_volume, synthesize
    from shadowcarve.batch import reconstruct_files
    from shadowcarve.pipeline import reconstruct_file
    g = TwoWallSetup(detector_grid=tuple(detectors)).geometry()
    scenes = ("figure", "blob", "torus", "sphere", "box", "mannequin")
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        paths = []
        for n in range(n_stacks):
            gt = place_in_volume(load_scene(scenes[n % len(scenes)]), g.volume_min,
                                 g.volume_max)
            paths.append(os.path.join(folder, f"s{n}.h5"))
            synthesize(gt, g, paths[-1], photons=300.0, dark=0.002, seed=n, progress=False,
                       compression="lz4", write_ground_truth=False)
        t = time.perf_counter()
        alone = [reconstruct_file(p, resolution=resolution, progress=False).mesh
                 for p in paths]
        rows.append({"run": f"{n_stacks} x shadowcarve carve STACK", "seconds":
                     round(time.perf_counter() - t, 2), "same_meshes": True})
        for scheduler in BATCH_SCHEDULERS:
            out = os.path.join(folder, scheduler)
            os.mkdir(out)
            t = time.perf_counter()
            got = reconstruct_files(paths, out, scheduler=scheduler, n_workers=2,
                                    resolution=resolution, progress=False)
            seconds = time.perf_counter() - t
            same = all(r["mesh"] and np.array_equal(
                trimesh.load(r["mesh"], process=False).vertices.astype(np.float32),
                m.vertices.astype(np.float32)) for r, m in zip(got, alone))
            rows.append({"run": f"shadowcarve carve {n_stacks} stacks --scheduler "
                                f"{scheduler}" + (" (2 workers)" if scheduler == "local"
                                                   else ""),
                         "seconds": round(seconds, 2), "same_meshes": bool(same)})
    return rows


def run(quick=False, scheduler="sync", out=None, scene=None, progress=True):
    """The section of benchmarks/run.py (``--only speed``)."""
    cases = QUICK if quick else CASES
    n_samples = 20_000 if quick else 100_000
    tasks = [dict(label=c[0], detectors=c[1], measurements=c[2], photons=c[3],
                  resolution=c[4], n_samples=n_samples) for c in cases]
    rows = C.sweep(compare_task, tasks, scheduler=scheduler, progress=progress)
    print(f"\nshadowcarve compare (plain command) against its rows' own reconstructions "
          f"(target: compare at most {TARGET} x rows) and the default carve:")
    C.table(rows, ["stack", "resolution", "rows", "first_row", "compare_s", "rows_s",
                   "ratio", "carve_s", "carve_method", "compare_to_carve"])
    n, detectors, resolution = QUICK_BATCH if quick else BATCH
    batch = batch_rows(n, detectors, resolution)
    print(f"\ncarve of {n} stacks ({detectors[0]} x {detectors[1]} detectors, per spot, "
          f"300 photons, {resolution}^3) in one command, each scheduler, against the "
          f"one-stack commands one after another (meshes compared vertex for vertex):")
    C.table(batch, ["run", "seconds", "same_meshes"])
    detectors, resolution = QUICK_MULTIPLEX if quick else MULTIPLEX
    multiplex = multiplex_rows(detectors, resolution, n_samples)
    print(f"\nthe plain command on one scene captured one spot at a time and with all "
          f"spots on (K = 1), 300 photons, {resolution}^3, the same run (targets: K = 1 at "
          f"most {MULTIPLEX_RATIO:g} x the per-spot wall time and gating, the fit at most "
          f"{FIT_SECONDS:g} s; gating_s sums every gating pass):")
    C.table(multiplex, ["capture", "method", "wall_s", "wall_ratio", "gating_s",
                        "gating_ratio", "alpha_s", "fit_s", "chamfer_mm", "iou", "recall"])
    return {"description": __doc__, "target": TARGET, "compare": rows, "batch": batch,
            "multiplex": multiplex, "multiplex_targets": {"ratio": MULTIPLEX_RATIO,
                                                          "fit_s": FIT_SECONDS},
            "passed": sum(r["ratio"] <= TARGET for r in rows), "checked": len(rows)}
