"""The robot's responses: the action space of the harsim environments and the right response per activity.

A module of its own so that the environments (`harsim.envs.env`), their wrappers
(`harsim.envs.wrappers`) and the agents (`harsim.agents.agents`) share one definition.
"""

from __future__ import annotations

import numpy as np

from harsim.envs.scenario import FALLING

__all__ = ["ACTIONS", "WAIT", "GREET", "FOLLOW", "ASSIST", "ALERT", "RESPONSES", "RESPONSE_ACTIONS", "response_for",
           "check_action"]

#: The robot's responses, in action order.
ACTIONS: tuple[str, ...] = ("wait", "greet", "follow", "assist", "alert")
WAIT, GREET, FOLLOW, ASSIST, ALERT = range(len(ACTIONS))

#: The right response per true activity; every other activity: "wait" (see the module docstring).
RESPONSES: dict[str, str] = {
    "waving with arm": "greet",
    "follow me": "follow",
    "sitting down": "assist",
    "standing up": "assist",
    "opening pill container": "assist",
    FALLING: "alert",
}

#: The non-wait actions, in the order of the v1 observation's ``last_action`` one-hot.
RESPONSE_ACTIONS: tuple[int, ...] = (GREET, FOLLOW, ASSIST, ALERT)


def response_for(activity: str) -> str:
    """The right response to ``activity`` (`RESPONSES`, else "wait")."""
    return RESPONSES.get(activity, "wait")


_NP_INTS = frozenset(np.dtype(c).type for c in "bhilqpBHILQP")   # numpy's integer scalar types


def check_action(action, n: int = len(ACTIONS)) -> int:
    """``action`` as an int in ``0..n-1``; anything else raises ValueError naming it.

    Accepted: a Python int, a numpy integer scalar, a 0-d integer array.
    Refused: bools (Python and numpy), floats (2.0 too), strings, arrays of
    another shape or dtype, out-of-range values.
    """
    if type(action) is int and 0 <= action < n:        # the common cases first: a few hundred ns
        return action
    if type(action) in _NP_INTS:
        a = int(action)
        if 0 <= a < n:
            return a
    value = action
    if isinstance(value, np.ndarray):
        if value.ndim != 0 or value.dtype.kind not in "iu":
            raise ValueError(f"action must be an integer in 0..{n - 1} ({', '.join(ACTIONS[:n])}), got an "
                             f"array of {value.dtype} with shape {value.shape}: {action!r}")
        value = value[()]
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"action must be an integer in 0..{n - 1} ({', '.join(ACTIONS[:n])}), got "
                         f"{action!r} of type {type(action).__name__}")
    a = int(value)
    if not 0 <= a < n:
        raise ValueError(f"action must be in 0..{n - 1} ({', '.join(ACTIONS[:n])}), got {action!r}")
    return a
