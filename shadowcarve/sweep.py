"""Parameter sweeps of independent runs through Dask, with results that do not depend on
the scheduler.

Each task is a dict of keyword arguments for one function; task i gets the seed
``SeedSequence(seed).spawn(n)[i]`` (as an integer), so a task's random draws depend only
on the sweep seed and its position, never on which worker ran it or when, and each task
runs with BLAS on one thread, so its floating-point reductions do not change with the
threads a scheduler gives it. Results come back in task order.

Schedulers: ``"local"`` starts a ``dask.distributed.LocalCluster`` on this machine (the
default of the ``bounds`` command); ``"threads"``, ``"processes"`` and ``"sync"`` use
Dask's built-in schedulers; any other string is the address of an existing Dask
scheduler (``tcp://host:8786``).
"""

import numpy as np

__all__ = ["task_seeds", "run_sweep"]

LOCAL_SCHEDULERS = ("threads", "processes", "sync", "synchronous")


def _run_one(function, task, seed, limit=True):
    """Run one task with BLAS on one thread: a multi-threaded reduction would change the
    last bits of the result with the number of threads the scheduler gives the worker.
    The limit is process-wide, so tasks sharing a process (``limit=False``) run under one
    limit set around the whole sweep instead."""
    if not limit:
        return function(**task, seed=seed)
    from threadpoolctl import threadpool_limits
    with threadpool_limits(limits=1):
        return function(**task, seed=seed)


def task_seeds(seed, n):
    """(n,) int: independent, reproducible seeds for n tasks."""
    return [int(s.generate_state(1)[0]) for s in np.random.SeedSequence(seed).spawn(n)]


def run_sweep(function, tasks, scheduler="local", seed=0, progress=None, n_workers=None):
    """Run ``function(**task, seed=...)`` for every task.

    Parameters
    ----------
    function : callable
        Importable (it is sent to the workers by reference).
    tasks : list of dict
    scheduler : str
        ``"local"``, ``"threads"``, ``"processes"``, ``"sync"`` or a scheduler address.
    seed : int
        Sweep seed.
    progress : bool or None
        Show a progress bar.
        None: on a terminal only (:mod:`shadowcarve.progress`).
    n_workers : int, optional
        Workers of the local cluster (default: the number of cores).

    Returns
    -------
    results : list
        In task order.
    """
    import dask
    from .progress import progress_bar

    tasks = [dict(t) for t in tasks]
    seeds = task_seeds(seed, len(tasks))
    if scheduler in LOCAL_SCHEDULERS:
        import contextlib

        from threadpoolctl import threadpool_limits
        shared = scheduler == "threads"
        delayed = [dask.delayed(_run_one)(function, t, s, not shared)
                   for t, s in zip(tasks, seeds)]
        with contextlib.ExitStack() as stack:
            if shared:
                stack.enter_context(threadpool_limits(limits=1))
            if progress:
                from dask.diagnostics import ProgressBar
                stack.enter_context(ProgressBar(out=__import__("sys").stderr))
            return list(dask.compute(*delayed, scheduler=scheduler))
    from distributed import Client, LocalCluster, as_completed

    cluster = None
    if scheduler == "local":
        import os
        # CRITICAL only: at shutdown a worker's heartbeat may still reach for the closed
        # scheduler and log a traceback at ERROR; a task's own failure comes back through
        # its future (fut.result() below raises it), a lost worker as KilledWorker
        cluster = LocalCluster(n_workers=n_workers or os.cpu_count() or 1,
                               threads_per_worker=1, processes=True, dashboard_address=":0",
                               silence_logs=50)
        client = Client(cluster)
    else:
        client = Client(scheduler)
    try:
        futures = [client.submit(_run_one, function, t, s, pure=False)
                   for t, s in zip(tasks, seeds)]
        order = {f.key: i for i, f in enumerate(futures)}
        results = [None] * len(futures)
        for fut in progress_bar(as_completed(futures), total=len(futures), desc="sweep",
                        show=progress):
            results[order[fut.key]] = fut.result()
        return results
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
