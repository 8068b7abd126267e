"""How the cost of each stage grows with the work: voxels, rays, time bins.

  voxels   resolution N = 32 .. 256 at fixed rays (every segment of the paper setup,
           10 x 6 spots x 80 x 55 detectors, decided from the true visibility of the
           mannequin). Timed separately: the carving traversal kernel alone (the numba
           DDA, outputs preallocated), ``count_ray_evidence`` (the kernel plus its
           per-thread N^3 accumulators and their sum), the whole ``carve`` call (plus the
           N^3 decisions), meshing (cavity fill + marching cubes, N^3), and the
           backprojection's R^T (``ShadowOperator.ray_backproject``). Voxel visits = the
           sum over rays of the voxels each crosses (rays x voxels per ray).
  rays     detector grid 10 x 7 .. 160 x 110 (60 spots: 4,200 .. 1,056,000 rays) at 128^3:
           the same kernels, and gating (``gate_stack``) of a per-spot stack up to
           80 x 55 detectors.
  bins     bin width 64 .. 4 ps (112 .. 1,792 bins) at a fixed 128 ps IRF: gating and
           backprojection of per-spot stacks of 40 x 28 detectors.

Times are the best of 3 (5 for the traversal kernel, 2 for stacks), measured serially;
peak memory is what NumPy and Python allocate in the call (tracemalloc), measured in a
separate run. Exponents are
least-squares slopes of log(time) against log(work) (numpy.polyfit).

Usage (or through benchmarks/run.py): python benchmarks/bench_scaling.py [--quick]
"""

import os
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common as C  # noqa: E402


def sizes(quick):
    if quick:
        return {"voxels": ((40, 28), (32, 64, 128)), "rays": (64, ((10, 7), (20, 14),
                                                                    (40, 28))),
                "bins": ((10, 7), (32.0, 16.0, 8.0)), "gating_max_detectors": 300,
                "repeats": 2}
    return {"voxels": ((80, 55), (32, 48, 64, 96, 128, 192, 256)),
            "rays": (128, ((10, 7), (20, 14), (40, 28), (80, 55), (160, 110))),
            "bins": ((80, 55), (64.0, 32.0, 16.0, 8.0, 4.0)), "gating_max_detectors": 4400,
            "repeats": 3}


def _geometry(detector_grid, scene):
    from data_synth import TwoWallSetup, segment_visibility
    g = TwoWallSetup(laser_grid=(10, 6), detector_grid=tuple(detector_grid)).geometry()
    mesh = C.scene_mesh(scene, g)
    return g, mesh, segment_visibility(mesh, g.laser_points, g.detector_points)


def _visits(starts, ends, grid):
    """Total number of voxels crossed by the segments (count-only DDA pass)."""
    from shadowcarve._kernels import segment_lists
    nx, ny, nz = grid.shape
    counts = np.zeros(len(starts) + 1, np.int64)
    e_i, e_f = np.empty(0, np.int64), np.empty(0)
    segment_lists(np.ascontiguousarray(starts), np.ascontiguousarray(ends),
                  np.asarray(grid.origin, float), grid.voxel_size, nx, ny, nz, True, counts,
                  e_i, e_f, e_f)
    return int(counts.sum())


def _carving_costs(geometry, visibility, grid, repeats=3):
    """Times (s) and peaks (MiB) of the carving and R^T stages for one grid."""
    from shadowcarve._kernels import count_thin, n_chunks
    from shadowcarve.carving import carve, count_ray_evidence
    from shadowcarve.operator import shadow_operator
    from shadowcarve.voxels import rays_in_box
    from shadowcarve.gating import ShadowRays
    from shadowcarve.mesh import volume_mesh
    rays = ShadowRays.from_visibility(geometry, visibility)
    ll, ss = np.nonzero(rays.state != 0)
    a, b = rays.laser_points[ll], rays.detector_points[ss]
    ins = rays_in_box(a, b, grid.origin, grid.upper)
    a, b = np.ascontiguousarray(a[ins]), np.ascontiguousarray(b[ins])
    lit = (rays.state[ll, ss][ins] > 0).astype(np.float32)
    nx, ny, nz = grid.shape
    chunks = n_chunks(len(a))
    lit_out = np.zeros((chunks, grid.n_voxels), np.float32)
    shadow_out = np.zeros((chunks, grid.n_voxels), np.uint32)
    origin = np.asarray(grid.origin, float)

    def traverse():
        count_thin(a, b, lit, origin, grid.voxel_size, nx, ny, nz, 0.5 * grid.voxel_size,
                   lit_out, shadow_out)
    t_trav = np.inf
    for _ in range(repeats + 2):         # cheap, and the quantity the exponent is about
        lit_out[:] = 0
        shadow_out[:] = 0
        t_trav = min(t_trav, C.best_time(traverse, 1)[0])
    del lit_out, shadow_out
    t_count, _ = C.best_time(lambda: count_ray_evidence(a, b, lit, grid), repeats)
    t_carve, carving = C.best_time(lambda: carve(rays, grid, mode="exact", footprint=None),
                                 repeats)
    t_mesh, _ = C.best_time(lambda: volume_mesh(carving.solid(), grid.origin,
                                                grid.voxel_size), max(repeats - 1, 1))
    op = shadow_operator(geometry, np.eye(geometry.n_spots), grid, 1, 0.0, 1.0, 1.0,
                         tof=False)
    values = np.ones(len(op.taus))
    t_rt, _ = C.best_time(lambda: op.ray_backproject(values), repeats)
    return {"rays": int(len(a)), "visits": _visits(a, b, grid),
            "traverse_s": t_trav, "count_s": t_count, "carve_s": t_carve, "mesh_s": t_mesh,
            "bp_RT_s": t_rt,
            "carve_peak_mib": C.peak_traced(lambda: carve(rays, grid, mode="exact",
                                                                      footprint=None)),
            "bp_RT_peak_mib": C.peak_traced(lambda: op.ray_backproject(values))}


