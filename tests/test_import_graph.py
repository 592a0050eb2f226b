"""The package's import graph has no circles: every import of one of our modules, at the top, in a
function or under TYPE_CHECKING, is an arrow from file to file (a package's `__init__.py` is a
file of its own), and a circle among them fails with the files that form it."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("edge_runtime", "hardware")
MODULES = ("bounded_yaml",)  # top-level modules of the project


def _module_of(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts)


def _resolve(module: str, is_package: bool, node: ast.ImportFrom) -> str:
    if node.level == 0:
        return node.module or ""
    base = module.split(".") if is_package else module.split(".")[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def import_graph() -> dict[str, set[str]]:
    files = {p: _module_of(p) for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")}
    files.update({ROOT / f"{m}.py": m for m in MODULES})
    modules = {m.removesuffix(".__init__"): p for p, m in files.items()}
    graph: dict[str, set[str]] = {}
    for path, name in files.items():
        is_package = path.name == "__init__.py"
        module = name.removesuffix(".__init__")
        targets: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.ImportFrom):
                base = _resolve(module, is_package, node)
                for alias in node.names:  # `from . import x` may name a module
                    full = f"{base}.{alias.name}"
                    targets.add(full if full in modules else base)
            elif isinstance(node, ast.Import):
                targets.update(a.name for a in node.names)
        graph[module] = {t for t in targets if t in modules and t != module}
    return graph


def _circle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        path.append(m)
        for t in sorted(graph[m]):
            if state.get(t) == 1:
                return [*path[path.index(t) :], t]
            if t not in state and (found := visit(t)):
                return found
        path.pop()
        state[m] = 2
        return None

    for m in sorted(graph):
        if m not in state and (found := visit(m)):
            return found
    return None


def test_the_import_graph_has_no_circles():
    graph = import_graph()
    assert len(graph) > 50 and graph["edge_runtime.app.session"]  # the graph was read
    circle = _circle(graph)
    assert circle is None, "import circle: " + " -> ".join(circle)


def test_a_circle_is_found():
    assert _circle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == ["a", "b", "c", "a"]
    assert _circle({"a": {"b"}, "b": set()}) is None


def test_the_shield_imports_nothing_from_hardware():
    """The shield is a library for any arm: a robot's model, joints and guards are passed in
    (`RobotModel`); only `edge_runtime.robots` reads them from `hardware`'s descriptions."""
    graph = import_graph()
    shield = {m: targets for m, targets in graph.items() if m.startswith("edge_runtime.shield")}
    assert len(shield) >= 10 and "edge_runtime.shield.robot" in shield
    reaching = {m: sorted(t for t in targets if t.startswith("hardware")) for m, targets in shield.items()}
    assert not any(reaching.values()), {m: t for m, t in reaching.items() if t}
    assert any(t.startswith("hardware") for t in graph["edge_runtime.robots"])  # the graph sees them


def _reach(graph: dict[str, set[str]], start: str) -> set[str]:
    seen, todo = set(), [start]
    while todo:
        for t in graph[todo.pop()] - seen:
            seen.add(t)
            todo.append(t)
    return seen


def test_nothing_the_shield_imports_reaches_hardware():
    """Not even through a helper: the shield package, and all it imports in turn, can be used
    without the devices' code (the YAML reader both use is a module of its own)."""
    graph = import_graph()
    for module in [m for m in graph if m.startswith("edge_runtime.shield")]:
        reached = sorted(t for t in _reach(graph, module) if t.startswith("hardware"))
        assert not reached, f"{module} reaches {reached}"
    assert "bounded_yaml" in _reach(graph, "edge_runtime.shield.shield")  # the closure is read
    assert any(t.startswith("hardware") for t in _reach(graph, "edge_runtime.app.session"))


def _reached(graph: dict[str, set[str]], start: str) -> set[str]:
    seen, todo = set(), [start]
    while todo:
        m = todo.pop()
        if m not in seen:
            seen.add(m)
            todo.extend(graph.get(m, ()))
    return seen


def test_the_control_path_reaches_neither_the_app_shell_nor_the_benchmark():
    """The 20 Hz path (the loop's step, the hazard sources, the shield) imports nothing from
    `edge_runtime/app/` or `edge_runtime/bench/`, at any depth: the tree's folders are its layers."""
    graph = import_graph()
    control = (
        "edge_runtime.loop.scheduler",
        "edge_runtime.loop.hazard_sources",
        "edge_runtime.loop.hazard_set",
    )
    for start in (*control, "edge_runtime.shield"):
        above = sorted(
            m for m in _reached(graph, start) if m.startswith(("edge_runtime.app", "edge_runtime.bench"))
        )
        assert above == [], f"{start} reaches {above}"
