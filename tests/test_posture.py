"""Posture offsets: the recipe's [posture."<activity>"], Perturbation.posture in perturb.apply, and the fit to
recorded people (harsim.studies.posture_fit, harsim sim2real --fit-posture)."""

from __future__ import annotations

import dataclasses
import json
import math
import re
import tomllib

import numpy as np
import pytest

from harsim.datasets.recipe import RecipeError, load_recipe, parse_recipe
from harsim.motion import clips, motions, perturb
from harsim.sensing.sensor import KinectSensor
from harsim.studies import posture_fit
from harsim.studies.sim2real import main_sim2real, with_posture
from harsim.world.body import BodyShape, shared_body
from recognizer.cad60 import write_dataset

SIM2REAL = "datasets/sim2real.toml"


def _sim2real_text() -> str:
    """The packaged sim2real recipe without its fitted [posture] and [views] tables."""
    from harsim.paths import data_path  # noqa: PLC0415 (the packaged recipe)
    return with_posture(data_path(SIM2REAL).read_text(), {}, "none")


def _sim2real_data() -> dict:
    data = tomllib.loads(_sim2real_text())
    assert "posture" not in data and "views" not in data
    return data


def test_recipe_reads_posture_tables_and_keeps_its_fingerprint_without_them():
    data = _sim2real_data()
    plain = parse_recipe(data, source="a.toml")
    assert plain.posture == () and "posture" not in plain.to_dict() and plain.posture_for("drinking water") == {}
    data["posture"] = {"drinking water": {"r_elbow": 10, "r_shoulder_lift": -5.5}}
    r = parse_recipe(data, source="a.toml")
    assert r.posture_for("drinking water") == {"r_elbow": 10.0, "r_shoulder_lift": -5.5}
    assert r.posture_for("brushing teeth") == {}
    assert r.fingerprint() != plain.fingerprint()
    assert parse_recipe(r.to_dict(), source="b.toml").posture == r.posture      # to_dict reads back


@pytest.mark.parametrize("table, key, words", [
    ({"drinking water": {"r_elbo": 1.0}}, "posture.drinking water.r_elbo", "unknown hinge"),
    ({"drinking water": {"r_elbow": 100.0}}, "posture.drinking water.r_elbow", "[-90, 90]"),
    ({"drinking water": {"r_elbow": True}}, "posture.drinking water.r_elbow", "degrees"),
    ({"drinking water": {"r_elbow": float("nan")}}, "posture.drinking water.r_elbow", "degrees"),
    ({"drinking water": {}}, "posture.drinking water", "hinge = degrees"),
    ({"walking": {"r_elbow": 1.0}}, "posture.walking", "sources.activities"),
    ([1, 2], "posture", "table of activities"),
])
def test_recipe_refuses_bad_posture_naming_the_key(table, key, words):
    data = _sim2real_data()
    data["posture"] = table
    with pytest.raises(RecipeError) as err:
        parse_recipe(data, source="x.toml")
    assert f"x.toml: {key}:" in str(err.value) and words in str(err.value)


def test_perturbation_posture_round_trips_and_is_left_out_when_empty():
    p = perturb.Perturbation.neutral()
    assert "posture" not in p.to_dict()                 # manifests of recipes without [posture] are unchanged
    q = p.replace(posture={"r_elbow": 10, "l_knee": -3})
    d = q.to_dict()
    assert d["posture"] == {"l_knee": -3.0, "r_elbow": 10.0}
    assert perturb.Perturbation.from_dict(json.loads(json.dumps(d))) == q and hash(q) != hash(p)
    with pytest.raises(ValueError, match="finite"):
        p.replace(posture={"r_elbow": math.inf})


def test_apply_adds_the_offsets_to_the_hinges():
    shape = BodyShape()
    body = shared_body(shape)
    mo = motions.play("drinking-water", body, 3.0, np.random.default_rng(0))
    offsets = {"r_elbow": 12.0, "r_shoulder_lift": -7.0, "waist_bend": 4.0}
    base = perturb.Perturbation.neutral(shape)
    plain = perturb.apply(mo, base, body=body, reshape=False, place=False)
    moved = perturb.apply(mo, base.replace(posture=offsets), body=body, reshape=False, place=False)
    adr, names = body.joint_qpos_adr, body.joint_names
    want = np.clip(plain.qpos[:, adr] + perturb.posture_offsets(offsets, names), body.joint_ranges[:, 0],
                   body.joint_ranges[:, 1])
    np.testing.assert_array_equal(moved.qpos[:, adr], want)
    changed = {names[k] for k in np.flatnonzero(np.any(moved.qpos[:, adr] != plain.qpos[:, adr], axis=0))}
    assert changed == set(offsets)
    assert moved.meta["perturbation"]["posture"] == offsets
    with pytest.raises(ValueError, match="unknown hinge"):
        perturb.apply(mo, base.replace(posture={"tail": 3.0}), body=body, reshape=False, place=False)


