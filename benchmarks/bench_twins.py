"""Twins: objects that give the same stack (or nearly), and which prior suits each.

What the space no ray constrains holds is a shape prior (docs/carving.md). This section
measures that on pairs of objects built by :mod:`data_synth.twins` at the volume centre,
facing the walls (10 x 6 spots one at a time, 1000 photons, dark 0.002, 128^3):

- a ball of radius 0.18 m and its zone ``|x| <= R sin(tilt)`` (tilt: the steepest segment
  passing within R of the centre): the same blocked segments, so the same stack;
- the ball and a thinner zone, ``|x| <= 0.65 R sin(tilt)``: on these captures' rays it
  also blocks exactly the ball's segments (exact ray casting, checked each run: the
  steepest rays do not pass near the caps), though the bound does not promise it;
- a coin of radius 0.2 m, 3 cm thick, and the coin with a lens of its rim (rim angle
  3 degrees below ``90 - tilt``): the same stack;
- the ball and a coin of radius 0.185 m, 3 cm thick: stacks that differ in a few percent
  of the shadowed rays, all at the rim.

Each object's stack is synthesised with the same seed and reconstructed with
:func:`shadowcarve.pipeline.reconstruct` as ``shadowcarve carve STACK --out MESH`` does
(``default``: the ``midway`` prior), then with ``unconstrained='inner'`` and ``'hull'``;
each mesh is scored against that object (Chamfer-L1, Hausdorff, in mm). The summary
gives, per object, the best of the three and the default over it. For a pair with the
same stack every method returns one mesh M for both objects A and B, and the triangle
inequality of the Hausdorff distance, H(M, A) + H(M, B) >= H(A, B), bounds what any
method can do: on one of the two, M's Hausdorff distance is at least
H(A, B) / (best_A + best_B) times the best of the three priors' (``any_mesh_at_least``).
"""

import hashlib
import os
import tempfile
import time

import numpy as np

import _common as C
from bench_unseen import PRIORS

#: the objects: name -> (builder name, arguments); lengths in metres
BALL_RADIUS, COIN_RADIUS, COIN_THICKNESS, NEAR_RADIUS = 0.18, 0.2, 0.03, 0.185
THIN_ZONE = 0.65    # of R sin(tilt)
PAIRS = (("ball / its zone", "ball", "zone", "twin (proved)"),
         ("ball / a thinner zone", "ball", "thin zone", "twin (cast)"),
         ("coin / coin with lens", "coin", "lens", "twin (proved)"),
         ("ball / coin", "ball", "small coin", "near twin"))


def _objects(geometry):
    from data_synth.twins import ball_zone, coin, disc_lens, max_tilt
    lp, dp = geometry.laser_points, geometry.detector_points
    tilt_ball = max_tilt(lp, dp, (0, 0, 0), BALL_RADIUS)
    tilt_coin = max_tilt(lp, dp, (0, 0, 0), COIN_RADIUS)
    return {"ball": ball_zone(BALL_RADIUS, BALL_RADIUS * (1 - 1e-9)),
            "zone": ball_zone(BALL_RADIUS, BALL_RADIUS * np.sin(tilt_ball)),
            "thin zone": ball_zone(BALL_RADIUS, THIN_ZONE * BALL_RADIUS * np.sin(tilt_ball)),
            "coin": coin(COIN_RADIUS, COIN_THICKNESS),
            "lens": disc_lens(COIN_RADIUS, COIN_THICKNESS,
                              np.pi / 2 - tilt_coin - np.radians(3)),
            "small coin": coin(NEAR_RADIUS, COIN_THICKNESS)}, np.degrees(tilt_ball)


