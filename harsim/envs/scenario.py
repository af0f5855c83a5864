"""Scenarios: one person performs a labelled sequence of activities with natural transitions.

A `Scenario` is the plan: segments (activity, clip, first and end frame, place)
at 30 Hz, the places of the room the person uses (world xy, the Kinect at the
origin looking along +x, as in `harsim.motion.perturb`), the furniture (`Furniture`:
a chair or a couch at the seat, a table where it is used) and a seed.
`draw_scenario` draws a plausible plan; `harsim.envs.simulation.simulate` performs it.

Ordering rules (`draw_scenario`)
--------------------------------
* The person starts standing at a place, or (``walk_in_probability``) walks
  in from outside the field of view to the first place.
* ``walking`` always moves the person from one place to another (straight,
  the built-in ``walking`` clip); the places are drawn in the Kinect's view
  (1.8 - 3.4 m away, the whole body inside the horizontal field of view),
  at least 0.9 m apart.
* Seated activities (clips with ``posture = "sitting"``) only happen between
  ``sitting down`` and ``standing up``, at the seat place; when the person is
  elsewhere, a walk to the seat comes first. A seated run holds
  ``seated_run`` activities (1-2 by default). ``lying down`` (onto the couch)
  also starts standing at the seat place; the person lies there for
  ``segment_s`` and then stands up, or stays to the end of the stream.
* A fall (with ``fall_probability``; its type is the clip, drawn among the
  fall clips by ``clip_weights``: forward, backward, sideways, a faint, or
  sliding off a chair) starts standing, or for ``falling-from-chair`` seated
  on the chair (a seated run that ends in the fall instead of standing up).
  A standing fall happens at a place no furniture serves when there is one
  (the person walks to the one farthest from the furniture first). Physics takes over
  (`harsim.motion.physics.simulate_fall`) and every frame of the fall and of lying on
  the floor is labelled ``falling``. Then either (``get_up_probability``)
  after 2-4 s on the floor (``fall_lying_s``) a ``getting up`` segment (the
  kinematic ``getting-up`` clip, blended from wherever physics left the body)
  and more activities follow (the fall starts at ``fall_at`` of the stream),
  or the person lies still until the end (``fall_s``: 7-10 s in all, up to
  3.5 s more when the walk away from the furniture was not needed; so that
  an unanswered fall can time out in `harsim.envs.env`).
* No activity follows itself (an only choice goes on instead); looping
  activities last ``segment_s`` (4-10 s), one-shot clips (sitting down,
  standing up, getting up) their authored length at a drawn speed.
* `LOOK_ALIKES` (lying down on the couch, sitting down, among whose clips is
  ``sitting-down-hard``, picking up an object, tying a shoe, jumping) are
  ordinary activities; ``Transitions(weights={a: w for a in LOOK_ALIKES})``
  makes them common (``clip_weights`` favours a clip, e.g. the hard sit).

Listing ``activities`` restricts what may be chosen; sitting down and standing
up are added whenever a seated activity is allowed (they are how one gets
there; standing up also for lying down), and dropped when none is. Without
``walking`` there is one place, which is also the seat; without any standing
activity, ``still`` fills the time before a fall.

Furniture (``Transitions(furniture=True)``, the default)
--------------------------------------------------------
The seat is a chair or a couch, drawn by the weights of what the plan may do
on each (chair: drinking water, working on computer; couch: relaxing,
talking, phoning, lying down); seated activities use the clips made for that
seat (sitting down and standing up serve both). It stands so that its
sitting spot is 0.33 m behind the seat place (where sitting down starts),
facing the camera within +-35 deg. A desk (the table, 0.7 m in front of the
chair, as in models/scene.xml) comes with a chair when working on computer is
possible; otherwise clips performed at a table (cooking) happen only at a
table place of their own, the person facing the table and the camera (+-30
deg). Places the furniture does not serve keep 0.35 m from it. Pieces the
stream never uses are left out. ``furniture=False`` plans none: the person
sits on an invisible seat and falls on the bare floor (`SIM_VERSION` 1).
Walks go straight and may cross furniture (kinematics does not collide).

Everything is deterministic: the same seed gives the same plan.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
from collections.abc import Mapping, Sequence as SequenceABC
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from harsim.datasets import synth
from harsim.motion import clips, physics

__all__ = [
    "Segment", "Scenario", "Furniture", "Transitions", "draw_scenario", "catalogue", "facing_camera", "WALKING",
    "FALLING", "SITTING_DOWN", "STANDING_UP", "LYING_DOWN", "GETTING_UP", "LOOK_ALIKES", "SEATS",
]


WALKING = "walking"
FALLING = "falling"
SITTING_DOWN = "sitting down"
STANDING_UP = "standing up"
LYING_DOWN = "lying down"
GETTING_UP = "getting up"
#: Everyday activities that fool fall detectors (issue 7): lying down on the couch, sitting down
#: (hard: the ``sitting-down-hard`` clip), bending to pick something up, kneeling to tie a shoe, jumping.
LOOK_ALIKES: tuple[str, ...] = (LYING_DOWN, SITTING_DOWN, "picking up object", "tying shoe", "jumping")
#: The clip that carries the person between places (straight walk).
WALK_CLIP = "walking"
#: Furniture a person sits on (`Furniture.kind`); the table is the third piece.
SEATS = ("chair", "couch")
#: Seated activities done at a table in front of the chair (a desk).
DESK_ACTIVITIES = synth.DESK_ACTIVITIES

_PLACE_DISTANCE_M = (1.8, 3.4)       # from the camera, inside the Kinect's 0.8-4 m
_PLACE_MARGIN_M = 0.5                # body half-width + slack inside the field of view
_PLACE_SPACING_M = 0.9
_ENTRANCE_OUTSIDE_M = 0.8            # how far outside the field of view a walk-in starts
_FOVX = 2.0 * math.atan(640 / 480 * math.tan(math.radians(43.0) / 2.0))  # CameraPose defaults
_FALL_TO_FLOOR_S = 1.8               # planned: fall segment start to the floor (lead + onset to floor)
_SEAT_HEADING_DEG = 35.0             # a seat faces the camera within +- this
_TABLE_HEADING_DEG = 30.0            # the person at the (kitchen) table faces the camera within +- this
_SEAT_FRONT_M = 0.33                 # the seat place: this far in front of the sitting spot (sitting-down's start)
_FOOTPRINT_MARGIN_M = 0.35           # a place keeps this far from furniture it does not serve


# --------------------------------------------------------------------------- the plan
@dataclass(frozen=True)
class Segment:
    """One activity of a scenario: frames ``start`` (inclusive) to ``end`` (exclusive).

    ``place`` indexes `Scenario.places`: where the activity happens, or for a
    walk its destination.
    """

    activity: str
    clip: str
    start: int
    end: int
    place: int = 0

    def __post_init__(self) -> None:
        for name in ("start", "end", "place"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                raise TypeError(f"Segment.{name} must be an int, got {v!r}")
            object.__setattr__(self, name, int(v))
        if not 0 <= self.start < self.end:
            raise ValueError(f"Segment {self.activity!r}: needs 0 <= start < end, got {self.start}, {self.end}")

    @property
    def n_frames(self) -> int:
        return self.end - self.start

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class Furniture:
    """A piece of the room's furniture where the plan puts it.

    ``kind`` is one of `harsim.motion.physics.FURNITURE_BODIES` (chair, table,
    couch: the geometry of models/scene.xml); ``x``, ``y`` (m) and ``yaw_deg``
    the world pose of its body frame (yaw 0 = as in the scene, where chair and
    couch face -x); ``place`` the index of the place it serves (the seat
    place, the table place).
    """

    kind: str
    x: float
    y: float
    yaw_deg: float = 0.0
    place: int = 0

    def __post_init__(self) -> None:
        if self.kind not in physics.FURNITURE_BODIES:
            raise ValueError(f"Furniture.kind must be one of {physics.FURNITURE_BODIES}, got {self.kind!r}")
        for name in ("x", "y", "yaw_deg"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) \
                    or not math.isfinite(float(v)):
                raise ValueError(f"Furniture.{name} must be a finite number, got {v!r}")
            object.__setattr__(self, name, float(v))
        if isinstance(self.place, bool) or not isinstance(self.place, (int, np.integer)):
            raise TypeError(f"Furniture.place must be an int, got {self.place!r}")
        object.__setattr__(self, "place", int(self.place))

    @property
    def pose(self) -> tuple[float, float, float]:
        """(x, y, yaw_deg): the layout entry `harsim.motion.physics.place_furniture` takes."""
        return (self.x, self.y, self.yaw_deg)

    def anchor(self) -> tuple[np.ndarray, float, float | None]:
        """The clip frame of this piece: origin (x, y), yaw (rad), seat height (m) or None (`clips.FURNITURE`)."""
        return clips.furniture_anchor_at(self.kind, self.pose)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class Scenario:
    """A planned stream: contiguous segments from frame 0, the places used, the furniture, the fps and a seed.

    Parameters
    ----------
    segments : tuple of Segment
        Contiguous, starting at frame 0.
    fps : float, default=30.0
    seed : int
        Seeds `simulate` (the body, the perturbations, the physics, the sensor).
    places : tuple of (x, y)
        World positions (m) of the places; the Kinect is at the origin looking along +x.
    start_place : int
        Where the person stands at frame 0.
    seat : int
        The place where the person sits (stands before sitting down).
    furniture : tuple of Furniture, default ()
        The pieces in the room, at most one of each kind (none: the person
        sits on an invisible seat and falls on the bare floor, as before
        `SIM_VERSION` 2).
    """

    segments: tuple[Segment, ...]
    fps: float = 30.0
    seed: int = 0
    places: tuple[tuple[float, float], ...] = ((2.5, 0.0),)
    start_place: int = 0
    seat: int = 0
    furniture: tuple[Furniture, ...] = ()

    def __post_init__(self) -> None:
        segs = tuple(s if isinstance(s, Segment) else Segment(**s) for s in self.segments)
        if not segs:
            raise ValueError("Scenario: needs at least one segment")
        t = 0
        for i, s in enumerate(segs):
            if s.start != t:
                raise ValueError(f"Scenario: segment {i} ({s.activity!r}) starts at frame {s.start}, expected {t}")
            t = s.end
        places = tuple((float(x), float(y)) for x, y in self.places)
        for name in ("start_place", "seat"):
            if not 0 <= getattr(self, name) < len(places):
                raise ValueError(f"Scenario.{name}={getattr(self, name)} is not a place index (0..{len(places) - 1})")
        for i, s in enumerate(segs):
            if not 0 <= s.place < len(places):
                raise ValueError(f"Scenario: segment {i} has place {s.place}, there are {len(places)} places")
        if not (math.isfinite(self.fps) and self.fps > 0):
            raise ValueError(f"Scenario.fps must be positive, got {self.fps!r}")
        furn = tuple(f if isinstance(f, Furniture) else Furniture(**f) for f in self.furniture)
        kinds = [f.kind for f in furn]
        if len(set(kinds)) != len(kinds):
            raise ValueError(f"Scenario.furniture: at most one piece of each kind, got {kinds}")
        for f in furn:
            if not 0 <= f.place < len(places):
                raise ValueError(f"Scenario.furniture: the {f.kind} serves place {f.place}, "
                                 f"there are {len(places)} places")
        object.__setattr__(self, "segments", segs)
        object.__setattr__(self, "places", places)
        object.__setattr__(self, "furniture", furn)
        object.__setattr__(self, "fps", float(self.fps))
        object.__setattr__(self, "seed", int(self.seed))

    @property
    def n_frames(self) -> int:
        return self.segments[-1].end

    @property
    def duration_s(self) -> float:
        return self.n_frames / self.fps

    @property
    def activities(self) -> tuple[str, ...]:
        return tuple(s.activity for s in self.segments)

    @property
    def layout(self) -> dict[str, tuple[float, float, float]]:
        """The furniture as a layout: kind -> (x, y, yaw_deg) (`harsim.motion.physics.place_furniture`)."""
        return {f.kind: f.pose for f in self.furniture}

    def piece(self, kind: str) -> Furniture | None:
        """The piece of furniture of ``kind``, or None."""
        return next((f for f in self.furniture if f.kind == kind), None)

    def labels(self) -> np.ndarray:
        """(T,) object array: the activity of each frame."""
        return np.repeat(np.array(self.activities, dtype=object), [s.n_frames for s in self.segments])

    def segment_index(self) -> np.ndarray:
        """(T,) int array: the segment of each frame."""
        return np.repeat(np.arange(len(self.segments)), [s.n_frames for s in self.segments])

    def to_dict(self) -> dict[str, Any]:
        return {"segments": [s.to_dict() for s in self.segments], "fps": self.fps, "seed": self.seed,
                "places": [list(p) for p in self.places], "start_place": self.start_place, "seat": self.seat,
                "furniture": [f.to_dict() for f in self.furniture]}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "Scenario":
        d = dict(data)
        d["segments"] = tuple(Segment(**s) for s in d["segments"])
        d["places"] = tuple(tuple(p) for p in d.get("places", ((2.5, 0.0),)))
        d["furniture"] = tuple(Furniture(**f) for f in d.get("furniture", ()))
        return cls(**d)

    @functools.cached_property
    def key(self) -> str:
        """Digest of the whole plan (what caches are keyed by)."""
        text = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode("utf-8")).hexdigest()[:20]


@dataclass(frozen=True)
class Transitions:
    """The knobs of `draw_scenario` (the ordering rules themselves are fixed, see the module docstring).

    weights : activity -> relative chance of being chosen next (default 1;
        `DEFAULT_WEIGHTS` for walking, sitting down, standing up, still); 0 = never chosen.
        Raising the `LOOK_ALIKES` (e.g. ``{a: 5.0 for a in LOOK_ALIKES}``) makes them common.
    clip_weights : clip name -> relative chance among its activity's clips (default 1), e.g.
        ``{"sitting-down-hard": 3}`` or, over the fall clips, the mix of fall types.
    fall_probability : chance that the scenario holds a fall.
    get_up_probability : chance that a fall is followed by getting up (else the person lies
        still to the end of the stream).
    walk_in_probability : chance that the person walks in from outside the view.
    segment_s : length range of looping activities (s), and of lying on the couch.
    fall_s : length of a fall segment that ends the stream, fall and lying still (s).
    fall_lying_s : time on the floor before getting up (s).
    fall_at : where in the stream a fall followed by getting up starts (share of the duration).
    seated_run : how many seated activities between sitting down and standing up.
    n_places : places in the room (1 without walking).
    walk_speed_mps : planned walking speed (walks are stretched to it, see `simulate`).
    one_shot_speed : speed range of one-shot clips (sitting down, standing up, getting up).
    furniture : put a chair or couch at the seat and a table where it is used (default);
        False = the invisible seat and the bare floor of `SIM_VERSION` 1.
    """

    weights: Mapping[str, float] = field(default_factory=dict)
    fall_probability: float = 0.5
    walk_in_probability: float = 0.3
    segment_s: tuple[float, float] = (4.0, 10.0)
    fall_s: tuple[float, float] = (7.0, 10.0)
    seated_run: tuple[int, int] = (1, 2)
    n_places: int = 3
    walk_speed_mps: float = 0.8
    one_shot_speed: tuple[float, float] = (0.85, 1.15)
    clip_weights: Mapping[str, float] = field(default_factory=dict)
    get_up_probability: float = 0.5
    fall_lying_s: tuple[float, float] = (2.0, 4.0)
    fall_at: tuple[float, float] = (0.2, 0.6)
    furniture: bool = True

    def __post_init__(self) -> None:
        for name in ("fall_probability", "walk_in_probability", "get_up_probability"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"Transitions.{name} must be in [0, 1], got {getattr(self, name)!r}")
        for name in ("segment_s", "fall_s", "one_shot_speed", "fall_lying_s"):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi:
                raise ValueError(f"Transitions.{name} must be (lo, hi) with 0 < lo <= hi, got {(lo, hi)}")
        lo, hi = self.fall_at
        if not 0 <= lo <= hi <= 1:
            raise ValueError(f"Transitions.fall_at must be (lo, hi) with 0 <= lo <= hi <= 1, got {(lo, hi)}")
        lo, hi = self.seated_run
        if not 1 <= lo <= hi:
            raise ValueError(f"Transitions.seated_run must be (lo, hi) with 1 <= lo <= hi, got {(lo, hi)}")
        if self.n_places < 1 or self.walk_speed_mps <= 0:
            raise ValueError("Transitions: n_places must be >= 1 and walk_speed_mps > 0")
        if any(w < 0 for w in self.weights.values()):
            raise ValueError("Transitions.weights must be >= 0")
        if any(w < 0 for w in self.clip_weights.values()):
            raise ValueError("Transitions.clip_weights must be >= 0")

    def weight(self, activity: str) -> float:
        return float(self.weights.get(activity, DEFAULT_WEIGHTS.get(activity, 1.0)))

    def clip_weight(self, clip: str) -> float:
        return float(self.clip_weights.get(clip, 1.0))


#: Choice weights that differ from 1: moving about and sitting are common, standing still less so.
DEFAULT_WEIGHTS: dict[str, float] = {WALKING: 2.0, SITTING_DOWN: 1.5, STANDING_UP: 1.0, "still": 0.5}


@dataclass(frozen=True)
class Catalogue:
    """The clip library sorted by what a scenario can do with it (see `catalogue`)."""

    standing: dict[str, tuple[str, ...]]   # activity -> clips performed standing in place
    seated: dict[str, tuple[str, ...]]     # activity -> clips performed seated
    sit_down: tuple[str, ...]
    stand_up: tuple[str, ...]
    walk: tuple[str, ...]
    fall: tuple[str, ...]                  # every fall clip (the fall types)
    get_up: tuple[str, ...] = ()           # getting up from the floor after a fall
    lie_down: tuple[str, ...] = ()         # lying down on the couch
    seat_fall: tuple[str, ...] = ()        # the fall clips that start seated (sliding off a chair)

    @property
    def activities(self) -> tuple[str, ...]:
        names = set(self.standing) | set(self.seated)
        names |= {a for a, c in ((SITTING_DOWN, self.sit_down), (STANDING_UP, self.stand_up),
                                 (WALKING, self.walk), (FALLING, self.fall), (GETTING_UP, self.get_up),
                                 (LYING_DOWN, self.lie_down)) if c}
        return tuple(sorted(names))


@functools.lru_cache(maxsize=1)
def catalogue() -> Catalogue:
    """Sort the built-in clips (`harsim.motion.clips.list_clips`): standing, seated, transitions, walks, falls."""
    standing: dict[str, list[str]] = {}
    seated: dict[str, list[str]] = {}
    sit_down, stand_up, walk, fall, get_up, lie_down, seat_fall = [], [], [], [], [], [], []
    for activity, names in clips.list_clips().items():
        for name in names:
            clip = clips.get_clip(name)
            if clip.physics == "fall":
                fall.append(name)
                if clip.posture == "sitting":
                    seat_fall.append(name)
            elif activity == SITTING_DOWN:
                sit_down.append(name)
            elif activity == STANDING_UP:
                stand_up.append(name)
            elif activity == GETTING_UP:
                get_up.append(name)
            elif activity == LYING_DOWN:
                lie_down.append(name)
            elif activity == WALKING:
                if name == WALK_CLIP:
                    walk.append(name)      # walking-circle does not go from place to place
            elif clip.posture == "sitting":
                seated.setdefault(activity, []).append(name)
            else:
                standing.setdefault(activity, []).append(name)
    return Catalogue({a: tuple(v) for a, v in standing.items()}, {a: tuple(v) for a, v in seated.items()},
                     tuple(sit_down), tuple(stand_up), tuple(walk), tuple(fall), tuple(get_up),
                     tuple(lie_down), tuple(seat_fall))


def _draw_places(rng: np.random.Generator, n: int) -> list[tuple[float, float]]:
    """``n`` places in the view, ``_PLACE_SPACING_M`` apart (restarts when stuck)."""
    for _ in range(200):
        places: list[tuple[float, float]] = []
        for _ in range(300):
            d = float(rng.uniform(*_PLACE_DISTANCE_M))
            half = d * math.tan(_FOVX / 2.0) - _PLACE_MARGIN_M
            y = float(rng.uniform(-half, half))
            if all(math.dist((d, y), p) >= _PLACE_SPACING_M for p in places):
                places.append((d, y))
                if len(places) == n:
                    return places
    raise RuntimeError(f"draw_scenario: could not draw {n} places {_PLACE_SPACING_M} m apart")  # pragma: no cover


def _draw_entrance(rng: np.random.Generator) -> tuple[float, float]:
    """A spot outside the horizontal field of view, to one side, where a walk-in starts."""
    d = float(rng.uniform(2.2, 3.2))
    side = 1.0 if rng.random() < 0.5 else -1.0
    return d, side * (d * math.tan(_FOVX / 2.0) + _ENTRANCE_OUTSIDE_M)


def _seed_and_rng(rng) -> tuple[int, np.random.Generator]:
    if isinstance(rng, np.random.Generator):
        seed = int(rng.integers(0, 2 ** 63))
        return seed, np.random.default_rng(seed)
    if isinstance(rng, bool) or not isinstance(rng, (int, np.integer)) or rng < 0:
        raise TypeError(f"draw_scenario: rng must be a numpy Generator or a seed int >= 0, got {rng!r}")
    return int(rng), np.random.default_rng(int(rng))


# --------------------------------------------------------------------------- furniture placement
def _piece_at_anchor(kind: str, origin, yaw: float, place: int) -> Furniture:
    """The piece whose clip frame (`clips.furniture_anchor`) is at ``origin`` facing ``yaw`` (rad)."""
    o0, yaw0, _ = clips.furniture_anchor(kind)
    (bx, by), byaw = clips.furniture_body(kind)
    turn = yaw - yaw0
    c, s = math.cos(turn), math.sin(turn)
    rx, ry = float(o0[0]) - bx, float(o0[1]) - by
    x = float(origin[0]) - (c * rx - s * ry)
    y = float(origin[1]) - (s * rx + c * ry)
    return Furniture(kind, x, y, math.degrees(byaw + turn), place)


def _desk_for(chair: Furniture) -> Furniture:
    """A table in front of the chair, as models/scene.xml has them (the sitter's hands on its top)."""
    x, y, yaw = clips.desk_pose(chair.pose)
    return Furniture("table", x, y, yaw, chair.place)


@functools.lru_cache(maxsize=None)
def _footprint_local(kind: str) -> tuple[float, float, float, float]:
    """Bounding rectangle (xmin, xmax, ymin, ymax) of a piece's geoms in its body frame (m)."""
    g = physics.furniture_geoms({kind: (0.0, 0.0, 0.0)})
    ext = np.einsum("gij,gj->gi", np.abs(g["mat"]), g["size"])        # half extents along x, y, z
    lo = (g["pos"] - ext)[:, :2].min(axis=0)
    hi = (g["pos"] + ext)[:, :2].max(axis=0)
    return float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1])


