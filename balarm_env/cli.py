"""The ``balarm`` command: one entry point for the project's jobs.

    balarm evaluate --policy NAME_OR_PATH --env ID --episodes N --seed S [--env-kwargs JSON] [--json FILE]
    balarm reproduce [--out DIR]
    balarm tune-baselines [--controllers ...]
    balarm video --policy NAME_OR_PATH --env ID [--seed S] [--out FILE.gif|.mp4]
    balarm bench [--json FILE]
    balarm train ... / balarm tune ...   (see agents/)
"""
from __future__ import annotations

import argparse
import json
import sys


def _json_arg(text: str) -> dict:
    try:
        value = json.loads(text)
    except json.JSONDecodeError as e:
        raise argparse.ArgumentTypeError(f"--env-kwargs is not valid JSON ({e.msg} at position {e.pos}): {text!r}")
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"--env-kwargs must be a JSON object, got {type(value).__name__}")
    return value


def cmd_evaluate(argv) -> int:
    from .evaluation import evaluate, format_table, save_json
    ap = argparse.ArgumentParser(prog="balarm evaluate", description="Score a policy with the common harness.")
    ap.add_argument("--policy", required=True, help="controller name (passive, pi-fixed, pi-hydraulic, "
                    "model-based, mpc, mpc-oracle) or path of a saved stable-baselines3 model")
    ap.add_argument("--env", default="BalArm-v0", help="environment id")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0, help="episode k uses seed S + k")
    ap.add_argument("--env-kwargs", type=_json_arg, default={}, help="JSON object of env keyword arguments")
    ap.add_argument("--json", default=None, help="write the results as JSON to this file")
    a = ap.parse_args(argv)
    try:
        res = evaluate(a.policy, a.env, a.episodes, a.seed, a.env_kwargs)
    except (ValueError, TypeError, FileNotFoundError) as e:
        print(f"balarm evaluate: error: {e}", file=sys.stderr)
        return 2
    print(format_table([res]))
    if a.json:
        save_json(res, a.json)
        print(f"wrote {a.json}")
    return 0


def cmd_video(argv) -> int:
    from .video import main
    return main(argv)


def cmd_reproduce(argv) -> int:
    from .reproduce import main
    return main(argv)


def cmd_tune_baselines(argv) -> int:
    from baselines.tune import main
    return main(argv)


def cmd_bench(argv) -> int:
    from .bench import main
    return main(argv)


def cmd_train(argv) -> int:
    from agents.train import main
    return main(argv)


def cmd_tune(argv) -> int:
    from agents.tune import main
    return main(argv)


COMMANDS = {"evaluate": cmd_evaluate, "reproduce": cmd_reproduce, "tune-baselines": cmd_tune_baselines,
            "video": cmd_video, "bench": cmd_bench, "train": cmd_train, "tune": cmd_tune}


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__)
        return 0 if argv else 2
    cmd = argv[0]
    if cmd not in COMMANDS:
        print(f"balarm: unknown command {cmd!r}; commands: {', '.join(COMMANDS)}", file=sys.stderr)
        return 2
    return COMMANDS[cmd](argv[1:])


if __name__ == "__main__":
    raise SystemExit(main())