def _stack_costs(geometry, mesh, folder, bin_ps, seed, bp_resolution=64, repeats=2):
    """Gating and backprojection times of a synthesised per-spot stack."""
    from data_synth import synthesize
    from shadowcarve import read_stack
    from shadowcarve.backproject import backproject_stack
    from shadowcarve.gating import gate_stack
    path = os.path.join(folder, "s.npz")
    synthesize(mesh, geometry, path, photons=1000.0, dark=0.002, seed=seed % 2**32,
               bin_width=bin_ps * 1e-12, irf_fwhm=128e-12, progress=False)
    stack = read_stack(path)
    t_gate, _ = C.best_time(lambda: gate_stack(stack), repeats)
    t_bp, _ = C.best_time(lambda: backproject_stack(stack, resolution=bp_resolution),
                          repeats)
    out = {"n_bins": stack.n_bins, "gate_s": t_gate, "bp_s": t_bp,
           "gate_peak_mib": C.peak_traced(lambda: gate_stack(stack)),
           "stack_mib": os.path.getsize(path) / 2**20}
    stack.close()
    os.remove(path)
    return out


def scaling_task(kind, value, detector_grid, resolution, scene, gating, repeats, seed):
    """One point of a scaling curve (see the module docstring). Returns a dict."""
    from shadowcarve.voxels import grid_for_volume
    C.warm_up()
    geometry, mesh, visibility = _geometry(detector_grid, scene)
    grid = grid_for_volume(geometry.volume_min, geometry.volume_max, resolution)
    row = {"kind": kind, "value": value, "resolution": resolution,
           "detectors": f"{detector_grid[0]}x{detector_grid[1]}",
           "segments": int(visibility.size)}
    with tempfile.TemporaryDirectory() as folder:
        if kind in ("voxels", "rays"):
            row.update(_carving_costs(geometry, visibility, grid, repeats))
            row["ns_per_visit"] = 1e9 * row["traverse_s"] / max(row["visits"], 1)
            row["voxels_per_ray"] = row["visits"] / max(row["rays"], 1)
        if kind == "rays" and gating:
            row.update(_stack_costs(geometry, mesh, folder, 8.0, seed,
                                    repeats=min(repeats, 2)))
        if kind == "bins":
            row.update(_stack_costs(geometry, mesh, folder, float(value), seed,
                                    repeats=min(repeats, 2)))
    return C.rounded(row, 5)


def _fits(rows, x, ys):
    return {y: round(C.fit_exponent([r[x] for r in rows if y in r],
                                    [r[y] for r in rows if y in r]), 3) for y in ys}


