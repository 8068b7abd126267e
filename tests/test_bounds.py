import warnings

import numpy as np
import pytest

from shadowcarve import InputError
from shadowcarve.bounds import (SENSORS, equalize_rows, matched_filter_localize, mse_bound,
                                mutual_coherence, mutual_information, spectrum,
                                three_bounce_matrix)


def test_mse_through_the_svd_equals_the_closed_form():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(40, 12)) + 3 * np.eye(40, 12)
    sigma = 0.3
    mse, spec = mse_bound(A, sigma)
    closed = sigma ** 2 * np.trace(np.linalg.inv(A.T @ A)) / 12
    assert mse == pytest.approx(closed, rel=1e-10)
    assert spec.full_rank and np.isfinite(spec.condition_number)


def test_mutual_coherence_of_two_identical_columns_is_one():
    rng = np.random.default_rng(1)
    A = rng.normal(size=(30, 5))
    A[:, 3] = A[:, 1]
    assert mutual_coherence(A) == pytest.approx(1.0)
    assert mutual_coherence(np.eye(6)) == 0.0


def test_mutual_information_of_an_orthogonal_matrix():
    Q, _ = np.linalg.qr(np.random.default_rng(2).normal(size=(20, 8)))
    sigma, sigma_x = 0.5, 2.0
    assert mutual_information(Q, sigma, sigma_x) == pytest.approx(
        0.5 * 8 * np.log(1 + sigma_x ** 2 / sigma ** 2), rel=1e-12)


def test_noiseless_matched_filter_localisation_is_exact():
    rng = np.random.default_rng(3)
    axes = np.linspace(-0.05, 0.05, 4)
    vox = np.stack(np.meshgrid(axes, axes, axes + 1.5, indexing="ij"), -1).reshape(-1, 3)
    det = np.column_stack([rng.uniform(-0.5, 0.5, (16, 2)), np.zeros(16)])
    A = three_bounce_matrix(vox, det[:1], det, [0, 0, -1.0], [0.1, 0, -1.0],
                            SENSORS["spad"])
    assert A.shape[1] == len(vox) and np.all(A >= 0)
    idx = matched_filter_localize(A, A)          # every column as a measurement
    np.testing.assert_array_equal(idx, np.arange(len(vox)))


def test_rank_deficiency_has_documented_finite_answers():
    rng = np.random.default_rng(4)
    A = rng.normal(size=(25, 6))
    A[:, 2] = A[:, 4]                  # duplicated column
    A[:, 5] = 0.0                      # a voxel no path reaches
    with pytest.warns(RuntimeWarning, match="rank 4 < 6"):
        mse, spec = mse_bound(A, 0.1)
    assert mse == np.inf and spec.rank == 4 and spec.zero_columns == 1
    assert spec.condition_number == np.inf
    mse_t, _ = mse_bound(A, 0.1, truncate=True)
    assert np.isfinite(mse_t) and mse_t > 0
    assert np.isfinite(mutual_information(A, 0.1))
    with pytest.warns(RuntimeWarning, match="all-zero"):
        assert mutual_coherence(A) == pytest.approx(1.0)


@pytest.mark.parametrize("cond", [1e3, 1e8, 1e12])
def test_ill_conditioned_matrices_stay_finite(cond):
    rng = np.random.default_rng(5)
    U, _ = np.linalg.qr(rng.normal(size=(30, 10)))
    V, _ = np.linalg.qr(rng.normal(size=(10, 10)))
    s = np.logspace(0, -np.log10(cond), 10)
    A = U @ np.diag(s) @ V.T
    with warnings.catch_warnings():
        warnings.simplefilter("error")       # full rank: no warning
        mse, spec = mse_bound(A, 1e-3)
    assert np.isfinite(mse) and spec.condition_number == pytest.approx(cond, rel=1e-3)
    assert mse == pytest.approx(1e-6 * np.sum(1 / s ** 2) / 10, rel=1e-3)
    mse32, _ = mse_bound(A.astype(np.float32), 1e-3, truncate=True)
    assert np.isfinite(mse32) and not np.isnan(mutual_information(A.astype(np.float32), 1e-3))


def test_equalize_rows_and_bad_input():
    A = np.arange(6.0).reshape(3, 2)
    B = equalize_rows(A, 7)
    assert B.shape == (7, 2) and np.array_equal(B[3:6], A)
    with pytest.raises(InputError, match="finite"):
        spectrum(np.array([[np.nan, 1.0]]))
    with pytest.raises(InputError, match="sigma"):
        mse_bound(A, -1.0)


