"""The package's shape: imports run one way through the pipeline's layers, none is hidden in a
function, no module imports itself back through others, and no module outgrows its size cap."""

import ast
from pathlib import Path

import pytest

STUDY = Path(__file__).resolve().parent.parent / "study"

# The pipeline, bottom to top (docs/ARCHITECTURE.md): a module may import its own layer and those below.
LAYERS = (
    ("study._quiet", "study.paths", "study.logs", "study.files", "study.quat", "study.schema"),
    ("study.robots",),
    ("study.motions",),
    ("study.align",),
    ("study.policy",),
    ("study.rl",),
    ("study.export",),
    ("study.evaluation",),
    ("study.sweep",),
    ("study.report",),
    ("study.bench",),
    ("study.cli", "study.__main__"),
)
MAX_LINES = 650  # "about 600": a module past it is split by concept
# Modules allowed past MAX_LINES, each capped at its size (none now: the last, motions/io, was split).
LONGER: dict[str, int] = {}


def _modules() -> dict[str, Path]:
    out = {}
    for p in sorted(STUDY.rglob("*.py")):
        parts = p.relative_to(STUDY.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = p
    return out


def _imports(path: Path) -> list[tuple[str, bool, int]]:
    """(imported study module, at module level, line) for every import statement in a file."""
    tree = ast.parse(path.read_text())
    top = {id(n) for n in tree.body}
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "study":
            base = node.module
            names = [f"{base}.{a.name}" for a in node.names]
            out += [(n, id(node) in top, node.lineno) for n in names]
        elif isinstance(node, ast.Import):
            out += [(a.name, id(node) in top, node.lineno) for a in node.names if a.name.split(".")[0] == "study"]
    return out


def _resolve(name: str, modules) -> str | None:
    """The module an import names: ``study.rl.train`` itself, or for ``from study.rl import train``
    the submodule, or for ``from study.rl.env import Env`` the module ``study.rl.env``."""
    while name and name not in modules:
        name = name.rpartition(".")[0]
    return name or None


def _layer(name: str) -> int:
    for i, layer in enumerate(LAYERS):
        if any(name == p or name.startswith(p + ".") for p in layer):
            return i
    raise AssertionError(f"{name} is in no layer of tests/test_layout.py LAYERS; add it where it belongs")


def _graph():
    modules = _modules()
    edges = {}
    for name, path in modules.items():
        deps = set()
        for imported, at_top, line in _imports(path):
            target = _resolve(imported, modules)
            if target is not None and target != name and target != "study":
                deps.add((target, at_top, line))
        edges[name] = deps
    return modules, edges


def test_every_module_has_a_layer():
    for name in _modules():
        if name != "study":
            _layer(name)


def test_imports_run_one_way_at_module_level():
    modules, edges = _graph()
    bad = []
    for name, deps in edges.items():
        if name == "study":
            continue
        for target, at_top, line in sorted(deps):
            where = f"{modules[name].relative_to(STUDY.parent)}:{line}"
            if not at_top:
                bad.append(f"{where}: imports {target} inside a function (import it at the top)")
            if _layer(target) > _layer(name):
                bad.append(f"{where}: {name} (layer {_layer(name)}) imports {target} (layer {_layer(target)}), upward")
    assert not bad, "\n".join(bad)


def test_no_import_circle():
    _, edges = _graph()
    graph = {n: {t for t, _, _ in d} for n, d in edges.items()}
    state, circles = {}, []

    def visit(n, stack):
        state[n] = "open"
        for m in sorted(graph.get(n, ())):
            if state.get(m) == "open":
                circles.append(" -> ".join(stack[stack.index(m):] + [m]))
            elif m not in state:
                visit(m, stack + [m])
        state[n] = "done"

    for n in sorted(graph):
        if n not in state:
            visit(n, [n])
    assert not circles, "import circles:\n" + "\n".join(circles)


def test_layering_check_catches_an_upward_import(tmp_path):
    """The checks above read the real tree; this one shows they fire on a bad one."""
    src = tmp_path / "m.py"
    src.write_text("from study.rl import train\n\ndef f():\n    from study.report import plots\n")
    found = _imports(src)
    assert ("study.rl.train", True, 1) in found and ("study.report.plots", False, 4) in found
    assert _layer("study.report.plots") > _layer("study.rl.train") > _layer("study.robots.model")
    with pytest.raises(AssertionError, match="no layer"):
        _layer("study.nowhere")


def test_module_sizes():
    too_long = []
    for name, path in _modules().items():
        rel = path.relative_to(STUDY.parent).as_posix()
        n = len(path.read_text().splitlines())
        cap = LONGER.get(rel, MAX_LINES)
        if n > cap:
            too_long.append(f"{rel}: {n} lines > {cap}")
    assert not too_long, "split these by concept:\n" + "\n".join(too_long)
