"""Figures (PNG) of meshes, voxel volumes and transient stacks, and ``shadowcarve view``.

Plain functions: each takes meshes or arrays and an output path and writes one PNG
atomically. Coordinates are in metres, times in seconds (shown in ns). matplotlib and
Open3D are imported inside the functions that use them: both are heavy and only plotting
needs them.
"""

import os

import numpy as np

from .carve import is_voxel_grid_file, read_voxel_grid
from .errors import InputError
from .io import atomic_path, read_any
from .io.files import not_a_file
from .mesh import MESH_EXTENSIONS, read_mesh, volume_mesh

__all__ = ["PALETTE", "VIEWS", "decimate", "face_shading", "mesh_figure", "volume_figure",
           "stack_figure", "view", "calibration_figure"]

#: Colours of the meshes, in order: the ground truth first, then the methods.
PALETTE = ("#c0c0c0", "#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b",
           "#e377c2", "#17becf")

#: The two viewpoints of :func:`mesh_figure`: (label, elevation, azimuth) in degrees
#: (matplotlib's convention). The imaging wall is at -x, the laser and SPAD at -y.
VIEWS = (("front: from the imaging wall (-x)", 15.0, 180.0),
         ("side: from -y", 15.0, -90.0))

#: Files :func:`view` reads as meshes (by extension); anything else is read as a stack.
_MESH_FILES = tuple(MESH_EXTENSIONS) + (".gltf",)


#: :func:`decimate` first clusters vertices down to about this many times ``max_faces``
#: (linear time), then decimates by quadric error from there (n log n: 2 s for a 200k-face
#: mesh, a quarter of that from the clustered one)
CLUSTER_FACTOR = 2.0


def decimate(mesh, max_faces):
    """The mesh with at most ``max_faces`` faces, for drawing (Open3D).

    A mesh with more than ``1.5 * CLUSTER_FACTOR * max_faces`` faces is first simplified by
    vertex clustering on cubes the size that leaves about ``CLUSTER_FACTOR * max_faces``
    faces (a surface crossing a cube leaves about two triangles); then quadric error
    decimation takes it to ``max_faces``. The clustering's error is below the final mesh's
    edge length, so what a figure shows does not change.

    Parameters
    ----------
    mesh : trimesh.Trimesh
    max_faces : int
        At least 4.

    Returns
    -------
    mesh : trimesh.Trimesh
        ``mesh`` itself when it has no more than ``max_faces`` faces, else a new mesh.
    """
    import trimesh

    if int(max_faces) != max_faces or max_faces < 4:
        raise InputError("max_faces", f"expected an integer >= 4, found {max_faces!r}")
    if len(mesh.faces) <= max_faces:
        return mesh
    import open3d as o3d  # heavy (hundreds of MB): only decimation needs it

    full = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.asarray(mesh.vertices, dtype=np.float64)),
        o3d.utility.Vector3iVector(np.asarray(mesh.faces, dtype=np.int32)))
    small, area = None, float(mesh.area)
    if len(mesh.faces) > 1.5 * CLUSTER_FACTOR * max_faces and area > 0:
        cube = np.sqrt(2.0 * area / (CLUSTER_FACTOR * max_faces))
        clustered = full.simplify_vertex_clustering(
            voxel_size=cube, contraction=o3d.geometry.SimplificationContraction.Quadric)
        if len(clustered.triangles) > max_faces:    # else clustering went too far: skip it
            small = clustered.simplify_quadric_decimation(int(max_faces))
    if small is None or len(small.triangles) > max_faces:   # what clustering left stuck
        small = full.simplify_quadric_decimation(target_number_of_triangles=int(max_faces))
    small.remove_unreferenced_vertices()
    return trimesh.Trimesh(np.asarray(small.vertices), np.asarray(small.triangles),
                           process=False)


