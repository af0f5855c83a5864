"""Native vector envs (harsim.envs.vector_env): the default of make_vec, equal to N single envs, autoreset modes,
and the async (fork) vector env after kernels ran in the parent."""

from __future__ import annotations

import numpy as np
import pytest
import gymnasium as gym
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode, SyncVectorEnv

import harsim  # noqa: F401 - registers the envs, selects the fork-safe numba layer
from harsim.envs.registry import ACTIVITY_STREAM_ID, ASSISTIVE_ROBOT_ID
from harsim.envs.scenario import Transitions
from harsim.envs.vector_env import ActivityStreamVectorEnv, AssistiveRobotVectorEnv, pool_cache

IDS = (ACTIVITY_STREAM_ID, ASSISTIVE_ROBOT_ID)
# gym.make of a v0 id warns that v1 exists: not what these tests look at
pytestmark = pytest.mark.filterwarnings("ignore:.*out of date.*:DeprecationWarning")
N = 3
DURATION_S = 9.0
SEEDS = 4
# short segments and a fall in every scenario: a stream that never alerts ends by termination
TRANSITIONS = Transitions(fall_probability=1.0, walk_in_probability=0.0, segment_s=(1.0, 2.0))


@pytest.fixture(scope="module")
def cache():
    """Four 9 s scenarios (seeds 0-3, training split) ending in a fall, simulated once (then on disk)."""
    return pool_cache(range(SEEDS), duration_s=DURATION_S, transitions=TRANSITIONS, workers=1)


def kwargs(cache):
    return {"duration_s": DURATION_S, "n_scenarios": SEEDS, "cache": cache, "transitions": TRANSITIONS}


def assert_same(a, b, where=""):
    """Equal structure, dtypes and values (object arrays element by element)."""
    if isinstance(a, tuple):
        assert isinstance(b, tuple) and len(a) == len(b), where
        for k, (x, y) in enumerate(zip(a, b)):
            assert_same(x, y, f"{where}[{k}]")
    elif isinstance(a, dict):
        assert isinstance(b, dict) and set(a) == set(b), (where, sorted(set(a) ^ set(b)))
        for k in a:
            assert_same(a[k], b[k], f"{where}/{k}")
    elif isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray) and a.shape == b.shape and a.dtype == b.dtype, \
            (where, a.shape, b.shape, a.dtype, b.dtype)
        if a.dtype == object:
            for x, y in zip(a, b):
                assert_same(x, y, f"{where}[]")
        else:
            assert np.array_equal(a, b), (where, a, b)
    else:
        assert a == b, (where, a, b)


def actions_for(rng, n):
    """Mostly wait, a few of each response: right, wrong and false-alarm rewards all occur; stream 0
    never alerts, so its falls go unanswered and its episodes terminate."""
    a = rng.choice(5, n, p=[0.8, 0.05, 0.05, 0.05, 0.05])
    a[0] = min(a[0], 3)
    return a


@pytest.mark.parametrize("env_id, cls", [(ACTIVITY_STREAM_ID, ActivityStreamVectorEnv),
                                         (ASSISTIVE_ROBOT_ID, AssistiveRobotVectorEnv)])
def test_make_vec_default_mode_is_the_native_env(env_id, cls, cache):
    venv = gym.make_vec(env_id, 2, **kwargs(cache))
    assert type(venv) is cls
    assert venv.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    assert venv.spec.id == env_id and venv.spec.kwargs["vectorization_mode"] == "vector_entry_point"
    assert venv.single_observation_space == gym.make(env_id, **kwargs(cache)).observation_space
    obs, info = venv.reset(seed=0)
    assert venv.observation_space.contains(obs)
    venv.close()


@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
@pytest.mark.parametrize("env_id", IDS)
def test_equal_to_single_envs_stepped_alike(env_id, mode, cache):
    """Obs, rewards, terminations, truncations and infos equal SyncVectorEnv over gym.make'd single envs."""
    native = gym.make_vec(env_id, N, autoreset_mode=mode, **kwargs(cache))
    sync = gym.make_vec(env_id, N, vectorization_mode="sync", vector_kwargs={"autoreset_mode": mode},
                        **kwargs(cache))
    assert isinstance(sync, SyncVectorEnv)
    rng = np.random.default_rng(1)
    assert_same(native.reset(seed=11), sync.reset(seed=11), "reset")
    ended = rewarded = terminated = 0
    for k in range(600):                      # a 9 s episode is at most 269 steps: autoresets in every stream
        a = actions_for(rng, N)
        got, want = native.step(a), sync.step(a)
        for x, y, name in zip(got, want, ("obs", "reward", "terminated", "truncated", "info")):
            assert_same(x, y, f"step {k} {name}")
        ended += int(np.sum(got[2] | got[3]))
        terminated += int(np.sum(got[2]))
        rewarded += int(np.sum(got[1] > 0))
    assert ended >= 2 * N and rewarded > 0 and terminated > 0    # the comparison covered what matters
    assert_same(native.reset(seed=[5, 6, 7]), sync.reset(seed=[5, 6, 7]), "reset with a seed list")
    native.close()
    sync.close()


def test_time_limit_and_seeded_determinism(cache):
    kw = {**kwargs(cache), "max_episode_steps": 50}
    a = gym.make_vec(ACTIVITY_STREAM_ID, 2, **kw)
    b = gym.make_vec(ACTIVITY_STREAM_ID, 2, **kw)
    a.reset(seed=3)
    b.reset(seed=3)
    rng = np.random.default_rng(0)
    for k in range(120):
        act = np.zeros(2, np.int64) if k % 7 else actions_for(rng, 2)
        ra, rb = a.step(act), b.step(act)
        assert_same(ra, rb, f"step {k}")
        # TimeLimit as gym.make's: the 50th step truncates, before the scenario's end
        assert not np.any(ra[4]["frame"] > 50)
        assert np.array_equal(ra[3], ra[4]["frame"] == 50)
    a.close()
    b.close()


