"""Model and agent files are untrusted input: read them without pickle and check every array.

Every loader of the project's own formats (`recognizer.forest.DEForestClassifier.load`
/ ``from_arrays``, `recognizer.model.ActivityModel.load`,
`recognizer.falls.FallParams.load`, `harsim.agents.agents.TabularAgent.load`) raises one
error type, `ModelFileError` (a ValueError), whose one-line message names the file
(and the key or field) and says what is wrong. A missing file raises
`ModelFileNotFoundError`, a subclass of both `ModelFileError` and FileNotFoundError,
so ``except FileNotFoundError`` and ``except ValueError`` both still catch it.

`read_npz` reads an .npz archive member by member with plain numpy headers
(never pickle): a file that is empty, truncated, bit-flipped (the zip CRC is
checked: every member is read to its end), a .npy or anything else, a member
holding Python objects, a header whose shape does not match the member's size,
or an archive over `MAX_NPZ_BYTES` uncompressed is refused before any array is
allocated from it.

`check_forest_arrays` then checks a forest completely, so that the numba
kernels of `recognizer._forest_kernels` may trust it: dtypes and shapes of
every key, counts (``n_nodes``, ``tree_offsets``, node arrays, ``classes`` vs
``values``, ``max_features_`` vs ``features`` and the saved parameters), every
tree a complete binary tree (each internal node's two children lie in its own
tree after it, each node but the root has exactly one parent, leaves have both
children -1), every used feature index in ``[0, n_features_in)`` and leaves'
feature slots -1, finite coefficients, and finite non-negative leaf class
fractions whose rows sum to 1. All checks are vectorised numpy: harsim's
default recognizer (100 trees, 27,210 nodes, 7.5 MB) loads in about 15 ms,
7 ms to read and 6.5 ms to check (``python bench/forest.py --load-only``).
"""

from __future__ import annotations

import dataclasses
import errno
import io
import json
import math
import os
import re
import struct
import zipfile
from pathlib import Path
from typing import Any, Mapping

import numpy as np

__all__ = ["ModelFileError", "ModelFileNotFoundError", "read_npz", "read_json_file", "json_scalar",
           "config_from_json", "check_forest_arrays", "int_scalar", "real_scalar", "bool_scalar",
           "real_array", "MAX_NPZ_BYTES", "MAX_NPZ_MEMBERS", "MAX_JSON_BYTES"]

#: Largest total uncompressed size of an .npz model or agent file `read_npz` reads
#: (the default stream recognizer is about 190 MB).
MAX_NPZ_BYTES = 1 << 30
#: Most arrays an .npz model or agent file may hold (a model has about 20).
MAX_NPZ_MEMBERS = 256
#: Largest JSON parameter file `read_json_file` reads.
MAX_JSON_BYTES = 1 << 20

_INT32_MAX = 2**31 - 1
_CHUNK = 1 << 18


class ModelFileError(ValueError):
    """A model, forest, fall-parameter or agent file (or array dict) that cannot be used.

    ``str(error)`` is one line, ``"<file>: <what is wrong>"``; ``path`` and
    ``problem`` hold the two parts.
    """

    def __init__(self, where: Any, problem: str):
        self.path = str(where)
        self.problem = " ".join(str(problem).split())
        self.message = f"{self.path}: {self.problem}"
        super().__init__(self.message)

    def __str__(self) -> str:
        return self.message


class ModelFileNotFoundError(ModelFileError, FileNotFoundError):
    """The file does not exist (also a FileNotFoundError, errno ENOENT)."""

    def __init__(self, where: Any, problem: str = "no such file"):
        super().__init__(where, problem)
        self.errno = errno.ENOENT
        self.strerror = self.problem
        self.filename = self.path


