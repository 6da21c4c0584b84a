"""Pages and tables of the documentation generated from the code, at build time.

``make docs`` (and ``tests/test_docs.py``) run Sphinx, which calls :func:`generate` when the builder starts.
It writes into ``docs/_generated/`` (ignored by git):

- ``envs/<id>.md``: one page per registered environment, from the env class's docstring (written in
  Gymnasium's layout: Description, Action Space, Observation Space, Rewards, Starting State, Episode End,
  Info, Arguments, Version History), with a header table of the spaces read off a made env, and the
  Arguments table rebuilt from :class:`balarm_env.envs.EnvConfig` (names, types and defaults from the
  dataclass, descriptions from the docstring's table);
- ``observation_table.md``: ``balarm_env.envs.observation.markdown_table()``, the one observation table;
- ``env_config_table.md``: the Arguments table of every id;
- ``params_table.md``: every field of :class:`balarm_env.physics.Params` with its default, unit and source.

A field without a description (a new ``EnvConfig`` or ``Params`` field) stops the build with an error
naming it, so a table can never silently fall behind the code. ``python docs/_ext/balarm_docs.py`` writes
the same files without Sphinx.
"""
from __future__ import annotations

import dataclasses
import inspect
import re
import sys
import textwrap
from pathlib import Path

DOCS = Path(__file__).resolve().parents[1]
ROOT = DOCS.parent
OUT = DOCS / "_generated"

# Params field -> (symbol, unit, source). "paper" = the paper's Table 1; "assumed" = a value the paper
# leaves open, chosen by this project (see the model page, "Parameters").
PARAM_DOCS: dict[str, tuple[str, str, str]] = {
    "gravity": ("g", "m/s²", "standard"),
    "base_mass": ("M_b", "kg", "paper (dry base)"),
    "base_length": ("base plate length", "m", "assumed"),
    "base_height": ("base plate height", "m", "assumed"),
    "link1_mass": ("m_1, main link 1 (long reach arm)", "kg", "paper"),
    "link1_length": ("L_1", "m", "paper"),
    "link1_com": ("link 1's COM from its pivot", "m", "paper (uniform bar)"),
    "link2_mass": ("m_2, main link 2 (short reach arm, SRM)", "kg", "paper"),
    "link2_length": ("L_2", "m", "paper"),
    "link2_com": ("link 2's COM from its pivot", "m", "paper (uniform bar)"),
    "payload_mass": ("payload, a point mass at link 2's tip", "kg", "paper"),
    "comp_mass": ("m_3, compensating link", "kg", "paper"),
    "comp_length": ("L_3", "m", "paper"),
    "comp_com": ("compensating link's COM from its pivot", "m", "paper (uniform bar)"),
    "tip_dry_mass": ("bellows' dry mass", "kg", "assumed"),
    "link_width": ("w, every link's width (for its inertia)", "m", "paper"),
    "main_pivot_radius": ("r_0, main pivot's distance from the base COM", "m", "assumed"),
    "main_pivot_angle": ("φ_0, main pivot's direction in the base frame", "rad (70°)", "paper"),
    "comp_pivot_radius": ("r_s1, compensating pivot's distance from the base COM", "m", "assumed"),
    "comp_pivot_angle": ("β_1, compensating pivot's direction and link's zero", "rad (110°)", "paper"),
    "spring_k1": ("k_1, spring at x = +h_1 (main-arm side)", "N/m", "assumed (reproduces the paper's static bounce)"),
    "spring_k2": ("k_2, spring at x = −h_2", "N/m", "assumed (as k_1)"),
    "damper_c1": ("c_1", "N·s/m", "assumed"),
    "damper_c2": ("c_2", "N·s/m", "assumed"),
    "spring_h1": ("h_1", "m", "paper"),
    "spring_h2": ("h_2", "m", "paper"),
    "tau_max": ("τ_max, compensating joint's torque limit", "N·m", "this project"),
    "q3_min": ("compensating joint's lower travel limit", "rad (−70°)", "this project"),
    "q3_max": ("compensating joint's upper travel limit", "rad (+80°)", "this project"),
    "stop_stiffness": ("end stops' stiffness", "N·m/rad", "this project"),
    "stop_damping": ("end stops' damping", "N·m·s/rad", "this project"),
    "fluid_inventory": ("fluid in sump + bellows", "kg", "this project (5 kg tip of the paper + 1 kg sump)"),
    "bellows_capacity": ("bellows' capacity", "kg", "this project"),
    "max_flow": ("ṁ_max, pumps' mass flow at full opening", "kg/s",
                 "this project (the paper moves about 1.3 kg in 3 s)"),
    "valve_tau": ("τ_v, valve opening's first-order lag (0: the paper's instantaneous valves)", "s", "this project"),
    "valve_mode": ("`proportional` or `bang_bang`", "–", "this project"),
    "bang_bang_threshold": ("bang-bang mode's threshold on the command", "–", "this project"),
}


