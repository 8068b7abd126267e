"""One small function per command: read the parsed arguments, call the library, print."""

import os
import sys
import time

from ..errors import InputError, printable
from ..io import convert as convert_file
from ..io import describe, detect_format, import_options, output_set, write_json
from ..io.files import stale_temps
from ..pipeline import (METHODS, calibrate_file, check_outputs, check_volume, photon_line,
                        reconstruct_file, summary, write_reconstruction)
from .flags import flags_in

__all__ = ["carve", "backproject", "compare", "calibrate", "bounds", "info", "convert",
           "view", "import_"]


def _import_args(args):
    return {k: getattr(args, k) for k in ("irf_fwhm", "laser_origin", "camera_origin", "align")}


def _reconstruct_command(args, method, outputs, options):
    """Shared by carve and backproject: check every output first, reconstruct, write."""
    check_outputs({"stack": args.stack, "reference": options.get("reference")}, outputs)
    rec = reconstruct_file(args.stack, method, progress=not args.quiet, **_run_options(args),
                           **options)
    print("\n".join(summary(rec)))
    print("".join(f"note: {flags_in(note, args.subparser)}\n" for note in rec.notes), end="",
          file=sys.stderr)
    if rec.mesh is None:
        param, why, bad_input = rec.empty
        if bad_input:
            raise InputError(param, f"nothing is occupied, so nothing was written: {why}")
        print(flags_in(f"shadowcarve {args.command}: nothing is occupied, so nothing was "
                       f"written: {why}", args.subparser), file=sys.stderr)
        return 1
    for path, what in write_reconstruction(rec, **outputs):
        print(f"wrote {path} ({what})")
    print("time: " + ", ".join(f"{k.replace('_', ' ')} {v:.2f} s"
                               for k, v in rec.timings.items()))
    return 0


def _run_options(args):
    return dict(resolution=args.resolution, volume=check_volume(args.volume),
                tof=not args.no_tof, smooth=args.smooth, response=args.irf,
                verify=not args.no_verify, calibrate=args.calibrate)


def _method_options(args):
    return {k: getattr(args, k) for k in METHODS[args.method].options if hasattr(args, k)}


def carve(args):
    options = _method_options(args)
    if len(args.stack) > 1:
        return _carve_many(args, options)
    args.stack = args.stack[0]
    outputs = {"mesh_path": args.out, "voxels_path": args.voxels, "evidence_path": args.evidence}
    return _reconstruct_command(args, args.method, outputs, options)


def _carve_many(args, options):
    from ..batch import reconstruct_files
    for flag in (f for f in ("voxels", "evidence") if getattr(args, f)):
        raise InputError(flag, "with several stacks only their meshes are written")
    rows = reconstruct_files(args.stack, args.out, args.method, scheduler=args.scheduler,
                             progress=not args.quiet, **_run_options(args), **options)
    for row in rows:
        print(f"{row['stack']}: " + (f"wrote {row['mesh']}" if row["mesh"] else
                                     flags_in(row["error"], args.subparser)))
    print(f"wrote {os.path.join(args.out, 'carve.json')}")
    return 0 if all(r["mesh"] for r in rows) else 1


def backproject(args):
    options = {k: getattr(args, k) for k in METHODS["backproject"].options if hasattr(args, k)}
    outputs = {"mesh_path": args.out, "voxels_path": args.voxels, "field_path": args.volume_out}
    return _reconstruct_command(args, "backproject", outputs, options)


def compare(args):
    from ..report import compare as run_compare, table_lines
    report = run_compare(args.stack, args.gt, args.report, resolution=args.resolution,
                         volume=check_volume(args.volume), n_samples=args.samples,
                         taus=args.taus, progress=not args.quiet, footprint=args.footprint,
                         solver=args.solver, smooth=args.smooth, mode=args.mode,
                         response=args.irf, verify=not args.no_verify,
                         calibrate=args.calibrate, method=args.method,
                         options=_method_options(args))
    print("\n".join(table_lines(report)))
    print("".join(f"note: {text}\n" for text in report["warnings"]), end="", file=sys.stderr)
    for path in report["written"]:
        print(f"wrote {path}")
    return 0


def calibrate(args):
    print("\n".join(calibrate_file(args.stack, args.out, args.png, args.calibrate,
                                   not args.quiet, not args.no_verify, args.irf_out)))
    return 0


def bounds(args):
    from .. import bounds as sweep
    check_outputs({"geometry": args.geometry, "wall_points": args.wall_points},
                  {"json": (args.json, (".json",)), "png": (args.png, (".png",))})
    t = time.perf_counter()
    result = sweep.run(
        args.experiment, scheduler=args.scheduler, quick=args.quick, seed=args.seed,
        repeats=args.repeats, progress=not args.quiet, sensors=args.sensors,
        detector_counts=args.detectors, snrs_db=args.snr_db, measurements=args.measurements,
        grid=args.grid, n_rows=args.rows, snr=args.snr, placement=args.placement,
        source=args.source, geometry=args.geometry, wall_points=args.wall_points)
    with output_set():                      # the JSON and the figure together, or none
        write_json(result, args.json)
        if args.png:
            sweep.plot(result, args.png)
    print("\n".join(sweep.table_lines(result)))
    print(f"wrote {args.json} ({result['tasks']} runs in {time.perf_counter() - t:.1f} s, "
          f"scheduler {args.scheduler})" + (f"\nwrote {args.png}" if args.png else ""))
    return 0


def info(args):
    opts = import_options(detect_format(args.stack), info=True, **_import_args(args))
    print(printable("\n".join(describe(args.stack, verify=not args.no_verify, **opts))))
    print(printable(photon_line(args.stack, **opts)))
    for path in stale_temps(os.path.dirname(os.path.abspath(args.stack))):
        print(printable(f"note: {path} is left from a killed write; it can be removed"),
              file=sys.stderr)
    return 0


def convert(args):
    fmt, t = args.from_fmt or detect_format(args.input), time.perf_counter()
    try:
        info = convert_file(args.input, args.output, from_fmt=args.from_fmt,
                            to_fmt=args.to_fmt, compression=args.compression, dtype=args.dtype,
                            progress=not args.quiet, **import_options(fmt, **_import_args(args)))
    except InputError as err:      # without --to, the one to_fmt error: HDF5 from a stack
        if err.param != "to_fmt" or args.to_fmt is not None:
            raise
        raise InputError("to_fmt", f"{err.detail.split('; say which')[0]}; say which with "
                                   f"--to stack or --to tal") from None
    print(f"{info['summary']} in {time.perf_counter() - t:.1f} s")
    return 0


def import_(args):
    from ..io.capture import import_capture
    check_outputs({"setup": args.setup}, {"out": (args.out, (".h5", ".hdf5", ".npz"))})
    summary = import_capture(args.setup, args.out, bin_width=args.bin_width, dtype=args.dtype,
                             compression=args.compression, progress=not args.quiet)
    print("\n".join(summary.lines()))
    return 0


def view(args):
    from ..figures import view as draw
    check_outputs({"path": args.path}, {"png": (args.png, (".png",))})
    print(f"wrote {draw(args.path, args.png)}")
    return 0
