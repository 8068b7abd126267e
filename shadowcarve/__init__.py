"""shadowcarve: two-bounce (shadow-based) non-line-of-sight imaging.

Stages, one module each: :mod:`~shadowcarve.geometry` (setup geometry, times of flight),
:mod:`~shadowcarve.stack` (the transient-stack file format), and the command-line
interface :mod:`~shadowcarve.cli`. Units are SI everywhere: metres and seconds.
"""

from .errors import InputError
from .geometry import SPEED_OF_LIGHT, Geometry, path_times, radiance_weights, segment_lengths
from .stack import FORMAT, StackWriter, TransientStack, read_stack, write_stack

__version__ = "0.1.0"

__all__ = ["InputError", "SPEED_OF_LIGHT", "Geometry", "path_times", "radiance_weights",
           "segment_lengths", "FORMAT", "StackWriter", "TransientStack", "read_stack",
           "write_stack", "__version__"]
