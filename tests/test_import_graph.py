"""The package's import graph has the layering the layout promises (read from the source, `ast`).

- no import cycles among module-level imports (an import inside a function runs when the
  function is called, after every module has loaded, so only module-level imports can cycle);
- nothing outside `dcmotion.app` imports it, and nothing outside `dcmotion.recipes` imports that;
- `dcmotion.motion` imports nothing else from dcmotion (it is pure tensor code);
- no module imports a private name (`_x`) from another top-level package.
The last three count every import, at module level or inside a function.
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"
PACKAGE = "dcmotion"


@dataclass(frozen=True)
class Import:
    source: str  # the importing module
    target: str  # the imported module (a module of the package)
    names: tuple[str, ...]  # `from target import names` ((): a plain import)
    module_level: bool
    line: int


def module_name(path: Path) -> str:
    parts = list(path.relative_to(SRC).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def package_modules() -> dict[str, Path]:
    return {module_name(p): p for p in sorted((SRC / PACKAGE).rglob("*.py"))}


def _is_module_level(node: ast.AST, parents: dict[ast.AST, ast.AST]) -> bool:
    while node in parents:
        node = parents[node]
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda):
            return False
    return True


def imports_of(name: str, path: Path, modules: dict[str, Path]) -> list[Import]:
    """The imports of package modules in one file; `from a import b` names module a.b when b is
    a module, else a."""
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    parents = {child: node for node in ast.walk(tree) for child in ast.iter_child_nodes(node)}
    is_package = path.name == "__init__.py"
    out = []
    for node in ast.walk(tree):
        level = _is_module_level(node, parents)
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] == PACKAGE:
                    out.append(Import(name, alias.name, (), level, node.lineno))
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: resolved against this module's package
                anchor = name.split(".")
                anchor = anchor[: len(anchor) - node.level + (1 if is_package else 0)]
                base = ".".join(anchor + ([base] if base else []))
            if base.split(".")[0] != PACKAGE:
                continue
            plain = []
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                if sub in modules:
                    out.append(Import(name, sub, (), level, node.lineno))
                else:
                    plain.append(alias.name)
            if plain:
                out.append(Import(name, base, tuple(plain), level, node.lineno))
    return out


def all_imports() -> list[Import]:
    modules = package_modules()
    return [imp for name, path in modules.items() for imp in imports_of(name, path, modules)]


def find_cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module, or a module importing itself
    (Tarjan's algorithm, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles = []
    counter = 0
    nodes = sorted(set(edges) | {t for ts in edges.values() for t in ts})
    for root in nodes:
        if root in index:
            continue
        work = [(root, iter(sorted(edges.get(root, ()))))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            for child in children:
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(edges.get(child, ())))))
                    break
                if child in on_stack:
                    low[node] = min(low[node], index[child])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[node])
                if low[node] == index[node]:
                    component = []
                    while True:
                        member = stack.pop()
                        on_stack.discard(member)
                        component.append(member)
                        if member == node:
                            break
                    if len(component) > 1 or node in edges.get(node, ()):
                        cycles.append(sorted(component))
    return cycles


def _top(module: str) -> str:
    """dcmotion.tokenizer.stage -> dcmotion.tokenizer (dcmotion.cli-like top modules: itself)."""
    return ".".join(module.split(".")[:2])


def _inside(module: str, package: str) -> bool:
    return module == package or module.startswith(package + ".")


@pytest.fixture(scope="module")
def imports() -> list[Import]:
    found = all_imports()
    assert len(found) > 100, "the walk found too few imports: is src/ where the test looks?"
    return found


def test_the_cycle_finder_finds_a_known_cycle_and_no_false_one():
    assert find_cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert find_cycles({"a": {"a"}}) == [["a"]]
    assert find_cycles({"a": {"b", "c"}, "b": {"c"}, "c": set()}) == []


def test_module_level_imports_have_no_cycles(imports):
    edges: dict[str, set[str]] = {}
    for imp in imports:
        if imp.module_level and imp.target != imp.source:
            edges.setdefault(imp.source, set()).add(imp.target)
    assert find_cycles(edges) == []


def test_nothing_below_the_app_imports_it(imports):
    """The entry points above it: `python -m dcmotion` (dcmotion.__main__) and the front door
    (`from dcmotion import default_model`, imported on first use)."""
    bad = [
        f"{i.source}:{i.line} imports {i.target}"
        for i in imports
        if _inside(i.target, "dcmotion.app")
        and not _inside(i.source, "dcmotion.app")
        and i.source not in ("dcmotion", "dcmotion.__main__")
    ]
    assert bad == []


def test_no_library_package_imports_the_recipes(imports):
    bad = [
        f"{i.source}:{i.line} imports {i.target}"
        for i in imports
        if _inside(i.target, "dcmotion.recipes")
        and not _inside(i.source, "dcmotion.recipes")
        and not _inside(i.source, "dcmotion.app")
    ]
    assert bad == []


def test_motion_imports_nothing_else_from_the_package(imports):
    bad = [
        f"{i.source}:{i.line} imports {i.target}"
        for i in imports
        if _inside(i.source, "dcmotion.motion") and not _inside(i.target, "dcmotion.motion")
    ]
    assert bad == []


def test_no_private_name_is_imported_across_packages(imports):
    bad = [
        f"{i.source}:{i.line} imports {n} from {i.target}"
        for i in imports
        for n in i.names
        if n.startswith("_") and not n.startswith("__") and _top(i.source) != _top(i.target)
    ]
    assert bad == []
