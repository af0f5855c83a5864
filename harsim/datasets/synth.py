"""One clip of a dataset, end to end: source motion -> perturbation -> physics -> Kinect.

`synthesize_clip(job, recipe)` is the synthesizer `harsim generate` runs for
each job (`harsim.datasets.jobs.ClipJob`); `simulate_clip` runs the same steps and
also returns the motion, the body and the camera (what `harsim render` draws):

1. the motion: a built-in clip played by `harsim.motion.motions.play` on the
   subject's body, or a CAD-60 recording replayed on the humanoid
   (`harsim.motion.retarget.retarget_cached`, solved once and cached);
2. `harsim.motion.perturb`: body shape, speed and time warp, amplitude and style
   noise, mirroring, start phase, placement in the room, camera pose;
3. `harsim.motion.physics` when needed: clips that hand over to physics (falls) are
   pushed and collapse under gravity; drawn pushes act on any clip;
4. forward kinematics to the 15 joints, occlusion by ray casts from the camera
   against the humanoid's own body (self-occlusion), and the Kinect v1 model
   (`harsim.sensing.sensor`) with the recipe's sensor settings.

Every draw comes from generators spawned from ``job.seed``; the body comes from
``job.subject_seed``, so a simulated person keeps one body for all its clips.
With ``clips.furniture = true`` in the recipe each built-in clip gets the
furniture it is performed at, put where the person was placed
(`clip_furniture`: the seat under a seated clip, a desk in front of computer
work, the table in front of a cooking clip), so it occludes joints in the ray
casts as in a scenario; the clips stay kinematic (no collision). Otherwise only
the body itself occludes joints, except for falls from a seat (sliding off a
chair): that chair is put under the person, in physics and in the ray casts
(`seat_under`).
"""

from __future__ import annotations

import functools

import numpy as np

from recognizer.cad60 import read_sequence
from recognizer.skeleton import Sequence

from harsim.motion import motions, perturb, physics

from harsim.motion import clips
from harsim.datasets import variation
from harsim.world.body import Body, BodyShape, shared_body
from harsim.datasets.jobs import ClipJob
from harsim.motion.trajectory import Motion
from harsim.datasets.recipe import Recipe
from harsim.sensing.occlusion import BodyOcclusion, StaticGeoms
from harsim.world.camera import CameraPose
from harsim.sensing.sensor import KinectConfig, KinectSensor

@functools.lru_cache(maxsize=16)
def _occlusion(body: Body) -> BodyOcclusion:
    """Self-occlusion caster (numba ray casts against the humanoid's own geoms)."""
    return BodyOcclusion(body)


def observe(body: Body, qpos: np.ndarray, camera: CameraPose, config: KinectConfig, rng: np.random.Generator,
            *, labels, fps: float, meta: dict | None = None, static: StaticGeoms | None = None) -> Sequence:
    """What the Kinect sees of a joint-space trajectory: forward kinematics, occlusion, sensor model.

    Occlusion is by the body itself and, when given, by ``static`` geoms
    (furniture: `harsim.sensing.occlusion.StaticGeoms.from_layout`).
    """
    if config.occlusion:     # the joints come out of the occlusion's own kinematics pass (the same bits)
        world, occluded = _occlusion(body).joints_and_mask(qpos, camera.position, static=static,
                                                           own_limbs=config.own_limbs)
    else:
        world, occluded = body.joints_batch(qpos), None
    return KinectSensor(config, camera).observe(world, rng, labels=labels, occluded=occluded, fps=fps, meta=meta)


def source_motion(job: ClipJob, recipe: Recipe, rng: np.random.Generator, shape: BodyShape) -> Motion:
    """The unperturbed motion of a job."""
    if job.kind == "builtin":
        clip = clips.get_clip(job.source_name)
        duration = recipe.clips.duration_s.sample(rng)
        return motions.play(clip, shared_body(shape), duration, rng, fps=recipe.fps)
    if job.kind == "cad60":
        from harsim.motion.retarget import retarget_cached  # heavy: numba IK kernels (~25 ms on every env import), CAD-60 only

        path = job.source_path(recipe)
        seq = read_sequence(path, activity=job.activity, subject=job.subject)
        return retarget_cached(seq).motion
    raise ValueError(f"job {job.sequence_id}: unknown source kind {job.kind!r}")


