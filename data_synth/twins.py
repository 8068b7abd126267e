"""Twins: objects that cast the same shadows, so that no reconstruction can tell them apart.

A two-bounce stack records, per segment ``l -> s``, whether the object blocks it. Two
objects that block the same segments give the same stack, bit for bit (with the same
seed), and every method gives one mesh for both. The constructions here are exact for
every segment that runs within ``tilt`` of the walls' normal (x), the largest such angle
of a capture being :func:`max_tilt`:

- :func:`ball_zone`: a ball of radius R and its zone ``|x| <= R sin(tilt)``. A line at
  most ``tilt`` from x that meets the ball has its point nearest the centre inside the
  ball, and that point's ``|x|`` is at most its distance from the centre times
  ``sin(tilt)``: the line meets the zone too.
- :func:`disc_lens`: a disc of radius W facing the walls, alone or with a convex lens of
  the same rim. A line at most ``tilt`` from x through a point of the lens at height h
  and radius r crosses the disc's plane within ``r + |h| tan(tilt)``, which is at most W
  when the lens's rim angle is at most ``90 degrees - tilt``: it crosses the disc.

All lengths in metres; the objects are centred at the origin with their axis along x.
"""

import numpy as np
import trimesh

__all__ = ["max_tilt", "ball_zone", "coin", "disc_lens"]


def max_tilt(laser_points, detector_points, center, radius):
    """The largest angle from the x axis of the segments that pass within ``radius`` of
    ``center``.

    Parameters
    ----------
    laser_points : (L, 3) float
    detector_points : (S, 3) float
        Metres.
    center : (3,) float
        Metres.
    radius : float
        Metres.

    Returns
    -------
    tilt : float
        Radians (0 when no segment passes that near).
    """
    lp = np.asarray(laser_points, float)
    d = np.asarray(detector_points, float)[None, :, :] - lp[:, None, :]
    length = np.linalg.norm(d, axis=2)
    u = d / length[..., None]
    w = np.asarray(center, float) - lp[:, None, :]
    t = np.clip(np.einsum("lsk,lsk->ls", w, u), 0.0, length)
    near = np.linalg.norm(w - t[..., None] * u, axis=2) <= radius
    if not near.any():
        return 0.0
    return float(np.arccos(np.clip(np.abs(u[..., 0][near]).min(), 0.0, 1.0)))


def _rim(radius, x, n=256):
    phi = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    return np.stack([np.full(n, x), radius * np.cos(phi), radius * np.sin(phi)], axis=1)


def ball_zone(radius, half_width, subdivisions=5):
    """The ball of ``radius`` cut to ``|x| <= half_width`` (a convex mesh)."""
    if not 0 < half_width < radius:
        raise ValueError(f"half_width: expected 0 < half_width < radius, found {half_width}")
    ball = trimesh.creation.icosphere(subdivisions, radius).vertices
    rim = np.sqrt(radius ** 2 - half_width ** 2)
    points = np.vstack([ball[np.abs(ball[:, 0]) < half_width], _rim(rim, half_width),
                        _rim(rim, -half_width)])
    return trimesh.convex.convex_hull(points)


def coin(radius, thickness, sections=128):
    """A disc of ``radius`` and ``thickness`` facing the walls (axis x)."""
    disc = trimesh.creation.cylinder(radius, thickness, sections=sections)
    return disc.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))


def disc_lens(radius, thickness, rim_angle, subdivisions=5):
    """A :func:`coin` with a convex lens of the same rim through it: two spherical caps
    meeting the disc's mid-plane at ``rim_angle`` (radians) at radius ``radius``; the
    two parts overlap (concatenated, not fused)."""
    if not 0 < rim_angle < np.pi / 2:
        raise ValueError(f"rim_angle: expected 0 < rim_angle < pi/2 rad, found {rim_angle}")
    rho = radius / np.sin(rim_angle)        # the caps' sphere
    off = rho * np.cos(rim_angle)           # its centre's distance from the mid-plane
    ball = trimesh.creation.icosphere(subdivisions, rho).vertices
    caps = [ball + (off, 0.0, 0.0), ball - (off, 0.0, 0.0)]
    points = [c[np.linalg.norm(c - (-o, 0.0, 0.0), axis=1) < rho]
              for c, o in zip(caps, (off, -off))]
    lens = trimesh.convex.convex_hull(np.vstack(points + [_rim(radius, 0.0)]))
    return trimesh.util.concatenate([coin(radius, thickness), lens])
