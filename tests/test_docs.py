"""The documentation: the site builds with warnings as errors and has no broken internal link or image;
the README's links and images work from the repository; no tracked file points outside the repository
for the model (the model page, ``docs/model.md``, replaced the specification the project started from)."""
from __future__ import annotations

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
    for page in ("index", "install", "envs", "clients", "model", "baselines", "paper-study", "benchmark",
                 "training", "distillation", "speed", "scaling", "reliability", "security", "api", "layout",
                 "_generated/envs/BalArm-v0", "_generated/envs/BalArmFixedMass-v0",
                 "_generated/envs/BalArmRandom-v0"):
        assert (site / f"{page}.html").exists(), page
    assert not broken_links(site), "\n".join(broken_links(site))
    # the figures of docs/img are on the site (copied by Sphinx from the pages' img/... references)
    images = {p.name for p in (site / "_images").iterdir()}
    for name in ("benchmark.png", "episode.gif", "mpc_compare.png", "sensitivity_map.png", "limit_cycle.png"):
        assert name in images, name
    # the generated tables are the code's
    from balarm_env.envs.observation import markdown_table
    env_page = (site / "_generated/envs/BalArm-v0.html").read_text()
    assert "Version History" in env_page and "observe_action" in env_page
    assert markdown_table() in (ROOT / "docs/_generated/observation_table.md").read_text()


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
