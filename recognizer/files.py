"""Atomic file writes: a temporary file beside the target, fsynced, then renamed over it.

An interrupted write never leaves a half file: the target is either the old
file or the complete new one.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


_UMASK = _umask()


class OutputExistsError(ValueError):
    """An output target exists and was not written by this project (pass ``--force``)."""


def check_output(path: str | os.PathLike, *, force: bool = False, ours=None,
                 kind: str = "file", what: str = "this command") -> Path:
    """Check that ``path`` may be written; returns it as a Path.

    ``kind`` is ``"file"`` or ``"dir"``. An existing target is refused
    (`OutputExistsError`, one line naming the path) unless ``force`` is true
    or ``ours(path)`` says it is this project's own output (recognised by its
    format header or manifest), so rewriting one's own output works. Path
    errors (a folder where a file is wanted, a file among the parents) raise
    ValueError with one line.
    """
    path = Path(path)
    for parent in path.parents:
        if parent.exists() and not parent.is_dir():
            raise ValueError(f"{path}: {parent} is a file, not a folder")
    if not path.exists():
        return path
    if kind == "file" and path.is_dir():
        raise ValueError(f"{path} is a folder; {what} writes a file there")
    if kind == "dir" and not path.is_dir():
        raise ValueError(f"{path} is a file; {what} writes a folder there")
    if kind == "dir" and not any(path.iterdir()):
        return path
    if force:
        return path
    if ours is not None:
        try:
            if ours(path):
                return path
        except Exception:  # noqa: BLE001 - an unreadable target is simply not ours
            pass
    raise OutputExistsError(f"{path} exists and was not written by {what}; "
                            f"pass --force to overwrite it")


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, *, suffix: str = ".tmp", durable: bool = True) -> Iterator[str]:
    """A temporary file name beside ``path`` (parents created) for a writer that wants a path
    (Parquet, an encoder); when the block succeeds the file is fsynced, given the usual
    permissions and renamed over ``path``; when it fails the temporary file is removed.
    ``suffix`` ends the temporary name (a video encoder picks its container by it).
    ``durable=False`` skips the fsync: the file is still whole or absent for every reader while the
    machine runs, but a power cut may leave it empty or short, so only for files whose every read
    checks a checksum and that can be made again (a dataset's parts)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix)
    os.close(fd)
    try:
        yield tmp
        if durable:
            with open(tmp, "rb+") as f:
                os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_UMASK)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_write(path: str | os.PathLike, data: bytes, *, durable: bool = True) -> Path:
    """Write ``data`` to ``path`` atomically (parents created); returns the path. ``durable``: as
    `atomic_path`'s."""
    with atomic_path(path, durable=durable) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
    return Path(path)


def atomic_write_json(path: str | os.PathLike, obj: Any) -> Path:
    """``obj`` as indented JSON, atomically."""
    return atomic_write(path, json.dumps(obj, indent=2).encode("utf-8"))


def atomic_savez(path: str | os.PathLike, **arrays: np.ndarray) -> Path:
    """``numpy.savez`` of plain arrays (loadable with ``allow_pickle=False``), atomically."""
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return atomic_write(path, buf.getvalue())


def json_safe(v: Any) -> Any:
    """``v`` with numpy scalars as Python numbers, tuples as lists, keys as str and NaN / inf as None."""
    if isinstance(v, dict):
        return {str(k): json_safe(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [json_safe(x) for x in v]
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v
