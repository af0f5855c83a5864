"""Fit the fall detector's thresholds on simulated TRAINING people; measure them on VALIDATION people.

``python -m harsim.studies.fall_fit --json out/fall-fit.json``

Streams (all from `harsim.envs.pool.scenario_pool`, cached on disk):

* fall streams: ``draw_scenario(seed, duration_s=fall_stream_s,
  transitions=Transitions(fall_probability=1.0))`` for ``n`` consecutive
  seeds of the split (some daily activities, then one fall of a type drawn
  from the library's fall clips);
* fall-free streams: ``fall_probability=0.0`` with the look-alikes
  (`harsim.envs.scenario.LOOK_ALIKES`, or jumping and sitting down where it does
  not exist) weighted up x``LOOK_ALIKE_WEIGHT`` (`fall_free_transitions`); ``stream_s`` long, seeds from
  ``FALL_FREE_OFFSET`` into the split (other people than the fall streams);
  a plan without any look-alike is skipped.

Scoring (`score`): a fall is detected when a confirmed alarm (state 2) is on
at some frame of its window: from the first frame of its ``falling`` segment
to the end of that segment (and of a directly following ``getting up``
segment). Delay: that first frame minus the physics onset
(``fall_onset_frame``), clipped at 0. False alarms: confirmed-alarm onsets on
the fall-free streams, merged within 5 s (`recognizer.falls.alarm_onsets`),
per hour; alarms of fall streams outside the fall window are counted beside
(``episode_false_alarms``).

Training falls are the fall streams plus ``--train-episodes`` balanced 60 s
episodes drawn as `harsim stream-eval` draws them (`fall_episodes`, seeds from
``EPISODE_OFFSET`` into the split), so that every fall type weighs as in the
benchmark; validation reports both kinds apart (``validation``,
``validation_episodes``).

Fitting (`fit`): a grid over the decision thresholds (``GRID``; the
estimation settings, smoothing to calibration, stay at their defaults). A
candidate is *feasible* when, on the training streams, its recall is at least
``min_recall`` and neither it nor its *loosened* copy (`loosen`: every
threshold moved 0.05 m / 20 % / 0.2 s / 10 deg toward firing) raises a
single false alarm: the margin stands in for the hours of fall-free living
the training set cannot hold. Among those whose p90 delay is within
``delay_budget_s`` (2 s, one under the 3 s target), the winner has the
highest recall of its *tightened* copy (`tighten`: every threshold moved the
same steps away from firing; the margin on the recall side), then the
highest recall, then the longest ``confirm_s`` (the strongest "stays down"),
then the fewest suspected-state events of the loosened copy on the fall-free
streams, then the smallest delays. When none is feasible: the fewest misses
+ 10 x false alarms, then the fewest alarms of the loosened copy
(``fallback`` in the report). ``GRID`` is the third stage (the backward
rule) over the second stage's slumped-rule thresholds (``GRID_STAGE2``) and
the first stage's lying-rule thresholds (``GRID_STAGE1``), both now
`FallParams`' defaults. Only
training seeds are fitted on; validation seeds are only scored, and the test
split is never touched (`harsim.envs.seeds.check_split`).
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import math
import sys
import time
from collections.abc import Sequence as SequenceABC
from pathlib import Path
from typing import Any

import numpy as np

from recognizer.cad60 import default_data_dir
from recognizer.exits import EXIT_OK, bad_input
from recognizer.falls import decide_states, estimate_signals
from recognizer.files import atomic_write_json, check_output
from recognizer.falls import CONFIRMED, SUSPECTED, FallParams, alarm_onsets, real_data_rows
from recognizer.outputs import json_ours, marked

from harsim.envs import scenario as _scenario
from harsim.envs.pool import scenario_pool, simulated_scenarios
from harsim.studies.stream_eval import FALLBACK_LOOK_ALIKES, episode_plans, falls_of, look_alikes
from harsim.envs.seeds import check_split, split_seeds

_FIELDS = [f.name for f in dataclasses.fields(FallParams)]

__all__ = ["Stream", "fall_streams", "fall_episodes", "fall_free_streams", "fall_free_transitions", "score", "fit",
           "loosen", "tighten", "look_alikes", "GRID", "GRID_STAGE1", "GRID_STAGE2", "DECISION_FIELDS", "main",
           "LOOK_ALIKE_WEIGHT",
           "EPISODE_OFFSET", "FALL_FREE_OFFSET", "FALLBACK_LOOK_ALIKES"]

FALLING = "falling"
GETTING_UP = "getting up"
MERGE_S = 5.0
#: Fall-free stream seeds start this far into the split (other people than the fall streams).
FALL_FREE_OFFSET = 500_000
LOOK_ALIKE_WEIGHT = 4.0

#: The decision thresholds searched by `fit` (the rest of `FallParams` stays as it is).
#: The first stage (SIM_VERSION 2, 120 training fall streams): it fitted the lying rule's thresholds
#: that are `FallParams`' defaults now (down_height_m 0.30, impact 0.9, head impact 1.2, confirm 0.3,
#: long lie 2.5, axis 40, head down 0.4, head floor 0.2, still 1.2).
GRID_STAGE1: dict[str, tuple[float, ...]] = {
    "down_height_m": (0.25, 0.30, 0.35, 0.40),
    "impact_speed_mps": (0.6, 0.9),
    "head_impact_speed_mps": (1.2, 1.8),
    "confirm_s": (0.3, 0.5, 0.7, 1.0),
    "long_lie_s": (2.5, 4.0),
    "lying_axis_deg": (40.0, 55.0),
    "head_down_m": (0.4, 0.6),
    "head_floor_m": (0.2, 0.3),
    "still_speed_mps": (0.7, 1.2),
}

#: The second stage: the slumped rule (falls that end half reclined on the floor or against furniture: trunk
#: and head low after a tilted impact) on top of the first stage's lying rule (its winner is `FallParams`'
#: defaults now).
GRID_STAGE2: dict[str, tuple[float, ...]] = {
    "slump_trunk_m": (0.45, 0.6, 0.8),
    "slump_head_m": (1.0, 1.2),
    "tilt_impact_deg": (45.0, 50.0, 55.0),
    "tilt_impact_speed_mps": (1.5, 1.8),
    "tilt_trunk_speed_mps": (0.9, 1.1, 1.3),
    "confirm_s": (0.3, 1.0),
}

#: The third stage, the default (SIM_VERSION 3): the backward rule (falls onto a seat or against furniture,
#: leaning back as head and trunk come down) on top of the first two stages' winners.
GRID: dict[str, tuple[float, ...]] = {
    "back_impact_deg": (30.0, 40.0, 50.0),
    "back_trunk_speed_mps": (0.3, 0.4, 0.6),
    "back_trunk_m": (0.65, 0.75, 0.85),
    "back_head_m": (1.0, 1.1, 1.2),
}

#: Balanced benchmark-style training episodes (`harsim.studies.stream_eval.episode_plans`) start this far into
#: the training split: other people than the random-type fall streams and the fall-free streams.
EPISODE_OFFSET = 300_000


#: FallParams fields that only the decision uses (`recognizer.falls.decide_states`); the others
#: (smoothing, up / floor estimation, calibration) shape the signals.
DECISION_FIELDS = ("down_height_m", "hysteresis_m", "head_down_m", "lying_axis_deg", "impact_speed_mps",
                   "impact_window_s", "confirm_s", "long_lie_s", "still_speed_mps", "head_floor_m",
                   "head_impact_speed_mps", "slump_trunk_m", "slump_head_m", "tilt_impact_deg",
                   "tilt_impact_speed_mps", "tilt_trunk_speed_mps", "back_impact_deg", "back_trunk_speed_mps",
                   "back_trunk_m", "back_head_m")


_ESTIMATION_INDEX = frozenset(i for i, f in enumerate(_FIELDS) if f not in DECISION_FIELDS)


@dataclasses.dataclass(frozen=True, eq=False)
class Stream:
    """One simulated stream ready for the kernel: contiguous arrays, its falls and its seed."""

    positions: np.ndarray
    confidence: np.ndarray
    fps: float
    falls: tuple        # ((window_start, window_end, onset, clip), ...)
    seed: int
    activities: tuple

    @property
    def hours(self) -> float:
        return len(self.positions) / self.fps / 3600.0


def _stream(sim, seed: int) -> Stream:
    seq = sim.sequence
    segs = seq.meta.get("segments") or []
    falls = [(f.start, f.window_end, f.onset, f.type) for f in falls_of(seq)]
    return Stream(np.ascontiguousarray(seq.positions, dtype=np.float64),
                  np.ascontiguousarray(seq.confidence, dtype=np.float64), float(seq.fps), tuple(falls), int(seed),
                  tuple(str(s.get("activity")) for s in segs))


def fall_episodes(split: str, n: int, *, duration_s: float = 60.0, offset: int = EPISODE_OFFSET,
                  noise: float = 1.0, workers: int | None = None, progress: bool = True) -> list[Stream]:
    """``n`` fall episodes as `harsim stream-eval` draws them (``episode_plans``: every fall type in turn,
    ``duration_s`` long), seeds ``offset`` .. into ``split``."""
    seeds = split_seeds(split, n, offset)
    check_split(seeds, split)
    plans = episode_plans(seeds[0], n, duration_s)
    sims = simulated_scenarios(plans, noise=noise, workers=workers, progress=progress)
    return [_stream(s, seed) for s, seed in zip(sims, seeds)]


def fall_free_transitions() -> "_scenario.Transitions":
    """No fall, the look-alikes weighted up x``LOOK_ALIKE_WEIGHT`` (as `harsim stream-eval`'s fall-free streams)."""
    return _scenario.Transitions(fall_probability=0.0, weights={a: LOOK_ALIKE_WEIGHT for a in look_alikes()})


def fall_streams(split: str, n: int, *, duration_s: float = 30.0, offset: int = 0, noise: float = 1.0,
                 workers: int | None = None, progress: bool = True) -> list[Stream]:
    """``n`` fall streams of ``split`` (seeds ``offset`` .. into it)."""
    seeds = split_seeds(split, n, offset)
    check_split(seeds, split)
    tr = _scenario.Transitions(fall_probability=1.0)
    sims = scenario_pool(seeds, duration_s=duration_s, transitions=tr, noise=noise, workers=workers,
                         progress=progress)
    return [_stream(s, seed) for s, seed in zip(sims, seeds)]


def fall_free_streams(split: str, hours: float, *, stream_s: float = 300.0, offset: int = FALL_FREE_OFFSET,
                      noise: float = 1.0, workers: int | None = None, progress: bool = True
                      ) -> tuple[list[Stream], int]:
    """Fall-free streams of ``split`` adding up to ``hours`` (look-alikes weighted up); returns (streams, skipped)."""
    if hours <= 0:
        return [], 0
    n = max(1, math.ceil(hours * 3600.0 / stream_s - 1e-9))
    tr = fall_free_transitions()
    la = look_alikes()
    seeds, skipped, k = [], 0, 0
    while len(seeds) < n:
        (s,) = split_seeds(split, 1, offset + k)
        k += 1
        plan = _scenario.draw_scenario(s, duration_s=stream_s, transitions=tr)
        if any(a in la for a in plan.activities):
            seeds.append(s)
        else:
            skipped += 1
            if skipped > 10 * n:
                raise RuntimeError(f"fall-free streams: {skipped} plans hold none of the look-alikes {la}")
    check_split(seeds, split)
    sims = scenario_pool(seeds, duration_s=stream_s, transitions=tr, noise=noise, workers=workers,
                         progress=progress)
    return [_stream(s, seed) for s, seed in zip(sims, seeds)], skipped


# --------------------------------------------------------------------------- scoring
def _signals(P: np.ndarray, st: Stream) -> tuple[np.ndarray, np.ndarray]:
    """The stream's signals and armed flags under ``P``'s estimation settings (cached on the stream)."""
    key = tuple(float(v) for i, v in enumerate(P) if i in _ESTIMATION_INDEX)
    cache = st.__dict__.setdefault("_sig_cache", {})
    if key not in cache:
        try:
            sig, armed = estimate_signals(P, st.positions, st.confidence, st.fps)
        except ValueError as exc:
            raise ValueError(f"stream of seed {st.seed}: {exc}") from None
        cache.clear()
        cache[key] = (sig, armed)
    return cache[key]


def _run(P: np.ndarray, st: Stream) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame state and armed flags: the cached signals replayed through the decision kernel
    (identical to `recognizer.falls.FallDetector.run`, which runs the same `decide` after the same estimation)."""
    sig, armed = _signals(P, st)
    return decide_states(P, sig, armed, st.fps), armed


def _pct(v: list[float], q: float) -> float | None:
    return float(np.percentile(v, q)) if v else None


def score(params: FallParams, falls: SequenceABC[Stream], free: SequenceABC[Stream], *,
          detail: bool = False) -> dict[str, Any]:
    """Recall, delays, false alarms per hour (and more) of ``params`` on the streams (see the module docstring)."""
    P = params.to_array()
    delays, sus_delays, rows = [], [], []
    missed = 0
    ep_false = 0
    armed_frames = frames = 0
    per_type: dict[str, list] = {}
    for st in falls:
        state, armed = _run(P, st)
        armed_frames += int(armed.sum())
        frames += len(state)
        alarm = state == CONFIRMED
        inside = np.zeros(len(state), bool)
        for start, end, onset, clip in st.falls:
            inside[start:end] = True
            hit = np.flatnonzero(alarm[start:end])
            sus = np.flatnonzero(state[start:end] >= SUSPECTED)
            d = max(0.0, (start + hit[0] - onset) / st.fps) if len(hit) else None
            if d is None:
                missed += 1
            else:
                delays.append(d)
            if len(sus):
                sus_delays.append(max(0.0, (start + sus[0] - onset) / st.fps))
            per_type.setdefault(clip, []).append(d)
            if detail:
                rows.append({"seed": st.seed, "type": clip, "detected": d is not None, "delay_s": d})
        ep_false += len(alarm_onsets(alarm & ~inside, st.fps, MERGE_S))
    fa, sus_fa, hours = 0, 0, 0.0
    fa_rows = []
    for st in free:
        state, armed = _run(P, st)
        armed_frames += int(armed.sum())
        frames += len(state)
        on = alarm_onsets(state == CONFIRMED, st.fps, MERGE_S)
        fa += len(on)
        sus_fa += len(alarm_onsets(state >= SUSPECTED, st.fps, MERGE_S))
        hours += st.hours
        if detail and len(on):
            fa_rows.append({"seed": st.seed, "frames": [int(f) for f in on]})
    n = len(delays) + missed
    out = {
        "falls": n,
        "fall_recall": len(delays) / n if n else None,
        "fall_delay_median_s": _pct(delays, 50),
        "fall_delay_p90_s": _pct(delays, 90),
        "fall_suspected_recall": len(sus_delays) / n if n else None,
        "fall_suspected_delay_median_s": _pct(sus_delays, 50),
        "missed": missed,
        "episode_false_alarms": ep_false,
        "fall_free_hours": hours,
        "false_alarms": fa,
        "false_fall_alarms_per_hour": fa / hours if hours else None,
        "suspected_false_alarms": sus_fa,
        "armed_share": armed_frames / frames if frames else None,
    }
    if detail:
        out["per_type"] = {t: {"falls": len(v), "recall": sum(d is not None for d in v) / len(v),
                               "delay_median_s": _pct([d for d in v if d is not None], 50)}
                           for t, v in sorted(per_type.items())}
        out["fall_list"] = rows
        out["false_alarm_list"] = fa_rows
    return out


def loosen(p: FallParams) -> FallParams:
    """``p`` with every decision threshold moved toward firing (the margin `fit` asks for)."""
    return p.replace(down_height_m=min(p.down_height_m + 0.05, 1.5),
                     impact_speed_mps=p.impact_speed_mps * 0.8,
                     confirm_s=max(p.confirm_s - 0.2, 0.0),
                     long_lie_s=p.long_lie_s * 0.8,
                     lying_axis_deg=max(p.lying_axis_deg - 10.0, 15.0),
                     head_down_m=min(p.head_down_m + 0.05, 2.0),
                     still_speed_mps=p.still_speed_mps * 1.2,
                     head_floor_m=min(p.head_floor_m + 0.05, 2.0),
                     head_impact_speed_mps=p.head_impact_speed_mps * 0.8,
                     slump_trunk_m=min(p.slump_trunk_m + 0.05, 1.5) if p.slump_trunk_m > 0 else 0.0,
                     slump_head_m=min(p.slump_head_m + 0.05, 2.0) if p.slump_trunk_m > 0 else p.slump_head_m,
                     tilt_impact_deg=max(p.tilt_impact_deg - 10.0, 15.0),
                     tilt_impact_speed_mps=p.tilt_impact_speed_mps * 0.8,
                     tilt_trunk_speed_mps=p.tilt_trunk_speed_mps * 0.8,
                     back_impact_deg=max(p.back_impact_deg - 10.0, 0.0),
                     back_trunk_speed_mps=p.back_trunk_speed_mps * 0.8,
                     back_trunk_m=min(p.back_trunk_m + 0.05, 1.5),
                     back_head_m=min(p.back_head_m + 0.05, 2.0))


def tighten(p: FallParams) -> FallParams:
    """``p`` with every decision threshold moved away from firing (the recall margin `fit` ranks by)."""
    return p.replace(down_height_m=max(p.down_height_m - 0.05, 0.01),
                     impact_speed_mps=p.impact_speed_mps * 1.25,
                     confirm_s=p.confirm_s + 0.2,
                     long_lie_s=p.long_lie_s * 1.25,
                     lying_axis_deg=min(p.lying_axis_deg + 10.0, 180.0),
                     head_down_m=max(p.head_down_m - 0.05, 0.0),
                     still_speed_mps=p.still_speed_mps * 0.8,
                     head_floor_m=max(p.head_floor_m - 0.05, 0.0),
                     head_impact_speed_mps=p.head_impact_speed_mps * 1.25,
                     slump_trunk_m=max(p.slump_trunk_m - 0.05, 0.0),
                     slump_head_m=max(p.slump_head_m - 0.05, 0.0),
                     tilt_impact_deg=min(p.tilt_impact_deg + 10.0, 180.0),
                     tilt_impact_speed_mps=p.tilt_impact_speed_mps * 1.25,
                     tilt_trunk_speed_mps=p.tilt_trunk_speed_mps * 1.25,
                     back_impact_deg=min(p.back_impact_deg + 10.0, 180.0),
                     back_trunk_speed_mps=p.back_trunk_speed_mps * 1.25,
                     back_trunk_m=max(p.back_trunk_m - 0.05, 0.0),
                     back_head_m=max(p.back_head_m - 0.05, 0.0))


def fit(falls: SequenceABC[Stream], free: SequenceABC[Stream], *, base: FallParams | None = None,
        grid: dict[str, SequenceABC[float]] | None = None, min_recall: float = 0.99,
        delay_budget_s: float = 2.0, progress: bool = True) -> tuple[FallParams, dict[str, Any]]:
    """Grid search (see the module docstring); returns (best params, a summary of the search)."""
    base = FallParams() if base is None else base
    grid = GRID if grid is None else grid
    names = list(grid)
    bad = [k for k in names if k not in DECISION_FIELDS]
    if bad:
        raise ValueError(f"fit: the grid may only hold decision thresholds {DECISION_FIELDS}, got {bad}")
    combos = list(itertools.product(*(grid[k] for k in names)))
    t0 = time.perf_counter()
    scored = []
    for i, values in enumerate(combos):
        p = base.replace(**dict(zip(names, values)))
        r = score(p, falls, free)
        scored.append((p, r))
        if progress and (i + 1) % 200 == 0:
            print(f"fall_fit: {i + 1}/{len(combos)} candidates ({time.perf_counter() - t0:.0f} s)", file=sys.stderr)
    feasible = [(p, r) for p, r in scored
                if r["fall_recall"] is not None and r["fall_recall"] >= min_recall
                and r["false_alarms"] == 0 and r["episode_false_alarms"] == 0]
    safe = []
    for p, r in feasible:                       # the margin: the loosened copy must stay silent too
        rl = score(loosen(p), falls, free)
        if rl["false_alarms"] == 0 and rl["episode_false_alarms"] == 0:
            safe.append((p, r, rl))
    within = [x for x in safe if x[1]["fall_delay_p90_s"] <= delay_budget_s] or safe
    tight = {id(x[0]): score(tighten(x[0]), falls, ())["fall_recall"] for x in within}
    # margin on the recall side first (the tightened copy), then the longest confirmation the delay
    # budget allows (the strongest "stays down"), then the widest false-alarm margin, then speed
    within.sort(key=lambda x: (-tight[id(x[0])], -x[1]["fall_recall"], -x[0].confirm_s,
                               x[2]["suspected_false_alarms"], x[1]["fall_delay_p90_s"],
                               x[1]["fall_delay_median_s"]))
    if within:
        best = within[0]
    else:
        # the fewest misses + 10 x false alarms; among those, the widest false-alarm margin (the loosened
        # copy's alarms), then the smallest p90 delay
        cost = [pr[1]["missed"] + 10 * (pr[1]["false_alarms"] + pr[1]["episode_false_alarms"]) for pr in scored]
        low = [pr for pr, c in zip(scored, cost) if c == min(cost)]
        ranked = []
        for p, r in low:
            rl = score(loosen(p), falls, free)
            ranked.append(((rl["false_alarms"] + rl["episode_false_alarms"], r["fall_delay_p90_s"] or 1e9), p, r, rl))
        ranked.sort(key=lambda x: x[0])
        best = ranked[0][1:]
    safe_sorted = within
    top = [{"params": {k: getattr(x[0], k) for k in names}, "delay_median_s": x[1]["fall_delay_median_s"],
            "delay_p90_s": x[1]["fall_delay_p90_s"], "tightened_recall": tight[id(x[0])],
            "loosened_suspected_false_alarms": x[2]["suspected_false_alarms"]}
           for x in safe_sorted[:5]]
    p, r, rl = best
    summary = {"candidates": len(combos), "feasible": len(feasible), "with_margin": len(safe),
               "within_delay_budget": len([x for x in safe if x[1]["fall_delay_p90_s"] <= delay_budget_s]),
               "delay_budget_s": delay_budget_s, "tightened_recall": tight.get(id(p)), "top": top,
               "grid": {k: list(v) for k, v in grid.items()}, "min_recall": min_recall,
               "train": r, "train_loosened": rl, "seconds": time.perf_counter() - t0}
    summary["fallback"] = not safe
    return p, summary


# --------------------------------------------------------------------------- command
def main(argv: SequenceABC[str] | None = None) -> int:
    """``python -m harsim.studies.fall_fit --json FILE ...``: 0 on success, 2 with one line for bad input
    (`recognizer.exits`)."""
    try:
        return _main(argv)
    except (ValueError, OSError) as exc:
        return bad_input("python -m harsim.studies.fall_fit", exc)


def _main(argv: SequenceABC[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m harsim.studies.fall_fit", description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", type=Path, required=True, help="report (fitted params under 'params')")
    ap.add_argument("--params-out", type=Path, help="also write the fitted FallParams as JSON here")
    ap.add_argument("--train-falls", type=int, default=120, help="random-type training fall streams")
    ap.add_argument("--train-episodes", type=int, default=400,
                    help="balanced 60 s training fall episodes drawn as stream-eval draws them")
    ap.add_argument("--train-fall-free-hours", type=float, default=3.0)
    ap.add_argument("--val-falls", type=int, default=200, help="random-type validation fall streams")
    ap.add_argument("--val-episodes", type=int, default=200,
                    help="balanced 60 s validation fall episodes (stream-eval's draw), scored apart")
    ap.add_argument("--val-fall-free-hours", type=float, default=2.0)
    ap.add_argument("--fall-stream-s", type=float, default=30.0)
    ap.add_argument("--stream-s", type=float, default=300.0, help="length of one fall-free stream")
    ap.add_argument("--noise", type=float, default=1.0)
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--min-recall", type=float, default=0.99)
    ap.add_argument("--delay-budget-s", type=float, default=2.0, help="p90 delay (training) a candidate may take")
    ap.add_argument("--no-fit", action="store_true", help="score the default FallParams only")
    ap.add_argument("--real-data", type=Path, default=None,
                    help="CAD-60 folder for the real-data check (default: recognizer.cad60.default_data_dir())")
    ap.add_argument("--force", action="store_true",
                    help="overwrite --json / --params-out even if harsim.studies.fall_fit did not write them")
    a = ap.parse_args(argv)
    what = "harsim.fall_fit"   # the marker its reports have carried since before the subpackages
    try:
        check_output(a.json, force=a.force, ours=json_ours(what, ("params", "look_alikes", "fall_clips",
                                                                 "validation")), what=what)
        if a.params_out:
            check_output(a.params_out, force=a.force, ours=lambda p: FallParams.load(p) is not None, what=what)
    except ValueError as exc:
        return bad_input("python -m harsim.studies.fall_fit", exc)
    t0 = time.perf_counter()
    kw = dict(noise=a.noise, workers=a.workers)
    tr_falls = fall_streams("train", a.train_falls, duration_s=a.fall_stream_s, **kw)
    if a.train_episodes:
        tr_falls += fall_episodes("train", a.train_episodes, **kw)
    tr_free, tr_skip = fall_free_streams("train", a.train_fall_free_hours, stream_s=a.stream_s, **kw)
    t_sim = time.perf_counter() - t0
    if a.no_fit:
        params, search = FallParams(), {"train": score(FallParams(), tr_falls, tr_free)}
    else:
        params, search = fit(tr_falls, tr_free, min_recall=a.min_recall, delay_budget_s=a.delay_budget_s)
    va_falls = fall_streams("validation", a.val_falls, duration_s=a.fall_stream_s, **kw)
    va_free, va_skip = fall_free_streams("validation", a.val_fall_free_hours, stream_s=a.stream_s, **kw)
    val = score(params, va_falls, va_free, detail=True)
    val_default = score(FallParams(), va_falls, va_free) if not a.no_fit else None
    va_eps = fall_episodes("validation", a.val_episodes, offset=0, **kw) if a.val_episodes else []
    val_eps = score(params, va_eps, va_free, detail=True) if va_eps else None
    report: dict[str, Any] = {
        "command": "python -m harsim.studies.fall_fit " + " ".join(sys.argv[1:] if argv is None else argv),
        "params": params.to_dict(),
        "look_alikes": list(look_alikes()),
        "fall_clips": list(_scenario.catalogue().fall),
        "train": {"seeds": ("train split: fall streams from offset 0, balanced episodes from offset %d, "
                            "fall-free from offset %d" % (EPISODE_OFFSET, FALL_FREE_OFFSET)),
                  "fall_streams": len(tr_falls), "fall_free_streams": len(tr_free), "skipped_plans": tr_skip,
                  **search},
        "validation": {"fall_streams": len(va_falls), "fall_free_streams": len(va_free),
                       "skipped_plans": va_skip, **val},
        "validation_with_code_defaults": val_default,
        "validation_episodes": val_eps,
        "simulate_train_s": t_sim,
    }
    root = a.real_data
    if root is None:
        root = default_data_dir()
    if root is not None and Path(root).is_dir():
        rows = real_data_rows(root, params)
        frames = sum(r["frames"] for r in rows)
        report["real"] = {"real_false_fall_alarms": sum(r["alarms"] for r in rows),
                          "real_minutes": sum(r["frames"] / r["fps"] for r in rows) / 60.0,
                          "real_armed_share": sum(r["armed"] for r in rows) / frames if frames else None,
                          "real_sequences": len(rows), "alarm_sequences": [r["id"] for r in rows if r["alarms"]],
                          "least_armed": sorted(((r["armed"] / r["frames"], r["id"]) for r in rows))[:3]}
    report["seconds"] = time.perf_counter() - t0
    atomic_write_json(a.json, marked(report, what))
    if a.params_out:
        params.save(a.params_out)
    v = report["validation"]
    print(f"fitted: {json.dumps(params.to_dict())}")
    print(f"validation: {v['falls']} falls, recall {v['fall_recall']:.3f}, delay median "
          f"{v['fall_delay_median_s']} s, p90 {v['fall_delay_p90_s']} s; {v['false_alarms']} false alarms in "
          f"{v['fall_free_hours']:.2f} h ({v['false_fall_alarms_per_hour']:.3f}/h); "
          f"episode false alarms {v['episode_false_alarms']}; armed {v['armed_share']:.3f}")
    if val_eps:
        print(f"validation episodes: {val_eps['falls']} falls, recall {val_eps['fall_recall']:.3f}, delay median "
              f"{val_eps['fall_delay_median_s']} s, p90 {val_eps['fall_delay_p90_s']} s")
    if "real" in report:
        r = report["real"]
        print(f"CAD-60: {r['real_false_fall_alarms']} alarms in {r['real_minutes']:.1f} min, "
              f"armed {r['real_armed_share']:.3f}")
    return EXIT_OK


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
