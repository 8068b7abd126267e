"""Scores of a reconstruction against a ground-truth mesh, in the field's conventions.

Surface metrics use ``n`` points sampled uniformly on each surface (area-weighted, seeded)
and nearest-neighbour distances between the two samples (KD-tree):

- **accuracy**: mean distance from the reconstruction's samples to the ground truth's;
- **completeness**: mean distance from the ground truth's samples to the reconstruction's;
- **Chamfer-L1** = 0.5 * (accuracy + completeness), unsquared, metres (Occupancy
  Networks; Open3D's ``compute_metrics`` reports the sum instead, PyTorch3D squared sums);
- **Hausdorff** = the larger of the two maximum distances, metres;
- **F-score at tau** (Tanks and Temples): precision = fraction of reconstruction samples
  within tau of the ground truth, recall = fraction of ground-truth samples within tau of
  the reconstruction, ``F = 2PR / (P + R)`` (a fraction, not percent).

Volumetric metrics compare occupancy at voxel centres: the ground truth's by ray parity
(Open3D ``compute_occupancy``; the mesh should be watertight), the reconstruction's from
its voxels: IoU, precision and recall of occupied voxels.
"""

import numpy as np

from .errors import InputError

__all__ = ["sample_surface", "surface_distances", "surface_metrics", "mesh_occupancy",
           "grid_occupancy", "inside_voxels", "volume_metrics", "DEFAULT_TAUS"]

#: F-score thresholds, metres (5, 10, 20 mm).
DEFAULT_TAUS = (0.005, 0.01, 0.02)


def sample_surface(mesh, n, seed=0):
    """``n`` points uniformly on a mesh surface (area-weighted), reproducibly.

    Parameters
    ----------
    mesh : trimesh.Trimesh
    n : int
    seed : int

    Returns
    -------
    points : (n, 3) float
    """
    verts = np.asarray(mesh.vertices, dtype=float)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    if len(faces) == 0:
        raise InputError("mesh", "expected triangles, found none")
    if not np.all(np.isfinite(verts)):
        raise InputError("mesh", "expected finite vertices, found NaN/inf")
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    total = area.sum()
    if not total > 0:
        raise InputError("mesh", "expected a surface with area > 0, found a degenerate mesh "
                         "(all triangles have zero area)")
    rng = np.random.default_rng(seed)
    tri = rng.choice(len(faces), size=int(n), p=area / total)
    u, v = rng.random(int(n)), rng.random(int(n))
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    return a[tri] + u[:, None] * (b - a)[tri] + v[:, None] * (c - a)[tri]


def surface_distances(points_a, points_b):
    """Nearest-neighbour distance from each point of ``a`` to the set ``b``.

    Parameters
    ----------
    points_a : (N, 3) float
    points_b : (M, 3) float

    Returns
    -------
    distances : (N,) float
    """
    from scipy.spatial import cKDTree
    d, _ = cKDTree(np.asarray(points_b, float)).query(np.asarray(points_a, float), k=1,
                                                      workers=-1)
    return d


def surface_metrics(reconstruction, ground_truth, n_samples=100_000, taus=DEFAULT_TAUS,
                    seed=0):
    """Chamfer-L1, Hausdorff and F-scores of a mesh against a ground-truth mesh.

    Parameters
    ----------
    reconstruction, ground_truth : trimesh.Trimesh
        Metres.
    n_samples : int
        Points sampled on each surface (default 100k, the Occupancy Networks convention).
    taus : sequence of float
        F-score thresholds, metres.
    seed : int

    Returns
    -------
    metrics : dict
        ``accuracy``, ``completeness``, ``chamfer_l1``, ``hausdorff`` (metres) and, per
        tau, ``precision@tau``, ``recall@tau``, ``fscore@tau`` (tau in mm in the key,
        e.g. ``fscore@10mm``).
    """
    rec = sample_surface(reconstruction, n_samples, seed)
    gt = sample_surface(ground_truth, n_samples, seed + 1)
    d_rec = surface_distances(rec, gt)      # reconstruction -> ground truth
    d_gt = surface_distances(gt, rec)       # ground truth -> reconstruction
    out = {"accuracy": float(d_rec.mean()), "completeness": float(d_gt.mean())}
    out["chamfer_l1"] = 0.5 * (out["accuracy"] + out["completeness"])
    out["hausdorff"] = float(max(d_rec.max(), d_gt.max()))
    for tau in taus:
        p = float(np.mean(d_rec <= tau))
        r = float(np.mean(d_gt <= tau))
        key = f"{tau * 1e3:g}mm"
        out[f"precision@{key}"] = p
        out[f"recall@{key}"] = r
        out[f"fscore@{key}"] = 2 * p * r / (p + r) if p + r > 0 else 0.0
    return out


def mesh_occupancy(mesh, points, nsamples=3):
    """Which points lie inside a (watertight) mesh, by ray parity (Open3D).

    Parameters
    ----------
    mesh : trimesh.Trimesh
    points : (N, 3) float
    nsamples : int
        Odd number of ray directions for a majority vote.

    Returns
    -------
    inside : (N,) bool
    """
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, dtype=np.float32)),
                        o3d.core.Tensor(np.asarray(mesh.faces, dtype=np.uint32)))
    pts = o3d.core.Tensor(np.asarray(points, dtype=np.float32).reshape(-1, 3))
    return scene.compute_occupancy(pts, nsamples=nsamples).numpy() > 0.5


def grid_occupancy(mesh, grid):
    """(nx, ny, nz) bool: voxels whose centre lies inside the mesh."""
    return mesh_occupancy(mesh, grid.centers().reshape(-1, 3)).reshape(grid.shape)


def inside_voxels(mesh, grid):
    """(nx, ny, nz) bool: voxels whose whole cube lies inside the mesh (all 8 corners).

    A lit ray can carve such a voxel only by passing through the object: these are the
    voxels a wrong decision would drill.
    """
    from .voxels import Grid
    corners = Grid(origin=grid.origin - grid.voxel_size / 2, voxel_size=grid.voxel_size,
                   shape=tuple(np.array(grid.shape) + 1))
    occ = grid_occupancy(mesh, corners)
    nx, ny, nz = grid.shape
    full = np.ones(grid.shape, bool)
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                full &= occ[dx:dx + nx, dy:dy + ny, dz:dz + nz]
    return full


def volume_metrics(occupied, truth):
    """IoU, precision and recall of occupied voxels.

    Parameters
    ----------
    occupied, truth : (nx, ny, nz) bool
        Reconstruction and ground truth on the same grid.

    Returns
    -------
    metrics : dict
        ``iou``, ``precision``, ``recall`` (1.0 where both sets are empty).
    """
    occupied = np.asarray(occupied, bool)
    truth = np.asarray(truth, bool)
    if occupied.shape != truth.shape:
        raise InputError("volumes", f"expected the same shape, found {occupied.shape} and "
                         f"{truth.shape}")
    inter = np.count_nonzero(occupied & truth)
    union = np.count_nonzero(occupied | truth)
    n_occ, n_truth = np.count_nonzero(occupied), np.count_nonzero(truth)
    return {"iou": inter / union if union else 1.0,
            "precision": inter / n_occ if n_occ else (1.0 if not n_truth else 0.0),
            "recall": inter / n_truth if n_truth else 1.0}
