"""The clip library's fingerprint (harsim.motion.clips.library_fingerprint) and the caches keyed on it."""

from __future__ import annotations

import os
import shutil

import pytest

import harsim.motion.clips as C


def test_the_fingerprint_changes_with_any_edit_and_only_then(tmp_path):
    lib = tmp_path / "motions"
    shutil.copytree(C.CLIPS_DIR, lib)
    first = C.library_fingerprint(lib)
    assert first == C.library_fingerprint(lib) == C.library_fingerprint(C.CLIPS_DIR) and len(first) == 64
    path = lib / "brushing-teeth.toml"
    text = path.read_text()
    path.write_text(text.replace("waist_bend = 2", "waist_bend = 3"))
    os.utime(path, ns=(1, 1))  # even with an old time stamp
    edited = C.library_fingerprint(lib)
    assert edited != first
    path.write_text(text)
    assert C.library_fingerprint(lib) == first
    (lib / "brushing-teeth.toml").rename(lib / "brushing-teeth-2.toml")   # a renamed clip is another library
    assert C.library_fingerprint(lib) != first
    (lib / "brushing-teeth-2.toml").unlink()
    assert C.library_fingerprint(lib) not in (first, edited)


@pytest.fixture()
def other_library(monkeypatch):
    def swap():
        monkeypatch.setattr(C, "library_fingerprint", lambda folder=None: "f" * 64)
    return swap


def test_every_cache_of_clip_made_data_keys_on_the_library(other_library, tmp_path):
    from harsim.envs import keypose_model, stream_model
    from harsim.envs.scenario import draw_scenario
    from harsim.envs.simulation import ScenarioCache, resolve_recipe
    from harsim.studies.robustness import cache_folder

    recipe = resolve_recipe(None)
    scenario = draw_scenario(0)
    keys = lambda: (ScenarioCache.key(scenario, recipe, 1.0), stream_model.stream_model_path(directory=tmp_path),  # noqa: E731
                    keypose_model.settings_key(keypose_model.TRAINING_SETTINGS), cache_folder(recipe, tmp_path))
    before = keys()
    assert keys() == before
    other_library()
    after = keys()
    assert all(a != b for a, b in zip(before, after))
