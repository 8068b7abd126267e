"""Atomic file output: write to a temporary file beside the target, then rename.

A reader never sees a half-written file, and a failed write leaves nothing behind.
"""

import contextlib
import json
import os
import tempfile

from ..errors import InputError

__all__ = ["atomic_path", "new_temp_path", "publish", "write_json"]


def new_temp_path(path):
    """A new empty temporary file in the folder of ``path``, with the same extension."""
    folder = os.path.dirname(os.path.abspath(str(path)))
    if not os.path.isdir(folder):
        raise InputError(f"output path '{path}': folder {folder} does not exist")
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=os.path.splitext(str(path))[1],
                               dir=folder)
    os.close(fd)
    return tmp


def publish(tmp, path):
    """Move a finished temporary file onto ``path`` with the usual permissions."""
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    os.replace(tmp, str(path))


@contextlib.contextmanager
def atomic_path(path):
    """Context manager yielding a temporary path that becomes ``path`` on success.

    Examples
    --------
    >>> with atomic_path("mesh.ply") as tmp:          # doctest: +SKIP
    ...     mesh.export(tmp)
    """
    tmp = new_temp_path(path)
    try:
        yield tmp
        publish(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_json(payload, path, indent=1):
    """Write ``payload`` (JSON-serialisable; NumPy arrays and scalars become lists and
    numbers) to ``path`` atomically."""
    def plain(value):
        if hasattr(value, "tolist"):
            return value.tolist()
        raise TypeError(f"not JSON serialisable: {type(value).__name__}")
    with atomic_path(path) as tmp:
        with open(tmp, "w") as fh:
            json.dump(payload, fh, indent=indent, default=plain)
