"""Model, forest, agent and fall-parameter files are untrusted input (issue 8).

One small forest, ActivityModel, TabularAgent and FallParams file are written
once; a few hundred corrupted copies are made from them (seeded): random bytes,
truncations, bit flips, other kinds of file and, above all, edited arrays saved
as valid .npz files (indices out of range, negative, self- and back-links,
cycles, NaN / inf, wrong dtypes and shapes, inconsistent counts, missing and
extra keys, bad JSON). A SUBPROCESS (this file run as a script) passes each
through every loader: `DEForestClassifier.load` / ``from_arrays``,
`ActivityModel.load`, `harsim.envs.keypose_model.resolve_model` (the env's ``model=``),
`TabularAgent.load`, `harsim.agents.agents.load_agent`, `FallParams.load`. Each
answer must be a one-line `recognizer.ModelFileError` naming the file, or a
model whose predictions equal a plain-Python traversal of the same arrays;
a segfault ends the subprocess, which fails the test. The subprocess also
puts 1,500 forests with random elements replaced through ``from_arrays``.
"""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
import zipfile
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SEED = 8
FOREST_KEYS = ("format_version", "params", "classes", "classes_object", "n_features_in", "max_features_", "n_nodes",
               "tree_offsets", "children_left", "children_right", "features", "coefficients", "values",
               "fit_seconds")
LOADERS = {
    "forest": ("DEForestClassifier.load", "DEForestClassifier.from_arrays"),
    "model": ("ActivityModel.load", "resolve_model", "DEForestClassifier.from_arrays"),
    "agent": ("TabularAgent.load", "load_agent"),
    "params": ("FallParams.load",),
}


# --- the reference: a plain-Python traversal of the arrays as stored ---------------------------

def reference_forest(arrays, X, prefix=""):
    """(leaves (n, T), class shares (n, C)) of rows X by walking the stored arrays in Python."""
    def g(k):
        return np.asarray(arrays[prefix + k])

    left, right = g("children_left").astype(np.int64), g("children_right").astype(np.int64)
    feat, coef = g("features").astype(np.int64), g("coefficients").astype(np.float64)
    values, offsets = g("values").astype(np.float64), g("tree_offsets").astype(np.int64)
    n_trees = len(offsets) - 1
    leaves = np.empty((len(X), n_trees), np.int64)
    proba = np.zeros((len(X), values.shape[1]))
    for r, x in enumerate(X):
        for t in range(n_trees):
            node, steps = int(offsets[t]), 0
            while left[node] >= 0:
                s = 0.0
                for j in range(feat.shape[1]):
                    s += float(coef[node, j]) * float(x[feat[node, j]])
                node = int(left[node] if s < 1.0 else right[node])
                steps += 1
                if steps > len(left):
                    raise AssertionError("the reference walk does not end: a cycle was accepted")
            leaves[r, t] = node
            proba[r] += values[node]
    return leaves, proba / n_trees


def normalized(arrays, X):
    lo = np.asarray(arrays["normalizer.min"], np.float64)
    span = np.asarray(arrays["normalizer.max"], np.float64) - lo
    ok = span > 0
    return np.where(ok, (X - lo) / np.where(ok, span, 1.0), 0.0)


# --- the base files ------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def base(tmp_path_factory):
    from synthetic import make_dataset

    from harsim.agents.agents import TabularAgent
    from recognizer.falls import FallParams
    from recognizer.forest import DEForestClassifier
    from recognizer.model import ActivityModel, windows_dataset
    from recognizer.selection import SelectionConfig, StreamConfig

    d = tmp_path_factory.mktemp("fuzz-base")
    rng = np.random.default_rng(SEED)
    X = rng.normal(size=(150, 10))
    y = np.array(["a", "b", "c"])[(X[:, 0] + X[:, 1] > 0).astype(int) + (X[:, 2] > 1.0)]
    forest = DEForestClassifier(n_estimators=7, unknown_threshold=0.3, random_state=SEED, n_jobs=1).fit(X, y)
    forest.save(d / "forest.npz")
    np.save(d / "rows-forest.npy", np.concatenate([X[:30], rng.normal(scale=2.0, size=(10, 10))]))

    seqs = make_dataset(subjects=("s1", "s2"), n_frames=200)
    model = ActivityModel(SelectionConfig(approach=2), DEForestClassifier(n_estimators=5, random_state=SEED,
                                                                          unknown_threshold=0.3, n_jobs=1),
                          normalize=True, stream=StreamConfig(global_features=False)).fit(seqs)
    model.save(d / "model.npz")
    W, _ = windows_dataset(seqs, model.config, mirror=False)
    np.save(d / "rows-model.npy", np.concatenate([W[:25], W[:5] * 1.3]))

    agent = TabularAgent(model.classes_, seed=SEED)
    for i in range(200):
        s, s2 = int(rng.integers(len(agent.Q))), int(rng.integers(len(agent.Q)))
        agent.learn(s, int(rng.integers(5)), float(rng.normal()), s2)
    agent.save(d / "agent.npz")
    FallParams().replace(down_height_m=0.33).save(d / "params.json")
    (d / "classes.json").write_text(json.dumps([str(c) for c in model.classes_]))
    return d


# --- corruptions ---------------------------------------------------------------------------------

class Cases:
    def __init__(self, folder: Path):
        self.folder = folder
        self.cases = []

    def add(self, family: str, kind: str, label: str, expect: str, *, data: bytes | None = None,
            arrays: dict | None = None, compressed: bool = False, path: Path | None = None, base=None) -> None:
        p = path or self.folder / f"{len(self.cases):04d}-{family}-{kind}{'.json' if family == 'params' else '.npz'}"
        if data is not None:
            p.write_bytes(data)
        elif arrays is not None:
            buf = io.BytesIO()
            (np.savez_compressed if compressed else np.savez)(buf, **arrays)
            p.write_bytes(buf.getvalue())
        self.cases.append({"path": str(p), "family": family, "kind": kind, "label": label, "expect": expect,
                           "base": str(base) if base else None})


