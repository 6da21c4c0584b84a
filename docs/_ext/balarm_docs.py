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
- ``params_table.md``: every field of :class:`balarm_env.physics.Params` with its default, unit and source;
- ``env_table.md``: the registered ids (the current versions, and the earlier ones kept), from Gymnasium's
  registry (``balarm_env.ENV_IDS``), with each id's task and action space (read off a made env); the README
  carries a copy (``tests/test_docs.py`` checks it);
- ``envs_toctree.md``: the toctree of the env pages, one per registered id;
- ``api_envs.md``: the API reference's env classes, those the registry's entry points name;
- ``env_config_fields.md``: every ``EnvConfig`` field (every env keyword) with its type, default, unit and
  description, for the API reference.

A field without a description (a new ``EnvConfig`` or ``Params`` field, a new env family) stops the build with an error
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


def _ids_taking(keyword: str) -> str:
    """The current ids whose env class takes ``keyword`` (from the registry), as a phrase."""
    import importlib

    import gymnasium as gym

    ids = []
    for env_id in current_ids():
        module, cls = gym.spec(env_id).entry_point.split(":")
        if keyword in inspect.signature(getattr(importlib.import_module(module), cls).__init__).parameters:
            ids.append(f"`{env_id}`")
    return ", ".join(ids[:-1]) + " and " + ids[-1] if len(ids) > 1 else ids[0]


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
        rows.append(f"| `task_ranges` ({_ids_taking('task_ranges')}) | {typ} | `RandomTaskRanges()` | "
                    f"{_cell(desc)} |")
    if "condition_scale" in inspect.signature(BalArmRoughEnv.__init__).parameters:
        typ, desc = described["condition_scale"]
        takes = _ids_taking("condition_scale")
        which = "which refuse" if " and " in takes else "which refuses"
        rows.append(f"| `condition_scale` ({takes} only, {which} the fixed condition keywords) | {typ} | 1.0 | "
                    f"{_cell(desc)} |")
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
              f"| Class | {{class}}`{cls.__module__}.{cls.__name__}` |"]
    if spec.kwargs:   # what the id registers on top of EnvConfig's defaults (the versions differ there)
        header.append("| Registered keywords | " + ", ".join(f"`{k}={v!r}`" for k, v in spec.kwargs.items()) + " |")
    header.append("")
    env.close()
    # the docstrings' level-2 sections become the page's sections
    return "\n".join(header) + "\n" + doc + "\n"


# An env family (an id's name without its version) -> what its task is, and what its action's entries are. A
# family the registry has and this lacks stops the build.
ENV_DOCS: dict[str, tuple[str, str]] = {
    "BalArm": ("the paper's arrangement and scenario, variable tip mass", "[τ3/τ_max, valve command]"),
    "BalArmFixedMass": ("the same with the hydraulics removed; tip mass fixed at 5 kg", "[τ3/τ_max]"),
    "BalArmRandom": ("randomised tasks and parameters", "[τ3/τ_max, valve command]"),
    "BalArmRough": ("the random tasks under real conditions: noisy, biased sensors, delay, torque lag, a moving "
                    "ground and pushes, each drawn per episode up to a real machine's levels",
                    "[τ3/τ_max, valve command]"),
}


def env_versions() -> dict[str, list[str]]:
    """{family: its registered ids, newest version first}, in the registry's order (``balarm_env.ENV_IDS``)."""
    import balarm_env

    out: dict[str, list[str]] = {}
    for env_id in balarm_env.ENV_IDS:
        name = env_id.rsplit("-v", 1)[0]
        out.setdefault(name, []).append(env_id)
    for ids in out.values():
        ids.sort(key=lambda i: -int(i.rsplit("-v", 1)[1]))
    missing = sorted(set(out) - set(ENV_DOCS))
    if missing:
        raise RuntimeError(f"docs/_ext/balarm_docs.py ENV_DOCS has no description of the env families {missing}")
    return out


def current_ids() -> list[str]:
    """The newest version of every family: the ids to use."""
    return [ids[0] for ids in env_versions().values()]


def env_table() -> str:
    """The table of the ids, from the registry: the current version of each family with its task and action
    space (read off a made env), then the earlier versions kept."""
    import gymnasium as gym

    rows = ["| id | what | action |", "|---|---|---|"]
    older: list[str] = []
    for name, ids in env_versions().items():
        what, entries = ENV_DOCS[name]
        env = gym.make(ids[0])
        space = env.action_space
        env.close()
        rows.append(f"| `{ids[0]}` | {what} | `Box({space.low.min():g}, {space.high.max():g}, {space.shape}, "
                    f"{space.dtype})`: {entries} |")
        older += ids[1:]
    if older:
        rows += ["", "The earlier versions, kept for reproducibility (the results measured on them stay "
                 "comparable): " + ", ".join(f"`{i}`" for i in older) + ". Each env page's version history says "
                 "what changed."]
    return "\n".join(rows)


