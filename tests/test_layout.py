"""One home for every fact, and layers that only look down (docs/layout.md).

- The observation encoder (compiled) and its decoder (``observation.decode``, which every controller uses)
  agree with the env's own ``info`` and state, on every id.
- The env's keyword defaults, its docs and the docs' observation table come from one place each.
- ``balarm_env`` imports nothing from ``baselines`` or ``agents``; ``baselines`` nothing from ``agents``.
"""
from __future__ import annotations

import ast
import dataclasses
import re
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import balarm_env
from balarm_env.envs import EnvConfig
from balarm_env.envs.balarm import BalArmEnv
from balarm_env.envs.observation import NOBS, OBS_FIELDS, OBS_INDEX, OBS_SCALES, PREVIEW_TIMES, decode, markdown_table
from balarm_env.physics import kernel as K
from conftest import ROOT

# observation field -> the info key that carries the same physical value
_INFO_OF = {"bounce_dev": "bounce", "pitch": "pitch", "error_torque": "t_arms", "arm_force": "arm_force",
            "fluid_mass": "fluid_mass", "valve_opening": "valve_opening", "q3": "q3", "q3_rate": "q3_rate"}


def _close(decoded, true, scale):
    # float32 observations: relative rounding ~6e-8 of the scaled value
    return abs(decoded - true) <= 1e-6 * max(abs(true), scale)


@pytest.mark.parametrize("env_id", balarm_env.V1_IDS)
def test_observation_decodes_back_to_the_physical_values(env_id):
    # (Rough's sensors are noisy: its ideal plant, whose observation the same decoder reads)
    env = gym.make(env_id, **({"condition_scale": 0.0} if env_id.startswith("BalArmRough") else {}))
    u = env.unwrapped
    rng = np.random.default_rng(0)
    checked = 0
    for seed in range(3):
        obs, info = env.reset(seed=seed)
        hold = u._engine.act[0].copy()
        for step in range(150):
            r = decode(obs, u.config.params.fluid_max)
            x = u._engine.X[0]
            t = info["time"]
            q, qd, _ = u.task.plan.evaluate(t)
            truth = {key: info[ik] for key, ik in _INFO_OF.items()}
            truth.update(bounce_rate=x[K.X_YD], pitch_rate=x[K.X_THD], q1=q[0], q2=q[1], q1_rate=qd[0],
                         q2_rate=qd[1])
            assert set(truth) | {f.name for f in OBS_FIELDS if "_plan_" in f.name} == set(OBS_INDEX)
            for name, value in truth.items():
                scale = OBS_SCALES[OBS_INDEX[name]] * (u.config.params.fluid_max if name == "fluid_mass" else 1)
                assert _close(getattr(r, name)[0], value, scale), (env_id, step, name, getattr(r, name)[0], value)
            for k, h in enumerate(PREVIEW_TIMES):
                qp = u.task.plan.evaluate(t + h)[0]
                assert _close(r.preview_q1[0, k], qp[0], 0.5) and _close(r.preview_q2[0, k], qp[1], 0.5)
            checked += 1
            a = np.clip(hold[:env.action_space.shape[0]] + 0.05 * rng.standard_normal(env.action_space.shape), -1, 1)
            obs, _, te, tr, info = env.step(a.astype(np.float32))
            if te or tr:
                break
    assert checked > 300


def test_decoder_rejects_a_wrong_shape():
    with pytest.raises(ValueError, match=f"shape \\({NOBS},\\)"):
        decode(np.zeros(NOBS + 1), 6.0)


def _arguments_table(doc: str) -> dict[str, str]:
    section = doc[doc.index("## Arguments"):doc.index("## Version History")]
    rows = {}
    for line in section.splitlines():
        m = re.match(r"\s*\| `(\w+)` \| [^|]+ \| ([^|]+) \|", line)
        if m:
            rows[m.group(1)] = m.group(2).strip().strip("`")
    return rows


