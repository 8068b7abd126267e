"""The first paper's trade-off studies (supplement Figs. 2 and 3) for a box scene.

  fig2   number of measurements against temporal resolution at a fixed 128^3: the 60
         spots lit in K = 60, 15, 8, 4, 2, 1 measurements, the spots on together taken
         along the rows of the laser grid (horizontal neighbours, as in the paper's
         multiplexed captures), and temporal resolution dt = bin width = IRF FWHM of
         8, 32, 128, 500, 1000 ps; 80 x 55 detectors.
  fig3   spatial against temporal resolution at K = 8 measurements: detector grids
         10 x 7 .. 160 x 110 (the spatial sampling of the imaging wall, the paper's
         "spatial resolution") against dt = 8, 128, 1000 ps, at 128^3.

Every cell is reconstructed by carving and by backprojection with time of flight;
intensity only does not depend on dt (the transient is integrated), so it is run once per
row (at dt = 128 ps) and shown as the first column. For each: IoU to the ground truth,
IoU to the exact visual hull, Chamfer-L1, and a central slice of the occupied voxels
through the box centre (x-z, x-y and y-z) drawn into a grid of panels, with the ground
truth (red) and the exact visual hull of all rays (blue) outlined.

Writes tradeoff[_quick].json and tradeoff_{fig2,fig3}_{carve,backproject,metrics}
[_quick].png. Usage (or through benchmarks/run.py):
  python benchmarks/bench_tradeoff.py [--quick] [--only fig2 fig3]
"""

import os
import sys
import tempfile

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common as C  # noqa: E402

BOX_FILL = 0.4          # a 0.32 m cube in the 0.8 m volume
INT_DT = 128.0          # intensity only is run at this dt (it does not depend on it)


def studies(quick):
    if quick:
        return {"fig2": dict(Ks=(60, 8), dts=(8.0, 1000.0), grids=((40, 28),)),
                "fig3": dict(Ks=(8,), dts=(8.0, 1000.0), grids=((10, 7), (40, 28)))}, 64
    return {"fig2": dict(Ks=(60, 15, 8, 4, 2, 1), dts=(8.0, 32.0, 128.0, 500.0, 1000.0),
                         grids=((80, 55),)),
            "fig3": dict(Ks=(8,), dts=(8.0, 128.0, 1000.0),
                         grids=((10, 7), (20, 14), (40, 28), (80, 55), (160, 110)))}, 128


_TRUTH = {}


def _truth(geometry, mesh, visibility, grid, key):
    if key not in _TRUTH:
        _TRUTH.clear()                     # one geometry at a time is enough
        _TRUTH[key] = C.truth_and_hull(mesh, geometry, visibility, grid)
    return _TRUTH[key]


