"""The first paper's MATLAB ``.mat`` files (import only) -> transient stacks.

The file read by the first paper's code (``scipy.io.loadmat``): ``trans`` multiplexed
transients on a detector grid described by ``img_wall_center`` / ``img_wall_size``,
``l_coords`` the spots, ``t_min`` / ``t_res`` metres of path. The field mapping is in
``docs/interop.md``. SciPy (and h5py for v7.3 files) is imported when a file is read.
"""

import os
import struct
import zlib

import numpy as np

from ..errors import InputError
from ..geometry import SPEED_OF_LIGHT, Geometry
from ._hdf5_checks import open_h5, read_small
from .files import not_a_file
from .registry import Format, register
from .stack import SENSOR_FIELDS, TransientStack, sensor_from_fields

__all__ = ["read_mat", "mat_header", "mat_version", "MAT_FIELDS"]

#: The variables of the first paper's file.
MAT_FIELDS = ("trans", "H", "W", "t_min", "t_res", "img_wall_center", "img_wall_size",
              "l_coords")


def mat_version(path):
    """'5' (or 4), '7.3' from the 128-byte MATLAB header, None if there is none."""
    with open(path, "rb") as fh:
        head = fh.read(128)
    if head.startswith(b"MATLAB 7.3 MAT-file"):
        return "7.3"
    if head.startswith(b"MATLAB 5.0 MAT-file"):
        return "5"
    return None


def _load_mat(path):
    """The variables of a MATLAB file (v5 via scipy, v7.3 via h5py), MATLAB shapes."""
    import scipy.io  # lazy: only .mat files need SciPy
    try:
        return scipy.io.loadmat(path), "5"
    except NotImplementedError:            # v7.3: HDF5 with MATLAB's column-major arrays
        import h5py  # lazy: only v7.3 files need it
        out = {}
        with open_h5(path, "mat file") as f:
            for name in MAT_FIELDS + SENSOR_FIELDS:
                if name in f and isinstance(f[name], h5py.Dataset):
                    out[name] = np.asarray(read_small(f[name], name, path)).T
        return out, "7.3"
    except (ValueError, TypeError, OSError, EOFError, IndexError, KeyError, OverflowError,
            struct.error, zlib.error, UnicodeDecodeError) as err:
        raise InputError(f"mat file '{path}': not a readable MATLAB file "
                         f"({type(err).__name__}: {err})") from None
    except MemoryError:
        raise InputError(f"mat file '{path}': declares arrays larger than the memory "
                         f"available; not a usable MATLAB file") from None


def mat_header(path):
    """Lines describing a ``.mat`` file's own fields (for ``shadowcarve info``)."""
    data, version = _load_mat(str(path))
    lines = [f"  mat version  {version}"]
    for name in MAT_FIELDS:
        v = data.get(name)
        desc = "missing" if v is None else (f"{np.ravel(v)[:3].tolist()}" if np.size(v) <= 3
                                            else f"{np.shape(v)} {np.asarray(v).dtype}")
        lines.append(f"  mat {name:<16} {desc}")
    return lines


def _mat_scalar(data, name, path, integer=False):
    v = np.asarray(data[name])
    if v.size != 1 or v.dtype.kind not in "iuf":
        raise InputError(f"mat file '{path}': field '{name}': expected one number, found "
                         f"shape {v.shape} dtype {v.dtype}")
    x = float(v.reshape(()))
    if not np.isfinite(x):
        raise InputError(f"mat file '{path}': field '{name}': expected a finite number, "
                         f"found {x}")
    if integer:
        if x != int(x) or x < 1:
            raise InputError(f"mat file '{path}': field '{name}': expected a whole "
                             f"number >= 1, found {x}")
        return int(x)
    return x




def _mat_real(data, name, path):
    """A field as float64; InputError unless it holds real numbers."""
    v = np.asarray(data[name])
    if v.dtype.kind not in "biuf":
        raise InputError(f"mat file '{path}': field '{name}': expected real numbers, found "
                         f"dtype {v.dtype}")
    return v.astype(float)


