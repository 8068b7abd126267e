"""``shadowcarve compare``: carving and backprojection side by side, scored, with figures.

I/O and plotting live here, outside the numerical modules. For each method (carving and
backprojection, each with time of flight and intensity only) it reconstructs the stack,
meshes the result, scores the mesh against the ground truth (:mod:`shadowcarve.metrics`),
and the volume against the ground truth's occupancy on the same grid and, when the true
visibility is beside the stack, against the exact visual hull of the rays (the best any
carving can reach). It writes ``report.json``, ``report.md``, PNG figures
(:mod:`shadowcarve.figures`) and ``report.html`` (:mod:`shadowcarve.report_html`).
"""

import os

import numpy as np

from .progress import progress_bar

from .errors import InputError
from .figures import mesh_figure, volume_figure
from .geometry import segments_blocked
from .io import (atomic_path, ground_truth_paths, output_set, read_any, read_irf,
                 write_json)
from .io.files import readable_path
from .memory import check_allocation
from .mesh import read_mesh, write_mesh
from .metrics import (DEFAULT_TAUS, explain_hausdorff, grid_occupancy, surface_metrics,
                      surface_pair, surface_reference, volume_metrics)
from .method import sure_lit
from .pipeline import METHODS as PIPELINE_METHODS
from .pipeline import calibrated, check_outputs, empty_cause, exact_hull, reconstruct
from .report_html import write_html

__all__ = ["METHODS", "compare", "report_reconstructions", "score", "load_ground_truth",
           "table_cells", "table_lines", "report_notes", "truth_agreement",
           "read_true_visibility", "truth_warnings"]

#: a ground truth that blocks fewer of gating's shadowed rays than this, or more of its
#: lit rays, is reported as not casting the stack's shadows (see :func:`truth_agreement`)
TRUTH_MIN_SHADOWED = 0.85
TRUTH_MAX_LIT = 0.08

#: (name, kind, time of flight)
#: compare's rows besides the command's own (label, method, time of flight)
METHODS = (("carve-tof", "carve", True), ("carve-intensity", "carve", False),
           ("backproject-tof", "backproject", True),
           ("backproject-intensity", "backproject", False))


def load_ground_truth(gt_path):
    """The ground-truth mesh (any format trimesh reads, metres), checked (inside an
    output set, one written there and not yet moved into place)."""
    return read_mesh(readable_path(gt_path), "gt_path")


def score(rec, gt, truth, hull=None, n_samples=100_000, taus=DEFAULT_TAUS, pair=None):
    """One table row: a :class:`~shadowcarve.pipeline.Reconstruction` scored against the
    ground truth (surface metrics of its mesh, volume metrics of its occupied voxels
    against ``truth`` and, when given, against the exact visual ``hull``); ``pair``: the
    mesh's :func:`~shadowcarve.metrics.surface_pair`, when already computed."""
    seconds = sum(v for k, v in rec.timings.items() if k != "mesh")
    row = {"seconds": round(seconds, 3), "occupied_voxels": int(rec.occupied.sum())}
    row.update({f"volume_{k}": v for k, v in volume_metrics(rec.occupied, truth).items()})
    if hull is not None:
        row["iou_to_exact_hull"] = volume_metrics(rec.occupied, hull)["iou"]
    if rec.mesh is not None:
        row.update(surface_metrics(rec.mesh, gt, n_samples=n_samples, taus=taus, pair=pair))
    return row


def _explain(rec, gt, truth, hull, n_samples, pair=None):
    """One sentence on what makes a mesh's Hausdorff distance (see
    :func:`shadowcarve.metrics.explain_hausdorff`): with the exact hull, the region the rays
    cannot rule out is the hull's part that is empty in the truth; else the unobserved
    voxels."""
    if hull is not None:
        region, label = hull & ~truth, ("the part of the exact visual hull that is empty in "
                                        "the ground truth: shape no ray of this setup rules "
                                        "out")
    else:
        region, label = rec.unobserved, "voxels no ray constrains"
    return explain_hausdorff(rec.mesh, gt, n_samples=n_samples, unobserved=region,
                             grid=rec.grid, region=label, pair=pair)["summary"]


