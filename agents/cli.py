"""balarm: evaluate, train and study policies for the BalArm environments.

    balarm evaluate --policy NAME_OR_PATH --env ID --episodes N --seed S [--env-kwargs JSON]
                    [--policy-kwargs JSON] [--json FILE]
                                         score a controller or an agent on held-out seeds
    balarm agents                        the shipped agents by name, with their benchmark scores
    balarm video --policy NAME_OR_PATH --env ID [--seed S] [--out FILE.gif|.mp4]   [render]
    balarm reproduce [--out DIR] [--sensitivity]   the paper's study on the corrected model  [plot]
    balarm tune-baselines [--controllers ...]      the classical controllers' gain sweep
    balarm bench [--json FILE]           the environments' speed, against Gymnasium's own
    balarm mpc-bench [--bench] [--demo]  the MPCs' time per control step, and a short table
    balarm train ...                     train a stable-baselines3 agent (PPO, SAC, TD3, TQC) [train]
    balarm tune ...                      Optuna sweeps over balarm train                      [train,tune]
    balarm distill --out DIR ...         DAgger from an MPC teacher into a plain SB3 policy   [train]
    balarm ensemble RUN ...              students of a distill run merged into one model      [train]
    balarm diagnose STUDENT ...          a student against its teacher and the two hybrids    [train]
    balarm ship RUN ...                  make a finished run a shipped agent (by name)        [train]
    balarm benchmark [--out DIR]         every controller and shipped agent on held-out seeds [train]
    balarm compare-figure [--out PNG]    pitch traces of the MPCs and pi-hydraulic            [plot]
    balarm robustness [--policies ...] [--episodes N] [--out DIR] [--figure PNG]
                                         each policy under one real condition at a time       [plot]
    balarm curves run|report ...         learning curves of plain RL from scratch, on held-out seeds,
                                         with the controllers as reference lines               [train]

NAME_OR_PATH: a controller (passive, pi-fixed, pi-hydraulic, pi-hydraulic-lp, model-based, mpc,
mpc-oracle), a shipped agent (BalArm-v0/dagger_mpc; `balarm agents` lists them; needs the [train]
extra) or the path of a saved agent. [extra]: the command needs pip install 'balarm_env[extra]'; the
others need only the base install. The first command after an install compiles the physics (about a
minute, once; it says so). `balarm COMMAND --help` for a command's options; the documentation:
docs/index.md, or the site `make docs` builds.
"""
from __future__ import annotations

# (For the code's readers: this module is the top layer, in ``agents``: it resolves controller names
# (``baselines``) and saved agents (``agents``) into policies for the harness of ``balarm_env``, which knows
# neither. Its docstring is ``balarm --help``, written for the command's users.)

if __name__ == "__main__":   # python -m agents.cli: SIGINT and SIGTERM first, then this module as agents.cli (its
    # imports included) inside the entry point's frame, so that a stop at any moment is one line (runguard.entry)
    import importlib

    from agents import runguard as _runguard
    raise SystemExit(_runguard.entry(lambda: importlib.import_module("agents.cli").main()))

import argparse
import importlib.util
import json
import sys
from collections.abc import Callable, Iterable
from typing import Any

from . import runguard
from ._args import json_object, nonneg_int, pos_int, writable_path
from .progress import NO_PROGRESS_HELP, add_flag, bar

ALGOS = ("ppo", "sac", "td3", "tqc")   # agents.experiment.ALGOS (not imported here: it needs pyyaml, [train])

# The optional modules, by the extra that installs them (pyproject's [project.optional-dependencies]).
EXTRA_OF = {"yaml": "train", "torch": "train", "stable_baselines3": "train", "sb3_contrib": "train",
            "tensorboard": "train", "rich": "train", "cloudpickle": "train",
            "matplotlib": "plot", "pygame": "render", "imageio": "render", "imageio_ffmpeg": "render",
            "optuna": "tune", "psycopg": "tune", "rl_zoo3": "zoo", "pandas": "zoo", "ray": "ray"}
# What each command needs before it starts (checked up front: no half-done run ends in a traceback).
_SB3 = ("yaml", "torch", "stable_baselines3")
NEEDS = {"reproduce": ("matplotlib",), "video": ("pygame", "imageio"), "train": _SB3,
         "tune": (*_SB3, "optuna"), "distill": (*_SB3, "matplotlib"), "ensemble": (*_SB3, "matplotlib"),
         "diagnose": _SB3, "ship": _SB3, "benchmark": (*_SB3, "matplotlib"), "compare-figure": ("matplotlib",),
         "robustness": ("matplotlib",), "curves": (*_SB3, "matplotlib")}
