"""The real conditions' one table (``balarm_env.envs.condition_specs.CONDITION_SPECS``) and what is read from it.

- ``EnvConfig`` and ``Levels`` declare one field per entry, in the table's order, with its annotation and off value
  (the declarations stay in the classes so that type checkers and editors see them; this keeps them the table's);
  ``RoughLevels``' fields are the table's Rough numbers.
- Each range is refused just outside and accepted at its edges through ``gym.make`` (tests/test_bounds.py checks
  the messages and the fuzz; its helpers are reused here).
- The engine writes each entry's level into the slot the entry names (``rows.R_*`` or ``kernel.D_*``).
- The Arguments rows, the Rough table (and ``RoughLevels.draw``), the robustness sweep's tables, the bench's
  "every condition on" and the MPC's data sheet each name every condition the table marks for them.
"""
from __future__ import annotations

import dataclasses
import re

import gymnasium as gym
import numpy as np
import pytest
from test_bounds import _above, _below, _message_names_all

import balarm_env  # noqa: F401  (registers the ids)
from balarm_env.envs import EnvConfig, Levels, RoughLevels, rows
from balarm_env.envs.balarm import BalArmEnv, BalArmRoughEnv
from balarm_env.envs.condition_specs import (
    CONDITION_KEYWORDS,
    CONDITION_RANGES,
    CONDITION_SPECS,
    MPC_DATA_SHEET,
    ROAD_CLASSES,
    ROUGH_NUMBERS,
    ROUGH_V1,
    SPECS,
    arguments_rows,
)
from balarm_env.envs.conditions import rough_table
from balarm_env.envs.core import BatchEngine
from balarm_env.envs.tasks import paper_task
from balarm_env.physics import kernel as K
from conftest import ROOT

RANGED = [s for s in CONDITION_SPECS if s.range is not None]


def _declared(cls) -> list[tuple[str, str, object]]:
    out = []
    for f in dataclasses.fields(cls):
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        out.append((f.name, f.type if isinstance(f.type, str) else f.type.__name__, default))
    return out


def _lines(decl: list[tuple[str, str, object]]) -> str:
    return "\n".join(f"    {n}: {t} = {d!r}" for n, t, d in decl)


# ---------------- the declarations are the table's ----------------

def test_levels_declares_every_condition_in_the_tables_order_type_and_default():
    want = [(s.name, s.levels_annotation, s.levels_off) for s in CONDITION_SPECS]
    got = _declared(Levels)
    assert got == want, f"Levels' fields must read (condition_specs.CONDITION_SPECS):\n{_lines(want)}"
    assert tuple(f.name for f in dataclasses.fields(Levels)) == CONDITION_KEYWORDS


def test_env_config_declares_every_condition_in_the_tables_order_type_and_default():
    want = [(s.name, s.annotation, s.off) for s in CONDITION_SPECS]
    fields = _declared(EnvConfig)
    names = [n for n, _, _ in fields]
    assert set(CONDITION_KEYWORDS) <= set(names), sorted(set(CONDITION_KEYWORDS) - set(names))
    start = names.index(CONDITION_KEYWORDS[0])
    got = fields[start:start + len(want)]
    assert got == want, f"EnvConfig's condition fields must read, one block (condition_specs):\n{_lines(want)}"
    cfg = EnvConfig()
    assert all(getattr(cfg, s.name) == s.off for s in CONDITION_SPECS)
    assert cfg.levels == Levels()


def test_rough_levels_fields_are_the_tables_numbers():
    got = _declared(RoughLevels)
    assert got[0][0] == "scale"
    assert [(n, d) for n, _, d in got[1:]] == list(ROUGH_NUMBERS.items())
    assert set(ROUGH_V1) <= set(ROUGH_NUMBERS)


def test_the_table_is_consistent():
    assert len(SPECS) == len(CONDITION_SPECS)   # (no keyword twice)
    assert list(CONDITION_RANGES) == [s.name for s in RANGED]
    slots = [s.slot for s in CONDITION_SPECS]
    assert len(set(slots)) == len(slots), slots
    for s in CONDITION_SPECS:
        assert s.slot.startswith(("R_", "D_")), s.name
        EnvConfig(**s.example)   # (each example is a valid setting)
        if s.range is not None:
            assert s.unit == s.range.unit and s.range.low <= s.off <= s.range.high, s.name


