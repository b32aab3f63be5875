"""``--baseline REV`` (beaconloc.bench.compare): the orchestration, not the timings.

A tiny git repository holds a fake ``beaconloc`` whose ``bench pf`` prints a fixed table
(its figure is the tree's VALUE file times the run's rank) and logs every run, so the
tests see the worktree made and removed, the order of the runs, the arithmetic of the
report and the error paths; no figure here is a time.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
from pathlib import Path

import pytest

from beaconloc.bench import batch, compare, pf, service
from beaconloc.cli import build_parser

FAKE_MAIN = """\
import os, sys
from pathlib import Path

here = Path(__file__).resolve().parent.parent
args = sys.argv[1:]
if "--help" in args:
    print((here / "HELP").read_text())
    sys.exit(0)
if args[:1] == ["import-server"]:
    import server  # not in this tree: must not come from the editable install
log = Path(os.environ["FAKE_BENCH_LOG"])
rank = len(log.read_text().splitlines()) if log.exists() else 0
with log.open("a") as f:
    f.write((here / "NAME").read_text().strip() + " " + " ".join(args) + "\\n")
if (here / "FAIL").exists():
    print("boom: the fake benchmark failed", file=sys.stderr)
    sys.exit(1)
value = float((here / "VALUE").read_text())
print("bench pf: a fake, pinned to nothing")
print("| particles | full ms/step (median) | " + (here / "EXTRA").read_text().strip() + " |")
print("|---|---|---|")
print(f"| 1,000 | {value * (rank + 1):.3f} | 1.0 |")
print(f"| 2,000 | {2 * value * (rank + 1):.3f} | 1.0 |")
"""

HELP = "usage: beaconloc bench pf [--particles N] [--strategies S] [--steps STEPS]"
ARGV = ["bench", "pf", "--particles", "1000", "2000", "--steps", "3"]


def _git(repo: Path, *args: str) -> str:
    cmd = ["git", "-C", str(repo), "-c", "user.name=t", "-c", "user.email=t@t", *args]
    return subprocess.run(cmd, check=True, capture_output=True, text=True).stdout.strip()


def _write(tree: Path, *, name: str, value: float, help_text: str = HELP, extra: str = "x") -> None:
    (tree / "beaconloc").mkdir(parents=True, exist_ok=True)
    (tree / "beaconloc" / "__init__.py").write_text("")
    (tree / "beaconloc" / "__main__.py").write_text(FAKE_MAIN)
    (tree / "NAME").write_text(name)
    (tree / "VALUE").write_text(str(value))
    (tree / "HELP").write_text(help_text)
    (tree / "EXTRA").write_text(extra)


def _commit(repo: Path, message: str) -> str:
    _git(repo, "add", "-A")
    _git(repo, "commit", "-q", "-m", message)
    return _git(repo, "rev-parse", "HEAD")


@pytest.fixture
def repo(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A repository with two commits: "old" (VALUE 4) and HEAD "new" (VALUE 2). Runs log
    to tmp_path/log; temporary directories go to tmp_path/tmp."""
    r = tmp_path / "repo"
    r.mkdir()
    _git(r, "init", "-q")
    _write(r, name="old", value=4.0)
    _commit(r, "old")
    _git(r, "tag", "old")
    _write(r, name="new", value=2.0)
    _commit(r, "new")
    (tmp_path / "tmp").mkdir()
    monkeypatch.setattr(compare.tempfile, "tempdir", str(tmp_path / "tmp"))
    monkeypatch.setenv("FAKE_BENCH_LOG", str(tmp_path / "log"))
    return r


def _runs(tmp_path: Path) -> list[str]:
    return [line.split()[0] for line in (tmp_path / "log").read_text().splitlines()]


def _assert_clean(repo: Path, tmp_path: Path) -> None:
    """No temporary worktree is left: neither in git's list nor on disk."""
    assert _git(repo, "worktree", "list", "--porcelain").count("worktree ") == 1
    assert list((tmp_path / "tmp").iterdir()) == []


