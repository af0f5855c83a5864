"""Steps per second of the harsim environments, against Gymnasium's own Humanoid-v5 on this machine.

Prints, never asserts.

    python bench/env.py [--steps 30000] [--duration-s 60] [--json FILE]

Measured, each over ``--steps`` environment steps with a fixed random action
sequence (no agent cost), resets included:

- ``harsim/ActivityStream-v0`` and ``harsim/AssistiveRobot-v0`` through
  `gymnasium.make` (all of its wrappers), on a pool of ``--scenarios`` 60 s
  scenarios (``n_scenarios``) simulated once before the clock starts: what
  training on a fixed set of scenarios costs. A fresh scenario's simulation
  (``scenario_simulation_s``) and the recognizer's pass over a new stream
  (``recognizer_pass_s``) are timed apart: they are paid once per new
  scenario, not per step;
- `gymnasium.make_vec` of ActivityStream (``vector_sync_sps``,
  ``vector_async_sps``) and of AssistiveRobot with 2 environments, autoreset
  mode NEXT_STEP (Gymnasium's default, stated in the output); steps/s counts
  environment steps (2 per vector step). Async uses the platform's default
  start method (fork on Linux): `harsim` selects numba's fork-safe threading
  layer on import;
- the native batched vector env (`harsim.envs.vector_env`, what ``make_vec(id, n)``
  gives by default): ``vector_native_sps`` for ``--native-envs`` (64)
  ActivityStream streams and ``assistive_vector_native_sps`` for AssistiveRobot,
  on a pool of ``--native-scenarios`` (64) distinct 60 s scenarios
  (`harsim.envs.vector_env.pool_cache`: `harsim.envs.pool.scenario_pool` on disk, seeds
  0-63 of the training split), every scenario loaded once before the clock
  starts; ``--native-steps`` env steps, autoresets included;
- ``async_fork_ok``: ``make_vec(ActivityStream, 2, vectorization_mode="async")``
  with no other argument, after this process ran simulations and the
  recognizer, steps with forked workers (true) or fails (false, with the error);
- the peer: ``gymnasium.make("Humanoid-v5")`` with random actions (MuJoCo
  physics, 5 substeps per step). Gymnasium's MuJoCo envs import ``imageio`` (in
  the ``gymnasium[mujoco]`` extra) for their human-mode frame saving only; when
  it is missing a stand-in module is installed so the env can run, and the
  output says so. A raw ``mujoco.mj_step`` loop on Gymnasium's humanoid.xml (5
  steps per env step) is measured as well.

``fresh_reset_ms`` (issue 11): the median milliseconds of a reset on a
scenario never simulated before (a new env each time, so no cache), also
apart for scenarios without a fall (``fresh_reset_ms_no_fall``, target <= 50)
and with one (``fresh_reset_ms_fall``, target <= 150). ``fresh_reset_observe_ms`` is the
median time of the one step of a reset that runs only kernels over every frame of the 60 s (forward
kinematics, occlusion, the Kinect model: `harsim.datasets.synth.observe`): a reset cannot take less
on this machine, and what is above it is clip playback, perturbation and blending.

Targets (issue): >= 20,000 steps/s for ActivityStream, >= 5,000 for AssistiveRobot,
>= 1,000,000 for the native vector env (64 streams), async_fork_ok true.
``--json FILE`` writes activity_stream_sps, assistive_robot_sps,
humanoid_v5_sps, vector_sync_sps, vector_async_sps, vector_native_sps,
assistive_vector_native_sps, async_fork_ok and the details.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
os.environ.setdefault("MUJOCO_GL", "egl")

import argparse  # noqa: E402
import importlib.util  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import types  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import gymnasium as gym  # noqa: E402
import mujoco  # noqa: E402
from gymnasium.vector import AutoresetMode  # noqa: E402

from recognizer.outputs import check_report, write_report  # noqa: E402
from harsim.envs.registry import ACTIVITY_STREAM_ID, ASSISTIVE_ROBOT_ID, register_envs  # noqa: E402

TARGETS = {"activity_stream_sps": 20_000, "assistive_robot_sps": 5_000, "vector_native_sps": 1_000_000}
AUTORESET = AutoresetMode.NEXT_STEP
NUM_ENVS = 2


def _actions(space: gym.Space, n: int, seed: int = 0) -> list:
    """``n`` random actions drawn before the clock starts (ints for Discrete, arrays for Box)."""
    rng = np.random.default_rng(seed)
    if isinstance(space, gym.spaces.Discrete):
        return rng.integers(0, int(space.n), n).tolist()
    return list(rng.uniform(space.low, space.high, (n, *space.shape)).astype(space.dtype))


def time_env(env: gym.Env, steps: int, seed: int = 0) -> float:
    """Steps per second of ``env`` over ``steps`` steps (resets included)."""
    actions = _actions(env.action_space, steps, seed)
    env.reset(seed=seed)
    step, reset = env.step, env.reset
    t0 = time.perf_counter()
    for a in actions:
        _, _, terminated, truncated, _ = step(a)
        if terminated or truncated:
            reset()
    return steps / (time.perf_counter() - t0)


def time_vector(venv, steps: int, warmup: int, seed: int = 0) -> float:
    """Environment steps per second of a vector env (``NUM_ENVS`` per call), after ``warmup`` calls."""
    n = venv.num_envs
    acts = np.random.default_rng(seed).integers(0, int(venv.single_action_space.n), (warmup + steps // n, n))
    venv.reset(seed=seed)
    for a in acts[:warmup]:
        venv.step(a)
    t0 = time.perf_counter()
    for a in acts[warmup:]:
        venv.step(a)
    return (len(acts) - warmup) * n / (time.perf_counter() - t0)


def humanoid_v5(steps: int) -> tuple[float | None, str]:
    """Humanoid-v5 steps/s and a note on how it was made."""
    note = "gymnasium.make('Humanoid-v5')"
    if importlib.util.find_spec("imageio") is None:
        sys.modules.setdefault("imageio", types.ModuleType("imageio"))
        note += (" with a stand-in 'imageio' module: the gymnasium[mujoco] extra is not installed here, and "
                 "gymnasium.envs.mujoco imports imageio for human-mode frame saving only")
    try:
        env = gym.make("Humanoid-v5")
    except Exception as exc:  # noqa: BLE001 - report whatever stops it
        return None, f"{note} failed: {type(exc).__name__}: {exc}"
    try:
        sps = time_env(env, steps)
    finally:
        env.close()
    return sps, note + f" (mujoco {mujoco.__version__})"


def humanoid_raw(steps: int, frame_skip: int = 5) -> float:
    """Env-step equivalents per second of bare mj_step on Gymnasium's humanoid.xml (random controls)."""
    path = Path(gym.__file__).parent / "envs" / "mujoco" / "assets" / "humanoid.xml"
    m = mujoco.MjModel.from_xml_path(str(path))
    d = mujoco.MjData(m)
    ctrl = np.random.default_rng(0).uniform(-0.4, 0.4, (steps, m.nu))
    t0 = time.perf_counter()
    for k in range(steps):
        d.ctrl[:] = ctrl[k]
        for _ in range(frame_skip):
            mujoco.mj_step(m, d)
        if d.qpos[2] < 1.0:          # Humanoid-v5's healthy_z_range lower bound: start again
            mujoco.mj_resetData(m, d)
    return steps / (time.perf_counter() - t0)


