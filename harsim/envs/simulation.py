"""Performing a `harsim.envs.scenario.Scenario`: `simulate` returns the Kinect `Sequence` with
per-frame labels, the humanoid's qpos and the camera, with the same clips, perturbations,
physics and sensor model as the datasets (`harsim.datasets.synth`). `ScenarioCache` keeps
simulated scenarios (LRU in memory, optionally on disk under `scenario_cache_dir`, keyed by
`SIM_VERSION`) so that repeated environment resets are cheap.

Simulation (`simulate`)
-----------------------
One body (drawn from the recipe's ``[subjects]``) and one camera and
handedness (one `harsim.motion.perturb.Perturbation` drawn for the scenario) for the
whole stream. Per segment a `Perturbation` is drawn as for a dataset clip
(speed, time warp, amplitude, style noise, heading); its placement is replaced
by continuity: `harsim.motion.motions.play` -> `harsim.motion.perturb.apply` (``place=False``)
-> a rigid move: a clip made for a piece of furniture the plan has (seat
clips, table clips) is put in that piece's frame (`Furniture.anchor`: the
sitting spot, the standing spot at the table); otherwise the clip starts where
the last one ended (position exactly, heading facing the camera plus the
drawn heading, or the previous heading for seated activities and falls, or
toward the destination for walks, or for getting up along the body left on
the floor) -> an offset blend: the difference between the previous clip's
last pose and this clip's first pose (hinges, root height, root orientation)
decays to zero with a minimum-jerk profile over 0.4 s, longer when a joint has
far to go (at 0.8 m/s on average, at most 1.5 s; `blend_frames`), so that the
stream has no jump at a boundary.
Walks are stretched (within x0.6 - x1.6) to end at their destination.
Falls are handed over to physics as in `harsim.datasets.synth`
(`harsim.motion.physics.simulate_fall`; ``mode="faint"`` for the faint) in the room
with the plan's furniture and walls (`harsim.motion.physics.place_furniture`), so a
person sliding off a chair is on the chair until she slips, and a fall may
hit a piece; physics stops once the person has lain still for 0.5 s (the
rest holds that pose). Then forward kinematics, occlusion by ray casts
against the body and the plan's furniture (`harsim.sensing.occlusion.StaticGeoms`)
and the Kinect model, as `harsim.datasets.synth.observe` does.

Seat clips keep their authored seat height (sitting down and standing up are
authored on the 0.46 m chair, so on the 0.42 m couch the pelvis is up to 4 cm
off during them). Previews (`harsim.envs.env`, `harsim.envs.render.Renderer`) draw the
scene's own furniture only when asked; `harsim.motion.physics.place_furniture(
renderer.model, scenario.layout)` moves it to the plan.

Drawn pushes of the recipe (``push_probability``) are not applied in
scenarios: a push that fells the person mid-scenario would cut the plan
short (daily-living has none).

Everything is deterministic: the same scenario, recipe and noise give the same
stream bit for bit (``rng=None`` derives the generator from ``scenario.seed``).
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import hashlib
import json
import math
import os
import threading
from collections.abc import Mapping
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from recognizer.skeleton import Sequence

from harsim.datasets import synth, variation
from harsim.datasets.recipe import Recipe, load_recipe, parse_recipe
from harsim.envs.scenario import FALLING, GETTING_UP, SEATS, WALK_CLIP, WALKING, Furniture, Scenario, Segment, facing_camera
from harsim.motion import clips, motions, perturb, physics
from harsim.motion.trajectory import Motion
from harsim.paths import cache_dir, data_path
from harsim.sensing.occlusion import StaticGeoms
from harsim.world.body import shared_body
from harsim.world.camera import CameraPose

__all__ = [
    "SimulatedScenario", "ScenarioCache", "simulate", "simulate_cached", "resolve_recipe", "json_default",
    "blend_frames", "scenario_cache_dir", "DEFAULT_RECIPE", "SIM_VERSION",
]

#: The settings a scenario is simulated with by default.
DEFAULT_RECIPE = data_path("datasets/daily-living.toml")
#: Bumped whenever `simulate` changes what it produces (invalidates disk caches).
#: 2: furniture in the plan (physics, ray casts), more falls, getting up, look-alikes.
#: 3: physics steps of 3.70 ms instead of 1.96 ms (`harsim.motion.physics.TrackSettings.timestep`).
SIM_VERSION = 3
_FALL_LEAD_S = (0.3, 0.7)            # standing time of the fall segment before the push
_SIM_STREAM = 0x5CE7A210             # derives simulate's generator from the scenario seed


class SimulatedScenario(NamedTuple):
    """What `simulate` returns: the Kinect stream, the humanoid's qpos (T, nq) and the camera."""

    sequence: Sequence
    qpos: np.ndarray
    camera: CameraPose


