"""The documentation: the site builds with warnings as errors, has no broken internal link or image and loads
no script or style sheet from outside itself (MathJax is served with it); the README is a front door of at
most 150 lines whose links and images work from the repository and whose snippet runs; every list of the env
ids is the registry's; no page or ``--help`` names an issue number or "the run before"; no tracked file
points outside the repository for the model (the model page, ``docs/model.md``, replaced the specification
the project started from)."""
from __future__ import annotations

import dataclasses
import importlib.util
import re
import subprocess
import sys
from html.parser import HTMLParser
from pathlib import Path
from urllib.parse import unquote, urlsplit

import pytest

from conftest import README, ROOT

HAVE_SPHINX = all(importlib.util.find_spec(m) for m in ("sphinx", "myst_parser", "furo"))


class _Page(HTMLParser):
    def __init__(self):
        super().__init__()
        self.ids: set[str] = set()
        self.refs: list[tuple[str, str]] = []   # (tag, url)

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if a.get("id"):
            self.ids.add(a["id"])
        if tag == "a" and a.get("name"):
            self.ids.add(a["name"])
        for key in ("href", "src"):
            if a.get(key) is not None and tag in ("a", "img", "link", "script", "source", "video", "iframe"):
                self.refs.append((tag, a[key]))


def _external(url: str) -> bool:
    parts = urlsplit(url)
    return bool(parts.scheme) or url.startswith("//")


def broken_links(site: Path) -> list[str]:
    """Every internal href/src of the built site whose file, or #fragment, does not exist."""
    pages = {}
    for html in site.rglob("*.html"):
        p = _Page()
        p.feed(html.read_text(encoding="utf-8"))
        pages[html.resolve()] = p
    broken = []
    for html, page in pages.items():
        for tag, url in page.refs:
            if _external(url) or url.startswith("javascript:"):
                continue
            parts = urlsplit(url)
            path, fragment = unquote(parts.path), unquote(parts.fragment)
            target = html if not path else (html.parent / path).resolve()
            if target.is_dir():
                target = target / "index.html"
            where = f"{html.relative_to(site.resolve())}: <{tag}> {url}"
            if not target.exists():
                broken.append(f"{where} (no file {target})")
            elif fragment and target.suffix == ".html" and fragment not in pages[target].ids:
                broken.append(f"{where} (no id {fragment!r} in {target.name})")
    return broken


def _build(out: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "sphinx", "-W", "--keep-going", "-q", "-b", "html", "-d",
                           str(out / "doctrees"), str(ROOT / "docs"), str(out / "html")],
                          capture_output=True, text=True, timeout=600, cwd=ROOT)


@pytest.mark.slow
@pytest.mark.skipif(not HAVE_SPHINX, reason="the docs extra (sphinx, myst-parser, furo) is not installed")
def test_site_builds_without_warnings_and_has_no_broken_internal_link_or_image(tmp_path):
    r = _build(tmp_path)
    assert r.returncode == 0, (r.stdout[-3000:], r.stderr[-5000:])
    site = tmp_path / "html"
    # every page of the site is there, the generated env pages included
    import balarm_env
    for page in ("index", "install", "envs", "clients", "model", "baselines", "paper-study", "benchmark",
                 "training", "distillation", "changelog", "speed", "scaling", "reliability", "security", "api",
                 "layout", *(f"_generated/envs/{i}" for i in balarm_env.ENV_IDS)):
        assert (site / f"{page}.html").exists(), page
    assert not broken_links(site), "\n".join(broken_links(site))
    # nothing from outside the site: the maths is drawn by the MathJax served with it
    assert not outside_assets(site), outside_assets(site)
    model = (site / "model.html").read_text()
    assert 'src="_static/mathjax/tex-chtml.js"' in model and (site / "_static/mathjax/tex-chtml.js").exists()
    assert (site / "_static/mathjax/output/chtml/fonts/woff-v2").is_dir()
    # the API reference lists every env class of the registry and every EnvConfig field with its unit
    from balarm_env.envs import EnvConfig
    api = (site / "api.html").read_text()
    for spec_id in balarm_env.ENV_IDS:
        cls = gym_spec(spec_id).entry_point.split(":")[1]
        assert f'id="balarm_env.envs.balarm.{cls}"' in api, cls
    assert 'id="env-keywords"' in api
    for f in dataclasses.fields(EnvConfig):
        assert f'<span class="pre">{f.name}</span>' in api, f.name
    # the figures of docs/img are on the site (copied by Sphinx from the pages' img/... references)
    images = {p.name for p in (site / "_images").iterdir()}
    for name in ("benchmark.png", "episode.gif", "mpc_compare.png", "sensitivity_map.png", "limit_cycle.png"):
        assert name in images, name
    # the generated tables are the code's
    from balarm_env.envs.observation import markdown_table
    env_page = (site / "_generated/envs/BalArm-v0.html").read_text()
    assert "Version History" in env_page and "observe_action" in env_page
    assert markdown_table() in (ROOT / "docs/_generated/observation_table.md").read_text()


