"""Physics: the humanoid tracks a `Motion` under PD control in MuJoCo; pushes and falls.

A fall here is not a scripted curve: the person is simulated in the room
(models/scene.xml, floor and furniture) and collapses under gravity and
contacts once it loses support.

`track` takes its options as a frozen `TrackSettings` (or, equivalently, as
keywords naming its fields); ``root``, ``fall_gain``, ``lose_support_at`` and
the others below are those fields. It runs as a pipeline of small steps: the
private model copy (`_private_model`, `_furnish`), the servos (`_Servos`), the
reference at every MuJoCo step (`_reference`), the harness gains and the
detector thresholds (`_harness_gains`, `_detector`), the pushes in steps
(`_push_schedule`), the stepping loop (`_Simulation`, one method per part of a
step) and the result (`_fall_timing`, `_fall_labels`, `_simulation_info`).

Controller
----------
* Joints: the model's position servos (one per hinge, ``ctrl`` = target
  angle; torque ``kp (ctrl - q) - kv qdot`` clipped to the servo's
  ``forcerange``). `track` feeds ``ctrl = q_ref + (kv / kp) qdot_ref +
  tau_g / kp`` so the servo torque is ``kp (q_ref - q) + kv (qdot_ref -
  qdot) + tau_g``: a PD on position *and* velocity error (no lag behind a
  moving target) plus, on the upper body (waist, neck, arms), gravity and
  Coriolis compensation ``tau_g`` = MuJoCo's ``qfrc_bias`` of those joints.
  ``ctrllimited`` is switched off on the private model copy so the offsets
  may leave the joint range; the torque limits (``forcerange``) still hold,
  so the person is never stronger than the model's muscles. No
  compensation is given to the legs: their load depends on the contacts.
* Root: never driven kinematically. The pelvis is a free body; balance
  comes from the feet on the floor. A joint-space PD alone cannot balance a
  free-floating humanoid for long (it has no foot placement or ankle
  strategy), so ``root="assisted"`` (the default) adds a weak virtual
  spring-damper on the pelvis toward the reference root pose, applied as
  ``xfrc_applied`` (world-frame force and torque at the pelvis centre of
  mass): a harness / "residual force" standing in for the balance control a
  person has and the model lacks. See `Assist` for the gains. The harness
  only acts while the person is "in control": it is switched off for good at
  the fall onset (loss of support), so the collapse itself is pure gravity,
  contacts and the (weakened) servos. ``root="free"`` runs without it.

Fall onset (loss of support)
----------------------------
The person loses support, and the harness is released, at the first of:

* the start of a `Push` with ``release=True`` (the push knocks the person
  off balance by definition);
* ``lose_support_at`` (a faint, a slip, knees buckling: `simulate_fall`'s
  ``mode="faint"``);
* the detector: the extrapolated centre of mass (XCoM, Hof et al. 2005:
  ``com + v_com / w0``, ``w0 = sqrt(g / z_com)``) is more than
  ``Assist.xcom_tol_m`` (12 cm, about the distance from the centre of mass
  to the edge of the feet) from the reference's, so that balance could only
  be regained by a step the controller cannot take; or the pelvis drifts
  from the reference by more than ``Assist.pos_tol_m`` horizontally or
  ``Assist.drop_tol_m`` downward, or tilts more than ``Assist.tilt_tol_deg``
  (lengths times ``shape.scale``). With the default gains a standing person
  recovers from torso pushes up to 200 N for 0.2 s (40 N s) in every
  direction and falls from 250 N for 0.2 s on (in 8 of 8 directions; 5 of 8
  with the 2 ms step used before). The detector also runs
  with ``root="free"`` (it only labels there).

From the onset on, the servos hold the reference pose of the onset instant
with gains scaled by ``fall_gain`` (muscle tone; ~0 = limp, a faint), without
velocity feed-forward or gravity compensation, and the output frames are
labelled ``fall_label`` ("falling").

Output
------
`track` returns a `Motion` at the input fps (the simulation sampled at every
frame; frame 0 is the initial state = the reference's first frame) whose
``meta["simulation"]`` records the settings and gains, the pushes, the fall
(``fall``; ``fall_cause``: "push" when a push was acting or had ended less
than 0.5 s before, "collapse" for ``lose_support_at``, "lost_balance"
otherwise; ``fall_onset_by``: "release", "lose_support_at" or "detector";
``fall_onset_s`` and ``fall_onset_frame``), whether the person ended on the
floor (``on_floor``: torso site below ``FLOOR_TORSO_M``), the time from the
onset to the floor, the final and lowest torso heights, the deepest contact
penetration, the harness force (RMS, peak) and the joint tracking error
before the onset (``tracking_rms_deg``). The input's own ``meta["physics"]``
(the clip's hand-over request in `harsim.motion.motions`) is left as it is.
Wall-clock timing is deliberately *not* recorded (the meta must be
deterministic); measure around the call (``python bench/generate.py``
reports ``physics_real_time_factor``: a 1.70 m person falls about 140x
faster than real time on one core with 3.70 ms steps, 9 per 30 Hz frame).
The loop is compiled (`harsim.motion._physics_kernels`); the Python loop of
`_Simulation` is its reference, bit for bit, and runs where the compiled one
cannot (``ENGINE``, ``HARSIM_PHYSICS_ENGINE=python``).

Numerics
--------
Step ``1 / (fps substeps)`` <= ``timestep`` (default 4 ms: 9 substeps of
3.70 ms at 30 fps, as common for MuJoCo humanoids; 2 ms, 17 substeps, until
`harsim.envs.simulation.SIM_VERSION` 3: on 40 falls both steps gave the same
outcomes, every person on the floor, median time to the floor 0.77 / 0.79 s,
penetration under 2 cm), implicitfast integrator of the MJCF. The private model
copy gets stiffer contacts (``contact_timeconst`` = 8 ms instead of the
MJCF's 15 - 20 ms) so that a body hitting the floor at 3 - 4 m/s sinks less
than 2 cm into it. Every frame is checked: a non-finite state, a velocity
above 200 (rad or m)/s or MuJoCo's bad-acceleration warning raises
`PhysicsError`.

The simulation is deterministic: the same motion and arguments give the same
result bit for bit (single-threaded MuJoCo). `simulate_fall` draws its
random push from an explicit ``numpy.random.Generator``.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import types
from collections.abc import Mapping, Sequence as SequenceABC
from dataclasses import dataclass

import mujoco
import numpy as np

from harsim.world.body import ROOT_BODY, Body, BodyShape, build_model
from harsim.motion import _physics_kernels as _pk
from harsim.motion.trajectory import Motion

__all__ = [
    "Assist", "Push", "PhysicsError", "TrackSettings", "track", "simulate_fall", "FALL_LABEL", "FLOOR_TORSO_M", "REST_STOP_S",
    "standing_motion", "FURNITURE_BODIES", "place_furniture", "furniture_geoms",
]

#: The movable furniture bodies of models/scene.xml (`place_furniture`).
FURNITURE_BODIES = ("chair", "table", "couch")
_AWAY_Z = -50.0            # where furniture missing from a layout is put (below the floor, out of sight)

#: Label of the frames from the fall onset on.
FALL_LABEL = "falling"
#: Torso site (waist pivot) height below which the person counts as on the floor (m).
FLOOR_TORSO_M = 0.5
#: The ``rest_stop_s`` of the falls that datasets and scenarios simulate: once the fallen person has
#: lain still this long, the rest of the clip holds that pose instead of stepping MuJoCo (measured on
#: the daily-living falls: 2.06 -> 1.50 s of physics for 18 falls, the held frames within 12.5 mm of
#: the simulated ones, median 3.9 mm).
REST_STOP_S = 0.5
#: Joints (by name prefix) that get gravity compensation: the upper body.
_UPPER_BODY = ("waist_", "neck_", "l_shoulder", "r_shoulder", "l_elbow", "r_elbow")
_MAX_QVEL = 200.0          # rad/s or m/s: anything above is an explosion
#: Where `track` steps: "auto" (the compiled loop where it can run, else Python), "kernel" or "python";
#: ``HARSIM_PHYSICS_ENGINE=python`` in the environment makes "auto" run Python.
ENGINE = "auto"
_CAUSES = {_pk.CAUSE_PUSH: "push", _pk.CAUSE_COLLAPSE: "collapse", _pk.CAUSE_LOST_BALANCE: "lost_balance"}
_ONSET_BY = {_pk.BY_RELEASE: "release", _pk.BY_LOSE_SUPPORT: "lose_support_at", _pk.BY_DETECTOR: "detector"}


class PhysicsError(RuntimeError):
    """The simulation became unstable (non-finite state, runaway velocity, MuJoCo warning)."""


# --------------------------------------------------------------------------- parameters
@dataclass(frozen=True)
class Push:
    """A push: a constant world-frame force on one body for a while.

    Parameters
    ----------
    t : float
        Start time in seconds from the first frame of the motion.
    body : str
        MuJoCo body pushed ("torso", "pelvis", "head", ...); the force acts
        at its centre of mass (``xfrc_applied``).
    force_n : (fx, fy, fz)
        Force in newtons, world frame (z up).
    duration_s : float
        How long the force acts (typically 0.1 - 0.3 s).
    release : bool
        The person loses support at the push start: the harness is released
        at once instead of when the detector trips.
    """

    t: float
    body: str = "torso"
    force_n: tuple[float, float, float] = (0.0, 0.0, 0.0)
    duration_s: float = 0.2
    release: bool = False

    def __post_init__(self) -> None:
        f = np.asarray(self.force_n, dtype=float)
        if f.shape != (3,) or not np.isfinite(f).all():
            raise ValueError(f"Push.force_n must be 3 finite numbers (N, world frame), got {self.force_n!r}")
        object.__setattr__(self, "force_n", tuple(float(v) for v in f))
        if not (math.isfinite(self.t) and self.t >= 0):
            raise ValueError(f"Push.t must be a time >= 0 (s), got {self.t!r}")
        if not (math.isfinite(self.duration_s) and 0 < self.duration_s <= 5.0):
            raise ValueError(f"Push.duration_s must be in (0, 5] s, got {self.duration_s!r}")
        if not isinstance(self.body, str) or not self.body:
            raise ValueError(f"Push.body must be a body name, got {self.body!r}")
        object.__setattr__(self, "t", float(self.t))
        object.__setattr__(self, "duration_s", float(self.duration_s))
        object.__setattr__(self, "release", bool(self.release))

    @property
    def impulse_ns(self) -> float:
        """|force| x duration (N s)."""
        return float(np.linalg.norm(self.force_n)) * self.duration_s

    def to_dict(self) -> dict:
        return {"t": self.t, "body": self.body, "force_n": list(self.force_n),
                "duration_s": self.duration_s, "release": self.release}


@dataclass(frozen=True)
class Assist:
    """The root harness of ``root="assisted"`` and the loss-of-support detector.

    Gains are scaled to the body: M = mass of the person (kg), L = 0.55 x
    standing height (roughly the height of the centre of mass, m), g = 9.81.

    * position: ``F = kp (p_ref - p) + kd (v_ref - v)`` with
      ``kp = M (2 pi pos_hz)^2``, ``kd = 2 pos_zeta M (2 pi pos_hz)``; for the
      reference 70 kg person and the defaults 0.7 Hz, zeta 1: kp = 1350 N/m,
      kd = 620 N s/m. |F| is capped at ``max_force_frac`` M g (default 0.25:
      172 N).
    * orientation: ``tau = kr theta_err + kdr (w_ref - w)`` with
      ``kr = rot_ratio M g L`` (rot_ratio 1: the stiffness at which a rigid
      body standing on a point would just not topple, 650 N m/rad) and
      ``kdr = 2 rot_zeta sqrt(kr M L^2)`` (400 N m s/rad); |tau| capped at
      ``max_torque_frac`` M g L (default 0.25: 160 N m).

    "Weak" means: while the person tracks a feasible motion the harness only
    corrects drift (standing still: < 15 N; a slow squat: 40 N RMS; marching
    on the spot: 65 N RMS, i.e. 1 - 10 % of body weight; the legs carry the
    weight and the feet provide the balance), and it can never deliver more
    than a quarter of body weight. It is not what decides a fall: the
    detector is, and the harness is released the moment it trips.

    Detector (lengths times ``shape.scale``): extrapolated centre of mass
    (XCoM) more than ``xcom_tol_m`` from the reference's XCoM (12 cm: with
    the default gains a push of 200 N for 0.2 s is recovered from in every
    direction, 250 N for 0.2 s is not); horizontal pelvis error >
    ``pos_tol_m``; pelvis below the reference by > ``drop_tol_m``; or the
    pelvis axis tilted > ``tilt_tol_deg`` from the reference's.
    """

    pos_hz: float = 0.7
    pos_zeta: float = 1.0
    rot_ratio: float = 1.0
    rot_zeta: float = 1.0
    max_force_frac: float = 0.25
    max_torque_frac: float = 0.25
    xcom_tol_m: float = 0.12
    pos_tol_m: float = 0.25
    drop_tol_m: float = 0.25
    tilt_tol_deg: float = 35.0

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ValueError(f"Assist.{f.name} must be a finite number >= 0, got {v!r}")
            object.__setattr__(self, f.name, float(v))

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


# --------------------------------------------------------------------------- helpers
def _quat_entries(w, x, y, z) -> tuple:
    """The nine entries, row by row, of the rotation matrix of unit quaternion (w, x, y, z): floats, or
    arrays of many quaternions (the same formulas, so the same values bit for bit)."""
    return (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y))


def _quat_mat(q: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) of the quaternion q (4,) (w, x, y, z)."""
    return np.array(_quat_entries(*np.asarray(q, dtype=np.float64).tolist())).reshape(3, 3)


