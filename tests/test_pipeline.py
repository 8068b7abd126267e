"""The pipeline: one function from a stack to a mesh, and its defaults."""

from dataclasses import replace

import numpy as np
import pytest
from scipy import ndimage

from data_synth import TwoWallSetup, place_in_volume, segment_visibility, synthesize
from data_synth.scenes import make_scene
from shadowcarve.carve import carve_stack
from shadowcarve.errors import InputError
from shadowcarve.gating import is_photon_counts
from shadowcarve.io import read_stack
from shadowcarve.mesh import volume_mesh
from shadowcarve.metrics import grid_occupancy
from shadowcarve.pipeline import check_outputs, reconstruct, reconstruct_file


@pytest.fixture(scope="module")
def pair_stack(tmp_path_factory):
    """Two separate objects (a box and a sphere), 6 x 4 spots, 40 x 28 detectors."""
    g = TwoWallSetup(laser_grid=(6, 4), detector_grid=(40, 28)).geometry()
    mesh = place_in_volume(make_scene("pair"), g.volume_min, g.volume_max)
    path = tmp_path_factory.mktemp("pair") / "pair.npz"
    synthesize(mesh, g, str(path), photons=1000.0, dark=0.002, progress=False)
    return path, mesh


def test_reconstruct_is_the_stages_it_names(noiseless_stack_path):
    """Without the defaults' extras, reconstruct = carve_stack + marching cubes of the
    cavity-filled carving."""
    stack = read_stack(noiseless_stack_path)
    rec = reconstruct(stack, "carve", resolution=24, footprint=None, min_support=0,
                      unconstrained="hull", smooth=0.0)
    _, carving, _ = carve_stack(stack, resolution=24, footprint=None)
    np.testing.assert_array_equal(rec.occupied, carving.occupied)
    mesh = volume_mesh(carving.solid(), carving.grid.origin, carving.grid.voxel_size)
    np.testing.assert_allclose(rec.mesh.vertices, mesh.vertices)
    assert rec.settings["mode"] == "exact"        # noiseless float64: expected counts
    assert set(rec.timings) == {"calibration", "gating", "carving", "mesh"}


def test_default_pipeline_gives_one_component_per_object(pair_stack):
    path, mesh = pair_stack
    rec = reconstruct_file(str(path), resolution=64)
    truth = grid_occupancy(mesh, rec.grid)
    objects = ndimage.label(truth, structure=np.ones((3, 3, 3)))[1]
    assert objects == 2
    assert len(rec.mesh.split(only_watertight=False)) == objects
    assert rec.settings["removed_fragments"] > 0          # there were fragments to remove
    # without the fragment removal and the smoothing the mesh falls apart
    raw = reconstruct_file(str(path), resolution=64, min_support=0, smooth=0.0)
    assert len(raw.mesh.split(only_watertight=False)) > objects


def test_default_pipeline_trims_the_flares_and_keeps_the_objects(pair_stack):
    """The default against ``unconstrained='hull'``: the farthest occupied voxel from the
    truth at most about half as far (midway stops short of half a flare), the truth's
    voxels the hull holds kept, one component per object either way."""
    path, mesh = pair_stack
    rec = reconstruct_file(str(path), resolution=64)
    hull = reconstruct_file(str(path), resolution=64, unconstrained="hull")
    truth = grid_occupancy(mesh, rec.grid)
    to_truth = ndimage.distance_transform_edt(~truth)
    assert rec.settings["unconstrained"] == "midway" and rec.settings["trimmed_voxels"] > 0
    assert to_truth[hull.occupied].max() > 8
    assert to_truth[rec.occupied].max() <= 0.5 * to_truth[hull.occupied].max() + 2
    assert (rec.occupied & truth).sum() >= 0.97 * (hull.occupied & truth).sum()
    assert len(rec.mesh.split(only_watertight=False)) == 2


