"""Regression guard: a small fixed box scene reconstructed end to end (synthesis, gating,
carving, backprojection, metrics), each result checked against an independent
computation made here from the documented rules, never against numbers from a run.

The box is axis-aligned and off-centre, so that the visibility of every segment, the
voxels inside the box and the voxels each segment crosses follow from slab tests in a
few lines of NumPy; nothing is taken from the library except the dark level fed to the
backprojection check (and that is checked to be near zero: the stack has no dark counts).
"""

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree
from scipy.special import ndtr

from conftest import segment_in_boxes
from data_synth import TwoWallSetup, grouped_patterns, synthesize
from shadowcarve import read_stack
from shadowcarve.backproject import backproject_stack
from shadowcarve.carve import carve_stack
from shadowcarve.gating import dark_levels
from shadowcarve.mesh import volume_mesh
from shadowcarve.metrics import grid_occupancy, surface_metrics, volume_metrics

C_LIGHT = 299_792_458.0
BOX_LO = np.array([0.013 - 0.15, -0.021 - 0.12, 0.017 - 0.18])
BOX_HI = np.array([0.013 + 0.15, -0.021 + 0.12, 0.017 + 0.18])
RES = 15
BIN, IRF = 16e-12, 128e-12


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    setup = TwoWallSetup(laser_grid=(4, 3), detector_grid=(14, 10))
    g = setup.geometry()
    mesh = trimesh.creation.box(extents=BOX_HI - BOX_LO)
    mesh.apply_translation(0.5 * (BOX_LO + BOX_HI))
    folder = tmp_path_factory.mktemp("regression")
    paths = {}
    for name, patterns, kw in (
            ("clean", None, dict(noiseless=True, dtype=np.float64)),
            ("clean_k4", grouped_patterns(g.n_spots, 4), dict(noiseless=True,
                                                              dtype=np.float64)),
            ("poisson", None, dict(seed=5))):
        paths[name] = str(folder / f"{name}.npz")
        synthesize(mesh, g, paths[name], patterns=patterns, photons=1000.0, dark=0.0,
                   bin_width=BIN, irf_fwhm=IRF, progress=False, **kw)
    return g, mesh, paths


# ---------------------------------------------------------------------------------------
# independent references

def analytic_visibility(g):
    """(L, S): True where the segment l -> s does not pass through the box's interior."""
    a = g.laser_points[:, None, :]
    d = g.detector_points[None, :, :] - a
    enter, leave = segment_in_boxes(a, d, BOX_LO, BOX_HI)
    return ~(leave - enter > 1e-12)


def voxel_boxes(grid):
    i, j, k = np.meshgrid(*(np.arange(n) for n in grid.shape), indexing="ij")
    lo = grid.origin + np.stack([i, j, k], -1).reshape(-1, 3) * grid.voxel_size
    return lo, lo + grid.voxel_size


def crossing_matrix(starts, ends, grid):
    """(R, V) bool: segment r meets voxel v's half-open cube over a positive length."""
    lo, hi = voxel_boxes(grid)
    d = ends - starts
    out = np.empty((len(starts), len(lo)), bool)
    for r in range(len(starts)):
        enter, leave = segment_in_boxes(starts[r], d[r], lo, hi)
        out[r] = (leave - enter) * np.linalg.norm(d[r]) > 1e-9 * grid.voxel_size
    return out


def centre_distance(starts, ends, grid):
    """(R, V) distance from each voxel centre to each segment."""
    lo, _ = voxel_boxes(grid)
    c = lo + grid.voxel_size / 2
    d = ends - starts
    t = np.clip(np.einsum("rvk,rk->rv", c[None] - starts[:, None], d)
                / np.einsum("rk,rk->r", d, d)[:, None], 0, 1)
    return np.linalg.norm(starts[:, None] + t[..., None] * d[:, None] - c[None], axis=-1)


def all_segments(g):
    ll, ss = np.meshgrid(np.arange(g.n_spots), np.arange(g.n_detectors), indexing="ij")
    return ll.ravel(), ss.ravel()


# ---------------------------------------------------------------------------------------

def test_synthesis_and_gating_give_the_analytic_visibility(scene):
    g, _, paths = scene
    vis = analytic_visibility(g)
    assert 0.2 < vis.mean() < 0.95                       # the box casts real shadows
    np.testing.assert_array_equal(np.load(paths["clean"][:-4] + ".visibility.npy"), vis)
    truth = np.where(vis, 1, -1)
    for name in ("clean", "clean_k4", "poisson"):
        rays, _, _ = carve_stack(read_stack(paths[name]), resolution=RES)
        np.testing.assert_array_equal(rays.state, truth, err_msg=name)