def _hull_footprint(recs):
    """The ray model of the carving among ``recs`` (radii in metres, or None: thin)."""
    for rec in recs.values():
        if "footprint_m" in rec.settings:
            return rec.settings["footprint_m"]
    return None


def truth_agreement(rays, mesh, blocked=None):
    """How well a ground truth casts a stack's shadows: the share of gating's shadowed rays
    and of the rays it surely lit (:func:`shadowcarve.method.sure_lit`) that the mesh
    blocks (:func:`shadowcarve.geometry.segments_blocked`, exact ray casting).

    Parameters
    ----------
    rays : ShadowRays
        Gating's decisions (``state`` (L, S): +1 lit, -1 shadowed, 0 unknown).
    mesh : trimesh.Trimesh
        The ground truth, metres.
    blocked : (L, S) bool, optional
        The segments ``mesh`` blocks, when already cast for these rays' points.

    Returns
    -------
    agreement : dict
        ``shadowed_blocked`` and ``lit_blocked`` (fractions, None where gating decided no
        such ray). A truth in the stack's frame blocks nearly every shadowed ray and few
        lit ones (0.96-1.0 and 0-0.03 on nine stacks, 5 to 1000 photons, K per spot to
        1); one in another frame, or another object, does not (the un-placed mesh given
        to synth: 0.60 of the shadowed rays, or 0.11 of the lit ones).
    """
    if blocked is None or np.shape(blocked) != rays.state.shape:
        blocked = segments_blocked(mesh, rays.laser_points, rays.detector_points)
    shadowed, lit = rays.state < 0, sure_lit(rays)
    return {"shadowed_blocked": float(blocked[shadowed].mean()) if shadowed.any() else None,
            "lit_blocked": float(blocked[lit].mean()) if lit.any() else None}


def report_reconstructions(recs, stack, stack_path, gt_path, report_dir, n_samples=100_000,
                           taus=None, progress=None, visibility=None, calibration=None,
                           command_row=None):
    """Score reconstructions of one stack and write ``report.json``, ``report.md``,
    ``report.html``, the figures and each method's mesh into ``report_dir``.

    Parameters
    ----------
    recs : dict of str -> Reconstruction
        By method label, all on one grid.
    stack : TransientStack
    stack_path, gt_path : str
        The stack's file (its ``.visibility.npy`` gives the exact hull when present) and
        the ground-truth mesh, metres.
    report_dir : str
        Created if missing.
    n_samples : int
        Surface samples per mesh.
    taus : sequence of float, optional
        F-score thresholds, metres (default 5, 10, 20 mm).
    visibility : (L, S) bool, optional
        The true visibility, when already read (:func:`read_true_visibility`).
    command_row : str, optional
        The label of the row that ``shadowcarve carve`` writes with the same options.
    calibration : Calibration, optional
        The stack's self-calibration (``stack`` is then the stack it corrects): its
        summary goes into the report (:meth:`~shadowcarve.calibration.Calibration.as_dict`).

    Returns
    -------
    report : dict
        What ``report.json`` holds, plus ``written`` (the files written). The files are
        written together: all appear, or none changes (a folder created for them is
        removed again when they fail).
    """
    taus = DEFAULT_TAUS if taus is None else tuple(taus)
    _check_samples(n_samples)
    gt = load_ground_truth(gt_path)
    _check_report_paths(stack_path, gt_path, report_dir, recs)
    if visibility is None:
        visibility = read_true_visibility(stack_path, stack.geometry)
    grid = next(iter(recs.values())).grid
    truth = grid_occupancy(gt, grid)
    g = stack.geometry
    blocked = segments_blocked(gt, g.laser_points, g.detector_points)
    source = f"file {os.path.basename(ground_truth_paths(stack_path)['visibility'])}"
    if visibility is None:
        visibility, source = ~blocked, "ray cast from the ground-truth mesh"
    footprint = _hull_footprint(recs)
    hull = exact_hull(stack.geometry, visibility, grid, footprint)
    with output_set() as files:
        files.make_folder(report_dir)
        return _write_report(recs, stack, stack_path, gt_path, report_dir, n_samples, taus,
                             progress, gt, grid, truth, blocked, source, footprint, hull,
                             calibration, command_row)


