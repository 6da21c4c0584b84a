"""``balarm curves``: reference learning curves of plain RL (from scratch: no prior, no residual, no teacher).

    balarm curves run --algo sac --env BalArmRandom-v1 --seeds 0 1 2 --budget-steps 150000 --root runs/curves
                      [--budget-minutes M] [--fractions 0.1 0.2 ... 1.0] [--eval-episodes 10]
    balarm curves report --root runs/curves [--out runs/curves/learning_curves.png] [--table FILE.md]
                         [--no-slow-baselines]

``run`` trains one run per seed with ``balarm train`` into ``<root>/<algo>/<env>_s<seed>`` (a fixed budget of env
steps; the run's own periodic evaluation is off). At each fraction of the budget it saves a snapshot
(``snapshots/<N>_steps/``: model and VecNormalize statistics) and records the env steps, the training's wall
time (evaluation excluded) and the time spent in the training env's step. Then it evaluates every snapshot with
the benchmark's harness on the held-out seeds 0 … K-1 (mean return, RMS pitch, failures). All of it goes into the
run's ``curve.json``, written whole after each step. A rerun of the same command skips the finished runs, resumes
the others from their newest checkpoint (``balarm train --resume``) and evaluates what is not evaluated yet.
``--budget-minutes`` also stops each run after that much training in this invocation (checkpointed: a rerun
continues it).

``report`` draws every run under ``--root`` (one row per env id: RMS pitch against env steps and against
training wall time, mean and min–max band over the seeds, with ``pi-hydraulic``, ``mpc`` and ``limit`` as
reference lines on the same seeds) and prints the table in rl-baselines3-zoo's benchmark format with BalArm's
columns (RMS pitch, its ratio to pi-hydraulic's, failures, training time, env steps per second, the env's share
of the training time). The controllers' scores are cached in ``<root>/baselines_<env>_<K>.json``; ``mpc`` and
``limit`` take seconds an episode (``--no-slow-baselines`` leaves both out).

A stop (SIGINT, SIGTERM) exits 130 or 143 with one line; a rerun continues where it stopped.
"""
from __future__ import annotations

import argparse
import json
import signal
import sys
import time
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn

from balarm_env._paths import atomic_write

from . import runguard
from ._args import checked, json_object, nonneg_int, pos_int, writable_path
from .curves_report import BASELINES, HELD_OUT_SEED0, SLOW, summarise
from .experiment import ALGOS
from .progress import add_flag, bar

if TYPE_CHECKING:
    from stable_baselines3.common.base_class import BaseAlgorithm
    from stable_baselines3.common.callbacks import BaseCallback

    from .callbacks import SnapshotCallback
    from .train import RunConfig

CURVE = "curve.json"
FRACTIONS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)
NEVER = 10 ** 12           # --eval-freq of the training runs: their own EvalCallback never runs
MARKS_KEPT = 8             # clock readings kept at the newest checkpoints (a resume starts its clock there)


class _Parser(argparse.ArgumentParser):
    """An argument error is one line (``balarm curves run: error: ...``), exit status 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message}\n")


fraction = checked(float, lambda v: 0 < v <= 1, "a fraction of the budget in (0, 1]")
steps = checked(int, lambda v: v >= 1, "a positive number of env steps")
positive = checked(float, lambda v: v > 0, "a positive number")


def targets(budget: int, fractions: Sequence[float]) -> list[int]:
    """The snapshots' timesteps: each fraction of the budget (rounded, at least 1), and the budget itself."""
    return sorted({max(1, round(f * budget)) for f in fractions} | {budget})


def run_dir(root: Path, algo: str, env_id: str, seed: int) -> Path:
    return Path(root) / algo / f"{env_id}_s{seed}"