def resolve_recipe(recipe_or_settings) -> Recipe:
    """A `Recipe` from a Recipe, a recipe path, a dict of recipe sections or None (datasets/daily-living.toml)."""
    if recipe_or_settings is None:
        return _default_recipe()
    if isinstance(recipe_or_settings, Recipe):
        return recipe_or_settings
    if isinstance(recipe_or_settings, (str, os.PathLike)):
        return _load_recipe_cached(str(Path(recipe_or_settings).resolve()))
    if isinstance(recipe_or_settings, Mapping):
        data = {"name": "scenario", "seed": 0, **recipe_or_settings}
        return parse_recipe(data, source="scenario settings")
    raise TypeError(f"expected a Recipe, a recipe path, a settings dict or None, got {type(recipe_or_settings).__name__}")


@functools.lru_cache(maxsize=8)
def _load_recipe_cached(path: str) -> Recipe:
    return load_recipe(path)


def _default_recipe() -> Recipe:
    return _load_recipe_cached(str(DEFAULT_RECIPE))


def _yaw(quat: np.ndarray) -> float:
    f = perturb.forward_xy(np.asarray(quat, dtype=float))
    return math.atan2(float(f[1]), float(f[0]))


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of (..., 4) wxyz quaternions."""
    w1, v1 = a[..., :1], a[..., 1:]
    w2, v2 = b[..., :1], b[..., 1:]
    return np.concatenate([w1 * w2 - np.sum(v1 * v2, axis=-1, keepdims=True),
                           w1 * v2 + w2 * v1 + np.cross(v1, v2)], axis=-1)


def _min_jerk(u: np.ndarray) -> np.ndarray:
    return u ** 3 * (10.0 - 15.0 * u + 6.0 * u * u)


def blend_frames(body, prev: np.ndarray, first: np.ndarray, fps: float, *, base_s: float = 0.4,
                 max_s: float = 1.5, speed_mps: float = 0.8) -> int:
    """Frames over which the offset between two poses decays.

    0.4 s, or longer when a joint has far to go: the largest distance between
    the 15 joints of ``prev`` and ``first`` (turns included) covered at
    ``speed_mps`` on average (the min-jerk peak is 1.9 times that); at most ``max_s``.
    """
    dist = float(np.linalg.norm(body.joints(prev) - body.joints(first), axis=1).max())
    s = min(max(base_s, dist / speed_mps), max_s)
    return max(1, int(round(s * fps)))


def _blend(prev: np.ndarray, q: np.ndarray, n_blend: int) -> np.ndarray:
    """``q`` with the offset (prev - q[0]) added and decayed to 0 over ``n_blend`` frames (min-jerk).

    Hinges and the root position take a linear offset; the root orientation a
    world-frame rotation offset (axis-angle scaled), so the pose starts exactly
    one smooth step away from ``prev``.
    """
    out = q.copy()
    nb = min(n_blend, len(q))
    r = 1.0 - _min_jerk((np.arange(nb) + 1.0) / (n_blend + 1.0))       # remaining share of the offset
    lin = np.r_[0, 1, 2, np.arange(7, q.shape[1])]
    out[:nb, lin] += r[:, None] * (prev[lin] - q[0, lin])
    d = _quat_mul(prev[3:7], q[0, 3:7] * np.array([1.0, -1.0, -1.0, -1.0]))
    if d[0] < 0:
        d = -d
    s = float(np.linalg.norm(d[1:]))
    if s > 1e-12:
        axis = d[1:] / s
        half = math.atan2(s, float(d[0])) * r                          # half-angles per frame
        rot = np.concatenate([np.cos(half)[:, None], np.sin(half)[:, None] * axis[None, :]], axis=1)
        quat = _quat_mul(rot, out[:nb, 3:7])
        out[:nb, 3:7] = quat / np.linalg.norm(quat, axis=1, keepdims=True)
    return out


def _piece_for(clip: clips.Clip, scenario: Scenario) -> Furniture | None:
    """The piece of the plan a furniture clip is performed at (a seat clip on the other seat if need be)."""
    if clip.furniture in SEATS:
        return scenario.piece(clip.furniture) or next((f for f in scenario.furniture if f.kind in SEATS), None)
    if clip.furniture == "table":
        return scenario.piece("table")
    return None


def _body_axis(body, q: np.ndarray) -> float:
    """Heading (rad) in the floor plane of the hips -> neck direction of one pose (for a person lying down)."""
    X = body.joints(q)
    v = X[1, :2] - 0.5 * (X[7, :2] + X[9, :2])       # NECK - mid-hip
    if float(np.hypot(*v)) < 1e-6:
        return _yaw(q[3:7])
    return math.atan2(float(v[1]), float(v[0]))


def _segment_motion(seg: Segment, scenario: Scenario, recipe: Recipe, body, p0: perturb.Perturbation,
                    g: np.random.Generator, prev: np.ndarray | None, xy: np.ndarray, yaw_prev: float | None
                    ) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """qpos (n, nq), labels (n,) and facts of one segment, continuing from ``prev`` (the last pose)."""
    fps = scenario.fps
    clip = clips.get_clip(seg.clip)
    n = seg.n_frames
    g_play, g_pert, g_misc, g_phys = g.spawn(4)
    shape = body.shape
    p = variation.draw(recipe.perturb, recipe.subjects, recipe.camera, g_pert, shape=shape)
    p = p.replace(mirror=p0.mirror, start_phase=0.0, pushes=())   # one handedness; continuity places it
    is_fall = clip.physics == "fall"
    lead_s = float(g_misc.uniform(*_FALL_LEAD_S))
    if not clip.looping and not is_fall:                            # one-shot: always completed
        p = p.replace(speed=max(p.speed, clip.duration * fps / n))
    extra = clip.duration if is_fall else 0.0
    mo = motions.play(clip, body, (n + 2) * p.speed / fps + extra + 0.1, g_play, fps=fps)
    mo = perturb.apply(mo, p, body=body, loop=False, reshape=False, place=False)
    q = mo.qpos
    if is_fall:                                                     # keep lead_s of standing before the push
        push_frame = float((mo.meta.get("physics") or {}).get("push_time_s", clip.push_time)) / p.speed * fps
        q = q[max(0, int(round(push_frame - lead_s * fps))):]
    if len(q) < n:
        q = np.concatenate([q, np.repeat(q[-1:], n - len(q), axis=0)])
    q = q[:n].copy()

    # rigid move: at the furniture the clip uses, else start where the last segment ended, heading by the rules
    piece = _piece_for(clip, scenario)
    dest = np.asarray(scenario.places[seg.place], dtype=float)
    if piece is not None:                                           # the clip's frame is the piece's anchor
        origin, yaw_a, _ = piece.anchor()
        q = perturb.rigid(q, np.zeros(2), yaw_a, origin)
    elif seg.activity == WALKING and clip.name == WALK_CLIP:
        disp = q[-1, :2] - q[0, :2]
        travel = math.atan2(float(disp[1]), float(disp[0])) if np.linalg.norm(disp) > 1e-6 else _yaw(q[0, 3:7])
        target = math.atan2(float(dest[1] - xy[1]), float(dest[0] - xy[0]))
        q = perturb.rigid(q, q[0, :2], target - travel, xy)
        walked = float(np.linalg.norm(q[-1, :2] - xy))
        if walked > 1e-6:
            ratio = float(np.clip(np.linalg.norm(dest - xy) / walked, 0.6, 1.6))
            q[:, :2] = xy + (q[:, :2] - xy) * ratio
    elif seg.activity == GETTING_UP and prev is not None:           # lie along the body left on the floor
        q = perturb.rigid(q, q[0, :2], _body_axis(body, prev) - _body_axis(body, q[0]), xy)
    else:
        keep = yaw_prev is not None and (clip.posture == "sitting" or is_fall)
        target = yaw_prev if keep else facing_camera(xy, p.heading_deg)
        q = perturb.rigid(q, q[0, :2], target - _yaw(q[0, 3:7]), xy)
    n_blend = 0
    if prev is not None:
        n_blend = min(blend_frames(body, prev, q[0], fps), max(1, n // 2))
        q = _blend(prev, q, n_blend)
    q = body.clip(q)
    labels = np.full(n, seg.activity, dtype=object)
    facts: dict[str, Any] = {"blend_frames": int(n_blend), "speed": float(p.speed),
                             "heading_deg": float(p.heading_deg)}
    if piece is not None:
        facts["furniture"] = piece.kind
    if is_fall:
        fall_in = Motion(q, fps, shape=shape, labels=labels, activity=FALLING,
                         meta={"physics": {"mode": "fall", "push_time_s": lead_s,
                                           "push_direction_deg": clip.push_direction_deg}})
        layout = scenario.layout
        if clip.posture == "sitting" and not any(k in SEATS for k in layout):
            layout = {**layout, **synth.seat_under(fall_in, clip.furniture)}  # no seat in the plan: one under her
        sim = _fall(fall_in, clip, g_phys, layout)
        q, labels = sim.qpos, np.asarray(sim.labels, dtype=object)
        info = sim.meta["simulation"]
        facts.update({"fall_type": clip.name, "fall_mode": clip.fall_mode,
                      "fall_onset_frame": info["fall_onset_frame"], "fall_onset_s": info["fall_onset_s"],
                      "on_floor": bool(info["on_floor"]), "time_to_floor_s": info["time_to_floor_s"],
                      "fall_cause": info["fall_cause"]})
    return q, labels, facts


def _fall(motion: Motion, clip: clips.Clip, rng: np.random.Generator, layout) -> Motion:
    """The hand-over to physics (as `harsim.datasets.synth`): the push at the clip's time and direction (+- 30 deg; a
    faint topples to any side), in the room with the plan's furniture (bare floor and walls when it has none)."""
    spread = 180.0 if clip.fall_mode == "faint" else 30.0
    direction = clip.push_direction_deg + float(rng.uniform(-spread, spread))
    t_push = float(motion.meta["physics"]["push_time_s"])
    return physics.simulate_fall(motion, rng, direction_deg=direction, t_push=t_push, mode=clip.fall_mode,
                                 duration_s=motion.duration, fps=motion.fps,
                                 furniture=dict(layout) if layout else False, rest_stop_s=physics.REST_STOP_S)


