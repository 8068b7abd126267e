"""Command-line interface: ``shadowcarve SUBCOMMAND ...``.

Exit status 0 on success, 2 on bad input (one line on stderr, no traceback).
"""

import argparse
import os
import sys
import time

import numpy as np

from .errors import InputError

__all__ = ["main"]


def _add_synth_args(p):
    p.add_argument("--scene", default="mannequin",
                   help="built-in scene (box, sphere, torus, mannequin) or a mesh file "
                        "trimesh reads (default: mannequin)")
    p.add_argument("--multiplex", type=int, metavar="K", default=None,
                   help="number of measurements K: the L spots are split into K groups, "
                        "one group on per measurement (default: K = L, one spot each; "
                        "1 = fully multiplexed)")
    p.add_argument("--multiplex-order", choices=("strided", "contiguous"), default="strided",
                   help="how spots are grouped (strided: spots k, k+K, ... together)")
    p.add_argument("--photons", type=float, default=1000.0, metavar="N",
                   help="expected photons of the mean unoccluded segment (default 1000)")
    p.add_argument("--dark", type=float, default=0.002, metavar="D",
                   help="expected dark/ambient counts per bin and detector (default 0.002)")
    p.add_argument("--noiseless", action="store_true",
                   help="write expected counts (float32) instead of a Poisson draw")
    p.add_argument("--seed", type=int, default=0, help="seed of the photon noise")
    p.add_argument("--bin-width", type=float, default=8e-12, metavar="SECONDS",
                   help="time bin width in seconds (default 8e-12)")
    p.add_argument("--irf-fwhm", type=float, default=128e-12, metavar="SECONDS",
                   help="FWHM of the Gaussian instrument response in seconds "
                        "(default 128e-12)")
    p.add_argument("--laser-grid", type=int, nargs=2, default=(10, 6), metavar=("NU", "NV"),
                   help="laser spots along y and z (default 10 6)")
    p.add_argument("--detector-grid", type=int, nargs=2, default=(80, 55),
                   metavar=("NU", "NV"), help="detector points along y and z (default 80 55)")
    p.add_argument("--wall-gap", type=float, default=1.2, metavar="METRES",
                   help="distance between the walls (default 1.2)")
    p.add_argument("--fill", type=float, default=0.6,
                   help="largest extent of the object relative to the volume's smallest "
                        "side (default 0.6)")
    p.add_argument("--no-fit", action="store_true",
                   help="keep a mesh file's own scale and position (metres)")
    p.add_argument("--lambertian", action="store_true",
                   help="include Lambertian cosine factors at both walls")


def _add_reconstruction_args(p):
    p.add_argument("--voxels", metavar="OUT.ply",
                   help="also write the occupied voxels as an Open3D VoxelGrid (PLY)")
    p.add_argument("--resolution", type=int, default=128, metavar="N",
                   help="voxels along the longest side of the volume (default 128)")
    p.add_argument("--volume", type=float, nargs=6, metavar=("XMIN", "YMIN", "ZMIN", "XMAX",
                                                             "YMAX", "ZMAX"),
                   help="box to reconstruct, metres (default: the stack's volume_min/max, "
                        "else the space between the walls)")
    p.add_argument("--no-tof", action="store_true",
                   help="intensity only: integrate each transient over time (baseline)")
    p.add_argument("--alpha", type=float, default=None,
                   help="radiance scale alpha (photons m^2); default: estimated from data")
    p.add_argument("--reference", metavar="EMPTY_STACK",
                   help="a capture of the empty scene (same geometry, patterns, bins): "
                        "expected unoccluded counts are taken from it")
    p.add_argument("--gate-sigmas", type=float, default=3.0,
                   help="gate half-width in IRF standard deviations (default 3)")
    p.add_argument("--min-evidence", type=float, default=3.0, metavar="NATS",
                   help="log-likelihood ratio a ray needs to be called lit or shadowed; "
                        "weaker rays are unknown and never carve (default 3)")
    p.add_argument("--smooth", type=float, default=0.0, metavar="VOXELS",
                   help="Gaussian smoothing of the volume before marching cubes (default 0)")


