"""Hostile and corrupt inputs (issue #14), one section per class of the issue, with files
the tests make themselves; the last section mutates small valid files of every format at
random (hypothesis) and checks that each gives exit 2 with one line or the original's
result, never a traceback, a hang, a crash or a silently different result."""

import contextlib
import hashlib
import io
import os
import shutil
import signal
import struct
import subprocess
import sys
import time
import zipfile

import h5py
import numpy as np
import pytest
import scipy.io

from shadowcarve.cli import main
from shadowcarve.errors import InputError
from shadowcarve.io import read_any, write_stack, write_tal
from shadowcarve.io.files import discard, live_temps, new_temp_path

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PYTHON = [sys.executable, "-m", "shadowcarve.cli"]
ENV = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))


def run_cli(argv):
    """``(status, stdout, stderr)`` of ``shadowcarve argv`` run in this process."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        status = main([str(a) for a in argv])
    return status, out.getvalue(), err.getvalue()


def assert_refused(argv, *words):
    """Exit 2 with one line on stderr (no traceback) that holds every word."""
    status, _, err = run_cli(argv)
    lines = err.strip().splitlines()
    assert status == 2, err
    assert len(lines) == 1 and "Traceback" not in err, err
    for word in words:
        assert word in lines[0], lines[0]
    return lines[0]


def digest(path):
    return hashlib.sha256(open(path, "rb").read()).hexdigest()


@pytest.fixture(scope="module")
def files(tmp_path_factory, small_setup):
    """A tiny stack as .npz, HDF5 and tal, a .mat capture, and its ground truth."""
    from data_synth import TwoWallSetup, place_in_volume, synthesize
    from data_synth.scenes import make_scene
    folder = tmp_path_factory.mktemp("hostile")
    g = TwoWallSetup(laser_grid=(2, 2), detector_grid=(4, 3)).geometry()
    mesh = place_in_volume(make_scene("sphere"), g.volume_min, g.volume_max, fill=0.5)
    npz = str(folder / "s.npz")
    synthesize(mesh, g, npz, photons=800.0, dark=0.001, bin_width=32e-12, progress=False)
    with read_any(npz) as stack:
        write_stack(stack, str(folder / "s.h5"))
        write_tal(stack, str(folder / "t.h5"))
    rng = np.random.default_rng(3)
    mat = str(folder / "m.mat")
    scipy.io.savemat(mat, {
        "trans": rng.integers(0, 7, size=(4, 3, 40)).astype(float),
        "H": np.array([[3.0]]), "W": np.array([[4.0]]), "t_min": np.array([[2.7]]),
        "t_res": np.array([[0.003]]), "img_wall_center": np.array([[-0.6, 0.0, 0.0]]),
        "img_wall_size": np.array([[1.0]]),
        "l_coords": np.array([[0.6, 0.1, 0.0], [0.6, -0.1, 0.05]])})
    return {"npz": npz, "h5": str(folder / "s.h5"), "tal": str(folder / "t.h5"),
            "mat": mat, "gt": str(folder / "s.gt.ply"), "folder": folder}


def copy_h5(src, dst, skip=(), edit=None):
    """Copy an HDF5 file dataset by dataset (attributes too), leaving out ``skip``;
    ``edit(f)`` then changes the copy."""
    with h5py.File(src, "r") as a, h5py.File(dst, "w") as b:
        for key, value in a.attrs.items():
            b.attrs[key] = value
        for name in a:
            if name not in skip:
                a.copy(a[name], b, name=name)
        if edit is not None:
            edit(b)
    return dst


def rewrite_npz(src, dst, members):
    """Copy a .npz, replacing members by name (``bytes``), or dropping them (None)."""
    with zipfile.ZipFile(src) as a, zipfile.ZipFile(dst, "w") as b:
        for info in a.infolist():
            data = members.get(info.filename, a.read(info))
            if data is not None:
                b.writestr(info, data)
        for name, data in members.items():
            if name not in a.namelist() and data is not None:
                b.writestr(name, data)
    return dst


def npy_bytes(arr, allow_pickle=False):
    buf = io.BytesIO()
    np.lib.format.write_array(buf, arr, allow_pickle=allow_pickle)
    return buf.getvalue()


# ---------------------------------------------------------------------------------------
# 1. nothing outside the named file is read


def test_hdf5_external_storage_links_and_virtual_datasets_are_refused(files, tmp_path):
    secret = tmp_path / "secret.bin"
    with h5py.File(files["h5"], "r") as f:
        laser = f["laser_points"][()]
    secret.write_bytes(laser.tobytes())      # a valid field, stored outside the file

    def external(f):
        del f["laser_points"]
        f.create_dataset("laser_points", shape=laser.shape, dtype=laser.dtype,
                         external=[(str(secret), 0, laser.nbytes)])

    def link(f):
        del f["transients"]
        f["transients"] = h5py.ExternalLink(files["h5"], "/transients")

    def virtual(f):
        layout = h5py.VirtualLayout(shape=laser.shape, dtype=laser.dtype)
        layout[...] = h5py.VirtualSource(files["h5"], "laser_points", shape=laser.shape)
        del f["laser_points"]
        f.create_virtual_dataset("laser_points", layout)

    for name, edit in (("external", external), ("link", link), ("virtual", virtual)):
        path = copy_h5(files["h5"], str(tmp_path / f"{name}.h5"), edit=edit)
        assert_refused(["info", path], "only data inside the named file")
        assert_refused(["convert", path, tmp_path / f"{name}.npz"], "named file")
        assert not (tmp_path / f"{name}.npz").exists()
    for key in ("H", "sensor_grid_xyz"):     # tal: H linked out, a grid stored outside
        def tal_edit(f, key=key):
            data = f[key][()]
            del f[key]
            if key == "H":
                f[key] = h5py.ExternalLink(files["tal"], "/H")
            else:
                (tmp_path / "grid.bin").write_bytes(data.tobytes())
                f.create_dataset(key, shape=data.shape, dtype=data.dtype,
                                 external=[(str(tmp_path / "grid.bin"), 0, data.nbytes)])
        path = copy_h5(files["tal"], str(tmp_path / f"tal_{key}.h5"), edit=tal_edit)
        line = assert_refused(["info", path], "only data inside the named file")
        assert repr(laser.tobytes())[:20] not in line


# ---------------------------------------------------------------------------------------
# 2. no output may be an input or another output


def test_outputs_equal_to_inputs_or_each_other_are_refused(files, tmp_path):
    stack = tmp_path / "in.npz"
    shutil.copy(files["npz"], stack)
    before = digest(stack)
    os.link(stack, tmp_path / "hard.npz")
    for argv in (["carve", stack, "--out", tmp_path / "m.ply", "--evidence", stack],
                 ["carve", stack, "--out", tmp_path / "m.ply", "--evidence",
                  tmp_path / "hard.npz"],
                 ["carve", stack, "--out", tmp_path / "x.ply", "--voxels", tmp_path / "x.ply"],
                 ["backproject", stack, "--out", tmp_path / "m.ply", "--voxels",
                  tmp_path / "m.ply"],
                 ["convert", stack, tmp_path / "hard.npz"]):
        assert_refused(argv, "")
    assert digest(stack) == before and not (tmp_path / "m.ply").exists()
    # compare: a report file that is the ground truth
    report = tmp_path / "report"
    report.mkdir()
    shutil.copy(files["gt"], report / "carve-tof.ply")
    assert_refused(["compare", stack, "--gt", report / "carve-tof.ply", "--report", report,
                    "--quiet"], "gt_path")
    # synth: the ground truth written beside the stack would replace the scene file
    scene = tmp_path / "obj.gt.ply"
    shutil.copy(files["gt"], scene)
    assert_refused(["synth", "--out", tmp_path / "obj.npz", "--scene", scene, "--quiet"],
                   "scene")
    assert digest(scene) == digest(files["gt"])
    # bounds: the results over the relay wall they were computed from
    wall = tmp_path / "wall.json"
    wall.write_text("0 0 0\n1 0 0\n")
    assert_refused(["bounds", "--experiment", "spectrum", "--json", wall, "--wall-points",
                    wall, "--quick", "--scheduler", "sync", "--quiet"], "wall_points")
    assert wall.read_text() == "0 0 0\n1 0 0\n"


# ---------------------------------------------------------------------------------------
# 3. public functions in front of numba kernels check shapes and values


def test_public_kernels_check_shapes_and_values(files):
    from shadowcarve.backproject import shadow_operator
    from shadowcarve.carve import rays_in_box
    from shadowcarve.voxels import Grid, grid_for_volume
    lo, hi = np.zeros(3), np.ones(3)
    with pytest.raises(InputError, match="ends"):
        rays_in_box(np.zeros((100_000, 3)), np.ones((1, 3)), lo, hi)
    with pytest.raises(InputError, match="starts"):
        rays_in_box(np.zeros((10, 2)), np.ones((10, 2)), lo, hi)
    with pytest.raises(InputError, match="shape"):
        Grid(origin=np.zeros(3), voxel_size=1.0, shape=(10**7, 10**7, 10**7)).n_voxels
    with read_any(files["npz"]) as s:
        g, pat = s.geometry, s.patterns
        grid = grid_for_volume(g.volume_min, g.volume_max, 8)
        timing = dict(n_bins=s.n_bins, t0=s.t0, bin_width=s.bin_width, irf_fwhm=s.irf_fwhm)
    op = shadow_operator(g, pat, grid, **timing)
    with pytest.raises(InputError, match="values"):
        op.ray_backproject(np.ones(1))
    for change in ({"n_bins": 0}, {"bin_width": 0.0}, {"irf_fwhm": -1e-12},
                   {"irf_fwhm": 1e300}, {"t0": np.inf}):
        with pytest.raises(InputError, match=next(iter(change))):
            shadow_operator(g, pat, grid, **dict(timing, **change))
    with pytest.raises(InputError, match="patterns"):
        shadow_operator(g, np.ones((1, g.n_spots + 1)), grid, **timing)


# ---------------------------------------------------------------------------------------
# 4. scene_info YAML is loaded with limits


def test_yaml_alias_bomb_in_scene_info_is_refused_quickly(files, tmp_path):
    bomb = 'a: &a ["x","x","x","x","x","x","x","x","x"]\n' + "".join(
        f"{chr(98 + i)}: &{chr(98 + i)} [" + ",".join([f"*{chr(97 + i)}"] * 9) + "]\n"
        for i in range(8))
    assert len(bomb) < 400

    def edit(f):
        del f["scene_info"]
        f["scene_info"] = bomb

    path = copy_h5(files["tal"], str(tmp_path / "bomb.h5"), edit=edit)
    t = time.perf_counter()
    proc = subprocess.run(PYTHON + ["info", path], capture_output=True, text=True,
                          timeout=120, env=ENV, cwd=ROOT)
    assert time.perf_counter() - t < 60
    assert proc.returncode == 2 and "alias" in proc.stderr, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


# ---------------------------------------------------------------------------------------
# 5. crafted npz members and HDF5 datasets


def test_crafted_npz_members_are_refused(files, tmp_path):
    with zipfile.ZipFile(files["npz"]) as z:
        raw = z.read("transients.npy")
        counts = np.load(io.BytesIO(raw))
    K, S, T = counts.shape
    longer = npy_bytes(counts)[:-1].replace(f"{T})".encode(), f"{T + 50})".encode(), 1)
    header_lie = rewrite_npz(files["npz"], str(tmp_path / "lie.npz"),
                             {"transients.npy": npy_bytes(counts).replace(
                                 f"{T})".encode(), f"{T + 50})".encode(), 1)})
    assert_refused(["info", header_lie], "transients", "declares")
    assert_refused(["info", rewrite_npz(files["npz"], str(tmp_path / "short.npz"),
                                        {"transients.npy": longer})], "transients")
    objects = np.empty(counts.shape, dtype=object)
    objects[...] = 1
    assert_refused(["info", rewrite_npz(files["npz"], str(tmp_path / "obj.npz"),
                                        {"transients.npy": npy_bytes(objects, True)})],
                   "object")
    # a deflated member whose header claims a TiB
    buf = io.BytesIO()
    np.lib.format.write_array_header_2_0(buf, {"descr": "<f8", "fortran_order": False,
                                               "shape": (2**37,)})
    huge = buf.getvalue() + bytes(32)
    path = str(tmp_path / "tib.npz")
    with zipfile.ZipFile(files["npz"]) as a, zipfile.ZipFile(
            path, "w", compression=zipfile.ZIP_DEFLATED) as b:
        for name in a.namelist():
            b.writestr(name, huge if name == "transients.npy" else a.read(name))
    assert_refused(["info", path], "transients", "declares")
    # a valid deflated stack reads as the stored one
    path = str(tmp_path / "deflated.npz")
    with zipfile.ZipFile(files["npz"]) as a, zipfile.ZipFile(
            path, "w", compression=zipfile.ZIP_DEFLATED) as b:
        for name in a.namelist():
            b.writestr(name, a.read(name))
    with read_any(path) as s, read_any(files["npz"]) as ref:
        np.testing.assert_array_equal(np.asarray(s.transients), np.asarray(ref.transients))


def test_hdf5_datasets_declaring_more_than_stored_are_refused(files, tmp_path):
    def huge(f):
        shape = f["transients"].shape
        del f["transients"]
        f.create_dataset("transients", shape=(shape[0], shape[1], 10**9), dtype="u2",
                         chunks=(1, 1, 1 << 16))

    assert_refused(["info", copy_h5(files["h5"], str(tmp_path / "huge.h5"), edit=huge)],
                   "transients", "declares")
    path = copy_h5(files["h5"], str(tmp_path / "cut.h5"))
    size = os.path.getsize(path)
    with open(path, "r+b") as fh:
        fh.truncate(size - 4096)
    status, _, err = run_cli(["info", path])
    assert status == 2 and len(err.strip().splitlines()) == 1, err


# ---------------------------------------------------------------------------------------
# 6. corrupt counts never give a result silently


def _flip_in_transients(src, dst):
    shutil.copy(src, dst)
    with zipfile.ZipFile(dst) as z:
        info = z.getinfo("transients.npy")
    with open(dst, "r+b") as fh:
        fh.seek(info.header_offset + 30 + len(info.filename) + 200)
        byte = fh.read(1)
        fh.seek(-1, 1)
        fh.write(bytes([byte[0] ^ 0x10]))
    return dst


def test_bytes_changed_in_stored_counts_are_caught_by_the_crc(files, tmp_path):
    bad = _flip_in_transients(files["npz"], str(tmp_path / "bad.npz"))
    assert_refused(["info", bad], "CRC-32")
    assert_refused(["carve", bad, "--out", tmp_path / "m.ply", "--quiet"], "CRC-32")
    assert not (tmp_path / "m.ply").exists()
    status, out, _ = run_cli(["info", bad, "--no-verify"])       # the documented skip
    assert status == 0 and "measurements" in out


# ---------------------------------------------------------------------------------------
# 7. options that crashed or hung


def test_bad_options_are_refused_with_one_line(files, tmp_path, monkeypatch):
    s, out = files["npz"], str(tmp_path / "m.ply")
    for argv, words in (
            (["carve", s, "--out", out, "--gate-sigmas", "inf"], ["--gate-sigmas"]),
            (["backproject", s, "--out", out, "--threshold", "-1"], ["--threshold"]),
            (["backproject", s, "--out", out, "--alpha", "0"], ["--alpha"]),
            (["backproject", s, "--out", out, "--alpha", "-1"], ["--alpha"]),
            (["carve", s, "--out", out, "--smooth", "1e6"], ["--smooth"]),
            (["carve", s, "--out", out, "--smooth", "nan"], ["--smooth"]),
            (["carve", s, "--out", out, "--volume", "-1e308", "0", "0", "1e308", "1", "1"],
             ["--volume"]),
            (["synth", "--out", tmp_path / "y.npz", "--photons", "1e30"], ["--photons"]),
            (["synth", "--out", tmp_path / "y.npz", "--bin-width", "1e-15"],
             ["--bin-width", "needs", "GiB"]),
            (["synth", "--out", tmp_path / "y.npz", "--irf-fwhm", "1e-3"], ["needs", "GiB"]),
            (["synth", "--out", tmp_path / "y.npz", "--laser-grid", "100000", "100000"],
             ["--laser-grid", "needs", "GiB"]),
            (["bounds", "--experiment", "spectrum", "--json", tmp_path / "b.json", "--grid",
              "100000", "--scheduler", "sync", "--quiet"], ["--grid", "needs", "GiB"])):
        assert_refused(argv + ["--quiet"] if argv[0] != "bounds" else argv, *words)
    assert not os.listdir(tmp_path)
    # the documented maximum resolution: estimated and refused with the figure
    monkeypatch.setattr("shadowcarve.memory.available_bytes", lambda: 8 * 2**30)
    assert_refused(["carve", s, "--out", out, "--resolution", "1024", "--quiet"],
                   "--resolution", "needs", "GiB", "8 GiB available")
    # a negative number in exponent notation is a value, not an option
    status, _, err = run_cli(["carve", s, "--out", out, "--volume", "-1e300", "0", "0", "1",
                              "1", "1", "--quiet"])
    assert "expected 6 arguments" not in err and "Traceback" not in err
    # an IRF of 1e300 s in a file
    rewrite_npz(s, str(tmp_path / "irf.npz"), {"irf_fwhm.npy": npy_bytes(np.float64(1e300))})
    assert_refused(["info", tmp_path / "irf.npz"], "irf_fwhm")


# ---------------------------------------------------------------------------------------
# 8. silent wrong results


@pytest.mark.parametrize("seed", [None, 1])
def test_an_empty_scene_backprojects_to_nothing(small_geometry, stack_from_visibility, seed,
                                                tmp_path):
    from shadowcarve.pipeline import reconstruct
    from shadowcarve.io import write_stack as write
    vis = np.ones((small_geometry.n_spots, small_geometry.n_detectors), bool)
    stack = stack_from_visibility(small_geometry, vis, alpha=2000.0, dark=0.01, seed=seed)
    rec = reconstruct(stack, "backproject", resolution=32, mesh=False)
    assert rec.occupied.sum() == 0
    write(stack, str(tmp_path / "empty.npz"))
    status, _, err = run_cli(["backproject", tmp_path / "empty.npz", "--out",
                              tmp_path / "m.ply", "--resolution", "32", "--quiet"])
    assert status == 1 and "nothing is occupied" in err
    assert not (tmp_path / "m.ply").exists()


# ---------------------------------------------------------------------------------------
# 9. leftovers: outputs of failing commands, temporaries on signals


def test_a_failing_command_leaves_no_outputs(files, tmp_path, monkeypatch):
    s = files["npz"]
    assert_refused(["backproject", s, "--out", tmp_path / "m.ply", "--voxels",
                    tmp_path / "v.ply", "--volume-out", tmp_path / "nodir" / "f.npy",
                    "--quiet"], "--volume-out")
    status, _, _ = run_cli(["carve", s, "--out", tmp_path / "m.ply", "--evidence",
                            tmp_path / "e.npz", "--min-evidence", "1e9", "--quiet"])
    assert status == 1
    import shadowcarve.pipeline as pipeline

    def broken(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(pipeline, "write_mesh", broken)
    status, _, err = run_cli(["carve", s, "--out", tmp_path / "m.ply", "--voxels",
                              tmp_path / "v.ply", "--evidence", tmp_path / "e.npz",
                              "--resolution", "24", "--quiet"])
    assert status == 2 and "disk full" in err
    assert os.listdir(tmp_path) == []


def _wait_for_temp(folder, proc, timeout=120):
    t = time.time()
    while time.time() - t < timeout and proc.poll() is None:
        temps = [n for n in os.listdir(folder) if n.startswith(".tmp-")]
        if temps and os.path.getsize(os.path.join(folder, temps[0])) > 0:
            return temps
        time.sleep(0.05)
    raise AssertionError("no temporary file appeared")


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_signals_leave_no_temporaries_behind(tmp_path, sig):
    argv = PYTHON + ["synth", "--out", str(tmp_path / "a.npz"), "--quiet", "--bin-width",
                     "1e-12", "--laser-grid", "6", "4", "--detector-grid", "40", "30"]
    proc = subprocess.Popen(argv, env=ENV, cwd=ROOT, stderr=subprocess.PIPE, text=True)
    _wait_for_temp(tmp_path, proc)
    proc.send_signal(sig)
    err = proc.communicate(timeout=60)[1]
    if sig == signal.SIGTERM:
        assert proc.returncode == 128 + signal.SIGTERM and "terminated" in err, err
        assert os.listdir(tmp_path) == []
        return
    left = [n for n in os.listdir(tmp_path) if n.startswith(".tmp-")]
    assert left and str(proc.pid) in left[0]      # the owner's pid is in the name
    tmp = new_temp_path(str(tmp_path / "next.npz"))  # the next write there removes it
    assert os.listdir(tmp_path) == [os.path.basename(tmp)]
    discard(tmp)
    assert tmp not in live_temps()


def test_info_notes_stale_temporaries(files, tmp_path):
    shutil.copy(files["npz"], tmp_path / "s.npz")
    old = tmp_path / ".tmp-abc123.npz"
    old.write_bytes(b"x" * 100)
    os.utime(old, (time.time() - 7200, time.time() - 7200))
    status, _, err = run_cli(["info", tmp_path / "s.npz"])
    assert status == 0 and ".tmp-abc123.npz" in err and "can be removed" in err


# ---------------------------------------------------------------------------------------
# 10. a closed pipe


def test_info_into_a_closed_pipe_exits_0_quietly(files):
    for reader in ("true", "head -c 10 >/dev/null"):
        proc = subprocess.run(["bash", "-c", " ".join(PYTHON + ["info", files["npz"]])
                               + f" | {reader}; exit ${{PIPESTATUS[0]}}"],
                              capture_output=True, text=True, timeout=120, env=ENV,
                              cwd=ROOT)
        assert proc.returncode == 0, proc.stderr
        assert proc.stderr == "", proc.stderr


# ---------------------------------------------------------------------------------------
# the property: a mutated file gives exit 2 with one line, or the original's result

from conftest import assert_same_stack  # noqa: E402
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

#: examples run per format (reported by the last test of this module)
CASES = {}
PROPERTY = settings(max_examples=120, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture,
                                           HealthCheck.too_slow])
#: fields a file cannot do without, per format
REQUIRED = {
    "npz": ("format", "laser_origin", "camera_origin", "laser_points", "detector_points",
            "patterns", "bin_width", "t0", "irf_fwhm", "transients"),
    "tal": ("H", "H_format", "sensor_grid_xyz", "laser_grid_xyz", "delta_t", "t_start",
            "t_accounts_first_and_last_bounces"),
    "mat": ("trans", "H", "W", "t_min", "t_res", "img_wall_center", "img_wall_size",
            "l_coords")}
REQUIRED["h5"] = REQUIRED["npz"]


class Hang(Exception):
    pass


def _alarm(signum, frame):
    raise Hang("no answer in 30 s")


def outcome(path):
    """``(status, stdout lines but the first, stderr)`` of ``shadowcarve info path``, in
    this process, with a 30 s alarm against hangs."""
    old = signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(30)
    try:
        status, out, err = run_cli(["info", path])
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)
    return status, out.splitlines()[1:], err


@pytest.fixture(scope="module")
def originals(files):
    """Per format: the original's bytes, its ``info`` lines and its stack."""
    out = Originals()
    for fmt in ("npz", "h5", "tal", "mat"):
        status, lines, err = outcome(files[fmt])
        assert status == 0, err
        out[fmt] = (open(files[fmt], "rb").read(), lines, read_any(files[fmt]))
    return out