def gym_spec(env_id: str):
    import gymnasium as gym
    return gym.spec(env_id)


def outside_assets(site: Path) -> list[str]:
    """Every <script src> and <link href> (style sheets, fonts, icons) of the built site that is not a file of
    the site: an http(s) or protocol-relative URL, or a data: URL that would hide one."""
    found = []
    for html in site.rglob("*.html"):
        p = _Page()
        p.feed(html.read_text(encoding="utf-8"))
        for tag, url in p.refs:
            if tag in ("script", "link") and _external(url):
                found.append(f"{html.relative_to(site)}: <{tag}> {url}")
    return found


def test_the_outside_asset_check_finds_a_cdn_script_and_style_sheet(tmp_path):
    (tmp_path / "a.html").write_text('<script src="_static/x.js"></script><script src="https://cdn.example/m.js">'
                                     '</script><link rel="stylesheet" href="//fonts.example/f.css">'
                                     '<a href="https://example.org/">a link is fine</a>')
    found = outside_assets(tmp_path)
    assert len(found) == 2 and "cdn.example" in found[0] and "fonts.example" in found[1], found


def test_the_link_checker_finds_a_broken_link_and_a_missing_fragment(tmp_path):
    (tmp_path / "a.html").write_text('<p id="x"></p><a href="b.html#y">b</a><a href="#x">x</a>'
                                     '<img src="img/none.png"><a href="https://example.org/">e</a>')
    (tmp_path / "b.html").write_text('<h1 id="z">b</h1><a href="a.html#x">a</a>')
    found = broken_links(tmp_path)
    assert len(found) == 2 and any("no id 'y'" in f for f in found) and any("none.png" in f for f in found), found


def _slug(heading: str) -> str:
    """GitHub's anchor of a Markdown heading."""
    s = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return s.replace(" ", "-")


def _anchors(md: str) -> set[str]:
    md = re.sub(r"```.*?```", "", md, flags=re.S)
    return {_slug(m.group(1)) for m in re.finditer(r"^#+ (.+)$", md, re.M)} | set(re.findall(r"^\((\S+)\)=$", md, re.M))


def test_readme_links_and_images_work_from_the_repository():
    text = re.sub(r"```.*?```", "", README, flags=re.S)
    links = re.findall(r"\]\(([^)\s]+)\)", text)
    assert any(link.startswith("docs/img/") for link in links)
    for link in links:
        if _external(link):
            continue
        path, _, fragment = link.partition("#")
        target = ROOT / path if path else ROOT / "README.md"
        assert target.exists(), link
        if fragment and target.suffix == ".md":
            assert fragment in _anchors(target.read_text()), link
    # a link to each documentation page
    for page in sorted((ROOT / "docs").glob("*.md")):
        assert f"](docs/{page.name}" in README, page.name


def test_no_tracked_file_points_to_the_specification_outside_the_repository():
    try:
        files = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, text=True, check=True,
                               timeout=60).stdout.split("\0")
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout")
    spec, shared = "MODEL" + ".md", "../" + "shared"
    offenders = []
    for name in filter(None, files):
        path = ROOT / name
        if not path.is_file() or path.stat().st_size > 5_000_000:
            continue
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue
        if spec in text or shared in text:
            offenders.append(name)
    assert not offenders, f"these files point outside the repository (use docs/model.md): {offenders}"


# ---------------- the README: a front door ----------------

README_MAX_LINES = 150


def test_readme_is_a_front_door_of_at_most_150_lines():
    n = len(README.splitlines())
    assert n <= README_MAX_LINES, (f"README.md has {n} lines (at most {README_MAX_LINES}: what BalArm is, the two "
                                   "commands and the pip line, the env table and one snippet, the benchmark's table "
                                   "and figure, links to the docs; the rest belongs on a docs page)")
    for must in ("make demo", "make test", "pip install", "docs/img/benchmark.png", "docs/img/episode.gif"):
        assert must in README, must


def test_readme_snippet_runs():
    """The README's one Python snippet, as a user would paste it."""
    blocks = re.findall(r"```python\n(.*?)```", README, re.S)
    assert len(blocks) == 1, len(blocks)
    exec(compile(blocks[0], "README.md", "exec"), {"print": lambda *a: None})


def test_figures_link_to_their_full_size():
    """Every figure (a PNG) of the README and the result pages is a link to itself: the page shows it at its
    width, a click opens it at full size."""
    for page, prefix in ((ROOT / "README.md", "docs/img/"), (ROOT / "docs" / "benchmark.md", "img/")):
        text = page.read_text()
        figures = re.findall(rf"!\[[^\]]*\]\(({re.escape(prefix)}[^)]+\.png)\)", text)
        assert figures, page.name
        for img in figures:
            assert re.search(rf"\[!\[[^\]]*\]\({re.escape(img)}\)\]\({re.escape(img)}\)", text), (page.name, img)