def _write_report(recs, stack, stack_path, gt_path, report_dir, n_samples, taus, progress,
                  gt, grid, truth, blocked, source, footprint, hull, calibration,
                  command_row):
    """:func:`report_reconstructions`' scores and files (inside its output set)."""
    rays = next((r.rays for r in recs.values() if r.rays is not None), None)
    agreement = None if rays is None else truth_agreement(rays, gt, blocked)
    warnings = truth_warnings(agreement)
    rows, reference = [], surface_reference(gt, n_samples)     # the truth sampled once
    for name, rec in progress_bar(recs.items(), desc="scoring", show=progress, leave=False):
        pair = None if rec.mesh is None else surface_pair(rec.mesh, gt, n_samples,
                                                          reference=reference)
        row = dict(method=name, **score(rec, gt, truth, hull, n_samples, taus, pair),
                   timings={k: round(v, 3) for k, v in rec.timings.items()})
        if not np.any(rec.occupied):
            row["empty_because"] = empty_cause(rec, stack.geometry)[1].replace("`", "")
        if rec.mesh is not None:
            row["mesh"] = os.path.join(report_dir, f"{name}.ply")
            write_mesh(rec.mesh, row["mesh"])
            row["hausdorff_explained"] = (
                _explain(rec, gt, truth, hull, n_samples, pair) if not warnings else
                "not explained: the ground truth does not cast this stack's shadows, so the "
                "distances compare with a shape that did not make them")
        rows.append(row)
    report = {"stack": str(stack_path), "ground_truth": str(gt_path),
              "resolution": max(grid.shape), "voxel_size_m": grid.voxel_size,
              "grid_shape": list(grid.shape), "surface_samples": n_samples,
              "taus_m": list(taus), "methods": rows,
              "settings": {name: rec.settings for name, rec in recs.items()},
              "exact_hull_rays": "thin" if footprint is None else
              f"thick (radius {footprint[0] * 1e3:.3g} mm at the spot to "
              f"{footprint[1] * 1e3:.3g} mm at the detector)",
              "conventions": CONVENTIONS,
              "one_spot_per_measurement": bool(np.all(stack.patterns.sum(axis=1) == 1))}
    report["exact_hull_iou_to_truth"] = volume_metrics(hull, truth)["iou"]
    report["true_visibility"] = source
    if calibration is not None:
        report["calibration"] = calibration.as_dict()
    if command_row is not None:
        report["command_row"] = command_row
    if agreement is not None:
        report["truth_agreement"] = agreement
    report["warnings"] = warnings
    meshes = {name: rec.mesh for name, rec in recs.items()}
    report["figures"] = [
        _plot_volumes({n: r.occupied for n, r in recs.items()}, truth, hull, grid, report_dir),
        _plot_meshes(meshes, gt, report_dir)]
    write_json(report, os.path.join(report_dir, "report.json"), indent=2)
    with atomic_path(os.path.join(report_dir, "report.md")) as tmp:
        with open(tmp, "w") as fh:
            fh.write(_markdown(report))
    write_html(os.path.join(report_dir, "report.html"), report, meshes, gt, report["figures"],
               table_cells(report), report_notes(report))
    report["written"] = [os.path.join(report_dir, n) for n in (
        "report.json", "report.md", "report.html")] + report["figures"]
    return report


