"""The depth order of a render on CPU: a stable, parallel radix argsort of float32 keys (numba).

numpy's argsort is one thread, and its stable variant ~6x slower than its default one at 200k keys; an LSD
radix sort is stable by construction (equal depths stay in index order, the reference's rule) and runs in
``parts`` parts (the threads): three passes of 11 bits over the keys' order-preserving 32-bit images.
"""

from __future__ import annotations

import numba
import numpy as np
from numba import njit, prange

_DIGIT_BITS = 11
_DIGITS = 1 << _DIGIT_BITS


@njit(parallel=True, cache=True)
def argsort_float32(values, parts):
    """(N,) float32 -> (N,) int64 indices that sort ``values`` ascending, equal values (-0.0 equal to 0.0) in index
    order. The values must not be NaN."""
    n = values.shape[0]
    bits = values.view(np.uint32)
    keys = np.empty(n, np.uint32)
    for i in prange(n):
        b = np.int64(bits[i])
        b = 0 if b == 0x80000000 else b  # -0.0 sorts as 0.0
        # order-preserving: a negative value's bits all flipped (larger magnitude first), a positive's sign bit set
        keys[i] = b ^ 0xFFFFFFFF if b >= 0x80000000 else b | 0x80000000
    index = np.arange(n).astype(np.int32)
    keys_next = np.empty(n, np.uint32)
    index_next = np.empty(n, np.int32)
    place = np.empty((parts, _DIGITS), np.int64)
    for shift in range(0, 32, _DIGIT_BITS):
        # part p's keys with digit d go after those of every smaller digit, and after parts < p's with digit d
        place[:] = 0
        for part in prange(parts):
            for i in range(part * n // parts, (part + 1) * n // parts):
                place[part, (np.int64(keys[i]) >> shift) & (_DIGITS - 1)] += 1
        total = 0
        for d in range(_DIGITS):
            for part in range(parts):
                count = place[part, d]
                place[part, d] = total
                total += count
        for part in prange(parts):
            for i in range(part * n // parts, (part + 1) * n // parts):
                d = (np.int64(keys[i]) >> shift) & (_DIGITS - 1)
                j = place[part, d]
                place[part, d] = j + 1
                keys_next[j] = keys[i]
                index_next[j] = index[i]
        keys, keys_next = keys_next, keys
        index, index_next = index_next, index
    return index.astype(np.int64)


def depth_order(depths: np.ndarray) -> np.ndarray:
    """(N,) camera depths -> (N,) int64 indices, nearest first, equal depths in index order (the reference's rule, a
    stable sort): float32 by ``argsort_float32`` on numba's threads, float64 (gradchecks) by numpy's stable sort."""
    if depths.dtype == np.float32:
        return argsort_float32(depths, numba.get_num_threads())
    return np.argsort(depths, kind="stable")
