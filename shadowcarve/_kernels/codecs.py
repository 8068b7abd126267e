"""Kernels of :mod:`shadowcarve.io.codecs`: the checksum HDF5 stores with each chunk."""

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def fletcher32(data):
    """HDF5's Fletcher-32 checksum of ``data`` (uint8): 16-bit words read big-endian,
    sums folded every 360 words, an odd last byte as the high byte of a word."""
    n = data.shape[0]
    words = n // 2
    sum1 = np.uint32(0)
    sum2 = np.uint32(0)
    i = 0
    while words:
        run = 360 if words > 360 else words
        words -= run
        for _ in range(run):
            sum1 += (np.uint32(data[i]) << np.uint32(8)) | np.uint32(data[i + 1])
            sum2 += sum1
            i += 2
        sum1 = (sum1 & np.uint32(0xFFFF)) + (sum1 >> np.uint32(16))
        sum2 = (sum2 & np.uint32(0xFFFF)) + (sum2 >> np.uint32(16))
    if n % 2:
        sum1 += np.uint32(data[n - 1]) << np.uint32(8)
        sum2 += sum1
        sum1 = (sum1 & np.uint32(0xFFFF)) + (sum1 >> np.uint32(16))
        sum2 = (sum2 & np.uint32(0xFFFF)) + (sum2 >> np.uint32(16))
    sum1 = (sum1 & np.uint32(0xFFFF)) + (sum1 >> np.uint32(16))
    sum2 = (sum2 & np.uint32(0xFFFF)) + (sum2 >> np.uint32(16))
    return np.uint32((sum2 << np.uint32(16)) | sum1)
