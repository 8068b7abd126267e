"""The default command on shapes no default was tuned on, with other captures.

Eight shapes are built here with trimesh: a tilted capsule, a cone on its side, a
"snowman" of two overlapping spheres, an open hemispherical shell (not watertight), a box
turned about two axes, an L of two overlapping bars, a tilted torus and three separate
small objects. Each gets its own capture, cycling through detector grids (80 x 55 to
40 x 28), measurements K (per spot to 4) and photon counts (1000 to 30), is synthesised
(seeds from the sweep) and reconstructed at 128^3 through
:func:`shadowcarve.pipeline.reconstruct` exactly as ``shadowcarve carve STACK --out MESH``
does (the ``default`` row), then with ``unconstrained='inner'`` and ``'hull'``, the other
two choices of what is kept of the space no ray constrains. Scores as in
``bench_defaults`` (Chamfer-L1, Hausdorff in mm and over the object's size, F@10mm, IoU,
mesh components against objects in the ground truth's occupancy).
"""

import os
import tempfile
import time

import numpy as np

import _common as C
from bench_defaults import count_objects, score_row

#: (detectors along y, z), measurements K (None: one spot each), photons.
CAPTURES = (((80, 55), None, 1000.0), ((40, 28), None, 30.0), ((64, 44), 12, 40.0),
            ((56, 36), 4, 300.0))
SHAPES = ("capsule", "cone", "snowman", "shell", "turned box", "ell", "tilted torus",
          "three")


def make_shape(name):
    """One of :data:`SHAPES` as a trimesh mesh (units; placed in the volume later)."""
    import trimesh
    from trimesh.transformations import rotation_matrix as rot
    c = trimesh.creation
    if name == "capsule":
        return c.capsule(height=0.6, radius=0.15).apply_transform(rot(0.7, [1, 0.3, 0]))
    if name == "cone":
        return c.cone(0.3, 0.7).apply_transform(rot(np.pi / 2, [0, 1, 0]) @ rot(0.3, [0, 0, 1]))
    if name == "snowman":
        return trimesh.util.concatenate([c.icosphere(3, 0.25),
                                         c.icosphere(3, 0.17).apply_translation((0, 0, 0.33))])
    if name == "shell":     # the half of a sphere facing the illumination wall, open
        m = c.icosphere(3, 0.3)
        m.update_faces(m.triangles_center[:, 0] > 0)
        m.remove_unreferenced_vertices()
        return m
    if name == "turned box":
        return c.box((0.3, 0.5, 0.4)).apply_transform(rot(0.5, [0, 0, 1]) @ rot(0.35, [0, 1, 0]))
    if name == "ell":
        return trimesh.util.concatenate([c.box((0.15, 0.5, 0.15)), c.box((0.15, 0.15, 0.6))
                                         .apply_translation((0, -0.175, 0.22))])
    if name == "tilted torus":
        return c.torus(0.3, 0.08).apply_transform(rot(0.9, [0, 1, 0.2]))
    if name == "three":
        return trimesh.util.concatenate([
            c.box((0.15,) * 3).apply_translation((0, -0.35, 0.2)),
            c.icosphere(2, 0.1).apply_translation((0.05, 0.0, -0.2)),
            c.cylinder(0.07, 0.3).apply_translation((-0.05, 0.35, 0.0))])
    if name == "lumpy blob":    # a ball with bumps and hollows of a few per cent
        ball = c.icosphere(4, 1.0)
        x, y, z = ball.vertices.T
        lumps = 1 + 0.25 * np.sin(3 * x + 1) * np.cos(2 * y) + 0.15 * np.sin(5 * z)
        return trimesh.Trimesh(ball.vertices * lumps[:, None], ball.faces)
    raise ValueError(f"shape: expected one of {', '.join(SHAPES + SPARSE_SHAPES)}, found "
                     f"{name!r}")


#: the shapes and captures of :func:`run_sparse`: (detectors along y, z), measurements
#: K (None: one spot each), photons
SPARSE_SHAPES = ("capsule", "cone", "snowman", "turned box", "ell", "tilted torus",
                 "lumpy blob")