def test_exact_and_robust_carving_equal_the_brute_force_rules(scene):
    g, _, paths = scene
    vis = analytic_visibility(g)
    ll, ss = all_segments(g)
    rays, exact, _ = carve_stack(read_stack(paths["clean"]), resolution=RES, footprint=None)
    assert exact.mode == "exact"
    grid = exact.grid
    cross = crossing_matrix(g.laser_points[ll], g.detector_points[ss], grid)
    near = centre_distance(g.laser_points[ll], g.detector_points[ss], grid) \
        <= 0.5 * grid.voxel_size
    lit = vis[ll, ss]
    carved = (cross & near)[lit].sum(axis=0)
    shadow = cross[~lit].sum(axis=0)
    hull = (carved == 0) & (shadow > 0)
    np.testing.assert_array_equal(exact.occupied.ravel(), hull)
    np.testing.assert_array_equal(exact.shadow.ravel(), shadow)
    np.testing.assert_array_equal(exact.lit.ravel(), carved)
    assert 50 < hull.sum() < grid.n_voxels / 2
    # robust mode on the Poisson stack: the documented log-odds, evaluated here
    rays, robust, _ = carve_stack(read_stack(paths["poisson"]), resolution=RES, mode="robust",
                                  footprint=None)
    assert robust.mode == "robust" and np.all(rays.state != 0)
    eta, xi = 0.01, 0.85
    ev = np.clip(rays.evidence[ll, ss], -50, 50)
    eta_ray = np.maximum(1 / (1 + np.exp(ev)), eta)
    w = np.where(lit, np.clip(np.log(eta_ray / (1 - xi)) / np.log(eta / (1 - xi)), 0, 1), 0)
    lit_w = ((cross & near) * w[:, None]).sum(axis=0)
    log_odds = lit_w * np.log(eta / (1 - xi)) + shadow * np.log((1 - eta) / xi)
    np.testing.assert_allclose(robust.log_odds.ravel(), log_odds, rtol=1e-5, atol=1e-4)
    np.testing.assert_array_equal(robust.occupied.ravel(), (log_odds > 0) & (shadow > 0))


def test_carving_metrics_equal_independent_computations(scene):
    g, mesh, paths = scene
    _, carving, _ = carve_stack(read_stack(paths["clean"]), resolution=RES)
    grid = carving.grid
    lo, hi = voxel_boxes(grid)
    centre = lo + grid.voxel_size / 2
    truth = np.all((centre > BOX_LO) & (centre < BOX_HI), axis=1).reshape(grid.shape)
    np.testing.assert_array_equal(grid_occupancy(mesh, grid), truth)
    occ = carving.occupied
    inter, union = np.sum(occ & truth), np.sum(occ | truth)
    m = volume_metrics(occ, truth)
    assert m["iou"] == pytest.approx(inter / union, rel=1e-12)
    assert m["precision"] == pytest.approx(inter / occ.sum(), rel=1e-12)
    assert m["recall"] == pytest.approx(inter / truth.sum(), rel=1e-12)
    # surface metrics against an independent sampler (trimesh) and KD-tree: both are
    # estimates of the same expectations from n samples, so they agree within their
    # sampling errors
    rec = volume_mesh(carving.solid(), grid.origin, grid.voxel_size)
    n = 20_000
    got = surface_metrics(rec, mesh, n_samples=n)
    pr, _ = trimesh.sample.sample_surface(rec, n, seed=11)
    pg, _ = trimesh.sample.sample_surface(mesh, n, seed=12)
    d_rg = cKDTree(pg).query(pr)[0]
    d_gr = cKDTree(pr).query(pg)[0]
    for key, d in (("accuracy", d_rg), ("completeness", d_gr)):
        se = d.std() / np.sqrt(n)
        assert got[key] == pytest.approx(d.mean(), abs=5 * np.sqrt(2) * se), key
    chamfer = 0.5 * (d_rg.mean() + d_gr.mean())
    se = 0.5 * np.hypot(d_rg.std(), d_gr.std()) / np.sqrt(n)
    assert got["chamfer_l1"] == pytest.approx(chamfer, abs=5 * np.sqrt(2) * se)
    assert got["chamfer_l1"] > 0.01                   # a visual hull, not the box
    p, r = np.mean(d_rg <= 0.02), np.mean(d_gr <= 0.02)
    tol = 5 * np.sqrt(2) * np.sqrt((p * (1 - p) + r * (1 - r)) / n)
    assert got["precision@20mm"] == pytest.approx(p, abs=tol)
    assert got["recall@20mm"] == pytest.approx(r, abs=tol)


