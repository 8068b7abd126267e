"""``shadowcarve synth`` and ``shadowcarve demo``: the synthesizer's commands, plugged into
the ``shadowcarve`` command through the entry-point group ``shadowcarve.commands``.

They live here so that the reconstruction library never imports the synthesizer.
"""

import os
import shutil
import time

import numpy as np

from shadowcarve.errors import InputError
from shadowcarve.figures import mesh_figure
from shadowcarve.geometry import (MAX_BINS, MAX_COORDINATE, MIN_SPOT_DETECTOR, check_timing,
                                  path_times, radiance_weights)
from shadowcarve.io import (COMPRESSIONS, DEFAULT_COMPRESSION, ground_truth_paths,
                            output_set, read_any, read_irf, stack_format_of)
from shadowcarve.io.files import readable_path
from shadowcarve.memory import check_allocation, format_bytes
from shadowcarve.pipeline import check_outputs, reconstruct, summary, write_reconstruction
from shadowcarve.report import load_ground_truth, report_reconstructions, table_lines
from shadowcarve.response import Response

from .render import alpha_for_photons, synthesize, time_window
from .scenes import SCENES, load_scene, place_in_volume
from .setups import TwoWallSetup, grouped_patterns

__all__ = ["register_synth", "register_demo", "synth_from_options"]

#: synth's options and their defaults (the demo uses them as they are)
DEFAULTS = dict(scene="mannequin", multiplex=None, multiplex_order="strided", photons=1000.0,
                dark=0.002, noiseless=False, seed=0, bin_width=8e-12, irf_fwhm=128e-12,
                laser_grid=(10, 6), detector_grid=(80, 55), wall_gap=1.2, fill=0.6,
                no_fit=False, lambertian=False, irf=None, irf_tail=None, hide_irf=False,
                laser_cycles=None, compression=None, sync_delay=0.0, skew=0.0, spot_error=0.0,
                dead=0.0, hot=0.0, echo=0.0)


def _add_synth_args(p):
    d = DEFAULTS
    p.add_argument("--scene", default=d["scene"],
                   help=f"built-in scene ({', '.join(SCENES)}) or a mesh file trimesh reads "
                        f"(default: mannequin)")
    p.add_argument("--measurements", "--multiplex", dest="multiplex", type=int, metavar="K",
                   default=None,
                   help="number of measurements K: the L spots are split into K groups and "
                        "each measurement has one group on, so about L/K spots are on at "
                        "once (default: K = L, one spot per measurement; 1 = all spots at "
                        "once, fully multiplexed). --multiplex is the old name")
    p.add_argument("--multiplex-order", choices=("strided", "contiguous"),
                   default=d["multiplex_order"],
                   help="how spots are grouped (strided: spots k, k+K, ... together)")
    for flag, kind, meta, text in (
            ("--photons", float, "N", "expected photons of the mean unoccluded segment "
                                      "(default 1000)"),
            ("--dark", float, "D", "expected dark/ambient counts per bin and detector "
                                   "(default 0.002)"),
            ("--seed", int, "S", "seed of the photon noise (default 0)"),
            ("--bin-width", float, "SECONDS", "time bin width in seconds (default 8e-12)"),
            ("--irf-fwhm", float, "SECONDS", "FWHM of the Gaussian instrument response in "
                                             "seconds (default 128e-12)"),
            ("--wall-gap", float, "METRES", "distance between the walls (default 1.2)"),
            ("--fill", float, "FRACTION", "largest extent of the object relative to the "
                                          "volume's smallest side (default 0.6)")):
        p.add_argument(flag, type=kind, metavar=meta, help=text,
                       default=d[flag[2:].replace("-", "_")])
    p.add_argument("--noiseless", action="store_true",
                   help="write expected counts (float32) instead of a Poisson draw")
    p.add_argument("--laser-grid", type=int, nargs=2, default=d["laser_grid"],
                   metavar=("NU", "NV"), help="laser spots along y and z (default 10 6)")
    p.add_argument("--detector-grid", type=int, nargs=2, default=d["detector_grid"],
                   metavar=("NU", "NV"), help="detector points along y and z (default 80 55)")
    p.add_argument("--no-fit", action="store_true",
                   help="keep a mesh file's own scale and position (metres)")
    p.add_argument("--lambertian", action="store_true",
                   help="include Lambertian cosine factors at both walls")
    p.add_argument("--irf", metavar="FILE.npz", default=d["irf"],
                   help="render with a measured instrument response (fields response, "
                        "bin_width, t_first; docs/format.md) instead of the Gaussian")
    p.add_argument("--irf-tail", type=float, nargs=2, metavar=("W", "TAU"),
                   default=d["irf_tail"],
                   help="render with a SPAD-like response: the Gaussian of --irf-fwhm "
                        "convolved with a fraction W in an exponential tail of TAU seconds")
    p.add_argument("--hide-irf", action="store_true",
                   help="do not store the rendering response in the stack (it then says "
                        "only irf_fwhm, like an uncalibrated sensor)")
    p.add_argument("--laser-cycles", type=int, metavar="N", default=d["laser_cycles"],
                   help="first-photon histograms of N laser cycles each (pile-up; stored "
                        "in the stack) instead of Poisson counts")
    p.add_argument("--compression", choices=COMPRESSIONS, default=d["compression"],
                   help=f".h5 output: codec of the counts (default {DEFAULT_COMPRESSION}: "
                        f"about 25x smaller than uncompressed, nearly as fast to gate; "
                        f"docs/format.md). A .npz stack is always uncompressed")
    for flag, meta, text in (
            ("--sync-delay", "SECONDS", "instrument flaw: the written t0 is this much later "
                                        "than the true start of bin 0 (default 0)"),
            ("--skew", "SECONDS", "instrument flaw: per-detector timing skews of this rms "
                                  "(zero mean; default 0)"),
            ("--spot-error", "METRES", "instrument flaw: spots rendered this far (rms) from "
                                       "the written positions, within their wall (default 0)"),
            ("--dead", "FRACTION", "instrument flaw: this fraction of the detectors records "
                                   "nothing (default 0)"),
            ("--hot", "FRACTION", "instrument flaw: this fraction of the detectors has 0.5 "
                                  "extra dark counts per bin (default 0)"),
            ("--echo", "ALBEDO", "the object's echoes: light scattered by the object (of "
                                 "this Lambertian albedo, 0-1) on to the detectors added "
                                 "(default 0: none)")):
        p.add_argument(flag, type=float, metavar=meta, help=text,
                       default=DEFAULTS[flag[2:].replace("-", "_")])
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")


