"""What each "skip what the scene does not need" measure saves: on against off.

Each measure is timed with the skip (the library as it is) and without it (an
alternative path that does the skipped work, built in this script from the library's
public pieces or a reference implementation; the library is not changed), and the two
results are compared:

  rays missing the volume     on: rays_in_box rejects them before the DDA; off: every
                              ray goes to the kernel (whose own slab test rejects it).
                              In backprojection: the operator drops them, so their
                              matched filters are never computed; off: it holds them.
  traversal clipped to volume on: rays are traversed only inside the reconstruction box;
                              off: the whole space between the walls is carved at the
                              same voxel size and cropped to the box.
  bins outside every gate     on: gating reads only the union of a measurement's gates;
                              off: it reads every bin (gating._read_range patched to the
                              whole window). On the synthesizer's tight window and on a
                              capture with a 3x longer window (dark counts before and
                              after the pulses, like a TCSPC window longer than the
                              arrivals).
  spots that are off          on: the shadow operator holds the rays of the spots on in
                              each measurement; off: every spot in every measurement,
                              the off ones with zero weight (same A and A^T).
  unknown rays                on: never traversed; off: traversed too (into a scratch
                              grid; the decided rays' result cannot change).
  space no ray sees           on: the DDA visits only the voxels each ray crosses; off:
                              every voxel is tested against every ray (the per-voxel
                              formulation, numba, parallel), on a small grid.
  memory-mapped stack         on: read_stack memory-maps the file and gating reads one
                              measurement at a time; off: read_stack(mmap=False) loads it.
                              Peak resident memory of a child process (VmHWM).

Usage (or through benchmarks/run.py): python benchmarks/bench_skips.py [--quick]
"""

import dataclasses
import json
import os
import subprocess
import sys
import tempfile
from unittest import mock

import numba
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common as C  # noqa: E402


# ---------------------------------------------------------------------------------------
# the per-voxel reference ("off" for the DDA): every voxel against every ray

