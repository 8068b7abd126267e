"""Many captures in one command: ``shadowcarve carve A.h5 B.h5 ... --out FOLDER``.

Each stack is reconstructed as :func:`shadowcarve.pipeline.reconstruct_file` does for
one, with the same method and options, and its mesh written to ``FOLDER/NAME.ply``
(``NAME`` the stack file's name without its extension); ``FOLDER/carve.json`` lists
every stack with what was written, its summary, notes and timings. The stacks run as
tasks of :func:`shadowcarve.sweep.run_sweep`: one after another (``'sync'``, the
default: each reconstruction already uses every core), on threads or processes of this
machine, on a local Dask cluster, or on a Dask scheduler's workers (its address). A
stack's result does not depend on the scheduler. A stack that cannot be read or
reconstructed is reported with its message; the others still run.
"""

import os

from .errors import InputError
from .io import write_json

__all__ = ["reconstruct_files", "batch_outputs"]


def batch_outputs(paths, folder):
    """``{stack path: mesh path}`` in ``folder``, checked before any work.

    Raises
    ------
    InputError
        ``out`` not a folder, two stacks of the same name, or a stack given twice.
    """
    folder = str(folder)
    if not os.path.isdir(folder):
        raise InputError("out", f"with several stacks, expected an existing folder for "
                                f"their meshes, found '{folder}'")
    out = {}
    for path in map(str, paths):
        mesh = os.path.join(folder, os.path.splitext(os.path.basename(path))[0] + ".ply")
        if path in out:
            raise InputError("stack", f"'{path}' is given twice")
        clash = [p for p, m in out.items() if m == mesh]
        if clash:
            raise InputError("stack", f"'{clash[0]}' and '{path}' would both write {mesh}; "
                                      f"rename one")
        if os.path.realpath(mesh) == os.path.realpath(path):
            raise InputError("out", f"{mesh} is an input")
        out[path] = mesh
    return out


def _one(path, mesh_path, method, options, seed=None):
    """One stack of :func:`reconstruct_files` (a run_sweep task): a JSON-ready row."""
    from .pipeline import reconstruct_file, summary, write_reconstruction
    del seed                                   # deterministic: no random draws
    row = {"stack": path, "mesh": None, "error": None}
    try:
        rec = reconstruct_file(path, method, progress=False, **options)
        row.update(summary=summary(rec), notes=list(rec.notes),
                   timings={k: round(v, 3) for k, v in rec.timings.items()},
                   vertices=0 if rec.mesh is None else len(rec.mesh.vertices))
        if rec.mesh is None:
            row["error"] = f"nothing is occupied, so nothing was written: {rec.empty[1]}"
        else:
            write_reconstruction(rec, mesh_path=mesh_path)
            row["mesh"] = mesh_path
    except InputError as err:
        row["error"] = str(err)
    return row


def reconstruct_files(paths, folder, method="auto", scheduler="sync", progress=None,
                      n_workers=None, **options):
    """Reconstruct many stacks, a mesh each in ``folder`` (see the module notes).

    Parameters
    ----------
    paths : list of str
        Stack files (any format :func:`shadowcarve.io.read_any` reads).
    folder : str
        An existing folder: ``NAME.ply`` per stack and ``carve.json``.
    method : str
        A key of :data:`shadowcarve.pipeline.METHODS`.
    scheduler : str
        :func:`shadowcarve.sweep.run_sweep`'s: ``'sync'`` (default), ``'threads'``,
        ``'processes'``, ``'local'`` or a Dask scheduler's address.
    progress : bool or None
        A progress bar over the stacks (None: on a terminal only).
    n_workers : int, optional
        Workers of the ``'local'`` cluster (default: the number of cores).
    **options
        :func:`shadowcarve.pipeline.reconstruct_file`'s (resolution, volume, the
        method's options, ...).

    Returns
    -------
    rows : list of dict
        Per stack, in order: ``stack``, ``mesh`` (the path written, or None), ``error``
        (None, or why nothing was written), ``summary``, ``notes``, ``timings``.
    """
    from .sweep import run_sweep
    meshes = batch_outputs(paths, folder)
    tasks = [{"path": p, "mesh_path": m, "method": method, "options": options}
             for p, m in meshes.items()]
    rows = run_sweep(_one, tasks, scheduler=scheduler, progress=progress, n_workers=n_workers)
    write_json({"method": method, "scheduler": scheduler, "stacks": rows},
               os.path.join(str(folder), "carve.json"))
    return rows