def test_rays_gating_leaves_unsure_do_not_pin_a_fits_trim(tmp_path):
    """Twelve spots on at a time, 300 photons: gating leaves the rays whose pulses overlap
    unsure (about 1 %). Every ray through the flares also crosses the blob, so the fit
    leaves the flares opaque and blocks those rays too; they are not taken as shadows,
    and the flares are trimmed as on sure rays: the farthest occupied voxel from the truth
    at most about half the untrimmed fit's (taken as shadows, the unsure rays keep the
    flares: 13.5 voxels out of the untrimmed fit's 17.5)."""
    from data_synth import grouped_patterns
    g = TwoWallSetup(laser_grid=(6, 4), detector_grid=(40, 28)).geometry()
    mesh = place_in_volume(make_scene("blob"), g.volume_min, g.volume_max)
    synthesize(mesh, g, str(tmp_path / "s.npz"), patterns=grouped_patterns(24, 2),
               photons=300.0, dark=0.002, progress=False, seed=3)
    stack = read_stack(tmp_path / "s.npz")
    rec = reconstruct(stack, "likelihood", resolution=48)
    hull = reconstruct(stack, "likelihood", resolution=48, unconstrained="hull")
    truth = grid_occupancy(mesh, rec.grid)
    to_truth = ndimage.distance_transform_edt(~truth)
    assert (rec.rays.state == 0).mean() > 0.005
    assert to_truth[hull.occupied].max() > 10
    assert to_truth[rec.occupied].max() <= 0.5 * to_truth[hull.occupied].max() + 2
    assert (rec.occupied & truth).sum() >= 0.9 * (hull.occupied & truth).sum()


def test_a_fit_is_trimmed_as_far_as_the_carving_on_sure_rays(pair_stack):
    """1000 photons per segment, one spot each: every ray is sure. A fit's voxels may block
    rays gating calls surely lit (the fit is free where the carving's rays are unsure or
    at the hull's boundary); those rays are not taken as the fit's shadows, so its flares
    are trimmed like the carving's: the farthest occupied voxel from the truth at most
    about half the hull's (taken as shadows, they grew the inner solid back over the
    flares here)."""
    path, mesh = pair_stack
    fit = reconstruct_file(str(path), "likelihood", resolution=64)
    hull = reconstruct_file(str(path), "likelihood", resolution=64, unconstrained="hull")
    truth = grid_occupancy(mesh, fit.grid)
    to_truth = ndimage.distance_transform_edt(~truth)
    assert to_truth[hull.occupied].max() > 6
    assert to_truth[fit.occupied].max() <= 0.5 * to_truth[hull.occupied].max() + 2
    assert (fit.occupied & truth).sum() >= 0.97 * (hull.occupied & truth).sum()


def test_auto_mode_is_decided_from_the_data(small_geometry, sphere_mesh, tmp_path):
    """Poisson counts stored as float32 are counts; noiseless float stacks are not; weak
    decisions make carving robust, sure ones exact."""
    low = tmp_path / "low.npz"
    synthesize(sphere_mesh, small_geometry, str(low), photons=3.0, dark=0.01,
               dtype=np.float32, progress=False)
    high = tmp_path / "high.npz"
    synthesize(sphere_mesh, small_geometry, str(high), photons=2000.0, dark=0.001,
               dtype=np.float32, progress=False)
    clean = tmp_path / "clean.npz"
    synthesize(sphere_mesh, small_geometry, str(clean), photons=3.0, noiseless=True,
               progress=False)
    for path, counts, mode in ((low, True, "robust"), (high, True, "exact"),
                               (clean, False, "exact")):
        stack = read_stack(path)
        assert stack.transients.dtype == np.float32
        assert is_photon_counts(stack) is counts
        assert reconstruct(stack, "carve", resolution=16, mesh=False).settings["mode"] == mode


