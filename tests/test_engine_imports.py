"""The modules import in one direction: no import cycle, the engine never imports an interface
(cli, ui), and the page never imports the command line: both interfaces depend on the engine."""

import ast
from functools import cache
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1] / "anomsynth"


def module_name(path: Path) -> str:
    return ".".join(("anomsynth", *path.relative_to(ROOT).with_suffix("").parts)).removesuffix(".__init__")


def is_module(name: str) -> bool:
    path = ROOT.parent.joinpath(*name.split("."))
    return path.with_suffix(".py").exists() or (path / "__init__.py").exists()


def imported(path: Path, module_level: bool) -> set[str]:
    """The anomsynth modules ``path`` imports: at module level (what runs on import), or anywhere
    (function-level imports too)."""
    tree = ast.parse(path.read_text())
    nodes = tree.body if module_level else ast.walk(tree)
    package = module_name(path) if path.name == "__init__.py" else module_name(path).rpartition(".")[0]
    deps = set()
    for node in nodes:
        if isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: from the package
                parts = package.split(".")
                base = ".".join(parts[:len(parts) - node.level + 1] + ([base] if base else []))
            if base.startswith("anomsynth"):  # ``from package import module``: the module itself
                subs = {f"{base}.{a.name}" for a in node.names if is_module(f"{base}.{a.name}")}
                deps |= subs if len(subs) == len(node.names) else subs | {base}
        elif isinstance(node, ast.Import):
            deps |= {a.name for a in node.names if a.name.startswith("anomsynth")}
    return deps


@cache
def import_graph(module_level: bool) -> dict[str, set[str]]:
    """module -> the anomsynth modules it imports, for every module of the package."""
    return {module_name(p): imported(p, module_level) for p in ROOT.rglob("*.py")}


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """A cycle of imports between modules of ``graph`` (a package counts as its __init__), or None."""
    state: dict[str, int] = {}  # 1: on the stack, 2: done

    def visit(node, stack):
        state[node] = 1
        for dep in sorted(graph.get(node, ())):
            if dep not in graph:
                continue
            if state.get(dep) == 1:
                return stack + [node, dep]
            if dep not in state and (found := visit(dep, stack + [node])):
                return found
        state[node] = 2
        return None

    for module in sorted(graph):
        if module not in state and (found := visit(module, [])):
            return found
    return None


def is_in(module: str, package: str) -> bool:
    return module == package or module.startswith(package + ".")


def test_the_walk_sees_the_package():
    graph = import_graph(module_level=False)
    assert {"anomsynth.diffusion.denoiser", "anomsynth.cli.common", "anomsynth.ui.model_pool"} <= set(graph)
    assert "anomsynth.imageio" in graph["anomsynth.ui.model_pool"]  # a function-level import is seen
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


def test_no_import_cycle_at_module_level():
    graph = import_graph(module_level=True)
    cycle = find_cycle(graph)
    assert cycle is None, f"import cycle: {' -> '.join(cycle)}"


def test_no_import_cycle_between_cli_modules():
    """Function-level imports count too: a cycle hidden in a function is still a tangle."""
    graph = {m: deps for m, deps in import_graph(module_level=False).items() if is_in(m, "anomsynth.cli")}
    cycle = find_cycle(graph)
    assert cycle is None, f"import cycle: {' -> '.join(cycle)}"


def test_only_the_command_line_imports_the_command_line():
    for module, deps in import_graph(module_level=False).items():
        if is_in(module, "anomsynth.cli") or module == "anomsynth.__main__":
            continue
        assert not any(is_in(d, "anomsynth.cli") for d in deps), f"{module} imports the command line"


def test_the_engine_imports_no_interface():
    for module, deps in import_graph(module_level=False).items():
        if is_in(module, "anomsynth.cli") or is_in(module, "anomsynth.ui") or module == "anomsynth.__main__":
            continue
        assert not any(is_in(d, "anomsynth.ui") for d in deps), f"{module} imports the page"