def face_shading(triangles, light, eye=None):
    """Lambert shading of triangles.

    Parameters
    ----------
    triangles : (F, 3, 3) float
        Corner positions, metres.
    light : (3,) float
        Direction towards the light (any length > 0).
    eye : (3,) float, optional
        Direction towards the viewer: each normal is first turned to face it (a face seen
        from the viewer is lit from its visible side, whatever the mesh's orientation).
        Without it the shading is two-sided, ``|n . l|``.

    Returns
    -------
    shade : (F,) float
        ``max(n . l, 0)`` in [0, 1] for the unit face normal n and unit light direction l
        (0 for degenerate faces).
    """
    tri = np.asarray(triangles, dtype=np.float64)
    if tri.ndim != 3 or tri.shape[1:] != (3, 3):
        raise InputError("triangles", f"expected shape (F, 3, 3), found {tri.shape}")
    light = _unit("light", light)
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(normal, axis=1)
    normal = normal / np.maximum(length, 1e-300)[:, None]
    if eye is None:
        cos = np.abs(normal @ light)
    else:
        cos = (normal @ light) * np.where(normal @ _unit("eye", eye) < 0, -1.0, 1.0)
    return np.where(length > 0, np.clip(cos, 0.0, 1.0), 0.0)


def _unit(name, vector):
    v = np.asarray(vector, dtype=np.float64)
    if v.shape != (3,) or not np.linalg.norm(v) > 0:
        raise InputError(name, f"expected a non-zero (3,) vector, found {v.tolist()}")
    return v / np.linalg.norm(v)


def _pyplot():
    """matplotlib.pyplot on the Agg backend (files only, no display)."""
    import matplotlib  # heavy: only the figures need it
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _save(fig, path, dpi):
    """Write ``fig`` to the PNG ``path`` atomically and close it; returns ``path``."""
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format="png")
    _pyplot().close(fig)
    return path


def _eye(elev, azim):
    """Unit vector from the scene towards matplotlib's camera at (elev, azim) degrees."""
    e, a = np.radians(elev), np.radians(azim)
    return np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])


def _cube(meshes):
    """(centre, half side) of a cube around every mesh, with a small margin."""
    boxes = [np.asarray(m.bounds) for m in meshes if m is not None and len(m.faces)]
    if not boxes:
        return np.zeros(3), 0.5
    lo = np.min([b[0] for b in boxes], axis=0)
    hi = np.max([b[1] for b in boxes], axis=0)
    return 0.5 * (lo + hi), 0.55 * max(float(np.max(hi - lo)), 1e-6)


def _label_axes(ax, fontsize=7):
    ax.set_xlabel("x (m)", fontsize=fontsize, labelpad=1)
    ax.set_ylabel("y (m)", fontsize=fontsize, labelpad=1)
    ax.set_zlabel("z (m)", fontsize=fontsize, labelpad=1)
    ax.tick_params(labelsize=fontsize - 1, pad=0)


def _few_depth_ticks(ax, elev, azim):
    """Three ticks on the axis seen end-on (its labels would crowd together)."""
    from matplotlib.ticker import MaxNLocator

    depth = int(np.argmax(np.abs(_eye(elev, azim))))
    (ax.xaxis, ax.yaxis, ax.zaxis)[depth].set_major_locator(MaxNLocator(2))


def _draw_mesh(ax, mesh, colour, elev, azim):
    from matplotlib.colors import to_rgb
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    tri = np.asarray(mesh.vertices)[np.asarray(mesh.faces)]
    # light from above and to the left of the camera, plus some ambient light
    shade = face_shading(tri, _eye(elev + 25.0, azim - 45.0), eye=_eye(elev, azim))
    rgb = np.clip(np.outer(0.2 + 0.8 * shade, to_rgb(colour)), 0, 1)
    ax.add_collection3d(Poly3DCollection(tri, facecolors=rgb, edgecolors="none",
                                         linewidths=0))


