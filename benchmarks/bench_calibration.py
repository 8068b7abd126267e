"""Captures as an instrument records them: the default command before and after the
self-calibration (shadowcarve.calibration), on stacks written with known flaws.

Three of our own scenes (data_synth's figure of overlapping parts, a union of a box, a
bar and a ball built with trimesh, data_synth's blob; placed with place_in_volume),
40 x 28 detectors, 10 x 6 spots, dark 0.002 per bin, two captures: one spot per
measurement (K = 60) at 300 photons per mean segment, reconstructed at 128^3,
K = 4 at 30 photons and K = 1 (every spot on at once) at 300 photons, reconstructed at
64^3 (there the default fits the likelihood, about 75 s a stack at 128^3). Each flaw (data_synth.flaws) is rendered into the stack:
sync delays of 100, 200, 500 ps and 2 ns (the written t0 is late by them),
per-detector skews of 60 ps rms, spots 1 and 2.5 cm (rms) off their written positions,
2 % dead and 2 % hot detector points, and the object's own echoes (light it scatters on
to the detectors, a white Lambertian object: data_synth.echoes). Each stack is reconstructed exactly as
``shadowcarve carve STACK --out MESH`` does (``after``: the calibration on, as by
default) and with ``--calibrate none`` (``before``). Where the calibration applies
nothing and excludes no point, the stack it hands on is the same object, so ``after``
is ``before`` plus the calibration's time (not run twice).

Columns: decisions of gating against the true visibility (lit rays called shadowed,
shadowed rays called lit), GT recall (of the ground truth's voxels), Chamfer-L1 and
Hausdorff (mm, shadowcarve.metrics), the calibration's seconds and the whole
reconstruction's. The targets: after, against the same scene and capture
without flaws: Chamfer within 15 %, Hausdorff within 25 %, GT recall within 0.02. With
spots off their written positions the rays are other rays than the flawless stack's
(the visual hull they allow differs), so there the reference is the same capture (its
own counts) with its spots written where they are, reconstructed as written: what a
perfect calibration hands on; the table also gives the ratios to the
flawless stack, and the spots' distances to where they are. The calibration's time:
best of three on the clean per-spot stacks, at most 20 % of the default carve at 128^3
(which runs it).

A measured response (the 128 ps Gaussian with a 30 % / 200 ps diffusion tail, K = 4,
300 photons, 64^3, the stack saying only irf_fwhm and the response given as --irf):
the default against ``--method carve``.
"""

import os
import tempfile
import time

import numpy as np

import _common as C

SCENES = ("figure", "union", "blob")
#: (label, measurements K or None for one spot each, photons, resolution)
CAPTURES = (("per spot", None, 300.0, 128), ("K = 4", 4, 30.0, 64), ("K = 1", 1, 300.0, 64))
#: (label, data_synth.flaws.Flaws.random keywords)
FLAWS = (("calibrated", {}), ("sync delay 100 ps", {"sync_delay": 100e-12}),
         ("sync delay 200 ps", {"sync_delay": 200e-12}),
         ("sync delay 500 ps", {"sync_delay": 500e-12}),
         ("sync delay 2 ns", {"sync_delay": 2e-9}),
         ("skew 60 ps rms", {"skew_rms": 60e-12}),
         ("spots 1 cm off", {"spot_error_rms": 0.01}),
         ("spots 2.5 cm off", {"spot_error_rms": 0.025}),
         ("2 % dead + 2 % hot", {"dead_fraction": 0.02, "hot_fraction": 0.02}),
         ("object echoes, albedo 1", {"echo_albedo": 1.0}))
TARGETS = {"chamfer": 1.15, "hausdorff": 1.25, "recall": 0.02, "calibration_share": 0.20}


def make_scene(name):
    """One of :data:`SCENES` (unit size; placed in the volume later)."""
    import trimesh
    from data_synth import load_scene
    if name != "union":
        return load_scene(name)
    c = trimesh.creation
    return trimesh.util.concatenate([
        c.box((0.6, 0.45, 0.35)), c.capsule(height=0.7, radius=0.1)
        .apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
        .apply_translation((0.0, 0.0, 0.2)),
        c.icosphere(3, 0.25).apply_translation((0.1, 0.25, 0.3))])


