"""shadowcarve: two-bounce (shadow-based) non-line-of-sight imaging.

The pipeline, one module or subpackage per stage (``docs/architecture.md``):

- :mod:`~shadowcarve.io`: transient stacks (``.npz``, ``.h5``), tal captures and the first
  paper's ``.mat`` files, format detection and conversion, atomic writes; setup files and
  PicoQuant ``.ptu`` / ``.phu`` files imported into a stack (:func:`import_capture`);
- :mod:`~shadowcarve.geometry`: the setup (frozen :class:`Geometry`), times of flight,
  radiance weights;
- :mod:`~shadowcarve.response`, :mod:`~shadowcarve.pileup`: the sensor: the instrument
  response (Gaussian or measured) and the Coates pile-up correction;
- :mod:`~shadowcarve.gating`: transients -> lit / shadowed / unknown shadow rays;
- :mod:`~shadowcarve.voxels`: the voxel grid and the segment-voxel rule (exact DDA);
- reconstruction methods: :mod:`~shadowcarve.carve` (the visual hull of the rays, exact or
  robust), :mod:`~shadowcarve.backproject` (the shadow operator ``A`` and ``f = A^T I_s``);
- :mod:`~shadowcarve.pipeline`: :func:`reconstruct` (stack -> method -> field -> mesh), the
  one function the commands, ``compare`` and the benchmarks call; :mod:`~shadowcarve.batch`:
  many stacks in one call (:func:`reconstruct_files`, on Dask);
- :mod:`~shadowcarve.mesh`: marching cubes and mesh export;
- :mod:`~shadowcarve.metrics`: Chamfer, Hausdorff, F-score, IoU, ground-truth occupancy;
- :mod:`~shadowcarve.report`: ``compare``, tables and figures;
- apart: :mod:`~shadowcarve.bounds` (what a system can recover at all) and
  :mod:`~shadowcarve.sweep` (Dask sweeps); the synthesizer is the separate package
  ``data_synth``, which this package never imports.

The main verbs are importable from the top level; they load their modules on first use
(numba kernels compile or load from cache then), so ``import shadowcarve`` is cheap.
Units are SI everywhere: metres and seconds.
"""

import importlib

__version__ = "0.1.0"

#: public name -> module that defines it (loaded on first access)
_EXPORTS = {
    "InputError": "errors",
    "SPEED_OF_LIGHT": "geometry", "Geometry": "geometry", "path_times": "geometry",
    "radiance_weights": "geometry", "segment_lengths": "geometry",
    "FORMAT": "io", "StackWriter": "io", "TransientStack": "io",
    "ground_truth_paths": "io", "read_stack": "io", "write_stack": "io", "read_any": "io",
    "detect_format": "io", "convert": "io", "import_capture": "io", "read_setup": "io",
    "gate_stack": "gating", "ShadowRays": "gating", "Response": "response",
    "Grid": "voxels", "grid_for_volume": "voxels",
    "carve_stack": "carve",
    "backproject_stack": "backproject", "shadow_operator": "operator",
    "reconstruct": "pipeline", "exact_hull": "pipeline", "Reconstruction": "pipeline",
    "reconstruct_files": "batch",
    "METHODS": "pipeline",
    "volume_mesh": "mesh", "write_mesh": "mesh",
    "surface_metrics": "metrics", "volume_metrics": "metrics", "grid_occupancy": "metrics",
    "compare": "report",
}

__all__ = sorted(_EXPORTS) + ["__version__"]


def __getattr__(name):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'shadowcarve' has no attribute {name!r}")


def __dir__():
    return __all__
