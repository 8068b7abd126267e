"""``shadowcarve compare``: carving and backprojection side by side, scored, with figures.

I/O and plotting live here, outside the numerical modules. For each method (carving and
backprojection, each with time of flight and intensity only) it reconstructs the stack,
meshes the result, scores the mesh against the ground truth (:mod:`shadowcarve.metrics`),
and the volume against the ground truth's occupancy on the same grid and, when the true
visibility is beside the stack, against the exact visual hull of the rays (the best any
carving can reach). It writes ``report.json``, ``report.md`` and PNG figures.
"""

import json
import os

import numpy as np

from .errors import InputError
from .io import atomic_path, ground_truth_paths, read_any
from .mesh import write_mesh
from .metrics import DEFAULT_TAUS, grid_occupancy, surface_metrics, volume_metrics
from .pipeline import check_outputs, exact_hull, reconstruct

__all__ = ["METHODS", "compare"]

#: (name, kind, time of flight)
METHODS = (("carve-tof", "carve", True), ("carve-intensity", "carve", False),
           ("backproject-tof", "backproject", True),
           ("backproject-intensity", "backproject", False))


#: what the report's numbers mean (kept in report.json)
CONVENTIONS = ("Chamfer-L1 = 0.5 (accuracy + completeness), mean unsquared nearest-neighbour "
               "distances between surface samples, metres; F-score = 2PR/(P+R) of samples "
               "within tau (fraction); volume metrics on voxel centres; iou_to_exact_hull = "
               "IoU to the visual hull of the true visibility on the same grid")


def _write_report(report, report_dir):
    """report.json and report.md into ``report_dir``, each atomically."""
    with atomic_path(os.path.join(report_dir, "report.json")) as tmp:
        with open(tmp, "w") as fh:
            json.dump(report, fh, indent=2)
    with atomic_path(os.path.join(report_dir, "report.md")) as tmp:
        with open(tmp, "w") as fh:
            fh.write(_markdown(report))


def _load_ground_truth(gt_path):
    """The ground-truth triangle mesh (metres)."""
    import trimesh  # lazy: trimesh is heavy
    if not os.path.isfile(str(gt_path)):
        raise InputError("gt_path", f"no such file '{gt_path}'")
    try:
        gt = trimesh.load(str(gt_path), force="mesh")
    except Exception as err:  # noqa: BLE001 - trimesh raises many kinds
        raise InputError("gt_path", f"unreadable mesh '{gt_path}' ({err})") from None
    if not isinstance(gt, trimesh.Trimesh) or len(gt.faces) == 0:
        raise InputError("gt_path", f"expected a triangle mesh in '{gt_path}', found none")
    return gt


def _check_report_paths(stack_path, gt_path, vis_path, report_dir):
    """No file the report writes may be an input (the stack, the ground truth, the
    visibility beside the stack): refused before any work. A folder that does not exist
    yet holds no input."""
    report_dir = str(report_dir)
    if os.path.exists(report_dir) and not os.path.isdir(report_dir):
        raise InputError("report_dir", f"'{report_dir}' is a file, expected a folder")
    if not os.path.isdir(report_dir):
        return
    names = [f"{name}.ply" for name, _, _ in METHODS] + ["volumes.png", "meshes.png",
                                                          "report.json", "report.md"]
    check_outputs({"stack_path": stack_path, "gt_path": gt_path,
                   "true visibility": vis_path if os.path.isfile(vis_path) else None},
                  {f"report file {n}": (os.path.join(report_dir, n), None) for n in names})


def _load_visibility(path):
    """The true visibility beside a stack, (L, S) bool."""
    try:
        return np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as err:
        raise InputError(f"visibility file '{path}': unreadable ({err})") from None


