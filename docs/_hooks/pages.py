"""mkdocs hook: the generated pages of the site.

- ``reference/<package>.md``: one page per public package of the API reference, made from
  the package tree on disk (no import): the package's docstring, a table of the names it
  exports (``__all__``) linked to where they are documented, then every public module of
  the package with its ``__all__`` (a module added later gets its section without an
  edit here);
- ``notebooks/<name>.md``: each teaching notebook (a jupytext percent file in
  ``notebooks/``) as a page: its Markdown cells as text, its code cells as code, and the
  outputs of the copy that ``tests/test_notebooks.py`` executed (``build/notebooks/``) when
  that copy is of the same source; otherwise the page says how to see them.
"""

from __future__ import annotations

import ast
import base64
import hashlib
import json
import logging
from pathlib import Path
from typing import Any

from mkdocs.structure.files import File, Files

log = logging.getLogger("mkdocs.hooks.pages")

ROOT = Path(__file__).resolve().parents[2]

#: package -> the page title; the order of the reference section
PACKAGES = {
    "convexmpc": "convexmpc (top level)",
    "convexmpc.model": "convexmpc.model",
    "convexmpc.control": "convexmpc.control",
    "convexmpc.estimation": "convexmpc.estimation",
    "convexmpc.targets": "convexmpc.targets",
    "convexmpc.qp": "convexmpc.qp",
    "convexmpc.sim": "convexmpc.sim",
    "convexmpc.study": "convexmpc.study",
    "plants": "plants",
    "plants.fmu": "plants.fmu",
    "nn": "nn",
}

#: modules whose docstring declares them private to another module (documented there)
PRIVATE_MODULES = {"plants.fine_core"}

#: top-level modules of convexmpc documented on the page of the top-level package
TOP_MODULES = ("convexmpc.errors", "convexmpc.io", "convexmpc.processes", "convexmpc.validation")

NOTEBOOKS = ROOT / "notebooks"
EXAMPLES = ROOT / "examples"
EXECUTED = ROOT / "build" / "notebooks"


def _module_path(name: str) -> Path:
    p = ROOT.joinpath(*name.split("."))
    return p / "__init__.py" if p.is_dir() else p.with_suffix(".py")


def _all_of(path: Path) -> list[str] | None:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and t.id == "__all__" for t in node.targets):
            return [ast.literal_eval(e) for e in node.value.elts]  # type: ignore[attr-defined]
    return None


def public_modules(package: str) -> list[str]:
    """The public modules directly in ``package`` (not subpackages with a page of their own)."""
    folder = ROOT.joinpath(*package.split("."))
    out = []
    for f in sorted(folder.glob("*.py")):
        if f.name.startswith("_"):
            continue
        name = f"{package}.{f.stem}"
        if name not in PRIVATE_MODULES:
            out.append(name)
    return out


def reference_page(package: str) -> str:
    """The Markdown of the reference page of ``package``."""
    lines = [f"# `{package}`", "", f"::: {package}", "    options:", "      members: false", "      show_root_heading: false", ""]
    exported = _all_of(_module_path(package)) or []
    modules = public_modules(package)
    if package == "convexmpc":
        modules = list(TOP_MODULES)
    if exported:
        lines += [f"Importable from `{package}`:", "", "| name | documented in |", "|---|---|"]
        src = _module_path(package).read_text(encoding="utf-8")
        for name in exported:
            where = _defining_module(src, name) or package
            target = f"{where}.{name}" if where != package or name not in _defined_names(src) else f"{package}.{name}"
            lines.append(f"| [`{name}`][{target}] | `{where}` |")
        lines.append("")
    for mod in modules:
        lines += [f"::: {mod}", "    options:", "      heading_level: 2", ""]
    sub = [p for p in PACKAGES if p.startswith(package + ".") and p.count(".") == package.count(".") + 1]
    if sub:
        lines += ["Subpackages: " + ", ".join(f"[`{p}`]({p}.md)" for p in sub), ""]
    return "\n".join(lines)


def _defined_names(src: str) -> set[str]:
    tree = ast.parse(src)
    names: set[str] = set()
    for node in tree.body:
        if isinstance(node, (ast.ClassDef, ast.FunctionDef)):
            names.add(node.name)
    return names


def _defining_module(src: str, name: str) -> str | None:
    """Where a package's ``__init__`` imports ``name`` from (its ``_EXPORTS`` or its imports)."""
    tree = ast.parse(src)
    for node in ast.walk(tree):
        if isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and t.id == "_EXPORTS" for t in node.targets):
            exports = ast.literal_eval(node.value)
            if name in exports:
                return str(exports[name])
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and any((a.asname or a.name) == name for a in node.names):
            return node.module
    return None


# ---- notebooks ------------------------------------------------------------------------------
def source_hash(path: Path) -> str:
    """The hash of a notebook's source that the executed copy records."""
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _outputs(cell: dict[str, Any], page_dir: str, files: list[tuple[str, bytes]], stem: str, n: int) -> list[str]:
    out: list[str] = []
    for k, o in enumerate(cell.get("outputs", [])):
        kind = o.get("output_type")
        if kind == "stream":
            text = "".join(o.get("text", ""))
            out += ["```text", text.rstrip("\n"), "```", ""]
        elif kind in ("execute_result", "display_data"):
            data = o.get("data", {})
            if "image/png" in data:
                name = f"{stem}_{n}_{k}.png"
                files.append((f"{page_dir}/{name}", base64.b64decode(data["image/png"])))
                out += [f"![output of cell {n}]({name})", ""]
            elif "text/plain" in data:
                out += ["```text", "".join(data["text/plain"]).rstrip("\n"), "```", ""]
        elif kind == "error":
            out += ["```text", f"{o.get('ename')}: {o.get('evalue')}", "```", ""]
    return out


