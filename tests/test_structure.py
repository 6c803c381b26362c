"""The shape of the code: sizes, imports and packaging rules that keep it readable.

- no function over 60 lines and no file over 400 lines in the product's code;
- no import cycle among the project's modules, imports inside functions included;
- no product module imports ``tests``, and none edits ``sys.path``;
- the optional dependency groups of pyproject.toml list what requirements/*.txt list.
"""

from __future__ import annotations

import ast
import re
import tomllib
from pathlib import Path

import pytest

from tests.support import REPO

#: The product's top-level packages (every module under them is checked).
PRODUCT = ("services", "shared", "benchmarks", "scripts", "recipes")
#: The packages the size limits hold for.
SIZED = ("services", "shared", "benchmarks", "scripts", "recipes")
MAX_FUNCTION_LINES = 60
MAX_FILE_LINES = 400


def module_name(path: Path) -> str:
    parts = path.relative_to(REPO).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def product_files(roots: tuple[str, ...] = PRODUCT) -> list[Path]:
    return sorted(p for root in roots for p in (REPO / root).rglob("*.py"))


def parsed(path: Path) -> ast.Module:
    return ast.parse(path.read_text(), filename=str(path))


def imported_names(tree: ast.Module, module: str, is_package: bool) -> set[str]:
    """Every module name an import statement anywhere in ``tree`` names (``from a import b`` gives a and a.b)."""
    names: set[str] = set()
    package = module if is_package else module.rpartition(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[:len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, *([base] if base else [])])
            names.add(base)
            names.update(f"{base}.{a.name}" for a in node.names)
    return names


def import_graph() -> dict[str, set[str]]:
    """module -> the project modules it imports (packages' own ``__init__`` edges left out)."""
    files = {module_name(p): p for p in product_files()}
    graph: dict[str, set[str]] = {}
    for name, path in files.items():
        found = imported_names(parsed(path), name, path.name == "__init__.py")
        graph[name] = {m for m in found if m in files and m != name and not name.startswith(m + ".")}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_cycles_finds_a_known_cycle() -> None:
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_imported_names_sees_imports_inside_functions() -> None:
    tree = ast.parse("def f():\n    from services.train import fit\n    import shared.camera\n")
    assert {"services.train.fit", "shared.camera"} <= imported_names(tree, "x", False)


def test_no_import_cycle_among_the_project_modules() -> None:
    graph = import_graph()
    assert "services.train.fit" in graph and "services.train.checkpoint" in graph["services.train.fit"]
    assert cycles(graph) == []


def test_no_product_module_imports_tests() -> None:
    offenders = [str(p.relative_to(REPO)) for p in product_files()
                 if any(m == "tests" or m.startswith("tests.")
                        for m in imported_names(parsed(p), module_name(p), p.name == "__init__.py"))]
    assert offenders == []


def test_no_product_module_edits_sys_path() -> None:
    pattern = re.compile(r"\bsys\.path\.(insert|append|extend)\b|\bsys\.path\s*(\+=|=)")
    offenders = [str(p.relative_to(REPO)) for p in product_files() if pattern.search(p.read_text())]
    assert offenders == []


def test_no_function_over_the_limit() -> None:
    long = [f"{p.relative_to(REPO)}:{node.lineno} {node.name} ({node.end_lineno - node.lineno + 1} lines)"
            for p in product_files(SIZED) for node in ast.walk(parsed(p))
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))
            and node.end_lineno - node.lineno + 1 > MAX_FUNCTION_LINES]
    assert long == []


def test_no_file_over_the_limit() -> None:
    long = [f"{p.relative_to(REPO)} ({n} lines)" for p in product_files(SIZED)
            if (n := len(p.read_text().splitlines())) > MAX_FILE_LINES]
    assert long == []


def requirements(name: str) -> set[str]:
    """The requirement lines of requirements/NAME.txt, ``-r`` includes followed, comments dropped."""
    out: set[str] = set()
    for line in (REPO / "requirements" / f"{name}.txt").read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line.startswith("-r "):
            out |= requirements(line[3:].strip().removesuffix(".txt"))
        elif line:
            out.add(line)
    return out


@pytest.mark.parametrize("group", ["infer", "synth", "train"])
def test_pyproject_groups_match_the_requirements_files(group: str) -> None:
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    declared = set(project["dependencies"]) | set(project["optional-dependencies"][group])
    assert declared == requirements(group)


def test_pyproject_dev_group_is_every_group_and_the_test_tools() -> None:
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    dev = project["optional-dependencies"]["dev"]
    assert dev[0] == "mocap-synth[infer,synth,train]"
    tools = requirements("dev") - requirements("infer") - requirements("synth") - requirements("train")
    assert set(dev[1:]) == tools


def test_console_scripts_name_importable_functions() -> None:
    import importlib

    scripts = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
    assert {"mocap-synth", "mocap-train", "mocap-infer"} <= set(scripts)
    for target in scripts.values():
        module, function = target.split(":")
        assert callable(getattr(importlib.import_module(module), function))
