"""The registry of input formats: each format module describes itself here.

A :class:`Format` says how a file of that format is recognised (its extensions, and a
look at its content), how it is read as a :class:`~shadowcarve.io.stack.TransientStack`,
which reading options it takes, what ``shadowcarve info`` prints of its own fields, and
how a stack is written in it (None: read only). :mod:`.stackfile`, :mod:`.tal` and
:mod:`.mat` call :func:`register` when imported; :mod:`.formats` detects, reads, converts
and describes through :func:`formats` and :func:`get`, with no list of formats of its own.
"""

from dataclasses import dataclass
from typing import Callable, Optional

from ..errors import InputError

__all__ = ["Format", "register", "formats", "get", "family", "READ_OPTIONS", "H5_EXTENSIONS"]

#: the extensions of HDF5 files (a stack or a tal capture: their content tells)
H5_EXTENSIONS = (".h5", ".hdf5")
#: the reading options of formats that do not hold everything a stack needs
READ_OPTIONS = ("irf_fwhm", "laser_origin", "camera_origin", "align")


@dataclass(frozen=True)
class Format:
    """One input format.

    Attributes
    ----------
    name : str
        What :func:`~shadowcarve.io.detect_format` returns (``'stack-h5'``, ``'tal'``).
    family : str
        The name ``read_any(fmt=...)`` and ``convert(to_fmt=...)`` take (``'stack'``).
    label : str
        How ``shadowcarve info`` names it.
    noun : str
        How a conversion's summary names it.
    extensions : tuple of str
        Lower-case file extensions, with the dot.
    claims : callable
        ``claims(path, h5)`` -> bool: whether the file is of this format (``h5`` the
        open HDF5 file for an HDF5 extension, else None); raises InputError where the
        content says it is this format but broken.
    read : callable
        ``read(path, verify, options)`` -> TransientStack (``options`` among
        ``options``).
    options : tuple of str
        The reading options it takes (of :data:`READ_OPTIONS`).
    header : callable, optional
        ``header(path)`` -> list of str: its own fields, for ``shadowcarve info``.
    write : callable, optional
        ``write(stack, path, compression, dtype, progress)``; None: read only.
    write_dtype : bool
        Whether ``write`` takes a stored dtype of the counts.
    """

    name: str
    family: str
    label: str
    noun: str
    extensions: tuple
    claims: Callable
    read: Callable
    options: tuple = ()
    header: Optional[Callable] = None
    write: Optional[Callable] = None
    write_dtype: bool = False


_REGISTRY = {}


def register(fmt):
    """Add a :class:`Format` (once per name; its module calls this when imported)."""
    if fmt.name in _REGISTRY and _REGISTRY[fmt.name] != fmt:
        raise ValueError(f"format {fmt.name!r} is registered twice")
    _REGISTRY[fmt.name] = fmt
    return fmt


def formats():
    """The registered formats, in the order they were registered."""
    return tuple(_REGISTRY.values())


def get(name):
    """The :class:`Format` called ``name``; InputError (field ``fmt``) otherwise."""
    if name not in _REGISTRY:
        raise InputError("fmt", f"expected one of {', '.join(_REGISTRY)}, found {name!r}")
    return _REGISTRY[name]


def family(name, field="fmt"):
    """The formats of a family (``'stack'``: its ``.npz`` and HDF5 files) or of a name;
    InputError naming ``field`` otherwise."""
    found = [f for f in _REGISTRY.values() if name in (f.name, f.family)]
    if not found:
        names = list(dict.fromkeys(f.family for f in _REGISTRY.values()))
        raise InputError(field, f"expected one of {', '.join(names)}, found {name!r}")
    return found
