"""A bounds result for people: the table the command prints and the PNG plot.

matplotlib is imported when a plot is drawn (an optional, heavy import).
"""

import numpy as np

from ..io import atomic_path
from .claims import is_saturated
from .experiments import EXPERIMENTS, SWEPT

__all__ = ["table_lines", "plot", "AXIS_LABELS"]

#: Axis names and units of the swept parameters.
AXIS_LABELS = {"sensor": "sensor", "n_detectors": "virtual detectors",
               "snr_db": "SNR (dB)", "n_measurements": "measurements K (spots multiplexed)"}


def _cell(column, value):
    if column == "error_m":
        return f"{value * 1e6:>10.4g}um"
    if isinstance(value, float):
        return f"{value:>12.4g}"
    return f"{str(value):>12}"


def table_lines(result):
    """The summary table, the paper's claim and the checks' verdicts, as lines of text.

    Parameters
    ----------
    result : dict
        Of :func:`shadowcarve.bounds.run`.

    Returns
    -------
    lines : list of str
    """
    summary = result["summary"]
    cols = [c for c in summary[0] if c not in ("voxels", "full_rank_runs")]
    lines = ["  ".join(f"{c:>12}" for c in cols)]
    lines += ["  ".join(_cell(c, r[c]) for c in cols) for r in summary]
    lines.append(f"paper: {result['paper_claim']}")
    for c in result["checks"]:
        verdict = {True: "agrees", False: "DISAGREES", None: "n/a"}[c["agrees"]]
        lines.append(f"  [{verdict}] {c['claim']}: {c['evidence']}")
    sub = result.get("quick_geometry")
    if sub:
        grid = (f" ({sub['detector_grid'][0]} x {sub['detector_grid'][1]})"
                if sub["detector_grid"] else "")
        lines.append(f"quick: the geometry's {sub['spots'][1]} spots and "
                     f"{sub['detectors'][1]} detectors subsampled evenly to "
                     f"{sub['spots'][0]} spots and {sub['detectors'][0]} detectors{grid}; "
                     f"leave out quick for the whole setup")
    return lines


def _legend(key, value):
    if key == "sensor":
        return value if isinstance(value, str) else f"{value * 1e12:g} ps jitter"
    return {"n_detectors": "{} detectors", "snr_db": "{:g} dB",
            "n_measurements": "K = {}"}[key].format(value)


def _series(ax, rows, xkey, metric):
    """One line, saturated points hollow. Returns its colour and whether a point was
    saturated."""
    xs = np.asarray([r[xkey] for r in rows], float)
    drawn = [not metric.startswith("mse") or r.get("min_rank", 1) == r.get("voxels", 1)
             for r in rows]                   # an infinite MSE is not drawn
    ys = np.asarray([r[metric] if ok else np.nan for r, ok in zip(rows, drawn)], float)
    sat = np.array([is_saturated(r) for r in rows], bool)
    (line,) = ax.plot(xs, ys, "-")
    colour = line.get_color()
    ax.plot(xs[~sat], ys[~sat], "o", color=colour)
    ax.plot(xs[sat], ys[sat], "o", color=colour, markerfacecolor="white")
    return colour, bool(sat.any())


def plot(result, path):
    """Plot a bounds result's headline metric against its swept parameter, as a PNG.

    One line per value of the other swept parameters; rank-deficient configurations
    (infinite MSE) are not drawn; saturated localisation points (the error is a lower
    bound, :func:`~shadowcarve.bounds.claims.is_saturated`) are hollow.

    Parameters
    ----------
    result : dict
        Of :func:`shadowcarve.bounds.run`.
    path : str
        ``.png`` file to write.
    """
    import matplotlib                   # heavy and optional: only when a plot is drawn
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    from matplotlib.ticker import NullLocator, ScalarFormatter

    ex = EXPERIMENTS[result["experiment"]]
    xkey, metric, rows = ex.keys[1], ex.metric, result["summary"]
    others = [k for k in rows[0] if k in SWEPT and k != xkey
              and len(set(r[k] for r in rows)) > 1]
    fig, ax = plt.subplots(figsize=(5.5, 4))
    saturated, handles = False, []
    for value in dict.fromkeys(tuple(r[k] for k in others) for r in rows):
        sel = [r for r in rows if tuple(r[k] for k in others) == value]
        colour, sat = _series(ax, sel, xkey, metric)
        saturated |= sat
        handles.append(Line2D([], [], marker="o", color=colour, label=", ".join(
            _legend(k, v) for k, v in zip(others, value))))
    if saturated:
        handles.append(Line2D([], [], marker="o", linestyle="", color="0.3",
                              markerfacecolor="white", label="saturated: lower bound"))
    if xkey in ("n_detectors", "n_measurements"):
        ax.set_xscale("log")
        ax.set_xticks(sorted(set(r[xkey] for r in rows)))
        ax.xaxis.set_major_formatter(ScalarFormatter())
        ax.xaxis.set_minor_locator(NullLocator())
    if metric == "error_m" or metric.startswith("mse"):
        ax.set_yscale("log")
    ax.set_xlabel(AXIS_LABELS[xkey])
    ax.set_ylabel(ex.metric_label + ("\n(rank-deficient: not drawn)"
                                     if metric.startswith("mse") else ""))
    ax.set_title(result["experiment"], fontsize=9)
    ax.legend(handles=handles, fontsize=7)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=90, format="png")
    plt.close(fig)