def _mat_sizes(data, path):
    """The checked grid sizes, times and counts: ``(W, H, t_min, t_res, trans)``."""
    n_v = _mat_scalar(data, "H", path, integer=True)      # detectors along z
    n_u = _mat_scalar(data, "W", path, integer=True)      # detectors along y
    t_min = _mat_scalar(data, "t_min", path)
    t_res = _mat_scalar(data, "t_res", path)
    if t_res <= 0:
        raise InputError(f"mat file '{path}': field 't_res': expected metres > 0, found "
                         f"{t_res}")
    trans = np.asarray(data["trans"])
    if trans.ndim != 3 or trans.shape[:2] != (n_u, n_v) or trans.shape[2] < 1:
        raise InputError(f"mat file '{path}': field 'trans': expected shape (W, H, T) = "
                         f"({n_u}, {n_v}, T) (the authors' loader pairs trans[a, b] with "
                         f"the detector at y_a, z_b; H x W only when H == W), found "
                         f"{trans.shape}")
    if trans.dtype.kind not in "iuf":
        raise InputError(f"mat file '{path}': field 'trans': expected numbers, found dtype "
                         f"{trans.dtype}")
    return n_u, n_v, t_min, t_res, trans


def _mat_wall(data, path):
    """``(centre, size, spots)``: the detector wall's centre and size, the spots (m)."""
    centre = _mat_real(data, "img_wall_center", path).reshape(-1)
    if centre.shape != (3,):
        raise InputError(f"mat file '{path}': field 'img_wall_center': expected 3 "
                         f"numbers, found shape {np.shape(data['img_wall_center'])}")
    size = _mat_real(data, "img_wall_size", path).reshape(-1)
    if size.size not in (1, 2) or not np.all(size > 0):
        raise InputError(f"mat file '{path}': field 'img_wall_size': expected one size "
                         f"> 0 (metres; or two, along y and z), found {size.tolist()}")
    spots = _mat_real(data, "l_coords", path)
    if spots.ndim != 2 or spots.shape[1] != 3:
        raise InputError(f"mat file '{path}': field 'l_coords': expected (L, 3), found "
                         f"{spots.shape}")
    return centre, size, spots


def _mat_geometry(wall, grid, laser_origin, camera_origin, path):
    """The Geometry, detectors exactly as the authors' code places them."""
    centre, size, spots = wall
    n_u, n_v = grid
    size_y, size_z = (size[0], size[0]) if size.size == 1 else (size[0], size[1])
    # exactly the authors' construction (linspace edge to edge, y flipped)
    y_locs = np.flip(np.linspace(centre[1] - size_y / 2, centre[1] + size_y / 2, n_u))
    z_locs = np.linspace(centre[2] - size_z / 2, centre[2] + size_z / 2, n_v)
    det_z, det_y = np.meshgrid(z_locs, y_locs)                       # (W, H)
    detectors = np.stack([np.full((n_u, n_v), centre[0]), det_y, det_z], axis=2)
    detectors = detectors.reshape(-1, 3)
    normals = {}
    side = np.sign(np.mean(spots[:, 0]) - centre[0])
    if side != 0:
        normals["detector_normals"] = np.tile([side, 0.0, 0.0], (len(detectors), 1))
        if np.all(spots[:, 0] == spots[0, 0]):
            normals["laser_normals"] = np.tile([-side, 0.0, 0.0], (len(spots), 1))
    origin = lambda v: np.zeros(3) if v is None else np.asarray(v, float)  # noqa: E731
    try:
        return Geometry(laser_origin=origin(laser_origin),
                        camera_origin=origin(camera_origin), laser_points=spots,
                        detector_points=detectors, detector_grid=(n_u, n_v), **normals)
    except InputError as err:
        raise InputError(f"mat file '{path}': {err}") from None