def test_outputs_are_checked_before_any_work(tmp_path):
    stack = tmp_path / "in.npz"
    stack.write_bytes(b"x")
    with pytest.raises(InputError, match="evidence_path.*also given as stack"):
        check_outputs({"stack": str(stack)}, {"mesh_path": str(tmp_path / "m.ply"),
                                              "evidence_path": str(stack)})
    with pytest.raises(InputError, match="voxels_path.*also given as mesh_path"):
        check_outputs({}, {"mesh_path": str(tmp_path / "x.ply"),
                           "voxels_path": str(tmp_path / "x.ply")})
    with pytest.raises(InputError, match="mesh_path.*extension '.xyz'"):
        check_outputs({}, {"mesh_path": str(tmp_path / "m.xyz")})
    with pytest.raises(InputError, match="field_path.*does not exist"):
        check_outputs({}, {"field_path": str(tmp_path / "no" / "f.npy")})


def test_reconstruct_names_bad_options(noiseless_stack_path):
    stack = read_stack(noiseless_stack_path)
    with pytest.raises(InputError, match="^method: expected one of carve, backproject"):
        reconstruct(stack, "nope")
    with pytest.raises(InputError, match="^solver: not an option of the carve method"):
        reconstruct(stack, "carve", solver="bp")
    with pytest.raises(InputError, match="^smooth"):
        reconstruct(stack, "carve", smooth=float("nan"))
    with pytest.raises(InputError, match="^trim_side: expected voxels a side >= 1"):
        reconstruct(stack, "carve", trim_side=0)


def test_a_grid_finer_than_trim_side_is_trimmed_on_a_coarse_copy(pair_stack):
    """The pipeline trims a 64^3 carving on a 32^3 copy: what it keeps is the carving less
    the coarse voxels that trim_unconstrained removes from the copy (and the rims the
    thick rays alone carved restored in its notches)."""
    from shadowcarve.cleanup import coarse_copy, restore_rims, trim_unconstrained
    path, _ = pair_stack
    hull = reconstruct_file(str(path), resolution=64, unconstrained="hull", mesh=False)
    rec = reconstruct_file(str(path), resolution=64, trim_side=32, mesh=False)
    carving = hull.result
    base = hull.occupied & carving.occupied          # the fragments dropped, no rims
    coarse, coarse_grid, cells = coarse_copy(base, hull.grid, 32)
    ll, ss = np.nonzero(hull.rays.state < 0)
    kept, _ = trim_unconstrained(coarse, coarse_grid, hull.rays.laser_points[ll],
                                 hull.rays.detector_points[ss], side=None)
    assert rec.settings["trim_grid"] == "x".join(map(str, coarse.shape))
    assert max(coarse.shape) == 32 and base.sum() > rec.occupied.sum() > 0
    expected, _ = restore_rims(base & kept[np.ix_(*cells)], carving.occupied,
                               carving.thin_occupied)
    np.testing.assert_array_equal(rec.occupied, expected)


def test_auto_method_fits_the_likelihood_only_where_rays_are_unsure(small_geometry,
                                                                   sphere_mesh, tmp_path):
    """Sure decisions (many photons, one spot at a time): carving; few photons: the fit."""
    for photons, method in ((2000.0, "carve"), (2.0, "likelihood")):
        path = tmp_path / f"p{photons:g}.npz"
        synthesize(sphere_mesh, small_geometry, str(path), photons=photons, dark=0.01,
                   progress=False)
        rec = reconstruct(read_stack(path), resolution=16, mesh=False)
        assert rec.settings["method"].startswith(method)


def test_when_no_ray_pins_the_hull_is_kept_and_the_notes_say_so(tmp_path):
    """Three overlapping parts (two bars and a ball) with 5 x 3 spots and 25 x 15
    detectors at 64^3: every shadowed ray crosses the hull in a long run (its flares reach
    the volume's edge), so nothing is pinned, the trim keeps all of the hull, and the
    reconstruction's notes say why."""
    import trimesh
    c = trimesh.creation
    parts = trimesh.util.concatenate([c.box((0.3, 0.1, 0.1)), c.box((0.1, 0.3, 0.1)),
                                      c.icosphere(2, 0.08).apply_translation((0.1,) * 3)])
    g = TwoWallSetup(laser_grid=(5, 3), detector_grid=(25, 15)).geometry()
    path = tmp_path / "parts.npz"
    synthesize(place_in_volume(parts, g.volume_min, g.volume_max), g, str(path),
               noiseless=True, progress=False)
    rec = reconstruct_file(str(path), resolution=64, mesh=False)
    hull = reconstruct_file(str(path), resolution=64, unconstrained="hull", mesh=False)
    assert rec.settings["pinned_voxels"] == 0 and rec.settings["trimmed_voxels"] == 0
    np.testing.assert_array_equal(rec.occupied, hull.occupied)
    assert any(n.startswith("no shadowed ray grazes") for n in rec.notes)
    assert not any(n.startswith("no shadowed ray grazes") for n in hull.notes)