def _quat_mats(q: np.ndarray) -> np.ndarray:
    """`_quat_mat` of every row of q (T, 4) -> (T, 3, 3)."""
    return np.stack(_quat_entries(q[:, 0], q[:, 1], q[:, 2], q[:, 3]), axis=-1).reshape(-1, 3, 3)


def _quat_up(q: np.ndarray) -> tuple[float, float, float]:
    """The third column of `_quat_mat` (q): the world direction of the local z axis."""
    e = _quat_entries(*q.tolist())
    return e[2], e[5], e[8]


def _nlerp(q0: np.ndarray, q1: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Normalised linear interpolation of quaternion rows (shortest arc)."""
    sign = np.where(np.einsum("ij,ij->i", q0, q1) < 0, -1.0, 1.0)[:, None]
    q = (1 - a)[:, None] * q0 + a[:, None] * sign * q1
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _frame_velocities(model: mujoco.MjModel, qpos: np.ndarray, fps: float) -> np.ndarray:
    """qvel (T, nv) of a trajectory by central differences (`mj_differentiatePos`)."""
    T = qpos.shape[0]
    v = np.zeros((T, model.nv))
    if T == 1:
        return v
    dt = 1.0 / fps
    for k in range(T):
        a, b = max(k - 1, 0), min(k + 1, T - 1)
        mujoco.mj_differentiatePos(model, v[k], (b - a) * dt, qpos[a], qpos[b])
    return v


def _subtree_bodies(m: mujoco.MjModel, root_id: int) -> set[int]:
    out = {root_id}
    for b in range(root_id + 1, m.nbody):
        if int(m.body_parentid[b]) in out:
            out.add(b)
    return out


def _frame_coms(model: mujoco.MjModel, qpos: np.ndarray, body: int) -> np.ndarray:
    """Centre of mass (T, 3) of ``body``'s subtree for every frame of a trajectory."""
    d = mujoco.MjData(model)
    out = np.empty((qpos.shape[0], 3))
    for k, q in enumerate(qpos):
        d.qpos[:] = q
        mujoco.mj_kinematics(model, d)
        mujoco.mj_comPos(model, d)
        out[k] = d.subtree_com[body]
    return out


def _check_layout(layout) -> dict[str, tuple[float, float, float]]:
    if not isinstance(layout, Mapping):
        raise TypeError(f"furniture layout must be a mapping name -> (x, y, yaw_deg), got {type(layout).__name__}")
    out = {}
    for name, pose in layout.items():
        if name not in FURNITURE_BODIES:
            raise ValueError(f"furniture layout: unknown piece {name!r}; known: {', '.join(FURNITURE_BODIES)}")
        v = np.asarray(pose, dtype=float)
        if v.shape != (3,) or not np.isfinite(v).all():
            raise ValueError(f"furniture layout[{name!r}] must be 3 finite numbers (x, y, yaw_deg), got {pose!r}")
        out[name] = (float(v[0]), float(v[1]), float(v[2]))
    return out


def place_furniture(model: mujoco.MjModel, layout) -> None:
    """Move the furniture of a scene model (in place) to ``layout``; pieces not in it are removed.

    ``layout`` maps a piece of `FURNITURE_BODIES` to the world pose of its
    body frame: (x, y, yaw_deg), yaw about z from the orientation models/scene.xml
    gives it (0 = as in the scene: chair and couch face -x). A piece not in
    the layout stops colliding and moves 50 m below the floor (out of every
    ray, contact and camera view); calling again with another layout brings it
    back (collision bits 1, as in the scene). Modify only a private copy of a
    model (``copy.copy(build_model(shape, scene=True))``, e.g. a
    `harsim.envs.render.Renderer`'s ``model``): compiled models are shared. The
    floor and the walls stay.
    """
    lay = _check_layout(layout)
    for name in FURNITURE_BODIES:
        bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
        if bid < 0:
            continue
        geoms = np.flatnonzero(np.asarray(model.geom_bodyid) == bid)
        if name in lay:
            x, y, yaw = lay[name]
            model.body_pos[bid] = (x, y, 0.0)
            h = math.radians(yaw) / 2.0
            model.body_quat[bid] = (math.cos(h), 0.0, 0.0, math.sin(h))
            model.geom_contype[geoms] = 1
            model.geom_conaffinity[geoms] = 1
        else:
            model.body_pos[bid] = (0.0, 0.0, _AWAY_Z)
            model.geom_contype[geoms] = 0
            model.geom_conaffinity[geoms] = 0


def furniture_geoms(layout, shape: BodyShape | None = None) -> dict[str, np.ndarray]:
    """World geometry of the furniture of ``layout`` (see `place_furniture`): what ray casts and renders meet.

    Returns a dict of arrays over the G geoms of the placed pieces: ``type``
    (G,) mjtGeom, ``size`` (G, 3), ``pos`` (G, 3), ``mat`` (G, 3, 3) world
    rotation, ``piece`` (G,) the piece's name. Empty arrays for an empty layout.
    """
    lay = _check_layout(layout)
    m = copy.copy(build_model(shape, scene=True))
    place_furniture(m, lay)
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    ids, piece = [], []
    for name in FURNITURE_BODIES:
        if name not in lay:
            continue
        bid = m.body(name).id
        for g in np.flatnonzero(np.asarray(m.geom_bodyid) == bid):
            ids.append(int(g))
            piece.append(name)
    ids = np.array(ids, dtype=np.int64)
    return {"type": np.asarray(m.geom_type[ids], dtype=np.int64).copy(),
            "size": np.asarray(m.geom_size[ids], dtype=float).copy(),
            "pos": np.asarray(d.geom_xpos[ids], dtype=float).copy(),
            "mat": np.asarray(d.geom_xmat[ids], dtype=float).reshape(-1, 3, 3).copy(),
            "piece": np.array(piece, dtype=object)}


def standing_motion(shape: BodyShape | None = None, *, duration_s: float = 3.0, fps: float = 30.0,
                    xy=(1.5, 1.2), yaw: float | None = None, activity: str = "standing") -> Motion:
    """A person standing still (qpos0) at ``xy`` turned by ``yaw`` (radians, 0 = facing +x).

    The default spot (1.5, 1.2) of models/scene.xml is clear of the furniture
    and walls by more than a body length in every direction, so a fall lands
    on the floor; the default ``yaw`` faces the scene's Kinect at the origin.
    """
    body = Body(shape)
    if yaw is None:
        yaw = math.atan2(-float(xy[1]), -float(xy[0]))
    T = max(int(round(duration_s * fps)), 1)
    q = np.tile(body.set_root(body.qpos0, xy, yaw), (T, 1))
    return Motion(q, fps, shape=body.shape, activity=activity, meta={"source": "physics.standing_motion"})


# --------------------------------------------------------------------------- settings
@dataclass(frozen=True)
class TrackSettings:
    """How `track` simulates: controller gains, harness, fall handling, contacts, room and numerics.

    Every field is also a keyword of `track` (``track(motion, root="free")``
    builds ``TrackSettings(root="free")``); a settings object can be reused
    and varied with `dataclasses.replace`. The model and the random generator
    are not settings: they are `track`'s ``model`` and ``rng``.

    Fields
    ------
    pushes : sequence of Push
        Stored as a tuple.
    substeps, timestep : MuJoCo steps per frame and the largest step (s).
        ``substeps`` defaults to ``ceil(1 / (fps timestep))``; the step used
        is ``1 / (fps substeps)`` (3.70 ms at 30 fps).
    kp_scale, kd_scale : factors on every servo's stiffness kp and damping kv.
    root : "assisted" (the harness, see `Assist`) or "free".
    assist : Assist, optional
        Harness gains and detector thresholds; None is stored as ``Assist()``.
    gravity_comp : bool
        Upper-body gravity compensation while the person is in control.
    fall_gain : float
        Servo gain factor after the fall onset (0.5 = a tense fall, ~0 = limp).
    fall_label : str
        Label of the frames from the onset on.
    lose_support_at : float, optional
        Time (s) at which the person loses support whatever happens (a faint).
    detect_falls : bool
        Run the loss-of-support detector (else only ``release`` pushes and
        ``lose_support_at`` start a fall).
    contact_timeconst : float or None
        Contact stiffness: ``solref`` time constant (s) of every geom of the
        private model copy (the MJCF's 0.015 - 0.02 s lets a body falling at
        3-4 m/s sink 3 cm into the floor; 0.008 s, four steps, keeps it
        below ~1.5 cm). None keeps the model's values.
    furniture : bool or mapping
        True: the room as models/scene.xml has it. False: only the floor
        collides (chair, table, couch and walls are made non-colliding in the
        copy), for falls in an empty room. A mapping piece -> (x, y, yaw_deg)
        is a furniture layout (`place_furniture`): those pieces where it puts
        them, the others removed, floor and walls kept. A mapping is stored as
        a read-only copy (settings holding one are not hashable).
    motor_noise_nm : float
        Optional physiological torque noise: each frame every hinge gets a
        N(0, motor_noise_nm) torque (N m) drawn from `track`'s ``rng``
        (required when ``motor_noise_nm > 0``). Off by default; without it no
        draw is made.
    rest_stop_s : float, optional
        Stop simulating once the person has fallen, is on the floor (torso
        below `FLOOR_TORSO_M`) and every velocity has stayed below 0.05 (m or
        rad)/s for this long: the remaining frames hold that pose (lying
        still; ``meta["simulation"]["rest_from_frame"]``). None (default)
        simulates every frame. It saves most of the cost of the lying part.

    Construction checks ``root``, the gains, ``timestep``, ``motor_noise_nm``
    and the pushes (ValueError / TypeError with the messages of `track`).
    What depends on the model or the motion (``substeps``,
    ``contact_timeconst`` against the step, push bodies, the furniture
    layout, ``lose_support_at``) is checked by `track`. Values are kept as
    given (``meta["simulation"]`` records them).
    """

    pushes: tuple[Push, ...] = ()
    substeps: int | None = None
    timestep: float = 0.004
    kp_scale: float = 1.0
    kd_scale: float = 1.0
    root: str = "assisted"
    assist: Assist | None = None
    gravity_comp: bool = True
    fall_gain: float = 0.5
    fall_label: str = FALL_LABEL
    lose_support_at: float | None = None
    detect_falls: bool = True
    contact_timeconst: float | None = 0.008
    furniture: bool | Mapping = True
    motor_noise_nm: float = 0.0
    rest_stop_s: float | None = None

    def __post_init__(self) -> None:
        if self.root not in ("assisted", "free"):
            raise ValueError(f"track: root must be 'assisted' or 'free', got {self.root!r}")
        for name in ("kp_scale", "kd_scale", "fall_gain", "timestep", "motor_noise_nm"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"track: {name} must be a finite number >= 0, got {v!r}")
        if self.timestep <= 0:
            raise ValueError("track: timestep must be > 0")
        pushes = tuple(self.pushes)
        for p in pushes:
            if not isinstance(p, Push):
                raise TypeError(f"track: pushes must be Push objects, got {type(p).__name__}")
        object.__setattr__(self, "pushes", pushes)
        if self.assist is None:
            object.__setattr__(self, "assist", Assist())
        if isinstance(self.furniture, Mapping):
            object.__setattr__(self, "furniture", types.MappingProxyType(dict(self.furniture)))

    @property
    def assisted(self) -> bool:
        """The root harness is on (``root="assisted"``)."""
        return self.root == "assisted"


_SETTING_NAMES = tuple(f.name for f in dataclasses.fields(TrackSettings))


def _track_settings(settings: TrackSettings | None, options: Mapping) -> TrackSettings:
    """``settings`` (default ``TrackSettings()``) with the keyword ``options`` of `track` replacing its fields."""
    for name in options:
        if name not in _SETTING_NAMES:
            raise TypeError(f"track() got an unexpected keyword argument {name!r}")
    if settings is None:
        return TrackSettings(**options)
    if not isinstance(settings, TrackSettings):
        raise TypeError(f"track: settings must be a TrackSettings, got {type(settings).__name__}")
    return dataclasses.replace(settings, **options) if options else settings


# --------------------------------------------------------------------------- tracking: set-up steps
def _private_model(motion: Motion, model: mujoco.MjModel | None, s: TrackSettings) -> tuple[mujoco.MjModel, int]:
    """A copy of the model (default: the scene for ``motion.shape``) with the step size and the contacts set.

    Returns the copy and the substeps per frame.
    """
    m = copy.copy(build_model(motion.shape, scene=True) if model is None else model)
    if motion.qpos.shape[1] != m.nq:
        raise ValueError(f"track: motion.qpos has {motion.qpos.shape[1]} columns, the model nq={m.nq}")
    n_sub = _substeps(motion.fps, s)
    m.opt.timestep = 1.0 / (motion.fps * n_sub)
    _stiffen_contacts(m, s.contact_timeconst)
    return m, n_sub


def _substeps(fps: float, s: TrackSettings) -> int:
    """MuJoCo steps per frame: ``s.substeps``, else the fewest steps no longer than ``s.timestep``."""
    n_sub = int(s.substeps) if s.substeps is not None else max(1, math.ceil(1.0 / (fps * s.timestep) - 1e-9))
    if n_sub < 1:
        raise ValueError(f"track: substeps must be >= 1, got {s.substeps!r}")
    return n_sub


def _stiffen_contacts(m: mujoco.MjModel, contact_timeconst: float | None) -> None:
    """Set every geom's ``solref`` time constant (at least two steps); None leaves the model's."""
    if contact_timeconst is None:
        return
    dt = m.opt.timestep
    if not (math.isfinite(contact_timeconst) and contact_timeconst >= 2 * dt):
        raise ValueError(f"track: contact_timeconst must be >= 2 timesteps ({2 * dt:.4g} s), "
                         f"got {contact_timeconst!r}")
    m.geom_solref[:, 0] = contact_timeconst


def _furnish(m: mujoco.MjModel, furniture) -> dict[str, tuple[float, float, float]] | None:
    """Set up the room of the private copy (`TrackSettings.furniture`); returns the layout, if one was given."""
    if isinstance(furniture, Mapping):
        layout = _check_layout(furniture)
        place_furniture(m, layout)
        return layout
    if not furniture:
        human = _subtree_bodies(m, m.body(ROOT_BODY).id)
        env = np.array([int(m.geom_bodyid[gi]) not in human and m.geom(gi).name != "floor"
                        for gi in range(m.ngeom)], dtype=bool)
        m.geom_contype[env] = 0
        m.geom_conaffinity[env] = 0
    return None


@dataclass(frozen=True, eq=False)
class _Indices:
    """Where things are in the model: pelvis body, torso site, pushed bodies and the servos' joints."""

    pelvis: int
    torso_site: int
    push_bodies: tuple[int, ...]
    act_qadr: np.ndarray          # qpos address of each servo's hinge
    act_dadr: np.ndarray          # dof address of each servo's hinge
    upper: np.ndarray             # (nu,) bool: servo of the upper body (gravity compensation)


def _indices(m: mujoco.MjModel, pushes: SequenceABC[Push]) -> _Indices:
    push_bodies = []
    for p in pushes:
        bid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, p.body)
        if bid < 0:
            raise ValueError(f"track: Push.body {p.body!r} is not a body of the model")
        push_bodies.append(bid)
    hinge_ids = np.array([j for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE])
    act_joint = m.actuator_trnid[:, 0].copy()
    if m.nu != len(hinge_ids) or set(act_joint.tolist()) != set(hinge_ids.tolist()):
        raise ValueError("track: the model needs exactly one position servo per hinge")
    names = [m.joint(int(j)).name for j in act_joint]
    return _Indices(pelvis=m.body(ROOT_BODY).id, torso_site=m.site("torso").id, push_bodies=tuple(push_bodies),
                    act_qadr=m.jnt_qposadr[act_joint], act_dadr=m.jnt_dofadr[act_joint],
                    upper=np.array([any(nm.startswith(u) for u in _UPPER_BODY) for nm in names]))


