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
    return {"description": __doc__, "target": TARGET, "compare": rows, "batch": batch,
            "passed": sum(r["ratio"] <= TARGET for r in rows), "checked": len(rows)}
