"""A Griffe extension (``mkdocs.yml`` → mkdocstrings → ``extensions``): the library's docstrings as
the API pages parse them, without rewriting the docstrings themselves.

The library writes reStructuredText-ish docstrings (STYLE.md: "one docstring style that states
array shapes", ``x : (3,) array, unit vector``): parameters as ``name : what`` lines, often with
no ``Parameters`` header, prose after them, and Sphinx roles (``:func:`~a.b```). Griffe's numpy
parser reads ``name : type``, so before parsing each docstring is rewritten:

* Sphinx roles → code spans (``:func:`~a.b``` → ```b```, ``:mod:`a.b``` → ```a.b```);
* ``name : what`` lines whose first name is a parameter of the signature (or any such line in a
  ``Parameters`` section), with their indented continuation lines, are gathered into one numpy
  ``Parameters`` section at the end, ``what`` as the description (``name`` alone on its line);
  the prose between and after them stays where it was;
* in ``Returns`` / ``Raises`` sections ``a : b`` becomes ``a`` with ``b`` as its description.

A parameter documented but absent from the signature still fails the strict build (Griffe's
``warn_unknown_params``), so the documented names cannot drift from the code.
"""
from __future__ import annotations

import re

from griffe import Extension

ROLE = re.compile(r":(?:py:)?(?:func|meth|class|mod|data|attr|obj|exc|const|ref|term):`(~?)([^`]+)`")
ITEM = re.compile(r"^(\*{0,2}[A-Za-z_]\w*(?:, \*{0,2}[A-Za-z_]\w*)*) : ?(.*)$")
PARAM_HEADERS = {"Parameters", "Other Parameters", "Arguments", "Args"}
NAMED_HEADERS = {"Returns", "Yields", "Raises", "Warns"}


def _role(m: re.Match) -> str:
    target = m.group(2)
    return f"`{target.rsplit('.', 1)[-1] if m.group(1) else target}`"


def _is_header(lines, i) -> str | None:
    if i + 1 < len(lines) and re.fullmatch(r"-{3,}", lines[i + 1].strip() or "x") and lines[i].strip():
        return lines[i].strip()
    return None


def rewrite(text: str, names: set[str]) -> str:
    """The docstring ``text`` rewritten as the module docstring says; ``names``: the signature's."""
    text = ROLE.sub(_role, text)
    lines = text.split("\n")
    out: list[str] = []
    params: list[str] = []
    section = None
    i = 0
    while i < len(lines):
        line = lines[i]
        header = _is_header(lines, i)
        if header is not None:
            if header in PARAM_HEADERS:
                section = "params"
                i += 2
                continue
            section = "named" if header in NAMED_HEADERS else None
            out += lines[i:i + 2]
            i += 2
            continue
        m = ITEM.match(line)
        first = m.group(1).split(", ")[0].lstrip("*") if m else None
        if m and (section == "params" or (section is None and first in names)):
            item = [m.group(1)] + ([f"    {m.group(2)}"] if m.group(2) else [])
            i += 1
            while i < len(lines) and lines[i].startswith(" ") and lines[i].strip():
                item.append("    " + lines[i].strip())
                i += 1
            params += item
            continue
        if m and section == "named":
            out += [m.group(1)] + ([f"    {m.group(2)}"] if m.group(2) else [])
            i += 1
            continue
        if line.strip() and not line.startswith(" ") and section == "params":
            section = None                       # prose after a Parameters section: left in place
        out.append(line)
        i += 1
    if params:
        while out and not out[-1].strip():
            out.pop()
        out += ["", "Parameters", "----------", *params]
    return "\n".join(out)


def _signature_names(obj) -> set[str]:
    try:
        params = obj.parameters
    except Exception:                            # not a function or class, or no signature
        return set()
    return {p.name for p in params} - {"self", "cls"}


class LibraryDocstrings(Extension):
    """Rewrites every docstring of the loaded package once it is loaded (see the module docstring)."""

    def on_package(self, *, pkg, **kwargs) -> None:
        seen = set()
        stack = [pkg]
        while stack:
            obj = stack.pop()
            if id(obj) in seen:
                continue
            seen.add(id(obj))
            if obj.docstring is not None:
                obj.docstring.value = rewrite(obj.docstring.value, _signature_names(obj))
            stack += [m for m in obj.members.values() if not m.is_alias]