def test_the_api_reference_lists_every_env_keyword_with_type_default_and_unit():
    import balarm_docs

    from balarm_env.envs import EnvConfig
    table = balarm_docs.env_config_fields()
    rows = {}
    for line in table.splitlines()[2:]:
        cells = [c.strip() for c in re.split(r"(?<!\\)\|", line)[1:-1]]   # (a cell's own bars are escaped)
        rows[cells[0].strip("`")] = tuple(cells[1:4])
    assert set(rows) == {f.name for f in dataclasses.fields(EnvConfig)}
    assert rows["pitch_limit"] == ("float", "0.05", "rad") and rows["torque_lag"][2] == "s"
    assert rows["push_torque"][2] == "N·m" and rows["action_delay"][2] == "control steps"


# ---------------- every list of the env ids is the registry's ----------------

def _ids_in(text: str) -> set[str]:
    import balarm_env
    return {i for i in balarm_env.ENV_IDS if re.search(rf"(?<![\w-]){re.escape(i)}(?![\w-])", text)}


def test_the_env_table_is_generated_from_the_registry_and_the_readme_carries_it():
    import balarm_docs

    import balarm_env
    table = balarm_docs.env_table()
    assert _ids_in(table) == set(balarm_env.ENV_IDS)
    assert [ids[0] for ids in balarm_docs.env_versions().values()] == list(balarm_env.V1_IDS)   # current first
    copy = README.split("<!-- envs-start -->\n", 1)[1].split("\n<!-- envs-end -->", 1)[0]
    assert copy == table, "README.md's env table is not the registry's: copy docs/_generated/env_table.md there"
    toctree = balarm_docs.envs_toctree()
    assert [line.rsplit("/", 1)[1] for line in toctree.splitlines() if "/_generated/envs/" in line] == \
        [*balarm_env.V1_IDS, *balarm_env.V0_IDS]
    api = balarm_docs.api_envs()
    assert all(c.rsplit(".", 1)[1] in api for c in balarm_docs.env_classes())
    assert "BalArmRoughEnv" in api


def test_the_citation_and_the_package_docstring_name_every_current_id():
    import balarm_env
    note = re.search(r"note\s*=\s*\{Gymnasium environments ([^}]*)\}", README)
    assert note and note.group(1) == ", ".join(balarm_env.V1_IDS), note and note.group(1)
    doc = balarm_env.__doc__ or ""
    assert set(balarm_env.V1_IDS) <= _ids_in(doc) and "-v0" in doc


def test_no_page_lists_some_of_the_ids_by_hand():
    """A line of a page that names three or more ids of one version names every id of it, or exactly the
    benchmark's ids (``agents.benchmark.ENV_EPISODES``, what its results are on): a hand-written list that leaves
    one out (as the citation note and the index once left out BalArmRough-v0) fails here."""
    import balarm_env
    from agents.benchmark import ENV_EPISODES
    benchmark = {e for e, _ in ENV_EPISODES}
    offenders = []
    for page in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        for k, line in enumerate(page.read_text().splitlines(), 1):
            for version in (balarm_env.V1_IDS, balarm_env.V0_IDS):
                named = _ids_in(line) & set(version)
                if len(named) >= 3 and named != set(version) and named != benchmark & set(version):
                    offenders.append(f"{page.name}:{k}: {sorted(set(version) - named)} missing")
    assert not offenders, offenders


# ---------------- results read as results ----------------

INTERNAL = re.compile(r"\bissues?\s*#?\d+|(?<![\w&/])#\d+\b|\bthe run before\b|\bprevious run\b|\bthe last run\b",
                      re.I)


def _help_texts() -> dict[str, str]:
    import contextlib
    import io

    from agents.cli import COMMANDS, main
    out = {}
    for cmd in ["", *COMMANDS]:
        buf = io.StringIO()
        with contextlib.redirect_stdout(buf), contextlib.suppress(SystemExit):
            main([cmd, "--help"] if cmd else ["--help"])
        out[f"balarm {cmd} --help".replace("  ", " ")] = buf.getvalue()
    return out


def test_no_page_or_help_names_an_issue_or_the_run_before():
    texts = {p.name: p.read_text() for p in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]}
    texts.update(_help_texts())
    assert len(texts) > 20 and all(texts.values())
    offenders = [f"{name}: {m.group(0)!r}" for name, text in texts.items() for m in INTERNAL.finditer(text)]
    assert not offenders, offenders


def test_the_internal_log_pattern_finds_what_it_should():
    for bad in ("issue 12's targets", "(issue #26)", "see #40", "1.2× the run before's", "the previous run measured"):
        assert INTERNAL.search(bad), bad
    for fine in ("the issue's target", "[the model](model.md#parameters)", "&#8212;", "seed 40", "a rerun"):
        assert not INTERNAL.search(fine), fine


def test_balarm_help_speaks_to_users():
    text = _help_texts()["balarm --help"]
    for codebase in ("top layer", "see agents/", "It lives in"):
        assert codebase not in text, codebase
    assert "balarm evaluate" in text and "--help" in text