@numba.njit(parallel=True, cache=False)
def _dense_counts(starts, ends, lit, origin, h, nx, ny, nz, r_lit, lit_out, shadow_out):
    """For each voxel, each segment: does it meet the half-open cube over a positive
    length (slab test), and (lit rays) pass within r_lit of the centre."""
    n_vox = nx * ny * nz
    for v in numba.prange(n_vox):
        i = v // (ny * nz)
        j = (v // nz) % ny
        k = v % nz
        lo0, lo1, lo2 = origin[0] + i * h, origin[1] + j * h, origin[2] + k * h
        c0, c1, c2 = lo0 + 0.5 * h, lo1 + 0.5 * h, lo2 + 0.5 * h
        acc_lit = 0.0
        acc_sh = 0
        for r in range(starts.shape[0]):
            ta, tb = 0.0, 1.0
            p = (starts[r, 0], starts[r, 1], starts[r, 2])
            d = (ends[r, 0] - p[0], ends[r, 1] - p[1], ends[r, 2] - p[2])
            lo = (lo0, lo1, lo2)
            for a in range(3):
                if d[a] == 0.0:
                    if p[a] < lo[a] or p[a] >= lo[a] + h:
                        ta, tb = 1.0, 0.0
                else:
                    t1 = (lo[a] - p[a]) / d[a]
                    t2 = (lo[a] + h - p[a]) / d[a]
                    if t1 > t2:
                        t1, t2 = t2, t1
                    ta = max(ta, t1)
                    tb = min(tb, t2)
            dd = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
            if (tb - ta) * np.sqrt(dd) <= 1e-9 * h:
                continue
            if lit[r] > 0.0:
                t = ((c0 - p[0]) * d[0] + (c1 - p[1]) * d[1] + (c2 - p[2]) * d[2]) / dd
                t = min(max(t, 0.0), 1.0)
                e0 = p[0] + t * d[0] - c0
                e1 = p[1] + t * d[1] - c1
                e2 = p[2] + t * d[2] - c2
                if e0 * e0 + e1 * e1 + e2 * e2 <= r_lit * r_lit:
                    acc_lit += lit[r]
            else:
                acc_sh += 1
        lit_out[v] = acc_lit
        shadow_out[v] = acc_sh


# ---------------------------------------------------------------------------------------

def _setup(detector_grid, scene):
    from data_synth import TwoWallSetup, segment_visibility
    g = TwoWallSetup(laser_grid=(10, 6), detector_grid=tuple(detector_grid)).geometry()
    mesh = C.scene_mesh(scene, g)
    return g, mesh, segment_visibility(mesh, g.laser_points, g.detector_points)


def _decided(rays):
    ll, ss = np.nonzero(rays.state != 0)
    lit = (rays.state[ll, ss] > 0).astype(np.float32)
    return (np.ascontiguousarray(rays.laser_points[ll]),
            np.ascontiguousarray(rays.detector_points[ss]), lit)


def skip_missing(detector_grid, scene, resolution, repeats, seed):
    from shadowcarve.carving import count_ray_evidence
    from shadowcarve.voxels import rays_in_box
    from shadowcarve.gating import ShadowRays
    from shadowcarve.voxels import grid_for_volume
    g, _, vis = _setup(detector_grid, scene)
    a, b, lit = _decided(ShadowRays.from_visibility(g, vis))
    rows = []
    tight = grid_for_volume([-0.2, -0.1, -0.35], [0.2, 0.1, 0.35], resolution)
    for label, grid in (("the 0.8 m volume", grid_for_volume(g.volume_min, g.volume_max,
                                                              resolution)),
                        ("a tight box around the object", tight)):
        def on():
            ins = rays_in_box(a, b, grid.origin, grid.upper)
            return ins, count_ray_evidence(a[ins], b[ins], lit[ins], grid)
        t_on, (ins, r_on) = C.best_time(on, repeats)
        t_off, r_off = C.best_time(lambda: count_ray_evidence(a, b, lit, grid), repeats)
        same = all(np.array_equal(x, y) for x, y in zip(r_on, r_off))
        rows.append({"measure": f"rays missing the volume ({label})",
                     "stage": "carving", "on_s": t_on, "off_s": t_off,
                     "work_on": f"{int(ins.sum())} rays", "work_off": f"{len(ins)} rays",
                     "same_result": same,
                     "note": "the kernel's own slab test rejects a missing ray as "
                             "cheaply: the pre-filter saves no time"})
    return rows


def skip_clipping(detector_grid, scene, resolution, repeats, seed):
    from shadowcarve.carve import carve
    from shadowcarve.gating import ShadowRays
    from shadowcarve.voxels import Grid, grid_for_volume
    g, _, vis = _setup(detector_grid, scene)
    rays = ShadowRays.from_visibility(g, vis)
    grid = grid_for_volume(g.volume_min, g.volume_max, resolution)
    h = grid.voxel_size
    pts = np.vstack([g.laser_points, g.detector_points])
    below = np.ceil((grid.origin - pts.min(axis=0)) / h - 1e-9).astype(int)
    above = np.ceil((pts.max(axis=0) - grid.upper) / h - 1e-9).astype(int)
    below, above = np.maximum(below, 0), np.maximum(above, 0)
    big = Grid(origin=grid.origin - below * h, voxel_size=h,
               shape=tuple(np.array(grid.shape) + below + above))
    t_on, r_on = C.best_time(lambda: carve(rays, grid, mode="exact", footprint=None),
                             repeats)
    t_off, r_off = C.best_time(lambda: carve(rays, big, mode="exact", footprint=None),
                               repeats)
    crop = tuple(slice(lo, lo + n) for lo, n in zip(below, grid.shape))
    diff = int(np.count_nonzero(r_on.occupied != r_off.occupied[crop]))
    diff += int(np.count_nonzero(r_on.shadow != r_off.shadow[crop]))
    return [{"measure": "traversal clipped to the volume", "stage": "carving",
             "on_s": t_on, "off_s": t_off, "work_on": f"{grid.n_voxels} voxels",
             "work_off": f"{big.n_voxels} voxels (wall to wall)",
             "same_result": diff == 0,
             "note": f"{diff} voxels differ in the box" if diff else
                     "occupied and shadow counts identical in the box"}]


def _long_window(path, out, pad_factor, dark, seed):
    """The stack at ``path`` with ``pad_factor`` times its bins of dark counts added before
    and after (Poisson, placed as a Poisson total spread uniformly), written to ``out``."""
    from shadowcarve import read_stack
    from shadowcarve.io import StackWriter
    st = read_stack(path)
    S, T = st.n_detectors, st.n_bins
    pad = pad_factor * T
    rng = np.random.default_rng(seed)
    with StackWriter(out, st.geometry, st.patterns, T + 2 * pad, st.bin_width,
                     st.t0 - pad * st.bin_width, st.irf_fwhm, st.transients.dtype) as w:
        for k in range(st.n_measurements):
            block = np.zeros((S, T + 2 * pad), st.transients.dtype)
            block[:, pad:pad + T] = st.measurement(k)
            for lo in (0, pad + T):
                n = rng.poisson(dark * S * pad)
                flat = rng.integers(0, S * pad, n)
                np.add.at(block, (flat // pad, lo + flat % pad), 1)
            w.write(block)
    st.close()
    return out


def skip_bins(folder, per_spot, repeats, seed):
    from shadowcarve import read_stack
    from shadowcarve.gating import _read_range, gate_stack, irf_sigma
    from shadowcarve.geometry import path_times
    rows = []
    long = _long_window(per_spot, os.path.join(folder, "long.npz"), 1, 0.002, seed % 2**32)
    whole = lambda taus, sigma, g, t0, bw, n: (0, n)  # noqa: E731
    for label, path in (("synthesizer's tight window", per_spot),
                        ("3x longer window", long)):
        stack = read_stack(path)
        times = path_times(stack.geometry)
        sigma = irf_sigma(stack.irf_fwhm)
        read = sum(np.subtract(*_read_range(times[stack.spots_on(k)], sigma, 3.0, stack.t0,
                                            stack.bin_width, stack.n_bins)[::-1])
                   for k in range(stack.n_measurements))
        total = stack.n_measurements * stack.n_bins
        t_on, r_on = C.best_time(lambda: gate_stack(stack), repeats)
        with mock.patch("shadowcarve.gating._read_range", whole):
            t_off, r_off = C.best_time(lambda: gate_stack(stack), repeats)
        diff = int(np.count_nonzero(r_on.state != r_off.state))
        rows.append({"measure": f"bins outside every gate ({label})", "stage": "gating",
                     "on_s": t_on, "off_s": t_off,
                     "work_on": f"{100 * read / total:.1f}% of {stack.n_bins} bins",
                     "work_off": f"100% of {stack.n_bins} bins", "same_result": diff == 0,
                     "note": (f"{diff} of {r_on.state.size} ray decisions differ (the dark "
                              f"level is estimated from more bins)") if diff else
                             "identical ray decisions"})
        stack.close()
    return rows


def skip_missing_operator(folder, multiplexed, resolution, repeats, seed):
    """Rays missing the volume in backprojection: the operator drops them (on) or holds
    them all (off: rays_in_box patched to keep every ray), A^T y on a tight box."""
    from unittest import mock

    from shadowcarve import read_stack
    from shadowcarve.operator import shadow_operator
    from shadowcarve.voxels import grid_for_volume
    stack = read_stack(multiplexed)
    g = stack.geometry
    grid = grid_for_volume([-0.2, -0.1, -0.35], [0.2, 0.1, 0.35], resolution)
    args = (g, stack.patterns, grid, stack.n_bins, stack.t0, stack.bin_width,
            stack.irf_fwhm)
    op_on = shadow_operator(*args)
    with mock.patch("shadowcarve.operator.rays_in_box",
                    lambda starts, ends, lo, hi: np.ones(len(starts), bool)):
        op_off = shadow_operator(*args)
    y = np.stack([stack.measurement(k).astype(np.float64)
                  for k in range(stack.n_measurements)])
    t_on, r_on = C.best_time(lambda: op_on.adjoint(y), repeats)
    t_off, r_off = C.best_time(lambda: op_off.adjoint(y), repeats)
    err = float(np.max(np.abs(r_on - r_off)) / max(np.max(np.abs(r_on)), 1e-300))
    stack.close()
    return [{"measure": "rays missing the volume, A^T y (a tight box)",
             "stage": "backprojection", "on_s": t_on, "off_s": t_off,
             "work_on": f"{len(op_on.taus)} rays", "work_off": f"{len(op_off.taus)} rays",
             "same_result": err < 1e-12,
             "note": f"K = {stack.n_measurements}; the matched filters of missing rays are "
                     f"not computed; max relative difference {err:.1e}"}]


def skip_spots(folder, multiplexed, resolution, repeats, seed):
    from shadowcarve import read_stack
    from shadowcarve.operator import shadow_operator
    from shadowcarve.voxels import grid_for_volume
    stack = read_stack(multiplexed)
    g = stack.geometry
    grid = grid_for_volume(g.volume_min, g.volume_max, resolution)
    args = (grid, stack.n_bins, stack.t0, stack.bin_width, stack.irf_fwhm)
    op_on = shadow_operator(g, stack.patterns, *args)
    op_all = shadow_operator(g, np.ones_like(stack.patterns), *args)
    on_pattern = stack.patterns[op_all.ray_k, op_all.ray_l] > 0
    op_off = dataclasses.replace(op_all, weights=np.where(on_pattern, op_all.weights, 0.0))
    y = np.stack([stack.measurement(k).astype(np.float64)
                  for k in range(stack.n_measurements)])
    x = np.random.default_rng(seed % 2**32).random(grid.n_voxels)
    rows = []
    for label, fn in (("A^T y (backprojection)", lambda op: op.adjoint(y)),
                      ("A x (forward, in the solvers)", lambda op: op.forward(x))):
        t_on, r_on = C.best_time(lambda: fn(op_on), repeats)
        t_off, r_off = C.best_time(lambda: fn(op_off), repeats)
        err = float(np.max(np.abs(r_on - r_off)) / max(np.max(np.abs(r_on)), 1e-300))
        rows.append({"measure": f"spots that are off, {label}", "stage": "backprojection",
                     "on_s": t_on, "off_s": t_off, "work_on": f"{len(op_on.taus)} rays",
                     "work_off": f"{len(op_off.taus)} rays", "same_result": err < 1e-12,
                     "note": f"K = {stack.n_measurements}; max relative difference "
                             f"{err:.1e}" + ("; R^T skips zero-valued rays in both"
                                             if "A^T" in label else "")})
    stack.close()
    return rows


def skip_unknown(folder, multiplexed, resolution, repeats, seed):
    from shadowcarve import read_stack
    from shadowcarve.carve import carve, count_ray_evidence
    from shadowcarve.gating import gate_stack
    from shadowcarve.voxels import grid_for_volume
    stack = read_stack(multiplexed)
    g = stack.geometry
    grid = grid_for_volume(g.volume_min, g.volume_max, resolution)
    rays = gate_stack(stack, tof=False)                 # intensity only: many unknown
    ll, ss = np.nonzero(rays.state == 0)
    ua = np.ascontiguousarray(rays.laser_points[ll])
    ub = np.ascontiguousarray(rays.detector_points[ss])
    zeros = np.zeros(len(ua), np.float32)
    t_on, _ = C.best_time(lambda: carve(rays, grid, mode="robust", footprint=None),
                          repeats)
    t_extra, _ = C.best_time(lambda: count_ray_evidence(ua, ub, zeros, grid), repeats)
    stack.close()
    return [{"measure": "unknown rays never traversed", "stage": "carving",
             "on_s": t_on, "off_s": t_on + t_extra,
             "work_on": f"{int((rays.state != 0).sum())} decided rays",
             "work_off": f"+ {len(ua)} unknown rays", "same_result": True,
             "note": f"K = {stack.n_measurements}, intensity only; off = on + traversing "
                     f"the unknown rays into a scratch grid"}]


def skip_dense(detector_grid, scene, resolution, repeats, seed, ray_step=4):
    from shadowcarve.carve import count_ray_evidence
    from shadowcarve.gating import ShadowRays
    from shadowcarve.voxels import grid_for_volume
    g, _, vis = _setup(detector_grid, scene)
    a, b, lit = _decided(ShadowRays.from_visibility(g, vis))
    a, b, lit = a[::ray_step], b[::ray_step], lit[::ray_step]
    grid = grid_for_volume(g.volume_min, g.volume_max, resolution)
    nx, ny, nz = grid.shape
    lit_d = np.zeros(grid.n_voxels, np.float32)
    sh_d = np.zeros(grid.n_voxels, np.int64)

    def dense():
        _dense_counts(a, b, lit, np.asarray(grid.origin, float), grid.voxel_size, nx, ny,
                      nz, 0.5 * grid.voxel_size, lit_d, sh_d)
    dense()                                              # compile
    t_on, (l_on, s_on) = C.best_time(lambda: count_ray_evidence(a, b, lit, grid), repeats)
    t_off, _ = C.best_time(dense, max(repeats - 1, 1))
    diff = int(np.count_nonzero(l_on.ravel() != lit_d) + np.count_nonzero(
        s_on.ravel() != sh_d))
    return [{"measure": f"space no ray sees (DDA against every voxel x every ray, "
                        f"{resolution}^3)", "stage": "carving",
             "on_s": t_on, "off_s": t_off, "work_on": "voxels crossed",
             "work_off": f"{grid.n_voxels} x {len(a)} pairs", "same_result": diff == 0,
             "note": f"every {ray_step}th decided ray; " +
                     (f"{diff} voxel counts differ" if diff else
                      "identical lit and shadow counts")}]


_CHILD = ("import json, sys, time, hashlib, tracemalloc, numpy as np\n"
          "from shadowcarve import read_stack\n"
          "from shadowcarve.carve import carve_stack\n"
          "trace = sys.argv[3] == '1'\n"
          "if trace:\n"
          "    tracemalloc.start()\n"
          "t = time.perf_counter()\n"
          "st = read_stack(sys.argv[1], mmap=sys.argv[2] == '1')\n"
          "rays, c, _ = carve_stack(st, resolution=128, footprint=None)\n"
          "dt = time.perf_counter() - t\n"
          "peak = tracemalloc.get_traced_memory()[1] / 2**20 if trace else 0.0\n"
          "hwm = open('/proc/self/status').read().split('VmHWM:')[1].split()[0]\n"
          "print(json.dumps({'s': dt, 'hwm_mib': int(hwm) / 1024, 'traced_mib': peak, "
          "'hash': hashlib.sha1(np.packbits(c.occupied).tobytes()).hexdigest()}))\n")


def skip_mmap(folder, per_spot, repeats, seed):
    out = {}
    for mm in ("1", "0"):
        for trace in ("0", "1"):      # timed without tracemalloc, its peak in another run
            p = subprocess.run([sys.executable, "-c", _CHILD, per_spot, mm, trace],
                               capture_output=True, text=True, check=True)
            out[mm + trace] = json.loads(p.stdout.strip().splitlines()[-1])
    size = os.path.getsize(per_spot) / 2**20
    return [{"measure": "stack memory-mapped, one measurement at a time",
             "stage": "gating + carving (child process)", "on_s": out["10"]["s"],
             "off_s": out["00"]["s"],
             "work_on": f"allocated {out['11']['traced_mib']:.0f} MiB, peak RSS "
                        f"{out['10']['hwm_mib']:.0f} MiB",
             "work_off": f"allocated {out['01']['traced_mib']:.0f} MiB, peak RSS "
                         f"{out['00']['hwm_mib']:.0f} MiB",
             "same_result": out["10"]["hash"] == out["00"]["hash"],
             "note": f"{size:.0f} MiB stack; allocated = tracemalloc peak (arrays); peak "
                     f"RSS (VmHWM) also counts the mapped file pages gating reads, which "
                     f"the kernel can drop again; times include loading"}]


def skips_task(measure, kwargs, seed):
    """Run one skip measure (a function of this module) and return its rows."""
    C.warm_up()
    return [C.rounded(r) for r in globals()[measure](**kwargs, seed=seed)]


def run(quick=False, scheduler="sync", out=C.RESULTS, scene="mannequin", progress=False):
    from data_synth import TwoWallSetup, grouped_patterns, synthesize
    dgrid = (20, 14) if quick else (80, 55)
    res = 64 if quick else 128
    rep = 2 if quick else 3
    with tempfile.TemporaryDirectory() as folder:
        g = TwoWallSetup(laser_grid=(10, 6), detector_grid=dgrid).geometry()
        mesh = C.scene_mesh(scene, g)
        per_spot = os.path.join(folder, "per_spot.npz")
        multiplexed = os.path.join(folder, "k15.npz")
        synthesize(mesh, g, per_spot, photons=1000.0, dark=0.002, progress=False)
        synthesize(mesh, g, multiplexed, patterns=grouped_patterns(g.n_spots, 15),
                   photons=1000.0, dark=0.002, seed=1, progress=False)
        common = dict(detector_grid=dgrid, scene=scene, repeats=rep)
        tasks = [dict(measure="skip_missing", kwargs=dict(common, resolution=res)),
                 dict(measure="skip_clipping", kwargs=dict(common, resolution=res)),
                 dict(measure="skip_bins", kwargs=dict(folder=folder, per_spot=per_spot,
                                                       repeats=rep)),
                 dict(measure="skip_missing_operator",
                      kwargs=dict(folder=folder, multiplexed=multiplexed, resolution=res,
                                  repeats=rep)),
                 dict(measure="skip_spots", kwargs=dict(folder=folder,
                                                        multiplexed=multiplexed,
                                                        resolution=res, repeats=rep)),
                 dict(measure="skip_unknown", kwargs=dict(folder=folder,
                                                          multiplexed=multiplexed,
                                                          resolution=res, repeats=rep)),
                 dict(measure="skip_dense", kwargs=dict(common, resolution=16 if quick
                                                        else 24)),
                 dict(measure="skip_mmap", kwargs=dict(folder=folder, per_spot=per_spot,
                                                       repeats=1))]
        results = C.sweep(skips_task, tasks, scheduler=scheduler, progress=progress)
    rows = [r for rs in results for r in rs]
    for r in rows:
        r["gain"] = round(r["off_s"] / r["on_s"], 2) if r["on_s"] > 0 else float("nan")
    print(f"\n-- skips: on = as the library does it, off = doing the skipped work "
          f"({dgrid[0]}x{dgrid[1]} detectors, 60 spots, {res}^3) --")
    C.table(rows, ["measure", "stage", "on_s", "off_s", "gain", "same_result"])
    print()
    C.table(rows, ["measure", "work_on", "work_off", "note"])
    return {"rows": rows, "detector_grid": list(dgrid), "resolution": res}


def main():
    """Run this section alone (the options of benchmarks/run.py, the same files)."""
    C.section_main("skips", run, "bench_skips.py")


if __name__ == "__main__":
    main()
