"""recognizer.warmup / harsim.studies.warmup: kernels compiled ahead, on several processes.

The check that matters: after ``harsim warmup`` into an empty numba cache, the first
calls of the real paths (generate, train, the stream recognizer, an env) compile no
kernel of ours, so the probes make numba compile the argument types the real calls use.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from recognizer import warmup as rw
from harsim.studies import warmup as hw

ROOT = Path(__file__).resolve().parents[1]


def _ok():
    return None


def _pid_probe():
    Path(os.environ["WARMUP_TEST_DIR"], f"{os.getpid()}.pid").write_text("x")


def _boom():
    raise ValueError("no such kernel")


def test_warm_runs_groups_in_order_here_with_one_worker():
    times = rw.warm([(_ok, _ok), (_ok,)], workers=1, progress=False)
    assert set(times) == {f"{__name__}._ok", "total"} and times["total"] >= 0.0


def test_warm_uses_other_processes(tmp_path, monkeypatch):
    monkeypatch.setenv("WARMUP_TEST_DIR", str(tmp_path))
    rw.warm([(_pid_probe,), (_pid_probe,)], workers=2, progress=False)
    pids = {int(p.stem) for p in tmp_path.glob("*.pid")}
    assert len(pids) >= 1 and os.getpid() not in pids


def test_a_failing_probe_is_named(tmp_path, monkeypatch):
    monkeypatch.setenv("WARMUP_TEST_DIR", str(tmp_path))
    with pytest.raises(rw.WarmupError, match=r"_boom failed: ValueError: no such kernel"):
        rw.warm([(_pid_probe,), (_boom,)], workers=2, progress=False)
    assert list(tmp_path.glob("*.pid"))            # the other group ran to its end
    with pytest.raises(rw.WarmupError, match="_boom"):
        rw.warm([(_boom,)], workers=1, progress=False)


def test_bad_arguments():
    with pytest.raises(TypeError, match="callable"):
        rw.warm([("harsim.studies.warmup:probe_fall",)], workers=1, progress=False)
    with pytest.raises(ValueError, match="workers"):
        rw.warm([(_ok,)], workers=0, progress=False)


@rw.compiles("pkg-recognizer/fake.fit-*.nbi")
def _marked():
    return None


def test_missing_groups_reads_the_cache_entries(tmp_path):
    groups = [(_marked,), (_ok,)]
    assert rw.missing_groups(groups, tmp_path) == [(_marked,), (_ok,)]     # _ok names no entry: always missing
    (tmp_path / "pkg-recognizer").mkdir()
    (tmp_path / "pkg-recognizer" / "fake.fit-12.py311.nbi").write_bytes(b"")
    assert rw.missing_groups(groups, tmp_path) == [(_ok,)]


def test_warm_if_cold_leaves_a_warm_cache_alone(tmp_path, monkeypatch, capsys):
    (tmp_path / "pkg-recognizer").mkdir()
    (tmp_path / "pkg-recognizer" / "fake.fit-12.py311.nbi").write_bytes(b"")
    monkeypatch.setattr(rw, "numba_cache_folder", lambda: str(tmp_path))
    assert rw.warm_if_cold("harsim demo", [(_marked,)], workers=2) is None
    monkeypatch.setattr(rw, "numba_cache_folder", lambda: None)        # NUMBA_DISABLE_JIT, another layout
    assert rw.warm_if_cold("harsim demo", [(_boom,)], workers=2) is None
    assert capsys.readouterr().err == ""


def test_warm_if_cold_announces_and_warms(monkeypatch, capsys):
    monkeypatch.setattr(rw, "numba_cache_folder", lambda: "/somewhere/numba")
    monkeypatch.setattr(rw, "cold_numba_cache", lambda: "/somewhere/numba")
    monkeypatch.delenv(rw.NO_WARMUP_ENV, raising=False)
    assert rw.warm_if_cold("harsim demo", [(_ok,), (_ok,)], workers=2) >= 0.0
    err = capsys.readouterr().err
    assert "first run" in err and "2 processes" in err and "/somewhere/numba" in err and "compiled in" in err
    # some kernels cached already (another command ran first): the missing ones are compiled, said so
    monkeypatch.setattr(rw, "cold_numba_cache", lambda: None)
    assert rw.warm_if_cold("harsim demo", [(_ok,)], workers=2) >= 0.0
    assert "not in the cache yet (once) into /somewhere/numba" in capsys.readouterr().err
    # a failing warm-up is a warning: the command goes on and compiles on first use
    assert rw.warm_if_cold("harsim demo", [(_ok,), (_boom,)], workers=2) is None
    assert "warning: the warm-up failed" in capsys.readouterr().err


def test_warm_if_cold_can_be_turned_off(monkeypatch, capsys):
    monkeypatch.setattr(rw, "numba_cache_folder", lambda: "/somewhere/numba")
    monkeypatch.setattr(rw, "cold_numba_cache", lambda: "/somewhere/numba")
    monkeypatch.setattr(rw, "first_compile_notice", lambda prog: f"{prog}: first run (notice)")
    monkeypatch.setenv(rw.NO_WARMUP_ENV, "1")
    assert rw.warm_if_cold("harsim demo", [(_boom,), (_boom,)], workers=2) is None
    assert "first run (notice)" in capsys.readouterr().err
    monkeypatch.setenv(rw.NO_WARMUP_ENV, "0")      # 0 means on
    monkeypatch.setattr(rw, "warm", lambda groups, workers, progress=True: {"total": 1.0})
    assert rw.warm_if_cold("harsim demo", [(_ok,), (_ok,)], workers=2) == 1.0
    assert rw.warm_if_cold("harsim demo", [(_ok,), (_ok,)], workers=1) is None   # one core: nothing to gain


def test_every_command_that_warms_exists():
    from harsim.cli import COMMANDS

    assert set(hw.FOR_COMMAND) <= set(COMMANDS) and "warmup" in COMMANDS
    assert set(hw.FOR_COMMAND) >= {"generate", "demo", "stream-eval", "train-agent"}
    for groups in (hw.GROUPS, hw.TRAINING, hw.GENERATION, rw.PROBES):
        assert all(callable(p) for g in groups for p in g)


def test_cli_warmup_rejects_bad_workers(capsys):
    assert hw.main_warmup(["--workers", "0"]) == 2
    assert "--workers must be >= 1" in capsys.readouterr().err


_FIRST_CALLS = textwrap.dedent("""
    import json, sys, tempfile
    from pathlib import Path
    import recognizer
    from numba.core import event
    compiled, others = [], []
    class Seen(event.Listener):
        def on_start(self, ev):
            d = ev.data["dispatcher"]
            name = f"{d.py_func.__module__}.{d.py_func.__qualname__}"
            (compiled if name.startswith(("harsim", "recognizer")) else others).append(name)
        def on_end(self, ev):
            pass
    event.register("numba:compile", Seen())
    import gymnasium as gym
    import numba
    import numpy as np
    import harsim
    def fresh(x):
        return x + 1
    numba.njit(fresh)(1)        # the listener sees a compile (the check below is not vacuous)
    from harsim.cli import main
    from recognizer.falls import FallDetector
    from recognizer.forest import DEForestClassifier
    from recognizer.model import ActivityModel
    from recognizer.selection import SelectionConfig, causal_config
    from recognizer.stream import StreamRecognizer
    from harsim.datasets.dataset import read_dataset
    out = Path(tempfile.mkdtemp()) / "smoke"
    assert main(["generate", "smoke", "--out", str(out), "--workers", "1", "--no-progress"]) == 0
    seqs = read_dataset(out)
    model = ActivityModel(causal_config(SelectionConfig(approach=2)), DEForestClassifier(n_estimators=5)).fit(seqs)
    pos = np.concatenate([s.positions for s in seqs[:6]])
    conf = np.concatenate([s.confidence for s in seqs[:6]])
    StreamRecognizer(model, fall_detector=FallDetector()).run(pos, conf)
    env = gym.make("harsim/AssistiveRobot-v1", model=model)
    env.reset(seed=5)
    for _ in range(40):
        env.step(env.action_space.sample())
    assert "__main__.fresh" in others, others
    print("COMPILED " + json.dumps(sorted(set(compiled))))
""")


@pytest.mark.slow
def test_after_a_warmup_the_first_calls_compile_nothing(tmp_path):
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "numba"), HARSIM_NO_WARMUP="1")
    done = subprocess.run([sys.executable, "-m", "harsim", "warmup", "--workers", "2", "--quiet"], env=env,
                          capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert done.returncode == 0, done.stderr[-3000:]
    assert list((tmp_path / "numba").glob("pkg-harsim*/*.nbi")), "the warm-up wrote no kernel into the cache"
    assert rw.missing_groups(hw.GROUPS, tmp_path / "numba") == []    # every probe's cache entries are named right
    script = tmp_path / "first_calls.py"
    script.write_text(_FIRST_CALLS)
    done = subprocess.run([sys.executable, str(script)], env=env, capture_output=True, text=True, timeout=600,
                          cwd=ROOT)
    assert done.returncode == 0, done.stderr[-3000:]
    line = [ln for ln in done.stdout.splitlines() if ln.startswith("COMPILED ")][-1]
    assert json.loads(line[len("COMPILED "):]) == []
