"""data_synth: scenes, setups and the transient renderer."""

import numpy as np
import pytest
import trimesh

from data_synth import (TwoWallSetup, expected_transient, ground_truth_paths, grouped_patterns,
                        load_scene, place_in_volume, segment_visibility, synthesize,
                        time_window)
from data_synth.scenes import SCENES, make_scene
from shadowcarve import SPEED_OF_LIGHT, Geometry, read_stack


def _far_box():
    """A tiny box far from every segment (the renderer needs some mesh)."""
    return trimesh.creation.box(extents=(0.01, 0.01, 0.01)).apply_translation([0, 50, 0])


@pytest.mark.parametrize("lambertian", [False, True])
def test_one_unoccluded_pair(tmp_path, lambertian):
    g = Geometry(laser_origin=[0.3, -1.5, 0.0], camera_origin=[-0.3, -1.5, 0.0],
                 laser_points=[[0.6, 0.1, 0.05]], detector_points=[[-0.6, -0.2, 0.1]],
                 laser_normals=[[-1, 0, 0]], detector_normals=[[1, 0, 0]],
                 radiance_model="lambertian" if lambertian else "inverse_square")
    path = tmp_path / "pair.npz"
    info = synthesize(_far_box(), g, str(path), photons=1234.0, noiseless=True,
                      dtype=np.float64, progress=False)
    s = read_stack(path)
    l, d = g.laser_points[0], g.detector_points[0]
    tof = (np.linalg.norm(l - g.laser_origin) + np.linalg.norm(d - l)
           + np.linalg.norm(d - g.camera_origin)) / SPEED_OF_LIGHT
    counts = s.measurement(0)[0]
    peak = int(np.argmax(counts))
    assert s.t0 + peak * s.bin_width <= tof < s.t0 + (peak + 1) * s.bin_width
    dist2 = np.sum((d - l) ** 2)
    expected = info["alpha"] / dist2
    if lambertian:
        u = (d - l) / np.sqrt(dist2)
        expected *= abs(u[0]) ** 2          # both walls face along x
    assert counts.sum() == pytest.approx(expected, rel=1e-8)
    # with a single segment the mean lit segment is this one: alpha w = photons
    assert counts.sum() == pytest.approx(1234.0, rel=1e-8)


def test_pulse_is_the_bin_integral_of_a_gaussian():
    bw, fwhm, tau = 8e-12, 128e-12, 1.23456e-8
    t0, T = time_window([tau], bw, fwhm)
    counts = expected_transient([[tau]], [[1.0]], t0, bw, T, fwhm)[0]
    sigma = fwhm / (2 * np.sqrt(2 * np.log(2)))
    fine = np.linspace(t0, t0 + T * bw, T * 200 + 1)   # midpoint-rule reference
    mid = 0.5 * (fine[1:] + fine[:-1])
    dens = np.exp(-0.5 * ((mid - tau) / sigma) ** 2) / (sigma * np.sqrt(2 * np.pi))
    ref = (dens * np.diff(fine)).reshape(T, 200).sum(axis=1)
    np.testing.assert_allclose(counts, ref, atol=1e-6)
    # half maximum 64 ps either side of the peak
    assert counts.sum() == pytest.approx(1.0, abs=1e-8)


def test_sphere_blocks_exactly_the_segments_through_it(small_geometry, sphere_mesh):
    g = small_geometry
    vis = segment_visibility(sphere_mesh, g.laser_points, g.detector_points)
    centre = sphere_mesh.bounds.mean(axis=0)
    r_out = np.linalg.norm(sphere_mesh.vertices - centre, axis=1).max()
    normals = sphere_mesh.face_normals
    r_in = np.min(np.abs(np.einsum("ij,ij->i", normals,
                                   sphere_mesh.triangles_center - centre)))
    # brute force: distance from the centre to each segment
    lp, dp = g.laser_points[:, None, :], g.detector_points[None, :, :]
    d = dp - lp
    t = np.clip(np.einsum("lsk,lsk->ls", centre - lp, d) / np.einsum("lsk,lsk->ls", d, d), 0, 1)
    dist = np.linalg.norm(lp + t[..., None] * d - centre, axis=2)
    inside, outside = dist < r_in, dist > r_out
    assert inside.sum() > 50 and outside.sum() > 50
    assert not vis[inside].any()
    assert vis[outside].all()


def test_multiplexed_stack_is_the_sum_of_per_spot_stacks(tmp_path, small_geometry, sphere_mesh,
                                                         noiseless_stack_path):
    per = read_stack(noiseless_stack_path)
    for K, order in [(3, "strided"), (5, "contiguous"), (1, "strided")]:
        pat = grouped_patterns(small_geometry.n_spots, K, order)
        path = tmp_path / f"mux{K}.npz"
        synthesize(sphere_mesh, small_geometry, str(path), patterns=pat, photons=500.0,
                   noiseless=True, dtype=np.float64, progress=False)
        mux = read_stack(path)
        for k in range(K):
            ref = np.sum([per.measurement(l) for l in np.flatnonzero(pat[k])], axis=0)
            np.testing.assert_allclose(mux.measurement(k), ref, rtol=1e-12, atol=1e-12)