def judge(fmt, path, originals):
    """Exit 2 with one line, or exit 0 with the original's description and stack."""
    CASES[fmt] = CASES.get(fmt, 0) + 1
    status, lines, err = outcome(path)
    if status == 2:
        assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
        return
    assert status == 0, err
    _, want, stack = originals[fmt]
    assert lines == want, "a silently different description"
    with read_any(path) as got:
        assert_same_stack(got, stack)


def bad_values(arr):
    """Values no field of this shape and meaning may take."""
    arr = np.asarray(arr)
    out = [np.array("not a number"), np.resize(arr, arr.size + 1).reshape(-1)]
    if arr.dtype.kind in "biuf":
        out += [arr + 1j, np.full(arr.shape, np.nan)]
    return out


class Originals(dict):
    """The originals, with a short repr (hypothesis prints the test's arguments)."""

    def __repr__(self):
        return "<originals>"


class Blob(bytes):
    def __repr__(self):
        return f"<{len(self)} bytes>"


@st.composite
def npz_mutations(draw, data):
    """(kind, bytes of the mutated .npz)."""
    kind = draw(st.sampled_from(["flip", "flip", "header", "truncate", "sizes", "drop",
                                 "retype"]))
    buf = bytearray(data)
    with zipfile.ZipFile(io.BytesIO(data)) as z:
        infos = z.infolist()
        if kind == "flip":
            for _ in range(draw(st.integers(1, 3))):
                buf[draw(st.integers(0, len(buf) - 1))] ^= draw(st.integers(1, 255))
        elif kind == "header":       # the .npy headers: shapes, dtypes, lengths
            info = draw(st.sampled_from(infos))
            start = info.header_offset + 30 + len(info.filename)
            pos = draw(st.integers(start, min(start + 140, len(buf) - 1)))
            buf[pos] = draw(st.sampled_from(b"0123456789(), '<>ifu:TrueFals"))
        elif kind == "truncate":
            del buf[draw(st.integers(0, len(buf) - 1)):]
        elif kind == "sizes":        # the central directory's sizes of one member
            entries = [i for i in range(len(buf)) if buf[i:i + 4] == b"PK\x01\x02"]
            at = draw(st.sampled_from(entries)) + draw(st.sampled_from([20, 24]))
            buf[at:at + 4] = struct.pack("<I", draw(st.integers(0, 2**32 - 1)))
        else:
            name = draw(st.sampled_from(REQUIRED["npz"])) + ".npy"
            out = io.BytesIO()
            with zipfile.ZipFile(out, "w") as w:
                for info in infos:
                    if info.filename != name:
                        w.writestr(info, z.read(info))
                    elif kind == "retype":
                        value = draw(st.sampled_from(bad_values(np.load(
                            io.BytesIO(z.read(info)))) if name != "transients.npy" else
                            [np.array("text"), np.ones((2, 2, 2), complex)]))
                        w.writestr(info, npy_bytes(value, allow_pickle=False))
            buf = bytearray(out.getvalue())
    return kind, Blob(buf)


