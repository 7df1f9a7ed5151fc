"""The documentation site (``mkdocs.yml``, ``docs/``): built in strict mode, the CLI page checked
against the argument parser, one page rendered in headless Chromium and checked by its pixels.

Needs the ``docs`` extra (``pip install -e ".[docs]"``); skipped, saying so, without it. The
screenshot needs Chromium (``.ci/run`` installs Debian's), skipped without it.
"""
from __future__ import annotations

import argparse
import filecmp
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
for _mod in ("mkdocs", "material", "mkdocstrings_handlers.python", "latex2mathml"):
    pytest.importorskip(_mod, reason=f"the docs extra is not installed (no {_mod}): pip install -e '.[docs]'")

#: the build's wall-clock budget on the project's 2-core machine (measured ≈ 5 s warm, ≈ 10 s cold)
BUILD_BUDGET_S = 60.0


def build(config: Path, site: Path) -> subprocess.CompletedProcess:
    """``mkdocs build --strict`` of ``config`` into ``site`` (not ``-q``: it hides the warnings that
    strict mode counts, and the build passes whatever they say; its own process: the hooks import the
    package and mkdocstrings loads it, as a user's build does)."""
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1",
           "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)}
    return subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-f", str(config),
                           "-d", str(site)], cwd=config.parent, env=env, capture_output=True, text=True,
                          timeout=300)


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("site")
    t0 = time.perf_counter()
    proc = build(ROOT / "mkdocs.yml", out)
    elapsed = time.perf_counter() - t0
    print(f"\nmkdocs build --strict: {elapsed:.1f} s")
    assert proc.returncode == 0, f"strict build failed:\n{proc.stdout[-4000:]}\n{proc.stderr[-8000:]}"
    assert elapsed < BUILD_BUDGET_S, f"the build took {elapsed:.1f} s (budget {BUILD_BUDGET_S} s)"
    return out


def test_every_page_of_the_nav_is_built(site):
    import yaml
    nav = yaml.safe_load((ROOT / "mkdocs.yml").read_text())["nav"]

    def pages(item):
        if isinstance(item, str):
            yield item
        elif isinstance(item, dict):
            for v in item.values():
                yield from pages(v)
        else:
            for v in item:
                yield from pages(v)
    names = list(pages(nav))
    assert "cli.md" in names and "method.md" in names and any(n.startswith("api/") for n in names)
    for name in names:
        assert (site / name).with_suffix(".html").is_file(), name
    assert (site / "api" / "extensions.html").read_text().count('class="doc doc-heading"') > 50


def _parsers(parser: argparse.ArgumentParser, path=("cdsm",)):
    """Every (command path, parser) of the ``cdsm`` tree, found independently of the page's generator."""
    yield path, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _parsers(sub, path + (name,))


def test_cli_page_lists_every_subcommand_and_flag(site):
    from cdsm_casadi.frontends.cli import build_parser
    page = (site / "cli.html").read_text()
    tree = list(_parsers(build_parser()))
    assert len(tree) > 10, [p for p, _ in tree]
    missing = []
    for path, parser in tree:
        if f">{' '.join(path)}<" not in page and len(path) > 1:
            missing.append(" ".join(path))
        for action in parser._actions:
            if isinstance(action, (argparse._HelpAction, argparse._SubParsersAction)) or action.help == argparse.SUPPRESS:
                continue
            for flag in action.option_strings:
                if f"<code>{flag}" not in page and f", {flag}" not in page:
                    missing.append(f"{' '.join(path)} {flag}")
    assert not missing, f"not on the CLI page: {missing}"
    # a flag the parser has and no other page could invent: the page is generated, not written
    assert "--receive-time" in page and "--split" in page