def byte_cases(c: Cases, family: str, src: Path, rng) -> None:
    raw = src.read_bytes()
    npz = family != "params"
    c.add(family, "bytes", "empty file", "error", data=b"")
    for n in (1, 50, 4000):
        c.add(family, "bytes", f"{n} random bytes", "error", data=rng.bytes(n))
    for cut in sorted({1, 8, len(raw) // 3, len(raw) // 2, len(raw) - 22, len(raw) - 1,
                       *rng.integers(2, len(raw) - 1, size=4).tolist()}):
        c.add(family, "bytes", f"truncated at {cut} of {len(raw)}", "error" if npz else "either", data=raw[:cut])
    for _ in range(24):
        pos, bit = int(rng.integers(len(raw))), int(rng.integers(8))
        b = bytearray(raw)
        b[pos] ^= 1 << bit
        c.add(family, "bytes", f"bit {bit} of byte {pos} flipped", "either", data=bytes(b), base=src)
    for _ in range(3):
        pos = int(rng.integers(len(raw) - 64))
        b = bytearray(raw)
        b[pos:pos + 64] = rng.bytes(64)
        c.add(family, "bytes", f"64 bytes overwritten at {pos}", "either", data=bytes(b), base=src)
    c.add(family, "bytes", "text", "error", data=b"this is not a model\n")
    c.add(family, "missing", "missing file", "missing", path=c.folder / f"no-such-{family}-file.npz")
    folder = c.folder / f"a-folder-{family}.npz"
    folder.mkdir()
    c.add(family, "bytes", "a folder", "error", path=folder)
    if npz:
        buf = io.BytesIO()
        np.save(buf, np.arange(5))
        c.add(family, "bytes", "a .npy array", "error", data=buf.getvalue())
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w") as z:
            z.writestr("readme.txt", "hello")
        c.add(family, "bytes", "a zip without .npy members", "error", data=buf.getvalue())
        arrays = dict(np.load(src, allow_pickle=False))
        first = sorted(arrays)[0]
        c.add(family, "bytes", "a pickled object array", "error",
              arrays={**arrays, first: np.array([{"x": 1}, None], dtype=object)})
        # a member whose header claims a much larger shape than its data
        buf = io.BytesIO()
        with zipfile.ZipFile(io.BytesIO(raw)) as zin, zipfile.ZipFile(buf, "w") as zout:
            for info in zin.infolist():
                body = zin.read(info)
                if info.filename.endswith(("children_left.npy", "Q.npy")):
                    member = io.BytesIO(body)
                    np.lib.format.read_magic(member)
                    shape, fortran, dtype = np.lib.format.read_array_header_1_0(member)
                    head = io.BytesIO()
                    np.lib.format.write_array_header_1_0(head, {"descr": np.lib.format.dtype_to_descr(dtype),
                                                                "fortran_order": fortran,
                                                                "shape": (100_000_000_000, *shape[1:])})
                    body = head.getvalue() + body[member.tell():]
                zout.writestr(info.filename, body)
        c.add(family, "bytes", "a header claiming 1e11 rows", "error", data=buf.getvalue())
    else:
        c.add(family, "bytes", "not UTF-8", "error", data=b'{"down_height_m": "\xff\xfe"}')
        c.add(family, "bytes", "deeply nested", "error", data=b"[" * 100000 + b"]" * 100000)
        c.add(family, "bytes", "over 1 MiB", "error", data=b'{"down_height_m": 0.3' + b" " * (1 << 20) + b"}")


