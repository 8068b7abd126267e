"""Scores of a reconstruction against a ground-truth mesh, in the field's conventions.

Surface metrics use ``n`` points sampled uniformly on each surface (area-weighted, seeded)
and exact nearest-neighbour distances between the two samples (:class:`NearestPoints`:
Open3D's nearest-neighbour search, the same distances as a SciPy KD-tree, several times
faster where the surfaces are far apart):

- **accuracy**: mean distance from the reconstruction's samples to the ground truth's;
- **completeness**: mean distance from the ground truth's samples to the reconstruction's;
- **Chamfer-L1** = 0.5 * (accuracy + completeness), unsquared, metres (Occupancy
  Networks; Open3D's ``compute_metrics`` reports the sum instead, PyTorch3D squared sums);
- **Hausdorff** = the larger of the two maximum distances, metres
  (:func:`explain_hausdorff` says why it is large: fragments, a region no ray constrains,
  or the shape);
- **F-score at tau** (Tanks and Temples): precision = fraction of reconstruction samples
  within tau of the ground truth, recall = fraction of ground-truth samples within tau of
  the reconstruction, ``F = 2PR / (P + R)`` (a fraction, not percent).

Volumetric metrics compare occupancy at voxel centres: IoU, precision and recall of
occupied voxels, the reconstruction's from its voxels, the ground truth's from its mesh by
the **generalized winding number** (Jacobson et al. 2013; libigl's fast winding number,
Barill et al. 2018), which is right for the meshes users bring, not only watertight ones:

1. the mesh is cleaned: duplicated vertices merged, zero-area triangles and repeated
   triangles (the same three vertices in the same order) dropped;
2. each connected component (triangles sharing edges) is made consistently wound and then
   oriented outward: a closed component to a positive volume, an open one to a positive
   signed volume seen from its own area centroid. A closed or open component lying wholly
   inside a closed one keeps its orientation *relative to that container*: opposite to it
   makes a cavity (a hollow shell), the same makes a solid part; flipping every face of a
   mesh therefore changes nothing;
3. a point is inside when the winding number of the oriented mesh exceeds 0.5 and it lies
   in the mesh's bounding box. Overlapping parts are thus their union (their winding
   numbers add up to >= 1 inside any of them); a hole in an open surface is closed by the
   surface where the winding number crosses 0.5, for a planar hole exactly its flat cap
   (a box without its top face holds the volume of the box; a scan with small holes the
   volume of the closed scan).
"""

from dataclasses import dataclass

import igl
import numpy as np
import trimesh

from .errors import InputError, as_points
from .voxels import Grid

__all__ = ["sample_surface", "surface_distances", "surface_metrics", "winding_numbers",
           "mesh_occupancy", "grid_occupancy", "inside_voxels", "volume_metrics",
           "explain_hausdorff", "surface_reference", "surface_pair", "SurfacePair",
           "NearestPoints", "DEFAULT_TAUS"]

#: F-score thresholds, metres (5, 10, 20 mm).
DEFAULT_TAUS = (0.005, 0.01, 0.02)

#: Query points per call of the fast winding number (bounds the memory it takes).
CHUNK = 1 << 20


def _mesh_arrays(mesh):
    """(V, 3) float64 vertices and (F, 3) int64 faces of a mesh with triangles."""
    verts = np.ascontiguousarray(mesh.vertices, dtype=np.float64)
    faces = np.ascontiguousarray(mesh.faces, dtype=np.int64)
    if len(faces) == 0:
        raise InputError("mesh", "expected triangles, found none")
    if not np.all(np.isfinite(verts)):
        raise InputError("mesh", "expected finite vertices, found NaN/inf")
    return verts, faces


def _sample_faces(mesh, n, seed):
    """``n`` area-weighted surface samples (n, 3) and the triangle of each (n,) int."""
    verts, faces = _mesh_arrays(mesh)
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
    return a[tri] + u[:, None] * (b - a)[tri] + v[:, None] * (c - a)[tri], tri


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
    return _sample_faces(mesh, n, seed)[0]


