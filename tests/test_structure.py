"""The import graph of the two packages: one-way, no cycles, no private names across modules.

Read from the sources with `ast` (every import statement, also inside functions,
plus ``importlib.import_module("...")`` calls and ``"package.module:function"``
strings, the names that `harsim.datasets.generate` and the CLI load), so a cycle hidden
behind a function-local or a string import is found too.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
PACKAGES = ("recognizer", "harsim")
_SPEC = re.compile(r"^((?:recognizer|harsim)(?:\.[A-Za-z_][A-Za-z0-9_]*)+):[A-Za-z_][A-Za-z0-9_]*$")


def _modules() -> dict[str, Path]:
    mods = {}
    for pkg in PACKAGES:
        for f in (REPO / pkg).rglob("*.py"):
            parts = f.relative_to(REPO).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            mods[name] = f
    return mods


def _target(mods, current: str, node: ast.ImportFrom) -> str | None:
    if not node.level:
        return node.module
    base = current.split(".")
    if mods[current].name != "__init__.py":
        base = base[:-1]
    base = base[:len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _imports(mods, name: str):
    """(line, imported module or module.name, imported name or None) of every import in ``name``."""
    for node in ast.walk(ast.parse(mods[name].read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom):
            target = _target(mods, name, node)
            for alias in node.names:
                yield node.lineno, target, alias.name
        elif isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name, None
        elif (isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", "")) == "import_module"
              and node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
            yield node.lineno, node.args[0].value, None
        elif isinstance(node, ast.Constant) and isinstance(node.value, str) and _SPEC.match(node.value):
            yield node.lineno, _SPEC.match(node.value).group(1), None


def _owner(mods, dotted: str | None) -> str | None:
    while dotted and dotted not in mods:
        dotted = dotted.rpartition(".")[0]
    return dotted or None


def _graph(mods) -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {m: set() for m in mods}
    for name in mods:
        for _, target, alias in _imports(mods, name):
            if target is None:
                continue
            full = f"{target}.{alias}" if alias and f"{target}.{alias}" in mods else target
            owner = _owner(mods, full)
            if owner and owner != name and owner not in PACKAGES:
                graph[name].add(owner)
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_recognizer_never_imports_the_simulator():
    mods = _modules()
    bad = [(name, line, target) for name in mods if name.startswith("recognizer")
           for line, target, _ in _imports(mods, name)
           if target and target.split(".")[0] in ("harsim", "mujoco", "gymnasium", "pandas", "cv2")]
    assert not bad, bad


def test_no_import_cycles_even_through_function_local_or_string_imports():
    assert _cycles(_graph(_modules())) == []


def test_the_checker_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _SPEC.match("harsim.datasets.synth:synthesize_clip").group(1) == "harsim.datasets.synth"


def test_no_private_name_crosses_a_module():
    """``from .x import _y`` from another module, or a private module of the other package
    (``recognizer._k`` from harsim); a package's own private kernel modules are its business."""
    mods = _modules()
    bad = []
    for name in mods:
        for line, target, alias in _imports(mods, name):
            if not target or target.split(".")[0] not in PACKAGES:
                continue
            full = f"{target}.{alias}" if alias and f"{target}.{alias}" in mods else target
            parts = full.split(".")
            if parts[0] != name.split(".")[0] and any(p.startswith("_") for p in parts[1:]):
                bad.append(f"{name}:{line} imports the private module {full}")
            elif alias and full == target and alias.startswith("_") and not alias.startswith("__"):
                bad.append(f"{name}:{line} imports the private name {target}.{alias}")
    assert not bad, "\n".join(bad)


#: harsim's folders in data-flow order: each imports only the folders before it (and itself).
LAYERS = ("world", "motion", "sensing", "datasets", "envs", "agents", "studies")
#: modules any folder may import
SHARED = {"harsim.paths", "harsim.checks"}


def _layer(module: str) -> int | None:
    parts = module.split(".")
    return LAYERS.index(parts[1]) if len(parts) > 2 and parts[0] == "harsim" and parts[1] in LAYERS else None


def test_each_harsim_folder_imports_only_the_folders_before_it():
    mods = _modules()
    graph = _graph(mods)
    bad = []
    for name, deps in sorted(graph.items()):
        mine = _layer(name)
        if mine is None:
            continue
        for dep in sorted(deps):
            if dep.startswith("recognizer") or dep in SHARED:
                continue
            theirs = _layer(dep)
            if theirs is None or theirs > mine:
                bad.append(f"{name} -> {dep}")
    assert not bad, "imports against the data flow (see LAYERS):\n" + "\n".join(bad)
    # the check sees the real edges across folders (it is not vacuous)
    assert "harsim.motion.physics" in graph["harsim.envs.scenario"]
    assert "harsim.world.body" in graph["harsim.motion.motions"]


def test_every_harsim_module_lives_in_a_folder():
    top = sorted(m for m in _modules() if m.count(".") == 1 and m.startswith("harsim.")
                 and m.split(".")[1] not in LAYERS)
    assert top == ["harsim.__main__", "harsim.checks", "harsim.cli", "harsim.paths"], top


def _private_attribute_uses(mods, name: str):
    """(line, module, attribute) of every ``mod._name`` where ``mod`` is a module of ours imported by ``name``
    (``from harsim.motion import perturb`` then ``perturb._rigid``)."""
    tree = ast.parse(mods[name].read_text(encoding="utf-8"))
    bound: dict[str, str] = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            target = _target(mods, name, node)
            for alias in node.names:
                full = f"{target}.{alias.name}"
                if full in mods:
                    bound[alias.asname or alias.name] = full
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name in mods and alias.asname:
                    bound[alias.asname] = alias.name
    for node in ast.walk(tree):
        if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in bound
                and node.attr.startswith("_") and not node.attr.startswith("__")):
            yield node.lineno, bound[node.value.id], node.attr


def test_no_private_attribute_of_another_module_is_used():
    """``perturb._rigid`` from another module is a private name crossing a module too."""
    mods = _modules()
    bad = [f"{name}:{line} uses {module}.{attr}" for name in mods for line, module, attr in
           _private_attribute_uses(mods, name) if module != name]
    assert not bad, "\n".join(bad)


def test_the_attribute_checker_sees_a_private_use(tmp_path):
    mods = {"pkg.a": tmp_path / "a.py", "pkg.b": tmp_path / "b.py"}
    mods["pkg.a"].write_text("def _f():\n    pass\n")
    mods["pkg.b"].write_text("from pkg import a\n\n\ndef g():\n    return a._f()\n")
    assert list(_private_attribute_uses(mods, "pkg.b")) == [(5, "pkg.a", "_f")]