def test_localization_error_follows_snr_and_temporal_resolution():
    from shadowcarve.bounds import localization_task
    kw = dict(n_detectors=16, seed=0, realizations=60, half_width=6)
    spad = [localization_task("spad", snr_db=x, **kw)["error_m"] for x in (0, 20, 60)]
    assert spad[0] > spad[1] > spad[2]
    assert spad[2] == 0.0                       # noise-free in effect: exact
    streak = localization_task("streak", snr_db=20, **kw)["error_m"]
    pmd = localization_task("pmd", snr_db=20, **kw)["error_m"]
    assert streak < spad[1] < pmd


def test_photometric_mse_matches_monte_carlo_pseudo_inverse():
    from shadowcarve.bounds import photometric_task
    r = photometric_task("spad", 6, seed=2, grid=3, snr=10.0, n_rows=1)
    assert r["mse"] is not None and r["rank"] == 27
    # Monte Carlo with the same A: x ~ U[0, 1], y = A x + noise, x_hat = pinv(A) y
    rng = np.random.default_rng(2)
    axis = (np.arange(3) + 0.5) / 3 * 0.5 - 0.25
    vox = np.stack(np.meshgrid(axis, axis, axis + 1.5, indexing="ij"), -1).reshape(-1, 3)
    det = np.column_stack([rng.uniform(-0.5, 0.5, (6, 2)), np.zeros(6)])
    A = np.vstack([three_bounce_matrix(vox, [[0, 0, 0]], det[q:q + 1], [0, 0, -1.0],
                                       [0.1, 0, -1.0], SENSORS["spad"]) for q in range(6)])
    sigma = 0.5 * A.sum() / A.shape[0] / 10.0
    mc = np.random.default_rng(9)
    x = mc.random((27, 4000))
    y = A @ x + sigma * mc.standard_normal((A.shape[0], 4000))
    x_hat = np.linalg.pinv(A) @ y
    assert np.mean((x_hat - x) ** 2) == pytest.approx(r["mse"], rel=0.05)


def test_blockwise_svd_bounds_equal_the_direct_svd():
    from shadowcarve.bounds import TallSVD, singular_value_bounds
    rng = np.random.default_rng(11)
    U, _ = np.linalg.qr(rng.normal(size=(500, 9)))
    V, _ = np.linalg.qr(rng.normal(size=(9, 9)))
    s = np.logspace(0, -10, 9)                      # condition number 1e10
    A = U @ np.diag(s) @ V.T
    svd = TallSVD(9)
    for i in range(0, 500, 37):                     # uneven blocks
        svd.add(A[i:i + 37])
    assert svd.rows == 500
    np.testing.assert_allclose(svd.singular_values(), s, rtol=1e-5)
    out = singular_value_bounds(svd.singular_values(), 500, 9, 0.2, sigma_x=1.5)
    mse, spec = mse_bound(A, 0.2)
    assert out["rank"] == 9 and out["mse"] == pytest.approx(mse, rel=1e-4)
    assert out["condition_number"] == pytest.approx(1e10, rel=1e-4)
    assert out["mi_nats"] == pytest.approx(mutual_information(A, 0.2, 1.5), rel=1e-9)
    assert mutual_coherence(svd.r) == pytest.approx(mutual_coherence(A), abs=1e-9)
    B = A.copy()
    B[:, 4] = B[:, 1]                               # rank-deficient
    svd = TallSVD(9)
    svd.add(B)
    out = singular_value_bounds(svd.singular_values(), 500, 9, 0.2)
    assert out["rank"] == 8 and out["mse"] is None and out["condition_number"] is None
    assert np.isfinite(out["mse_truncated"])


def test_detector_placements():
    from shadowcarve.bounds import place_detectors
    rng = np.random.default_rng(0)
    grid = place_detectors(16, rng, "grid", wall=1.0)
    centres = np.array([-0.375, -0.125, 0.125, 0.375])
    assert grid.shape == (16, 3) and np.all(grid[:, 2] == 0)
    np.testing.assert_allclose(np.unique(grid[:, 0]), centres)
    np.testing.assert_allclose(np.unique(grid[:, 1]), centres)
    rnd = place_detectors(50, rng, "random", wall=2.0)
    assert np.all(np.abs(rnd[:, :2]) <= 1.0) and len(np.unique(rnd[:, 0])) == 50
    # a curved wall given as points: detectors are drawn from them
    t = np.linspace(0, np.pi / 2, 40)
    wall = np.column_stack([np.cos(t), np.sin(t), np.zeros(40)])
    pick = place_detectors(10, rng, "random", wall_points=wall)
    assert all(np.any(np.all(wall == p, axis=1)) for p in pick)
    even = place_detectors(40, rng, "grid", wall_points=wall)
    assert np.array_equal(even, wall)
    with pytest.raises(InputError, match="n_detectors"):
        place_detectors(41, rng, "random", wall_points=wall)
    with pytest.raises(InputError, match="placement"):
        place_detectors(4, rng, "spiral")