SPARSE = (((30, 20), None, 20.0), ((20, 14), None, 300.0))

#: the other two priors of unconstrained space, as :func:`shape_task` runs them
PRIORS = (("default", {}), ("--unconstrained inner", {"unconstrained": "inner"}),
          ("--unconstrained hull", {"unconstrained": "hull"}))


def shape_task(shape, detectors, measurements, photons, resolution, n_samples, seed,
               runs=None):
    """The default and the two other priors on one shape's stack (a run_sweep task);
    ``runs``: (setting, resolution, reconstruct options) instead."""
    from data_synth import TwoWallSetup, grouped_patterns, place_in_volume, synthesize
    from shadowcarve.io import read_stack
    from shadowcarve.metrics import grid_occupancy
    from shadowcarve.pipeline import reconstruct
    g = TwoWallSetup(detector_grid=tuple(detectors)).geometry()
    gt = place_in_volume(make_shape(shape), g.volume_min, g.volume_max)
    size = float(np.linalg.norm(gt.extents))
    patterns = None if measurements is None else grouped_patterns(g.n_spots, measurements)
    runs = runs or [(name, resolution, opts) for name, opts in PRIORS]
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        path = os.path.join(folder, "s.npz")
        synthesize(gt, g, path, patterns=patterns, photons=photons, dark=0.002,
                   seed=int(seed) % 2**31,
                   progress=False)
        with read_stack(path) as stack:
            for name, res, opts in runs:
                t = time.perf_counter()
                rec = reconstruct(stack, resolution=res, **opts)
                wall = time.perf_counter() - t
                truth = grid_occupancy(gt, rec.grid)
                rows.append(dict(score_row(rec, gt, truth, size, n_samples), setting=name,
                                 resolution=max(rec.grid.shape),
                                 method=rec.settings.get("method"),
                                 trim_grid=rec.settings.get("trim_grid"),
                                 wall_s=round(wall, 2)))
    return {"shape": shape, "detectors": f"{detectors[0]}x{detectors[1]}",
            "measurements": "per spot" if measurements is None else measurements,
            "photons": photons, "objects": count_objects(truth), "size_m": round(size, 3),
            "watertight": bool(gt.is_watertight), "rows": rows}


def run(quick=False, scheduler="sync", out=None, scene=None, progress=True):
    """The section of benchmarks/run.py (``--only unseen``)."""
    shapes = SHAPES[:2] if quick else SHAPES
    resolution = 48 if quick else 128
    tasks = [dict(shape=s, detectors=((20, 14) if quick else CAPTURES[i % 4][0]),
                  measurements=CAPTURES[i % 4][1], photons=CAPTURES[i % 4][2],
                  resolution=resolution, n_samples=20_000 if quick else 100_000)
             for i, s in enumerate(shapes)]
    results = C.sweep(shape_task, tasks, scheduler=scheduler, progress=progress)
    table = []
    for r in results:
        for row in r["rows"]:
            table.append(dict(shape=r["shape"], capture=f"{r['detectors']}, K "
                              f"{r['measurements']}, {r['photons']:g} ph", **row,
                              objects=r["objects"]))
    print(f"\nshapes not tuned on, {resolution}^3 (default: `shadowcarve carve STACK --out "
          "MESH` as is):")
    C.table(table, ["shape", "capture", "setting", "method", "chamfer_mm", "hausdorff_mm",
                    "hausdorff_rel", "fscore_10mm", "iou", "components", "objects",
                    "wall_s"])
    return {"description": __doc__, "resolution": resolution, "captures": CAPTURES,
            "results": results}


#: resolutions of :func:`run_grids` (full run); the trim on the fine grid itself is run
#: beside the default where the default trims a coarse copy
GRIDS = (96, 128, 192, 256)


