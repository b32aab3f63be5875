"""``--baseline REV``: a benchmark run on this tree and on an earlier revision, interleaved.

The revision is checked out into a temporary git worktree (``git worktree add --detach``),
removed afterwards whatever happens (an error, Ctrl-C, SIGTERM). Each round runs the
benchmark once on each tree, the order alternating from round to round (current first in
rounds 1, 3, 5...), so that a change of the machine's load falls on both alike. Every run
is its own process: the same interpreter (this one, so the same venv), ``PYTHONPATH`` and
working directory set to its tree, and the venv's editable-install finder switched off, so
that no module of one tree is imported by the other (checked: a run that imported a project
module from outside its tree fails). The processes a run starts itself (``bench service``'s
router, server and robots) inherit its ``PYTHONPATH`` and directory, which come before the
editable install, so they too import the tree's packages.

A run is the tree's own ``python -m beaconloc bench NAME ...``, given only options that both
revisions take, and the parent reads its Markdown table: the one format every revision of
``bench pf``, ``bench batch`` and ``bench service`` prints. A cell is one figure of one
configuration (a row, a column); the report gives, per cell, the median over the rounds of
each tree, the median of the per-round ratios current ÷ baseline (below 1: the current code
is faster) and every round's ratio.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import FrameType

PROJECT_PACKAGES = ("beaconloc", "beaconloc_msgs", "clients", "server", "web")

CHILD_PRELUDE = """\
import os, runpy, sys
tree = os.path.realpath({tree!r})
def ours(x):
    return not getattr(x, "__module__", "").startswith("__editable__")
sys.meta_path[:] = [f for f in sys.meta_path if ours(f)]
sys.path_hooks[:] = [h for h in sys.path_hooks if ours(h)]
sys.path[:] = [p for p in sys.path if not p.startswith("__editable__")]
sys.path_importer_cache.clear()
sys.argv[0] = "beaconloc"
try:
    runpy.run_module("beaconloc", run_name="__main__", alter_sys=True)
finally:
    for name, mod in list(sys.modules.items()):
        f = getattr(mod, "__file__", None) or ""
        if name.split(".")[0] in {packages!r} and not f.startswith(tree + os.sep):
            if f and not os.path.realpath(f).startswith(tree + os.sep):
                sys.stderr.write(f"error: {{name}} was imported from {{f}}, outside {{tree}}\\n")
                os._exit(3)
"""
"""Runs ``beaconloc`` as ``python -m beaconloc`` would, with the editable install's finder
removed, and fails the run if a project module came from outside the tree."""


class CompareError(Exception):
    """A comparison that cannot be made: the message says why (exit code 2)."""


@dataclass(frozen=True)
class Table:
    """One run's Markdown table.

    ``key`` is the header of the key columns (what a row is: "particles", "robots K",
    "robots | window ms"), ``columns`` the other header cells, ``cells`` each numeric
    cell by (row key, column) in the table's order."""

    key: str
    columns: tuple[str, ...]
    cells: dict[tuple[str, str], float]
    notes: tuple[str, ...] = ()
    """The output's lines outside the table (its description: what, how, pinning)."""


@dataclass(frozen=True)
class Cell:
    """One configuration's figure compared over the rounds."""

    row: str
    column: str
    current: tuple[float, ...]
    baseline: tuple[float, ...]

    @property
    def current_median(self) -> float:
        return statistics.median(self.current)

    @property
    def baseline_median(self) -> float:
        return statistics.median(self.baseline)

    @property
    def ratios(self) -> tuple[float, ...]:
        """current ÷ baseline of each round (rounds where the baseline is 0 left out)."""
        return tuple(c / b for c, b in zip(self.current, self.baseline, strict=True) if b != 0)

    @property
    def ratio_median(self) -> float:
        r = self.ratios
        return statistics.median(r) if r else float("nan")


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The comparison's options, shared by every benchmark that takes ``--baseline``."""
    g = p.add_argument_group("comparison with an earlier revision")
    g.add_argument(
        "--baseline",
        metavar="REV",
        help="also run the benchmark on git revision REV (a temporary worktree), interleaved "
        "with this tree, and report both and their ratio",
    )
    g.add_argument("--rounds", type=int, default=5, help="runs per tree with --baseline")
    g.add_argument(
        "--allow-dirty",
        action="store_true",
        help="with --baseline, measure this tree even with uncommitted changes",
    )