def envs_toctree() -> str:
    """The toctree of the env pages, one per registered id (current versions first)."""
    pages = [f"/_generated/envs/{i}" for ids in zip(*_padded(env_versions().values())) for i in ids if i]
    return "```{toctree}\n:maxdepth: 1\n\n" + "\n".join(pages) + "\n```"


def _padded(groups) -> list[list[str | None]]:
    groups = [list(g) for g in groups]
    n = max(len(g) for g in groups)
    return [g + [None] * (n - len(g)) for g in groups]


def env_classes() -> list[str]:
    """The classes the registry's entry points name (each once, in the registry's order)."""
    import gymnasium as gym

    import balarm_env

    names = []
    for env_id in balarm_env.ENV_IDS:
        module, cls = gym.spec(env_id).entry_point.split(":")
        if f"{module}.{cls}" not in names:
            names.append(f"{module}.{cls}")
    return names


def api_envs() -> str:
    """The API reference's env classes: the base class, every class an id's entry point names, the oracle's
    state and check_action."""
    modules = {n.rsplit(".", 1)[0] for n in env_classes()}
    if modules != {"balarm_env.envs.balarm"}:
        raise RuntimeError(f"the env classes live in {sorted(modules)}: docs/_ext/balarm_docs.py api_envs assumes "
                           "balarm_env.envs.balarm")
    members = ["BalArmBaseEnv", *(n.rsplit(".", 1)[1] for n in env_classes()), "OracleState", "check_action"]
    # (:ignore-module-all:: the registry, not the module's __all__, says which env classes there are)
    return ("```{eval-rst}\n.. automodule:: balarm_env.envs.balarm\n   :members: " + ", ".join(members)
            + "\n   :ignore-module-all:\n```")


# Each EnvConfig field's unit ("–": a pure number; a field without one stops the build). Where the description
# names a unit in brackets ([rad], [s]), it must be this one. The real conditions' units are their entries'
# in the conditions' table (balarm_env.envs.condition_specs: each one's range's unit), added by env_units().
ENV_UNITS: dict[str, str] = {
    "params": "–", "valve_mode": "–", "pitch_weight": "–", "bounce_weight": "–", "torque_weight": "–",
    "valve_weight": "–", "pitch_scale": "rad", "bounce_scale": "m", "bounce_cap": "m", "pitch_limit": "rad",
    "failure_penalty": "reward", "failure_horizon": "control steps", "reward_log_scale": "reward",
    "random_streams": "–", "split_bump_edges": "–",
    "substep": "s",
    "observe_action": "–",
    "observe_commands": "commands", "observe_ground": "–",
}


def env_units() -> dict[str, str]:
    """Every env keyword's unit: ENV_UNITS and the real conditions' (from their table)."""
    from balarm_env.envs.condition_specs import CONDITION_SPECS

    clash = sorted(set(ENV_UNITS) & {s.name for s in CONDITION_SPECS})
    if clash:
        raise RuntimeError(f"ENV_UNITS names the real conditions {clash}: their units live in their table")
    return {**ENV_UNITS, **{s.name: s.unit for s in CONDITION_SPECS}}


def env_config_fields() -> str:
    """Every EnvConfig field (every env keyword): type and default from the dataclass, unit from env_units() (checked
    against the condition ranges' units and the description's bracketed unit), description from the docstrings."""
    from balarm_env.envs import EnvConfig
    from balarm_env.envs.balarm import BalArmEnv
    from balarm_env.envs.conditions import CONDITION_RANGES

    described = _doc_arguments(BalArmEnv.__doc__)
    cfg = EnvConfig()
    fields = dataclasses.fields(EnvConfig)
    units = env_units()
    missing = sorted({f.name for f in fields} - set(units))
    if missing:
        raise RuntimeError(f"docs/_ext/balarm_docs.py ENV_UNITS has no unit of the EnvConfig fields {missing}")
    rows = ["| keyword | type | default | unit | description |", "|---|---|---|---|---|"]
    for f in fields:
        unit = units[f.name]
        if f.name in CONDITION_RANGES and CONDITION_RANGES[f.name].unit != unit:
            raise RuntimeError(f"ENV_UNITS[{f.name!r}] is {unit!r}, its range's unit {CONDITION_RANGES[f.name].unit!r}")
        desc = described[f.name][1]
        bracket = re.search(r"\[([^\]]+)\]", desc)
        if bracket and bracket.group(1) != unit and unit != "–":
            raise RuntimeError(f"ENV_UNITS[{f.name!r}] is {unit!r}, its description says [{bracket.group(1)}]")
        default = getattr(cfg, f.name)
        shown = f"`{type(default).__name__}()`" if dataclasses.is_dataclass(default) else _num(default)
        typ = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
        rows.append(f"| `{f.name}` | {_cell(typ)} | {shown} | {unit} | {_cell(desc)} |")
    return "\n".join(rows)