def test_two_bounce_bounds_of_the_shadow_operator():
    from shadowcarve.bounds import strided_patterns, two_bounce_task, two_wall_geometry
    assert strided_patterns(5, 2).tolist() == [[1, 0, 1, 0, 1], [0, 1, 0, 1, 0]]
    kw = dict(grid=3, side=0.3, spots=(3, 2), detectors=(4, 3), n_rows=1)
    per_spot = two_bounce_task("streak", 6, 0, **kw)
    # multiplexed rows are sums of per-ray rows: never more rank than one spot at a time
    for sensor in ("streak", "pmd", "intensity"):
        assert two_bounce_task(sensor, 1, 0, **kw)["rank"] <= per_spot["rank"]
    # one spot per measurement: each transient holds one ray, so the intensity already
    # has the rank of the ray-voxel incidence
    assert two_bounce_task("intensity", 6, 0, **kw)["rank"] == per_spot["rank"]
    # intensity only with every spot on: 12 detectors give 12 numbers for 27 voxels
    blind = two_bounce_task("intensity", 1, 0, **kw)
    assert blind["rows"] == 12 and blind["rank"] <= 12 and blind["mse"] is None
    assert np.isfinite(blind["mse_truncated"]) and per_spot["voxels"] == 27
    # the rank is that of the ray-voxel incidence: an independent count of the voxels
    # each ray crosses, by dense sampling of the segments
    g = two_wall_geometry((3, 2), (4, 3))
    centre = 0.5 * (g.laser_points.mean(0) + g.detector_points.mean(0))
    lo = centre - 0.15
    R = np.zeros((6 * 12, 27))
    t = np.linspace(0, 1, 20001)[:, None]
    for i, l in enumerate(g.laser_points):
        for j, s in enumerate(g.detector_points):
            p = l + t * (s - l)
            idx = np.floor((p - lo) / 0.1).astype(int)
            ok = np.all((idx >= 0) & (idx < 3), axis=1)
            R[i * 12 + j, np.unique(np.ravel_multi_index(idx[ok].T, (3, 3, 3)))] = 1
    assert per_spot["rank"] == np.linalg.matrix_rank(R)
    assert per_spot["zero_columns"] == np.count_nonzero(R.sum(0) == 0)


def test_verdicts_follow_the_numbers():
    from shadowcarve.bounds import assess
    good = [{"sensor": s, "n_detectors": n, "coherence": c}
            for s, n, c in [("spad", 4, 0.9), ("spad", 16, 0.8), ("pmd", 4, 0.99),
                            ("pmd", 16, 0.98)]]
    assert [c["agrees"] for c in assess("spectrum", good)] == [True, True]
    bad = [dict(r, coherence=1 - r["coherence"]) for r in good]   # finer is now worse
    assert [c["agrees"] for c in assess("spectrum", bad)] == [False, False]
    one_sensor = [r for r in good if r["sensor"] == "spad"]
    assert [c["claim"] for c in assess("spectrum", one_sensor)] == [
        "coherence falls with more detectors"]


def test_quoted_error_check_leaves_saturated_points_out():
    from shadowcarve.bounds import assess
    from shadowcarve.bounds.claims import quoted_error_check
    rows = [{"sensor": "streak", "snr_db": 0.0, "error_m": 12e-6, "saturated": 0.98},
            {"sensor": "streak", "snr_db": 20.0, "error_m": 2e-6, "saturated": 0.0}]
    # only the saturated 0 dB point is in the quoted 5-20 um: a lower bound, no evidence
    check = quoted_error_check(rows, "streak", 5e-6, 20e-6)
    assert check["agrees"] is False
    assert "0 dB 12 um (saturated)" in check["evidence"] and "left out" in check["evidence"]
    rows[1]["error_m"] = 8e-6                   # an unsaturated point in range
    check = quoted_error_check(rows, "streak", 5e-6, 20e-6)
    assert check["agrees"] is True and "in range at 20 dB" in check["evidence"]
    every = [dict(r, saturated=0.5) for r in rows]
    assert quoted_error_check(every, "streak", 5e-6, 20e-6)["agrees"] is None
    assert [c["agrees"] for c in assess("localization", rows)] == [True]


def test_quick_subsampling_of_a_geometry(small_geometry):
    from shadowcarve.bounds.two_bounce import subsample_geometry
    g = subsample_geometry(small_geometry, 5, (6, 4))
    assert g.n_spots == 5 and g.detector_grid == (6, 4) and g.n_detectors == 24
    # evenly spaced: the first and last spot and detector are kept, so is the extent
    np.testing.assert_array_equal(g.laser_points[[0, -1]], small_geometry.laser_points[[0, -1]])
    np.testing.assert_array_equal(g.detector_points[[0, -1]],
                                  small_geometry.detector_points[[0, -1]])
    assert len(g.detector_normals) == 24
    assert subsample_geometry(small_geometry, 100, (100, 100)) is small_geometry