def fresh_costs(duration_s: float, seeds=(101, 102, 103)) -> dict[str, float]:
    """Seconds to simulate a new scenario and for the recognizer to pass over its stream."""
    from harsim.envs.scenario import draw_scenario
    from harsim.envs.simulation import simulate
    from harsim.envs.keypose_model import default_model
    from recognizer.online import StreamingRecognizer

    sim_s, rec_s, frames = [], [], []
    rec = StreamingRecognizer(default_model())
    for s in seeds:
        sc = draw_scenario(s, duration_s=duration_s)
        t0 = time.perf_counter()
        out = simulate(sc)
        sim_s.append(time.perf_counter() - t0)
        seq = out.sequence
        frames.append(seq.n_frames)
        rec.reset()
        t0 = time.perf_counter()
        rec.push_many(seq.positions.astype(np.float32), seq.confidence.astype(np.float32))
        rec_s.append(time.perf_counter() - t0)
    return {"scenario_simulation_s": float(np.mean(sim_s)), "recognizer_pass_s": float(np.mean(rec_s)),
            "scenario_frames": int(np.mean(frames))}


def fresh_resets(duration_s: float, per_kind: int = 3, first_seed: int = 900_000) -> dict:
    """Milliseconds of ``ActivityStream.reset`` on a scenario seed never simulated (no cache: a new
    env per reset, seeds of the training split above the pools'), with and without a fall."""
    from harsim.datasets import synth
    from harsim.envs.env import ActivityStreamEnv
    from harsim.envs.scenario import FALLING, draw_scenario

    times: dict[str, list[float]] = {"fall": [], "no_fall": []}
    observe_ms: list[float] = []
    real_observe = synth.observe

    def timed_observe(*args, **kwargs):   # the reset's own observation (kinematics, occlusion, Kinect model)
        t0 = time.perf_counter()
        try:
            return real_observe(*args, **kwargs)
        finally:
            observe_ms.append(1000 * (time.perf_counter() - t0))

    seed = first_seed
    synth.observe = timed_observe
    try:
        while min(len(v) for v in times.values()) < per_kind:
            kind = "fall" if any(seg.activity == FALLING
                                 for seg in draw_scenario(seed, duration_s=duration_s).segments) else "no_fall"
            if len(times[kind]) < per_kind:
                env = ActivityStreamEnv(duration_s=duration_s)
                t0 = time.perf_counter()
                env.reset(options={"scenario": seed})
                times[kind].append(1000 * (time.perf_counter() - t0))
                env.close()
            seed += 1
    finally:
        synth.observe = real_observe
    allv = times["fall"] + times["no_fall"]
    return {"fresh_reset_ms": float(np.median(allv)), "fresh_reset_ms_no_fall": float(np.median(times["no_fall"])),
            "fresh_reset_ms_fall": float(np.median(times["fall"])), "fresh_reset_seeds": [first_seed, seed - 1],
            "fresh_reset_observe_ms": float(np.median(observe_ms)) if observe_ms else None}


