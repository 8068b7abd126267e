"""The argument parser: every command's options, and nothing else."""

import argparse

from .. import __version__
from ..io.codecs import COMPRESSIONS, DEFAULT_COMPRESSION
from . import commands

__all__ = ["build_parser", "add_import_args"]

VOLUME = ("XMIN", "YMIN", "ZMIN", "XMAX", "YMAX", "ZMAX")


def _command(sub, name, func, help, description):
    p = sub.add_parser(name, help=help, description=description)
    p.set_defaults(func=func, subparser=p)
    return p


def _add_reconstruction_args(p, out=True):
    p.add_argument("stack", metavar="STACK", help="transient stack (.npz, .h5), tal capture "
                                                  "or .mat")
    if out:
        p.add_argument("--out", required=True, metavar="MESH",
                       help="output mesh (.ply .obj .stl .glb .off)")
        p.add_argument("--voxels", metavar="OUT.ply",
                       help="also write the occupied voxels as an Open3D VoxelGrid (PLY)")
    p.add_argument("--resolution", type=int, default=128, metavar="N",
                   help="voxels along the longest side of the volume (default 128)")
    p.add_argument("--volume", type=float, nargs=6, metavar=VOLUME,
                   help="box to reconstruct, metres (default: the stack's volume_min/max, "
                        "else the space between the walls)")
    p.add_argument("--smooth", type=float, default=0.0, metavar="VOXELS",
                   help="Gaussian smoothing of the volume before marching cubes (default 0)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def _add_gating_args(p):
    p.add_argument("--no-tof", action="store_true",
                   help="intensity only: integrate each transient over time (baseline)")
    p.add_argument("--alpha", type=float, default=None,
                   help="radiance scale alpha (photons m^2); default: estimated from data")


def _add_carve_args(p):
    p.add_argument("--reference", metavar="EMPTY_STACK",
                   help="a capture of the empty scene (same geometry, patterns, bins): "
                        "expected unoccluded counts are taken from it")
    p.add_argument("--gate-sigmas", type=float, default=3.0,
                   help="gate half-width in IRF standard deviations (default 3)")
    p.add_argument("--min-evidence", type=float, default=3.0, metavar="NATS",
                   help="log-likelihood ratio a ray needs to be called lit or shadowed; "
                        "weaker rays are unknown and never carve (default 3)")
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
    for flag, default, text in (
            ("--miss-prob", 0.01, "robust: probability floor that a ray decided lit is "
                                  "shadowed"),
            ("--false-alarm", 0.85, "robust: probability that a ray through an empty voxel "
                                    "is shadowed"),
            ("--prior", 0.5, "robust: prior occupancy"),
            ("--threshold", 0.5, "robust: posterior occupancy above which a voxel is kept")):
        p.add_argument(flag, type=float, default=default, help=text)


def _add_backproject_args(p):
    p.add_argument("--volume-out", metavar="F.npy",
                   help="also write the volume f (nx, ny, nz) float as .npy")
    p.add_argument("--threshold", type=float, default=None,
                   help="occupancy threshold on f (default: 0.9 x the 99.9th percentile)")
    p.add_argument("--solver", choices=("bp", "pgd", "lsq"), default="bp",
                   help="bp: normalised backprojection; pgd / lsq: least squares on the "
                        "operator with bounds [0, 1], started from it")
    p.add_argument("--iterations", type=int, default=20,
                   help="iterations of pgd / lsq (default 20)")


def add_import_args(p, info=False):
    """Options for inputs that do not hold everything a stack needs (tal, .mat)."""
    p.add_argument("--irf-fwhm", type=float, default=None, metavar="SECONDS",
                   help="tal/.mat input: IRF FWHM in seconds (neither format has one; "
                        "default: the value a shadowcarve-written tal file keeps, else one "
                        "time bin)")
    for flag, what in (("--laser-origin", "laser (galvo) position g in metres, replacing "
                                          "tal's laser_xyz"),
                       ("--camera-origin", "SPAD (galvo) position h in metres, replacing "
                                           "tal's sensor_xyz")):
        p.add_argument(flag, type=float, nargs=3, default=None, metavar=("X", "Y", "Z"),
                       help=f"tal/.mat input: {what} (.mat default: 0 0 0)")
    p.add_argument("--align", choices=("exact", "nearest"), default=None,
                   help="tal input whose times leave out |l-g| and |s-h| "
                        "(t_accounts_first_and_last_bounces false): exact (default) needs "
                        "each added leg to be whole bins; nearest rounds it (error <= half "
                        "a bin)" + ("; info shows such files with nearest" if info else ""))


EXPERIMENTS = {
    "spectrum": "coherence and singular values vs sensor and detectors (Fig. 2)",
    "localization": "point localisation error vs SNR per sensor, 16 detectors, 21^3 "
                    "candidates, 200 noise realisations (Fig. 3a)",
    "detectors": "the same vs detector count, SPAD (Fig. 3b)",
    "photometric": "albedo MSE of the pseudo-inverse vs detector count, SPAD vs ICCD, 12^3 "
                   "voxels (Fig. 4)",
    "two-bounce": "rank, coherence and occupancy MSE of the shadow operator vs sensor and "
                  "number of multiplexed measurements K"}


def _add_bounds_args(p):
    p.add_argument("--experiment", required=True, choices=tuple(EXPERIMENTS),
                   help="; ".join(f"{k}: {v}" for k, v in EXPERIMENTS.items()))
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


def build_parser(plugins=None):
    """The ``shadowcarve`` parser; ``plugins`` maps command names to loaded plug-ins
    (callables that add their sub-parser: ``plugin(subparsers)``)."""
    parser = argparse.ArgumentParser(
        prog="shadowcarve",
        description="Two-bounce (shadow-based) non-line-of-sight imaging from SPAD "
                    "transient stacks. Units: metres and seconds.")
    parser.add_argument("--version", action="version", version=f"shadowcarve {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for register in (plugins or {}).values():
        register(sub)
    p = _command(sub, "carve", commands.carve, "carve a voxel grid and mesh from a stack "
                 "(main job)", "Gate every segment l -> s of a transient stack into a lit / "
                 "shadowed / unknown shadow ray (time of flight, Poisson likelihood ratios), "
                 "carve the visual hull of the rays on a voxel grid and extract a watertight "
                 "mesh (marching cubes, metres).")
    _add_reconstruction_args(p)
    _add_gating_args(p)
    _add_carve_args(p)
    p = _command(sub, "backproject", commands.backproject, "linear backprojection "
                 "f = A^T I_s and a mesh", "Backproject the shadow transient "
                 "I_s = alpha I0_hat - I with the matrix-free shadow operator, normalise it by "
                 "the light through each voxel (f in [0, 1]: the fraction that is missing), "
                 "threshold and mesh it.")
    _add_reconstruction_args(p)
    _add_gating_args(p)
    _add_backproject_args(p)
    p = _command(sub, "compare", commands.compare, "carving vs backprojection, scored "
                 "against a mesh", "Run carving and backprojection, each with time of flight "
                 "and intensity only, mesh each and score every mesh against the ground truth "
                 "(Chamfer-L1, Hausdorff, F-score, volumetric IoU, IoU to the exact visual "
                 "hull when the true visibility is beside the stack); write report.json, "
                 "report.md and PNG figures.")
    _add_reconstruction_args(p, out=False)
    p.add_argument("--gt", required=True, metavar="GT_MESH", help="ground-truth mesh")
    p.add_argument("--report", required=True, metavar="DIR", help="output folder")
    p.add_argument("--samples", type=int, default=100_000,
                   help="surface samples per mesh (default 100000)")
    p.add_argument("--taus", type=float, nargs="+", default=None, metavar="METRES",
                   help="F-score thresholds in metres (default 0.005 0.01 0.02)")
    p.add_argument("--footprint", type=float, nargs="?", const=1.0, default=None,
                   metavar="SCALE", help="thick rays for carving (see carve --help)")
    p.add_argument("--solver", choices=("bp", "pgd", "lsq"), default="bp",
                   help="backprojection solver (default bp)")
    p = _command(sub, "bounds", commands.bounds, "linear-systems performance bounds "
                 "(second paper)", "Sweep the transport matrix of a setup and report what it "
                 "can recover, with the papers' claims checked against the numbers "
                 "(docs/bounds.md describes each experiment's setup).")
    _add_bounds_args(p)
    p = _command(sub, "info", commands.info, "print a stack's geometry, sizes and time "
                 "range", "Read and validate a file and describe it: a shadowcarve stack "
                 "(.npz, .h5), a tal (y-tal HDF5_TAL) capture (.h5, .hdf5) or the first "
                 "paper's MATLAB .mat; tal and .mat files are shown as the stack they convert "
                 "to (see convert).")
    p.add_argument("stack", metavar="FILE")
    add_import_args(p, info=True)
    p = _command(sub, "convert", commands.convert, "convert between stacks, tal captures "
                 "and .mat", "Read IN (a shadowcarve stack .npz/.h5, a tal HDF5_TAL capture, "
                 "or the first paper's MATLAB .mat), validate it and write OUT as a stack "
                 "(.npz, .h5) or a tal capture (.h5, .hdf5). Formats come from the file names "
                 "and contents, or --from / --to. Field mapping: docs/interop.md.")
    p.add_argument("input", metavar="IN")
    p.add_argument("output", metavar="OUT")
    p.add_argument("--from", dest="from_fmt", choices=("stack", "tal", "mat"),
                   help="format of IN (default: detected)")
    p.add_argument("--to", dest="to_fmt", choices=("stack", "tal"),
                   help="format of OUT (default: .npz -> stack; .h5/.hdf5 -> stack from "
                        "tal or .mat; needed for HDF5 output from a stack)")
    add_import_args(p)
    p.add_argument("--dtype", default=None,
                   help="tal output: stored dtype of H (default: that of the counts; "
                        "y-tal's reconstructions expect float32)")
    p.add_argument("--compression", choices=COMPRESSIONS, default=None,
                   help=f"HDF5 output: codec of the counts (default none; "
                        f"{DEFAULT_COMPRESSION} is what synth writes: small and fast to "
                        f"gate; a tal capture takes gzip or lzf only). See docs/format.md")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return parser