class Curve:
    """A run's ``curve.json``: what the run is (``spec``), its snapshots (timesteps, training wall time, env time,
    and once evaluated their scores), the clock at its newest checkpoints (``marks``), the training so far and
    one entry per session (an invocation that trained). Every change is written whole at once."""

    SPEC = ("algo", "env_id", "seed", "budget_steps", "targets", "n_envs", "hyperparams", "env_kwargs")

    def __init__(self, path: Path, data: dict[str, Any]) -> None:
        self.path, self.data = Path(path), data

    @classmethod
    def new(cls, path: Path, spec: dict[str, Any], episodes: int) -> Curve:
        data = {"format": 1, **spec, "fractions": [t / spec["budget_steps"] for t in spec["targets"]],
                "eval": {"episodes": episodes, "seed": HELD_OUT_SEED0}, "snapshots": [], "marks": [],
                "training": {"steps": 0, "wall_s": 0.0, "env_s": 0.0, "steps_per_s": None, "env_share": None,
                             "done": False},
                "sessions": []}
        return cls(path, data)

    @classmethod
    def load(cls, path: Path) -> Curve:
        try:
            return cls(path, json.loads(Path(path).read_text()))
        except ValueError as e:
            raise ValueError(f"{path} is not a readable curve ({e}); move it away to start the run afresh") from None

    def save(self) -> None:
        atomic_write(self.path, json.dumps(self.data, indent=1) + "\n")

    def check(self, spec: dict[str, Any]) -> None:
        """A ValueError unless the run is the one ``spec`` asks for (a rerun must repeat the command)."""
        for k in self.SPEC:
            if self.data.get(k) != spec[k]:
                raise ValueError(f"{self.path.parent} was started with {k} = {self.data.get(k)!r}, this command asks "
                                 f"for {spec[k]!r}; repeat that run's options, or give another --root")

    @property
    def done(self) -> bool:
        return bool(self.data["training"]["done"])

    def resume(self, steps: int) -> tuple[float, float, set[int]]:
        """The run goes on from ``steps`` (its checkpoint): records past it are dropped (they are trained again);
        returns the clock there (wall s, env s: the newest reading at or before it) and the targets taken."""
        d = self.data
        d["snapshots"] = [s for s in d["snapshots"] if s["steps"] <= steps]
        d["marks"] = [m for m in d["marks"] if m["steps"] <= steps]
        at = max([*d["marks"], *d["snapshots"]], key=lambda r: r["steps"], default=None)
        wall0, env0 = (at["wall_s"], at["env_s"]) if at else (0.0, 0.0)
        d["sessions"].append({"started": time.strftime("%Y-%m-%d %H:%M:%S"), "from_steps": steps,
                              "clock_from_steps": at["steps"] if at else 0, "to_steps": steps, "wall_s": 0.0,
                              "env_s": 0.0, "ended": None, "wall0_s": wall0, "env0_s": env0})
        d["training"].update(done=False)
        self._update(steps, wall0, env0)
        self.save()
        return wall0, env0, {int(s["target"]) for s in d["snapshots"]}

    def _update(self, steps: int, wall: float, env: float) -> None:
        t = self.data["training"]
        t.update(steps=steps, wall_s=wall, env_s=env, steps_per_s=steps / wall if wall > 0 else None,
                 env_share=env / wall if wall > 0 else None)
        if self.data["sessions"]:
            s = self.data["sessions"][-1]
            s.update(to_steps=steps, wall_s=wall - s["wall0_s"], env_s=env - s["env0_s"])

    def record(self, event: dict[str, Any]) -> None:
        """A :class:`agents.callbacks.SnapshotCallback` event: a snapshot taken, or the clock at a checkpoint."""
        d = self.data
        steps, wall, env = int(event["steps"]), float(event["wall_s"]), float(event["env_s"])
        if event["kind"] == "snapshot":
            snap = {"target": int(event["target"]), "fraction": event["target"] / d["budget_steps"], "steps": steps,
                    "wall_s": wall, "env_s": env, "path": str(Path(event["path"]).relative_to(self.path.parent)),
                    "eval": None}
            d["snapshots"] = sorted([s for s in d["snapshots"] if s["target"] != snap["target"]] + [snap],
                                    key=lambda s: s["target"])
        else:
            kept = [m for m in d["marks"] if m["steps"] != steps][-(MARKS_KEPT - 1):]
            d["marks"] = [*kept, {"steps": steps, "wall_s": wall, "env_s": env}]
        self._update(steps, wall, env)
        self.save()

    def end_session(self, how: str) -> None:
        d = self.data
        if d["sessions"]:
            d["sessions"][-1]["ended"] = how
        d["training"]["done"] = d["training"]["steps"] >= d["budget_steps"] and \
            {s["target"] for s in d["snapshots"]} >= set(d["targets"])
        self.save()

    def pending(self, episodes: int) -> list[dict[str, Any]]:
        """The snapshots not yet evaluated on the held-out seeds 0 … episodes-1."""
        return [s for s in self.data["snapshots"]
                if not s["eval"] or (s["eval"]["episodes"], s["eval"]["seed"]) != (episodes, HELD_OUT_SEED0)]

    def set_eval(self, target: int, scores: dict[str, Any]) -> None:
        for s in self.data["snapshots"]:
            if s["target"] == target:
                s["eval"] = scores
        self.data["eval"] = {"episodes": scores["episodes"], "seed": scores["seed"]}
        self.save()


