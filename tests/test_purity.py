"""Repository-wide rules: the core is pure and light; clients never import the core."""

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ["zenoh", "fastapi", "uvicorn", "viser", "starlette", "matplotlib"]


def test_importing_core_loads_no_adapters() -> None:
    code = (
        "import sys, server.core, server.core.localizer, server.core.metrics;"
        f"bad = [m for m in {HEAVY!r} if m in sys.modules];"
        "print(','.join(bad))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "", f"server.core pulled in: {out.stdout.strip()}"


def _imports(path: Path) -> list[tuple[int, str]]:
    tree = ast.parse(path.read_text(), filename=str(path))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.append((node.lineno, node.module))
    return found


def test_core_imports_only_numpy_and_stdlib_math() -> None:
    allowed = {"numpy", "__future__", "dataclasses", "typing", "enum", "collections", "math"}
    banned_calls = {"time", "datetime", "random", "os", "socket", "threading", "pathlib", "io"}
    problems = []
    for path in sorted((ROOT / "server" / "core").rglob("*.py")):
        for line, mod in _imports(path):
            top = mod.split(".")[0]
            if top not in allowed:
                problems.append(f"{path.relative_to(ROOT)}:{line} imports {mod}")
            if top in banned_calls:
                problems.append(f"{path.relative_to(ROOT)}:{line} uses {mod} (I/O, clock or RNG)")
        src = path.read_text()
        for bad in (
            "np.random.seed",
            "np.random.rand(",
            "np.random.normal(",
            "np.random.uniform(",
            "print(",
        ):
            if bad in src:
                problems.append(f"{path.relative_to(ROOT)} contains {bad!r}")
    assert not problems, "\n".join(problems)


def test_clients_never_import_the_estimator() -> None:
    problems = []
    for path in sorted((ROOT / "clients").rglob("*.py")):
        for line, mod in _imports(path):
            if mod.startswith("server") and not mod.startswith("server.protocol"):
                problems.append(f"{path.relative_to(ROOT)}:{line} imports {mod}")
    assert not problems, "\n".join(problems)


def test_server_layers_below_the_harness_never_import_clients() -> None:
    problems = []
    for layer in ("core", "protocol", "service"):
        for path in sorted((ROOT / "server" / layer).rglob("*.py")):
            for line, mod in _imports(path):
                if mod.split(".")[0] == "clients":
                    problems.append(f"{path.relative_to(ROOT)}:{line} imports {mod}")
    assert not problems, "\n".join(problems)


def test_protocol_imports_no_transport() -> None:
    problems = []
    for path in sorted((ROOT / "server" / "protocol").rglob("*.py")):
        for line, mod in _imports(path):
            if mod.split(".")[0] in HEAVY:
                problems.append(f"{path.relative_to(ROOT)}:{line} imports {mod}")
    assert not problems, "\n".join(problems)