def simulate(scenario: Scenario, recipe_or_settings=None, rng: np.random.Generator | None = None, *,
             noise: float = 1.0) -> SimulatedScenario:
    """Perform a scenario and observe it with the Kinect model (see the module docstring).

    Parameters
    ----------
    scenario : Scenario
    recipe_or_settings : Recipe, path to a recipe TOML, dict of recipe sections, or None
        Subjects, perturbations, camera and sensor settings (default
        datasets/daily-living.toml); a dict is parsed as a recipe's sections.
    rng : numpy.random.Generator, optional
        Default: derived from ``scenario.seed`` (what `ScenarioCache` relies on).
    noise : float, default=1.0
        Factor on the recipe's sensor ``noise`` (0 = exact joint positions;
        visibility, latency and drops are unchanged). The body, the motion and
        the random draws do not depend on it.

    Returns
    -------
    SimulatedScenario
        ``sequence``: T frames at ``scenario.fps`` with per-frame labels and
        ``meta["segments"]`` (each segment with its frames, clip, place, blend
        and, for a fall, the physics outcome: ``fall_onset_frame`` in stream
        frames, ``on_floor``), ``meta["fall_onset_frame"]`` (or None),
        ``meta["body_shape"]``, ``meta["scenario"]``, ``meta["sensor"]``;
        ``qpos`` (T, nq); ``camera``.
    """
    if not isinstance(scenario, Scenario):
        raise TypeError(f"simulate: expected a Scenario, got {type(scenario).__name__}")
    if not (math.isfinite(noise) and noise >= 0):
        raise ValueError(f"simulate: noise must be >= 0, got {noise!r}")
    recipe = resolve_recipe(recipe_or_settings)
    if rng is None:
        rng = np.random.default_rng([scenario.seed, _SIM_STREAM])
    g_body, g_person, g_segs, g_sensor = rng.spawn(4)
    base = variation.draw_shape(recipe.subjects, rng=g_body)
    p0 = variation.draw(recipe.perturb, recipe.subjects, recipe.camera, g_person, shape=base)
    shape = perturb.body_shape(p0)
    body = shared_body(shape)
    camera = perturb.camera_pose(p0)

    xy = np.asarray(scenario.places[scenario.start_place], dtype=float)
    prev: np.ndarray | None = None
    yaw_prev: float | None = None
    parts, label_parts, seg_meta = [], [], []
    fall_onset = None
    for seg, g in zip(scenario.segments, g_segs.spawn(len(scenario.segments))):
        q, labels, facts = _segment_motion(seg, scenario, recipe, body, p0, g, prev, xy, yaw_prev)
        if facts.get("fall_onset_frame") is not None:
            facts["fall_onset_frame"] = seg.start + int(facts["fall_onset_frame"])
            if fall_onset is None:
                fall_onset = facts["fall_onset_frame"]
        seg_meta.append({**seg.to_dict(), "xy_start": [float(v) for v in q[0, :2]],
                         "xy_end": [float(v) for v in q[-1, :2]], **facts})
        parts.append(q)
        label_parts.append(labels)
        prev, xy, yaw_prev = q[-1], q[-1, :2].copy(), _yaw(q[-1, 3:7])
    qpos = np.concatenate(parts)
    labels = np.concatenate(label_parts)

    # forward kinematics -> self-occlusion -> Kinect, as for dataset clips
    config = recipe.sensor.kinect_config(noise_factor=noise)
    meta = {"scenario": scenario.to_dict(), "segments": seg_meta, "fall_onset_frame": fall_onset,
            "body_shape": dataclasses.asdict(shape), "mirrored": bool(p0.mirror), "noise": float(noise),
            "recipe": recipe.name}
    static = StaticGeoms.from_layout(scenario.layout) if scenario.furniture else None
    seq = synth.observe(body, qpos, camera, config, g_sensor, labels=labels, fps=scenario.fps, meta=meta,
                        static=static)
    return SimulatedScenario(seq, qpos, camera)