def files() -> dict[str, str]:
    """{path under docs/_generated/: its text}: every generated page and table."""
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    import balarm_env
    from balarm_env.envs.observation import markdown_table

    out = {"observation_table.md": markdown_table() + "\n",
           "env_config_table.md": env_config_table() + "\n",
           "params_table.md": params_table() + "\n",
           "env_table.md": env_table() + "\n",
           "envs_toctree.md": envs_toctree() + "\n",
           "api_envs.md": api_envs() + "\n",
           "env_config_fields.md": env_config_fields() + "\n"}
    for env_id in balarm_env.ENV_IDS:
        out[f"envs/{env_id}.md"] = env_page(env_id)
    return out


def generate(app=None) -> None:
    for rel, text in files().items():
        path = OUT / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        if not path.exists() or path.read_text() != text:   # unchanged files keep their mtime (no rebuild)
            path.write_text(text)


def env_docstrings(app, what, name, obj, options, lines):
    """An env class's docstring is Markdown in Gymnasium's layout: in the API reference (reStructuredText)
    it becomes a pointer to the env's own page, where it is rendered."""
    if what == "class" and getattr(obj, "__name__", "") == "BalArmBaseEnv":
        lines += ["", ":param render_mode: ``\"rgb_array\"``, ``\"human\"`` or None.",
                  ":param config: the env keywords: every field of :class:`balarm_env.envs.EnvConfig` "
                  "(:ref:`the keyword arguments <env-keywords>`)."]
    if what == "class" and any(line.strip() == "## Description" for line in lines):
        import gymnasium as gym

        ids = [i for i, spec in gym.registry.items()
               if isinstance(spec.entry_point, str) and spec.entry_point.endswith(":" + obj.__name__)]
        lines[:] = ["The environment " + ", ".join(f":doc:`{i} </_generated/envs/{i}>`" for i in ids)
                    + ": its description, spaces, reward, start, episode end, arguments and version history.",
                    "",
                    ":param render_mode: ``\"rgb_array\"``, ``\"human\"`` or None.",
                    ":param config: the env keywords: every field of :class:`balarm_env.envs.EnvConfig`, each with "
                    "its type, default and unit in :ref:`the keyword arguments <env-keywords>`."]


# MathJax is served with the site (no request to a CDN: the equations render offline). Its files come from the
# package sphinx-mathjax-offline (the docs extra), whose own extension would copy all 24 MB of it: this copies
# the one combined component the pages load (TeX in, CommonHTML out) and what it loads on demand (its TeX
# extensions, fonts, menu and accessibility modules), about 10 MB.
MATHJAX_PACKAGE = "sphinx-mathjax-offline"
MATHJAX_FILES = ("tex-chtml.js", "input", "output", "a11y", "ui", "sre")
MATHJAX_PATH = "mathjax/tex-chtml.js"   # relative to the site's _static/


def mathjax_source() -> Path:
    """The directory of MathJax's files in the installed sphinx-mathjax-offline."""
    import importlib.util

    spec = importlib.util.find_spec(MATHJAX_PACKAGE)
    if spec is None or spec.origin is None:
        raise RuntimeError(f"the docs need {MATHJAX_PACKAGE} (MathJax served with the site): "
                           "pip install 'balarm_env[docs]'")
    src = Path(spec.origin).parent / "static" / "mathjax"
    if not (src / MATHJAX_FILES[0]).exists():
        raise RuntimeError(f"{src} has no {MATHJAX_FILES[0]}: a broken {MATHJAX_PACKAGE} install")
    return src


def serve_mathjax(app, config) -> None:
    mathjax_source()   # fail early, with the pip line, where the package is missing
    config.mathjax_path = MATHJAX_PATH


def copy_mathjax(app, exc) -> None:
    import shutil

    if exc is not None or app.builder.format != "html":
        return
    src, dest = mathjax_source(), Path(app.outdir) / "_static" / "mathjax"
    dest.mkdir(parents=True, exist_ok=True)
    for name in MATHJAX_FILES:
        if (src / name).is_dir():
            shutil.copytree(src / name, dest / name, dirs_exist_ok=True)
        else:
            shutil.copy2(src / name, dest / name)


def escape_bars(app, what, name, obj, options, lines):
    """A docstring's ``|x|`` (an absolute value, as in ``|pitch|``) is a substitution reference in
    reStructuredText, and an undefined one an error: outside tables, escape the bars."""
    for k, line in enumerate(lines):
        if not line.lstrip().startswith("|"):
            lines[k] = re.sub(r"(?<![\\`])\|([^|`\s][^|`]*?)\|(?!`)", r"\\|\1\\|", line)


def setup(app):
    app.connect("autodoc-process-docstring", escape_bars)
    app.connect("config-inited", serve_mathjax)
    app.connect("build-finished", copy_mathjax)
    app.connect("builder-inited", generate)
    app.connect("autodoc-process-docstring", env_docstrings)
    return {"version": "1", "parallel_read_safe": True}


if __name__ == "__main__":
    generate()
    print(f"wrote {OUT}")