def seat_under(motion: Motion, furniture: str) -> dict[str, tuple[float, float, float]]:
    """The furniture layout that puts ``furniture``'s seat under a seated motion's first frame.

    The piece's sitting site goes to the pelvis position of frame 0, turned
    with the person (`harsim.motion.clips.furniture_anchor` gives the site in the
    scene; the layout is the pose of the piece's body, as
    `harsim.motion.physics.place_furniture` takes it).
    """
    origin, site_yaw, _ = clips.furniture_anchor(furniture)
    body_xy, body_yaw = clips.furniture_body(furniture)
    q0 = motion.qpos[0]
    f = perturb.forward_xy(q0[3:7])
    turn = float(np.arctan2(f[1], f[0])) - site_yaw
    c, s = np.cos(turn), np.sin(turn)
    rel = np.asarray(body_xy) - np.asarray(origin)                  # body relative to the site, scene frame
    x = float(q0[0] + c * rel[0] - s * rel[1])
    y = float(q0[1] + s * rel[0] + c * rel[1])
    return {furniture: (x, y, float(np.degrees(body_yaw + turn)))}


#: Seated activities done at a desk: a table stands in front of the chair (as `harsim.envs.scenario` plans it).
DESK_ACTIVITIES = ("working on computer",)


def clip_furniture(motion: Motion) -> dict[str, tuple[float, float, float]]:
    """The furniture a placed built-in clip is performed at (``recipe.clips.furniture``): its seat
    under a seated clip (`seat_under`), plus a desk in front of the chair for `DESK_ACTIVITIES`
    (`harsim.motion.clips.desk_pose`), or the table in front of a clip made for the table (cooking); {} for
    a clip without furniture. The layout only occludes (kinematic clips do not collide)."""
    kind = motion.meta.get("furniture", "none")
    if kind not in clips.FURNITURE or kind == "none":
        return {}
    layout = seat_under(motion, kind)
    if kind == "chair" and motion.activity in DESK_ACTIVITIES:
        layout["table"] = clips.desk_pose(layout["chair"])
    return layout


def _fall(motion: Motion, p: perturb.Perturbation, rng: np.random.Generator) -> Motion:
    """Hand a fall clip over to physics at its push time (scaled by the drawn speed).

    A fall from standing is simulated on the bare floor: the person is placed
    anywhere in the room while the furniture stays where scene.xml has it, so
    a collision with it would stop the body on an object nobody sees. A fall
    from a seat (a clip with ``posture = "sitting"``: sliding off a chair) gets
    that one piece, put under the person (`seat_under`). ``fall_mode =
    "faint"`` clips collapse (`harsim.motion.physics.simulate_fall`'s ``mode``) and
    topple to any side. Physics stops once the person has lain still for
    `harsim.motion.physics.REST_STOP_S` (as in the env's scenarios): the rest of the clip holds that
    pose (``meta["simulation"]["rest_from_frame"]``).
    """
    req = motion.meta.get("physics") or {}
    t_push = float(req.get("push_time_s", 0.5 * motion.duration)) / max(p.speed, 1e-6)
    t_push = min(max(t_push, 0.2), max(0.2, motion.duration - 1.0))
    mode = str(req.get("fall_mode", "push"))
    spread = 180.0 if mode == "faint" else 30.0
    direction = float(req.get("push_direction_deg", 0.0)) + float(rng.uniform(-spread, spread))
    seat = req.get("furniture", "none")
    furniture = seat_under(motion, seat) if clips.FURNITURE.get(seat, {}).get("seat") and \
        motion.meta.get("posture") == "sitting" else False
    return physics.simulate_fall(motion, rng, direction_deg=direction, t_push=t_push, mode=mode,
                                 duration_s=motion.duration, fps=motion.fps, furniture=furniture,
                                 rest_stop_s=physics.REST_STOP_S)