def _short(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    if len(text) > 160:
        text = text[:157] + "..."
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _open_checked(path: Path, what: str, limit: int) -> int:
    """Size of ``path``; ModelFileError for a missing, unreadable, empty or oversized file."""
    try:
        st = path.stat()
    except FileNotFoundError:
        raise ModelFileNotFoundError(path, f"cannot read the {what} file: no such file") from None
    except OSError as exc:
        raise ModelFileError(path, f"cannot read the {what} file ({_short(exc)})") from None
    if path.is_dir():
        raise ModelFileError(path, f"is a folder, not a {what} file")
    if st.st_size == 0:
        raise ModelFileError(path, f"empty file, not a {what} file")
    if st.st_size > limit:
        raise ModelFileError(path, f"{st.st_size} bytes: larger than the {limit} bytes a {what} file may have")
    return st.st_size


# the header numpy writes for plain arrays; anything else goes through numpy's own parser
_HEADER = re.compile(r"\{'descr': '([<>|=]?[a-zA-Z][0-9]*)', 'fortran_order': (True|False), "
                     r"'shape': \(((?:[0-9]+, ?)*[0-9]*)\), \} *\n")


def _read_header(member) -> tuple[tuple[int, ...], bool, np.dtype]:
    """(shape, fortran_order, dtype) of a .npy member, read like numpy does (a fast path for the
    headers numpy writes, numpy's parser for the rest)."""
    magic = member.read(8)
    if len(magic) != 8 or magic[:6] != b"\x93NUMPY":
        raise ValueError("not a .npy array (bad magic)")
    version = (magic[6], magic[7])
    if version == (1, 0):
        size = struct.unpack("<H", member.read(2))[0]
    elif version in ((2, 0), (3, 0)):
        size = struct.unpack("<I", member.read(4))[0]
    else:
        raise ValueError(f"unsupported .npy format version {version}")
    if size > 10000:
        raise ValueError(f"a .npy header of {size} bytes")
    header = member.read(size)
    if len(header) != size:
        raise ValueError("truncated .npy header")
    m = _HEADER.fullmatch(header.decode("latin1" if version < (3, 0) else "utf8"))
    if m:
        shape = tuple(int(x) for x in m.group(3).replace(" ", "").split(",") if x)
        return shape, m.group(2) == "True", np.dtype(m.group(1))
    fake = io.BytesIO(magic + (struct.pack("<H", size) if version == (1, 0) else struct.pack("<I", size)) + header)
    np.lib.format.read_magic(fake)
    if version == (1, 0):
        return np.lib.format.read_array_header_1_0(fake)
    if version == (2, 0):
        return np.lib.format.read_array_header_2_0(fake)
    reader = getattr(np.lib.format, "_read_array_header", None)
    if reader is None:
        raise ValueError(f"unsupported .npy format version {version}")
    return reader(fake, version)


def read_npz(path: str | os.PathLike, *, what: str = "model", known=None,
             scalars=()) -> dict[str, np.ndarray]:
    """Every array of the .npz archive ``path`` (no pickle), each read and CRC-checked in full.

    Raises `ModelFileNotFoundError` when the file is missing and `ModelFileError`
    (one line naming the file) for any other problem: not a zip archive (an empty
    file, a .npy, text), a damaged archive (truncated, bit flips: BadZipFile,
    zlib and CRC errors), members that are not .npy arrays or hold Python objects,
    a header whose shape and dtype do not match the member's size, a total
    uncompressed size over `MAX_NPZ_BYTES` (or more than `MAX_NPZ_MEMBERS` arrays).
    ``known`` (a collection or a predicate of key names) refuses other keys, and keys in
    ``scalars`` must be 0-d, both from the headers, before any data is read.
    """
    path = Path(path)
    _open_checked(path, what, MAX_NPZ_BYTES)
    try:
        fh = open(path, "rb")
    except OSError as exc:
        raise ModelFileError(path, f"cannot read the {what} file ({_short(exc)})") from None
    with fh:
        head = fh.read(8)
        if head.startswith(b"\x93NUMPY"):
            raise ModelFileError(path, f"a single .npy array, not a {what} file (.npz archive)")
        if not head.startswith(b"PK\x03\x04"):
            raise ModelFileError(path, f"not a {what} file (.npz archive): it does not start as a zip archive")
        fh.seek(0)
        try:
            return _read_members(fh, path, what, known, frozenset(scalars))
        except ModelFileError:
            raise
        except MemoryError:
            raise ModelFileError(path, f"damaged {what} file: an array too large for memory") from None
        except Exception as exc:  # noqa: BLE001 - zipfile / zlib / numpy header errors of a damaged file
            raise ModelFileError(path, f"damaged {what} file ({_short(exc)})") from None


def _read_members(fh, path: Path, what: str, known, scalars) -> dict[str, np.ndarray]:
    if known is not None and not callable(known):
        known = frozenset(known).__contains__
    out: dict[str, np.ndarray] = {}
    with zipfile.ZipFile(fh) as zf:
        infos = zf.infolist()
        if len(infos) > MAX_NPZ_MEMBERS:
            raise ModelFileError(path, f"{len(infos)} members: more than the {MAX_NPZ_MEMBERS} arrays a "
                                       f"{what} file may hold")
        total = sum(int(i.file_size) for i in infos)
        if total > MAX_NPZ_BYTES:
            raise ModelFileError(path, f"its arrays take {total} bytes uncompressed, more than the "
                                       f"{MAX_NPZ_BYTES} a {what} file may hold")
        for info in infos:
            name = info.filename
            if not name.endswith(".npy") or len(name) == 4:
                raise ModelFileError(path, f"member {name!r} is not a .npy array")
            key = name[:-4]
            if key in out:
                raise ModelFileError(path, f"key {key!r} appears twice")
            if known is not None and not known(key):
                raise ModelFileError(path, f"not a {what} file: unknown key {key!r}")
            with zf.open(info) as member:
                shape, fortran, dtype = _read_header(member)
                if dtype.hasobject:
                    raise ModelFileError(path, f"{key}: holds Python objects (dtype {dtype}); "
                                               f"{what} files hold plain arrays only")
                if key in scalars and tuple(shape) != ():
                    raise ModelFileError(path, f"{key}: expected a scalar, its header says shape {tuple(shape)}")
                count = math.prod(int(s) for s in shape)
                nbytes = count * dtype.itemsize
                header_bytes = member.tell()
                if header_bytes + nbytes != info.file_size:
                    raise ModelFileError(path, f"{key}: its header says shape {tuple(shape)} of {dtype} "
                                               f"({nbytes} bytes) but the member holds "
                                               f"{info.file_size - header_bytes} bytes")
                flat = np.empty(count, dtype=dtype)
                if nbytes:
                    view = memoryview(flat.view(np.uint8))
                    got = 0
                    while got < nbytes:   # in chunks that stay in cache (one big read copies thrice)
                        n = member.readinto(view[got:got + _CHUNK])
                        if not n:
                            raise ModelFileError(path, f"{key}: truncated array data")
                        got += n
                if member.read(1):  # also completes the CRC check of the member
                    raise ModelFileError(path, f"{key}: bytes after the array data")
            out[key] = flat.reshape(shape, order="F" if fortran else "C")
    return out


def read_json_file(path: str | os.PathLike, *, what: str) -> Any:
    """The JSON value of the text file ``path`` (at most `MAX_JSON_BYTES`), errors as `ModelFileError`."""
    path = Path(path)
    _open_checked(path, what, MAX_JSON_BYTES)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ModelFileError(path, f"cannot read {what} ({_short(exc)})") from None
    return _loads(text, path, "")


def _loads(text: str, where: Any, field: str) -> Any:
    prefix = f"{field}: " if field else ""
    try:
        return json.loads(text, parse_constant=_no_constant)
    except json.JSONDecodeError as exc:
        raise ModelFileError(where, f"{prefix}not valid JSON ({exc})") from None
    except (ValueError, RecursionError) as exc:
        raise ModelFileError(where, f"{prefix}not valid JSON ({_short(exc)})") from None


def _no_constant(name: str):
    raise ValueError(f"{name} is not a JSON number")


def json_scalar(arrays: Mapping[str, Any], key: str, where: Any, *, shown: str | None = None) -> Any:
    """The JSON value held by the 0-d string array ``arrays[key]``."""
    shown = shown or key
    a = _get(arrays, key, where, shown)
    if a.ndim != 0 or a.dtype.kind != "U":
        raise ModelFileError(where, f"{shown}: expected a JSON text (0-d string), got {_describe(a)}")
    return _loads(str(a[()]), where, shown)


def _get(arrays: Mapping[str, Any], key: str, where: Any, shown: str) -> np.ndarray:
    if key not in arrays:
        raise ModelFileError(where, f"missing key {shown!r}")
    a = arrays[key]
    try:
        a = np.asarray(a)
    except Exception as exc:  # noqa: BLE001 - a user's from_arrays dict may hold anything
        raise ModelFileError(where, f"{shown}: not an array ({_short(exc)})") from None
    if a.dtype.hasobject:
        raise ModelFileError(where, f"{shown}: holds Python objects (dtype object); expected plain numbers")
    return a


def _describe(a: np.ndarray) -> str:
    return f"shape {a.shape} of {a.dtype}"


def int_scalar(arrays, key, where, *, shown=None, lo=None, hi=None) -> int:
    """``arrays[key]`` as an int: a 0-d integer array (not bool) within [lo, hi]."""
    shown = shown or key
    a = _get(arrays, key, where, shown)
    if a.ndim != 0 or a.dtype.kind not in "iu":
        raise ModelFileError(where, f"{shown}: expected an integer scalar, got {_describe(a)}")
    v = int(a[()])
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        raise ModelFileError(where, f"{shown} is {v}, expected {_range(lo, hi)}")
    return v


def real_scalar(arrays, key, where, *, shown=None) -> float:
    """``arrays[key]`` as a finite float (a 0-d integer or float array)."""
    shown = shown or key
    a = _get(arrays, key, where, shown)
    if a.ndim != 0 or a.dtype.kind not in "iuf":
        raise ModelFileError(where, f"{shown}: expected a real scalar, got {_describe(a)}")
    v = float(a[()])
    if not math.isfinite(v):
        raise ModelFileError(where, f"{shown} is {v}, expected a finite number")
    return v


def bool_scalar(arrays, key, where, *, shown=None) -> bool:
    """``arrays[key]`` as a bool (a 0-d bool array)."""
    shown = shown or key
    a = _get(arrays, key, where, shown)
    if a.ndim != 0 or a.dtype.kind != "b":
        raise ModelFileError(where, f"{shown}: expected a bool scalar, got {_describe(a)}")
    return bool(a[()])


def _range(lo, hi) -> str:
    if lo is not None and hi is not None:
        return f"in [{lo}, {hi}]"
    return f">= {lo}" if lo is not None else f"<= {hi}"


def _int_array(arrays, key, where, shown, ndim, dtype, lo, hi) -> np.ndarray:
    a = _get(arrays, key, where, shown)
    if a.dtype.kind not in "iu" or a.ndim != ndim:
        raise ModelFileError(where, f"{shown}: expected a {ndim}-D integer array, got {_describe(a)}")
    if a.size:
        mn, mx = int(a.min()), int(a.max())
        if mn < lo or mx > hi:
            bad = mn if mn < lo else mx
            raise ModelFileError(where, f"{shown} holds {bad}, outside [{lo}, {hi}]")
    return np.ascontiguousarray(a, dtype=dtype)


def real_array(arrays, key, where, *, shown=None, ndim: int = 1, finite: bool = True) -> np.ndarray:
    """``arrays[key]`` as a C-contiguous float64 array of ``ndim`` dimensions (all finite unless
    ``finite=False``)."""
    shown = shown or key
    a = _get(arrays, key, where, shown)
    if a.dtype.kind not in "iuf" or a.ndim != ndim:
        raise ModelFileError(where, f"{shown}: expected a {ndim}-D array of real numbers, got {_describe(a)}")
    a = np.ascontiguousarray(a, dtype=np.float64)
    # a finite sum is the fast proof; an infinite one may still be an overflow of finite values
    with np.errstate(all="ignore"):     # no RuntimeWarning lines from a damaged file
        if finite and a.size and not np.isfinite(a.sum()) and not np.isfinite(a).all():
            _not_finite(a, where, shown)
    return a


def _not_finite(a: np.ndarray, where, shown) -> None:
    i = np.unravel_index(int(np.flatnonzero(~np.isfinite(a.reshape(-1)))[0]), a.shape)
    raise ModelFileError(where, f"{shown}{list(map(int, i))} is {a[i]}: values must be finite")


# --- configs as JSON ------------------------------------------------------------------

_JSON_KINDS = {
    "int": (lambda v: isinstance(v, int) and not isinstance(v, bool), "an integer"),
    "float": (lambda v: isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v),
              "a finite number"),
    "str": (lambda v: isinstance(v, str), "a string"),
    "bool": (lambda v: isinstance(v, bool), "true or false"),
}


