"""Echoes of the hidden object: light that reaches a detector point by way of the object.

Besides the direct segment l -> s (the two-bounce path the toolkit images with), light
from spot l that falls on the object and is scattered to the detector point s arrives
there too, later: a third bounce l -> o -> s off every object point o that sees both.
For a Lambertian object of albedo ``rho``, a patch of area ``dA`` at ``o`` with outward
normal ``n`` adds, in the units of the direct segment's radiance weight ``1/|l-s|^2``,

    rho / pi * max(0, n . (l-o)/|l-o|) * max(0, n . (s-o)/|s-o|) * dA / (|l-o|^2 |o-s|^2)

(times the walls' cosines at l and s under the Lambertian radiance model), arriving at
``(|l-g| + |l-o| + |o-s| + |s-h|) / c``. The object is sampled by ``n_samples`` points
(area-weighted, each standing for ``area / n_samples``); each path is tested for
occlusion by the object itself in both legs (from the point nudged off its surface by
``NUDGE`` metres). The echoes of the patches falling in one time bin are summed there and
spread by the instrument response. Units: metres and seconds.
"""

import numpy as np
from scipy import ndimage

from shadowcarve.geometry import SPEED_OF_LIGHT, segments_blocked

__all__ = ["EchoModel", "NUDGE"]

#: metres: sample points are moved this far off the surface along their normal, so that
#: a leg's own end does not count as an occlusion
NUDGE = 1e-4


class EchoModel:
    """Echo rates of one mesh seen by one (true) geometry.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        The hidden object, metres (outward normals).
    geometry : shadowcarve.Geometry
        Where the light really goes (true spot positions).
    albedo : float
        Lambertian albedo of the object, in [0, 1].
    n_samples : int
        Surface sample points.
    seed : int
        Seed of the surface sampling.
    """

    def __init__(self, mesh, geometry, albedo, n_samples=4000, seed=0):
        import trimesh
        if not 0.0 <= float(albedo) <= 1.0:
            raise ValueError(f"albedo: expected a value in [0, 1], found {albedo}")
        points, faces = trimesh.sample.sample_surface(mesh, int(n_samples), seed=seed)
        points = np.asarray(points, float)
        normals = np.asarray(mesh.face_normals)[faces]
        nudged = points + NUDGE * normals             # for the occlusion tests only
        self.weight = float(albedo) / np.pi * float(mesh.area) / len(points)
        dets = geometry.detector_points
        out = dets[None, :, :] - points[:, None, :]                 # o -> s
        self.d_out = np.linalg.norm(out, axis=2)
        cos_o = np.einsum("nsk,nk->ns", out, normals) / self.d_out
        seen = (cos_o > 0) & ~segments_blocked(mesh, nudged, dets)
        if geometry.radiance_model == "lambertian":
            cos_s = -np.einsum("nsk,sk->ns", out, geometry.detector_normals) / self.d_out
            cos_o = cos_o * np.clip(cos_s, 0.0, None)
        self.out_gain = np.where(seen, cos_o / self.d_out ** 2, 0.0)
        self.d_sh = np.linalg.norm(dets - geometry.camera_origin, axis=1)
        lp = geometry.laser_points
        into = points[None, :, :] - lp[:, None, :]                  # l -> o
        self.d_in = np.linalg.norm(into, axis=2)
        cos_i = -np.einsum("lnk,nk->ln", into, normals) / self.d_in
        lit = (cos_i > 0) & ~segments_blocked(mesh, lp, nudged)
        if geometry.radiance_model == "lambertian":
            cos_l = np.einsum("lnk,lk->ln", into, geometry.laser_normals) / self.d_in
            cos_i = cos_i * np.clip(cos_l, 0.0, None)
        self.in_gain = np.where(lit, cos_i / self.d_in ** 2, 0.0)
        self.d_lg = np.linalg.norm(lp - geometry.laser_origin, axis=1)

    def impulses(self, spot):
        """Echo weights (N, S) of spot ``spot`` (radiance-weight units) and their arrival
        times (N, S) seconds."""
        w = self.weight * self.in_gain[spot][:, None] * self.out_gain
        t = (self.d_lg[spot] + self.d_in[spot][:, None] + self.d_out +
             self.d_sh[None, :]) / SPEED_OF_LIGHT
        return w, t

    def rate(self, spots, alpha, t0, bin_width, n_bins, kernel, shift=None):
        """Expected echo counts (S, n_bins) of the spots ``spots`` on together.

        Parameters
        ----------
        spots : (m,) int
        alpha : float
            Photons per unit of radiance weight (as the direct pulses').
        t0, bin_width : float
            Seconds.
        n_bins : int
        kernel : (2 h + 1,) float
            The response per bin, centred (sums to 1 or less).
        shift : (S,) float, optional
            Seconds each detector records late.
        """
        S = self.d_out.shape[1]
        out = np.zeros(S * n_bins)
        rows = np.arange(S)[None, :]
        for spot in np.atleast_1d(spots):
            w, t = self.impulses(int(spot))
            if shift is not None:
                t = t + np.asarray(shift, float)[None, :]
            b = np.floor((t - t0) / bin_width).astype(np.int64)
            keep = (w > 0) & (b >= 0) & (b < n_bins)
            out += np.bincount((rows * n_bins + b)[keep], alpha * w[keep], S * n_bins)
        return ndimage.convolve1d(out.reshape(S, n_bins), kernel, axis=1, mode="constant")