def compare(stack_path, gt_path, report_dir, resolution=128, volume=None, n_samples=100_000,
            taus=None, progress=False, footprint=None, solver="bp", smooth=0.0):
    """Run every method on a stack, score it and write the report.

    Parameters
    ----------
    stack_path : str
    gt_path : str
        Ground-truth mesh (any format trimesh reads), metres.
    report_dir : str
        Created if missing.
    resolution : int
    volume : ((3,), (3,)), optional
    n_samples : int
        Surface samples per mesh for the surface metrics.
    taus : sequence of float, optional
        F-score thresholds, metres (default 5, 10, 20 mm).
    footprint : float, optional
        Thick rays for carving (see :func:`shadowcarve.carve.carve`); the exact visual
        hull is then computed with the same rays.
    solver : str
        Backprojection solver.
    smooth : float
        Gaussian smoothing before marching cubes, voxels (every method).

    Returns
    -------
    report : dict
    """
    taus = DEFAULT_TAUS if taus is None else tuple(taus)
    if int(n_samples) != n_samples or n_samples < 100:
        raise InputError("n_samples", f"expected an integer >= 100, found {n_samples}")
    gt = _load_ground_truth(gt_path)
    vis_path = ground_truth_paths(stack_path)["visibility"]
    _check_report_paths(stack_path, gt_path, vis_path, report_dir)
    os.makedirs(report_dir, exist_ok=True)
    stack = read_any(stack_path)
    visibility = _load_visibility(vis_path) if os.path.isfile(vis_path) else None
    rows, volumes, meshes = [], {}, {}
    grid = truth = hull = None
    options = {"carve": {"footprint": footprint}, "backproject": {"solver": solver}}
    for name, kind, tof in METHODS:
        rec = reconstruct(stack, kind, resolution=resolution, volume=volume, tof=tof,
                          smooth=smooth, progress=progress, **options[kind])
        occupied, mesh = rec.occupied, rec.mesh
        seconds = sum(v for k, v in rec.timings.items() if k != "mesh")
        if grid is None:
            grid = rec.grid
            truth = grid_occupancy(gt, grid)
            if visibility is not None:
                hull = exact_hull(stack.geometry, visibility, grid, footprint)
        row = {"method": name, "seconds": round(seconds, 3),
               "occupied_voxels": int(occupied.sum())}
        row.update({f"volume_{k}": v for k, v in volume_metrics(occupied, truth).items()})
        if hull is not None:
            row["iou_to_exact_hull"] = volume_metrics(occupied, hull)["iou"]
        if mesh is not None:
            row.update(surface_metrics(mesh, gt, n_samples=n_samples, taus=taus))
            path = os.path.join(report_dir, f"{name}.ply")
            write_mesh(mesh, path)
            row["mesh"] = path
        rows.append(row)
        volumes[name] = occupied
        meshes[name] = mesh
    report = {"stack": str(stack_path), "ground_truth": str(gt_path),
              "resolution": resolution, "voxel_size_m": grid.voxel_size,
              "grid_shape": list(grid.shape), "surface_samples": n_samples,
              "taus_m": list(taus), "methods": rows, "conventions": CONVENTIONS}
    if hull is not None:
        report["exact_hull_iou_to_truth"] = volume_metrics(hull, truth)["iou"]
    figures = [_plot_volumes(volumes, truth, hull, grid, report_dir),
               _plot_meshes(meshes, gt, report_dir)]
    report["figures"] = figures
    _write_report(report, report_dir)
    stack.close()
    report["written"] = [os.path.join(report_dir, n) for n in ("report.json", "report.md")] \
        + figures
    return report


_COLUMNS = [("method", "method", "{}"), ("seconds", "time s", "{:.2f}"),
            ("chamfer_l1", "Chamfer-L1 mm", "{:.1f}"), ("hausdorff", "Hausdorff mm", "{:.1f}"),
            ("fscore@10mm", "F@10mm", "{:.3f}"), ("volume_iou", "IoU", "{:.3f}"),
            ("volume_precision", "precision", "{:.3f}"), ("volume_recall", "recall", "{:.3f}"),
            ("iou_to_exact_hull", "IoU to exact hull", "{:.3f}")]


def table_lines(report):
    """The report's table as aligned text lines (what the CLI prints)."""
    cols = [c for c in _COLUMNS if any(c[0] in r for r in report["methods"])]
    cells = [[c[1] for c in cols]]
    for r in report["methods"]:
        line = []
        for key, _, fmt in cols:
            v = r.get(key)
            if v is None:
                line.append("-")
            elif key in ("chamfer_l1", "hausdorff"):
                line.append(fmt.format(1e3 * v))
            else:
                line.append(fmt.format(v))
        cells.append(line)
    widths = [max(len(row[i]) for row in cells) for i in range(len(cols))]
    return ["  ".join(v.rjust(w) for v, w in zip(row, widths)) for row in cells]