def read_mat(path, irf_fwhm=None, laser_origin=None, camera_origin=None):
    """Read the first paper's MATLAB ``.mat`` (as its code loads it) as a stack.

    The layout is that of the authors' loader (``scipy.io.loadmat``; see
    ``docs/interop.md``): ``trans`` is one multiplexed measurement, every ``l_coords``
    spot on (patterns = one row of ones); the detectors lie on the plane
    ``x = img_wall_center[0]``, ``W`` of them along y from ``+size/2`` down to
    ``-size/2`` and ``H`` along z from ``-size/2`` up to ``+size/2`` about the centre
    (edges included), and ``trans[a, b]`` is the detector ``(y_a, z_b)``, so ``trans``
    must be ``(W, H, T)`` (the same as ``(H, W, T)`` when ``H == W``); the code rounds
    ``(path - t_min) / t_res`` to the nearest bin, so bin ``i`` is centred on
    ``t_min + i * t_res``.

    Parameters
    ----------
    path : str
        MATLAB v5 (``scipy.io.savemat``) or v7.3 (HDF5) file.
    irf_fwhm : float, optional
        Seconds; the file has none. Default one bin (``t_res / c``). A measured response
        is read from the optional variables ``irf_response`` (at the file's bin width)
        and ``irf_t_first`` (seconds), and ``laser_cycles`` likewise.
    laser_origin, camera_origin : (3,) float, optional
        Metres; default ``(0, 0, 0)``, where the authors' code puts both.

    Returns
    -------
    stack : TransientStack
        ``(1, W*H, T)`` counts in the stored dtype, detector index ``a * H + b``
        (``detector_grid = (W, H)``); extra fields ``mat_*`` keep the file's values.
    """
    path = str(path)
    if not os.path.isfile(path):
        raise InputError(f"mat file '{path}': {not_a_file(path)}")
    data, version = _load_mat(path)
    missing = [n for n in MAT_FIELDS if n not in data]
    if missing:
        raise InputError(f"mat file '{path}': field '{missing[0]}' missing (expected "
                         f"{', '.join(MAT_FIELDS)}); not the first paper's format")
    n_u, n_v, t_min, t_res, trans = _mat_sizes(data, path)
    centre, size, spots = wall = _mat_wall(data, path)
    geometry = _mat_geometry(wall, (n_u, n_v), laser_origin, camera_origin, path)
    bin_width = t_res / SPEED_OF_LIGHT
    t0 = (t_min - t_res / 2) / SPEED_OF_LIGHT
    extra = {"mat_t_min": np.float64(t_min), "mat_t_res": np.float64(t_res),
             "mat_img_wall_center": centre, "mat_img_wall_size": size,
             "mat_version": np.array(version)}
    response, cycles = _mat_sensor(data, bin_width, path)
    return TransientStack(geometry=geometry, patterns=np.ones((1, len(spots)), np.uint8),
                          transients=trans.reshape(1, n_u * n_v, trans.shape[2]),
                          bin_width=bin_width, t0=t0,
                          irf_fwhm=bin_width if irf_fwhm is None else irf_fwhm,
                          extra=extra, source=path, response=response, laser_cycles=cycles)


def _mat_sensor(data, bin_width, path):
    """(response, laser_cycles) from the optional variables ``irf_response`` (sampled at
    the file's bins), ``irf_t_first`` (seconds) and ``laser_cycles``; None where absent."""
    fields = {}
    for name in SENSOR_FIELDS:
        if name in data:
            v = np.asarray(data[name])
            scalar = name != "irf_response" and v.size == 1
            fields[name] = v.reshape(()) if scalar else v.reshape(-1)
    try:
        return sensor_from_fields(fields, bin_width)
    except InputError as err:
        raise InputError(f"mat file '{path}': {err}") from None


# ---------------------------------------------------------------------------------------
# in the registry of input formats (read only)

def _claims(path, h5):
    if mat_version(path) is None:
        raise InputError(f"input file '{path}': no MATLAB 5.0 / 7.3 MAT-file header; not "
                         f"a MATLAB .mat file")
    return True


def _read(path, verify, options):
    return read_mat(path, **options)


register(Format(name="mat", family="mat",
                label="the first paper's MATLAB .mat, shown as the stack it converts to",
                noun="MATLAB .mat", extensions=(".mat",), claims=_claims, read=_read,
                options=("irf_fwhm", "laser_origin", "camera_origin"), header=mat_header))