def test_thick_rays_wider_than_the_voxels_bring_a_note_with_a_coarser_grid(stack_from_visibility):
    """12 x 8 detectors 1 m x 0.7 m wide: 1/11 m apart along y, so thick rays end 45 mm
    in radius at the detector wall and are 45 mm wide mid-way; on 64 voxels over 0.8 m
    (12.5 mm) the note suggests the grid whose voxel is that mid-way radius, 0.8 / 0.0227
    -> 35 (at most 64). At 24^3 (33 mm voxels) it does not."""
    g = TwoWallSetup(laser_grid=(4, 3), detector_grid=(12, 8)).geometry()
    vis = segment_visibility(place_in_volume(make_scene("sphere"), g.volume_min,
                                             g.volume_max, fill=0.4),
                             g.laser_points, g.detector_points)
    stack = stack_from_visibility(g, vis, alpha=1000.0)
    pitch = 1.0 / 11
    note = [n for n in reconstruct(stack, resolution=64).notes if "thick rays are" in n]
    assert len(note) == 1
    assert f"{1e3 * 0.5 * pitch:.2g} mm wide mid-way" in note[0]
    assert note[0].endswith(f"try `resolution` {min(64, int(0.8 / (0.25 * pitch)))}")
    assert not any("thick rays are" in n for n in reconstruct(stack, resolution=24).notes)


def test_the_api_takes_a_file_where_it_takes_a_stack(noiseless_stack_path):
    from shadowcarve import InputError, read_any
    from shadowcarve.gating import gate_stack
    from shadowcarve.pipeline import reconstruct
    with read_any(noiseless_stack_path) as stack:
        want = reconstruct(stack, resolution=24)
        rays = gate_stack(stack)
    got = reconstruct(str(noiseless_stack_path), resolution=24)
    np.testing.assert_array_equal(got.occupied, want.occupied)
    np.testing.assert_array_equal(gate_stack(noiseless_stack_path).state, rays.state)
    with pytest.raises(InputError, match="stack: expected a TransientStack or a file"):
        reconstruct(42)


def test_the_fit_is_kept_only_where_it_explains_the_counts_better():
    """The decision of the default between the fit and the carving it started from."""
    from shadowcarve.auto import COLLAPSE_FRACTION, choose_fit
    dev = {"fit": 90.0, "carving": 100.0, "empty": 300.0}
    assert choose_fit(dev, {"fit": 1000, "carving": 1200})[0]
    assert not choose_fit(dict(dev, fit=100.0), {"fit": 1000, "carving": 1200})[0]
    assert not choose_fit(dict(dev, fit=120.0), {"fit": 1000, "carving": 1200})[0]
    # the fit's own 0.5 level set must explain the counts better too
    assert choose_fit(dict(dev, fit_half=95.0), {"fit": 1000, "carving": 1200})[0]
    keep, why = choose_fit(dict(dev, fit_half=100.0), {"fit": 1000, "carving": 1200})
    assert not keep and "better than the carving at its chosen level but not at 0.5" in why
    keep, why = choose_fit(dict(dev, fit=101.0, fit_half=95.0), {"fit": 1000,
                                                                 "carving": 1200})
    assert not keep and "no better than the carving" in why
    few = int(COLLAPSE_FRACTION * 1200) - 1
    keep, why = choose_fit(dev, {"fit": few, "carving": 1200})
    assert not keep and "collapsed" in why
    # a carving the counts do not hold (no better than an empty volume) is no safeguard
    assert choose_fit(dict(dev, empty=95.0), {"fit": few, "carving": 1200})[0]


