"""navllm's modules import each other without circles, lazy (in-function) imports included.

A circle means two modules each need the other: neither reads on its own, and moving either
breaks the other. `if TYPE_CHECKING:` blocks are left out: they never run."""
import ast
from pathlib import Path

import navllm

PACKAGE_DIR = Path(navllm.__file__).resolve().parent


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE_DIR.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def modules() -> dict[str, Path]:
    return {module_name(p): p for p in PACKAGE_DIR.rglob("*.py")}


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def imports_of(name: str, path: Path, known: set[str]) -> set[str]:
    """The navllm modules `name` imports anywhere in its body. `from pkg import sub` counts as
    importing the submodule `pkg.sub` when there is one, else `pkg` itself."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()

    def visit(node: ast.AST) -> None:
        if isinstance(node, ast.If) and _is_type_checking(node):
            for child in node.orelse:
                visit(child)
            return
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names if a.name in known)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join(anchor + ([base] if base else []))
            for alias in node.names:
                if f"{base}.{alias.name}" in known:
                    found.add(f"{base}.{alias.name}")
                elif base in known:
                    found.add(base)
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(ast.parse(path.read_text(), filename=str(path)))
    found.discard(name)
    return found


def import_graph() -> dict[str, set[str]]:
    mods = modules()
    return {name: imports_of(name, path, set(mods)) for name, path in mods.items()}


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan's algorithm)."""
    index, low, on_stack, stack, out = {}, {}, set(), [], []

    def strongconnect(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                strongconnect(w)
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
                out.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            strongconnect(v)
    return out


def test_the_cycle_finder_finds_a_circle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_the_graph_sees_lazy_and_relative_imports():
    graph = import_graph()
    assert "navllm.stages" in graph["navllm.pipeline"]
    # run.py imports the pipeline inside a function
    assert "navllm.pipeline" in graph["navllm.run"]


def test_no_import_cycles():
    found = cycles(import_graph())
    assert not found, "import cycles (each list is one circle of modules):\n" + "\n".join(
        " <-> ".join(c) for c in found)


# The floors data flows through (README, "How it is built"); a floor may import its own and
# lower floors only. The rest of navllm (config, stages, pipeline, run, ablate, sweep, bench)
# sits outside the floors and wires them together.
FLOORS = ("sim", "demos", "models", "training", "eval", "tracking", "report")


def floor_of(module: str) -> int | None:
    parts = module.split(".")
    return FLOORS.index(parts[1]) if len(parts) > 1 and parts[1] in FLOORS else None


def test_data_flows_one_way():
    upward = [f"{a} -> {b}" for a, targets in import_graph().items() for b in sorted(targets)
              if floor_of(a) is not None and floor_of(b) is not None and floor_of(b) > floor_of(a)]
    assert not upward, "imports against the data flow (" + " -> ".join(FLOORS) + "):\n" + "\n".join(upward)
