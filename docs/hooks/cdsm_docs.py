"""MkDocs hooks of the documentation site (``mkdocs.yml`` → ``hooks:``).

Three things are made at build time, so that none of them can drift from the code:

* ``cli.md``: the ``cdsm`` command's page, generated from the argument parser
  (``cdsm_casadi.frontends.cli.build_parser``): every subcommand, its description, its usage line
  and a table of its arguments (flags, metavar or choices, default, help).
* ``figures/*.png``: the figures the benchmark pages show, served from where the code writes
  them (``sim/figures/``), not copied into ``docs/``.
* math: ``$...$`` and ``$$...$$`` (``pymdownx.arithmatex``, generic mode) converted to MathML
  with ``latex2mathml``, which browsers render natively: no JavaScript, no CDN, the site builds
  and renders offline.

Not part of the package: run by ``mkdocs build`` / ``mkdocs serve`` only (the ``docs`` extra).
"""
from __future__ import annotations

import argparse
import html
import re
from pathlib import Path

from mkdocs.structure.files import File

#: folders outside ``docs/`` whose figures the site serves (relative to ``mkdocs.yml``) → URL folder
FIGURES = {"sim/figures": "figures"}


# -- the CLI page ----------------------------------------------------------------------------------
def _subcommands(parser: argparse.ArgumentParser):
    """(name, parser, help) of the parser's subcommands, in the order they were added."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            helps = {a.dest: a.help for a in action._choices_actions}
            for name, sub in action.choices.items():
                yield name, sub, helps.get(name)


def walk(parser: argparse.ArgumentParser, path=("cdsm",)):
    """Every (command path, parser, help) of the tree, depth first, the root first."""
    yield path, parser, None
    for name, sub, help_ in _subcommands(parser):
        for p, q, h in walk(sub, path + (name,)):
            yield p, q, (help_ if q is sub else h)


def documented_actions(parser: argparse.ArgumentParser):
    """The parser's arguments a user can pass (not ``--help``, not suppressed, not subcommands)."""
    return [a for a in parser._actions
            if not isinstance(a, (argparse._HelpAction, argparse._SubParsersAction))
            and a.help is not argparse.SUPPRESS]


def _expand(parser, action) -> str:
    """The help text as ``--help`` prints it (``%(default)s`` and friends expanded)."""
    if not action.help:
        return ""
    return parser._get_formatter()._expand_help(action)


def _cell(text: str) -> str:
    return html.escape(text, quote=False)


def _arg_row(parser, action) -> str:
    names = ", ".join(action.option_strings) if action.option_strings else action.dest
    if action.option_strings and action.nargs != 0:
        meta = action.metavar if action.metavar is not None else (
            "{" + ",".join(map(str, action.choices)) + "}" if action.choices else action.dest.upper())
    elif not action.option_strings:
        meta = action.metavar or ""
        if action.nargs in ("+", "*"):
            meta = (meta or action.dest) + " …"
    else:
        meta = ""
    default = "" if action.default in (None, False, argparse.SUPPRESS) or action.required else repr(action.default)
    if action.required and action.option_strings:
        default = "required"
    return (f"<tr><td><code>{_cell(names)}</code></td><td><code>{_cell(str(meta))}</code></td>"
            f"<td>{_cell(default)}</td><td>{_cell(_expand(parser, action))}</td></tr>")


def _usage(parser) -> str:
    text = parser.format_usage().strip()
    return text[len("usage: "):] if text.startswith("usage: ") else text


def cli_markdown(parser: argparse.ArgumentParser | None = None) -> str:
    """The CLI page's Markdown, generated from the parser."""
    if parser is None:
        from cdsm_casadi.frontends.cli import build_parser
        parser = build_parser()
    out = ["# The `cdsm` command", "",
           "Generated from the argument parser (`cdsm_casadi.frontends.cli.build_parser`) each time "
           "the site is built, so it lists exactly what `cdsm … --help` accepts. "
           "`cdsm sim` needs the `sim` extra; where it is not installed the page shows its stub.", ""]
    for path, sub, help_ in walk(parser):
        depth = min(len(path) + 1, 4) if len(path) > 1 else 2
        title = " ".join(path)
        out += [f"{'#' * depth} {title}" if len(path) > 1 else "## cdsm", ""]
        if len(path) == 1:
            desc = sub.description or ""
            out += ["```text", desc.rstrip(), "```", ""]
        else:
            text = sub.description or help_ or ""
            if text:
                out += [_cell(" ".join(text.split())), ""]
        out += ["```text", _usage(sub), "```", ""]
        actions = documented_actions(sub)
        if actions:
            out += ['<table class="cdsm-cli"><thead><tr><th>argument</th><th>value</th><th>default</th>'
                    "<th>what</th></tr></thead><tbody>"]
            out += [_arg_row(sub, a) for a in actions]
            out += ["</tbody></table>", ""]
    return "\n".join(out) + "\n"


# -- math: arithmatex's generic output → MathML -------------------------------------------------------
_INLINE = re.compile(r'<span class="arithmatex">\\\((.*?)\\\)</span>', re.S)
_BLOCK = re.compile(r'<div class="arithmatex">\\\[(.*?)\\\]</div>', re.S)


def _mathml(tex: str, display: str) -> str:
    from latex2mathml.converter import convert
    return convert(html.unescape(tex).strip(), display=display)


def math_to_mathml(text: str) -> str:
    text = _BLOCK.sub(lambda m: f'<div class="cdsm-math">{_mathml(m.group(1), "block")}</div>', text)
    return _INLINE.sub(lambda m: _mathml(m.group(1), "inline"), text)


# -- hooks ---------------------------------------------------------------------------------------------
def on_files(files, config):
    files.append(File.generated(config, "cli.md", content=cli_markdown()))
    root = Path(config["config_file_path"]).resolve().parent
    for src, dest in FIGURES.items():
        for png in sorted((root / src).glob("*.png")):
            files.append(File.generated(config, f"{dest}/{png.name}", abs_src_path=str(png)))
    return files


def on_page_content(html_text, page, config, files):
    return math_to_mathml(html_text)
