"""The columnar reader's compiled gather: each message's words read once, checked, copied.

numpy's fancy indexing of the reader's byte-strided (unaligned) word view cost ~170-225 ns
per Imu-sized message, about 40 % of the reader's CPU (2026-12-25, bench/README.md
"bench_read.py"); this loop takes ~60 ns. Imported on the reader's first gather, so the
replayer and the nodes, which import the reader module for its chunk tools, never load
numba (~0.25 s).
"""
import mmap

from numba import njit
import numpy as np
from numpy.typing import NDArray


def anonymous(shape: tuple[int, int]) -> NDArray[np.uint64]:
    """A uint64 array (the gather's block) in an anonymous memory map of its own: its pages
    go back to the system as soon as it is dropped. From malloc, blocks freed by the main
    thread stayed in the pool threads' heaps (glibc's adaptive mmap threshold):
    load_recording of a 600 s file peaked at 2.83x the decoded arrays instead of 1.87x
    (2026-12-25)."""
    n = shape[0] * shape[1]
    if not n:
        return np.empty(shape, dtype=np.uint64)
    return np.frombuffer(mmap.mmap(-1, 8 * n), dtype=np.uint64, count=n).reshape(shape)


@njit(cache=True, nogil=True)
def gather_words(words, at, index, mask, want, out):   # pragma: no cover - compiled
    """``out[r, i] = words[at[i] + index[len(want) + r]]`` for every message ``i``, once the
    first ``len(want)`` words of message ``i`` equal ``want`` under ``mask``; False (``out``
    partly written) at the first message that breaks them.

    ``words[q]`` is the little-endian 8-byte word starting at byte ``q`` (a stride-1 view);
    every ``at[i] + index[j] + 8`` must lie within the buffer (the caller checks lengths).
    """
    k = want.size
    for i in range(at.size):
        a = at[i]
        for j in range(k):
            if (words[a + index[j]] & mask[j]) != want[j]:
                return False
        for j in range(k, index.size):
            out[j - k, i] = words[a + index[j]]
    return True
