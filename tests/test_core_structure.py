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


def _package_imports(tops: tuple[str, ...]) -> dict[str, set[str]]:
    """Every module of the packages ``tops`` with the modules of those packages that it
    imports, anywhere in it (also under ``TYPE_CHECKING`` or inside a function). A
    ``from p import x`` counts as importing ``p.x`` when that is a module, else ``p``."""
    files = {}
    for top in tops:
        for path in (ROOT / top).rglob("*.py"):
            parts = path.relative_to(ROOT).with_suffix("").parts
            package = parts[-1] == "__init__"
            files[".".join(parts[:-1] if package else parts)] = (path, package)

    def known(name: str) -> str | None:
        while name and name not in files:
            name = name.rpartition(".")[0]
        return name or None

    graph: dict[str, set[str]] = {}
    for name, (path, package) in files.items():
        here = name if package else name.rpartition(".")[0]
        found: set[str | None] = set()
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.Import):
                found |= {known(a.name) for a in node.names}
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    up = here.split(".")[: len(here.split(".")) - node.level + 1]
                    base = ".".join([*up, *([node.module] if node.module else [])])
                else:
                    base = node.module or ""
                for a in node.names:
                    sub = f"{base}.{a.name}"
                    found.add(sub if sub in files else known(base))
        graph[name] = {m for m in found if m is not None} - {name}
    return graph


def test_server_and_beaconloc_modules_import_each_other_without_a_cycle() -> None:
    """The whole of ``server/`` and ``beaconloc/``, one module a node."""
    graph = _package_imports(("server", "beaconloc"))
    assert "beaconloc.bench.batch" in graph and "server.core.se2" in graph["server.core.motion"]
    assert _cycles(graph) == []
