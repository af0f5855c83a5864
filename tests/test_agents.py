"""Agents on harsim/AssistiveRobot-v1: oracle, reactive rule, learned table, SB3; metrics and commands."""

import json

import numpy as np
import pytest

from harsim.agents.agents import (OracleAgent, ReactiveAgent, TabularAgent, evaluate_agent, main_evaluate_agent,
                                  main_train_agent, make_env, train)
from harsim.envs.env import ACTIONS, ALERT, RESPONSE_ACTIONS, WAIT, V1Layout, response_for
from harsim.envs.scenario import Scenario, Segment

CLASSES = ["falling", "waving with arm", "still"]
L = V1Layout(len(CLASSES))
GREET = ACTIONS.index("greet")

# a wave, a "follow me", then a fall (fall and lying still)
PLAN = Scenario((Segment("still", "still", 0, 40), Segment("waving with arm", "waving-with-arm", 40, 110),
                 Segment("follow me", "follow-me", 110, 170), Segment("falling", "falling", 170, 420)), seed=11)


def obs(shares=(0, 0, 0), *, new=False, unknown=False, fall=0, last=None, since_action=1.0):
    o = np.zeros(L.size, dtype=np.float32)
    o[L.shares] = shares
    o[L.new], o[L.unknown] = float(new), float(unknown)
    o[L.suspected], o[L.confirmed] = float(fall == 1), float(fall == 2)
    if last is not None:
        o[L.last_action.start + RESPONSE_ACTIONS.index(last)] = 1.0
    o[L.since_action] = since_action
    return o


def test_reactive_answers_a_new_answer_once_and_alerts_on_a_confirmed_fall():
    agent = ReactiveAgent(CLASSES, threshold=0.3, alert_threshold=0.5)
    assert agent.act(obs()) == WAIT                                     # no answer yet
    assert agent.act(obs([0.1, 0.8, 0.1], new=True)) == GREET
    assert agent.act(obs([0.1, 0.8, 0.1], last=GREET, since_action=0.01)) == WAIT    # same answer
    assert agent.act(obs([0.1, 0.8, 0.1], new=True, last=GREET, since_action=0.1)) == WAIT  # answered already
    assert agent.act(obs([0.2, 0.25, 0.55], new=True, unknown=True)) == WAIT          # unknown
    assert agent.act(obs([0.2, 0.28, 0.52], new=True)) == WAIT                        # "still": wait
    assert agent.act(obs([0.4, 0.3, 0.3], new=True)) == WAIT            # a weak "falling" of the recognizer
    assert agent.act(obs([0.4, 0.3, 0.3], fall=1)) == WAIT              # suspected only
    assert agent.act(obs([1, 0, 0], new=True, fall=2)) == ALERT         # confirmed: alert once
    assert agent.act(obs([1, 0, 0], fall=2, last=ALERT, since_action=0.01)) == WAIT
    assert agent.act(obs([0, 0, 1], new=True)) == WAIT                  # up again
    # the alarm returns 5 s after the alert (getting up through the low zone): the same fall
    assert agent.act(obs([1, 0, 0], new=True, fall=2, last=ALERT, since_action=0.5)) == WAIT
    assert agent.act(obs([0, 0, 1], new=True, last=ALERT, since_action=0.6)) == WAIT
    assert agent.act(obs([1, 0, 0], new=True, fall=2, last=ALERT, since_action=1.0)) == ALERT  # a new fall
    with pytest.raises(ValueError, match="threshold"):
        ReactiveAgent(CLASSES, threshold=1.5)
    with pytest.raises(ValueError, match="AssistiveRobot-v1 observation"):
        ReactiveAgent(CLASSES).act(np.zeros(5, np.float32))