def run(quick=False, scheduler="sync", out=C.RESULTS, scene="mannequin", progress=False):
    sz = sizes(quick)
    vgrid, resolutions = sz["voxels"]
    rres, dgrids = sz["rays"]
    bgrid, widths = sz["bins"]
    rep = sz["repeats"]
    tasks = ([dict(kind="voxels", value=n, detector_grid=vgrid, resolution=n, scene=scene,
                   gating=False, repeats=rep) for n in resolutions]
             + [dict(kind="rays", value=f"{d[0]}x{d[1]}", detector_grid=d, resolution=rres,
                     scene=scene, gating=d[0] * d[1] <= sz["gating_max_detectors"],
                     repeats=rep) for d in dgrids]
             + [dict(kind="bins", value=w, detector_grid=bgrid, resolution=64, scene=scene,
                     gating=True, repeats=rep) for w in widths])
    rows = C.sweep(scaling_task, tasks, scheduler=scheduler, progress=progress)
    vox = [r for r in rows if r["kind"] == "voxels"]
    ray = [r for r in rows if r["kind"] == "rays"]
    bins = [r for r in rows if r["kind"] == "bins"]
    stages = ["traverse_s", "count_s", "carve_s", "mesh_s", "bp_RT_s"]
    print(f"\n-- against voxels: resolution N at fixed rays ({vgrid[0]}x{vgrid[1]} "
          f"detectors, 60 spots) --")
    C.table(vox, ["resolution", "rays", "visits", "voxels_per_ray", "traverse_s",
                  "ns_per_visit", "count_s", "carve_s", "mesh_s", "bp_RT_s",
                  "carve_peak_mib", "bp_RT_peak_mib"])
    fits = {"voxels_vs_N": _fits(vox, "resolution", ["visits"] + stages
                                 + ["carve_peak_mib", "bp_RT_peak_mib"]),
            "voxels_vs_visits": _fits(vox, "visits", ["traverse_s", "count_s", "carve_s",
                                                      "bp_RT_s"])}
    print(f"\n-- against rays: detector grid at fixed {rres}^3 --")
    C.table(ray, ["detectors", "rays", "visits", "voxels_per_ray", "traverse_s",
                  "ns_per_visit", "count_s", "carve_s", "bp_RT_s", "carve_peak_mib",
                  "gate_s", "gate_peak_mib", "stack_mib"])
    fits["rays_vs_rays"] = _fits(ray, "rays", ["visits", "traverse_s", "count_s", "carve_s",
                                               "bp_RT_s", "carve_peak_mib", "gate_s",
                                               "bp_s"])
    print(f"\n-- against time bins: bin width at a fixed 128 ps IRF ({bgrid[0]}x{bgrid[1]} "
          f"detectors, per-spot stacks; backprojection at 64^3) --")
    C.table(bins, ["value", "n_bins", "gate_s", "bp_s", "gate_peak_mib", "stack_mib"])
    fits["bins_vs_bins"] = _fits(bins, "n_bins", ["gate_s", "bp_s", "gate_peak_mib"])
    print("\n-- fitted exponents: time ~ work^p (log-log least squares) --")
    frows = [{"against": k, "quantity": q, "exponent": v} for k, d in fits.items()
             for q, v in d.items()]
    C.table(frows, ["against", "quantity", "exponent"])
    print("\nCarving cost per ray grows with the voxels it crosses (traverse_s against N "
          "~ N^1, as the visits), not with all voxels (N^3); the N^3 parts are the "
          "accumulators and decisions in count_s/carve_s and marching cubes in mesh_s.")
    return {"rows": rows, "exponents": fits,
            "columns": {"traverse_s": "numba DDA carving kernel alone, outputs "
                                      "preallocated",
                        "count_s": "count_ray_evidence: kernel + per-thread N^3 "
                                   "accumulators and their sum",
                        "carve_s": "carve(): rays_in_box + count_ray_evidence + N^3 "
                                   "decisions", "mesh_s": "solid() + marching cubes",
                        "bp_RT_s": "backprojection R^T (ray_backproject) of one value "
                                   "per ray", "visits": "sum over rays of voxels crossed",
                        "gate_s": "gate_stack of a per-spot Poisson stack",
                        "bp_s": "backproject_stack at 64^3",
                        "*_peak_mib": "tracemalloc peak of the call"}}


#: detector grids of :func:`run_spad` (a SPAD array's 256 x 256 last) and of its quick run
SPAD_GRIDS = ((40, 28), (80, 55), (256, 256))
QUICK_SPAD_GRIDS = ((20, 14), (40, 28))


def spad_estimate(geometry, n_bins, resolution=128):
    """Bytes the plain carve of a per-spot stack holds at once, estimated before it is
    synthesised, beside the interpreter and its libraries (about 300 MiB): one
    measurement's read block (uint16, and its gates' bookkeeping), the per-segment arrays
    of calibration, gating and carving (arrival fits, evidence, decisions, segment ends:
    about 280 bytes a segment, as measured at 256 x 256) and the grid's accumulators and
    volumes (about 48 bytes a voxel)."""
    S, L = geometry.n_detectors, geometry.n_spots
    return int(S * n_bins * 2 * 2 + L * S * 280 + 48 * resolution ** 3)


