"""Installed with pip, it works as a clone does: the wheel built from this checkout, installed into a fresh
venv (torch from constraints.txt, the CPU build on this machine's disk, so nothing large is downloaded)
and run from a directory outside the checkout with a HOME that cannot be created; the base install
without extras; and, in-process, what those rest on: numba's cache when no directory is writable, output
paths checked before the work, the shipped agents by name, their statistics without pickles."""
from __future__ import annotations

import json
import os
import shutil
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import ROOT

NO_HOME = "/proc/nonexistent/home"   # cannot be created, not even by root
PKGS = ("balarm_env", "agents", "baselines")


def _tail(r: subprocess.CompletedProcess, n: int = 3000) -> str:
    return f"rc={r.returncode}\n--- stdout ---\n{r.stdout[-n:]}\n--- stderr ---\n{r.stderr[-n:]}"


def _run(cmd, timeout: float, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([str(c) for c in cmd], capture_output=True, text=True, timeout=timeout, **kw)


def _clean_env(**extra) -> dict:
    env = {k: v for k, v in os.environ.items()
           if k not in ("PYTHONPATH", "VIRTUAL_ENV", "NUMBA_CACHE_DIR", "XDG_CACHE_HOME", "PYTHONHOME")}
    env.update(extra)
    return env


def _user_env(tmp: Path) -> dict:
    """A user's process: no writable HOME, its own temporary directory, nothing of the checkout on the path."""
    (tmp / "tmp").mkdir(exist_ok=True)
    return _clean_env(HOME=NO_HOME, TMPDIR=str(tmp / "tmp"), SDL_VIDEODRIVER="dummy")


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """The wheel of the checkout as it is (its tracked and new files), built in a copy of it."""
    top = tmp_path_factory.mktemp("wheel")
    src = top / "src"
    r = _run(["git", "-C", ROOT, "ls-files", "-co", "--exclude-standard", "-z"], 60)
    if r.returncode == 0 and r.stdout:
        for rel in filter(None, r.stdout.split("\0")):
            if (ROOT / rel).is_file():
                (src / rel).parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(ROOT / rel, src / rel)
    else:   # not a git checkout
        shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(".git", ".venv", "build", "dist", "results",
                                                                  "*.egg-info", "__pycache__", ".pytest_cache"))
    r = _run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w", top / "dist",
              src], 300, env=_clean_env())
    assert r.returncode == 0, _tail(r)
    (whl,) = (top / "dist").glob("balarm_env-*.whl")
    return whl


def _venv(where: Path, *requirements: str) -> Path:
    """A fresh venv at ``where`` with ``requirements`` installed (torch first, from constraints.txt)."""
    r = _run([sys.executable, "-m", "venv", where], 120, env=_clean_env())
    assert r.returncode == 0, _tail(r)
    py = where / "bin" / "python"
    for req in requirements:
        r = _run([py, "-m", "pip", "install", "-q", "-c", ROOT / "constraints.txt", req], 600, env=_clean_env())
        assert r.returncode == 0, _tail(r)
    return py


def _package_files(py: Path) -> dict[str, tuple[int, float]]:
    r = _run([py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], 60, env=_clean_env())
    site = Path(r.stdout.strip())
    files = {}
    for pkg in PKGS:
        for p in (site / pkg).rglob("*"):
            st = p.lstat()
            files[str(p.relative_to(site))] = (st.st_size, st.st_mtime)
    return files


def _checkout_return() -> float:
    from agents.policy import resolve_policy
    from balarm_env.evaluation import evaluate
    return evaluate(resolve_policy(str(ROOT / "agents/trained/BalArm-v0/dagger_mpc"), "BalArm-v0"),
                    "BalArm-v0", 1, 0)["per_episode"][0]["return"]