def parse_table(text: str, *, key_columns: int = 1) -> Table:
    """The first Markdown table in ``text``: header, separator, rows.

    A row's key is its first ``key_columns`` cells (joined by " | ", so that the key
    stays that many columns of the report). Cells that are not numbers are left out; a
    number may have thousands separators ("1,000") and a trailing "%". Raises
    CompareError if there is no table.
    """
    rows: list[list[str]] = []
    notes: list[str] = []
    for line in text.splitlines():
        s = line.strip()
        if s.startswith("|"):
            cells = [c.strip() for c in s.strip("|").split("|")]
            if rows and all(c and set(c) <= set("-: ") for c in cells):
                continue  # the separator
            rows.append(cells)
        elif rows:
            break  # the table's end
        elif s:
            notes.append(s)
    if len(rows) < 2:
        raise CompareError("no Markdown table with rows in the benchmark's output")
    k = key_columns
    columns = rows[0][k:]
    out: dict[tuple[str, str], float] = {}
    for row in rows[1:]:
        for col, cell in zip(columns, row[k:], strict=False):
            try:
                out[(" | ".join(row[:k]), col)] = float(cell.replace(",", "").removesuffix("%"))
            except ValueError:
                continue
    return Table(key=" | ".join(rows[0][:k]), columns=tuple(columns), cells=out, notes=tuple(notes))


def round_order(rounds: int) -> list[str]:
    """The runs in order: "current"/"baseline", current first in even rounds (0-based)."""
    order: list[str] = []
    for r in range(rounds):
        pair = ["current", "baseline"]
        order += pair if r % 2 == 0 else pair[::-1]
    return order


def summarize(current: Sequence[Table], baseline: Sequence[Table]) -> list[Cell]:
    """Per cell present in every run of both trees, its figures round by round, in the
    current table's order. Raises CompareError when no cell is common."""
    if not current or len(current) != len(baseline):
        raise CompareError("summarize: as many runs of each tree are needed, at least one")
    keys = [k for k in current[0].cells if all(k in t.cells for t in (*current, *baseline))]
    if not keys:
        raise CompareError(
            f"the baseline's table shares no figure with the current one "
            f"(current columns {list(current[0].columns)}, "
            f"baseline columns {list(baseline[0].columns)})"
        )
    return [
        Cell(
            row=row,
            column=col,
            current=tuple(t.cells[(row, col)] for t in current),
            baseline=tuple(t.cells[(row, col)] for t in baseline),
        )
        for row, col in keys
    ]


def left_out(current: Sequence[Table], baseline: Sequence[Table], cells: Sequence[Cell]) -> str:
    """A line naming the figures that only one tree printed ("" when none)."""
    kept = {(c.row, c.column) for c in cells}
    only_cur = sorted({k for t in current for k in t.cells} - kept)
    only_base = sorted({k for t in baseline for k in t.cells} - kept)
    parts = []
    if only_cur:
        parts.append("only in current runs: " + ", ".join(f"{r} {c}" for r, c in only_cur))
    if only_base:
        parts.append("only in baseline runs: " + ", ".join(f"{r} {c}" for r, c in only_base))
    return "; ".join(parts)


def format_table(key: str, cells: Sequence[Cell], rounds: int) -> list[str]:
    """The report's Markdown table: one row per cell, with the ratios of the rounds in
    their order ("-" for a ratio without a round whose baseline figure is non-zero)."""
    lines = [
        f"| {key} | figure | current (median) | baseline (median) | "
        f"current ÷ baseline (median of {rounds} rounds) | ratio by round |",
        "|" + "---|" * (key.count(" | ") + 6),
    ]
    for c in cells:
        ratio = f"{c.ratio_median:.2f}" if c.ratios else "-"
        by_round = " ".join(f"{r:.2f}" for r in c.ratios) or "-"
        lines.append(
            f"| {c.row} | {c.column} | {c.current_median:.3f} | {c.baseline_median:.3f} | "
            f"{ratio} | {by_round} |"
        )
    return lines


# -- git and the worktree ---------------------------------------------------------------