def _slices(volume):
    """One image of three central slices through the volume, side by side (one empty
    column between them): x-z (y = middle; x across the walls, z up), x-y (z = middle;
    y along the walls) and y-z (x = middle; the walls' view), each with the second axis
    up."""
    nx, ny, nz = volume.shape
    views = [volume[:, ny // 2, :].T, volume[:, :, nz // 2].T, volume[nx // 2, :, :].T]
    height = max(v.shape[0] for v in views)
    parts = []
    for v in views:
        pad = np.zeros((height, v.shape[1]), bool)
        pad[:v.shape[0]] = v
        parts += [pad, np.zeros((height, 1), bool)]
    return np.hstack(parts[:-1])


def tradeoff_task(detector_grid, K, dt_ps, resolution, methods, n_samples, seed):
    """One cell: synthesise the box with K row-multiplexed measurements at dt, reconstruct
    with each (method, tof), score. Returns rows (with the slices under '_slices')."""
    from data_synth import TwoWallSetup, synthesize
    from shadowcarve import read_stack
    from shadowcarve.voxels import grid_for_volume
    C.warm_up()
    setup = TwoWallSetup(laser_grid=(10, 6), detector_grid=tuple(detector_grid))
    geometry = setup.geometry()
    mesh = C.scene_mesh("box", geometry, BOX_FILL)
    grid = grid_for_volume(geometry.volume_min, geometry.volume_max, resolution)
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        path = os.path.join(folder, "box.npz")
        info = synthesize(mesh, geometry, path, patterns=C.row_patterns((10, 6), K),
                          photons=1000.0, dark=0.002, seed=seed % 2**32,
                          bin_width=dt_ps * 1e-12, irf_fwhm=dt_ps * 1e-12, progress=False)
        vis = np.load(info["paths"]["visibility"])
        truth, hull = _truth(geometry, mesh, vis, grid, (tuple(detector_grid), resolution))
        stack = read_stack(path)
        for method, tof in methods:
            rec = C.reconstruct(stack, method, tof, resolution)
            row = {"method": method, "tof": tof, "K": K, "dt_ps": dt_ps,
                   "detectors": f"{detector_grid[0]}x{detector_grid[1]}",
                   "rays": int(vis.size), "resolution": resolution,
                   "seconds": rec["seconds"], "unknown_rays": rec.get("unknown_rays", -1),
                   "occupied": int(rec["occupied"].sum()),
                   "exact_hull_iou": float((truth & hull).sum() / (truth | hull).sum())}
            row.update(C.score(rec, truth, hull, mesh, n_samples))
            row = C.rounded(row)
            row["_slices"] = _slices(rec["occupied"])
            row["_truth"] = _slices(truth)
            row["_hull"] = _slices(hull)
            rows.append(row)
        stack.close()
    return rows


def _cells(study, spec, resolution, n_samples):
    tasks = []
    for grid in spec["grids"]:
        for K in spec["Ks"]:
            for dt in spec["dts"]:
                methods = [("carve", True), ("backproject", True)]
                if dt == (INT_DT if INT_DT in spec["dts"] else spec["dts"][0]):
                    methods += [("carve", False), ("backproject", False)]
                tasks.append(dict(detector_grid=grid, K=K, dt_ps=dt, resolution=resolution,
                                  methods=methods, n_samples=n_samples))
    return tasks


def _axes_of(study, spec):
    """(row labels, row keys) of a study's panel grid."""
    if study == "fig2":
        return [f"K={k}" for k in spec["Ks"]], [("K", k) for k in spec["Ks"]]
    return [f"{g[0]}x{g[1]}" for g in spec["grids"]], \
        [("detectors", f"{g[0]}x{g[1]}") for g in spec["grids"]]


def _find(rows, method, tof, key, dt=None):
    for r in rows:
        if r["method"] == method and r["tof"] == tof and r[key[0]] == key[1] and \
                (dt is None or r["dt_ps"] == dt):
            return r
    return None


def plot_panels(rows, study, spec, method, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    labels, keys = _axes_of(study, spec)
    cols = [("intensity only", False, None)] + [(f"ToF, dt={dt:g} ps", True, dt)
                                                for dt in spec["dts"]]
    height = 1.2 * len(keys) + 0.6
    fig, axes = plt.subplots(len(keys), len(cols), figsize=(2.9 * len(cols) + 0.4, height),
                             squeeze=False)
    for i, key in enumerate(keys):
        for j, (title, tof, dt) in enumerate(cols):
            ax = axes[i, j]
            ax.set_xticks([])
            ax.set_yticks([])
            r = _find(rows, method, tof, key, dt)
            if r is None:
                ax.axis("off")
                continue
            img = r["_slices"].astype(float)
            ax.imshow(img, origin="lower", cmap="Greys", vmin=0, vmax=1.4,
                      interpolation="nearest")
            ax.contour(r["_truth"].astype(float), levels=[0.5], colors="tab:red",
                       linewidths=0.5)
            ax.contour(r["_hull"].astype(float), levels=[0.5], colors="tab:blue",
                       linewidths=0.5, linestyles="dashed")
            ax.text(0.03, 0.04, f"IoU {r['iou']:.2f}", transform=ax.transAxes, fontsize=5.5,
                    color="tab:green")
            if i == 0:
                ax.set_title(title, fontsize=6.5)
            if j == 0:
                ax.set_ylabel(labels[i], fontsize=7)
    fig.suptitle(f"{method}: occupied voxels (grey), box (red), exact visual hull of all "
                 f"rays (blue dashed).\nEach cell: central slices x-z | x-y | y-z (x "
                 f"across the walls, detector wall on the left; z up; y along the walls)",
                 fontsize=7)
    fig.subplots_adjust(left=0.03, right=0.995, bottom=0.01, top=1 - 0.55 / height,
                        wspace=0.04, hspace=0.18)
    fig.savefig(path + ".tmp.png", dpi=80)
    os.replace(path + ".tmp.png", path)
    plt.close(fig)


def plot_metrics(rows, study, spec, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    labels, keys = _axes_of(study, spec)
    cols = ["int"] + [f"{dt:g}" for dt in spec["dts"]]
    fig, axes = plt.subplots(2, 2, figsize=(2 * (0.55 * len(cols) + 1.6),
                                            2 * (0.4 * len(keys) + 1.2)), squeeze=False)
    for a, (method, metric, title, cmap) in enumerate(
            [("carve", "iou", "carve: IoU to ground truth", "viridis"),
             ("backproject", "iou", "backproject: IoU to ground truth", "viridis"),
             ("carve", "iou_hull", "carve: IoU to exact visual hull", "viridis"),
             ("backproject", "chamfer_mm", "backproject: Chamfer-L1 (mm)", "magma_r")]):
        ax = axes[a // 2, a % 2]
        M = np.full((len(keys), len(cols)), np.nan)
        for i, key in enumerate(keys):
            r = _find(rows, method, False, key)
            if r is not None:
                M[i, 0] = r[metric]
            for j, dt in enumerate(spec["dts"]):
                r = _find(rows, method, True, key, dt)
                if r is not None:
                    M[i, j + 1] = r[metric]
        im = ax.imshow(M, cmap=cmap, aspect="auto",
                       vmin=0 if metric != "chamfer_mm" else None,
                       vmax=1 if metric != "chamfer_mm" else None)
        for i in range(M.shape[0]):
            for j in range(M.shape[1]):
                if np.isfinite(M[i, j]):
                    r_, g_, b_, _ = im.cmap(im.norm(M[i, j]))
                    ax.text(j, i, f"{M[i, j]:.2f}" if metric != "chamfer_mm" else
                            f"{M[i, j]:.0f}", ha="center", va="center", fontsize=6,
                            color="k" if 0.3 * r_ + 0.6 * g_ + 0.1 * b_ > 0.5 else "w")
        ax.set_xticks(range(len(cols)), cols, fontsize=6)
        ax.set_yticks(range(len(keys)), labels, fontsize=6)
        ax.set_xlabel("intensity only | ToF at dt (ps)", fontsize=7)
        ax.set_title(title, fontsize=8)
        fig.colorbar(im, ax=ax, shrink=0.8)
    fig.tight_layout()
    fig.savefig(path + ".tmp.png", dpi=80)
    os.replace(path + ".tmp.png", path)
    plt.close(fig)


def run(quick=False, scheduler="sync", out=C.RESULTS, only=("fig2", "fig3"),
        progress=False, **_):
    specs, resolution = studies(quick)
    n_samples = 10_000 if quick else 30_000
    suffix = "_quick" if quick else ""
    payload = {"scene": f"box, {BOX_FILL * 0.8:.2f} m cube at the volume centre",
               "setup": "10 x 6 spots on rows (row-multiplexed), walls 1.2 m apart, "
                        "1000 photons per unoccluded segment, 0.002 dark counts per bin",
               "resolution": resolution, "figures": [], "rows": {}}
    tasks, owner = [], []
    for study in only:
        for t in _cells(study, specs[study], resolution, n_samples):
            tasks.append(t)
            owner.append(study)
    # cells shared by both studies (K = 8 at the fig2 detector grid) are run once
    unique, index = [], []
    for t in tasks:
        k = (tuple(t["detector_grid"]), t["K"], t["dt_ps"])
        found = [i for i, u in enumerate(unique)
                 if (tuple(u["detector_grid"]), u["K"], u["dt_ps"]) == k]
        if found:
            u = unique[found[0]]
            u["methods"] = list(dict.fromkeys(u["methods"] + t["methods"]))
            index.append(found[0])
        else:
            unique.append(dict(t))
            index.append(len(unique) - 1)
    results = C.sweep(tradeoff_task, unique, scheduler=scheduler, progress=progress)
    for study in only:
        spec = specs[study]
        rows = [r for i, o in zip(index, owner) if o == study for r in results[i]]
        rows = list({id(r): r for r in rows}.values())
        if study == "fig3":
            rows = [r for r in rows if r["K"] == 8]
        cols = ["method", "tof", "K", "dt_ps", "detectors", "seconds", "unknown_rays",
                "chamfer_mm", "fscore_10mm", "iou", "iou_hull", "exact_hull_iou"]
        title = ("number of measurements K against temporal resolution dt, "
                 f"{specs['fig2']['grids'][0][0]}x{specs['fig2']['grids'][0][1]} "
                 f"detectors" if study == "fig2" else
                 "spatial resolution (detector grid) against temporal resolution dt, K = 8")
        print(f"\n-- {study}: {title}, {resolution}^3 --")
        order = sorted(rows, key=lambda r: (r["method"], not r["tof"], r["detectors"],
                                            -r["K"], r["dt_ps"]))
        C.table(order, cols)
        for method in ("carve", "backproject"):
            p = os.path.join(out, f"tradeoff_{study}_{method}{suffix}.png")
            plot_panels(rows, study, spec, method, p)
            payload["figures"].append(os.path.basename(p))
        p = os.path.join(out, f"tradeoff_{study}_metrics{suffix}.png")
        plot_metrics(rows, study, spec, p)
        payload["figures"].append(os.path.basename(p))
        payload["rows"][study] = [{k: v for k, v in r.items() if not k.startswith("_")}
                                  for r in order]
    print(f"\nfigures in {out}:", *payload["figures"], sep="\n  ")
    return payload


def main():
    """Run this section alone (the options of benchmarks/run.py, the same files)."""
    C.section_main("tradeoff", run, "bench_tradeoff.py")


if __name__ == "__main__":
    main()
