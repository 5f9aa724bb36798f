"""glibc's malloc, tuned for the simulator's and trainer's allocation pattern.

Every compiled simulator step returns about 40 fresh tensors (14 MB at 4,096
environments), and every PPO minibatch allocates and frees activations and gradients of
the same sizes again. glibc serves blocks above its mmap threshold with fresh ``mmap``
pages and gives freed memory at the top of the heap back to the kernel above its trim
threshold; both thresholds start low (128 kB) and adapt only slowly, so the same pages
are unmapped and faulted in again, step after step: ~144 page faults per step at
B = 4,096, about 10 % of the step's time in the kernel, and the first hundred or so
steps 3-4x slower than the steady state. Raising both thresholds keeps the freed blocks
in the heap for reuse: measured (``/usr/bin/time`` over ``benchmarks/sim_throughput.py``
and ``benchmarks/train_throughput.py``), the page faults of a run fall about 3x and
both benchmarks speed up (``docs/design.md``, "The compiled step without the gathers'
index arithmetic").

Why by hand: PyTorch's CPU tuning guide recommends preloading jemalloc or tcmalloc, which
needs a system library and an ``LD_PRELOAD`` before Python starts; two ``mallopt`` calls
at run time need neither. The cost is memory held, not returned: at most the trim
threshold of freed heap per process.

Only glibc has ``mallopt``; elsewhere (macOS, musl) :func:`tune_malloc` does nothing.
``RESFORM_MALLOC_TUNING=0`` turns it off.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os

M_TRIM_THRESHOLD = -1  # glibc's <malloc.h> parameter numbers
M_MMAP_THRESHOLD = -3
TRIM_THRESHOLD = 256 << 20  # bytes of free heap top kept before giving it back
MMAP_THRESHOLD = 32 << 20  # glibc's maximum on 64-bit: blocks below it come from the heap

_done: bool | None = None


def tune_malloc() -> bool:
    """Raise glibc's mmap and trim thresholds, once per process.

    Returns True where both were set (or already were), False where this is not glibc,
    the tuning is turned off, or glibc refused a value. Safe to call many times.
    """
    global _done
    if _done is not None:
        return _done
    _done = False
    if os.environ.get("RESFORM_MALLOC_TUNING", "1") == "0":
        return False
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name) if name else None
    except OSError:
        libc = None
    if libc is None or not hasattr(libc, "mallopt"):
        return False
    # mallopt returns 1 on success, 0 on a rejected value.
    _done = bool(libc.mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(
        libc.mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD))
    return _done