class NearestPoints:
    """Exact nearest-neighbour distances to a fixed set of points, metres.

    Open3D's nearest-neighbour search (``open3d.core.nns``, a KD-tree over all cores):
    the distances a SciPy ``cKDTree`` gives, bit for bit, in a fraction of its time when
    the queries lie far from the points (a ball that reaches the nearest point holds
    many: 100k samples of a reconstruction 20 mm from 100k of the truth, 0.24 s against
    1.5 s on two cores).

    Parameters
    ----------
    points : (M, 3) float
        M >= 1.
    """

    def __init__(self, points):
        import open3d as o3d  # lazy: only scoring needs it here
        self.points = np.ascontiguousarray(as_points("points", points), dtype=np.float64)
        if len(self.points) == 0:
            raise InputError("points", "expected at least one point to measure distances to")
        self._search = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(self.points))
        self._search.knn_index()

    def distances(self, query):
        """``(N,)`` distance from each of ``query`` ``(N, 3)`` to its nearest point."""
        import open3d as o3d
        q = np.ascontiguousarray(np.asarray(query, dtype=np.float64).reshape(-1, 3))
        if len(q) == 0:
            return np.zeros(0)
        _, d2 = self._search.knn_search(o3d.core.Tensor(q), 1)
        return np.sqrt(d2.numpy()[:, 0])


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
    return NearestPoints(points_b).distances(points_a)


def surface_reference(ground_truth, n_samples=100_000, seed=1):
    """A ground truth's surface samples and their KD-tree, to score many meshes against.

    Parameters
    ----------
    ground_truth : trimesh.Trimesh
        Metres.
    n_samples, seed : int
        :func:`surface_metrics` samples the ground truth with ``seed + 1`` of its own.

    Returns
    -------
    points : (n_samples, 3) float
    tree : NearestPoints
        Of ``points``.
    """
    points = sample_surface(ground_truth, n_samples, seed)
    return points, NearestPoints(points)


@dataclass(frozen=True)
class SurfacePair:
    """A reconstruction's and a ground truth's surface samples and their distances.

    Attributes
    ----------
    points : (N, 3) float
        Samples of the reconstruction, metres.
    triangles : (N,) int
        The reconstruction's face each sample lies on.
    gt_points : (M, 3) float
        Samples of the ground truth, metres.
    gt_tree : NearestPoints
        Of ``gt_points``.
    d_rec : (N,) float
        Each reconstruction sample's distance to the ground truth's samples, metres.
    d_gt : (M,) float
        Each ground-truth sample's distance to the reconstruction's samples, metres.
    """

    points: np.ndarray
    triangles: np.ndarray
    gt_points: np.ndarray
    gt_tree: object
    d_rec: np.ndarray
    d_gt: np.ndarray


def surface_pair(reconstruction, ground_truth, n_samples=100_000, seed=0, reference=None):
    """Both surfaces sampled (the reconstruction with ``seed``, the ground truth with
    ``seed + 1``) and the nearest-neighbour distances either way: what
    :func:`surface_metrics` and :func:`explain_hausdorff` compute from.

    Parameters
    ----------
    reconstruction, ground_truth : trimesh.Trimesh
        Metres.
    n_samples, seed : int
    reference : (points, tree), optional
        :func:`surface_reference` of ``ground_truth`` with the same ``n_samples`` and
        ``seed + 1`` (shared between meshes scored against one ground truth).

    Returns
    -------
    pair : SurfacePair
    """
    rec, tri = _sample_faces(reconstruction, n_samples, seed)
    gt, tree = reference if reference is not None else \
        surface_reference(ground_truth, n_samples, seed + 1)
    return SurfacePair(rec, tri, gt, tree, tree.distances(rec), surface_distances(gt, rec))