class _Session:
    """What :func:`agents.train.main` is given (``extra``): it puts a :class:`TimedVecEnv` on the model's env,
    opens the run's curve where it is resuming, and adds the :class:`SnapshotCallback`."""

    def __init__(self, spec: dict[str, Any], episodes: int, limit_s: float | None) -> None:
        self.spec, self.episodes, self.limit_s = spec, episodes, limit_s
        self.curve: Curve | None = None
        self.callback: SnapshotCallback | None = None

    def __call__(self, rc: RunConfig, model: BaseAlgorithm) -> list[BaseCallback]:
        from .callbacks import SnapshotCallback, TimedVecEnv
        env = model.get_env()
        assert env is not None, "balarm train's model has its training env"
        timer = TimedVecEnv(env)
        model.set_env(timer, force_reset=False)
        path = rc.run / CURVE
        self.curve = Curve.load(path) if path.exists() else Curve.new(path, self.spec, self.episodes)
        wall0, env0, taken = self.curve.resume(int(model.num_timesteps))
        self.callback = SnapshotCallback(
            self.spec["targets"], rc.run / "snapshots", self.curve.record, timer, taken, wall0, env0,
            mark_every=max(1, rc.schedule["checkpoint_freq"] // max(1, model.n_envs)),
            stop_at=self.spec["budget_steps"], limit_s=self.limit_s, also=(rc.run / "config.yml",))
        return [self.callback]


def _train_argv(a: argparse.Namespace, seed: int, run: Path, resume: bool, move_aside: bool) -> list[str]:
    """``balarm train``'s command line for one run: new (``--out``), or resuming it."""
    common = ["--timesteps", str(a.budget_steps), "--eval-freq", str(NEVER), "--threads", str(a.threads)]
    common += ["--checkpoint-freq", str(a.checkpoint_freq)] if a.checkpoint_freq else []
    common += ["--no-progress"] if a.no_progress else []
    if resume:
        return ["--resume", str(run), *common, *(["--trust"] if a.trust else [])]
    new = ["--algo", a.algo, "--env", a.env, "--seed", str(seed), "--out", str(run), "--eval-episodes", "1"]
    new += ["--n-envs", str(a.n_envs)] if a.n_envs else []
    new += ["--hyperparams", str(a.hyperparams)] if a.hyperparams else []
    new += ["--env-kwargs", json.dumps(a.env_kwargs)] if a.env_kwargs else []
    return [*new, *(["--move-aside"] if move_aside else []), *common]


def train_one(a: argparse.Namespace, seed: int, state: dict[str, Any]) -> int:
    """Train (or resume) the run of ``seed`` unless it is done; returns ``balarm train``'s exit status."""
    from .checkpoints import list_checkpoints
    from .train import main as train
    run = run_dir(a.root, a.algo, a.env, seed)
    spec = spec_of(a, seed)
    curve = Curve.load(run / CURVE) if (run / CURVE).exists() else None
    resumable = (run / "config.yml").exists() and bool(list_checkpoints(run / "checkpoints"))
    if curve is not None and resumable:
        curve.check(spec)
    if curve is not None and curve.done:
        t = curve.data["training"]
        print(f"{run}: trained ({t['steps']} steps in {t['wall_s']:.1f} s); not trained again")
        return 0
    move_aside = (run / "config.yml").exists() and not resumable
    if move_aside:
        print(f"{run} stopped before its first checkpoint: starting it afresh (the old directory is moved aside)")
    session = _Session(spec, a.eval_episodes, 60 * a.budget_minutes if a.budget_minutes else None)
    state["run"] = run
    with warnings.catch_warnings():   # EvalCallback's, on the TimedVecEnv (the run's own evaluation is off anyway)
        warnings.filterwarnings("ignore", "Training and eval env are not of the same type", UserWarning)
        code = train(_train_argv(a, seed, run, resumable, move_aside), extra=session)
    if session.curve is None or session.callback is None:
        return code                       # refused or stopped before training: balarm train said why
    cb, curve = session.callback, session.curve
    stops = {runguard.exit_code(s): s.name for s in (signal.SIGINT, signal.SIGTERM)}
    if code in stops:                     # a stop: balarm train saved a checkpoint there
        cb.mark(at_last_step=True)
        curve.end_session(stops[code])
        print(f"balarm curves: stopped at {curve.data['training']['steps']} of {a.budget_steps} steps "
              f"(checkpointed in {run}); rerun the same command to continue")
        return code
    curve.end_session(cb.stopped_by or "budget")
    if code == 0 and cb.stopped_by == "time limit":
        print(f"{run}: stopped after --budget-minutes {a.budget_minutes:g} at {curve.data['training']['steps']} of "
              f"{a.budget_steps} steps (checkpointed); rerun the same command to continue")
    return code


def spec_of(a: argparse.Namespace, seed: int) -> dict[str, Any]:
    return {"algo": a.algo, "env_id": a.env, "seed": seed, "budget_steps": a.budget_steps,
            "targets": targets(a.budget_steps, a.fractions), "n_envs": a.n_envs,
            "hyperparams": str(Path(a.hyperparams).resolve()) if a.hyperparams else None,
            "env_kwargs": a.env_kwargs or None}   # (None: a run made before the option reads as one without it)


def scored_kwargs(env_kwargs: dict[str, Any] | None) -> dict[str, Any] | None:
    """The env keywords a run's snapshots are scored under: the run's own, less those that only shape the
    reward it learnt from (``balarm_env.envs.config.REWARD_KEYWORDS``), so that every score is the id's own
    return, RMS pitch and failures."""
    from balarm_env.envs.config import REWARD_KEYWORDS
    kept = {k: v for k, v in (env_kwargs or {}).items() if k not in REWARD_KEYWORDS}
    return kept or None


def evaluate_run(a: argparse.Namespace, seed: int, state: dict[str, Any]) -> None:
    """Evaluate each snapshot of the run of ``seed`` not yet evaluated on the held-out seeds (the run locked)."""
    from balarm_env.evaluation import evaluate

    from .policy import resolve_policy
    run = run_dir(a.root, a.algo, a.env, seed)
    if not (run / CURVE).exists() or not Curve.load(run / CURVE).pending(a.eval_episodes):
        return
    lock = runguard.RunLock(run).acquire(log=lambda line: None)   # (the lock of this run's training, done)
    try:
        curve = Curve.load(run / CURVE)
        todo = [s for s in curve.pending(a.eval_episodes) if (run / s["path"] / "model.zip").exists()]
        episodes = bar(len(todo) * a.eval_episodes, f"evaluating {run.name}", "episode", not a.no_progress)
        try:
            for s in todo:
                policy = resolve_policy(str(run / s["path"]), a.env, algo=a.algo, trust=a.trust, own=[run])
                res = evaluate(policy, a.env, a.eval_episodes, HELD_OUT_SEED0,
                               env_kwargs=scored_kwargs(curve.data.get("env_kwargs")),
                               policy_name=f"{a.algo}:{s['path']}",
                               keep_traces=True, on_episode=lambda m: episodes.update())
                curve.set_eval(s["target"], summarise(res))
                done = len(curve.data["snapshots"]) - len(curve.pending(a.eval_episodes))
                state["saved"] = f"{done} of {len(curve.data['snapshots'])} snapshots evaluated in {run / CURVE}"
                runguard.point("snapshot")
        finally:
            episodes.close()
    finally:
        lock.release()
    last = max(curve.data["snapshots"], key=lambda s: s["target"], default=None)
    if last and last["eval"]:
        t = curve.data["training"]
        print(f"{run}: {last['steps']} steps, RMS pitch {1e3 * last['eval']['rms_pitch']:.3f} mrad on "
              f"{a.eval_episodes} held-out seeds, failures {last['eval']['failures']:.2f}; "
              f"{t['steps_per_s'] or 0:.1f} env steps/s while learning, {100 * (t['env_share'] or 0):.1f} % in the env")


def cmd_run(a: argparse.Namespace, state: dict[str, Any]) -> int:
    import balarm_env
    if a.env not in balarm_env.ENV_IDS:
        raise ValueError(f"unknown env {a.env!r}; choose from {list(balarm_env.ENV_IDS)}")
    seeds = list(dict.fromkeys(a.seeds))
    for seed in seeds:
        code = train_one(a, seed, state)
        if code:
            return code
        evaluate_run(a, seed, state)
    print(f"curves in {Path(a.root) / a.algo}; draw them with: balarm curves report --root {a.root}")
    return 0


def cmd_report(a: argparse.Namespace, state: dict[str, Any]) -> int:
    from .curves_report import baselines, caption, figure, load_curves, missing, table
    roots = [Path(r) for r in dict.fromkeys(a.root)]
    curves = [c for r in roots for c in load_curves(r)]
    if not curves:
        raise ValueError(f"no curve under {' '.join(map(str, roots))} (<root>/<algo>/<env>_s<seed>/{CURVE}); make "
                         f"some with balarm curves run --root {roots[0]} ...")
    names = [n for n in BASELINES if not (a.no_slow_baselines and n in SLOW)]
    refs: dict[str, dict[str, dict[str, Any]]] = {}
    envs = sorted({(c["env_id"], c["eval"]["episodes"]) for c in curves})
    if len({e for e, _ in envs}) < len(envs):
        raise ValueError(f"the runs under {' '.join(map(str, roots))} were evaluated on different numbers of held-out "
                         "seeds for one env "
                         f"({envs}); rerun them with one --eval-episodes")
    todo = sum(missing(roots[0], env, k, names) for env, k in envs)
    episodes = bar(todo, "baselines", "episode", not a.no_progress and todo > 0)
    try:
        for env, k in envs:
            refs[env] = baselines(roots[0], env, k, names, on_episode=episodes.update,
                                  saved=lambda what: state.update(saved=f"the baselines so far ({what})"))
    finally:
        episodes.close()
    text = table(curves, refs) + "\n\n" + caption(curves) + "\n"
    print(text, end="")
    if a.table and a.table != "-":
        atomic_write(a.table, text)
        print(f"wrote {a.table}")
    out = figure(curves, refs, Path(a.out or roots[0] / "learning_curves.png"))
    print(f"wrote {out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(prog="balarm curves", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="what", required=True, metavar="{run,report}", parser_class=_Parser)
    r = sub.add_parser("run", help="train one run per seed, snapshot it at fractions of its budget, evaluate them",
                       description="Train, snapshot and evaluate one run per seed (resumable).")
    r.add_argument("--algo", choices=ALGOS, default="sac")
    r.add_argument("--env", default="BalArm-v1", help="environment id")
    r.add_argument("--seeds", type=nonneg_int, nargs="+", default=[0], help="one run per seed")
    r.add_argument("--budget-steps", type=steps, required=True, help="env steps of each run")
    r.add_argument("--budget-minutes", type=positive, default=None,
                   help="also stop each run after this many minutes of training in this invocation (checkpointed; "
                        "a rerun continues it)")
    r.add_argument("--root", default="runs/curves", help="runs go into ROOT/<algo>/<env>_s<seed>")
    r.add_argument("--fractions", type=fraction, nargs="+", default=list(FRACTIONS),
                   help="fractions of the budget in (0, 1] at which to snapshot and evaluate (1 is always included)")
    r.add_argument("--eval-episodes", type=pos_int, default=10, help="held-out seeds 0 … K-1 per snapshot")
    r.add_argument("--n-envs", type=pos_int, default=None, help="envs of the training (default: the yml's)")
    r.add_argument("--hyperparams", default=None, help="yml file (default agents/hyperparams/<algo>.yml)")
    r.add_argument("--env-kwargs", type=json_object, default={},
                   help="JSON object of env keywords to train under (balarm train's); the snapshots are scored on the "
                        "id itself, less the keywords that only shape the reward (e.g. reward_log_scale)")
    r.add_argument("--checkpoint-freq", type=pos_int, default=None, help="balarm train's (default 20 000)")
    r.add_argument("--threads", type=pos_int, default=1, help="torch.set_num_threads")
    r.add_argument("--trust", action="store_true", help="balarm train's --trust, for resuming runs others can write")
    add_flag(r)
    p = sub.add_parser("report", help="the curves' figure and table, with the reference controllers",
                       description="Draw and tabulate every run under --root.")
    p.add_argument("--root", nargs="+", default=["runs/curves"],
                   help="one or more roots of runs (each variant of a run in its own); the baselines are cached in the "
                        "first")
    p.add_argument("--out", type=writable_path, default=None, help="PNG (default ROOT/learning_curves.png)")
    p.add_argument("--table", type=lambda t: t if t == "-" else writable_path(t), default=None,
                   help="also write the table (Markdown) to this file (- : stdout only, as always)")
    p.add_argument("--no-slow-baselines", action="store_true", help="leave out mpc and limit (slow to evaluate)")
    add_flag(p)
    return ap


def main(argv: list[str] | None = None) -> int:
    """``balarm curves``: 0 done, 130/143 stopped, 2 a refused request, 1 a filesystem fault."""
    return runguard.run_command("balarm curves", _main, argv)


def _main(argv: list[str] | None, state: dict[str, Any]) -> int:
    a = build_parser().parse_args(list(sys.argv[1:] if argv is None else argv))
    return cmd_run(a, state) if a.what == "run" else cmd_report(a, state)


if __name__ == "__main__":
    raise SystemExit(main())