def _dense_backprojection(g, stack, grid, dark, tof):
    """b0 = A^T I0_hat and b1 = A^T (I - dark) from the explicit crossing matrix and
    untruncated Gaussian pulses; alpha, f and the occupancy by the documented rules."""
    patterns = stack.patterns
    ks, ls, ss = [], [], []
    for k in range(len(patterns)):
        for l in np.flatnonzero(patterns[k]):
            for s in range(g.n_detectors):
                ks.append(k)
                ls.append(l)
                ss.append(s)
    ks, ls, ss = map(np.array, (ks, ls, ss))
    # I0_hat is the light of every spot that is on, also of rays that miss the grid (no
    # voxel blocks them, but their pulses overlap those of the other rays); the
    # backprojection runs over the rays that enter the grid
    lp_all, dp_all = g.laser_points[ls], g.detector_points[ss]
    w_all = 1.0 / np.sum((lp_all - dp_all) ** 2, axis=1)
    tau_all = (np.linalg.norm(lp_all - g.laser_origin, axis=1)
               + np.linalg.norm(dp_all - lp_all, axis=1)
               + np.linalg.norm(dp_all - g.camera_origin, axis=1)) / C_LIGHT
    ks_all, ss_all = ks, ss
    enter, leave = segment_in_boxes(lp_all, dp_all - lp_all, grid.origin, grid.upper)
    keep = enter < leave
    ks, ls, ss = ks[keep], ls[keep], ss[keep]
    lp, dp = g.laser_points[ls], g.detector_points[ss]
    M = crossing_matrix(lp, dp, grid).astype(float)
    w = w_all[keep]
    T = stack.n_bins
    data = np.asarray(stack.transients, float)
    if tof:
        sigma = IRF / (2 * np.sqrt(2 * np.log(2)))
        edges = stack.t0 + np.arange(T + 1) * stack.bin_width
        pulse_all = np.diff(ndtr((edges[None, :] - tau_all[:, None]) / sigma), axis=1)
        pulse = pulse_all[keep]                                       # (R, T)
        i0 = np.zeros((len(patterns), g.n_detectors, T))
        np.add.at(i0, (ks_all, ss_all), w_all[:, None] * pulse_all)
        m0 = w * np.sum(pulse * i0[ks, ss], axis=1)
        m1 = w * np.sum(pulse * (data[ks, ss] - dark[ks, ss][:, None]), axis=1)
    else:
        i0 = np.zeros((len(patterns), g.n_detectors))
        np.add.at(i0, (ks_all, ss_all), w_all)
        m0 = w * i0[ks, ss]
        m1 = w * (data[ks, ss].sum(axis=1) - dark[ks, ss] * T)
    b0, b1 = M.T @ m0, M.T @ m1
    observed = b0 > 1e-12 * b0.max()
    alpha = np.percentile(b1[observed] / b0[observed], 75)
    f = np.zeros_like(b0)
    f[observed] = np.clip(1 - b1[observed] / (alpha * b0[observed]), 0, 1)
    thr = 0.9 * np.percentile(f[observed], 99.9)
    return b0, b1, alpha, f, (f >= thr) & observed


@pytest.mark.parametrize("name,tof", [("clean", True), ("clean_k4", True),
                                      ("clean_k4", False)])
def test_backprojection_equals_a_dense_matrix_computation(scene, name, tof):
    g, mesh, paths = scene
    stack = read_stack(paths[name])
    res = backproject_stack(stack, resolution=RES, tof=tof)
    dark = dark_levels(stack)
    assert np.all(dark >= 0) and dark.max() < 1e-3 * stack.transients.max()
    b0, b1, alpha, f, occ = _dense_backprojection(g, stack, res.grid, dark, tof)
    # the library truncates pulses at +-6 sigma (mass 2e-9 outside), here they are not:
    # each ray's matched filter may differ by ~1e-9 of the largest values it sees
    np.testing.assert_allclose(res.b0.ravel(), b0, rtol=1e-6, atol=1e-8 * b0.max())
    np.testing.assert_allclose(res.b1.ravel(), b1, rtol=1e-6,
                               atol=1e-8 * np.abs(b1).max())
    assert res.alpha == pytest.approx(alpha, rel=1e-6)
    np.testing.assert_allclose(res.value.ravel(), f, atol=1e-6)
    np.testing.assert_array_equal(res.occupied.ravel(), occ)
    assert occ.sum() > 10                        # not an empty reconstruction
    if name == "clean" and tof:
        # one spot per measurement, no noise: alpha is the synthesis' own
        assert res.alpha == pytest.approx(stack.extra["synth_alpha"], rel=1e-3)
    lo, hi = voxel_boxes(res.grid)
    centre = lo + res.grid.voxel_size / 2
    truth = np.all((centre > BOX_LO) & (centre < BOX_HI), axis=1)
    iou = np.sum(occ & truth) / np.sum(occ | truth)
    assert volume_metrics(res.occupied, truth.reshape(res.grid.shape))["iou"] == \
        pytest.approx(iou, rel=1e-12)
