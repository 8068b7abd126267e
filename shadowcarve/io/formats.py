"""Any input format: detection, reading, conversion and the summary ``shadowcarve info``
prints.

The formats are those of :mod:`.registry`, which each format module fills when it is
imported: shadowcarve stacks (``.npz`` / ``.h5``, :mod:`.stackfile`), tal captures
(:mod:`.tal`) and the first paper's ``.mat`` (:mod:`.mat`, import only).
"""

import functools
import os

import numpy as np

from ..errors import InputError
from . import mat, stackfile, tal  # noqa: F401 - each registers its formats
from ._hdf5_checks import open_h5
from .codecs import codec_text
from .files import not_a_file
from .registry import H5_EXTENSIONS, family, formats, get
from .stack import FORMAT, NativeOrder, TransientStack, pattern_kind
from .stackfile import stack_format_of

__all__ = ["FORMATS", "detect_format", "read_any", "convert", "describe", "read_points",
           "opens_paths", "import_options"]

#: What :func:`detect_format` returns: the registered formats.
FORMATS = tuple(f.name for f in formats())


def detect_format(path):
    """Which format a file holds, from its name and its content.

    Parameters
    ----------
    path : str

    Returns
    -------
    fmt : str
        One of :data:`FORMATS` (``'stack-npz'``, ``'stack-h5'``, ``'tal'``, ``'mat'``).

    Raises
    ------
    InputError
        A missing file, an unknown extension, or a file of none of these formats.
    """
    path = str(path)
    ext = os.path.splitext(path)[1].lower()
    if os.path.isdir(path) or (os.path.exists(path) and not os.path.isfile(path)):
        raise InputError(f"input file '{path}': {not_a_file(path)}")
    candidates = [f for f in formats() if ext in f.extensions]
    if not candidates:
        raise InputError(f"input file '{path}': unknown extension {ext!r}; expected "
                         f"{_extensions_text()}")
    if not os.path.isfile(path):
        raise InputError(f"input file '{path}': {not_a_file(path)}")
    if ext not in H5_EXTENSIONS:
        for fmt in candidates:
            if fmt.claims(path, None):
                return fmt.name
        raise InputError(f"input file '{path}': not a file of format "
                         f"{' or '.join(f.name for f in candidates)}")
    with open_h5(path, "input file") as f:
        for fmt in candidates:
            if fmt.claims(path, f):
                return fmt.name
        keys = sorted(f.keys())
        if "data" in f and "cameraGridPositions" in f:
            raise InputError(f"input file '{path}': a Z-NLOS (HDF5_ZNLOS) dataset; "
                             f"convert it to HDF5_TAL with y-tal first "
                             f"(tal.io.read_capture, then tal.io.write_capture)")
        raise InputError(f"input file '{path}': HDF5 with neither a shadowcarve stack "
                         f"(no 'format' = {FORMAT!r}) nor a tal capture (no 'H' and "
                         f"'H_format'); found {keys[:8]}")


def _extensions_text():
    """The registered extensions and what each holds: ``'.npz (shadowcarve stack), .h5 or
    .hdf5 (shadowcarve stack or tal capture), .mat (MATLAB .mat)'``."""
    groups = {}
    for f in formats():
        groups.setdefault(" or ".join(f.extensions), []).append(f.noun)
    return ", ".join(f"{ext} ({' or '.join(dict.fromkeys(nouns))})"
                     for ext, nouns in groups.items())


def read_any(path, fmt=None, verify=True, **options):
    """Read a stack, a tal capture or a ``.mat`` file as a :class:`TransientStack`.

    Parameters
    ----------
    path : str
    fmt : {None, 'stack', 'tal', 'mat'}
        Format to read; None detects it (:func:`detect_format`).
    verify : bool
        ``.npz`` stacks: check the CRC-32 of the memory-mapped counts
        (:func:`~shadowcarve.io.read_stack`).
    **options
        Passed to :func:`read_tal` or :func:`read_mat` (``irf_fwhm``, ``laser_origin``,
        ``camera_origin``, ``align``); a stack takes none of them.

    Returns
    -------
    stack : TransientStack
    """
    try:
        return _read_kind(path, detect_format(path) if fmt is None else fmt, verify,
                          options)
    except (UnicodeError, RuntimeError, OverflowError) as err:    # a file's structure
        raise InputError(f"input file '{path}': unreadable ({type(err).__name__}: "
                         f"{err})") from None