@pytest.mark.slow
def test_the_wheel_installed_bare_then_with_its_extras_works_outside_the_checkout_without_a_home(wheel, tmp_path):
    """One fresh venv, in two stages (a venv with torch costs minutes, and each stage's first command compiles
    the physics cold into the user's private temporary cache, which the second stage then reuses).

    1. The base install: ``balarm`` runs, and a command that needs an extra says which in one line.
    2. The ``[train]`` extra added to it: the shipped agents and their returns, as in the checkout; numba's
       cache in the private temporary directory; nothing written into the installed package."""
    t0 = time.perf_counter()
    py = _venv(tmp_path / "venv", str(wheel))
    balarm = py.parent / "balarm"
    env = _user_env(tmp_path)
    work = tmp_path / "elsewhere"
    work.mkdir()

    # ---- 1. the base install ----
    r = _run([py, "-c", "import importlib.util as u; print([m for m in ('yaml', 'torch', 'matplotlib', 'pygame') "
              "if u.find_spec(m)])"], 60, cwd=work, env=env)
    assert r.stdout.strip() == "[]", _tail(r)    # a base install indeed
    for args in (["--help"], ["agents"], ["evaluate", "--help"]):
        r = _run([balarm, *args], 120, cwd=work, env=env)
        assert r.returncode == 0 and r.stdout, (args, _tail(r))
    r = _run([balarm, "evaluate", "--policy", "pi-hydraulic", "--episodes", "1"], 600, cwd=work, env=env)
    assert r.returncode == 0 and "pi-hydraulic" in r.stdout, _tail(r)
    for args, extra in ((["train"], "train"), (["train", "--help"], "train"), (["tune"], "train"),
                        (["evaluate", "--policy", "BalArm-v0/dagger_mpc", "--episodes", "1"], "train"),
                        (["reproduce"], "plot"), (["video", "--out", "x.gif"], "render")):
        r = _run([balarm, *args], 300, cwd=work, env=env)
        err = r.stderr.strip()
        assert r.returncode == 2 and len(err.splitlines()) == 1, (args, _tail(r))
        assert f"needs the [{extra}] extra" in err and "pip install 'balarm_env[" in err, (args, err)
        if extra == "train":
            assert "download.pytorch.org/whl/cpu" in err, err
    assert not list(work.glob("x.gif"))

    # ---- 2. the [train] extra added (torch first, from constraints.txt) ----
    for req in ("torch", f"{wheel}[train]"):
        r = _run([py, "-m", "pip", "install", "-q", "-c", ROOT / "constraints.txt", req], 600, env=_clean_env())
        assert r.returncode == 0, _tail(r)
    t_install = time.perf_counter() - t0
    before = _package_files(py)
    assert any(f.endswith("vecnormalize.npz") for f in before) and any(f.endswith("scores.json") for f in before)

    r = _run([balarm, "--help"], 60, cwd=work, env=env)
    assert r.returncode == 0 and "balarm agents" in r.stdout, _tail(r)

    r = _run([balarm, "agents"], 120, cwd=work, env=env)
    assert r.returncode == 0 and "BalArm-v0/dagger_mpc" in r.stdout and "BalArmRandom-v0/dagger_ensemble" in r.stdout \
        and "0.558×" in r.stdout, _tail(r)

    r = _run([balarm, "evaluate", "--policy", "BalArm-v0/dagger_mpc", "--env", "BalArm-v0", "--episodes", "1",
              "--json", "out.json"], 600, cwd=work, env=env)
    assert r.returncode == 0, _tail(r)
    assert "pickles" not in r.stderr, _tail(r)   # a shipped agent: no warning
    installed = json.loads((work / "out.json").read_text())["per_episode"][0]["return"]
    assert installed == _checkout_return(), installed

    code = ("import gymnasium as gym, numpy as np, numba, balarm_env\n"
            "for i in balarm_env.ENV_IDS:\n"
            "    e = gym.make(i); e.reset(seed=0); e.step(np.zeros(e.action_space.shape, np.float32)); e.close()\n"
            "print(balarm_env.__file__); print(numba.config.CACHE_DIR)\n")
    r = _run([py, "-c", code], 600, cwd=work, env=env)
    assert r.returncode == 0, _tail(r)
    where, cache = r.stdout.split()[-2:]
    assert Path(where).is_relative_to(tmp_path / "venv"), where       # the installed package, not the checkout
    assert Path(cache).is_relative_to(tmp_path / "tmp"), cache         # the private temporary cache
    assert any(Path(cache).rglob("*.nbi")), cache
    assert _package_files(py) == before                                # nothing written into the package
    lic = list((py.parent.parent / "lib").glob("python*/site-packages/balarm_env-*.dist-info/licenses/LICENSE"))
    assert lic and "MIT License" in lic[0].read_text()
    print(f"install {t_install:.0f} s, all {time.perf_counter() - t0:.0f} s; return {installed!r}")


