"""Where harsim keeps its caches: one function, so every cache moves together.

``cache_dir(name)`` is ``$HARSIM_CACHE/<name>`` when the environment variable
``HARSIM_CACHE`` is set, else ``<repository>/.cache/<name>``. Nothing is
created until a cache writes into it.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["ROOT", "cache_root", "cache_dir"]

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
