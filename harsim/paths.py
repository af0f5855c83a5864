"""Where harsim finds its data and keeps its caches: one module, so every path moves together.

Data (read-only, shipped in the package and read through `importlib.resources`):

- `DATA_DIR`: the package's ``data`` folder; in a source checkout its ``models`` and
  ``datasets`` entries point at the repository's top-level ``models/`` and
  ``datasets/`` folders, in an installed wheel they are copies;
- `MODELS_DIR` (MJCF files), `DATASETS_DIR` (recipes), `CLIPS_DIR` (the motion clips);
- `builtin_recipes` and `recipe_path`: a built-in recipe is addressable by name
  (``harsim generate daily-living``) as well as by path.

Caches (written): `cache_dir` (``scenarios``, ``models``, ``retarget``, ``numba``,
...) under `cache_root`: ``$HARSIM_CACHE``, else the platform's user cache folder,
never the install folder (`recognizer.cache`, which also points numba's kernel
cache there). Nothing is created until a cache writes into it.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from importlib import resources
from pathlib import Path

from recognizer.cache import CACHE_ENV, cache_dir, cache_root, user_cache_root

__all__ = ["DATA_DIR", "MODELS_DIR", "DATASETS_DIR", "CLIPS_DIR", "CACHE_ENV", "cache_root", "cache_dir",
           "user_cache_root", "builtin_recipes", "recipe_path", "data_path", "file_lock"]

#: The package's data folder (models/, datasets/ with the recipes and datasets/motions/ with the clips).
DATA_DIR = Path(os.fspath(resources.files("harsim") / "data"))
MODELS_DIR = DATA_DIR / "models"
DATASETS_DIR = DATA_DIR / "datasets"
CLIPS_DIR = DATASETS_DIR / "motions"


def data_path(relative: str | os.PathLike) -> Path:
    """A file of the package data by its path relative to `DATA_DIR` (``"datasets/smoke.toml"``),
    with symbolic links resolved (so that relative paths inside a recipe are read from where
    the file really is)."""
    rel = Path(relative)
    if rel.is_absolute() or ".." in rel.parts:
        raise ValueError(f"data_path: expected a path inside the package data, got {str(relative)!r}")
    return (DATA_DIR / rel).resolve()


def builtin_recipes() -> list[str]:
    """Names of the built-in recipes (``datasets/<name>.toml``), sorted."""
    return sorted(p.stem for p in DATASETS_DIR.glob("*.toml"))


def recipe_path(recipe: str | os.PathLike) -> Path:
    """The recipe file of ``recipe``: an existing path as it is, else a built-in recipe's name
    (``"daily-living"``, also ``"daily-living.toml"``). Anything else is returned unchanged, so
    that the recipe reader reports the missing file by the name it was given."""
    path = Path(recipe)
    if path.exists():
        return path
    text = os.fspath(recipe)
    if os.sep not in text and "/" not in text:
        name = text[:-5] if text.endswith(".toml") else text
        if name in builtin_recipes():
            return data_path(f"datasets/{name}.toml")
    return path


@contextlib.contextmanager
def file_lock(path: str | os.PathLike) -> Iterator[None]:
    """An exclusive lock on ``path`` (so parallel processes fill a cache entry once)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+") as fh:
        try:
            import fcntl  # POSIX only: no lock elsewhere

            fcntl.flock(fh, fcntl.LOCK_EX)
        except ImportError:  # pragma: no cover - not POSIX: no lock, at worst computed twice
            pass
        yield