def _score(rec, gt, truth, vis, n_samples):
    """Decisions, GT recall and the surface metrics of one reconstruction."""
    from shadowcarve.metrics import surface_metrics, volume_metrics
    state = rec.rays.state
    row = {"lit_called_shadowed": int(np.sum((state < 0) & vis)),
           "shadowed_called_lit": int(np.sum((state > 0) & ~vis)),
           "recall": round(volume_metrics(rec.occupied, truth)["recall"], 4),
           "method": rec.settings.get("method"),
           "calibration": rec.settings.get("calibration")}
    if rec.mesh is None:
        return dict(row, chamfer_mm=float("nan"), hausdorff_mm=float("nan"))
    m = surface_metrics(rec.mesh, gt, n_samples=n_samples)
    return dict(row, chamfer_mm=round(1e3 * m["chamfer_l1"], 2),
                hausdorff_mm=round(1e3 * m["hausdorff"], 1))


def _run(stack, resolution, gt, vis, n_samples, **options):
    """The default command on a stack: its scores and seconds, or why it was refused."""
    from shadowcarve.errors import InputError
    from shadowcarve.metrics import grid_occupancy
    from shadowcarve.pipeline import reconstruct
    t = time.perf_counter()
    try:
        rec = reconstruct(stack, resolution=resolution, **options)
    except InputError as err:
        return {"refused": str(err), "wall_s": round(time.perf_counter() - t, 2)}, None
    wall = time.perf_counter() - t
    row = _score(rec, gt, grid_occupancy(gt, rec.grid), vis, n_samples)
    return dict(row, calibration_s=round(rec.timings.get("calibration", 0.0), 3),
                wall_s=round(wall, 2)), rec


def flaw_task(scene, capture, flaws, n_samples, detectors=(40, 28), seed=0):
    """Every flaw of :data:`FLAWS` (``flaws``: their labels) on one scene and capture,
    before and after the calibration (a run_sweep task)."""
    from data_synth import Flaws, TwoWallSetup, grouped_patterns, place_in_volume, synthesize
    from shadowcarve.io import read_stack
    label, K, photons, resolution = capture
    g = TwoWallSetup(detector_grid=tuple(detectors)).geometry()
    gt = place_in_volume(make_scene(scene), g.volume_min, g.volume_max)
    patterns = None if K is None else grouped_patterns(g.n_spots, K)
    rows, timing = [], None
    with tempfile.TemporaryDirectory() as folder:
        for n, (name, kw) in enumerate(f for f in FLAWS if f[0] in flaws):
            path = os.path.join(folder, f"s{n}.npz")
            flaw = Flaws.random(g, 11 + n, **kw) if kw else None
            synthesize(gt, g, path, patterns=patterns, photons=photons, dark=0.002,
                       seed=int(seed) % 2**31 + n, progress=False, flaws=flaw)
            vis = np.load(path[:-4] + ".visibility.npy")
            with read_stack(path) as stack:
                before, _ = _run(stack, resolution, gt, vis, n_samples, calibrate="none")
                from shadowcarve.calibration import calibrate_stack
                t = time.perf_counter()
                cal = calibrate_stack(stack)
                seconds = time.perf_counter() - t
                if cal.changes_stack:
                    after, _ = _run(stack, resolution, gt, vis, n_samples, calibrate=cal)
                    after["calibration_s"] = round(seconds, 3)
                    after["wall_s"] = round(after["wall_s"] + seconds, 2)
                else:
                    after = dict(before, calibration="none", calibration_s=round(seconds, 3),
                                 wall_s=round(before.get("wall_s", 0.0) + seconds, 2),
                                 note="nothing to apply: the same stack")
                if name == "calibrated" and K is None:
                    timing = _timing(stack, resolution)
            row = {"flaw": name, "before": before, "after": after,
                   "applied": list(cal.applied), "delay_ps": round(cal.delay * 1e12, 2),
                   "dead": int(cal.dead.sum()), "hot": int(cal.hot.sum()),
                   "excluded": int(cal.excluded.sum()), "clear_pulses": cal.rays}
            if flaw is not None and flaw.laser_points is not None:
                row["spot_error_mm"] = _spot_errors(cal, g, flaw)
                with read_stack(path) as stack:
                    row["oracle"] = _oracle(stack, gt, flaw, vis, resolution, n_samples)
            rows.append(row)
    out = {"scene": scene, "capture": label, "resolution": resolution, "rows": rows}
    return dict(out, timing=timing) if K is None and "calibrated" in flaws else out


def _spot_errors(cal, geometry, flaw):
    """Rms and largest distance (mm) of the spots to where they really are, as written and
    as calibrated."""
    written = np.linalg.norm(geometry.laser_points - flaw.laser_points, axis=1)
    after = np.linalg.norm(cal.laser_points - flaw.laser_points, axis=1)
    return {"written_rms": round(1e3 * float(np.sqrt(np.mean(written ** 2))), 2),
            "calibrated_rms": round(1e3 * float(np.sqrt(np.mean(after ** 2))), 2),
            "calibrated_max": round(1e3 * float(after.max()), 2)}


