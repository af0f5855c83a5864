"""The job runner: deterministic plans and seeds, identical output whatever the workers or
engine, resume without redoing finished sequences, failures reported with their seed."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

import gen_support
from harsim.datasets import dataset as D
from harsim.datasets.generate import (
    ClipJob, GenerateError, generate, job_seed, main_generate, plan_jobs, subject_seed,
)
from harsim.datasets.recipe import RecipeError, load_recipe, parse_recipe

SMOKE = Path(__file__).resolve().parents[1] / "datasets" / "smoke.toml"


@pytest.fixture(scope="module")
def smoke():
    return load_recipe(SMOKE)


def digest(folder: Path) -> tuple[str, str]:
    return tuple(hashlib.sha256((folder / n).read_bytes()).hexdigest()
                 for n in (D.FRAMES_FILE, D.MANIFEST_FILE))


def run(recipe, out, synth=gen_support.synthesize, **kw):
    kw.setdefault("available", gen_support.AVAILABLE)
    kw.setdefault("progress", False)
    return generate(recipe, out, synth, **kw)


# --- plans and seeds ----------------------------------------------------------------
def test_plan_is_deterministic_with_documented_ids_and_seeds(smoke):
    jobs = plan_jobs(smoke, gen_support.AVAILABLE)
    assert jobs == plan_jobs(smoke, gen_support.AVAILABLE)
    assert [j.sequence_id for j in jobs] == [
        "brushing-teeth-s01-c01", "brushing-teeth-s02-c01",
        "drinking-water-s01-c01", "drinking-water-s02-c01",
        "waving-s01-c01", "waving-s02-c01"]
    assert [j.index for j in jobs] == list(range(6))
    assert [j.source for j in jobs[2:4]] == ["builtin:drink-a", "builtin:drink-b"]  # clips in turn
    spawned = np.random.SeedSequence(smoke.seed).spawn(2)[0].spawn(len(jobs))
    assert [j.seed for j in jobs] == [int(s.generate_state(1, np.uint64)[0] >> np.uint64(1))
                                      for s in spawned]
    assert len({j.seed for j in jobs}) == len(jobs)
    by_subject = {}
    for j in jobs:
        by_subject.setdefault(j.subject, set()).add(j.subject_seed)
    assert {k: len(v) for k, v in by_subject.items()} == {"s01": 1, "s02": 1}
    assert by_subject["s01"] == {subject_seed(smoke.seed, "s01")} != by_subject["s02"]


def test_seed_of_job_i_depends_only_on_recipe_seed_and_i(smoke):
    more = parse_recipe({**smoke.to_dict(), "clips": {"per_activity": 3, "duration_s": [1, 2]}})
    assert [j.seed for j in plan_jobs(more, gen_support.AVAILABLE)][:6] == \
        [job_seed(smoke.seed, i) for i in range(6)]
    assert job_seed(smoke.seed, 0) != job_seed(smoke.seed + 1, 0)


def test_plan_filters_and_errors(smoke, tmp_path):
    only = parse_recipe({**smoke.to_dict(), "sources": {"builtin": True, "activities": ["waving", "brushing teeth"]}})
    assert [j.activity for j in plan_jobs(only, gen_support.AVAILABLE)] == ["waving"] * 2 + ["brushing teeth"] * 2
    bad = parse_recipe({**smoke.to_dict(), "sources": {"builtin": True, "activities": ["juggling"]}},
                       source="r.toml")
    with pytest.raises(RecipeError, match=r"r\.toml: sources\.activities: \['juggling'\] not offered"):
        plan_jobs(bad, gen_support.AVAILABLE)
    with pytest.raises(RecipeError, match="yields no job"):
        plan_jobs(smoke, {})
    with pytest.raises(RecipeError, match="unknown source kind"):
        plan_jobs(smoke, {"x": ["video:clip"]})


def test_cad60_jobs_are_variants_per_recording(tmp_path):
    cad = gen_support.fake_cad60(tmp_path / "cad", subjects=("data1", "data2", "data3"))
    r = parse_recipe({"name": "c", "seed": 3, "sources": {"builtin": False, "cad60": str(cad),
                                                           "cad60_subjects": ["data1", "data3"]},
                      "clips": {"per_activity": 2}})
    from harsim.datasets.generate import discover_sources

    jobs = plan_jobs(r, discover_sources(r))
    assert [j.sequence_id for j in jobs] == [
        "cad60-data1-0512164501-v01", "cad60-data1-0512164501-v02",
        "cad60-data3-0512164521-v01", "cad60-data3-0512164521-v02",
        "cad60-data1-0512164500-v01", "cad60-data1-0512164500-v02",
        "cad60-data3-0512164520-v01", "cad60-data3-0512164520-v02"]
    assert jobs[0].activity == "brushing teeth" and jobs[0].subject == "data1"
    assert jobs[0].source_path(r) == cad / "data1" / "0512164501.txt"


# --- runs ---------------------------------------------------------------------------
def test_workers_do_not_change_the_bytes(smoke, tmp_path):
    m1 = run(smoke, tmp_path / "w1", workers=1)
    m2 = run(smoke, tmp_path / "w2", workers=2)
    assert digest(tmp_path / "w1") == digest(tmp_path / "w2")
    assert m1["counts"] == m2["counts"]
    c = m1["counts"]
    assert (c["jobs"], c["sequences"], c["failures"]) == (6, 6, 0)
    assert sum(a["frames"] for a in c["per_activity"].values()) == c["frames"] > 0
    assert m1["recipe"] == smoke.to_dict() and m1["seed"] == smoke.seed
    assert m1["synthesizer"] == "gen_support:synthesize"
    assert set(m1["versions"]) >= {"harsim", "recognizer", "numpy", "mujoco", "pandas", "pyarrow"}
    seqs = D.read_dataset(tmp_path / "w2")
    jobs = plan_jobs(smoke, gen_support.AVAILABLE)
    assert [s.meta["id"] for s in seqs] == [j.sequence_id for j in jobs] == m1["sequence_ids"]
    assert [s.meta["seed"] for s in seqs] == [j.seed for j in jobs]
    assert [(s.meta["subject"], s.meta["source"]) for s in seqs] == [(j.subject, j.source) for j in jobs]


def test_another_seed_gives_another_dataset(smoke, tmp_path):
    run(smoke, tmp_path / "a")
    run(smoke.with_seed(8), tmp_path / "b")
    assert digest(tmp_path / "a")[0] != digest(tmp_path / "b")[0]
    with pytest.raises(GenerateError, match=r"holds a run of another recipe, seed, clip library, synthesis code or synthesizer"):
        run(smoke.with_seed(9), tmp_path / "a")


def test_resume_reruns_only_the_missing_job(smoke, tmp_path, monkeypatch):
    markers = tmp_path / "markers"
    markers.mkdir()
    monkeypatch.setenv(gen_support.MARKER_ENV, str(markers))
    out = tmp_path / "out"
    run(smoke, out, gen_support.counting_synthesize)
    first = digest(out)
    assert len(list(markers.iterdir())) == 6
    victim = "drinking-water-s02-c01"
    (out / "parts" / f"{victim}.arrow").unlink()
    (out / D.FRAMES_FILE).unlink()
    (out / D.MANIFEST_FILE).unlink()
    (out / "parts" / ".left-by-a-kill.arrow.x.tmp").write_bytes(b"half")
    run(smoke, out, gen_support.counting_synthesize, workers=2)
    calls = sorted(p.name for p in markers.iterdir())
    assert len(calls) == 7 and f"{victim}.1" in calls  # only the missing job ran again
    assert digest(out) == first
    assert not list((out / "parts").glob("*.tmp"))
    run(smoke, out, gen_support.counting_synthesize)  # complete: nothing to redo
    assert len(list(markers.iterdir())) == 7 and digest(out) == first


def test_a_failing_job_is_reported_with_its_seed_and_the_rest_completes(smoke, tmp_path, monkeypatch, capsys):
    victim = "brushing-teeth-s02-c01"
    monkeypatch.setenv(gen_support.FAIL_ENV, victim)
    m = run(smoke, tmp_path / "out", gen_support.failing_synthesize, workers=2)
    job = next(j for j in plan_jobs(smoke, gen_support.AVAILABLE) if j.sequence_id == victim)
    assert m["failures"] == [{"index": job.index, "sequence_id": victim, "activity": job.activity,
                              "subject": "s02", "source": job.source, "seed": job.seed,
                              "error": f"RuntimeError: simulated failure of {victim}"}]
    assert (m["counts"]["sequences"], m["counts"]["failures"]) == (5, 1)
    assert victim not in m["sequence_ids"] and len(D.read_dataset(tmp_path / "out")) == 5
    err = capsys.readouterr().err
    assert f"{victim} (seed {job.seed}) failed: RuntimeError" in err
    monkeypatch.delenv(gen_support.FAIL_ENV)
    m = run(smoke, tmp_path / "out", gen_support.failing_synthesize)  # a rerun retries it
    assert (m["counts"]["sequences"], m["failures"]) == (6, [])


def test_bad_synthesizers_fail_before_any_work(smoke, tmp_path):
    with pytest.raises(GenerateError, match=r"cannot import harsim\.no_such_module"):
        run(smoke, tmp_path / "a", "harsim.no_such_module:f")
    with pytest.raises(GenerateError, match="has no nope"):
        run(smoke, tmp_path / "a", "gen_support:nope")
    with pytest.raises(GenerateError, match="top-level function"):
        run(smoke, tmp_path / "a", lambda job, recipe: None)
    with pytest.raises(GenerateError, match="engine"):
        run(smoke, tmp_path / "a", engine="spark")
    assert not (tmp_path / "a").exists()


def test_wrong_return_is_a_job_failure_and_no_empty_dataset_is_written(smoke, tmp_path):
    from harsim.datasets.generate import NoSequencesError

    with pytest.raises(NoSequencesError, match="every one of the 6 jobs failed") as err:
        run(smoke, tmp_path / "out", "builtins:dict")
    assert len(err.value.failures) == 6 and "TypeError" in err.value.failures[0]["error"]
    assert not (tmp_path / "out" / D.MANIFEST_FILE).exists() and not (tmp_path / "out" / D.FRAMES_FILE).exists()


def _cad60_recipe(tmp_path: Path) -> Path:
    gen_support.fake_cad60(tmp_path / "cad")
    recipe = tmp_path / "r.toml"
    recipe.write_text('name = "cli"\nseed = 5\n[sources]\nbuiltin = false\ncad60 = "cad"\n'
                      '[clips]\nduration_s = [0.5, 1.0]\n')
    return recipe


def test_main_generate_exit_status(tmp_path, monkeypatch, capsys):
    recipe = _cad60_recipe(tmp_path)
    out = tmp_path / "out"
    args = [str(recipe), "--out", str(out), "--no-progress", "--synthesizer", "gen_support:failing_synthesize"]
    assert main_generate(args) == 0
    assert json.loads((out / "manifest.json").read_text())["counts"]["sequences"] == 4
    monkeypatch.setenv(gen_support.FAIL_ENV, "cad60-data2-0512164510-v01")
    assert main_generate(args[:2] + [str(tmp_path / "out2")] + args[3:] + ["--seed", "6"]) == 1
    err = capsys.readouterr().err
    assert "failed: job" in err and "cad60-data2-0512164510-v01 seed" in err
    manifest = json.loads((tmp_path / "out2" / "manifest.json").read_text())
    assert manifest["seed"] == 6 and manifest["counts"]["failures"] == 1


def test_main_generate_bad_recipe_or_synthesizer(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\nseed = 1\n[perturb]\nspeed = [1.2, 0.8]\n')
    assert main_generate([str(bad), "--out", str(tmp_path / "o")]) == 2
    assert f"{bad}: perturb.speed: empty range [1.2, 0.8]" in capsys.readouterr().err
    recipe = _cad60_recipe(tmp_path)
    assert main_generate([str(recipe), "--out", str(tmp_path / "o"), "--synthesizer", "harsim.nope:missing"]) == 2
    assert "harsim.nope:missing" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
    # the default synthesizer on this fake CAD-60 folder (empty files): each job
    # fails with its seed named, and the run reports it instead of stopping
    assert main_generate([str(recipe), "--out", str(tmp_path / "o2"), "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert "empty file" in err and "seed" in err


def test_ray_engine_gives_the_same_bytes(smoke, tmp_path):
    ray = pytest.importorskip("ray", reason="Ray is not installed (pip install 'harsim[ray]')")
    run(smoke, tmp_path / "local")
    try:
        run(smoke, tmp_path / "ray", engine="ray", workers=1)
    except Exception as exc:  # Ray itself could not start here (no shared memory, sandbox, ...)
        if type(exc).__module__.split(".")[0] == "ray":
            pytest.skip(f"a local Ray cannot start here: {exc}")
        raise
    assert not ray.is_initialized()  # the run shut down the Ray it started
    assert digest(tmp_path / "ray") == digest(tmp_path / "local")


def test_jobs_are_plain_values(smoke):
    job = plan_jobs(smoke, gen_support.AVAILABLE)[0]
    assert ClipJob(**job.to_dict()) == job
    assert job.kind == "builtin" and job.source_name == "brush-a" and job.source_path(smoke) is None
    assert job.rng().integers(1 << 30) == np.random.default_rng(job.seed).integers(1 << 30)


# --- issue 8: outputs never clobber, the size is checked before any work ----------------------
def test_out_must_be_new_empty_or_a_harsim_dataset(tmp_path, capsys):
    recipe = _cad60_recipe(tmp_path)
    base = [str(recipe), "--no-progress", "--synthesizer", "gen_support:synthesize", "--out"]
    a_file = tmp_path / "a-file"
    a_file.write_text("x")
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "thesis.tex").write_text("mine")
    for target in (a_file, a_file / "below", foreign):
        assert main_generate(base + [str(target)]) == 2
        err = capsys.readouterr().err
        assert err.startswith("harsim generate: error: ") and err.count("\n") == 1, err
        assert str(target) in err
    assert "pass --force" in err and (foreign / "thesis.tex").read_text() == "mine"
    assert sorted(p.name for p in foreign.iterdir()) == ["thesis.tex"]
    assert main_generate(base + [str(foreign), "--force"]) == 0
    assert (foreign / "thesis.tex").read_text() == "mine" and (foreign / "manifest.json").is_file()
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main_generate(base + [str(empty)]) == 0
    first = digest(empty)
    assert main_generate(base + [str(empty)]) == 0  # its own dataset: rebuilt, same bytes
    assert digest(empty) == first
    (empty / "manifest.json").unlink()
    (empty / "frames.parquet").unlink()
    assert main_generate(base + [str(empty)]) == 0  # an unfinished run (run.json, parts): resumed
    assert digest(empty) == first


def test_size_is_checked_from_the_counts_before_any_folder_is_made(smoke, tmp_path, capsys):
    import tracemalloc

    wide = parse_recipe({**smoke.to_dict(), "subjects": {"count": 40_000}}, source="wide.toml")
    assert wide.limits.max_jobs == 100_000  # 40,000 jobs per activity pass the load-time check
    tracemalloc.start()
    try:
        with pytest.raises(RecipeError, match=r"wide\.toml: size: 120,000 jobs .* over limits\.max_jobs"):
            run(wide, tmp_path / "out")  # 3 activities: refused before the job list is built
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 20 * 2**20 and not (tmp_path / "out").exists()
    recipe = _cad60_recipe(tmp_path)
    args = [str(recipe), "--no-progress", "--synthesizer", "gen_support:synthesize", "--out", str(tmp_path / "o")]
    assert main_generate(args + ["--max-jobs", "3"]) == 2
    err = capsys.readouterr().err
    assert "size: 4 jobs (4 CAD-60 (recordings x clips.per_activity)) is over limits.max_jobs = 3" in err
    assert main_generate(args + ["--max-frames", "3"]) == 2  # 4 empty recording files: 1 frame each
    assert "up to 4 frames in all (4 jobs of up to 1 frames; " in capsys.readouterr().err
    assert main_generate(args + ["--max-job-memory", "-1"]) == 2
    assert "limits.max_job_memory_gib: must be > 0" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
    assert main_generate(args + ["--max-jobs", "4"]) == 0


def test_cad60_recordings_are_sized_from_their_files(tmp_path):
    from harsim.datasets.generate import discover_sources, estimate_run

    cad = gen_support.fake_cad60(tmp_path / "cad")
    (cad / "data1" / "0512164500.txt").write_bytes(b"x" * 1600 * 300)
    r = parse_recipe({"name": "c", "seed": 3, "sources": {"builtin": False, "cad60": str(cad)},
                      "clips": {"per_activity": 2}, "perturb": {"speed": [0.5, 1.0]}})
    est = estimate_run(r, discover_sources(r))
    assert (est.jobs, est.frames_per_job) == (8, 601) and est.frames == 2 * (601 + 3 * 1)
    assert est.job_memory_bytes == 601 * 32 * 1024


def test_a_former_synthesizer_name_still_resumes_its_dataset(smoke, tmp_path, monkeypatch):
    """run.json of an earlier version names the synthesizer by its old module path: the run resumes."""
    from harsim.datasets import generate as G
    import importlib

    target = G.FORMER_SYNTHESIZERS["harsim.synth:synthesize_clip"]
    module, _, function = target.partition(":")
    assert target == G.DEFAULT_SYNTHESIZER and callable(getattr(importlib.import_module(module), function))
    monkeypatch.setitem(G.FORMER_SYNTHESIZERS, "old_flat_module:synthesize", "gen_support:synthesize")
    out = tmp_path / "out"
    first = run(smoke, out, "gen_support:synthesize")
    claim = json.loads((out / G.RUN_FILE).read_text())
    claim["synthesizer"] = "old_flat_module:synthesize"          # as the earlier version wrote it
    (out / G.RUN_FILE).write_text(json.dumps(claim, indent=2) + "\n")
    (out / D.FRAMES_FILE).unlink()
    (out / D.MANIFEST_FILE).unlink()
    again = run(smoke, out, "gen_support:synthesize")
    assert again["frames_sha256"] == first["frames_sha256"]
    assert run(smoke, out, "old_flat_module:synthesize")["synthesizer"] == "gen_support:synthesize"
    claim["synthesizer"] = "another_module:synthesize"             # a different synthesizer is still refused
    (out / G.RUN_FILE).write_text(json.dumps(claim, indent=2) + "\n")
    with pytest.raises(GenerateError, match="another recipe, seed, clip library, synthesis code or synthesizer"):
        run(smoke, out, "gen_support:synthesize")


def test_exclude_clips_leaves_those_clips_out_and_names_unknown_ones(smoke):
    base = smoke.to_dict()
    kept = parse_recipe({**base, "sources": {"builtin": True, "exclude_clips": ["drink-a"]}})
    drinks = [j.source for j in plan_jobs(kept, gen_support.AVAILABLE) if j.activity == "drinking water"]
    assert drinks and set(drinks) == {"builtin:drink-b"}
    assert smoke.fingerprint() == parse_recipe({**base, "sources": {**base["sources"], "exclude_clips": []}}).fingerprint()
    assert kept.fingerprint() != smoke.fingerprint()
    bad = parse_recipe({**base, "sources": {"builtin": True, "exclude_clips": ["drink-z"]}}, source="r.toml")
    with pytest.raises(RecipeError, match=r"r\.toml: sources\.exclude_clips: \['drink-z'\] are not built-in clips"):
        plan_jobs(bad, gen_support.AVAILABLE)
    with pytest.raises(RecipeError, match="exclude_clips"):
        parse_recipe({**base, "sources": {"builtin": True, "exclude_clips": "drink-a"}})


def test_the_data_fingerprint_and_the_run_claim_follow_the_clip_library(smoke, tmp_path, monkeypatch):
    import harsim.motion.clips as C
    from harsim.datasets.generate import clip_library, data_fingerprint

    before = data_fingerprint(smoke)
    assert clip_library(smoke) == C.library_fingerprint()
    run(smoke, tmp_path / "a")
    from harsim.datasets.generate import DATA_VERSION

    claim = json.loads((tmp_path / "a" / "run.json").read_text())
    assert claim["clip_library"] == C.library_fingerprint() and claim["data_version"] == DATA_VERSION
    monkeypatch.setattr(C, "library_fingerprint", lambda folder=None: "0" * 64)
    assert data_fingerprint(smoke) != before
    with pytest.raises(GenerateError, match="clip library"):  # the parts were made from other clips
        run(smoke, tmp_path / "a")
    import dataclasses

    no_clips = dataclasses.replace(smoke, sources=dataclasses.replace(smoke.sources, builtin=False))
    assert clip_library(no_clips) is None