def test_tabular_agent_starts_as_the_reactive_rule_and_round_trips(tmp_path):
    agent, rule = TabularAgent(CLASSES), ReactiveAgent(CLASSES)
    stream = [obs(), obs([0.1, 0.8, 0.1], new=True), obs([0.1, 0.8, 0.1], new=True, last=GREET, since_action=0.1),
              obs([0.2, 0.28, 0.52], new=True), obs([0.8, 0.1, 0.1], new=True),
              obs([1, 0, 0], new=True, fall=2, last=ALERT, since_action=0.02)]
    assert [agent.act(o) for o in stream] == [rule.act(o) for o in stream] == [WAIT, GREET, WAIT, WAIT, ALERT, WAIT]
    path = agent.save(tmp_path / "a.npz")
    back = TabularAgent.load(path)
    np.testing.assert_array_equal(back.Q, agent.Q)
    np.testing.assert_array_equal(back.N, agent.N)
    (tmp_path / "bad.npz").write_bytes(b"nope")
    with pytest.raises(ValueError, match="bad.npz"):
        TabularAgent.load(tmp_path / "bad.npz")
    np.savez(tmp_path / "v0.npz", format_version=np.array(1), Q=np.zeros(3))
    with pytest.raises(ValueError, match="v0 agent"):
        TabularAgent.load(tmp_path / "v0.npz")


def test_tabular_update_is_a_sample_average_with_the_prior_counted():
    agent = TabularAgent(CLASSES, alpha=0.01, gamma=0.5, prior=0.2, prior_count=3.0)
    s = agent.state(obs([0.1, 0.8, 0.1], new=True))
    q0 = agent.Q[s, GREET]                                             # the reactive choice: the prior
    assert q0 == pytest.approx(0.2) and agent.Q[s, WAIT] == 0.0
    agent.learn(s, GREET, 1.0, None)                                   # step 1 / (3 + 1)
    assert agent.Q[s, GREET] == pytest.approx(q0 + (1.0 - q0) / 4)
    s2 = agent.state(obs([0.2, 0.28, 0.52], new=True))
    agent.learn(s, WAIT, -0.5, s2)                                     # reward + gamma * max Q(s2)
    assert agent.Q[s, WAIT] == pytest.approx((-0.5 + 0.5 * agent.Q[s2].max()) / 4)
    # the greedy policy keeps the reactive action until another one was tried min_visits times
    agent.Q[s, ACTIONS.index("follow")] = 5.0
    assert agent.choose(s) == GREET
    agent.N[s, ACTIONS.index("follow")] += agent.min_visits
    assert agent.choose(s) == ACTIONS.index("follow")


def small_model_path():
    """The built-in key-pose recognizer's file (trained in seconds; the agents work with any
    recognizer, the default stream recognizer takes a minute to train on a fresh machine)."""
    from harsim.envs.keypose_model import TRAINING_SETTINGS, settings_key, default_model, model_dir

    default_model()
    return str(model_dir() / f"default-{settings_key(TRAINING_SETTINGS)}.npz")


@pytest.fixture(scope="module")
def env():
    e = make_env(small_model_path(), duration_s=20.0)
    yield e
    e.close()


def test_oracle_return_counts_the_segments_that_need_a_response(env):
    o = OracleAgent()
    m = evaluate_agent(env, o, 2, seed=500, progress=False)
    # the same seeds again, summing the segments whose response is not "wait" (an alert at the
    # start of a falling segment comes before the onset: it pays the full 1)
    expected = []
    for k in range(2):
        env.reset(seed=500 + k)
        segs = env.stream.simulated.sequence.meta["segments"]
        expected.append(sum(1 for s in segs if response_for(s["activity"]) != "wait"))
    assert m["returns"] == pytest.approx(expected)
    assert m["false_alarms"] == 0
    if m["falls"]:
        assert m["fall_detection_rate"] == 1.0
        assert m["fall_delay_median_s"] == 0.0
    assert all(v == 1.0 for v in m["correct_response_share"].values())
    with pytest.raises(ValueError, match="info"):
        OracleAgent().act(np.zeros(3))


