"""Streaming recognizer throughput, and the offline pipeline re-run on a growing buffer.

Prints, never asserts.

    python bench/online.py [--data DIR] [--json FILE] [--frames N] [--agreement]

1. Trains an Approach II `ActivityModel` with the causal config
   (`selection.causal_config()`, DE forest of --trees trees, unknown threshold
   0.45) on CAD-60 subjects data1-data3 (or, without CAD-60, on synthetic
   sequences from tests/synthetic.py).
2. Builds one long stream: the held-out subject's (data4) sequences one after
   the other, repeated until it has --frames frames (synthetic: a run of
   synthetic activities).
3. Streams it through `StreamingRecognizer.push`, one frame per call, on ONE
   core (numba threads 1, the process pinned to one CPU when the OS allows;
   the forest's `predict_proba_one` at each window close is included, compile
   and cache loading are not: a warm-up stream runs first). Reports
   ``frames_per_second`` (median of --repeats passes) and the latency of one
   push (median, p99, max; with and without a closing window).
4. The peer: what one would do without the online recognizer, re-running
   the offline pipeline (``model.predict(Sequence(buffer))``: `sequence_windows`
   + forest) on the growing buffer at every frame. That costs sum_{t=1..N}
   c(t) with c(t) linear in t; running it for all N frames would take hours,
   so c(t) is MEASURED at 16 buffer lengths from 1 to N (geometric),
   INTERPOLATED piecewise-linearly in between and the sum EXTRAPOLATED from
   that. The interpolation is checked against a direct run of every prefix
   of the first --check-frames frames. ``ratio_vs_offline`` = online fps / offline fps on
   the growing buffer of the whole stream (it grows with N: figures for 1
   and 10 minutes of stream are reported too).
5. Equality on the stream: the events equal the offline windows of the whole
   stream (same model, causal config).
6. With --agreement (CAD-60 only): the seed's protocol folds (per location,
   leave one subject out, 20 folds). A model trained with the DEFAULT config
   run online (causally) against the same model offline: share of offline
   windows found online with the same bounds, label agreement on those,
   per-frame label agreement (each frame labelled by the window covering
   it), sequence-label agreement, and window-level accuracy of each; plus
   the same equality check as 5 for a causal-config model on every fold.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from recognizer.outputs import check_report, write_report  # noqa: E402
from recognizer.cad60 import LOCATIONS, default_data_dir, read_dataset  # noqa: E402
from recognizer.forest import DEForestClassifier  # noqa: E402
from recognizer.model import ActivityModel  # noqa: E402
from recognizer.online import StreamingRecognizer  # noqa: E402
from recognizer.selection import SelectionConfig, causal_config  # noqa: E402
from recognizer.skeleton import Sequence  # noqa: E402


def pin_one_cpu() -> int | None:
    try:
        cpu = min(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpu})
        return cpu
    except (AttributeError, OSError):
        return None


def concat(seqs, fps=30.0) -> Sequence:
    return Sequence(np.concatenate([s.positions for s in seqs]), np.concatenate([s.confidence for s in seqs]),
                    fps=fps, activity="stream", meta={"id": "stream"})


def load_data(args):
    data = Path(args.data) if args.data else default_data_dir()
    if data is not None and Path(data).is_dir():
        seqs = read_dataset(data)
        train = [s for s in seqs if s.meta["subject"] != "data4"]
        test = [s for s in seqs if s.meta["subject"] == "data4"]
        return "cad60", Path(data), seqs, train, test
    from synthetic import ACTIVITIES, make_dataset, make_sequence

    train = make_dataset(per_activity=2, n_frames=600)
    test = [make_sequence(a, "s9", seed=900 + i, n_frames=900) for i, a in enumerate(list(ACTIVITIES) * 3)]
    return "synthetic", None, None, train, test


def make_model(config: SelectionConfig, train, trees: int, n_jobs: int, seed: int = 0) -> ActivityModel:
    forest = DEForestClassifier(n_estimators=trees, unknown_threshold=0.45, random_state=seed, n_jobs=n_jobs)
    return ActivityModel(config, forest).fit(train)


def stream_once(rec: StreamingRecognizer, P, C, T) -> tuple[float, int]:
    rec.reset()
    push = rec.push
    n = 0
    t0 = time.perf_counter()
    for i in range(len(P)):
        if push(P[i], C[i], T[i]) is not None:
            n += 1
    return time.perf_counter() - t0, n


def push_latencies(rec: StreamingRecognizer, P, C, T):
    rec.reset()
    push = rec.push
    clock = time.perf_counter_ns
    plain, closing = [], []
    for i in range(len(P)):
        t0 = clock()
        ev = push(P[i], C[i], T[i])
        dt = clock() - t0
        (plain if ev is None else closing).append(dt)
    return np.array(plain) / 1000.0, np.array(closing) / 1000.0


def offline_cost(model, stream: Sequence, lengths, repeats=3) -> list[tuple[int, float]]:
    out = []
    for L in lengths:
        times = []
        for _ in range(repeats if L < 20000 else 1):
            t0 = time.perf_counter()
            model.predict(Sequence(stream.positions[:L], stream.confidence[:L], fps=stream.fps))
            times.append(time.perf_counter() - t0)
        out.append((int(L), min(times)))
    return out


def window_frame_labels(bounds, labels, T):
    """Label of the window covering each frame ([a, b) per window, the last one [a, b]); None outside."""
    out = np.full(T, None, dtype=object)
    for i, ((a, b), lab) in enumerate(zip(bounds, labels)):
        out[a:(b + 1 if i == len(bounds) - 1 else b)] = lab
    return out


def compare_events(model, seq, events):
    """Equality of online events and offline windows of one sequence."""
    pred = model.predict(seq)
    b_on = np.array([e.bounds for e in events], dtype=np.int64).reshape(-1, 2)
    same = b_on.shape == pred.windows.bounds.shape and np.array_equal(b_on, pred.windows.bounds)
    out = {"windows": len(pred.windows), "events": len(events), "same_bounds": bool(same)}
    if same and len(events):
        F = np.array([e.features for e in events])
        out["max_feature_diff"] = float(np.abs(F - pred.windows.X).max())
        out["max_share_diff"] = float(np.abs(np.array([e.shares for e in events]) - pred.proba).max())
        out["label_mismatches"] = int(sum(e.activity != lab for e, lab in zip(events, pred.labels)))
    return out, pred


def agreement(seqs, trees, n_jobs):
    """Default-config model offline vs online, and causal-config equality, over the seed's folds."""
    subjects = sorted({s.meta["subject"] for s in seqs})
    tot = dict(off_windows=0, on_windows=0, same_bounds=0, same_bounds_same_label=0, frames_both=0,
               frames_agree=0, sequences=0, seq_label_agree=0, off_seq_correct=0, on_seq_correct=0,
               off_win_correct=0, on_win_correct=0, causal_seq_correct=0, causal_win_correct=0,
               causal_windows=0, causal_sequences_equal=0, causal_max_feature_diff=0.0,
               causal_max_share_diff=0.0, causal_label_mismatches=0)
    per_location = {}
    t_start = time.perf_counter()
    for loc, acts in LOCATIONS.items():
        loc_tot = dict(frames_both=0, frames_agree=0, sequences=0, seq_label_agree=0)
        for test_subject in subjects:
            train = [s for s in seqs if s.activity in acts and s.meta["subject"] != test_subject]
            test = [s for s in seqs if s.activity in acts and s.meta["subject"] == test_subject]
            default = make_model(SelectionConfig(), train, trees, n_jobs)
            causal = make_model(causal_config(), train, trees, n_jobs)
            for seq in test:
                off = default.predict(seq)
                rec = StreamingRecognizer(default, fps=seq.fps)
                on = rec.push_many(seq.positions, seq.confidence, finish=True)
                on_b = [e.bounds for e in on]
                on_lab = {e.bounds: e.activity for e in on}
                tot["off_windows"] += len(off.windows)
                tot["on_windows"] += len(on)
                for b, lab in zip(map(tuple, off.windows.bounds.tolist()), off.labels):
                    if b in on_lab:
                        tot["same_bounds"] += 1
                        tot["same_bounds_same_label"] += on_lab[b] == lab
                fo = window_frame_labels(off.windows.bounds, off.labels, len(seq))
                fn = window_frame_labels(on_b, [e.activity for e in on], len(seq))
                both = np.array([a is not None and b is not None for a, b in zip(fo, fn)])
                agree = int(sum(a == b for a, b in zip(fo[both], fn[both])))
                seq_on = str(default.classes_[int(np.argmax(np.sum([e.shares for e in on], axis=0)))])
                seq_off = off.sequence_label
                for d in (tot, loc_tot):
                    d["frames_both"] += int(both.sum())
                    d["frames_agree"] += agree
                    d["sequences"] += 1
                    d["seq_label_agree"] += seq_on == seq_off
                tot["off_seq_correct"] += seq_off == seq.activity
                tot["on_seq_correct"] += seq_on == seq.activity
                tot["off_win_correct"] += int(sum(lab == seq.activity for lab in off.labels))
                tot["on_win_correct"] += int(sum(e.activity == seq.activity for e in on))
                # the causal model: online == offline
                crec = StreamingRecognizer(causal, fps=seq.fps)
                cev = crec.push_many(seq.positions, seq.confidence, finish=True)
                cmp, cpred = compare_events(causal, seq, cev)
                tot["causal_windows"] += len(cpred.windows)
                tot["causal_sequences_equal"] += int(cmp["same_bounds"] and cmp.get("label_mismatches", 0) == 0
                                                     and cmp.get("max_feature_diff", 0.0) <= 1e-9)
                tot["causal_max_feature_diff"] = max(tot["causal_max_feature_diff"], cmp.get("max_feature_diff", 0))
                tot["causal_max_share_diff"] = max(tot["causal_max_share_diff"], cmp.get("max_share_diff", 0))
                tot["causal_label_mismatches"] += cmp.get("label_mismatches", 0)
                tot["causal_seq_correct"] += cpred.sequence_label == seq.activity
                tot["causal_win_correct"] += int(sum(lab == seq.activity for lab in cpred.labels))
        per_location[loc] = {"frame_label_agreement": loc_tot["frames_agree"] / max(1, loc_tot["frames_both"]),
                             "sequence_label_agreement": loc_tot["seq_label_agree"] / max(1, loc_tot["sequences"])}
        print(f"  {loc:12s} frame-label agreement {per_location[loc]['frame_label_agreement']:.3f}, "
              f"sequence-label agreement {per_location[loc]['sequence_label_agreement']:.3f}", flush=True)
    res = {
        "folds": len(LOCATIONS) * len(subjects),
        "trees": trees,
        "sequences": tot["sequences"],
        "offline_windows": tot["off_windows"],
        "online_windows": tot["on_windows"],
        "window_bounds_identical": tot["same_bounds"] / max(1, tot["off_windows"]),
        "window_label_agreement_same_bounds": tot["same_bounds_same_label"] / max(1, tot["same_bounds"]),
        "frame_label_agreement": tot["frames_agree"] / max(1, tot["frames_both"]),
        "sequence_label_agreement": tot["seq_label_agree"] / max(1, tot["sequences"]),
        "offline_default_window_accuracy": tot["off_win_correct"] / max(1, tot["off_windows"]),
        "online_default_window_accuracy": tot["on_win_correct"] / max(1, tot["on_windows"]),
        "offline_default_sequence_accuracy": tot["off_seq_correct"] / max(1, tot["sequences"]),
        "online_default_sequence_accuracy": tot["on_seq_correct"] / max(1, tot["sequences"]),
        "causal_window_accuracy": tot["causal_win_correct"] / max(1, tot["causal_windows"]),
        "causal_sequence_accuracy": tot["causal_seq_correct"] / max(1, tot["sequences"]),
        "causal_online_equals_offline_sequences": tot["causal_sequences_equal"],
        "causal_windows": tot["causal_windows"],
        "causal_max_feature_diff": tot["causal_max_feature_diff"],
        "causal_max_share_diff": tot["causal_max_share_diff"],
        "causal_label_mismatches": tot["causal_label_mismatches"],
        "per_location": per_location,
        "seconds": time.perf_counter() - t_start,
    }
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=None, help="CAD-60 folder (default: $CAD60_DIR or ../shared/data/cad60)")
    ap.add_argument("--json", help="write the figures here")
    ap.add_argument("--force", action="store_true", help="overwrite --json even if this bench did not write it")
    ap.add_argument("--frames", type=int, default=200_000, help="length of the stream (default 200,000)")
    ap.add_argument("--trees", type=int, default=100, help="trees of the forest (default 100)")
    ap.add_argument("--repeats", type=int, default=3, help="streaming passes (median kept)")
    ap.add_argument("--check-frames", type=int, default=300,
                    help="the offline-on-growing-buffer fit is checked against every prefix of this many frames")
    ap.add_argument("--agreement", action="store_true",
                    help="CAD-60: default-config model offline vs online over the seed's 20 folds (minutes)")
    args = ap.parse_args(argv)
    if args.json:
        try:
            check_report(args.json, "bench/online.py", force=args.force,
                         legacy_keys=("ratio_vs_offline", "us_per_frame", "frames_per_second"))
        except ValueError as exc:
            print(f"bench/online.py: error: {exc}", file=sys.stderr)
            return 2

    import numba

    numba.set_num_threads(1)
    cpu = pin_one_cpu()
    source, data_dir, all_seqs, train, test = load_data(args)

    t0 = time.perf_counter()
    model = make_model(causal_config(), train, args.trees, n_jobs=1)
    fit_seconds = time.perf_counter() - t0
    base = concat(test)
    reps = int(np.ceil(args.frames / base.n_frames))
    stream = concat([base] * reps)
    stream = Sequence(stream.positions[:args.frames], stream.confidence[:args.frames], fps=base.fps,
                      activity="stream")
    N = stream.n_frames
    P, C = stream.positions, stream.confidence
    P_rows = [np.ascontiguousarray(P[i]) for i in range(N)]   # frames as a camera hands them over
    C_rows = [np.ascontiguousarray(C[i]) for i in range(N)]
    T = (np.arange(N) / stream.fps).tolist()
    print(f"data: {source}; model: {len(train)} training sequences, {args.trees} trees, fit {fit_seconds:.1f} s; "
          f"stream: {N} frames ({N / stream.fps / 60:.1f} min) from {len(test)} held-out sequences x{reps}; "
          f"one core (cpu {cpu}), numba threads 1", flush=True)

    # warm-up (compile or load the numba cache): excluded from the figures
    t0 = time.perf_counter()
    warm = StreamingRecognizer(model, fps=stream.fps)
    warm.push_many(P[:400], C[:400])
    warmup_seconds = time.perf_counter() - t0

    rec = StreamingRecognizer(model, fps=stream.fps)
    passes = [stream_once(rec, P_rows, C_rows, T) for _ in range(args.repeats)]
    seconds = statistics.median(p[0] for p in passes)
    n_events = passes[0][1]
    fps_online = N / seconds
    plain, closing = push_latencies(rec, P_rows, C_rows, T)
    print(f"online : {fps_online:,.0f} frames/s ({1e6 / fps_online:.2f} us/frame), {n_events} events "
          f"(one per {N / max(1, n_events):.1f} frames); push latency median {np.median(plain):.2f} us, "
          f"p99 {np.percentile(plain, 99):.2f} us; closing a window median {np.median(closing):.2f} us, "
          f"max {closing.max():.1f} us", flush=True)

    # equality on the stream (one offline run of the whole stream)
    rec.reset()
    events = rec.push_many(P, C, finish=True)
    eq, _ = compare_events(model, stream, events)
    print(f"equality with the offline pipeline on the stream: {eq}", flush=True)

    # the peer: offline pipeline on the growing buffer
    lengths = sorted({int(x) for x in np.geomspace(1, N, 16).astype(int)} | {N})
    points = offline_cost(model, stream, lengths)
    L = np.array([p[0] for p in points], dtype=float)
    c = np.array([p[1] for p in points])
    big = L >= 0.05 * N
    b, a = np.polyfit(L[big], c[big], 1)      # slope of the large buffers, for the report only

    def offline_total(n):
        # c(t) interpolated piecewise-linearly between the measured buffer lengths, summed over t = 1..n
        return float(np.interp(np.arange(1, n + 1), L, c).sum())

    M = min(args.check_frames, N)
    t0 = time.perf_counter()
    for t in range(1, M + 1):
        model.predict(Sequence(P[:t], C[:t], fps=stream.fps))
    check_measured = time.perf_counter() - t0
    check_fitted = offline_total(M)
    fps_offline = N / offline_total(N)
    ratio = fps_online / fps_offline
    by_length = {}
    for name, n in (("1 min", 1800), ("10 min", 18000), ("stream", N)):
        if n <= N:
            by_length[name] = {"frames": n, "offline_frames_per_second": n / offline_total(n),
                               "ratio_vs_offline": fps_online / (n / offline_total(n))}
    print(f"offline on the growing buffer: c(t) measured at {len(points)} buffer lengths {lengths[0]}..{lengths[-1]}"
          f" (c(1) = {c[0] * 1e3:.2f} ms, c({N}) = {c[-1]:.3f} s; {b * 1e6:.2f} us per buffered frame at large t), "
          f"interpolated and summed over t = 1..N; check, every prefix of the first {M} frames: measured "
          f"{check_measured:.2f} s, interpolation says {check_fitted:.2f} s", flush=True)
    for name, d in by_length.items():
        print(f"  {name:7s} ({d['frames']} frames): offline {d['offline_frames_per_second']:,.2f} frames/s "
              f"(extrapolated) -> ratio_vs_offline {d['ratio_vs_offline']:,.0f}", flush=True)

    out = {
        "data": source,
        "frames": N,
        "frames_per_second": fps_online,
        "us_per_frame": 1e6 / fps_online,
        "target_frames_per_second": 100_000,
        "events": n_events,
        "push_latency_us": {"median": float(np.median(plain)), "p99": float(np.percentile(plain, 99)),
                            "max": float(plain.max())},
        "window_close_latency_us": {"median": float(np.median(closing)), "p99": float(np.percentile(closing, 99)),
                                    "max": float(closing.max())},
        "passes_seconds": [p[0] for p in passes],
        "warmup_seconds": warmup_seconds,
        "fit_seconds": fit_seconds,
        "trees": args.trees,
        "threads": 1,
        "cpu": cpu,
        "cpu_count": os.cpu_count(),
        "equality_on_stream": eq,
        "offline_growing_buffer": {
            "method": "c(t) = seconds of model.predict(Sequence(frames 0..t-1)) measured at the buffer lengths "
                      "below, interpolated piecewise-linearly and summed over t = 1..N (extrapolated, not run)",
            "measured": [{"frames": n, "seconds": s} for n, s in points],
            "slope_seconds_per_frame_large_buffers": float(b),
            "check": {"frames": M, "measured_seconds": check_measured, "fitted_seconds": check_fitted},
            "by_length": by_length,
        },
        "offline_frames_per_second": fps_offline,
        "ratio_vs_offline": ratio,
    }
    if args.agreement:
        if all_seqs is None:
            print("--agreement needs CAD-60: skipped", flush=True)
        else:
            print("agreement of a default-config model, offline vs online, seed's folds:", flush=True)
            numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
            try:
                os.sched_setaffinity(0, range(os.cpu_count() or 1))
            except (AttributeError, OSError):
                pass
            ag = agreement(all_seqs, args.trees, n_jobs=-1)
            out["agreement"] = ag
            print(json.dumps({k: v for k, v in ag.items() if k != "per_location"}, indent=1), flush=True)
    print(f"frames_per_second {fps_online:,.0f}, ratio_vs_offline {ratio:,.0f} (stream of {N} frames)")
    if args.json:
        write_report(args.json, out, "bench/online.py")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