def test_the_default_never_returns_less_than_carving(small_geometry, sphere_mesh, tmp_path,
                                                     monkeypatch):
    """Two photons per ray: the default holds at least the carve method's GT voxels; a fit
    that collapses to nothing is replaced by the carving, and the notes say why."""
    from dataclasses import replace
    from shadowcarve import auto, likelihood
    path = tmp_path / "p2.npz"
    synthesize(sphere_mesh, small_geometry, str(path), photons=2.0, dark=0.002,
               progress=False)
    stack = read_stack(path)
    carved = reconstruct(stack, "carve", resolution=16, mesh=False)
    default = reconstruct(stack, resolution=16, mesh=False)
    truth = grid_occupancy(sphere_mesh, carved.grid)
    assert np.sum(default.occupied & truth) >= np.sum(carved.occupied & truth)

    fit_run = likelihood.run

    def collapsed(*args, **kwargs):
        out = fit_run(*args, **kwargs)
        return replace(out, occupied=np.zeros_like(out.occupied))

    monkeypatch.setattr(auto.likelihood, "run", collapsed)
    rec = reconstruct(stack, resolution=16, mesh=False)
    assert rec.settings["method"].startswith("carve (the likelihood fit not kept")
    np.testing.assert_array_equal(rec.occupied, carved.occupied)
    assert any(n.startswith("the carving was kept") for n in rec.notes)


def test_the_evidence_of_a_fitted_stack_holds_the_voxels_kept(small_geometry, sphere_mesh,
                                                             tmp_path):
    """Five photons per ray (the default fits): the evidence file's ``occupied`` is the
    reconstruction's occupancy, read back voxel for voxel (cleaned, with the carving's
    surface the fit keeps), and its probability and level are the fit's."""
    from shadowcarve.pipeline import write_reconstruction
    path = tmp_path / "p5.npz"
    synthesize(sphere_mesh, small_geometry, str(path), photons=5.0, dark=0.002,
               progress=False)
    rec = reconstruct(read_stack(path), resolution=16, mesh=False)
    assert rec.settings["method"].startswith("likelihood")
    assert not np.array_equal(rec.occupied, rec.result.occupied)     # cleaned, kept
    write_reconstruction(rec, evidence_path=str(tmp_path / "ev.npz"))
    with np.load(tmp_path / "ev.npz") as ev:
        np.testing.assert_array_equal(ev["occupied"], rec.occupied)
        np.testing.assert_array_equal(ev["probability"],
                                      rec.result.probability.astype(np.float32))
        assert float(ev["level"]) == rec.result.level