class _AlertAt:
    """Alerts at given frames (for the metrics)."""

    name = "scripted"

    def __init__(self, frames):
        self.frames = set(frames)

    def reset(self):
        pass

    def act(self, obs, info):
        return ALERT if info["frame"] in self.frames else WAIT


def test_fall_detection_counts_from_the_start_of_the_falling_segment(env):
    from harsim.envs.pool import simulated_scenarios

    sims = simulated_scenarios([PLAN], workers=1, progress=False)
    onset = sims[0].sequence.meta["fall_onset_frame"]
    assert onset > 170                                                  # the physics onset is inside the segment
    early = evaluate_agent(env, _AlertAt([172]), 1, seed=7, sims=sims, progress=False)
    assert early["falls"] == 1 and early["fall_detection_rate"] == 1.0 and early["fall_delay_median_s"] == 0.0
    late = evaluate_agent(env, _AlertAt([20, 60, onset + 45]), 1, seed=7, sims=sims, progress=False)
    assert late["fall_detection_rate"] == 1.0 and late["fall_delay_median_s"] == pytest.approx(1.5)
    assert late["false_alarms"] == 2
    assert late["false_alarms_per_hour"] == pytest.approx(2 / (late["hours"]))
    missed = evaluate_agent(env, _AlertAt([]), 1, seed=7, sims=sims, progress=False)
    assert missed["fall_detection_rate"] == 0.0 and missed["falls"] == 1


def test_training_is_deterministic_and_learns_from_reward(env):
    from harsim.envs.pool import scenario_pool

    sims = scenario_pool([3, 4], duration_s=20.0, workers=1, progress=False)
    a, b = TabularAgent(env.classes, seed=0), TabularAgent(env.classes, seed=0)
    ra = train(env, a, 4, seed=3, sims=sims, progress=False)
    rb = train(env, b, 4, seed=3, sims=sims, progress=False)
    assert ra == rb and len(ra) == 4
    np.testing.assert_array_equal(a.Q, b.Q)
    assert (a.N > a.prior_count).any()                                  # some decisions were learned from
    c = TabularAgent(env.classes, seed=0)
    assert len(train(env, c, frames=300, seed=3, sims=sims, progress=False)) == 1   # a 599-frame episode, cut


