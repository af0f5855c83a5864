"""``harsim`` command line: generate datasets, export them, render previews, evaluate augmentation."""

from __future__ import annotations

import importlib
import os
import sys

from recognizer.exits import EXIT_BAD_INPUT, EXIT_FAILED, EXIT_OK

from harsim import __version__
from harsim.studies.warmup import warm_if_cold

#: name -> (module under harsim, entry function, one-line help): the one table the usage text and the dispatch read.
COMMANDS: dict[str, tuple[str, str, str]] = {
    "generate": ("datasets.generate", "main_generate",
                 "synthesise a dataset from a recipe (a file, or a built-in one by name: smoke, daily-living, ...)"),
    "export": ("datasets.export", "main_export", "export a generated dataset to CAD-60 text files or the PySKL pickle layout"),
    "render": ("envs.render", "main_render", "write a preview (MP4 or PNG frames) of a sequence seen from the Kinect camera"),
    "evaluate": ("datasets.augment", "main_evaluate",
                 "the recognizer's CAD-60 protocol with synthetic variants added to each training fold"),
    "train-agent": ("agents.agents", "main_train_agent", "train an agent on harsim/AssistiveRobot-v1: policy search (cem, "
                    "the default), tabular Q-learning, or PPO / DQN (stable-baselines3, extra rl)"),
    "evaluate-agent": ("agents.agents", "main_evaluate_agent", "oracle, reactive, learned or SB3 agent: return, fall "
                       "detection and delay, false alarms over test episodes"),
    "demo": ("studies.demo", "main_demo",
             "generate the default dataset, train the recognizer on it and report (what `make run` does)"),
    "robustness": ("studies.robustness", "main_robustness",
                   "precision / recall of recognizers against a level of noise, occlusion, drops or viewpoint"),
    "stream-eval": ("studies.stream_eval", "main_stream_eval",
                    "the stream benchmark: per-frame answers, falls and false fall alarms over seeded scenarios"),
    "sim2real": ("studies.sim2real", "main_sim2real", "synthetic-only vs real-trained recognizer on CAD-60 subjects 3-4, "
                 "and a real-vs-synthetic discriminator"),
    "warmup": ("studies.warmup", "main_warmup", "compile the numba kernels now, on every core (a first run does it "
               "on its own; HARSIM_NO_WARMUP=1 leaves them to compile on first use)"),
    "view": ("studies.view", "main_view", "a sequence or a scenario as a Rerun recording (.rrd: 3D skeleton, true / "
             "recognised activity, shares, alarms)"),
}


def _usage() -> str:
    lines = [f"usage: harsim <command> [options]   (harsim {__version__})", "", "commands:"]
    lines += [f"  {name:<15} {text}" for name, (_, _, text) in COMMANDS.items()]
    lines += ["", "harsim <command> --help shows a command's options."]
    return "\n".join(lines)


def main(argv=None) -> int:
    try:
        return _dispatch(argv)
    except BrokenPipeError:  # `harsim render --list ... | head`: stop quietly, as a filter should
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_FAILED


def _dispatch(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return EXIT_OK if argv else EXIT_BAD_INPUT  # no command: a usage error, as argparse's
    if argv[0] == "--version":
        print(f"harsim {__version__}")
        return EXIT_OK
    command, rest = argv[0], argv[1:]
    if command in COMMANDS:
        module, function, _ = COMMANDS[command]
        entry = getattr(importlib.import_module(f"{__package__}.{module}"), function)
        if command != "warmup" and not set(rest) & {"-h", "--help"}:
            warm_if_cold(command)
        return entry(rest)
    print(f"harsim: unknown command {command!r}\n\n{_usage()}", file=sys.stderr)
    return EXIT_BAD_INPUT


if __name__ == "__main__":
    sys.exit(main())