# ---------------- the ranges, through gym.make ----------------

def _context(spec, value) -> dict:
    """The keywords a level needs beside it (its example's), none at the off value (the condition off)."""
    if value == spec.off:
        return {}
    return {k: v for k, v in spec.example.items() if k != spec.name}


def _outside(spec) -> tuple:
    r = spec.range
    return (r.high + 1, r.low - 1) if spec.annotation == "int" else (_above(r.high), _below(r.low))


@pytest.mark.parametrize("spec", RANGED, ids=lambda s: s.name)
def test_each_range_is_accepted_at_its_edges_and_refused_just_outside_through_gym_make(spec):
    r = spec.range
    for edge in (r.low, r.high):
        edge = int(edge) if spec.annotation == "int" else edge
        env = gym.make("BalArm-v1", **{**_context(spec, edge), spec.name: edge})
        assert getattr(env.unwrapped.config, spec.name) == edge, (spec.name, edge)
        env.close()
    for value in _outside(spec):
        with pytest.raises(ValueError) as err:
            gym.make("BalArm-v1", **{**_context(spec, value), spec.name: value})
        _message_names_all(str(err.value), spec.name, value)


def test_the_road_class_takes_each_iso_class_and_none_else():
    spec = SPECS["road_class"]
    for c in ROAD_CLASSES:
        assert gym.make("BalArm-v1", **{**spec.example, "road_class": c}).unwrapped.config.road_class == c
    with pytest.raises(ValueError, match="road_class must be None or an ISO 8608 class"):
        gym.make("BalArm-v1", **{**spec.example, "road_class": "Z"})


# ---------------- the engine holds each level where the table says ----------------

def _slot(engine: BatchEngine, spec, width: int) -> np.ndarray:
    if spec.slot.startswith("R_"):
        i = getattr(rows, spec.slot)
        return engine.B[0, i:i + width]
    i = getattr(K, spec.slot)
    return engine.D[0, i:i + width]


@pytest.mark.parametrize("spec", CONDITION_SPECS, ids=lambda s: s.name)
def test_the_engine_writes_each_level_into_its_declared_slot(spec):
    for cfg in (EnvConfig(**spec.example), EnvConfig()):
        level = getattr(cfg.levels, spec.name)
        want = np.atleast_1d(np.asarray(level if spec.slot_value is None else spec.slot_value(level), float))
        engine = BatchEngine(1, cfg)
        engine.reset_row(0, paper_task(cfg.params, {}), seed=1)
        np.testing.assert_array_equal(_slot(engine, spec, len(want)), want, err_msg=f"{spec.name} at {level!r}")


def test_each_example_turns_its_condition_on():
    for s in CONDITION_SPECS:
        assert getattr(EnvConfig(**s.example).levels, s.name) != s.levels_off, s.name


# ---------------- what is generated names every condition the table marks ----------------

def _argument_rows(doc: str) -> dict[str, tuple[str, str, str]]:
    section = doc[doc.index("## Arguments"):doc.index("## Version History")]
    out = {}
    for line in section.splitlines():
        m = re.match(r"\s*\| `(\w+)` \| ([^|]+) \| ([^|]+) \| (.+) \|\s*$", line)
        if m:
            out[m.group(1)] = (m.group(2).strip(), m.group(3).strip(), m.group(4).strip())
    return out


def test_the_arguments_table_has_every_conditions_row_in_the_tables_order():
    table = _argument_rows(BalArmEnv.__doc__)
    for s in CONDITION_SPECS:
        assert table[s.name] == (s.type_text, repr(s.off), s.arguments_text), s.name
        if s.range is not None:
            assert f"range {s.range.text()}" in table[s.name][2], s.name
    names = list(table)
    assert [n for n in names if n in SPECS] == list(CONDITION_KEYWORDS)
    assert "<condition arguments>" not in BalArmEnv.__doc__
    assert arguments_rows() in re.sub(r"(?m)^    ", "", BalArmEnv.__doc__)