def test_cli_train_then_evaluate(tmp_path, capsys, monkeypatch):
    rec = ["--recognizer", small_model_path()]   # from the shared cache, before the scenarios' cache moves
    monkeypatch.setenv("HARSIM_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "agent.npz"
    assert main_train_agent(["--algo", "tabular", "--episodes", "2", "--duration", "6", "--out", str(out), "--quiet",
                             *rec]) == 0
    assert "trained 2 episodes" in capsys.readouterr().out
    js = tmp_path / "m.json"
    assert main_evaluate_agent(["--agent", "learned", "--model", str(out), "--episodes", "2", "--duration", "6",
                                "--json", str(js), "--quiet", *rec]) == 0
    m = json.loads(js.read_text())
    assert m["seed"] == 2_000_000 and m["episodes"] == 2 and "fall_detection_rate" in m   # the test split
    assert "mean return" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main_train_agent(["--episodes", "2", "--seed", "2000000", "--out", str(out), "--quiet"])  # test seeds
    assert "training" in capsys.readouterr().err
    assert main_evaluate_agent(["--agent", "sb3", "--episodes", "1", "--duration", "6", "--quiet", *rec]) == 2
    assert "--model" in capsys.readouterr().err


def test_train_agent_keeps_the_old_model_spelling_for_the_recognizer(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("HARSIM_CACHE", str(tmp_path / "cache"))
    missing = tmp_path / "no-such-recognizer.npz"
    assert main_train_agent(["--episodes", "1", "--duration", "5", "--model", str(missing),
                             "--out", str(tmp_path / "a.npz"), "--quiet"]) == 2
    assert "no-such-recognizer" in capsys.readouterr().err


def test_sb3_agent_trains_for_a_frame_budget_and_loads(tmp_path, env):
    pytest.importorskip("stable_baselines3")
    from harsim.envs.pool import scenario_pool
    from harsim.agents.sb3 import load_sb3, train_sb3

    sims = scenario_pool([3], duration_s=20.0, workers=1, progress=False)
    path, frames = train_sb3("ppo", 700, sims=sims, recognizer=small_model_path(), out=tmp_path / "ppo", seed=0,
                             duration_s=20.0, n_envs=1, max_wait_s=0.5,
                             progress=False, hyper={"n_steps": 64, "batch_size": 32, "n_epochs": 1})
    assert path.suffix == ".zip" and path.is_file() and 700 <= frames < 700 + 600
    meta = json.loads(path.with_name(path.name + ".json").read_text())
    assert meta["algo"] == "ppo" and meta["frames"] == frames and meta["decision_points"]
    assert meta["max_wait_s"] == 0.5
    agent = load_sb3(path)
    assert agent.classes == [str(c) for c in env.classes] and agent.max_wait_s == 0.5
    m = evaluate_agent(env, agent, 1, seed=9, progress=False)
    assert np.isfinite(m["mean_return"])
    with pytest.raises(ValueError, match="hyper: learning_rat is not a keyword argument of PPO"):
        train_sb3("ppo", 10, sims=sims, recognizer=small_model_path(), out=tmp_path / "bad", duration_s=20.0,
                  n_envs=1, progress=False, hyper={"learning_rat": 1e-4})
    assert not (tmp_path / "bad.zip").exists()
    path.with_name(path.name + ".json").write_text(json.dumps({**meta, "max_wait_s": -1}))
    with pytest.raises(ValueError, match="max_wait_s"):
        load_sb3(path)
    path.with_name(path.name + ".json").write_text("{}")
    with pytest.raises(ValueError, match="description"):
        load_sb3(path)


class _CountingModel:
    """A stand-in SB3 policy: answers ``greet`` and counts its calls."""

    def __init__(self):
        self.calls = 0

    def predict(self, obs, deterministic=True):
        self.calls += 1
        return GREET, None


def test_sb3_agent_decides_where_its_decision_point_wrapper_does(env):
    """Without stable-baselines3: the agent's decision frames equal `DecisionPoints`' (max_wait_s too)."""
    from harsim.agents.sb3 import SB3Agent
    from harsim.envs.wrappers import DecisionPoints

    for wait in (None, 0.3):
        wrapped = DecisionPoints(env, max_wait_s=wait)
        _, info = wrapped.reset(seed=41)
        points, frame = [0], 0
        done = False
        while not done:
            _, _, term, trunc, info = wrapped.step(WAIT)
            frame += info["frames"]
            points.append(frame)
            done = term or trunc
        o, _ = env.reset(seed=41)
        agent = SB3Agent(_CountingModel(), env.classes, max_wait_s=wait)
        agent.reset()
        decided, t, done = [], 0, False
        while not done:
            if agent.act(o) == GREET:
                decided.append(t)
            o, _, term, trunc, _ = env.step(WAIT)
            t += 1
            done = term or trunc
        assert decided == points[:len(decided)] and len(decided) >= len(points) - 1
        if wait is not None:
            assert max(np.diff(decided)) <= 9                          # 0.3 s at 30 Hz


def test_checkpoint_selection_keeps_the_best_scored_policy():
    """CheckpointSelector scores every N frames and at the end, and puts back the best weights."""
    pytest.importorskip("stable_baselines3")
    from harsim.agents.sb3 import CheckpointSelector

    class Policy:
        def __init__(self):
            self.w = 0
        def state_dict(self):
            return {"w": self.w}
        def load_state_dict(self, state):
            self.w = state["w"]

    class Model:
        policy = Policy()

    class Budget:
        frames = 0

    budget, model = Budget(), Model()
    scores = {1: 0.5, 2: 2.0, 3: 1.0, 4: -1.0}    # weights -> score; the weights 2 fall between two checks
    cb = CheckpointSelector(budget, 100, lambda m: scores[m.policy.w])
    cb.model = model
    for frames, w in ((50, 1), (100, 1), (160, 2), (210, 3), (330, 4), (350, 4)):
        budget.frames, model.policy.w = frames, w
        assert cb._on_step()
    cb._on_training_end()
    assert [f for f, _ in cb.history] == [100, 210, 330, 350]   # every 100 frames, then the end
    assert cb.best == 1.0 and cb.best_frames == 210 and model.policy.w == 3
    with pytest.raises(ValueError, match="every_frames"):
        CheckpointSelector(budget, 0, lambda m: 0.0)


def test_checkpoint_selection_is_refused_where_it_does_not_apply(tmp_path, capsys):
    from harsim.agents.agents import main_train_agent

    with pytest.raises(SystemExit):
        main_train_agent(["--algo", "cem", "--select-episodes", "3", "--out", str(tmp_path / "a.npz")])
    assert "applies to --algo ppo and dqn" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main_train_agent(["--algo", "dqn", "--select-episodes", "3", "--select-seed", "2000000",
                          "--out", str(tmp_path / "a.zip")])
    assert "validation" in capsys.readouterr().err
    for hyper, said in (('{"gamma": 0.9}', "--hyper applies to --algo ppo and dqn"), ("{gamma", "--hyper is not JSON"),
                        ('[1, 2]', "--hyper must be a JSON object")):
        algo = "cem" if "applies" in said else "dqn"
        with pytest.raises(SystemExit):
            main_train_agent(["--algo", algo, "--hyper", hyper, "--out", str(tmp_path / "a.zip")])
        assert said in capsys.readouterr().err


def test_margin_action_holds_back_unsure_responses_but_never_an_alert():
    from harsim.agents.sb3 import check_margin, margin_action, select_margin

    assert margin_action([0.0, 0.05, 0.0, 0.0, 0.0], 0.1) == WAIT          # greet by 0.05 < 0.1
    assert margin_action([0.0, 0.05, 0.0, 0.0, 0.0], 0.01) == GREET
    assert margin_action([0.0, 0.05, 0.1, 0.0, 0.0], 0.0) == ACTIONS.index("follow")
    assert margin_action([0.0, 0.0, 0.0, 0.3, 0.0], 0.3) == WAIT           # by exactly the margin: wait
    assert margin_action([0.0, 0.0, 0.0, 0.0, 0.01], 0.5) == ALERT         # alert: the plain argmax
    assert margin_action([0.2, 0.1, 0.0, 0.0, 0.1], 0.0) == WAIT
    for bad in (True, float("nan"), -0.1, 1.5, "0.2", None):
        with pytest.raises(ValueError, match="margin must be a number in"):
            check_margin(bad)
    best, tried = select_margin(None, lambda model, m: -abs(m - 0.2), grid=(0.0, 0.1, 0.2, 0.3))
    assert best == 0.2 and [m for m, _ in tried] == [0.0, 0.1, 0.2, 0.3]
    assert select_margin(None, lambda model, m: 1.0, grid=(0.3, 0.0, 0.1))[0] == 0.0   # a tie: the smallest


class _QModel:
    """A stand-in DQN: fixed Q-values through ``policy.obs_to_tensor`` and ``q_net``, as SB3's DQN has."""

    def __init__(self, q):
        import torch

        self.q = torch.tensor([q], dtype=torch.float32)
        self.policy = self
        self.predicted = 0

    def obs_to_tensor(self, obs):
        return obs, False

    def q_net(self, t):
        return self.q

    def predict(self, obs, deterministic=True):
        self.predicted += 1
        return int(self.q.argmax()), None


def test_sb3_dqn_agent_acts_by_the_margin_on_its_q_values():
    pytest.importorskip("torch")
    from harsim.agents.sb3 import SB3Agent

    o = obs([0.1, 0.8, 0.1], new=True)
    model = _QModel([0.0, 0.08, 0.0, 0.0, -1.0])
    assert SB3Agent(model, CLASSES, algo="dqn").act(o) == GREET and model.predicted == 1   # margin 0: SB3's predict
    assert SB3Agent(model, CLASSES, algo="dqn", margin=0.1).act(o) == WAIT and model.predicted == 1
    assert SB3Agent(model, CLASSES, algo="dqn", margin=0.05).act(o) == GREET
    with pytest.raises(ValueError, match="margin applies to dqn"):
        SB3Agent(model, CLASSES, algo="ppo", margin=0.1)


def test_sb3_dqn_chooses_its_margin_on_a_score_and_records_it(tmp_path, env):
    pytest.importorskip("stable_baselines3")
    from harsim.envs.pool import scenario_pool
    from harsim.agents.sb3 import MARGIN_GRID, load_sb3, train_sb3

    sims = scenario_pool([3], duration_s=20.0, workers=1, progress=False)
    seen = []

    def score(model, margin):
        seen.append(margin)
        return -abs(margin - 0.15)

    path, _ = train_sb3("dqn", 400, sims=sims, recognizer=small_model_path(), out=tmp_path / "dqn", seed=0,
                        duration_s=20.0, max_wait_s=0.5, progress=False, margin_score=score,
                        hyper={"learning_starts": 50, "buffer_size": 1000})
    meta = json.loads(path.with_name(path.name + ".json").read_text())
    assert seen == list(MARGIN_GRID) and meta["margin"] == 0.15
    assert [m for m, _ in meta["margin_selection"]] == list(MARGIN_GRID)
    agent = load_sb3(path, notice=False)
    assert agent.margin == 0.15 and agent.algo == "dqn"
    assert np.isfinite(evaluate_agent(env, agent, 1, seed=9, progress=False)["mean_return"])
    js = tmp_path / "eval.json"
    assert main_evaluate_agent(["--agent", "sb3", "--model", str(path), "--recognizer", small_model_path(),
                                "--episodes", "1", "--duration", "6", "--margin", "0.05", "--json", str(js),
                                "--quiet"]) == 0
    assert json.loads(js.read_text())["margin"] == 0.05           # the override, reported
    with pytest.raises(ValueError, match="a response margin applies to dqn"):
        train_sb3("ppo", 10, sims=sims, recognizer=small_model_path(), out=tmp_path / "p", duration_s=20.0,
                  n_envs=1, progress=False, margin=0.1)
    for bad in (-1, "x", 2.0):
        path.with_name(path.name + ".json").write_text(json.dumps({**meta, "margin": bad}))
        with pytest.raises(ValueError, match="margin must be a number"):
            load_sb3(path, notice=False)
    del meta["margin"]                               # a file written before the margin: the plain argmax
    path.with_name(path.name + ".json").write_text(json.dumps(meta))
    assert load_sb3(path, notice=False).margin == 0.0


def test_margin_options_are_checked_before_any_work(tmp_path, capsys):
    out = str(tmp_path / "a.zip")
    for argv, msg in ((["--algo", "ppo", "--margin", "0.1"], "--margin applies to --algo dqn"),
                      (["--algo", "dqn", "--margin", "2"], "--margin must be a number in"),
                      (["--algo", "dqn", "--margin-episodes", "-1"], "--margin-episodes must be >= 0"),
                      (["--algo", "dqn", "--select-seed", "2000000"], "margin choice")):
        with pytest.raises(SystemExit):
            main_train_agent([*argv, "--steps", "100", "--out", out, "--quiet"])
        assert msg in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main_evaluate_agent(["--agent", "reactive", "--margin", "0.1", "--episodes", "1", "--quiet"])
    assert "--margin applies to --agent sb3" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())