def _num(v) -> str:
    if v is None:
        return "None"
    if isinstance(v, str):
        return f'`"{v}"`'
    if isinstance(v, bool):
        return str(v)
    if isinstance(v, float) and v != 0 and (abs(v) < 1e-3 or abs(v) >= 1e4):
        return f"{v:g}"
    return f"{v:.10g}"


def params_table() -> str:
    from balarm_env.physics import Params

    p = Params()
    fields = [f.name for f in dataclasses.fields(Params)]
    missing = sorted(set(fields) - set(PARAM_DOCS))
    extra = sorted(set(PARAM_DOCS) - set(fields))
    if missing or extra:
        raise RuntimeError(f"docs/_ext/balarm_docs.py PARAM_DOCS is out of date: undocumented Params fields "
                           f"{missing}, documented fields that no longer exist {extra}")
    rows = ["| field | default | unit | what | source |", "|---|---|---|---|---|"]
    for name in fields:
        what, unit, source = PARAM_DOCS[name]
        v = getattr(p, name)
        if unit.startswith("rad (") and isinstance(v, float):
            shown = f"{v:.6f}"
        else:
            shown = _num(v)
        rows.append(f"| `{name}` | {shown} | {unit} | {what} | {source} |")
    derived = [("base_inertia", "I_b = M_b (l² + h²)/12", "kg·m²"), ("link1_inertia", "m_1 (L_1² + w²)/12", "kg·m²"),
               ("link2_inertia", "m_2 (L_2² + w²)/12", "kg·m²"), ("comp_inertia", "m_3 (L_3² + w²)/12", "kg·m²"),
               ("pitch_stiffness", "k_1 h_1² + k_2 h_2²", "N·m/rad"), ("fluid_max", "min(capacity, inventory)", "kg"),
               ("total_mass", "every mass, the fluid included", "kg")]
    rows.append("")
    rows.append("Derived (properties of `Params`, computed from the fields, never stored):")
    rows.append("")
    rows.append("| property | value | unit | formula |")
    rows.append("|---|---|---|---|")
    for name, formula, unit in derived:
        rows.append(f"| `{name}` | {getattr(p, name):.6g} | {unit} | {formula} |")
    return "\n".join(rows)


def _doc_arguments(doc: str) -> dict[str, tuple[str, str]]:
    """{name: (type, description)} of a docstring's '## Arguments' table."""
    section = doc[doc.index("## Arguments"):doc.index("## Version History")]
    rows = {}
    for line in section.splitlines():
        m = re.match(r"\s*\| `(\w+)` \| ([^|]+) \| [^|]+ \| (.+) \|\s*$", line)
        if m:
            rows[m.group(1)] = (m.group(2).strip(), m.group(3).strip())
    return rows


def _cell(text: str) -> str:
    """A table cell: a bare | (as in |θ|) escaped, so it does not split the cell."""
    return re.sub(r"(?<!\\)\|", r"\\|", text)