def test_disabled_autoreset_needs_a_reset_mask(cache):
    mode = AutoresetMode.DISABLED
    native = gym.make_vec(ACTIVITY_STREAM_ID, 2, autoreset_mode=mode, **kwargs(cache))
    sync = gym.make_vec(ACTIVITY_STREAM_ID, 2, vectorization_mode="sync", vector_kwargs={"autoreset_mode": mode},
                        **kwargs(cache))
    assert_same(native.reset(seed=0), sync.reset(seed=0))
    done = np.zeros(2, bool)
    steps = 0
    while not done.any():
        a = np.zeros(2, np.int64)
        got, want = native.step(a), sync.step(a)
        assert_same(got, want, f"step {steps}")
        done = got[2] | got[3]
        steps += 1
    with pytest.raises(RuntimeError, match="reset_mask"):
        native.step(np.zeros(2, np.int64))
    assert_same(native.reset(options={"reset_mask": done}), sync.reset(options={"reset_mask": done.copy()}))
    for k in range(5):
        a = np.full(2, 4, np.int64)
        assert_same(native.step(a), sync.step(a), f"after the masked reset, step {k}")
    native.close()
    sync.close()


def test_bad_calls_are_named(cache):
    venv = gym.make_vec(ACTIVITY_STREAM_ID, 2, **kwargs(cache))
    with pytest.raises(RuntimeError, match="before reset"):
        venv.step(np.zeros(2, np.int64))
    venv.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        venv.step(np.zeros(3, np.int64))
    with pytest.raises(ValueError, match="0..4"):
        venv.step(np.array([0, 7]))
    with pytest.raises(ValueError, match="unknown options"):
        venv.reset(options={"sceanrio": 1})
    with pytest.raises(ValueError, match="autoreset_mode"):
        gym.make_vec(ACTIVITY_STREAM_ID, 2, autoreset_mode="sometimes", **kwargs(cache))
    venv.close()


def test_pool_cache_serves_the_pool_without_simulating(cache):
    venv = gym.make_vec(ACTIVITY_STREAM_ID, 4, **kwargs(cache))
    hits, misses = cache.hits, cache.misses
    venv.reset(seed=0)
    assert cache.misses == misses and cache.hits > hits
    venv.close()


def test_async_fork_after_kernels_in_the_parent(cache):
    """make_vec(id, 2, "async") with no extra argument after check_env, a simulation and a forest fit here."""
    import multiprocessing

    from harsim.envs.scenario import draw_scenario
    from harsim.envs.simulation import simulate
    from recognizer.forest import DEForestClassifier
    from recognizer.threads import running_layer

    if multiprocessing.get_start_method(allow_none=False) != "fork":
        pytest.skip("the platform's default start method is not fork: nothing fork-specific to check")
    env = gym.make(ACTIVITY_STREAM_ID, duration_s=DURATION_S)
    check_env(env.unwrapped)
    env.close()
    simulate(draw_scenario(7, duration_s=2.0))                   # occlusion kernel (threads)
    rng = np.random.default_rng(0)
    X = rng.normal(size=(120, 6))
    DEForestClassifier(n_estimators=4, random_state=0, n_jobs=2).fit(X, (X[:, 0] > 0).astype(int))
    assert running_layer() in (None, "workqueue", "tbb")      # never GNU OpenMP, which forbids fork
    venv = gym.make_vec(ACTIVITY_STREAM_ID, 2, vectorization_mode="async")
    try:
        assert [p._popen.method for p in venv.processes] == ["fork", "fork"]
        venv.reset(seed=0)                                       # children simulate: kernels run in them
        for _ in range(3):
            _, reward, terminated, truncated, info = venv.step(np.array([0, 4]))
        assert all(p.is_alive() for p in venv.processes)
        assert reward.shape == (2,) and list(info["frame"]) == [3, 3]
    finally:
        venv.close()


@pytest.mark.parametrize("actions", [np.array([True, False]), np.array([1.0, 2.0]), np.array([2.7, 0]),
                                     np.array(["1", "2"]), [True, 0], [1, 2.0], np.array([[0, 1]]),
                                     np.array(1), np.array([0, -1]), np.array([0, 5]), np.array([0, 2 ** 40])])
def test_bad_actions_are_refused_naming_them(cache, actions):
    venv = gym.make_vec(ACTIVITY_STREAM_ID, 2, **kwargs(cache))
    venv.reset(seed=0)
    with pytest.raises(ValueError, match="actions") as info:
        venv.step(actions)
    assert "\n" not in str(info.value)
    obs, *_ = venv.step([0, np.int64(1)])        # a list of ints is fine; nothing moved before
    assert obs["joints"].shape[0] == 2
    venv.close()


@pytest.mark.parametrize("options, word", [({"duration_s": float("nan")}, "duration_s"),
                                           ({"duration_s": 0.03}, "duration_s"), ({"noise": -1}, "noise"),
                                           ({"scenario": 1.5}, "scenario")])
def test_bad_reset_options_are_refused_naming_them(cache, options, word):
    venv = gym.make_vec(ACTIVITY_STREAM_ID, 2, **kwargs(cache))
    with pytest.raises(ValueError, match=word):
        venv.reset(options=options)
    venv.close()
