"""A griffe extension: the reStructuredText of the docstrings as the Markdown mkdocstrings renders.

The docstrings are numpydoc with the Sphinx roles and directives that read well in
``help()``.  This extension rewrites, once the packages are loaded:

- ``:class:`~a.b.C```, ``:func:``, ``:meth:``, ``:attr:``, ``:mod:``, ``:data:`` into
  autorefs cross-references ``[`C`][a.b.C]``; a name is resolved in the scope of the object
  whose docstring holds it, then followed to the object's own page (an alias of
  ``convexmpc.LMPC`` links to ``convexmpc.control.lmpc.LMPC``).  A name of this project that
  does not resolve is left as a reference, so ``mkdocs build --strict`` fails on it; names of
  other packages (numpy, OSQP, ...) become inline code;
- ``.. math::`` blocks and ``:math:`` roles into KaTeX (``$$ ... $$``, ``$ ... $``);
- simple reStructuredText tables into Markdown tables;
- ``#:`` comments above a module or class attribute into that attribute's docstring.
"""

from __future__ import annotations

import builtins
import re
import sys
from pathlib import Path
from typing import Any

import griffe

OWN_ROOTS = ("convexmpc", "plants", "nn")
#: special methods that are no part of what a reader uses
_HIDDEN_DUNDERS = {
    "__post_init__",
    "__eq__",
    "__hash__",
    "__reduce__",
    "__repr__",
    "__str__",
    "__getstate__",
    "__setstate__",
    "__init_subclass__",
    "__class_getitem__",
    "__copy__",
    "__deepcopy__",
}
#: names that are not the project's: built-ins and the standard library
_EXTERNAL = set(dir(builtins)) | set(sys.stdlib_module_names)

_ROLE = re.compile(r":(?:py:)?(class|func|meth|attr|mod|data|obj|exc):`(~?)([^`<]+?)`")
_MATH_ROLE = re.compile(r":math:`([^`]+)`")
_LINK = re.compile(r"`([^`<]+?)\s*<(https?://[^>]+)>`__?")


def _lookup(collection: Any, path: str) -> Any:
    """The object at a dotted ``path``, walking members and following aliases; None if absent."""
    parts = path.split(".")
    try:
        obj = collection[parts[0]]
    except KeyError:
        return None
    for part in parts[1:]:
        try:
            if obj.is_alias:
                obj = obj.final_target
            obj = obj.all_members[part] if obj.is_class else obj.members[part]
        except (KeyError, griffe.AliasResolutionError, griffe.CyclicAliasError, AttributeError):
            return None
    try:
        return obj.final_target if obj.is_alias else obj
    except (griffe.AliasResolutionError, griffe.CyclicAliasError):
        return None


def _resolve(collection: Any, scope: Any, name: str) -> str | None:
    """The canonical path of ``name`` as written in the docstring of ``scope``."""
    if name.split(".")[0] in OWN_ROOTS:
        found = _lookup(collection, name)
        return found.path if found is not None else None
    head, _, rest = name.partition(".")
    obj = scope
    while obj is not None:
        if head == obj.name and obj.is_class:
            base = obj.path
        elif obj.is_class and head in obj.all_members:
            base = f"{obj.path}.{head}"
        else:
            try:
                base = obj.resolve(head)
            except (griffe.NameResolutionError, AttributeError, KeyError):
                base = None
        if base is not None:
            if base.split(".")[0] not in OWN_ROOTS:
                return "external:" + base
            found = _lookup(collection, base + ("." + rest if rest else ""))
            if found is not None:
                return found.path
        obj = obj.parent
    return None


def _is_public(collection: Any, path: str) -> bool:
    """True if every object along ``path`` is public (so it has a place in the reference)."""
    parts = path.split(".")
    for n in range(2, len(parts) + 1):
        obj = _lookup(collection, ".".join(parts[:n]))
        if obj is None:
            return False
        if obj.is_module:
            if parts[n - 1].startswith("_") and parts[n - 1] != "__init__":
                return False
            continue
        if not obj.is_public:
            return False
    return True


def _roles(text: str, collection: Any, scope: Any) -> str:
    def repl(m: re.Match[str]) -> str:
        _, tilde, name = m.groups()
        name = name.strip()
        title = name.split(".")[-1] if tilde else name
        if m.group(1) in ("meth", "func") and not title.endswith(")"):
            title += "()"
        target = _resolve(collection, scope, name.rstrip("()"))
        if target is None and name.split(".")[0] in _EXTERNAL:
            return f"`{title}`"
        if target is None:
            if name.split(".")[0] in OWN_ROOTS or "." not in name:
                return f"[`{title}`][{name}]"  # unresolved: autorefs reports it
            return f"`{title}`"
        if target.startswith("external:"):
            return f"`{title}`"
        if not _is_public(collection, target):
            return f"`{title}`"  # a private helper: named, not linked
        return f"[`{title}`][{target}]"

    return _ROLE.sub(repl, text)