def forest_edits(a: dict, rng, prefix: str):
    """(label, expect, edit) with edit(dict) -> None, for the forest arrays under ``prefix``."""
    k = lambda name: prefix + name  # noqa: E731
    left, right = a[k("children_left")], a[k("children_right")]
    offsets = a[k("tree_offsets")]
    n, d = len(left), int(a[k("n_features_in")])
    inner = np.flatnonzero(left >= 0)
    leaves = np.flatnonzero(left < 0)
    tree_of = np.repeat(np.arange(len(offsets) - 1), np.diff(offsets))
    pick = lambda arr: int(arr[rng.integers(len(arr))])  # noqa: E731
    i, j, leaf = pick(inner), pick(inner), pick(leaves)
    deep = int(inner[inner > offsets[1]][0]) if (inner > offsets[1]).any() else i  # an inner node not a root
    root_of = lambda node: int(offsets[tree_of[node]])  # noqa: E731
    later_leaf = [int(x) for x in leaves if tree_of[x] == tree_of[i] and x > i and x not in (left[i], right[i])]
    params = json.loads(str(a[k("params")]))
    E = []

    def at(key, idx, value, dtype=None):
        def edit(b):
            arr = np.array(b[k(key)], dtype=dtype) if dtype else b[k(key)].copy()
            arr[idx] = value
            b[k(key)] = arr
        return edit

    def put(key, value):
        def edit(b):
            b[k(key)] = value(b[k(key)]) if callable(value) else value
        return edit

    def with_params(**changes):
        return put("params", np.array(json.dumps({**params, **changes})))

    for node in (i, j):
        E += [(f"children_left[{node}] = n + 5", "error", at("children_left", node, n + 5)),
              (f"children_right[{node}] = 10**6", "error", at("children_right", node, 10**6)),
              (f"children_left[{node}] = -2", "error", at("children_left", node, -2)),
              (f"children_right[{node}] = -7", "error", at("children_right", node, -7)),
              (f"children_left[{node}] = {node} (self-link)", "error", at("children_left", node, node)),
              (f"children_right[{node}] = {node} (self-link)", "error", at("children_right", node, node)),
              (f"children_left[{node}] -> its root (back-link)", "error",
               at("children_left", node, root_of(node)))]
    E += [(f"children_right[{deep}] -> an earlier node (cycle)", "error",
           at("children_right", deep, int(offsets[tree_of[deep]]) + 1)),
          (f"children_left[{i}] = children_right[{i}]", "error", at("children_left", i, int(right[i]))),
          (f"children_right[{i}] = 2**31 - 1", "error", at("children_right", i, 2**31 - 1)),
          (f"children_left[{i}] -> the next tree's root", "error",
           at("children_left", i, int(offsets[(tree_of[i] + 1) % (len(offsets) - 1)]))),
          (f"children_right[{i}] = -1 (half a leaf)", "error", at("children_right", i, -1)),
          (f"children_left[{leaf}] = {leaf} + 1 (leaf with one child)", "error", at("children_left", leaf, leaf + 1)),
          ("children_left as float64", "error", put("children_left", lambda v: v.astype(np.float64))),
          ("children_right as complex", "error", put("children_right", lambda v: v.astype(np.complex128))),
          ("children_left as strings", "error", put("children_left", lambda v: v.astype(str))),
          ("children_left as bool", "error", put("children_left", lambda v: v >= 0)),
          ("children_left 2-D", "error", put("children_left", lambda v: v.reshape(-1, 1))),
          ("children_right one short", "error", put("children_right", lambda v: v[:-1])),
          ("children_left as int64 beyond int32", "error", at("children_left", i, 2**40, np.int64))]
    if later_leaf:
        E.append((f"children_left[{i}] -> leaf {later_leaf[0]} (two parents)", "error",
                  at("children_left", i, later_leaf[0])))
    for bad in (d, d + 100, 2**31 - 1, -2, -1):
        E.append((f"features[{i}, 0] = {bad}", "error", at("features", (i, 0), bad)))
    E += [(f"features[{leaf}, 0] = 0 (a used slot at a leaf)", "error", at("features", (leaf, 0), 0)),
          ("features one column short", "error", put("features", lambda v: v[:, :-1].copy())),
          ("features as float", "error", put("features", lambda v: v.astype(np.float64))),
          ("features int64 beyond int32", "error", at("features", (j, 0), 2**35, np.int64))]
    for bad in (np.nan, np.inf, -np.inf):
        E.append((f"coefficients[{i}, 0] = {bad}", "error", at("coefficients", (i, 0), bad)))
        E.append((f"values[{leaf}, 0] = {bad}", "error", at("values", (leaf, 0), bad)))
    E += [(f"values[{leaf}, 0] = -1", "error", at("values", (leaf, 0), -1.0)),
          (f"values[{leaf}] doubled", "error", put("values", lambda v: np.where(np.arange(n)[:, None] == leaf, 2 * v, v))),
          (f"values[{leaf}] zero", "error", at("values", leaf, 0.0)),
          ("coefficients as complex", "error", put("coefficients", lambda v: v.astype(np.complex128))),
          ("coefficients as strings", "error", put("coefficients", lambda v: v.astype(str))),
          ("coefficients transposed", "error", put("coefficients", lambda v: v.T.copy())),
          ("values one class short", "error", put("values", lambda v: v[:, :-1].copy())),
          ("values one class more", "error", put("values", lambda v: np.hstack([v, np.zeros((len(v), 1))]))),
          ("values as object", "error", put("values", lambda v: v.astype(object))),
          ("n_nodes[0] + 1", "error", at("n_nodes", 0, int(a[k("n_nodes")][0]) + 1)),
          ("n_nodes[0] + 2, n_nodes[1] - 2", "error",
           lambda b: (at("n_nodes", 0, int(b[k("n_nodes")][0]) + 2)(b), at("n_nodes", 1, int(b[k("n_nodes")][1]) - 2)(b))),
          ("tree_offsets[1] + 2", "error", at("tree_offsets", 1, int(offsets[1]) + 2)),
          ("tree_offsets[-1] + 1", "error", at("tree_offsets", -1, int(offsets[-1]) + 1)),
          ("tree_offsets[0] = 1", "error", at("tree_offsets", 0, 1)),
          ("last tree dropped from n_nodes / tree_offsets only", "error",
           lambda b: (put("n_nodes", lambda v: v[:-1])(b), put("tree_offsets", lambda v: v[:-1])(b))),
          ("no trees", "error", lambda b: b.update({k("n_nodes"): np.zeros(0, np.int64),
                                                   k("tree_offsets"): np.zeros(1, np.int64)})),
          ("n_nodes 0-d", "error", put("n_nodes", lambda v: np.array(int(v[0])))),
          ("n_features_in = 1", "error", put("n_features_in", np.array(1))),
          ("n_features_in as float", "error", put("n_features_in", lambda v: v.astype(np.float64))),
          ("max_features_ + 1", "error", put("max_features_", lambda v: v + 1)),
          ("format_version 2", "error", put("format_version", np.array(2))),
          ("format_version 0", "error", put("format_version", np.array(0))),
          ("format_version as string", "error", put("format_version", np.array("1"))),
          ("classes 2-D", "error", put("classes", lambda v: v.reshape(1, -1))),
          ("classes duplicated", "error", at("classes", 1, a[k("classes")][0])),
          ("classes one short", "error", put("classes", lambda v: v[:-1])),
          ("a class named unknown (threshold > 0)", "error",
           put("classes", lambda v: np.array(["unknown", *[str(x) for x in v[1:]]]))),
          ("classes_object as int", "error", put("classes_object", np.array(1))),
          ("params not JSON", "error", put("params", np.array('{"n_estimators": '))),
          ("params a list", "error", put("params", np.array("[1, 2]"))),
          ("params as a number array", "error", put("params", np.array(3.0))),
          ("params deeply nested", "error", put("params", np.array("[" * 50000 + "]" * 50000))),
          ("params unknown key", "error", with_params(depth=3)),
          ("params n_estimators + 1", "error", with_params(n_estimators=params["n_estimators"] + 1)),
          ('params n_estimators "7"', "error", with_params(n_estimators=str(params["n_estimators"]))),
          ("params max_features 3", "error", with_params(max_features=3)),
          ("params unknown_threshold 2", "error", with_params(unknown_threshold=2.0)),
          ("params unknown_threshold NaN", "error",
           put("params", np.array(json.dumps({**params, "unknown_threshold": float("nan")})))),
          ("params random_state -1", "error", with_params(random_state=-1)),
          ("params n_jobs 0", "error", with_params(n_jobs=0)),
          ("extra key", "error", put("junk", np.arange(3))),
          ("fit_seconds NaN", "error", put("fit_seconds", np.array(np.nan)))]
    for key in FOREST_KEYS:
        E.append((f"{key} removed", "error", lambda b, key=key: b.pop(k(key))))

    # harmless edits: the answer must equal the reference traversal of the edited arrays
    def swap(b):
        lft, rgt = b[k("children_left")].copy(), b[k("children_right")].copy()
        lft[i], rgt[i] = rgt[i], lft[i]
        b[k("children_left")], b[k("children_right")] = lft, rgt

    def drop_last_tree(b):
        m = int(b[k("tree_offsets")][-2])
        for key in ("children_left", "children_right", "features", "coefficients", "values"):
            b[k(key)] = b[k(key)][:m].copy()
        b[k("n_nodes")] = b[k("n_nodes")][:-1].copy()
        b[k("tree_offsets")] = b[k("tree_offsets")][:-1].copy()
        b[k("params")] = np.array(json.dumps({**params, "n_estimators": params["n_estimators"] - 1}))

    other = [f for f in range(d) if f not in set(a[k("features")][j].tolist())]
    E += [("fit_seconds changed", "ok", put("fit_seconds", np.array(123.0))),
          (f"coefficients[{i}] * 1.5", "ok", put("coefficients", lambda v: np.where(np.arange(n)[:, None] == i, 1.5 * v, v))),
          (f"children of {i} swapped", "ok", swap),
          (f"values[{leaf}] rolled", "ok", put("values", lambda v: np.where(np.arange(n)[:, None] == leaf,
                                                                            np.roll(v, 1, axis=1), v))),
          ("params unknown_threshold 0.1", "ok", with_params(unknown_threshold=0.1)),
          ("last tree dropped consistently", "ok", drop_last_tree),
          ("children as int64", "ok", put("children_left", lambda v: v.astype(np.int64))),
          ("coefficients as float32", "ok", put("coefficients", lambda v: v.astype(np.float32))),
          ("features in Fortran order", "ok", put("features", lambda v: np.asfortranarray(v))),
          ("coefficients big-endian", "ok", put("coefficients", lambda v: v.astype(">f8")))]
    if other:
        E.append((f"features[{j}, 0] = {other[0]}", "ok", at("features", (j, 0), other[0])))
    return E