def notebook_page(path: Path, files: list[tuple[str, bytes]]) -> str:
    """The Markdown page of one jupytext notebook."""
    import jupytext

    nb = jupytext.read(path)
    executed = EXECUTED / (path.stem + ".ipynb")
    with_outputs = False
    if executed.exists():
        ran = json.loads(executed.read_text(encoding="utf-8"))
        if ran.get("metadata", {}).get("convexmpc_source_sha256") == source_hash(path):
            nb_cells = ran["cells"]
            with_outputs = True
    if not with_outputs:
        nb_cells = [dict(c) for c in nb.cells]
    lines: list[str] = []
    note = (
        f'!!! info "Run it yourself"\n    `jupyter lab notebooks/{path.name}` (jupytext opens the `.py` file as a notebook), '
        f"or `python notebooks/{path.name}`."
    )
    first = True
    for n, cell in enumerate(nb_cells):
        src = cell["source"] if isinstance(cell["source"], str) else "".join(cell["source"])
        if cell["cell_type"] == "markdown":
            lines += [src, ""]
            if first:
                lines += [note, ""]
                seconds = ran.get("metadata", {}).get("convexmpc_seconds") if with_outputs else None
                if seconds is not None:
                    lines += [f"*The outputs below are from an execution of this notebook that took {seconds:.0f} s.*", ""]
                if not with_outputs:
                    lines += [
                        '!!! note "Outputs"',
                        "    This page shows the code without its outputs: `python -m pytest tests/test_notebooks.py` "
                        "executes the notebooks and the next `mkdocs build` shows them.",
                        "",
                    ]
                first = False
        elif cell["cell_type"] == "code":
            lines += ["```python", src, "```", ""]
            lines += _outputs(cell, "notebooks", files, path.stem, n)
    return "\n".join(lines)


def example_page(path: Path) -> str:
    """The page of one example script: its docstring as text, then the script."""
    src = path.read_text(encoding="utf-8")
    doc = ast.get_docstring(ast.parse(src)) or path.stem
    title, _, rest = doc.partition("\n")
    return "\n".join(
        [
            f"# {title.strip()}",
            "",
            rest.strip(),
            "",
            f"`python examples/{path.name}` (from the repository root)",
            "",
            "```python",
            src.rstrip("\n"),
            "```",
            "",
        ]
    )


def on_files(files: Files, config: Any) -> Files:
    """Add the reference pages, the notebook pages and the example pages."""
    for path in sorted(EXAMPLES.glob("[0-9][0-9]_*.py")):
        files.append(File.generated(config, f"examples/{path.stem}.md", content=example_page(path)))
    index = EXAMPLES / "README.md"
    if index.exists():
        text = index.read_text(encoding="utf-8").replace(".py)", ".md)").replace("README.md)", "index.md)")
        files.append(File.generated(config, "examples/index.md", content=text))
    for package in PACKAGES:
        files.append(File.generated(config, f"reference/{package}.md", content=reference_page(package)))
    images: list[tuple[str, bytes]] = []
    for path in sorted(NOTEBOOKS.glob("[0-9][0-9]_*.py")):
        files.append(File.generated(config, f"notebooks/{path.stem}.md", content=notebook_page(path, images)))
    for uri, data in images:
        files.append(File.generated(config, uri, content=data))
    index = NOTEBOOKS / "README.md"
    if index.exists():
        text = index.read_text(encoding="utf-8").replace(".py)", ".md)").replace("README.md)", "index.md)")
        files.append(File.generated(config, "notebooks/index.md", content=text))
    return files


def _example_title(path: Path) -> str:
    """The nav title of an example: its docstring's first line without "Example N:" and the final period."""
    doc = ast.get_docstring(ast.parse(path.read_text(encoding="utf-8"))) or ""
    title = doc.partition("\n")[0].strip().rstrip(".")
    if ":" in title and title.lower().startswith("example"):
        title = title.partition(":")[2].strip()
    if title.endswith(")") and " (" in title:  # "... (a miniature of section 5.1)": the nav keeps it short
        title = title[: title.rindex(" (")]
    if not title:
        return path.stem[3:].replace("_", " ")
    return title[0].upper() + title[1:]


def on_config(config: Any) -> Any:
    """Fill the nav's Examples section with a page per example script (a new example needs no nav edit)."""
    for item in config["nav"] or []:
        if isinstance(item, dict) and "Examples" in item:
            section = item["Examples"]
            listed = {next(iter(e.values())) if isinstance(e, dict) else e for e in section}
            for path in sorted(EXAMPLES.glob("[0-9][0-9]_*.py")):
                uri = f"examples/{path.stem}.md"
                if uri not in listed:
                    section.append({f"{int(path.stem[:2])}. {_example_title(path)}": uri})
    return config