# ---------------- what the install relies on, in-process or in a quick child ----------------

_WHERE = "import warnings; warnings.simplefilter('always')\n{pre}\nimport numba, balarm_env, balarm_env._jit as j\n" \
         "print(repr(numba.config.CACHE_DIR)); print(j.CACHE_ENABLED)\n{post}"


def test_without_a_home_the_numba_cache_is_a_private_temporary_directory(tmp_path):
    r = _run([sys.executable, "-c", _WHERE.format(pre="", post="")], 120, cwd=tmp_path,
             env=_clean_env(HOME=NO_HOME, TMPDIR=str(tmp_path), PYTHONPATH=str(ROOT)))
    assert r.returncode == 0 and r.stderr.count("Warning") == 0, _tail(r)
    cache, enabled = r.stdout.split()
    root = tmp_path / f"balarm_env-numba-{os.getuid()}"
    assert eval(cache).startswith(str(root) + "/numba-") and enabled == "True", r.stdout
    assert stat.S_IMODE(root.stat().st_mode) == 0o700


def test_with_no_writable_directory_it_compiles_uncached_after_one_warning(tmp_path):
    pre = "import tempfile; tempfile.tempdir = '/proc/nonexistent'"
    post = ("from balarm_env._jit import njit\n"
            "@njit(cache=True)\ndef f(x):\n    return 2.0 * x\n"
            "print(f(2.0))\n")
    r = _run([sys.executable, "-c", _WHERE.format(pre=pre, post=post)], 120, cwd=tmp_path,
             env=_clean_env(HOME=NO_HOME, PYTHONPATH=str(ROOT)))
    assert r.returncode == 0, _tail(r)
    assert r.stdout.split() == ["''", "False", "4.0"], _tail(r)
    assert r.stderr.count("RuntimeWarning") == 1 and "compiling without numba's cache" in r.stderr, _tail(r)


def test_a_temporary_cache_directory_someone_else_could_write_is_not_used(tmp_path):
    from balarm_env._jit import usable_cache_dir
    shared = tmp_path / "balarm_env-numba-x"
    shared.mkdir()
    shared.chmod(0o777)
    assert not usable_cache_dir(shared / "numba-1", private=True)
    shared.chmod(0o700)
    assert usable_cache_dir(shared / "numba-1", private=True)


def test_a_corrupt_cache_index_is_rebuilt_and_an_interrupt_is_not_swallowed(tmp_path):
    (tmp_path / "tiny.py").write_text("from balarm_env._jit import njit\n\n\n@njit(cache=True)\n"
                                      "def f(x):\n    return x + 1.0\n")
    code = f"import sys; sys.path[:0] = [{str(tmp_path)!r}, {str(ROOT)!r}]\nimport tiny; print(tiny.f(1.0))"
    env = _clean_env(NUMBA_CACHE_DIR=str(tmp_path / "cache"))
    assert _run([sys.executable, "-c", code], 120, env=env).stdout.strip() == "2.0"
    (index,) = (tmp_path / "cache").rglob("tiny.f-*.nbi")
    index.write_bytes(index.read_bytes()[:10])              # a killed writer
    r = _run([sys.executable, "-c", code], 120, env=env)
    assert r.returncode == 0 and r.stdout.strip() == "2.0" and "is corrupt" in r.stderr, _tail(r)
    r = _run([sys.executable, "-c", code], 120, env=env)    # the index was rewritten: no warning now
    assert r.returncode == 0 and "is corrupt" not in r.stderr, _tail(r)

    from balarm_env._jit import _RecoveringCache

    class Interrupted:
        _name = "f"

        def load_overload(self, sig, ctx):
            raise KeyboardInterrupt
    with pytest.raises(KeyboardInterrupt):
        _RecoveringCache(Interrupted()).load_overload(None, None)


