"""The default carve against every setting of its options, on scenes it was not tuned on.

For each scene (a multi-part figure of overlapping parts, a scanned-looking blob, a thin
ring, two separate objects) and detector grid, the stack is synthesised (1000 photons,
Poisson noise, 10 x 6 spots one at a time) and reconstructed at 128^3 through
:func:`shadowcarve.pipeline.reconstruct`: once exactly as a newcomer's ``shadowcarve carve
STACK --out MESH`` does (the ``default`` row), and once for every combination of ray
footprint (thin, thick), mode (exact, robust), fragment removal (off, on), smoothing
(0, 1 voxel) and what is kept of the space no ray constrains (midway, inner, hull; see
:func:`shadowcarve.cleanup.trim_unconstrained`), and the exact visual hull of the true
visibility (the best any carving of these rays can reach without a shape prior, meshed
the same way) as the bound. Each mesh is scored against the ground truth: Chamfer-L1 and
Hausdorff (mm), Hausdorff relative to the object's size (its bounding-box diagonal),
F@10mm, IoU of the occupied voxels (winding-number occupancy of the ground truth), and
the number of connected components of the mesh against the number of objects in the
scene (connected components of the ground truth's occupancy).
"""

import itertools
import os
import tempfile
import time

import numpy as np

import _common as C

SCENES = ("figure", "blob", "plate", "pair")
GRIDS = ((80, 55), (40, 28))
SETTINGS = {"footprint": (None, 1.0), "mode": ("exact", "robust"), "min_support": (0, 3),
            "smooth": (0.0, 1.0), "unconstrained": ("midway", "inner", "hull")}


def count_objects(truth):
    """Connected parts (26-neighbourhood) of a boolean voxel grid."""
    from scipy import ndimage
    return int(ndimage.label(truth, structure=np.ones((3, 3, 3), bool))[1])


def score_row(rec, gt, truth, size, n_samples):
    """One reconstruction's table row against the ground truth ``gt`` (its voxels
    ``truth``, its size ``size`` metres): seconds, IoU, Chamfer, Hausdorff, F-score."""
    from shadowcarve.metrics import surface_metrics, volume_metrics
    row = {"seconds": round(sum(v for k, v in rec.timings.items()), 3),
           "iou": round(volume_metrics(rec.occupied, truth)["iou"], 4)}
    if rec.mesh is None:
        return dict(row, chamfer_mm=float("nan"), hausdorff_mm=float("nan"),
                    hausdorff_rel=float("nan"), fscore_10mm=0.0, components=0)
    m = surface_metrics(rec.mesh, gt, n_samples=n_samples)
    return dict(row, chamfer_mm=round(1e3 * m["chamfer_l1"], 2),
                hausdorff_mm=round(1e3 * m["hausdorff"], 1),
                hausdorff_rel=round(m["hausdorff"] / size, 3),
                fscore_10mm=round(m["fscore@10mm"], 3),
                components=len(rec.mesh.split(only_watertight=False)))


def stack_task(scene, detectors, resolution, photons, n_samples, seed=0):
    """Every setting and the default on one synthesised stack (a run_sweep task)."""
    from data_synth import TwoWallSetup, load_scene, place_in_volume, synthesize
    from dataclasses import replace

    from shadowcarve.cleanup import fill_cavities
    from shadowcarve.io import ground_truth_paths, read_stack
    from shadowcarve.mesh import volume_mesh
    from shadowcarve.metrics import grid_occupancy
    from shadowcarve.pipeline import exact_hull, reconstruct
    g = TwoWallSetup(detector_grid=tuple(detectors)).geometry()
    gt = place_in_volume(load_scene(scene), g.volume_min, g.volume_max)
    size = float(np.linalg.norm(gt.extents))
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        path = os.path.join(folder, "s.npz")
        synthesize(gt, g, path, photons=photons, dark=0.002, seed=int(seed) % 2**31,
                   progress=False)
        with read_stack(path) as stack:
            t = time.perf_counter()
            rec = reconstruct(stack, resolution=resolution)     # `shadowcarve carve` as is
            wall = time.perf_counter() - t
            truth = grid_occupancy(gt, rec.grid)
            rows.append(dict(score_row(rec, gt, truth, size, n_samples), setting="default",
                             wall_s=round(wall, 2), **_printable(rec.settings)))
            vis = np.load(ground_truth_paths(path)["visibility"])
            hull = exact_hull(stack.geometry, vis, rec.grid, rec.settings["footprint_m"])
            hull_rec = replace(rec, occupied=hull, field=fill_cavities(hull), timings={},
                               mesh=volume_mesh(fill_cavities(hull), rec.grid.origin,
                                                rec.grid.voxel_size, smooth=1.0))
            rows.append(dict(score_row(hull_rec, gt, truth, size, n_samples),
                             setting="exact hull (bound)"))
            for values in itertools.product(*SETTINGS.values()):
                opts = dict(zip(SETTINGS, values))
                rec = reconstruct(stack, resolution=resolution, **opts)
                rows.append(dict(score_row(rec, gt, truth, size, n_samples),
                                 setting=_label(opts), **_printable(opts)))
    return {"scene": scene, "detectors": f"{detectors[0]}x{detectors[1]}",
            "objects": count_objects(truth), "size_m": round(size, 3), "rows": rows}