def _flaws(o, geometry):
    """The instrument flaws of synth's options (data_synth.flaws), or None."""
    from .flaws import Flaws
    for name in ("skew", "spot_error", "dead", "hot", "echo"):
        if not (np.isfinite(o[name]) and o[name] >= 0):
            raise InputError(name, f"expected a number >= 0, found {o[name]}")
    if o["echo"] > 1:
        raise InputError("echo", f"expected an albedo in [0, 1], found {o['echo']}")
    if o["dead"] + o["hot"] > 1:
        raise InputError("hot", f"expected dead + hot <= 1, found {o['dead'] + o['hot']}")
    if not np.isfinite(o["sync_delay"]):
        raise InputError("sync_delay", f"expected seconds, found {o['sync_delay']}")
    if not any(o[n] for n in ("sync_delay", "skew", "spot_error", "dead", "hot", "echo")):
        return None
    return Flaws.random(geometry, o["seed"], sync_delay=o["sync_delay"], skew_rms=o["skew"],
                        spot_error_rms=o["spot_error"], dead_fraction=o["dead"],
                        hot_fraction=o["hot"], echo_albedo=o["echo"])


def _compression(out, compression):
    """The codec of a stack written to ``out``: ``compression``, or by default
    DEFAULT_COMPRESSION for HDF5 and none for ``.npz`` (memory-mapped)."""
    if compression is not None:
        return compression
    return DEFAULT_COMPRESSION if stack_format_of(out) == "h5" else "none"


def _check(options):
    for name in ("laser_grid", "detector_grid"):
        nu, nv = options[name]
        if nu < 1 or nv < 1:
            raise InputError(name, f"expected two integers >= 1, found {nu} {nv}")
    for name in ("wall_gap", "bin_width", "irf_fwhm", "photons"):
        if not (np.isfinite(options[name]) and options[name] > 0):
            raise InputError(name, f"expected a number > 0, found {options[name]}")
    if not MIN_SPOT_DETECTOR <= options["wall_gap"] <= MAX_COORDINATE:
        raise InputError("wall_gap", f"expected metres between {MIN_SPOT_DETECTOR:g} and "
                                     f"{MAX_COORDINATE:g}, found {options['wall_gap']:g}")
    if not 0 <= options["seed"] < 2 ** 63:
        raise InputError("seed", f"expected an integer in [0, 2^63), found {options['seed']}")
    check_timing(options["bin_width"], 0.0, options["irf_fwhm"])
    if not (np.isfinite(options["dark"]) and options["dark"] >= 0):
        raise InputError("dark", f"expected counts per bin >= 0, found {options['dark']}")
    if not 0 < options["fill"] <= 1:
        raise InputError("fill", f"expected a fraction in (0, 1], found {options['fill']}")
    if options["irf"] is not None and options["irf_tail"] is not None:
        raise InputError("irf_tail", "give irf or irf_tail, not both")
    if options["laser_cycles"] is not None and options["laser_cycles"] < 1:
        raise InputError("laser_cycles", f"expected an integer >= 1, found "
                                         f"{options['laser_cycles']}")
    L = options["laser_grid"][0] * options["laser_grid"][1]
    S = options["detector_grid"][0] * options["detector_grid"][1]
    # per segment: visibility, times, weights, amplitudes; per point: xyz and normals
    check_allocation("laser_grid", L * S * 33 + (L + S) * 48,
                     f"{L} spots x {S} detectors")


