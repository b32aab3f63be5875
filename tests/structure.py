"""Helpers of the structure tests (tests/test_core_structure.py, tests/test_web_structure.py):
the circles of an import graph, and the reach-ins into other objects' private members."""

from __future__ import annotations

import ast


def private(name: str) -> bool:
    """``_x`` and ``__x``, not ``__dunder__``."""
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


_ATTRIBUTE_CALLS = ("getattr", "setattr", "hasattr", "delattr")


def private_reach_ins(label: str, tree: ast.Module) -> list[str]:
    """Where a module touches another object's private member: ``obj._x`` (also through
    ``getattr(obj, "_x")`` and its kin) where ``obj`` is not ``self`` or ``cls``, and
    ``from m import _x``.

    Args:
        label: The module's name in the messages (a path, say).
        tree: The module's syntax tree.

    Returns:
        One line per reach-in: ``label:line: what``.
    """

    def own(owner: ast.expr) -> bool:
        return isinstance(owner, ast.Name) and owner.id in ("self", "cls")

    def reaches(node: ast.AST) -> bool:
        if isinstance(node, ast.Attribute):
            return private(node.attr) and not own(node.value)
        return (
            isinstance(node, ast.Call)
            and isinstance(node.func, ast.Name)
            and node.func.id in _ATTRIBUTE_CALLS
            and len(node.args) >= 2
            and isinstance(node.args[1], ast.Constant)
            and isinstance(node.args[1].value, str)
            and private(node.args[1].value)
            and not own(node.args[0])
        )

    problems = []
    for node in ast.walk(tree):
        if reaches(node):
            problems.append(f"{label}:{node.lineno}: {ast.unparse(node)}")
        elif isinstance(node, ast.ImportFrom):
            problems += [
                f"{label}:{node.lineno}: imports {a.name} from {node.module}"
                for a in node.names
                if private(a.name)
            ]
    return problems


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for u in sorted(graph[v]):
            if u not in index:
                visit(u)
                low[v] = min(low[v], low[u])
            elif u in on_stack:
                low[v] = min(low[v], index[u])
        if low[v] == index[v]:
            comp = []
            while True:
                u = stack.pop()
                on_stack.discard(u)
                comp.append(u)
                if u == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out