@PROPERTY
@given(data=st.data())
def test_property_mutated_npz_stacks(files, originals, tmp_path, data):
    kind, blob = data.draw(npz_mutations(originals["npz"][0]))
    path = tmp_path / "m.npz"
    path.write_bytes(blob)
    judge("npz", path, originals)


def _h5_edit(draw, fmt, src):
    """An edit of an HDF5 stack or tal file (function of the open copy), or a cut."""
    kind = draw(st.sampled_from(["drop", "retype", "retype", "declared", "truncate"]
                                + (["scene_info"] if fmt == "tal" else ["attr"])))
    big = "H" if fmt == "tal" else "transients"
    name = draw(st.sampled_from(REQUIRED[fmt]))
    if kind == "truncate":
        return kind, None, draw(st.integers(0, os.path.getsize(src) - 1))

    def edit(f):
        if kind == "drop" and name in f:
            del f[name]
        elif kind == "retype" and name in f:
            old = f[name][()]
            value = draw(st.sampled_from(bad_values(old) if not isinstance(old, bytes)
                                         else [np.float64(3.0), np.ones(3)]))
            del f[name]
            f[name] = value.astype("S") if value.dtype.kind == "U" else value
        elif kind == "declared":
            shape = list(f[big].shape)
            shape[draw(st.integers(0, len(shape) - 1))] *= draw(st.integers(2, 10**6))
            del f[big]
            f.create_dataset(big, shape=shape, dtype="u2",
                             chunks=tuple(min(s, 64) for s in shape))
        elif kind == "attr":
            f.attrs["format"] = draw(st.sampled_from(["shadowcarve.stack/2", "", "x" * 99]))
        elif kind == "scene_info":
            fan, depth = draw(st.integers(8, 12)), draw(st.integers(7, 9))
            text = "a: &a [" + ",".join(['"x"'] * fan) + "]\n" + "".join(
                f"b{i}: &b{i} [" + ",".join([f"*{'a' if i == 0 else f'b{i - 1}'}"] * fan)
                + "]\n" for i in range(depth))
            del f["scene_info"]
            f["scene_info"] = text
    return kind, edit, None