def model_edits(a: dict, rng):
    sel = json.loads(str(a["selection_config"]))
    stream = json.loads(str(a["stream_config"]))
    put = lambda key, value: (lambda b: b.__setitem__(key, value))  # noqa: E731
    E = [("model_format_version 5", "error", put("model_format_version", np.array(5))),
         ("model_format_version 0", "error", put("model_format_version", np.array(0))),
         ('model_format_version "2"', "error", put("model_format_version", np.array("2"))),
         ("model_format_version removed", "error", lambda b: b.pop("model_format_version")),
         ("stream_config in a version 1 file", "error", put("model_format_version", np.array(1))),
         ("selection_config not JSON", "error", put("selection_config", np.array("{approach"))),
         ("selection_config a list", "error", put("selection_config", np.array("[]"))),
         ("selection_config deeply nested", "error", put("selection_config", np.array("{\"a\": " * 30000 + "1" + "}" * 30000))),
         ("selection_config unknown field", "error", put("selection_config", np.array(json.dumps({**sel, "depth": 2})))),
         ('selection_config approach "2"', "error", put("selection_config", np.array(json.dumps({**sel, "approach": "2"})))),
         ("selection_config approach 3", "error", put("selection_config", np.array(json.dumps({**sel, "approach": 3})))),
         ("selection_config e_min [1]", "error", put("selection_config", np.array(json.dumps({**sel, "e_min": [1]})))),
         ('selection_config e_u_factor "x"', "error", put("selection_config", np.array(json.dumps({**sel, "e_u_factor": "x"})))),
         ("selection_config window 1.5", "error", put("selection_config", np.array(json.dumps({**sel, "window": 1.5})))),
         ("selection_config e_min NaN", "error", put("selection_config", np.array(json.dumps({**sel, "e_min": float("nan")})))),
         ("selection_config approach 1 (566 features)", "error", put("selection_config", np.array(json.dumps({**sel, "approach": 1})))),
         ("selection_config removed", "error", lambda b: b.pop("selection_config")),
         ("stream_config not JSON", "error", put("stream_config", np.array("{"))),
         ("stream_config window 1", "error", put("stream_config", np.array(json.dumps({**stream, "window": 1})))),
         ("stream_config unknown field", "error", put("stream_config", np.array(json.dumps({**stream, "windw": 30})))),
         ("stream_config global features (276 features)", "error",
          put("stream_config", np.array(json.dumps({**stream, "global_features": True})))),
         ("stream_config window 10**9", "error", put("stream_config", np.array(json.dumps({**stream, "window": 10**9})))),
         ("selection_config calibration_frames 10**12", "error",
          put("selection_config", np.array(json.dumps({**sel, "calibration_frames": 10**12})))),
         ("stream_config hop true", "error", put("stream_config", np.array(json.dumps({**stream, "hop": True})))),
         ("normalize removed", "error", lambda b: b.pop("normalize")),
         ("normalize as int", "error", put("normalize", np.array(1))),
         ("normalize false with a normalizer", "error", put("normalize", np.array(False))),
         ("normalizer.max removed", "error", lambda b: b.pop("normalizer.max")),
         ("normalizer removed", "error", lambda b: (b.pop("normalizer.max"), b.pop("normalizer.min"))),
         ("normalizer.min one short", "error", put("normalizer.min", a["normalizer.min"][:-1])),
         ("normalizer.min 2-D", "error", put("normalizer.min", a["normalizer.min"][None])),
         ("normalizer.max as strings", "error", put("normalizer.max", a["normalizer.max"].astype(str))),
         ("extra key", "error", put("junk", np.arange(2)))]
    col = int(rng.integers(len(a["normalizer.min"])))
    for bad in (np.nan, np.inf, -np.inf):
        for key in ("normalizer.min", "normalizer.max"):
            arr = a[key].copy()
            arr[col] = bad
            E.append((f"{key}[{col}] = {bad}", "error", put(key, arr)))
    lo = a["normalizer.min"].copy()
    lo[col] = a["normalizer.max"][col] + 1.0
    E.append((f"normalizer.min[{col}] above max", "error", put("normalizer.min", lo)))
    fewer = {kk: v for kk, v in sel.items() if kk != "fill_mode"}
    E += [("selection_config without fill_mode (its default)", "ok", put("selection_config", np.array(json.dumps(fewer)))),
          ("normalizer.max + 1", "ok", put("normalizer.max", a["normalizer.max"] + 1.0)),
          ("a version 1 file", "ok", lambda b: (b.__setitem__("model_format_version", np.array(1)), b.pop("stream_config")))]
    return E