class _Servos:
    """The position servos of the private copy: gains scaled by `set_gains`, ``ctrllimited`` off.

    ``kp_safe`` is kp with 0 replaced by 1 (a divisor), ``ff_vel`` = kv / kp
    (the velocity feed-forward of the control, 0 where kp = 0).
    """

    def __init__(self, m: mujoco.MjModel, kp_scale: float, kd_scale: float) -> None:
        self.m = m
        self.kp0 = m.actuator_gainprm[:, 0].copy() * kp_scale
        self.kv0 = -m.actuator_biasprm[:, 2].copy() * kd_scale
        if np.any(m.actuator_biasprm[:, 1] != -m.actuator_gainprm[:, 0]):
            raise ValueError("track: the actuators must be position servos (biasprm[1] = -kp)")
        m.actuator_ctrllimited[:] = 0
        self.set_gains(1.0)
        self.kp_safe = np.where(self.kp0 > 0, self.kp0, 1.0)
        self.ff_vel = np.where(self.kp0 > 0, self.kv0 / self.kp_safe, 0.0)

    def set_gains(self, g: float) -> None:
        """kp and kv of every servo = ``g`` times the scaled model gains."""
        m = self.m
        m.actuator_gainprm[:, 0] = self.kp0 * g
        m.actuator_biasprm[:, 1] = -self.kp0 * g
        m.actuator_biasprm[:, 2] = -self.kv0 * g


