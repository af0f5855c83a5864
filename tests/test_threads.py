"""recognizer.threads: blocks cover the range once, run at the same time, and never start numba's threading layer."""

import subprocess
import sys
import threading

import pytest

from recognizer.threads import run_blocks, thread_count


def test_blocks_cover_the_range_once_in_order_of_their_starts():
    seen = []
    lock = threading.Lock()

    def call(i0, i1):
        with lock:
            seen.append((i0, i1))

    run_blocks(call, 10, 3)
    assert sorted(seen) == [(0, 4), (4, 8), (8, 10)]
    seen.clear()
    run_blocks(call, 10, 4, block=1)
    assert sorted(seen) == [(i, i + 1) for i in range(10)]
    seen.clear()
    run_blocks(call, 10, 4, min_block=512)        # one block: called directly
    assert seen == [(0, 10)]
    seen.clear()
    run_blocks(call, 0, 4)
    assert seen == []
    run_blocks(call, 5, 1)
    assert seen == [(0, 5)]


def test_blocks_run_at_the_same_time_and_errors_come_back():
    barrier = threading.Barrier(2, timeout=10)     # two blocks that each wait for the other
    run_blocks(lambda i0, i1: barrier.wait(), 2, 2)

    def fail(i0, i1):
        if i0 == 1:
            raise ValueError("block 1")

    with pytest.raises(ValueError, match="block 1"):
        run_blocks(fail, 3, 3)


def test_threads_are_kept_between_calls_and_nested_calls_do_not_wait_on_each_other():
    names = []
    lock = threading.Lock()

    def call(i0, i1):
        with lock:
            names.append(threading.current_thread().name)

    for _ in range(20):
        run_blocks(call, 4, 2)
    assert len(names) == 40 and len(set(names)) <= 2     # the same two threads at most, not new ones per call
    assert all(n.startswith("run_blocks-2") for n in names)

    done = []

    def outer(i0, i1):          # every thread of the pool busy with a block that itself runs blocks
        run_blocks(lambda a, b: done.append((i0, a)), 2, 2)

    run_blocks(outer, 2, 2)
    assert sorted(done) == [(0, 0), (0, 1), (1, 0), (1, 1)]


def test_every_block_ends_before_an_error_is_raised():
    import time

    ended = []

    def call(i0, i1):
        if i0 == 0:
            raise ValueError("first block")
        time.sleep(0.05)
        ended.append(i0)

    with pytest.raises(ValueError, match="first block"):
        run_blocks(call, 3, 3)
    assert sorted(ended) == [1, 2]


def test_a_forked_child_gets_threads_of_its_own():
    import os

    if not hasattr(os, "fork"):
        pytest.skip("no fork() on this platform")
    run_blocks(lambda a, b: None, 2, 2)          # the parent's pool exists
    pid = os.fork()
    if pid == 0:                                  # child: the parent's threads are gone, a new pool runs
        ok = []
        try:
            run_blocks(lambda a, b: ok.append(a), 2, 2)
        finally:
            os._exit(0 if sorted(ok) == [0, 1] else 1)
    _, status = os.waitpid(pid, 0)
    assert os.waitstatus_to_exitcode(status) == 0


def test_forest_and_occlusion_never_start_numbas_threading_layer():
    code = """
import sys, numpy as np
import harsim
from recognizer.forest import DEForestClassifier
from recognizer.threads import thread_count
from harsim.world.body import shared_body
from harsim.sensing.occlusion import BodyOcclusion
rng = np.random.default_rng(0)
X, y = rng.normal(size=(300, 6)), rng.integers(0, 3, 300)
f = DEForestClassifier(n_estimators=4, random_state=0, n_jobs=2).fit(X, y)
f.predict_proba(np.repeat(X, 4, axis=0)); f.apply(X)
b = shared_body(None)
BodyOcclusion(b).mask(np.tile(b.qpos0, (300, 1)), np.array([0.0, -3.0, 1.0]))
assert thread_count() >= 1
parallel = sys.modules.get("numba.np.ufunc.parallel")
print("started" if parallel is not None and getattr(parallel, "_is_initialized", False) else "never started")
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().endswith("never started")


def test_thread_count_is_numbas_setting():
    import os

    import numba

    env = {**os.environ, "NUMBA_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, "-c", "from recognizer.threads import thread_count; print(thread_count())"],
                         capture_output=True, text=True, env=env, timeout=120)
    assert out.stdout.strip() == "1", out.stderr[-1000:]
    if numba.config.NUMBA_NUM_THREADS >= 2:
        previous = numba.get_num_threads()
        try:
            numba.set_num_threads(1)                 # starts numba's layer: its setting is read from now on
            assert thread_count() == 1
            numba.set_num_threads(2)
            assert thread_count() == 2
        finally:
            numba.set_num_threads(previous)
