"""shadowcarve: two-bounce (shadow-based) non-line-of-sight imaging.

One module per stage of the pipeline:

- :mod:`~shadowcarve.geometry`: the setup (frozen :class:`Geometry`), times of flight,
  radiance weights;
- :mod:`~shadowcarve.stack`: the transient-stack file format (``.npz`` / ``.h5``);
- :mod:`~shadowcarve.gating`: transients -> lit / shadowed / unknown shadow rays;
- :mod:`~shadowcarve.voxels`: the voxel grid and the segment-voxel rule (exact DDA);
- :mod:`~shadowcarve.carve`: the visual hull of the rays (exact or robust), Open3D grids;
- :mod:`~shadowcarve.backproject`: the shadow operator ``A`` and ``f = A^T I_s``;
- :mod:`~shadowcarve.mesh`: marching cubes and mesh export;
- :mod:`~shadowcarve.metrics`: Chamfer, Hausdorff, F-score, IoU;
- :mod:`~shadowcarve.bounds`: what a system can recover at all (spectrum, MSE, MI);
- :mod:`~shadowcarve.report` and :mod:`~shadowcarve.cli`: ``compare`` and the commands.

The numba kernels behind these modules live in one private place, ``shadowcarve._kernels``.

Units are SI everywhere: metres and seconds.
"""

from .errors import InputError
from .geometry import SPEED_OF_LIGHT, Geometry, path_times, radiance_weights, segment_lengths
from .stack import (FORMAT, StackWriter, TransientStack, ground_truth_paths, read_stack,
                    write_stack)

__version__ = "0.1.0"

__all__ = ["InputError", "SPEED_OF_LIGHT", "Geometry", "path_times", "radiance_weights",
           "segment_lengths", "FORMAT", "StackWriter", "TransientStack", "ground_truth_paths",
           "read_stack", "write_stack", "__version__"]
