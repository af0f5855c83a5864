"""The wheel works outside the checkout: built, installed into a fresh virtual environment, run there.

The fresh environment reuses the packages of the one running the tests (a ``.pth``
line, no download) and numba's compiled kernels (`recognizer.numba_cache` files
them by package-relative folder, so the installed copy finds them), to stay within
the suite's time. Its caches go to a new ``HARSIM_CACHE``; the test checks that
nothing is written inside the installed package.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
SOURCES = ("pyproject.toml", "README.md", "harsim", "recognizer", "models", "datasets")


def _run(cmd, *, cwd, env, timeout=600):
    proc = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, f"{cmd} failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return proc


def _tree(root: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns)
            for p in root.rglob("*") if p.is_file()}


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    pytest.importorskip("setuptools", reason="building the wheel needs setuptools (the test extra)")
    src = tmp_path_factory.mktemp("src")
    for name in SOURCES:   # a copy, so that the build writes nothing into the checkout
        if (REPO / name).is_dir():
            shutil.copytree(REPO / name, src / name, symlinks=True,
                            ignore=shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info"))
        else:
            shutil.copy2(REPO / name, src / name)
    dist = tmp_path_factory.mktemp("dist")
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--quiet", "-w", str(dist),
          str(src)], cwd=src, env=dict(os.environ))
    (whl,) = dist.glob("harsim-*.whl")
    return whl


def test_wheel_holds_the_package_data(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    for rel in ("harsim/data/models/humanoid.xml", "harsim/data/models/scene.xml", "harsim/data/datasets/smoke.toml",
                "harsim/data/datasets/daily-living.toml", "harsim/data/datasets/motions/falling.toml",
                "harsim/py.typed", "recognizer/py.typed"):
        assert rel in names, rel
    clips = {p.name for p in (REPO / "datasets" / "motions").glob("*.toml")}
    assert clips == {Path(n).name for n in names if n.startswith("harsim/data/datasets/motions/") and n.endswith(".toml")}


def test_wheel_runs_in_a_fresh_environment(wheel, tmp_path):
    import numba

    from harsim.envs.keypose_model import model_dir

    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", str(venv)], cwd=tmp_path, env=dict(os.environ))
    py = venv / ("Scripts" if os.name == "nt" else "bin") / "python"
    site = Path(_run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                     cwd=tmp_path, env=dict(os.environ)).stdout.strip())
    # the test environment's packages (numpy, numba, mujoco, ...) without its editable harsim: a .pth
    # line adds the folder to sys.path but runs none of the .pth files inside it
    (site / "_outer_packages.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    _run([sys.executable, "-m", "pip", "--python", str(py), "install", "--no-deps", "--no-index", "--quiet",
          str(wheel)], cwd=tmp_path, env=dict(os.environ))
    installed = site / "harsim"
    assert (installed / "data" / "models" / "humanoid.xml").is_file()
    before = {"harsim": _tree(installed), "recognizer": _tree(site / "recognizer")}

    cache = tmp_path / "cache"
    for f in model_dir().glob("default-*.npz"):     # the default recognizer, if this run trained it already
        (cache / "models").mkdir(parents=True, exist_ok=True)
        shutil.copy2(f, cache / "models" / f.name)
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "VIRTUAL_ENV"))}
    env.update(HARSIM_CACHE=str(cache), NUMBA_CACHE_DIR=str(numba.config.CACHE_DIR or cache / "numba"),
               PATH=f"{py.parent}{os.pathsep}{env.get('PATH', '')}", MPLBACKEND="Agg")
    work = tmp_path / "work"          # outside the checkout: nothing can be found through the working folder
    work.mkdir()

    where = _run([str(py), "-c", "import harsim, recognizer, harsim.paths as p; "
                  "print(harsim.__file__); print(recognizer.__file__); print(p.DATA_DIR)"], cwd=work, env=env).stdout
    assert all(str(site) in line for line in where.split()), where

    _run([str(py), "-m", "harsim", "generate", "smoke", "--out", "smoke", "--workers", "1", "--no-progress"],
         cwd=work, env=env)
    manifest = json.loads((work / "smoke" / "manifest.json").read_text())
    assert manifest["counts"]["sequences"] > 0
    _run([str(venv / "bin" / "harsim"), "export", "smoke", "--to", "cad60", "--out", "cad60"], cwd=work, env=env)
    _run([str(venv / "bin" / "recognizer"), "train", "--data", "cad60", "--out", "model.npz", "--quiet"],
         cwd=work, env=env)
    assert (work / "model.npz").stat().st_size > 0
    out = _run([str(py), "-c", "import gymnasium as gym, harsim; env = gym.make('harsim/AssistiveRobot-v0', "
                "duration_s=5.0); obs, info = env.reset(seed=0); print(info['activity'])"], cwd=work, env=env)
    assert out.stdout.strip()

    after = {"harsim": _tree(installed), "recognizer": _tree(site / "recognizer")}
    for pkg in before:
        written = sorted(set(after[pkg]) - set(before[pkg]))
        changed = sorted(k for k in before[pkg] if after[pkg].get(k) != before[pkg][k])
        assert not written and not changed, f"{pkg}: written inside the installed package: {written + changed}"
    assert (cache / "models").is_dir()   # the default recognizer: in HARSIM_CACHE, not in the package