def _math_blocks(text: str) -> str:
    lines = text.splitlines()
    out: list[str] = []
    i = 0
    while i < len(lines):
        line = lines[i]
        m = re.match(r"^(\s*)\.\. math::\s*(.*)$", line)
        if not m:
            out.append(line)
            i += 1
            continue
        indent, inline = m.groups()
        body: list[str] = [inline] if inline else []
        i += 1
        while i < len(lines) and (not lines[i].strip() or len(lines[i]) - len(lines[i].lstrip()) > len(indent)):
            body.append(lines[i].strip())
            i += 1
        while body and not body[-1]:
            body.pop()
        chunks: list[list[str]] = [[]]
        for b in body:
            if b:
                chunks[-1].append(b)
            elif chunks[-1]:
                chunks.append([])
        for chunk in chunks:
            if chunk:
                out += [indent + "$$", *(indent + c for c in chunk), indent + "$$", ""]
    return "\n".join(out)


def _cells(line: str, spans: list[tuple[int, int]]) -> list[str]:
    """The cells of one row of a simple table, cut at the columns' starts."""
    found = []
    for n, (a, _b) in enumerate(spans):
        end = spans[n + 1][0] if n + 1 < len(spans) else len(line)
        found.append(line[a:end].strip())
    return found


def _tables(text: str) -> str:
    """Simple reStructuredText tables (``===  ===`` borders) as Markdown tables."""
    lines = text.splitlines()
    out: list[str] = []
    i = 0
    border = re.compile(r"^(\s*)(=+)( +=+)+\s*$")
    while i < len(lines):
        m = border.match(lines[i])
        if not m:
            out.append(lines[i])
            i += 1
            continue
        indent = m.group(1)
        spans = [(s.start(), s.end()) for s in re.finditer(r"=+", lines[i])]
        j = i + 1
        rows: list[list[str]] = []
        header: list[str] | None = None
        while j < len(lines) and not border.match(lines[j]):
            j += 1
        header_rows = lines[i + 1 : j]
        k = j + 1
        while k < len(lines) and not border.match(lines[k]):
            k += 1
        body_rows = lines[j + 1 : k]

        header = _cells(header_rows[0], spans) if header_rows else [""] * len(spans)
        for line in body_rows:
            if not line.strip():
                continue
            c = _cells(line, spans)
            if rows and not c[0]:
                rows[-1] = [(p + " " + q).strip() for p, q in zip(rows[-1], c, strict=True)]
            else:
                rows.append(c)
        esc = [[cell.replace("|", "\\|") for cell in r] for r in [header, *rows]]
        out.append(indent + "| " + " | ".join(esc[0]) + " |")
        out.append(indent + "|" + "|".join(["---"] * len(spans)) + "|")
        out += [indent + "| " + " | ".join(r) + " |" for r in esc[1:]]
        i = k + 1
    return "\n".join(out)


def convert(text: str, collection: Any, scope: Any) -> str:
    """The Markdown of one docstring."""
    text = _math_blocks(text)
    text = _tables(text)
    text = _MATH_ROLE.sub(lambda m: "$" + m.group(1) + "$", text)
    text = _LINK.sub(lambda m: f"[{m.group(1).strip()}]({m.group(2)})", text)
    return _roles(text, collection, scope)


def _comment_doc(obj: Any) -> str | None:
    """The ``#:`` comment lines just above an attribute, if any."""
    if obj.filepath is None or obj.lineno is None or isinstance(obj.filepath, list):
        return None
    source = Path(obj.filepath).read_text(encoding="utf-8").splitlines()
    found: list[str] = []
    n = obj.lineno - 2
    while n >= 0 and source[n].strip().startswith("#:"):
        found.insert(0, source[n].strip()[2:].strip())
        n -= 1
    return " ".join(found) if found else None


class RstToMarkdown(griffe.Extension):
    """Rewrite the docstrings of the project's packages (see the module docstring)."""

    def __init__(self) -> None:
        super().__init__()
        self._loading = False
        self._done: set[str] = set()

    def on_package(self, *, pkg: griffe.Module, loader: griffe.GriffeLoader, **kwargs: Any) -> None:
        """Once all of the project's packages are loaded, convert each one's docstrings."""
        if self._loading:
            return
        self._loading = True
        try:
            for root in OWN_ROOTS:
                if root not in loader.modules_collection:
                    loader.load(root)
        finally:
            self._loading = False
        collection = loader.modules_collection
        for root in OWN_ROOTS:
            if root not in self._done and root in collection:
                self._done.add(root)
                self._hide(collection[root], set())
                self._walk(collection[root], collection, set())

    def _hide(self, obj: Any, seen: set[str]) -> None:
        """Leave the special methods of the data model (``__eq__``, ``__post_init__``, ...) out of the pages."""
        if obj.path in seen:
            return
        seen.add(obj.path)
        for name, member in obj.members.items():
            if member.is_alias:
                continue
            if member.is_function and name in _HIDDEN_DUNDERS:
                member.public = False
            self._hide(member, seen)

    def _walk(self, obj: Any, collection: Any, seen: set[str]) -> None:
        if obj.path in seen:
            return
        seen.add(obj.path)
        if obj.is_attribute and obj.docstring is None:
            doc = _comment_doc(obj)
            if doc:
                obj.docstring = griffe.Docstring(doc, parent=obj)
        if obj.docstring is not None:
            obj.docstring.value = convert(obj.docstring.value, collection, obj)
        for member in obj.members.values():
            if not member.is_alias:
                self._walk(member, collection, seen)
