"""Repository-wide rules: the core is pure and light; clients never import the core."""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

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
    # OpenCV only where an algorithm needs it (DESIGN.md): the grid's distance transform.
    opencv_allowed = {"grid.py"}
    banned_calls = {"time", "datetime", "random", "os", "socket", "threading", "pathlib", "io"}
    problems = []
    for path in sorted((ROOT / "server" / "core").rglob("*.py")):
        for line, mod in _imports(path):
            top = mod.split(".")[0]
            if top == "cv2" and path.parent.name == "core" and path.name in opencv_allowed:
                continue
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


# What each top-level package may import of the project's own packages (DESIGN.md, layers).
# An entry is a prefix of a dotted module name; a package's imports of itself are always allowed.
PACKAGE_RULES: dict[str, tuple[str, ...]] = {
    "server": ("server",),  # neither the simulator, the viewer nor the composition root
    "clients": ("clients", "server.protocol"),  # the world must not share the estimator's code
    "web": ("web", "server"),  # the viewer renders the server's state; never the simulator
    "beaconloc": ("beaconloc", "server", "clients", "web"),  # the composition root wires them
}
PROJECT = ("server", "clients", "web", "beaconloc")


def package_violations(root: Path) -> list[str]:
    """Every import in ``root``'s packages that breaks :data:`PACKAGE_RULES`, as
    ``path:line imports module`` (relative imports are resolved against the file)."""
    problems = []
    for package, allowed in PACKAGE_RULES.items():
        for path in sorted((root / package).rglob("*.py")):
            rel = path.relative_to(root)
            for line, mod in _imports_resolved(path, rel):
                if mod.split(".")[0] not in PROJECT:
                    continue
                if not any(mod == a or mod.startswith(a + ".") for a in allowed):
                    problems.append(f"{rel}:{line} imports {mod}")
    return problems


def _imports_resolved(path: Path, rel: Path) -> list[tuple[int, str]]:
    found = []
    here = list(rel.with_suffix("").parts)[:-1]  # the file's package
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = here[: len(here) - node.level + 1] if node.level else []
            mod = ".".join([*base, *([node.module] if node.module else [])])
            found.append((node.lineno, mod))
    return found


def test_every_package_imports_only_what_its_layer_allows() -> None:
    problems = package_violations(ROOT)
    assert not problems, "\n".join(problems)


@pytest.mark.parametrize(
    ("file", "source", "expected"),
    [
        (
            "server/service/x.py",
            "import clients.sim\n",
            "server/service/x.py:1 imports clients.sim",
        ),
        ("server/x.py", "from web.viewer import Viewer\n", "server/x.py:1 imports web.viewer"),
        ("server/x.py", "from beaconloc import cli\n", "server/x.py:1 imports beaconloc"),
        ("clients/x.py", "from server.core import se2\n", "clients/x.py:1 imports server.core"),
        ("clients/sim/x.py", "from ...server import core\n", "clients/sim/x.py:1 imports server"),
        ("web/x.py", "import clients.robot\n", "web/x.py:1 imports clients.robot"),
    ],
)
def test_the_package_rules_catch_a_wrong_import(
    tmp_path: Path, file: str, source: str, expected: str
) -> None:
    (tmp_path / file).parent.mkdir(parents=True, exist_ok=True)
    (tmp_path / file).write_text(source)
    (tmp_path / "web" / "ok.py").parent.mkdir(parents=True, exist_ok=True)
    (tmp_path / "web" / "ok.py").write_text("from server.core import se2\nfrom . import ok\n")
    assert package_violations(tmp_path) == [expected]


def test_protocol_imports_no_transport() -> None:
    problems = []
    for path in sorted((ROOT / "server" / "protocol").rglob("*.py")):
        for line, mod in _imports(path):
            if mod.split(".")[0] in HEAVY:
                problems.append(f"{path.relative_to(ROOT)}:{line} imports {mod}")
    assert not problems, "\n".join(problems)