def _local(f: Furniture, p) -> tuple[float, float]:
    c, s = math.cos(math.radians(f.yaw_deg)), math.sin(math.radians(f.yaw_deg))
    dx, dy = float(p[0]) - f.x, float(p[1]) - f.y
    return c * dx + s * dy, -s * dx + c * dy


def _rect_distance(f: Furniture, p) -> float:
    """Distance from point ``p`` to the piece's footprint (0 inside)."""
    x0, x1, y0, y1 = _footprint_local(f.kind)
    lx, ly = _local(f, p)
    return math.hypot(max(x0 - lx, 0.0, lx - x1), max(y0 - ly, 0.0, ly - y1))


def _corners(f: Furniture) -> np.ndarray:
    x0, x1, y0, y1 = _footprint_local(f.kind)
    u = np.linspace(0.0, 1.0, 5)
    loc = np.concatenate([np.c_[x0 + (x1 - x0) * u, np.full(5, y0)], np.c_[x0 + (x1 - x0) * u, np.full(5, y1)],
                          np.c_[np.full(5, x0), y0 + (y1 - y0) * u], np.c_[np.full(5, x1), y0 + (y1 - y0) * u]])
    c, s = math.cos(math.radians(f.yaw_deg)), math.sin(math.radians(f.yaw_deg))
    return np.c_[f.x + c * loc[:, 0] - s * loc[:, 1], f.y + s * loc[:, 0] + c * loc[:, 1]]