def test_a_kept_fit_gets_back_the_carved_voxels_near_its_surface_it_does_not_rule_out():
    """The carving's voxels within two face steps of the fit (L1 distance of indices) whose
    probability is at least 0.3, opaque in the mesh's field; a plane the fit rules out
    (p = 0.2) stays out, the carving's voxels farther away too; of the fit's own voxels
    that its clean-up removed (a slab two voxels thick beside the cube) only the layer one
    step away comes back."""
    from types import SimpleNamespace
    from shadowcarve.auto import (SURFACE_BAND, SURFACE_PROBABILITY, TRIMMED_BAND,
                                  keep_carved_surface)
    from shadowcarve.method import MethodOutput
    from shadowcarve.voxels import Grid
    assert (SURFACE_BAND, SURFACE_PROBABILITY, TRIMMED_BAND) == (2, 0.3, 1)
    shape = (14, 14, 14)
    fit_occ = np.zeros(shape, bool)
    fit_occ[5:9, 5:9, 5:9] = True
    probability = np.where(fit_occ, 0.9, 0.35)
    probability[9] = 0.2                                 # the plane x = 9: ruled out
    raw = fit_occ.copy()
    raw[5:9, 5:9, 3:5] = True                            # fitted, then cleaned away
    probability[raw & ~fit_occ] = 0.9
    carved_occ = np.zeros(shape, bool)
    carved_occ[2:12, 2:12, 2:12] = True
    grid = Grid(np.zeros(3), 0.01, shape)
    fit = MethodOutput(grid=grid, field=np.where(fit_occ, probability, 0.0), level=0.5,
                       occupied=fit_occ, unobserved=np.zeros(shape, bool),
                       result=SimpleNamespace(probability=probability, occupied=raw),
                       settings={})
    carved = replace(fit, field=carved_occ.astype(float), occupied=carved_occ, result=None)
    out = keep_carved_surface(fit, carved)
    idx = np.indices(shape).reshape(3, -1).T
    d = np.abs(idx[:, None, :] - np.argwhere(fit_occ)[None]).sum(axis=2).min(axis=1)
    d = d.reshape(shape)
    want = (d >= 1) & (d <= 2) & carved_occ & (probability >= 0.3) & ~(raw & (d == 2))
    assert (raw & ~fit_occ & want).sum() == 16 and (raw & (d == 2)).sum() == 16
    np.testing.assert_array_equal(out.occupied, fit_occ | want)
    assert out.settings["carving_voxels_kept"] == want.sum() > 0
    assert np.all(out.field[want] == 1.0) and np.all(out.field[fit_occ] == 0.9)
    assert not keep_carved_surface(fit, carved, band=0).settings["carving_voxels_kept"]
    both = keep_carved_surface(fit, carved, trimmed_band=2)     # the slab's far layer too
    np.testing.assert_array_equal(both.occupied, out.occupied | (raw & (d == 2)))
    with pytest.raises(InputError, match="probability"):
        keep_carved_surface(fit, carved, probability=1.0)


def test_the_summary_reports_the_photon_level(small_geometry, sphere_mesh, tmp_path):
    """alpha times the mean and the largest inverse-square weight, and a note below a few
    photons per ray."""
    from shadowcarve import radiance_weights
    from shadowcarve.pipeline import summary
    path = tmp_path / "p2.npz"
    synthesize(sphere_mesh, small_geometry, str(path), photons=2.0, dark=0.002,
               progress=False)
    rec = reconstruct(read_stack(path), "carve", resolution=16, mesh=False)
    w = radiance_weights(small_geometry)
    line = next(x for x in summary(rec) if x.startswith("photon level"))
    assert f"{rec.rays.alpha * w.mean():.3g} expected photons" in line
    assert f"brightest {rec.rays.alpha * w.max():.3g}" in line
    assert any("limited by the light" in n for n in rec.notes)


@pytest.mark.parametrize("detectors, expected", [((80, 55), 128), ((40, 28), 128),
                                                 ((30, 20), 64), ((20, 14), None)])
def test_the_default_grid_is_coarser_only_where_thick_rays_would_cut_rims(detectors,
                                                                          expected):
    from shadowcarve.pipeline import RIM_CUT_RATIO, SPARSE_RESOLUTION, auto_resolution
    from shadowcarve.voxels import default_volume, ray_spacing
    g = TwoWallSetup(detector_grid=detectors).geometry()
    n, note = auto_resolution(g)
    lo, hi = default_volume(g)
    side = float(np.max(hi - lo))
    mid = 0.25 * ray_spacing(g)[1]        # thick rays' radius mid-way: half of half a spacing
    if side / 128 >= RIM_CUT_RATIO * mid:
        assert (n, note) == (128, None)
    else:                                 # the voxel of the chosen grid is that radius
        assert n == min(SPARSE_RESOLUTION, int(side / mid)) and "resolution" in note
    if expected is not None:
        assert n == expected


def _sparse_stack(folder, scene, lasers, detectors, photons, seed):
    """The path of a per-spot stack of a data_synth scene, dark 0.002."""
    g = TwoWallSetup(laser_grid=lasers, detector_grid=detectors).geometry()
    mesh = place_in_volume(make_scene(scene), g.volume_min, g.volume_max)
    path = str(folder / f"{scene}.npz")
    synthesize(mesh, g, path, photons=photons, dark=0.002, seed=seed, progress=False)
    return path


