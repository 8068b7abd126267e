"""tal (y-tal HDF5_TAL) captures and the first paper's .mat files <-> transient stacks.

Files "written by y-tal" are made with y-tal's own API (``NLOSCaptureData`` and
``tal.io.write_capture``) when y-tal is installed; the same tests also run on files
written the way y-tal 0.20 writes them (``_write_like_ytal``: enum datasets, empty
datasets for None, scene_info as a YAML string) so that they run without it.
"""

import json
import os

import h5py
import numpy as np
import pytest
import scipy.io
import yaml

from shadowcarve import SPEED_OF_LIGHT, InputError, TransientStack, path_times, write_stack
from shadowcarve.cli import main
from conftest import assert_same_stack
from shadowcarve.io import detect_format, read_any, read_mat, read_tal, write_tal
from shadowcarve.io.tal import GRID_FORMATS, H_FORMATS

C = SPEED_OF_LIGHT


# ---------------------------------------------------------------------------------------
# helpers

def _stack(geometry, K="eye", T=40, dtype=np.uint16, seed=0, **changes):
    rng = np.random.default_rng(seed)
    L, S = geometry.n_spots, geometry.n_detectors
    patterns = np.eye(L, dtype=np.uint8) if K == "eye" else np.ones((1, L), np.uint8)
    counts = rng.integers(0, 60, size=(patterns.shape[0], S, T)).astype(dtype)
    kw = dict(geometry=geometry, patterns=patterns, transients=counts, bin_width=8e-12,
              t0=1.1e-8, irf_fwhm=1.28e-10,
              extra={"note": np.array("hello"), "gain": np.arange(3.0),
                     "synth_seed": np.int64(7)})
    kw.update(changes)
    return TransientStack(**kw)


def _assert_same_stack(a, b, ignore=("tal_layout",)):
    assert_same_stack(a, b, ignore)


def _h5_fields(path):
    """Every root dataset of an HDF5 file: (dtype, value) with Empty as None."""
    out = {}
    with h5py.File(path, "r") as f:
        for key, ds in f.items():
            value = ds[()]
            out[key] = (ds.dtype, None if isinstance(value, h5py.Empty) else value)
    return out


def _assert_same_h5(a, b):
    fa, fb = _h5_fields(a), _h5_fields(b)
    assert sorted(fa) == sorted(fb)
    for key in fa:
        (da, va), (db, vb) = fa[key], fb[key]
        assert da == db, key
        if va is None or vb is None:
            assert va is None and vb is None, key
        else:
            np.testing.assert_array_equal(va, vb, err_msg=key)


_ENUM_DT = {
    "H_format": H_FORMATS, "sensor_grid_format": GRID_FORMATS,
    "laser_grid_format": GRID_FORMATS,
    "volume_format": {"UNKNOWN": 0, "N_3": 1, "X_Y_Z_3": 2, "X_Y_3": 3},
}


def _write_like_ytal(path, fields):
    """What tal.io.write_capture (y-tal 0.20, tal/io/capture_data.py) stores: enums as
    (1,) int enum datasets, None as empty float datasets, dicts as YAML strings."""
    with h5py.File(path, "w") as f:
        for key, value in fields.items():
            if value is None:
                f[key] = h5py.Empty(float)
            elif key in _ENUM_DT:
                ds = f.create_dataset(key, (1,), dtype=h5py.enum_dtype(
                    dict(_ENUM_DT[key]), basetype="i"))
                ds[0] = _ENUM_DT[key][value]
            elif isinstance(value, dict):
                f[key] = yaml.dump(value)
            else:
                f[key] = value


def _need_tal():
    """y-tal, or a skip; ``SHADOWCARVE_REQUIRE_TAL=1`` (make test-tal) makes it a failure."""
    if os.environ.get("SHADOWCARVE_REQUIRE_TAL") == "1":
        import tal
        return tal
    return pytest.importorskip("tal")