def perform(job: ClipJob, recipe: Recipe) -> tuple[Motion, Body, perturb.Perturbation]:
    """What one job's person does, before the sensor sees it: the motion played, perturbed and, for a
    fall or a push, simulated (the ``motion`` of `simulate_clip`, bit for bit), the body and the drawn
    perturbation."""
    g_motion, g_perturb, g_physics, _ = np.random.default_rng(job.seed).spawn(4)
    return _perform(job, recipe, g_motion, g_perturb, g_physics)


def _perform(job: ClipJob, recipe: Recipe, g_motion, g_perturb, g_physics):
    """`perform` with the job's generators for the motion, the perturbation and the physics."""
    base_shape = variation.draw_shape(recipe.subjects, seed=job.subject_seed)
    motion = source_motion(job, recipe, g_motion, base_shape)
    # the activity's view (recipe [views]) replaces the recipe's heading / distance / camera ranges
    p = variation.draw(recipe.perturb_for(job.activity), recipe.subjects, recipe.camera_for(job.activity), g_perturb,
                     shape=base_shape)
    if (motion.meta.get("physics") or {}).get("mode") == "fall":
        p = p.replace(start_phase=0.0)    # a fall clip starts standing (or seated): its push time must hold
    posture = recipe.posture_for(job.activity) if job.kind == "builtin" else {}
    if posture:                           # the recipe's [posture."<activity>"]: a constant change of the clip's pose
        p = p.replace(posture=posture)
    body = shared_body(perturb.body_shape(p))
    motion = perturb.apply(motion, p, body=body)

    wants_fall = (motion.meta.get("physics") or {}).get("mode") == "fall"
    if wants_fall:
        motion = _fall(motion, p, g_physics)
    elif p.pushes:
        motion = physics.track(motion, pushes=perturb.pushes_for(p, motion), rng=g_physics)
    return motion, body, p


def simulate_clip(job: ClipJob, recipe: Recipe) -> tuple[Motion, Body, CameraPose, Sequence]:
    """Simulate one job and observe it with the Kinect model, keeping the intermediate results.

    Returns
    -------
    motion : Motion
        The final (perturbed, physics-simulated) motion of the humanoid: its
        ``qpos`` (T, nq) at ``motion.fps`` is what the sensor observed.
    body : Body
        The simulated person (humanoid-only model, ``scene=False``).
    camera : CameraPose
        The drawn Kinect pose.
    sequence : Sequence
        What `synthesize_clip` returns (the same object; ``meta`` without the
        id / subject / source / seed that `harsim.datasets.generate.run_job` adds).
    """
    g_motion, g_perturb, g_physics, g_sensor = np.random.default_rng(job.seed).spawn(4)
    motion, body, p = _perform(job, recipe, g_motion, g_perturb, g_physics)
    camera = perturb.camera_pose(p)
    config = recipe.sensor.kinect_config()
    meta = {"perturbation": p.to_dict(), "clip": motion.meta.get("clip"),
            "simulation": motion.meta.get("simulation")}
    layout = (motion.meta.get("simulation") or {}).get("furniture")
    if not (isinstance(layout, dict) and layout) and recipe.clips.furniture and job.kind == "builtin":
        layout = clip_furniture(motion)
        if layout:
            meta["furniture"] = {k: list(v) for k, v in layout.items()}
    static = StaticGeoms.from_layout(layout) if isinstance(layout, dict) and layout else None
    seq = observe(body, motion.qpos, camera, config, g_sensor, labels=motion.labels, fps=motion.fps,
                  meta={k: v for k, v in meta.items() if v is not None}, static=static)
    return motion, body, camera, seq


def synthesize_clip(job: ClipJob, recipe: Recipe) -> Sequence:
    """Simulate one job and observe it with the Kinect model; returns its `Sequence` (see `simulate_clip`)."""
    return simulate_clip(job, recipe)[3]

