"""Numba kernels of the policy-search agent (`harsim.agents.agents.PolicyAgent`).

`policy_step` is one frame of the parametric policy (the parameter slots
below, documented on `harsim.agents.agents.PolicyParams`); the agent's online
``act``, `policy_run` and the training kernel `population_returns` call the
same function. Small free functions with explicit loops, ``cache=True``, no
threads (env worker processes may fork).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from harsim.envs._reward_kernels import episode_return
from harsim.envs.actions import ALERT, WAIT

# policy parameter slots (harsim.agents.agents.PolicyParams, in this order)
P_THRESHOLD = 0        # 3: minimum winning share to greet, follow, assist
P_GAP = 3              # 3: seconds before the same response is given again (greet, follow, assist)
P_CHANGE = 6           # >= 0.5: a response may be repeated at once when another class asks for it
P_SUSPECTED = 7        # >= 0.5: alert on a suspected fall (else on a confirmed one)
P_FALL_SHARE = 8       # minimum share of the recognizer's own ``falling`` answer to alert on it
P_HOLD = 9             # seconds the current answer must have lasted before a response
N_PARAMS = 10

# policy state slots
S_FRAME = 0            # frames seen since reset
S_LAST = 1             # 4: frame of the last greet, follow, assist, alert
S_CLASS = 5            # 3: class that asked for the last greet, follow, assist
S_ALERTED = 8          # 1 while the current fall has been alerted on
STATE_SIZE = 9
NEVER = -(1 << 40)


@njit(cache=True, nogil=True)
def policy_reset(state):  # pragma: no cover - compiled
    state[S_FRAME] = 0
    for k in range(4):
        state[S_LAST + k] = NEVER
    for k in range(3):
        state[S_CLASS + k] = -1
    state[S_ALERTED] = 0


@njit(cache=True, nogil=True)
def policy_step(state, lead, share, unknown, since_s, fall, response, params, fps,
                alert_gap):  # pragma: no cover - compiled
    """One frame of the policy: the action for the current answer (class ``lead`` with ``share``,
    -1 before any; ``unknown``; ``since_s`` seconds old) and fall state ``fall`` (0 / 1 / 2).

    ``response[c]`` is class c's right response; ``alert_gap`` (frames): no second alert within it.
    """
    t = state[S_FRAME]
    state[S_FRAME] = t + 1
    alert_state = 1 if params[P_SUSPECTED] >= 0.5 else 2
    if fall >= alert_state:                          # a fall: alert once, then wait while it lasts
        if state[S_ALERTED] == 0:
            state[S_ALERTED] = 1
            if t - state[S_LAST + 3] > alert_gap:
                state[S_LAST + 3] = t
                return ALERT
        return WAIT
    if fall == 0:
        state[S_ALERTED] = 0
    if lead < 0 or unknown:
        return WAIT
    r = response[lead]
    if r == WAIT:
        return WAIT
    if r == ALERT:                                  # the recognizer itself names a fall
        if share >= params[P_FALL_SHARE] and t - state[S_LAST + 3] > alert_gap:
            state[S_LAST + 3] = t
            return ALERT
        return WAIT
    k = r - 1
    if share < params[P_THRESHOLD + k] or since_s < params[P_HOLD]:
        return WAIT
    if t - state[S_LAST + k] > params[P_GAP + k] * fps or (params[P_CHANGE] >= 0.5 and state[S_CLASS + k] != lead):
        state[S_LAST + k] = t
        state[S_CLASS + k] = lead
        return r
    return WAIT


@njit(cache=True, nogil=True)
def policy_run(lead, share, unknown, since_s, fall, response, params, fps, alert_gap):  # pragma: no cover
    """`policy_step` over every frame of one episode from a reset: the actions."""
    state = np.empty(STATE_SIZE, np.int64)
    policy_reset(state)
    T = lead.shape[0]
    out = np.zeros(T, np.int64)
    for t in range(T):
        out[t] = policy_step(state, lead[t], share[t], unknown[t], since_s[t], fall[t], response, params, fps,
                             alert_gap)
    return out


@njit(cache=True, nogil=True)
def population_returns(params, starts, lead, share, unknown, since_s, fall, resp, seg, onset, n_segments,
                       response, timeout, table, decay, fps, alert_gap):  # pragma: no cover - compiled
    """Every candidate (row of ``params``) played on every episode (frames ``starts[e]:starts[e+1]``
    of the concatenated per-frame arrays): (returns (P, E), frames stepped in all)."""
    P = params.shape[0]
    E = starts.shape[0] - 1
    out = np.zeros((P, E))
    stepped = 0
    for p in range(P):
        for e in range(E):
            a0, a1 = starts[e], starts[e + 1]
            actions = policy_run(lead[a0:a1], share[a0:a1], unknown[a0:a1], since_s[a0:a1], fall[a0:a1], response,
                                 params[p], fps, alert_gap)
            total, t = episode_return(actions, resp[a0:a1], seg[a0:a1], onset[a0:a1], n_segments[e], timeout[e],
                                      table, decay[e])
            out[p, e] = total
            stepped += t
    return out, stepped
