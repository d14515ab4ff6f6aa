"""README.md's daemon recipe, run as written: broker, mock vehicles, the daemon, a submit over MQTT,
and `status` until the task is completed.

The lines are those of the ```bash block after the `<!-- readme-recipe` comment in README.md,
parsed with shlex: leading `NAME=value` words are the line's environment, a trailing `&` starts
it in the background (as the shell would), `.venv/bin/` is this interpreter's bin directory.
They run in a temporary directory holding a copy of `examples/`, so the daemon's store lands
there, not in the checkout.

Ports: the lines run on the ports they name (MQTT 1883, MAVLink 14540 from examples/fleet.yaml).
Only when one of them is taken on this machine (a mosquitto service on 1883, say) does
`_remap_taken_ports` — the one place that changes anything — move it to a free port: the MQTT
port through `UAVSCHED_MQTT__URL` and the broker's `--port`, the MAVLink port in the copied
fleet file; the test then says so in its output.
"""

from __future__ import annotations

import contextlib
import os
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path

import pytest

from uavsched_testing.brokers import free_port, free_udp_port

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
BEGIN = "<!-- readme-recipe"
END = "<!-- /readme-recipe -->"
VENV_BIN = ".venv/bin/"
MQTT_PORT = 1883
MAVLINK_PORT = 14540
# The README promises a newcomer a completed task within five minutes of starting.
NEWCOMER_BUDGET_S = 300.0
# What a reader waits for in the daemon's log before typing `submit` (the README says so).
READY_LINE = "vehicle uav2 attached"
READY_TIMEOUT_S = 120.0


@dataclass(frozen=True)
class RecipeLine:
    text: str
    env: dict[str, str]
    argv: list[str]
    background: bool


@dataclass
class Running:
    line: RecipeLine
    proc: subprocess.Popen[str]
    log: Path
    outputs: list[str] = field(default_factory=list)

    def text(self) -> str:
        return self.log.read_text(encoding="utf-8", errors="replace")


def recipe_block(readme: str) -> list[str]:
    """The lines of the fenced block after the recipe's marker comment (comments kept)."""
    start = readme.index(BEGIN)
    end = readme.index(END, start)
    block = readme[start:end]
    fence = re.search(r"```bash\n(.*?)```", block, re.DOTALL)
    assert fence is not None, "README.md: no ```bash block between the recipe's markers"
    return [line for line in fence.group(1).splitlines() if line.strip()]


def parse(text: str, bin_dir: Path) -> RecipeLine:
    words = shlex.split(text, comments=True)
    background = words[-1] == "&"
    if background:
        words = words[:-1]
    env: dict[str, str] = {}
    while words and re.fullmatch(r"[A-Z_][A-Z0-9_]*=.*", words[0]):
        name, value = words.pop(0).split("=", 1)
        env[name] = value
    assert words, f"README recipe line runs nothing: {text}"
    assert words[0].startswith(VENV_BIN), f"README recipe line does not run {VENV_BIN}…: {text}"
    program = bin_dir / words[0].removeprefix(VENV_BIN)
    assert program.exists(), f"{program}: not installed beside {sys.executable}"
    return RecipeLine(text, env, [str(program), *words[1:]], background)


def test_recipe_block_is_the_five_lines_an_operator_types() -> None:
    lines = [parse(t, Path(sys.executable).parent) for t in recipe_block(README.read_text(encoding="utf-8"))]
    commands = [line.argv[1] for line in lines]
    assert commands == ["broker", "mock", "run", "submit", "status"]
    assert [line.background for line in lines] == [True, True, True, False, False]
    # One time scale for both sides, as the README says.
    assert lines[1].env == lines[2].env == {"UAVSCHED_TIME_SCALE": "10"}


def _tcp_port_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def _udp_port_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def _remap_taken_ports(lines: list[RecipeLine], fleet_file: Path) -> tuple[list[RecipeLine], list[str]]:
    """The recipe on free ports where the written ones are taken here; and what was moved."""
    notes: list[str] = []
    if not _udp_port_free(MAVLINK_PORT):
        udp = free_udp_port()
        text = fleet_file.read_text(encoding="utf-8")
        fleet_file.write_text(text.replace(f"127.0.0.1:{MAVLINK_PORT}", f"127.0.0.1:{udp}"), encoding="utf-8")
        notes.append(f"MAVLink {MAVLINK_PORT} is taken here: the copied fleet file uses {udp}")
    if not _tcp_port_free(MQTT_PORT):
        tcp = free_port()
        moved = []
        for line in lines:
            env = {**line.env, "UAVSCHED_MQTT__URL": f"mqtt://127.0.0.1:{tcp}"}
            argv = [*line.argv, "--port", str(tcp)] if line.argv[1] == "broker" else line.argv
            moved.append(replace(line, env=env, argv=argv))
        lines = moved
        notes.append(f"MQTT {MQTT_PORT} is taken here: the recipe runs on {tcp}")
    return lines, notes