TORCH_CPU = "pip install torch --index-url https://download.pytorch.org/whl/cpu"
# The commands under the stop contract (agents/runguard.py, docs/reliability.md): a stop at any moment exits
# 130/143 with one line, leaves no process and no torn file, and a rerun resumes. The others get SIGINT and
# SIGTERM back as they were once their imports are done (runguard.hand_over).
CONTRACT = ("train", "distill", "ensemble", "robustness", "benchmark", "reproduce", "tune-baselines",
            "compare-figure", "curves")


def needs_extra(cmd: str, module: str) -> str:
    """The one line for a command that lacks an optional module: which extra, and the pip line."""
    extras = list(dict.fromkeys([EXTRA_OF[module]] + [EXTRA_OF[m] for m in NEEDS.get(cmd, ())]))
    line = (f"balarm {cmd}: needs the [{EXTRA_OF[module]}] extra (no module named {module!r}): "
            f"pip install 'balarm_env[{','.join(extras)}]'")
    if "train" in extras:
        line += f" (for the CPU build of torch, first: {TORCH_CPU})"
    return line


def _missing(names: Iterable[str]) -> str | None:
    for m in names:
        try:
            if importlib.util.find_spec(m) is None:
                return m
        except (ImportError, ValueError):
            return m
    return None


def policy_kwargs(text: str | None) -> dict[str, Any]:
    """``--policy-kwargs``: a JSON object of a controller's options, each a number or (a switch, such as the
    MPCs' ``delay_compensation``) true/false; the controller validates each; a ValueError says what is wrong."""
    if text is None:
        return {}
    try:
        value = json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"--policy-kwargs is not valid JSON ({e.msg} at position {e.pos}): {text!r}") from None
    if not isinstance(value, dict):
        raise ValueError(f"--policy-kwargs must be a JSON object of gains, got {type(value).__name__}: {text!r}")
    for k, v in value.items():
        if not isinstance(v, (bool, int, float)):
            raise ValueError(f"--policy-kwargs: gain {k} must be a number (or true/false for a switch), got {v!r}")
    return value


def cmd_evaluate(argv: list[str]) -> int:
    from balarm_env.evaluation import check_env_id, evaluate, format_table, save_json

    from .policy import TRUST_HELP, resolve_policy
    runguard.hand_over()
    ap = argparse.ArgumentParser(prog="balarm evaluate", description="Score a policy with the common harness.")
    ap.add_argument("--policy", required=True, help="controller name (passive, pi-fixed, pi-hydraulic, "
                    "pi-hydraulic-lp, model-based, mpc, mpc-oracle), a shipped agent's name (BalArm-v0/dagger_mpc; "
                    "`balarm agents` lists them) or path of a saved stable-baselines3 model: "
                    "a run directory of `balarm train` or rl-zoo3, or any SB3 .zip (VecNormalize statistics read "
                    "from beside it), or an RLlib checkpoint")
    ap.add_argument("--algo", default=None, choices=ALGOS,
                    help="algorithm of a saved model (default: from its run's config or from the zip itself)")
    ap.add_argument("--env", default="BalArm-v1", help="environment id")
    ap.add_argument("--episodes", type=pos_int, default=20)
    ap.add_argument("--seed", type=nonneg_int, default=0, help="episode k uses seed S + k")
    ap.add_argument("--env-kwargs", type=json_object, default={}, help="JSON object of env keyword arguments")
    ap.add_argument("--policy-kwargs", default=None, metavar="JSON",
                    help='JSON object overriding a controller\'s tuned gains, e.g. \'{"kp": 100, "kd": 20}\'')
    ap.add_argument("--json", type=writable_path, default=None,
                    help="write the results as JSON to this file (checked before the evaluation runs)")
    ap.add_argument("--trust", action="store_true", help=TRUST_HELP)
    add_flag(ap)
    a = ap.parse_args(argv)
    episodes = None
    try:
        gains = policy_kwargs(a.policy_kwargs)
        policy = resolve_policy(a.policy, check_env_id(a.env), gains=gains, algo=a.algo, trust=a.trust)
        episodes = bar(a.episodes, f"{a.policy} on {a.env}", "episode", not a.no_progress)
        res = evaluate(policy, a.env, a.episodes, a.seed, a.env_kwargs, policy_name=a.policy,
                       on_episode=lambda m: episodes.update() if episodes is not None else None)
    except (ValueError, TypeError, FileNotFoundError) as e:
        print(f"balarm evaluate: error: {e}", file=sys.stderr)
        return 2
    finally:
        if episodes is not None:
            episodes.close()
    if gains:
        res["policy_kwargs"] = gains
    print(format_table([res]))
    if a.json:
        save_json(res, a.json)
        print(f"wrote {a.json}")
    return 0


