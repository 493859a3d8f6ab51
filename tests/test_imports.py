"""The package's modules import one way only: no import circle, counting imports inside functions and
`if TYPE_CHECKING:` blocks (an import circle hidden in a function is still a circle)."""

import ast
from pathlib import Path

import pytest

PACKAGE = "lerobot_sd2ail"
ROOT = Path(__file__).resolve().parents[1] / PACKAGE


def _module_name(path: Path, root: Path) -> str:
    parts = path.relative_to(root.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imported(node: ast.AST, module: str, is_package: bool, modules: set[str]) -> set[str]:
    """Package modules named by one import statement: `from a import b` names a.b where that is a module, else a."""
    if isinstance(node, ast.Import):
        return {alias.name for alias in node.names} & modules
    if not isinstance(node, ast.ImportFrom):
        return set()
    if node.level:
        parts = module.split(".")
        base = parts[: len(parts) - node.level + (1 if is_package else 0)]
        target = ".".join([*base, node.module] if node.module else base)
    else:
        target = node.module or ""
    names = {f"{target}.{alias.name}" for alias in node.names}
    return (names & modules) | ({target} & modules if names - modules else set())


def import_graph(root: Path = ROOT) -> dict[str, set[str]]:
    """module -> the package modules it imports anywhere in its source (top level, functions, TYPE_CHECKING)."""
    files = {_module_name(p, root): p for p in root.rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for module, path in files.items():
        edges: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            edges |= _imported(node, module, path.name == "__init__.py", set(files))
        graph[module] = edges - {module}
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import circle as [a, b, ..., a], or None (depth-first search)."""
    state: dict[str, str] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = "open"
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == "open":
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state and (cycle := visit(nxt)):
                return cycle
        stack.pop()
        state[node] = "done"
        return None

    for node in sorted(graph):
        if node not in state and (cycle := visit(node)):
            return cycle
    return None


# Each module's layer: a module imports from its own layer or lower ones only. The model (networks, spaces, acting)
# sits below training; lerobot enters through the policy's hooks (forward, update, save, push), so the LeRobot policy
# class on top connects the model to training and IO, which see it through `protocols.TrainedPolicy` only.
LAYERS = {
    "base": ["errors", "internals", "compilation", "cpu_linear", "process", "atomic_files"],
    "algorithm": ["analysis", "diffusion", "discriminator", "pseudo_experts", "pedr", "sac", "replay"],
    "tasks and data": ["envs", "datasets", "dataset_writing"],
    "LeRobot config": ["configuration_sd2ail", "processor_sd2ail", "preflight"],
    "model": ["model"],
    "training": ["context", "collector", "run_metrics", "run_state", "signals", "online", "learner"],
    "IO": ["protocols", "synthetic", "checkpoint_extras", "hub", "model_card", "recording", "converters"],
    "LeRobot policy": ["modeling_sd2ail", ""],
    "tools": ["train_args", "cli", "bench_inputs", "bench", "bench_report"],
}
RANK = {".".join(filter(None, [PACKAGE, m])): rank for rank, mods in enumerate(LAYERS.values()) for m in mods}


def test_every_module_imports_from_its_layer_or_below():
    graph = import_graph()
    assert set(graph) == set(RANK), f"modules without a layer: {sorted(set(graph) - set(RANK))}"
    names = list(LAYERS)
    upward = [f"{m} ({names[RANK[m]]}) imports {d} ({names[RANK[d]]})"
              for m, deps in sorted(graph.items()) for d in sorted(deps) if RANK[d] > RANK[m]]
    assert not upward, "imports against the layers:\n" + "\n".join(upward)


def test_the_package_has_no_import_circle():
    graph = import_graph()
    assert len(graph) > 15, sorted(graph)  # every module was read
    cycle = find_cycle(graph)
    assert cycle is None, "import circle: " + " -> ".join(cycle or [])


@pytest.mark.parametrize(
    ("sources", "cycle"),
    [
        ({"a.py": "def f():\n    from pkg import b\n", "b.py": "import pkg.a\n"}, ["pkg.a", "pkg.b", "pkg.a"]),
        ({"a.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from pkg.b import B\n",
          "b.py": "from . import a\n"}, ["pkg.a", "pkg.b", "pkg.a"]),
        ({"a.py": "from pkg import b\n", "b.py": "import os\n"}, None),
    ],
)
def test_the_cycle_finder_sees_function_level_and_type_checking_imports(tmp_path, sources, cycle):
    package = tmp_path / "pkg"
    package.mkdir()
    (package / "__init__.py").write_text("")
    for name, text in sources.items():
        (package / name).write_text(text)
    assert find_cycle(import_graph(package)) == cycle