# --------------------------------------------------------------------------- cache
def _freeze(sim: SimulatedScenario) -> SimulatedScenario:
    for a in (sim.sequence.positions, sim.sequence.confidence, sim.sequence.labels, sim.qpos):
        a.setflags(write=False)
    return sim


def json_default(v):
    """``json.dumps(default=...)`` for numpy scalars and arrays (scenario metadata)."""
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    raise TypeError(f"not JSON-able: {type(v).__name__}")


class ScenarioCache:
    """Simulated scenarios keyed by (scenario, noise, settings): LRU in memory, optionally on disk.

    Parameters
    ----------
    maxsize : int, default=16
        Scenarios kept in memory (a 60 s scenario is about 1.2 MB).
    directory : path, optional
        Also keep them as .npz files there (e.g. `scenario_cache_dir`); a file is
        written atomically and read back when the memory misses. The key holds
        `SIM_VERSION`, so files of an older simulation are never used.

    The arrays of a cached result are read-only: they are shared by every get.
    """

    def __init__(self, maxsize: int = 16, directory: str | os.PathLike | None = None) -> None:
        if maxsize < 1:
            raise ValueError(f"ScenarioCache: maxsize must be >= 1, got {maxsize!r}")
        self.maxsize = int(maxsize)
        self.directory = None if directory is None else Path(directory)
        self._items: collections.OrderedDict[str, SimulatedScenario] = collections.OrderedDict()
        self._lock = threading.Lock()
        self.hits = self.misses = 0

    def __len__(self) -> int:
        return len(self._items)

    def clear(self) -> None:
        with self._lock:
            self._items.clear()

    @staticmethod
    def key(scenario: Scenario, recipe: Recipe, noise: float, library: str | None = None) -> str:
        """The cache key of a plan simulated with ``recipe`` at ``noise``; ``library``: the clip library's
        fingerprint when the caller keys many plans at once (default: looked up)."""
        library = clips.library_fingerprint() if library is None else library
        text = json.dumps([scenario.key, float(noise), recipe.fingerprint(), SIM_VERSION, library])
        return hashlib.sha256(text.encode("utf-8")).hexdigest()[:24]

    def get(self, scenario: Scenario, recipe_or_settings=None, *, noise: float = 1.0) -> SimulatedScenario:
        """The simulated scenario (`simulate` with ``rng=None``), from the cache when it has it."""
        recipe = resolve_recipe(recipe_or_settings)
        k = self.key(scenario, recipe, noise)
        with self._lock:
            if k in self._items:
                self._items.move_to_end(k)
                self.hits += 1
                return self._items[k]
        sim = self._read(k) if self.directory is not None else None
        if sim is None:
            self.misses += 1
            sim = simulate(scenario, recipe, noise=noise)
            if self.directory is not None:
                self._write(k, sim)
        else:
            self.hits += 1
        sim = _freeze(sim)
        with self._lock:
            self._items[k] = sim
            self._items.move_to_end(k)
            while len(self._items) > self.maxsize:
                self._items.popitem(last=False)
        return sim

    def _path(self, k: str) -> Path:
        return self.directory / f"{k}.npz"

    def _write(self, k: str, sim: SimulatedScenario) -> None:
        seq = sim.sequence
        self.directory.mkdir(parents=True, exist_ok=True)
        tmp = self.directory / f".{k}.{os.getpid()}.{threading.get_ident()}.tmp.npz"
        np.savez(tmp, positions=seq.positions, confidence=seq.confidence, labels=seq.labels.astype(str),
                 qpos=sim.qpos, fps=np.array(seq.fps), camera=np.array(json.dumps(sim.camera.to_dict())),
                 meta=np.array(json.dumps(seq.meta, default=json_default)))
        os.replace(tmp, self._path(k))

    def _read(self, k: str) -> SimulatedScenario | None:
        path = self._path(k)
        if not path.is_file():
            return None
        try:
            with np.load(path, allow_pickle=False) as f:
                seq = Sequence(positions=f["positions"], confidence=f["confidence"], fps=float(f["fps"]),
                               labels=f["labels"].astype(object), meta=json.loads(str(f["meta"])))
                return SimulatedScenario(seq, np.array(f["qpos"]), CameraPose.from_dict(json.loads(str(f["camera"]))))
        except (OSError, ValueError, KeyError):
            return None                   # a damaged file is simulated again (and rewritten)


#: The process-wide cache `simulate_cached` uses (memory only unless ``disk=True``).
_CACHE = ScenarioCache()
_DISK_CACHE: ScenarioCache | None = None


def scenario_cache_dir() -> Path:
    """Where `ScenarioCache` keeps simulated scenarios on disk when asked to: ``harsim.paths.cache_dir("scenarios")``."""
    return cache_dir("scenarios")


def simulate_cached(scenario: Scenario, recipe_or_settings=None, *, noise: float = 1.0,
                    disk: bool = False) -> SimulatedScenario:
    """`simulate` through the process-wide `ScenarioCache` (and `scenario_cache_dir` with ``disk=True``)."""
    global _DISK_CACHE
    if disk:
        if _DISK_CACHE is None:
            _DISK_CACHE = ScenarioCache(directory=scenario_cache_dir())
        return _DISK_CACHE.get(scenario, recipe_or_settings, noise=noise)
    return _CACHE.get(scenario, recipe_or_settings, noise=noise)