@dataclass(frozen=True, eq=False)
class _Reference:
    """The reference interpolated to every MuJoCo step (``n_steps + 1`` rows): what the controller follows."""

    qpos0: np.ndarray     # (nq,) first frame: the initial state
    qvel0: np.ndarray     # (nv,) its velocity
    hinge: np.ndarray     # servo targets (rad)
    hinge_vel: np.ndarray
    pos: np.ndarray       # pelvis position
    vel: np.ndarray       # pelvis linear velocity
    quat: np.ndarray      # pelvis orientation
    omega: np.ndarray     # pelvis angular velocity, local (body) frame
    com: np.ndarray       # centre of mass of the whole body
    com_vel: np.ndarray

    @property
    def n_steps(self) -> int:
        return self.hinge.shape[0] - 1


def _reference(m: mujoco.MjModel, motion: Motion, n_sub: int, ids: _Indices) -> _Reference:
    """Frame velocities and centres of mass of ``motion``, interpolated linearly (quaternions: nlerp) to every step."""
    fps = motion.fps
    qref = motion.qpos
    T = qref.shape[0]
    vref = _frame_velocities(m, qref, fps)
    n_steps = (T - 1) * n_sub
    f = np.arange(n_steps + 1) / n_sub
    k0 = np.minimum(np.floor(f).astype(int), T - 1)
    k1 = np.minimum(k0 + 1, T - 1)
    a = f - k0

    def lin(x: np.ndarray) -> np.ndarray:
        return (1 - a)[:, None] * x[k0] + a[:, None] * x[k1]

    com_f = _frame_coms(m, qref, ids.pelvis)
    comv_f = np.gradient(com_f, 1.0 / fps, axis=0) if T > 1 else np.zeros_like(com_f)
    return _Reference(qpos0=qref[0], qvel0=vref[0],
                      hinge=lin(qref[:, ids.act_qadr]), hinge_vel=lin(vref[:, ids.act_dadr]),
                      pos=lin(qref[:, :3]), vel=lin(vref[:, :3]),
                      quat=_nlerp(qref[k0, 3:7], qref[k1, 3:7], a), omega=lin(vref[:, 3:6]),
                      com=lin(com_f), com_vel=lin(comv_f))