def test_the_plain_command_on_a_sparse_grid_uses_and_names_the_coarser_grid(tmp_path):
    from shadowcarve.pipeline import reconstruct
    path = _sparse_stack(tmp_path, "torus", (6, 4), (30, 20), photons=300.0, seed=3)
    with read_stack(path) as stack:
        rec = reconstruct(stack, method="carve", progress=False)
        given = reconstruct(stack, method="carve", resolution=128, progress=False)
        thin = reconstruct(stack, method="carve", footprint=None, progress=False)
    assert max(rec.grid.shape) == 64 and rec.notes[0].startswith("resolution 64, not 128")
    assert max(given.grid.shape) == 128 and not any("not 128" in n for n in given.notes)
    assert max(thin.grid.shape) == 128                 # thin rays: no rims to cut


def test_a_chosen_grid_that_leaves_nothing_falls_back_to_the_default(tmp_path):
    # 4 x 3 spots and 24 x 16 detectors: on 64^3 every fragment explains too few shadows
    from shadowcarve.pipeline import reconstruct
    path = _sparse_stack(tmp_path, "mannequin", (4, 3), (24, 16), photons=1000.0, seed=0)
    with read_stack(path) as stack:
        coarse = reconstruct(stack, method="carve", resolution=64, progress=False)
        rec = reconstruct(stack, method="carve", progress=False)
        fine = reconstruct(stack, method="carve", resolution=128, progress=False)
        hopeless = reconstruct(stack, method="carve", min_evidence=1e9, progress=False)
    assert coarse.mesh is None                         # the chosen grid alone: nothing
    assert max(rec.grid.shape) == 128 and rec.notes[0].startswith("resolution 128")
    np.testing.assert_array_equal(rec.occupied, fine.occupied)
    assert not any("a coarser grid did better" in n for n in rec.notes)
    # no ray shadowed: not the grid's fault, so not run again on the finer grid
    assert hopeless.mesh is None and max(hopeless.grid.shape) == 64
    assert hopeless.empty[0] is None and "shadowed ray" in hopeless.empty[1]


def test_the_torus_on_a_sparse_grid_keeps_its_ring(tmp_path):
    # a newcomer's first try: synth --scene torus --detector-grid 30 20, then carve. The
    # lit cones that cover the sparse rays' gaps cut the ring's rims; the voxels only the
    # rims carved come back in the surface's notches
    import trimesh
    from shadowcarve.cli import main
    from shadowcarve.metrics import volume_metrics
    path = tmp_path / "torus.h5"
    assert main(["synth", "--scene", "torus", "--detector-grid", "30", "20", "-o",
                 str(path), "-q"]) == 0
    gt = trimesh.load(str(tmp_path / "torus.gt.ply"))
    with read_stack(str(path)) as stack:
        rec = reconstruct(stack, progress=False)
    assert rec.settings["rim_voxels_restored"] > 0
    truth = grid_occupancy(gt, rec.grid)
    assert volume_metrics(rec.occupied, truth)["recall"] >= 0.95


def test_an_empty_result_says_why_for_intensity_only_with_every_spot_on(
        small_geometry, sphere_visibility, stack_from_visibility):
    """All 12 spots on at once, intensity only: gating decides few rays and no shadowed
    one (the summed light of a detector point cannot say which segment is dark); with
    time of flight the same stack carves the sphere."""
    from data_synth import grouped_patterns
    from shadowcarve.pipeline import empty_cause
    g = small_geometry
    stack = stack_from_visibility(g, sphere_visibility, grouped_patterns(g.n_spots, 1),
                                  alpha=400.0, dark=0.002, seed=1)
    rec = reconstruct(stack, "carve", resolution=32, tof=False, mesh=False, progress=False)
    counts = rec.rays.counts
    assert not rec.occupied.any() and counts["shadowed"] == 0
    assert counts["unknown"] > counts["lit"]
    param, text, bad_input = empty_cause(rec, g)
    assert param is None and not bad_input
    assert f"({counts['lit']} lit, {counts['unknown']} unknown)" in text
    assert "intensity only" in text and "time of flight" in text
    tof = reconstruct(stack, "carve", resolution=32, mesh=False, progress=False)
    assert tof.occupied.any() and tof.rays.counts["shadowed"] > 0


