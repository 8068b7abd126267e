"""Laser patterns: which spots are on in each measurement.

A pattern set is a ``(K, L)`` 0/1 array: row k lists the spots lit together in
measurement k (``K = L`` with the identity: one spot per measurement; ``K = 1``: every spot
at once, fully multiplexed).
"""

import numpy as np

from .errors import InputError

__all__ = ["per_spot_patterns", "grouped_patterns", "strided_patterns", "PATTERN_ORDERS"]

#: How :func:`grouped_patterns` groups the spots.
PATTERN_ORDERS = ("strided", "contiguous")


def per_spot_patterns(n_spots):
    """(L, L) uint8 identity: one spot per measurement."""
    return np.eye(n_spots, dtype=np.uint8)


def grouped_patterns(n_spots, n_measurements, order="strided"):
    """Split L spots into K groups, one group on per measurement.

    Parameters
    ----------
    n_spots : int
        L.
    n_measurements : int
        K, between 1 (fully multiplexed) and L (one spot per measurement).
    order : {'strided', 'contiguous'}
        ``'strided'`` puts spots ``k, k+K, k+2K, ...`` in group k (spread over the grid,
        so their arrival times differ); ``'contiguous'`` puts neighbouring spot indices
        together (with the grid index ``iu * nv + iv``: spots along one grid column).

    Returns
    -------
    patterns : (K, L) uint8
    """
    L, K = int(n_spots), int(n_measurements)
    if not 1 <= K <= L:
        raise InputError("n_measurements", f"expected 1 to {L} (the number of spots), "
                                           f"found {n_measurements}")
    pat = np.zeros((K, L), dtype=np.uint8)
    if order == "strided":
        pat[np.arange(L) % K, np.arange(L)] = 1
    elif order == "contiguous":
        pat[np.arange(L) * K // L, np.arange(L)] = 1
    else:
        raise InputError("order", f"expected 'strided' or 'contiguous', found {order!r}")
    return pat


def strided_patterns(n_spots, n_measurements):
    """(K, L) uint8: spot l is on in measurement ``l mod K`` (:func:`grouped_patterns`)."""
    return grouped_patterns(n_spots, n_measurements, "strided")
