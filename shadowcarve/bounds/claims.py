"""The papers' claims, and checks of them computed from a sweep's summary.

Each experiment has its claim (:data:`CLAIMS`, the papers' words) and one small check
function; the papers' quoted numbers are data (:data:`QUOTED_ERRORS`,
:data:`PAPER_MSE`). A check is computed from the numbers, never quoted: ``agrees`` is True
or False, or None where the sweep lacks what the check needs (e.g. a single sensor).
"""

import numpy as np

from .relay import sensor_jitter

__all__ = ["CLAIMS", "QUOTED_ERRORS", "PAPER_MSE", "SATURATION_LIMIT", "is_saturated",
           "assess"]

#: What the second paper (and, for ``two-bounce``, the first paper) claims per experiment.
CLAIMS = {
    "spectrum": "mutual coherence falls and the spectrum flattens as the temporal "
                "resolution or the number of virtual detectors grows (the paper's Fig. 2)",
    "localization": "temporal resolution improves localisation far more than SNR; quoted "
                    "figures: streak ~10 um, SPAD 100-500 um, PMD ~1 mm (Fig. 3a)",
    "detectors": "more detectors help with diminishing returns, less than SNR (Fig. 3b)",
    "photometric": "for a given albedo MSE a SPAD needs far fewer detectors than an ICCD; at "
                   "SNR 10 more than 500 SPAD detectors bring little, MSE < 0.05 (Fig. 4)",
    "two-bounce": "time of flight lets fewer, multiplexed measurements recover what one "
                  "spot per measurement does; intensity alone cannot separate the spots of "
                  "a multiplexed measurement (first paper, Sec. 4 and supplement Fig. 2)",
}

#: Localisation errors the second paper quotes per sensor (Fig. 3a): (low, high), metres.
QUOTED_ERRORS = {"streak": (5e-6, 20e-6), "spad": (100e-6, 500e-6), "pmd": (0.5e-3, 2e-3)}

#: The second paper's albedo MSE with many SPAD detectors at SNR 10 (Fig. 4).
PAPER_MSE = 0.05

#: A localisation configuration whose picks land on the candidate cube's faces this often
#: (fraction of runs) or more is saturated: its error is only a lower bound.
SATURATION_LIMIT = 0.05


def is_saturated(row):
    """True when a summary row's error is only a lower bound (:data:`SATURATION_LIMIT`)."""
    return row.get("saturated", 0) >= SATURATION_LIMIT


def _finite(v):
    return v is not None and np.isfinite(v)


def _series(summary, key, value, x, metric):
    rows = sorted((r for r in summary if r[key] == value), key=lambda r: r[x])
    return [r[x] for r in rows], [r[metric] for r in rows], [is_saturated(r) for r in rows]


def _check(claim, agrees, evidence):
    return {"claim": claim, "agrees": None if agrees is None else bool(agrees),
            "evidence": evidence}


def _log_range(values):
    v = np.asarray([x for x in values if _finite(x) and x > 0], float)
    return float(np.log10(v.max() / v.min())) if v.size > 1 else 0.0


def _levels(summary, key):
    """The values of ``key`` in the summary, ascending."""
    return sorted(set(r[key] for r in summary))


def _table(summary, key, metric, first="sensor"):
    """(row[first], row[key]) -> row[metric]."""
    return {(r[first], r[key]): r[metric] for r in summary}


def _sensor_order(summary):
    """Sensors present, finest first (``intensity`` last)."""
    names = list(dict.fromkeys(r["sensor"] for r in summary))
    return sorted(names, key=lambda s: np.inf if s == "intensity" else sensor_jitter(s))


def _spectrum(summary):
    checks = []
    sensors, counts = _sensor_order(summary), _levels(summary, "n_detectors")
    mu = _table(summary, "n_detectors", "coherence")
    if len(sensors) > 1:
        ok = all(mu[(a, n)] <= mu[(b, n)] + 1e-9 for n in counts
                 for a, b in zip(sensors, sensors[1:]))
        checks.append(_check("coherence falls with finer temporal resolution", ok,
                             "; ".join(f"{n} detectors: " + ", ".join(
                                 f"{s} {mu[(s, n)]:.4g}" for s in sensors)
                                 for n in counts)))
    if len(counts) > 1:
        ok = all(mu[(s, b)] <= mu[(s, a)] + 1e-9 for s in sensors
                 for a, b in zip(counts, counts[1:]))
        checks.append(_check("coherence falls with more detectors", ok, "; ".join(
            f"{s}: " + " -> ".join(f"{mu[(s, n)]:.4g}" for n in counts)
            for s in sensors)))
    return checks