def agent_edits(a: dict, rng):
    meta = json.loads(str(a["meta"]))
    put = lambda key, value: (lambda b: b.__setitem__(key, value))  # noqa: E731
    m = lambda **ch: put("meta", np.array(json.dumps({**meta, **ch})))  # noqa: E731
    Q, N = a["Q"], a["N"]
    s, act = int(rng.integers(len(Q))), int(rng.integers(Q.shape[1]))

    def at(key, value):
        arr = a[key].copy()
        arr[s, act] = value
        return put(key, arr)

    drop = lambda key: (lambda b: b.pop(key))  # noqa: E731
    E = [(f"Q[{s}, {act}] = {v}", "error", at("Q", v)) for v in (np.nan, np.inf, -np.inf)]
    E += [(f"N[{s}, {act}] = -1", "error", at("N", -1.0)),
          (f"N[{s}, {act}] = NaN", "error", at("N", np.nan)),
          ("Q one state short", "error", put("Q", Q[:-1])),
          ("Q transposed", "error", put("Q", Q.T.copy())),
          ("Q 1-D", "error", put("Q", Q.reshape(-1))),
          ("Q as strings", "error", put("Q", Q.astype(str))),
          ("Q complex", "error", put("Q", Q.astype(np.complex128))),
          ("Q as object", "error", put("Q", Q.astype(object))),
          ("N one action short", "error", put("N", N[:, :-1].copy())),
          ("Q removed", "error", drop("Q")), ("N removed", "error", drop("N")), ("meta removed", "error", drop("meta")),
          ("format_version removed", "error", drop("format_version")),
          ("format_version 1", "error", put("format_version", np.array(1))),
          ("format_version 3", "error", put("format_version", np.array(3))),
          ('format_version "2"', "error", put("format_version", np.array("2"))),
          ("extra key", "error", put("junk", np.zeros(2))),
          ("meta not JSON", "error", put("meta", np.array('{"classes": ['))),
          ("meta a list", "error", put("meta", np.array("[]"))),
          ("meta as numbers", "error", put("meta", np.arange(3))),
          ("meta deeply nested", "error", put("meta", np.array("[" * 40000 + "]" * 40000))),
          ("meta classes a number", "error", m(classes=5)),
          ("meta 5000 classes", "error", m(classes=[f"c{x}" for x in range(5000)])),
          ("meta classes empty", "error", m(classes=[])),
          ("meta classes with a number", "error", m(classes=[*meta["classes"][:-1], 3])),
          ("meta classes duplicated", "error", m(classes=[meta["classes"][0]] * len(meta["classes"]))),
          ("meta one class more", "error", m(classes=[*meta["classes"], "extra"])),
          ("meta shape wrong", "error", m(shape=[1, 2, 3])),
          ('meta alpha "x"', "error", m(alpha="x")),
          ("meta alpha 2", "error", m(alpha=2.0)),
          ("meta gamma inf", "error", put("meta", np.array(json.dumps({**meta, "gamma": 1e999})))),
          ("meta gamma NaN", "error", put("meta", np.array(json.dumps({**meta, "gamma": float("nan")})))),
          ("meta min_visits 1.5", "error", m(min_visits=1.5)),
          ("meta min_visits true", "error", m(min_visits=True)),
          ("meta unknown field", "error", m(beta=1)),
          ("meta env other", "error", m(env="CartPole-v1")),
          ("meta alpha missing", "error", put("meta", np.array(json.dumps({kk: v for kk, v in meta.items() if kk != "alpha"}))))]
    E += [(f"Q[{s}] + 0.5", "ok", put("Q", np.where(np.arange(len(Q))[:, None] == s, Q + 0.5, Q))),
          ("N + 1", "ok", put("N", N + 1.0)),
          ("Q as float32", "ok", put("Q", Q.astype(np.float32))),
          ("meta without prior", "ok", put("meta", np.array(json.dumps({kk: v for kk, v in meta.items() if kk != "prior"})))),
          # TabularAgent.load accepts it; load_agent refuses classes other than the recognizer's
          ("meta classes renamed", "either", m(classes=[f"x{c}" for c in meta["classes"]]))]
    return E


def params_edits():
    from recognizer.falls import FallParams

    d = FallParams().to_dict()
    E = []
    for key in ("down_height_m", "confirm_s", "calibration_frames"):
        for bad, label in (("NaN", "NaN"), ("Infinity", "Infinity"), ("1e999", "1e999"), ("-1", "-1"),
                           ('"0.3"', "a string"), ("null", "null"), ("[1]", "a list"), ("true", "true"),
                           ("1e300", "1e300")):
            text = json.dumps(d).replace(f'"{key}": {json.dumps(d[key])}', f'"{key}": {bad}')
            E.append((f"{key} = {label}", "error", text))
    E += [("calibration_frames 1.5", "error", json.dumps({**d, "calibration_frames": 1.5})),
          ("unknown field", "error", json.dumps({**d, "confirm": 1.0})),
          ("a list", "error", "[1, 2]"), ("a number", "error", "3"), ("a string", "error", '"x"'),
          ("not JSON", "error", '{"down_height_m": '), ("params not an object", "error", '{"params": 3}'),
          ("down_height_m 0.35", "ok", json.dumps({**d, "down_height_m": 0.35})),
          ("empty object (defaults)", "ok", "{}"),
          ("a fall_fit report", "ok", json.dumps({"params": {**d, "confirm_s": 0.5}, "recall": 0.9}))]
    return E


