"""Structure figures of the source tree: the numbers the layering work is judged by.

Usage: ``python tools/code_metrics.py [ROOT]`` (default: the repository root).  Prints, for
the packages ``convexmpc``, ``plants`` and ``nn``:

- imports of a project module from inside a function (function-local imports);
- ``# type: ignore`` comments (all packages, and ``convexmpc`` alone);
- imports against the layers: a generic layer of ``convexmpc`` (anything but
  ``convexmpc.study``) importing ``plants`` or ``nn``; ``plants`` or ``nn`` importing
  ``convexmpc`` beyond its leaves and ``convexmpc.model``; a ``convexmpc`` layer importing
  one above it (the order of the import-linter contract in ``pyproject.toml``);
- the ten longest functions.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

PACKAGES = ("convexmpc", "plants", "nn")
#: convexmpc's layers, bottom first (as in pyproject.toml's import-linter contract)
LAYERS = (
    ("convexmpc.errors",),
    ("convexmpc.io", "convexmpc.processes", "convexmpc.validation", "convexmpc._lazy"),
    ("convexmpc.model",),
    ("convexmpc.qp",),
    ("convexmpc.targets",),
    ("convexmpc.control",),
    ("convexmpc.estimation",),
    ("convexmpc.sim",),
    ("convexmpc.study",),
)
BELOW_PLANTS = 2  # plants and nn may import layers 0..2


def _layer(module: str) -> int | None:
    for rank, names in enumerate(LAYERS):
        if any(module == n or module.startswith(n + ".") for n in names):
            return rank
    return None


def _imported(node: ast.AST) -> list[str]:
    if isinstance(node, ast.Import):
        return [a.name for a in node.names]
    if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
        return [node.module]
    return []


def _module_of(rel: str) -> str:
    parts = rel[:-3].split("/")
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _violation(importer: str, imported: str) -> bool:
    top_from, top_to = importer.split(".")[0], imported.split(".")[0]
    if top_to not in PACKAGES or imported == "convexmpc":
        return False
    rank_from, rank_to = _layer(importer), _layer(imported)
    if top_from in ("plants", "nn"):
        return top_to == "convexmpc" and (rank_to is None or rank_to > BELOW_PLANTS)
    if top_to in ("plants", "nn"):
        return not importer.startswith("convexmpc.study")
    return rank_from is not None and rank_to is not None and rank_to > rank_from


def main(root: Path) -> int:
    """Print the figures for the tree at ``root``."""
    local = 0
    ignores = {pkg: 0 for pkg in PACKAGES}
    against: list[str] = []
    lengths: list[tuple[int, str]] = []
    for pkg in PACKAGES:
        for path in sorted((root / pkg).rglob("*.py")):
            text = path.read_text()
            ignores[pkg] += text.count("# type: ignore")
            tree = ast.parse(text)
            rel = path.relative_to(root).as_posix()
            importer = _module_of(rel)
            for node in ast.walk(tree):
                if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    end = node.end_lineno or node.lineno
                    lengths.append((end - node.lineno + 1, f"{rel}:{node.lineno} {node.name}"))
                    local += sum(
                        1 for inner in node.body for sub in ast.walk(inner) for m in _imported(sub) if m.split(".")[0] in PACKAGES
                    )
                for mod in _imported(node):
                    if _violation(importer, mod):
                        against.append(f"{rel} -> {mod}")
    print(f"function-local project imports: {local}")
    print(f"'# type: ignore' comments: {sum(ignores.values())} ({', '.join(f'{k} {v}' for k, v in ignores.items())})")
    print(f"imports against the layers: {len(against)}")
    for a in against:
        print(f"  {a}")
    print("longest functions (lines):")
    for n, name in sorted(lengths, reverse=True)[:10]:
        print(f"  {n:4d}  {name}")
    return 0


if __name__ == "__main__":
    sys.exit(main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).resolve().parents[1]))
