"""The three disjoint seed ranges: train on one, tune on another, report on the third.

========== ========================== ===================================================
split      seeds                      used for
========== ========================== ===================================================
train      0 - 999,999                training recognizers, fall detectors and agents
validation 1,000,000 - 1,999,999      choosing settings (window, thresholds, budgets)
test       2,000,000 - 2,999,999      every reported figure (`harsim stream-eval`,
                                      `harsim evaluate-agent` default to it)
========== ========================== ===================================================

A seed is both a scenario seed (`harsim.envs.scenario.draw_scenario`: the plan,
the simulated person, the camera, the sensor noise) and an environment reset
seed; the person of a scenario is drawn from its seed, so the test split holds
people never seen in training. Commands refuse seed ranges that straddle two
splits (`check_split`).
"""

from __future__ import annotations

from collections.abc import Iterable

__all__ = ["SPLITS", "TRAIN", "VALIDATION", "TEST", "split_of", "split_seeds", "check_split"]

TRAIN = range(0, 1_000_000)
VALIDATION = range(1_000_000, 2_000_000)
TEST = range(2_000_000, 3_000_000)
SPLITS: dict[str, range] = {"train": TRAIN, "validation": VALIDATION, "test": TEST}


def split_of(seed: int) -> str:
    """The name of the split holding ``seed`` (ValueError outside all three)."""
    if isinstance(seed, bool) or not isinstance(seed, int) and not hasattr(seed, "__index__"):
        raise TypeError(f"a seed must be an int, got {seed!r}")
    seed = int(seed)
    for name, r in SPLITS.items():
        if seed in r:
            return name
    raise ValueError(f"seed {seed} is outside the seed splits (train {TRAIN.start}-{TRAIN.stop - 1}, "
                     f"validation {VALIDATION.start}-{VALIDATION.stop - 1}, test {TEST.start}-{TEST.stop - 1})")


def split_seeds(split: str, n: int, offset: int = 0) -> list[int]:
    """``n`` consecutive seeds of ``split`` starting ``offset`` seeds into it."""
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; known: {', '.join(SPLITS)}")
    r = SPLITS[split]
    if n < 0 or offset < 0 or offset + n > len(r):
        raise ValueError(f"split_seeds: {n} seeds from offset {offset} do not fit the {split} split ({len(r)} seeds)")
    return list(range(r.start + offset, r.start + offset + n))


def check_split(seeds: Iterable[int], split: str | None = None) -> str:
    """The one split all ``seeds`` belong to (ValueError if they straddle splits or are not ``split``)."""
    names = {split_of(s) for s in seeds}
    if not names:
        raise ValueError("check_split: no seeds")
    if len(names) > 1:
        raise ValueError(f"the seeds straddle the {' and '.join(sorted(names))} splits; keep them in one "
                         f"(train {TRAIN.start}.., validation {VALIDATION.start}.., test {TEST.start}..)")
    (name,) = names
    if split is not None and name != split:
        r = SPLITS[split]
        raise ValueError(f"expected seeds of the {split} split ({r.start}-{r.stop - 1}), got {name} seeds")
    return name
