"""Hostile and corrupt inputs, one section per class of bad input, with files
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
from shadowcarve.io.files import discard, live_temps, new_temp_path, temp_name_pattern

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


def assert_failed(argv, *words):
    """Exit 2 after the work (its notes may come first), with one error line that holds
    every word, and no traceback."""
    status, _, err = run_cli(argv)
    errors = [line for line in err.splitlines() if ": error: " in line]
    assert status == 2 and len(errors) == 1 and "Traceback" not in err, err
    for word in words:
        assert word in errors[0], errors[0]
    return errors[0]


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
    from shadowcarve.operator import shadow_operator
    from shadowcarve.voxels import rays_in_box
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
             ["--bin-width", "0.1 ps to 10 ns"]),
            (["synth", "--out", tmp_path / "y.npz", "--irf-fwhm", "1e-3"],
             ["--irf-fwhm", "0.1 ps to 10 ns"]),
            (["synth", "--out", tmp_path / "y.npz", "--bin-width", "1e-13", "--irf-fwhm",
              "1e-8", "--detector-grid", "2000", "2000"], ["needs", "GiB"]),
            (["synth", "--out", tmp_path / "y.npz", "--laser-grid", "100000", "100000"],
             ["--laser-grid", "needs", "GiB"]),
            (["bounds", "--experiment", "spectrum", "--json", tmp_path / "b.json", "--grid",
              "100000", "--scheduler", "sync", "--quiet"], ["--grid", "needs", "GiB"]),
            *((["bounds", "--experiment", e, "--json", tmp_path / "b.json", "--quick",
                "--scheduler", "sync", "--quiet", *extra], words)
              for e in ("spectrum", "photometric") for extra, words in (
                  (["--repeats", "1000000000"], ["--repeats", "100000"]),
                  (["--repeats", "40000"], ["--repeats", "runs"]),
                  (["--rows", "1000000000"], ["--rows", "needs", "GiB"]),
                  (["--snr", "1e-300"], ["--snr"]), (["--source", "1e300", "0", "0"],
                                                     ["--source", "metres"]),
                  (["--sensors", "1e-300"], ["--sensors", "0.2 ps to 10 ns"])))):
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
    # carving with every ray unknown holds nothing (the default's fit of the whole
    # transient would still find the sphere)
    status, _, _ = run_cli(["carve", s, "--out", tmp_path / "m.ply", "--evidence",
                            tmp_path / "e.npz", "--min-evidence", "1e9", "--method",
                            "carve", "--quiet"])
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


def _temps(folder):
    return [n for n in os.listdir(folder) if temp_name_pattern.match(n)]


def _wait_for_temp(folder, proc, timeout=120):
    t = time.time()
    while time.time() - t < timeout and proc.poll() is None:
        temps = _temps(folder)
        if temps and os.path.getsize(os.path.join(folder, temps[0])) > 0:
            return temps
        time.sleep(0.05)
    raise AssertionError("no temporary file appeared")


def _default_signals():
    """In the child before it starts: a test run started in the background inherits
    SIGINT and SIGQUIT ignored, and one started under nohup SIGHUP (a command rightly
    keeps ignoring them); the test is of a command that gets them."""
    for sig in (signal.SIGINT, signal.SIGQUIT, signal.SIGHUP):
        signal.signal(sig, signal.SIG_DFL)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT,
                                 signal.SIGUSR1, signal.SIGUSR2, signal.SIGINT,
                                 signal.SIGKILL])
def test_signals_leave_no_temporaries_and_keep_the_old_files(tmp_path, sig):
    old = {}
    for name in ("a.npz", "a.gt.ply", "a.visibility.npy"):     # an earlier synth's set
        (tmp_path / name).write_bytes(name.encode() * 10)
        old[name] = digest(tmp_path / name)
    argv = PYTHON + ["synth", "--out", str(tmp_path / "a.npz"), "--quiet", "--bin-width",
                     "1e-12", "--laser-grid", "6", "4", "--detector-grid", "40", "30"]
    proc = subprocess.Popen(argv, env=ENV, cwd=ROOT, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_default_signals)
    _wait_for_temp(tmp_path, proc)
    proc.send_signal(sig)
    err = proc.communicate(timeout=60)[1]
    assert {n: digest(tmp_path / n) for n in old} == old       # the old set, untouched
    if sig == signal.SIGKILL:    # nothing runs: the temporary stays, named as ours
        left = _temps(tmp_path)
        assert len(left) == 1 and f"-{proc.pid}-" in left[0]
        tmp = new_temp_path(str(tmp_path / "next.npz"))    # the next write leaves it alone
        assert sorted(_temps(tmp_path)) == sorted(left + [os.path.basename(tmp)])
        discard(tmp)
        assert tmp not in live_temps() and _temps(tmp_path) == left
        return
    want = 130 if sig == signal.SIGINT else 128 + sig
    assert proc.returncode == want, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert sorted(os.listdir(tmp_path)) == sorted(old)


def test_info_notes_temporaries_left_by_a_killed_write(files, tmp_path):
    shutil.copy(files["npz"], tmp_path / "s.npz")
    dead = 2 ** 22 + 12345             # above pid_max by default: no such process
    old = tmp_path / f".shadowcarve-{dead}-0123456789abcdef-m.ply"
    mine = tmp_path / ".tmp-abc123.npz"                 # a user's file that looks alike
    for path in (old, mine):
        path.write_bytes(b"x" * 100)
        os.utime(path, (time.time() - 7200, time.time() - 7200))
    status, _, err = run_cli(["info", tmp_path / "s.npz"])
    assert status == 0 and old.name in err and "killed" in err, err
    assert mine.name not in err


# ---------------------------------------------------------------------------------------
# 11. a command's outputs are replaced together, and nothing else is ever removed


def _old_files(folder, names):
    """Files standing for a user's earlier outputs; their digests."""
    for name in names:
        (folder / name).write_bytes(f"an earlier {name}".encode())
    return {name: digest(folder / name) for name in names}