def surface_metrics(reconstruction, ground_truth, n_samples=100_000, taus=DEFAULT_TAUS,
                    seed=0, pair=None):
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
    pair : SurfacePair, optional
        :func:`surface_pair` of these meshes, already computed (same samples).

    Returns
    -------
    metrics : dict
        ``accuracy``, ``completeness``, ``chamfer_l1``, ``hausdorff`` (metres) and, per
        tau, ``precision@tau``, ``recall@tau``, ``fscore@tau`` (tau in mm in the key,
        e.g. ``fscore@10mm``).
    """
    if pair is None:
        pair = surface_pair(reconstruction, ground_truth, n_samples, seed)
    d_rec, d_gt = pair.d_rec, pair.d_gt     # reconstruction -> truth, truth -> reconstruction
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


def _face_components(mesh):
    """Connected components of a mesh (triangles sharing an edge): (F,) int labels, count."""
    labels = trimesh.graph.connected_component_labels(mesh.face_adjacency,
                                                      node_count=len(mesh.faces))
    return labels, int(labels.max()) + 1 if len(labels) else 0


def _cleaned(mesh):
    """A new mesh: vertices merged, zero-area and repeated triangles dropped, wound
    consistently within each component."""
    verts, faces = _mesh_arrays(mesh)
    out = trimesh.Trimesh(verts, faces, process=False)
    out.merge_vertices()
    out.update_faces(out.nondegenerate_faces())
    f = out.faces
    if len(f) == 0:
        raise InputError("mesh", "expected a surface with area > 0, found a degenerate mesh "
                         "(all triangles have zero area)")
    first = np.argmin(f, axis=1)[:, None]           # rotate: same triangle, same order
    rolled = np.take_along_axis(f, (first + np.arange(3)) % 3, axis=1)
    _, keep = np.unique(rolled, axis=0, return_index=True)
    out.update_faces(np.sort(keep))
    out.remove_unreferenced_vertices()
    trimesh.repair.fix_winding(out)
    return out


def _component_properties(mesh, labels, k):
    """Per component: signed volume seen from its area centroid (k,), closed (k,) bool
    (every edge in two triangles, wound consistently) and bounding box (k, 3) x 2."""
    verts, faces = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    cross = np.cross(b - a, c - a)
    area = 0.5 * np.linalg.norm(cross, axis=1)
    weight = np.bincount(labels, area, k)
    centre = np.stack([np.bincount(labels, area * (a + b + c)[:, i] / 3, k)
                       for i in range(3)], axis=1) / np.maximum(weight, 1e-300)[:, None]
    o = centre[labels]
    volume = np.bincount(labels, np.einsum("ij,ij->i", a - o, np.cross(b - o, c - o)) / 6,
                         k)
    _, inverse, counts = np.unique(mesh.edges_sorted, axis=0, return_inverse=True,
                                   return_counts=True)
    border = mesh.edges_face[counts[inverse.ravel()] != 2]
    _, inverse, counts = np.unique(mesh.edges, axis=0, return_inverse=True,
                                   return_counts=True)           # wound consistently?
    border = np.concatenate([border, mesh.edges_face[counts[inverse.ravel()] != 1]])
    closed = np.ones(k, bool)
    closed[labels[border]] = False
    lo, hi = np.full((k, 3), np.inf), np.full((k, 3), -np.inf)
    np.minimum.at(lo, labels, np.minimum(np.minimum(a, b), c))
    np.maximum.at(hi, labels, np.maximum(np.maximum(a, b), c))
    return volume, closed, lo, hi


def _containers(mesh, labels, volume, closed, lo, hi, probes=8):
    """(k,) int: the smallest closed component wholly containing each one (-1: none).

    A component is contained when its bounding box lies in the container's and the
    container's winding number is +-1 (|w| > 0.5) at ``probes`` of its face centroids.
    """
    k = len(volume)
    order = np.argsort(labels, kind="stable")
    start = np.searchsorted(labels[order], np.arange(k + 1))
    centroids = mesh.triangles_center
    parent = np.full(k, -1)
    for j in np.flatnonzero(closed):
        inner = np.all(lo >= lo[j], axis=1) & np.all(hi <= hi[j], axis=1)
        inner &= np.abs(volume) < abs(volume[j])
        inner[j] = False
        cand = np.flatnonzero(inner)
        if len(cand) == 0:
            continue
        size = start[cand + 1] - start[cand]
        picks = [order[s + np.linspace(0, m - 1, min(probes, m)).astype(int)]
                 for s, m in zip(start[cand], size)]
        w = igl.fast_winding_number(np.asarray(mesh.vertices, np.float64),
                                    np.asarray(mesh.faces[labels == j], np.int64),
                                    centroids[np.concatenate(picks)])
        owner = np.repeat(cand, [len(p) for p in picks])
        outside = np.zeros(k, bool)
        outside[owner[np.abs(w) <= 0.5]] = True
        for i in cand[~outside[cand]]:
            if parent[i] < 0 or abs(volume[j]) < abs(volume[parent[i]]):
                parent[i] = j
    return parent


def _oriented(mesh):
    """(V, 3) float64 vertices and (F, 3) int64 faces of the cleaned mesh, each component
    oriented by the rules of the module docstring, and whether every component is closed
    (then the winding number is an integer off the surface)."""
    clean = _cleaned(mesh)
    labels, k = _face_components(clean)
    volume, closed, lo, hi = _component_properties(clean, labels, k)
    parent = _containers(clean, labels, volume, closed, lo, hi)
    given = np.where(volume < 0, -1, 1)
    want = np.zeros(k, int)
    for i in range(k):                   # a container's |volume| exceeds its contents'
        chain = [i]
        while want[chain[-1]] == 0 and parent[chain[-1]] >= 0:
            chain.append(parent[chain[-1]])
        for j in reversed(chain):
            if want[j] == 0:
                p = parent[j]
                want[j] = 1 if p < 0 else want[p] * given[j] * given[p]
    faces = np.array(clean.faces, dtype=np.int64)
    flip = (want != given)[labels]
    faces[flip] = faces[flip][:, ::-1]
    return np.ascontiguousarray(clean.vertices, dtype=np.float64), faces, bool(closed.all())


def _winding(verts, faces, points, chunk):
    """Fast winding numbers at (N, 3) float64 points, ``chunk`` points per call."""
    out = np.empty(len(points))
    for s in range(0, len(points), chunk):
        out[s:s + chunk] = igl.fast_winding_number(verts, faces, points[s:s + chunk])
    return out


def _inside(verts, faces, points, chunk):
    """(N,) bool: winding number > 0.5 within the bounding box of ``verts``."""
    inside = np.zeros(len(points), bool)
    box = np.all((points >= verts.min(axis=0)) & (points <= verts.max(axis=0)), axis=1)
    idx = np.flatnonzero(box)
    inside[idx] = _winding(verts, faces, np.ascontiguousarray(points[idx]), chunk) > 0.5
    return inside


def _query_points(points):
    """(N, 3) float64 C-contiguous finite points from any (..., 3) array."""
    arr = np.asarray(points, dtype=float)
    if arr.ndim < 1 or arr.shape[-1] != 3:
        raise InputError("points", f"expected an array of shape (N, 3), found shape "
                                   f"{arr.shape}")
    return np.ascontiguousarray(as_points("points", arr.reshape(-1, 3)))


def winding_numbers(mesh, points, chunk=CHUNK):
    """Generalized winding number of the cleaned and oriented mesh at points.

    About 1 inside a closed outward surface, 0 outside, k inside k overlapping parts; for
    an open surface the fraction of the full solid angle it covers, e.g. 5/6 at the centre
    of a box without its top face (module docstring).

    Parameters
    ----------
    mesh : trimesh.Trimesh
    points : (N, 3) float
        Metres.
    chunk : int
        Points per call of libigl's fast winding number.

    Returns
    -------
    winding : (N,) float
    """
    verts, faces, _ = _oriented(mesh)
    return _winding(verts, faces, _query_points(points), int(chunk))


def mesh_occupancy(mesh, points, chunk=CHUNK):
    """Which points lie inside a mesh: generalized winding number > 0.5.

    Right for overlapping parts (their union), open surfaces and scans with holes (closed
    where the winding number crosses 0.5), flipped normals and duplicated vertices or
    triangles; the rules are in the module docstring.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        Metres.
    points : (N, 3) float
        Metres.
    chunk : int
        Points per call of libigl's fast winding number (memory: about 100 bytes each).

    Returns
    -------
    inside : (N,) bool
    """
    verts, faces, _ = _oriented(mesh)
    return _inside(verts, faces, _query_points(points), int(chunk))


def _slab_inside(verts, faces, axes, chunk):
    """(n0, n1, n2) bool at the points of the coordinate ``axes`` (3 arrays), about
    ``chunk`` points at a time (slabs of constant x)."""
    n = [len(a) for a in axes]
    out = np.empty(n, bool)
    step = max(1, chunk // (n[1] * n[2]))
    for i in range(0, n[0], step):
        pts = np.stack(np.meshgrid(axes[0][i:i + step], axes[1], axes[2], indexing="ij"),
                       axis=-1).reshape(-1, 3)
        out[i:i + step] = _inside(verts, faces, pts, chunk).reshape(-1, n[1], n[2])
    return out


def _touched_blocks(verts, faces, axes, h, block):
    """(nb0, nb1, nb2) bool: blocks of ``block``^3 points that a triangle's bounding box
    may meet."""
    n = np.array([len(a) for a in axes])
    nb = -(-n // block)
    tri = verts[faces]
    start = np.array([a[0] for a in axes])
    lo = np.floor((tri.min(axis=1) - start) / h - 1e-3).astype(np.int64) // block
    hi = np.floor((tri.max(axis=1) - start) / h + 1e-3).astype(np.int64) // block
    lo, hi = np.clip(lo, 0, nb - 1), np.clip(hi, 0, nb - 1)
    touched = np.zeros(nb, bool)
    small = np.all(hi - lo <= 1, axis=1)
    for corner in np.ndindex(2, 2, 2):
        touched[tuple(np.minimum(lo[small] + corner, hi[small]).T)] = True
    for a, b in zip(lo[~small], hi[~small]):
        touched[a[0]:b[0] + 1, a[1]:b[1] + 1, a[2]:b[2] + 1] = True
    return touched


def _blocked_inside(verts, faces, axes, h, chunk, block=4):
    """:func:`_slab_inside` for a closed mesh: its winding number is constant off the
    surface, so a block of points that no triangle meets takes the value at one point."""
    n = np.array([len(a) for a in axes])
    touched = _touched_blocks(verts, faces, axes, h, block)

    def points(idx):
        return np.stack([axes[a][idx[:, a]] for a in range(3)], axis=1)

    value = np.zeros(touched.shape, bool)
    free = np.argwhere(~touched)
    value[tuple(free.T)] = _winding(verts, faces, points(free * block), chunk) > 0.5
    out = value[np.ix_(*[np.arange(m) // block for m in n])]
    offsets = np.argwhere(np.ones((block,) * 3, bool))
    busy = np.argwhere(touched)
    per = max(1, chunk // block ** 3)
    for s in range(0, len(busy), per):
        idx = (busy[s:s + per, None, :] * block + offsets[None]).reshape(-1, 3)
        idx = idx[np.all(idx < n, axis=1)]
        out[tuple(idx.T)] = _winding(verts, faces, points(idx), chunk) > 0.5
    return out


def grid_occupancy(mesh, grid, chunk=CHUNK):
    """(nx, ny, nz) bool: voxels whose centre lies inside the mesh (:func:`mesh_occupancy`).

    Only the centres within the mesh's bounding box are evaluated, about ``chunk`` at a
    time; for a closed mesh only those in blocks of 4^3 voxels near a triangle, and one
    per other block.
    """
    verts, faces, closed = _oriented(mesh)
    h = grid.voxel_size
    first = np.maximum(np.ceil((verts.min(axis=0) - grid.origin) / h - 0.5), 0).astype(int)
    last = np.minimum(np.floor((verts.max(axis=0) - grid.origin) / h - 0.5),
                      np.array(grid.shape) - 1).astype(int)
    occ = np.zeros(grid.shape, bool)
    if np.any(last < first):
        return occ
    axes = [grid.origin[a] + (np.arange(first[a], last[a] + 1) + 0.5) * h for a in range(3)]
    inside = (_blocked_inside(verts, faces, axes, h, int(chunk)) if closed
              else _slab_inside(verts, faces, axes, int(chunk)))
    occ[tuple(slice(f, l + 1) for f, l in zip(first, last))] = inside
    return occ


def inside_voxels(mesh, grid):
    """(nx, ny, nz) bool: voxels whose whole cube lies inside the mesh (all 8 corners).

    A lit ray can carve such a voxel only by passing through the object: these are the
    voxels a wrong decision would drill.
    """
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


def _checked_mask(unobserved, grid):
    """``unobserved`` as a bool array of the grid's shape, or None."""
    if unobserved is None:
        return None
    if grid is None:
        raise InputError("grid", "give the grid of unobserved")
    unobserved = np.asarray(unobserved, bool)
    if unobserved.shape != tuple(grid.shape):
        raise InputError("unobserved", f"expected shape {tuple(grid.shape)} (the grid), "
                                       f"found {unobserved.shape}")
    return unobserved


