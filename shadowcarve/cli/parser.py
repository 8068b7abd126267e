"""The argument parser: every command's options, and nothing else."""

import argparse
import difflib
import re
import sys

from .. import __version__
from ..bounds import EXPERIMENTS
from ..io.codecs import COMPRESSIONS, DEFAULT_COMPRESSION
from ..pipeline import METHODS
from . import commands

__all__ = ["build_parser", "add_import_args", "BUILT_IN"]

#: the commands of this package (the others are plug-ins, loaded when asked for)
BUILT_IN = ("carve", "backproject", "compare", "calibrate", "bounds", "info", "convert", "import",
            "view")

VOLUME = ("XMIN", "YMIN", "ZMIN", "XMAX", "YMAX", "ZMAX")


class Parser(argparse.ArgumentParser):
    """argparse with every negative number (``-1e300``, ``-.5``, ``-inf``) taken as a value,
    no abbreviated options, and errors in one line with a "did you mean" where a command,
    an option or a choice was mistyped."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **dict(kwargs, allow_abbrev=False))
        self._negative_number_matcher = re.compile(
            r"^-(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$|^-(inf|infinity|nan)$", re.IGNORECASE)

    def parse_known_args(self, args=None, namespace=None):
        args = list(sys.argv[1:] if args is None else args)
        for action in self._actions:     # an option whose value is optional: a token it
            accepts = getattr(action.type, "accepts", None)     # cannot take is no value
            for i in range(len(args) - 1, -1, -1) if accepts else ():
                if args[i] in action.option_strings and (i + 1 == len(args) or
                                                          not accepts(args[i + 1])):
                    args.insert(i + 1, str(action.const))
        return super().parse_known_args(args, namespace)

    def parse_args(self, args=None, namespace=None):
        args, extra = self.parse_known_args(args, namespace)
        if extra:              # an unknown option: the command's own parser names it
            getattr(args, "subparser", self).error(f"unrecognized arguments: "
                                                   f"{' '.join(extra)}")
        return args

    def error(self, message):
        words = re.findall(r"'([^']*)'|(-[-\w]+)", message.split("(choose from")[0])
        wrong = [a or b for a, b in words][-1] if words and "required" not in message else ""
        known = [s for a in self._actions for s in a.option_strings if s.startswith("--")] + [
            c for a in self._actions for c in (a.choices or ()) if isinstance(c, str)]
        close = [k for k in known if wrong.startswith("--") and k.startswith(wrong)][:3] or \
            difflib.get_close_matches(wrong, known, n=1)
        hint = (f"; did you mean {' or '.join(close)}?" if close else
                f" (see {self.prog} --help)")
        self.exit(2, f"{self.prog}: error: {message}{hint}\n")


def _command(sub, name, func, help, description):
    p = sub.add_parser(name, help=help, description=description)
    p.set_defaults(func=func, subparser=p)
    return p


_OUTPUTS = (
    (("-o", "--out"), dict(required=True, metavar="MESH"), "output mesh (.ply .obj .stl .glb "
     ".off); carve of several stacks: an existing folder"),
    ("--voxels", dict(metavar="OUT.ply"), "also write the occupied voxels (Open3D VoxelGrid)"),
    ("--no-tof", dict(action="store_true"), "intensity only: sum each transient over time"),
    ("--alpha", dict(type=float), "radiance scale alpha (photons m^2); default: estimated"))

_CALIBRATE = ("--calibrate", dict(choices=("auto", "none", "time", "full"), default="auto"),
              "self-calibration from the direct pulses (docs/calibration.md): auto (default) "
              "corrects what the data determine clearly; time: the delay and detector "
              "offsets; full: also the spot positions; none: as written")

_GRID = (
    (("-r", "--resolution"), dict(type=int, metavar="N"), "voxels along the longest side "
     "of the volume (default 128; fewer on sparse detectors, or below 10 photons a ray)"),
    ("--volume", dict(type=float, nargs=6, metavar=VOLUME), "box to reconstruct, metres "
     "(default: the stack's volume_min/max, else the space between the walls)"),
    ("--smooth", dict(type=float, metavar="VOXELS"), "Gaussian smoothing (sigma, voxels) "
     "before marching cubes; 0: none (default 1 for carving, 0 for backprojection)"),
    ("--irf", dict(metavar="FILE.npz"), "measured instrument response (fields response, "
     "bin_width, t_first; docs/format.md); overrides the stack's"),
    ("--no-verify", dict(action="store_true"), ".npz stack: skip the CRC-32 check of the "
     "counts (one pass, about 1 s per 500 MB)"),
    (("-q", "--quiet"), dict(action="store_true"), "no progress bars"), _CALIBRATE)


def _add_reconstruction_args(p, out=True, many=False):
    """STACK (``many``: one or more), the outputs and gating options (with ``out``), grid
    and smoothing."""
    p.add_argument("stack", metavar="STACK", nargs="+" if many else None, help="stack "
                   "(.npz, .h5), tal capture or .mat" + ("; several: --out is a folder, a "
                   "NAME.ply each and carve.json" if many else ""))
    _add_table(p, (_OUTPUTS if out else ()) + _GRID + (("--scheduler", dict(
        default="sync"), "several stacks: sync (one after another, default), threads, "
        "processes, local (a Dask LocalCluster) or a Dask scheduler's address"),) * many)


def footprint(value):
    """``--footprint``'s value: a scale, ``auto``, or ``none``/``thin`` (None)."""
    if value.lower() in ("auto", "none", "thin"):
        return {"thin": None, "none": None}.get(value.lower(), "auto")
    return float(value)


