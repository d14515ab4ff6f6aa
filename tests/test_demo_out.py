"""`uavsched demo` without --out writes into a new folder under demo-out/ (ignored by git): it never
replaces an earlier run's outputs, the docs' pictures or a report."""

from __future__ import annotations

import subprocess
from datetime import datetime
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from scheduler import demo as uavsched_demo
from scheduler.cli import app
from scheduler.demo import DEFAULT_OUT, DemoOptions, new_out_dir

ROOT = Path(__file__).resolve().parents[1]
NOON = datetime(2026, 12, 25, 12, 0, 5)


def test_new_out_dir_is_a_fresh_folder_per_run(tmp_path: Path) -> None:
    first = new_out_dir(tmp_path, NOON)
    assert first == tmp_path / "run-20261225-120005"
    first.mkdir()
    second = new_out_dir(tmp_path, NOON)  # the same second: another folder
    assert second == tmp_path / "run-20261225-120005-2"
    second.mkdir()
    assert new_out_dir(tmp_path, NOON) == tmp_path / "run-20261225-120005-3"
    assert not any(p.is_file() for p in tmp_path.rglob("*"))  # named, not created


def test_the_default_folder_is_ignored_by_git_and_outside_docs_and_reports() -> None:
    assert DemoOptions().out_dir.parent == DEFAULT_OUT
    assert DEFAULT_OUT.parts[0] not in ("docs", "reports")
    probe = DEFAULT_OUT / "run-20261225-120005" / "map.png"
    ignored = subprocess.run(["git", "check-ignore", "-q", str(probe)], cwd=ROOT, check=False)
    assert ignored.returncode == 0, f"{probe} is not ignored by git"


@pytest.mark.parametrize(("args", "expected_parent"), [([], DEFAULT_OUT), (["--out", "mine"], None)])
def test_the_cli_passes_a_new_folder_unless_out_is_given(
    monkeypatch: pytest.MonkeyPatch, args: list[str], expected_parent: Path | None
) -> None:
    seen: list[DemoOptions] = []

    def fake_run(options: DemoOptions, console: Any = None) -> Any:
        seen.append(options)
        raise uavsched_demo.DemoInputError("stop here")

    monkeypatch.setattr(uavsched_demo, "run_demo_blocking", fake_run)
    result = CliRunner().invoke(app, ["demo", *args])
    assert result.exit_code == 2
    (options,) = seen
    if expected_parent is None:
        assert options.out_dir == Path("mine")
    else:
        assert options.out_dir.parent == expected_parent
        assert options.out_dir.name.startswith("run-")
        assert not options.out_dir.exists()