def truth_warnings(agreement):
    """What to tell a user about a ground truth (:func:`truth_agreement`'s result, or
    None): a sentence when it does not cast the stack's shadows, else nothing."""
    shadowed, lit = (agreement or {}).get("shadowed_blocked"), (agreement or {}).get(
        "lit_blocked")
    if shadowed is None or lit is None or (shadowed >= TRUTH_MIN_SHADOWED and
                                           lit <= TRUTH_MAX_LIT):
        return []
    return [f"the ground truth does not cast this stack's shadows: it blocks "
            f"{100 * shadowed:.1f} % of the rays gating shadowed and {100 * lit:.1f} % of "
            f"those it surely lit, so the scores compare the reconstructions with a shape "
            f"that did not make them; is it in the stack's frame, in metres? (synth scales "
            f"and places the mesh it is given, and writes the placed one as NAME.gt.ply)"]


def _check_samples(n_samples):
    """Surface samples per mesh: an integer >= 100 whose samples, distances and KD-trees
    fit in memory (about 200 bytes a sample)."""
    if int(n_samples) != n_samples or n_samples < 100:
        raise InputError("n_samples", f"expected an integer >= 100, found {n_samples}")
    check_allocation("n_samples", 200 * n_samples, f"{n_samples} surface samples per mesh")


def _check_report_paths(stack_path, gt_path, report_dir, labels):
    """No file the report writes may be an input (the stack, the ground truth, the
    visibility beside the stack): refused before any work. A folder that does not exist
    yet holds no input."""
    report_dir = str(report_dir)
    if os.path.exists(report_dir) and not os.path.isdir(report_dir):
        raise InputError("report_dir", f"'{report_dir}' is a file, expected a folder")
    if not os.path.isdir(report_dir):
        return
    vis_path = ground_truth_paths(stack_path)["visibility"]
    names = [f"{name}.ply" for name in labels] + ["volumes.png", "meshes.png",
                                                   "report.json", "report.md", "report.html"]
    check_outputs({"stack_path": stack_path, "gt_path": gt_path,
                   "true visibility": vis_path if os.path.isfile(vis_path) else None},
                  {f"report file {n}": (os.path.join(report_dir, n), None) for n in names})


def read_true_visibility(stack_path, geometry):
    """The true visibility beside a stack (``STEM.visibility.npy``, as ``synth`` writes
    it), checked against the stack's geometry before it is loaded; None when there is no
    such file.

    Parameters
    ----------
    stack_path : str
    geometry : Geometry

    Returns
    -------
    visibility : (L, S) bool or None
        True where segment l -> s is unblocked.
    """
    path = readable_path(ground_truth_paths(stack_path)["visibility"])  # maybe not yet moved
    if not os.path.isfile(path):
        return None
    want = (geometry.n_spots, geometry.n_detectors)
    try:
        with open(path, "rb") as fh:
            version = np.lib.format.read_magic(fh)
            header = (np.lib.format.read_array_header_1_0 if version == (1, 0) else
                      np.lib.format.read_array_header_2_0)
            shape, _, dtype = header(fh)
    except (ValueError, OSError, EOFError, SyntaxError, TypeError) as err:
        raise InputError("visibility", f"'{path}': not a .npy array ({err})") from None
    if tuple(shape) != want or dtype.kind not in "biuf" or dtype.hasobject:
        raise InputError("visibility", f"'{path}': expected a ({want[0]}, {want[1]}) array "
                                       f"of 0/1 or booleans for this stack's spots and "
                                       f"detectors, found shape {tuple(shape)} dtype {dtype}")
    try:
        vis = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as err:
        raise InputError("visibility", f"'{path}': unreadable ({err})") from None
    if vis.dtype.kind != "b" and not np.all((vis == 0) | (vis == 1)):
        raise InputError("visibility", f"'{path}': expected values 0 or 1 (True where the "
                                       f"segment is unblocked), found "
                                       f"{np.unique(vis[(vis != 0) & (vis != 1)])[:3]}")
    return vis.astype(bool)


