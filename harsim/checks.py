"""Field checks shared by harsim's frozen settings dataclasses (camera, Kinect model): one rule, one message."""

from __future__ import annotations

import math
from dataclasses import fields
from typing import Any, Mapping

import numpy as np

__all__ = ["fail", "check_real", "from_mapping"]


def fail(cls: str, name: str, rule: str, value: Any) -> None:
    """Raise ValueError("<cls>.<name> must be <rule>, got <value>")."""
    raise ValueError(f"{cls}.{name} must be {rule}, got {value!r}")


def check_real(cls: str, name: str, value: Any, *, lo: float | None = None, hi: float | None = None,
                lo_open: bool = False, hi_open: bool = False) -> float:
    """``value`` as a float: a finite number (bools refused), in [lo, hi] (open ends on request)."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        fail(cls, name, "a number", value)
    v = float(value)
    rule = "a finite number"
    if lo is not None or hi is not None:
        left = "(" if lo_open else "["
        right = ")" if hi_open else "]"
        lo_s = "-inf" if lo is None else f"{lo:g}"
        hi_s = "inf" if hi is None else f"{hi:g}"
        rule = f"in {left}{lo_s}, {hi_s}{right}"
    if not math.isfinite(v):
        fail(cls, name, rule, value)
    if lo is not None and (v < lo or (lo_open and v == lo)):
        fail(cls, name, rule, value)
    if hi is not None and (v > hi or (hi_open and v == hi)):
        fail(cls, name, rule, value)
    return v


def from_mapping(cls, data: Mapping[str, Any]):
    """``cls(**data)``; an unknown key is an error that names it and the known ones."""
    known = {f.name for f in fields(cls) if f.init}
    for key in data:
        if key not in known:
            raise ValueError(f"{cls.__name__}: unknown key {key!r} (known: {', '.join(sorted(known))})")
    return cls(**dict(data))
