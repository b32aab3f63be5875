"""Structural rules of the estimation core: its parts use each other's public surface only,
and its modules import one another one way (no cycle)."""

import ast
from pathlib import Path

from tests.structure import cycles as _cycles

ROOT = Path(__file__).resolve().parents[1]
CORE = ROOT / "server" / "core"


def _modules() -> dict[str, ast.Module]:
    return {
        path.stem: ast.parse(path.read_text(), filename=str(path))
        for path in sorted(CORE.glob("*.py"))
    }


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def test_no_part_of_the_core_reaches_into_another_objects_private_members() -> None:
    """``obj._x`` only where ``obj`` is ``self`` or ``cls``; no ``from .m import _x``."""
    problems = []
    for name, tree in _modules().items():
        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute) and _private(node.attr):
                owner = node.value
                if not (isinstance(owner, ast.Name) and owner.id in ("self", "cls")):
                    problems.append(f"server/core/{name}.py:{node.lineno}: {ast.unparse(node)}")
            elif isinstance(node, ast.ImportFrom):
                problems += [
                    f"server/core/{name}.py:{node.lineno}: imports {a.name} from {node.module}"
                    for a in node.names
                    if _private(a.name)
                ]
    assert not problems, "\n".join(problems)


def _core_imports(name: str, tree: ast.Module) -> set[str]:
    """The server.core modules that module ``name`` imports (anywhere in it, also under
    ``TYPE_CHECKING`` or inside a function)."""
    modules = set(_modules_names())
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level == 1:
                base = node.module
            elif node.level == 0 and node.module and node.module.startswith("server.core"):
                base = node.module.removeprefix("server.core").lstrip(".") or None
            else:
                continue
            if base is None:  # from . import a, b
                found |= {a.name for a in node.names if a.name in modules}
            else:
                found.add(base.split(".")[0])
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("server.core."):
                    found.add(a.name.split(".")[2])
    return (found & modules) - {name}


def _modules_names() -> list[str]:
    return [path.stem for path in CORE.glob("*.py")]


def test_the_core_modules_import_each_other_without_a_cycle() -> None:
    graph = {name: _core_imports(name, tree) for name, tree in _modules().items()}
    graph.pop("__init__", None)
    for deps in graph.values():
        deps.discard("__init__")
    assert _cycles(graph) == []


def test_the_cycle_check_sees_a_cycle() -> None:
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_the_batched_step_does_not_import_the_localizer() -> None:
    """The step works on the filter's state (``filter_state``); the Localizer calls it."""
    mods = _modules()
    for name in ("batch", "batch_stacks", "batch_kernels"):
        assert "localizer" not in _core_imports(name, mods[name]), name
