"""harsim: MuJoCo humanoid, Kinect sensor model and Gymnasium environments (built on `recognizer`).

harsim's and recognizer's batch kernels no longer use numba's threading layer:
they are GIL-free kernels run over blocks in Python threads (`recognizer.threads`).
Importing harsim still selects numba's fork-safe threading layer
(`_use_forksafe_numba_threads`) for any ``parallel=True`` kernel of the user's:
numba picks, by default, TBB, else OpenMP, else its own workqueue; the wheels'
OpenMP layer is GNU OpenMP (libgomp), which cannot survive ``fork()`` once it has
run: a child forked after a parallel kernel aborts with "fork() called from a
process already using GNU OpenMP" at its first parallel region. That is what broke
``gymnasium.make_vec(id, n, vectorization_mode="async")`` (fork context on Linux)
after a simulation or ``check_env`` while the occlusion ray casts and the forest
were ``parallel=True`` kernels. ``NUMBA_THREADING_LAYER=forksafe`` makes numba take TBB when it is
installed, else the workqueue layer (on Linux it never takes GNU OpenMP), both safe
to fork; the workqueue layer must not be entered from two Python threads at once,
which no harsim or recognizer code does. A value the user set in the environment
is kept.
"""
__version__ = "0.1.0"

import os as _os
import sys as _sys
import warnings as _warnings


def _use_forksafe_numba_threads() -> None:
    """Ask numba for a fork-safe threading layer unless the user chose one (see the module docstring)."""
    if "NUMBA_THREADING_LAYER" in _os.environ:
        return
    _os.environ["NUMBA_THREADING_LAYER"] = "forksafe"          # read when numba is imported (and by children)
    numba = _sys.modules.get("numba")
    if numba is None:
        return
    numba.config.THREADING_LAYER = "forksafe"                   # imported already: effective until the first
    parallel = _sys.modules.get("numba.np.ufunc.parallel")      # parallel kernel; after one it is fixed
    if parallel is not None and getattr(parallel, "_is_initialized", False) and numba.threading_layer() == "omp":
        _warnings.warn("harsim: numba's GNU OpenMP threading layer is already running (a parallel kernel ran "
                       "before `import harsim`), so a fork (gymnasium's async vector envs) will abort; import "
                       "harsim first or set NUMBA_THREADING_LAYER=forksafe", RuntimeWarning, stacklevel=3)


_use_forksafe_numba_threads()

import recognizer as _recognizer  # noqa: E402,F401  (points numba's cache at the user cache: recognizer.cache)

from harsim.envs.registry import register_envs as _register_envs  # noqa: E402

_register_envs()  # harsim/ActivityStream-v0, harsim/AssistiveRobot-v0 (v0: native vector entry points)