@pytest.fixture(scope="module")
def low_light_stacks(tmp_path_factory, sphere_mesh):
    """The sphere on 40 x 28 detectors (a grid that gets 128 voxels a side), 4 x 3 spots,
    at 2 and at 30 photons per unoccluded ray."""
    g = TwoWallSetup(laser_grid=(4, 3), detector_grid=(40, 28)).geometry()
    folder, paths = tmp_path_factory.mktemp("lowlight"), {}
    for photons in (2.0, 30.0):
        paths[photons] = folder / f"p{photons:g}.npz"
        synthesize(sphere_mesh, g, str(paths[photons]), photons=photons, dark=0.002,
                   seed=5, progress=False)
    return paths


def test_below_ten_photons_the_fitting_methods_grid_coarser(low_light_stacks):
    """The likelihood methods get 64 voxels a side, not 128, below LOW_LIGHT_PHOTONS per
    ray when no resolution is given (a note says why); carving keeps 128, and so does
    a stack at 30 photons."""
    from shadowcarve.pipeline import (DEFAULT_RESOLUTION, LOW_LIGHT_PHOTONS,
                                      LOW_LIGHT_RESOLUTION, METHODS, _low_light_resolution,
                                      auto_resolution)
    dim, bright = (read_stack(low_light_stacks[p]) for p in (2.0, 30.0))
    assert auto_resolution(dim.geometry) == (DEFAULT_RESOLUTION, None)
    assert LOW_LIGHT_PHOTONS == 10.0 and LOW_LIGHT_RESOLUTION == 64
    n, note = _low_light_resolution(dim, METHODS["auto"], DEFAULT_RESOLUTION, True, {})
    assert n == 64 and "about 2 photons per unoccluded ray" in note
    assert _low_light_resolution(dim, METHODS["likelihood"], 128, True, {})[0] == 64
    assert _low_light_resolution(dim, METHODS["carve"], 128, True, {}) is None
    assert _low_light_resolution(dim, METHODS["auto"], 128, False, {}) is None
    assert _low_light_resolution(dim, METHODS["auto"], 128, True, {"alpha": 3.0}) is None
    assert _low_light_resolution(bright, METHODS["auto"], 128, True, {}) is None
    rec = reconstruct(dim, mesh=False)
    assert rec.grid.shape == (64, 64, 64) and any(x.startswith("resolution 64, not 128")
                                                  for x in rec.notes)
    assert "likelihood" in rec.settings["method"]         # the fit ran on that grid


def test_a_response_the_stack_does_not_give_shows_in_the_fits_deviance(tmp_path, small_geometry,
                                                                       sphere_mesh):
    """All spots on, 300 photons: rendered with the Gaussian the stack states, the fit
    leaves about the deviance Poisson counts would (ratio within 10 % of 1) and no note;
    rendered with a SPAD response whose 300 ps tail holds 30 % of the photons, which the
    stack does not hold, it leaves more than DEVIANCE_RATIO_NOTE times that and says so."""
    from data_synth import grouped_patterns
    from shadowcarve.pipeline import DEVIANCE_RATIO_NOTE
    from shadowcarve.response import Response
    ratios = {}
    for name, response in (("gaussian", None),
                           ("tail", Response.spad(128e-12, 8e-12, 0.3, 3e-10))):
        path = tmp_path / f"{name}.npz"
        synthesize(sphere_mesh, small_geometry, str(path), photons=300.0, dark=0.002, seed=1,
                   patterns=grouped_patterns(small_geometry.n_spots, 1), response=response,
                   record_response=False, progress=False)
        with read_stack(path) as stack:
            rec = reconstruct(stack, resolution=32, progress=False)
        ratios[name] = (rec.settings["deviance_ratio"],
                        any("Poisson deviance that counts it explained" in n for n in rec.notes))
    assert abs(ratios["gaussian"][0] - 1.0) < 0.1 and not ratios["gaussian"][1]
    assert ratios["tail"][0] > DEVIANCE_RATIO_NOTE and ratios["tail"][1]