def test_runs_alternate_and_report_the_median_of_per_round_ratios(
    repo: Path, tmp_path: Path
) -> None:
    lines = compare.compare(ARGV, rev="old", rounds=3, tree=repo, progress=False)
    # rounds: (current, baseline), (baseline, current), (current, baseline)
    assert _runs(tmp_path) == ["new", "old", "old", "new", "new", "old"]
    assert all(line.split()[1:] == ARGV for line in (tmp_path / "log").read_text().splitlines())
    # the figure of run k (0-based) is VALUE * (k + 1)
    current = [2.0 * 1, 2.0 * 4, 2.0 * 5]
    baseline = [4.0 * 2, 4.0 * 3, 4.0 * 6]
    ratio = statistics.median(c / b for c, b in zip(current, baseline, strict=True))
    assert ratio != pytest.approx(statistics.median(current) / statistics.median(baseline))
    row = f"| 1,000 | full ms/step (median) | {statistics.median(current):.3f} | "
    row += f"{statistics.median(baseline):.3f} | {ratio:.2f} | 0.25 0.67 0.42 |"
    assert row in lines
    assert "| 2,000 | x | 1.000 | 1.000 | 1.00 | 1.00 1.00 1.00 |" in lines
    assert any("current ÷ baseline (median of 3 rounds)" in line for line in lines)
    assert any(line.startswith("baseline: ") and " old" in line for line in lines)
    assert "both say: bench pf: a fake, pinned to nothing" in lines
    _assert_clean(repo, tmp_path)


def test_round_order_alternates_which_tree_goes_first() -> None:
    assert compare.round_order(1) == ["current", "baseline"]
    assert compare.round_order(4) == ["current", "baseline", "baseline", "current"] * 2