def _write_with_ytal(path, fields):
    tal = _need_tal()
    import tal.io
    from tal.enums import GridFormat, HFormat, VolumeFormat
    data = tal.io.NLOSCaptureData()
    enums = {"H_format": HFormat, "sensor_grid_format": GridFormat,
             "laser_grid_format": GridFormat, "volume_format": VolumeFormat}
    for key, value in fields.items():
        setattr(data, key, enums[key][value] if key in enums and value is not None
                else value)
    tal.io.write_capture(str(path), data)


@pytest.fixture(params=["like-ytal", "y-tal"])
def tal_writer(request):
    if request.param == "y-tal":
        _need_tal()
        return _write_with_ytal
    return _write_like_ytal


def _two_walls(nl=(3, 2), ns=(4, 3), seed=1):
    """float32 X_Y_3 grids as y-tal renders them: spots on x = 0.6, sensors on x = -0.6."""
    rng = np.random.default_rng(seed)
    ly, lz = np.meshgrid(np.linspace(-0.3, 0.3, nl[0]), np.linspace(-0.2, 0.2, nl[1]),
                         indexing="ij")
    lasers = np.stack([np.full(ly.shape, 0.6), ly, lz], axis=-1)
    sy, sz = np.meshgrid(np.linspace(-0.5, 0.5, ns[0]), np.linspace(-0.4, 0.4, ns[1]),
                         indexing="ij")
    sensors = np.stack([np.full(sy.shape, -0.6), sy, sz], axis=-1)
    lasers = (lasers + rng.normal(0, 1e-3, lasers.shape)).astype(np.float32)
    sensors = (sensors + rng.normal(0, 1e-3, sensors.shape)).astype(np.float32)
    return lasers, sensors


def _paths_m(lasers, sensors, g, h, legs=True):
    """(L, S) path lengths in metres, float64 from the stored coordinates."""
    lp = lasers.reshape(-1, 3).astype(float)
    sp = sensors.reshape(-1, 3).astype(float)
    mid = np.linalg.norm(lp[:, None] - sp[None], axis=2)
    if not legs:
        return mid
    first = np.linalg.norm(lp - np.asarray(g, float), axis=1)
    last = np.linalg.norm(sp - np.asarray(h, float), axis=1)
    return first[:, None] + mid + last[None, :]


def _exhaustive_capture(seed=0, accounts=True):
    """A T_Lx_Ly_Sx_Sy capture with one count of a known size at each pair's bin."""
    lasers, sensors = _two_walls()
    g = np.array([0.3, -1.5, 0.0], np.float32)
    h = np.array([-0.3, -1.5, 0.1], np.float32)
    dt, ts = 0.003, 1.0
    paths = _paths_m(lasers, sensors, g, h, legs=accounts)
    bins = np.floor((paths - ts) / dt).astype(int)
    T = int(bins.max()) + 5
    (Lx, Ly), (Sx, Sy) = lasers.shape[:2], sensors.shape[:2]
    H = np.zeros((T, Lx, Ly, Sx, Sy), np.float32)
    rng = np.random.default_rng(seed)
    amounts = rng.integers(1, 1000, size=bins.shape).astype(np.float32)
    for li in range(Lx * Ly):
        ix, iy = divmod(li, Ly)
        for si in range(Sx * Sy):
            jx, jy = divmod(si, Sy)
            H[bins[li, si], ix, iy, jx, jy] = amounts[li, si]
    normal = lambda n, shape: np.broadcast_to(np.array(n, np.float32),  # noqa: E731
                                              shape).copy()
    fields = {
        "H": H, "H_format": "T_Lx_Ly_Sx_Sy", "sensor_xyz": h, "sensor_grid_xyz": sensors,
        "sensor_grid_normals": normal([1, 0, 0], sensors.shape),
        "sensor_grid_format": "X_Y_3", "laser_xyz": g, "laser_grid_xyz": lasers,
        "laser_grid_normals": normal([-1, 0, 0], lasers.shape),
        "laser_grid_format": "X_Y_3", "volume_format": None, "delta_t": dt,
        "t_start": ts, "t_accounts_first_and_last_bounces": accounts,
        "scene_info": {"tal_version": "0.20.0",
                       "config": {"bin_width_opl": dt, "start_opl": ts, "scan_type":
                                  "exhaustive"},
                       "volume": {"center": np.array([0.0, 0.05, 0.0], np.float32),
                                  "size": np.array([0.5, 0.6, 0.4]),
                                  "rotation": np.zeros(3, np.float32)}}}
    return fields, bins, amounts


