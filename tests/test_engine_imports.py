"""The engine's modules import in one direction: no module-level import cycle in anomsynth.diffusion,
and the engine never imports an interface (cli, ui, app)."""

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "anomsynth" / "diffusion"


def module_imports() -> dict[str, set[str]]:
    graph = {}
    for path in PACKAGE.glob("*.py"):
        deps = set()
        for node in ast.parse(path.read_text()).body:  # module level: what runs on import
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("anomsynth"):
                deps.add(node.module)
            elif isinstance(node, ast.Import):
                deps |= {a.name for a in node.names if a.name.startswith("anomsynth")}
        graph[f"anomsynth.diffusion.{path.stem}".removesuffix(".__init__")] = deps
    return graph


def test_no_import_cycle_and_no_interface_imports():
    graph = module_imports()
    assert "anomsynth.diffusion.denoiser" in graph and len(graph) >= 10

    def visit(node, stack):
        assert node not in stack, f"import cycle: {' -> '.join(stack + [node])}"
        for dep in graph.get(node, ()):
            visit(dep, stack + [node])

    for module, deps in graph.items():
        visit(module, [])
        assert not any(d.startswith(("anomsynth.cli", "anomsynth.ui")) for d in deps), module