def test_the_rough_table_names_every_condition_rough_draws_and_the_draws_match_the_table():
    table = rough_table()
    assert table in re.sub(r"(?m)^    ", "", BalArmRoughEnv.__doc__)
    drawn = {s.name for s in CONDITION_SPECS if s.rough is not None}
    for name in drawn:
        assert f"`{name}`" in table, name
    for s in CONDITION_SPECS:
        if s.rough is None:
            assert f"`{s.name}`" not in table, s.name
    # RoughLevels.draw turns on exactly the conditions marked (v1: with ROUGH_V1's numbers), each inside its range
    for rough, marked in ((RoughLevels(), {s.name for s in CONDITION_SPECS if s.rough and not s.rough.v1}),
                          (RoughLevels(**ROUGH_V1), drawn)):
        rng = np.random.default_rng(0)
        on = set()
        for _ in range(200):
            lv = rough.draw(rng)
            on |= {s.name for s in CONDITION_SPECS if getattr(lv, s.name) != s.levels_off}
        assert on == marked, (sorted(on ^ marked))
    # a fixed level of any condition is refused by BalArmRough (it draws them, or keeps them off)
    for s in CONDITION_SPECS:
        with pytest.raises(ValueError, match="BalArmRough draws"):
            gym.make("BalArmRough-v1", **{s.name: s.example[s.name]})


def test_the_robustness_tables_name_every_swept_condition():
    from agents import robustness as rb
    swept = [s.name for s in CONDITION_SPECS if s.sweep is not None]
    for table in (rb.LEVELS, rb.TITLES, rb.X_LABELS, rb.SHORT, rb.UNITS, rb.rough_top()):
        assert list(table) == swept
    for c in swept:
        assert rb.is_zero(rb.LEVELS[c][0])
        kw = rb.level_kwargs(c, rb.LEVELS[c][-1])
        assert c in kw and getattr(EnvConfig(**kw).levels, c) != SPECS[c].levels_off, c


def test_the_bench_turns_on_every_condition_the_table_gives_a_bench_level():
    from balarm_env.bench import ALL_CONDITIONS
    marked = {s.name: s.bench for s in CONDITION_SPECS if s.bench is not None}
    assert ALL_CONDITIONS == marked
    lv = EnvConfig(**ALL_CONDITIONS).levels
    assert all(getattr(lv, c) != SPECS[c].levels_off for c in marked)


def test_the_mpc_data_sheet_is_the_tables_and_its_docs_name_it():
    import baselines.mpc as mpc_package
    from baselines import make_controller
    from baselines.mpc.controllers import MPC
    assert MPC_DATA_SHEET == tuple(s.name for s in CONDITION_SPECS if s.mpc_knows)
    baselines_page = (ROOT / "docs" / "baselines.md").read_text()
    for name in MPC_DATA_SHEET:
        assert f"``{name}``" in MPC.__doc__ and f"``{name}``" in mpc_package.__doc__, name
        assert f"`{name}`" in baselines_page, name
    assert "<data sheet>" not in MPC.__doc__ + mpc_package.__doc__
    every = {}
    for s in CONDITION_SPECS:
        every.update(s.example)
    every["ground_offset_rear"] = every["ground_offset_front"]   # (level: no tilt)
    env = gym.make("BalArm-v1", **every)
    c = make_controller("mpc", "BalArm-v1")
    c.bind(env)
    env.reset(seed=0)
    sheet, truth = c.data_sheet(), env.unwrapped.levels
    for s in CONDITION_SPECS:
        assert getattr(truth, s.name) != s.levels_off, s.name
        assert getattr(sheet, s.name) == (getattr(truth, s.name) if s.mpc_knows else s.levels_off), s.name
    env.close()


def test_the_docs_api_page_has_a_unit_for_every_keyword():
    import balarm_docs
    units = balarm_docs.env_units()
    assert {f.name for f in dataclasses.fields(EnvConfig)} <= set(units)
    assert all(units[s.name] == s.unit for s in CONDITION_SPECS)