def _faces_note(mesh, small):
    if small is None:
        return ""
    if len(small.faces) < len(mesh.faces):
        return f"\n{len(small.faces)} of {len(mesh.faces)} faces (decimated)"
    return f"\n{len(mesh.faces)} faces"


def mesh_figure(meshes, path, max_faces=20_000, colours=PALETTE, dpi=110):
    """Shaded meshes side by side, each from the two viewpoints :data:`VIEWS`.

    Parameters
    ----------
    meshes : dict of str -> trimesh.Trimesh or None
        Title -> mesh (metres), in column order; None draws "no mesh".
    path : str
        Output PNG.
    max_faces : int
        Meshes with more faces are decimated (:func:`decimate`) for drawing.
    colours : sequence of colours
        One per mesh, in order (cycled).
    dpi : int

    Returns
    -------
    path : str
    """
    plt = _pyplot()

    if not meshes:
        raise InputError("meshes", "expected at least one mesh, found none")
    items = list(meshes.items())
    centre, half = _cube([m for _, m in items])
    fig = plt.figure(figsize=(3.1 * len(items) + 0.4, 6.6))
    for col, (name, mesh) in enumerate(items):
        small = decimate(mesh, max_faces) if mesh is not None and len(mesh.faces) else None
        for row, (_, elev, azim) in enumerate(VIEWS):
            ax = fig.add_subplot(len(VIEWS), len(items), row * len(items) + col + 1,
                                 projection="3d")
            if small is not None:
                _draw_mesh(ax, small, colours[col % len(colours)], elev, azim)
            else:
                ax.text2D(0.35, 0.5, "no mesh", transform=ax.transAxes)
            for setter, c in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), centre):
                setter(c - half, c + half)
            ax.set_box_aspect((1, 1, 1))
            ax.view_init(elev=elev, azim=azim)
            _label_axes(ax)
            _few_depth_ticks(ax, elev, azim)
            if row == 0:
                ax.set_title(name + _faces_note(mesh, small), fontsize=9)
    # fixed margins: tight_layout draws every 3D panel once more only to measure it
    fig.subplots_adjust(left=0.05, right=0.98, bottom=0.03, top=0.9, wspace=0.15,
                        hspace=0.25)
    for row, (label, _, _) in enumerate(VIEWS):
        fig.text(0.008, 1 - (row + 0.5) / len(VIEWS), label, rotation=90, fontsize=9,
                 ha="left", va="center")
    return _save(fig, path, dpi)


def volume_figure(volumes, truth, lower, upper, path, hull=None, dpi=90):
    """Maximum projections of occupied volumes along x, y and z, ground truth outlined.

    Parameters
    ----------
    volumes : dict of str -> (nx, ny, nz) bool
        Method name -> occupied voxels, one row of the figure each.
    truth : (nx, ny, nz) bool
        Ground-truth occupancy on the same grid (red outline).
    lower, upper : (3,) float
        Corners of the grid, metres.
    path : str
        Output PNG.
    hull : (nx, ny, nz) bool, optional
        The exact visual hull, drawn as a last row.
    dpi : int

    Returns
    -------
    path : str
    """
    plt = _pyplot()

    truth = np.asarray(truth)
    names = list(volumes) + (["exact visual hull"] if hull is not None else [])
    vols = [np.asarray(v) for v in volumes.values()] + ([np.asarray(hull)]
                                                        if hull is not None else [])
    if not vols or truth.ndim != 3 or any(v.shape != truth.shape for v in vols):
        raise InputError("volumes", f"expected volumes of the shape of truth {truth.shape}, "
                                    f"found {[v.shape for v in vols]}")
    lo, hi = np.asarray(lower, dtype=float), np.asarray(upper, dtype=float)
    fig, axes = plt.subplots(len(vols), 3, figsize=(9, 2.7 * len(vols)), squeeze=False)
    for row, (name, vol) in enumerate(zip(names, vols)):
        for axis in range(3):
            ax = axes[row, axis]
            keep = [a for a in range(3) if a != axis]
            ext = [lo[keep[0]], hi[keep[0]], lo[keep[1]], hi[keep[1]]]
            ax.imshow(vol.max(axis=axis).T.astype(float), origin="lower", extent=ext,
                      cmap="Greys", vmin=0, vmax=1)
            ax.contour(truth.max(axis=axis).T.astype(float), levels=[0.5], colors="tab:red",
                       linewidths=0.8, extent=ext, origin="lower")
            ax.set_xlabel("xyz"[keep[0]] + " (m)", fontsize=8)
            ax.set_ylabel("xyz"[keep[1]] + " (m)", fontsize=8)
            ax.set_title(f"{name}: projection along {'xyz'[axis]}", fontsize=8)
            ax.tick_params(labelsize=7)
    fig.suptitle("occupied voxels (black), ground truth outline (red); maximum projections",
                 fontsize=9)
    top = 1.0 - 0.45 / (2.7 * len(vols))         # room for the title, in figure fractions
    fig.subplots_adjust(left=0.08, right=0.98, bottom=0.6 / (2.7 * len(vols)),
                        top=top - 0.02, wspace=0.35, hspace=0.5)
    return _save(fig, path, dpi)


