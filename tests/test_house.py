"""The house rules (docs/layout.md): one job per module, one command for every job, errors raised by helpers
and turned into exit codes only by a command's ``main``."""
from __future__ import annotations

import ast

import pytest

from conftest import ROOT

PACKAGES = ("balarm_env", "baselines", "agents")
MAX_LINES = 600
# the one exception: the compiled kernel does one job (the model's equations, integrated), and says so at its top
EXEMPT = {"balarm_env/physics/kernel.py"}


def _modules():
    for pkg in PACKAGES:
        yield from sorted((ROOT / pkg).rglob("*.py"))


def test_no_module_is_over_600_lines():
    long = {str(p.relative_to(ROOT)): n for p in _modules()
            if (n := len(p.read_text().splitlines())) > MAX_LINES and str(p.relative_to(ROOT)) not in EXEMPT}
    assert not long, f"modules over {MAX_LINES} lines (split them by job): {long}"
    for path in EXEMPT:
        head = (ROOT / path).read_text()[:2000].lower()
        assert "one job" in head, f"{path} is exempt from the size rule and must say at its top why (one job)"


def test_only_a_commands_main_raises_systemexit():
    """Helpers raise ValueError/TypeError with the message; only ``main`` (or the ``__main__`` guard) exits."""
    offenders = []
    for p in _modules():
        tree = ast.parse(p.read_text())
        parents = {}
        for node in ast.walk(tree):
            for child in ast.iter_child_nodes(node):
                parents[child] = node
        for node in ast.walk(tree):
            if isinstance(node, ast.Raise) and node.exc is not None:
                exc = node.exc.func if isinstance(node.exc, ast.Call) else node.exc
                if isinstance(exc, ast.Name) and exc.id == "SystemExit":
                    fn = node
                    while fn in parents and not isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
                        fn = parents[fn]
                    where = fn.name if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)) else "<module>"
                    if where not in ("main", "<module>"):
                        offenders.append(f"{p.relative_to(ROOT)}:{node.lineno} in {where}()")
    assert not offenders, offenders


JOBS = ("evaluate", "agents", "reproduce", "tune-baselines", "video", "bench", "mpc-bench", "train", "tune", "distill",
        "ensemble", "diagnose", "ship", "benchmark", "compare-figure", "robustness")


@pytest.mark.parametrize("cmd", JOBS)
def test_every_job_is_a_balarm_subcommand_with_help(cmd, capsys):
    from agents.cli import COMMANDS, main
    assert cmd in COMMANDS
    with pytest.raises(SystemExit) as e:
        main([cmd, "--help"])
    out = capsys.readouterr().out
    assert e.value.code == 0 and "usage:" in out, out
    assert f"balarm {cmd}" in out.splitlines()[0] or cmd in ("mpc-bench",), out.splitlines()[0]
    assert cmd in main.__globals__["__doc__"]          # `balarm --help` lists it
