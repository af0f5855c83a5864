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
import os
import sys
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor, wait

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

    The threads are kept for the next call (one pool per thread count, per
    process: starting two cost 0.35 ms a call, a fifth of a 211-frame clip's
    occlusion pass on 2 cores); a call made from inside one of them runs its
    blocks in a pool of its own, so nested calls never wait on each other.
    """
    if n <= 0:
        return
    size = max(int(min_block), int(block) if block is not None else math.ceil(n / max(1, threads)))
    starts = range(0, n, size)
    if threads <= 1 or len(starts) == 1:
        call(0, n)
        return
    workers = min(int(threads), len(starts))
    if getattr(_worker, "active", False):          # nested: the shared pool may be busy with our caller
        with ThreadPoolExecutor(max_workers=workers) as pool:
            futures = [pool.submit(call, i, min(n, i + size)) for i in starts]
    else:
        pool = _pool(workers)
        futures = [pool.submit(call, i, min(n, i + size)) for i in starts]
    wait(futures)       # every block ends before the first exception is raised
    for f in futures:
        f.result()


_worker = threading.local()
_pools: dict[int, ThreadPoolExecutor] = {}
_pools_lock = threading.Lock()


def _mark_worker() -> None:
    _worker.active = True


def _pool(workers: int) -> ThreadPoolExecutor:
    """The process's pool of ``workers`` threads (created on first use)."""
    with _pools_lock:
        pool = _pools.get(workers)
        if pool is None:
            pool = _pools[workers] = ThreadPoolExecutor(max_workers=workers, initializer=_mark_worker,
                                                        thread_name_prefix=f"run_blocks-{workers}")
        return pool


def _forget_pools() -> None:       # a forked child has none of its parent's threads
    global _pools_lock
    _pools.clear()
    _pools_lock = threading.Lock()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_pools)