def _layout_ok(pieces: SequenceABC[Furniture], places: SequenceABC[tuple[float, float]], desk: bool) -> bool:
    """Places clear of the furniture they do not serve, pieces clear of each other (a desk may abut its chair)."""
    for f in pieces:
        for i, p in enumerate(places):
            if i != f.place and _rect_distance(f, p) < _FOOTPRINT_MARGIN_M:
                return False
        if math.hypot(f.x, f.y) < 1.2:                           # nothing right at the camera
            return False
    for a_i, a in enumerate(pieces):
        for b in pieces[a_i + 1:]:
            if desk and {a.kind, b.kind} == {"chair", "table"}:
                continue
            if any(_rect_distance(b, c) < 0.1 for c in _corners(a)) or \
                    any(_rect_distance(a, c) < 0.1 for c in _corners(b)):
                return False
    return True


def draw_scenario(rng, *, duration_s: float = 60.0, activities: SequenceABC[str] | None = None,
                  transitions: Transitions | None = None, fps: float = 30.0) -> Scenario:
    """Draw a plausible scenario (the ordering rules are in the module docstring).

    Parameters
    ----------
    rng : numpy.random.Generator or int
        A seed int becomes `Scenario.seed` (``draw_scenario(7)`` is always the
        same plan); from a Generator one seed is drawn.
    duration_s : float, default=60
        Length of the scenario (the last segment is cut or stretched to it).
    activities : sequence of str, optional
        The activities that may be chosen (default: every built-in one).
    transitions : Transitions, optional
        Weights, probabilities and durations (default `Transitions()`).
    fps : float, default=30

    Returns
    -------
    Scenario
    """
    seed, g = _seed_and_rng(rng)
    planner = _Planner(g, Transitions() if transitions is None else transitions, activities, duration_s, fps)
    return planner.plan(seed)


