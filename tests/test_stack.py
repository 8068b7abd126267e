import os
import zipfile

import h5py
import numpy as np
import pytest

from shadowcarve import FORMAT, InputError, StackWriter, TransientStack, read_stack, write_stack
from conftest import assert_same_stack


def _stack(geometry, K=None, T=40, dtype=np.uint16, seed=0, **changes):
    rng = np.random.default_rng(seed)
    L, S = geometry.n_spots, geometry.n_detectors
    K = L if K is None else K
    patterns = np.eye(L, dtype=np.uint8) if K == L else np.ones((K, L), np.uint8)
    counts = rng.integers(0, 50, size=(K, S, T)).astype(dtype)
    kw = dict(geometry=geometry, patterns=patterns, transients=counts, bin_width=8e-12,
              t0=1.1e-8, irf_fwhm=1.28e-10, extra={"note": np.array("hello"),
                                                    "gain": np.arange(3.0)})
    kw.update(changes)
    return TransientStack(**kw)


def _same(a, b):
    assert_same_stack(a, b)


@pytest.mark.parametrize("ext", [".npz", ".h5"])
@pytest.mark.parametrize("dtype", [np.uint16, np.int32, np.float32, np.float64])
def test_round_trip_is_exact(tmp_path, small_geometry, ext, dtype):
    stack = _stack(small_geometry, dtype=dtype)
    path = tmp_path / ("s" + ext)
    write_stack(stack, path)
    with read_stack(path) as back:
        _same(stack, back)
        assert back.source == str(path)


def test_round_trip_keeps_lambertian_geometry(tmp_path, small_setup):
    stack = _stack(small_setup.geometry(lambertian=True))
    for ext in (".npz", ".h5"):
        write_stack(stack, tmp_path / ("s" + ext))
        with read_stack(tmp_path / ("s" + ext)) as back:
            _same(stack, back)


def test_npz_is_memory_mapped_in_stored_dtype(tmp_path, small_geometry):
    stack = _stack(small_geometry, dtype=np.uint16)
    write_stack(stack, tmp_path / "s.npz")
    back = read_stack(tmp_path / "s.npz")
    assert isinstance(back.transients, np.memmap)
    assert back.transients.dtype == np.uint16
    np.testing.assert_array_equal(back.measurement(3), stack.transients[3])


def test_h5_reads_one_measurement_at_a_time(tmp_path, small_geometry):
    stack = _stack(small_geometry, dtype=np.uint16)
    write_stack(stack, tmp_path / "s.h5")
    with read_stack(tmp_path / "s.h5") as back:
        assert isinstance(back.transients, h5py.Dataset)
        assert back.transients.chunks[0] == 1
        np.testing.assert_array_equal(back.measurement(5), stack.transients[5])


def test_plain_numpy_savez_file_is_readable(tmp_path, small_geometry):
    """A stack written by hand with np.savez (as a user would) reads and memory-maps."""
    g = small_geometry
    counts = np.ones((1, g.n_detectors, 7), np.uint8)
    np.savez(tmp_path / "hand.npz", format=FORMAT, laser_origin=g.laser_origin,
             camera_origin=g.camera_origin, laser_points=g.laser_points,
             detector_points=g.detector_points, patterns=np.ones((1, g.n_spots)),
             transients=counts, bin_width=1e-11, t0=0.0, irf_fwhm=5e-11, my_key=[1, 2])
    s = read_stack(tmp_path / "hand.npz")
    assert s.n_measurements == 1 and s.n_bins == 7 and s.transients.dtype == np.uint8
    assert isinstance(s.transients, np.memmap)
    np.testing.assert_array_equal(s.extra["my_key"], [1, 2])
    np.savez_compressed(tmp_path / "hand_c.npz", **dict(np.load(tmp_path / "hand.npz")))
    s = read_stack(tmp_path / "hand_c.npz")  # compressed: loaded, still uint8
    assert s.transients.dtype == np.uint8 and not isinstance(s.transients, np.memmap)


def test_stack_sizes_and_bins(small_geometry):
    s = _stack(small_geometry, T=40)
    assert (s.n_measurements, s.n_spots, s.n_detectors, s.n_bins) == (
        small_geometry.n_spots, small_geometry.n_spots, small_geometry.n_detectors, 40)
    assert s.bin_edges[0] == s.t0 and s.bin_edges[-1] == pytest.approx(s.t0 + 40 * 8e-12)
    np.testing.assert_array_equal(s.spots_on(2), [2])