# ---------------------------------------------------------------------------------------
# stack -> tal -> stack

@pytest.mark.parametrize("K", ["eye", "one"])
@pytest.mark.parametrize("dtype", [np.uint16, np.float32, np.float64])
def test_stack_tal_stack_is_exact(tmp_path, small_setup, K, dtype):
    stack = _stack(small_setup.geometry(lambertian=True), K=K, dtype=dtype)
    write_tal(stack, tmp_path / "s.hdf5")
    with read_tal(tmp_path / "s.hdf5") as back:
        _assert_same_stack(stack, back)
        expected = "T_Li_Si" if K == "eye" else "T_Sx_Sy"
        assert json.loads(str(back.extra["tal_layout"]))["H_format"] == expected


def test_stack_tal_stack_without_grid_volume_or_normals(tmp_path, small_setup):
    g = small_setup.geometry()
    from shadowcarve import Geometry
    bare = Geometry(laser_origin=g.laser_origin, camera_origin=g.camera_origin,
                    laser_points=g.laser_points, detector_points=g.detector_points)
    stack = _stack(bare, K="one", t0=-3.3e-9, bin_width=1.7e-11, irf_fwhm=9.1e-11,
                   extra={})
    write_tal(stack, tmp_path / "s.h5")
    with read_tal(tmp_path / "s.h5") as back:
        _assert_same_stack(stack, back)
    with h5py.File(tmp_path / "s.h5", "r") as f:       # one measurement, flat sensors
        assert f["H"].shape == (stack.n_bins, stack.n_detectors)
        assert int(f["H_format"][0]) == H_FORMATS["T_Si"]


def test_tal_counts_as_float32_come_back_as_integers(tmp_path, small_setup):
    stack = _stack(small_setup.geometry(), dtype=np.uint16)
    write_tal(stack, tmp_path / "s.hdf5", dtype="float32")
    with h5py.File(tmp_path / "s.hdf5", "r") as f:
        assert f["H"].dtype == np.float32
        np.testing.assert_array_equal(f["H"][:, 3, :], stack.measurement(3).T)
    with read_tal(tmp_path / "s.hdf5") as back:
        _assert_same_stack(stack, back)


def test_tal_file_holds_the_times_in_metres(tmp_path, small_setup):
    stack = _stack(small_setup.geometry())
    write_tal(stack, tmp_path / "s.hdf5")
    with h5py.File(tmp_path / "s.hdf5", "r") as f:
        assert f["delta_t"][()] == pytest.approx(stack.bin_width * C, rel=1e-15)
        assert f["t_start"][()] == pytest.approx(stack.t0 * C, rel=1e-15)
        assert bool(f["t_accounts_first_and_last_bounces"][()])
        np.testing.assert_array_equal(f["laser_xyz"][()], stack.geometry.laser_origin)
        np.testing.assert_array_equal(f["sensor_xyz"][()], stack.geometry.camera_origin)
        # H is (T, L, S): time first
        k, s = 2, 5
        np.testing.assert_array_equal(f["H"][:, k, s], stack.measurement(k)[s])
        assert set(f.keys()) <= set(_ENUM_DT) | {
            "H", "sensor_xyz", "sensor_grid_xyz", "sensor_grid_normals", "laser_xyz",
            "laser_grid_xyz", "laser_grid_normals", "delta_t", "t_start",
            "t_accounts_first_and_last_bounces", "scene_info"}


def test_grouped_patterns_have_no_tal_form(tmp_path, small_setup):
    g = small_setup.geometry()
    L = g.n_spots
    patterns = np.zeros((2, L), np.uint8)
    patterns[0, ::2] = 1
    patterns[1, 1::2] = 1
    stack = _stack(g, patterns=patterns,
                   transients=np.zeros((2, g.n_detectors, 10), np.uint16))
    with pytest.raises(InputError, match="grouped"):
        write_tal(stack, tmp_path / "s.hdf5")
    assert not list(tmp_path.iterdir())


