"""A numba cache locator that files kernels by package-relative folder (see `recognizer.cache`).

numba's own `UserProvidedCacheLocator` puts a kernel of ``/some/path/harsim/x.py``
under ``$NUMBA_CACHE_DIR/harsim_<sha1 of /some/path/harsim>``, so a copy of the same
code elsewhere (a wheel installed into another environment, a second checkout)
compiles everything again. `PackageLocator` uses ``$NUMBA_CACHE_DIR/pkg-harsim``
(the folder path from the top-level package down) instead. numba still checks each
cached entry against a hash of the source file's content (its source stamp), so
changed code is recompiled; two different versions of one file at two places take
turns in the same entry, which costs a recompile, never a wrong kernel.

numba imports this module by name (``NUMBA_CACHE_LOCATOR_CLASSES``, set by
`recognizer.cache.configure_numba`) when it first looks up a cached kernel.
"""

from __future__ import annotations

import os

from numba.core import config
from numba.core.caching import UserProvidedCacheLocator

__all__ = ["PackageLocator", "package_subpath"]


def package_subpath(py_file: str) -> str | None:
    """``pkg-<top package>[-<subpackage>...]`` for a file inside a package, else None."""
    folder = os.path.dirname(os.path.abspath(py_file))
    parts: list[str] = []
    while os.path.isfile(os.path.join(folder, "__init__.py")):
        folder, name = os.path.split(folder)
        parts.append(name)
        if not name:
            break
    if not parts or not all(parts):
        return None
    return "pkg-" + "-".join(reversed(parts))


class PackageLocator(UserProvidedCacheLocator):
    """`UserProvidedCacheLocator` with a package-relative cache folder (see the module docstring)."""

    def __init__(self, py_func, py_file):
        super().__init__(py_func, py_file)
        self._cache_path = os.path.join(config.CACHE_DIR, package_subpath(py_file))

    @classmethod
    def from_function(cls, py_func, py_file):
        if not config.CACHE_DIR or not os.path.exists(py_file) or package_subpath(py_file) is None:
            return None
        return super().from_function(py_func, py_file)
