"""The policy-search agent: its rule, the replayed returns against the env, CEM training, files, commands."""

import json

import numpy as np
import pytest

from harsim.agents.agents import load_agent, main_evaluate_agent, main_train_agent, make_env
from harsim.envs.env import ACTIONS, ALERT, WAIT, V1Layout
from harsim.agents.policy import (PolicyAgent, PolicyParams, fit_policy, is_policy_file, policy_episodes,
                                  population_returns)

CLASSES = ["falling", "waving with arm", "still", "sitting down", "standing up"]
L = V1Layout(len(CLASSES))
GREET, ASSIST = ACTIONS.index("greet"), ACTIONS.index("assist")


def obs(shares=(0, 0, 0, 0, 0), *, since_s=0.0, unknown=False, fall=0, new=False):
    o = np.zeros(L.size, dtype=np.float32)
    o[L.shares] = shares
    o[L.new], o[L.unknown] = float(new), float(unknown)
    o[L.since] = min(since_s / 10.0, 1.0)
    o[L.suspected], o[L.confirmed] = float(fall == 1), float(fall == 2)
    o[L.since_action] = 1.0
    return o


WAVE = [0, 0.8, 0.2, 0, 0]
SIT = [0, 0, 0.1, 0.9, 0]
STAND = [0, 0, 0.1, 0, 0.9]


def run(agent, stream):
    agent.reset()
    return [agent.act(o) for o in stream]


def test_the_rule_holds_thresholds_repeats_and_alerts_once_per_fall():
    p = PolicyParams(threshold_greet=0.5, gap_greet_s=1.0, hold_s=0.19, repeat_on_change=1.0, gap_assist_s=10.0)
    agent = PolicyAgent(CLASSES, p)
    # a wave must last 0.19 s (6 frames at 30 Hz) before the greet; then none again for 1 s (30 frames)
    stream = [obs(WAVE, since_s=t / 30) for t in range(40)]
    acts = run(agent, stream)
    assert acts.index(GREET) == 6 and acts.count(GREET) == 2 and acts[6 + 31] == GREET
    assert run(agent, [obs([0, 0.4, 0.6, 0, 0], since_s=1)] * 5) == [WAIT] * 5   # "still" leads: wait
    assert run(agent, [obs([0, 0.45, 0.4, 0, 0.15], since_s=1)] * 5) == [WAIT] * 5   # under the threshold
    assert run(agent, [obs(WAVE, since_s=1, unknown=True)] * 5) == [WAIT] * 5
    # sitting down then standing up: both ask for assist; another class repeats it at once
    acts = run(agent, [obs(SIT, since_s=1)] * 3 + [obs(STAND, since_s=1)] * 3)
    assert acts == [ASSIST, WAIT, WAIT, ASSIST, WAIT, WAIT]
    no_change = PolicyAgent(CLASSES, PolicyParams(gap_assist_s=10.0))
    assert run(no_change, [obs(SIT, since_s=1)] * 3 + [obs(STAND, since_s=1)] * 3).count(ASSIST) == 1
    # falls: confirmed by default, once per fall, nothing else while it lasts
    acts = run(agent, [obs(WAVE, since_s=1, fall=1)] + [obs([1, 0, 0, 0, 0], fall=2)] * 4 + [obs(since_s=1)]
               + [obs([1, 0, 0, 0, 0], fall=2)] * 2)
    assert acts[1:5] == [ALERT, WAIT, WAIT, WAIT] and acts.count(ALERT) == 1   # returns within 10 s: same fall
    assert acts[0] == GREET                                             # a suspicion alone does not stop a greet
    suspicious = PolicyAgent(CLASSES, PolicyParams(alert_on_suspected=1.0))
    assert run(suspicious, [obs(fall=1), obs(fall=2)]) == [ALERT, WAIT]
    # the recognizer's own "falling": alert above falling_share only
    assert run(PolicyAgent(CLASSES), [obs([0.45, 0.3, 0.25, 0, 0], since_s=1)]) == [WAIT]
    assert run(PolicyAgent(CLASSES), [obs([0.6, 0.2, 0.2, 0, 0], since_s=1)]) == [ALERT]
    with pytest.raises(ValueError, match="AssistiveRobot-v1 observation"):
        agent.act(np.zeros(3, np.float32))