def _box_edges(lo, hi):
    """The 12 edges of an axis-aligned box as (12, 2, 3) corner pairs."""
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                        for z in (lo[2], hi[2])])
    pairs = [(i, j) for i in range(8) for j in range(i + 1, 8)
             if bin(i ^ j).count("1") == 1]
    return corners[np.array(pairs)]


def _plot_setup(ax, geometry):
    g = geometry
    lp, dp = g.laser_points, g.detector_points
    ax.scatter(*dp.T, s=2, c="tab:blue", depthshade=False, label=f"detectors ({len(dp)})")
    ax.scatter(*lp.T, s=12, c="tab:red", depthshade=False, label=f"laser spots ({len(lp)})")
    ax.scatter(*g.laser_origin, s=40, c="darkred", marker="^", label="laser")
    ax.scatter(*g.camera_origin, s=40, c="navy", marker="s", label="SPAD")
    points = [lp, dp, g.laser_origin[None], g.camera_origin[None]]
    if g.has_volume:
        for a, b in _box_edges(g.volume_min, g.volume_max):
            ax.plot(*np.transpose([a, b]), color="0.3", linewidth=0.8)
        ax.plot([], [], color="0.3", linewidth=0.8, label="volume")
        points.append(np.array([g.volume_min, g.volume_max]))
    pts = np.vstack(points)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(lo[2], hi[2])
    ax.set_box_aspect(np.maximum(hi - lo, 1e-3 * np.max(hi - lo)))
    ax.view_init(elev=25, azim=-125)
    _label_axes(ax)
    ax.legend(fontsize=6, loc="upper left")
    ax.set_title("setup", fontsize=9)


def _detector_totals(stack):
    """(S,) float: counts of every detector summed over measurements and bins."""
    total = np.zeros(stack.n_detectors)
    for k in range(stack.n_measurements):
        total += stack.measurement(k).sum(axis=1, dtype=np.float64)
    return total


def _plot_totals(fig, ax, geometry, total):
    dp = geometry.detector_points
    if geometry.detector_grid is not None:
        nu, nv = geometry.detector_grid
        ext = [dp[:, 1].min(), dp[:, 1].max(), dp[:, 2].min(), dp[:, 2].max()]
        art = ax.imshow(total.reshape(nu, nv).T, origin="lower", extent=ext, cmap="viridis",
                        aspect="equal", interpolation="nearest")
        ax.set_title(f"total counts per detector ({nu} x {nv} grid)", fontsize=9)
    else:
        art = ax.scatter(dp[:, 1], dp[:, 2], c=total, s=8, cmap="viridis")
        ax.set_aspect("equal")
        ax.set_title("total counts per detector", fontsize=9)
    ax.set_xlabel("y (m)", fontsize=8)
    ax.set_ylabel("z (m)", fontsize=8)
    ax.tick_params(labelsize=7)
    fig.colorbar(art, ax=ax, shrink=0.8).set_label("counts", fontsize=8)


