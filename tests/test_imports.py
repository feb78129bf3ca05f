"""navllm's modules import each other without circles, and each floor of the house imports only
its own and lower floors.

Every import counts: lazy (in-function) ones, and type-only ones under `if TYPE_CHECKING:` too
(two modules that need each other's types are a circle all the same: neither reads on its own,
and moving either breaks the other)."""
import ast
from pathlib import Path

import navllm

PACKAGE_DIR = Path(navllm.__file__).resolve().parent


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE_DIR.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def modules() -> dict[str, Path]:
    return {module_name(p): p for p in PACKAGE_DIR.rglob("*.py")}


def imports_of(name: str, path: Path, known: set[str]) -> set[str]:
    """The navllm modules `name` imports anywhere in its body. `from pkg import sub` counts as
    importing the submodule `pkg.sub` when there is one, else `pkg` itself."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()

    def visit(node: ast.AST) -> None:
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


# The floors, lowest first: those data flows through (sim -> ... -> tracking), then the wiring
# that drives them (stages -> agents -> pipeline -> run), then the tools that run or read whole
# pipelines (the report reads the store, and asks the pipeline which stage keys the composed
# config gives: navllm.pipeline.stage_keys). The helpers sit on no floor: any floor may import
# them, but reach no higher floor through them.
FLOORS = (("sim",), ("demos",), ("models",), ("training",), ("eval",), ("tracking",),
          ("stages",), ("agents",), ("pipeline",), ("run",), ("ablate", "teacher_forced", "probe", "bench", "report"))
HELPERS = ("config", "config_values", "devices", "locks", "checkpoints", "processes", "sweep", "validate")


def top_level(module: str) -> str | None:
    """The file or folder of navllm a module is in (`navllm.sim.env` -> `sim`; None: navllm itself)."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else None


def floor_of(module: str) -> int | None:
    top = top_level(module)
    return next((i for i, names in enumerate(FLOORS) if top in names), None)


def arrows_up(graph: dict[str, set[str]]) -> list[str]:
    """Each import path from a floor to a higher floor, directly or through helpers only (a
    path through another floor shows as that floor's own arrow)."""
    found = []
    for start in sorted(m for m in graph if floor_of(m) is not None):
        seen, queue = {start}, [[start]]
        while queue:
            path = queue.pop(0)
            for target in sorted(graph.get(path[-1], ())):
                if target in seen:
                    continue
                seen.add(target)
                if floor_of(target) is None:
                    queue.append(path + [target])
                elif floor_of(target) > floor_of(start):
                    found.append(" -> ".join(path + [target]))
    return found


def test_every_module_is_on_a_floor_or_a_helper():
    homeless = [m for m in import_graph() if top_level(m) is not None and floor_of(m) is None
                and top_level(m) not in HELPERS]
    assert not homeless, ("modules on no floor (add each to FLOORS, or to HELPERS if every floor "
                          "may import it):\n" + "\n".join(homeless))


def test_the_floor_check_finds_an_arrow_up_through_a_helper():
    graph = {"navllm.sim.env": {"navllm.config"}, "navllm.config": {"navllm.stages"},
             "navllm.stages": {"navllm.sim.env", "navllm.eval.evaluate"}, "navllm.eval.evaluate": set()}
    assert arrows_up(graph) == ["navllm.sim.env -> navllm.config -> navllm.stages"]


def test_data_flows_one_way():
    upward = arrows_up(import_graph())
    floors = " -> ".join("/".join(names) for names in FLOORS)
    assert not upward, f"imports against the flow ({floors}):\n" + "\n".join(upward)