def git(repo: Path, *args: str) -> str:
    """``git -C repo args...``'s stdout, stripped; CompareError with git's message if it
    fails or git is missing."""
    exe = shutil.which("git")
    if exe is None:
        raise CompareError("--baseline needs git, and no git is on PATH")
    proc = subprocess.run(
        [exe, "-C", str(repo), *args], capture_output=True, text=True, check=False
    )
    if proc.returncode != 0:
        msg = proc.stderr.strip().splitlines()
        raise CompareError(f"git {' '.join(args)}: {msg[-1] if msg else 'failed'}")
    return proc.stdout.strip()


def this_tree() -> Path:
    """The tree whose ``beaconloc`` package is running (the current code)."""
    return Path(__file__).resolve().parents[2]


def describe_tree(tree: Path, *, allow_dirty: bool) -> str:
    """This tree's HEAD (short) and "+ uncommitted changes" when tracked files differ.
    Raises CompareError if ``tree`` is not a git checkout's top, or is dirty and not
    ``allow_dirty``."""
    try:
        top = Path(git(tree, "rev-parse", "--show-toplevel")).resolve()
    except CompareError as err:
        raise CompareError(f"{tree} is not in a git checkout ({err})") from None
    if top != tree.resolve():
        raise CompareError(f"{tree} is not the top of its git checkout ({top} is)")
    head = git(tree, "rev-parse", "--short", "HEAD")
    if git(tree, "status", "--porcelain", "--untracked-files=no"):
        if not allow_dirty:
            raise CompareError(
                f"{tree} has uncommitted changes: commit them, or pass --allow-dirty to "
                f"measure them as they are"
            )
        return f"{head} + uncommitted changes"
    return head


def resolve(tree: Path, rev: str) -> str:
    """``rev``'s full commit id; CompareError naming ``rev`` when git does not know it."""
    try:
        return git(tree, "rev-parse", "--verify", "--quiet", f"{rev}^{{commit}}")
    except CompareError:
        raise CompareError(f"unknown revision {rev!r} (not a commit of {tree})") from None


@contextlib.contextmanager
def worktree(repo: Path, commit: str) -> Iterator[Path]:
    """``commit`` checked out (detached) in a new temporary directory, yielded; the
    worktree is removed on the way out, whatever ends the block. Only if git could not
    remove it (and still lists it) are its files deleted and git's list pruned."""
    tmp = Path(tempfile.mkdtemp(prefix="beaconloc-baseline-"))
    path = tmp / "tree"
    try:
        git(repo, "worktree", "add", "--detach", "--quiet", str(path), commit)
        yield path
    finally:
        try:
            git(repo, "worktree", "remove", "--force", str(path))
        except CompareError:
            shutil.rmtree(tmp, ignore_errors=True)
            with contextlib.suppress(CompareError):
                if str(path) in git(repo, "worktree", "list", "--porcelain"):
                    git(repo, "worktree", "prune")
        shutil.rmtree(tmp, ignore_errors=True)


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """SIGTERM raises KeyboardInterrupt inside the block (so ``finally`` clauses run),
    when this is the main thread."""
    try:
        old = signal.signal(signal.SIGTERM, _raise_interrupt)
    except ValueError:  # not the main thread
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def _raise_interrupt(signum: int, frame: FrameType | None) -> None:
    raise KeyboardInterrupt


# -- running --------------------------------------------------------------------------


def child_command(tree: Path, bench_argv: Sequence[str]) -> list[str]:
    """The command line of one run on ``tree``: this interpreter, the prelude (which
    imports the project's packages from ``tree`` only), ``bench_argv``."""
    prelude = CHILD_PRELUDE.format(tree=str(tree), packages=PROJECT_PACKAGES)
    return [sys.executable, "-c", prelude, *bench_argv]