def run_grids(quick=False, scheduler="sync", out=None, scene=None, progress=True):
    """The section ``--only grids``: the default command at 96^3 to 256^3 on the six
    shapes of :data:`SHAPES` that carving reconstructs (the open shell and the three
    objects go to the minutes-long fit), each with its capture of :func:`run`; beside it
    at 192^3 and 256^3, ``trim_side=None``: the space no ray constrains trimmed on the
    fine grid itself, as before the trim worked on a copy of at most 128 voxels a side."""
    from shadowcarve.cleanup import TRIM_SIDE
    grids = (32, 48) if quick else GRIDS
    side = 40 if quick else TRIM_SIDE
    tasks = []
    for i, s in enumerate(SHAPES):
        if s in ("shell", "three") or (quick and i >= 2):
            continue
        runs = [("default", r, {}) for r in grids] + [
            ("trim on the fine grid", r, {"trim_side": None}) for r in grids if r > side]
        if quick:
            runs = [(n, r, dict(o, trim_side=side)) if n == "default" else (n, r, o)
                    for n, r, o in runs]
        tasks.append(dict(shape=s, detectors=((20, 14) if quick else CAPTURES[i % 4][0]),
                          measurements=CAPTURES[i % 4][1], photons=CAPTURES[i % 4][2],
                          resolution=None, n_samples=20_000 if quick else 100_000,
                          runs=runs))
    results = C.sweep(shape_task, tasks, scheduler=scheduler, progress=progress)
    table = [dict(shape=r["shape"], capture=f"{r['detectors']}, K {r['measurements']}, "
                  f"{r['photons']:g} ph", **row) for r in results for row in r["rows"]]
    print(f"\nthe default across grids (trimmed on at most {side} voxels a side) against "
          "trimming on the fine grid:")
    C.table(table, ["shape", "capture", "resolution", "setting", "trim_grid", "chamfer_mm",
                    "hausdorff_rel", "fscore_10mm", "iou", "components", "wall_s"])
    return {"description": run_grids.__doc__, "grids": grids, "trim_side": side,
            "captures": CAPTURES, "results": results}


def run_sparse(quick=False, scheduler="sync", out=None, scene=None, progress=True):
    """The section ``--only sparse``: the default command and the two other priors on
    the shapes of :data:`SPARSE_SHAPES` (those of :data:`SHAPES` that carving
    reconstructs, and a lumpy blob) with sparse detector grids (:data:`SPARSE`: 30 x 20
    at 20 photons, 20 x 14 at 300, one spot at a time), on the grid the default chooses
    (:func:`shadowcarve.pipeline.auto_resolution`: 64^3 or coarser there) and, beside it,
    at 128^3. There the thick rays are as wide as half the detectors' spacing, 17-25 mm
    at the detector wall, and cut the objects' rims on the finer grid."""
    shapes = SPARSE_SHAPES[-2:] if quick else SPARSE_SHAPES
    resolution = 48 if quick else None
    runs = None if quick else [(name, None, opts) for name, opts in PRIORS] + \
        [("default at 128^3", 128, {})]
    tasks = [dict(shape=s, detectors=d, measurements=k, photons=p, resolution=resolution,
                  n_samples=20_000 if quick else 100_000, runs=runs)
             for s in shapes for d, k, p in (SPARSE[1:] if quick else SPARSE)]
    results = C.sweep(shape_task, tasks, scheduler=scheduler, progress=progress)
    table = [dict(shape=r["shape"], capture=f"{r['detectors']}, K {r['measurements']}, "
                  f"{r['photons']:g} ph", **row, objects=r["objects"])
             for r in results for row in r["rows"]]
    print(f"\nsparse detector grids, {resolution or 'the default'} grid (default: "
          "`shadowcarve carve STACK --out MESH` as is), and the default at 128^3:")
    C.table(table, ["shape", "capture", "setting", "resolution", "method", "chamfer_mm",
                    "hausdorff_mm",
                    "hausdorff_rel", "fscore_10mm", "iou", "components", "objects",
                    "wall_s"])
    return {"description": run_sparse.__doc__, "resolution": resolution,
            "captures": SPARSE, "results": results}