def test_params_are_checked_and_round_trip():
    p = PolicyParams(threshold_greet=0.3, hold_s=0.5)
    assert PolicyParams.from_array(p.array()) == p
    for bad in ({"threshold_greet": 1.5}, {"hold_s": float("nan")}, {"gap_follow_s": -1.0}, {"repeat_on_change": True}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            PolicyParams(**bad)
    with pytest.raises(ValueError, match="10 values"):
        PolicyParams.from_array(np.zeros(4))


def test_files_are_validated_and_kept_apart_from_tabular_ones(tmp_path):
    agent = PolicyAgent(CLASSES, PolicyParams(hold_s=0.4), training={"episodes": 3})
    path = agent.save(tmp_path / "p.npz")
    assert is_policy_file(path)
    back = PolicyAgent.load(path)
    assert back.params == agent.params and back.classes == CLASSES and back.training == {"episodes": 3}
    assert isinstance(load_agent("learned", path, CLASSES), PolicyAgent)
    with pytest.raises(ValueError, match="classes"):
        load_agent("learned", path, CLASSES[:3])
    good = dict(np.load(path))
    meta = json.loads(str(good["meta"]))

    def write(name, **changes):
        arrays = {**good, **changes}
        np.savez(tmp_path / name, **arrays)
        return tmp_path / name

    cases = [("out.npz", {"params": np.array([*agent.params.array()[:-1], 99.0])}, "hold_s"),
             ("nan.npz", {"params": np.full(10, np.nan)}, "params"),
             ("short.npz", {"params": np.zeros(3)}, "10 values"),
             ("ver.npz", {"format_version": np.array(7)}, "format 1"),
             ("kind.npz", {"meta": np.array(json.dumps({**meta, "agent": "tabular"}))}, "policy-search"),
             ("extra.npz", {"meta": np.array(json.dumps({**meta, "x": 1}))}, "unknown field"),
             ("cls.npz", {"meta": np.array(json.dumps({**meta, "classes": ["a", "a"]}))}, "distinct"),
             ("fps.npz", {"meta": np.array(json.dumps({**meta, "fps": -3}))}, "fps")]
    for name, change, message in cases:
        with pytest.raises(ValueError, match=message) as err:
            PolicyAgent.load(write(name, **change))
        assert name in str(err.value)
    (tmp_path / "junk.npz").write_bytes(b"nope")
    assert not is_policy_file(tmp_path / "junk.npz")
    with pytest.raises(ValueError, match="junk.npz"):
        load_agent("learned", tmp_path / "junk.npz", CLASSES)


@pytest.fixture(scope="module")
def setup():
    from harsim.envs.pool import scenario_pool

    from test_agents import small_model_path

    env = make_env(small_model_path(), duration_s=20.0)
    sims = scenario_pool([21, 22, 23], duration_s=20.0, workers=1, progress=False)
    yield env, sims
    env.close()


def test_observations_and_replayed_returns_equal_stepping_the_env(setup):
    env, sims = setup
    rng = np.random.default_rng(0)
    params = [PolicyParams(), PolicyParams(threshold_greet=0.0, threshold_assist=0.0, gap_greet_s=0.2,
                                           gap_assist_s=0.5, hold_s=0.1, alert_on_suspected=1.0, falling_share=0.3)]
    eps = policy_episodes(env, sims)
    R, frames = population_returns(np.stack([p.array() for p in params]), eps, env.classes)
    stepped = 0
    for k, sim in enumerate(sims):
        first, _ = env.reset(options={"simulated": sim})
        O = env.observations()
        np.testing.assert_array_equal(O[0], first)
        random = rng.integers(0, len(ACTIONS), size=len(O))
        random[rng.random(len(O)) < 0.9] = WAIT
        total, done, t = 0.0, False, 0
        while not done:                                     # random actions through step()
            o, r, term, trunc, _ = env.step(int(random[t]))
            t += 1
            total += r
            done = term or trunc
            lc = env.layout
            np.testing.assert_array_equal(np.delete(o, np.r_[lc.last_action, lc.since_action]),
                                          np.delete(O[t], np.r_[lc.last_action, lc.since_action]))
        env.reset(options={"simulated": sim})
        assert env.stream.replay(random) == (pytest.approx(total), t)
        for i, p in enumerate(params):                      # the agent online, its kernel offline
            agent = PolicyAgent(env.classes, p)
            o, _ = env.reset(options={"simulated": sim})
            acts, total, done = [], 0.0, False
            while not done:
                acts.append(agent.act(o))
                o, r, term, trunc, _ = env.step(acts[-1])
                total += r
                done = term or trunc
            offline = agent.actions(O)
            np.testing.assert_array_equal(offline[:len(acts)], acts)
            assert R[i, k] == pytest.approx(total, abs=1e-12)
            stepped += len(acts)
    assert frames == stepped
    with pytest.raises(ValueError, match="actions must be"):
        env.stream.replay(np.zeros(3, np.int64))


def test_cem_is_deterministic_and_improves_on_its_start(setup):
    env, sims = setup
    eps = policy_episodes(env, sims)
    start = PolicyParams(threshold_greet=0.6, threshold_follow=0.6, threshold_assist=0.6, falling_share=1.01)
    a, info = fit_policy(eps, env.classes, iterations=3, population=8, elite=2, seed=5, init=start, progress=False)
    b, _ = fit_policy(eps, env.classes, iterations=3, population=8, elite=2, seed=5, init=start, progress=False)
    assert a.params == b.params
    base = population_returns(start.array()[None], eps, env.classes)[0].mean()
    assert info["train_return"] >= base and info["frames"] > 0 and len(info["history"]) == 3
    assert info["history"][0]["best_return"] >= base
    with pytest.raises(ValueError, match="elite"):
        fit_policy(eps, env.classes, iterations=1, population=4, elite=5, progress=False)


def test_cli_trains_and_evaluates_a_policy_agent(tmp_path, capsys, monkeypatch):
    from test_agents import small_model_path

    rec = ["--recognizer", small_model_path()]
    monkeypatch.setenv("HARSIM_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "agent.npz"
    assert main_train_agent(["--algo", "cem", "--episodes", "2", "--iterations", "2", "--population", "4", "--elite", "2",
                             "--duration", "6", "--out", str(out), "--quiet", *rec]) == 0
    text = capsys.readouterr().out
    assert "cross-entropy" in text and "frames" in text and is_policy_file(out)
    js = tmp_path / "m.json"
    assert main_evaluate_agent(["--agent", "learned", "--model", str(out), "--episodes", "1", "--duration", "6",
                                "--json", str(js), "--quiet", *rec]) == 0
    assert json.loads(js.read_text())["agent"] == "learned"