def _plot_transient(ax, stack, total_k0):
    s = int(np.argmax(total_k0))
    counts = stack.measurement(0)[s].astype(np.float64)
    edges = stack.bin_edges * 1e9
    ax.stairs(counts, edges, color="k", linewidth=0.8)
    on = stack.spots_on(0)
    arrivals = stack.arrival_times()[on, s] * 1e9
    for t in arrivals:
        ax.axvline(t, color="tab:red", linewidth=0.6, linestyle="--")
    if len(arrivals):  # around the arrivals: the pulses are narrow beside the window
        pad = max(0.25, 4 * stack.irf_fwhm * 1e9)
        ax.set_xlim(max(edges[0], arrivals.min() - pad), min(edges[-1], arrivals.max() + pad))
    ax.set_xlabel("time (ns)", fontsize=8)
    ax.set_ylabel("counts per bin", fontsize=8)
    ax.tick_params(labelsize=7)
    y, z = stack.geometry.detector_points[s, 1:]
    ax.set_title(f"transient: measurement 0 ({len(on)} spot{'s' * (len(on) != 1)} on), "
                 f"detector {s} (y {y:.2f}, z {z:.2f} m)\nred: arrival times of the "
                 f"spots on", fontsize=8)


def stack_figure(stack, path, dpi=100):
    """A transient stack at a glance: the setup in 3D, the total counts per detector and
    one transient.

    Parameters
    ----------
    stack : TransientStack
    path : str
        Output PNG.
    dpi : int

    Returns
    -------
    path : str
    """
    plt = _pyplot()

    total = _detector_totals(stack)
    total_k0 = stack.measurement(0).sum(axis=1, dtype=np.float64)
    fig = plt.figure(figsize=(15, 4.6))
    _plot_setup(fig.add_subplot(1, 3, 1, projection="3d"), stack.geometry)
    _plot_totals(fig, fig.add_subplot(1, 3, 2), stack.geometry, total)
    _plot_transient(fig.add_subplot(1, 3, 3), stack, total_k0)
    fig.suptitle(f"{os.path.basename(str(stack.source or ''))}: K = "
                 f"{stack.n_measurements} measurements, L = {stack.n_spots} spots, "
                 f"S = {stack.n_detectors} detectors, T = {stack.n_bins} bins of "
                 f"{stack.bin_width * 1e12:g} ps", fontsize=9)
    fig.tight_layout()
    return _save(fig, path, dpi)


def view(path, png):
    """A quick look at a mesh or a stack, without a report (``shadowcarve view``).

    Parameters
    ----------
    path : str
        A mesh (.ply .obj .stl .glb .gltf .off: the two-view :func:`mesh_figure`) or a
        stack in any format ``read_any`` reads (:func:`stack_figure`).
    png : str
        Output PNG.

    Returns
    -------
    png : str
    """
    if not str(png).lower().endswith(".png"):
        raise InputError("png", f"expected a file name ending in .png, found '{png}'")
    if not os.path.isfile(str(path)):
        raise InputError("path", f"'{path}': {not_a_file(path)}")
    if is_voxel_grid_file(path):                    # carve --voxels
        occupied, origin, size = read_voxel_grid(path)
        return mesh_figure({os.path.basename(str(path)): volume_mesh(
            np.pad(occupied, 1), origin - size, size)}, png, colours=PALETTE[1:])
    if os.path.splitext(str(path))[1].lower() in _MESH_FILES:
        return mesh_figure({os.path.basename(str(path)): read_mesh(path)}, png,
                           colours=PALETTE[1:])
    with read_any(str(path)) as stack:
        return stack_figure(stack, png)


