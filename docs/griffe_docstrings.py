"""Griffe extension for the API reference (loaded by mkdocs.yml; not part of the site).

The code's Google-style docstrings follow two habits that griffe's Google parser does not
know; this extension rewrites the docstring text before it is parsed, so that the rendered
reference shows each parameter with its type and the build stays warning-free:

* grouped entries, ``source, target: (N, C) points`` in ``Args:`` (and ``Attributes:``)
  sections, become one entry per name with the same description. Every name is still
  checked against the signature, so a misspelt parameter still fails ``mkdocs build --strict``;
* Sphinx roles (``:func:`knn_points```, ``:class:`~lidarreg.swin.PointSwinStage```) become
  inline code (``~`` keeps the last component, as Sphinx does);
* ``[, range] [, mask]`` (optional parts, or ``a[i][j]`` indexing) outside code is not a
  reference-style link: the second bracket is escaped, so autorefs does not look for a
  cross-reference target named ``, mask``;
* reST's ``Data flow::`` before an indented block becomes ``Data flow:`` (the block is
  rendered as code either way);
* an attribute without a docstring gets the ``#:`` comment lines right above its
  assignment (Sphinx's convention, used for the module constants) as its docstring;
* module constants assigned together, ``A, B = 2.0, 5.0``, are attributes of the module
  (griffe records only single-target assignments), each with the ``#:`` comment above.
"""

from __future__ import annotations

import ast
import re
from typing import Any

import griffe

_PARAM_SECTIONS = {
    "args",
    "arguments",
    "params",
    "parameters",
    "keyword args",
    "keyword arguments",
    "other args",
    "other arguments",
    "other params",
    "other parameters",
    "attributes",
}
_SECTION = re.compile(r"^(?P<indent>\s*)(?P<title>[A-Za-z][A-Za-z ]*):\s*$")
_NAME = r"\*{0,2}[A-Za-z_]\w*"
_GROUPED = re.compile(rf"^(?P<indent>\s*)(?P<names>{_NAME}(?:\s*,\s*{_NAME})+)\s*(?P<type>\([^)]*\))?\s*:(?P<rest>.*)$")
_ROLE = re.compile(r":(?:py:)?(?:func|class|meth|mod|data|attr|exc|obj|const|type):`(?P<tilde>~?)(?P<target>[^`]+)`")


def _role(match: re.Match) -> str:
    target = match["target"]
    if match["tilde"]:
        target = target.rsplit(".", 1)[-1]
    return f"`{target}`"


def _indent(line: str) -> int:
    return len(line) - len(line.lstrip())


def expand_grouped_entries(text: str) -> str:
    """``a, b: desc`` in parameter-like sections -> ``a: desc`` and ``b: desc``."""
    lines = text.split("\n")
    out: list[str] = []
    i = 0
    section_indent: int | None = None  # indent of the current parameter section's title
    while i < len(lines):
        line = lines[i]
        header = _SECTION.match(line)
        if header and (section_indent is None or _indent(line) <= section_indent):
            section_indent = _indent(line) if header["title"].strip().lower() in _PARAM_SECTIONS else None
            out.append(line)
            i += 1
            continue
        if section_indent is not None and line.strip() and _indent(line) <= section_indent:
            section_indent = None  # the section ended
        grouped = _GROUPED.match(line) if section_indent is not None else None
        if grouped is None or _indent(line) <= section_indent:
            out.append(line)
            i += 1
            continue
        # the entry and its continuation lines (indented deeper than the entry)
        entry_indent = _indent(line)
        j = i + 1
        while j < len(lines) and (not lines[j].strip() or _indent(lines[j]) > entry_indent):
            j += 1
        while j > i + 1 and not lines[j - 1].strip():
            j -= 1  # trailing blank lines belong to what follows
        continuation = lines[i + 1 : j]
        kind = f" {grouped['type']}" if grouped["type"] else ""
        for name in re.split(r"\s*,\s*", grouped["names"].strip()):
            out.append(f"{grouped['indent']}{name}{kind}:{grouped['rest']}")
            out.extend(continuation)
        i = j
    return "\n".join(out)