def compare(stack_path, gt_path, report_dir, resolution=None, volume=None, n_samples=100_000,
            taus=None, progress=None, footprint="auto", solver="bp", smooth=None,
            mode="auto", methods=None, response=None, verify=True, calibrate="auto",
            method="auto", options=None):
    """Reconstruct a stack as ``shadowcarve carve`` does and with the other methods,
    score each against the ground truth and write the report.

    The first row is exactly what :func:`shadowcarve.pipeline.reconstruct` gives with
    ``method`` and ``options`` (``shadowcarve carve`` with the same flags); it is labelled
    by the method it ran (``carve-tof``, ``likelihood``, ``backproject-tof``: ``auto``
    picks carving or the fit from the data). Then each row of :data:`METHODS` that is not
    that one: carving (time of flight and intensity only) and backprojection (both).
    Every row runs once; the likelihood fit only where it is the first row's.

    Parameters
    ----------
    stack_path : str
    gt_path : str
        Ground-truth mesh (any format trimesh reads), metres.
    report_dir : str
        Created if missing.
    resolution : int, optional
        Default: the first row's (:func:`shadowcarve.pipeline.auto_resolution` where it
        carves), every row on that grid.
    volume : ((3,), (3,)), optional
        Metres.
    n_samples : int
        Surface samples per mesh for the surface metrics.
    taus : sequence of float, optional
        F-score thresholds, metres (default 5, 10, 20 mm).
    footprint, mode : optional
        Carving's ray footprint and mode (see :func:`shadowcarve.carve.carve_stack`); the
        exact visual hull is computed with the carving's rays.
    solver : str
        Backprojection solver.
    smooth : float, optional
        Smoothing before marching cubes, voxels (default: each method's own).
    methods : sequence of (label, method, tof), optional
        Run these rows instead (each with ``options`` where its method takes them).
    response : Response or str, optional
        Instrument response (or its ``.npz`` file) that overrides the stack's.
    verify : bool
        Check the stored counts' CRC (:func:`shadowcarve.io.read_any`).
    calibrate : {'auto', 'none', 'time', 'full'}
        The self-calibration (:func:`shadowcarve.pipeline.reconstruct`), estimated once
        for every method; it is in ``report.json`` (``calibration``).
    method : {'auto', 'carve', 'likelihood'}
        The first row's method (see :data:`shadowcarve.pipeline.METHODS`).
    options : dict, optional
        Its options (:func:`shadowcarve.pipeline.reconstruct`); the carving rows take
        those carving accepts, the backprojection rows ``alpha`` (and ``solver``).

    Returns
    -------
    report : dict
        ``command_row``: the label of the first row (None with ``methods``).
    """
    _check_samples(n_samples)
    load_ground_truth(gt_path)                    # a bad mesh fails before any work
    labels = [name for name, _, _ in (METHODS if methods is None else methods)]
    _check_report_paths(stack_path, gt_path, report_dir, labels + ["likelihood"])
    options = dict(options or {}, footprint=footprint, mode=mode)
    response = read_irf(response) if isinstance(response, (str, os.PathLike)) else response
    with read_any(stack_path, verify=verify) as raw:
        stack = raw if response is None else raw.with_response(response)
        visibility = read_true_visibility(stack_path, stack.geometry)   # before any work
        calibration, stack, _ = calibrated(stack, calibrate, progress=progress)
        run = _row_runner(stack, resolution, volume, progress, smooth, options, solver)
        recs, first = _rows(run, method, methods, progress)
        report = report_reconstructions(recs, stack, stack_path, gt_path, report_dir,
                                        n_samples=n_samples, taus=taus, progress=progress,
                                        visibility=visibility, calibration=calibration,
                                        command_row=first)
    return report


def _row_runner(stack, resolution, volume, progress, smooth, options, solver):
    """``run(method, tof)``: one row's reconstruction, with the options its method takes."""
    extra = {} if smooth is None else {"smooth": smooth}

    def run(method, tof, grid_side=None):
        if method == "backproject":          # carving's --threshold is not backprojection's
            own = {"solver": solver, "alpha": options.get("alpha")}
        else:
            own = {k: v for k, v in options.items() if k in PIPELINE_METHODS[method].options}
        return reconstruct(stack, method, resolution=grid_side or resolution, volume=volume,
                           tof=tof, progress=progress, calibrate="none", **extra, **own)
    return run