def test_a_failed_write_keeps_the_earlier_outputs(files, tmp_path, monkeypatch):
    old = _old_files(tmp_path, ["v.ply", "e.npz"])
    (tmp_path / "m.ply").mkdir()                  # the mesh cannot be written there
    assert_refused(["carve", files["npz"], "--out", tmp_path / "m.ply", "--voxels",
                    tmp_path / "v.ply", "--evidence", tmp_path / "e.npz", "--resolution",
                    "16", "--quiet"], "--out", "folder")
    assert {n: digest(tmp_path / n) for n in old} == old
    (tmp_path / "m.ply").rmdir()
    old.update(_old_files(tmp_path, ["m.ply"]))
    import shadowcarve.pipeline as pipeline       # the last of three writes fails

    def broken(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(pipeline, "write_mesh", broken)
    assert_failed(["carve", files["npz"], "--out", tmp_path / "m.ply", "--voxels",
                    tmp_path / "v.ply", "--evidence", tmp_path / "e.npz", "--resolution",
                    "16", "--quiet"], "disk full")
    assert {n: digest(tmp_path / n) for n in old} == old
    assert sorted(os.listdir(tmp_path)) == sorted(old)


def test_a_rename_that_fails_midway_restores_every_old_file(tmp_path, monkeypatch):
    from shadowcarve.io import atomic_path, output_set
    old = _old_files(tmp_path, ["a.txt", "c.txt"])
    real, calls = os.replace, []

    def replace(src, dst, *args, **kwargs):      # the third move into place fails
        if temp_name_pattern.match(os.path.basename(str(src))) and \
                not str(src).endswith(".old.txt"):
            calls.append(dst)
            if len(calls) == 3:
                raise OSError("device gone")
        return real(src, dst, *args, **kwargs)

    monkeypatch.setattr(os, "replace", replace)
    with pytest.raises(OSError, match="device gone"):
        with output_set():
            for name in ("a.txt", "b.txt", "c.txt"):
                with atomic_path(tmp_path / name) as tmp:
                    with open(tmp, "w") as fh:
                        fh.write("new " + name)
    assert len(calls) == 3
    assert {n: digest(tmp_path / n) for n in old} == old     # a.txt put back
    assert sorted(os.listdir(tmp_path)) == sorted(old)       # b.txt (new) removed
    assert live_temps() == []
    with output_set():                                       # and a set that succeeds
        for name in ("a.txt", "b.txt"):
            with atomic_path(tmp_path / name) as tmp:
                with open(tmp, "w") as fh:
                    fh.write("new " + name)
    assert (tmp_path / "a.txt").read_text() == "new a.txt"
    assert sorted(os.listdir(tmp_path)) == ["a.txt", "b.txt", "c.txt"]


def test_only_this_process_temporaries_are_ever_removed(files, tmp_path):
    dead = 2 ** 22 + 4321                            # no such process
    theirs = [f".tmp-{dead}-notes.txt", f".tmp-{dead}-x.ply",
              f".shadowcarve-{dead}-0123456789abcdef-m.ply", ".shadowcarve-notes"]
    for name in theirs:
        (tmp_path / name).write_text("a user's file")
    status, _, err = run_cli(["carve", files["npz"], "--out", tmp_path / "m.ply",
                              "--resolution", "16", "--quiet"])
    assert status == 0, err
    assert sorted(os.listdir(tmp_path)) == sorted(theirs + ["m.ply"])
    assert all((tmp_path / n).read_text() == "a user's file" for n in theirs)


def test_a_failed_synth_keeps_the_earlier_set(tmp_path, monkeypatch):
    argv = ["synth", "--out", tmp_path / "a.npz", "--laser-grid", "2", "2",
            "--detector-grid", "4", "3", "--quiet"]
    status, _, err = run_cli(argv)
    assert status == 0, err
    names = ["a.npz", "a.gt.ply", "a.visibility.npy"]
    old = {n: digest(tmp_path / n) for n in names}
    import data_synth.render as render

    def broken(*args, **kwargs):               # the visibility, written last, fails
        raise OSError("quota exceeded")

    monkeypatch.setattr(render.np, "save", broken)
    assert_refused(argv[:3] + ["--laser-grid", "3", "2", "--detector-grid", "4", "3",
                               "--quiet"], "quota exceeded")
    assert {n: digest(tmp_path / n) for n in names} == old
    assert sorted(os.listdir(tmp_path)) == sorted(names)


def test_a_failed_compare_leaves_the_report_folder_as_it_was(files, tmp_path, monkeypatch):
    folder = tmp_path / "cap"
    folder.mkdir()
    for key, name in (("npz", "s.npz"), ("gt", "s.gt.ply")):
        shutil.copy(files[key], folder / name)
    with read_any(files["npz"]) as st:
        shape = (st.n_spots, st.n_detectors)
    argv = ["compare", folder / "s.npz", "--gt", folder / "s.gt.ply", "--resolution", "16",
            "--samples", "2000", "--quiet", "--report"]
    for bad, words in ((np.full(shape, np.nan), ["visibility", "0 or 1"]),
                       (np.full(shape, 3.0), ["visibility", "0 or 1"]),
                       (np.ones((shape[0] + 1, shape[1]), bool), ["visibility", "shape"]),
                       (np.array([{"a": 1}], dtype=object), ["visibility", "dtype object"])):
        np.save(folder / "s.visibility.npy", bad, allow_pickle=True)
        t = time.perf_counter()
        assert_refused(argv + [tmp_path / "new"], *words)
        assert time.perf_counter() - t < 20           # refused before any reconstruction
        assert not (tmp_path / "new").exists()
    (folder / "s.visibility.npy").unlink()
    report = tmp_path / "report"
    report.mkdir()
    old = _old_files(report, ["report.html", "report.json", "notes.txt"])
    import shadowcarve.report as report_module

    def broken(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(report_module, "write_html", broken)
    assert_failed(argv + [report], "disk full")
    assert {n: digest(report / n) for n in old} == old
    assert sorted(os.listdir(report)) == sorted(old)
    assert_failed(argv + [tmp_path / "fresh" / "deeper"], "disk full")
    assert not (tmp_path / "fresh").exists()          # the folders it made are gone


# ---------------------------------------------------------------------------------------
# 12. valid but unusual data: the other byte order


def _big_endian_copies(files, folder):
    """The test stack with big-endian counts as .npz, .h5, tal and .mat v7.3."""
    with np.load(files["npz"]) as f:
        fields = {k: f[k] for k in f.files}
    counts = fields["transients"]
    be = counts.astype(counts.dtype.newbyteorder(">"))
    out = {"npz": str(folder / "be.npz"), "h5": str(folder / "be.h5"),
           "tal": str(folder / "be_tal.h5"), "mat": str(folder / "be.mat")}
    np.savez(out["npz"], **dict(fields, transients=be))
    copy_h5(files["h5"], out["h5"], skip=("transients",),
            edit=lambda f: f.create_dataset("transients", data=be))

    def tal_h(f):
        data = f["H"][()]
        del f["H"]
        f.create_dataset("H", data=data.astype(data.dtype.newbyteorder(">")))

    copy_h5(files["tal"], out["tal"], edit=tal_h)
    fields = {k: v for k, v in scipy.io.loadmat(files["mat"]).items()
              if not k.startswith("__")}
    with h5py.File(out["mat"], "w", userblock_size=512) as f:    # MATLAB v7.3: HDF5
        for name, value in fields.items():
            value = np.asarray(value).T                          # column-major
            f[name] = value.astype(value.dtype.newbyteorder(">")) if name == "trans" \
                else value
    with open(out["mat"], "r+b") as fh:
        fh.write(b"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: test HDF5 schema "
                 b"1.00 .".ljust(116) + bytes(8) + b"\x00\x02IM")
    return out


def test_big_endian_counts_reconstruct_like_native_ones(files, tmp_path):
    from shadowcarve.pipeline import reconstruct
    copies = _big_endian_copies(files, tmp_path)
    for fmt, path in copies.items():
        status, out, err = run_cli(["info", path])
        assert status == 0 and ("big-endian" in out or fmt in ("tal", "mat")), (fmt, err)
        with read_any(path) as be, read_any(files[fmt]) as native:
            assert be.transients.dtype.isnative
            np.testing.assert_array_equal(np.asarray(be.transients),
                                          np.asarray(native.transients))
            for method in ("carve", "backproject") if fmt != "mat" else ():   # noise
                a = reconstruct(be, method, resolution=16)
                b = reconstruct(native, method, resolution=16)
                np.testing.assert_array_equal(a.occupied, b.occupied)
        for cmd in ("carve", "backproject"):
            status, _, err = run_cli([cmd, path, "--out", tmp_path / f"{fmt}_{cmd}.ply",
                                      "--resolution", "16", "--quiet"])
            assert status in (0, 1, 2) and "Traceback" not in err, (fmt, cmd, err)
            assert status != 2 or "--alpha: cannot be estimated" in err, err


def test_counts_in_dtypes_the_kernels_lack_reconstruct_like_their_values(files, tmp_path):
    from shadowcarve.pipeline import reconstruct
    with np.load(files["npz"]) as f:
        fields = {k: f[k] for k in f.files}
    counts = fields["transients"]
    for name, arr, like in (("f16", counts.astype(np.float16), np.float32),
                            ("f32be", counts.astype(">f4"), np.float32),
                            ("fortran", np.asfortranarray(counts), counts.dtype)):
        np.savez(tmp_path / f"{name}.npz", **dict(fields, transients=arr))
        np.savez(tmp_path / f"{name}_ref.npz", **dict(fields, transients=counts.astype(like)))
        with read_any(tmp_path / f"{name}.npz") as a, \
                read_any(tmp_path / f"{name}_ref.npz") as b:
            assert a.transients.dtype == b.transients.dtype
            for method in ("carve", "backproject", "likelihood"):
                np.testing.assert_array_equal(reconstruct(a, method, resolution=16).occupied,
                                              reconstruct(b, method, resolution=16).occupied)


# ---------------------------------------------------------------------------------------
# 13. small files that ask for huge memory, numbers at the edge of the representable


def _cli_limited(argv, gib=2.5, timeout=300):
    """``shadowcarve argv`` in a child process whose address space is capped."""
    import resource

    def cap():
        resource.setrlimit(resource.RLIMIT_AS, (int(gib * 2**30), int(gib * 2**30)))

    return subprocess.run(PYTHON + [str(a) for a in argv], capture_output=True, text=True,
                          timeout=timeout, env=ENV, cwd=ROOT, preexec_fn=cap)


def test_small_response_files_cannot_ask_for_huge_memory(files, tmp_path):
    cases = {"bin_width": dict(response=np.ones(5), bin_width=1e-4, t_first=0.0),
             "t_first": dict(response=np.ones(5), bin_width=8e-12, t_first=1e300),
             "t_first_ms": dict(response=np.ones(5), bin_width=8e-12, t_first=1e-3),
             "long": dict(response=np.ones(200_001), bin_width=1e-11, t_first=0.0)}
    for name, fields in cases.items():
        path = tmp_path / f"{name}.npz"
        np.savez(path, **fields)
        assert os.path.getsize(path) < 2_000_000
        for argv in (["carve", files["npz"], "--out", tmp_path / "m.ply", "--irf", path,
                      "--resolution", "16", "--quiet"],
                     ["synth", "--out", tmp_path / "y.npz", "--irf", path, "--laser-grid",
                      "2", "2", "--detector-grid", "4", "3", "--quiet"]):
            proc = _cli_limited(argv)
            assert proc.returncode == 2, (name, proc.stderr)
            assert "--irf" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    proc = _cli_limited(["synth", "--out", tmp_path / "y.npz", "--irf-tail", "0.5", "1e-3",
                         "--laser-grid", "2", "2", "--detector-grid", "4", "3", "--quiet"])
    assert proc.returncode == 2 and "--irf-tail" in proc.stderr, proc.stderr
    assert not [n for n in os.listdir(tmp_path) if not n.endswith(".npz") or
                n.startswith("y")]


def test_a_response_whose_sum_overflows_is_normalised_exactly():
    from shadowcarve.response import Response
    r = Response(np.array([1e308, 1e308, 1e308, 5.0]), 8e-12, 0.0)
    np.testing.assert_allclose(r.samples, [1 / 3, 1 / 3, 1 / 3, 5e-308 / 3], rtol=1e-12)
    assert r.samples.sum() == pytest.approx(1.0, abs=1e-15)


def test_extreme_numbers_are_refused_naming_the_field(files, tmp_path):
    import trimesh
    with np.load(files["npz"]) as f:
        fields = {k: f[k] for k in f.files}
    for field, value, words in (("irf_fwhm", np.float64(5e-324), ["irf_fwhm", "10 ns"]),
                                ("t0", np.float64(1e300), ["t0"]),
                                ("bin_width", np.float64(8.0), ["bin_width", "in ps"]),
                                ("laser_origin", np.array([1e200, 0, 0]),
                                 ["laser_origin", "millimetres"])):
        path = tmp_path / f"{field}.npz"
        np.savez(path, **dict(fields, **{field: value}))
        assert_refused(["info", path], *words)
        assert_refused(["carve", path, "--out", tmp_path / "m.ply", "--quiet"], *words)
        assert_refused(["view", path, "--png", tmp_path / "v.png"], *words)
    assert_refused(["synth", "--out", tmp_path / "y.npz", "--irf-fwhm", "5e-324",
                    "--quiet"], "--irf-fwhm")
    assert_refused(["synth", "--out", tmp_path / "y.npz", "--bin-width", "8", "--quiet"],
                   "--bin-width", "in ps")
    point = trimesh.Trimesh(vertices=np.zeros((3, 3)), faces=[[0, 1, 2]], process=False)
    point.export(tmp_path / "point.ply")
    assert_refused(["synth", "--out", tmp_path / "y.npz", "--scene", tmp_path / "point.ply",
                    "--laser-grid", "2", "2", "--detector-grid", "4", "3", "--quiet"],
                   "--scene", "extent")
    assert_refused(["compare", files["npz"], "--gt", tmp_path / "point.ply", "--report",
                    tmp_path / "r", "--quiet"], "--gt", "extent")
    huge = trimesh.creation.box()
    huge.apply_scale(1e12)                           # scaled into the volume by synth
    huge.export(tmp_path / "huge.ply")
    status, _, err = run_cli(["synth", "--out", tmp_path / "h.npz", "--scene",
                              tmp_path / "huge.ply", "--laser-grid", "2", "2",
                              "--detector-grid", "4", "3", "--quiet"])
    assert status == 0, err
    placed = trimesh.load(tmp_path / "h.gt.ply")
    assert placed.is_watertight and len(placed.faces) == 12
    assert np.ptp(placed.vertices, axis=0).max() == pytest.approx(0.48, rel=1e-6)
    assert_refused(["compare", files["npz"], "--gt", tmp_path / "huge.ply", "--report",
                    tmp_path / "r", "--quiet"], "--gt", "millimetres")
    assert not (tmp_path / "r").exists()


def test_a_mesh_with_a_nan_vertex_is_refused_not_opened(tmp_path):
    import trimesh
    ball = trimesh.creation.icosphere(2)
    v = ball.vertices.copy()
    v[3] = np.nan
    text = "".join(f"v {a} {b} {c}\n" for a, b, c in v) + "".join(
        f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in ball.faces)
    (tmp_path / "nan.obj").write_text(text)
    assert_refused(["synth", "--out", tmp_path / "n.npz", "--scene", tmp_path / "nan.obj",
                    "--laser-grid", "2", "2", "--detector-grid", "4", "3", "--quiet"],
                   "--scene", "1 vertices with NaN")
    assert os.listdir(tmp_path) == ["nan.obj"]


# ---------------------------------------------------------------------------------------
# 14. structures that crashed the readers; names and text from files


def test_hdf5_links_that_loop_or_dangle_are_refused(files, tmp_path):
    def loop(f):
        f["a"] = h5py.SoftLink("/b")
        f["b"] = h5py.SoftLink("/a")

    def dangling(f):
        f["extra"] = h5py.SoftLink("/nowhere")

    for fmt in ("h5", "tal"):
        for name, edit in (("loop", loop), ("dangling", dangling)):
            path = copy_h5(files[fmt], str(tmp_path / f"{fmt}_{name}.h5"), edit=edit)
            assert_refused(["info", path], "link", "leads nowhere or in a loop")
            assert_refused(["carve", path, "--out", tmp_path / "m.ply", "--quiet"], "link")


def test_text_that_is_not_utf8_and_empty_flags_are_refused(files, tmp_path):
    utf8 = h5py.string_dtype("utf-8")

    def bad_format(f):
        del f["format"]
        f.create_dataset("format", data=b"\xff\xfeshadow", dtype=utf8)

    def bad_scene_info(f):
        del f["scene_info"]
        f.create_dataset("scene_info", data=b"\xff\xfe: 1", dtype=utf8)

    def empty_flag(f):
        del f["t_accounts_first_and_last_bounces"]
        f.create_dataset("t_accounts_first_and_last_bounces", data=np.zeros(0, bool))

    def empty_format(f):
        del f["H_format"]
        f.create_dataset("H_format", data=np.zeros(0, "S8"))

    for fmt, name, edit, words in (("h5", "format", bad_format, ["format", "UTF-8"]),
                                   ("tal", "scene", bad_scene_info, ["scene_info", "UTF-8"]),
                                   ("tal", "flag", empty_flag, ["t_accounts", "one boolean"]),
                                   ("tal", "hformat", empty_format, ["H_format"])):
        path = copy_h5(files[fmt], str(tmp_path / f"{name}.h5"), edit=edit)
        assert_refused(["info", path], *words)


def test_pipes_and_folders_as_inputs_are_refused_without_waiting(files, tmp_path):
    for name in ("p.npz", "p.h5", "p.ply", "p.mat"):
        os.mkfifo(tmp_path / name)          # opening one to read would wait for a writer
    (tmp_path / "d.npz").mkdir()
    for argv, words in ((["info", tmp_path / "p.npz"], ["not a regular file"]),
                        (["info", tmp_path / "p.h5"], ["not a regular file"]),
                        (["info", tmp_path / "p.mat"], ["not a regular file"]),
                        (["info", tmp_path / "d.npz"], ["is a folder"]),
                        (["carve", files["npz"], "--out", tmp_path / "m.ply", "--irf",
                          tmp_path / "p.npz", "--quiet"], ["--irf", "not a regular file"]),
                        (["compare", files["npz"], "--gt", tmp_path / "p.ply", "--report",
                          tmp_path / "r", "--quiet"], ["--gt", "not a regular file"]),
                        (["synth", "--out", tmp_path / "y.npz", "--scene",
                          tmp_path / "p.ply", "--quiet"], ["--scene"]),
                        (["view", tmp_path / "p.ply", "--png", tmp_path / "v.png"],
                         ["not a regular file"])):
        proc = subprocess.run(PYTHON + [str(a) for a in argv], capture_output=True,
                              text=True, timeout=120, env=ENV, cwd=ROOT)
        assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1, \
            proc.stderr
        assert all(w in proc.stderr for w in words), proc.stderr


def test_field_names_from_files_never_reach_the_terminal_raw(files, tmp_path):
    path = rewrite_npz(files["npz"], str(tmp_path / "esc.npz"),
                       {"a\x1b[31mred\x1b[0m.npy": npy_bytes(np.arange(3))})
    status, out, err = run_cli(["info", path])
    assert status == 0 and "\x1b" not in out and "a\\x1b[31mred" in out, out


def test_extra_fields_no_format_can_hold_are_refused_on_convert(files, tmp_path):
    for name, data, words in (
            ("../../etc/x.npy", npy_bytes(np.arange(3)), ["'../../etc/x'", "plain name"]),
            (".npy", npy_bytes(np.arange(3)), ["''", "plain name"]),
            ("when.npy", npy_bytes(np.array(["2020-01-01"], dtype="datetime64[D]")),
             ["'when'", "datetime64"])):
        src = rewrite_npz(files["npz"], str(tmp_path / "src.npz"), {name: data})
        for to in ("stack", "tal"):
            out = tmp_path / f"out_{to}.h5"
            assert_refused(["convert", src, out, "--to", to, "--quiet"], *words)
            assert not out.exists()
    # a plain extra field survives the round trip through both containers
    src = rewrite_npz(files["npz"], str(tmp_path / "src.npz"),
                      {"lab_note.npy": npy_bytes(np.array("run 7, 20 C"))})
    status, _, err = run_cli(["convert", src, tmp_path / "ok.h5", "--to", "stack",
                              "--quiet"])
    assert status == 0, err
    with read_any(tmp_path / "ok.h5") as st:
        assert str(st.extra["lab_note"]) == "run 7, 20 C"


def test_an_output_name_the_terminal_cannot_show(files, tmp_path):
    name = os.fsdecode(b"m\xff.ply")
    env = dict(ENV, PYTHONIOENCODING="ascii")
    proc = subprocess.run(PYTHON + ["carve", files["npz"], "--out", str(tmp_path / name),
                                    "--resolution", "16", "--quiet"], capture_output=True,
                          timeout=300, env=env, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    assert b"Traceback" not in proc.stderr and b"wrote" in proc.stdout
    assert os.listdir(tmp_path) == [name]


# ---------------------------------------------------------------------------------------
# 15. data its own geometry cannot explain


def test_a_reversed_time_axis_is_refused(files, tmp_path):
    def reverse(f):
        data = f["H"][()]
        del f["H"]
        f.create_dataset("H", data=data[::-1])

    path = copy_h5(files["tal"], str(tmp_path / "reversed.h5"), edit=reverse)
    assert_refused(["carve", path, "--out", tmp_path / "m.ply", "--quiet"],
                   "time axis looks reversed")
    assert not (tmp_path / "m.ply").exists()
    with np.load(files["npz"]) as f:
        fields = {k: f[k] for k in f.files}
    np.savez(tmp_path / "r.npz", **dict(fields, transients=fields["transients"][:, :, ::-1]))
    assert_refused(["backproject", tmp_path / "r.npz", "--out", tmp_path / "m.ply",
                    "--quiet"], "reversed")


def test_a_window_that_holds_no_arrival_and_spots_on_the_detector_wall(files, tmp_path):
    with np.load(files["npz"]) as f:
        fields = {k: f[k] for k in f.files}
    scaled = {k: fields[k] * 1000 for k in ("laser_origin", "camera_origin", "laser_points",
                                            "detector_points", "volume_min", "volume_max")}
    scaled["laser_origin"] = scaled["laser_origin"] / 1000 * 0.9        # within 1 km
    np.savez(tmp_path / "mm.npz", **dict(fields, **{k: v / 1.5 for k, v in scaled.items()}))
    assert_refused(["carve", tmp_path / "mm.npz", "--out", tmp_path / "m.ply", "--quiet"],
                   "t0", "before the first possible arrival", "metres")
    wall = fields["detector_points"][:len(fields["laser_points"])] + [0, 0.05, 0.05]
    np.savez(tmp_path / "wall.npz", **dict(fields, laser_points=wall))
    assert_refused(["carve", tmp_path / "wall.npz", "--out", tmp_path / "m.ply",
                    "--quiet"], "laser_points", "plane of the detector points")
    assert not (tmp_path / "m.ply").exists()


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
from hypothesis import HealthCheck, event, given, settings  # noqa: E402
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


FEWER = settings(PROPERTY, max_examples=40)


@pytest.fixture(scope="module")
def small_reconstruction(files):
    from shadowcarve.pipeline import reconstruct
    with read_any(files["npz"]) as st:
        return reconstruct(st, "carve", resolution=16)


@FEWER
@given(data=st.data())
def test_property_output_sets_are_all_new_or_all_old(small_reconstruction, tmp_path, data):
    """Any subset of a reconstruction's outputs, any of them there before, any one write
    failing (or none): all new files, or every old file as it was and nothing more."""
    import shadowcarve.pipeline as pipeline
    CASES["outputs"] = CASES.get("outputs", 0) + 1
    folder = tmp_path / f"case{CASES['outputs']}"
    folder.mkdir()
    names = {"mesh_path": "m.ply", "voxels_path": "v.ply", "evidence_path": "e.npz",
             "field_path": "f.npy"}
    chosen = data.draw(st.lists(st.sampled_from(sorted(names)), min_size=1, unique=True))
    before = data.draw(st.lists(st.sampled_from(chosen), unique=True))
    old = _old_files(folder, [names[k] for k in before])
    failing = data.draw(st.sampled_from([None, "write_mesh", "write_voxel_grid",
                                         "write_evidence", "save"]))
    real = {name: getattr(pipeline, name) for name in ("write_mesh", "write_voxel_grid",
                                                       "write_evidence")}

    def broken(*args, **kwargs):
        raise OSError("injected failure")

    try:
        if failing == "save":
            pipeline.np.save, saved = broken, pipeline.np.save
        elif failing:
            setattr(pipeline, failing, broken)
        outputs = {k: str(folder / names[k]) for k in chosen}
        try:
            pipeline.write_reconstruction(small_reconstruction, **outputs)
            failed = False
        except OSError:
            failed = True
    finally:
        for name, fn in real.items():
            setattr(pipeline, name, fn)
        if failing == "save":
            pipeline.np.save = saved
    hit = {"write_mesh": "mesh_path", "write_voxel_grid": "voxels_path",
           "write_evidence": "evidence_path", "save": "field_path"}.get(failing)
    assert failed == (hit in chosen)
    if failed:
        assert {n: digest(folder / n) for n in old} == old
        assert sorted(os.listdir(folder)) == sorted(old)
    else:
        assert sorted(os.listdir(folder)) == sorted(names[k] for k in chosen)
        assert all(digest(folder / n) != h for n, h in old.items())
    assert live_temps() == []


def _extreme_floats():
    return st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                     st.sampled_from([0.0, 5e-324, 1e-300, 1e-20, 1e-13, 8e-12, 1e-8, 1e-6,
                                      1e-3, 8.0, 1e300, -1e-12]),
                     st.floats(-30, 30).map(lambda e: 10.0 ** e))


@FEWER
@given(data=st.data())
def test_property_response_files_give_a_result_or_one_line(files, tmp_path, data):
    """A response file of any numbers: carve gives a mesh or one line (exit 2), within a
    bounded memory (Python and NumPy allocations traced)."""
    import tracemalloc
    CASES["irf"] = CASES.get("irf", 0) + 1
    n = data.draw(st.sampled_from([1, 3, 40, 5000, 300_000]))
    kind = data.draw(st.sampled_from(["ones", "gauss", "huge", "nan", "negative", "zeros"]))
    samples = {"ones": np.ones(n), "gauss": np.exp(-0.5 * ((np.arange(n) - n / 3) / 4) ** 2),
               "huge": np.full(n, 1e308), "nan": np.r_[np.ones(n - 1), np.nan],
               "negative": np.r_[np.ones(n - 1), -1.0], "zeros": np.zeros(n)}[kind]
    path = tmp_path / f"irf{CASES['irf']}.npz"
    np.savez(path, response=samples,
             bin_width=data.draw(st.one_of(st.sampled_from([8e-12, 3.2e-11]),
                                           _extreme_floats())),
             t_first=data.draw(st.one_of(st.sampled_from([0.0, -3e-10]), _extreme_floats())))
    tracemalloc.start()
    try:
        status, _, err = run_cli(["carve", files["npz"], "--out", tmp_path / "m.ply", "--irf",
                                  path, "--resolution", "16", "--quiet"])
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 2**30, peak
    event(f"exit {status}")
    errors = [line for line in err.splitlines() if ": error: " in line]
    assert "Traceback" not in err and status in (0, 1, 2), err
    assert status != 2 or len(errors) == 1, err


_NAMES = st.one_of(st.text(min_size=0, max_size=12),
                   st.sampled_from(["../../etc/x", "a/b", ".hidden", "", "x\x1b[2J", "ok_1",
                                    "note", "\u00e9t\u00e9", "a\\b", ".."]))
_VALUES = st.sampled_from([np.arange(3), np.float64(2.5), np.array("text"), np.array(b"raw"),
                           np.array(["2020-01-01"], dtype="datetime64[D]"),
                           np.array([1 + 2j]), np.zeros((2, 2), np.int8),
                           np.array([(1, 2.0)], dtype=[("a", "i4"), ("b", "f8")])])


@FEWER
@given(name=_NAMES, value=_VALUES, to=st.sampled_from(["stack", "tal"]))
def test_property_extra_fields_survive_or_are_refused(files, tmp_path, name, value, to):
    """An extra field of any name and dtype: converted to an HDF5 stack or tal capture
    and read back equal, or refused with one line and no output."""
    CASES["extra"] = CASES.get("extra", 0) + 1
    try:
        member = npy_bytes(value)
    except ValueError:
        return
    src = rewrite_npz(files["npz"], str(tmp_path / "src.npz"), {name + ".npy": member})
    with read_any(src) as st_:
        if name not in st_.extra:       # the zip's name did not survive numpy's reader
            return
    out = tmp_path / f"out{CASES['extra']}.h5"
    status, _, err = run_cli(["convert", src, out, "--to", to, "--quiet"])
    event(f"exit {status}")
    if status == 2:
        assert len(err.strip().splitlines()) == 1 and "extra field" in err, err
        assert not out.exists()
        return
    assert status == 0, err
    with read_any(out) as back:
        got = back.extra[name]
        want = np.asarray(value)
        np.testing.assert_array_equal(np.asarray(got).astype(want.dtype) if want.dtype.kind
                                      == "S" else got, want)


@FEWER
@given(field=st.sampled_from(["bin_width", "t0", "irf_fwhm"]), value=_extreme_floats())
def test_property_timing_values_give_a_result_or_one_line(files, tmp_path, field, value):
    """A timing field of any value: info and carve give their result or one line."""
    CASES["timing"] = CASES.get("timing", 0) + 1
    with np.load(files["npz"]) as f:
        fields = {k: f[k] for k in f.files}
    path = tmp_path / f"t{CASES['timing']}.npz"
    np.savez(path, **dict(fields, **{field: np.float64(value)}))
    status, _, err = run_cli(["info", path])
    event(f"info exit {status}")
    assert status in (0, 2) and "Traceback" not in err, err
    if status == 2:
        assert len(err.strip().splitlines()) == 1 and field in err, err
        return
    status, _, err = run_cli(["carve", path, "--out", tmp_path / "m.ply", "--resolution",
                              "16", "--quiet"])
    errors = [line for line in err.splitlines() if ": error: " in line]
    assert status in (0, 1, 2) and "Traceback" not in err, err
    assert status != 2 or len(errors) == 1, err


def test_property_cases_ran(capsys):
    """Report how many mutated files the property tests judged, per format."""
    with capsys.disabled():
        print(f"\nproperty cases run: {CASES} (total {sum(CASES.values())})")
    files = sum(CASES.get(fmt, 0) for fmt in ("npz", "h5", "tal", "mat"))
    if CASES:
        assert files >= 4 * 100 and sum(CASES.values()) - files >= 4 * 30
