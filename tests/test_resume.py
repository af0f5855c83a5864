"""Kill -9 and damage (issue 8): `harsim generate` killed at any point and rerun gives the
same bytes in every file of the dataset folder as an uninterrupted run; a damaged part is
detected and redone, and the run says so; leftover temporary files are removed; a single
flipped bit anywhere in ``frames.parquet`` (or in ``manifest.json``) is caught by
`read_dataset`, and with ``verify=False`` every read error is a DatasetError naming the file.

The kills run `harsim generate` in a subprocess (a tiny recipe, the test synthesizer). Two
kinds of kill points: *events* (the child stops itself with SIGSTOP at its k-th ``os.fsync``
/ ``os.replace`` / final ``ParquetWriter.write_table`` call, i.e. with a temporary file
complete but not renamed (run.json, frames.parquet, manifest.json: parts are not fsynced),
about to be renamed (any file), or half written, and the parent kills it with SIGKILL) and
*times* (SIGKILL after a seeded random delay once the child is ready).
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import gen_support
from harsim.datasets import dataset as D
from harsim.datasets.generate import generate, plan_jobs
from harsim.datasets.recipe import load_recipe

TESTS = Path(__file__).resolve().parent
SMOKE = TESTS.parent / "datasets" / "smoke.toml"
SYNTH = "gen_support:synthesize"

# The child: count (and optionally stop at) the k-th call of one of the write steps.
CHILD = r"""
import json, os, signal, sys
mode, k = sys.argv[1], int(sys.argv[2])
counts = {"fsync": 0, "replace": 0, "write_table": 0}

def hook(owner, name):
    orig = getattr(owner, name)
    def wrapped(*args, **kwargs):
        counts[name] += 1
        if mode == name and counts[name] == k:
            os.kill(os.getpid(), signal.SIGSTOP)  # the parent sends SIGKILL to the stopped process
        return orig(*args, **kwargs)
    setattr(owner, name, wrapped)