def _h5_case(fmt, files, originals, tmp_path, data):
    kind, edit, cut = _h5_edit(data.draw, fmt, files[fmt])
    path = str(tmp_path / f"m_{fmt}.h5")
    if cut is not None:
        shutil.copy(files[fmt], path)
        with open(path, "r+b") as fh:
            fh.truncate(cut)
    else:
        copy_h5(files[fmt], path, edit=edit)
    judge(fmt, path, originals)


@PROPERTY
@given(data=st.data())
def test_property_mutated_hdf5_stacks(files, originals, tmp_path, data):
    _h5_case("h5", files, originals, tmp_path, data)


@PROPERTY
@given(data=st.data())
def test_property_mutated_tal_captures(files, originals, tmp_path, data):
    _h5_case("tal", files, originals, tmp_path, data)


@PROPERTY
@given(data=st.data())
def test_property_mutated_mat_files(files, originals, tmp_path, data):
    kind = data.draw(st.sampled_from(["truncate", "drop", "retype"]))
    path = tmp_path / "m.mat"
    if kind == "truncate":
        blob = originals["mat"][0]
        path.write_bytes(blob[:data.draw(st.integers(0, len(blob) - 1))])
    else:
        fields = {k: v for k, v in scipy.io.loadmat(files["mat"]).items()
                  if not k.startswith("__")}
        name = data.draw(st.sampled_from(REQUIRED["mat"]))
        if kind == "drop":
            del fields[name]
        else:
            bad = bad_values(fields[name])
            if name == "img_wall_size":           # one or two sizes are both valid
                del bad[1]
            fields[name] = data.draw(st.sampled_from(bad))
        scipy.io.savemat(path, fields)
    judge("mat", path, originals)


def test_property_cases_ran(capsys):
    """Report how many mutated files the property tests judged, per format."""
    with capsys.disabled():
        print(f"\nproperty cases run: {CASES} (total {sum(CASES.values())})")
    if CASES:
        assert sum(CASES.values()) >= 4 * 100
