"""Where harsim keeps its caches: one function, so every cache moves together.

``cache_dir(name)`` is ``$HARSIM_CACHE/<name>`` when the environment variable
``HARSIM_CACHE`` is set, else ``<repository>/.cache/<name>``. Nothing is
created until a cache writes into it.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path

__all__ = ["ROOT", "cache_root", "cache_dir", "file_lock"]

#: The repository (the folder holding harsim/, models/ and datasets/).
ROOT = Path(__file__).resolve().parent.parent


def cache_root() -> Path:
    """``$HARSIM_CACHE`` (expanded) or ``<repository>/.cache``."""
    env = os.environ.get("HARSIM_CACHE")
    return Path(env).expanduser() if env else ROOT / ".cache"


def cache_dir(name: str) -> Path:
    """The folder of one cache (``scenarios``, ``models``, ...) under `cache_root`."""
    if not name or "/" in name or "\\" in name or name in (".", ".."):
        raise ValueError(f"cache_dir: expected a plain folder name, got {name!r}")
    return cache_root() / name


@contextlib.contextmanager
def file_lock(path: str | os.PathLike) -> Iterator[None]:
    """An exclusive lock on ``path`` (so parallel processes fill a cache entry once)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+") as fh:
        try:
            import fcntl

            fcntl.flock(fh, fcntl.LOCK_EX)
        except ImportError:  # pragma: no cover - not POSIX: no lock, at worst computed twice
            pass
        yield