def test_window_holds_every_pulse(noiseless_stack_path):
    s = read_stack(noiseless_stack_path)
    vis = np.load(ground_truth_paths(noiseless_stack_path)["visibility"])
    alpha = float(s.extra["synth_alpha"])
    d2 = np.sum((s.geometry.laser_points[:, None] - s.geometry.detector_points[None]) ** 2, -1)
    totals = np.stack([s.measurement(k).sum(axis=1) for k in range(s.n_measurements)])
    np.testing.assert_allclose(totals, alpha / d2 * vis, rtol=1e-8, atol=1e-9)
    t = s.arrival_times()
    assert t.min() > s.t0 + 5 * s.irf_fwhm / 2.355 and t.max() < s.t_end - 5 * s.irf_fwhm / 2.355


def test_poisson_totals_match_the_photon_budget(tmp_path, small_geometry, sphere_mesh,
                                                noiseless_stack_path):
    clean = read_stack(noiseless_stack_path)
    path = tmp_path / "noisy.h5"
    info = synthesize(sphere_mesh, small_geometry, str(path), photons=500.0, dark=0.01,
                      seed=3, progress=False)
    noisy = read_stack(path)
    assert noisy.transients.dtype.kind == "u"
    K, S, T = noisy.transients.shape
    mean = sum(clean.measurement(k).sum() for k in range(K)) + 0.01 * K * S * T
    total = sum(int(noisy.measurement(k).sum()) for k in range(K))
    assert abs(total - mean) < 5 * np.sqrt(mean)
    assert info["alpha"] == pytest.approx(float(clean.extra["synth_alpha"]))
    again = tmp_path / "again.h5"
    synthesize(sphere_mesh, small_geometry, str(again), photons=500.0, dark=0.01, seed=3,
               progress=False)
    np.testing.assert_array_equal(read_stack(again).measurement(2), noisy.measurement(2))


def test_ground_truth_is_written_beside_the_stack(noiseless_stack_path, small_geometry,
                                                  sphere_mesh):
    paths = ground_truth_paths(noiseless_stack_path)
    mesh = trimesh.load(paths["mesh"], force="mesh")
    np.testing.assert_allclose(mesh.vertices, sphere_mesh.vertices, atol=1e-6)
    vis = np.load(paths["visibility"])
    assert vis.shape == (small_geometry.n_spots, small_geometry.n_detectors)
    assert vis.dtype == bool and 0 < vis.mean() < 1


@pytest.mark.parametrize("name", sorted(SCENES))
def test_builtin_scenes_are_watertight_and_fit_the_volume(name):
    mesh = make_scene(name)
    assert mesh.is_watertight and mesh.volume > 0
    placed = place_in_volume(mesh, [-0.4, -0.4, -0.4], [0.4, 0.4, 0.4], fill=0.6)
    assert np.max(placed.extents) == pytest.approx(0.48)
    np.testing.assert_allclose(placed.bounds.mean(axis=0), 0.0, atol=1e-9)


def test_mesh_files_load(tmp_path):
    box = trimesh.creation.box(extents=(2.0, 1.0, 1.0))
    box.export(tmp_path / "b.obj")
    mesh = load_scene(str(tmp_path / "b.obj"))
    assert mesh.volume == pytest.approx(2.0)
    (tmp_path / "bad.stl").write_text("nonsense")
    with pytest.raises(ValueError, match="bad.stl"):
        load_scene(str(tmp_path / "bad.stl"))
    with pytest.raises(ValueError, match="expected one of"):
        load_scene("no-such-scene")


def test_grouped_patterns():
    pat = grouped_patterns(60, 15)
    assert pat.shape == (15, 60) and np.all(pat.sum(axis=0) == 1) and np.all(pat.sum(1) == 4)
    np.testing.assert_array_equal(np.flatnonzero(pat[0]), [0, 15, 30, 45])
    np.testing.assert_array_equal(grouped_patterns(7, 7), np.eye(7))
    assert grouped_patterns(7, 1).all()
    with pytest.raises(ValueError):
        grouped_patterns(7, 8)


def test_default_setup_follows_the_papers():
    setup = TwoWallSetup()
    g = setup.geometry()
    assert (g.n_spots, g.n_detectors) == (60, 4400)
    assert (setup.bin_width, setup.irf_fwhm) == (8e-12, 128e-12)
    assert np.ptp(g.detector_points[:, 0]) == 0 and g.laser_points[0, 0] - \
        g.detector_points[0, 0] == pytest.approx(1.2)


