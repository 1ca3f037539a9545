"""The house: the floors import only downwards (hgar_env < hgar_policy < finetune < hgar_app), no two modules
import each other in a circle (lazy imports included), no function runs over 80 lines, and a method that
is not a command of the library leaves no name of its own in the policy."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1]
FLOORS = ["hgar_env", "hgar_policy", "finetune", "hgar_app"]  # each may import only the ones before it
MODULES = {
    ".".join(p.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__"): p
    for floor in FLOORS for p in (ROOT / floor).rglob("*.py")
}


def imports_of(path: Path) -> set[str]:
    """The first-party modules ``path`` imports anywhere (in functions too), resolved to modules we have."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        else:
            continue
        found |= {n for n in names if n in MODULES}
    return found


GRAPH = {name: imports_of(path) - {name} for name, path in MODULES.items()}


@pytest.mark.parametrize("name", sorted(MODULES))
def test_no_import_runs_up_a_floor(name):
    floor = FLOORS.index(name.split(".")[0])
    above = {f for f in FLOORS[floor + 1:]}
    assert not {m for m in GRAPH[name] if m.split(".")[0] in above}, f"{name} imports from a floor above it"


def test_no_two_modules_import_each_other_in_a_circle():
    # a package's __init__ importing its own modules is not a circle of two modules
    graph = {n: {m for m in deps if not n.startswith(m + ".") and not m.startswith(n + ".")} for n, deps in GRAPH.items()}
    state: dict[str, int] = {}

    def visit(node, path):
        state[node] = 1
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                cycle = path[path.index(nxt):] + [nxt]
                pytest.fail("import cycle: " + " -> ".join(cycle))
            if nxt not in state:
                visit(nxt, path + [nxt])
        state[node] = 2

    for name in sorted(graph):
        if name not in state:
            visit(name, [name])


@pytest.mark.parametrize("name", sorted(MODULES))
def test_no_function_runs_over_80_lines(name):
    tree = ast.parse(MODULES[name].read_text())
    long = [f"{n.name} ({n.end_lineno - n.lineno + 1} lines)" for n in ast.walk(tree)
            if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)) and n.end_lineno - n.lineno + 1 > 80]
    assert not long, f"{name}: {', '.join(long)}"


def test_the_policy_names_no_fine_tuning_method():
    for path in (ROOT / "hgar_policy").rglob("*.py"):
        text = path.read_text().lower()
        assert "dsrl" not in text and "steering" not in text, path