@contextlib.contextmanager
def background(workdir: Path) -> Iterator[list[Running]]:
    """The background lines; on exit each gets SIGINT (Ctrl-C), last started first."""
    running: list[Running] = []
    try:
        yield running
    finally:
        for r in reversed(running):
            if r.proc.poll() is None:
                r.proc.send_signal(signal.SIGINT)
                try:
                    r.proc.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    r.proc.kill()
                    r.proc.wait(timeout=10)


def _start(line: RecipeLine, workdir: Path, index: int) -> Running:
    log = workdir / f"line{index}-{line.argv[1]}.log"
    with log.open("w", encoding="utf-8") as sink:
        proc = subprocess.Popen(
            line.argv,
            cwd=workdir,
            env={**os.environ, **line.env},
            stdin=subprocess.DEVNULL,
            stdout=sink,
            stderr=subprocess.STDOUT,
            text=True,
        )
    return Running(line, proc, log)


def _run(line: RecipeLine, workdir: Path, timeout_s: float = 60.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        line.argv,
        cwd=workdir,
        env={**os.environ, **line.env},
        capture_output=True,
        text=True,
        timeout=timeout_s,
    )


def _wait_for(r: Running, needle: str, timeout_s: float, others: list[Running]) -> None:
    deadline = time.monotonic() + timeout_s
    while needle not in r.text():
        for other in others:
            assert other.proc.poll() is None, f"{other.line.text!r} exited:\n{other.text()[-3000:]}"
        assert (
            time.monotonic() < deadline
        ), f"no {needle!r} from {r.line.text!r} in {timeout_s:g} s:\n{r.text()[-3000:]}"
        time.sleep(0.2)


def test_the_readme_recipe_gets_a_task_completed_on_mock_vehicles(tmp_path: Path) -> None:
    shutil.copytree(ROOT / "examples", tmp_path / "examples")
    bin_dir = Path(sys.executable).parent
    lines = [parse(t, bin_dir) for t in recipe_block(README.read_text(encoding="utf-8"))]
    lines, notes = _remap_taken_ports(lines, tmp_path / "examples" / "fleet.yaml")
    for note in notes:
        print(note)
    started = time.monotonic()
    with background(tmp_path) as running:
        for i, line in enumerate(lines[:3]):
            assert line.background
            running.append(_start(line, tmp_path, i))
        broker, mock, daemon = running
        _wait_for(daemon, READY_LINE, READY_TIMEOUT_S, running)
        # The mock started the file's vehicles, named as the daemon names them, on its port.
        assert re.search(r"^uav1: system id 1 on udp://\S+ -> udp://127\.0\.0\.1:\d+$", mock.text(), re.M)
        assert re.search(r"^uav2: system id 2 on udp://\S+ -> udp://127\.0\.0\.1:\d+$", mock.text(), re.M)

        submitted = _run(lines[3], tmp_path)
        assert submitted.returncode == 0, submitted.stderr
        assert '"state":"accepted"' in submitted.stdout

        status_line = lines[4]
        table = ""
        while time.monotonic() - started < NEWCOMER_BUDGET_S:
            shown = _run(status_line, tmp_path)
            assert shown.returncode == 0, shown.stderr
            table = shown.stdout
            if re.search(r"\bt1\b.*\bcompleted\b", table):
                break
            assert not re.search(r"\bt1\b.*\b(failed|expired|cancelled)\b", table), table
            time.sleep(1.0)
        else:
            pytest.fail(f"t1 not completed within {NEWCOMER_BUDGET_S:g} s:\n{table}\n{daemon.text()[-3000:]}")
        elapsed_s = time.monotonic() - started
        print(f"README recipe: t1 completed {elapsed_s:.1f} s after the first line started")
        assert "completed: 1" in table
        for r in running:
            assert r.proc.poll() is None, f"{r.line.text!r} exited early:\n{r.text()[-3000:]}"
    for r in running:
        assert r.proc.returncode == 0, f"{r.line.text!r} did not stop cleanly on Ctrl-C:\n{r.text()[-3000:]}"
    assert "for trying uavsched" in broker.text()  # the broker says what it is for
    assert (tmp_path / "examples" / "uavsched.db").exists()  # the store lands beside the copied file