# ---------------------------------------------------------------------------------------
# files written by y-tal

def test_ytal_file_times_line_up(tmp_path, tal_writer):
    fields, bins, amounts = _exhaustive_capture()
    path = tmp_path / "capture.hdf5"
    tal_writer(path, fields)
    assert detect_format(path) == "tal"
    with read_tal(path) as stack:
        L, S = bins.shape
        assert (stack.n_measurements, stack.n_spots, stack.n_detectors) == (L, L, S)
        np.testing.assert_array_equal(stack.patterns, np.eye(L))
        assert stack.geometry.detector_grid == (4, 3)
        np.testing.assert_array_equal(stack.geometry.laser_points,
                                      fields["laser_grid_xyz"].reshape(-1, 3))
        np.testing.assert_array_equal(stack.geometry.camera_origin, fields["sensor_xyz"])
        assert stack.bin_width == 0.003 / C and stack.t0 == 1.0 / C
        assert stack.irf_fwhm == stack.bin_width                 # the documented default
        # every pair's count sits in the bin that holds its total path time
        times = path_times(stack.geometry)
        for k in range(L):
            block = stack.measurement(k)
            for s in range(S):
                (nz,) = np.flatnonzero(block[s])
                assert block[s, nz] == amounts[k, s]
                assert stack.t0 + nz * stack.bin_width <= times[k, s] < \
                    stack.t0 + (nz + 1) * stack.bin_width
        # scene_info volume: centre +- size / 2 (numpy arrays in the YAML)
        np.testing.assert_allclose(stack.geometry.volume_min, [-0.25, -0.25, -0.2],
                                   atol=1e-7)
        np.testing.assert_allclose(stack.geometry.volume_max, [0.25, 0.35, 0.2],
                                   atol=1e-7)


def test_ytal_file_tal_stack_tal_is_exact(tmp_path, tal_writer):
    fields, _, _ = _exhaustive_capture()
    src, dst = tmp_path / "capture.hdf5", tmp_path / "again.hdf5"
    tal_writer(src, fields)
    with read_tal(src) as stack:
        write_tal(stack, dst)
    _assert_same_h5(src, dst)


def test_irf_given_on_import_is_kept_in_the_tal_file(tmp_path):
    fields, _, _ = _exhaustive_capture()
    _write_like_ytal(tmp_path / "c.hdf5", fields)
    with read_tal(tmp_path / "c.hdf5", irf_fwhm=1.28e-10) as stack:
        write_tal(stack, tmp_path / "irf.hdf5")
    with read_tal(tmp_path / "irf.hdf5") as back:
        assert back.irf_fwhm == 1.28e-10
        with read_tal(tmp_path / "c.hdf5") as plain:
            _assert_same_stack(plain.with_transients(np.asarray(plain.transients),
                                                     irf_fwhm=1.28e-10), back)


def test_ytal_file_through_a_stack_file_is_exact(tmp_path, tal_writer):
    """tal -> .npz stack -> tal gives the same file (the extra field carries the layout)."""
    fields, _, _ = _exhaustive_capture(seed=3)
    src = tmp_path / "capture.hdf5"
    tal_writer(src, fields)
    assert main(["convert", str(src), str(tmp_path / "s.npz"), "--quiet"]) == 0
    assert main(["convert", str(tmp_path / "s.npz"), str(tmp_path / "back.hdf5"),
                 "--to", "tal", "--quiet"]) == 0
    _assert_same_h5(src, tmp_path / "back.hdf5")