def config_from_json(cls, data: Any, where: Any, field: str):
    """A frozen dataclass ``cls`` (`SelectionConfig`, `StreamConfig`) from its saved JSON object:
    unknown fields and values of the wrong JSON type are refused by name; missing fields take
    their defaults (files written before a field existed); then ``cls``'s own checks run."""
    if not isinstance(data, dict):
        raise ModelFileError(where, f"{field}: expected a JSON object, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(str(k) for k in data if k not in fields)
    if unknown:
        raise ModelFileError(where, f"{field}: unknown field(s) {unknown}; known: {sorted(fields)}")
    for name, value in data.items():
        kinds = [k.strip() for k in str(fields[name].type).split("|")]
        checks = [_JSON_KINDS[k] for k in kinds if k in _JSON_KINDS]
        if checks and not any(ok(value) for ok, _ in checks):
            want = " or ".join(text for _, text in checks)
            raise ModelFileError(where, f"{field}.{name} must be {want}, got {value!r}")
    try:
        return cls(**data)
    except (TypeError, ValueError) as exc:
        raise ModelFileError(where, f"{field}: {exc}") from None


# --- forests --------------------------------------------------------------------------

#: Keys of a saved forest (`DEForestClassifier.to_arrays`).
FOREST_KEYS = (
    "format_version", "params", "classes", "classes_object", "n_features_in", "max_features_", "n_nodes",
    "tree_offsets", "children_left", "children_right", "features", "coefficients", "values", "fit_seconds",
)


#: Keys a saved forest may hold besides `FOREST_KEYS`: the column names of a DataFrame it was fitted on.
FOREST_OPTIONAL_KEYS = ("feature_names_in",)

#: The 0-d keys of a saved forest.
FOREST_SCALARS = ("format_version", "params", "classes_object", "n_features_in", "max_features_", "fit_seconds")


def check_forest_arrays(arrays: Mapping[str, Any], where: Any, *, prefix: str = "",
                        format_version: int = 1, param_names=()) -> dict[str, Any]:
    """Validate the arrays of a saved forest; return them typed for the kernels.

    ``prefix`` is prepended to key names in messages (``"forest."`` inside an
    `ActivityModel` file). Returns a dict with ``params`` (dict), ``classes``,
    ``n_features_in``, ``max_features_``, ``fit_seconds`` and the arrays
    ``n_nodes``, ``tree_offsets`` (int64), ``children_left``, ``children_right``,
    ``features`` (int32), ``coefficients``, ``values`` (float64), all C-contiguous.
    Raises `ModelFileError` naming the key and the first offending node.
    """
    def name(key):
        return prefix + key

    if "format_version" not in arrays:
        raise ModelFileError(where, f"no {name('format_version')}: not a saved DEForestClassifier")
    version = int_scalar(arrays, "format_version", where, shown=name("format_version"))
    if version != format_version:
        raise ModelFileError(where, f"{name('format_version')} is {version}; this code reads "
                                    f"format_version {format_version} only")
    missing = [name(k) for k in FOREST_KEYS if k not in arrays]
    if missing:
        raise ModelFileError(where, f"lacks {missing}: not a complete saved DEForestClassifier")
    extra = sorted(name(k) for k in arrays if k not in FOREST_KEYS and k not in FOREST_OPTIONAL_KEYS)
    if extra:
        raise ModelFileError(where, f"unknown key(s) {extra} in a saved DEForestClassifier")

    params = json_scalar(arrays, "params", where, shown=name("params"))
    if not isinstance(params, dict):
        raise ModelFileError(where, f"{name('params')}: expected a JSON object, got {type(params).__name__}")
    unknown = sorted(str(k) for k in params if k not in param_names)
    if unknown:
        raise ModelFileError(where, f"{name('params')}: unknown parameter(s) {unknown}")

    out: dict[str, Any] = {"params": params}
    classes = _get(arrays, "classes", where, name("classes"))
    if classes.ndim != 1 or classes.dtype.kind not in "biufUS":
        raise ModelFileError(where, f"{name('classes')}: expected a 1-D array of labels, got {_describe(classes)}")
    if len(classes) == 0:
        raise ModelFileError(where, f"{name('classes')} is empty")
    if classes.dtype.kind == "f" and not np.isfinite(classes).all():
        raise ModelFileError(where, f"{name('classes')} holds NaN or infinity")
    if len(np.unique(classes)) != len(classes):
        raise ModelFileError(where, f"{name('classes')} holds duplicate labels")
    out["classes_object"] = bool_scalar(arrays, "classes_object", where, shown=name("classes_object"))
    out["classes"] = classes
    n_classes = len(classes)

    d = out["n_features_in"] = int_scalar(arrays, "n_features_in", where, shown=name("n_features_in"),
                                          lo=1, hi=_INT32_MAX)
    if "feature_names_in" in arrays:
        names = _get(arrays, "feature_names_in", where, name("feature_names_in"))
        if names.shape != (d,) or names.dtype.kind != "U":
            raise ModelFileError(where, f"{name('feature_names_in')}: expected {d} strings (one per feature), "
                                        f"got {_describe(names)}")
        if len(np.unique(names)) != d:
            raise ModelFileError(where, f"{name('feature_names_in')} holds duplicate names")
        out["feature_names_in"] = names
    k = out["max_features_"] = int_scalar(arrays, "max_features_", where, shown=name("max_features_"),
                                          lo=1, hi=d)
    out["fit_seconds"] = real_scalar(arrays, "fit_seconds", where, shown=name("fit_seconds"))

    n_nodes = _int_array(arrays, "n_nodes", where, name("n_nodes"), 1, np.int64, 1, _INT32_MAX)
    n_trees = len(n_nodes)
    if n_trees == 0:
        raise ModelFileError(where, f"{name('n_nodes')} is empty: a forest needs at least one tree")
    offsets = _int_array(arrays, "tree_offsets", where, name("tree_offsets"), 1, np.int64, 0, _INT32_MAX)
    if len(offsets) != n_trees + 1:
        raise ModelFileError(where, f"{name('tree_offsets')} has {len(offsets)} entries, expected "
                                    f"{n_trees + 1} ({n_trees} trees in {name('n_nodes')})")
    if offsets[0] != 0:
        raise ModelFileError(where, f"{name('tree_offsets')}[0] is {offsets[0]}, expected 0")
    steps = np.diff(offsets)
    if not np.array_equal(steps, n_nodes):
        t = int(np.flatnonzero(steps != n_nodes)[0])
        raise ModelFileError(where, f"tree {t}: {name('tree_offsets')} give it {steps[t]} nodes, "
                                    f"{name('n_nodes')} says {n_nodes[t]}")
    total = int(offsets[-1])

    left = _int_array(arrays, "children_left", where, name("children_left"), 1, np.int32, -1, _INT32_MAX)
    right = _int_array(arrays, "children_right", where, name("children_right"), 1, np.int32, -1, _INT32_MAX)
    for key, a in (("children_left", left), ("children_right", right)):
        if a.shape != (total,):
            raise ModelFileError(where, f"{name(key)} has shape {a.shape}, expected ({total},) "
                                        f"(the nodes of {name('tree_offsets')})")
    features = _int_array(arrays, "features", where, name("features"), 2, np.int32, -1, _INT32_MAX)
    if features.shape != (total, k):
        raise ModelFileError(where, f"{name('features')} has shape {features.shape}, expected ({total}, {k}) "
                                    f"(nodes x {name('max_features_')})")
    coefficients = real_array(arrays, "coefficients", where, shown=name("coefficients"), ndim=2)
    if coefficients.shape != (total, k):
        raise ModelFileError(where, f"{name('coefficients')} has shape {coefficients.shape}, expected "
                                    f"({total}, {k})")
    values = real_array(arrays, "values", where, shown=name("values"), ndim=2, finite=False)
    if values.shape != (total, n_classes):
        raise ModelFileError(where, f"{name('values')} has shape {values.shape}, expected ({total}, {n_classes}) "
                                    f"(nodes x {n_classes} classes)")

    _check_trees(where, name, offsets, n_nodes, left, right, features, d)
    with np.errstate(all="ignore"):     # no RuntimeWarning lines from a damaged file
        _check_values(values, where, name, n_classes)
    out.update(n_nodes=n_nodes, tree_offsets=offsets, children_left=left, children_right=right,
               features=features, coefficients=coefficients, values=values)
    return out


def _check_values(values, where, name, n_classes) -> None:
    """Finite, non-negative class fractions whose rows sum to 1."""
    # min >= 0 fails on NaN too; the row sums catch +inf
    if values.size and not values.min() >= 0:
        if not np.isfinite(values).all():
            _not_finite(values, where, name("values"))
        i = int(np.flatnonzero((values < 0).any(axis=1))[0])
        raise ModelFileError(where, f"{name('values')}: node {i} has a negative class fraction")
    sums = values @ np.ones(n_classes)
    off = ~(np.abs(sums - 1.0) <= 1e-6)
    if off.any():
        if not np.isfinite(values).all():
            _not_finite(values, where, name("values"))
        i = int(np.flatnonzero(off)[0])
        raise ModelFileError(where, f"{name('values')}: node {i}'s class fractions sum to {sums[i]:.6g}, not 1")


def _check_trees(where, name, offsets, n_nodes, left, right, features, d) -> None:
    """Each tree a complete binary tree over its own nodes, features in range (vectorised)."""
    total = len(left)
    node = np.arange(total, dtype=np.int64)
    tree = np.repeat(np.arange(len(n_nodes), dtype=np.int64), n_nodes)
    end = offsets[1:][tree]
    leaf = left < 0
    mixed = leaf != (right < 0)
    if mixed.any():
        i = int(np.flatnonzero(mixed)[0])
        raise ModelFileError(where, f"node {i} (tree {tree[i]}): {name('children_left')} is {left[i]} but "
                                    f"{name('children_right')} is {right[i]} (leaves have both -1)")
    inner = ~leaf
    for key, child in (("children_left", left), ("children_right", right)):
        c = child.astype(np.int64)
        bad = inner & ((c <= node) | (c >= end))
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            t = int(tree[i])
            raise ModelFileError(where, f"node {i} (tree {t}): {name(key)} is {c[i]}, outside its tree's nodes "
                                        f"after it ({i + 1} .. {int(end[i]) - 1})")
    parents = np.bincount(np.concatenate([left[inner], right[inner]]).astype(np.int64), minlength=total)
    expect = np.ones(total, dtype=np.int64)
    expect[offsets[:-1]] = 0
    wrong = parents != expect
    if wrong.any():
        i = int(np.flatnonzero(wrong)[0])
        what = "the root" if expect[i] == 0 else "a node"
        raise ModelFileError(where, f"node {i} (tree {tree[i]}) is {what} with {parents[i]} parents, expected "
                                    f"{expect[i]}: the tree is not a complete binary tree")
    # features >= -1 already; -1 exactly at leaves (all slots), in [0, d) at internal nodes
    if features.size and (features.max() >= d or not ((features < 0) == leaf[:, None]).all()):
        for i in np.flatnonzero(((features < 0) != leaf[:, None]).any(axis=1) | (features >= d).any(axis=1)):
            i = int(i)
            if leaf[i]:
                raise ModelFileError(where, f"leaf {i} (tree {tree[i]}): {name('features')} must be -1 at leaves, "
                                            f"got {features[i].tolist()}")
            bad = [int(v) for v in features[i] if v < 0 or v >= d][0]
            raise ModelFileError(where, f"node {i} (tree {tree[i]}): {name('features')} uses feature {bad}, "
                                        f"outside [0, {d}) ({name('n_features_in')})")
