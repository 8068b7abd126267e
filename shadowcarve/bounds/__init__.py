"""Performance bounds of indirect imaging: the linear-systems analysis of the second paper.

A known volume is voxelised; the transport matrix ``A`` maps voxel albedos (or
occupancies) to time-resolved measurements, ``y = A x``; its spectrum bounds what any
reconstruction can recover (coherence, MSE, MI: :mod:`~shadowcarve.bounds.linalg`).

Modules:

- :mod:`~shadowcarve.bounds.linalg`: spectrum, MSE, MI, coherence, :class:`TallSVD`;
- :mod:`~shadowcarve.bounds.relay`: the relay-wall (three-bounce) model, sensors,
  detector placement, and the tasks of the paper's Figs. 2-4;
- :mod:`~shadowcarve.bounds.two_bounce`: the two-wall shadow operator's bounds;
- :mod:`~shadowcarve.bounds.experiments`: the experiments as data, :func:`run`;
- :mod:`~shadowcarve.bounds.claims`: the papers' claims and :func:`assess`;
- :mod:`~shadowcarve.bounds.report`: :func:`table_lines` and :func:`plot`.

Metres and seconds throughout.
"""

# Every name is importable from here (tests, notebooks); __all__ holds the verbs and the
# presets, the rest is documented in its module.
from ..geometry import two_wall_geometry  # noqa: F401
from ..patterns import strided_patterns  # noqa: F401
from .claims import CLAIMS, assess
from .experiments import EXPERIMENTS, Experiment, experiment, run, summarize  # noqa: F401
from .linalg import (Spectrum, TallSVD, equalize_rows, matched_filter_localize,  # noqa: F401
                     mse_bound, mutual_coherence, mutual_information, singular_value_bounds,
                     spectrum)
from .relay import (SENSORS, localization_task, photometric_task,  # noqa: F401
                    place_detectors, spectrum_task, three_bounce_matrix)
from .report import plot, table_lines
from .two_bounce import two_bounce_task

__all__ = ["run", "table_lines", "plot", "experiment", "summarize", "assess", "spectrum",
           "mse_bound", "mutual_information", "mutual_coherence", "three_bounce_matrix",
           "two_bounce_task", "SENSORS", "EXPERIMENTS", "CLAIMS"]