def _gravity(m: mujoco.MjModel) -> float:
    return float(np.linalg.norm(m.opt.gravity)) or 9.81


@dataclass(frozen=True)
class _HarnessGains:
    """The root harness of `Assist` scaled to the body (see there)."""

    kp_pos: float
    kd_pos: float
    kp_rot: float
    kd_rot: float
    f_max: float
    t_max: float

    def to_dict(self) -> dict:
        return {"kp_pos_n_per_m": self.kp_pos, "kd_pos_ns_per_m": self.kd_pos, "kp_rot_nm_per_rad": self.kp_rot,
                "kd_rot_nms_per_rad": self.kd_rot, "max_force_n": self.f_max, "max_torque_nm": self.t_max}


def _harness_gains(m: mujoco.MjModel, pelvis: int, shape: BodyShape, assist: Assist) -> _HarnessGains:
    mass = float(m.body_subtreemass[pelvis])
    g = _gravity(m)
    L = 0.55 * shape.standing_height
    w_pos = 2 * math.pi * assist.pos_hz
    kp_rot = assist.rot_ratio * mass * g * L
    return _HarnessGains(kp_pos=mass * w_pos ** 2, kd_pos=2 * assist.pos_zeta * mass * w_pos, kp_rot=kp_rot,
                         kd_rot=2 * assist.rot_zeta * math.sqrt(kp_rot * mass * L * L),
                         f_max=assist.max_force_frac * mass * g, t_max=assist.max_torque_frac * mass * g * L)


@dataclass(frozen=True)
class _Detector:
    """The loss-of-support thresholds of `Assist`, lengths scaled to the body."""

    g: float
    xcom_tol: float
    pos_tol: float
    drop_tol: float
    cos_tilt: float


def _detector(m: mujoco.MjModel, shape: BodyShape, assist: Assist) -> _Detector:
    scale = shape.scale
    return _Detector(g=_gravity(m), xcom_tol=assist.xcom_tol_m * scale, pos_tol=assist.pos_tol_m * scale,
                     drop_tol=assist.drop_tol_m * scale, cos_tilt=math.cos(math.radians(assist.tilt_tol_deg)))


@dataclass(frozen=True, eq=False)
class _PushSchedule:
    """The pushes in MuJoCo steps, ``(first step, end step, body id, force, release)``, and the release step."""

    pushes: tuple[tuple[int, int, int, np.ndarray, bool], ...]
    release_step: int | None          # support lost (release push or lose_support_at), None = never forced

    def released_by_push(self) -> bool:
        """Whether a ``release`` push (not ``lose_support_at``) starts at the release step."""
        return any(rel and s0 == self.release_step for s0, _, _, _, rel in self.pushes)

    def recent(self, step: int, window_steps: float) -> bool:
        """A push has started by ``step`` and ended less than ``window_steps`` before it."""
        return bool([s0 for s0, s1, _, _, _ in self.pushes if s0 <= step and step - s1 < window_steps])


def _push_schedule(pushes: SequenceABC[Push], bodies: SequenceABC[int], dt: float,
                   lose_support_at: float | None) -> _PushSchedule:
    steps = []
    for p, bid in zip(pushes, bodies):
        s0 = int(math.ceil(p.t / dt - 1e-9))
        s1 = int(math.ceil((p.t + p.duration_s) / dt - 1e-9))
        steps.append((s0, s1, bid, np.array(p.force_n), p.release))
    release_steps = [s0 for s0, _, _, _, rel in steps if rel]
    if lose_support_at is not None:
        if not (math.isfinite(lose_support_at) and lose_support_at >= 0):
            raise ValueError(f"track: lose_support_at must be a time >= 0, got {lose_support_at!r}")
        release_steps.append(int(math.ceil(lose_support_at / dt - 1e-9)))
    return _PushSchedule(tuple(steps), min(release_steps) if release_steps else None)