def _takes_footprint(value):
    try:
        footprint(value)
        return True
    except ValueError:
        return False


footprint.accepts = _takes_footprint


_FOOTPRINT = ("--footprint", dict(type=footprint, nargs="?", const=1.0, default="auto",
                                 metavar="SCALE|auto|none"),
              "thick rays: each ray is the cone from its spot to its detector pixel (SCALE x "
              "half the detector spacing at the wall; 1 without a value); none: thin rays; "
              "auto (default): thick where the voxels are finer than the rays' spacing")


_CARVE = (  # flag, argparse keywords, help
    ("--method", dict(choices=sorted(n for n, m in METHODS.items() if m.command == "carve"),
                      default="auto"), "auto: carve, or fit the whole transient "
     "where over 0.5 %% of the rays are unsure (likelihood, plus the carving's surface it allows)"),
    ("--reference", dict(metavar="EMPTY_STACK"), "a capture of the empty scene (same geometry, "
     "patterns, bins): expected unoccluded counts are taken from it"),
    ("--gate-sigmas", dict(type=float, default=3.0), "gate half-width in IRF standard "
     "deviations (default 3)"),
    ("--min-evidence", dict(type=float, default=3.0, metavar="NATS"), "log-likelihood ratio a "
     "ray needs to be called lit or shadowed; weaker rays are unknown (default 3)"),
    ("--ambient", dict(choices=("detector",)), "dark / ambient level estimated per detector and "
     "measurement from every bin outside the pulses (default: per measurement)"),
    ("--evidence", dict(metavar="OUT.npz"), "also write per-voxel lit/shadow/unobserved arrays "
     "and per-ray decisions"),
    ("--mode", dict(choices=("auto", "exact", "robust"), default="auto"), "exact visual hull, "
     "or robust probabilistic carving; auto (default): robust for photon counts with unsure "
     "decisions, else exact"),
    ("--lit-radius", dict(type=float, default=0.5, metavar="VOXELS"), "a lit ray carves a voxel "
     "only within this distance of its centre (default 0.5)"),
    ("--min-support", dict(type=int, default=3, metavar="RAYS"), "remove occupied fragments "
     "that fewer than RAYS shadowed rays cross alone (default 3, 0 keeps everything)"),
    ("--unconstrained", dict(choices=("midway", "inner", "hull"), default="midway"), "space "
     "no ray can carve (umbra flares): midway (default) between the tightest solid the "
     "shadowed rays pin down and the visual hull; inner: that solid, better where the object "
     "ends at edges the rays graze (boxes, plates facing the walls), worse for round ones; "
     "hull: keep it all. Objects that differ only there give the same stack (docs/carving.md)"),
    ("--miss-prob", dict(type=float, default=0.01, metavar="P"), "robust: probability floor "
     "that a ray decided lit is shadowed (default 0.01)"),
    ("--false-alarm", dict(type=float, default=0.85, metavar="P"), "robust: probability that "
     "a ray through an empty voxel is shadowed (default 0.85)"),
    ("--prior", dict(type=float, default=0.5, metavar="P"), "robust: prior occupancy "
     "(default 0.5)"),
    ("--threshold", dict(type=float, default=0.5, metavar="P"), "robust: posterior occupancy "
     "above which a voxel is kept (default 0.5)"))