def spad_task(detectors, photons, folder, seed=3):
    """One row of :func:`run_spad`: synthesise a per-spot stack of the figure scene,
    then the plain command in a child process (wall time and peak resident memory)."""
    from data_synth import TwoWallSetup, load_scene, place_in_volume, synthesize
    from data_synth.render import time_window
    from shadowcarve import path_times
    from shadowcarve.io import DEFAULT_COMPRESSION
    from shadowcarve.memory import available_bytes, format_bytes
    g = TwoWallSetup(detector_grid=tuple(detectors)).geometry()
    _, n_bins = time_window(path_times(g), 8e-12, 128e-12)   # synthesize's defaults
    estimate = spad_estimate(g, n_bins)
    stack_bytes = g.n_spots * g.n_detectors * n_bins * 2
    print(f"  {detectors[0]} x {detectors[1]}: {g.n_spots * g.n_detectors:,} rays, stack "
          f"{format_bytes(stack_bytes)} (uint16), carve estimated to hold "
          f"{format_bytes(estimate)}; available {format_bytes(available_bytes())}",
          flush=True)
    if estimate > 0.8 * available_bytes():
        return {"detectors": f"{detectors[0]}x{detectors[1]}", "skipped": "memory"}
    gt = place_in_volume(load_scene("figure"), g.volume_min, g.volume_max)
    path = os.path.join(folder, f"s{detectors[0]}x{detectors[1]}.h5")
    t = time.perf_counter()
    synthesize(gt, g, path, photons=photons, dark=0.002, seed=seed, progress=False,
               compression=DEFAULT_COMPRESSION)      # as `shadowcarve synth` writes it
    synth_s = time.perf_counter() - t
    file_bytes = os.path.getsize(path)
    wall, peak, out = C.run_cli_measured(["carve", path, "--out", path[:-3] + ".ply",
                                          "--quiet"])
    os.remove(path)
    rays = g.n_spots * g.n_detectors
    line = [x for x in out.splitlines() if x.startswith("time:")][-1]
    stages = {k: float(v) for k, v in
              (part.strip().rsplit(" ", 2)[:2] for part in line[5:].split(","))}
    work = sum(stages.values())
    return {"detectors": f"{detectors[0]}x{detectors[1]}", "rays": rays,
            "stack_mib": round(stack_bytes / 2**20, 1),
            "file_mib": round(file_bytes / 2**20, 1),
            "estimate_mib": round(estimate / 2**20, 1), "synth_s": round(synth_s, 1),
            "wall_s": round(wall, 2), "command_s": round(work, 2),
            "peak_mib": round(peak, 1), "us_per_ray": round(1e6 * work / rays, 2),
            **{f"{k}_s": v for k, v in stages.items()}}


def run_spad(quick=False, scheduler="sync", out=C.RESULTS, scene=None, progress=False):
    """The section ``--only spad``: the plain command (``shadowcarve carve STACK --out
    MESH``, in a child process) on per-spot stacks of 60 spots, 300 photons, from the
    paper's 80 x 55 detectors to a SPAD array's 256 x 256 (3.9 million rays, 6.6 GiB of
    counts; the file as ``shadowcarve synth`` writes it, HDF5 with the default codec):
    memory estimated before each stack is made (:func:`spad_estimate`), wall
    time (interpreter start included) and peak resident memory measured, and the
    exponent of time against rays."""
    grids = QUICK_SPAD_GRIDS if quick else SPAD_GRIDS
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        for d in grids:
            rows.append(spad_task(d, 300.0, folder))
    done = [r for r in rows if "skipped" not in r]
    print("\nthe plain command on per-spot stacks, 60 spots, 300 photons (a child process: "
          "wall_s with its start and imports, command_s the stages it reports; peak = "
          "resident memory, interpreter and file pages read included):")
    C.table(rows, ["detectors", "rays", "stack_mib", "file_mib", "estimate_mib", "synth_s",
                   "wall_s",
                   "command_s", "load_s", "calibration_s", "gating_s", "carving_s",
                   "cleanup_s", "mesh_s", "peak_mib", "us_per_ray"])
    fits = _fits(done, "rays", ["command_s", "calibration_s", "gating_s", "carving_s",
                                "peak_mib"]) if len(done) > 1 else {}
    print(f"exponents against rays (log-log least squares): {fits}")
    return {"description": run_spad.__doc__, "rows": rows, "exponents": fits}


def main():
    """Run this section alone (the options of benchmarks/run.py, the same files)."""
    C.section_main("scaling", run, "bench_scaling.py")


if __name__ == "__main__":
    main()
