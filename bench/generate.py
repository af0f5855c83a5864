"""Throughput of the skeleton pipeline: kinematic replay -> self-occlusion rays -> Kinect model.

Prints, never asserts. One core: numba and the BLAS run one thread and the
process is pinned to one CPU (``--no-pin`` leaves the affinity alone).

    python bench/generate.py [--frames 30000] [--loop-frames N] [--json FILE]

The replay: built-in clips (`harsim.motion.motions.play`) on the reference body,
each perturbed by `harsim.motion.perturb` (speed, time warp, amplitude, style noise,
mirror, placement in front of the nominal camera; the body is kept), joined
to ``--frames`` frames at 30 fps and observed by one camera.

Two implementations of the same steps, on the same frames:

- vectorised: `Body.joints_batch` (numba FK over the whole replay) ->
  `harsim.sensing.occlusion.BodyOcclusion.mask` (numba FK of the geoms + analytic
  ray-primitive tests) -> `KinectSensor.observe`;
- loop (the peer): per frame ``data.qpos = q``, ``mj_kinematics``, read
  ``site_xpos``; `harsim.sensing.raycast.ray_occlusion` for that frame (one
  ``mj_multiRay``, ``mj_ray`` walks past the joint's own geoms); the Kinect
  effects of that frame with numpy (camera transform, view test, bias,
  AR(1) depth noise, outliers, latency, drops, quantisation).

Compile time is excluded (a warm-up call first); the vectorised figures are
those of the fastest of ``--repeats`` runs, the loop runs once over ``--loop-frames`` frames
(default: all). ``--json FILE`` writes frames_per_second (vectorised),
loop_frames_per_second, ratio_vs_loop, the per-stage rates of both, n_frames,
occluded_share and the agreement of the two occlusion masks.

End to end (issue 11): ``end_to_end_frames_per_second`` is the real
``harsim generate`` path (`harsim.datasets.generate.generate`: plan, clip playback,
perturbation, physics for falls and pushes, forward kinematics, occlusion,
Kinect model, Parquet parts, manifest) on ``--e2e-recipe`` (daily-living: 24
activities, falls included), one worker, in a fresh temporary folder, after a
warm-up run of the smoke recipe (compile excluded). ``--e2e-recipe none`` skips it.
Inside that run, every ``physics.simulate_fall`` call of the path is timed:
``physics_real_time_factor`` is the seconds MuJoCo stepped (up to the frame
where a fallen body came to rest, after which the pose is held) over the wall
seconds, ``physics_clip_real_time_factor`` the fall clips' whole length over
them (issue 11: falls >= 100x real time), ``physics_falls`` / ``physics_seconds``
the count and the wall time. ``--e2e-repeats N`` reports the fastest of N
runs (``end_to_end_runs_seconds`` keeps them all): on a shared machine one
run's rate can move by 1.5x from the next.
Its ratio to ``frames_per_second`` is what the per-clip Python around the
kernels costs. ``end_to_end_frames_per_cpu_second`` divides the same frames by
the process's CPU time instead (``end_to_end_cpu_seconds``), leaving out the
time spent waiting for the disk (the fsyncs of the final files).
``end_to_end_stage_seconds`` splits the fastest run by step (`stage_timers`:
playback, perturbation draws, perturbation, physics of the falls, observation,
part encoding, part writing, finalize), wall-clock timers around the path's own
calls.

The physics peer (`bare_mj_step`): MuJoCo's ``mj_step`` alone, in C, on each
fall's own model and step size, from poses of that fall. ``physics_us_per_step``
(the path) over ``physics_bare_mj_step_us`` (the peer) is what the controller,
harness, detector and Python around MuJoCo cost; ``physics_bare_real_time_factor``
is the most a stepped second can reach on this machine, and
``end_to_end_ceiling_frames_per_second`` the most the end-to-end run could reach
if nothing but the kernels (at ``frames_per_second``) and ``mj_step`` ran: a
target above it is out of this machine's reach, whatever the code around them.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
os.environ.setdefault("MUJOCO_GL", "egl")

import argparse  # noqa: E402
import contextlib  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import mujoco  # noqa: E402
import numba  # noqa: E402

from recognizer.outputs import check_report, write_report  # noqa: E402
from harsim.motion import motions, perturb  # noqa: E402
from harsim.datasets import variation
from harsim.world.body import Body  # noqa: E402
from harsim.sensing.occlusion import CONTAIN_TOL, BodyOcclusion, body_geomgroups  # noqa: E402
from harsim.sensing.raycast import ray_occlusion  # noqa: E402
from harsim.sensing.sensor import INFERRED, NOT_TRACKED, TRACKED, KinectConfig, KinectSensor  # noqa: E402
from harsim.world.camera import CameraPose  # noqa: E402
from recognizer.skeleton import N_JOINTS  # noqa: E402

TARGET_FPS = 20_000
FPS = 30.0
CLIPS = ("walking", "waving-with-arm", "drinking-water", "cooking-chopping", "talking-on-the-phone",
         "writing-on-whiteboard", "brushing-teeth", "walking-circle", "opening-pill-container", "still")


# --------------------------------------------------------------------------- replay
def build_replay(body: Body, n_frames: int, seed: int = 0) -> np.ndarray:
    """qpos (n_frames, nq): perturbed built-in clips, one after another, on ``body``."""
    rng = np.random.default_rng(seed)
    seg_s = max(2.0, n_frames / FPS / len(CLIPS))
    parts, total, k = [], 0, 0
    while total < n_frames:
        name = CLIPS[k % len(CLIPS)]
        k += 1
        g_play, g_pert = rng.spawn(2)
        m = motions.play(name, body, seg_s, g_play, fps=FPS)
        p = variation.draw(rng=g_pert, shape=body.shape).replace(pushes=())
        out = perturb.apply(m, p, body=body, reshape=False)
        parts.append(out.qpos)
        total += len(out)
    return np.ascontiguousarray(np.concatenate(parts)[:n_frames])


def camera() -> CameraPose:
    """The nominal camera the perturbation places people in front of (origin, facing +x), 1 m high."""
    return CameraPose(position=(0.0, 0.0, 1.0), yaw=0.0, pitch=math.radians(-5.0))


# --------------------------------------------------------------------------- vectorised
def vectorised(body: Body, occ: BodyOcclusion, sensor: KinectSensor, qpos: np.ndarray, seed: int):
    """(joints, mask, Sequence, seconds per stage) of one pass."""
    t0 = time.perf_counter()
    world = body.joints_batch(qpos)
    t1 = time.perf_counter()
    mask = occ.mask(qpos, sensor.camera.position, world)
    t2 = time.perf_counter()
    seq = sensor.observe(world, np.random.default_rng(seed), occluded=mask, fps=FPS)
    t3 = time.perf_counter()
    return world, mask, seq, {"fk": t1 - t0, "occlusion": t2 - t1, "sensor": t3 - t2}


# --------------------------------------------------------------------------- loop peer
class LoopKinect:
    """The Kinect effects of `KinectSensor.observe`, one frame at a time with numpy (default config)."""

    def __init__(self, config: KinectConfig, cam: CameraPose, rng: np.random.Generator) -> None:
        self.c, self.cam, self.rng = config, cam, rng
        self.R = cam.rotation
        self.origin = self.R @ np.asarray(cam.position)
        self.focal = cam.focal
        self.bias = rng.standard_normal((N_JOINTS, 3)) * (config.noise * config.bias_sd)
        self.e = None
        self.delay: list[tuple[np.ndarray, np.ndarray]] = []
        self.prev_out = None
        self.prev_dropped = False
        self.t = 0

    def step(self, world: np.ndarray, occluded: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c, cam, rng = self.c, self.cam, self.rng
        P = world @ self.R.T - self.origin                                  # 1. camera transform
        x, y, z = P[:, 0], P[:, 1], P[:, 2]                                 # 2. visibility
        visible = ((z >= cam.near) & (z <= cam.far) & (np.abs(x) * self.focal <= 0.5 * cam.width * z)
                   & (np.abs(y) * self.focal <= 0.5 * cam.height * z))
        inferred = visible & occluded                                       # 3. occlusion
        conf = np.where(visible, np.where(inferred, INFERRED, TRACKED), NOT_TRACKED)
        degraded = inferred | ~visible
        w = rng.standard_normal((N_JOINTS, 3))                              # 5. AR(1) depth noise
        self.e = w if self.e is None else c.jitter_rho * self.e + math.sqrt(1 - c.jitter_rho ** 2) * w
        s = np.where(degraded, c.noise * c.inferred_noise_factor, c.noise)
        sd = np.empty((N_JOINTS, 3))
        sd[:, 0] = sd[:, 1] = s * c.lateral_px / self.focal * np.abs(z)
        sd[:, 2] = s * (c.axial_a + c.axial_b * (z - c.axial_z0) ** 2)
        M = P + self.bias + sd * self.e                                     # 4. bias
        jump = (rng.random(N_JOINTS) < c.outlier_prob) & degraded           # 6. outliers
        if jump.any():
            M[jump] += rng.standard_normal((int(jump.sum()), 3)) * (c.noise * c.outlier_sd)
        self.delay.append((M, conf))                                        # 7. latency
        if len(self.delay) > c.latency_frames + 1:
            self.delay.pop(0)
        M, conf = self.delay[0]
        p = c.drop_burst if self.prev_dropped else c.p_drop                 # 9. drops
        dropped = self.t > 0 and rng.random() < p
        self.prev_dropped = dropped
        if dropped:
            M, conf = self.prev_out
        self.prev_out = (M, conf)
        self.t += 1
        return np.rint(M / c.quantum) * c.quantum, conf                    # 10. quantisation


def loop(body: Body, config: KinectConfig, cam: CameraPose, qpos: np.ndarray, seed: int):
    """(joints, mask, positions, confidence, seconds per stage) of the per-frame loop."""
    m = body.model
    d = mujoco.MjData(m)
    sites = body.site_ids
    gg = body_geomgroups(m)
    cam_pos = np.asarray(cam.position)
    sensor = LoopKinect(config, cam, np.random.default_rng(seed))
    T = qpos.shape[0]
    world = np.empty((T, N_JOINTS, 3))
    mask = np.empty((T, N_JOINTS), dtype=bool)
    pos = np.empty((T, N_JOINTS, 3))
    conf = np.empty((T, N_JOINTS))
    spent = {"fk": 0.0, "occlusion": 0.0, "sensor": 0.0}
    for t in range(T):
        t0 = time.perf_counter()
        d.qpos[:] = qpos[t]
        mujoco.mj_kinematics(m, d)
        J = d.site_xpos[sites].copy()
        t1 = time.perf_counter()
        occ = ray_occlusion(m, d, cam_pos, J, geomgroup=gg, flg_static=False, contain_tol=CONTAIN_TOL)
        t2 = time.perf_counter()
        pos[t], conf[t] = sensor.step(J, occ)
        t3 = time.perf_counter()
        world[t], mask[t] = J, occ
        spent["fk"] += t1 - t0
        spent["occlusion"] += t2 - t1
        spent["sensor"] += t3 - t2
    return world, mask, pos, conf, spent


# --------------------------------------------------------------------------- main
def _rates(n: int, seconds: dict[str, float]) -> dict[str, float]:
    out = {f"{k}_fps": n / v if v > 0 else float("inf") for k, v in seconds.items()}
    out["total_fps"] = n / sum(seconds.values())
    return out


def bare_mj_step(falls, every: int = 10) -> dict:
    """The physics peer: MuJoCo's ``mj_step`` alone (no controller, harness, detector or recording) on
    each fall's own model and step, from every ``every``-th frame it stepped (its pose, and its velocity
    from the next frame), one frame's steps timed after one untimed (the solver's warm start), in C
    (``mj_step(m, d, nstep)``); zero controls, so the
    contacts and the solver's work are those of the fall's states, approximately. ``falls``: (motion,
    frames stepped) pairs.

    Returns ``physics_bare_mj_step_us`` (mean microseconds per step), ``physics_steps`` (steps the
    falls took) and ``physics_bare_real_time_factor``, the most a stepped second can gain on this
    machine: 1 / (bare seconds per step x steps per second)."""
    import copy

    from harsim.motion import physics
    from harsim.world.body import build_model

    if not falls:
        return {"physics_bare_mj_step_us": None, "physics_steps": 0, "physics_bare_real_time_factor": None}
    total_s, total_steps, steps_taken, dts = 0.0, 0, 0, []
    for motion, stepped in falls:
        info = motion.meta["simulation"]
        dt = float(info["timestep_s"])
        n_sub = max(1, int(round(1.0 / (motion.fps * dt))))
        steps_taken += int(stepped) * n_sub
        m = copy.copy(build_model(motion.shape, scene=True))
        m.opt.timestep = dt
        layout = info.get("furniture")
        physics.place_furniture(m, layout if isinstance(layout, dict) else {})
        d = mujoco.MjData(m)
        for k in range(0, max(1, int(stepped)), every):
            mujoco.mj_resetData(m, d)
            d.qpos[:] = motion.qpos[k]
            if k + 1 < len(motion.qpos):      # the frame's velocity, from the next frame
                mujoco.mj_differentiatePos(m, d.qvel, 1.0 / motion.fps, motion.qpos[k], motion.qpos[k + 1])
            mujoco.mj_forward(m, d)
            mujoco.mj_step(m, d, n_sub)       # one frame untimed: the solver's warm start settles
            t0 = time.perf_counter()
            mujoco.mj_step(m, d, n_sub)
            total_s += time.perf_counter() - t0
            total_steps += n_sub
        dts.append(dt)
    us = 1e6 * total_s / total_steps
    return {"physics_bare_mj_step_us": us, "physics_steps": steps_taken,
            "physics_bare_real_time_factor": float(np.mean(dts)) / (us * 1e-6)}


@contextlib.contextmanager
def stage_timers():
    """Wall-clock seconds of the steps of the ``harsim generate`` path (the functions the path calls
    through their modules, wrapped while the block runs), summed per step into the yielded dict:
    clip playback, drawing the perturbation, perturbation, observation (kinematics, occlusion, Kinect
    model), part encoding and writing, finalize. Physics is timed by `end_to_end` itself."""
    from harsim.datasets import dataset, synth

    steps = [(synth.motions, "play", "playback"), (synth.variation, "draw", "perturbation draws"),
             (synth.perturb, "apply", "perturbation"), (synth, "observe", "observation"),
             (dataset, "part_bytes", "part encoding"), (dataset, "write_part_bytes", "part writing"),
             (dataset, "finalize", "finalize")]
    seconds: dict[str, float] = {}
    originals = [(owner, name, getattr(owner, name)) for owner, name, _ in steps]

    def timed(fn, label):
        def wrapper(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                seconds[label] = seconds.get(label, 0.0) + time.perf_counter() - t0
        return wrapper

    for (owner, name, label), (_, _, fn) in zip(steps, originals):
        setattr(owner, name, timed(fn, label))
    try:
        yield seconds
    finally:
        for owner, name, fn in originals:
            setattr(owner, name, fn)


def end_to_end(recipe_name: str, repeats: int = 1) -> dict:
    """The real ``harsim generate`` path, one worker, timed after a warm-up run of the smoke recipe; with
    ``repeats`` > 1 the fastest of that many runs (each into a fresh folder), every run's seconds kept."""
    import tempfile

    from harsim.datasets.generate import DEFAULT_SYNTHESIZER, generate
    from harsim.datasets.recipe import load_recipe

    from harsim.motion import physics

    recipe = load_recipe(recipe_name)
    falls: list = []                # (wall seconds, seconds stepped by MuJoCo, seconds of the clip) per fall
    real = physics.simulate_fall

    def timed(*args, **kwargs):     # the generate path's own calls (synth: physics.simulate_fall), timed
        t0 = time.perf_counter()
        motion = real(*args, **kwargs)
        wall = time.perf_counter() - t0
        info = motion.meta["simulation"]
        stepped = info["rest_from_frame"] if info["rest_from_frame"] is not None else len(motion) - 1
        falls.append((wall, stepped / motion.fps, (len(motion) - 1) / motion.fps, motion, stepped))
        return motion

    with tempfile.TemporaryDirectory(prefix="harsim-bench-") as tmp:
        generate(load_recipe("smoke"), Path(tmp) / "warm-up", DEFAULT_SYNTHESIZER, workers=1, progress=False)
        physics.simulate_fall = timed
        runs = []                   # (wall seconds, CPU seconds, the run's falls, manifest, stages) per run
        try:
            with stage_timers() as stages:
                for k in range(max(1, int(repeats))):
                    falls = []
                    stages.clear()
                    t0, c0 = time.perf_counter(), time.process_time()
                    manifest = generate(recipe, Path(tmp) / f"{recipe.name}-{k}", DEFAULT_SYNTHESIZER, workers=1,
                                        progress=False)
                    runs.append((time.perf_counter() - t0, time.process_time() - c0, falls, manifest, dict(stages)))
        finally:
            physics.simulate_fall = real
    seconds, cpu, falls, manifest, stage_s = min(runs, key=lambda r: r[0])
    stage_s["physics (falls)"] = sum(f[0] for f in falls)
    counts = manifest["counts"]
    wall, stepped, clip = (sum(f[i] for f in falls) for i in range(3))
    bare = bare_mj_step([(f[3], f[4]) for f in falls])
    return {**bare, "end_to_end_frames_per_second": counts["frames"] / seconds, "end_to_end_seconds": seconds,
            "end_to_end_runs_seconds": [r[0] for r in runs],
            "end_to_end_cpu_seconds": cpu, "end_to_end_frames_per_cpu_second": counts["frames"] / cpu,
            "end_to_end_frames": int(counts["frames"]), "end_to_end_sequences": int(counts["sequences"]),
            "end_to_end_recipe": recipe.name, "end_to_end_failures": int(counts["failures"]),
            "physics_falls": len(falls), "physics_seconds": wall,
            "physics_us_per_step": 1e6 * wall / bare["physics_steps"] if bare["physics_steps"] else None,
            "end_to_end_stage_seconds": dict(sorted(stage_s.items(), key=lambda kv: -kv[1])),
            "physics_real_time_factor": stepped / wall if wall else float("nan"),
            "physics_clip_real_time_factor": clip / wall if wall else float("nan")}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=30_000, help="frames of the replay (default 30000)")
    ap.add_argument("--loop-frames", type=int, default=None, help="frames the loop peer runs (default: all)")
    ap.add_argument("--repeats", type=int, default=5, help="best of this many vectorised runs (default 5)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-pin", action="store_true", help="do not pin the process to one CPU")
    ap.add_argument("--e2e-recipe", default="daily-living",
                    help="recipe of the end-to-end run (a built-in name or a file; 'none' skips it)")
    ap.add_argument("--e2e-repeats", type=int, default=1,
                    help="fastest of this many end-to-end runs (default 1; a shared machine wants 3 or more)")
    ap.add_argument("--json", type=Path, default=None, help="write the figures to this file")
    ap.add_argument("--force", action="store_true", help="overwrite --json even if this bench did not write it")
    args = ap.parse_args(argv)
    if args.json:
        try:
            check_report(args.json, "bench/generate.py", force=args.force,
                         legacy_keys=("ratio_vs_loop", "loop_frames_per_second", "meets_target"))
        except ValueError as exc:
            print(f"bench/generate.py: error: {exc}", file=sys.stderr)
            return 2

    pinned = None
    if not args.no_pin and hasattr(os, "sched_setaffinity"):
        pinned = min(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {pinned})
    numba.set_num_threads(1)

    t_build = time.perf_counter()
    body = Body()
    qpos = build_replay(body, args.frames, args.seed)
    cam = camera()
    config = KinectConfig()
    sensor = KinectSensor(config, cam)
    occ = BodyOcclusion(body)
    t_build = time.perf_counter() - t_build
    T = qpos.shape[0]

    # warm-up: compile (or load) every kernel outside the timings
    t_warm = time.perf_counter()
    vectorised(body, occ, sensor, qpos[:256], args.seed)
    loop(body, config, cam, qpos[:8], args.seed)
    t_warm = time.perf_counter() - t_warm

    best = None
    for _ in range(max(1, args.repeats)):
        world, mask, seq, sec = vectorised(body, occ, sensor, qpos, args.seed)
        if best is None or sum(sec.values()) < sum(best.values()):
            best = sec
    vec = _rates(T, best)

    n_loop = T if args.loop_frames is None else max(1, min(T, args.loop_frames))
    w_loop, m_loop, _, _, sec_loop = loop(body, config, cam, qpos[:n_loop], args.seed)
    lp = _rates(n_loop, sec_loop)

    result = {
        "frames_per_second": vec["total_fps"],
        "loop_frames_per_second": lp["total_fps"],
        "ratio_vs_loop": vec["total_fps"] / lp["total_fps"],
        "target_frames_per_second": TARGET_FPS,
        "meets_target": bool(vec["total_fps"] >= TARGET_FPS),
        "stages": {"fk_fps": vec["fk_fps"], "occlusion_fps": vec["occlusion_fps"], "sensor_fps": vec["sensor_fps"]},
        "loop_stages": {"fk_fps": lp["fk_fps"], "occlusion_fps": lp["occlusion_fps"],
                        "sensor_fps": lp["sensor_fps"]},
        "n_frames": T,
        "loop_n_frames": n_loop,
        "occluded_share": float(mask.mean()),
        "occlusion_agreement_vs_loop": float((mask[:n_loop] == m_loop).mean()),
        "max_joint_difference_m": float(np.abs(world[:n_loop] - w_loop).max()),
        "in_view_share": float((seq.confidence > 0).mean()),
        "threads": {"numba": numba.get_num_threads(), "pinned_cpu": pinned},
        "seconds": {"build_replay": t_build, "warm_up": t_warm,
                    "vectorised": sum(best.values()), "loop": sum(sec_loop.values())},
        "versions": {"mujoco": mujoco.__version__, "numba": numba.__version__, "numpy": np.__version__},
    }

    if args.e2e_recipe != "none":
        result.update(end_to_end(args.e2e_recipe, args.e2e_repeats))
        # the kernels' rate for every frame plus mj_step alone for the falls' steps, nothing else
        result["end_to_end_ceiling_frames_per_second"] = result["end_to_end_frames"] / (
            result["end_to_end_frames"] / result["frames_per_second"]
            + 1e-6 * result["physics_steps"] * (result["physics_bare_mj_step_us"] or 0.0))
        print(f"end to end (harsim generate {args.e2e_recipe}, 1 worker): {result['end_to_end_frames']:,} frames of "
              f"{result['end_to_end_sequences']} sequences in {result['end_to_end_seconds']:.1f} s = "
              f"{result['end_to_end_frames_per_second']:,.0f} frames/s "
              f"({result['end_to_end_frames_per_second'] / result['frames_per_second']:.1%} of the kernels' rate); "
              f"{result['end_to_end_cpu_seconds']:.1f} s of CPU time = "
              f"{result['end_to_end_frames_per_cpu_second']:,.0f} frames per CPU second")
        print(f"physics for falls inside it: {result['physics_falls']} falls, {result['physics_seconds']:.1f} s; "
              f"{result['physics_real_time_factor']:.1f}x real time over the seconds MuJoCo stepped, "
              f"{result['physics_clip_real_time_factor']:.1f}x over the fall clips' length (target 100x)")
        st = result["end_to_end_stage_seconds"]
        print("  where its time went: " + ", ".join(f"{k} {v:.2f} s ({v / result['end_to_end_seconds']:.0%})"
                                                  for k, v in st.items())
              + f"; the rest {result['end_to_end_seconds'] - sum(st.values()):.2f} s")
        if result["physics_steps"]:
            print(f"  per MuJoCo step: {result['physics_us_per_step']:.1f} us on the path against "
                  f"{result['physics_bare_mj_step_us']:.1f} us for mj_step alone (the peer, same models and poses): "
                  f"{result['physics_us_per_step'] / result['physics_bare_mj_step_us']:.2f}x; mj_step alone "
                  f"allows at most {result['physics_bare_real_time_factor']:.0f}x real time per stepped second here")
        print(f"  ceiling of this machine for that run: the kernels' rate for every frame plus mj_step alone for "
              f"the falls' steps = {result['end_to_end_ceiling_frames_per_second']:,.0f} frames/s (target 30,000)")

    print(f"replay: {T} frames ({T / FPS:.0f} s at 30 fps) of {len(CLIPS)} perturbed clips; "
          f"occluded {result['occluded_share']:.1%} of joint-frames; one core "
          f"(numba threads {numba.get_num_threads()}, cpu {pinned})")
    print(f"{'':12s}{'total':>12s}{'fk':>12s}{'occlusion':>12s}{'sensor':>12s}   frames/s")
    for name, r in (("vectorised", vec), ("loop", lp)):
        print(f"{name:12s}{r['total_fps']:12,.0f}{r['fk_fps']:12,.0f}{r['occlusion_fps']:12,.0f}"
              f"{r['sensor_fps']:12,.0f}")
    print(f"ratio vs loop: {result['ratio_vs_loop']:.1f}x   target {TARGET_FPS:,} frames/s: "
          f"{'met' if result['meets_target'] else 'NOT met'}   occlusion masks agree on "
          f"{result['occlusion_agreement_vs_loop']:.4%} of the loop's joint-frames")
    if args.json is not None:
        write_report(args.json, result, "bench/generate.py")
        print(f"wrote {args.json}")
    return result


if __name__ == "__main__":
    sys.exit(main())