def opens_paths(func):
    """Let a function of a :class:`TransientStack` (its first argument) take a file's path
    too: the file is read with :func:`read_any`, passed on, and closed after."""
    @functools.wraps(func)
    def wrapper(stack, *args, **kwargs):
        if not isinstance(stack, (str, os.PathLike)):
            if not isinstance(stack, TransientStack):
                raise InputError("stack", f"expected a TransientStack or a file's path, found "
                                          f"{type(stack).__name__}")
            return func(stack, *args, **kwargs)
        with read_any(stack) as opened:
            return func(opened, *args, **kwargs)
    return wrapper


def _read_kind(path, kind, verify, options):
    """:func:`read_any` of a known format (a :data:`FORMATS` name or a family)."""
    found = family(kind)
    fmt = found[0] if len(found) == 1 else next(
        (f for f in found if os.path.splitext(str(path))[1].lower() in f.extensions),
        found[0])
    options = {k: v for k, v in options.items() if v is not None}
    if not fmt.options and options:
        raise InputError(f"options {sorted(options)}: a shadowcarve stack holds these "
                         f"itself; they apply to tal and .mat inputs only")
    return fmt.read(path, verify, {k: v for k, v in options.items() if k in fmt.options})


def _output_format(kind, dst, to_fmt, dtype):
    """The family :func:`convert` writes (``'stack'`` or ``'tal'``), checked."""
    ext = os.path.splitext(dst)[1].lower()
    if to_fmt is None:
        families = list(dict.fromkeys(f.family for f in formats() if ext in f.extensions))
        if not families:
            raise InputError(f"output '{dst}': unknown extension {ext!r}; expected "
                             f"{_extensions_text()}")
        if len(families) > 1 and kind.startswith("stack"):
            raise InputError("to_fmt", f"output '{dst}': an HDF5 file can be a "
                             f"shadowcarve stack or a tal capture; say which: "
                             f"'stack' or 'tal'")
        to_fmt = "stack" if "stack" in families else families[0]
    writers = [f for f in family(to_fmt, "to_fmt") if f.write is not None]
    if not writers:
        raise InputError(f"output '{dst}': {family(to_fmt)[0].noun} is read only "
                         f"(import); write a .npz/.h5 stack or a tal capture")
    if to_fmt == "stack":
        stack_format_of(dst)
    elif ext not in writers[0].extensions:
        raise InputError(f"output '{dst}': a {writers[0].noun} is "
                         f"{' or '.join(writers[0].extensions)}; found {ext!r}")
    if dtype is not None and not writers[0].write_dtype:
        takers = ", ".join(f.noun for f in formats() if f.write_dtype)
        raise InputError("dtype", f"applies to {takers} output only")
    return writers[0].family


def convert(src, dst, from_fmt=None, to_fmt=None, compression=None, dtype=None,
            progress=None, **options):
    """Read ``src`` in any format and write ``dst`` as a stack or a tal capture.

    Parameters
    ----------
    src, dst : str
    from_fmt : {None, 'stack', 'tal', 'mat'}
        None: detected (:func:`detect_format`).
    to_fmt : {None, 'stack', 'tal'}
        None: ``.npz`` -> stack; ``.h5`` / ``.hdf5`` -> stack when ``src`` is tal or mat,
        and an error asking for ``to_fmt`` when ``src`` is a stack (both are HDF5).
    compression : {None, 'none', 'blosc2-lz4', 'blosc2-zstd', 'zstd', 'lz4', 'gzip', 'lzf'}
        HDF5 compression of the counts (:mod:`.codecs`; a tal capture takes None, 'gzip'
        or 'lzf', which y-tal reads without hdf5plugin).
    dtype : numpy dtype, optional
        tal only: stored dtype of ``H``.
    progress : bool or None
        Show a progress bar over measurements.
        None: on a terminal only (:mod:`shadowcarve.progress`).
    **options
        :func:`read_tal` / :func:`read_mat` options.

    Returns
    -------
    info : dict
        ``from``, ``to``, the stack's sizes and a one-line ``summary``.
    """
    src, dst = str(src), str(dst)
    if os.path.realpath(src) == os.path.realpath(dst) or (
            os.path.exists(dst) and os.path.exists(src) and os.path.samefile(src, dst)):
        raise InputError(f"output '{dst}': the same file as the input")
    kind = detect_format(src) if from_fmt is None else from_fmt
    if from_fmt == "stack":
        stack_format_of(src)
    to_fmt = _output_format(kind, dst, to_fmt, dtype)
    out = next(f for f in family(to_fmt) if f.write is not None)
    with read_any(src, None if from_fmt is None else kind, **options) as stack:
        out.write(stack, dst, compression, dtype, progress)
        info = {"from": kind, "to": to_fmt, "K": stack.n_measurements, "L": stack.n_spots,
                "S": stack.n_detectors, "T": stack.n_bins, "dtype": str(stack.transients.dtype)}
    info["summary"] = (f"read {src} ({family(kind)[0].noun}): K = {info['K']} measurements, "
                       f"L = {info['L']} spots, S = {info['S']} detectors, T = {info['T']} "
                       f"bins, {info['dtype']}; wrote {dst} ({out.noun})")
    return info