def test_synth_compresses_h5_by_default_and_keeps_npz_uncompressed(tmp_path, capsys):
    from shadowcarve.cli import main
    from shadowcarve.io import DEFAULT_COMPRESSION, describe
    small = ["--scene", "sphere", "--laser-grid", "3", "2", "--detector-grid", "6", "4",
             "--quiet"]
    assert main(["synth", "--out", str(tmp_path / "a.h5")] + small) == 0
    assert main(["synth", "--out", str(tmp_path / "b.npz")] + small) == 0
    assert main(["synth", "--out", str(tmp_path / "c.h5"), "--compression", "none"]
                + small) == 0
    assert DEFAULT_COMPRESSION == "lz4"
    assert "storage      lz4, chunks (1, 24, " in describe(tmp_path / "a.h5")[-1]
    assert "uncompressed, memory-mapped" in describe(tmp_path / "b.npz")[-1]
    assert "uncompressed, chunks" in describe(tmp_path / "c.h5")[-1]
    with read_stack(tmp_path / "a.h5") as a, read_stack(tmp_path / "b.npz") as b:
        np.testing.assert_array_equal(a.transients[()], b.transients)
    capsys.readouterr()
    assert main(["synth", "--out", str(tmp_path / "d.npz"), "--compression", "gzip"]
                + small) != 0
    assert "--compression: a .npz stack is stored uncompressed" in capsys.readouterr().err
    assert not (tmp_path / "d.npz").exists()


def _plate(side=0.01):
    """A square plate of ``side`` metres in the plane y = 0, its normal +y."""
    h = side / 2
    v = [[-h, 0, -h], [h, 0, -h], [h, 0, h], [-h, 0, h]]
    mesh = trimesh.Trimesh(v, [[0, 2, 1], [0, 3, 2]], process=False)
    assert np.allclose(mesh.face_normals, [0, 1, 0])
    return mesh


def _echo_geometry(y=0.05):
    return Geometry(laser_origin=[0.9, 0.4, 0.0], camera_origin=[-0.9, 0.4, 0.0],
                    laser_points=[[0.5, y, 0.0]], detector_points=[[-0.5, y, 0.0]])


def test_echo_of_a_small_plate_is_the_lambertian_third_bounce():
    from data_synth.echoes import EchoModel
    g, albedo, side = _echo_geometry(), 0.8, 0.01
    w, t = EchoModel(_plate(side), g, albedo, n_samples=3000).impulses(0)
    l, s = g.laser_points[0], g.detector_points[0]
    d_in, d_out = np.linalg.norm(l), np.linalg.norm(s)     # the plate is at the origin
    cos_in, cos_out = l[1] / d_in, s[1] / d_out
    # rho / pi * cos * cos * dA / (|l-o|^2 |o-s|^2): a 1 cm plate at 0.5 m, to 1e-3
    expected = albedo / np.pi * cos_in * cos_out * side ** 2 / (d_in ** 2 * d_out ** 2)
    assert w.sum() == pytest.approx(expected, rel=1e-3)
    tof = (np.linalg.norm(l - g.laser_origin) + d_in + d_out +
           np.linalg.norm(s - g.camera_origin)) / SPEED_OF_LIGHT
    assert np.sum(w * t) / w.sum() == pytest.approx(tof, abs=1e-13)
    # facing away from both (normal -y) or the albedo 0: no echo
    back = _plate(side)
    back.faces = back.faces[:, ::-1]
    assert EchoModel(back, g, albedo).impulses(0)[0].sum() == 0
    assert EchoModel(_plate(side), g, 0.0).impulses(0)[0].sum() == 0


def test_echoes_add_their_photons_to_the_stack_at_their_time(tmp_path):
    from data_synth import Flaws
    from data_synth.echoes import EchoModel
    g, albedo = _echo_geometry(), 0.8
    plate = _plate()
    runs = {}
    for name, flaws in (("plain", None), ("echo", Flaws(echo_albedo=albedo))):
        info = synthesize(plate, g, str(tmp_path / f"{name}.npz"), photons=1e6,
                          noiseless=True, dtype=np.float64, progress=False, flaws=flaws)
        with read_stack(tmp_path / f"{name}.npz") as s:
            runs[name] = np.asarray(s.measurement(0)[0], float)
            times = s.t0 + (np.arange(s.n_bins) + 0.5) * s.bin_width
    echo = runs["echo"] - runs["plain"]
    w, t = EchoModel(plate, g, albedo, seed=0).impulses(0)
    assert echo.min() >= 0
    assert echo.sum() == pytest.approx(info["alpha"] * w.sum(), rel=2e-3)
    # its centroid at the echo's arrival, to within half a bin (impulses are binned)
    centre = np.sum(w * t) / w.sum()
    assert abs(np.sum(echo * times) / echo.sum() - centre) <= 0.5 * 8e-12