import pyarrow.parquet as pq
hook(os, "fsync"); hook(os, "replace"); hook(pq.ParquetWriter, "write_table")
from harsim.datasets.generate import main_generate
print("ready", flush=True)
status = main_generate(sys.argv[3:])
print(json.dumps(counts), flush=True)
sys.exit(status)
"""


def tiny_recipe(tmp_path: Path, per_activity: int = 3) -> Path:
    """A CAD-60-sourced recipe on a fake folder: 4 recordings x per_activity jobs, no simulation."""
    gen_support.fake_cad60(tmp_path / "cad")
    path = tmp_path / "tiny.toml"
    path.write_text('name = "tiny"\nseed = 11\n[sources]\nbuiltin = false\ncad60 = "cad"\n'
                    f'[clips]\nper_activity = {per_activity}\nduration_s = [3.0, 6.0]\n')
    return path


def launch(recipe: Path, out: Path, mode: str = "none", k: int = 0, log: Path | None = None) -> subprocess.Popen:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(TESTS), env.get("PYTHONPATH", "")) if p)
    err = open(log or os.devnull, "ab")
    try:
        return subprocess.Popen([sys.executable, "-c", CHILD, mode, str(k), str(recipe), "--out", str(out),
                                 "--no-progress", "--synthesizer", SYNTH],
                                stdout=subprocess.PIPE, stderr=err, env=env)
    finally:
        err.close()


def folder_digest(folder: Path) -> dict[str, str]:
    """sha256 of every file under `folder` (relative names), the lock file included."""
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def temporaries(folder: Path) -> list[str]:
    return sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*.tmp"))


def kill_at_event(recipe: Path, out: Path, mode: str, k: int) -> dict:
    """Run until the k-th `mode` call, SIGKILL there; what was on disk at the kill."""
    p = launch(recipe, out, mode, k)
    _, status = os.waitpid(p.pid, os.WUNTRACED)
    if not os.WIFSTOPPED(status):  # it finished before the k-th call
        p.returncode = os.waitstatus_to_exitcode(status)
        p.stdout.close()
        return {"killed": False}
    temps = temporaries(out)
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    p.stdout.close()
    assert p.returncode == -signal.SIGKILL
    return {"killed": True, "temps": temps, "final": any(".frames.parquet." in t or ".manifest.json." in t
                                                         for t in temps)}


def kill_after(recipe: Path, out: Path, delay: float) -> dict:
    """SIGKILL `delay` seconds after the child is ready (imports done)."""
    p = launch(recipe, out)
    assert p.stdout.readline().strip() == b"ready"
    time.sleep(delay)
    p.send_signal(signal.SIGKILL)
    p.wait()
    p.stdout.close()
    return {"killed": p.returncode == -signal.SIGKILL, "temps": temporaries(out)}


def reference(recipe: Path, out: Path) -> tuple[dict[str, str], dict[str, int], float]:
    """An uninterrupted CLI run: the digest of its folder, its write-step counts, its time after imports."""
    p = launch(recipe, out, "count")
    assert p.stdout.readline().strip() == b"ready"
    t0 = time.perf_counter()
    counts = json.loads(p.stdout.readline())
    elapsed = time.perf_counter() - t0
    p.wait()
    p.stdout.close()
    assert p.returncode == 0
    return folder_digest(out), counts, elapsed


def finish(recipe: Path, out: Path) -> None:
    generate(load_recipe(recipe), out, SYNTH, progress=False)


def kill_points(counts: dict[str, int], elapsed: float, n_random: int, seed: int) -> list[tuple]:
    """Fixed points in the final write, plus seeded random write steps and times."""
    rng = np.random.default_rng(seed)
    fixed = [("fsync", 1),                            # run.json written, not renamed
             ("write_table", 1),                      # frames.parquet being written
             ("fsync", counts["fsync"] - 1),          # frames.parquet complete, not renamed
             ("replace", counts["replace"] - 1),      # frames.parquet about to be renamed
             ("replace", counts["replace"])]          # manifest.json about to be renamed
    points = list(fixed)
    for i in range(n_random):
        kind = ("replace", "time")[i % 2]          # (the only fsyncs are the fixed points' files)
        if kind == "time":
            points.append(("time", float(rng.uniform(0.0, 1.1 * elapsed))))
        else:
            points.append((kind, int(rng.integers(1, counts[kind] + 1))))
    return points


def run_kills(tmp_path: Path, n_random: int, seed: int) -> dict:
    recipe = tiny_recipe(tmp_path)
    ref, counts, elapsed = reference(recipe, tmp_path / "reference")
    # 12 jobs: 2 renames each (a part and its sidecar, not fsynced); fsync: run.json, frames.parquet, manifest
    assert counts["write_table"] >= 1 and counts["replace"] >= 27 and counts["fsync"] == 3
    outcome = {"points": 0, "killed": 0, "during_final_write": 0, "with_temporaries": 0, "identical": 0}
    for i, (kind, k) in enumerate(kill_points(counts, elapsed, n_random, seed)):
        out = tmp_path / f"run{i}"
        state = kill_after(recipe, out, k) if kind == "time" else kill_at_event(recipe, out, kind, k)
        outcome["points"] += 1
        outcome["killed"] += state["killed"]
        outcome["during_final_write"] += bool(state.get("final"))
        outcome["with_temporaries"] += bool(state.get("temps"))
        finish(recipe, out)
        got = folder_digest(out)
        assert got == ref, f"kill point {kind} {k}: {sorted(set(got.items()) ^ set(ref.items()))[:4]}"
        assert not temporaries(out)
        outcome["identical"] += 1
    return outcome


def test_kill_9_at_random_points_then_rerun_gives_identical_bytes(tmp_path):
    outcome = run_kills(tmp_path, n_random=5, seed=8)
    assert outcome["identical"] == outcome["points"] == 10
    assert outcome["killed"] >= 8                    # the event points all kill; times may come late
    assert outcome["during_final_write"] >= 3         # frames.parquet / manifest.json temporaries on disk
    assert outcome["with_temporaries"] >= 4


@pytest.mark.slow
@pytest.mark.skipif(not os.environ.get("HARSIM_KILL_POINTS"),
                    reason="set HARSIM_KILL_POINTS=50 for the long kill -9 run (about 2 min)")
def test_kill_9_at_many_points(tmp_path):
    n = int(os.environ["HARSIM_KILL_POINTS"])
    outcome = run_kills(tmp_path, n_random=max(0, n - 5), seed=2026)
    print("kill -9 outcome:", outcome)
    assert outcome["identical"] == outcome["points"] == max(5, n)


def test_repeated_kills_of_the_same_folder(tmp_path):
    """Killed, resumed and killed again (at later and later steps), then finished."""
    recipe = tiny_recipe(tmp_path, per_activity=2)
    ref, counts, _ = reference(recipe, tmp_path / "reference")
    out = tmp_path / "out"
    for k in (3, 3, 4, 2):  # each resumed run has fewer steps left: kill at its k-th rename
        kill_at_event(recipe, out, "replace", k)
    finish(recipe, out)
    assert folder_digest(out) == ref


# --- damaged parts, temporaries ----------------------------------------------------------
def flip(path: Path, byte: int, bit: int = 0) -> None:
    data = bytearray(path.read_bytes())
    data[byte] ^= 1 << bit
    path.write_bytes(bytes(data))


def test_damaged_parts_are_detected_redone_and_reported(tmp_path, monkeypatch, capsys):
    smoke = load_recipe(SMOKE)
    markers = tmp_path / "markers"
    markers.mkdir()
    monkeypatch.setenv(gen_support.MARKER_ENV, str(markers))

    def run():
        return generate(smoke, out, gen_support.counting_synthesize, available=gen_support.AVAILABLE,
                        progress=False)

    out = tmp_path / "out"
    run()
    ref = folder_digest(out)
    parts = out / "parts"
    ids = json.loads((out / "manifest.json").read_text())["sequence_ids"]
    a, b, c, d, e = ids[:5]
    # a: bytes flipped in the middle, where the footer still reads (the case the issue found)
    size = (parts / f"{a}.arrow").stat().st_size
    flip(parts / f"{a}.arrow", size // 2, 3)
    assert D.read_part_info(parts / f"{a}.arrow")["id"] == a
    # b: its sidecar lost; c: truncated; d: another sequence's part under its name (sidecar made to match)
    D.checksum_path(parts / f"{b}.arrow").unlink()
    (parts / f"{c}.arrow").write_bytes((parts / f"{c}.arrow").read_bytes()[:size // 3])
    (parts / f"{d}.arrow").write_bytes((parts / f"{e}.arrow").read_bytes())
    digest = hashlib.sha256((parts / f"{e}.arrow").read_bytes()).hexdigest()
    D.checksum_path(parts / f"{d}.arrow").write_text(f"{digest}  {d}.arrow\n")
    # and what killed atomic writes leave behind, plus a damaged final file
    (out / ".frames.parquet.abc123.tmp").write_bytes(b"PAR1 half")
    (parts / f".{e}.arrow.x1y2.tmp").write_bytes(b"")
    flip(out / "frames.parquet", 100)
    capsys.readouterr()
    run()
    err = capsys.readouterr().err
    assert "removed 2 temporary files left by an interrupted run" in err
    assert "redid 3 damaged parts: " in err
    assert f"{a} (damaged: its sha256 " in err and f"{c} (damaged: " in err and f"{d} (holds '{e}'" in err
    assert f"redid 1 part without a checksum file (written by an older harsim): {b}\n" in err
    calls = sorted(p.name for p in markers.iterdir())
    assert len(calls) == len(ids) + 4 and {f"{x}.1" for x in (a, b, c, d)} <= set(calls)
    assert folder_digest(out) == ref  # every file as before the damage
    run()  # sound now: nothing redone, nothing said
    assert "redid" not in capsys.readouterr().err and len(list(markers.iterdir())) == len(ids) + 4


def test_finalize_refuses_a_part_that_does_not_match_its_checksum(tmp_path):
    smoke = load_recipe(SMOKE)
    seq = gen_support.synthesize(plan_jobs(smoke, gen_support.AVAILABLE)[0], smoke)
    seq.meta.update(id="w-1", subject="s01")
    path = D.write_part(seq, tmp_path)
    flip(path, path.stat().st_size // 2)
    with pytest.raises(D.DatasetError, match=r"w-1\.arrow: damaged: its sha256 .* does not match "
                                             r"w-1\.arrow\.sha256"):
        D.finalize(tmp_path, ["w-1"], {})
    assert not (tmp_path / "frames.parquet").exists() and not (tmp_path / "manifest.json").exists()
    with pytest.raises(D.DatasetError, match="never written"):
        D.finalize(tmp_path, [], {})


# --- bit flips in the final files ----------------------------------------------------------
@pytest.fixture(scope="module")
def smoke_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("flips") / "ds"
    generate(load_recipe(SMOKE), out, SYNTH, available=gen_support.AVAILABLE, progress=False)
    return out


def sample_positions(n_bytes: int, n: int, seed: int) -> list[tuple[int, int]]:
    rng = np.random.default_rng(seed)
    picks = [(0, 0), (n_bytes - 1, 7), (n_bytes - 5, 2)]  # first byte, last byte, the footer length
    picks += [(int(b), int(rng.integers(8))) for b in rng.integers(0, n_bytes, size=n - len(picks))]
    return picks


def test_a_flipped_bit_anywhere_in_frames_parquet_is_detected(smoke_dataset):
    path = smoke_dataset / "frames.parquet"
    original = path.read_bytes()
    assert len(D.read_dataset(smoke_dataset)) == 6
    try:
        for byte, bit in sample_positions(len(original), 48, seed=1):
            flip(path, byte, bit)
            with pytest.raises(D.DatasetError, match=r"frames\.parquet: damaged: its sha256"):
                D.read_dataset(smoke_dataset)
            path.write_bytes(original)
    finally:
        path.write_bytes(original)
    assert len(D.read_dataset(smoke_dataset)) == 6


def test_a_flipped_bit_in_manifest_json_is_detected(smoke_dataset):
    path = smoke_dataset / "manifest.json"
    original = path.read_bytes()
    try:
        for byte, bit in sample_positions(len(original), 200, seed=2):
            flip(path, byte, bit)
            with pytest.raises(D.DatasetError, match=r"manifest\.json: "):
                D.read_manifest(smoke_dataset)
            path.write_bytes(original)
    finally:
        path.write_bytes(original)


FUZZ_UNVERIFIED = r"""
import json, sys
from pathlib import Path
import numpy as np
from harsim.datasets import dataset as D
folder = Path(sys.argv[1]); path = folder / "frames.parquet"
original = path.read_bytes()
rng = np.random.default_rng(3)
out = {"read": 0, "clean_error": 0, "other": []}
for byte in rng.integers(0, len(original), size=int(sys.argv[2])):
    data = bytearray(original); data[int(byte)] ^= 1 << int(rng.integers(8)); path.write_bytes(bytes(data))
    try:
        D.read_dataset(folder, verify=False); out["read"] += 1
    except D.DatasetError as exc:
        ok = str(exc).startswith(str(path)) and "\n" not in str(exc)
        out["clean_error"] += ok
        if not ok: out["other"].append(str(exc)[:200])
    except Exception as exc:
        out["other"].append(f"{type(exc).__name__}: {exc}"[:200])
path.write_bytes(original)
print(json.dumps(out))
"""


def test_unverified_reads_of_damaged_files_give_errors_naming_the_file(smoke_dataset):
    """verify=False: a flipped bit gives data or a DatasetError naming frames.parquet (never a crash:
    run in a subprocess)."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(TESTS), env.get("PYTHONPATH", "")) if p)
    p = subprocess.run([sys.executable, "-c", FUZZ_UNVERIFIED, str(smoke_dataset), "60"], env=env,
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    out = json.loads(p.stdout.strip().splitlines()[-1])
    assert out["other"] == [] and out["read"] + out["clean_error"] == 60
    assert out["clean_error"] > 0