def make_cases(base: Path, folder: Path) -> list[dict]:
    rng = np.random.default_rng(SEED)
    c = Cases(folder)
    for family, name in (("forest", "forest.npz"), ("model", "model.npz"), ("agent", "agent.npz"),
                         ("params", "params.json")):
        byte_cases(c, family, base / name, rng)
    arrays = dict(np.load(base / "forest.npz", allow_pickle=False))
    for label, expect, edit in forest_edits(arrays, rng, ""):
        b = {kk: v.copy() for kk, v in arrays.items()}
        edit(b)
        c.add("forest", "arrays", label, expect, arrays=b, compressed=bool(rng.integers(2)))
    arrays = dict(np.load(base / "model.npz", allow_pickle=False))
    for label, expect, edit in forest_edits(arrays, rng, "forest."):
        b = {kk: v.copy() for kk, v in arrays.items()}
        edit(b)
        c.add("model", "arrays", label, expect, arrays=b)
    for label, expect, edit in model_edits(arrays, rng):
        b = {kk: v.copy() for kk, v in arrays.items()}
        edit(b)
        c.add("model", "arrays", label, expect, arrays=b)
        c.cases[-1]["expect_by_loader"] = {"DEForestClassifier.from_arrays": "ok"}   # its forest is intact
    arrays = dict(np.load(base / "agent.npz", allow_pickle=False))
    for label, expect, edit in agent_edits(arrays, rng):
        b = {kk: v.copy() for kk, v in arrays.items()}
        edit(b)
        c.add("agent", "arrays", label, expect, arrays=b)
    for label, expect, text in params_edits():
        c.add("params", "json", label, expect, data=text.encode())
    return c.cases


# --- the subprocess: every file through every loader ---------------------------------------------

def _outcome(exc: BaseException, path: Path, expect: str) -> str:
    from recognizer import ModelFileError, ModelFileNotFoundError

    text = str(exc)
    if not isinstance(exc, ModelFileError) or not isinstance(exc, ValueError):
        return f"bad: {type(exc).__name__}: {text[:300]}"
    if "\n" in text or path.name not in text:
        return f"bad: message not one line naming the file: {text[:300]!r}"
    if expect == "missing" and not isinstance(exc, (ModelFileNotFoundError, FileNotFoundError)):
        return f"bad: a missing file is not a FileNotFoundError: {text[:200]}"
    return "error"


def _check_forest(est, arrays, X, prefix="", transform=None) -> str:
    X = np.asarray(X, np.float64)
    if X.shape[1] != est.n_features_in_:    # an edit may change the feature count: pad / cut the rows
        X = np.hstack([X, np.zeros((len(X), est.n_features_in_))])[:, :est.n_features_in_]
    Z = X
    if transform is not None:
        try:                                 # a damaged normaliser the forest alone does not see
            with np.errstate(all="ignore"):
                Z = np.asarray(transform(X), np.float64)
            if Z.shape != X.shape or not np.isfinite(Z).all():
                Z = X
        except Exception:  # noqa: BLE001
            Z = X
    leaves, proba = reference_forest(arrays, Z, prefix)
    if not np.array_equal(est.apply(Z), leaves):
        return "mismatch: leaves differ from the reference traversal"
    got = est.predict_proba(Z)
    if not np.allclose(got, proba, rtol=1e-12, atol=1e-12):
        return "mismatch: class shares differ from the reference traversal"
    if not np.allclose(est.predict_proba_one(Z[0]), proba[0], rtol=1e-12, atol=1e-12):
        return "mismatch: predict_proba_one differs from the reference traversal"
    est.predict(Z)
    return "ok"


def run_case(case: dict, loader: str, rows: dict, classes: list[str]) -> str:
    from harsim.agents.agents import TabularAgent, load_agent
    from harsim.envs.keypose_model import resolve_model
    from recognizer.falls import FallParams
    from recognizer.forest import DEForestClassifier
    from recognizer.model import ActivityModel

    path, expect, arrays = Path(case["path"]), case["expect"], case["arrays"]
    if loader == "DEForestClassifier.from_arrays" and arrays is None:
        return "n/a"
    prefix = "forest." if case["family"] == "model" else ""
    try:
        if loader == "DEForestClassifier.load":
            obj = DEForestClassifier.load(path)
        elif loader == "DEForestClassifier.from_arrays":
            sub = {kk[len(prefix):]: v for kk, v in arrays.items() if kk.startswith(prefix)}
            obj = DEForestClassifier.from_arrays(sub, where=str(path), prefix=prefix)
        elif loader == "ActivityModel.load":
            obj = ActivityModel.load(path)
        elif loader == "resolve_model":
            obj = resolve_model(str(path))[0]
        elif loader == "TabularAgent.load":
            obj = TabularAgent.load(path)
        elif loader == "load_agent":
            obj = load_agent("learned", str(path), classes)
        else:
            obj = FallParams.load(path)
    except Exception as exc:  # noqa: BLE001 - what the loader raised is the result
        return _outcome(exc, path, expect)
    try:
        return _check_loaded(obj, loader, arrays, rows, prefix, path)
    except Exception as exc:  # noqa: BLE001 - a loaded object must work
        return f"bad: the loaded object failed: {type(exc).__name__}: {str(exc)[:300]}"


