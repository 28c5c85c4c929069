"""The package's import graph: no circle, and no import from a lower layer to a higher one."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# Layers, lowest first; a module imports only from its own layer or lower ones. serve and export (deployment)
# sit with eval: the HTTP eval agent and the server share the protocol module, the server the agents' seeds, and
# eval, serve and profile plan through the ONNX runtime.
LAYERS = [("navcmpo", "navcmpo.errors", "navcmpo.config", "navcmpo.methods", "navcmpo.frames", "navcmpo.artifacts"),
          ("navcmpo.sim",), ("navcmpo.data",), ("navcmpo.models",), ("navcmpo.train",), ("navcmpo.eval", "navcmpo.serve", "navcmpo.export"),
          ("navcmpo.quickstart", "navcmpo.reproduce", "navcmpo.seeds"), ("navcmpo_cli",)]


def layer(module: str) -> int:
    """Index of the most specific layer prefix of `module`."""
    best = max((p for names in LAYERS for p in names if module == p or module.startswith(p + ".")), key=len)
    return next(i for i, names in enumerate(LAYERS) if best in names)


def import_graph() -> dict[str, set[str]]:
    """module -> navcmpo modules it imports anywhere in its body (function-level imports included)."""
    graph = {}
    for pkg in ("navcmpo", "navcmpo_cli"):
        for path in (ROOT / pkg).rglob("*.py"):
            parts = path.relative_to(ROOT).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            deps = set()
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                    deps.add(node.module)
                elif isinstance(node, ast.Import):
                    deps.update(a.name for a in node.names)
            graph[name] = {d for d in deps if d.split(".")[0] in ("navcmpo", "navcmpo_cli") and d != name}
    return graph


def test_no_import_goes_up_a_layer():
    up = [f"{m} -> {d}" for m, deps in import_graph().items() for d in deps if layer(d) > layer(m)]
    assert not up, up


def test_no_import_circle():
    graph = import_graph()
    known = set(graph)

    def target(dep: str) -> str:  # `from navcmpo.artifacts import x` names the package module
        return dep if dep in known else dep.rsplit(".", 1)[0]

    state: dict[str, int] = {}  # 1 on the stack, 2 done

    def visit(m: str, stack: list[str]) -> None:
        state[m] = 1
        for d in sorted(target(d) for d in graph[m]):
            if d == "navcmpo" or d not in graph:  # the root package holds only the version
                continue
            assert state.get(d) != 1, " -> ".join([*stack, m, d])
            if d not in state:
                visit(d, [*stack, m])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [])