_BACKPROJECT = (
    ("--volume-out", dict(metavar="F.npy"), "also write f (nx, ny, nz) as .npy"),
    ("--threshold", dict(type=float), "threshold on f (default 0.9 x its 99.9th percentile)"),
    ("--solver", dict(choices=("bp", "pgd", "lsq"), default="bp"), "bp: normalised "
     "backprojection; pgd / lsq: least squares with bounds [0, 1], started from it"),
    ("--iterations", dict(type=int, default=20), "iterations of pgd / lsq (default 20)"))


def _add_table(p, table):
    for flag, keywords, text in table:
        p.add_argument(*(flag if isinstance(flag, tuple) else (flag,)), help=text, **keywords)


def add_import_args(p, info=False):
    """Options for inputs that do not hold everything a stack needs (tal, .mat)."""
    _add_table(p, (
        ("--irf-fwhm", dict(type=float, metavar="SECONDS"), "tal/.mat input: IRF FWHM in "
         "seconds (default: what a shadowcarve-written tal keeps, else one time bin)"),
        ("--laser-origin", dict(type=float, nargs=3, metavar=("X", "Y", "Z")), "tal/.mat "
         "input: laser position g, metres, replacing tal's laser_xyz (.mat: 0 0 0)"),
        ("--camera-origin", dict(type=float, nargs=3, metavar=("X", "Y", "Z")), "tal/.mat "
         "input: SPAD position h, metres, replacing tal's sensor_xyz (.mat: 0 0 0)"),
        ("--align", dict(choices=("exact", "nearest")), "tal input without the legs |l-g|, "
         "|s-h|: exact (default) needs whole bins, nearest rounds (<= half a bin)"
         + ("; info uses nearest" if info else ""))))


_BOUNDS = (  # flag, argparse keywords, help
    ("--scheduler", dict(default="local"), "local (a Dask LocalCluster, default), threads, "
     "processes, sync, or the address of an existing Dask scheduler"),
    ("--repeats", dict(type=int, default=3), "random detector placements per configuration "
     "(default 3; two-bounce is deterministic and runs once)"),
    ("--seed", dict(type=int, default=0), "sweep seed"),
    ("--sensors", dict(nargs="+", metavar="NAME|SECONDS"), "sensors to sweep: streak (2 ps), "
     "spad (50 ps), iccd (200 ps), pmd (1000 ps), a jitter in seconds (e.g. 30e-12), or, "
     "for two-bounce, intensity"),
    ("--detectors", dict(type=int, nargs="+", metavar="N"), "numbers of virtual detectors "
     "to sweep (relay wall)"),
    ("--snr-db", dict(type=float, nargs="+", metavar="DB"), "SNRs to sweep (localization, "
     "detectors)"),
    ("--snr", dict(type=float, metavar="RATIO"), "linear SNR for photometric and two-bounce "
     "(default 10)"),
    ("--measurements", dict(type=int, nargs="+", metavar="K"), "numbers of multiplexed "
     "measurements to sweep (two-bounce; spots grouped strided, default 60 30 15 8 4 2 1)"),
    ("--placement", dict(choices=("random", "grid")), "virtual detector placement on the "
     "relay wall (default random)"),
    ("--wall-points", dict(metavar="FILE"), "a relay wall of any shape: (N, 3) points in "
     "metres (.npy, or text rows 'x y z'); detectors are drawn from them"),
    ("--source", dict(type=float, nargs=3, metavar=("X", "Y", "Z")), "virtual source on the "
     "relay wall, metres (default 0 0 0)"),
    ("--grid", dict(type=int, metavar="N"), "voxels per side of the cube"),
    ("--rows", dict(type=int, metavar="M"), "rows equalised to by repetition (default 80000)"),
    ("--geometry", dict(metavar="STACK"), "two-bounce: take spots, detectors, origins and "
     "volume from a stack file (your own setup)"),
    ("--quick", dict(action="store_true"), "a small sweep (seconds)"),
    (("-q", "--quiet"), dict(action="store_true"), "no progress bar"))


