"""``harsim`` command line: generate datasets, export them, render previews, evaluate augmentation."""

from __future__ import annotations

import argparse
import sys

from . import __version__

COMMANDS = {
    "generate": "synthesise a dataset from a recipe (datasets/*.toml)",
    "export": "export a generated dataset to CAD-60 text files or the PySKL pickle layout",
    "render": "write a preview (MP4 or PNG frames) of a sequence seen from the Kinect camera",
    "evaluate": "the recognizer's CAD-60 protocol with synthetic variants added to each training fold",
    "train-agent": "train an agent on harsim/AssistiveRobot-v1: tabular Q-learning, or PPO / DQN (stable-baselines3, extra rl)",
    "evaluate-agent": "oracle, reactive, learned or SB3 agent: return, fall detection and delay, false alarms over test episodes",
    "demo": "generate the default dataset, train the recognizer on it and report (what `make run` does)",
    "robustness": "precision / recall of recognizers against a level of noise, occlusion, drops or viewpoint",
    "stream-eval": "the stream benchmark: per-frame answers, falls and false fall alarms over seeded scenarios",
    "sim2real": "synthetic-only vs real-trained recognizer on CAD-60 subjects 3-4, and a real-vs-synthetic discriminator",
    "view": "a sequence or a scenario as a Rerun recording (.rrd: 3D skeleton, true / recognised activity, shares, alarms)",
}


def _usage() -> str:
    lines = [f"usage: harsim <command> [options]   (harsim {__version__})", "", "commands:"]
    lines += [f"  {name:<15} {text}" for name, text in COMMANDS.items()]
    lines += ["", "harsim <command> --help shows a command's options."]
    return "\n".join(lines)


def main(argv=None) -> int:
    try:
        return _dispatch(argv)
    except BrokenPipeError:  # `harsim render --list ... | head`: stop quietly, as a filter should
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1


def _dispatch(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0 if argv else 2
    if argv[0] == "--version":
        print(f"harsim {__version__}")
        return 0
    command, rest = argv[0], argv[1:]
    if command == "generate":
        from .generate import main_generate

        return main_generate(rest)
    if command == "export":
        from .dataset import main_export

        return main_export(rest)
    if command == "render":
        from .render import main_render

        return main_render(rest)
    if command == "evaluate":
        from .augment import main_evaluate

        return main_evaluate(rest)
    if command == "train-agent":
        from .agents import main_train_agent

        return main_train_agent(rest)
    if command == "evaluate-agent":
        from .agents import main_evaluate_agent

        return main_evaluate_agent(rest)
    if command == "demo":
        from .demo import main_demo

        return main_demo(rest)
    if command == "robustness":
        from .robustness import main_robustness

        return main_robustness(rest)
    if command == "stream-eval":
        from .stream_eval import main_stream_eval

        return main_stream_eval(rest)
    if command == "sim2real":
        from .sim2real import main_sim2real

        return main_sim2real(rest)
    if command == "view":
        from .view import main_view

        return main_view(rest)
    print(f"harsim: unknown command {command!r}\n\n{_usage()}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