def test_the_baseline_runs_in_a_worktree_of_the_revision(
    repo: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    seen: list[tuple[str, Path, bool]] = []
    real = compare.run_tree

    def spy(tree: Path, argv: list[str], *, label: str) -> str:
        listed = str(tree) in _git(repo, "worktree", "list", "--porcelain")
        seen.append((label, tree, listed))
        return real(tree, argv, label=label)

    monkeypatch.setattr(compare, "run_tree", spy)
    compare.compare(ARGV, rev="old", rounds=1, tree=repo, progress=False)
    (help_label, base, listed), *runs = seen
    assert help_label == "baseline" and listed and base.parent.parent == tmp_path / "tmp"
    assert [(label, tree) for label, tree, _ in runs] == [
        ("current", repo.resolve()),
        ("baseline", base),
    ]
    assert not base.exists()
    _assert_clean(repo, tmp_path)


def test_a_run_cannot_import_the_project_from_the_editable_install(repo: Path) -> None:
    with pytest.raises(compare.CompareError, match="No module named 'server'"):
        compare.run_tree(repo, ["import-server"], label="current")


def test_a_dirty_tree_is_refused_unless_allowed(repo: Path, tmp_path: Path) -> None:
    (repo / "VALUE").write_text("3.0")
    with pytest.raises(compare.CompareError, match=r"uncommitted changes.*--allow-dirty"):
        compare.compare(ARGV, rev="old", rounds=1, tree=repo, progress=False)
    assert not (tmp_path / "log").exists()
    lines = compare.compare(ARGV, rev="old", rounds=1, tree=repo, allow_dirty=True, progress=False)
    assert any(line.endswith("+ uncommitted changes") for line in lines)
    assert "| 1,000 | full ms/step (median) | 3.000 | 8.000 | 0.38 | 0.38 |" in lines
    _assert_clean(repo, tmp_path)


def test_an_untracked_file_is_not_dirt(repo: Path) -> None:
    (repo / "scratch.txt").write_text("not tracked")
    assert compare.describe_tree(repo, allow_dirty=False) == _git(
        repo, "rev-parse", "--short", "HEAD"
    )


@pytest.mark.parametrize("rev", ["no-such-rev", "HEAD~5", "0" * 40])
def test_an_unknown_revision_exits_2_without_a_worktree(
    repo: Path, tmp_path: Path, rev: str, capsys: pytest.CaptureFixture[str]
) -> None:
    args = argparse.Namespace(baseline=rev, rounds=1, allow_dirty=False)
    assert compare.run(args, ARGV, tree=repo) == 2
    assert f"error: unknown revision {rev!r}" in capsys.readouterr().err
    assert not (tmp_path / "log").exists()
    _assert_clean(repo, tmp_path)


def test_a_tree_outside_git_exits_2(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    tree = tmp_path / "plain"
    _write(tree, name="new", value=1.0)
    monkeypatch.setenv("GIT_CEILING_DIRECTORIES", str(tmp_path))
    args = argparse.Namespace(baseline="HEAD", rounds=1, allow_dirty=False)
    assert compare.run(args, ARGV, tree=tree) == 2
    assert "is not in a git checkout" in capsys.readouterr().err


def test_no_git_on_path_exits_2(
    repo: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr(compare.shutil, "which", lambda name: None)
    args = argparse.Namespace(baseline="old", rounds=1, allow_dirty=False)
    assert compare.run(args, ARGV, tree=repo) == 2
    assert "no git is on PATH" in capsys.readouterr().err


def test_a_failing_baseline_run_exits_2_and_removes_the_worktree(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    r = tmp_path / "repo"
    r.mkdir()
    _git(r, "init", "-q")
    _write(r, name="old", value=4.0)
    (r / "FAIL").write_text("")
    old = _commit(r, "old, failing")
    (r / "FAIL").unlink()
    _write(r, name="new", value=2.0)
    _commit(r, "new")
    (tmp_path / "tmp").mkdir()
    monkeypatch.setattr(compare.tempfile, "tempdir", str(tmp_path / "tmp"))
    monkeypatch.setenv("FAKE_BENCH_LOG", str(tmp_path / "log"))
    args = argparse.Namespace(baseline=old[:8], rounds=3, allow_dirty=False)
    assert compare.run(args, ARGV, tree=r) == 2
    err = capsys.readouterr().err
    assert "the baseline run (beaconloc bench pf" in err and "exit code 1" in err
    assert "boom: the fake benchmark failed" in err
    assert _runs(tmp_path) == ["new", "old"]  # stopped at the first failure
    _assert_clean(r, tmp_path)


def test_a_baseline_without_an_option_is_refused(
    repo: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    _git(repo, "checkout", "-q", "old")
    (repo / "HELP").write_text("usage: beaconloc bench pf [--particles N]")
    old = _commit(repo, "old without --steps")
    _git(repo, "checkout", "-q", "-")
    args = argparse.Namespace(baseline=old, rounds=1, allow_dirty=False)
    assert compare.run(args, ARGV, tree=repo) == 2
    assert "does not take --steps: choose a later revision" in capsys.readouterr().err
    assert not (tmp_path / "log").exists()
    _assert_clean(repo, tmp_path)


def test_a_baseline_without_the_package_is_refused(repo: Path, tmp_path: Path) -> None:
    empty_tree = "4b825dc642cb6eb9a060e54bf8d69288fbee4904"  # git's built-in empty tree
    empty = _git(repo, "commit-tree", empty_tree, "-m", "before the package")
    with pytest.raises(compare.CompareError, match=r"no beaconloc/__main__\.py"):
        compare.compare(ARGV, rev=empty, rounds=1, tree=repo, progress=False)
    _assert_clean(repo, tmp_path)


def test_ctrl_c_during_a_run_removes_the_worktree(
    repo: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    real = compare.run_tree

    def interrupted(tree: Path, argv: list[str], *, label: str) -> str:
        if "--help" not in argv and label == "baseline":
            raise KeyboardInterrupt
        return real(tree, argv, label=label)

    monkeypatch.setattr(compare, "run_tree", interrupted)
    with pytest.raises(KeyboardInterrupt):
        compare.compare(ARGV, rev="old", rounds=2, tree=repo, progress=False)
    assert _runs(tmp_path) == ["new"]
    _assert_clean(repo, tmp_path)


def test_a_worktree_git_cannot_remove_is_deleted_and_pruned(
    repo: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    real = compare.git

    def no_remove(where: Path, *args: str) -> str:
        if args[:2] == ("worktree", "remove"):
            raise compare.CompareError("git worktree remove: refused (test)")
        return real(where, *args)

    monkeypatch.setattr(compare, "git", no_remove)
    with compare.worktree(repo, "old") as tree:
        assert (tree / "NAME").read_text() == "old"
    _assert_clean(repo, tmp_path)


def test_figures_only_one_tree_prints_are_named(repo: Path, tmp_path: Path) -> None:
    _write(repo, name="new", value=2.0, extra="y")
    _commit(repo, "new column")
    lines = compare.compare(ARGV, rev="old", rounds=1, tree=repo, progress=False)
    assert "| 2,000 | y | 1.000 | 1.000 | 1.00 | 1.00 |" not in lines
    assert "only in current runs: 1,000 y, 2,000 y; only in baseline runs: 1,000 x, 2,000 x" in (
        lines
    )


def test_rounds_below_one_are_refused(repo: Path) -> None:
    with pytest.raises(compare.CompareError, match="--rounds"):
        compare.compare(ARGV, rev="old", rounds=0, tree=repo, progress=False)


# -- parsing and arithmetic on fixed inputs -------------------------------------------

OLD_PF = """\
bench pf: 5 landmarks in view, median of timed steps, pinned to cpu 0
| particles | paper ms/step (median) | full ms/step (median) |
|---|---|---|
| 1,000 | 0.380 | 0.420 |
| 100,000 | 35.100 | 39.000 |
"""
"""``bench pf``'s output as a018468 prints it."""

OLD_BATCH = """\
bench batch: 1000 particles, strategy full, 3-7 landmarks in view, CPU ms per robot-frame \
(median of 40 frames × 3 repeats), pinned to cpu 0
| robots K | one by one ms | batched ms | batched / one by one |
|---|---|---|---|
| 1 | 0.520 | 0.610 | 1.17 |
| 64 | 0.510 | 0.266 | 0.52 |
"""


def test_parse_table_reads_the_old_pf_and_batch_tables() -> None:
    t = compare.parse_table(OLD_PF)
    assert t.key == "particles"
    assert t.columns == ("paper ms/step (median)", "full ms/step (median)")
    assert t.cells == {
        ("1,000", "paper ms/step (median)"): 0.38,
        ("1,000", "full ms/step (median)"): 0.42,
        ("100,000", "paper ms/step (median)"): 35.1,
        ("100,000", "full ms/step (median)"): 39.0,
    }
    assert t.notes == ("bench pf: 5 landmarks in view, median of timed steps, pinned to cpu 0",)
    b = compare.parse_table(OLD_BATCH)
    assert b.key == "robots K"
    assert b.cells[("64", "batched ms")] == 0.266
    assert b.cells[("64", "batched / one by one")] == 0.52


OLD_SERVICE = """\
bench service: 10 Hz per robot, 1000 particles, 10 s measured after 4 s, 1 worker(s), 1 \
shard(s), batch window 0 / 5 ms; target p99 ≤ 20 ms and ≤ 0.1% dropped
| robots | window ms | frames | p50 ms | p99 ms | max ms | dropped | CPU % server / router / \
robots | poses by shard | CPU ms per robot-frame by shard | target |
|---|---|---|---|---|---|---|---|---|---|---|
| 80 | 0 | 8000 | 40.2 | 164.0 | 230.1 | 0.25% | 98 / 12 / 40 | 7980 | 1.55 | missed |
| 80 | 5 | 8000 | 6.1 | 26.0 | 41.0 | 0.00% | 91 / 12 / 40 | 8000 | 1.22 | missed |
window 0 ms: largest robot count meeting the target: none
"""


def test_parse_table_keys_service_rows_by_robots_and_window() -> None:
    t = compare.parse_table(OLD_SERVICE, key_columns=2)
    assert t.key == "robots | window ms"
    assert t.cells[("80 | 0", "p99 ms")] == 164.0
    assert t.cells[("80 | 5", "dropped")] == 0.0
    assert t.cells[("80 | 5", "CPU ms per robot-frame by shard")] == 1.22
    assert ("80 | 0", "target") not in t.cells
    assert ("80 | 0", "CPU % server / router / robots") not in t.cells  # several figures
    cells = compare.summarize([t], [t])
    head, sep, *rows = compare.format_table(t.key, cells, 1)
    assert head.startswith("| robots | window ms | figure |")
    assert sep == "|---|---|---|---|---|---|---|"
    assert "| 80 | 5 | dropped | 0.000 | 0.000 | - | - |" in rows
    assert "| 80 | 0 | p99 ms | 164.000 | 164.000 | 1.00 | 1.00 |" in rows


def test_parse_table_keeps_the_first_table_and_skips_words() -> None:
    text = "intro\n| k | a | b |\n|---|---|---|\n| 1 | 2.5 | n/a |\n\n"
    text += "| k | a |\n|---|---|\n| 9 | 9 |\n"
    t = compare.parse_table(text)
    assert t.cells == {("1", "a"): 2.5}
    with pytest.raises(compare.CompareError, match="no Markdown table"):
        compare.parse_table("error: nothing measured\n")


def test_parse_table_reads_this_trees_pf_output(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr(pf, "pin_one_core", lambda: "not pinned (test)")
    args = build_parser(["bench", "pf"]).parse_args(
        ["bench", "pf", "--particles", "20", "--strategies", "none", "--steps", "1"]
    )
    assert pf.run(args) == 0
    t = compare.parse_table(capsys.readouterr().out)
    assert list(t.cells) == [("20", "none ms/step (median)")]


def test_summarize_pairs_rounds_and_takes_medians() -> None:
    def table(v: float) -> compare.Table:
        return compare.Table(key="k", columns=("a",), cells={("1", "a"): v})

    cells = compare.summarize([table(1), table(3), table(2)], [table(2), table(2), table(8)])
    (c,) = cells
    assert (c.current_median, c.baseline_median) == (2, 2)
    assert c.ratios == (0.5, 1.5, 0.25)
    assert c.ratio_median == 0.5
    assert (
        compare.format_table("k", cells, 3)[2]
        == "| 1 | a | 2.000 | 2.000 | 0.50 | 0.50 1.50 0.25 |"
    )
    other = compare.Table(key="k", columns=("b",), cells={("1", "b"): 1.0})
    with pytest.raises(compare.CompareError, match="shares no figure"):
        compare.summarize([table(1)], [other])


@pytest.mark.parametrize(
    ("module", "argv"),
    [
        (pf, ["bench", "pf", "--particles", "1000", "2000", "--strategies", "full"]),
        (batch, ["bench", "batch", "--robots", "1", "64", "--particles", "500", "--steps", "7"]),
        (
            service,
            [
                *("bench", "service", "--robots", "20", "80", "--duration", "2.5"),
                *("--batch-window-ms", "0", "5"),
            ],
        ),
    ],
)
def test_the_runs_get_the_same_options(module: object, argv: list[str]) -> None:
    parser = build_parser(argv)
    args = parser.parse_args([*argv, "--baseline", "HEAD", "--rounds", "2"])
    child = module.baseline_argv(args)  # type: ignore[attr-defined]
    assert "--baseline" not in child and "--rounds" not in child
    again = vars(parser.parse_args(child))
    measured = {k: v for k, v in vars(args).items() if k not in ("baseline", "rounds", "_run")}
    assert {k: again[k] for k in measured} == measured
    assert again["baseline"] is None


def test_batch_profile_does_not_go_with_a_baseline(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["bench", "batch", "--profile", "--baseline", "HEAD"]
    assert batch.run(build_parser(argv).parse_args(argv)) == 2
    assert "--profile does not go with --baseline" in capsys.readouterr().err


def test_child_environment_pins_the_tree(tmp_path: Path) -> None:
    env = compare.child_env(tmp_path)
    assert env["PYTHONPATH"] == str(tmp_path)
    command = compare.child_command(tmp_path, ["bench", "pf"])
    assert command[0] == sys.executable and command[-2:] == ["bench", "pf"]
    assert f"tree = os.path.realpath({str(tmp_path)!r})" in command[2]
