"""The Gymnasium environments: API conformance, reset options, the reward table, episode ends, vector forms."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode

from harsim.envs.env import ACTIONS, RESPONSES, ActivityStreamEnv, AssistiveRobotEnv, Rewards
from harsim.envs.registry import ACTIVITY_STREAM_ID, ASSISTIVE_ROBOT_ID, MAX_EPISODE_STEPS, register_envs
from harsim.envs.scenario import Scenario, Segment
from harsim.envs.simulation import simulate

register_envs()
WAIT, GREET, FOLLOW, ASSIST, ALERT = (ACTIONS.index(a) for a in ("wait", "greet", "follow", "assist", "alert"))
IDS = (ACTIVITY_STREAM_ID, ASSISTIVE_ROBOT_ID)

# still 1.5 s, a wave, a "follow me", then a fall (9 s: fall and lying still)
PLAN = Scenario((Segment("still", "still", 0, 45), Segment("waving with arm", "waving-with-arm", 45, 120),
                 Segment("follow me", "follow-me", 120, 180), Segment("falling", "falling", 180, 450)),
                seed=3)
CALM = Scenario((Segment("still", "still", 0, 40), Segment("drinking water", "drinking-water", 40, 90)), seed=4)


@pytest.fixture(scope="module")
def env():
    e = ActivityStreamEnv()
    yield e
    e.close()


def play(env, scenario, actions: dict[int, int] | None = None, default: int = WAIT):
    """Reset on ``scenario`` and step to the end; ``actions`` maps frame -> action. Returns the steps."""
    actions = actions or {}
    _, info = env.reset(options={"scenario": scenario})
    out = []
    while True:
        t = info["frame"]
        _, reward, terminated, truncated, info = env.step(actions.get(t, default))
        out.append((t, reward, terminated, truncated, info))
        if terminated or truncated:
            return out


def onset_frame(env) -> int:
    return env.simulated.sequence.meta["fall_onset_frame"]


# --------------------------------------------------------------------------- API
@pytest.mark.filterwarnings("ignore:.*out of date.*:DeprecationWarning")   # gymnasium: v1 is registered
@pytest.mark.filterwarnings("error")
@pytest.mark.parametrize("env_id", IDS)
def test_check_env_passes_without_warnings(env_id):
    env = gym.make(env_id, duration_s=8.0)
    check_env(env.unwrapped)
    env.reset(seed=0)                                   # and through gym.make's passive checker
    env.step(env.action_space.sample())
    env.close()


def test_registration_and_spaces():
    register_envs()                                                           # idempotent
    for env_id in IDS:
        assert gym.spec(env_id).max_episode_steps == MAX_EPISODE_STEPS
    env = gym.make(ACTIVITY_STREAM_ID, duration_s=4.0)
    obs, info = env.reset(seed=0)
    assert obs["joints"].dtype == np.float32 and obs["joints"].shape == (15, 3)
    assert obs["confidence"].dtype == np.float32 and obs in env.observation_space
    assert env.action_space == gym.spaces.Discrete(5) and len(ACTIONS) == 5
    assert set(info) >= {"activity", "segment", "frame", "time_s", "fall_onset_s", "response"}
    robot = gym.make(ASSISTIVE_ROBOT_ID, duration_s=4.0)
    obs, info = robot.reset(seed=0)
    n = len(robot.unwrapped.classes)
    assert obs.shape == (n + 2,) and obs.dtype == np.float32 and obs in robot.observation_space
    assert "event" in info and "recognized" in info


# --------------------------------------------------------------------------- reset options
def test_reset_options_pick_scenario_noise_and_duration(env):
    obs, info = env.reset(options={"scenario": CALM, "noise": 0.0})
    exact = simulate(CALM, noise=0.0).sequence.positions[0]
    np.testing.assert_allclose(obs["joints"], exact, atol=1e-6)
    assert info["activity"] == "still" and env.scenario is CALM
    env.reset(options={"scenario": 42, "duration_s": 5.0})
    assert env.scenario.seed == 42 and env.scenario.n_frames == 150
    with pytest.raises(ValueError, match="unknown options"):
        env.reset(options={"speed": 2})


def test_same_seed_same_episode():
    a, b = ActivityStreamEnv(duration_s=6.0), ActivityStreamEnv(duration_s=6.0)
    acts = np.random.default_rng(0).integers(0, 5, 60)
    runs = []
    for e in (a, b):
        obs, _ = e.reset(seed=123)
        steps = [obs["joints"]] + [e.step(int(x))[:2] for x in acts]
        runs.append(steps)
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    for (o1, r1), (o2, r2) in zip(runs[0][1:], runs[1][1:]):
        np.testing.assert_array_equal(o1["joints"], o2["joints"])
        assert r1 == r2
    a.reset(seed=124)
    assert a.scenario != b.scenario


# --------------------------------------------------------------------------- rewards and episode ends
def test_responses_table_covers_the_issue():
    assert RESPONSES["waving with arm"] == "greet" and RESPONSES["follow me"] == "follow"
    assert RESPONSES["falling"] == "alert" and RESPONSES["standing up"] == "assist"


def test_right_response_pays_once_per_segment_wrong_costs(env):
    steps = play(env, PLAN, {50: GREET, 51: GREET, 10: GREET, 130: FOLLOW, 131: GREET, 20: ALERT}, WAIT)
    r = {t: reward for t, reward, *_ in steps}
    assert r[50] == 1.0 and r[51] == 0.0                 # greet a wave, once
    assert r[10] == pytest.approx(Rewards().wrong)       # greeting a person standing still
    assert r[130] == 1.0 and r[131] == pytest.approx(Rewards().wrong)
    assert r[20] == pytest.approx(Rewards().false_alarm)  # alert without a fall
    assert all(v == 0.0 for t, v in r.items() if t not in (10, 20, 50, 51, 130, 131) and t < 300)


def test_alert_reward_decays_with_the_delay_after_the_fall(env):
    env.reset(options={"scenario": PLAN})
    f0 = onset_frame(env)
    rewards = []
    for delay_s in (0.0, 1.0, 2.0, 4.0):
        t = f0 + int(delay_s * 30)
        steps = play(env, PLAN, {t: ALERT})
        rewards.append(next(r for k, r, *_ in steps if k == t))
        assert steps[-1][3] and not steps[-1][2], "answered: the episode runs to its end"
    assert rewards[0] == pytest.approx(1.0)
    assert rewards[2] == pytest.approx(math.exp(-1.0), rel=1e-6)   # tau = 2 s
    assert all(a > b > 0 for a, b in zip(rewards, rewards[1:]))


def test_unanswered_fall_terminates(env):
    steps = play(env, PLAN)
    t, reward, terminated, truncated, info = steps[-1]
    f0 = onset_frame(env)
    assert terminated and not truncated
    assert info["frame"] - f0 == 5 * 30 + 1 and info["activity"] == "falling"
    assert reward == pytest.approx(Rewards().missed_fall)


def test_truncated_at_the_end_of_the_scenario(env):
    steps = play(env, CALM)
    assert len(steps) == CALM.n_frames - 1
    assert steps[-1][3] and not any(s[2] for s in steps)
    assert steps[-1][4]["frame"] == CALM.n_frames - 1


# --------------------------------------------------------------------------- recognizer view
def test_precomputed_recognizer_equals_pushing_each_frame():
    kw = {"duration_s": 10.0}
    fast, slow = AssistiveRobotEnv(precompute=True, **kw), AssistiveRobotEnv(precompute=False, **kw)
    o1, i1 = fast.reset(seed=5)
    o2, i2 = slow.reset(seed=5)
    np.testing.assert_array_equal(o1, o2)
    events = 0
    for _ in range(299):
        a, b = fast.step(WAIT), slow.step(WAIT)
        np.testing.assert_array_equal(a[0], b[0])
        assert a[4]["recognized"] == b[4]["recognized"]
        events += a[4]["new_event"]
        if a[2] or a[3]:
            break
    assert events > 0
    obs = a[0]
    n = len(fast.classes)
    assert obs[-1] <= fast.observation_space.high[-1] and obs[n] in (0.0, 1.0)


# --------------------------------------------------------------------------- vector forms and rendering
@pytest.mark.parametrize("mode", ["sync", "async"])
def test_make_vec_steps(mode):
    vk = {"autoreset_mode": AutoresetMode.NEXT_STEP}
    if mode == "async":
        vk["context"] = "spawn"          # numba's OpenMP layer forbids fork() once a kernel ran
    venv = gym.make_vec(ACTIVITY_STREAM_ID, num_envs=2, vectorization_mode=mode, vector_kwargs=vk,
                        duration_s=3.0)
    try:
        assert venv.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
        obs, info = venv.reset(seed=0)
        assert obs["joints"].shape == (2, 15, 3) and obs["joints"].dtype == np.float32
        done = np.zeros(2, dtype=bool)
        for _ in range(95):                                        # past the end: autoreset
            obs, reward, terminated, truncated, info = venv.step(np.array([WAIT, ALERT]))
            done |= terminated | truncated
        assert done.all() and reward.shape == (2,)
        assert obs in venv.observation_space
    finally:
        venv.close()


@pytest.mark.parametrize("env_id", IDS)
def test_rgb_array_frame(env_id):
    env = gym.make(env_id, render_mode="rgb_array", duration_s=3.0, render_width=320, render_height=240)
    env.reset(seed=1)
    env.step(WAIT)
    frame = env.render()
    env.close()
    assert frame.shape == (240, 320, 3) and frame.dtype == np.uint8
    assert frame.std() > 5                                          # something was drawn


# --------------------------------------------------------------------------- AssistiveRobot-v1
V1_ID = "harsim/AssistiveRobot-v1"


def small_model():
    """The built-in key-pose recognizer (trained in seconds; v1 works with any model, the stream
    recognizer that v1 uses by default takes a minute to train on a fresh machine)."""
    from harsim.envs.keypose_model import default_model

    return default_model()


def small_model_for(env_id: str) -> dict:
    """``model=small_model()`` for v1 (its default, the stream recognizer, trains for minutes on a
    fresh machine: 640 simulated scenarios), nothing for the other ids."""
    return {"model": small_model()} if env_id == V1_ID else {}


@pytest.fixture(scope="module")
def v1():
    from harsim.envs.env import AssistiveRobotV1Env

    e = AssistiveRobotV1Env(model=small_model(), duration_s=15.0)
    yield e
    e.close()


@pytest.mark.filterwarnings("error")
def test_v1_check_env_passes_without_warnings():
    env = gym.make(V1_ID, model=small_model(), duration_s=8.0)
    assert gym.spec(V1_ID).max_episode_steps == MAX_EPISODE_STEPS
    check_env(env.unwrapped)
    obs, info = env.reset(seed=0)
    assert obs in env.observation_space and obs.dtype == np.float32
    env.step(env.action_space.sample())
    env.close()


def test_v1_observation_follows_the_track_and_the_last_action(v1):
    from harsim.envs.env import RESPONSE_ACTIONS, V1Layout
    from recognizer.stream import StreamRecognizer

    L = v1.layout
    assert L == V1Layout(len(v1.classes)) and v1.observation_space.shape == (L.size,)
    assert len(v1.obs_names) == L.size and v1.obs_names[L.new] == "new"
    obs, info = v1.reset(options={"scenario": PLAN})
    # the precomputed answers are the recognizer's frame-by-frame answers
    rec = StreamRecognizer(v1.model, fall_detector=v1.fall_detector)
    base = v1.stream
    answers = [rec.push(base.joints[t], base.confidence[t], t / base.fps) for t in range(base.joints.shape[0])]
    assert obs[L.since_action] == 1.0 and not obs[L.last_action].any()
    seen_new = 0
    for t in range(1, 200):                          # the step that returns frame t acts on frame t - 1
        a = GREET if t - 1 == 50 else WAIT
        obs, reward, terminated, truncated, info = v1.step(a)
        ans = answers[t]
        np.testing.assert_array_equal(obs[L.shares], ans.shares)
        assert obs[L.new] == float(ans.new) and info["new_event"] == ans.new
        assert obs[L.unknown] == float(ans.label < 0) and info["recognized"] == ans.activity
        assert obs[L.since] == pytest.approx(min(ans.since / v1.max_time_s, 1.0), abs=1e-6)
        assert obs[L.confirmed] == float(ans.fall == 2) and obs[L.suspected] == float(ans.fall == 1)
        assert info["fall_state"] == ans.fall
        seen_new += ans.new
        if t > 50:                                   # greeted at frame 50: one-hot and time since it
            assert obs[L.last_action][RESPONSE_ACTIONS.index(GREET)] == 1.0 and obs[L.last_action].sum() == 1
            assert obs[L.since_action] == pytest.approx(min((t - 50) / (30 * v1.max_time_s), 1.0), abs=1e-6)
        else:
            assert obs[L.since_action] == 1.0
    assert seen_new > 0
    assert obs in v1.observation_space


def test_v1_rewards_and_fall_onset_info_are_the_streams(v1):
    _, info = v1.reset(options={"scenario": PLAN})
    onset = v1.stream.simulated.sequence.meta["fall_onset_frame"]
    rewards, infos = [], []
    for t in range(onset + 10):
        a = GREET if t == 50 else (ALERT if t == onset + 3 else WAIT)
        _, r, terminated, truncated, info = v1.step(a)
        rewards.append(r)
        infos.append(info)
    assert rewards[50] == 1.0 and rewards[onset + 3] == pytest.approx(math.exp(-3 / 60))
    assert sum(1 for r in rewards if r != 0) == 2
    falling = [i for i in infos if i["activity"] == "falling"]
    assert falling and all(i["segment_fall_onset_s"] == pytest.approx(onset / 30) for i in falling)
    assert all(i["segment_fall_onset_s"] == -1.0 for i in infos if i["activity"] != "falling")


def test_v1_seeds_pools_and_errors():
    from harsim.envs.env import AssistiveRobotV1Env
    from harsim.envs.pool import simulated_scenarios

    env = AssistiveRobotV1Env(model=small_model(), duration_s=5.0, split="validation")
    env.reset(seed=2_000_003)
    assert env.stream.scenario.seed == 2_000_003                     # episode seed = scenario seed
    env.reset(seed=5_000_000)                                        # outside the splits: drawn from the split
    assert 1_000_000 <= env.stream.scenario.seed < 2_000_000
    sims = simulated_scenarios([CALM], workers=1, progress=False)
    pooled = AssistiveRobotV1Env(model=small_model(), scenarios=sims)
    obs, info = pooled.reset(seed=1)
    assert pooled.stream.scenario == CALM and obs in pooled.observation_space
    obs2, _ = pooled.reset(options={"simulated": sims[0]})
    np.testing.assert_array_equal(obs, obs2)
    with pytest.raises(ValueError, match="split"):
        AssistiveRobotV1Env(model=small_model(), split="holdout")
    with pytest.raises(ValueError, match="n_scenarios"):
        AssistiveRobotV1Env(model=small_model(), n_scenarios=3)
    with pytest.raises(ValueError, match="do not apply"):
        pooled.reset(options={"simulated": sims[0], "duration_s": 3.0})


def test_decision_points_sum_rewards_and_count_frames(v1):
    from harsim.envs.wrappers import DecisionPoints

    env = DecisionPoints(v1)
    obs, info = env.reset(options={"scenario": PLAN})
    assert info["frames"] == 0
    # the same episode frame by frame, to know where the answers change
    v1.reset(options={"scenario": PLAN})
    per_frame, points, prev_fall = [], [], 0
    while True:
        _, r, te, tr, i = v1.step(WAIT)
        per_frame.append(r)
        if i["new_event"] or i["fall_state"] != prev_fall:
            points.append(len(per_frame))
        prev_fall = i["fall_state"]
        if te or tr:
            break
    env.reset(options={"scenario": PLAN})
    total_frames, total_reward, ends = 0, 0.0, []
    while True:
        _, r, te, tr, i = env.step(WAIT)
        total_frames += i["frames"]
        total_reward += r
        ends.append(total_frames)
        assert i["frames_total"] == total_frames and i["frames"] >= 1
        if te or tr:
            break
    assert total_frames == len(per_frame) and total_reward == pytest.approx(sum(per_frame))
    assert ends[:-1] == [p for p in points if p < len(per_frame)][:len(ends) - 1]


# --------------------------------------------------------------------------- issue 8: inputs
BAD_ACTIONS = [True, False, np.bool_(True), 2.7, 2.0, np.float64(1.0), "3", b"1", None, [1], (1,),
               np.array([1]), np.array([[0]]), np.array(1.0), np.array(True), np.array("1"), 5, -1, np.int64(9),
               np.uint8(200), 2 ** 70]
GOOD_ACTIONS = [0, 4, np.int64(3), np.int32(2), np.uint8(1), np.array(2), np.array(4, np.uint16)]


@pytest.mark.parametrize("env_id", IDS + ("harsim/AssistiveRobot-v1",))
@pytest.mark.filterwarnings("ignore:.*out of date.*:DeprecationWarning")
def test_only_integer_actions_in_the_space_are_accepted(env_id):
    env = gym.make(env_id, duration_s=2.0, **small_model_for(env_id))
    env.reset(seed=0, options={"scenario": 7})
    base = env.unwrapped
    base = getattr(base, "stream", base)         # v0 / v1: the frame counter is the stream's
    frame = base.frame
    for action in BAD_ACTIONS:
        with pytest.raises(ValueError, match="action") as info:
            env.step(action)
        message = str(info.value)
        assert "\n" not in message and (repr(action)[:20] in message or "array" in message), message
        assert base.frame == frame, f"{action!r} moved the episode"
    for action in GOOD_ACTIONS:
        env.step(action)
    assert base.frame == frame + len(GOOD_ACTIONS)
    env.close()


BAD_OPTIONS = [
    ({"speed": 2}, "unknown options 'speed'"),
    ({"duration_s": float("nan")}, "duration_s"),
    ({"duration_s": float("inf")}, "duration_s"),
    ({"duration_s": -3.0}, "duration_s"),
    ({"duration_s": 0.0}, "duration_s"),
    ({"duration_s": 0.04}, "at least 2 frames"),      # one frame: no step possible
    ({"duration_s": 1e7}, "at most 3600"),
    ({"duration_s": "5"}, "duration_s"),
    ({"duration_s": True}, "duration_s"),
    ({"noise": float("nan")}, "noise"),
    ({"noise": -0.5}, "noise"),
    ({"noise": "1"}, "noise"),
    ({"noise": 1e9}, "noise"),
    ({"scenario": -1}, "scenario"),
    ({"scenario": 2.5}, "scenario"),
    ({"scenario": True}, "scenario"),
    ({"scenario": "7"}, "scenario"),
    ({"scenario": Scenario((Segment("still", "still", 0, 1),), seed=0)}, "scenario"),
]


@pytest.mark.parametrize("env_id", IDS + ("harsim/AssistiveRobot-v1",))
@pytest.mark.filterwarnings("ignore:.*out of date.*:DeprecationWarning")
def test_bad_reset_options_are_refused_naming_the_option(env_id):
    env = gym.make(env_id, duration_s=2.0, **small_model_for(env_id))
    env.reset(seed=0)          # gymnasium's passive checker needs its first reset to succeed
    for options, words in BAD_OPTIONS:
        with pytest.raises(ValueError, match="options|duration_s|noise|scenario") as info:
            env.reset(seed=0, options=options)
        assert words in str(info.value) and "\n" not in str(info.value), (options, str(info.value))
    # the shortest episode that can step: 2 frames (0.05 s at 30 Hz)
    env.reset(seed=0, options={"scenario": 3, "duration_s": 0.05})
    _, _, terminated, truncated, _ = env.step(0)
    assert terminated or truncated
    env.close()


def test_v1_simulated_option_must_be_a_simulated_scenario():
    env = gym.make("harsim/AssistiveRobot-v1", duration_s=2.0, model=small_model())
    with pytest.raises(ValueError, match="simulated"):
        env.reset(options={"simulated": "scenario.npz"})
    env.close()


def test_constructor_duration_and_noise_are_checked():
    for kw, word in (({"duration_s": float("nan")}, "duration_s"), ({"duration_s": 0.01}, "duration_s"),
                     ({"noise": -1.0}, "noise")):
        with pytest.raises(ValueError, match=word):
            ActivityStreamEnv(**kw)