@pytest.mark.parametrize("changes, field", [
    (dict(bin_width=0.0), "bin_width"),
    (dict(bin_width=-1e-12), "bin_width"),
    (dict(irf_fwhm=0.0), "irf_fwhm"),
    (dict(irf_fwhm=np.nan), "irf_fwhm"),
    (dict(t0=np.inf), "t0"),
    (dict(patterns=np.full((12, 12), 2)), "patterns"),
    (dict(patterns=np.eye(12)[:, :11]), "patterns"),          # L mismatch
    (dict(patterns=np.eye(12)[:11]), "patterns"),               # spot 11 never on
    (dict(patterns=np.vstack([np.eye(12), np.zeros((1, 12))])), "patterns"),  # empty row
])
def test_validation_names_the_field(small_geometry, changes, field):
    with pytest.raises(InputError, match=f"'{field}'"):
        _stack(small_geometry, **changes)


def test_transient_validation(small_geometry):
    g = small_geometry
    K, S = g.n_spots, g.n_detectors
    base = dict(geometry=g, patterns=np.eye(K), bin_width=1e-11, t0=0.0, irf_fwhm=1e-10)
    bad = np.zeros((K, S, 5))
    bad[3, 2, 1] = np.nan
    with pytest.raises(InputError, match="'transients'.*NaN"):
        TransientStack(transients=bad, **base)
    bad[3, 2, 1] = -1
    with pytest.raises(InputError, match="'transients'.*>= 0"):
        TransientStack(transients=bad, **base)
    for shape in [(K - 1, S, 5), (K, S + 1, 5), (K, S, 0), (K, S)]:
        with pytest.raises(InputError, match="'transients': expected shape"):
            TransientStack(transients=np.zeros(shape), **base)
    with pytest.raises(InputError, match="'transients'.*dtype"):
        TransientStack(transients=np.zeros((K, S, 5), complex), **base)


def _rewrite(src, dst, **changes):
    data = dict(np.load(src))
    for k, v in changes.items():
        if v is None:
            data.pop(k)
        else:
            data[k] = v
    np.savez(dst, **data)


@pytest.mark.parametrize("changes, message", [
    (dict(format=None), "'format'"),
    (dict(format="other/1"), "'format'"),
    (dict(laser_points=None), "'laser_points'"),
    (dict(patterns=None), "'patterns'"),
    (dict(bin_width=None), "'bin_width'"),
    (dict(transients=None), "'transients'"),
    (dict(detector_points=np.zeros((3, 3)), detector_grid=None, detector_normals=None),
     "'transients': expected shape"),
    (dict(detector_grid=np.array([5, 5])), "'detector_grid'"),
])
def test_bad_files(tmp_path, small_geometry, changes, message):
    write_stack(_stack(small_geometry), tmp_path / "good.npz")
    _rewrite(tmp_path / "good.npz", tmp_path / "bad.npz", **changes)
    with pytest.raises(InputError, match=message):
        read_stack(tmp_path / "bad.npz")


def test_unreadable_files(tmp_path):
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    (tmp_path / "junk.h5").write_bytes(b"not hdf5")
    for name in ("junk.npz", "junk.h5"):
        with pytest.raises(InputError, match="not a readable"):
            read_stack(tmp_path / name)
    with pytest.raises(InputError, match="no such file"):
        read_stack(tmp_path / "missing.npz")
    with pytest.raises(InputError, match="extension"):
        read_stack(tmp_path / "stack.txt")
    with h5py.File(tmp_path / "other.h5", "w") as f:
        f["data"] = np.zeros(3)
    with pytest.raises(InputError, match="'format'"):
        read_stack(tmp_path / "other.h5")


def test_writer_is_atomic(tmp_path, small_geometry):
    g = small_geometry
    S, T = g.n_detectors, 10
    target = tmp_path / "s.npz"
    with pytest.raises(InputError, match="'transients'"):
        with StackWriter(target, g, np.eye(g.n_spots), T, 1e-11, 0.0, 1e-10,
                         np.uint16) as w:
            w.write(np.zeros((S, T)))
            w.write(np.full((S, T), -1.0))  # negative counts: refused mid-way
    assert not target.exists()
    assert os.listdir(tmp_path) == []   # no temporary file left behind
    with pytest.raises(InputError, match="2 of 12 measurements"):
        with StackWriter(tmp_path / "t.h5", g, np.eye(g.n_spots), T, 1e-11, 0.0, 1e-10,
                         np.uint16) as w:
            w.write(np.zeros((S, T)))
            w.write(np.zeros((S, T)))
    assert os.listdir(tmp_path) == []
    with pytest.raises(InputError, match="does not fit"):
        with StackWriter(target, g, np.eye(g.n_spots), T, 1e-11, 0.0, 1e-10, np.uint8) as w:
            w.write(np.full((S, T), 300))
    assert os.listdir(tmp_path) == []


def test_npz_members_are_stored_uncompressed(tmp_path, small_geometry):
    write_stack(_stack(small_geometry), tmp_path / "s.npz")
    with zipfile.ZipFile(tmp_path / "s.npz") as zf:
        assert all(i.compress_type == zipfile.ZIP_STORED for i in zf.infolist())
