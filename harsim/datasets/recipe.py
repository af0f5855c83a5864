"""Dataset recipes: TOML files (``datasets/*.toml``) read into frozen dataclasses.

A recipe says what to simulate (sources, subjects, clips) and how much to vary
it (perturbation, camera and sensor ranges), plus the seed. It is read with
`tomllib` and validated completely at load, before any work: an unknown key, a
value of the wrong type, an empty range or a missing CAD-60 folder raises
`RecipeError` with a message that names the file and the dotted key, e.g.::

    datasets/x.toml: perturb.speed: empty range [1.2, 0.8]

Schema (every key but ``name`` and ``seed`` has a default; a *range* is a
two-number list ``[lo, hi]`` with ``lo <= hi``, sampled uniformly per clip;
``lo == hi`` fixes the value)::

    name = "daily-living"            # str, required, not empty
    seed = 2024                      # int >= 0, required (harsim generate --seed overrides it)
    fps = 30.0                       # float in (0, 1000], frame rate of the generated streams
    description = ""                 # str

    [sources]
    builtin = true                   # bool: the project's authored clips (datasets/motions)
    cad60 = ""                       # CAD-60 folder ("" = none). "$VAR", "${VAR}",
                                     # "${VAR:-fallback}" and "~" are expanded; a relative
                                     # path is relative to the recipe file's folder
    activities = []                  # activity names; [] = every activity a source has
    cad60_subjects = []              # CAD-60 subject folders ("data1" or 1); [] = all
    exclude_clips = []               # built-in clips left out, by file stem ("drinking-water-sitting")

    [subjects]                       # simulated people (builtin clips)
    count = 4                        # int >= 1
    height_m = [1.55, 1.90]          # range > 0, body height
    proportions = [0.95, 1.05]       # range > 0, limb-length scale spread around 1.0

    [clips]
    per_activity = 1                 # int >= 1: builtin: clips per subject and activity;
                                     # CAD-60: variants per recorded sequence
    duration_s = [4.0, 8.0]          # range > 0, length of a builtin clip (CAD-60
                                     # variants keep the recording's length); at
                                     # least 2 frames (duration_s lo * fps >= 2)
    furniture = false                # bool: builtin clips get their furniture in the scene
                                     # (seat under a seated clip, a desk in front of computer
                                     # work, the table in front of a table clip), occluding
                                     # joints as in a scenario; falls from a seat always do

    [perturb]
    speed = [1.0, 1.0]               # range > 0, playback speed factor
    time_warp = 0.0                  # float >= 0, strength of a smooth time warp
    amplitude = [1.0, 1.0]           # range >= 0, scale of the motion around the mean pose
    style_noise_deg = 0.0            # float >= 0, smooth joint-angle noise (degrees)
    mirror_probability = 0.0         # [0, 1], chance of a left/right mirrored clip
    start_phase = [0.0, 0.0]         # range within [0, 1], where in the clip to start
    distance_m = [2.5, 2.5]          # range > 0, person's distance from the camera
    lateral_m = [0.0, 0.0]           # range, sideways offset from the optical axis
    heading_deg = [0.0, 0.0]         # range within [-180, 180], 0 = facing the camera
    push_probability = 0.0           # [0, 1], chance of a physical push during a clip
    push_force_n = [0.0, 0.0]        # range >= 0, push force (newtons)

    [camera]
    height_m = [1.0, 1.0]            # range > 0, sensor height above the floor
    tilt_deg = [0.0, 0.0]            # range within [-90, 90], positive = looking down
    distance_jitter_m = 0.0          # float >= 0, random shift of the camera along its axis

    [sensor]
    noise = 1.0                      # float >= 0, scale of the Kinect noise model (0 = clean)
    # any other key is passed to harsim.sensing.sensor.KinectConfig and must be one of its
    # fields, of its type and in its range (checked here, named sensor.<key>), e.g.
    # p_drop and drop_burst in [0, 1), jitter_rho in [0, 1), latency_frames an int
    # >= 0, untracked "estimate" or "hold", the switches (drops, bias, ...) true/false

    [views."working on computer"]   # optional, per activity: replaces the ranges above for
    heading_deg = [-78.0, -58.0]     # that activity's clips (heading_deg, distance_m, lateral_m,
    camera_height_m = [0.8, 1.0]     # camera_height_m, camera_tilt_deg, mirror_probability); a fixed Kinect sees
                                     # a desk or a counter from its own side. Datasets only
                                     # (a scenario has one camera for the whole stream); the
                                     # robustness viewpoint factor scales the global ranges only

    [posture."drinking water"]       # optional, per activity: constant offsets (degrees) added to
    r_shoulder_lift = 12.5           # the named hinges of that activity's built-in clips (a posture
    r_elbow = -8.0                   # change; `harsim sim2real --fit-posture` fits them to recorded
                                     # people); each in [-90, 90], hinges of models/humanoid.xml

    [limits]                         # the size of the whole run, checked before any work
    max_jobs = 100000                # int >= 1, sequences (jobs) in the run
    max_frames = 50000000            # int >= 1, frames in the dataset (an upper estimate)
    max_job_memory_gib = 4.0         # float > 0, memory one job needs (an estimate)
    # Not part of the dataset: not in Recipe.to_dict or the fingerprint. The
    # estimate (`size_estimate`) uses the largest clip (clips.duration_s hi * fps /
    # perturb.speed lo frames; a CAD-60 recording: its file size / 1600 bytes per
    # line) and JOB_BYTES_PER_FRAME; harsim generate --max-jobs / --max-frames /
    # --max-job-memory override them. Too big a run is refused naming the keys.

Examples
--------
>>> from harsim.datasets.recipe import load_recipe
>>> r = load_recipe("datasets/smoke.toml")           # doctest: +SKIP
>>> r.perturb.speed.sample(np.random.default_rng(0)) # doctest: +SKIP
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from collections.abc import Sequence as SequenceABC
from typing import Any, Mapping

import numpy as np

from recognizer.cad60 import LABEL_FILE

from harsim.paths import builtin_recipes, recipe_path

__all__ = [
    "Camera", "Clips", "Limits", "Perturb", "Range", "Recipe", "RecipeError", "Sensor", "SizeEstimate",
    "Sources", "Subjects", "check_size", "load_recipe", "parse_recipe", "size_estimate",
]


class RecipeError(ValueError):
    """A recipe is invalid; the message names the file and the dotted key."""


@dataclass(frozen=True)
class Range:
    """A closed interval ``[lo, hi]`` a value is drawn from uniformly (``lo == hi`` fixes it)."""

    lo: float
    hi: float

    def sample(self, rng: np.random.Generator) -> float:
        """One uniform draw from `rng` (no draw is consumed when ``lo == hi``)."""
        if self.lo == self.hi:
            return float(self.lo)
        return float(rng.uniform(self.lo, self.hi))

    def to_list(self) -> list[float]:
        return [self.lo, self.hi]

    @property
    def mid(self) -> float:
        return 0.5 * (self.lo + self.hi)


# --- Field specifications ---------------------------------------------------------
# Each dataclass field carries its validation in `metadata`: kind (str, int, float,
# bool, range, prob, path, names) and bounds. One generic parser reads them all.
_REQUIRED = object()
MAX_FPS = 1000.0  # the top-level fps key's bound (a Kinect v1 streams at 30 Hz)


def _spec(default: Any, kind: str, *, lo: float | None = None, hi: float | None = None,
          lo_open: bool = False, doc: str = "", omit_default: bool = False) -> Any:
    # omit_default: a key added after datasets were made; `Recipe.to_dict` leaves it out while it
    # holds its default, so the fingerprints (and caches) of recipes without it do not change
    meta = {"kind": kind, "lo": lo, "hi": hi, "lo_open": lo_open, "doc": doc, "omit_default": omit_default}
    if default is _REQUIRED:
        return field(metadata=meta)
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda: default, metadata=meta)
    return field(default=default, metadata=meta)



@dataclass(frozen=True)
class Sources:
    builtin: bool = _spec(True, "bool", doc="use the project's authored clips")
    cad60: Path | None = _spec(None, "path", doc="CAD-60 folder (absolute, resolved) or None")
    activities: tuple[str, ...] = _spec((), "names", doc="activities to generate; () = all")
    cad60_subjects: tuple[str, ...] = _spec((), "subjects", doc="CAD-60 subject folders; () = all")
    exclude_clips: tuple[str, ...] = _spec((), "names", omit_default=True,
                                           doc="built-in clips left out (file stems, e.g. drinking-water-sitting)")


@dataclass(frozen=True)
class Subjects:
    count: int = _spec(4, "int", lo=1)
    height_m: Range = _spec(Range(1.55, 1.90), "range", lo=0.0, lo_open=True)
    proportions: Range = _spec(Range(0.95, 1.05), "range", lo=0.0, lo_open=True)


@dataclass(frozen=True)
class Clips:
    per_activity: int = _spec(1, "int", lo=1)
    duration_s: Range = _spec(Range(4.0, 8.0), "range", lo=0.0, lo_open=True)
    furniture: bool = _spec(False, "bool", omit_default=True,
                            doc="put each built-in clip's furniture in the scene (the seat under a seated clip, a "
                                "desk in front of computer work, the table in front of a table clip): it occludes "
                                "joints in the ray casts")


@dataclass(frozen=True)
class Perturb:
    speed: Range = _spec(Range(1.0, 1.0), "range", lo=0.0, lo_open=True)
    time_warp: float = _spec(0.0, "float", lo=0.0)
    amplitude: Range = _spec(Range(1.0, 1.0), "range", lo=0.0)
    style_noise_deg: float = _spec(0.0, "float", lo=0.0)
    mirror_probability: float = _spec(0.0, "float", lo=0.0, hi=1.0)
    start_phase: Range = _spec(Range(0.0, 0.0), "range", lo=0.0, hi=1.0)
    distance_m: Range = _spec(Range(2.5, 2.5), "range", lo=0.0, lo_open=True)
    lateral_m: Range = _spec(Range(0.0, 0.0), "range")
    heading_deg: Range = _spec(Range(0.0, 0.0), "range", lo=-180.0, hi=180.0)
    push_probability: float = _spec(0.0, "float", lo=0.0, hi=1.0)
    push_force_n: Range = _spec(Range(0.0, 0.0), "range", lo=0.0)


@dataclass(frozen=True)
class Camera:
    height_m: Range = _spec(Range(1.0, 1.0), "range", lo=0.0, lo_open=True)
    tilt_deg: Range = _spec(Range(0.0, 0.0), "range", lo=-90.0, hi=90.0)
    distance_jitter_m: float = _spec(0.0, "float", lo=0.0)


@dataclass(frozen=True)
class View:
    """Where one activity is seen from (``[views."<activity>"]``): ranges that replace the
    recipe's ``perturb`` / ``camera`` ones for that activity's clips (unset keys keep the
    recipe's). A fixed Kinect sees the kitchen counter, the desk or the whiteboard from its
    own side (the README's sim-to-real ablation measured views on CAD-60 subjects 1-2; the
    shipped recipes set none). ``mirror_probability`` replaces the recipe's for that activity:
    which hand the people use (`harsim sim2real --fit-posture` sets it to the recorded people's)."""

    heading_deg: Range | None = _spec(None, "range", lo=-180.0, hi=180.0)
    distance_m: Range | None = _spec(None, "range", lo=0.0, lo_open=True)
    lateral_m: Range | None = _spec(None, "range")
    camera_height_m: Range | None = _spec(None, "range", lo=0.0, lo_open=True)
    camera_tilt_deg: Range | None = _spec(None, "range", lo=-90.0, hi=90.0)
    mirror_probability: float | None = _spec(None, "float", lo=0.0, hi=1.0)


@dataclass(frozen=True)
class Sensor:
    """``noise`` plus the free keys for `harsim.sensing.sensor.KinectConfig` (sorted (key, value) pairs)."""

    noise: float = _spec(1.0, "float", lo=0.0)
    options: tuple[tuple[str, Any], ...] = ()

    def config_kwargs(self) -> dict[str, Any]:
        """``noise`` and the free keys (lists as tuples), ready for ``KinectConfig(**kwargs)``."""
        return {"noise": self.noise, **dict(self.options)}

    def kinect_config(self, noise_factor: float = 1.0, **changes: Any):
        """The `harsim.sensing.sensor.KinectConfig` of this section: the one place a recipe becomes a sensor
        model. ``noise_factor`` multiplies the section's noise (an environment's or a sweep's level);
        ``changes`` set other fields (``fps``). Raises ValueError naming a bad field."""
        from harsim.sensing.sensor import KinectConfig  # noqa: PLC0415 (heavy: harsim.sensing.sensor loads numba; only to build a sensor)

        return KinectConfig(**{**self.config_kwargs(), "noise": self.noise * float(noise_factor), **changes})

    def as_dict(self) -> dict[str, Any]:
        return {"noise": self.noise, **{k: _plain(v) for k, v in self.options}}


@dataclass(frozen=True)
class Limits:
    """Refusal thresholds for the size of a run (see `size_estimate`); not part of the dataset."""

    max_jobs: int = _spec(100_000, "int", lo=1)
    max_frames: int = _spec(50_000_000, "int", lo=1)
    max_job_memory_gib: float = _spec(4.0, "float", lo=0.0, lo_open=True)


@dataclass(frozen=True)
class Recipe:
    """A validated recipe. Build it with `load_recipe` or `parse_recipe`."""

    name: str = _spec(_REQUIRED, "str")
    seed: int = _spec(_REQUIRED, "int", lo=0)
    fps: float = _spec(30.0, "float", lo=0.0, hi=MAX_FPS, lo_open=True)
    description: str = _spec("", "str")
    sources: Sources = field(default_factory=Sources)
    subjects: Subjects = field(default_factory=Subjects)
    clips: Clips = field(default_factory=Clips)
    perturb: Perturb = field(default_factory=Perturb)
    camera: Camera = field(default_factory=Camera)
    sensor: Sensor = field(default_factory=Sensor)
    # per-activity views: sorted (activity, View) pairs
    views: tuple[tuple[str, View], ...] = ()
    # per-activity posture offsets: sorted (activity, sorted (hinge, degrees) pairs) pairs
    posture: tuple[tuple[str, tuple[tuple[str, float], ...]], ...] = ()
    # How big a run may get: checked before any work, not part of the dataset (to_dict, fingerprint).
    limits: Limits = field(default_factory=Limits, compare=False)
    # Where it was read from (for messages and relative paths); not part of the recipe.
    path: str | None = field(default=None, compare=False, repr=False)

    def to_dict(self) -> dict[str, Any]:
        """Plain TOML/JSON-able dict (ranges as lists, cad60 resolved); `parse_recipe` reads it back."""
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            if f.name in ("path", "limits"):
                continue
            value = getattr(self, f.name)
            if f.name == "sensor":
                out["sensor"] = value.as_dict()
            elif f.name == "views":
                if value:       # an empty table is left out: recipes without views keep their fingerprint
                    out["views"] = {a: {g.name: _plain(getattr(v, g.name)) for g in dataclasses.fields(v)
                                        if getattr(v, g.name) is not None} for a, v in value}
            elif f.name == "posture":
                if value:       # left out when empty, as views
                    out["posture"] = {a: dict(offsets) for a, offsets in value}
            elif dataclasses.is_dataclass(value) and not isinstance(value, Range):
                out[f.name] = {g.name: _plain(getattr(value, g.name)) for g in dataclasses.fields(value)
                               if not (g.metadata.get("omit_default") and getattr(value, g.name) == g.default)}
            else:
                out[f.name] = _plain(value)
        return out

    def view(self, activity: str) -> View | None:
        """The `View` of ``activity`` (None: the recipe's own perturb / camera ranges)."""
        return next((v for a, v in self.views if a == activity), None)

    def posture_for(self, activity: str) -> dict[str, float]:
        """``activity``'s posture offsets (hinge name -> degrees; {} when the recipe has none)."""
        return dict(next((offsets for a, offsets in self.posture if a == activity), ()))

    def perturb_for(self, activity: str) -> "Perturb":
        """``perturb`` with ``activity``'s view ranges (heading, distance, lateral) and mirror probability put in."""
        return self._viewed(self.perturb, activity,
                            {k: k for k in ("heading_deg", "distance_m", "lateral_m", "mirror_probability")})

    def camera_for(self, activity: str) -> "Camera":
        """``camera`` with ``activity``'s view ranges (height, tilt) put in."""
        return self._viewed(self.camera, activity, {k: f"camera_{k}" for k in ("height_m", "tilt_deg")})

    def _viewed(self, section, activity: str, keys: dict[str, str]):
        """``section`` with its fields ``keys`` (section field -> `View` field) taken from the view, where set."""
        v = self.view(activity)
        new = {} if v is None else {k: getattr(v, vk) for k, vk in keys.items() if getattr(v, vk) is not None}
        return dataclasses.replace(section, **new) if new else section

    def with_seed(self, seed: int) -> "Recipe":
        """The same recipe with another seed (validated like the ``seed`` key)."""
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise RecipeError(f"{self.path or self.name}: seed: expected an int >= 0, got {seed!r}")
        return dataclasses.replace(self, seed=int(seed))

    def with_limits(self, **limits: Any) -> "Recipe":
        """The same recipe with other `Limits` (keys as in ``[limits]``; None keeps a value), validated."""
        data = {**{f.name: getattr(self.limits, f.name) for f in dataclasses.fields(Limits)},
                **{k: v for k, v in limits.items() if v is not None}}
        ctx = _Context(self.path or self.name, Path.cwd())
        new = _parse_section(ctx, "limits", Limits, data)
        out = dataclasses.replace(self, limits=new)
        check_size(out, size_estimate(out, builtin_jobs=_builtin_jobs_at_least(out)))
        return out

    def fingerprint(self) -> str:
        """sha256 of the canonical JSON of `to_dict` (same recipe and seed, same fingerprint)."""
        text = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode("utf-8")).hexdigest()


_SECTIONS: dict[str, type] = {
    "sources": Sources, "subjects": Subjects, "clips": Clips,
    "perturb": Perturb, "camera": Camera, "sensor": Sensor, "limits": Limits,
}


def _plain(value: Any) -> Any:
    if isinstance(value, Range):
        return value.to_list()
    if isinstance(value, Path):
        return str(value)
    if value is None:
        return ""
    if isinstance(value, tuple):
        return [_plain(v) for v in value]
    return value


# --- Loading ------------------------------------------------------------------------
def load_recipe(path: str | os.PathLike, *, cad60: str | os.PathLike | None = None) -> Recipe:
    """Read and validate a TOML recipe.

    Parameters
    ----------
    path : path-like
        The ``.toml`` file, or the name of a built-in recipe (``"daily-living"``:
        `harsim.paths.recipe_path`; an existing file of that name wins).
        Relative paths inside it (``sources.cad60``) are resolved against its folder.
    cad60 : path-like, optional
        Read the recordings from this CAD-60 folder instead (``sources.cad60``
        replaced before validation, so the file's own folder need not exist).

    Returns
    -------
    Recipe

    Raises
    ------
    RecipeError
        The file is missing or not TOML, or a key is unknown, of the wrong type,
        out of bounds, an empty range, or names a missing folder. The message
        starts with the file name and names the dotted key.
    """
    path = recipe_path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise RecipeError(f"{path}: recipe file not found (built-in recipes: {', '.join(builtin_recipes())})") from None
    except OSError as exc:
        raise RecipeError(f"{path}: cannot read the recipe: {exc}") from None
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError:
        raise RecipeError(f"{path}: not a UTF-8 text file") from None
    except tomllib.TOMLDecodeError as exc:
        raise RecipeError(f"{path}: not valid TOML: {exc}") from None
    except RecursionError:
        raise RecipeError(f"{path}: not a usable TOML file: nested too deeply") from None
    if cad60 is not None:
        sources = data.get("sources")
        data = {**data, "sources": {**(sources if isinstance(sources, dict) else {}),
                                    "cad60": str(Path(cad60).resolve())}}
    return parse_recipe(data, source=str(path), base_dir=path.resolve().parent)


def parse_recipe(data: Mapping[str, Any], source: str = "<recipe>", *,
                 base_dir: str | os.PathLike | None = None) -> Recipe:
    """Validate a recipe given as a dict (as `tomllib` returns it).

    Parameters
    ----------
    data : mapping
        The recipe's tables and keys.
    source : str, default="<recipe>"
        Name used at the start of error messages (the file name).
    base_dir : path-like, optional
        Folder that relative paths are resolved against: the folder of `source`
        when it is an existing file, else the current directory.

    Returns
    -------
    Recipe

    Raises
    ------
    RecipeError
        Naming the dotted key (see the module docstring for the schema).
    """
    if base_dir is None:
        src = Path(source)
        base_dir = src.resolve().parent if src.is_file() else Path.cwd()
    ctx = _Context(source, Path(base_dir))
    if not isinstance(data, Mapping):
        raise RecipeError(f"{source}: a recipe is a table of keys, got {type(data).__name__}")
    top = {f.name: f for f in dataclasses.fields(Recipe) if f.name != "path"}
    ctx.check_keys(data, top, "")
    values: dict[str, Any] = {}
    for name, f in top.items():
        if name == "views":
            values[name] = _parse_views(ctx, data.get("views", {}))
        elif name == "posture":
            values[name] = _parse_posture(ctx, data.get("posture", {}))
        elif name in _SECTIONS:
            section = data.get(name, {})
            if not isinstance(section, Mapping):
                raise ctx.error(name, f"expected a table [{name}], got {_describe(section)}")
            values[name] = _parse_section(ctx, name, _SECTIONS[name], section)
        elif name in data:
            values[name] = ctx.value(name, f, data[name])
        elif f.default is dataclasses.MISSING:
            raise ctx.error(name, "required key is missing")
    if not values["name"].strip():
        raise ctx.error("name", "must not be empty")
    sources: Sources = values["sources"]
    if not sources.builtin and sources.cad60 is None:
        raise ctx.error("sources", "no source: set sources.builtin = true or sources.cad60 = <folder>")
    if sources.cad60_subjects and sources.cad60 is None:
        raise ctx.error("sources.cad60_subjects", "given without sources.cad60")
    clips: Clips = values["clips"]
    if sources.builtin and clips.duration_s.lo * values.get("fps", 30.0) < 2.0:
        raise ctx.error("clips.duration_s", f"clips from {clips.duration_s.lo:g} s at fps "
                                            f"{values.get('fps', 30.0):g} have fewer than 2 frames")
    wanted = set(sources.activities)
    for section in ("views", "posture"):
        for activity, _ in values[section]:
            if wanted and activity not in wanted:
                raise ctx.error(f"{section}.{activity}",
                                f"not one of sources.activities ({', '.join(sources.activities)})")
    recipe = Recipe(**values, path=source)
    _check_sensor_config(ctx, recipe)
    # the size of the run, as far as it is known without the sources (harsim generate checks it all)
    check_size(recipe, size_estimate(recipe, builtin_jobs=_builtin_jobs_at_least(recipe)))
    return recipe


def _check_sensor_config(ctx: "_Context", recipe: Recipe) -> None:
    """Build the job's KinectConfig once here: its range checks, named with the recipe's keys."""
    if not recipe.sensor.options:
        return
    from harsim.sensing.sensor import KinectConfig  # noqa: PLC0415 (heavy: numba; only when a recipe has [sensor] keys)

    kwargs = recipe.sensor.config_kwargs()
    for key, value in [("noise", kwargs["noise"]), *recipe.sensor.options]:
        try:
            KinectConfig(**{key: value})
        except (ValueError, TypeError) as exc:
            raise ctx.error(f"sensor.{key}", _without_class(str(exc), key)) from None
    try:
        recipe.sensor.kinect_config(fps=recipe.fps)
    except (ValueError, TypeError) as exc:
        raise ctx.error("sensor", _without_class(str(exc), None)) from None


def _without_class(message: str, key: str | None) -> str:
    """``"KinectConfig.p_drop must be in [0, 1), got 2.0"`` -> ``"must be in [0, 1), got 2.0"``."""
    if key is not None and message.startswith(f"KinectConfig.{key} "):
        return message[len(f"KinectConfig.{key} "):]
    return message.replace("KinectConfig.", "sensor.")


# --- The size of a run ----------------------------------------------------------------
JOB_BYTES_PER_FRAME = 32 * 1024
"""Peak memory of one job per frame of its clip (an upper estimate): measured with
tracemalloc on the simulator's synthesizer, 16 KB per frame for a fall (physics), 4 KB
for a clip without physics; doubled for what tracemalloc does not see."""
READ_BYTES_PER_FRAME = 600
"""Memory of one frame in a `read_dataset` result (float64 positions and confidences, label)."""
CAD60_BYTES_PER_LINE = 1600
"""A CAD-60 sequence file holds about 1,680 bytes per frame (1,663 at least in the real
data): its frame count is estimated as its size / this, rounded up."""


@dataclass(frozen=True)
class SizeEstimate:
    """How big a run is: jobs, frames (upper estimates) and memory, before any work."""

    jobs: int
    frames: int
    frames_per_job: int
    job_memory_bytes: int
    dataset_memory_bytes: int
    what_per_job: str  # where frames_per_job comes from, with the recipe's key names
    what_jobs: str

    def describe(self) -> str:
        return (f"{self.jobs:,} jobs, up to {self.frames:,} frames (at most {self.frames_per_job:,} per "
                f"sequence), about {self.job_memory_bytes / 2**30:.2f} GiB per job, "
                f"{self.dataset_memory_bytes / 2**30:.2f} GiB to read the dataset back")


def _builtin_frames_per_job(recipe: Recipe) -> int:
    return int(math.ceil(recipe.clips.duration_s.hi * recipe.fps / recipe.perturb.speed.lo)) + 1


def _builtin_jobs_at_least(recipe: Recipe) -> int:
    """Built-in jobs the recipe makes at least, known without the sources: every listed activity
    when the built-in clips are the only source (each must be offered), else at least one activity
    when none is listed (all of the catalogue), else none (a listed one may be CAD-60's only)."""
    src = recipe.sources
    if not src.builtin:
        return 0
    if src.activities:
        n = len(src.activities) if src.cad60 is None else 0
    else:
        n = 1
    return recipe.subjects.count * recipe.clips.per_activity * n


def size_estimate(recipe: Recipe, *, builtin_jobs: int, recorded_bytes: SequenceABC[int] = ()) -> SizeEstimate:
    """The size of a run from its job counts (no job list is built: any count is fast).

    Parameters
    ----------
    recipe : Recipe
    builtin_jobs : int
        Jobs of built-in clips (``subjects.count * clips.per_activity`` per activity).
    recorded_bytes : sequence of int
        The file size of each CAD-60 recording used (each makes
        ``clips.per_activity`` jobs).

    Returns
    -------
    SizeEstimate
        Upper estimates: each built-in clip counts ``duration_s hi * fps / speed lo``
        frames (+1), each recording its size / `CAD60_BYTES_PER_LINE` / speed lo.
    """
    per = recipe.clips.per_activity
    f_builtin = _builtin_frames_per_job(recipe) if builtin_jobs else 0
    f_rec = [int(math.ceil(b / CAD60_BYTES_PER_LINE / recipe.perturb.speed.lo)) + 1 for b in recorded_bytes]
    frames = builtin_jobs * f_builtin + per * sum(f_rec)
    longest = max([f_builtin, *f_rec])
    if f_rec and max(f_rec) > f_builtin:
        what = (f"the longest CAD-60 recording, {max(recorded_bytes):,} bytes, at perturb.speed from "
                f"{recipe.perturb.speed.lo:g}")
    else:
        what = (f"clips.duration_s up to {recipe.clips.duration_s.hi:g} s at fps {recipe.fps:g}, "
                f"perturb.speed from {recipe.perturb.speed.lo:g}")
    parts = []
    if builtin_jobs:
        parts.append(f"{builtin_jobs:,} built-in (subjects.count x clips.per_activity x activities)")
    if recorded_bytes:
        parts.append(f"{per * len(recorded_bytes):,} CAD-60 (recordings x clips.per_activity)")
    return SizeEstimate(jobs=builtin_jobs + per * len(recorded_bytes), frames=frames, frames_per_job=longest,
                        job_memory_bytes=longest * JOB_BYTES_PER_FRAME,
                        dataset_memory_bytes=frames * READ_BYTES_PER_FRAME,
                        what_per_job=what, what_jobs=" + ".join(parts) or "none")


def check_size(recipe: Recipe, est: SizeEstimate) -> None:
    """Refuse a run over `recipe.limits` (`RecipeError` naming the keys); fast for any size."""
    src = recipe.path or recipe.name
    lim = recipe.limits
    if est.jobs > lim.max_jobs:
        raise RecipeError(f"{src}: size: {est.jobs:,} jobs ({est.what_jobs}) is over limits.max_jobs = "
                          f"{lim.max_jobs:,}; lower the counts, or raise [limits] max_jobs "
                          f"(harsim generate --max-jobs)")
    if est.job_memory_bytes > lim.max_job_memory_gib * 2**30:
        raise RecipeError(f"{src}: size: one sequence of up to {est.frames_per_job:,} frames ({est.what_per_job}) "
                          f"needs about {est.job_memory_bytes / 2**30:.3g} GiB, over limits.max_job_memory_gib "
                          f"= {lim.max_job_memory_gib:g}; shorten the clips, or raise [limits] "
                          f"max_job_memory_gib (harsim generate --max-job-memory)")
    if est.frames > lim.max_frames:
        raise RecipeError(f"{src}: size: up to {est.frames:,} frames in all ({est.jobs:,} jobs of up to "
                          f"{est.frames_per_job:,} frames; about {est.dataset_memory_bytes / 2**30:.3g} GiB "
                          f"to read back) is over limits.max_frames = {lim.max_frames:,}; lower the counts "
                          f"or durations, or raise [limits] max_frames (harsim generate --max-frames)")


def _parse_views(ctx: "_Context", data: Any) -> tuple[tuple[str, View], ...]:
    """``[views."<activity>"]`` tables -> sorted (activity, View) pairs."""
    if not isinstance(data, Mapping):
        raise ctx.error("views", f"expected a table of activities, got {_describe(data)}")
    out = []
    for activity, table in data.items():
        if not str(activity).strip():
            raise ctx.error("views", "an activity name must not be empty")
        if not isinstance(table, Mapping):
            raise ctx.error(f"views.{activity}", f"expected a table, got {_describe(table)}")
        if not table:
            raise ctx.error(f"views.{activity}", "an empty view: set at least one of "
                                                 + ", ".join(f.name for f in dataclasses.fields(View)))
        out.append((str(activity), _parse_section(ctx, f"views.{activity}", View, table)))
    return tuple(sorted(out, key=lambda av: av[0]))


#: The largest posture offset a recipe may set (degrees).
MAX_POSTURE_DEG = 90.0


def _parse_posture(ctx: "_Context", data: Any) -> tuple[tuple[str, tuple[tuple[str, float], ...]], ...]:
    """``[posture."<activity>"]`` tables of hinge = degrees -> sorted (activity, sorted pairs) pairs."""
    if not isinstance(data, Mapping):
        raise ctx.error("posture", f"expected a table of activities, got {_describe(data)}")
    if not data:
        return ()
    from harsim.motion.clips import hinge_names  # noqa: PLC0415 (heavy: builds the humanoid once; only with [posture])

    hinges = hinge_names()
    out = []
    for activity, table in data.items():
        where = f"posture.{activity}"
        if not str(activity).strip():
            raise ctx.error("posture", "an activity name must not be empty")
        if not isinstance(table, Mapping) or not table:
            raise ctx.error(where, f"expected a table of hinge = degrees, got {_describe(table)}")
        pairs = []
        for hinge, deg in table.items():
            if hinge not in hinges:
                raise ctx.error(f"{where}.{hinge}", f"unknown hinge; the humanoid's: {', '.join(hinges)}")
            if isinstance(deg, bool) or not isinstance(deg, (int, float)) or not math.isfinite(deg) \
                    or abs(deg) > MAX_POSTURE_DEG:
                raise ctx.error(f"{where}.{hinge}", f"expected degrees in [-{MAX_POSTURE_DEG:g}, "
                                                    f"{MAX_POSTURE_DEG:g}], got {_describe(deg)}")
            pairs.append((str(hinge), float(deg)))
        out.append((str(activity), tuple(sorted(pairs))))
    return tuple(sorted(out, key=lambda ap: ap[0]))


def _parse_section(ctx: "_Context", name: str, cls: type, data: Mapping[str, Any]) -> Any:
    fields = {f.name: f for f in dataclasses.fields(cls) if f.metadata}
    if cls is Sensor:
        return _parse_sensor(ctx, fields, data)
    ctx.check_keys(data, fields, name)
    values = {k: ctx.value(f"{name}.{k}", f, data[k]) for k, f in fields.items() if k in data}
    obj = cls(**values)
    if cls is Sources and obj.cad60 is not None:
        _check_cad60(ctx, obj)
    return obj


def _parse_sensor(ctx: "_Context", fields: dict, data: Mapping[str, Any]) -> Sensor:
    noise = ctx.value("sensor.noise", fields["noise"], data["noise"]) if "noise" in data else 1.0
    extra = sorted(k for k in data if k != "noise")
    if not extra:
        return Sensor(noise=noise)
    config_fields = _kinect_config_fields(ctx, extra[0])
    options = []
    for key in extra:
        if key == "fps":  # one frame rate per recipe: the top-level key
            raise ctx.error("sensor.fps", "set the frame rate with the top-level fps key")
        if key not in config_fields:
            valid = ", ".join(sorted({"noise", *config_fields} - {"fps"}))
            raise ctx.error(f"sensor.{key}", f"unknown key; valid keys: {valid}")
        options.append((key, _check_like(ctx, f"sensor.{key}", data[key], config_fields[key])))
    return Sensor(noise=noise, options=tuple(options))


def _kinect_config_fields(ctx: "_Context", first_key: str) -> dict[str, Any]:
    """KinectConfig field name -> default (or None); imported lazily: the sensor module is optional here."""
    try:
        from harsim.sensing.sensor import KinectConfig  # noqa: PLC0415 (heavy: numba; optional here, see the except)
    except Exception as exc:  # a half-installed sensor module must not break reading recipes
        raise ctx.error(f"sensor.{first_key}",
                        "cannot check this sensor option: harsim.sensing.sensor.KinectConfig is not "
                        f"importable ({type(exc).__name__}: {exc}); without it only sensor.noise "
                        "may be set") from None
    if not dataclasses.is_dataclass(KinectConfig):
        raise ctx.error(f"sensor.{first_key}", "harsim.sensing.sensor.KinectConfig is not a dataclass")
    out = {}
    for f in dataclasses.fields(KinectConfig):
        if f.default is not dataclasses.MISSING:
            out[f.name] = f.default
        elif f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
            out[f.name] = f.default_factory()  # type: ignore[misc]
        else:
            out[f.name] = None
    return out


def _check_like(ctx: "_Context", key: str, value: Any, default: Any) -> Any:
    """Check a free sensor key against the type of its KinectConfig default."""
    if isinstance(value, Mapping):
        raise ctx.error(key, "expected a value, got a table")
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ctx.error(key, f"expected true or false, got {_describe(value)}")
    elif isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ctx.error(key, f"expected an int, got {_describe(value)}")
    elif isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ctx.error(key, f"expected a number, got {_describe(value)}")
        value = float(value)
    elif isinstance(default, str):
        if not isinstance(value, str):
            raise ctx.error(key, f"expected a string, got {_describe(value)}")
    elif isinstance(default, (tuple, list)) and not isinstance(value, list):
        raise ctx.error(key, f"expected a list, got {_describe(value)}")
    return _freeze(value)


def _freeze(value: Any) -> Any:
    if isinstance(value, list):
        return tuple(_freeze(v) for v in value)
    return value


def _check_cad60(ctx: "_Context", sources: Sources) -> None:
    folder = sources.cad60
    assert folder is not None
    subjects = sorted(d.name for d in folder.iterdir()
                      if d.is_dir() and (re.fullmatch(r"data\d+", d.name) or (d / LABEL_FILE).is_file()))
    if not subjects:
        raise ctx.error("sources.cad60", f"{folder}: no CAD-60 subject folder (data1, data2, ... "
                                         f"holding {LABEL_FILE})")
    missing = [s for s in sources.cad60_subjects if s not in subjects]
    if missing:
        raise ctx.error("sources.cad60_subjects", f"no subject folder {missing} in {folder}; "
                                                  f"found {subjects}")


_VAR_RE = re.compile(r"\$(?:\{(?P<braced>[A-Za-z_][A-Za-z0-9_]*)(?::-(?P<default>[^}]*))?\}"
                     r"|(?P<bare>[A-Za-z_][A-Za-z0-9_]*))")


def expand_path(text: str) -> str:
    """Expand ``$VAR``, ``${VAR}``, ``${VAR:-fallback}`` and ``~``.

    Raises
    ------
    KeyError
        A variable without fallback is not set (the variable's name).
    """
    def repl(m: re.Match) -> str:
        name = m.group("braced") or m.group("bare")
        value = os.environ.get(name)
        if value:
            return value
        if m.group("default") is not None:
            return m.group("default")
        raise KeyError(name)

    return os.path.expanduser(_VAR_RE.sub(repl, text))


class _Context:
    """Error formatting and the per-kind validators for one recipe."""

    def __init__(self, source: str, base_dir: Path) -> None:
        self.source = source
        self.base_dir = base_dir

    def error(self, key: str, message: str) -> RecipeError:
        return RecipeError(f"{self.source}: {key}: {message}" if key else f"{self.source}: {message}")

    def check_keys(self, data: Mapping[str, Any], fields: Mapping[str, Any], prefix: str) -> None:
        for key in data:
            if key not in fields:
                dotted = f"{prefix}.{key}" if prefix else str(key)
                raise self.error(dotted, f"unknown key; valid keys: {', '.join(sorted(fields))}")

    def value(self, key: str, f: dataclasses.Field, value: Any) -> Any:
        meta = f.metadata
        kind = meta["kind"]
        if kind == "str":
            if not isinstance(value, str):
                raise self.error(key, f"expected a string, got {_describe(value)}")
            return value
        if kind == "bool":
            if not isinstance(value, bool):
                raise self.error(key, f"expected true or false, got {_describe(value)}")
            return value
        if kind == "int":
            if isinstance(value, bool) or not isinstance(value, int):
                raise self.error(key, f"expected an int, got {_describe(value)}")
            self._bounds(key, value, meta)
            return value
        if kind == "float":
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise self.error(key, f"expected a number, got {_describe(value)}")
            value = float(value)
            if not math.isfinite(value):
                raise self.error(key, f"must be finite, got {value}")
            self._bounds(key, value, meta)
            return value
        if kind == "range":
            return self._range(key, value, meta)
        if kind == "path":
            return self._path(key, value)
        if kind in ("names", "subjects"):
            return self._names(key, value, subjects=kind == "subjects")
        raise AssertionError(kind)

    def _bounds(self, key: str, value: float, meta: Mapping[str, Any]) -> None:
        lo, hi, lo_open = meta["lo"], meta["hi"], meta["lo_open"]
        if lo is not None and (value <= lo if lo_open else value < lo):
            raise self.error(key, f"must be {'>' if lo_open else '>='} {lo:g}, got {value:g}")
        if hi is not None and value > hi:
            raise self.error(key, f"must be <= {hi:g}, got {value:g}")

    def _range(self, key: str, value: Any, meta: Mapping[str, Any]) -> Range:
        if not isinstance(value, list):
            raise self.error(key, f"expected a range [lo, hi] of two numbers, got {_describe(value)}")
        if len(value) != 2:
            raise self.error(key, f"empty range {value!r}: a range is two numbers [lo, hi]")
        for v in value:
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise self.error(key, f"expected a range [lo, hi] of two finite numbers, got {value!r}")
        lo, hi = float(value[0]), float(value[1])
        if lo > hi:
            raise self.error(key, f"empty range {value!r}")
        blo, bhi, lo_open = meta["lo"], meta["hi"], meta["lo_open"]
        if blo is not None and bhi is not None:
            if lo < blo or hi > bhi:
                raise self.error(key, f"range {value!r} must lie within [{blo:g}, {bhi:g}]")
        elif blo is not None and (lo <= blo if lo_open else lo < blo):
            raise self.error(key, f"range {value!r} must lie {'above' if lo_open else 'at or above'} {blo:g}")
        return Range(lo, hi)

    def _path(self, key: str, value: Any) -> Path | None:
        if not isinstance(value, str):
            raise self.error(key, f"expected a folder path string (or \"\"), got {_describe(value)}")
        if not value.strip():
            return None
        try:
            expanded = expand_path(value)
        except KeyError as exc:
            raise self.error(key, f"environment variable {exc.args[0]} is not set (in {value!r}); "
                                  f"set it or write a path") from None
        path = Path(expanded)
        if not path.is_absolute():
            path = self.base_dir / path
        path = path.resolve()
        if not path.is_dir():
            shown = f"{path} (from {value!r})" if expanded != str(path) or value != expanded else str(path)
            raise self.error(key, f"folder not found: {shown}")
        return path

    def _names(self, key: str, value: Any, *, subjects: bool) -> tuple[str, ...]:
        if not isinstance(value, list):
            raise self.error(key, f"expected a list of names, got {_describe(value)}")
        out = []
        for v in value:
            if subjects and isinstance(v, int) and not isinstance(v, bool):
                v = f"data{v}"
            if not isinstance(v, str) or not v.strip():
                raise self.error(key, f"expected non-empty names{' or subject numbers' if subjects else ''}, "
                                      f"got {v!r}")
            if v in out:
                raise self.error(key, f"{v!r} is listed twice")
            out.append(v)
        return tuple(out)


def _describe(value: Any) -> str:
    return f"{value!r} ({type(value).__name__})"