def twin_task(detectors, resolution, n_samples, seed=0):
    """Every object's stack, the three priors on it, scores (a run_sweep task)."""
    from data_synth import TwoWallSetup, synthesize
    from shadowcarve.geometry import segments_blocked
    from shadowcarve.io import read_stack
    from shadowcarve.metrics import surface_metrics
    from shadowcarve.pipeline import reconstruct
    g = TwoWallSetup(detector_grid=tuple(detectors)).geometry()
    objects, tilt = _objects(g)
    blocked, digest, rows = {}, {}, []
    with tempfile.TemporaryDirectory() as folder:
        for name, mesh in objects.items():
            blocked[name] = segments_blocked(mesh, g.laser_points, g.detector_points)
            path = os.path.join(folder, "s.npz")
            synthesize(mesh, g, path, photons=1000.0, dark=0.002, seed=int(seed) % 2**31,
                       progress=False)
            with read_stack(path) as stack:
                digest[name] = hashlib.sha1(np.ascontiguousarray(
                    np.asarray(stack.transients)).tobytes()).hexdigest()
                for setting, opts in PRIORS:
                    t = time.perf_counter()
                    rec = reconstruct(stack, resolution=resolution, **opts)
                    wall = time.perf_counter() - t
                    m = surface_metrics(rec.mesh, mesh, n_samples=n_samples)
                    rows.append({"object": name, "setting": setting,
                                 "chamfer_mm": round(1e3 * m["chamfer_l1"], 2),
                                 "hausdorff_mm": round(1e3 * m["hausdorff"], 1),
                                 "wall_s": round(wall, 2)})
    pairs = []
    for label, a, b, kind in PAIRS:
        best = [min(r["hausdorff_mm"] for r in rows if r["object"] == o) for o in (a, b)]
        apart = 1e3 * surface_metrics(objects[a], objects[b], n_samples=n_samples)["hausdorff"]
        same = digest[a] == digest[b]
        pairs.append({"pair": label, "kind": kind,
                      "differing_rays": int((blocked[a] != blocked[b]).sum()),
                      "shadowed_rays": int(blocked[a].sum()), "same_stack": same,
                      "apart_hausdorff_mm": round(apart, 1),
                      "best_hausdorff_mm": f"{best[0]:g} / {best[1]:g}",
                      "any_mesh_at_least": round(apart / sum(best), 2) if same else None})
    return {"detectors": f"{detectors[0]}x{detectors[1]}", "tilt_deg": round(tilt, 1),
            "pairs": pairs, "rows": rows}


def _summary(result):
    out = []
    for obj in dict.fromkeys(r["object"] for r in result["rows"]):
        rows = [r for r in result["rows"] if r["object"] == obj]
        best = min(rows, key=lambda r: r["chamfer_mm"])
        default = next(r for r in rows if r["setting"] == "default")
        out.append({"detectors": result["detectors"], "object": obj,
                    **{r["setting"]: r["chamfer_mm"] for r in rows},
                    "best": best["setting"],
                    "default_over_best": round(default["chamfer_mm"] / best["chamfer_mm"], 3)})
    return out


def run(quick=False, scheduler="sync", out=None, scene=None, progress=True):
    """The section of benchmarks/run.py (``--only twins``)."""
    resolution = 48 if quick else 128
    grids = ((20, 14),) if quick else ((80, 55), (40, 28))
    tasks = [dict(detectors=d, resolution=resolution,
                  n_samples=20_000 if quick else 100_000) for d in grids]
    results = C.sweep(twin_task, tasks, scheduler=scheduler, progress=progress)
    print(f"\npairs of objects and their stacks (steepest ray near the ball "
          f"{results[0]['tilt_deg']} degrees from the walls' normal):")
    C.table([dict(detectors=r["detectors"], **p) for r in results for p in r["pairs"]],
            ["detectors", "pair", "kind", "differing_rays", "shadowed_rays", "same_stack",
             "apart_hausdorff_mm", "best_hausdorff_mm", "any_mesh_at_least"])
    print(f"\neach object's own stack, {resolution}^3, Chamfer-L1 mm to that object "
          "(default: `shadowcarve carve STACK --out MESH` as is, the midway prior):")
    summary = [row for r in results for row in _summary(r)]
    C.table(summary, ["detectors", "object"] + [name for name, _ in PRIORS]
            + ["best", "default_over_best"])
    print("\nall rows:")
    C.table([dict(detectors=r["detectors"], **row) for r in results for row in r["rows"]],
            ["detectors", "object", "setting", "chamfer_mm", "hausdorff_mm", "wall_s"])
    return {"description": __doc__, "resolution": resolution, "results": results,
            "summary": summary}
