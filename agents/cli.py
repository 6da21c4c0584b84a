"""The ``balarm`` command: one entry point for the project's jobs.

It lives in ``agents`` because it is the top layer: it resolves controller names (``baselines``) and
saved agents (``agents``) into policies for the harness of ``balarm_env``, which knows neither.

    balarm evaluate --policy NAME_OR_PATH --env ID --episodes N --seed S [--env-kwargs JSON]
                    [--policy-kwargs JSON] [--json FILE]
    balarm reproduce [--out DIR] [--sensitivity]
    balarm tune-baselines [--controllers ...]
    balarm video --policy NAME_OR_PATH --env ID [--seed S] [--out FILE.gif|.mp4]
    balarm bench [--json FILE]
    balarm train ... / balarm tune ...   (see agents/)
"""
from __future__ import annotations

import argparse
import json
import sys

from ._args import json_object, nonneg_int, pos_int, writable_path
from .experiment import ALGOS


def policy_kwargs(text: str | None) -> dict:
    """``--policy-kwargs``: a JSON object of a controller's gains, each a number; a ValueError says what is wrong."""
    if text is None:
        return {}
    try:
        value = json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"--policy-kwargs is not valid JSON ({e.msg} at position {e.pos}): {text!r}") from None
    if not isinstance(value, dict):
        raise ValueError(f"--policy-kwargs must be a JSON object of gains, got {type(value).__name__}: {text!r}")
    for k, v in value.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ValueError(f"--policy-kwargs: gain {k} must be a number, got {v!r}")
    return value


def cmd_evaluate(argv) -> int:
    from balarm_env.evaluation import check_env_id, evaluate, format_table, save_json

    from .policy import resolve_policy
    ap = argparse.ArgumentParser(prog="balarm evaluate", description="Score a policy with the common harness.")
    ap.add_argument("--policy", required=True, help="controller name (passive, pi-fixed, pi-hydraulic, "
                    "pi-hydraulic-lp, model-based, mpc, mpc-oracle) or path of a saved stable-baselines3 model: "
                    "a run directory of `balarm train` or rl-zoo3, or any SB3 .zip (VecNormalize statistics read "
                    "from beside it), or an RLlib checkpoint")
    ap.add_argument("--algo", default=None, choices=ALGOS,
                    help="algorithm of a saved model (default: from its run's config or from the zip itself)")
    ap.add_argument("--env", default="BalArm-v0", help="environment id")
    ap.add_argument("--episodes", type=pos_int, default=20)
    ap.add_argument("--seed", type=nonneg_int, default=0, help="episode k uses seed S + k")
    ap.add_argument("--env-kwargs", type=json_object, default={}, help="JSON object of env keyword arguments")
    ap.add_argument("--policy-kwargs", default=None, metavar="JSON",
                    help='JSON object overriding a controller\'s tuned gains, e.g. \'{"kp": 100, "kd": 20}\'')
    ap.add_argument("--json", type=writable_path, default=None,
                    help="write the results as JSON to this file (checked before the evaluation runs)")
    a = ap.parse_args(argv)
    try:
        gains = policy_kwargs(a.policy_kwargs)
        policy = resolve_policy(a.policy, check_env_id(a.env), gains=gains, algo=a.algo)
        res = evaluate(policy, a.env, a.episodes, a.seed, a.env_kwargs, policy_name=a.policy)
    except (ValueError, TypeError, FileNotFoundError) as e:
        print(f"balarm evaluate: error: {e}", file=sys.stderr)
        return 2
    if gains:
        res["policy_kwargs"] = gains
    print(format_table([res]))
    if a.json:
        save_json(res, a.json)
        print(f"wrote {a.json}")
    return 0


def cmd_video(argv) -> int:
    from balarm_env.evaluation import check_env_id
    from balarm_env.video import check_video_path, record, save

    from .policy import resolve_policy
    ap = argparse.ArgumentParser(prog="balarm video", description="Write a GIF or MP4 of one episode of a policy.")
    ap.add_argument("--policy", default="pi-hydraulic", help="controller name or saved-model path")
    ap.add_argument("--env", default="BalArm-v0")
    ap.add_argument("--seed", type=nonneg_int, default=0)
    ap.add_argument("--every", type=pos_int, default=4, help="keep every k-th step (100 Hz / k frames per s)")
    ap.add_argument("--out", default="results/episode.gif", help=".gif or .mp4 (mp4 needs imageio-ffmpeg)")
    ap.add_argument("--algo", default=None, choices=ALGOS, help="algorithm of a saved model (default: detected)")
    a = ap.parse_args(argv)
    fps = 100 / a.every
    try:
        check_video_path(a.out)
        frames = record(resolve_policy(a.policy, check_env_id(a.env), algo=a.algo), a.env, a.seed, a.every)
        out = save(frames, a.out, fps)
    except (ValueError, TypeError, FileNotFoundError, OSError) as e:
        print(f"balarm video: error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {out} ({len(frames)} frames, {fps:g} fps)")
    return 0


def cmd_reproduce(argv) -> int:
    from baselines.reproduce import main
    return main(argv)


def cmd_tune_baselines(argv) -> int:
    from baselines.tune import main
    return main(argv)


def cmd_bench(argv) -> int:
    from balarm_env.bench import main
    return main(argv)


def cmd_train(argv) -> int:
    from .train import main
    return main(argv)


def cmd_tune(argv) -> int:
    from .tune import main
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