def _rows(run, method, methods, progress):
    """Every row once: the command's (``method``) first, then the other rows of
    :data:`METHODS` (or ``methods`` alone). Returns the reconstructions by label and the
    label of the command's row (None with ``methods``)."""
    if methods is not None:
        recs, side = {}, None
        for name, kind, tof in progress_bar(methods, desc="compare", show=progress):
            recs[name] = run(kind, tof, side)
            side = side or max(recs[name].grid.shape)       # every row on the first's grid
        return recs, None
    with progress_bar(total=len(METHODS), desc="compare", show=progress) as bar:
        first = run(method, True)
        side = max(first.grid.shape)                 # every row on the command's grid
        bar.update()
        used = str(first.settings.get("method", method)).split()[0]
        label = "likelihood" if used == "likelihood" else f"{used}-tof"
        recs = {label: first}
        for name, kind, tof in METHODS:
            if name not in recs:
                recs[name] = run(kind, tof, side)
                bar.update()
    return recs, label


CONVENTIONS = ("Chamfer-L1 = 0.5 (accuracy + completeness), mean unsquared nearest-neighbour "
               "distances between surface samples, metres; F-score = 2PR/(P+R) of samples "
               "within tau (fraction); volume metrics on voxel centres; iou_to_exact_hull = "
               "IoU to the visual hull of the true visibility on the same grid")


_COLUMNS = [("method", "method", "{}"), ("seconds", "time s", "{:.2f}"),
            ("chamfer_l1", "Chamfer-L1 mm", "{:.1f}"), ("hausdorff", "Hausdorff mm", "{:.1f}"),
            ("fscore@10mm", "F@10mm", "{:.3f}"), ("volume_iou", "IoU", "{:.3f}"),
            ("volume_precision", "precision", "{:.3f}"), ("volume_recall", "recall", "{:.3f}"),
            ("iou_to_exact_hull", "IoU to exact hull", "{:.3f}")]


#: Columns in metres in report.json, shown in millimetres in the tables.
_MM_COLUMNS = ("chamfer_l1", "hausdorff")


def table_cells(report):
    """The report's table as text cells: distances in mm, times in seconds.

    Returns
    -------
    header : list of str
    rows : list of list of str
        One row per method; "-" where a method has no value (no mesh).
    """
    cols = [c for c in _COLUMNS if any(c[0] in r for r in report["methods"])]
    rows = []
    for r in report["methods"]:
        line = []
        for key, _, fmt in cols:
            v = r.get(key)
            if v is None:
                line.append("-")
            else:
                line.append(fmt.format(1e3 * v if key in _MM_COLUMNS else v))
        rows.append(line)
    return [c[1] for c in cols], rows


def table_lines(report):
    """The report's table as aligned text lines (what the CLI prints)."""
    header, rows = table_cells(report)
    cells = [header] + rows
    widths = [max(len(row[i]) for row in cells) for i in range(len(header))]
    return ["  ".join(v.rjust(w) for v, w in zip(row, widths)) for row in cells]


