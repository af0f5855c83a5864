"""Registration of the harsim Gymnasium environments.

``harsim/__init__.py`` calls `register_envs` on import, so that
``gymnasium.make("harsim/ActivityStream-v0")`` works after ``import harsim``
(or with the module prefix: ``gymnasium.make("harsim:harsim/ActivityStream-v0")``).
Registering twice is harmless.

``gymnasium.make_vec(id, n)`` with the default ``vectorization_mode=None``
uses the spec's ``vector_entry_point`` (Gymnasium 1.x picks it whenever it
is set): the native batched envs of `harsim.envs.vector_env` for ActivityStream-v0
and AssistiveRobot-v0; ``"sync"`` / ``"async"`` still give Gymnasium's
wrappers of single envs.

``max_episode_steps`` is 1800: the default 60 s scenario at 30 Hz (whose
1799 steps end by truncation first). For longer scenarios pass
``max_episode_steps=None`` (or a larger number) to `gymnasium.make`.
"""

from __future__ import annotations

import gymnasium as gym

__all__ = ["register_envs", "ACTIVITY_STREAM_ID", "ASSISTIVE_ROBOT_ID", "MAX_EPISODE_STEPS", "VECTOR_ENTRY_POINTS"]

ACTIVITY_STREAM_ID = "harsim/ActivityStream-v0"
ASSISTIVE_ROBOT_ID = "harsim/AssistiveRobot-v0"
MAX_EPISODE_STEPS = 1800
#: Native batched vector envs (`harsim.envs.vector_env`): what ``gymnasium.make_vec(id, n)`` gives by default.
VECTOR_ENTRY_POINTS = {
    ACTIVITY_STREAM_ID: "harsim.envs.vector_env:ActivityStreamVectorEnv",
    ASSISTIVE_ROBOT_ID: "harsim.envs.vector_env:AssistiveRobotVectorEnv",
}


def register_envs() -> None:
    """Register ``harsim/ActivityStream-v0`` and ``harsim/AssistiveRobot-v0`` (idempotent)."""
    specs = {
        ACTIVITY_STREAM_ID: "harsim.envs.env:ActivityStreamEnv",
        ASSISTIVE_ROBOT_ID: "harsim.envs.env:AssistiveRobotEnv",
        "harsim/AssistiveRobot-v1": "harsim.envs.env:AssistiveRobotV1Env",
    }
    for env_id, entry_point in specs.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=entry_point, max_episode_steps=MAX_EPISODE_STEPS,
                         vector_entry_point=VECTOR_ENTRY_POINTS.get(env_id))