def _label(opts):
    fp = "thin" if opts["footprint"] is None else "thick"
    return (f"{fp} {opts['mode']} clean{opts['min_support']} smooth{opts['smooth']:g} "
            f"{opts['unconstrained']}")


def _printable(settings):
    out = {}
    for k, v in settings.items():
        if k == "footprint_m":
            out["footprint"] = "thin" if v is None else "thick"
        elif isinstance(v, (int, float, str)) or v is None:
            out[k] = v
    return out


def summarize(results):
    """Per stack: the default against the best setting (Chamfer), components, Hausdorff."""
    out = []
    for r in results:
        default, hull = r["rows"][0], r["rows"][1]
        options = [x for x in r["rows"][2:] if np.isfinite(x["chamfer_mm"])]
        best = min(options, key=lambda x: x["chamfer_mm"])
        same = min((x for x in options if x["unconstrained"] == default["unconstrained"]),
                   key=lambda x: x["chamfer_mm"])
        out.append({"scene": r["scene"], "detectors": r["detectors"],
                    "default_chamfer_mm": default["chamfer_mm"],
                    "best_chamfer_mm": best["chamfer_mm"], "best_setting": best["setting"],
                    "default_over_best": round(default["chamfer_mm"] / best["chamfer_mm"], 3),
                    "best_same_prior_mm": same["chamfer_mm"],
                    "default_over_same_prior": round(default["chamfer_mm"] / same["chamfer_mm"], 3),
                    "default_components": default["components"], "objects": r["objects"],
                    "default_hausdorff_rel": default["hausdorff_rel"],
                    "hull_chamfer_mm": hull["chamfer_mm"], "hull_hausdorff_rel": hull["hausdorff_rel"],
                    "default_fscore_10mm": default["fscore_10mm"],
                    "default_iou": default["iou"], "default_wall_s": default["wall_s"]})
    return out


def run(quick=False, scheduler="sync", out=None, scene=None, progress=True):
    """The section of benchmarks/run.py (``--only defaults``)."""
    grids = ((20, 14),) if quick else GRIDS
    resolution = 48 if quick else 128
    scenes = SCENES[:2] if quick else SCENES
    n_samples = 20_000 if quick else 100_000
    tasks = [dict(scene=s, detectors=d, resolution=resolution, photons=1000.0,
                  n_samples=n_samples) for s in scenes for d in grids]
    results = C.sweep(stack_task, tasks, scheduler=scheduler, progress=progress)
    for r in results:
        print(f"\n{r['scene']} at {r['detectors']} detectors, {resolution}^3 "
              f"({r['objects']} object(s), size {r['size_m']} m):")
        C.table(r["rows"], ["setting", "chamfer_mm", "hausdorff_mm", "hausdorff_rel",
                            "fscore_10mm", "iou", "components", "seconds"])
    summary = summarize(results)
    print("\nthe default against the best setting (Chamfer-L1):")
    C.table(summary, ["scene", "detectors", "default_chamfer_mm", "best_chamfer_mm",
                      "best_setting", "default_over_best", "best_same_prior_mm",
                      "default_over_same_prior", "default_components", "objects",
                      "default_hausdorff_rel", "hull_chamfer_mm", "hull_hausdorff_rel",
                      "default_wall_s"])
    return {"description": __doc__, "resolution": resolution, "settings": SETTINGS,
            "summary": summary, "results": results}
