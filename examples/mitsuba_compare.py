"""Path-traced (Mitsuba 3 + mitransient) vs analytic two-bounce transients of one scene.

Renders the same scene with both synthesizers (same geometry, bins, t0 and IRF) and
compares, per segment l -> s:

(a) arrival times: centroid of each lit segment's direct pulse (within its +-3 sigma
    gate) in the Mitsuba direct-only render vs the analytic stack and the path time;
(b) intensities: gated counts Mitsuba / analytic after one global least-squares scale,
    against the analytic 'lambertian' and 'inverse_square' radiance models;
(c) shadow masks: Mitsuba's visibility (gated counts / unoccluded Lambertian prediction >
    0.5) vs the analytic ray-cast visibility, and shadowcarve.gating decisions on both;
(d) the object's own reflections (max_depth 3 minus max_depth 2): share of the energy,
    share outside the direct gates, late light after the window, and how bright it gets
    inside the gates of shadowed segments;
(e) path-tracing noise: two renders with different seeds;
then carves both (exact on expected counts, robust on Poisson draws) and compares the
carvings with each other and with the ground truth.

Needs the optional extra: pip install 'shadowcarve[mitsuba]' plus a system LLVM newer
than 15, 19 tested (see docs/mitsuba.md).

Usage: python examples/mitsuba_compare.py [--scene sphere] [--json PATH] [--quiet]
"""

import argparse
import json
import os
import platform
import sys
import tempfile
import time

import numpy as np
from scipy.special import ndtr

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from data_synth import (TwoWallSetup, make_scene, place_in_volume,  # noqa: E402
                        segment_visibility, synthesize)
from data_synth.mitsuba import render_mitsuba  # noqa: E402
from shadowcarve import path_times, radiance_weights, read_stack  # noqa: E402
from shadowcarve.carve import carve_stack  # noqa: E402
from shadowcarve.gating import gate_stack, irf_sigma  # noqa: E402
from shadowcarve.metrics import grid_occupancy, volume_metrics  # noqa: E402

GATE = 3.0  # gate half-width, IRF sigmas


def gated(stack, gate=GATE):
    """Per segment of a one-spot-per-measurement stack: gated counts, centroid, gate mass.

    Returns
    -------
    total : (L, S) float
        Counts in the bins overlapping ``tau +- gate * sigma``.
    centroid : (L, S) float
        Count-weighted mean bin centre over those bins, seconds.
    mass : (L, S) float
        Fraction of a unit pulse at ``tau`` inside those bins.
    """
    tau = path_times(stack.geometry)
    sigma = irf_sigma(stack.irf_fwhm)
    bw, t0, T = stack.bin_width, stack.t0, stack.n_bins
    lo = np.clip(np.floor((tau - gate * sigma - t0) / bw).astype(int), 0, T)
    hi = np.clip(np.floor((tau + gate * sigma - t0) / bw).astype(int) + 1, 0, T)
    centers = t0 + (np.arange(T) + 0.5) * bw
    total = np.zeros(tau.shape)
    first = np.zeros(tau.shape)
    for k in range(stack.n_measurements):
        (l,) = stack.spots_on(k)
        n = np.asarray(stack.transients[k], dtype=np.float64)
        c0 = np.concatenate([np.zeros((n.shape[0], 1)), np.cumsum(n, axis=1)], axis=1)
        c1 = np.concatenate([np.zeros((n.shape[0], 1)), np.cumsum(n * centers, axis=1)],
                            axis=1)
        rows = np.arange(n.shape[0])
        total[l] = c0[rows, hi[l]] - c0[rows, lo[l]]
        first[l] = c1[rows, hi[l]] - c1[rows, lo[l]]
    with np.errstate(invalid="ignore", divide="ignore"):
        centroid = first / total
    mass = ndtr((t0 + hi * bw - tau) / sigma) - ndtr((t0 + lo * bw - tau) / sigma)
    return total, centroid, mass