def _response(options):
    """The rendering response of synth's options, or None (the Gaussian)."""
    if options["irf"] is not None:
        return read_irf(options["irf"])
    if options["irf_tail"] is not None:
        weight, tau = options["irf_tail"]
        try:
            return Response.spad(options["irf_fwhm"], options["bin_width"], weight, tau)
        except InputError as err:            # W and TAU are the two values of irf_tail
            raise InputError("irf_tail", f"{err.param}: {err.detail}") from None
    return None


#: the largest expected count per bin that NumPy's Poisson sampler (and uint64) takes
MAX_RATE = 1e18


def _check_window(o, geometry, patterns, out, response=None):
    """Refuse a time window or a photon count that cannot be rendered, before rendering."""
    t0, n_bins = time_window(path_times(geometry), o["bin_width"], o["irf_fwhm"],
                             response=response)
    param = "irf_fwhm" if o["irf_fwhm"] > 0.25 * n_bins * o["bin_width"] else "bin_width"
    if not n_bins <= MAX_BINS:
        raise InputError(param, f"the time window needs {n_bins:.3g} bins, at most "
                                f"{MAX_BINS}")
    S = geometry.n_detectors
    check_allocation(param, 3 * 8 * S * n_bins, f"a measurement of {S} detectors x "
                                                 f"{n_bins} bins")
    size = len(patterns) * S * n_bins * (4 if o["noiseless"] else 2)
    free = shutil.disk_usage(os.path.dirname(os.path.abspath(str(out)))).free
    if size > free:
        raise InputError(param, f"the stack of {len(patterns)} x {S} x {n_bins} counts needs "
                                f"{format_bytes(size)} on disk, {format_bytes(free)} free")
    amps = alpha_for_photons(geometry, o["photons"]) * radiance_weights(geometry)
    top = max(float(amps[np.flatnonzero(p)].sum(axis=0).max()) for p in patterns)
    if not top + o["dark"] <= MAX_RATE:
        param = "dark" if o["dark"] > top else "photons"
        raise InputError(param, f"expected counts up to {MAX_RATE:g} per bin, found up "
                                f"to {top + o['dark']:.3g} (lower {param})")


def synth_from_options(out, progress=True, **options):
    """Synthesise a stack from synth's options (see :data:`DEFAULTS`) into ``out``.

    Returns
    -------
    info : dict
        As :func:`data_synth.render.synthesize`.
    """
    o = dict(DEFAULTS, **options)
    _check(o)
    scene = o["scene"] if o["scene"] not in SCENES else None
    gt = ground_truth_paths(out)
    check_outputs({"scene": scene}, {"out": (out, (".npz", ".h5", ".hdf5")),
                                     "ground-truth mesh": (gt["mesh"], None),
                                     "true visibility": (gt["visibility"], None)})
    setup = TwoWallSetup.scaled(o["wall_gap"], laser_grid=tuple(o["laser_grid"]),
                                detector_grid=tuple(o["detector_grid"]),
                                bin_width=o["bin_width"], irf_fwhm=o["irf_fwhm"])
    geometry = setup.geometry(lambertian=o["lambertian"])
    mesh = load_scene(o["scene"])
    if not (o["no_fit"] and o["scene"] not in SCENES):
        mesh = place_in_volume(mesh, geometry.volume_min, geometry.volume_max, o["fill"])
    elif np.abs(mesh.vertices).max() > MAX_COORDINATE:
        raise InputError("scene", f"'{o['scene']}' with no_fit: expected metres within "
                                  f"{MAX_COORDINATE:g} m of the origin, found vertices "
                                  f"{np.abs(mesh.vertices).max():.3g} m away (millimetres?)")
    mesh.merge_vertices()                # in metres now (read_mesh merges below 1e9 only)
    K = geometry.n_spots if o["multiplex"] is None else o["multiplex"]
    try:
        patterns = grouped_patterns(geometry.n_spots, K, o["multiplex_order"])
    except ValueError as err:
        raise InputError("multiplex", str(err).split(": ", 1)[-1]) from None
    response = _response(o)
    _check_window(o, geometry, patterns, out, response)
    return synthesize(mesh, geometry, out, patterns=patterns, photons=o["photons"],
                      dark=o["dark"], noiseless=o["noiseless"], seed=o["seed"],
                      bin_width=o["bin_width"], irf_fwhm=o["irf_fwhm"], progress=progress,
                      response=response, record_response=not o["hide_irf"],
                      laser_cycles=o["laser_cycles"],
                      compression=_compression(out, o["compression"]),
                      flaws=_flaws(o, geometry))