def _build_parser():
    parser = argparse.ArgumentParser(
        prog="shadowcarve",
        description="Two-bounce (shadow-based) non-line-of-sight imaging from SPAD "
                    "transient stacks. Units: metres and seconds.")
    parser.add_argument("--version", action="version", version=_version())
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("synth", help="synthesise a transient stack from a mesh",
                       description="Render two-bounce shadow transients of a scene between "
                                   "two walls (exact ray casting, Gaussian IRF integrated "
                                   "over bins, Poisson noise) and write the stack, the "
                                   "ground-truth mesh (.gt.ply) and the true visibility "
                                   "(.visibility.npy) beside it.")
    p.add_argument("--out", required=True, metavar="STACK", help="output .npz or .h5")
    _add_synth_args(p)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_synth)

    p = sub.add_parser("carve", help="carve a voxel grid and mesh from a stack (main job)",
                       description="Gate every segment l -> s of a transient stack into a "
                                   "lit / shadowed / unknown shadow ray (time of flight, "
                                   "Poisson likelihood ratios), carve the visual hull of the "
                                   "rays on a voxel grid and extract a watertight mesh "
                                   "(marching cubes, metres).")
    p.add_argument("stack", metavar="STACK", help="transient stack (.npz or .h5)")
    p.add_argument("--out", required=True, metavar="MESH",
                   help="output mesh (.ply .obj .stl .glb .off)")
    _add_reconstruction_args(p)
    p.add_argument("--evidence", metavar="OUT.npz",
                   help="also write per-voxel lit/shadow/unobserved arrays and per-ray "
                        "decisions")
    p.add_argument("--mode", choices=("auto", "exact", "robust"), default="auto",
                   help="exact visual hull, or robust probabilistic carving; auto = robust "
                        "for photon counts (integer stacks), exact for float stacks")
    p.add_argument("--lit-radius", type=float, default=0.5, metavar="VOXELS",
                   help="a lit ray carves a voxel only within this distance of its centre "
                        "(default 0.5: a ray clipping a corner carves nothing)")
    p.add_argument("--footprint", type=float, nargs="?", const=1.0, default=None,
                   metavar="SCALE",
                   help="thick rays: each ray is the cone from its spot to its detector "
                        "pixel (SCALE x half the detector spacing at the wall; default 1), "
                        "so voxels finer than the rays are not left between them")
    p.add_argument("--miss-prob", type=float, default=0.01,
                   help="robust: probability floor that a ray decided lit is shadowed")
    p.add_argument("--false-alarm", type=float, default=0.85,
                   help="robust: probability that a ray through an empty voxel is shadowed")
    p.add_argument("--prior", type=float, default=0.5, help="robust: prior occupancy")
    p.add_argument("--threshold", type=float, default=0.5,
                   help="robust: posterior occupancy above which a voxel is kept")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_cmd_carve)

    p = sub.add_parser("backproject", help="linear backprojection f = A^T I_s and a mesh",
                       description="Backproject the shadow transient I_s = alpha I0_hat - I "
                                   "with the matrix-free shadow operator, normalise it by the "
                                   "light through each voxel (f in [0, 1]: the fraction that "
                                   "is missing), threshold and mesh it.")
    p.add_argument("stack", metavar="STACK", help="transient stack (.npz or .h5)")
    p.add_argument("--out", required=True, metavar="MESH",
                   help="output mesh (.ply .obj .stl .glb .off)")
    _add_reconstruction_args(p)
    p.add_argument("--volume-out", metavar="F.npy",
                   help="also write the volume f (nx, ny, nz) float as .npy")
    p.add_argument("--threshold", type=float, default=None,
                   help="occupancy threshold on f (default: 0.9 x the 99.9th percentile)")
    p.add_argument("--solver", choices=("bp", "pgd", "lsq"), default="bp",
                   help="bp: normalised backprojection; pgd / lsq: least squares on the "
                        "operator with bounds [0, 1], started from it")
    p.add_argument("--iterations", type=int, default=20,
                   help="iterations of pgd / lsq (default 20)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_cmd_backproject)

    p = sub.add_parser("compare", help="carving vs backprojection, scored against a mesh",
                       description="Run carving and backprojection, each with time of flight "
                                   "and intensity only, mesh each and score every mesh "
                                   "against the ground truth (Chamfer-L1, Hausdorff, F-score, "
                                   "volumetric IoU, IoU to the exact visual hull when the "
                                   "true visibility is beside the stack); write report.json, "
                                   "report.md, PNG figures and report.html (one "
                                   "self-contained page with an interactive 3D view).")
    p.add_argument("stack", metavar="STACK", help="transient stack (.npz or .h5)")
    p.add_argument("--gt", required=True, metavar="GT_MESH", help="ground-truth mesh")
    p.add_argument("--report", required=True, metavar="DIR", help="output folder")
    p.add_argument("--resolution", type=int, default=128, metavar="N",
                   help="voxels along the longest side (default 128)")
    p.add_argument("--volume", type=float, nargs=6, metavar=("XMIN", "YMIN", "ZMIN", "XMAX",
                                                             "YMAX", "ZMAX"),
                   help="box to reconstruct, metres")
    p.add_argument("--samples", type=int, default=100_000,
                   help="surface samples per mesh (default 100000)")
    p.add_argument("--taus", type=float, nargs="+", default=None, metavar="METRES",
                   help="F-score thresholds in metres (default 0.005 0.01 0.02)")
    p.add_argument("--footprint", type=float, nargs="?", const=1.0, default=None,
                   metavar="SCALE", help="thick rays for carving (see carve --help)")
    p.add_argument("--solver", choices=("bp", "pgd", "lsq"), default="bp",
                   help="backprojection solver (default bp)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_cmd_compare)

    p = sub.add_parser("bounds", help="linear-systems performance bounds (second paper)",
                       description="Sweep the transport matrix of a setup and report what it "
                                   "can recover, with the papers' claims checked against the "
                                   "numbers. Relay-wall (three-bounce) experiments: a "
                                   "voxelised cube (default 6^3 for spectrum, 12^3 for "
                                   "photometric) of 0.5 m, 1.5 m from a 1 m x 1 m wall, one "
                                   "virtual source at the wall centre, virtual detectors "
                                   "at random (or --placement grid, or drawn from "
                                   "--wall-points), rows equalised to 80k by repetition. "
                                   "Two-bounce: the shadow operator of a two-wall setup "
                                   "(default 10 x 6 spots, 20 x 14 detectors, an 8^3 cube "
                                   "of 0.4 m between the walls; or --geometry STACK).")
    p.add_argument("--experiment", required=True,
                   choices=("spectrum", "localization", "detectors", "photometric",
                            "two-bounce"),
                   help="spectrum: coherence and singular values vs sensor and detectors "
                        "(Fig. 2); localization: point localisation error vs SNR per sensor, "
                        "16 detectors, 21^3 candidates, 200 noise realisations (Fig. 3a); "
                        "detectors: the same vs detector count, SPAD (Fig. 3b); photometric: "
                        "albedo MSE of the pseudo-inverse vs detector count, SPAD vs ICCD, "
                        "12^3 voxels (Fig. 4); two-bounce: rank, coherence and occupancy MSE "
                        "of the shadow operator vs sensor and number of multiplexed "
                        "measurements K")
    p.add_argument("--json", required=True, metavar="OUT.json", help="results")
    p.add_argument("--png", metavar="OUT.png", help="also plot the results")
    p.add_argument("--scheduler", default="local",
                   help="local (a Dask LocalCluster, default), threads, processes, sync, or "
                        "the address of an existing Dask scheduler")
    p.add_argument("--repeats", type=int, default=3,
                   help="random detector placements per configuration (default 3; "
                        "two-bounce is deterministic and runs once)")
    p.add_argument("--seed", type=int, default=0, help="sweep seed")
    p.add_argument("--sensors", nargs="+", metavar="NAME|SECONDS",
                   help="sensors to sweep: streak (2 ps), spad (50 ps), iccd (200 ps), pmd "
                        "(1000 ps), a jitter in seconds (e.g. 30e-12), or, for two-bounce, "
                        "intensity")
    p.add_argument("--detectors", type=int, nargs="+", metavar="N",
                   help="numbers of virtual detectors to sweep (relay wall)")
    p.add_argument("--snr-db", type=float, nargs="+", metavar="DB",
                   help="SNRs to sweep (localization, detectors)")
    p.add_argument("--snr", type=float, metavar="RATIO",
                   help="linear SNR for photometric and two-bounce (default 10)")
    p.add_argument("--measurements", type=int, nargs="+", metavar="K",
                   help="numbers of multiplexed measurements to sweep (two-bounce; spots "
                        "grouped strided, default 60 30 15 8 4 2 1)")
    p.add_argument("--placement", choices=("random", "grid"),
                   help="virtual detector placement on the relay wall (default random)")
    p.add_argument("--wall-points", metavar="FILE",
                   help="a relay wall of any shape: (N, 3) points in metres (.npy, or text "
                        "rows 'x y z'); detectors are drawn from them")
    p.add_argument("--source", type=float, nargs=3, metavar=("X", "Y", "Z"),
                   help="virtual source on the relay wall, metres (default 0 0 0)")
    p.add_argument("--grid", type=int, metavar="N", help="voxels per side of the cube")
    p.add_argument("--rows", type=int, metavar="M",
                   help="rows equalised to by repetition (default 80000)")
    p.add_argument("--geometry", metavar="STACK",
                   help="two-bounce: take spots, detectors, origins and volume from a "
                        "stack file (your own setup)")
    p.add_argument("--quick", action="store_true", help="a small sweep (seconds)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_bounds)

    p = sub.add_parser("info", help="print a stack's geometry, sizes and time range",
                       description="Read and validate a file and describe it: a "
                                   "shadowcarve stack (.npz, .h5), a tal (y-tal HDF5_TAL) "
                                   "capture (.h5, .hdf5) or the first paper's MATLAB .mat; "
                                   "tal and .mat files are shown as the stack they convert "
                                   "to (see convert).")
    p.add_argument("stack", metavar="FILE")
    _add_import_args(p, info=True)
    p.set_defaults(func=_cmd_info)

    p = sub.add_parser("convert", help="convert between stacks, tal captures and .mat",
                       description="Read IN (a shadowcarve stack .npz/.h5, a tal HDF5_TAL "
                                   "capture, or the first paper's MATLAB .mat), validate it "
                                   "and write OUT as a stack (.npz, .h5) or a tal capture "
                                   "(.h5, .hdf5). Formats come from the file names and "
                                   "contents, or --from / --to. Field mapping: "
                                   "docs/interop.md.")
    p.add_argument("input", metavar="IN")
    p.add_argument("output", metavar="OUT")
    p.add_argument("--from", dest="from_fmt", choices=("stack", "tal", "mat"),
                   help="format of IN (default: detected)")
    p.add_argument("--to", dest="to_fmt", choices=("stack", "tal"),
                   help="format of OUT (default: .npz -> stack; .h5/.hdf5 -> stack from "
                        "tal or .mat; needed for HDF5 output from a stack)")
    _add_import_args(p)
    p.add_argument("--dtype", default=None,
                   help="tal output: stored dtype of H (default: that of the counts; "
                        "y-tal's reconstructions expect float32)")
    p.add_argument("--compression", choices=("gzip", "lzf"), default=None,
                   help="HDF5 output: compress the counts")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_convert)

    p = sub.add_parser("view", help="a PNG of a mesh or a stack, for a quick look",
                       description="Draw a mesh (shaded, from the imaging wall and from the "
                                   "side) or a stack (the setup in 3D, the total counts per "
                                   "detector, one transient) into a PNG; metres and ns.")
    p.add_argument("path", metavar="MESH_OR_STACK",
                   help="a mesh (.ply .obj .stl .glb .gltf .off) or a stack, tal capture or "
                        ".mat file")
    p.add_argument("--png", required=True, metavar="OUT.png", help="output PNG")
    p.set_defaults(func=_cmd_view)

    p = sub.add_parser("demo", help="run the main job on the built-in default scene",
                       description="Synthesise the default scene (a standing figure between "
                                   "two walls, the papers' 10 x 6 spots and 80 x 55 "
                                   "detectors, 1000 photons per segment), carve it at 128^3 "
                                   "(robust mode, thick rays) and print what was written.")
    p.add_argument("--out", default=os.path.join("out", "demo"), metavar="DIR",
                   help="output folder (default out/demo)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_demo)
    return parser


def _version():
    from . import __version__
    return f"shadowcarve {__version__}"


# ---------------------------------------------------------------------------------------

def _setup_from_args(args):
    from data_synth import TwoWallSetup
    for name in ("laser_grid", "detector_grid"):
        nu, nv = getattr(args, name)
        if nu < 1 or nv < 1:
            raise InputError(f"--{name.replace('_', '-')}: expected two integers >= 1, "
                             f"found {nu} {nv}")
    if not args.wall_gap > 0:
        raise InputError(f"--wall-gap: expected metres > 0, found {args.wall_gap}")
    default = TwoWallSetup()
    scale = args.wall_gap / default.wall_gap
    sc = lambda v: tuple(np.asarray(v, float) * scale)  # noqa: E731
    return TwoWallSetup(
        wall_gap=args.wall_gap, laser_grid=tuple(args.laser_grid),
        detector_grid=tuple(args.detector_grid),
        laser_extent=tuple(map(tuple, np.asarray(default.laser_extent) * scale)),
        detector_extent=tuple(map(tuple, np.asarray(default.detector_extent) * scale)),
        laser_origin=sc(default.laser_origin), camera_origin=sc(default.camera_origin),
        volume_min=sc(default.volume_min), volume_max=sc(default.volume_max),
        bin_width=args.bin_width, irf_fwhm=args.irf_fwhm)


def _synth(args, out):
    from data_synth import grouped_patterns, load_scene, place_in_volume, synthesize
    for name in ("bin_width", "irf_fwhm", "photons"):
        value = getattr(args, name)
        if not (np.isfinite(value) and value > 0):
            raise InputError(f"--{name.replace('_', '-')}: expected a number > 0, "
                             f"found {value}")
    if not (np.isfinite(args.dark) and args.dark >= 0):
        raise InputError(f"--dark: expected counts per bin >= 0, found {args.dark}")
    setup = _setup_from_args(args)
    geometry = setup.geometry(lambertian=args.lambertian)
    try:
        mesh = load_scene(args.scene)
    except ValueError as err:
        raise InputError(f"--scene: {err}") from None
    if not (args.no_fit and args.scene not in ("box", "sphere", "torus", "mannequin")):
        if not 0 < args.fill <= 1:
            raise InputError(f"--fill: expected a fraction in (0, 1], found {args.fill}")
        mesh = place_in_volume(mesh, geometry.volume_min, geometry.volume_max, args.fill)
    K = geometry.n_spots if args.multiplex is None else args.multiplex
    try:
        patterns = grouped_patterns(geometry.n_spots, K, args.multiplex_order)
    except ValueError as err:
        raise InputError(f"--multiplex: {err}") from None
    return synthesize(mesh, geometry, out, patterns=patterns, photons=args.photons,
                      dark=args.dark, noiseless=args.noiseless, seed=args.seed,
                      bin_width=args.bin_width, irf_fwhm=args.irf_fwhm,
                      progress=not args.quiet)


def _cmd_synth(args):
    t = time.perf_counter()
    info = _synth(args, args.out)
    print(f"wrote {info['paths']['stack']} ({info['n_bins']} bins of "
          f"{args.bin_width * 1e12:g} ps from t0 = {info['t0'] * 1e9:.4f} ns, {info['dtype']}, "
          f"{100 * info['lit_fraction']:.1f}% of segments lit) in "
          f"{time.perf_counter() - t:.1f} s")
    print(f"wrote {info['paths']['mesh']} (ground-truth mesh)")
    print(f"wrote {info['paths']['visibility']} (true visibility, (L, S) bool)")
    return 0


def _check_reconstruction_args(args):
    from .mesh import check_mesh_path
    check_mesh_path(args.out)
    for name, ext in (("voxels", ".ply"), ("evidence", ".npz")):
        path = getattr(args, name, None)
        if path is not None:
            if not path.lower().endswith(ext):
                raise InputError(f"--{name}: expected a {ext} file name, found '{path}'")
            folder = os.path.dirname(os.path.abspath(path))
            if not os.path.isdir(folder):
                raise InputError(f"--{name}: folder {folder} does not exist")
    if args.resolution < 1:
        raise InputError(f"--resolution: expected voxels >= 1, found {args.resolution}")
    if args.resolution > 1024:
        raise InputError(f"--resolution: expected at most 1024 voxels per side, found "
                         f"{args.resolution}")
    if getattr(args, "footprint", None) is not None and not args.footprint > 0:
        raise InputError(f"--footprint: expected a scale > 0, found {args.footprint}")
    if args.smooth < 0:
        raise InputError(f"--smooth: expected voxels >= 0, found {args.smooth}")
    return _volume_arg(args.volume)


def _volume_arg(values):
    """``--volume`` as (volume_min, volume_max), or None when not given."""
    if values is None:
        return None
    v = np.asarray(values, float)
    if not np.all(np.isfinite(v)) or np.any(v[3:] <= v[:3]):
        raise InputError(f"--volume: expected xmin ymin zmin xmax ymax zmax with max > "
                         f"min on every axis, found {v.tolist()}")
    return v[:3], v[3:]


def _warn_sparse_rays(geometry, grid, footprint):
    from .carve import ray_spacing
    spot, det = ray_spacing(geometry)
    fan = 0.5 * min(spot, det)   # spacing of the rays of one spot / detector mid-way
    if grid.voxel_size < 0.75 * fan and footprint is None:
        print(f"note: voxels ({grid.voxel_size * 1e3:.2g} mm) are finer than the rays "
              f"(about {fan * 1e3:.2g} mm apart mid-way): expect holes and unobserved "
              f"voxels; use --footprint (thick rays) or a lower --resolution",
              file=sys.stderr)


def _cmd_carve(args):
    from .carve import carve_stack, write_evidence, write_voxel_grid
    from .mesh import EmptyVolumeError, volume_mesh, write_mesh
    from .interop import read_any

    volume = _check_reconstruction_args(args)
    t = time.perf_counter()
    stack = read_any(args.stack)
    reference = read_any(args.reference) if args.reference else None
    t_load = time.perf_counter() - t
    try:
        rays, carving, timings = carve_stack(
            stack, resolution=args.resolution, volume=volume, mode=args.mode,
            tof=not args.no_tof, alpha=args.alpha, gate_sigmas=args.gate_sigmas,
            min_evidence=args.min_evidence, reference=reference, progress=not args.quiet,
            lit_radius=args.lit_radius, miss_prob=args.miss_prob,
            false_alarm=args.false_alarm, prior=args.prior, threshold=args.threshold,
            footprint=args.footprint)
    finally:
        stack.close()
        if reference is not None:
            reference.close()
    grid = carving.grid
    _warn_sparse_rays(stack.geometry, grid, args.footprint)
    c = rays.counts
    print(f"rays: {c['lit']} lit, {c['shadowed']} shadowed, {c['unknown']} unknown "
          f"({'time of flight' if rays.tof else 'intensity only'}, alpha = {rays.alpha:.6g} "
          f"from {rays.alpha_source})")
    if rays.alpha_source == "upper envelope":
        print("note: fewer than 200 lit rays are alone in their gates, so alpha comes from "
              "the brightest transients and is low if none is fully lit; give --alpha if "
              "it is known", file=sys.stderr)
    v = carving.counts
    print(f"voxels ({'x'.join(map(str, grid.shape))}, {grid.voxel_size * 1e3:.3g} mm, "
          f"{carving.mode}): {v['occupied']} occupied, {v['empty']} empty, "
          f"{v['unobserved']} unobserved")
    if args.voxels:
        write_voxel_grid(carving, args.voxels)
        print(f"wrote {args.voxels} (voxel grid)")
    if args.evidence:
        write_evidence(carving, rays, args.evidence)
        print(f"wrote {args.evidence} (evidence)")
    t = time.perf_counter()
    try:
        mesh = volume_mesh(carving.solid(), grid.origin, grid.voxel_size, smooth=args.smooth)
    except EmptyVolumeError:
        print("shadowcarve carve: no voxel is occupied, so there is no mesh to write "
              "(every ray lit, or no ray decided: see --min-evidence, --alpha)",
              file=sys.stderr)
        return 1
    t_mesh = time.perf_counter() - t
    write_mesh(mesh, args.out)
    print(f"wrote {args.out} (mesh, {len(mesh.vertices)} vertices, {len(mesh.faces)} faces)")
    print(f"time: load {t_load:.2f} s, gating {timings['gating']:.2f} s, carving "
          f"{timings['carving']:.2f} s, marching cubes {t_mesh:.2f} s")
    return 0


def _cmd_backproject(args):
    from .backproject import backproject_stack
    from .carve import write_voxel_grid
    from .fileio import atomic_path
    from .mesh import EmptyVolumeError, volume_mesh, write_mesh
    from .interop import read_any

    volume = _check_reconstruction_args(args)
    if args.volume_out and not args.volume_out.lower().endswith(".npy"):
        raise InputError(f"--volume-out: expected a .npy file name, found '{args.volume_out}'")
    if args.iterations < 1:
        raise InputError(f"--iterations: expected >= 1, found {args.iterations}")
    t = time.perf_counter()
    stack = read_any(args.stack)
    t_load = time.perf_counter() - t
    t = time.perf_counter()
    try:
        res = backproject_stack(stack, resolution=args.resolution, volume=volume,
                                tof=not args.no_tof, alpha=args.alpha,
                                threshold=args.threshold, solver=args.solver,
                                iterations=args.iterations, progress=not args.quiet)
    finally:
        stack.close()
    t_bp = time.perf_counter() - t
    grid = res.grid
    print(f"backprojection ({'time of flight' if not args.no_tof else 'intensity only'}, "
          f"{args.solver}): alpha = {res.alpha:.6g} ({res.alpha_source}), threshold "
          f"{res.threshold:.3f}")
    print(f"voxels ({'x'.join(map(str, grid.shape))}, {grid.voxel_size * 1e3:.3g} mm): "
          f"{int(res.occupied.sum())} occupied, {int(res.unobserved.sum())} unobserved")
    if args.voxels:
        write_voxel_grid(res, args.voxels)
        print(f"wrote {args.voxels} (voxel grid)")
    if args.volume_out:
        with atomic_path(args.volume_out) as tmp:
            np.save(tmp, res.value.astype(np.float32))
        print(f"wrote {args.volume_out} (volume f, float32)")
    try:
        mesh = volume_mesh(res.value, grid.origin, grid.voxel_size, level=res.threshold,
                           smooth=args.smooth)
    except EmptyVolumeError:
        print("shadowcarve backproject: no voxel reaches the threshold, so there is no mesh "
              "(see --threshold, --alpha)", file=sys.stderr)
        return 1
    write_mesh(mesh, args.out)
    print(f"wrote {args.out} (mesh, {len(mesh.vertices)} vertices, {len(mesh.faces)} faces)")
    print(f"time: load {t_load:.2f} s, backprojection {t_bp:.2f} s")
    return 0


def _cmd_compare(args):
    from .report import compare, table_lines
    if args.resolution < 1 or args.resolution > 1024:
        raise InputError(f"--resolution: expected 1 to 1024 voxels, found {args.resolution}")
    if args.samples < 100:
        raise InputError(f"--samples: expected at least 100, found {args.samples}")
    if not os.path.isfile(args.gt):
        raise InputError(f"--gt: no such file '{args.gt}'")
    volume = _volume_arg(args.volume)
    report = compare(args.stack, args.gt, args.report, resolution=args.resolution,
                     volume=volume, n_samples=args.samples, taus=args.taus,
                     progress=not args.quiet, footprint=args.footprint, solver=args.solver)
    for line in table_lines(report):
        print(line)
    for name in ("report.json", "report.md", "report.html"):
        print(f"wrote {os.path.join(args.report, name)}")
    for fig in report["figures"]:
        print(f"wrote {fig}")
    return 0


def _cmd_view(args):
    from .figures import view
    print(f"wrote {view(args.path, args.png)}")
    return 0


def _points_file(path, field):
    """(N, 3) float from a .npy file or a text file of N rows of x y z."""
    if not os.path.isfile(path):
        raise InputError(f"{field}: no such file '{path}'")
    try:
        pts = np.load(path) if path.lower().endswith(".npy") else np.loadtxt(path, ndmin=2)
    except Exception as exc:
        raise InputError(f"{field}: cannot read '{path}' as .npy or text x y z rows "
                         f"({exc.__class__.__name__})") from None
    pts = np.asarray(pts, float)
    if pts.ndim != 2 or pts.shape[1] != 3 or not np.all(np.isfinite(pts)):
        raise InputError(f"{field}: expected finite (N, 3) points in metres, found shape "
                         f"{pts.shape}")
    return pts


def _sensor_arg(value):
    try:
        return float(value)
    except ValueError:
        return value


def _cmd_bounds(args):
    import json

    from .bounds import CLAIMS, assess, experiment, summarize
    from .fileio import atomic_path
    from .sweep import run_sweep

    for name in ("json", "png"):
        path = getattr(args, name)
        if path and not path.lower().endswith("." + name):
            raise InputError(f"--{name}: expected a .{name} file name, found '{path}'")
        if path and not os.path.isdir(os.path.dirname(os.path.abspath(path))):
            raise InputError(f"--{name}: folder of '{path}' does not exist")
    if args.repeats < 1:
        raise InputError(f"--repeats: expected >= 1, found {args.repeats}")
    for flag in ("grid", "rows"):
        if getattr(args, flag) is not None and getattr(args, flag) < 1:
            raise InputError(f"--{flag}: expected >= 1, found {getattr(args, flag)}")
    if args.snr is not None and not args.snr > 0:
        raise InputError(f"--snr: expected > 0, found {args.snr}")
    relay = args.experiment != "two-bounce"
    if not relay and (args.wall_points or args.source or args.placement):
        raise InputError("--wall-points/--source/--placement: relay-wall experiments only; "
                         "for two-bounce use --geometry STACK")
    if relay and args.geometry:
        raise InputError("--geometry: the two-bounce experiment only")
    geometry = None
    if args.geometry:
        from .interop import read_any
        with read_any(args.geometry) as st:
            geometry = st.geometry
    options = dict(grid=args.grid, n_rows=args.rows, snr=args.snr,
                   placement=args.placement, source=tuple(args.source) if args.source
                   else None, geometry=geometry,
                   wall_points=_points_file(args.wall_points, "--wall-points")
                   if args.wall_points else None)
    if args.experiment in ("localization", "detectors", "spectrum"):
        options.pop("snr")
    if args.experiment == "spectrum" and args.snr_db:
        raise InputError("--snr-db: not used by the spectrum experiment")
    function, configs, keys, metric = experiment(
        args.experiment, quick=args.quick,
        sensors=[_sensor_arg(v) for v in args.sensors] if args.sensors else None,
        detector_counts=args.detectors, snrs_db=args.snr_db,
        measurements=args.measurements, **options)
    repeats = 1 if not relay else args.repeats        # the two-wall setup is deterministic
    tasks = [dict(c) for c in configs for _ in range(repeats)]
    t = time.perf_counter()
    runs = run_sweep(function, tasks, scheduler=args.scheduler, seed=args.seed,
                     progress=not args.quiet)
    seconds = time.perf_counter() - t
    summary = summarize(args.experiment, runs, configs)
    checks = assess(args.experiment, summary)
    setup = {k: (v.tolist() if isinstance(v, np.ndarray) else v)
             for k, v in options.items() if v is not None and k != "geometry"}
    if args.geometry:
        setup["geometry"] = os.path.abspath(args.geometry)
    result = {"experiment": args.experiment, "seed": args.seed, "repeats": repeats,
              "options": setup, "paper_claim": CLAIMS[args.experiment],
              "checks": checks, "tasks": len(tasks), "summary": summary, "runs": runs}
    with atomic_path(args.json) as tmp:
        with open(tmp, "w") as fh:
            json.dump(result, fh, indent=1)
    cols = [c for c in summary[0] if c not in ("voxels", "full_rank_runs")]
    print("  ".join(f"{c:>12}" for c in cols))
    for r in summary:
        cells = []
        for c in cols:
            v = r[c]
            if c == "error_m":
                cells.append(f"{v * 1e6:>10.4g}um")
            elif isinstance(v, float):
                cells.append(f"{v:>12.4g}")
            else:
                cells.append(f"{str(v):>12}")
        print("  ".join(cells))
    print(f"paper: {CLAIMS[args.experiment]}")
    for c in checks:
        verdict = {True: "agrees", False: "DISAGREES", None: "n/a"}[c["agrees"]]
        print(f"  [{verdict}] {c['claim']}: {c['evidence']}")
    print(f"wrote {args.json} ({len(tasks)} runs in {seconds:.1f} s, scheduler "
          f"{args.scheduler})")
    if args.png:
        _plot_bounds(result, keys, metric, args.png)
        print(f"wrote {args.png}")
    return 0


def _plot_bounds(result, keys, metric, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .fileio import atomic_path
    xkey = keys[1]
    rows = result["summary"]
    others = [k for k in rows[0] if k in ("sensor", "n_detectors", "snr_db", "n_measurements")
              and k != xkey and len(set(r[k] for r in rows)) > 1]
    fig, ax = plt.subplots(figsize=(5.5, 4))
    for value in dict.fromkeys(tuple(r[k] for k in others) for r in rows):
        sel = [r for r in rows if tuple(r[k] for k in others) == value]
        ys = [r[metric] if r.get("min_rank", 1) == r.get("voxels", 1) else np.nan
              for r in sel]
        ax.plot([r[xkey] for r in sel], ys, "o-",
                label=", ".join(f"{k} {v}" for k, v in zip(others, value)))
    if xkey in ("n_detectors", "n_measurements"):
        ax.set_xscale("log")
    if metric == "error_m" or metric.startswith("mse"):
        ax.set_yscale("log")
    ax.set_xlabel(xkey)
    ax.set_ylabel(metric + (" (rank-deficient: not drawn)" if metric.startswith("mse")
                            else ""))
    ax.set_title(result["experiment"], fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=90, format="png")
    plt.close(fig)


def _pattern_kind(patterns):
    K, L = patterns.shape
    per = patterns.sum(axis=1)
    if K == L and np.all(per == 1):
        return "one spot per measurement"
    if K == 1:
        return "fully multiplexed"
    return f"grouped, {per.min()}-{per.max()} spots per measurement"


def _add_import_args(p, info=False):
    """Options for inputs that do not hold everything a stack needs (tal, .mat)."""
    p.add_argument("--irf-fwhm", type=float, default=None, metavar="SECONDS",
                   help="tal/.mat input: IRF FWHM in seconds (neither format has one; "
                        "default: the value a shadowcarve-written tal file keeps, else one "
                        "time bin)")
    p.add_argument("--laser-origin", type=float, nargs=3, default=None,
                   metavar=("X", "Y", "Z"),
                   help="tal/.mat input: laser (galvo) position g in metres, replacing "
                        "tal's laser_xyz (.mat default: 0 0 0, as the paper's code)")
    p.add_argument("--camera-origin", type=float, nargs=3, default=None,
                   metavar=("X", "Y", "Z"),
                   help="tal/.mat input: SPAD (galvo) position h in metres, replacing "
                        "tal's sensor_xyz (.mat default: 0 0 0)")
    p.add_argument("--align", choices=("exact", "nearest"), default=None,
                   help="tal input whose times leave out |l-g| and |s-h| "
                        "(t_accounts_first_and_last_bounces false): exact (default) needs "
                        "each added leg to be whole bins; nearest rounds it (error <= half "
                        "a bin)" + ("; info shows such files with nearest" if info else ""))


def _import_options(args, fmt, info=False):
    if not fmt.startswith("stack"):
        opts = {"irf_fwhm": args.irf_fwhm, "laser_origin": args.laser_origin,
                "camera_origin": args.camera_origin}
        if fmt == "tal":
            opts["align"] = args.align or ("nearest" if info else None)
        elif args.align is not None:
            raise InputError("--align: applies to tal input only")
        if args.irf_fwhm is not None and not (np.isfinite(args.irf_fwhm)
                                              and args.irf_fwhm > 0):
            raise InputError(f"--irf-fwhm: expected seconds > 0, found {args.irf_fwhm}")
        return opts
    given = [name for name in ("irf_fwhm", "laser_origin", "camera_origin", "align")
             if getattr(args, name) is not None]
    if given:
        raise InputError(f"--{given[0].replace('_', '-')}: a shadowcarve stack holds this "
                         f"itself; the option is for tal and .mat inputs")
    return {}


def _cmd_convert(args):
    from .interop import convert, detect_format
    fmt = args.from_fmt or detect_format(args.input)
    if args.dtype is not None:
        try:
            np.dtype(args.dtype)
        except TypeError:
            raise InputError(f"--dtype: not a numpy dtype: {args.dtype!r}") from None
    t = time.perf_counter()
    info = convert(args.input, args.output, from_fmt=args.from_fmt, to_fmt=args.to_fmt,
                   compression=args.compression, dtype=args.dtype,
                   progress=not args.quiet, **_import_options(args, fmt))
    names = {"stack-npz": "shadowcarve stack", "stack-h5": "shadowcarve stack",
             "stack": "shadowcarve stack", "tal": "tal capture", "mat": "MATLAB .mat"}
    print(f"read {args.input} ({names[info['from']]}): K = {info['K']} measurements, "
          f"L = {info['L']} spots, S = {info['S']} detectors, T = {info['T']} bins, "
          f"{info['dtype']}")
    print(f"wrote {args.output} ({names[info['to']]}) in {time.perf_counter() - t:.1f} s")
    return 0


def _cmd_info(args):
    from .interop import detect_format, mat_header, read_any, tal_header
    fmt = detect_format(args.stack)
    opts = _import_options(args, fmt, info=True)
    label = {"stack-npz": "shadowcarve stack (.npz)", "stack-h5": "shadowcarve stack (HDF5)",
             "tal": "tal capture (y-tal HDF5_TAL), shown as the stack it converts to",
             "mat": "the first paper's MATLAB .mat, shown as the stack it converts to"}[fmt]
    size = os.path.getsize(args.stack)
    print(f"{args.stack}: {label}, {size / 2**20:.1f} MiB")
    if fmt == "tal":
        for line in tal_header(args.stack):
            print(line)
    elif fmt == "mat":
        for line in mat_header(args.stack):
            print(line)
    with read_any(args.stack, fmt, **opts) as stack:
        g = stack.geometry
        times = stack.arrival_times()
        print(f"  measurements K = {stack.n_measurements} ({_pattern_kind(stack.patterns)})")
        print(f"  laser spots  L = {stack.n_spots}")
        grid = f" (grid {g.detector_grid[0]} x {g.detector_grid[1]})" if g.detector_grid \
            else ""
        print(f"  detectors    S = {stack.n_detectors}{grid}")
        print(f"  bins         T = {stack.n_bins} of {stack.bin_width * 1e12:g} ps, "
              f"IRF FWHM {stack.irf_fwhm * 1e12:g} ps, counts {stack.transients.dtype}")
        print(f"  time window  {stack.t0 * 1e9:.4f} - {stack.t_end * 1e9:.4f} ns")
        outside = np.count_nonzero((times < stack.t0) | (times >= stack.t_end))
        print(f"  arrivals     {times.min() * 1e9:.4f} - {times.max() * 1e9:.4f} ns"
              + (f"  ({outside} of {times.size} outside the window!)" if outside else ""))
        print(f"  laser origin {np.round(g.laser_origin, 4).tolist()} m, camera origin "
              f"{np.round(g.camera_origin, 4).tolist()} m")
        for name, pts in (("spots", g.laser_points), ("detectors", g.detector_points)):
            print(f"  {name:<10}   bounds {np.round(pts.min(0), 4).tolist()} - "
                  f"{np.round(pts.max(0), 4).tolist()} m")
        if g.has_volume:
            print(f"  volume       {np.round(g.volume_min, 4).tolist()} - "
                  f"{np.round(g.volume_max, 4).tolist()} m")
        print(f"  radiance     {g.radiance_model}")
        if stack.extra:
            print(f"  extra fields {', '.join(sorted(stack.extra))}")
        if "tal_align_error" in stack.extra:
            print(f"  tal times    legs |l-g|, |s-h| added in whole bins (timing error "
                  f"<= {float(stack.extra['tal_align_error']) * 1e12:.3g} ps)")
    return 0


def _cmd_demo(args):
    os.makedirs(args.out, exist_ok=True)
    parser = _build_parser()
    synth_args = parser.parse_args(["synth", "--out", "x"])
    synth_args.quiet = args.quiet
    stack_path = os.path.join(args.out, "scene.npz")
    t = time.perf_counter()
    info = _synth(synth_args, stack_path)
    print(f"synthesised the default scene in {time.perf_counter() - t:.1f} s")
    mesh_path = os.path.join(args.out, "carved.ply")
    voxel_path = os.path.join(args.out, "carved_voxels.ply")
    evidence_path = os.path.join(args.out, "carved_evidence.npz")
    # thick rays: at 128^3 the default setup's rays are about a voxel apart mid-way
    carve_argv = ["carve", stack_path, "--out", mesh_path, "--voxels", voxel_path,
                  "--evidence", evidence_path, "--footprint"] + \
        (["--quiet"] if args.quiet else [])
    rc = _cmd_carve(parser.parse_args(carve_argv))
    if rc != 0:
        return rc
    figure_path = _demo_figure(info["paths"]["mesh"], mesh_path,
                               os.path.join(args.out, "carved.png"))
    print("demo outputs:")
    for label, path in (("transient stack", info["paths"]["stack"]),
                        ("ground-truth mesh", info["paths"]["mesh"]),
                        ("true visibility", info["paths"]["visibility"]),
                        ("carved mesh", mesh_path), ("carved voxel grid", voxel_path),
                        ("carving evidence", evidence_path),
                        ("figure", figure_path)):
        print(f"  {label:<18} {path}")
    return 0


def _demo_figure(gt_path, mesh_path, png_path):
    """The carved mesh beside the ground truth, shaded, from two viewpoints (PNG)."""
    import trimesh

    from .figures import mesh_figure
    return mesh_figure({"ground truth": trimesh.load(gt_path, force="mesh"),
                        "carved": trimesh.load(mesh_path, force="mesh")}, png_path)


def main(argv=None):
    """Entry point of the ``shadowcarve`` command; returns the exit status."""
    import warnings
    # numba finds an old TBB on some systems and falls back to another threading layer
    warnings.filterwarnings("ignore", message="The TBB threading layer requires")
    parser = _build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    try:
        return args.func(args)
    except InputError as err:
        print(f"shadowcarve {args.command}: error: {err}", file=sys.stderr)
        return 2
    except OSError as err:
        print(f"shadowcarve {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"shadowcarve {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