def quoted_error_check(summary, sensor, lo, hi):
    """Does ``sensor`` reach the quoted ``lo``-``hi`` metres at an unsaturated SNR?

    Saturated points (:func:`is_saturated`: the error is a lower bound) are listed but
    never count; ``agrees`` is None when every point is saturated.
    """
    xs, es, sat = _series(summary, "sensor", sensor, "snr_db", "error_m")
    inside = [x for x, e, s in zip(xs, es, sat) if lo <= e <= hi and not s]
    points = ", ".join(f"{x:g} dB {e * 1e6:.3g} um" + (" (saturated)" if s else "")
                       for x, e, s in zip(xs, es, sat))
    if all(sat):
        agrees, verdict = None, " (no verdict: every point saturated)"
    elif inside:
        agrees, verdict = True, f" (in range at {', '.join(f'{x:g}' for x in inside)} dB)"
    else:
        agrees, verdict = False, " (never in range over these SNRs)"
    if any(sat):
        verdict += (f"; saturated: picks on the candidate cube's faces in >= "
                    f"{SATURATION_LIMIT:.0%} of runs, the error only a lower bound, so "
                    f"left out of the check")
    return _check(f"{sensor} reaches the quoted {lo * 1e6:g}-{hi * 1e6:g} um", agrees,
                  f"{sensor}: {points}{verdict}")