def time_native(env_id: str, n_envs: int, n_scenarios: int, duration_s: float, steps: int) -> dict:
    """Env-steps/s of the native vector env on a pool of ``n_scenarios`` cached scenarios (resets included)."""
    from harsim.envs.vector_env import pool_cache

    t0 = time.perf_counter()
    cache = pool_cache(range(n_scenarios), duration_s=duration_s, progress=True)
    pool_s = time.perf_counter() - t0
    venv = gym.make_vec(env_id, n_envs, duration_s=duration_s, n_scenarios=n_scenarios, cache=cache)
    t0 = time.perf_counter()
    for s in range(n_scenarios):               # every scenario of the pool loaded once (recognizer pass too)
        venv.reset(options={"scenario": s})
    load_s = time.perf_counter() - t0
    sps = time_vector(venv, steps, warmup=50)
    kind = type(venv).__name__
    venv.close()
    return {"sps": sps, "pool_s": pool_s, "load_s": load_s, "class": kind}


def async_fork(env_id: str, kw: dict) -> dict:
    """Does ``make_vec(env_id, 2, vectorization_mode="async")`` step, with the default start method, here?"""
    import multiprocessing

    out = {"start_method": multiprocessing.get_start_method()}
    try:
        venv = gym.make_vec(env_id, 2, vectorization_mode="async", **kw)
        try:
            out["worker_methods"] = [p._popen.method for p in venv.processes]
            venv.reset(seed=0)
            for _ in range(10):
                venv.step(np.zeros(2, np.int64))
            out["ok"] = all(p.is_alive() for p in venv.processes)
        finally:
            venv.close()
    except Exception as exc:  # noqa: BLE001 - report whatever stops it
        out["ok"], out["error"] = False, f"{type(exc).__name__}: {exc}"
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=30_000)
    ap.add_argument("--duration-s", type=float, default=60.0)
    ap.add_argument("--scenarios", type=int, default=4, help="size of the scenario pool (n_scenarios)")
    ap.add_argument("--native-envs", type=int, default=64, help="streams of the native vector env")
    ap.add_argument("--native-scenarios", type=int, default=64, help="distinct scenarios of its pool")
    ap.add_argument("--native-steps", type=int, default=256_000, help="env steps timed (all streams)")
    ap.add_argument("--json", default=None)
    ap.add_argument("--force", action="store_true", help="overwrite --json even if this bench did not write it")
    args = ap.parse_args(argv)
    if args.json:
        try:
            check_report(args.json, "bench/env.py", force=args.force,
                         legacy_keys=("async_fork_ok", "numba_threading_layer", "humanoid_v5_sps"))
        except ValueError as exc:
            print(f"bench/env.py: error: {exc}", file=sys.stderr)
            return 2
    register_envs()
    kw = {"duration_s": args.duration_s, "n_scenarios": args.scenarios}
    out: dict = {"steps": args.steps, "duration_s": args.duration_s, "n_scenarios": args.scenarios,
                 "num_envs": NUM_ENVS, "autoreset_mode": AUTORESET.name, "async_context": "default"}

    t0 = time.perf_counter()
    from harsim.envs.keypose_model import default_model
    default_model()
    out["default_model_s"] = time.perf_counter() - t0       # training on the first run, then a load
    out.update(fresh_costs(args.duration_s))
    out.update(fresh_resets(args.duration_s))

    for key, env_id in (("activity_stream_sps", ACTIVITY_STREAM_ID), ("assistive_robot_sps", ASSISTIVE_ROBOT_ID)):
        env = gym.make(env_id, **kw)
        for s in range(args.scenarios):                       # fill the cache with the pool
            env.reset(options={"scenario": s})
        out[key] = time_env(env, args.steps)
        env.close()

    vk = {"autoreset_mode": AUTORESET}
    warm = 200                                                # past the first (simulating) reset
    vkw = {**kw, "n_scenarios": 1}
    for prefix, env_id in (("vector", ACTIVITY_STREAM_ID), ("assistive_vector", ASSISTIVE_ROBOT_ID)):
        venv = gym.make_vec(env_id, NUM_ENVS, vectorization_mode="sync", vector_kwargs=vk, **vkw)
        out["autoreset_mode_reported"] = str(venv.metadata.get("autoreset_mode"))
        out[f"{prefix}_sync_sps"] = time_vector(venv, args.steps, warm)
        venv.close()
        venv = gym.make_vec(env_id, NUM_ENVS, vectorization_mode="async", vector_kwargs=vk, **vkw)
        out[f"{prefix}_async_sps"] = time_vector(venv, args.steps, warm)
        venv.close()

    fork = async_fork(ACTIVITY_STREAM_ID, vkw)      # after simulations and the recognizer ran here
    out["async_fork_ok"] = bool(fork["ok"])
    out["async_fork"] = fork
    from recognizer.threads import running_layer

    out["numba_threading_layer"] = running_layer() or "not started"   # harsim's kernels do not start it
    for key, env_id in (("vector_native", ACTIVITY_STREAM_ID), ("assistive_vector_native", ASSISTIVE_ROBOT_ID)):
        r = time_native(env_id, args.native_envs, args.native_scenarios, args.duration_s, args.native_steps)
        out[f"{key}_sps"] = r["sps"]
        out[f"{key}_details"] = {**r, "num_envs": args.native_envs, "n_scenarios": args.native_scenarios,
                                 "steps": args.native_steps}

    out["humanoid_v5_sps"], out["humanoid_v5_note"] = humanoid_v5(args.steps)
    out["humanoid_raw_mj_step_sps"] = humanoid_raw(min(args.steps, 20_000))
    out["versions"] = {"python": platform.python_version(), "gymnasium": gym.__version__,
                       "mujoco": mujoco.__version__, "numpy": np.__version__, "machine": platform.machine(),
                       "cpus": os.cpu_count()}

    peer = out["humanoid_v5_sps"] or out["humanoid_raw_mj_step_sps"]
    peer_name = "Humanoid-v5" if out["humanoid_v5_sps"] else "raw mj_step humanoid"
    print(f"harsim env bench: {args.steps} steps each, {args.duration_s:g} s scenarios, "
          f"pool of {args.scenarios}; peer = {peer_name} ({peer:,.0f} steps/s)")
    rows = [("ActivityStream-v0", "activity_stream_sps"), ("AssistiveRobot-v0", "assistive_robot_sps"),
            (f"ActivityStream make_vec sync x{NUM_ENVS}", "vector_sync_sps"),
            (f"ActivityStream make_vec async x{NUM_ENVS}", "vector_async_sps"),
            (f"AssistiveRobot make_vec sync x{NUM_ENVS}", "assistive_vector_sync_sps"),
            (f"AssistiveRobot make_vec async x{NUM_ENVS}", "assistive_vector_async_sps"),
            (f"ActivityStream native vector x{args.native_envs}", "vector_native_sps"),
            (f"AssistiveRobot native vector x{args.native_envs}", "assistive_vector_native_sps"),
            ("Humanoid-v5", "humanoid_v5_sps"), ("raw mj_step humanoid.xml (x5)", "humanoid_raw_mj_step_sps")]
    for name, key in rows:
        v = out[key]
        if v is None:
            print(f"  {name:<38} n/a")
            continue
        target = TARGETS.get(key)
        tgt = "" if target is None else f"   target {target:,}: {'met' if v >= target else 'MISSED'}"
        print(f"  {name:<38} {v:>12,.0f} steps/s   x{v / peer:6.1f} vs {peer_name}{tgt}")
    print(f"  vector autoreset mode: {AUTORESET.name} (metadata: {out['autoreset_mode_reported']}); "
          f"async start method: {fork['start_method']} (default); numba layer {out['numba_threading_layer']}")
    print(f"  async_fork_ok: {str(out['async_fork_ok']).lower()}   workers {fork.get('worker_methods')}"
          + (f"   error: {fork['error']}" if "error" in fork else ""))
    d = out["vector_native_details"]
    print(f"  native vector pool: {d['n_scenarios']} distinct {args.duration_s:g} s scenarios "
          f"({d['pool_s']:.1f} s to load/simulate the pool, {d['load_s']:.1f} s to load each once)")
    print(f"  a new {out['scenario_frames']}-frame scenario: {out['scenario_simulation_s']:.2f} s to simulate, "
          f"{out['recognizer_pass_s']:.3f} s for the recognizer; default model {out['default_model_s']:.1f} s")
    print(f"  fresh_reset_ms (a new {args.duration_s:g} s scenario, no cache): {out['fresh_reset_ms']:.0f} ms median; "
          f"without a fall {out['fresh_reset_ms_no_fall']:.0f} ms (target 50), with one "
          f"{out['fresh_reset_ms_fall']:.0f} ms (target 150); of a reset, the Kinect's view of the scenario "
          f"alone (kinematics, occlusion, sensor model: `harsim.datasets.synth.observe`) {out['fresh_reset_observe_ms']:.0f} ms")
    print(f"  Humanoid-v5: {out['humanoid_v5_note']}")
    if args.json:
        write_report(args.json, out, "bench/env.py")
    return 0


if __name__ == "__main__":
    sys.exit(main())
