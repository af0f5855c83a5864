"""harsim.paths / recognizer.cache: package data by importlib.resources, recipes by name, caches."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from harsim import paths
from harsim.datasets.recipe import RecipeError, load_recipe
from recognizer.numba_cache import package_subpath

REPO = Path(__file__).resolve().parent.parent


def test_package_data_is_the_repository_data():
    assert paths.DATA_DIR == Path(__file__).resolve().parent.parent / "harsim" / "data"
    assert (paths.MODELS_DIR / "humanoid.xml").resolve() == (REPO / "models" / "humanoid.xml").resolve()
    assert {p.name for p in paths.CLIPS_DIR.glob("*.toml")} == {p.name for p in (REPO / "datasets" / "motions").glob("*.toml")}
    assert paths.builtin_recipes() == sorted(p.stem for p in (REPO / "datasets").glob("*.toml"))
    assert "smoke" in paths.builtin_recipes() and "daily-living" in paths.builtin_recipes()


def test_recipes_by_name_and_by_path(tmp_path, monkeypatch):
    by_name = load_recipe("smoke")
    assert by_name == load_recipe(REPO / "datasets" / "smoke.toml") == load_recipe("smoke.toml")
    assert paths.recipe_path("daily-living") == (REPO / "datasets" / "daily-living.toml").resolve()
    # an existing file of that name wins over the built-in recipe
    monkeypatch.chdir(tmp_path)
    (tmp_path / "smoke").write_text('name = "mine"\n')
    assert paths.recipe_path("smoke") == Path("smoke")
    with pytest.raises(RecipeError, match=r"no-such-recipe: recipe file not found \(built-in recipes: .*smoke"):
        load_recipe("no-such-recipe")
    with pytest.raises(ValueError, match="inside the package data"):
        paths.data_path("../pyproject.toml")


def test_cache_root_is_harsim_cache_else_the_user_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("HARSIM_CACHE", str(tmp_path / "c"))
    assert paths.cache_dir("scenarios") == tmp_path / "c" / "scenarios"
    monkeypatch.delenv("HARSIM_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    if sys.platform.startswith("linux"):
        assert paths.cache_root() == tmp_path / "xdg" / "harsim"
    root = paths.cache_root()
    assert Path(paths.__file__).resolve().parent not in root.resolve().parents   # never the install folder
    for bad in ("", "a/b", "..", "."):
        with pytest.raises(ValueError, match="plain folder name"):
            paths.cache_dir(bad)
    # the modules' caches follow it
    from harsim.motion.retarget import default_cache_dir
    from harsim.envs.simulation import scenario_cache_dir
    from harsim.envs.keypose_model import model_dir

    monkeypatch.setenv("HARSIM_CACHE", str(tmp_path / "c"))
    assert default_cache_dir() == tmp_path / "c" / "retarget"
    assert scenario_cache_dir() == tmp_path / "c" / "scenarios"
    assert model_dir() == tmp_path / "c" / "models"


def test_numba_cache_is_configured_before_numba_and_relocatable(tmp_path):
    env = {k: v for k, v in os.environ.items() if not k.startswith("NUMBA_CACHE")}
    env["HARSIM_CACHE"] = str(tmp_path / "c")
    out = subprocess.run([sys.executable, "-c", "import recognizer, numba; print(numba.config.CACHE_DIR); "
                          "print(numba.config.CACHE_LOCATOR_CLASSES)"], env=env, capture_output=True, text=True,
                         check=True).stdout.split()
    assert out[0] == str(tmp_path / "c" / "numba")
    assert out[1].split(",")[0] == "recognizer.numba_cache.PackageLocator"
    # a user's own choice is kept
    env["NUMBA_CACHE_DIR"] = str(tmp_path / "mine")
    out = subprocess.run([sys.executable, "-c", "import harsim, numba; print(numba.config.CACHE_DIR)"], env=env,
                         capture_output=True, text=True, check=True).stdout.split()
    assert out == [str(tmp_path / "mine")]
    # kernels are filed by package-relative folder, the same for any install location
    assert package_subpath(str(REPO / "harsim" / "_fk_kernels.py")) == "pkg-harsim"
    assert package_subpath(str(REPO / "recognizer" / "_forest_kernels.py")) == "pkg-recognizer"
    (tmp_path / "elsewhere" / "harsim").mkdir(parents=True)
    (tmp_path / "elsewhere" / "harsim" / "__init__.py").write_text("")
    assert package_subpath(str(tmp_path / "elsewhere" / "harsim" / "_fk_kernels.py")) == "pkg-harsim"
    assert package_subpath(str(tmp_path / "loose.py")) is None


def test_numba_compiles_at_the_light_level_unless_the_user_chose():
    from recognizer.cache import NUMBA_OPT_LEVEL

    env = {k: v for k, v in os.environ.items() if k != "NUMBA_OPT"}
    probe = "import recognizer, numba; print(int(numba.config.OPT))"
    out = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.split() == [NUMBA_OPT_LEVEL]
    out = subprocess.run([sys.executable, "-c", probe], env={**env, "NUMBA_OPT": "3"}, capture_output=True,
                         text=True, check=True)
    assert out.stdout.split() == ["3"]
    # numba imported first: its level (read at its import) is left alone
    out = subprocess.run([sys.executable, "-c", "import numba, recognizer; print(int(numba.config.OPT))"], env=env,
                         capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["3"]



def test_first_compile_is_announced_only_on_an_empty_cache(tmp_path, monkeypatch):
    import numba

    from recognizer.cache import first_compile_notice

    monkeypatch.setattr(numba.config, "CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(numba.config, "CACHE_LOCATOR_CLASSES", "recognizer.numba_cache.PackageLocator,InTreeCacheLocator")
    msg = first_compile_notice("harsim demo")
    assert msg.startswith("harsim demo: first run") and str(tmp_path) in msg
    (tmp_path / "pkg-harsim").mkdir()
    (tmp_path / "pkg-harsim" / "x.nbi").write_bytes(b"")
    assert first_compile_notice("harsim demo") is None
    monkeypatch.setattr(numba.config, "CACHE_LOCATOR_CLASSES", "")   # another layout: says nothing
    (tmp_path / "pkg-harsim" / "x.nbi").unlink()
    assert first_compile_notice("harsim demo") is None


def test_no_first_compile_without_the_jit(tmp_path, monkeypatch):
    import numba

    from recognizer.cache import cold_numba_cache

    monkeypatch.setattr(numba.config, "CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(numba.config, "CACHE_LOCATOR_CLASSES", "recognizer.numba_cache.PackageLocator,InTreeCacheLocator")
    assert cold_numba_cache() == str(tmp_path)
    (tmp_path / "pkg-harsim-world").mkdir()           # harsim's kernels are filed by subpackage
    (tmp_path / "pkg-harsim-world" / "_fk_kernels.fk_sites-161.py311.nbi").write_bytes(b"")
    assert cold_numba_cache() is None
    (tmp_path / "pkg-harsim-world" / "_fk_kernels.fk_sites-161.py311.nbi").unlink()
    assert cold_numba_cache() == str(tmp_path)
    monkeypatch.setattr(numba.config, "DISABLE_JIT", True)       # NUMBA_DISABLE_JIT=1: nothing to warm up
    assert cold_numba_cache() is None