def test_ytal_single_spot_without_legs(tmp_path, tal_writer):
    """T_Sx_Sy with one laser point and times that leave out |l-g| and |s-h| (as y-tal's
    renders with account_first_and_last_bounces false): the nearest-bin shift puts every
    count within half a bin of its total path time, and writes back unchanged."""
    lasers, sensors = _two_walls(nl=(1, 1), ns=(5, 4), seed=4)
    g = np.array([0.25, -1.4, 0.05], np.float32)
    h = np.array([-0.2, -1.6, 0.0], np.float32)
    dt, ts = 0.004, 0.5
    mid = _paths_m(lasers, sensors, g, h, legs=False)[0]
    bins = np.floor((mid - ts) / dt).astype(int)
    T = int(bins.max()) + 3
    H = np.zeros((T,) + sensors.shape[:2], np.float32)
    for si in range(mid.size):
        H[bins[si], si // 4, si % 4] = 1 + si
    fields = {"H": H, "H_format": "T_Sx_Sy", "sensor_xyz": h, "sensor_grid_xyz": sensors,
              "sensor_grid_normals": None, "sensor_grid_format": "X_Y_3",
              "laser_xyz": g, "laser_grid_xyz": lasers, "laser_grid_normals": None,
              "laser_grid_format": "X_Y_3", "volume_format": None, "delta_t": dt,
              "t_start": ts, "t_accounts_first_and_last_bounces": False,
              "scene_info": {"args": {"dry_run": False}}}
    path = tmp_path / "single.hdf5"
    tal_writer(path, fields)
    with pytest.raises(InputError, match="nearest"):
        read_tal(path)                                   # legs are not whole bins
    with read_tal(path, align="nearest") as stack:
        assert stack.n_measurements == 1 and stack.n_spots == 1
        times = path_times(stack.geometry)[0]
        block = stack.measurement(0)
        err = float(stack.extra["tal_align_error"])
        assert 0 < err <= stack.bin_width / 2
        for s in range(mid.size):
            (nz,) = np.flatnonzero(block[s])
            assert block[s, nz] == 1 + s
            lo = stack.t0 + nz * stack.bin_width
            assert lo - err - 1e-18 <= times[s] < lo + stack.bin_width + err + 1e-18
        write_tal(stack, tmp_path / "again.hdf5")
    _assert_same_h5(path, tmp_path / "again.hdf5")


def test_legs_that_are_whole_bins_shift_exactly(tmp_path):
    """Distances 0.5 m and 0.3 / 0.5 / 1.3 m (Pythagorean triples) with 0.1 m bins."""
    g = np.zeros(3)
    lasers = np.array([[0.3, 0.4, 0.0]])                       # |l - g| = 0.5
    h = np.array([-0.9, 0.0, 0.0])
    sensors = np.array([[-0.6, 0.0, 0.0], [-0.6, 0.4, 0.0], [-0.6, 0.0, -0.4],
                        [-0.6, 0.4, 1.2]])                    # |s - h| = .3 .5 .5 1.3
    H = np.arange(1, 1 + 6 * 4, dtype=np.uint32).reshape(6, 4)
    _write_like_ytal(tmp_path / "c.hdf5", {
        "H": H, "H_format": "T_Si", "sensor_xyz": h, "sensor_grid_xyz": sensors,
        "sensor_grid_normals": None, "sensor_grid_format": "N_3", "laser_xyz": g,
        "laser_grid_xyz": lasers, "laser_grid_normals": None, "laser_grid_format": "N_3",
        "volume_format": None, "delta_t": 0.1, "t_start": 0.0,
        "t_accounts_first_and_last_bounces": False, "scene_info": None})
    with read_tal(tmp_path / "c.hdf5") as stack:               # align='exact'
        shifts = np.array([8, 10, 10, 18])                      # (0.5 + |s-h|) / 0.1
        assert stack.t0 == pytest.approx(8 * 0.1 / C, rel=1e-12)
        assert stack.n_bins == 6 + 10
        block = stack.measurement(0)
        for s in range(4):
            off = shifts[s] - 8
            np.testing.assert_array_equal(block[s, off:off + 6], H[:, s])
            assert block[s].sum() == H[:, s].sum()
        assert block.dtype == np.uint32


def test_multiplexed_ytal_capture_without_legs_is_refused(tmp_path):
    lasers, sensors = _two_walls()
    _write_like_ytal(tmp_path / "c.hdf5", {
        "H": np.zeros((5, 4, 3), np.float32), "H_format": "T_Sx_Sy",
        "sensor_xyz": np.zeros(3), "sensor_grid_xyz": sensors, "sensor_grid_format":
        "X_Y_3", "laser_xyz": np.zeros(3), "laser_grid_xyz": lasers,
        "laser_grid_format": "X_Y_3", "delta_t": 0.01, "t_start": 0.0,
        "t_accounts_first_and_last_bounces": False})
    with pytest.raises(InputError, match="first leg"):
        read_tal(tmp_path / "c.hdf5", align="nearest")


def test_confocal_ytal_capture_is_refused(tmp_path):
    _, sensors = _two_walls()
    _write_like_ytal(tmp_path / "c.hdf5", {
        "H": np.zeros((5, 4, 3), np.float32), "H_format": "T_Sx_Sy",
        "sensor_xyz": np.zeros(3), "sensor_grid_xyz": sensors, "sensor_grid_format":
        "X_Y_3", "laser_xyz": np.zeros(3), "laser_grid_xyz": sensors,
        "laser_grid_format": "X_Y_3", "delta_t": 0.01, "t_start": 0.0,
        "t_accounts_first_and_last_bounces": True})
    with pytest.raises(InputError, match="confocal"):
        read_tal(tmp_path / "c.hdf5")


def test_ytal_reads_our_file(tmp_path, small_setup):
    tal = _need_tal()
    import tal.io
    from tal.enums import GridFormat, HFormat
    stack = _stack(small_setup.geometry(lambertian=True), dtype=np.float32)
    write_tal(stack, tmp_path / "s.hdf5")
    data = tal.io.read_capture(str(tmp_path / "s.hdf5"))
    assert data.H_format == HFormat.T_Li_Si
    assert data.sensor_grid_format == GridFormat.N_3
    np.testing.assert_array_equal(data.H, np.asarray(stack.transients).transpose(2, 0, 1))
    np.testing.assert_array_equal(data.laser_grid_xyz, stack.geometry.laser_points)
    np.testing.assert_array_equal(data.sensor_grid_xyz, stack.geometry.detector_points)
    np.testing.assert_array_equal(data.sensor_grid_normals,
                                  stack.geometry.detector_normals)
    np.testing.assert_array_equal(data.laser_xyz, stack.geometry.laser_origin)
    np.testing.assert_array_equal(data.sensor_xyz, stack.geometry.camera_origin)
    assert data.delta_t == stack.bin_width * C and data.t_start == stack.t0 * C
    assert data.t_accounts_first_and_last_bounces
    assert data.scene_info["shadowcarve"]["irf_fwhm"] == stack.irf_fwhm
    assert not data.is_laser_paired_to_sensor()


# ---------------------------------------------------------------------------------------
# the first paper's .mat

def _mat_fields(W=5, H=3, T=60, seed=0):
    rng = np.random.default_rng(seed)
    spots = np.stack([np.full(6, 0.6), rng.uniform(-0.3, 0.3, 6),
                      rng.uniform(-0.2, 0.2, 6)], axis=1)
    return {"trans": rng.integers(0, 9, size=(W, H, T)).astype(float),
            "H": np.array([[H]], float), "W": np.array([[W]], float),
            "t_min": np.array([[2.7]]), "t_res": np.array([[0.0024]]),
            "img_wall_center": np.array([[-0.6, 0.05, -0.02]]),
            "img_wall_size": np.array([[1.0]]), "l_coords": spots}


def test_mat_import_places_detectors_as_the_papers_code(tmp_path):
    fields = _mat_fields()
    scipy.io.savemat(tmp_path / "scene.mat", fields)
    assert detect_format(tmp_path / "scene.mat") == "mat"
    stack = read_mat(tmp_path / "scene.mat")
    W, H, T = fields["trans"].shape
    assert (stack.n_measurements, stack.n_spots, stack.n_detectors, stack.n_bins) == \
        (1, 6, W * H, T)
    np.testing.assert_array_equal(stack.patterns, np.ones((1, 6)))
    assert stack.geometry.detector_grid == (W, H)
    np.testing.assert_array_equal(stack.geometry.laser_origin, np.zeros(3))
    np.testing.assert_array_equal(stack.geometry.camera_origin, np.zeros(3))
    # detector a*H + b: y from the top edge (+size/2) down, z from the bottom edge up
    for a in range(W):
        for b in range(H):
            s = a * H + b
            want = [-0.6, 0.05 + 0.5 - a * 1.0 / (W - 1), -0.02 - 0.5 + b * 1.0 / (H - 1)]
            np.testing.assert_allclose(stack.geometry.detector_points[s], want,
                                       atol=1e-12)
            np.testing.assert_array_equal(stack.transients[0][s], fields["trans"][a, b])
    np.testing.assert_array_equal(stack.geometry.detector_normals[0], [1, 0, 0])
    # the code's bin: round((path - t_min) / t_res); ours: bin i covers t0 + [i, i+1) bw
    assert stack.bin_width == 0.0024 / C
    paths = path_times(stack.geometry) * C
    code_bin = np.round((paths - 2.7) / 0.0024)
    our_bin = np.floor((paths / C - stack.t0) / stack.bin_width)
    np.testing.assert_array_equal(code_bin, our_bin)


def test_mat_options_and_v73(tmp_path):
    fields = _mat_fields(W=4, H=4)
    # MATLAB v7.3 is HDF5 with a 512-byte header and column-major (transposed) arrays
    path = tmp_path / "v73.mat"
    with h5py.File(path, "w", userblock_size=512) as f:
        for name, value in fields.items():
            f[name] = np.asarray(value).T
    with open(path, "r+b") as fh:
        # 116 bytes of text, 8 of subsystem offset, version 0x0200, endian 'IM'
        fh.write(b"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: test HDF5 schema "
                 b"1.00 .".ljust(116) + bytes(8) + b"\x00\x02IM")
    scipy.io.savemat(tmp_path / "v5.mat", fields)
    a = read_mat(tmp_path / "v5.mat", irf_fwhm=1.28e-10, laser_origin=(0.1, -1, 0),
                 camera_origin=(-0.1, -1, 0))
    b = read_mat(path, irf_fwhm=1.28e-10, laser_origin=(0.1, -1, 0),
                 camera_origin=(-0.1, -1, 0))
    assert a.irf_fwhm == 1.28e-10
    np.testing.assert_array_equal(a.geometry.laser_origin, [0.1, -1, 0])
    _assert_same_stack(a, b, ignore=("mat_version",))


def test_mat_errors(tmp_path):
    fields = _mat_fields(W=5, H=3)
    fields["trans"] = fields["trans"].transpose(1, 0, 2)          # (H, W, T), H != W
    scipy.io.savemat(tmp_path / "hw.mat", fields)
    with pytest.raises(InputError, match=r"'trans'.*\(W, H, T\) = \(5, 3, T\)"):
        read_mat(tmp_path / "hw.mat")
    del fields["l_coords"]
    scipy.io.savemat(tmp_path / "missing.mat", fields)
    with pytest.raises(InputError, match="'l_coords' missing"):
        read_mat(tmp_path / "missing.mat")
    bad = _mat_fields()
    bad["trans"][0, 0, 0] = -1.0
    scipy.io.savemat(tmp_path / "negative.mat", bad)
    with pytest.raises(InputError, match="counts >= 0"):
        read_mat(tmp_path / "negative.mat")


# ---------------------------------------------------------------------------------------
# detection and the command line

def test_detect_format_tells_hdf5_kinds_apart(tmp_path, small_setup):
    stack = _stack(small_setup.geometry())
    write_stack(stack, tmp_path / "s.h5")
    write_stack(stack, tmp_path / "s.npz")
    write_tal(stack, tmp_path / "t.h5")
    assert detect_format(tmp_path / "s.h5") == "stack-h5"
    assert detect_format(tmp_path / "s.npz") == "stack-npz"
    assert detect_format(tmp_path / "t.h5") == "tal"
    with h5py.File(tmp_path / "other.h5", "w") as f:
        f["foo"] = np.zeros(3)
    with pytest.raises(InputError, match="neither a shadowcarve stack.*nor a tal"):
        detect_format(tmp_path / "other.h5")
    with read_any(tmp_path / "t.h5") as a, read_any(tmp_path / "s.h5") as b:
        _assert_same_stack(a, b)


def _cli_error(capsys, argv):
    rc = main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1 and "error:" in err[0]
    return err[0]


def test_cli_convert_and_info_on_each_format(tmp_path, capsys, small_setup):
    stack = _stack(small_setup.geometry(), K="one")
    write_stack(stack, tmp_path / "s.npz")
    assert main(["convert", str(tmp_path / "s.npz"), str(tmp_path / "t.hdf5"),
                 "--to", "tal", "--quiet"]) == 0
    assert main(["convert", str(tmp_path / "t.hdf5"), str(tmp_path / "back.h5"),
                 "--quiet"]) == 0
    with read_any(tmp_path / "back.h5") as back:
        assert detect_format(tmp_path / "back.h5") == "stack-h5"
        _assert_same_stack(stack, back)
    scipy.io.savemat(tmp_path / "m.mat", _mat_fields())
    assert main(["convert", str(tmp_path / "m.mat"), str(tmp_path / "m.npz"),
                 "--irf-fwhm", "1e-10", "--camera-origin", "0", "-1", "0",
                 "--quiet"]) == 0
    with read_any(tmp_path / "m.npz") as m:
        assert m.irf_fwhm == 1e-10
        np.testing.assert_array_equal(m.geometry.camera_origin, [0, -1, 0])
    capsys.readouterr()
    for name, label in (("s.npz", "shadowcarve stack"), ("t.hdf5", "tal capture"),
                        ("m.mat", "MATLAB .mat")):
        assert main(["info", str(tmp_path / name)]) == 0
        out = capsys.readouterr().out
        assert label in out and "measurements K = 1" in out


def test_cli_errors_are_one_line(tmp_path, capsys, small_setup):
    (tmp_path / "notes.txt").write_text("hello")
    (tmp_path / "junk.h5").write_bytes(b"not hdf5 at all")
    (tmp_path / "junk.mat").write_bytes(b"MATLAB 5.0 MAT-file, broken" + bytes(200))
    with h5py.File(tmp_path / "empty.h5", "w") as f:
        f["x"] = 1.0
    with h5py.File(tmp_path / "znlos.hdf5", "w") as f:
        f["data"] = np.zeros((2, 2))
        f["cameraGridPositions"] = np.zeros((3, 2, 2))
    for name, pattern in (("notes.txt", "unknown extension"),
                          ("junk.h5", "not a readable HDF5"),
                          ("junk.mat", "not a readable MATLAB"),
                          ("empty.h5", "neither a shadowcarve stack"),
                          ("znlos.hdf5", "Z-NLOS"),
                          ("missing.npz", "no such file")):
        for argv in (["info", str(tmp_path / name)],
                     ["convert", str(tmp_path / name), str(tmp_path / "out.npz")]):
            assert pattern in _cli_error(capsys, argv)
    assert not (tmp_path / "out.npz").exists()
    write_stack(_stack(small_setup.geometry()), tmp_path / "s.npz")
    assert "--to stack or --to tal" in _cli_error(
        capsys, ["convert", str(tmp_path / "s.npz"), str(tmp_path / "x.hdf5")])
    assert "read only" in _cli_error(
        capsys, ["convert", str(tmp_path / "s.npz"), str(tmp_path / "x.mat")])
    assert "--irf-fwhm" in _cli_error(
        capsys, ["convert", str(tmp_path / "s.npz"), str(tmp_path / "x.h5"), "--to",
                 "stack", "--irf-fwhm", "1e-10"])
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "empty.h5", "junk.h5", "junk.mat", "notes.txt", "s.npz", "znlos.hdf5"]


