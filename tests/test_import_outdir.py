"""No import replaces a scenario already in its output directory without ``--force``:
``beaconloc import mrclam``, ``carmen`` and ``rosbag`` share one refusal
(:mod:`beaconloc.commands.outdir`), given before the input is even read."""

from __future__ import annotations

from pathlib import Path

import pytest

from beaconloc.cli import main

IMPORTS = {
    "mrclam": ["import", "mrclam", "{src}", "--robot", "1", "{out}"],
    "carmen": ["import", "carmen", "{src}", "{out}"],
    "rosbag": ["import", "rosbag", "{src}", "{out}"],
}


@pytest.mark.parametrize("kind", sorted(IMPORTS))
def test_an_existing_scenario_is_kept_and_the_user_told_of_force(
    kind: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    out.mkdir()
    kept = out / "scenario.json"
    kept.write_text('{"the user\'s": "scenario"}')
    src = tmp_path / "no-such-input"  # never read: the refusal comes first
    argv = [a.format(src=src, out=out) for a in IMPORTS[kind]]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert f"error: {out} already holds a scenario; pass --force to overwrite" in err
    assert kept.read_text() == '{"the user\'s": "scenario"}'
    assert sorted(p.name for p in out.iterdir()) == ["scenario.json"]
    # with --force the command goes on to its input (here missing: its own error, not this)
    assert main([*argv, "--force"]) != 0
    assert "already holds a scenario" not in capsys.readouterr().err
