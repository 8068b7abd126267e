"""Low light: the plain command and each method from 300 photons per ray down to one.

For each of three scenes (a figure, a union of overlapping parts, a blob) between the
walls (40 x 28 detectors, 10 x 6 spots, dark 0.002 per bin) and each capture (one spot
per measurement, and K = 4 measurements of 15 spots each), stacks are synthesised at
every photon level of :data:`PHOTONS` (the brightest ray's expectation; most lit rays get
50-100 % of it) and reconstructed at 64^3 by the plain command (``shadowcarve carve``
as a newcomer types it), ``--method carve`` and ``--method likelihood``: Chamfer-L1 to
the ground truth, GT recall on the voxel grid (the share of the object's voxels kept),
wall time. A mesh that is missing ("nothing is occupied") scores recall 0.

Checks (the targets of the low-light work): per spot, the plain command returns a mesh
at every level and is never worse than ``--method carve`` on the same stack (Chamfer
within 5 %, recall within 0.02); at 2 photons per spot and at 8 photons at K = 4, GT
recall >= 0.9 and Chamfer <= 2 x the same scene's 300-photon result.

Every per-spot stack, and at K = 4 those at 8 and 300 photons, is also reconstructed
with no resolution given, the plain command and ``--method carve`` exactly as typed (the
grid they choose: 128^3 on these detectors, 64^3 for the likelihood fit below
``LOW_LIGHT_PHOTONS``), and checked the same way against each other and the as-typed
300-photon result.

Usage: python benchmarks/run.py --only lowlight [--quick]
   or: python benchmarks/bench_lowlight.py [--quick]
"""

import os
import tempfile
import time

import _common as C
from bench_calibration import make_scene

SCENES = ("figure", "union", "blob")
#: (label, measurements K or None for one spot each, photon levels)
CAPTURES = (("per spot", None, (1.0, 2.0, 3.0, 5.0, 10.0, 30.0, 300.0)),
            ("K = 4", 4, (1.0, 2.0, 3.0, 5.0, 8.0, 10.0, 30.0, 300.0)))
QUICK_CAPTURES = (("per spot", None, (2.0, 300.0)),)
METHODS = (("plain", None), ("carve", "carve"), ("likelihood", "likelihood"))
#: the same commands with no resolution given: per spot at every level, at K = 4 at the
#: level of BOUNDS and 300 photons
AS_TYPED = (("plain as typed", None), ("carve as typed", "carve"))
#: (capture, photons) where the bounds apply: recall and Chamfer against 300 photons
BOUNDS = {("per spot", 2.0), ("K = 4", 8.0)}
MIN_RECALL, MAX_CHAMFER_RATIO = 0.9, 2.0
#: "never worse than --method carve": Chamfer within this factor, recall within this
NOT_WORSE = (1.05, 0.02)


def _row(rec, gt, n_samples, seconds):
    from shadowcarve.metrics import grid_occupancy, surface_metrics, volume_metrics
    row = {"seconds": round(seconds, 2), "chosen": str(rec.settings.get("method", ""))}
    truth = grid_occupancy(gt, rec.grid)
    row["recall"] = round(volume_metrics(rec.occupied, truth)["recall"], 4)
    if rec.mesh is None:
        return dict(row, chamfer_mm=float("nan"), mesh=False)
    m = surface_metrics(rec.mesh, gt, n_samples=n_samples)
    return dict(row, chamfer_mm=round(1e3 * m["chamfer_l1"], 2), mesh=True)


def lowlight_task(scene, capture, detectors, resolution, n_samples, seed=4):
    """Every photon level of one scene and capture, each method (a run_sweep task)."""
    from data_synth import TwoWallSetup, grouped_patterns, place_in_volume, synthesize
    from shadowcarve.errors import InputError
    from shadowcarve.io import read_stack
    from shadowcarve.pipeline import reconstruct
    label, K, levels = capture
    g = TwoWallSetup(detector_grid=tuple(detectors)).geometry()
    gt = place_in_volume(make_scene(scene), g.volume_min, g.volume_max)
    patterns = None if K is None else grouped_patterns(g.n_spots, K)
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        for n, photons in enumerate(levels):
            path = os.path.join(folder, f"s{n}.npz")
            synthesize(gt, g, path, patterns=patterns, photons=photons, dark=0.002,
                       seed=seed + n, progress=False, write_ground_truth=False)
            typed = AS_TYPED if K is None or (label, photons) in BOUNDS or \
                photons == 300.0 else ()
            with read_stack(path) as stack:
                for name, method in METHODS + typed:
                    options = {} if method is None else {"method": method}
                    if name.endswith("as typed"):
                        options["resolution"] = None
                    t = time.perf_counter()
                    try:
                        rec = reconstruct(stack, **{"resolution": resolution, **options},
                                          progress=False)
                    except InputError as err:   # "nothing is occupied" and the like
                        rows.append({"photons": photons, "method": name, "mesh": False,
                                     "recall": 0.0, "chamfer_mm": float("nan"),
                                     "seconds": round(time.perf_counter() - t, 2),
                                     "chosen": "", "note": str(err)[:80]})
                        continue
                    row = _row(rec, gt, n_samples, time.perf_counter() - t)
                    rows.append(dict(row, photons=photons, method=name,
                                     resolution=max(rec.grid.shape)))
    return {"scene": scene, "capture": label, "rows": rows}