def _wall_axes(points):
    """The detector wall's two main directions (2, 3) and their labels (``y (m)`` for an
    axis along y)."""
    centred = points - points.mean(axis=0)
    axes = np.linalg.svd(centred, full_matrices=False)[2][:2]
    labels = []
    for k, axis in enumerate(axes):
        big = int(np.argmax(np.abs(axis)))
        if abs(axis[big]) > 0.99:
            axes[k] = axis * np.sign(axis[big])
            labels.append(f"{'xyz'[big]} (m)")
        else:
            labels.append(f"along the wall, axis {k + 1} (m)")
    return axes, labels


def calibration_figure(residuals_before, residuals_after, detector_points, path,
                       max_spots=60, dpi=80):
    """Arrival-time residuals on the detector wall, one panel per spot: with the written
    description (top block) and with the calibration's estimates (bottom block).

    Parameters
    ----------
    residuals_before, residuals_after : (L, S) float
        Seconds: fitted arrival less predicted (NaN where no clear pulse), e.g.
        :func:`shadowcarve.calibration.residuals`.
    detector_points : (S, 3) float
        Metres.
    path : str
        ``.png``.
    max_spots : int
        At most this many spots are drawn (evenly chosen).
    dpi : int

    Returns
    -------
    path : str
    """
    plt = _pyplot()
    L = residuals_before.shape[0]
    spots = np.unique(np.linspace(0, L - 1, min(L, max_spots)).round().astype(int))
    axes, labels = _wall_axes(np.asarray(detector_points, float))
    uv = (np.asarray(detector_points, float) - np.mean(detector_points, axis=0)) @ axes.T
    uv += np.mean(detector_points, axis=0) @ axes.T
    cols = int(np.ceil(np.sqrt(len(spots) * 1.6)))
    rows = int(np.ceil(len(spots) / cols))
    span = np.ptp(uv, axis=0)
    aspect = float(span[1] / span[0]) if span[0] > 0 else 1.0
    fig, grid = plt.subplots(2 * rows, cols, squeeze=False, sharex=True, sharey=True,
                             figsize=(1.7 * cols + 1.5, (1.7 * aspect + 0.45) * 2 * rows + 0.6),
                             layout="constrained")
    for block, (res, title) in enumerate(((residuals_before, "as written"),
                                          (residuals_after, "calibrated"))):
        finite = np.abs(res[np.isfinite(res)]) * 1e12
        scale = float(np.percentile(finite, 99)) if finite.size else 1.0
        scale = max(scale, 1e-3)
        art = None
        for n, l in enumerate(spots):
            ax = grid[block * rows + n // cols, n % cols]
            ok = np.isfinite(res[l])
            art = ax.scatter(uv[ok, 0], uv[ok, 1], c=res[l, ok] * 1e12, s=4, cmap="coolwarm",
                             vmin=-scale, vmax=scale, linewidths=0)
            ax.set_title(f"{title}: spot {l}", fontsize=6)
            ax.tick_params(labelsize=5)
            ax.set_aspect("equal")
        for n in range(len(spots), rows * cols):
            grid[block * rows + n // cols, n % cols].axis("off")
        if art is not None:
            fig.colorbar(art, ax=grid[block * rows:(block + 1) * rows].ravel().tolist(),
                         shrink=0.6).set_label(f"arrival-time residual, {title} (ps)",
                                               fontsize=7)
    for ax in grid[-1]:
        ax.set_xlabel(labels[0], fontsize=6)
    for ax in grid[:, 0]:
        ax.set_ylabel(labels[1], fontsize=6)
    fig.suptitle("arrival-time residuals on the detector wall per spot: fitted arrival less "
                 "predicted", fontsize=9)
    return _save(fig, path, dpi)
