"""Atomic file output: write to a temporary file beside the target, then rename.

A reader never sees a half-written file, and a failed write leaves nothing behind. The
temporaries of this process are kept in a registry, so that a signal handler (the command
line installs one for SIGTERM) can remove them: :func:`remove_live_temps`. A temporary's
name carries its process id (``.tmp-<pid>-<random>.<ext>``); one left by a process that
ended (``kill -9``, a power cut) is removed by the next write into the same folder, and
:func:`stale_temps` lists older ones without a process id.
"""

import contextlib
import json
import os
import re
import signal
import tempfile
import threading
import time

from ..errors import InputError

__all__ = ["atomic_path", "new_temp_path", "publish", "write_json", "remove_live_temps",
           "temps_removed_on_sigterm",
           "live_temps", "stale_temps", "remove_dead_temps", "discard"]

#: temporaries of this process not yet published or removed (path strings)
_LIVE = set()
_TEMP_NAME = re.compile(r"^\.tmp-(\d+)-[^/]*$")


def live_temps():
    """The temporaries this process is writing now (paths)."""
    return sorted(_LIVE)


def remove_live_temps():
    """Remove every temporary of this process (for a signal handler); returns them."""
    removed = []
    for tmp in list(_LIVE):
        with contextlib.suppress(OSError):
            os.unlink(tmp)
            removed.append(tmp)
        _LIVE.discard(tmp)
    return removed


def _on_sigterm(signum, frame):
    """SIGTERM: remove our temporaries now, then unwind as for an interrupt."""
    remove_live_temps()
    raise SystemExit(128 + signum)


@contextlib.contextmanager
def temps_removed_on_sigterm():
    """While inside, SIGTERM removes this process's temporaries and raises
    ``SystemExit(143)`` (main thread only); the old handler comes back after."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def _pid_alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError, ValueError):
        return True                       # another user's process (or not ours to judge)
    return True


def remove_dead_temps(folder):
    """Remove the temporaries in ``folder`` whose process has ended; returns them."""
    removed = []
    try:
        names = os.listdir(folder)
    except OSError:
        return removed
    for name in names:
        m = _TEMP_NAME.match(name)
        if m and int(m.group(1)) != os.getpid() and not _pid_alive(int(m.group(1))):
            with contextlib.suppress(OSError):
                os.unlink(os.path.join(folder, name))
                removed.append(os.path.join(folder, name))
    return removed


def stale_temps(folder, age=3600.0):
    """Temporaries (``.tmp-*``) in ``folder`` older than ``age`` seconds whose process
    is unknown or ended: left by an interrupted write, safe to remove."""
    out = []
    try:
        names = os.listdir(folder)
    except OSError:
        return out
    now = time.time()
    for name in names:
        if not name.startswith(".tmp-"):
            continue
        m = _TEMP_NAME.match(name)
        if m and _pid_alive(int(m.group(1))):
            continue
        path = os.path.join(folder, name)
        with contextlib.suppress(OSError):
            if now - os.path.getmtime(path) > age:
                out.append(path)
    return sorted(out)


def new_temp_path(path):
    """A new empty temporary file in the folder of ``path``, with the same extension
    (registered until published or removed)."""
    folder = os.path.dirname(os.path.abspath(str(path)))
    if not os.path.isdir(folder):
        raise InputError(f"output path '{path}': folder {folder} does not exist")
    remove_dead_temps(folder)
    fd, tmp = tempfile.mkstemp(prefix=f".tmp-{os.getpid()}-",
                               suffix=os.path.splitext(str(path))[1], dir=folder)
    os.close(fd)
    _LIVE.add(tmp)
    return tmp


def discard(tmp):
    """Remove a temporary (if it is still there) and forget it."""
    _LIVE.discard(tmp)
    if os.path.exists(tmp):
        os.unlink(tmp)


def publish(tmp, path):
    """Move a finished temporary file onto ``path`` with the usual permissions."""
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    os.replace(tmp, str(path))
    _LIVE.discard(tmp)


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
        discard(tmp)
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
