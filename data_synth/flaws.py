"""Instrument flaws: stacks written as an uncalibrated instrument records them.

A real capture differs from its written description: the sync delay between the laser
trigger and the TCSPC is unknown (the written ``t0`` is wrong), each SPAD pixel has its
own timing skew, galvo-steered spots land off their nominal positions, and a few pixels
are dead (no counts) or hot (a dark rate far above their neighbours'), and the object
itself scatters some of the light it receives on to the detectors (echoes, a third
bounce; :mod:`data_synth.echoes`). A :class:`Flaws`
holds the truth of each; :func:`data_synth.render.synthesize` renders with it (true spot
positions, skewed arrivals, dead and hot pixels, echoes) and writes the nominal description (the
geometry it was given, ``t0`` off by the sync delay).

Units: seconds and metres.
"""

from dataclasses import dataclass, replace

import numpy as np

__all__ = ["Flaws"]


@dataclass(frozen=True, eq=False)
class Flaws:
    """What an instrument does that its written description does not say.

    Attributes
    ----------
    sync_delay : float
        Seconds: the written ``t0`` is the true start of bin 0 plus this, so every pulse
        appears this much later than the written geometry predicts (a calibration
        corrects ``t0`` by subtracting it).
    detector_skew : (S,) float, optional
        Seconds: detector s records every photon this much late.
    laser_points : (L, 3) float, optional
        Metres: where the spots really are (the stack says the geometry's).
    dead : (S,) bool, optional
        Detectors that record nothing (no signal, no dark counts).
    hot_rate : (S,) float, optional
        Extra dark counts per bin of each detector (0 for most).
    echo_albedo : float
        Lambertian albedo of the object: its echoes (light l -> object -> s) are added
        to the transients (0: none).
    """

    sync_delay: float = 0.0
    detector_skew: np.ndarray = None
    laser_points: np.ndarray = None
    dead: np.ndarray = None
    hot_rate: np.ndarray = None
    echo_albedo: float = 0.0

    @classmethod
    def random(cls, geometry, seed=0, sync_delay=0.0, skew_rms=0.0, spot_error_rms=0.0,
               dead_fraction=0.0, hot_fraction=0.0, hot_rate=0.5, echo_albedo=0.0):
        """Random flaws of a given size.

        Parameters
        ----------
        geometry : shadowcarve.Geometry
            The nominal setup.
        seed : int
        sync_delay : float
            Seconds.
        skew_rms : float
            Seconds: per-detector skews drawn from a normal distribution, then made zero
            mean (their mean would add to the sync delay).
        spot_error_rms : float
            Metres: rms length of each spot's displacement within its wall (a 2D normal
            in the plane normal to ``laser_normals``, else to x).
        dead_fraction, hot_fraction : float
            Fractions of the detectors made dead and hot (disjoint sets).
        hot_rate : float
            Extra dark counts per bin of a hot detector.
        echo_albedo : float
            The object's albedo for its echoes (0: none).

        Returns
        -------
        flaws : Flaws
        """
        rng = np.random.default_rng(seed)
        S, L = geometry.n_detectors, geometry.n_spots
        skew = None
        if skew_rms > 0:
            skew = rng.normal(0.0, skew_rms, S)
            skew -= skew.mean()
        spots = None
        if spot_error_rms > 0:
            normals = geometry.laser_normals if geometry.laser_normals is not None else \
                np.tile([1.0, 0.0, 0.0], (L, 1))
            step = rng.normal(0.0, spot_error_rms / np.sqrt(2.0), (L, 3))
            # the in-plane part of a 3D normal of sigma rms / sqrt(2) per axis: a 2D
            # normal whose squared length has mean rms^2
            step -= np.sum(step * normals, axis=1, keepdims=True) * normals
            spots = geometry.laser_points + step
        order = rng.permutation(S)
        n_dead, n_hot = int(round(dead_fraction * S)), int(round(hot_fraction * S))
        dead = hot = None
        if n_dead:
            dead = np.zeros(S, bool)
            dead[order[:n_dead]] = True
        if n_hot:
            hot = np.zeros(S)
            hot[order[n_dead:n_dead + n_hot]] = float(hot_rate)
        return cls(sync_delay=float(sync_delay), detector_skew=skew, laser_points=spots,
                   dead=dead, hot_rate=hot, echo_albedo=float(echo_albedo))

    def true_geometry(self, geometry):
        """The geometry the light follows: ``geometry`` with the true spot positions."""
        if self.laser_points is None:
            return geometry
        return replace(geometry, laser_points=np.asarray(self.laser_points, float))

    def arrival_shift(self, n_detectors):
        """(S,) seconds every detector records late (its skew; 0 without)."""
        if self.detector_skew is None:
            return np.zeros(n_detectors)
        return np.asarray(self.detector_skew, float)

    def extra_dark(self, n_detectors):
        """(S,) extra dark counts per bin (hot detectors; 0 without)."""
        if self.hot_rate is None:
            return np.zeros(n_detectors)
        return np.asarray(self.hot_rate, float)

    def dead_mask(self, n_detectors):
        """(S,) bool: the detectors that record nothing."""
        if self.dead is None:
            return np.zeros(n_detectors, bool)
        return np.asarray(self.dead, bool)

    def record(self):
        """The flaws as extra stack fields (``synth_flaw_*``: the truth a calibration is
        scored against; readers ignore extra fields)."""
        out = {"synth_flaw_sync_delay": float(self.sync_delay)}
        if self.echo_albedo:
            out["synth_flaw_echo_albedo"] = float(self.echo_albedo)
        for name, value in (("detector_skew", self.detector_skew),
                            ("laser_points", self.laser_points), ("dead", self.dead),
                            ("hot_rate", self.hot_rate)):
            if value is not None:
                out[f"synth_flaw_{name}"] = np.asarray(value)
        return out