def _markdown(report):
    cols = [c for c in _COLUMNS if any(c[0] in r for r in report["methods"])]
    out = [f"# shadowcarve compare: {os.path.basename(report['stack'])}", "",
           f"Ground truth `{report['ground_truth']}`, grid {report['grid_shape']} of "
           f"{report['voxel_size_m'] * 1e3:.3g} mm, {report['surface_samples']} surface "
           f"samples per mesh.", "",
           "| " + " | ".join(c[1] for c in cols) + " |",
           "|" + "---|" * len(cols)]
    for r in report["methods"]:
        vals = []
        for key, _, fmt in cols:
            v = r.get(key)
            vals.append("-" if v is None else fmt.format(1e3 * v if key in (
                "chamfer_l1", "hausdorff") else v))
        out.append("| " + " | ".join(vals) + " |")
    out += ["", report["conventions"] + ".", ""]
    if "exact_hull_iou_to_truth" in report:
        out.append(f"The exact visual hull of the true visibility reaches IoU "
                   f"{report['exact_hull_iou_to_truth']:.3f} with the ground truth on this "
                   f"grid: the best any carving of these rays can do.")
        out.append("")
    for fig in report["figures"]:
        out.append(f"![{os.path.basename(fig)}]({os.path.basename(fig)})")
    return "\n".join(out) + "\n"


def _plot_volumes(volumes, truth, hull, grid, folder):
    """Maximum projections of each occupied volume along x, y, z; ground truth outlined."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt


    names = list(volumes) + (["exact visual hull"] if hull is not None else [])
    vols = list(volumes.values()) + ([hull] if hull is not None else [])
    fig, axes = plt.subplots(len(vols), 3, figsize=(9, 2.6 * len(vols)), squeeze=False)
    lo, hi = grid.origin, grid.upper
    for row, (name, vol) in enumerate(zip(names, vols)):
        for axis in range(3):
            ax = axes[row, axis]
            keep = [a for a in range(3) if a != axis]
            proj = vol.max(axis=axis).T.astype(float)
            ext = [lo[keep[0]], hi[keep[0]], lo[keep[1]], hi[keep[1]]]
            ax.imshow(proj, origin="lower", extent=ext, cmap="Greys", vmin=0, vmax=1)
            ax.contour(truth.max(axis=axis).T.astype(float), levels=[0.5], colors="tab:red",
                       linewidths=0.8, extent=ext, origin="lower")
            ax.set_xlabel("xyz"[keep[0]] + " (m)")
            ax.set_ylabel("xyz"[keep[1]] + " (m)")
            ax.set_title(f"{name}: max along {'xyz'[axis]}", fontsize=8)
            ax.tick_params(labelsize=6)
    fig.suptitle("occupied voxels (grey), ground truth outline (red)", fontsize=9)
    fig.tight_layout()
    path = os.path.join(folder, "volumes.png")
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=90, format="png")
    plt.close(fig)
    return path


def _plot_meshes(meshes, gt, folder, max_faces=15000):
    """A shaded view of each mesh beside the ground truth."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection


    items = [("ground truth", gt)] + list(meshes.items())
    fig = plt.figure(figsize=(3.2 * len(items), 3.6))
    lo, hi = gt.bounds
    centre, half = 0.5 * (lo + hi), 0.75 * float(np.max(hi - lo))
    light = np.array([0.4, -0.8, 0.5]) / np.linalg.norm([0.4, -0.8, 0.5])
    for i, (name, mesh) in enumerate(items):
        ax = fig.add_subplot(1, len(items), i + 1, projection="3d")
        ax.set_title(name, fontsize=9)
        if mesh is not None and len(mesh.faces):
            step = max(1, len(mesh.faces) // max_faces)
            faces = np.asarray(mesh.faces)[::step]
            tri = np.asarray(mesh.vertices)[faces]
            normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
            normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-300)
            shade = plt.cm.Greys(0.35 + 0.5 * np.clip(normal @ light, 0, 1))
            ax.add_collection3d(Poly3DCollection(tri, facecolors=shade, edgecolor="none"))
        else:
            ax.text2D(0.3, 0.5, "no mesh", transform=ax.transAxes)
        for setter, c in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), centre):
            setter(c - half, c + half)
        ax.view_init(elev=12, azim=-60)
        ax.tick_params(labelsize=5)
    fig.tight_layout()
    path = os.path.join(folder, "meshes.png")
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=90, format="png")
    plt.close(fig)
    return path