def _oracle(stack, gt, flaw, vis, resolution, n_samples):
    """The same capture (its own counts) with its spots written where the flaw put them:
    what a perfect calibration hands on; reconstructed as written."""
    from dataclasses import replace
    exact = stack.with_transients(stack.transients, geometry=replace(
        stack.geometry, laser_points=flaw.laser_points))
    return _run(exact, resolution, gt, vis, n_samples, calibrate="none")[0]


def _timing(stack, resolution, repeats=3):
    """Best of ``repeats``: the calibration alone and the default carve (which runs it)."""
    from shadowcarve.calibration import calibrate_stack
    from shadowcarve.pipeline import reconstruct
    best = {"calibration_s": np.inf, "default_carve_s": np.inf}
    for _ in range(repeats):
        t = time.perf_counter()
        calibrate_stack(stack)
        best["calibration_s"] = min(best["calibration_s"], time.perf_counter() - t)
        t = time.perf_counter()
        reconstruct(stack, resolution=resolution, progress=False)
        best["default_carve_s"] = min(best["default_carve_s"], time.perf_counter() - t)
    return {k: round(v, 3) for k, v in best.items()}


def response_task(scene, n_samples, detectors=(40, 28), seed=5):
    """A measured response given as --irf (K = 4, 300 photons, 64^3): the default
    against ``--method carve``."""
    from data_synth import TwoWallSetup, grouped_patterns, place_in_volume, synthesize
    from shadowcarve.io import read_stack
    from shadowcarve.response import Response
    g = TwoWallSetup(detector_grid=tuple(detectors)).geometry()
    gt = place_in_volume(make_scene(scene), g.volume_min, g.volume_max)
    response = Response.spad(128e-12, 8e-12, 0.3, 200e-12)
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        path = os.path.join(folder, "tail.npz")
        synthesize(gt, g, path, patterns=grouped_patterns(g.n_spots, 4), photons=300.0,
                   dark=0.002, seed=seed, progress=False, response=response,
                   record_response=False)
        vis = np.load(path[:-4] + ".visibility.npy")
        with read_stack(path) as raw:
            stack = raw.with_response(response)
            for name, opts in (("default (--irf)", {}),
                               ("--method carve (--irf)", {"method": "carve"})):
                row, _ = _run(stack, 64, gt, vis, n_samples, **opts)
                rows.append(dict(row, setting=name, method=row.get("method") or "carve"))
    return {"scene": scene, "rows": rows}


def _applied(row):
    """What the calibration changed, as text."""
    parts = list(row["applied"]) + ([f"{row['excluded']} bad points"] if row["excluded"]
                                    else [])
    return ", ".join(parts)


def _flat(results):
    """One table row per scene, capture, flaw and before / after."""
    out = []
    for r in results:
        for row in r["rows"]:
            for when in ("before", "after"):
                x = row[when]
                out.append({"scene": r["scene"], "capture": r["capture"], "flaw": row["flaw"],
                            "run": when, "lit->shadowed": x.get("lit_called_shadowed", "-"),
                            "shadowed->lit": x.get("shadowed_called_lit", "-"),
                            "recall": x.get("recall", "-"),
                            "chamfer_mm": x.get("chamfer_mm", "-"),
                            "hausdorff_mm": x.get("hausdorff_mm", "-"),
                            "calibration_s": x.get("calibration_s", "-"),
                            "wall_s": x.get("wall_s", "-"),
                            "applied": _applied(row) if when == "after" else "",
                            "note": "refused" if "refused" in x else x.get("note", "")})
    return out


def verdicts(results):
    """Each flawed stack's ``after`` against the calibrated stack of its scene and
    capture (:data:`TARGETS`), and the calibration's share of the default carve."""
    out = []
    for r in results:
        clean = next(x["after"] for x in r["rows"] if x["flaw"] == "calibrated")
        for row in r["rows"]:
            a = row["after"]
            # spots off: the rays are other rays than the clean stack's; the reference is
            # the same capture with its spots written where they are
            ref = row.get("oracle", clean)
            if "refused" in a or "refused" in ref:
                out.append({"scene": r["scene"], "capture": r["capture"], "flaw": row["flaw"],
                            "pass": False, "why": "refused"})
                continue
            c = a["chamfer_mm"] / ref["chamfer_mm"]
            h = a["hausdorff_mm"] / ref["hausdorff_mm"]
            dr = a["recall"] - ref["recall"]
            ok = c <= TARGETS["chamfer"] and h <= TARGETS["hausdorff"] and \
                abs(dr) <= TARGETS["recall"]
            out.append({"scene": r["scene"], "capture": r["capture"], "flaw": row["flaw"],
                        "reference": "spots written" if "oracle" in row else "calibrated",
                        "chamfer_ratio": round(c, 3), "hausdorff_ratio": round(h, 3),
                        "recall_change": round(dr, 4), "pass": bool(ok),
                        "chamfer_to_clean": round(a["chamfer_mm"] / clean["chamfer_mm"], 3),
                        "recall_to_clean": round(a["recall"] - clean["recall"], 4)})
    return out


