"""Where harsim and recognizer keep their caches, numba's compiled kernels included.

`cache_root` is ``$HARSIM_CACHE`` when that environment variable is set, else the
platform's user cache folder (``$XDG_CACHE_HOME/harsim`` or ``~/.cache/harsim`` on
Linux, ``~/Library/Caches/harsim`` on macOS, ``%LOCALAPPDATA%\\harsim\\Cache`` on
Windows): never the folder the packages are installed in. Nothing is created
until a cache writes into it.

`configure_numba` runs when `recognizer` is imported, before any numba import of
the two packages: unless the user chose otherwise in the environment it sets

- ``NUMBA_CACHE_DIR`` to ``cache_root() / "numba"`` (numba's default writes
  ``__pycache__`` folders next to the sources, that is into the installed
  package);
- ``NUMBA_CACHE_LOCATOR_CLASSES`` to `recognizer.numba_cache.PackageLocator`
  first, which files a kernel under its package-relative folder
  (``recognizer``, ``harsim``) instead of a hash of its absolute path. numba
  checks a cached kernel against a hash of its source file's content, so the
  same code installed at another path (a wheel in a fresh virtual environment,
  a second checkout) reuses the compiled kernels instead of compiling them
  again, and changed code is still recompiled;
- ``NUMBA_OPT`` to `NUMBA_OPT_LEVEL` (1): LLVM's light optimisation instead of
  numba's default 3. Measured on the two packages' kernels (issue 11): every
  kernel compiles in 57.5 s of CPU instead of 70.9 s in one process, a cold
  ``harsim warmup`` on 2 cores takes 39.1 / 44.6 s instead of 48.6 / 52.3 s,
  and the kernels run as fast (forward kinematics, occlusion and the Kinect
  model 62,000-64,000 frames/s against 62,000-66,000; a DE forest fit, the
  physics of 8 falls and a stream pass within 5%). Without fast-math LLVM may
  not reorder floating-point arithmetic at any level, so the results are the
  same bit for bit (the daily-living dataset's ``frames.parquet`` is
  byte-identical). numba reads the variable once, when it is imported, so it
  also applies to other numba code of the same process; set ``NUMBA_OPT=3``
  to have numba's default back.

If numba was imported before `recognizer`, the cache values are set on
``numba.config`` (read when a kernel is first compiled); the optimisation level
is then left as numba has it.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

__all__ = ["CACHE_ENV", "NUMBA_OPT_LEVEL", "cache_root", "cache_dir", "user_cache_root", "configure_numba", "LOCATORS", "numba_cache_folder",
           "cold_numba_cache", "first_compile_notice"]

#: The environment variable that moves every cache.
CACHE_ENV = "HARSIM_CACHE"

#: The ``NUMBA_OPT`` that `configure_numba` sets when the user has not (see the module docstring).
NUMBA_OPT_LEVEL = "1"

#: numba's cache locators, ours first (`recognizer.numba_cache`): the value given to
#: ``NUMBA_CACHE_LOCATOR_CLASSES`` (numba's own names as its caching module spells them).
LOCATORS = ("recognizer.numba_cache.PackageLocator", "UserProvidedCacheLocator", "InTreeCacheLocator",
            "UserWideCacheLocator", "IPythonCacheLocator", "ZipCacheLocator")


def user_cache_root() -> Path:
    """The platform's user cache folder for harsim (see the module docstring)."""
    if sys.platform == "win32":
        base = os.environ.get("LOCALAPPDATA") or str(Path.home() / "AppData" / "Local")
        return Path(base) / "harsim" / "Cache"
    if sys.platform == "darwin":
        return Path.home() / "Library" / "Caches" / "harsim"
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg) if xdg and Path(xdg).is_absolute() else Path.home() / ".cache"
    return base / "harsim"


def cache_root() -> Path:
    """``$HARSIM_CACHE`` (expanded, made absolute) or `user_cache_root`."""
    env = os.environ.get(CACHE_ENV)
    return Path(env).expanduser().absolute() if env else user_cache_root()


def cache_dir(name: str) -> Path:
    """The folder of one cache (``scenarios``, ``models``, ``numba``, ...) under `cache_root`."""
    if not isinstance(name, str) or not name or "/" in name or "\\" in name or name in (".", ".."):
        raise ValueError(f"cache_dir: expected a plain folder name, got {name!r}")
    return cache_root() / name


def configure_numba() -> None:
    """Point numba's cache at ``cache_dir("numba")`` with relocatable entries and set its
    optimisation level, unless the user set ``NUMBA_CACHE_DIR`` / ``NUMBA_CACHE_LOCATOR_CLASSES`` /
    ``NUMBA_OPT`` (see the module docstring)."""
    if not os.environ.get("NUMBA_CACHE_DIR"):
        os.environ["NUMBA_CACHE_DIR"] = str(cache_dir("numba"))
    if not os.environ.get("NUMBA_CACHE_LOCATOR_CLASSES"):
        os.environ["NUMBA_CACHE_LOCATOR_CLASSES"] = ",".join(LOCATORS)
    numba = sys.modules.get("numba")
    if numba is None and not os.environ.get("NUMBA_OPT"):
        os.environ["NUMBA_OPT"] = NUMBA_OPT_LEVEL
    config = getattr(numba, "config", None)
    if config is not None:     # imported already: its config was read before we set the variables
        if not getattr(config, "CACHE_DIR", ""):
            config.CACHE_DIR = os.environ["NUMBA_CACHE_DIR"]
        if not getattr(config, "CACHE_LOCATOR_CLASSES", ""):
            config.CACHE_LOCATOR_CLASSES = os.environ["NUMBA_CACHE_LOCATOR_CLASSES"]


def numba_cache_folder() -> str | None:
    """numba's cache folder when it has our layout (`recognizer.numba_cache.PackageLocator` first, kernels
    filed under ``pkg-recognizer``, ``pkg-harsim-<folder>``) and the JIT is on, else None (nothing
    reliable to say about what is compiled)."""
    import numba  # noqa: PLC0415  (heavy; and configured by then: recognizer imports this module before numba)

    config = numba.config
    if getattr(config, "DISABLE_JIT", False):
        return None      # NUMBA_DISABLE_JIT: nothing is compiled
    folder = getattr(config, "CACHE_DIR", "") or ""
    if not folder or not str(getattr(config, "CACHE_LOCATOR_CLASSES", "")).startswith(LOCATORS[0]):
        return None
    return str(folder)


def cold_numba_cache() -> str | None:
    """numba's cache folder when it holds no compiled kernel of the two packages yet (a first run: numba
    compiles each kernel when it is first called, then loads it from there), else None (also when
    `numba_cache_folder` is None)."""
    folder = numba_cache_folder()
    if folder is None:
        return None
    for pkg in ("recognizer", "harsim"):       # pkg-recognizer, pkg-harsim-world, pkg-harsim-motion, ...
        if any(Path(folder).glob(f"pkg-{pkg}*/*.nbi")):
            return None
    return folder


def first_compile_notice(prog: str) -> str | None:
    """A one-line notice on a first run (`cold_numba_cache`), else None. The command lines print it on
    stderr (`recognizer.warmup.warm_if_cold`)."""
    folder = cold_numba_cache()
    if folder is None:
        return None
    return (f"{prog}: first run with this cache: numba compiles its kernels as they are first used (a minute "
            f"or more in all, once) into {folder}; later runs load them")