@pytest.mark.parametrize("args", [
    ["evaluate", "--policy", "passive", "--json", "/proc/nonexistent/out.json"],
    ["bench", "--json", "/proc/nonexistent/out.json"],
    ["reproduce", "--out", "/proc/nonexistent"],
    ["video", "--policy", "passive", "--out", "/proc/nonexistent/ep.gif"],
])
def test_output_paths_are_checked_before_the_work_starts(args, capsys, monkeypatch, tmp_path):
    from agents.cli import main
    monkeypatch.chdir(tmp_path)
    t0 = time.perf_counter()
    try:
        code = main(args)
    except SystemExit as e:   # argparse's error for an argument's type
        code = e.code
    assert code == 2
    assert time.perf_counter() - t0 < 10   # refused at once, not after the run
    err = capsys.readouterr().err.strip().splitlines()
    assert "cannot write" in err[-1] and "/proc/nonexistent" in err[-1], err
    assert not list(tmp_path.iterdir())


def test_a_read_only_filesystem_is_named(monkeypatch, tmp_path):
    import errno
    import tempfile

    from agents._args import writable_path
    from balarm_env import _paths

    def erofs(*a, **k):
        raise OSError(errno.EROFS, "Read-only file system")
    monkeypatch.setattr(tempfile, "mkstemp", erofs)
    import argparse
    with pytest.raises(argparse.ArgumentTypeError, match="read-only filesystem"):
        writable_path(str(tmp_path / "out.json"))
    assert _paths.output_problem(tmp_path / "sub" / "out.json") == \
        f"cannot write {tmp_path / 'sub' / 'out.json'}: {tmp_path} is on a read-only filesystem"


def test_shipped_agents_by_name_with_their_files_and_scores():
    from agents import shipped_agent, shipped_agents
    from agents.policy import resolve_policy
    names = [a.name for a in shipped_agents()]
    assert names == ["BalArm-v0/dagger_mpc", "BalArmRandom-v0/dagger_ensemble", "BalArmRough-v0/dagger_rough"]
    a = shipped_agent("dagger_mpc")
    assert a == shipped_agent("BalArm-v0/dagger_mpc") and a.env_id == "BalArm-v0"
    assert {"model.zip", "vecnormalize.npz", "vecnormalize.pkl", "config.yml", "scores.json"} <= set(a.files)
    assert a.env_kwargs == {"observe_action": True} and a.scores["episodes"] == 20
    with pytest.raises(KeyError, match="dagger_ensemble"):
        shipped_agent("nope")
    with pytest.raises(ValueError) as e:
        resolve_policy("nope", "BalArm-v0")
    assert "BalArm-v0/dagger_mpc (0.56× pi-hydraulic's RMS pitch)" in str(e.value) and "balarm agents" in str(e.value)


def test_shipped_statistics_load_without_pickles_and_match_the_pickles(capsys):
    import pickle

    import gymnasium as gym
    import numpy as np
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    import balarm_env  # noqa: F401
    from agents import shipped_agent
    from agents.policy import resolve_policy
    for name in ("BalArm-v0/dagger_mpc", "BalArmRandom-v0/dagger_ensemble", "BalArmRough-v0/dagger_rough"):
        a = shipped_agent(name)
        pol = resolve_policy(name, a.env_id)
        assert type(pol.obs_rms).__name__ == "_Stats"           # read from vecnormalize.npz
        with open(a.files["vecnormalize.pkl"], "rb") as fh:
            vn = pickle.load(fh)
        assert np.array_equal(pol.obs_rms.mean, vn.obs_rms.mean) and np.array_equal(pol.obs_rms.var, vn.obs_rms.var)
        make = lambda a=a: gym.make(a.env_id, **a.env_kwargs)    # noqa: E731
        ours, theirs = a.vecnormalize(DummyVecEnv([make])), VecNormalize.load(str(a.files["vecnormalize.pkl"]),
                                                                           DummyVecEnv([make]))
        obs = np.random.default_rng(0).normal(size=(5, len(vn.obs_rms.mean))).astype(np.float32) * 3
        assert np.array_equal(ours.normalize_obs(obs), theirs.normalize_obs(obs))
        assert np.array_equal(ours.normalize_obs(obs)[0], pol.normalize(obs[0]))
        assert not ours.training and not ours.norm_reward
    assert "pickles" not in capsys.readouterr().err