_CODE_SPAN = re.compile(r"(`+).*?\1")
_REFERENCE_LINK = re.compile(r"\](\s?)\[")


def escape_reference_links(text: str) -> str:
    """``][`` / ``] [`` outside code spans, fenced blocks and doctests -> ``]\\[``."""
    out = []
    fenced = False
    for line in text.split("\n"):
        stripped = line.lstrip()
        if stripped.startswith(("```", "~~~")):
            fenced = not fenced
        if fenced or stripped.startswith((">>>", "...")) or "[" not in line:
            out.append(line)
            continue
        pieces, last = [], 0
        for span in _CODE_SPAN.finditer(line):
            pieces.append(_REFERENCE_LINK.sub(r"]\1\\[", line[last : span.start()]))
            pieces.append(span.group(0))
            last = span.end()
        pieces.append(_REFERENCE_LINK.sub(r"]\1\\[", line[last:]))
        out.append("".join(pieces))
    return "\n".join(out)


_LITERAL_MARKER = re.compile(r"(\S)\s*::[ \t]*$", flags=re.M)


def rewrite_docstring(text: str) -> str:
    # reST's "text::" before an indented literal block: markdown shows the block as code already
    text = _LITERAL_MARKER.sub(r"\1:", text)
    return escape_reference_links(expand_grouped_entries(_ROLE.sub(_role, text)))


def comment_docstring(obj: griffe.Object) -> tuple[str, int] | None:
    """The ``#:`` comment block right above an attribute's first line, and its line."""
    if obj.lineno is None or obj.filepath is None or isinstance(obj.filepath, list):
        return None
    try:
        lines = obj.lines_collection[obj.filepath]
    except KeyError:
        return None
    i = obj.lineno - 2  # 0-based index of the line above the assignment
    block: list[str] = []
    while i >= 0 and lines[i].lstrip().startswith("#:"):
        block.insert(0, lines[i].lstrip()[2:].strip())
        i -= 1
    return ("\n".join(block), i + 2) if block else None


def tuple_constants(module: ast.Module) -> list[tuple[str, ast.expr, ast.Assign]]:
    """``(name, value, statement)`` of each ``A, B = a, b`` at the top level of ``module``."""
    found = []
    for stmt in module.body:
        if not (isinstance(stmt, ast.Assign) and len(stmt.targets) == 1):
            continue
        target, value = stmt.targets[0], stmt.value
        if (
            isinstance(target, ast.Tuple)
            and isinstance(value, ast.Tuple)
            and len(target.elts) == len(value.elts)
            and all(isinstance(elt, ast.Name) for elt in target.elts)
        ):
            found.extend((elt.id, val, stmt) for elt, val in zip(target.elts, value.elts))
    return found


class LidarregDocstrings(griffe.Extension):
    """Applies the rewrites above to every object of the loaded packages."""

    def on_module_members(self, *, node: Any, mod: griffe.Module, **kwargs: Any) -> None:
        if not isinstance(node, ast.Module):
            return  # a dynamically inspected module: its attributes are there already
        for name, value, stmt in tuple_constants(node):
            if name not in mod.members:
                mod.set_member(
                    name,
                    griffe.Attribute(name, lineno=stmt.lineno, endlineno=stmt.end_lineno, value=ast.unparse(value)),
                )
                mod.members[name].labels.add("module-attribute")

    def on_object(self, *, obj: griffe.Object, loader: griffe.GriffeLoader | None = None, **kwargs: Any) -> None:
        if obj.is_alias:
            return
        if obj.docstring is None and obj.is_attribute:
            found = comment_docstring(obj)
            if found is not None:
                text, lineno = found
                parser = loader.docstring_parser if loader is not None else None
                options = loader.docstring_options if loader is not None else None
                obj.docstring = griffe.Docstring(
                    text, lineno=lineno, endlineno=obj.lineno - 1, parent=obj, parser=parser, parser_options=options
                )
        if obj.docstring is not None:
            obj.docstring.value = rewrite_docstring(obj.docstring.value)

    def on_package(self, *, pkg: griffe.Module, loader: griffe.GriffeLoader | None = None, **kwargs: Any) -> None:
        # the top-level package itself is not passed to on_object
        self.on_object(obj=pkg, loader=loader)