def env_config_table() -> str:
    """The Arguments table: names, types and defaults from EnvConfig, descriptions from the env docstrings."""
    from balarm_env.envs import EnvConfig
    from balarm_env.envs.balarm import BalArmEnv, BalArmRandomEnv, BalArmRoughEnv

    described = _doc_arguments(BalArmEnv.__doc__)
    described.update(_doc_arguments(BalArmRandomEnv.__doc__))
    described.update(_doc_arguments(BalArmRoughEnv.__doc__))
    cfg = EnvConfig()
    fields = dataclasses.fields(EnvConfig)
    missing = sorted({f.name for f in fields} - set(described))
    if missing:
        raise RuntimeError(f"EnvConfig fields {missing} have no row in BalArmEnv's '## Arguments' table")
    rows = ["| Parameter | Type | Default | Description |", "|---|---|---|---|",
            f"| `render_mode` | {described['render_mode'][0]} | None | {_cell(described['render_mode'][1])} |"]
    for f in fields:
        default = getattr(cfg, f.name)
        shown = f"`{type(default).__name__}()`" if dataclasses.is_dataclass(default) else _num(default)
        typ = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
        rows.append(f"| `{f.name}` | {_cell(typ)} | {shown} | {_cell(described[f.name][1])} |")
    sig = inspect.signature(BalArmRandomEnv.__init__)
    if "task_ranges" in sig.parameters:
        typ, desc = described["task_ranges"]
        rows.append(f"| `task_ranges` (`BalArmRandom-v0` and `BalArmRough-v0`) | {typ} | `RandomTaskRanges()` | "
                    f"{_cell(desc)} |")
    if "condition_scale" in inspect.signature(BalArmRoughEnv.__init__).parameters:
        typ, desc = described["condition_scale"]
        rows.append(f"| `condition_scale` (`BalArmRough-v0` only, which refuses the fixed condition keywords) | "
                    f"{typ} | 1.0 | {_cell(desc)} |")
    return "\n".join(rows)


def env_page(env_id: str) -> str:
    import gymnasium as gym

    from balarm_env.physics import DEFAULT_DT

    spec = gym.spec(env_id)
    env = gym.make(env_id)
    cls = type(env.unwrapped)
    doc = textwrap.dedent(cls.__doc__).strip()
    # the Arguments table is rebuilt from EnvConfig (types and defaults from the code)
    if cls.__name__ == "BalArmEnv":
        start, end = doc.index("## Arguments"), doc.index("## Version History")
        body = doc[start:end]
        table = re.search(r"(\|[^\n]*\n)+", body).group(0)
        doc = doc[:start] + body.replace(table, env_config_table() + "\n") + doc[end:]
    header = [f"# {env_id}", "",
              "| | |", "|---|---|",
              f"| Action Space | `{env.action_space}` |",
              f"| Observation Space | `Box(low, high, {env.observation_space.shape}, {env.observation_space.dtype})` "
              f"(`{gym.make(env_id, observe_action=True).observation_space.shape}` with `observe_action=True`) |",
              f"| Episode length | {spec.max_episode_steps} steps of {DEFAULT_DT:g} s |",
              f"| Import | `gymnasium.make(\"{env_id}\")` after `import balarm_env` |",
              f"| Class | {{class}}`{cls.__module__}.{cls.__name__}` |",
              ""]
    env.close()
    # the docstrings' level-2 sections become the page's sections
    return "\n".join(header) + "\n" + doc + "\n"


def generate(app=None) -> None:
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    import balarm_env
    from balarm_env.envs.observation import markdown_table

    files = {"observation_table.md": markdown_table() + "\n",
             "env_config_table.md": env_config_table() + "\n",
             "params_table.md": params_table() + "\n"}
    for env_id in balarm_env.ENV_IDS:
        files[f"envs/{env_id}.md"] = env_page(env_id)
    for rel, text in files.items():
        path = OUT / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        if not path.exists() or path.read_text() != text:   # unchanged files keep their mtime (no rebuild)
            path.write_text(text)


def env_docstrings(app, what, name, obj, options, lines):
    """An env class's docstring is Markdown in Gymnasium's layout: in the API reference (reStructuredText)
    it becomes a pointer to the env's own page, where it is rendered."""
    if what == "class" and any(line.strip() == "## Description" for line in lines):
        import gymnasium as gym

        ids = [i for i, spec in gym.registry.items()
               if isinstance(spec.entry_point, str) and spec.entry_point.endswith(":" + obj.__name__)]
        lines[:] = ["The environment " + ", ".join(f":doc:`{i} </_generated/envs/{i}>`" for i in ids)
                    + ": its description, spaces, reward, start, episode end, arguments and version history."]


def setup(app):
    app.connect("builder-inited", generate)
    app.connect("autodoc-process-docstring", env_docstrings)
    return {"version": "1", "parallel_read_safe": True}


if __name__ == "__main__":
    generate()
    print(f"wrote {OUT}")