def gate_mask(stack, gate=GATE):
    """(K, S, T) bool: bins inside any direct gate of the transient."""
    tau = path_times(stack.geometry)
    sigma = irf_sigma(stack.irf_fwhm)
    centers = stack.t0 + (np.arange(stack.n_bins) + 0.5) * stack.bin_width
    half = gate * sigma + 0.5 * stack.bin_width
    mask = np.zeros((stack.n_measurements, stack.n_detectors, stack.n_bins), bool)
    for k in range(stack.n_measurements):
        for l in stack.spots_on(k):
            mask[k] |= np.abs(centers[None, :] - tau[l][:, None]) <= half
    return mask


def stats(x):
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return {"mean": float(x.mean()), "std": float(x.std()), "min": float(x.min()),
            "max": float(x.max()), "n": int(x.size)}


def scale_fit(a, b):
    """Least-squares c with a ~ c * b."""
    return float(np.sum(a * b) / np.sum(b * b))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="sphere", help="built-in scene or mesh file")
    ap.add_argument("--fill", type=float, default=0.5,
                    help="object size relative to the 0.8 m volume")
    ap.add_argument("--spots", type=int, nargs=2, default=(5, 3))
    ap.add_argument("--detectors", type=int, nargs=2, default=(32, 22))
    ap.add_argument("--spp", type=int, default=1024)
    ap.add_argument("--photons", type=float, default=500.0)
    ap.add_argument("--dark", type=float, default=0.001)
    ap.add_argument("--resolution", type=int, default=48, help="carving voxels per side")
    ap.add_argument("--json", default=os.path.join(ROOT, "benchmarks", "results",
                                                   "mitsuba_compare.json"))
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    say = (lambda *a: None) if args.quiet else (lambda *a: print(*a, flush=True))
    prog = not args.quiet

    setup = TwoWallSetup(laser_grid=tuple(args.spots), detector_grid=tuple(args.detectors))
    geo = setup.geometry(lambertian=True)
    geo_inv = setup.geometry(lambertian=False)
    mesh = place_in_volume(make_scene(args.scene) if not os.path.isfile(args.scene)
                           else __import__("trimesh").load(args.scene, force="mesh"),
                           geo.volume_min, geo.volume_max, fill=args.fill)
    L, S = geo.n_spots, geo.n_detectors
    timings = {}

    # analytic stacks (noiseless expected counts)
    tmp = tempfile.mkdtemp(prefix="mitsuba_compare_")
    t = time.perf_counter()
    analytic = {}
    for name, g in (("lambertian", geo), ("inverse_square", geo_inv)):
        path = os.path.join(tmp, f"analytic_{name}.npz")
        synthesize(mesh, g, path, photons=args.photons, noiseless=True, dtype=np.float64,
                   bin_width=setup.bin_width, irf_fwhm=setup.irf_fwhm, progress=False,
                   write_ground_truth=False)
        analytic[name] = read_stack(path, mmap=False)
    timings["analytic_s"] = time.perf_counter() - t
    visible = segment_visibility(mesh, geo.laser_points, geo.detector_points)
    legs_blocked = int((~segment_visibility(mesh, geo.laser_origin[None],
                                            geo.laser_points)).sum()
                       + (~segment_visibility(mesh, geo.camera_origin[None],
                                              geo.detector_points)).sum())

    # Mitsuba renders: direct only, with the object's reflections (two seeds)
    say(f"scene {args.scene}: {L} spots x {S} detectors, {analytic['lambertian'].n_bins} "
        f"bins of {setup.bin_width * 1e12:g} ps; {100 * visible.mean():.1f}% of segments lit")
    t = time.perf_counter()
    m2, i2 = render_mitsuba(mesh, setup, photons=args.photons, noiseless=True, spp=1,
                            max_depth=2, progress=prog)
    timings["mitsuba_depth2_s"] = time.perf_counter() - t
    t = time.perf_counter()
    m3, i3 = render_mitsuba(mesh, setup, photons=args.photons, noiseless=True,
                            spp=args.spp, max_depth=3, tail=4e-9, progress=prog)
    timings["mitsuba_depth3_s"] = time.perf_counter() - t
    m3b, _ = render_mitsuba(mesh, setup, photons=args.photons, noiseless=True,
                            spp=args.spp, max_depth=3, seed=1, progress=prog)
    alpha = i3["alpha"]
    A = np.asarray(analytic["lambertian"].transients)
    M2, M3, M3b = (np.asarray(s.transients) for s in (m2, m3, m3b))

    # (a) arrival times
    tau = path_times(geo)
    tot_a, cen_a, mass = gated(analytic["lambertian"])
    tot_2, cen_2, _ = gated(m2)
    tot_3, cen_3, _ = gated(m3)
    tot_inv, _, _ = gated(analytic["inverse_square"])
    lit = visible & (tot_a > 0)
    times = {
        "mitsuba_direct_minus_analytic_ps": stats((cen_2 - cen_a)[lit] * 1e12),
        "mitsuba_direct_minus_path_time_ps": stats((cen_2 - tau)[lit] * 1e12),
        "analytic_minus_path_time_ps": stats((cen_a - tau)[lit] * 1e12),
        "mitsuba_full_minus_analytic_ps": stats((cen_3 - cen_a)[lit] * 1e12),
        "peak_bin_equal_fraction": float(np.mean(
            (np.argmax(M2, axis=2) == np.argmax(A, axis=2))[lit])),
    }

    # (b) intensities
    cosprod = radiance_weights(geo) / radiance_weights(geo_inv)
    inten = {}
    for name, ref in (("lambertian", tot_a), ("inverse_square", tot_inv)):
        for lab, mit in (("direct", tot_2), ("full", tot_3)):
            c = scale_fit(mit[lit], ref[lit])
            ratio = mit[lit] / (c * ref[lit])
            slope = np.polyfit(cosprod[lit], ratio, 1)
            inten[f"{lab}_vs_{name}"] = {
                "scale": c, "ratio": stats(ratio),
                "corr_with_cos_product": float(np.corrcoef(ratio, cosprod[lit])[0, 1]),
                "ratio_fit_vs_cos_product": [float(slope[0]), float(slope[1])]}
    inten["cos_product_range"] = [float(cosprod.min()), float(cosprod.max())]

    # (c) shadow masks
    expect = alpha * radiance_weights(geo) * mass
    vis_2 = tot_2 / expect > 0.5
    vis_3 = tot_3 / expect > 0.5
    masks = {"agree_direct_threshold": float(np.mean(vis_2 == visible)),
             "agree_full_threshold": float(np.mean(vis_3 == visible)),
             "legs_g_l_or_s_h_blocked": legs_blocked}
    rng = np.random.default_rng(7)
    noisy = {}
    for name, st, lam in (("analytic", analytic["lambertian"], A), ("mitsuba", m3, M3)):
        counts = rng.poisson(lam + args.dark).astype(np.uint16)
        noisy[name] = st.with_transients(counts)
    for name, st in noisy.items():
        rays = gate_stack(st)
        decided = rays.state != 0
        masks[f"gating_{name}"] = {
            "agree_decided": float(np.mean((rays.state[decided] > 0) == visible[decided])),
            "unknown_fraction": float(np.mean(~decided)),
            "lit_called_shadowed": int(np.sum(visible & (rays.state < 0))),
            "shadowed_called_lit": int(np.sum(~visible & (rays.state > 0))),
            "alpha_estimate_over_true": float(rays.alpha / alpha)}

    # (d) the object's own reflections
    lit2 = lit & (tot_2 > 0)
    ind = M3 - M2
    gmask = gate_mask(m3)
    e_tot = float(M3.sum())
    refl = {"indirect_share_of_energy": float(ind.sum() / e_tot),
            "indirect_outside_gates_share_of_indirect": float(ind[~gmask].sum() / ind.sum()),
            "energy_outside_gates_share": float(M3[~gmask].sum() / e_tot),
            "energy_after_window_share": i3["energy_after_window"],
            "shadowed_gate_counts_over_unoccluded": stats((tot_3 / expect)[~visible])
            if np.any(~visible) else None,
            "lit_gate_excess_over_direct": stats((tot_3 - tot_2)[lit2] / tot_2[lit2])}

    # (e) path-tracing noise (two seeds; the direct term is exact with laser sampling)
    ind_b = M3b - M2
    e_a, e_b = ind.sum(axis=2), ind_b.sum(axis=2)
    peak = float(np.mean(M2.max(axis=2)[lit]))
    m2b, _ = render_mitsuba(mesh, setup, photons=args.photons, noiseless=True, spp=1,
                            max_depth=2, seed=1, progress=False)
    noise = {"direct_term_max_rel_diff_between_seeds": float(
                 np.abs(np.asarray(m2b.transients) - M2).max() / M2.max()),
             "indirect_energy_rel_noise_per_transient": float(
                 np.std(e_a - e_b) / np.sqrt(2) / np.mean(0.5 * (e_a + e_b))),
             "per_bin_rms_over_mean_direct_peak": float(
                 np.sqrt(np.mean((M3 - M3b) ** 2) / 2) / peak),
             "poisson_per_bin_rms_over_mean_direct_peak": float(np.sqrt(
                 np.mean(M3)) / peak)}

    # carving
    grid_res = args.resolution
    vol = (np.array(geo.volume_min), np.array(geo.volume_max))
    recon = {}
    inputs = {"analytic_expected": analytic["lambertian"], "mitsuba_expected": m3,
              "analytic_poisson": noisy["analytic"], "mitsuba_poisson": noisy["mitsuba"],
              "mitsuba_poisson_declared_inverse_square":
                  noisy["mitsuba"].with_transients(noisy["mitsuba"].transients,
                                                   geometry=geo_inv)}
    truth = None
    t = time.perf_counter()
    for name, st in inputs.items():
        rays, carving, _ = carve_stack(st, resolution=grid_res, volume=vol)
        if truth is None:
            truth = grid_occupancy(mesh, carving.grid)
        recon[name] = {"mode": carving.mode, "occupied": carving.occupied,
                       "vs_truth": volume_metrics(carving.occupied, truth),
                       "rays": rays.counts}
    timings["carving_s"] = time.perf_counter() - t
    pairs = {"expected": ("analytic_expected", "mitsuba_expected"),
             "poisson": ("analytic_poisson", "mitsuba_poisson")}
    carve_cmp = {k: {"iou_between": volume_metrics(recon[b]["occupied"],
                                                   recon[a]["occupied"])["iou"]}
                 for k, (a, b) in pairs.items()}
    for name, r in recon.items():
        carve_cmp[name] = {"mode": r["mode"], **r["vs_truth"], "rays": r["rays"]}

    results = {
        "scene": args.scene, "fill": args.fill, "spots": list(args.spots),
        "detectors": list(args.detectors), "n_bins": int(m3.n_bins),
        "bin_width_s": setup.bin_width, "irf_fwhm_s": setup.irf_fwhm, "spp": args.spp,
        "photons": args.photons, "dark": args.dark, "resolution": grid_res,
        "lit_fraction": float(visible.mean()), "mitsuba": i3["variant"],
        "arrival_times": times, "intensities": inten, "shadow_masks": masks,
        "object_reflections": refl, "noise": noise, "carving": carve_cmp,
        "timings": timings,
        "machine": f"{platform.machine()} {os.cpu_count()} cpus, Python "
                   f"{platform.python_version()}",
        "command": "python examples/mitsuba_compare.py " + " ".join(argv or sys.argv[1:]),
    }

    say("")
    say(f"{'quantity':58s} value")
    dt = times["mitsuba_direct_minus_analytic_ps"]
    rows = [
        ("(a) centroid Mitsuba direct - analytic, mean/max |.| ps",
         f"{times['mitsuba_direct_minus_analytic_ps']['mean']:+.3f} / "
         f"{max(-dt['min'], dt['max']):.3f}"),
        ("(a) centroid Mitsuba full - analytic, mean / std ps",
         f"{times['mitsuba_full_minus_analytic_ps']['mean']:+.3f} / "
         f"{times['mitsuba_full_minus_analytic_ps']['std']:.3f}"),
        ("(a) same peak bin (lit segments)", f"{times['peak_bin_equal_fraction']:.4f}"),
        ("(b) direct / lambertian ratio, min-max",
         f"{inten['direct_vs_lambertian']['ratio']['min']:.5f}-"
         f"{inten['direct_vs_lambertian']['ratio']['max']:.5f}"),
        ("(b) direct / inverse_square ratio, min-max (corr w/ cos.cos)",
         f"{inten['direct_vs_inverse_square']['ratio']['min']:.3f}-"
         f"{inten['direct_vs_inverse_square']['ratio']['max']:.3f} "
         f"({inten['direct_vs_inverse_square']['corr_with_cos_product']:.4f})"),
        ("(b) full / lambertian ratio, mean +- std",
         f"{inten['full_vs_lambertian']['ratio']['mean']:.4f} +- "
         f"{inten['full_vs_lambertian']['ratio']['std']:.4f}"),
        ("(c) shadow mask agreement, direct / full (threshold 0.5)",
         f"{masks['agree_direct_threshold']:.4f} / {masks['agree_full_threshold']:.4f}"),
        ("(c) gating agreement analytic / mitsuba (decided rays)",
         f"{masks['gating_analytic']['agree_decided']:.4f} / "
         f"{masks['gating_mitsuba']['agree_decided']:.4f}"),
        ("(c) gating unknown fraction analytic / mitsuba",
         f"{masks['gating_analytic']['unknown_fraction']:.4f} / "
         f"{masks['gating_mitsuba']['unknown_fraction']:.4f}"),
        ("(d) object light share of energy", f"{refl['indirect_share_of_energy']:.4f}"),
        ("(d) ... of it outside the direct gates",
         f"{refl['indirect_outside_gates_share_of_indirect']:.4f}"),
        ("(d) energy after the window (4 ns rendered)",
         f"{refl['energy_after_window_share']:.2e}"),
        ("(d) shadowed gates: counts / unoccluded, mean / max",
         "n/a" if refl["shadowed_gate_counts_over_unoccluded"] is None else
         f"{refl['shadowed_gate_counts_over_unoccluded']['mean']:.2e} / "
         f"{refl['shadowed_gate_counts_over_unoccluded']['max']:.2e}"),
        ("(d) lit gates: extra light / direct, mean / max",
         f"{refl['lit_gate_excess_over_direct']['mean']:.2e} / "
         f"{refl['lit_gate_excess_over_direct']['max']:.2e}"),
        ("(e) direct term, max rel. difference between seeds",
         f"{noise['direct_term_max_rel_diff_between_seeds']:.1e}"),
        ("(e) indirect energy rel. noise per transient",
         f"{noise['indirect_energy_rel_noise_per_transient']:.4f}"),
        ("(e) per-bin MC rms / mean direct peak (Poisson)",
         f"{noise['per_bin_rms_over_mean_direct_peak']:.2e} "
         f"({noise['poisson_per_bin_rms_over_mean_direct_peak']:.2e})"),
    ]
    for k in ("expected", "poisson"):
        rows.append((f"carving IoU analytic vs mitsuba ({k})",
                     f"{carve_cmp[k]['iou_between']:.4f}"))
    for name in inputs:
        r = carve_cmp[name]
        rows.append((f"carving {name} vs truth: IoU P R",
                     f"{r['iou']:.3f} {r['precision']:.3f} {r['recall']:.3f} ({r['mode']})"))
    rows.append(("time: analytic / mitsuba d2 / mitsuba d3 / carving s",
                 f"{timings['analytic_s']:.1f} / {timings['mitsuba_depth2_s']:.1f} / "
                 f"{timings['mitsuba_depth3_s']:.1f} / {timings['carving_s']:.1f}"))
    for q, v in rows:
        say(f"{q:58s} {v}")
    if args.json:
        from shadowcarve.io import atomic_path
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with atomic_path(args.json) as tmp_json:
            with open(tmp_json, "w") as fh:
                json.dump(results, fh, indent=1)
        say(f"wrote {args.json}")
    return results


if __name__ == "__main__":
    main()