def child_env(tree: Path) -> dict[str, str]:
    """The environment of a run on ``tree``: this one, with ``PYTHONPATH`` the tree and
    without ``PYTHONSAFEPATH``."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    env.pop("PYTHONSAFEPATH", None)
    return env


def run_tree(tree: Path, bench_argv: Sequence[str], *, label: str) -> str:
    """One run of ``beaconloc`` with ``bench_argv`` on ``tree``: its stdout. CompareError
    with the end of its stderr if it fails."""
    proc = subprocess.run(
        child_command(tree, bench_argv),
        cwd=tree,
        env=child_env(tree),
        capture_output=True,
        text=True,
        check=False,
    )
    if proc.returncode != 0:
        tail = "\n  ".join(proc.stderr.strip().splitlines()[-8:])
        raise CompareError(
            f"the {label} run (beaconloc {' '.join(bench_argv)}) failed with exit code "
            f"{proc.returncode}:\n  {tail}"
        )
    return proc.stdout


def check_options(tree: Path, bench_argv: Sequence[str], *, label: str) -> None:
    """CompareError when the tree's benchmark does not list an option of ``bench_argv``
    in its ``--help`` (a revision older than the option)."""
    if not (tree / "beaconloc" / "__main__.py").is_file():
        raise CompareError(f"the {label} revision has no beaconloc/__main__.py to run")
    words = [a for a in bench_argv if not a.startswith("-")][:2]
    text = run_tree(tree, [*words, "--help"], label=label)
    missing = [a for a in bench_argv if a.startswith("--") and a not in text]
    if missing:
        raise CompareError(
            f"the {label} revision's `beaconloc {' '.join(words)}` does not take "
            f"{', '.join(missing)}: choose a later revision"
        )


def compare(
    bench_argv: Sequence[str],
    *,
    rev: str,
    rounds: int,
    tree: Path | None = None,
    allow_dirty: bool = False,
    key_columns: int = 1,
    progress: bool = True,
) -> list[str]:
    """Run ``beaconloc bench_argv...`` ``rounds`` times on ``tree`` (default: this one)
    and on revision ``rev``, interleaved (:func:`round_order`); returns the report's lines.

    Args:
        bench_argv: the benchmark's command line after ``beaconloc`` (``["bench", "pf",
            "--particles", "1000"]``), options that both revisions take.
        rev: a git revision of ``tree``'s repository.
        rounds: runs per tree, ≥ 1.
        tree: the current code's checkout (its top directory).
        allow_dirty: measure ``tree`` although tracked files have uncommitted changes.
        key_columns: how many of the table's first columns name a configuration.
        progress: write a line per run to stderr.

    Raises CompareError (git, the revision, a failed run, tables with nothing in common).
    """
    if rounds < 1:
        raise CompareError("--rounds must be ≥ 1")
    tree = (tree or this_tree()).resolve()
    head = describe_tree(tree, allow_dirty=allow_dirty)
    commit = resolve(tree, rev)
    subject = git(tree, "log", "-1", "--format=%h %cs %s", commit)
    load_start = os.getloadavg()[0]
    with sigterm_as_interrupt(), worktree(tree, commit) as base_tree:
        trees = {"current": tree, "baseline": base_tree}
        check_options(base_tree, bench_argv, label="baseline")
        tables: dict[str, list[Table]] = {"current": [], "baseline": []}
        for i, label in enumerate(round_order(rounds)):
            if progress:
                print(f"round {i // 2 + 1}/{rounds}: {label}", file=sys.stderr, flush=True)
            out = run_tree(trees[label], bench_argv, label=label)
            try:
                tables[label].append(parse_table(out, key_columns=key_columns))
            except CompareError as err:
                raise CompareError(f"the {label} run's output: {err}") from None
    load_end = os.getloadavg()[0]
    cells = summarize(tables["current"], tables["baseline"])
    cur, base = tables["current"][0], tables["baseline"][0]
    lines = [
        f"{' '.join(bench_argv[:2])} against {rev}: {rounds} rounds, each tree in its own "
        f"process, the order alternating (current first in odd rounds)",
        f"current: {tree} at {head}",
        f"baseline: {subject}",
        f"load average (1 min): {load_start:.2f} at the start, {load_end:.2f} at the end",
    ]
    if cur.notes == base.notes:
        lines += [f"both say: {n}" for n in cur.notes]
    else:
        lines += [f"current says: {n}" for n in cur.notes]
        lines += [f"baseline says: {n}" for n in base.notes]
    lines += format_table(cur.key, cells, rounds)
    if extra := left_out(tables["current"], tables["baseline"], cells):
        lines.append(extra)
    return lines


def run(
    args: argparse.Namespace,
    bench_argv: Sequence[str],
    *,
    tree: Path | None = None,
    key_columns: int = 1,
) -> int:
    """The ``--baseline`` path of a benchmark's ``run``: prints the report; 0, or 2 with
    the reason on stderr when the comparison cannot be made."""
    try:
        lines = compare(
            bench_argv,
            rev=args.baseline,
            rounds=args.rounds,
            tree=tree,
            allow_dirty=args.allow_dirty,
            key_columns=key_columns,
        )
    except CompareError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    for line in lines:
        print(line, flush=True)
    return 0