class _Planner:
    """The drawing of one scenario (`draw_scenario`), as steps that draw from ``g`` in a fixed order
    (`plan`): the fall, the seat, the table, the room, the fall's timing, then the time around it
    segment by segment (`_fill`, the state below), then the furniture the plan uses."""

    def __init__(self, g: np.random.Generator, tr: Transitions, activities: SequenceABC[str] | None,
                 duration_s: float, fps: float) -> None:
        self.g, self.tr = g, tr
        self.cat = cat = catalogue()
        known = set(cat.activities)
        allowed = set(known if activities is None else activities)
        unknown = sorted(allowed - known)
        if unknown:
            raise ValueError(f"draw_scenario: unknown activities {unknown}; known: {', '.join(sorted(known))}")
        self.furn_on = bool(tr.furniture)
        self._kinds: dict[str, str] = {}
        self.seated_all = [a for a in sorted(cat.seated) if a in allowed and tr.weight(a) > 0]
        lie_ok = bool(cat.lie_down) and LYING_DOWN in allowed and tr.weight(LYING_DOWN) > 0
        if self.seated_all or lie_ok:
            allowed |= {STANDING_UP}
        else:
            allowed -= {STANDING_UP}
        if self.seated_all:
            allowed |= {SITTING_DOWN}
        else:
            allowed -= {SITTING_DOWN}
        self.lie_ok = lie_ok and bool(cat.stand_up)
        self.can_walk = WALKING in allowed and tr.weight(WALKING) > 0 and tr.n_places > 1
        if not allowed:
            raise ValueError("draw_scenario: no activity to choose")
        self.allowed = allowed
        self.fps = float(fps)
        self.T = int(round(duration_s * self.fps))
        if self.T < 1:
            raise ValueError(f"draw_scenario: duration_s must give at least one frame, got {duration_s!r}")
        self.min_seg = self.sec(2.0)
        # the plan so far (`_add`) and where the person is in it
        self.segs: list[Segment] = []
        self.t, self.place, self.posture, self.prev, self.left, self.pending = 0, 0, "standing", None, 0, None

    # ---- small helpers
    def sec(self, s: float) -> int:
        return max(1, int(round(s * self.fps)))

    def kind_of(self, clip_name: str) -> str:
        if clip_name not in self._kinds:
            self._kinds[clip_name] = clips.get_clip(clip_name).furniture
        return self._kinds[clip_name]

    def clip_for(self, options: SequenceABC[str]) -> str:
        options = list(options)
        return str(options[_weighted(self.g, [self.tr.clip_weight(c) for c in options])])

    def one_shot(self, clip_name: str) -> int:
        return self.sec(clips.get_clip(clip_name).duration / self.g.uniform(*self.tr.one_shot_speed))

    def longest(self, names: SequenceABC[str]) -> int:
        return self.sec(max(clips.get_clip(c).duration for c in names) / self.tr.one_shot_speed[0]) if names else 0

    def walk_frames(self, a: int, b: int) -> int:
        return self.sec(math.dist(self.places[a], self.places[b]) / self.tr.walk_speed_mps)

    def seat_clips(self, activity: str) -> tuple[str, ...]:
        cs = self.cat.seated[activity]
        return tuple(c for c in cs if self.kind_of(c) == self.seat_kind) if self.seat_kind else cs

    def standing_clips(self, activity: str, where: int) -> tuple[str, ...]:
        cs = self.cat.standing[activity]
        if not self.furn_on:
            return cs
        return tuple(c for c in cs if self.kind_of(c) != "table" or where == self.table_place)

    def fillers_at(self, where: int) -> list[str]:
        return [a for a in self.standing_all if self.standing_clips(a, where)] or ["still"]

    # ---- the steps, in the order they draw
    def plan(self, seed: int) -> Scenario:
        self._choose_fall()
        self._choose_seat()
        self._choose_table()
        self._lay_out_room()
        self.stand_up_frames = self.longest(self.cat.stand_up)
        self.sit_down_frames = self.longest(self.cat.sit_down)
        self.lie_frames = self.longest(self.cat.lie_down)
        self._time_fall()
        self.place = self.start_place
        if self.walk_in:
            self._add(WALKING, self.clip_for(self.cat.walk), min(self.walk_frames(self.start_place, 0),
                                                                 max(self.t_fall, 1)), 0)
            self.place = 0
        if self.fall_clip is None:
            self._fill(self.T, "any")
        else:
            self._fall_and_after()
        return Scenario(tuple(self.segs), fps=self.fps, seed=seed, places=tuple(self.places),
                        start_place=self.start_place, seat=self.seat, furniture=tuple(self._kept_furniture()))

    def _choose_fall(self) -> None:
        """The fall first: it fixes how much time the rest has."""
        g, tr, cat = self.g, self.tr, self.cat
        self.fall_clip, self.get_up, self.gu_clip = None, False, None
        if FALLING in self.allowed and cat.fall and g.random() < tr.fall_probability:
            chair_seated = [a for a in self.seated_all if any(self.kind_of(c) == "chair" for c in cat.seated[a])]
            options = [c for c in cat.fall if c not in cat.seat_fall or
                       (chair_seated and tr.weight(SITTING_DOWN) > 0 and
                        (not self.furn_on or self.kind_of(c) == "chair"))]
            if options:
                self.fall_clip = self.clip_for(options)
                self.get_up = bool(cat.get_up) and GETTING_UP in self.allowed and g.random() < tr.get_up_probability
        self.seat_fall = self.fall_clip in cat.seat_fall

    def _choose_seat(self) -> None:
        """The seat: chair or couch, by the weights of what is done on each."""
        tr = self.tr
        self.seat_kind = None
        if self.furn_on and (self.seated_all or self.lie_ok):
            if self.seat_fall:
                self.seat_kind = "chair"
            else:
                w = {k: 0.0 for k in SEATS}
                for a in self.seated_all:
                    ks = {self.kind_of(c) for c in self.cat.seated[a]} & set(SEATS)
                    for k in ks:
                        w[k] += tr.weight(a) / len(ks)
                if self.lie_ok:
                    w["couch"] += tr.weight(LYING_DOWN)
                kinds = [k for k in SEATS if w[k] > 0]
                self.seat_kind = kinds[_weighted(self.g, [w[k] for k in kinds])] if kinds else None
        self.seated_ok = [a for a in self.seated_all if self.seat_clips(a)]
        self.lie_here = self.lie_ok and self.seat_kind in (None, "couch")
        if self.seat_fall and not self.seated_ok:    # pragma: no cover - the fall options guarantee one
            self.seat_fall = False

    def _choose_table(self) -> None:
        """A table: a desk in front of the chair, or a kitchen table at a place of its own."""
        cat = self.cat
        self.standing_all = [a for a in sorted(cat.standing) if a in self.allowed and self.tr.weight(a) > 0]
        self.cook = [a for a in self.standing_all if any(self.kind_of(c) == "table" for c in cat.standing[a])]
        desk_ok = self.furn_on and self.seat_kind == "chair" and any(a in DESK_ACTIVITIES for a in self.seated_ok)
        self.use_desk = desk_ok and (not self.cook or self.g.random() < 0.5)
        if self.furn_on and desk_ok and not self.use_desk:
            self.seated_ok = [a for a in self.seated_ok if a not in DESK_ACTIVITIES] or self.seated_ok

    def _lay_out_room(self) -> None:
        """The places, the seat's place, the table's, a walk-in, and the pieces (redrawn until they fit)."""
        g = self.g
        self.n_places = n_places = self.tr.n_places if self.can_walk else 1
        uses_seat = bool(self.seated_ok or self.lie_here)
        for _attempt in range(100):
            places = _draw_places(g, n_places)
            seat = int(g.integers(n_places))
            table_place = None
            if self.furn_on and self.cook and not self.use_desk:
                free = [i for i in range(n_places) if not (uses_seat and i == seat)]
                table_place = free[int(g.integers(len(free)))] if free else None
            start_place = 0
            walk_in = self.can_walk and g.random() < self.tr.walk_in_probability
            if walk_in:
                places.append(_draw_entrance(g))
                start_place = len(places) - 1
            pieces: dict[str, Furniture] = {}
            if self.seat_kind is not None and uses_seat:
                sx, sy = places[seat]
                yaw = facing_camera(np.array([sx, sy]), float(g.uniform(-_SEAT_HEADING_DEG, _SEAT_HEADING_DEG)))
                anchor = (sx - _SEAT_FRONT_M * math.cos(yaw), sy - _SEAT_FRONT_M * math.sin(yaw))
                pieces[self.seat_kind] = _piece_at_anchor(self.seat_kind, anchor, yaw, seat)
                if self.use_desk:
                    pieces["table"] = _desk_for(pieces[self.seat_kind])
            if table_place is not None:
                tp = np.asarray(places[table_place])
                yaw = facing_camera(tp, float(g.uniform(-_TABLE_HEADING_DEG, _TABLE_HEADING_DEG)))
                pieces["table"] = _piece_at_anchor("table", tp, yaw, table_place)
            if _layout_ok(list(pieces.values()), places, self.use_desk):
                break
        else:                                       # pragma: no cover - a crowded room: go without furniture
            pieces, table_place = {}, None
        self.places, self.seat, self.table_place = places, seat, table_place
        self.start_place, self.walk_in, self.pieces = start_place, walk_in, pieces

    def _time_fall(self) -> None:
        """Where the fall goes: its length, the getting up's, and its start ``t_fall``."""
        g, tr, cat, T, sec = self.g, self.tr, self.cat, self.T, self.sec
        n_fall = n_gu = 0
        if self.fall_clip is not None:
            if self.get_up:
                n_fall = sec(_FALL_TO_FLOOR_S + g.uniform(*tr.fall_lying_s))
                self.gu_clip = self.clip_for(cat.get_up)
                n_gu = self.one_shot(self.gu_clip)
                if T - n_fall - n_gu < sec(6.0):
                    self.get_up = False
            if not self.get_up:
                n_fall = min(sec(g.uniform(*tr.fall_s)), T - sec(2.0))
                if n_fall < sec(min(tr.fall_s[0], 6.0)):
                    self.fall_clip = None                    # too short a scenario for a fall
        if self.fall_clip is not None and self.seat_fall:
            walk = max((self.walk_frames(self.start_place, self.seat) if self.can_walk else 0), 0)
            need = self.sit_down_frames + self.min_seg + walk + sec(2.0)
            if (T - n_fall - n_gu) < need:
                standing = [c for c in cat.fall if c not in cat.seat_fall]
                self.fall_clip = self.clip_for(standing) if standing else None
                self.seat_fall = False
        if self.fall_clip is None:
            self.get_up, n_fall, n_gu = False, 0, 0
        if self.get_up:
            t_fall = int(round(g.uniform(*tr.fall_at) * T))
            t_fall = min(max(t_fall, sec(4.0)), T - n_fall - n_gu)
            if T - (t_fall + n_fall + n_gu) < self.min_seg:
                n_gu = T - t_fall - n_fall                # the person stands to the end
        else:
            t_fall = T - n_fall
        self.n_fall, self.n_gu, self.t_fall = n_fall, n_gu, t_fall

    def _fall_and_after(self) -> None:
        """The time before the fall (walking away from the furniture first), the fall, and what follows."""
        T, sec, pieces = self.T, self.sec, self.pieces
        served = {f.place for f in pieces.values()}
        free = [i for i in range(self.n_places) if i not in served]
        away = not self.seat_fall and self.can_walk and bool(free) and bool(pieces)
        reserve = sec(3.5) if away else 0                 # time to walk away from the furniture first
        if self.t_fall - reserve > self.t:
            self._fill(self.t_fall - reserve, "seated" if self.seat_fall else "standing")
        if away and self.place in served:                 # fall away from the furniture
            dest = max(free, key=lambda i: min(_rect_distance(f, self.places[i]) for f in pieces.values()))
            n = self.walk_frames(self.place, dest)
            if T - self.t - n >= (self.n_fall + self.n_gu if self.get_up else sec(min(self.tr.fall_s[0], 6.0))):
                self._add(WALKING, self.clip_for(self.cat.walk), n, dest)
                self.place = dest
        t_fall = self.t
        n_fall = T - t_fall if not self.get_up else min(self.n_fall, T - t_fall)
        self._add(FALLING, self.fall_clip, n_fall, self.place)
        self.posture = "down"
        if self.get_up and self.t < T:
            self._add(GETTING_UP, self.gu_clip, min(self.n_gu, T - self.t), self.place)
            self.posture = "standing"
            self._fill(T, "any")

    def _kept_furniture(self) -> list[Furniture]:
        """The pieces the segments use (the seat if sat or lain on, the desk with it, the table if cooked at)."""
        used = {s.activity for s in self.segs}
        keep = []
        for kind, f in self.pieces.items():
            if kind in SEATS and (used & {SITTING_DOWN, LYING_DOWN} or self.seat_fall):
                keep.append(f)
            elif kind == "table" and self.use_desk and any(k in SEATS for k in self.pieces) and \
                    (used & {SITTING_DOWN} or self.seat_fall):
                keep.append(f)
            elif kind == "table" and not self.use_desk and any(
                    s.place == self.table_place and self.kind_of(s.clip) == "table" for s in self.segs):
                keep.append(f)
        keep.sort(key=lambda f: physics.FURNITURE_BODIES.index(f.kind))
        return keep

    # ---- filling the time, segment by segment
    def _add(self, activity: str, clip: str, n: int, where: int) -> None:
        self.segs.append(Segment(activity, clip, self.t, self.t + n, where))
        self.t += n
        self.prev = activity

    def _extend_last(self, t_end: int) -> None:
        s = self.segs[-1]
        self.segs[-1] = Segment(s.activity, s.clip, s.start, t_end, s.place)
        self.t = t_end

    def _looping(self, options: SequenceABC[str], clips_of, cap: int, t_end: int, stretch: bool = True) -> None:
        """One looping activity among ``options`` (not the previous one), at most ``cap`` frames long."""
        choices = [a for a in options if a != self.prev]
        n = min(self.sec(self.g.uniform(*self.tr.segment_s)), max(cap, 1))
        if stretch and t_end - self.t - n < self.min_seg:
            n = t_end - self.t
        if not choices and self.segs and self.segs[-1].activity in options:  # the only choice: it goes on
            self._extend_last(self.t + n)
            return
        choices = choices or list(options)
        a = choices[_weighted(self.g, [self.tr.weight(c) for c in choices])]
        self._add(a, self.clip_for(clips_of(a)), n, self.place)

    def _fill(self, t_end: int, final: str) -> None:
        """Segments up to ``t_end``, ending standing (``final="standing"``), seated or anyhow ("any")."""
        while self.t < t_end:
            if self.posture == "seated" and final == "seated":      # stays seated until the fall
                self._looping(self.seated_ok, self.seat_clips, t_end - self.t, t_end)
            elif self.posture in ("seated", "lying"):
                self._seated_step(t_end, final)
            else:
                self._standing_step(t_end, final)

    def _seated_step(self, t_end: int, final: str) -> None:
        """One segment from the seat or the couch: standing up, or one more seated activity."""
        place, posture, remaining = self.place, self.posture, t_end - self.t
        cap = remaining - (self.stand_up_frames + self.sec(1.0) if final == "standing" else 0)
        stand = posture == "lying" or self.left <= 0 or cap < self.min_seg
        if stand and (final != "any" or remaining >= self.stand_up_frames + self.min_seg):
            clip = self.clip_for(self.cat.stand_up)
            self._add(STANDING_UP, clip, min(self.one_shot(clip), remaining), place)
            self.posture = "standing"
        elif posture == "lying":                          # stays on the couch to the end
            self._extend_last(t_end)
        else:                                             # at the end of the stream one may stay seated
            self._looping(self.seated_ok, self.seat_clips, remaining if stand else cap, t_end)
            self.left -= 1

    def _standing_step(self, t_end: int, final: str) -> None:
        """One segment standing: going to sit or lie down, a walk, or a standing activity."""
        g, tr, cat, sec, min_seg = self.g, self.tr, self.cat, self.sec, self.min_seg
        place, seat, remaining = self.place, self.seat, t_end - self.t
        after = self.stand_up_frames + sec(3.0) if final == "standing" else 0
        if final == "seated":
            need = (self.walk_frames(place, seat) if place != seat else 0) + self.sit_down_frames + min_seg
            if remaining <= need + 2 * min_seg:               # time to go and sit down
                if place != seat:
                    self._add(WALKING, self.clip_for(cat.walk), min(self.walk_frames(place, seat), remaining), seat)
                    self.place = seat
                    return
                clip = self.clip_for(cat.sit_down)
                self._add(SITTING_DOWN, clip, min(self.one_shot(clip), remaining), place)
                self.posture, self.pending = "seated", None
                return
            budget = remaining - need - min_seg
        else:
            budget = remaining
        pending = self.pending
        if pending and place == seat:
            self.pending = None
            if pending == "sit" and remaining >= self.sit_down_frames + min_seg + after:
                clip = self.clip_for(cat.sit_down)
                self._add(SITTING_DOWN, clip, self.one_shot(clip), place)
                self.posture = "seated"
                self.left = int(g.integers(tr.seated_run[0], tr.seated_run[1] + 1))
                return
            if pending == "lie" and remaining >= self.lie_frames + min_seg + after:
                clip = self.clip_for(cat.lie_down)
                n = min(self.one_shot(clip) + sec(g.uniform(*tr.segment_s)), remaining - after)
                if final == "any" and remaining - n < self.stand_up_frames + min_seg:
                    n = remaining                             # lies on the couch to the end
                self._add(LYING_DOWN, clip, n, place)
                self.posture = "lying"
                return
        fillers = self.fillers_at(place)
        cand = [a for a in fillers if a != self.prev]
        reach = self.prev != STANDING_UP and (place == seat or self.prev != WALKING)
        if self.seated_ok and reach and tr.weight(SITTING_DOWN) > 0 and \
                remaining >= self.sit_down_frames + min_seg + after:
            cand.append(SITTING_DOWN)
        if self.lie_here and reach and final != "seated" and remaining >= self.lie_frames + min_seg + after:
            cand.append(LYING_DOWN)
        if self.can_walk and self.prev != WALKING and budget > sec(4.0):
            cand.append(WALKING)
        a = cand[_weighted(g, [tr.weight(c) for c in cand])] if cand else fillers[0]
        if a in (SITTING_DOWN, LYING_DOWN):
            self.pending = "sit" if a == SITTING_DOWN else "lie"
            if place == seat:
                return
            a = WALKING
        if a == WALKING:
            if self.pending:
                dest = seat
            else:
                others = [i for i in range(self.n_places) if i != place]
                dest = others[int(g.integers(len(others)))]
            n = self.walk_frames(place, dest)
            back = 0
            if final == "seated" and dest != seat:
                back = self.walk_frames(dest, seat) + self.sit_down_frames + 3 * min_seg
            if n + back <= budget or (final != "seated" and n <= remaining):
                self._add(WALKING, self.clip_for(cat.walk), n, dest)
                self.place = dest
                return
            self.pending = None                      # no time to get there: stay
        if final == "seated":
            self._looping(fillers, lambda act: self.standing_clips(act, place), max(budget, 1), t_end, stretch=False)
        else:
            self._looping(fillers, lambda act: self.standing_clips(act, place), remaining, t_end)


def _weighted(g: np.random.Generator, weights: SequenceABC[float]) -> int:
    w = np.asarray(weights, dtype=float)
    if w.sum() <= 0:
        return int(g.integers(len(w)))
    i = int(np.searchsorted(np.cumsum(w) / w.sum(), g.random(), side="right"))
    return min(max(i, 0), len(w) - 1)       # numpy's clip of one integer costs more than the draw


def facing_camera(xy: np.ndarray, heading_deg: float) -> float:
    """Yaw of a person at ``xy`` facing the nominal camera (at the origin), turned by ``heading_deg``."""
    return math.atan2(-float(xy[1]), -float(xy[0])) + math.radians(heading_deg)