def cmd_video(argv: list[str]) -> int:
    from balarm_env.evaluation import check_env_id
    from balarm_env.video import check_video_path, record, save

    from .policy import TRUST_HELP, resolve_policy
    runguard.hand_over()
    ap = argparse.ArgumentParser(prog="balarm video", description="Write a GIF or MP4 of one episode of a policy.")
    ap.add_argument("--policy", default="pi-hydraulic",
                    help="controller name, shipped agent (BalArm-v0/dagger_mpc) or saved-model path")
    ap.add_argument("--env", default="BalArm-v1")
    ap.add_argument("--seed", type=nonneg_int, default=0)
    ap.add_argument("--every", type=pos_int, default=4, help="keep every k-th step (100 Hz / k frames per s)")
    ap.add_argument("--out", default="results/episode.gif", help=".gif or .mp4 (mp4 needs imageio-ffmpeg)")
    ap.add_argument("--algo", default=None, choices=ALGOS, help="algorithm of a saved model (default: detected)")
    ap.add_argument("--trust", action="store_true", help=TRUST_HELP)
    a = ap.parse_args(argv)
    fps = 100 / a.every
    try:
        check_video_path(a.out)
        frames = record(resolve_policy(a.policy, check_env_id(a.env), algo=a.algo, trust=a.trust), a.env, a.seed,
                        a.every)
        out = save(frames, a.out, fps)
    except (ValueError, TypeError, FileNotFoundError, OSError) as e:
        print(f"balarm video: error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {out} ({len(frames)} frames, {fps:g} fps)")
    return 0


def cmd_agents(argv: list[str]) -> int:
    from .ship import shipped_agents
    runguard.hand_over()
    ap = argparse.ArgumentParser(prog="balarm agents", description="The shipped agents by name (give one to "
                                 "--policy), with their scores on the benchmark's held-out seeds.")
    ap.add_argument("--json", action="store_true", help="print the scores as JSON")
    a = ap.parse_args(argv)
    agents = shipped_agents()
    if a.json:
        print(json.dumps({x.name: dict(x.scores, path=str(x.path)) for x in agents}, indent=2))
        return 0
    head = ("name", "env", "episodes", "return", "rms_pitch [rad]", "vs pi-hydraulic", "vs mpc-oracle",
            "max_abs_bounce vs pi-hydraulic", "failures", "µs per action")
    rows = []
    for x in agents:
        sc = x.scores

        def f(key: str, fmt: str, sc: dict[str, Any] = sc) -> str:
            return format(sc[key], fmt) if sc.get(key) is not None else "–"
        rows.append((x.name, x.env_id, f("episodes", "d"), f("return", ".3f"), f("rms_pitch", ".3e"),
                     f("rms_pitch_vs_pi_hydraulic", ".3f") + "×", f("rms_pitch_vs_mpc_oracle", ".3f") + "×",
                     f("max_abs_bounce_vs_pi_hydraulic", ".2f") + "×", f("failures", ".2f"), f("us_per_action", ".0f")))
    print("| " + " | ".join(head) + " |\n|" + "---|" * len(head))
    for r in rows:
        print("| " + " | ".join(r) + " |")
    where = agents[0].path.parent.parent if agents else "(none shipped)"
    print(f"\n{len(agents)} agents in {where} (scores: python -m agents.benchmark, held-out seeds 0, 1, ...); "
          "use: balarm evaluate --policy NAME --env ENV (needs the [train] extra), "
          "or agents.shipped_agent(NAME) in Python")
    return 0


def with_stops(name: str, main: Callable[..., int], argv: list[str],
               steps: Callable[[list[str]], int | None] | None = None) -> int:
    """``main(argv, progress=...)`` of a ``baselines`` command (a layer that cannot import ``agents``) under the stop
    contract (:func:`runguard.run_command`): the command calls ``progress(point, saved)`` after each unit of work,
    which records what is saved (the stop's line says it) and is a test point (``runguard.point``).

    ``steps(argv)``: how many units of work the command will report, for a progress bar over them (drawn on a
    terminal unless ``--no-progress``, which is taken out of ``argv`` here: the command itself does not know it)."""
    quiet = "--no-progress" in argv
    argv = [x for x in argv if x != "--no-progress"]
    helping = "-h" in argv or "--help" in argv
    units = bar(steps(argv) if steps else None, name.removeprefix("balarm "), "step",
                steps is not None and not quiet and not helping)

    def body(args: list[str] | None, state: dict[str, Any]) -> int:
        def progress(where: str, saved: str) -> None:
            state["saved"] = saved
            units.update()
            runguard.point(where)
        return main(args, progress=progress)
    try:
        return runguard.run_command(name, body, argv)
    finally:
        units.close()
        if helping and steps is not None:   # the option this wrapper adds, below the command's own help
            print(f"\nalso:\n  --no-progress         {NO_PROGRESS_HELP}")