def _localization(summary):
    checks = []
    sensors, snrs = _sensor_order(summary), _levels(summary, "snr_db")
    err = _table(summary, "snr_db", "error_m")
    if len(sensors) > 1:
        ok = all(err[(a, x)] <= err[(b, x)] for x in snrs
                 for a, b in zip(sensors, sensors[1:]))
        checks.append(_check("finer temporal resolution localises better at every SNR",
                             ok, "; ".join(f"{x:g} dB: " + ", ".join(
                                 f"{s} {err[(s, x)] * 1e6:.3g} um" for s in sensors)
                                 for x in snrs)))
    if len(sensors) > 1 and len(snrs) > 1:
        x_mid = snrs[len(snrs) // 2]
        by_time = _log_range([err[(s, x_mid)] for s in sensors])
        by_snr = float(np.median([_log_range([err[(s, x)] for x in snrs])
                                  for s in sensors]))
        j = [sensor_jitter(s) for s in sensors]
        checks.append(_check(
            "temporal resolution matters more than SNR", by_time > by_snr,
            f"sensors {sensors[0]} -> {sensors[-1]} ({max(j) / min(j):.0f}x jitter) at "
            f"{x_mid:g} dB change the error by 10^{by_time:.2f}; SNR "
            f"{snrs[0]:g} -> {snrs[-1]:g} dB by 10^{by_snr:.2f} (median over sensors)"))
    for s, (lo, hi) in QUOTED_ERRORS.items():
        if s in sensors:
            checks.append(quoted_error_check(summary, s, lo, hi))
    return checks


def _detectors(summary):
    checks = []
    counts, snrs = _levels(summary, "n_detectors"), _levels(summary, "snr_db")
    err = _table(summary, "snr_db", "error_m", first="n_detectors")
    unsat = [x for x in snrs
             if not any(is_saturated(r) for r in summary if r["snr_db"] == x)]
    if len(counts) > 2 and unsat:
        x = unsat[0]
        es = [err[(n, x)] for n in counts]
        half = len(counts) // 2
        first = np.log10(es[0] / es[half]) / np.log10(counts[half] / counts[0])
        last = np.log10(es[half] / es[-1]) / np.log10(counts[-1] / counts[half])
        checks.append(_check(
            "more detectors help, with diminishing returns",
            es[-1] < es[0] and last < first,
            f"{x:g} dB: " + ", ".join(f"{n}: {e * 1e6:.3g} um" for n, e in
                                      zip(counts, es))
            + f"; log-log slope {first:.2f} below {counts[half]} detectors, "
              f"{last:.2f} above"))
    if len(counts) > 1 and len(snrs) > 1:
        n_mid = counts[len(counts) // 2]
        by_snr = _log_range([err[(n_mid, x)] for x in snrs])
        by_det = float(np.median([_log_range([err[(n, x)] for n in counts])
                                  for x in unsat or snrs]))
        checks.append(_check(
            "SNR matters more than the number of detectors", by_snr > by_det,
            f"SNR {snrs[0]:g} -> {snrs[-1]:g} dB at {n_mid} detectors changes the error "
            f"by 10^{by_snr:.2f}; detectors {counts[0]} -> {counts[-1]} by "
            f"10^{by_det:.2f} (median over unsaturated SNRs)"))
    return checks


def _mse_table(summary, key):
    """(sensor, key) -> truncated MSE, inf where some run is rank-deficient."""
    return {(r["sensor"], r[key]): (r["mse_truncated"] if r["min_rank"] == r["voxels"]
                                    else np.inf) for r in summary}


def _photometric(summary):
    checks = []
    sensors = _sensor_order(summary)
    mse = _mse_table(summary, "n_detectors")
    counts = _levels(summary, "n_detectors")
    if len(sensors) > 1:
        fine, coarse = sensors[0], sensors[-1]
        ok = all(mse[(fine, n)] < mse[(coarse, n)] for n in counts)
        checks.append(_check(
            f"{fine} needs fewer detectors than {coarse} for a given MSE", ok,
            "; ".join(f"{n}: {fine} {mse[(fine, n)]:.3g}, {coarse} "
                      f"{mse[(coarse, n)]:.3g}" for n in counts)
            + " (inf: rank-deficient in some placement)"))
    if len(counts) > 2:
        for s in sensors:
            m = [mse[(s, n)] for n in counts]
            if not all(np.isfinite(m)):
                continue
            early = m[0] / m[1]
            late = m[-2] / m[-1]
            checks.append(_check(
                f"{s}: diminishing returns in detectors", late < early,
                f"MSE falls {early:.3g}x from {counts[0]} to {counts[1]} detectors and "
                f"{late:.3g}x from {counts[-2]} to {counts[-1]}"))
    for s in sensors:
        row = max((r for r in summary if r["sensor"] == s), key=lambda r: r["n_detectors"])
        if row["min_rank"] < row["voxels"]:
            continue
        snr = row.get("snr", 10.0)
        equivalent = snr * np.sqrt(row["mse_truncated"] / PAPER_MSE)
        checks.append(_check(
            f"{s}: MSE below the paper's {PAPER_MSE:g} with many detectors at SNR 10",
            row["mse_truncated"] < PAPER_MSE,
            f"MSE {row['mse_truncated']:.3g} at {row['n_detectors']} detectors; MSE "
            f"scales as 1/SNR^2, so {PAPER_MSE:g} needs SNR {equivalent:.3g} "
            f"({20 * np.log10(equivalent):.1f} dB) with this SNR convention (sigma = "
            f"mean measurement of albedo 0.5 / SNR)"))
    return checks


def _two_bounce(summary):
    checks = []
    sensors = _sensor_order(summary)
    ks = _levels(summary, "n_measurements")[::-1]
    mse = _mse_table(summary, "n_measurements")
    rank = _table(summary, "n_measurements", "min_rank")
    tofs = [s for s in sensors if s != "intensity"]
    if not (len(ks) > 1 and tofs):
        return checks
    k_full, k_mux, best = ks[0], ks[-1], tofs[0]
    lines = [f"{s}: " + ", ".join(f"K={k} rank {rank[(s, k)]} MSE {mse[(s, k)]:.3g}"
                                  for k in ks) for s in sensors]
    checks.append(_check(
        "with time of flight the fully multiplexed system still recovers every voxel",
        np.isfinite(mse[(best, k_mux)]), "; ".join(lines)))
    if "intensity" in sensors:
        checks.append(_check(
            "intensity alone cannot separate multiplexed spots",
            rank[("intensity", k_mux)] < rank[("intensity", k_full)] or
            mse[("intensity", k_mux)] > 10 * mse[(best, k_mux)],
            f"intensity K={k_mux}: rank {rank[('intensity', k_mux)]} of "
            f"{summary[0]['voxels']}, MSE {mse[('intensity', k_mux)]:.3g}; "
            f"{best} K={k_mux}: rank {rank[(best, k_mux)]}, MSE {mse[(best, k_mux)]:.3g}"))
    if len(tofs) > 1:
        ordered = all(mse[(a, k)] <= mse[(b, k)] * (1 + 1e-6) for k in ks
                      for a, b in zip(tofs, tofs[1:]))
        with np.errstate(invalid="ignore", divide="ignore"):
            gain_full = mse[(tofs[-1], k_full)] / mse[(best, k_full)]
            gain_mux = mse[(tofs[-1], k_mux)] / mse[(best, k_mux)]
        checks.append(_check(
            "the more spots are multiplexed, the more temporal resolution counts",
            ordered and gain_mux > gain_full,
            f"MSE {tofs[-1]} / MSE {best}: {gain_full:.3g} at K={k_full}, "
            f"{gain_mux:.3g} at K={k_mux}"))
    return checks


_CHECKS = {"spectrum": _spectrum, "localization": _localization, "detectors": _detectors,
           "photometric": _photometric, "two-bounce": _two_bounce}


def assess(name, summary):
    """Check the paper's claims on this sweep's summary.

    Parameters
    ----------
    name : str
        A key of :data:`CLAIMS`.
    summary : list of dict
        Rows of :func:`shadowcarve.bounds.summarize`.

    Returns
    -------
    checks : list of dict
        ``claim``, ``agrees`` (True, False or None), ``evidence`` (the numbers behind the
        verdict).
    """
    return _CHECKS[name](summary)