def test_math_is_mathml_and_figures_are_served(site):
    html = (site / "method.html").read_text()
    assert html.count("<math") >= 10, "the method page's equations were not converted to MathML"
    assert "\\frac" not in html and "$$" not in html and 'class="arithmatex"' not in html
    assert "cdn" not in html.lower() or "jsdelivr" not in html.lower()
    for png in sorted((ROOT / "sim" / "figures").glob("*.png")):
        served = site / "figures" / png.name
        assert served.is_file() and filecmp.cmp(png, served, shallow=False), png.name
        assert f'src="figures/{png.name}"' in (site / "benchmarks.html").read_text()


def test_strict_build_fails_on_a_broken_link(tmp_path):
    """The strict build can fail: a copy of the site's sources with one link to a missing page and
    one to a missing anchor is refused, naming both."""
    for name in ("docs", "sim", "problems", "cdsm_casadi"):
        if name == "docs":
            shutil.copytree(ROOT / name, tmp_path / name)
        else:
            (tmp_path / name).symlink_to(ROOT / name)
    shutil.copy(ROOT / "mkdocs.yml", tmp_path / "mkdocs.yml")
    index = tmp_path / "docs" / "index.md"
    index.write_text(index.read_text() + "\n[gone](no-such-page.md) and [nowhere](method.md#no-such-anchor)\n")
    proc = build(tmp_path / "mkdocs.yml", tmp_path / "site")
    assert proc.returncode != 0
    assert "no-such-page.md" in proc.stderr and "no-such-anchor" in proc.stderr, proc.stderr[-4000:]


def test_method_page_renders_in_chromium(site, tmp_path):
    pytest.importorskip("PIL", reason="Pillow (a matplotlib dependency) reads the screenshot")
    from PIL import Image
    from cdsm_casadi.sim._chromium import ChromiumNotFound, find_chromium, screenshot
    try:
        find_chromium()
    except ChromiumNotFound as exc:
        pytest.skip(f"no Chromium: {exc}")
    w, h = 1280, 1400
    png = screenshot(site / "method.html", tmp_path / "method.png", size=(w, h), budget_ms=3000, timeout_s=90)
    im = np.asarray(Image.open(png).convert("RGB")).astype(int)

    def near(rgb, tol=24):
        return np.all(np.abs(im - np.array(rgb)) < tol, axis=-1)
    # Material's header bar in the indigo primary colour (#3f51b5) spans the top of the page
    header = near((0x3F, 0x51, 0xB5))
    assert header[:40].mean() > 0.8, f"header share of the top 40 rows: {header[:40].mean():.2f}"
    assert header[200:].mean() < 0.01, "the primary colour fills the page: no content rendered"
    # the page is not blank: a white background with dark text in the content column
    body = im[80:, 300:1000]
    white = np.all(body > 245, axis=-1).mean()
    dark = np.all(body < 110, axis=-1).mean()
    assert white > 0.6 and dark > 0.005, f"white {white:.3f}, dark text {dark:.4f}"
    # text on many rows (paragraphs and equations down the page), not a single line
    rows = np.flatnonzero(np.all(body < 110, axis=-1).any(axis=1))
    assert rows.size > 200 and rows.max() - rows.min() > 0.6 * (h - 80), (rows.size, rows.min(), rows.max())


def test_ci_runs_the_readmes_test_command():
    """``.ci/run`` runs the README's test command, read from README.md with its own pattern, and
    that command installs the docs extra (so CI builds this site)."""
    import re
    ci = (ROOT / ".ci" / "run").read_text()
    pattern = re.search(r"^TEST_COMMAND_RE='([^']+)'$", ci, re.M).group(1)
    found = subprocess.run(["grep", "-m1", "-oE", pattern, str(ROOT / "README.md")], capture_output=True, text=True)
    assert found.returncode == 0, "README.md has no test command .ci/run would run"
    cmd = found.stdout.strip()
    extras = re.search(r'\.\[([a-z,]+)\]', cmd).group(1).split(",")
    assert {"test", "data", "sim", "docs"} <= set(extras), cmd
    assert 'eval "$cmd"' in ci