def test_env_keyword_defaults_live_in_env_config_and_the_docs_show_them():
    rows = _arguments_table(BalArmEnv.__doc__)
    fields = {f.name: f for f in dataclasses.fields(EnvConfig)}
    assert set(rows) == set(fields) | {"render_mode"}
    cfg = EnvConfig()
    for name in fields:
        default = getattr(cfg, name)
        if default is None or isinstance(default, bool):
            assert rows[name] == str(default), name
        elif isinstance(default, int):
            assert int(rows[name]) == default, name
        elif isinstance(default, float):
            assert float(rows[name]) == default, name
        elif isinstance(default, str):
            assert rows[name].strip('"') == default, name
        else:
            assert rows[name] == f"{type(default).__name__}()", name
    # the env takes exactly these keywords (plus render_mode) and names them when given another
    with pytest.raises(TypeError, match=r"valid keywords.*pitch_weight"):
        gym.make("BalArm-v0", pitch_wieght=2.0)
    assert gym.make("BalArm-v0", pitch_weight=2.0).unwrapped.config.pitch_weight == 2.0


def test_observation_table_is_generated_and_the_docs_show_it():
    table = markdown_table()
    assert table in BalArmEnv.__doc__.replace("\n    ", "\n")
    # docs/envs.md includes the generated copy (docs/_ext/balarm_docs.py writes markdown_table() there)
    assert "```{include} _generated/observation_table.md" in (ROOT / "docs" / "envs.md").read_text()
    import balarm_docs  # docs/_ext (tests/conftest.py puts it on the path)
    assert balarm_docs.files()["observation_table.md"] == table + "\n"
    assert len(OBS_FIELDS) == NOBS == gym.make("BalArm-v0").observation_space.shape[0]


# ---------------- layers ----------------

def _imported_top_packages(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return names


@pytest.mark.parametrize("package, forbidden", [("balarm_env", {"baselines", "agents"}), ("baselines", {"agents"})])
def test_no_module_imports_a_layer_above(package, forbidden):
    offenders = {str(f.relative_to(ROOT)): sorted(_imported_top_packages(f) & forbidden)
                 for f in sorted((ROOT / package).rglob("*.py"))}
    assert not {k: v for k, v in offenders.items() if v}


_HIDDEN = """
import importlib.abc, pkgutil, sys

class Hide(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("baselines", "agents"):
            raise ImportError(f"{name} is hidden: balarm_env must not need it")
        return None

sys.meta_path.insert(0, Hide())
import numpy as np, gymnasium as gym, balarm_env
skip = {"balarm_env.integrations.ray"}   # needs ray, an optional extra, and nothing above
for m in pkgutil.walk_packages(balarm_env.__path__, "balarm_env."):
    if m.name not in skip:
        __import__(m.name)
from balarm_env.evaluation import evaluate

class Zero:
    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        return np.zeros(2, np.float32), None

res = evaluate(Zero(), "BalArm-v0", 1, 0)
v = gym.make_vec("BalArmRandom-v0", num_envs=2, vectorization_mode="vector_entry_point")
v.reset(seed=0)
v.step(np.zeros((2, 2), np.float32))
print("ok", res["per_episode"][0]["return"] < 0)
"""


def test_balarm_env_works_with_baselines_and_agents_hidden():
    r = subprocess.run([sys.executable, "-c", _HIDDEN], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert r.returncode == 0 and r.stdout.strip().endswith("ok True"), (r.stdout[-2000:], r.stderr[-3000:])


@pytest.mark.parametrize("name", ["distill", "ensemble", "diagnose"])
def test_an_imitation_command_starts_as_its_balarm_subcommand_or_its_module(name, capsys, monkeypatch):
    """``balarm NAME`` runs ``agents/imitation/NAME.py`` (also ``python -m agents.imitation.NAME``); the
    ``agents/NAME.py`` shims that re-exported it under a third name are gone."""
    import importlib
    import importlib.util

    from agents.cli import COMMANDS, main
    assert not (ROOT / "agents" / f"{name}.py").exists() and importlib.util.find_spec(f"agents.{name}") is None
    assert 'if __name__ == "__main__":' in (ROOT / "agents" / "imitation" / f"{name}.py").read_text()
    with pytest.raises(SystemExit) as e:
        main([name, "--help"])
    assert e.value.code == 0 and capsys.readouterr().out.startswith(f"usage: balarm {name} ")
    module = importlib.import_module(f"agents.imitation.{name}")
    seen: list[list[str]] = []
    monkeypatch.setattr(module, "main", lambda argv: seen.append(argv) or 0)
    assert name in COMMANDS and main([name, "RUN", "--x"]) == 0 and seen == [["RUN", "--x"]]