def _near_mask(points, mask, grid):
    """(N,) bool: any of the 8 voxels whose centres enclose each point is in ``mask``."""
    base = np.floor((points - grid.origin) / grid.voxel_size - 0.5).astype(np.int64)
    hit = np.zeros(len(points), bool)
    shape = np.array(grid.shape)
    for corner in np.ndindex(2, 2, 2):
        idx = base + np.array(corner)
        ok = np.all((idx >= 0) & (idx < shape), axis=1)
        hit[ok] |= mask[tuple(idx[ok].T)]
    return hit


def _fragment_table(reconstruction, tri, d_rec, gt_tree, far, small):
    """Per connected component of the reconstruction (k,): faces, max distance to the
    ground truth's samples (metres, over its samples and triangle centres) and whether it
    is a fragment; and the (F,) component label of each face."""
    clean = trimesh.Trimesh(*_mesh_arrays(reconstruction), process=False)
    clean.merge_vertices()                            # keeps the faces and their order
    labels, k = _face_components(clean)
    faces = np.bincount(labels, minlength=k)
    area = np.bincount(labels, clean.area_faces, k)
    d_face = gt_tree.distances(clean.triangles_center)
    far_max, near_min = np.zeros(k), np.full(k, np.inf)
    np.maximum.at(far_max, labels, d_face)
    np.minimum.at(near_min, labels, d_face)
    np.maximum.at(far_max, labels[tri], d_rec)
    np.minimum.at(near_min, labels[tri], d_rec)
    fragment = (area < small * area.max()) & (near_min > far)
    return faces, far_max, fragment, labels


