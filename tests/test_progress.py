"""No silent minute: the one line before a cold compile (and none when numba's cache is warm), and the progress
bars of the long commands (drawn on a terminal only, and never with ``--no-progress``)."""
from __future__ import annotations

import io
import os
import subprocess

import pytest

from agents import progress
from conftest import PY, ROOT


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_a_bar_is_drawn_on_a_terminal_only_and_not_with_no_progress():
    tty, pipe = _Tty(), io.StringIO()
    assert progress.shown(True, tty) and not progress.shown(False, tty) and not progress.shown(True, pipe)
    hidden = progress.bar(3, "x", "episode", True, stream=pipe)
    hidden.update()
    hidden.close()
    assert pipe.getvalue() == ""                              # nothing in a file or a pipe
    off = progress.bar(3, "x", "episode", False, stream=tty)
    off.update()
    off.close()
    assert tty.getvalue() == ""                               # --no-progress: nothing on the terminal either
    drawn = progress.bar(3, "evaluating", "episode", True, stream=tty)
    for _ in range(3):
        drawn.update()
    drawn.close()
    assert "evaluating" in tty.getvalue() and "/3 " in tty.getvalue()   # (tqdm redraws at most every 0.1 s)


def test_a_closed_or_odd_stream_draws_nothing():
    closed = io.StringIO()
    closed.close()
    assert not progress.shown(True, closed) and not progress.shown(True, object())   # type: ignore[arg-type]


@pytest.mark.parametrize("cmd", ["evaluate", "benchmark", "robustness", "reproduce", "distill"])
def test_every_long_command_takes_no_progress(cmd, capsys):
    from agents.cli import main
    with pytest.raises(SystemExit) as e:
        main([cmd, "--help"])
    out = capsys.readouterr().out
    assert e.value.code == 0 and "--no-progress" in out, out[-500:]


def test_evaluate_reports_each_episode_to_its_bar(monkeypatch, capsys):
    """``balarm evaluate`` updates its bar once per episode and closes it (the harness's ``on_episode``)."""
    from agents import cli
    seen: list[str] = []

    class Bar:
        def update(self, n: int = 1) -> None:
            seen.append("update")

        def close(self) -> None:
            seen.append("close")
    made: list[tuple] = []
    monkeypatch.setattr(cli, "bar", lambda *a, **k: made.append(a) or Bar())
    monkeypatch.setattr(cli, "say_if_compiling", lambda cmd, rest: None)
    assert cli.main(["evaluate", "--policy", "passive", "--env", "BalArm-v1", "--episodes", "2",
                     "--env-kwargs", '{"max_episode_steps": 5}']) == 0
    assert seen == ["update", "update", "close"] and made[0][0] == 2 and made[0][3] is True
    assert cli.main(["evaluate", "--policy", "passive", "--env", "BalArm-v1", "--episodes", "1", "--no-progress",
                     "--env-kwargs", '{"max_episode_steps": 5}']) == 0
    assert made[1][3] is False
    capsys.readouterr()


def test_reproduce_steps_and_the_no_progress_option_are_the_wrappers():
    from agents.cli import reproduce_steps
    assert reproduce_steps([]) == 3 and reproduce_steps(["--sensitivity"]) == 4


def test_the_compile_line_is_printed_once_before_the_first_env(monkeypatch, capsys):
    from agents import cli, warmup
    order: list[str] = []
    monkeypatch.setattr(warmup, "compile_notice", lambda mpc=False: order.append(f"notice mpc={mpc}") or "LINE")
    monkeypatch.setitem(cli.COMMANDS, "evaluate", lambda argv: order.append("command") or 0)
    assert cli.main(["evaluate", "--policy", "mpc-oracle"]) == 0
    assert order == ["notice mpc=True", "command"] and capsys.readouterr().err == "LINE\n"
    order.clear()
    assert cli.main(["evaluate", "--policy=passive"]) == 0 and order == ["notice mpc=False", "command"]
    order.clear()
    monkeypatch.setitem(cli.COMMANDS, "agents", lambda argv: order.append("command") or 0)
    assert cli.main(["agents"]) == 0 and order == ["command"]          # no env built: nothing to say
    order.clear()
    assert cli.main(["evaluate", "--help"]) == 0 and order == ["command"]   # help builds no env


def _notice(cache: str) -> str:
    """compile_notice() in a fresh interpreter with ``NUMBA_CACHE_DIR=cache`` (a fresh interpreter: numba's cache
    directory is chosen once, at balarm_env's import)."""
    code = "from agents.warmup import compile_notice; print(repr(compile_notice()), repr(compile_notice(mpc=True)))"
    r = subprocess.run([PY, "-c", code], cwd=ROOT, env=dict(os.environ, NUMBA_CACHE_DIR=cache), capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    return r.stdout.strip()


def test_the_compile_line_says_so_on_a_cold_cache_only(tmp_path, cache_copy):
    cold = _notice(str(tmp_path / "empty"))
    assert "compiling the physics kernel" in cold and "about a minute" in cold and "MPC solver" in cold, cold
    warm = _notice(str(cache_copy))      # the run's compiled cache, without the warm-up's marker: its entries
    assert warm == "None None", warm


def test_the_warm_up_marker_alone_keeps_it_quiet(tmp_path):
    from agents.warmup import marker_name
    cache = tmp_path / "marked"
    cache.mkdir()
    (cache / marker_name()).write_text("warmed\n")
    assert _notice(str(cache)) == "None None"