# --------------------------------------------------------------------------- tracking: the simulation
class _Simulation:
    """One `track` run: MuJoCo stepped under the controller, the harness and the pushes, frame by frame.

    `run` does the loop; each step is `_release_if_due`, `_draw_noise`,
    `_set_joint_controls`, `_apply_harness`, `_apply_pushes`, ``mj_step``,
    `_detect_loss_of_support`, `_measure_penetration`, `_record_frame` and
    `_count_still`. The results are attributes: ``out`` (T, nq) and
    ``torso_z`` (T,) per frame, the fall (``onset_step``, ``cause``,
    ``onset_by``), ``rest_from``, and the statistics (``max_pen``,
    ``xcom_peak``, the harness force sums).
    """

    def __init__(self, m: mujoco.MjModel, d: mujoco.MjData, s: TrackSettings, rng: np.random.Generator | None,
                 ids: _Indices, servos: _Servos, ref: _Reference, harness: _HarnessGains, detector: _Detector,
                 schedule: _PushSchedule, n_sub: int, fps: float, frames: np.ndarray) -> None:
        self.m, self.d, self.s, self.rng = m, d, s, rng
        self.ids, self.servos, self.ref = ids, servos, ref
        self.harness, self.detector, self.schedule = harness, detector, schedule
        self.n_sub = n_sub
        self.fps = fps
        self.dt = m.opt.timestep
        self.assisted = s.assisted
        self.fallen = False
        self.onset_step: int | None = None
        self.cause: str | None = None
        self.onset_by: str | None = None
        self.hold: np.ndarray | None = None
        self.max_pen = 0.0
        self.xcom_peak = 0.0
        self.f_sq_sum, self.f_peak, self.f_count = 0.0, 0.0, 0
        self.noise = np.zeros(m.nu)
        self.ctrl = np.empty(m.nu)
        self._err = np.zeros(3)
        self.still_steps = 0
        self.rest_steps = None if s.rest_stop_s is None else max(1, int(math.ceil(float(s.rest_stop_s) / self.dt)))
        self.rest_from: int | None = None
        self.out = np.empty_like(frames)         # the simulated frames (``frames``: the reference's)
        self.torso_z = np.empty(frames.shape[0])
        # per reference step, computed once (the same numbers the step functions computed from the
        # reference one step at a time): its rotation's z axis and its angular velocity in the world
        ref_R = _quat_mats(ref.quat)
        self.ref_up = ref_R[:, :, 2].copy()
        self.ref_omega_world = np.matmul(ref_R, ref.omega[:, :, None])[:, :, 0]
        self.comp_dofs = ids.act_dadr[ids.upper]
        self.comp_kp = servos.kp_safe[ids.upper]
        self._start()

    def _start(self) -> None:
        """The initial state: the reference's first frame and velocity."""
        d = self.d
        d.qpos[:] = self.ref.qpos0
        d.qvel[:] = self.ref.qvel0
        mujoco.mj_forward(self.m, d)
        self.com_prev = d.subtree_com[self.ids.pelvis].copy()
        self.out[0] = d.qpos
        self.torso_z[0] = d.site_xpos[self.ids.torso_site, 2]

    def run(self, engine: str | None = None) -> None:
        """Every step: in the compiled kernel (`harsim.motion._physics_kernels.run`, the same arithmetic) when
        it can run here, else in Python. ``engine``: "python" or "kernel" to choose (default: `ENGINE`)."""
        engine = ENGINE if engine is None else engine
        if engine not in ("auto", "kernel", "python"):
            raise ValueError(f"track: the physics engine must be 'auto', 'kernel' or 'python', got {engine!r}")
        if engine != "python":
            b = _pk.binding()
            if b is not None:
                self._run_kernel(b)
                return
            if engine == "kernel":
                raise RuntimeError("track: the compiled physics loop cannot run with this MuJoCo "
                                   f"({mujoco.__version__}); use engine 'python'")
        self._run_python()

    def _run_kernel(self, b) -> None:
        """`run` in `harsim.motion._physics_kernels.run`; its outcome copied back to the attributes."""
        m, d, s, ids, ref = self.m, self.d, self.s, self.ids, self.ref
        noisy = s.motor_noise_nm > 0
        n_frames = self.out.shape[0]
        noise = self.rng.normal(0.0, s.motor_noise_nm, (max(n_frames - 1, 0), m.nu)) if noisy \
            else np.zeros((0, m.nu))
        pushes = self.schedule.pushes
        upper = np.flatnonzero(ids.upper).astype(np.int64)
        c = _pk.Control(
            ff_vel=self.servos.ff_vel, upper=upper, comp_dofs=np.asarray(self.comp_dofs, np.int64),
            comp_kp=np.ascontiguousarray(self.comp_kp, dtype=np.float64),
            act_dadr=np.asarray(ids.act_dadr, np.int64), kp0=self.servos.kp0, kv0=self.servos.kv0, noise=noise,
            push_steps=np.array([(p[0], p[1]) for p in pushes], np.int64).reshape(-1, 2),
            push_body=np.array([p[2] for p in pushes], np.int64),
            push_force=np.array([p[3] for p in pushes], np.float64).reshape(-1, 3),
            push_release=np.array([p[4] for p in pushes], bool),
            flags=np.array([self.assisted, bool(s.gravity_comp), bool(s.detect_falls), noisy]),
            ints=np.array([self.n_sub, ids.pelvis, ids.torso_site,
                           -1 if self.schedule.release_step is None else self.schedule.release_step,
                           -1 if self.rest_steps is None else self.rest_steps], np.int64),
            gains=np.array([self.harness.kp_pos, self.harness.kd_pos, self.harness.kp_rot, self.harness.kd_rot,
                            self.harness.f_max, self.harness.t_max]),
            detector=np.array([self.detector.g, self.detector.xcom_tol, self.detector.pos_tol,
                               self.detector.drop_tol, self.detector.cos_tilt]),
            consts=np.array([self.dt, float(s.fall_gain), FLOOR_TORSO_M, _MAX_QVEL]))
        r = _pk.Reference(ref.hinge, ref.hinge_vel, ref.pos, ref.vel, ref.quat, ref.com, ref.com_vel,
                          self.ref_up, self.ref_omega_world)
        ist = np.zeros(_pk.N_ISTATE, np.int64)
        ist[_pk.S_ONSET] = ist[_pk.S_REST_FROM] = -1
        fst = np.zeros(_pk.N_FSTATE)
        v = _pk.views(b, m, d)             # aliases of m's and d's memory: both outlive the call
        _pk.run(b.mj_step, b.mju_subquat, m._address, d._address, v, c, r, self.out, self.torso_z, self.com_prev,
                ist, fst)
        if ist[_pk.S_ERROR]:
            t = int(ist[_pk.S_ERROR_FRAME]) / self.fps
            if ist[_pk.S_ERROR] == _pk.ERR_UNSTABLE:
                raise PhysicsError(f"track: the simulation went unstable at t = {t:.3f} s "
                                   f"(max |qvel| = {float(fst[_pk.F_ERROR_VALUE]):.3g})")
            raise PhysicsError(f"track: MuJoCo reported bad accelerations at t = {t:.3f} s")
        if ist[_pk.S_FALLEN]:
            self.fallen, self.onset_step = True, int(ist[_pk.S_ONSET])
            self.cause = _CAUSES[int(ist[_pk.S_CAUSE])]
            self.onset_by = _ONSET_BY[int(ist[_pk.S_BY])]
            self.hold = ref.hinge[self.onset_step].copy()
        self.still_steps = int(ist[_pk.S_STILL])
        self.rest_from = None if ist[_pk.S_REST_FROM] < 0 else int(ist[_pk.S_REST_FROM])
        self.max_pen = float(fst[_pk.F_MAX_PEN])
        # the peak recomputed with Python's hypot, so the recorded number is the Python loop's
        self.xcom_peak = math.hypot(float(fst[_pk.F_XCOM_X]), float(fst[_pk.F_XCOM_Y])) \
            if fst[_pk.F_XCOM_PEAK] > 0 else 0.0
        self.f_sq_sum, self.f_peak, self.f_count = float(fst[_pk.F_F_SQ]), float(fst[_pk.F_F_PEAK]), \
            int(ist[_pk.S_F_COUNT])
        if d.ncon and d.contact.dist.ctypes.data != v.contact_dist.ctypes.data:
            raise RuntimeError("track: MuJoCo's contacts were not where the compiled loop read them; "
                               "set HARSIM_PHYSICS_ENGINE=python and report this MuJoCo version")

    def _run_python(self) -> None:
        for i in range(self.ref.n_steps):
            if self._at_rest(i):
                break
            self._release_if_due(i)
            self._draw_noise(i)
            self._set_joint_controls(i)
            self._apply_harness(i)
            self._apply_pushes(i)
            mujoco.mj_step(self.m, self.d)
            self._detect_loss_of_support(i)
            self._measure_penetration()
            self._record_frame(i)
            self._count_still()

    def _fall_now(self, step: int, why: str, by: str) -> None:
        """The fall onset: the harness is off from now, the servos hold the reference at ``step`` with ``fall_gain``."""
        self.fallen, self.onset_step, self.cause, self.onset_by = True, step, why, by
        self.hold = self.ref.hinge[step].copy()
        self.servos.set_gains(self.s.fall_gain)

    def _at_rest(self, i: int) -> bool:
        """With ``rest_stop_s``: at a frame start, fallen and still long enough, hold the pose to the end."""
        if self.rest_steps is not None and self.fallen and self.still_steps >= self.rest_steps \
                and i % self.n_sub == 0:
            k = i // self.n_sub
            self.out[k:] = self.d.qpos
            self.torso_z[k:] = self.d.site_xpos[self.ids.torso_site, 2]
            self.rest_from = k
            return True
        return False

    def _release_if_due(self, i: int) -> None:
        """The forced loss of support (a ``release`` push or ``lose_support_at``) once its step is reached."""
        step = self.schedule.release_step
        if not self.fallen and step is not None and i >= step:
            is_push = self.schedule.released_by_push()
            self._fall_now(step, "push" if is_push else "collapse", "release" if is_push else "lose_support_at")

    def _draw_noise(self, i: int) -> None:
        """The motor noise of the frame, drawn at its first step."""
        if self.s.motor_noise_nm > 0 and i % self.n_sub == 0:
            self.noise = self.rng.normal(0.0, self.s.motor_noise_nm, self.m.nu)

    def _set_joint_controls(self, i: int) -> None:
        """Servo targets (reference + velocity feed-forward + gravity compensation, or the held pose) and noise."""
        d, ctrl, ids = self.d, self.ctrl, self.ids
        if self.fallen:
            ctrl[:] = self.hold
        else:
            np.multiply(self.servos.ff_vel, self.ref.hinge_vel[i], out=ctrl)
            ctrl += self.ref.hinge[i]
            if self.s.gravity_comp:
                ctrl[ids.upper] += d.qfrc_bias[self.comp_dofs] / self.comp_kp
        d.ctrl[:] = ctrl
        d.qfrc_applied[:] = 0.0
        if self.s.motor_noise_nm > 0:
            d.qfrc_applied[ids.act_dadr] = self.noise

    def _apply_harness(self, i: int) -> None:
        """Clear the external forces; while assisted and not fallen, the pelvis spring-damper (capped)."""
        d = self.d
        d.xfrc_applied[:] = 0.0
        if not (self.assisted and not self.fallen):
            return
        h, ref = self.harness, self.ref
        qpos, qvel = d.qpos, d.qvel
        quat = qpos[3:7]
        R = _quat_mat(quat)
        F = h.kp_pos * (ref.pos[i] - qpos[:3]) + h.kd_pos * (ref.vel[i] - qvel[:3])
        f0, f1, f2 = F.tolist()
        fn = math.sqrt(f0 * f0 + f1 * f1 + f2 * f2)     # = np.linalg.norm, bit for bit
        if fn > h.f_max:
            F *= h.f_max / fn
            fn = h.f_max
        err = self._err
        mujoco.mju_subQuat(err, ref.quat[i], quat)        # local frame of the current pose
        tau = h.kp_rot * (R @ err) + h.kd_rot * (self.ref_omega_world[i] - R @ qvel[3:6])
        t0, t1, t2 = tau.tolist()
        tn = math.sqrt(t0 * t0 + t1 * t1 + t2 * t2)
        if tn > h.t_max:
            tau *= h.t_max / tn
        pelvis = self.ids.pelvis
        d.xfrc_applied[pelvis, :3] = F
        d.xfrc_applied[pelvis, 3:] = tau
        self.f_sq_sum += fn * fn
        self.f_peak = max(self.f_peak, fn)
        self.f_count += 1

    def _apply_pushes(self, i: int) -> None:
        for s0, s1, bid, force, _ in self.schedule.pushes:
            if s0 <= i < s1:
                self.d.xfrc_applied[bid, :3] += force

    def _detect_loss_of_support(self, i: int) -> None:
        """After step ``i``: XCoM error (``subtree_com`` is that of the state before the step: compared with
        reference ``i``) and, with ``detect_falls``, the thresholds against reference ``i + 1``."""
        d, ref, det = self.d, self.ref, self.detector
        com = d.subtree_com[self.ids.pelvis]
        if i > 0 and not self.fallen:
            w0 = math.sqrt(det.g / max(float(ref.com[i, 2]), 0.2))
            ex = (com[:2] - ref.com[i, :2]) + ((com[:2] - self.com_prev[:2]) / self.dt - ref.com_vel[i, :2]) / w0
            xcom_err = math.hypot(float(ex[0]), float(ex[1]))
            self.xcom_peak = max(self.xcom_peak, xcom_err)
        else:
            xcom_err = 0.0
        self.com_prev[:] = com
        if not self.fallen and self.s.detect_falls:
            e0, e1, e2 = (ref.pos[i + 1] - d.qpos[:3]).tolist()
            u0, u1, u2 = _quat_up(d.qpos[3:7])
            r0, r1, r2 = self.ref_up[i + 1].tolist()
            tilt_cos = u0 * r0 + u1 * r1 + u2 * r2        # = the dot product of the two axes, bit for bit
            if xcom_err > det.xcom_tol or math.hypot(e0, e1) > det.pos_tol or e2 > det.drop_tol or \
                    tilt_cos < det.cos_tilt:
                recent = self.schedule.recent(i + 1, 0.5 / self.dt)
                self._fall_now(i + 1, "push" if recent else "lost_balance", "detector")

    def _measure_penetration(self) -> None:
        d = self.d
        if d.ncon:
            self.max_pen = max(self.max_pen, -min(d.contact.dist[:d.ncon].tolist()))

    def _record_frame(self, i: int) -> None:
        """At a frame end: check the state (`PhysicsError`) and keep it."""
        if (i + 1) % self.n_sub:
            return
        d = self.d
        k = (i + 1) // self.n_sub
        fps = self.fps
        if not (np.isfinite(d.qpos).all() and np.isfinite(d.qvel).all()) or \
                float(np.abs(d.qvel).max()) > _MAX_QVEL:
            raise PhysicsError(f"track: the simulation went unstable at t = {k / fps:.3f} s "
                               f"(max |qvel| = {float(np.abs(d.qvel).max()):.3g})")
        if d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number:
            raise PhysicsError(f"track: MuJoCo reported bad accelerations at t = {k / fps:.3f} s")
        self.out[k] = d.qpos
        self.torso_z[k] = d.site_xpos[self.ids.torso_site, 2]

    def _count_still(self) -> None:
        """With ``rest_stop_s``, after the onset: consecutive steps lying on the floor without moving."""
        if self.rest_steps is None or not self.fallen:
            return
        d = self.d
        if d.site_xpos[self.ids.torso_site, 2] < FLOOR_TORSO_M and float(np.abs(d.qvel).max()) < 0.05:
            self.still_steps += 1
        else:
            self.still_steps = 0


