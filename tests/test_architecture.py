"""The two layers: the library imports no application framework, and the package's imports have no circle.

The import graph is read from the source (``ast``): an edge ``a -> b`` for every ``import`` of a
``torch_aitl`` module ``b`` in module ``a``; module-level edges are those that run when ``a`` is
imported (function-level imports run later, when called).
"""

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "torch_aitl"
FRAMEWORKS = ("hydra", "omegaconf", "tensorboard", "tqdm", "matplotlib")


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for p in PACKAGE.rglob("*.py")}


def _imports(name: str, path: Path, modules: dict[str, Path]) -> tuple[set[str], set[str]]:
    """``(module-level, anywhere)``: the torch_aitl modules ``name`` imports."""
    tree = ast.parse(path.read_text())
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    top_level, anywhere = set(), set()

    def resolve(node) -> list[str]:
        if isinstance(node, ast.Import):
            return [a.name for a in node.names]
        base = node.module or ""
        if node.level:
            anchor = package.split(".")
            anchor = anchor[: len(anchor) - (node.level - 1)]
            base = ".".join([*anchor, base] if base else anchor)
        # `from pkg import mod` imports the module pkg.mod when there is one
        return [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]

    def target(mod: str) -> str | None:
        while mod and mod not in modules:
            mod = mod.rpartition(".")[0]
        return mod or None

    def visit(node, at_top: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.Import, ast.ImportFrom)):
                for mod in resolve(child):
                    t = target(mod) if mod.startswith("torch_aitl") else None
                    if t and t != name:
                        anywhere.add(t)
                        if at_top:
                            top_level.add(t)
            top = at_top and not isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            visit(child, top)

    visit(tree, True)
    return top_level, anywhere


def _graph():
    modules = _modules()
    return {name: _imports(name, path, modules) for name, path in modules.items()}


def _is_app(name: str) -> bool:
    return any(name == p or name.startswith(p + ".") for p in ("torch_aitl.app", "torch_aitl.conf"))


def test_no_module_of_the_library_imports_the_application_package():
    graph = _graph()
    offenders = {m: sorted(t for t in anywhere if _is_app(t)) for m, (_, anywhere) in graph.items() if not _is_app(m)}
    assert {m: t for m, t in offenders.items() if t} == {}
    assert len(graph) > 30  # the walk found the package


def test_the_package_imports_have_no_circle():
    # Module-level edges, without a package's edges to its own submodules (its __init__ importing
    # them is not a circle; a submodule importing its package back, through others, would be).
    graph = {m: {t for t in top if not t.startswith(m + ".")} for m, (top, _) in _graph().items()}
    state: dict[str, int] = {}  # 1: on the current path, 2: done

    def cycle_from(m: str, path: list[str]) -> list[str]:
        state[m] = 1
        for t in sorted(graph[m]):
            if state.get(t) == 1:
                return path[path.index(t):] + [t]
            if t not in state:
                found = cycle_from(t, path + [t])
                if found:
                    return found
        state[m] = 2
        return []

    cycles = [c for m in sorted(graph) if m not in state for c in [cycle_from(m, [m])] if c]
    assert cycles == [], " -> ".join(cycles[0])


def test_importing_the_library_imports_no_application_framework():
    library = sorted(m for m in _modules() if not _is_app(m))
    # torch itself imports some of them (tqdm): what matters is what the library adds.
    code = ("import sys, importlib, torch\n"
            "before = {m.split('.')[0] for m in sys.modules}\n"
            f"for m in {library!r}:\n    importlib.import_module(m)\n"
            f"print(sorted(({{m.split('.')[0] for m in sys.modules}} - before) & set({FRAMEWORKS!r})))")
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip().splitlines()[-1] == "[]"