def explain_hausdorff(reconstruction, ground_truth, n_samples=100_000, seed=0,
                      unobserved=None, grid=None, far=max(DEFAULT_TAUS), small=0.05,
                      region="voxels no ray constrains", pair=None):
    """Why a Hausdorff distance is large: fragments, a region no ray constrains, the shape.

    Samples both surfaces as :func:`surface_metrics` does (same ``n_samples`` and
    ``seed``: the same Hausdorff distance), splits the reconstruction into connected
    components and calls a component a **fragment** when it is small (less than
    ``small`` of the area of the largest component) and far (none of it within ``far`` of the
    ground truth). The Hausdorff distance is then recomputed without the fragments, and
    the farthest points that remain (within 10 % of that distance) are looked up in
    ``unobserved`` (a point counts when any of the 8 voxels whose centres enclose it does).

    Parameters
    ----------
    reconstruction, ground_truth : trimesh.Trimesh
        Metres.
    n_samples, seed : int
    unobserved, grid : (nx, ny, nz) bool and Grid, optional
        Voxels no ray constrains (e.g. ``Carving.unobserved``) and their grid.
    far : float
        Metres (default 20 mm, the largest F-score threshold).
    small : float
        Fraction of the largest component's area.
    region : str
        What ``unobserved`` stands for, in the sentence (e.g. "the part of the exact visual
        hull that is empty in the ground truth: shape no ray rules out").
    pair : SurfacePair, optional
        :func:`surface_pair` of these meshes, already computed (same samples).

    Returns
    -------
    explanation : dict
        ``hausdorff_mm``; ``farthest_on`` (``"reconstruction"``: a part far from the
        truth, ``"ground truth"``: a part of the truth the reconstruction misses);
        ``components``, ``fragments``, ``fragment_faces``; ``fragment_max_mm`` (the
        farthest fragment's distance, 0 without fragments);
        ``hausdorff_without_fragments_mm``; ``farthest_unconstrained`` (fraction of the
        farthest points without fragments that lie in unobserved voxels; None without
        ``unobserved``); ``cause``: ``"fragments"`` (removing them more than halves the
        distance), ``"unconstrained region"`` (most farthest points unobserved) or
        ``"shape"``; ``components_by_distance``: per component, farthest first, ``faces``,
        ``max_distance_mm``, ``fragment``; ``summary``: one sentence.
    """
    unobserved = _checked_mask(unobserved, grid)
    if pair is None:
        pair = surface_pair(reconstruction, ground_truth, n_samples, seed)
    rec, tri, gt, gt_tree = pair.points, pair.triangles, pair.gt_points, pair.gt_tree
    d_rec, d_gt = pair.d_rec, pair.d_gt
    hausdorff = max(d_rec.max(), d_gt.max())
    faces, far_max, fragment, labels = _fragment_table(reconstruction, tri, d_rec, gt_tree,
                                                       far, small)
    keep = ~fragment[labels[tri]]
    d_rec0 = d_rec[keep]
    d_gt0 = d_gt if keep.all() else surface_distances(gt, rec[keep]) if keep.any() else \
        np.full(len(gt), np.inf)
    rest = max(d_rec0.max() if len(d_rec0) else 0.0, d_gt0.max())
    out = {"hausdorff_mm": 1e3 * float(hausdorff),
           "farthest_on": "reconstruction" if d_rec.max() >= d_gt.max() else "ground truth",
           "components": len(faces), "fragments": int(fragment.sum()),
           "fragment_faces": int(faces[fragment].sum()),
           "fragment_max_mm": 1e3 * float(far_max[fragment].max(initial=0.0)),
           "hausdorff_without_fragments_mm": 1e3 * float(rest),
           "farthest_unconstrained": None}
    if unobserved is not None and np.isfinite(rest):
        pts = np.concatenate([rec[keep][d_rec0 >= 0.9 * rest], gt[d_gt0 >= 0.9 * rest]])
        out["farthest_unconstrained"] = float(_near_mask(pts, unobserved, grid).mean())
    if out["fragments"] and rest < 0.5 * hausdorff:
        out["cause"] = "fragments"
    elif (out["farthest_unconstrained"] or 0.0) > 0.5 and \
            out["farthest_on"] == "reconstruction":     # extra shape the rays allow
        out["cause"] = "unconstrained region"
    else:
        out["cause"] = "shape"
    order = np.argsort(-far_max)
    out["components_by_distance"] = [
        {"faces": int(faces[i]), "max_distance_mm": 1e3 * float(far_max[i]),
         "fragment": bool(fragment[i])} for i in order]
    out["summary"] = _hausdorff_sentence(out, region)
    return out


def _hausdorff_sentence(e, region):
    """One sentence from :func:`explain_hausdorff`'s dict."""
    head = f"Hausdorff {e['hausdorff_mm']:.1f} mm"
    if e["cause"] == "fragments":
        return (f"{head} comes from {e['fragments']} small fragment(s) "
                f"({e['fragment_faces']} faces, up to {e['fragment_max_mm']:.1f} mm from the "
                f"truth) among {e['components']} components; without them it is "
                f"{e['hausdorff_without_fragments_mm']:.1f} mm.")
    where = ("a part of the reconstruction far from the truth"
             if e["farthest_on"] == "reconstruction"
             else "a part of the truth the reconstruction misses")
    if e["cause"] == "unconstrained region":
        return (f"{head} comes from {where}, in {region} "
                f"({100 * e['farthest_unconstrained']:.0f} % of the farthest points).")
    frag = (f"; {e['fragments']} fragment(s) add little "
            f"({e['hausdorff_without_fragments_mm']:.1f} mm without them)"
            if e["fragments"] else "")
    return f"{head} comes from the shape: {where}{frag}."