def test_a_model_from_outside_the_shipped_agents_is_refused_without_trust_and_loaded_after_one_line_with_it(
        tmp_path, capsys, monkeypatch):
    """The contract of docs/security.md: a command without --trust (trust=False) refuses it in one line; with
    --trust (or from Python, trust=None) it loads after one warning line, once per process."""
    from agents import policy, shipped_agent
    from agents.policy import UntrustedFileError, load_policy
    monkeypatch.setattr(policy, "_warned", set())
    a = shipped_agent("BalArm-v0/dagger_mpc")
    for f in ("model.zip", "vecnormalize.pkl"):
        shutil.copy(a.files[f], tmp_path / f)
    with pytest.raises(UntrustedFileError) as e:
        load_policy(tmp_path, trust=False)
    assert "\n" not in str(e.value) and "pass --trust" in str(e.value), e.value
    for trust in (True, None, True):
        pol = load_policy(tmp_path, trust=trust)
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pickles can run any code" in err[0] and "load only files you trust" in err[0], err
    assert type(pol.obs_rms).__name__ == "RunningMeanStd"


def test_the_cli_does_not_import_the_extras_for_help():
    # (not yaml: numba imports it where it is installed, for its own config file)
    code = ("import sys, agents.cli as c; c.main(['--help']); "
            "print(sorted(m for m in ('torch', 'matplotlib', 'pygame', 'stable_baselines3') if m in sys.modules))")
    r = _run([sys.executable, "-c", code], 120, cwd=ROOT, env=_clean_env(PYTHONPATH=str(ROOT)))
    assert r.returncode == 0 and r.stdout.strip().splitlines()[-1] == "[]", _tail(r)
    from agents.cli import ALGOS
    from agents.experiment import ALGOS as EXPERIMENT_ALGOS
    assert ALGOS == EXPERIMENT_ALGOS


def test_an_mp4_without_imageio_ffmpeg_is_refused_in_one_line_naming_the_extra(monkeypatch, tmp_path):
    import importlib.util

    from balarm_env.video import check_video_path
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "imageio_ffmpeg" else real(name, *a))
    with pytest.raises(ValueError) as e:
        check_video_path(tmp_path / "ep.mp4")
    assert "\n" not in str(e.value) and "imageio-ffmpeg" in str(e.value) and "balarm_env[render]" in str(e.value)
    assert check_video_path(tmp_path / "ep.gif") == tmp_path / "ep.gif"


def test_shipping_writes_the_statistics_without_pickles_too(tmp_path, monkeypatch):
    import agents.ship
    from agents import shipped_agent
    from agents.policy import load_policy
    a = shipped_agent("BalArm-v0/dagger_mpc")
    run = tmp_path / "run"
    run.mkdir()
    for f in ("model.zip", "vecnormalize.pkl", "config.yml"):
        shutil.copy(a.files[f], run / f)
    monkeypatch.setattr(agents.ship, "TRAINED", tmp_path / "trained")
    dest = agents.ship.ship(run, "copy", final=True)
    assert (dest / "vecnormalize.npz").exists()
    assert [x.name for x in agents.ship.shipped_agents()] == ["BalArm-v0/copy"]
    ours, shipped = load_policy(dest), load_policy(a.path)
    assert type(ours.obs_rms).__name__ == "_Stats"
    assert (ours.obs_rms.mean == shipped.obs_rms.mean).all() and (ours.obs_rms.var == shipped.obs_rms.var).all()