# --------------------------------------------------------------------------- tracking: the result
def _fall_timing(sim: _Simulation, fps: float, T: int) -> tuple[float | None, int | None, float | None]:
    """Onset time (s), first fall frame and time from the onset to the floor (s), None where there is none."""
    onset_t = None if sim.onset_step is None else sim.onset_step * sim.dt
    onset_frame = None
    time_to_floor = None
    if onset_t is not None:
        onset_frame = min(int(math.ceil(onset_t * fps - 1e-6)), T)
        down = np.nonzero(sim.torso_z[onset_frame:] < FLOOR_TORSO_M)[0]
        if down.size:
            time_to_floor = float((onset_frame + down[0]) / fps - onset_t)
    return onset_t, onset_frame, time_to_floor


def _fall_labels(motion: Motion, onset_frame: int | None, fall_label: str) -> np.ndarray:
    labels = np.array(motion.labels, dtype=object).copy()
    if onset_frame is not None:
        labels[onset_frame:] = fall_label
    return labels


def _tracking_rms_deg(sim: _Simulation, qref: np.ndarray, onset_frame: int | None) -> float:
    """RMS hinge error (deg) of the frames before the onset (at least frame 0)."""
    end = qref.shape[0] if onset_frame is None else max(onset_frame, 1)
    qadr = sim.ids.act_qadr
    err = sim.out[:end][:, qadr] - qref[:end][:, qadr]
    return float(np.degrees(np.sqrt(np.mean(err ** 2)))) if err.size else 0.0


def _simulation_info(sim: _Simulation, s: TrackSettings, layout, fall: tuple, tracking_rms_deg: float) -> dict:
    """``meta["simulation"]`` (see the module docstring)."""
    onset_t, onset_frame, time_to_floor = fall
    torso_z = sim.torso_z
    return {
        "root": s.root,
        "timestep_s": sim.dt,
        "substeps": sim.n_sub,
        "kp_scale": float(s.kp_scale),
        "kd_scale": float(s.kd_scale),
        "gravity_comp": bool(s.gravity_comp),
        "fall_gain": float(s.fall_gain),
        "assist": s.assist.to_dict() if s.assisted else None,
        "assist_gains": sim.harness.to_dict() if s.assisted else None,
        "assist_force_rms_n": math.sqrt(sim.f_sq_sum / sim.f_count) if sim.f_count else 0.0,
        "assist_force_max_n": sim.f_peak,
        "pushes": [p.to_dict() for p in s.pushes],
        "lose_support_at": s.lose_support_at,
        "fall": onset_t is not None,
        "fall_cause": sim.cause,
        "fall_onset_by": sim.onset_by,
        "fall_onset_s": onset_t,
        "fall_onset_frame": onset_frame,
        "on_floor": bool(torso_z[-1] < FLOOR_TORSO_M),
        "final_torso_height_m": float(torso_z[-1]),
        "min_torso_height_m": float(torso_z.min()),
        "time_to_floor_s": time_to_floor,
        "max_penetration_m": sim.max_pen,
        "xcom_error_max_m": sim.xcom_peak,
        "tracking_rms_deg": tracking_rms_deg,
        "motor_noise_nm": float(s.motor_noise_nm),
        "contact_timeconst_s": s.contact_timeconst,
        "furniture": ({k: list(v) for k, v in layout.items()} if layout is not None else bool(s.furniture)),
        "rest_from_frame": sim.rest_from,
    }


