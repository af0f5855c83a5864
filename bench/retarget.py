"""Replay of CAD-60 on the humanoid (harsim.motion.retarget): residuals and throughput on one core.

Prints, never asserts. Retargets every CAD-60 sequence (shape fit, camera
estimate and the numba Levenberg-Marquardt solver, numba limited to one
thread, compile time measured apart) and reports the joint residuals over the
joints with confidence > 0 (mm: mean, p95, per joint, per sequence) and
frames per second over all frames. The named peer is the same per-frame
damped least squares written as a plain Python loop over MuJoCo
(``mj_kinematics`` + ``mj_comPos`` + ``mj_jacSite`` x 15, ``numpy.linalg.solve``,
``mj_integratePos``, clipping), warm started from the same frame-0 solution
and stopped by the same rule, on a subset of frames; ``ratio_vs_mujoco_loop``
= our frames/s / its frames/s. Targets: mean residual <= 15 mm, >= 2,000 frames/s.

    python bench/retarget.py --data ../shared/data/cad60 [--json FILE] [--limit N] [--peer-frames N]

Exit status 2 when the data is missing.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

for _var in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")      # one core, for us and for the peer's numpy solves

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import mujoco  # noqa: E402
import numba  # noqa: E402

from recognizer.outputs import check_report, write_report  # noqa: E402
from harsim.world.body import Body  # noqa: E402
from harsim.motion.retarget import SolverSettings, estimate_camera, fit_shape, retarget  # noqa: E402
from recognizer.cad60 import default_data_dir, read_dataset  # noqa: E402
from recognizer.skeleton import JOINTS, Sequence  # noqa: E402


def mujoco_loop(seq: Sequence, q0: np.ndarray, settings: SolverSettings, frames: int):
    """The peer: per-frame DLS through MuJoCo's own kinematics and Jacobians.

    Returns (seconds, residual (n, 15) in m with NaN where confidence is 0, iterations run).
    """
    shape = fit_shape(seq, min_frames=settings.min_frames, warn=False)
    camera = estimate_camera(seq, shape)
    body = Body(shape)
    m, d = body.model, body.data
    n = min(frames, seq.n_frames)
    targets = camera.sensor_to_world(seq.positions[:n])
    w = np.repeat(settings.joint_weights(seq.confidence[:n]), 3, axis=1)     # (n, 45)
    jac = np.zeros((len(JOINTS), 3, body.nv))
    eye = settings.damping * np.eye(body.nv)
    q = q0.copy()
    resid = np.zeros((n, len(JOINTS)))
    n_iter = 0
    t0 = time.perf_counter()
    for t in range(n):
        for _ in range(settings.iters):
            n_iter += 1
            d.qpos[:] = q
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            for k, sid in enumerate(body.site_ids):
                mujoco.mj_jacSite(m, d, jac[k], None, int(sid))
            e = (targets[t] - d.site_xpos[body.site_ids]).ravel()
            Jm = jac.reshape(-1, body.nv)
            JW = Jm.T * w[t]
            dq = np.linalg.solve(JW @ Jm + eye, JW @ e)
            mujoco.mj_integratePos(m, q, dq, 1.0)
            np.clip(q, body.qpos_lower, body.qpos_upper, out=q)
            if np.abs(dq).max() < settings.tol:
                break
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        resid[t] = np.linalg.norm(targets[t] - d.site_xpos[body.site_ids], axis=1)
    seconds = time.perf_counter() - t0
    return seconds, np.where(seq.confidence[:n] > 0, resid, np.nan), n_iter


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=None,
                    help="CAD-60 folder (default: $CAD60_DIR or ../shared/data/cad60)")
    ap.add_argument("--json", type=Path, default=None, help="write the figures to this file")
    ap.add_argument("--force", action="store_true", help="overwrite --json even if this bench did not write it")
    ap.add_argument("--limit", type=int, default=None, help="only the first N sequences")
    ap.add_argument("--peer-frames", type=int, default=300, help="frames per sequence for the MuJoCo-loop peer")
    ap.add_argument("--peer-sequences", type=int, default=4, help="sequences for the MuJoCo-loop peer")
    args = ap.parse_args(argv)
    if args.json:
        try:
            check_report(args.json, "bench/retarget.py", force=args.force,
                         legacy_keys=("ratio_vs_mujoco_loop", "per_joint_mean_residual_mm"))
        except ValueError as exc:
            print(f"bench/retarget.py: error: {exc}", file=sys.stderr)
            return 2

    data = args.data or default_data_dir()
    if data is None or not Path(data).is_dir():
        print(f"bench/retarget.py: CAD-60 not found at {data or '$CAD60_DIR / ../shared/data/cad60'}; "
              "pass --data DIR (folders data1..data4)", file=sys.stderr)
        return 2
    numba.set_num_threads(1)
    seqs = read_dataset(data)
    if args.limit is not None:
        seqs = seqs[:args.limit]
    settings = SolverSettings()

    t0 = time.perf_counter()
    head = seqs[0]
    retarget(Sequence(positions=head.positions[:5], confidence=head.confidence[:5], fps=head.fps))
    compile_s = time.perf_counter() - t0

    results, seconds = [], 0.0
    for s in seqs:
        t = time.perf_counter()
        r = retarget(s)
        seconds += time.perf_counter() - t
        results.append(r)
    n_frames = sum(s.n_frames for s in seqs)
    R = np.concatenate([r.residual for r in results]) * 1000.0
    ok = np.isfinite(R)
    fps = n_frames / seconds

    peer_s, peer_n, peer_it, peer_R, our_R = 0.0, 0, 0, [], []
    for s, r in zip(seqs[:args.peer_sequences], results):
        sec, res, it = mujoco_loop(s, r.motion.qpos[0], settings, args.peer_frames)
        peer_s += sec
        peer_it += it
        peer_n += res.shape[0]
        peer_R.append(res)
        our_R.append(r.residual[:res.shape[0]])
    peer_fps = peer_n / peer_s
    peer_R = np.concatenate(peer_R) * 1000.0
    our_R = np.concatenate(our_R) * 1000.0

    mean_it = np.mean(np.concatenate([r.iterations for r in results]))
    out = {
        "n_sequences": len(seqs),
        "n_frames": int(n_frames),
        "mean_residual_mm": round(float(R[ok].mean()), 3),
        "p95_residual_mm": round(float(np.percentile(R[ok], 95)), 3),
        "max_residual_mm": round(float(R[ok].max()), 3),
        "per_joint_mean_residual_mm": {j: round(float(np.nanmean(R[:, k])), 3) for k, j in enumerate(JOINTS)},
        "frames_per_second": round(fps, 1),
        "seconds": round(seconds, 3),
        "compile_seconds": round(compile_s, 3),
        "mean_iterations": round(float(mean_it), 3),
        "microseconds_per_iteration": round(1e6 * seconds / (mean_it * n_frames), 2),
        "reseeded_frames": int(sum(r.motion.meta["retarget"]["reseeded_frames"] for r in results)),
        "peer": "plain Python loop: mj_kinematics + mj_comPos + mj_jacSite x15 + numpy solve + mj_integratePos",
        "peer_frames": int(peer_n),
        "peer_frames_per_second": round(peer_fps, 1),
        "peer_mean_iterations": round(peer_it / peer_n, 3),
        "peer_microseconds_per_iteration": round(1e6 * peer_s / peer_it, 2),
        "ratio_vs_mujoco_loop": round(fps / peer_fps, 2),
        "peer_mean_residual_mm": round(float(np.nanmean(peer_R)), 3),
        "ours_mean_residual_mm_same_frames": round(float(np.nanmean(our_R)), 3),
        "per_sequence": [{"id": s.meta["id"], "subject": s.meta["subject"], "activity": s.activity,
                          "frames": s.n_frames, "mean_mm": r.summary["mean_mm"], "p95_mm": r.summary["p95_mm"],
                          "camera_height_m": round(r.camera.position[2], 3),
                          "reseeded_frames": r.motion.meta["retarget"]["reseeded_frames"]}
                         for s, r in zip(seqs, results)],
        "settings": settings.to_dict(),
        "numba_threads": numba.get_num_threads(),
        "versions": {"python": platform.python_version(), "numpy": np.__version__, "numba": numba.__version__,
                     "mujoco": mujoco.__version__},
        "machine": platform.machine(),
    }
    print(f"CAD-60: {len(seqs)} sequences, {n_frames} frames")
    print(f"residual (confidence > 0): mean {out['mean_residual_mm']:.2f} mm, p95 {out['p95_residual_mm']:.2f} mm "
          f"(target mean <= 15)")
    print("per joint (mm): " + ", ".join(f"{j} {v:.1f}" for j, v in out["per_joint_mean_residual_mm"].items()))
    print(f"throughput, one core: {fps:,.0f} frames/s (target >= 2,000); compile {compile_s:.1f} s apart")
    print(f"peer (MuJoCo Python loop, {peer_n} frames): {peer_fps:,.0f} frames/s, mean residual "
          f"{out['peer_mean_residual_mm']:.2f} mm "
          f"(ours on the same frames {out['ours_mean_residual_mm_same_frames']:.2f})"
          f" -> ratio {out['ratio_vs_mujoco_loop']:.1f}x")
    print(f"per iteration: ours {out['microseconds_per_iteration']:.1f} us ({out['mean_iterations']:.1f} per frame, "
          f"incl. re-seeds), peer {out['peer_microseconds_per_iteration']:.1f} us ({out['peer_mean_iterations']:.1f})")
    if args.json is not None:
        write_report(args.json, out, "bench/retarget.py")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