def report_notes(report):
    """The paragraphs under the report's table: units, conventions and what to read into
    the numbers (list of str)."""
    taus = ", ".join(f"{1e3 * t:g}" for t in report["taus_m"])
    notes = ["Chamfer-L1 = 0.5 (accuracy + completeness), mean unsquared nearest-neighbour "
             "distances between surface samples; Hausdorff = the largest such distance "
             "either way; both in millimetres in this table (report.json holds every "
             f"distance in metres, F-scores at tau = {taus} mm). F@10mm = 2PR/(P+R) of "
             "samples within 10 mm (fraction). IoU, precision and recall on voxel centres; "
             "IoU to exact hull = IoU to the visual hull of the true visibility on the same "
             "grid. Time: seconds of reconstruction (meshing and scoring aside)."]
    row = report.get("command_row")
    if row:
        used = report["settings"][row].get("method", row.split("-")[0])
        notes.append(f"{row} is what shadowcarve carve writes with the same options "
                     f"(method {used}); the other rows run once each beside it.")
    cal = report.get("calibration")
    if cal:
        done = ", ".join(cal["applied"]) or "nothing"
        source = (f"whole transients ({cal['rays']} rays lit)"
                  if cal.get("fitted_to") == "transients" else f"{cal['rays']} clear pulses")
        notes.append(f"Self-calibration ({cal['mode']}) from {source}: "
                     f"applied {done}; delay {cal['delay_s'] * 1e12:+.1f} ps, detector offsets "
                     f"rms {cal['detector_offsets_rms_s'] * 1e12:.1f} ps, spots moved rms "
                     f"{cal['spot_move_rms_m'] * 1e3:.1f} mm; {cal['dead']} dead, {cal['hot']} "
                     f"hot and {cal['excluded']} excluded detector points in all.")
    agree = report.get("truth_agreement") or {}
    shadowed, lit = agree.get("shadowed_blocked"), agree.get("lit_blocked")
    if shadowed is not None and lit is not None:
        notes.append(f"The ground-truth mesh blocks {100 * shadowed:.1f} % of the rays "
                     f"gating shadowed and {100 * lit:.1f} % of those it surely lit.")
        for text in truth_warnings(agree):
            notes.append("So " + text[4:] + ".")
    if "exact_hull_iou_to_truth" in report:
        source = report.get("true_visibility", "")
        notes.append(f"The exact visual hull of the true visibility ({source}) reaches IoU "
                     f"{report['exact_hull_iou_to_truth']:.3f} with the ground truth on "
                     f"this grid: the best any carving of these rays can do without a shape "
                     f"prior (the default trims the space no ray constrains).")
    if "exact_hull_rays" in report:
        notes.append(f"Ray model of the exact hull: {report['exact_hull_rays']} rays, the "
                     f"carving's own.")
    for row in report["methods"]:
        if row.get("hausdorff_explained"):
            notes.append(f"{row['method']}: {row['hausdorff_explained']}")
        if row.get("empty_because"):
            notes.append(f"{row['method']}: nothing occupied, no mesh: "
                         f"{row['empty_because']}.")
    if report.get("one_spot_per_measurement"):
        notes.append("Every measurement lights one spot (per-spot patterns): each detector's "
                     "transient then holds the arrival of a single segment, so "
                     "time-of-flight gating and "
                     "intensity-only gating see the same isolated rays and decide them "
                     "alike; carve-tof and carve-intensity then agree. Time of flight "
                     "tells segments apart when several spots are on at once "
                     "(multiplexed patterns).")
    return notes


def _markdown(report):
    header, rows = table_cells(report)
    out = [f"# shadowcarve compare: {os.path.basename(report['stack'])}", "",
           f"Ground truth `{report['ground_truth']}`, grid {report['grid_shape']} of "
           f"{report['voxel_size_m'] * 1e3:.3g} mm, {report['surface_samples']} surface "
           f"samples per mesh.", "",
           "| " + " | ".join(header) + " |",
           "|" + "---|" * len(header)]
    out += ["| " + " | ".join(row) + " |" for row in rows]
    out.append("")
    for note in report_notes(report):
        out += [note, ""]
    for fig in report["figures"]:
        out.append(f"![{os.path.basename(fig)}]({os.path.basename(fig)})")
    out += ["", "Interactive 3D view of the meshes, the table and the figures in one "
                "page: [report.html](report.html)."]
    return "\n".join(out) + "\n"


def _plot_volumes(volumes, truth, hull, grid, folder):
    """Maximum projections of each occupied volume along x, y, z; ground truth outlined."""
    return volume_figure(volumes, truth, grid.origin, grid.upper,
                         os.path.join(folder, "volumes.png"), hull=hull)


def _plot_meshes(meshes, gt, folder):
    """Shaded views of the ground truth and each mesh, from two viewpoints."""
    return mesh_figure({"ground truth": gt, **meshes}, os.path.join(folder, "meshes.png"))