def _pattern_text(patterns):
    kind = pattern_kind(patterns)
    if kind in ("identity", "permutation"):
        return "one spot per measurement"
    if kind == "multiplexed":
        return "fully multiplexed"
    per = patterns.sum(axis=1)
    return f"grouped, {per.min()}-{per.max()} spots per measurement"


def _storage_text(transients):
    """How a stack file stores its counts (codec and chunks), for :func:`describe`."""
    if isinstance(transients, NativeOrder):
        stored = transients.stored_dtype
        order = {">": "big-endian ", "<": "little-endian "}.get(stored.byteorder, "")
        return (f"{_storage_text(transients.data)}, stored {order}({stored.str}), read as "
                f"{transients.dtype} in the machine's byte order")
    if isinstance(transients, np.memmap):
        return "uncompressed, memory-mapped"
    if isinstance(transients, np.ndarray):
        return "compressed .npz member (deflate), loaded"
    return codec_text(transients)


def _stack_lines(stack):
    """The lines of :func:`describe` about the stack itself."""
    g = stack.geometry
    times = stack.arrival_times()
    grid = f" (grid {g.detector_grid[0]} x {g.detector_grid[1]})" if g.detector_grid else ""
    outside = np.count_nonzero((times < stack.t0) | (times >= stack.t_end))
    lines = [
        f"  measurements K = {stack.n_measurements} ({_pattern_text(stack.patterns)})",
        f"  laser spots  L = {stack.n_spots}",
        f"  detectors    S = {stack.n_detectors}{grid}",
        f"  bins         T = {stack.n_bins} of {stack.bin_width * 1e12:g} ps, "
        f"IRF FWHM {stack.irf_fwhm * 1e12:g} ps, counts {stack.transients.dtype}",
        f"  time window  {stack.t0 * 1e9:.4f} - {stack.t_end * 1e9:.4f} ns",
        f"  arrivals     {times.min() * 1e9:.4f} - {times.max() * 1e9:.4f} ns"
        + (f"  ({outside} of {times.size} outside the window!)" if outside else ""),
        f"  laser origin {np.round(g.laser_origin, 4).tolist()} m, camera origin "
        f"{np.round(g.camera_origin, 4).tolist()} m"]
    for name, pts in (("spots", g.laser_points), ("detectors", g.detector_points)):
        lines.append(f"  {name:<10}   bounds {np.round(pts.min(0), 4).tolist()} - "
                     f"{np.round(pts.max(0), 4).tolist()} m")
    if g.has_volume:
        lines.append(f"  volume       {np.round(g.volume_min, 4).tolist()} - "
                     f"{np.round(g.volume_max, 4).tolist()} m")
    lines += _sensor_lines(stack)
    lines.append(f"  radiance     {g.radiance_model}")
    if stack.extra:
        lines.append(f"  extra fields {', '.join(sorted(stack.extra))}")
    if "tal_align_error" in stack.extra:
        lines.append(f"  tal times    legs |l-g|, |s-h| added in whole bins (timing error "
                     f"<= {float(stack.extra['tal_align_error']) * 1e12:.3g} ps)")
    return lines