def _check_loaded(obj, loader, arrays, rows, prefix, path) -> str:
    from recognizer.falls import FallParams

    if loader.startswith("DEForestClassifier"):
        return _check_forest(obj, arrays, rows["forest" if not prefix else "model"], prefix,
                             transform=(lambda Z: normalized(arrays, Z)) if prefix else None)
    if loader in ("ActivityModel.load", "resolve_model"):
        if obj.normalizer is None:
            return _check_forest(obj.forest, arrays, rows["model"], "forest.")
        res = _check_forest(obj.forest, arrays, rows["model"], "forest.", transform=lambda Z: normalized(arrays, Z))
        if res == "ok":
            _, proba = reference_forest(arrays, normalized(arrays, rows["model"]), "forest.")
            if not np.allclose(obj.predict_windows(rows["model"])[1], proba, rtol=1e-12, atol=1e-12):
                return "mismatch: predict_windows differs from the reference traversal"
        return res
    if loader in ("TabularAgent.load", "load_agent"):
        if not (np.array_equal(obj.Q, arrays["Q"].astype(np.float64)) and
                np.array_equal(obj.N, arrays["N"].astype(np.float64))):
            return "mismatch: Q / N differ from the file"
        acts = {obj.choose(st) for st in range(len(obj.Q))}
        return "ok" if acts <= set(range(obj.Q.shape[1])) else "mismatch: actions out of range"
    data = json.loads(path.read_text())
    data = data["params"] if isinstance(data, dict) and "params" in data else data
    return "ok" if obj == FallParams.from_dict(data) else "mismatch: params differ from the file"


def main(manifest: str, base: str) -> int:
    cases = json.loads(Path(manifest).read_text())
    b = Path(base)
    rows = {"forest": np.load(b / "rows-forest.npy"), "model": np.load(b / "rows-model.npy")}
    classes = json.loads((b / "classes.json").read_text())
    out = []
    for case in cases:
        arrays = None               # the arrays as numpy reads them (None: numpy cannot either)
        if case["family"] != "params":
            try:
                with np.load(case["path"], allow_pickle=False) as z:
                    arrays = {kk: z[kk] for kk in z.files}
            except Exception:  # noqa: BLE001 - then the loaders must refuse it on their own
                arrays = None
        for loader in LOADERS[case["family"]]:
            print(f"{case['path']} {loader}", file=sys.stderr, flush=True)   # the last line names a crash
            outcome = run_case({**case, "arrays": arrays}, loader, rows, classes)
            out.append({**case, "loader": loader, "outcome": outcome})
    print(json.dumps({"files": out, "random": random_mutations(b / "forest.npz", rows["forest"], RANDOM_EDITS)}))
    return 0


RANDOM_EDITS = 1500


def random_mutations(path: Path, X, n: int) -> dict:
    """``n`` forests with 1-3 random elements of their node arrays replaced (indices around the
    bounds, -1, NaN, inf, ...), straight through ``from_arrays``: a clean error or the reference."""
    from recognizer import ModelFileError
    from recognizer.forest import DEForestClassifier

    rng = np.random.default_rng(SEED)
    base = dict(np.load(path, allow_pickle=False))
    n_nodes = len(base["children_left"])
    keys = ("children_left", "children_right", "features", "coefficients", "values", "n_nodes", "tree_offsets")
    counts, bad = Counter(), []
    for it in range(n):
        a = {k: v.copy() for k, v in base.items()}
        for _ in range(int(rng.integers(1, 4))):
            arr = a[keys[int(rng.integers(len(keys)))]]
            idx = tuple(int(rng.integers(s)) for s in arr.shape)
            if arr.dtype.kind == "f":
                v = (np.nan, np.inf, -np.inf, 0.0, 1e308, -1.0, float(rng.normal()), 0.5)[int(rng.integers(8))]
            else:
                v = (int(rng.integers(-5, n_nodes + 5)), -1, 0, 2**31 - 1, int(rng.integers(0, 12)), idx[0],
                     idx[0] + 1)[int(rng.integers(7))]
            arr[idx] = v
        print(f"random edit {it}", file=sys.stderr, flush=True)
        try:
            est = DEForestClassifier.from_arrays(a, where="random edit")
        except ModelFileError as exc:
            counts["error"] += 1
            if "\n" in str(exc):
                bad.append(f"{it}: not one line: {exc!r}")
            continue
        except Exception as exc:  # noqa: BLE001
            bad.append(f"{it}: {type(exc).__name__}: {exc}")
            continue
        counts["ok"] += 1
        res = _check_forest(est, a, X)
        if res != "ok":
            bad.append(f"{it}: {res}")
    return {"error": counts["error"], "ok": counts["ok"], "bad": bad}


# --- the tests -----------------------------------------------------------------------------------

def _env():
    return dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), str(ROOT / "tests")]))


def test_corrupted_files_give_clean_errors_or_reference_answers(base, tmp_path):
    cases = make_cases(base, tmp_path)
    manifest = tmp_path / "cases.json"
    manifest.write_text(json.dumps(cases))
    # RuntimeWarnings are errors there: a damaged file must not print warning lines either
    proc = subprocess.run([sys.executable, "-W", "error::RuntimeWarning", __file__, str(manifest), str(base)],
                          capture_output=True, text=True,
                          cwd=ROOT, env=_env(), timeout=600)
    assert proc.returncode == 0, (f"the loader subprocess died with {proc.returncode} (a crash?); last file: "
                                  f"{proc.stderr.strip().splitlines()[-3:]}")
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    results, rand = report["files"], report["random"]
    assert not rand["bad"], rand["bad"][:20]
    assert rand["error"] + rand["ok"] == RANDOM_EDITS and rand["error"] > 0 and rand["ok"] > 0
    assert len(results) == sum(len(LOADERS[c["family"]]) for c in cases)
    wrong = []
    for r in results:
        o, e = r["outcome"], r.get("expect_by_loader", {}).get(r["loader"], r["expect"])
        ok = (o == "n/a" or (o == "error" and e in ("error", "either", "missing")) or
              (o == "ok" and e in ("ok", "either")))
        if not ok:
            wrong.append(f"{r['family']} / {r['label']} / {r['loader']}: expected {e}, got {o}")
    assert not wrong, "\n".join(wrong[:40])
    files = Counter(c["family"] for c in cases)
    outcomes = Counter((r["family"], r["outcome"]) for r in results)
    print("\ncorrupted files per family:", dict(files), "total", len(cases))
    print("outcomes (family, outcome): count:", dict(sorted(outcomes.items())))
    print(f"random in-memory edits through from_arrays: {rand['error']} clean errors, {rand['ok']} loaded and "
          f"equal to the reference")
    assert len(cases) >= 300
    # every family was refused many times and the harmless edits were checked against the reference
    for fam in LOADERS:
        assert outcomes[(fam, "error")] >= 30 and outcomes[(fam, "ok")] >= 2, (fam, outcomes)