def cost(results):
    """On the clean per-spot stacks (best of three each): the calibration's seconds, the
    default carve's (which runs it) and the calibration's share of it; also its seconds
    over the rest of the carve."""
    out = []
    for r in results:
        if "timing" not in r:
            continue
        cal, carve = r["timing"]["calibration_s"], r["timing"]["default_carve_s"]
        out.append({"scene": r["scene"], "calibration_s": cal, "default_carve_s": carve,
                    "share": round(cal / carve, 3),
                    "over_the_rest": round(cal / max(carve - cal, 1e-9), 3)})
    return out


def run(quick=False, scheduler="sync", out=None, scene=None, progress=True):
    """The section of benchmarks/run.py (``--only calibration``)."""
    scenes = SCENES[:1] if quick else SCENES
    flaws = ([f[0] for f in FLAWS if f[0] in ("calibrated", "sync delay 200 ps",
                                              "skew 60 ps rms", "2 % dead + 2 % hot")]
             if quick else [f[0] for f in FLAWS])
    captures = (("per spot", None, 300.0, 48), ("K = 4", 4, 30.0, 32)) if quick else CAPTURES
    detectors = (20, 14) if quick else (40, 28)
    n_samples = 20_000 if quick else 100_000
    tasks = [dict(scene=s, capture=c, flaws=flaws, n_samples=n_samples,
                  detectors=detectors) for s in scenes for c in captures]
    results = C.sweep(flaw_task, tasks, scheduler=scheduler, progress=progress)
    print("\nthe default command before (--calibrate none) and after (as by default):")
    C.table(_flat(results), ["scene", "capture", "flaw", "run", "lit->shadowed",
                             "shadowed->lit", "recall", "chamfer_mm", "hausdorff_mm",
                             "calibration_s", "wall_s", "applied", "note"])
    checks = verdicts(results)
    print("\nafter, against the calibrated stack of the same scene and capture (targets: "
          "Chamfer x1.15, Hausdorff x1.25, recall +-0.02); with spots off, against the same "
          "capture with its spots written where they are (a perfect calibration; "
          "to_clean: against the flawless stack, whose rays are others):")
    C.table(checks, ["scene", "capture", "flaw", "reference", "chamfer_ratio",
                     "hausdorff_ratio", "recall_change", "pass", "chamfer_to_clean",
                     "recall_to_clean"])
    spots = [{"scene": r["scene"], "capture": r["capture"], "flaw": x["flaw"],
              **x["spot_error_mm"], "oracle_recall": x["oracle"].get("recall"),
              "oracle_chamfer_mm": x["oracle"].get("chamfer_mm"),
              "oracle_hausdorff_mm": x["oracle"].get("hausdorff_mm")}
             for r in results for x in r["rows"] if "oracle" in x]
    if spots:
        print("\nspots off: their distance to where they are (mm), as written and as "
              "calibrated, and the capture with them written (the reference above):")
        C.table(spots, ["scene", "capture", "flaw", "written_rms", "calibrated_rms",
                        "calibrated_max", "oracle_recall", "oracle_chamfer_mm",
                        "oracle_hausdorff_mm"])
    shares = cost(results)
    print("\nthe calibration's share of the default carve of a clean per-spot stack (which "
          f"runs it; best of three each; target <= {TARGETS['calibration_share']:.0%}):")
    C.table(shares, ["scene", "calibration_s", "default_carve_s", "share", "over_the_rest"])
    tails = C.sweep(response_task, [dict(scene=s, n_samples=n_samples,
                                         detectors=detectors) for s in scenes],
                    scheduler=scheduler, progress=progress)
    print("\na measured response (30 % / 200 ps tail) given as --irf, K = 4, 300 photons, "
          "64^3:")
    C.table([dict(scene=r["scene"], **x) for r in tails for x in r["rows"]],
            ["scene", "setting", "method", "recall", "chamfer_mm", "hausdorff_mm",
             "lit_called_shadowed", "shadowed_called_lit", "wall_s"])
    return {"description": __doc__, "captures": captures, "flaws": FLAWS,
            "targets": TARGETS, "results": results, "verdicts": checks, "cost": shares,
            "response": tails,
            "passed": sum(v["pass"] for v in checks), "checked": len(checks)}
