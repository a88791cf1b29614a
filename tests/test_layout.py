"""The package's layout: no import circle among the modules of src/causal_act, and docs/layout.md names them all.

The import graph is read from the source with `ast`: every ``import`` / ``from ... import`` statement of a module,
at its top level and inside its functions alike (a function-level import only hides a circle until the function
runs). An edge goes to the module that a name comes from: ``from causal_act.study import plan`` is an edge to
``causal_act.study.plan``, ``from causal_act.study.stage import Stage`` one to ``causal_act.study.stage``. The
implicit import of a module's parent packages is not an edge (Python runs those first, whatever the module does).
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "src"
PACKAGE = SRC / "causal_act"
LAYOUT = ROOT / "docs" / "layout.md"


def modules() -> dict[str, Path]:
    """Dotted name -> file, for every module of the package (a package is named by its ``__init__.py``)."""
    found = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(SRC).with_suffix("").parts
        found[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return found


def _imported(node: ast.Import | ast.ImportFrom, package: str) -> list[str]:
    """The dotted names one import statement of a module of ``package`` asks for."""
    if isinstance(node, ast.Import):
        return [alias.name for alias in node.names]
    base = node.module or ""
    if node.level:  # relative: from the module's package, up level - 1
        up = package.split(".")[: len(package.split(".")) - node.level + 1]
        base = ".".join(up + ([base] if base else []))
    return [f"{base}.{alias.name}" for alias in node.names] + [base]


def import_graph() -> dict[str, dict[str, int]]:
    """module -> {module of the package it imports: line of the first such import}."""
    mods = modules()

    def owner(name: str) -> str | None:  # the longest module prefix of a dotted name, if it is ours
        while name and name not in mods:
            name = name.rpartition(".")[0]
        return name or None

    graph: dict[str, dict[str, int]] = {}
    for name, path in mods.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        edges = graph[name] = {}
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                for target in filter(None, map(owner, _imported(node, package))):
                    if target != name:
                        edges.setdefault(target, node.lineno)
    return graph


def circle_groups(graph: dict[str, dict[str, int]]) -> list[set[str]]:
    """The strongly connected groups of more than one module (Tarjan's algorithm): each module of a group imports,
    directly or not, every other one."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    groups: list[set[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:  # v is the root of a group: pop it
            group = {stack.pop()}
            while v not in group:
                group.add(stack.pop())
            if len(group) > 1:
                groups.append(group)

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return groups


def shortest_circle(graph: dict[str, dict[str, int]], group: set[str]) -> list[str]:
    """A shortest path inside ``group`` from its first module back to it (breadth first)."""
    start = min(group)
    paths = {start: [start]}
    frontier = [start]
    while True:
        for v in frontier:
            if start in graph[v]:
                return paths[v] + [start]
        nxt = []
        for v in frontier:
            for w in sorted(graph[v]):
                if w in group and w not in paths:
                    paths[w] = paths[v] + [w]
                    nxt.append(w)
        frontier = nxt


def describe(graph: dict[str, dict[str, int]], group: set[str]) -> str:
    """A group's shortest circle, with the line of each import, and the group's modules."""
    circle = shortest_circle(graph, group)
    return (" -> ".join(f"{a} (line {graph[a][b]})" for a, b in zip(circle, circle[1:])) + f" -> {circle[-1]}"
            f"; all {len(group)} modules of this circle group: {sorted(group)}")


def test_the_graph_sees_function_level_imports():
    graph = import_graph()
    # runner imports the stage executors inside a function (a stage's own process loads what it runs)
    assert "causal_act.study.stages" in graph["causal_act.study.runner"]
    assert "causal_act.sim.env" not in graph["causal_act"]  # a string entry point is not an import


def test_circles_are_found_and_described():
    graph = {"a": {"b": 1}, "b": {"c": 2, "a": 5}, "c": {"a": 3, "d": 4}, "d": {}, "e": {"f": 6}, "f": {"e": 7}}
    groups = circle_groups(graph)
    assert sorted(map(sorted, groups)) == [["a", "b", "c"], ["e", "f"]]
    assert shortest_circle(graph, {"a", "b", "c"}) == ["a", "b", "a"]
    assert describe(graph, {"e", "f"}) == "e (line 6) -> f (line 7) -> e; all 2 modules of this circle group: " \
                                         "['e', 'f']"


def test_no_import_circle():
    graph = import_graph()
    groups = circle_groups(graph)
    assert not groups, "import circles:\n" + "\n".join(describe(graph, group) for group in groups)


def layout_files() -> set[str]:
    """The .py files that docs/layout.md's tree (its first code block) names under src/causal_act/, as paths
    relative to the package: a folder's line ends its name with '/', the lines indented below it are its
    entries, the first word of a line is its name and the rest its description."""
    block = re.search(r"```\n(.*?)```", LAYOUT.read_text(), re.S)
    assert block, "docs/layout.md has no code block with the tree"
    folders: list[tuple[int, str]] = []  # (indent, name) of the folders the current line is inside
    files = set()
    for line in block.group(1).splitlines():
        if not line.strip():
            continue
        indent = len(line) - len(line.lstrip())
        name = line.split()[0]
        while folders and folders[-1][0] >= indent:
            folders.pop()
        path = "".join(f for _, f in folders) + name
        if name.endswith("/"):
            folders.append((indent, name))
        elif path.startswith("src/causal_act/") and name.endswith(".py"):
            files.add(path.removeprefix("src/causal_act/"))
    return files


def test_layout_names_every_module():
    """Every module file of src/causal_act (but a package's ``__init__.py``) is in docs/layout.md's tree, at its
    place, and every module the tree names exists."""
    files = {str(p.relative_to(PACKAGE)) for p in modules().values() if p.name != "__init__.py"}
    named = layout_files()
    assert not files - named, f"docs/layout.md's tree does not name these modules of src/causal_act: " \
                              f"{sorted(files - named)}"
    unknown = sorted(n for n in named if not (PACKAGE / n).is_file())
    assert not unknown, f"docs/layout.md's tree names modules src/causal_act does not have: {unknown}"


def _imports_mujoco(path: Path) -> bool:
    return any(isinstance(node, (ast.Import, ast.ImportFrom))
               and any(name.split(".")[0] == "mujoco" for name in _imported(node, ""))
               for node in ast.walk(ast.parse(path.read_text(), str(path))))


def test_policies_never_reach_mujoco():
    """No module of policies/ (the loaded policy and its identity included) reaches MuJoCo through any import, a
    function-level one included: a checkpoint loads, is identified and checks its image pipeline without the
    simulator."""
    graph, mods = import_graph(), modules()
    reached, todo = set(), [m for m in graph if m.startswith("causal_act.policies")]
    while todo:
        module = todo.pop()
        if module not in reached:
            reached.add(module)
            todo += graph[module]
    assert not sorted(m for m in reached if _imports_mujoco(mods[m]))