def _recorded(recipe, clip: str, activity: str, offsets: dict[str, float], n: int = 2):
    """Sequences of the humanoid performing ``clip`` with ``offsets``, seen by the fit's own clean sensor."""
    shape = BodyShape()
    body = shared_body(shape)
    out = []
    for k in range(n):
        mo = motions.play(clip, body, 6.0, np.random.default_rng(10 + k))
        p = perturb.Perturbation.neutral(shape, posture=offsets)
        mo = perturb.apply(mo, p, body=body, reshape=False)
        seq = KinectSensor(posture_fit._clean_sensor(recipe), perturb.camera_pose(p)).observe(
            body.joints_batch(mo.qpos), np.random.default_rng(0), fps=30.0)
        out.append(dataclasses.replace(seq, activity=activity, labels=None,
                                       meta={"subject": f"data{k + 1}", "id": f"{1000000000 + k:010d}"}))
    return out


def test_fit_brings_the_clip_to_a_known_posture():
    base = load_recipe(SIM2REAL)
    recipe = dataclasses.replace(base, sources=dataclasses.replace(base.sources, activities=("drinking water",)))
    clip = clips.list_clips()["drinking water"][0]
    true = {"r_elbow": -20.0, "r_shoulder_lift": 15.0, "waist_bend": 8.0}
    fit = posture_fit.fit_posture(_recorded(recipe, clip, "drinking water", true), recipe)
    r = fit["activities"]["drinking water"]
    assert r["target"] == "as recorded" and r["clips"] == [clip]
    assert r["gap_after"] < 0.35 * r["gap_before"] and r["gap_before"] > 0.01
    got = fit["posture"]["drinking water"]
    for hinge in ("r_elbow", "r_shoulder_lift"):         # the arm's: the right direction and about the size (a
        deg = true[hinge]                                # trunk bend moves little in the torso-aligned frame)
        assert got.get(hinge, 0.0) * deg > 0 and abs(got[hinge]) > 0.4 * abs(deg), (hinge, got)
    text = posture_fit.posture_toml(fit["posture"])
    assert tomllib.loads(text)["posture"]["drinking water"] == got
    with pytest.raises(ValueError, match="iterations"):
        posture_fit.fit_posture([], recipe, iterations=0)


def test_with_posture_replaces_the_tables_of_a_recipe():
    text = ('name = "x"\nseed = 1\n[sources]\nbuiltin = true\n[posture."drinking water"]\nr_elbow = 3.0\n'
            '[camera]\nheight_m = [1.0, 1.0]\n[posture."brushing teeth"]\nl_elbow = 1.0\n')
    new = with_posture(text, {"drinking water": {"r_knee": -2.0}}, "fitted")
    data = tomllib.loads(new)
    assert data["posture"] == {"drinking water": {"r_knee": -2.0}}
    assert data["camera"] == {"height_m": [1.0, 1.0]} and "# fitted" in new
    assert "posture" not in tomllib.loads(with_posture(text, {}, "none"))
    again = with_posture(with_posture(text, {}, "one", {"drinking water": 1.0}), {}, "two", {"brushing teeth": 0.0})
    assert tomllib.loads(again)["views"] == {"brushing teeth": {"mirror_probability": 0.0}}   # a refit replaces
    own = text + '[views."drinking water"]\nheading_deg = [-10.0, 10.0]\n'
    with pytest.raises(ValueError, match="drinking water"):
        with_posture(own, {}, "x", {"drinking water": 1.0})


def test_cli_fit_posture_writes_a_recipe_that_reads_back(tmp_path, capsys):
    base = load_recipe(SIM2REAL)
    recipe = dataclasses.replace(base, sources=dataclasses.replace(base.sources, activities=("drinking water",)))
    clip = clips.list_clips()["drinking water"][0]
    seqs = _recorded(recipe, clip, "drinking water", {"r_elbow": -15.0}, n=4)
    for k, s in enumerate(seqs):
        s.meta["subject"] = f"data{k + 1}"
    data = tmp_path / "cad60"
    write_dataset(seqs, data)
    src = tmp_path / "r.toml"
    src.write_text(re.sub(r"activities = \[.*?\]", 'activities = ["drinking water"]', _sim2real_text(), count=1,
                          flags=re.S))
    out, report = tmp_path / "fitted.toml", tmp_path / "fit.json"
    argv = ["--data", str(data), "--recipe", str(src), "--fit-posture", str(out), "--json", str(report), "--quiet"]
    assert main_sim2real(argv) == 0, capsys.readouterr().err
    fitted = load_recipe(out)
    assert fitted.posture_for("drinking water") and fitted.sources.activities == ("drinking water",)
    assert fitted.perturb_for("drinking water").mirror_probability == 0.0      # fitted as recorded: not mirrored
    assert json.loads(report.read_text())["subjects"] == ["data1", "data2"]
    assert "drinking water" in capsys.readouterr().out
    assert main_sim2real(argv) == 2 and "--force" in capsys.readouterr().err      # no silent overwrite
    again = tmp_path / "again.toml"                      # a fitted recipe refits to itself (the fit starts from the clips)
    assert main_sim2real(["--data", str(data), "--recipe", str(out), "--fit-posture", str(again), "--json",
                          str(report), "--quiet"]) == 0
    assert again.read_text() == out.read_text()
    assert main_sim2real(argv + ["--tune"]) == 2 and "--tune and --fit-posture" in capsys.readouterr().err