def _bad_files(base: Path, folder: Path) -> dict[str, Path]:
    arrays = dict(np.load(base / "model.npz", allow_pickle=False))
    out = {}
    left = arrays["forest.children_left"].copy()
    i = int(np.flatnonzero(left >= 0)[1])
    left[i] = len(left) + 1000                      # the out-of-range child that crashed the kernels
    out["out-of-range child"] = folder / "child.npz"
    np.savez(out["out-of-range child"], **{**arrays, "forest.children_left": left})
    feats = arrays["forest.features"].copy()
    feats[0, 0] = 10**6
    out["out-of-range feature"] = folder / "feature.npz"
    np.savez(out["out-of-range feature"], **{**arrays, "forest.features": feats})
    raw = (base / "model.npz").read_bytes()
    out["truncated"] = folder / "truncated.npz"
    out["truncated"].write_bytes(raw[: len(raw) // 2])
    out["missing"] = folder / "missing.npz"
    return out


def _one_clean_line(proc, name: str, code: int) -> None:
    assert proc.returncode == code, (proc.returncode, proc.stderr[-800:])
    assert "Traceback" not in proc.stderr, proc.stderr[-800:]
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and name in lines[0], proc.stderr


def test_recognizer_predict_refuses_bad_models(base, tmp_path):
    bad = list(_bad_files(base, tmp_path).values())
    argv = lambda p: ["predict", "--model", str(p), "--data", str(tmp_path)]  # noqa: E731
    # one real process end to end: exit code and stderr as a user sees them
    proc = subprocess.run([sys.executable, "-m", "recognizer.cli", *argv(bad[0])], capture_output=True, text=True,
                          cwd=ROOT, env=_env(), timeout=120)
    _one_clean_line(proc, bad[0].name, 2)
    _in_one_process("recognizer.cli", [argv(p) for p in bad[1:]], [p.name for p in bad[1:]], _env())


def _in_one_process(module: str, runs: list[list[str]], names: list[str], env: dict) -> None:
    """Each argv through ``module.main`` in one subprocess (a crash fails): rc 2 (bad input), one line naming
    the file."""
    proc = subprocess.run([sys.executable, "-c", _CLI_SNIPPET.replace("harsim.cli", module), json.dumps(runs)],
                          capture_output=True, text=True, cwd=ROOT, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr[-800:]
    for argv, name, (rc, err) in zip(runs, names, json.loads(proc.stdout.strip().splitlines()[-1])):
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert rc == 2 and "Traceback" not in err and len(lines) == 1 and name in lines[0], (argv, rc, err)


_CLI_SNIPPET = """
import contextlib, io, json, sys
from harsim.cli import main
out = []
for argv in json.loads(sys.argv[1]):
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            rc = main(argv)
        except SystemExit as e:
            rc = e.code
    out.append([rc, err.getvalue()])
print(json.dumps(out))
"""


def test_evaluate_agent_refuses_bad_recognizers_and_agents(base, tmp_path):
    bad = _bad_files(base, tmp_path)
    agent = dict(np.load(base / "agent.npz", allow_pickle=False))
    q = agent["Q"].copy()
    q[3, 1] = np.nan
    np.savez(tmp_path / "agent-nan.npz", **{**agent, "Q": q})
    (tmp_path / "agent-text.npz").write_text("hello")
    common = ["--episodes", "1", "--duration", "5", "--quiet"]
    runs = [["evaluate-agent", "--agent", "reactive", "--recognizer", str(p), *common] for p in bad.values()]
    agents = [tmp_path / "agent-nan.npz", tmp_path / "agent-text.npz", tmp_path / "no-agent.npz"]
    runs += [["evaluate-agent", "--agent", "learned", "--model", str(p), "--recognizer", str(base / "model.npz"),
              *common] for p in agents]
    env = {**_env(), "HARSIM_CACHE": str(tmp_path / "cache")}
    names = [Path(r[r.index("--model") + 1] if "--model" in r else r[r.index("--recognizer") + 1]).name for r in runs]
    _in_one_process("harsim.cli", runs, names, env)


def test_missing_files_keep_file_not_found_semantics(tmp_path):
    from harsim.agents.agents import TabularAgent
    from recognizer import ModelFileError, ModelFileNotFoundError
    from recognizer.falls import FallParams
    from recognizer.forest import DEForestClassifier
    from recognizer.model import ActivityModel

    for load in (DEForestClassifier.load, ActivityModel.load, TabularAgent.load, FallParams.load):
        with pytest.raises(FileNotFoundError) as info:
            load(tmp_path / "nothing.npz")
        assert isinstance(info.value, ModelFileNotFoundError) and isinstance(info.value, ModelFileError)
        assert isinstance(info.value, ValueError) and str(info.value).startswith(str(tmp_path / "nothing.npz"))


def test_sb3_files_say_they_are_pickles(tmp_path, capsys):
    pytest.importorskip("stable_baselines3")
    from harsim.agents.sb3 import load_sb3
    from recognizer import ModelFileError

    z = tmp_path / "p.zip"
    z.write_bytes(b"PK\x03\x04 not really")
    (tmp_path / "p.zip.json").write_text(json.dumps({"format": 1, "algo": "ppo", "classes": ["a"],
                                                     "decision_points": True}))
    with pytest.raises(ModelFileError, match=r"p\.zip: cannot load the ppo policy"):
        load_sb3(z)
    err = capsys.readouterr().err
    assert "pickled" in err and "trust" in err and len(err.strip().splitlines()) == 1
    (tmp_path / "p.zip.json").write_text(json.dumps({"format": 1, "algo": "ppo", "classes": "a",
                                                     "decision_points": True}))
    with pytest.raises(ModelFileError, match=r"p\.zip\.json: classes"):
        load_sb3(z)
    assert capsys.readouterr().err == ""         # refused before anything is unpickled


if __name__ == "__main__":
    sys.exit(main(sys.argv[1], sys.argv[2]))