# --------------------------------------------------------------------------- tracking
def track(motion: Motion, settings: TrackSettings | None = None, *, model: mujoco.MjModel | None = None,
          rng: np.random.Generator | None = None, **options) -> Motion:
    """Simulate the humanoid following ``motion`` under PD tracking control.

    Parameters
    ----------
    motion : Motion
        The reference: hinge targets and the reference root pose (for the
        harness and the detector). The simulation starts at its first frame
        with the reference velocities.
    settings : TrackSettings, optional
        How to simulate (default ``TrackSettings()``).
    model : MjModel, optional
        Default: ``build_model(motion.shape, scene=True)`` (the room with its
        floor and furniture). It is copied, never modified.
    rng : numpy.random.Generator, optional
        Source of the motor noise (required when ``motor_noise_nm > 0``).
    **options
        Fields of `TrackSettings` as keywords (``pushes``, ``substeps``,
        ``timestep``, ``kp_scale``, ``kd_scale``, ``root``, ``assist``,
        ``gravity_comp``, ``fall_gain``, ``fall_label``, ``lose_support_at``,
        ``detect_falls``, ``contact_timeconst``, ``furniture``,
        ``motor_noise_nm``, ``rest_stop_s``): they replace those of
        ``settings``. ``track(motion, pushes=..., root="free")`` is
        ``track(motion, TrackSettings(pushes=..., root="free"))``.

    The pipeline of steps is listed in the module docstring.

    Returns
    -------
    Motion
        Same fps, length, shape and activity as ``motion``; ``qpos`` are the
        simulated states, ``labels`` those of ``motion`` until the fall onset
        and ``fall_label`` from it on; ``meta`` = ``motion.meta`` plus
        ``"simulation"`` (see the module docstring).

    Raises
    ------
    PhysicsError
        The simulation went unstable (reported with the time).
    ValueError
        Bad arguments (named).
    TypeError
        ``motion`` is not a Motion, a push is not a `Push`, an unknown keyword.
    """
    if not isinstance(motion, Motion):
        raise TypeError(f"track: motion must be a harsim.motion.trajectory.Motion, got {type(motion).__name__}")
    s = _track_settings(settings, options)
    if s.motor_noise_nm > 0 and rng is None:
        raise ValueError("track: motor_noise_nm > 0 needs rng (a numpy.random.Generator)")

    m, n_sub = _private_model(motion, model, s)
    layout = _furnish(m, s.furniture)
    d = mujoco.MjData(m)
    ids = _indices(m, s.pushes)
    servos = _Servos(m, s.kp_scale, s.kd_scale)
    ref = _reference(m, motion, n_sub, ids)
    harness = _harness_gains(m, ids.pelvis, motion.shape, s.assist)
    detector = _detector(m, motion.shape, s.assist)
    schedule = _push_schedule(s.pushes, ids.push_bodies, m.opt.timestep, s.lose_support_at)

    sim = _Simulation(m, d, s, rng, ids, servos, ref, harness, detector, schedule, n_sub, motion.fps, motion.qpos)
    sim.run()

    fall = _fall_timing(sim, motion.fps, motion.qpos.shape[0])
    labels = _fall_labels(motion, fall[1], s.fall_label)
    meta = dict(motion.meta)
    meta["simulation"] = _simulation_info(sim, s, layout, fall, _tracking_rms_deg(sim, motion.qpos, fall[1]))
    return Motion(sim.out, motion.fps, shape=motion.shape, labels=labels, activity=motion.activity, meta=meta)


# --------------------------------------------------------------------------- falls
def simulate_fall(motion_or_pose, rng: np.random.Generator, *, direction_deg: float | None = None,
                  force_n: float | None = None, t_push: float | None = None, duration_s: float = 3.0,
                  push_duration_s: float = 0.2, mode: str = "push", shape: BodyShape | None = None,
                  fps: float = 30.0, fall_gain: float | None = None, **track_kwargs) -> Motion:
    """A person knocked down by a push (``mode="push"``) or collapsing (``mode="faint"``).

    Parameters
    ----------
    motion_or_pose : Motion, (nq,) qpos, or None
        What the person is doing: a Motion (standing, walking; its first
        ``duration_s`` seconds are used, the last frame held if shorter), or
        one pose held still (with ``shape`` and ``fps``), or None for
        `standing_motion`.
    rng : numpy.random.Generator
        Draws what is not given (always the same number of draws, so a
        seed gives the same fall whatever is fixed).
    direction_deg : float, optional
        Direction of the push in the horizontal plane relative to the
        person's facing at the push, counter-clockwise seen from above:
        0 = pushed from behind (falls forward), 90 = pushed toward their
        left, 180 = pushed backward. Default: uniform in [0, 360).
    force_n : float, optional
        Push magnitude (N); default uniform in [500, 800] N (for 0.2 s: 100 -
        160 N s, far beyond what the harness absorbs).
    t_push : float, optional
        Push (or collapse) time (s); default uniform in [0.3, 0.8] s.
    duration_s : float
        Length of the result (s).
    mode : "push" | "faint"
        "push": the push with ``release=True`` (support lost at the push),
        servos at ``fall_gain`` (default 0.5) afterwards. "faint": the knees
        buckle: support lost at ``t_push``, servo gains drop to
        ``fall_gain`` (default 0.03), plus a small push (a fifth of
        ``force_n``'s range, for 0.1 s) that picks the side it topples to.
    **track_kwargs : passed on to `track`: ``model``, ``settings`` (a `TrackSettings`) or its
        fields (e.g. ``root``, ``assist``). The fall's ``pushes``, ``fall_gain`` (and, for
        "faint", ``lose_support_at``) replace those of ``settings``; ``pushes`` or
        ``lose_support_at`` given here replace the fall's.

    Returns
    -------
    Motion whose frames from the onset on are labelled "falling"; the
    outcome is in ``meta["simulation"]`` (see `track`) and the request (mode,
    direction, force, time) in ``meta["simulation"]["fall_request"]``.
    """
    if mode not in ("push", "faint"):
        raise ValueError(f"simulate_fall: mode must be 'push' or 'faint', got {mode!r}")
    if not isinstance(rng, np.random.Generator):
        raise TypeError("simulate_fall: rng must be a numpy.random.Generator")
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise ValueError(f"simulate_fall: duration_s must be > 0, got {duration_s!r}")
    # fixed number of draws, whatever is given
    draw_dir = float(rng.uniform(0.0, 360.0))
    draw_force = float(rng.uniform(500.0, 800.0))
    draw_t = float(rng.uniform(0.3, 0.8))
    direction_deg = draw_dir if direction_deg is None else float(direction_deg)
    force_n = draw_force if force_n is None else float(force_n)
    t_push = draw_t if t_push is None else float(t_push)
    if not (0 <= t_push < duration_s):
        raise ValueError(f"simulate_fall: t_push={t_push:g} s must lie in [0, duration_s={duration_s:g})")

    base = _as_motion(motion_or_pose, shape, fps, duration_s)
    T = base.qpos.shape[0]
    k = min(int(round(t_push * base.fps)), T - 1)
    q = base.qpos[k, 3:7]
    fwd = _quat_mat(q)[:, 0]
    facing = math.atan2(fwd[1], fwd[0])
    ang = facing + math.radians(direction_deg)
    unit = np.array([math.cos(ang), math.sin(ang), 0.0])
    if mode == "push":
        push = Push(t_push, "torso", tuple(force_n * unit), push_duration_s, release=True)
        kwargs = {"pushes": (push,), "fall_gain": 0.5 if fall_gain is None else fall_gain}
    else:
        push = Push(t_push, "torso", tuple(0.2 * force_n * unit), 0.1, release=False)
        kwargs = {"pushes": (push,), "lose_support_at": t_push,
                  "fall_gain": 0.03 if fall_gain is None else fall_gain}
    kwargs.update(track_kwargs)
    result = track(base, **kwargs)
    result.meta["simulation"]["fall_request"] = {"mode": mode, "direction_deg": direction_deg,
                                                 "force_n": force_n, "t_push": t_push,
                                                 "push_duration_s": push_duration_s}
    return result


def _as_motion(motion_or_pose, shape: BodyShape | None, fps: float, duration_s: float) -> Motion:
    T = max(int(round(duration_s * fps)), 2)
    if motion_or_pose is None:
        return standing_motion(shape, duration_s=T / fps, fps=fps)
    if isinstance(motion_or_pose, Motion):
        mo = motion_or_pose
        T = max(int(round(duration_s * mo.fps)), 2)
        idx = np.minimum(np.arange(T), len(mo) - 1)
        return Motion(mo.qpos[idx], mo.fps, shape=mo.shape, labels=mo.labels[idx], activity=mo.activity,
                      meta=dict(mo.meta))
    q = np.asarray(motion_or_pose, dtype=float)
    if q.ndim != 1:
        raise ValueError(f"simulate_fall: a pose must be one qpos (nq,), got shape {q.shape}")
    shape = BodyShape() if shape is None else shape
    return Motion(np.tile(q, (T, 1)), fps, shape=shape, activity="standing",
                  meta={"source": "physics.simulate_fall pose"})
