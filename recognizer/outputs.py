"""Recognising the project's own output files, so a command rewrites what it wrote and nothing else.

Every command that writes checks each target with `recognizer.files.check_output`
before its long work starts: a target that exists is refused unless it was
written by the same command (or ``--force`` is given). "Written by" is read
from the file itself, never from its name alone:

* JSON reports carry a top-level ``"written_by": "<command>"`` key (`marked`);
  reports written before the key existed are recognised by a set of keys only
  that command writes (``legacy_keys``);
* PNG figures carry a ``written_by`` PNG text chunk (matplotlib ``savefig``
  metadata, see `png_metadata`); a matplotlib PNG without any marker at the
  exact name the command writes counts as an older output of the command;
* ``.npz`` files are recognised by the arrays only the project writes
  (``model_format_version`` for a recognizer model, the agent's keys);
* videos carry a trailing marker: an ISO-BMFF ``free`` box at the end of an
  ``.mp4`` / ``.m4v``, a RIFF ``JUNK`` chunk after an ``.avi`` (players skip
  both), see `append_video_marker`.

Nothing here loads arrays or unpickles: a check reads at most a few headers.
"""

from __future__ import annotations

import json
import os
import struct
import zipfile
from pathlib import Path
from typing import Callable, Iterable

from .files import atomic_write_json, check_output

__all__ = ["WRITTEN_BY", "append_video_marker", "check_report", "json_ours", "marked", "npz_ours",
           "png_metadata", "png_ours", "png_text", "video_ours", "write_report"]

WRITTEN_BY = "written_by"
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_JSON_LIMIT = 256 * 2**20  # a report bigger than this is not ours (and is not parsed)
_VIDEO_TAG = b"written_by="


def marked(obj: dict, what: str) -> dict:
    """``obj`` with ``"written_by": what`` first (all other keys unchanged)."""
    return {WRITTEN_BY: what, **{k: v for k, v in obj.items() if k != WRITTEN_BY}}


def json_ours(what: str, legacy_keys: Iterable[str] = (), legacy_without: Iterable[str] = ()
              ) -> Callable[[Path], bool]:
    """A predicate: is ``path`` a JSON report written by ``what``?

    True when its top-level object has ``written_by == what``, or has no
    ``written_by`` key, every key of ``legacy_keys`` (when given) and none of
    ``legacy_without`` (keys another command's older report adds).
    """
    legacy = frozenset(legacy_keys)
    without = frozenset(legacy_without)

    def ours(path: Path) -> bool:
        path = Path(path)
        if not path.is_file() or path.stat().st_size > _JSON_LIMIT:
            return False
        try:
            obj = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, ValueError):
            return False
        if not isinstance(obj, dict):
            return False
        if WRITTEN_BY in obj:
            return obj[WRITTEN_BY] == what
        return bool(legacy) and legacy <= obj.keys() and not (without & obj.keys())

    return ours


def check_report(path, what: str, *, force: bool = False, legacy_keys: Iterable[str] = (),
                 legacy_without: Iterable[str] = ()) -> Path:
    """`recognizer.files.check_output` for a JSON report written by ``what`` (its marker or ``legacy_keys``)."""
    return check_output(path, force=force, ours=json_ours(what, legacy_keys, legacy_without), kind="file",
                        what=what)


def write_report(path, obj: dict, what: str) -> Path:
    """``obj`` marked as written by ``what``, as indented JSON, atomically."""
    return atomic_write_json(path, marked(obj, what))


def png_metadata(what: str) -> dict:
    """The ``metadata=`` for matplotlib's ``savefig`` that marks a PNG as written by ``what``."""
    return {WRITTEN_BY: what}


def png_text(path: str | os.PathLike, limit: int = 64) -> dict[str, str]:
    """The ``tEXt`` chunks of a PNG (key -> value); {} when it is not a PNG.

    Reads chunk headers only (skipping image data), at most ``limit`` chunks.
    """
    out: dict[str, str] = {}
    try:
        with open(path, "rb") as f:
            if f.read(8) != _PNG_SIGNATURE:
                return {}
            for _ in range(limit):
                head = f.read(8)
                if len(head) < 8:
                    break
                n, kind = struct.unpack(">I4s", head)
                if kind == b"tEXt" and n <= 65536:
                    key, _, value = f.read(n).partition(b"\0")
                    out[key.decode("latin-1")] = value.decode("latin-1")
                    f.seek(4, os.SEEK_CUR)
                elif kind == b"IEND":
                    break
                else:
                    f.seek(n + 4, os.SEEK_CUR)
    except OSError:
        return {}
    return out


def png_ours(what: str, legacy: bool = True) -> Callable[[Path], bool]:
    """A predicate: is ``path`` a PNG written by ``what``?

    ``legacy``: a matplotlib PNG without any ``written_by`` marker (written
    before the marker existed, at the name the command writes) also counts.
    """

    def ours(path: Path) -> bool:
        text = png_text(path)
        if WRITTEN_BY in text:
            return text[WRITTEN_BY] == what
        return legacy and text.get("Software", "").startswith("Matplotlib")

    return ours


def npz_ours(keys: Iterable[str]) -> Callable[[Path], bool]:
    """A predicate: is ``path`` a ``.npz`` holding every array of ``keys``? (the zip directory only)"""
    wanted = {f"{k}.npy" for k in keys}

    def ours(path: Path) -> bool:
        try:
            with zipfile.ZipFile(path) as z:
                return wanted <= set(z.namelist())
        except (OSError, zipfile.BadZipFile, ValueError):
            return False

    return ours


def _video_marker(path: Path, what: str) -> bytes:
    payload = _VIDEO_TAG + what.encode("utf-8")
    if path.suffix.lower() == ".avi":
        payload += b"\0" * (len(payload) % 2)  # RIFF chunks are word-aligned
        return b"JUNK" + struct.pack("<I", len(payload)) + payload
    return struct.pack(">I", 8 + len(payload)) + b"free" + payload


def append_video_marker(path: str | os.PathLike, what: str) -> None:
    """Append the ``written_by`` marker to a finished video file (before it is renamed into place)."""
    path = Path(path)
    with open(path, "ab") as f:
        f.write(_video_marker(path, what))
        f.flush()
        os.fsync(f.fileno())


def video_ours(what: str) -> Callable[[Path], bool]:
    """A predicate: does the video at ``path`` end with the marker of ``what``?"""

    def ours(path: Path) -> bool:
        path = Path(path)
        tail = _video_marker(path, what)
        try:
            size = path.stat().st_size
            if size < len(tail):
                return False
            with open(path, "rb") as f:
                f.seek(size - len(tail))
                return f.read() == tail
        except OSError:
            return False

    return ours