def _cmd_synth(args):
    t = time.perf_counter()
    options = {k: getattr(args, k) for k in DEFAULTS}
    info = synth_from_options(args.out, progress=not args.quiet, **options)
    print(f"wrote {info['paths']['stack']} ({info['n_bins']} bins of "
          f"{args.bin_width * 1e12:g} ps from t0 = {info['t0'] * 1e9:.4f} ns, {info['dtype']}, "
          f"{100 * info['lit_fraction']:.1f}% of segments lit) in "
          f"{time.perf_counter() - t:.1f} s")
    print(f"wrote {info['paths']['mesh']} (ground-truth mesh)")
    print(f"wrote {info['paths']['visibility']} (true visibility, (L, S) bool)")
    return 0


def _cmd_demo(args):
    t = time.perf_counter()
    outputs = {"mesh_path": os.path.join(args.out, "carved.ply"),
               "voxels_path": os.path.join(args.out, "carved_voxels.ply"),
               "evidence_path": os.path.join(args.out, "carved_evidence.npz")}
    with output_set() as files:     # every output of the demo appears, or none changes
        files.make_folder(args.out)
        info = synth_from_options(os.path.join(args.out, "scene.h5"), progress=not args.quiet)
        print(f"synthesised the default scene in {time.perf_counter() - t:.1f} s")
        paths = info["paths"]
        t = time.perf_counter()
        with read_any(readable_path(paths["stack"])) as stack:
            rec = reconstruct(stack, "carve", progress=not args.quiet)    # the defaults
            if rec.mesh is None:
                raise InputError("the demo's carving is empty")
            print(f"carved it in {time.perf_counter() - t:.1f} s: " + "; ".join(summary(rec)))
            write_reconstruction(rec, **outputs)
            truth = load_ground_truth(paths["mesh"])
            figure = mesh_figure({"ground truth": truth, "carved": rec.mesh},
                                 os.path.join(args.out, "carved.png"))
            report = report_reconstructions({"carve": rec}, stack, paths["stack"],
                                            paths["mesh"], os.path.join(args.out, "report"),
                                            progress=not args.quiet)
    print("\n".join(table_lines(report)))
    print("demo outputs:")
    for label, path in (("transient stack", paths["stack"]),
                        ("ground-truth mesh", paths["mesh"]),
                        ("true visibility", paths["visibility"]),
                        ("carved mesh", outputs["mesh_path"]),
                        ("carved voxel grid", outputs["voxels_path"]),
                        ("carving evidence", outputs["evidence_path"]),
                        ("picture", figure),
                        ("report (open in a browser)", report["written"][2])):
        print(f"  {label:<26} {path}")
    return 0


def register_synth(subparsers):
    """Add ``synth`` to the ``shadowcarve`` command's sub-parsers."""
    p = subparsers.add_parser(
        "synth", help="synthesise a transient stack from a mesh",
        description="Render two-bounce shadow transients of a scene between two walls "
                    "(exact ray casting, Gaussian IRF integrated over bins, Poisson noise) "
                    "and write the stack, the ground-truth mesh (.gt.ply) and the true "
                    "visibility (.visibility.npy) beside it.")
    p.add_argument("-o", "--out", required=True, metavar="STACK",
                   help=f"output .h5 (compressed, {DEFAULT_COMPRESSION} by default) or .npz "
                        f"(uncompressed, memory-mapped)")
    _add_synth_args(p)
    p.set_defaults(func=_cmd_synth, subparser=p)


def register_demo(subparsers):
    """Add ``demo`` to the ``shadowcarve`` command's sub-parsers."""
    p = subparsers.add_parser(
        "demo", help="run the main job on the built-in default scene",
        description="Synthesise the default scene (a standing figure between two walls, the "
                    "papers' 10 x 6 spots and 80 x 55 detectors, 1000 photons per segment), "
                    "reconstruct it with the default carve command, score it against the "
                    "ground truth and write a picture (carved.png) and an HTML report "
                    "(report/report.html).")
    p.add_argument("-o", "--out", default=os.path.join("out", "demo"), metavar="DIR",
                   help="output folder (default out/demo)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_demo, subparser=p)
