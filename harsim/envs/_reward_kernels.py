"""Numba kernels of the reward table: `harsim.envs.env.ActivityStreamEnv.step`'s rules for one frame.

`reward_step` and `fall_missed` are the rules; the native vector env
(`harsim.envs.vector_env`), `episode_return` (one action sequence replayed,
`ActivityStreamEnv.replay`) and the policy-search training kernel
(`harsim.agents._policy_kernels`) all call them, so the table lives in one place
(the single env's ``step`` is tested equal to them).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from harsim.envs.actions import ALERT, WAIT

# the reward table's slots (harsim.envs.env.Rewards): correct, alert, false alarm, wrong, missed fall
CORRECT, ALERT_PAY, FALSE_ALARM, WRONG, MISSED_FALL = range(5)


@njit(cache=True, nogil=True)
def reward_step(a, right, seg, onset, t, answered, table, decay):  # pragma: no cover - compiled
    """The reward of action ``a`` at frame ``t`` whose right response is ``right`` (segment ``seg``,
    fall onset frame ``onset``); marks ``answered[seg]`` when it pays. ``decay``: per frame of delay."""
    if a == ALERT:
        if right == ALERT:
            if not answered[seg]:
                answered[seg] = True
                d = t - onset
                if d < 0:
                    d = 0
                return table[ALERT_PAY] * math.exp(-d * decay)
            return 0.0
        return table[FALSE_ALARM]
    if a != WAIT:
        if a == right:
            if not answered[seg]:
                answered[seg] = True
                return table[CORRECT]
            return 0.0
        return table[WRONG]
    return 0.0


@njit(cache=True, nogil=True)
def fall_missed(t, onset, seg, timeout, answered):  # pragma: no cover - compiled
    """True when frame ``t`` ends the episode: its fall (onset frame ``onset``) unanswered for over ``timeout``."""
    return onset >= 0 and t - onset > timeout and not answered[seg]


@njit(cache=True, nogil=True)
def episode_return(actions, resp, seg, onset, n_segments, timeout, table, decay):  # pragma: no cover - compiled
    """(return, frames stepped) of playing ``actions[t]`` at frames 0, 1, ... of one episode from its
    start, as `ActivityStreamEnv.step` pays it, until termination (a missed fall) or truncation."""
    answered = np.zeros(n_segments, np.bool_)
    T = resp.shape[0]
    total = 0.0
    t = 0
    while t < T - 1:
        total += reward_step(actions[t], resp[t], seg[t], onset[t], t, answered, table, decay)
        t += 1
        if fall_missed(t, onset[t], seg[t], timeout, answered):
            total += table[MISSED_FALL]
            break
    return total, t