def reproduce_steps(argv: list[str]) -> int:
    """``balarm reproduce``'s units of work: the study, its tables, its figures (and first the sensitivity sweep)."""
    return 3 + ("--sensitivity" in argv)


def cmd_reproduce(argv: list[str]) -> int:
    from baselines.reproduce import main
    return with_stops("balarm reproduce", main, argv, steps=reproduce_steps)


def cmd_tune_baselines(argv: list[str]) -> int:
    from baselines.tune import main
    return with_stops("balarm tune-baselines", main, argv)


def cmd_bench(argv: list[str]) -> int:
    from balarm_env.bench import main
    runguard.hand_over()
    return main(argv)


def cmd_train(argv: list[str]) -> int:
    from .train import main
    return main(argv)


def cmd_tune(argv: list[str]) -> int:
    from .tune import main
    runguard.hand_over()
    return main(argv)


Command = Callable[[list[str]], int]   # a subcommand: its arguments in, the exit status out


def _module_main(module: str, contract: bool = True) -> Command:
    """A subcommand that is the ``main(argv)`` of ``module`` (its ``python -m`` entry point works as well);
    ``contract``: its ``main`` keeps the stop contract (else :func:`runguard.hand_over` once it is imported)."""
    def run(argv: list[str]) -> int:
        import importlib
        main = importlib.import_module(module).main
        if not contract:
            runguard.hand_over()
        return main(argv)
    run.__doc__ = f"``{module}.main``"
    return run


COMMANDS: dict[str, Command] = {"evaluate": cmd_evaluate, "agents": cmd_agents, "reproduce": cmd_reproduce,
            "tune-baselines": cmd_tune_baselines, "video": cmd_video, "bench": cmd_bench, "train": cmd_train,
            "tune": cmd_tune,
            "distill": _module_main("agents.imitation.distill"),
            "ensemble": _module_main("agents.imitation.ensemble"),
            "diagnose": _module_main("agents.imitation.diagnose", contract=False),
            "ship": _module_main("agents.ship", contract=False),
            "benchmark": _module_main("agents.benchmark"),
            "compare-figure": _module_main("agents.compare_figure"),
            "robustness": _module_main("agents.robustness"),
            "curves": _module_main("agents.curves"),
            "mpc-bench": _module_main("baselines.mpc", contract=False)}


NO_ENV = ("agents", "ship")   # the commands that build no environment (nothing to compile)
MPC_COMMANDS = ("benchmark", "robustness", "distill", "compare-figure", "mpc-bench")   # they run an MPC
MPC_POLICIES = ("mpc", "mpc-oracle", "limit")


def runs_mpc(cmd: str, rest: list[str]) -> bool:
    """Whether the command will run an MPC: one that always does, or ``--policy`` naming one."""
    if cmd in MPC_COMMANDS or (cmd == "curves" and rest[:1] == ["report"] and "--no-slow-baselines" not in rest):
        return True
    for i, x in enumerate(rest):
        name = x.split("=", 1)[1] if x.startswith("--policy=") else rest[i + 1] if x == "--policy" and \
            i + 1 < len(rest) else None
        if name in MPC_POLICIES:
            return True
    return False


def say_if_compiling(cmd: str, rest: list[str]) -> None:
    """One line on stderr before the first env is built, where numba's cache is cold (the first command after an
    install compiles the physics for about a minute): :func:`agents.warmup.compile_notice`."""
    from .warmup import compile_notice
    line = compile_notice(mpc=runs_mpc(cmd, rest))
    if line:
        print(line, file=sys.stderr, flush=True)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__)
        return 0 if argv else 2
    cmd = argv[0]
    if cmd not in COMMANDS:
        print(f"balarm: unknown command {cmd!r}; commands: {', '.join(COMMANDS)}", file=sys.stderr)
        return 2
    rest = argv[1:]
    helping = "-h" in rest or "--help" in rest
    missing = None if helping and cmd not in ("train", "tune") else _missing(NEEDS.get(cmd, ()))
    if missing:
        print(needs_extra(cmd, missing), file=sys.stderr)
        return 2
    if not helping and cmd not in NO_ENV:
        say_if_compiling(cmd, rest)
    try:
        return COMMANDS[cmd](rest)
    except ModuleNotFoundError as e:   # an optional module the command reached for (a shipped agent needs torch)
        top = (e.name or "").split(".")[0]
        if top not in EXTRA_OF:
            raise
        print(needs_extra(cmd, top), file=sys.stderr)
        return 2

