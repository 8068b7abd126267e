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
