"""The tree's shape, read from the source with ``ast``: which package may import which, no import cycles, few
imports inside functions, and no oversized class in the companion's loop (docs/architecture.md).

- ``plant`` (the plant process) and ``companion`` (the companion process) never import each other, nor the tools;
- ``flightcore`` (the shared kernel) imports neither process nor the tools;
- ``mpcflight`` (the tools) may import all three.

Imports under ``if TYPE_CHECKING:`` never run and are left out of the cycle check; imports inside functions are
counted, since they are the usual way to hide a cycle.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from dataclasses import dataclass
from functools import cache
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("plant", "companion", "flightcore", "mpcflight")
ALLOWED = {
    "plant": {"plant", "flightcore"},
    "companion": {"companion", "flightcore"},
    "flightcore": {"flightcore"},
    "mpcflight": set(PACKAGES),
}
MAX_FUNCTION_IMPORTS = 14  # "fewer than 15 imports inside functions"
MAX_LOOP_CLASS_LINES = 300
LOOP_PACKAGE = REPO / "companion" / "flight"


@dataclass(frozen=True)
class Import:
    module: str  # the importing module
    target: str  # the project module imported (resolved to a module that exists)
    line: int
    in_function: bool
    type_checking: bool


def _module_name(path: Path) -> str:
    parts = path.relative_to(REPO).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


@cache
def modules() -> dict[str, Path]:
    return {_module_name(p): p for pkg in PACKAGES for p in sorted((REPO / pkg).rglob("*.py"))}


def _resolve(name: str) -> str | None:
    """The longest prefix of ``name`` that is one of our modules (``a.b.func`` -> ``a.b``)."""
    known = modules()
    while name and name not in known:
        name = name.rpartition(".")[0]
    return name or None


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _walk(node: ast.AST, in_function: bool, type_checking: bool) -> Iterator[tuple[ast.AST, bool, bool]]:
    for child in ast.iter_child_nodes(node):
        yield child, in_function, type_checking
        if isinstance(child, ast.If) and _is_type_checking(child.test):
            for sub in child.body:
                yield sub, in_function, True
                yield from _walk(sub, in_function, True)
            for sub in child.orelse:
                yield sub, in_function, type_checking
                yield from _walk(sub, in_function, type_checking)
            continue
        inner = in_function or isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda)
        yield from _walk(child, inner, type_checking)


@cache
def imports() -> tuple[Import, ...]:
    found: list[Import] = []
    for name, path in modules().items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        tree = ast.parse(path.read_text(), str(path))
        for node, in_function, type_checking in _walk(tree, False, False):
            if isinstance(node, ast.Import):
                wanted = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join([*up, base] if base else up)
                # `from a import b` imports a.b when b is a module, else a name from a
                wanted = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules() else base for a in node.names]
            else:
                continue
            for target in {_resolve(w) for w in wanted if w.split(".")[0] in PACKAGES}:
                if target and target != name:
                    found.append(Import(name, target, node.lineno, in_function, type_checking))
    return tuple(found)


def _where(imp: Import) -> str:
    return f"{modules()[imp.module].relative_to(REPO)}:{imp.line}: {imp.module} imports {imp.target}"


def test_the_tree_is_what_this_test_reads() -> None:
    names = modules()
    assert {"plant.sim", "companion.estimation.ekf", "flightcore.frames", "mpcflight.cli"} <= names.keys()
    assert any(i.module == "mpcflight.cli" for i in imports())


def test_processes_never_import_each_other_and_the_kernel_imports_neither() -> None:
    wrong = [
        _where(i) for i in imports()
        if i.target.split(".")[0] not in ALLOWED[i.module.split(".")[0]]
    ]
    assert not wrong, "imports across the process boundary:\n" + "\n".join(wrong)


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one node (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    for root in sorted(edges):
        if root in index:
            continue
        work = [(root, iter(sorted(edges.get(root, ()))))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            for child in children:
                if child not in index:
                    index[child] = low[child] = len(index)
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
                        top = stack.pop()
                        on_stack.discard(top)
                        component.append(top)
                        if top == node:
                            break
                    if len(component) > 1:
                        found.append(sorted(component))
    return found


def _graph(level: int | None) -> dict[str, set[str]]:
    """Module graph (level None), or the graph of packages cut to ``level`` dotted parts."""
    edges: dict[str, set[str]] = {}
    for i in imports():
        if i.type_checking:
            continue
        a, b = i.module, i.target
        if level is not None:
            a, b = ".".join(a.split(".")[:level]), ".".join(b.split(".")[:level])
        if a != b:
            edges.setdefault(a, set()).add(b)
    return edges


def test_no_import_cycles_between_modules() -> None:
    assert _cycles(_graph(None)) == []


def test_no_import_cycles_between_packages() -> None:
    """Also between the sub-packages (companion.control and companion.recipe, mpcflight.sweep and
    mpcflight.commands, ...): an arrow goes one way."""
    assert _cycles(_graph(2)) == []


def function_imports() -> list[str]:
    """Every import statement inside a function, of any module (ours, the standard library's or a dependency's)."""
    found = []
    for path in modules().values():
        for node, in_function, _ in _walk(ast.parse(path.read_text(), str(path)), False, False):
            if in_function and isinstance(node, ast.Import | ast.ImportFrom):
                found.append(f"{path.relative_to(REPO)}:{node.lineno}: {ast.unparse(node)}")
    return sorted(set(found))


def test_few_imports_inside_functions() -> None:
    """Every import at the top of its module, but for the few that must wait (listed by this test when over)."""
    inner = function_imports()
    assert len(inner) <= MAX_FUNCTION_IMPORTS, f"{len(inner)} imports inside functions:\n" + "\n".join(inner)


def test_the_companion_loop_has_no_class_over_300_lines() -> None:
    assert LOOP_PACKAGE.is_dir(), "the companion's flight loop lives in companion/flight/"
    long = []
    for path in sorted(LOOP_PACKAGE.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ClassDef):
                first = min([node.lineno, *(d.lineno for d in node.decorator_list)])
                lines = (node.end_lineno or node.lineno) - first + 1
                if lines > MAX_LOOP_CLASS_LINES:
                    long.append(f"{path.relative_to(REPO)}:{node.lineno}: {node.name} is {lines} lines")
    assert not long, "\n".join(long)


def test_benchmarks_live_under_bench_not_in_the_processes() -> None:
    """Benchmarks are scripts in bench/ (and the `mpcflight bench` verb's library, mpcflight/bench/)."""
    stray = [str(p.relative_to(REPO)) for pkg in ("plant", "companion", "flightcore")
             for p in (REPO / pkg).rglob("*bench*")]
    assert stray == []


def test_no_formatter_markers_without_a_formatter() -> None:
    """No formatter runs over the tree (ruff check does, ruff format does not), so no `fmt:` markers either."""
    marked = [f"{path.relative_to(REPO)}:{n}" for path in [*modules().values(), *(REPO / "tests").rglob("*.py")]
              for n, line in enumerate(path.read_text().splitlines(), 1) if "# fmt: " + "skip" in line
              or "# fmt: " + "off" in line]
    assert marked == []
