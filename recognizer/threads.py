"""Run a numba kernel over blocks of items in Python threads, instead of numba's ``parallel=True``.

The batch kernels (the forest's fit, predict and apply; harsim's occlusion ray
casts) are plain ``nogil=True`` kernels over a range of trees, rows or frames;
`run_blocks` cuts the range into blocks and hands them to a few Python threads,
which run at the same time because the kernels release the GIL. Why not
``prange``: a ``parallel=True`` kernel costs seconds more to compile on a first
run (5.3 s for the forest's fit, 3.1 s for the occlusion mask, measured with an
empty numba cache), and numba's threading layer is what broke ``fork()`` (GNU
OpenMP; see `harsim`). Every item is computed by the same code whatever the
block it falls in, so results never depend on the thread count.

`thread_count` gives the default: numba's current setting
(``numba.set_num_threads``) once numba's threading layer is running, else
``NUMBA_NUM_THREADS`` (so reading it never starts the layer).
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import numba

__all__ = ["thread_count", "run_blocks", "running_layer"]


def running_layer() -> str | None:
    """The name of numba's threading layer ("tbb", "omp", "workqueue") once it has started, else None."""
    parallel = sys.modules.get("numba.np.ufunc.parallel")
    if parallel is not None and getattr(parallel, "_is_initialized", False):
        return str(numba.threading_layer())
    return None


def thread_count() -> int:
    """numba's thread setting: ``numba.get_num_threads()`` if its threading layer runs, else ``NUMBA_NUM_THREADS``."""
    if running_layer() is not None:
        return int(numba.get_num_threads())
    return int(numba.config.NUMBA_NUM_THREADS)


def run_blocks(call: Callable[[int, int], None], n: int, threads: int, *, block: int | None = None,
               min_block: int = 1) -> None:
    """``call(i0, i1)`` over consecutive blocks ``[i0, i1)`` that cover ``range(n)``.

    One call over everything when ``threads <= 1`` or there is a single block;
    else blocks of ``block`` items (default: ``n / threads`` rounded up, at
    least ``min_block``) run in ``threads`` Python threads, and the first
    exception raised by a block is raised here after every block has ended.
    ``call`` must write only its own items (the kernels do).
    """
    if n <= 0:
        return
    size = max(int(min_block), int(block) if block is not None else math.ceil(n / max(1, threads)))
    starts = range(0, n, size)
    if threads <= 1 or len(starts) == 1:
        call(0, n)
        return
    with ThreadPoolExecutor(max_workers=min(int(threads), len(starts))) as pool:
        futures = [pool.submit(call, i, min(n, i + size)) for i in starts]
    for f in futures:
        f.result()