def checks(results, names=("plain", "carve")):
    """The targets of the module notes, one row per (scene, capture, photons), of the
    plain command and ``--method carve`` as ``names`` say (the 64^3 rows, or those as
    typed)."""
    out = []
    for r in results:
        by = {(x["photons"], x["method"]): x for x in r["rows"]}
        top = by.get((300.0, names[0]))
        for photons in sorted({x["photons"] for x in r["rows"]
                               if x["method"] == names[0]}):
            plain, carve = by[(photons, names[0])], by[(photons, names[1])]
            row = {"scene": r["scene"], "capture": r["capture"], "photons": photons,
                   "mesh": plain["mesh"]}
            if carve["mesh"]:
                row["not_worse"] = bool(plain["mesh"] and plain["chamfer_mm"] <= NOT_WORSE[0]
                                        * carve["chamfer_mm"] and plain["recall"] >=
                                        carve["recall"] - NOT_WORSE[1])
            else:
                row["not_worse"] = True
            if (r["capture"], photons) in BOUNDS and top is not None and top["mesh"]:
                ratio = plain["chamfer_mm"] / top["chamfer_mm"] if plain["mesh"] else \
                    float("inf")
                row["chamfer_ratio"] = round(ratio, 3)
                row["bounds"] = bool(plain["recall"] >= MIN_RECALL and
                                     ratio <= MAX_CHAMFER_RATIO)
            out.append(row)
    return out


def _plot(results, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    captures = [c for c in dict.fromkeys(r["capture"] for r in results)]
    fig, axes = plt.subplots(2, len(captures), figsize=(1.0 + 6.0 * len(captures), 8.0),
                             squeeze=False)
    styles = {"plain": "-", "carve": "--", "likelihood": ":"}
    colours = dict(zip(SCENES, ("tab:blue", "tab:orange", "tab:green")))
    for j, cap in enumerate(captures):
        for r in (r for r in results if r["capture"] == cap):
            for name, _ in METHODS:
                rows = sorted((x for x in r["rows"] if x["method"] == name),
                              key=lambda x: x["photons"])
                p = [x["photons"] for x in rows]
                kw = dict(ls=styles[name], color=colours.get(r["scene"]), marker="o", ms=3,
                          label=f"{r['scene']}, {name}")
                axes[0, j].plot(p, [x["chamfer_mm"] for x in rows], **kw)
                axes[1, j].plot(p, [x["recall"] for x in rows], **kw)
        axes[0, j].set_title(cap)
        for i, label in enumerate(("Chamfer-L1 to the ground truth (mm)",
                                   "GT recall (share of the object's voxels kept)")):
            axes[i, j].set_xscale("log")
            axes[i, j].set_xlabel("photons of the brightest ray (expected counts)")
            axes[i, j].set_ylabel(label)
            axes[i, j].grid(True, alpha=0.3)
        axes[1, j].set_ylim(0.0, 1.02)
    axes[0, 0].legend(fontsize=7, ncol=1)
    fig.suptitle("Low light: the plain command (solid), --method carve (dashed),\n"
                 "--method likelihood (dotted)")
    fig.subplots_adjust(left=0.7 / fig.get_figwidth() * 1.4, right=0.98, bottom=0.08,
                        top=0.88, hspace=0.3, wspace=0.25)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run(quick=False, scheduler="sync", out=None, scene=None, progress=True):
    """The section of benchmarks/run.py (``--only lowlight``)."""
    del scene
    scenes = SCENES[:1] if quick else SCENES
    captures = QUICK_CAPTURES if quick else CAPTURES
    detectors, resolution = ((20, 14), 32) if quick else ((40, 28), 64)
    n_samples = 20_000 if quick else 100_000
    tasks = [dict(scene=s, capture=c, detectors=detectors, resolution=resolution,
                  n_samples=n_samples) for s in scenes for c in captures]
    results = C.sweep(lowlight_task, tasks, scheduler=scheduler, progress=progress)
    rows = [dict(x, scene=r["scene"], capture=r["capture"]) for r in results
            for x in r["rows"]]
    print(f"\nevery method at every photon level ({detectors[0]} x {detectors[1]} "
          f"detectors, 10 x 6 spots, {resolution}^3):")
    C.table([x for x in rows if not x["method"].endswith("as typed")],
            ["scene", "capture", "photons", "method", "chosen", "mesh", "recall",
             "chamfer_mm", "seconds"])
    verdict = checks(results)
    print(f"\nthe plain command against --method carve (Chamfer within "
          f"{NOT_WORSE[0]:.2f} x, recall within {NOT_WORSE[1]}) and, at 2 photons per "
          f"spot and 8 at K = 4, recall >= {MIN_RECALL} and Chamfer <= "
          f"{MAX_CHAMFER_RATIO:g} x the 300-photon result:")
    C.table(verdict, ["scene", "capture", "photons", "mesh", "not_worse", "chamfer_ratio",
                      "bounds"])
    typed = [x for x in rows if x["method"].endswith("as typed")]
    verdict_typed = checks(results, tuple(name for name, _ in AS_TYPED))
    print("\nthe same stacks, no resolution given (the commands exactly as typed), and the "
          "same checks against --method carve as typed and the as-typed 300-photon result:")
    C.table(typed, ["scene", "capture", "photons", "method", "resolution", "chosen",
                    "mesh", "recall", "chamfer_mm", "seconds"])
    C.table(verdict_typed, ["scene", "capture", "photons", "mesh", "not_worse",
                            "chamfer_ratio", "bounds"])
    png = os.path.join(out or C.RESULTS, "lowlight" + ("_quick" if quick else "") + ".png")
    _plot(results, png)
    print("wrote", png)
    return {"description": __doc__, "results": results, "checks": verdict,
            "checks_as_typed": verdict_typed,
            "detectors": detectors, "resolution": resolution}


def main():
    """Run this section alone (the options of benchmarks/run.py, the same files)."""
    C.section_main("lowlight", run, "bench_lowlight.py")


if __name__ == "__main__":
    main()