def _sensor_lines(stack):
    """The optional sensor fields of a stack, described."""
    lines = []
    if stack.response is not None:
        lo, hi = stack.response.extent(3.0)
        lines.append(f"  response     measured, {stack.response.samples.size} samples from "
                     f"{stack.response.t_first * 1e12:+.1f} ps (3-sigma gate "
                     f"{lo * 1e12:+.0f} to {hi * 1e12:+.0f} ps)")
    if stack.laser_cycles is not None:
        lines.append(f"  pile-up      {stack.laser_cycles} laser cycles per histogram "
                     f"(Coates-corrected before gating)")
    return lines


def import_options(fmt, irf_fwhm=None, laser_origin=None, camera_origin=None, align=None,
                   info=False):
    """Check the options for inputs that do not hold everything a stack needs (tal, .mat)
    and return those :func:`read_any` takes for format ``fmt``.

    Parameters
    ----------
    fmt : str
        A :data:`FORMATS` entry.
    irf_fwhm : float, optional
        Seconds.
    laser_origin, camera_origin : (3,) float, optional
        Metres.
    align : {'exact', 'nearest'}, optional
        tal input only.
    info : bool
        For a description only: tal files whose legs are not whole bins read with
        ``align='nearest'``.

    Returns
    -------
    options : dict
    """
    given = {"irf_fwhm": irf_fwhm, "laser_origin": laser_origin,
             "camera_origin": camera_origin, "align": align}
    takes = family(fmt)[0].options
    if not takes:
        for name, value in given.items():
            if value is not None:
                raise InputError(name, "a shadowcarve stack holds this itself; the option "
                                       "is for tal and .mat inputs")
        return {}
    if irf_fwhm is not None and not (np.isfinite(irf_fwhm) and irf_fwhm > 0):
        raise InputError("irf_fwhm", f"expected seconds > 0, found {irf_fwhm}")
    for name, value in given.items():
        if value is not None and name not in takes:
            users = [f.noun for f in formats() if name in f.options]
            raise InputError(name, f"applies to {' and '.join(users)} input only")
    opts = {k: given[k] for k in takes}
    if "align" in takes:
        opts["align"] = align or ("nearest" if info else None)
    return opts


def describe(path, verify=True, **import_options):
    """The lines ``shadowcarve info`` prints about a file of any format.

    Parameters
    ----------
    path : str
    verify : bool
        Check a ``.npz`` stack's CRC-32 (:func:`read_any`).
    **import_options
        :func:`read_any` options for a tal or ``.mat`` file (``irf_fwhm``,
        ``laser_origin``, ``camera_origin``, ``align``).

    Returns
    -------
    lines : list of str
        The format and size, a tal or ``.mat`` file's own fields, then the stack it
        reads as: sizes, times (seconds shown as ps / ns), geometry (metres).
    """
    fmt = get(detect_format(path))
    size = os.path.getsize(path)
    lines = [f"{path}: {fmt.label}, {size / 2**20:.1f} MiB"]
    if fmt.header is not None:
        lines += fmt.header(path)
    with read_any(path, fmt.name, verify=verify, **import_options) as stack:
        lines += _stack_lines(stack)
        if fmt.family == "stack":
            lines.append(f"  storage      {_storage_text(stack.transients)}")
    return lines


def read_points(path, param):
    """``(N, 3)`` float points (metres) from a ``.npy`` file or a text file of rows x y z.

    ``param`` names the parameter the file was given for, in errors.
    """
    path = str(path)
    if not os.path.isfile(path):
        raise InputError(param, f"'{path}': {not_a_file(path)}")
    try:
        pts = np.load(path) if path.lower().endswith(".npy") else np.loadtxt(path, ndmin=2)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is one input error
        raise InputError(param, f"cannot read '{path}' as .npy or text x y z rows "
                         f"({exc.__class__.__name__})") from None
    pts = np.asarray(pts, float)
    if pts.ndim != 2 or pts.shape[1] != 3 or not np.all(np.isfinite(pts)):
        raise InputError(param, f"expected finite (N, 3) points in metres, found shape "
                         f"{pts.shape}")
    return pts
