"""What the help says: the top level lists what is there; `run --help` names the policy it flies by
default; `mock --help` offers --config; `broker --help` says it is for trying."""

from __future__ import annotations

from typer.testing import CliRunner

from policies.registry import DEFAULT_POLICY
from scheduler.cli import app


def help_of(*command: str) -> str:
    result = CliRunner().invoke(app, [*command, "--help"], env={"COLUMNS": "200"}, terminal_width=200)
    assert result.exit_code == 0, result.output
    return " ".join(result.output.split())  # rich wraps and frames; the words are what count


def test_the_top_level_help_lists_what_is_there_not_what_is_later() -> None:
    text = help_of()
    assert "(later)" not in text
    for command in ("simulate", "mock", "run", "submit", "status", "demo", "train", "evaluate", "broker"):
        assert f" {command} " in text, command


def test_run_help_gives_the_default_policy() -> None:
    text = help_of("run")
    assert f"by default {DEFAULT_POLICY}" in text
    assert "logged at start" in text


def test_mock_and_broker_help() -> None:
    assert "--config" in help_of("mock")
    text = help_of("broker")
    assert "loopback only" in text
    assert "mosquitto" in text
