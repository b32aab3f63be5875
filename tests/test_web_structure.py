"""Structural rules of the web viewer: its modules import one another one way (no circle,
also not under ``TYPE_CHECKING`` or inside a function), no part of the viewer imports the
viewer that composes it (:mod:`web.viewer.app`), and no module touches another object's
private members (the parts share the view state and the command port they are handed)."""

from __future__ import annotations

import ast
import re
from pathlib import Path

from tests.structure import cycles, private_reach_ins

ROOT = Path(__file__).resolve().parents[1]
WEB = ROOT / "web"
VISER_INTERNALS = {
    "web/auth.py: getattr(server, '_websock_server', None)",
    "web/auth.py: getattr(ws, '_live_connections', None)",
    "web/auth.py: getattr(ws, '_client_state_from_id', None)",
}
"""The one deliberate reach-in: :func:`web.auth.guard_origins` closes a websocket with a
refused Origin inside viser's server (viser has no public hook before it serves a
connection), checks that the internals are there and refuses to start if not."""


def _module_name(path: Path) -> str:
    """``web/viewer/app.py`` → ``web.viewer.app``; a package's ``__init__.py`` is the
    package (``web/viewer/__init__.py`` → ``web.viewer``)."""
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _sources() -> dict[str, tuple[Path, ast.Module]]:
    return {
        _module_name(path): (path, ast.parse(path.read_text(), filename=str(path)))
        for path in sorted(WEB.rglob("*.py"))
    }


def imports_of(name: str, tree: ast.Module, modules: set[str], packages: set[str]) -> set[str]:
    """The modules of ``modules`` that module ``name`` imports, anywhere in it (also under
    ``TYPE_CHECKING`` or inside a function).

    ``from p import x`` is an import of the module ``p.x`` when that is a module, else of
    ``p`` (a package: its ``__init__``). A package's ``__init__`` that Python runs before
    one of its modules is no edge: every module would import its package, and a package
    that re-exports its modules would be a circle with each.

    Args:
        name: The importing module (dotted).
        tree: Its syntax tree.
        modules: Every module of the graph (dotted; a package by its own name).
        packages: The modules of ``modules`` that are packages.
    """
    here = name if name in packages else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = here.split(".")
                if node.level > 1:
                    base = base[: -(node.level - 1)]
                target = ".".join([*base, node.module] if node.module else base)
            else:
                target = node.module or ""
            for alias in node.names:
                sub = f"{target}.{alias.name}"
                found.add(sub if sub in modules else target)
        elif isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names}
    return (found & modules) - {name}


def _graph() -> dict[str, set[str]]:
    sources = _sources()
    modules = set(sources)
    packages = {n for n, (path, _) in sources.items() if path.name == "__init__.py"}
    return {n: imports_of(n, tree, modules, packages) for n, (_, tree) in sources.items()}


def test_the_web_modules_import_each_other_without_a_circle() -> None:
    graph = _graph()
    assert graph.get("web.viewer.app")  # the check sees imports
    assert cycles(graph) == []


def test_no_part_of_the_viewer_imports_the_viewer() -> None:
    """Only the packages that re-export it (and tools beside the viewer) import
    :mod:`web.viewer.app`; the parts are handed what they need."""
    graph = _graph()
    parts = [n for n in graph if n.startswith("web.viewer.") and n != "web.viewer.app"]
    assert len(parts) >= 8
    assert [n for n in parts if "web.viewer.app" in graph[n]] == []


def test_no_web_module_reaches_into_another_objects_private_members() -> None:
    """``obj._x`` only where ``obj`` is ``self`` or ``cls``; no ``from m import _x`` (but
    :data:`VISER_INTERNALS`, into viser's own server)."""
    problems = []
    for path, tree in _sources().values():
        problems += private_reach_ins(str(path.relative_to(ROOT)), tree)
    found = {re.sub(r":\d+: ", ": ", p, count=1) for p in problems}
    assert sorted(found - VISER_INTERNALS) == []
    assert found >= VISER_INTERNALS  # the check sees a reach-in


def _graph_of(
    sources: dict[str, str], packages: frozenset[str] = frozenset()
) -> dict[str, set[str]]:
    modules = set(sources)
    return {n: imports_of(n, ast.parse(src), modules, set(packages)) for n, src in sources.items()}


def test_the_checks_see_a_circle_through_type_checking_a_function_or_a_relative_import() -> None:
    type_checking = {
        "web.viewer.app": "from web.viewer.panel import Panel\n",
        "web.viewer.panel": (
            "from typing import TYPE_CHECKING\n"
            "if TYPE_CHECKING:\n    from web.viewer.app import Viewer\n"
        ),
    }
    assert cycles(_graph_of(type_checking)) == [["web.viewer.app", "web.viewer.panel"]]
    in_function = {
        "web.viewer.app": "import web.viewer.camera\n",
        "web.viewer.camera": "def f():\n    from . import app\n",
    }
    assert cycles(_graph_of(in_function)) == [["web.viewer.app", "web.viewer.camera"]]
    through_package = {
        "web.viewer": "from web.viewer.app import Viewer\n",
        "web.viewer.app": "from web.viewer.panel import Panel\n",
        "web.viewer.panel": "from web.viewer import Viewer\n",
    }
    found = cycles(_graph_of(through_package, frozenset({"web.viewer"})))
    assert found == [["web.viewer", "web.viewer.app", "web.viewer.panel"]]
    one_way = {
        "web": "from web.viewer import Viewer\n",
        "web.viewer": "from web.viewer.app import Viewer\n",
        "web.viewer.app": "from web import geometry\nfrom web.viewer.state import ViewState\n",
        "web.viewer.state": "from .config import LAYERS\n",
        "web.viewer.config": "from web import geometry as geo\n",
        "web.geometry": "import numpy\n",
    }
    graph = _graph_of(one_way, frozenset({"web", "web.viewer"}))
    assert graph["web.viewer.app"] == {"web.geometry", "web.viewer.state"}
    assert graph["web.viewer.state"] == {"web.viewer.config"}
    assert cycles(graph) == []


def test_the_checks_see_a_part_reaching_into_the_viewer() -> None:
    source = (
        "class Actions:\n"
        "    def kidnap(self):\n"
        "        with self.viewer._state_lock:\n"
        "            self._seq += 1\n"
        "        getattr(self.viewer, '_bus').publish()\n"
        "        self.viewer.__class__\n"
        "from web.viewer.app import _private_helper\n"
    )
    found = sorted(private_reach_ins("actions.py", ast.parse(source)))
    assert found == [
        "actions.py:3: self.viewer._state_lock",
        "actions.py:5: getattr(self.viewer, '_bus')",
        "actions.py:7: imports _private_helper from web.viewer.app",
    ]