def _add_bounds_args(p):
    p.add_argument("--experiment", required=True, choices=tuple(EXPERIMENTS),
                   help="; ".join(f"{k}: {e.summary}" for k, e in EXPERIMENTS.items()))
    p.add_argument("--json", required=True, metavar="OUT.json", help="results")
    p.add_argument("--png", metavar="OUT.png", help="also plot the results")
    _add_table(p, _BOUNDS)


def build_parser(plugins=None):
    """The ``shadowcarve`` parser; ``plugins`` maps command names to loaded plug-ins
    (callables that add their sub-parser: ``plugin(subparsers)``)."""
    parser = Parser(prog="shadowcarve", description="Two-bounce (shadow-based) "
                    "non-line-of-sight imaging from SPAD transient stacks. Units: metres and "
                    "seconds.")
    parser.add_argument("--version", action="version", version=f"shadowcarve {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    for register in (plugins or {}).values():
        register(sub)
    _reconstruction_commands(sub)
    _file_commands(sub)
    return parser


def _reconstruction_commands(sub):
    p = _command(sub, "carve", commands.carve, "carve a voxel grid and mesh (main job)",
                 "Gate each segment l -> s into a lit / shadowed / unknown ray (time of "
                 "flight), carve the rays' visual hull and write a watertight mesh (metres).")
    _add_reconstruction_args(p, many=True)
    _add_table(p, (_FOOTPRINT,) + _CARVE)
    p = _command(sub, "backproject", commands.backproject, "backprojection and a mesh",
                 "Backproject the shadow transient I_s = alpha I0_hat - I, normalised per "
                 "voxel (f in [0, 1]), threshold and mesh it.")
    _add_reconstruction_args(p)
    _add_table(p, _BACKPROJECT)
    p = _command(sub, "compare", commands.compare, "every method, scored against a mesh",
                 "Reconstruct as carve does with the same options (first row), then "
                 "carving and backprojection with time of flight and intensity only, each "
                 "once; score each mesh against the ground truth and write report.json, "
                 "report.md, figures and report.html (a self-contained page with an "
                 "interactive 3D view).")
    _add_reconstruction_args(p, out=False)
    _add_table(p, (
        ("--gt", dict(required=True, metavar="GT_MESH"), "ground-truth mesh"),
        ("--report", dict(required=True, metavar="DIR"), "output folder"),
        ("--samples", dict(type=int, default=100_000), "surface samples per mesh (100000)"),
        ("--taus", dict(type=float, nargs="+", metavar="METRES"), "F-score thresholds, "
         "metres (default 0.005 0.01 0.02)"), _FOOTPRINT) +
        tuple(row for row in _CARVE if row[0] != "--evidence") + (
        ("--solver", dict(choices=("bp", "pgd", "lsq"), default="bp"), "backprojection rows: "
         "bp (default), pgd or lsq (see backproject --help)"),))


def _file_commands(sub):
    p = _command(sub, "calibrate", commands.calibrate, "estimate and correct a stack's timing, "
                 "spots and bad points", "Estimate the delay, detector offsets, spot positions "
                 "and bad detector points from the stack's direct pulses and write the "
                 "corrected stack (docs/calibration.md).")
    p.add_argument("stack", metavar="STACK", help="stack (.npz, .h5), tal capture or .mat")
    _add_table(p, ((("-o", "--out"), dict(required=True, metavar="CALIBRATED"), "corrected "
                    "stack (.npz .h5)"), ("--png", dict(metavar="RESIDUALS.png"), "also plot "
                   "the arrival-time residuals per spot"), ("--irf-out", dict(metavar="IRF.npz"),
                   "also the response measured from the pulses (one spot per measurement; "
                   "for --irf)")) + _GRID[4:])
    p = _command(sub, "bounds", commands.bounds, "linear-systems performance bounds "
                 "(second paper)", "What a setup can recover, with the papers' claims checked "
                 "(docs/bounds.md).")
    _add_bounds_args(p)
    p = _command(sub, "info", commands.info, "print a stack's geometry, sizes and time "
                 "range", "Validate and describe a stack (.npz, .h5), a tal capture or a .mat "
                 "file (shown as the stack it converts to).")
    p.add_argument("stack", metavar="FILE")
    add_import_args(p, info=True)
    _add_table(p, _GRID[4:])
    p = _command(sub, "convert", commands.convert, "convert between stacks, tal captures "
                 "and .mat", "Read IN (stack, tal or .mat), validate it and write OUT as a "
                 "stack or a tal capture (field mapping: docs/interop.md).")
    p.add_argument("input", metavar="IN")
    p.add_argument("output", metavar="OUT")
    add_import_args(p)
    _add_table(p, (
        ("--from", dict(dest="from_fmt", choices=("stack", "tal", "mat")), "format of IN "
         "(default: detected)"),
        ("--to", dict(dest="to_fmt", choices=("stack", "tal")), "format of OUT (default: .npz "
         "-> stack, .h5 -> stack from tal/.mat; needed for HDF5 from a stack)"),
        ("--dtype", dict(), "tal output: stored dtype of H (default: the counts'; y-tal's "
         "reconstructions expect float32)")))
    p.add_argument("--compression", choices=COMPRESSIONS, help=f"HDF5 output: codec of the "
                   f"counts (default none; synth writes {DEFAULT_COMPRESSION}; tal: gzip, lzf)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p = _command(sub, "import", commands.import_, "build a stack from a setup file and "
                 "PicoQuant .ptu / .phu files", "Read a setup file (docs/capture.md) and the "
                 "instrument files it names, check them, and write a stack.")
    p.add_argument("setup", metavar="SETUP", help="setup file (.yaml, .yml, .json)")
    _add_table(p, (
        (("-o", "--out"), dict(required=True, metavar="STACK"), "output stack (.h5, .hdf5, "
         ".npz)"),
        ("--bin-width", dict(type=float, metavar="SECONDS"), "re-bin: a whole multiple of "
         "the files' TCSPC resolution (T2 time tags: any width >= it); default: the "
         "setup's bin_width, else the resolution"),
        ("--dtype", dict(choices=("uint16", "uint32"), default="uint16"), "stored counts"),
        ("--compression", dict(choices=COMPRESSIONS), f"HDF5 codec of the counts "
         f"(default {DEFAULT_COMPRESSION})"),
        (("-q", "--quiet"), dict(action="store_true"), "no progress bar")))
    p = _command(sub, "view", commands.view, "a PNG of a mesh or a stack, for a quick look",
                 "A mesh from two sides, or a stack's setup, counts and one transient.")
    p.add_argument("path", metavar="MESH_OR_STACK",
                   help="a mesh (.ply .obj .stl .glb .gltf .off) or a stack, tal capture or "
                        ".mat file")
    p.add_argument("--png", required=True, metavar="OUT.png", help="output PNG")
    _add_table(p, _GRID[5:])
