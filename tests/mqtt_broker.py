"""A real mosquitto for tests, on a free port of 127.0.0.1, in a temporary directory.

    with MosquittoBroker(users={"daemon": "s3cret"}) as broker:
        ...  # connect to 127.0.0.1:broker.port
        broker.stop()
        broker.start()  # same port, same persisted sessions

Persistence is on by default (saved when the broker stops), so persistent
sessions and their queued QoS 1 messages survive `stop()` / `start()`.
"""

from __future__ import annotations

import getpass
import os
import shutil
import signal
import socket
import subprocess
import tempfile
import time
from pathlib import Path
from types import TracebackType
from typing import Self

_SEARCH = ("/usr/sbin", "/usr/local/sbin", "/usr/bin", "/usr/local/bin")
START_TIMEOUT_S = 10.0


def _find(program: str) -> str:
    path = shutil.which(program) or shutil.which(program, path=os.pathsep.join(_SEARCH))
    if path is None:
        msg = (
            f"{program} is not installed (looked on PATH and in {', '.join(_SEARCH)}); "
            "install the 'mosquitto' package (apt-get install mosquitto) to run the MQTT tests"
        )
        raise RuntimeError(msg)
    return path


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


def _accepts(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.2):
            return True
    except OSError:
        return False


class MosquittoBroker:
    """One mosquitto process; `start()` again after `stop()` reuses the port and the sessions."""

    def __init__(
        self, port: int | None = None, users: dict[str, str] | None = None, *, persistence: bool = True
    ) -> None:
        self._mosquitto = _find("mosquitto")
        self.port = port if port is not None else free_port()
        self.users = dict(users or {})
        self._dir = Path(tempfile.mkdtemp(prefix="uavsched-mosquitto-"))
        self.log_path = self._dir / "mosquitto.log"
        self._proc: subprocess.Popen[bytes] | None = None
        self._conf = self._write_config(persistence)

    def _write_config(self, persistence: bool) -> Path:
        lines = [f"listener {self.port} 127.0.0.1", f"user {getpass.getuser()}"]
        if self.users:
            passwd = self._dir / "passwd"
            tool = _find("mosquitto_passwd")
            for i, (name, password) in enumerate(self.users.items()):
                flags = ["-c", "-b"] if i == 0 else ["-b"]
                subprocess.run(
                    [tool, *flags, str(passwd), name, password], check=True, capture_output=True, timeout=10
                )
            lines += ["allow_anonymous false", f"password_file {passwd}"]
        else:
            lines.append("allow_anonymous true")
        if persistence:
            lines += ["persistence true", f"persistence_location {self._dir}/", "autosave_interval 0"]
        else:
            lines.append("persistence false")
        lines += [f"log_dest file {self.log_path}", "log_type error", "log_type warning", "log_type notice"]
        conf = self._dir / "mosquitto.conf"
        conf.write_text("\n".join(lines) + "\n", encoding="utf-8")
        return conf

    @property
    def running(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    def start(self) -> None:
        if self.running:
            return
        self._proc = subprocess.Popen(
            [self._mosquitto, "-c", str(self._conf)],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
        )
        deadline = time.monotonic() + START_TIMEOUT_S
        while not _accepts(self.port):
            if self._proc.poll() is not None:
                err = self._proc.stderr.read().decode(errors="replace") if self._proc.stderr else ""
                self._proc = None
                msg = f"mosquitto exited at start (port {self.port}): {err.strip()} {self._log_tail()}"
                raise RuntimeError(msg)
            if time.monotonic() > deadline:
                self.stop()
                msg = f"mosquitto did not listen on port {self.port} within {START_TIMEOUT_S:g} s"
                raise RuntimeError(msg)
            time.sleep(0.02)

    def stop(self) -> None:
        """Stop the broker (SIGTERM: it saves its sessions first) and wait for it."""
        proc, self._proc = self._proc, None
        if proc is None:
            return
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=5)
        if proc.stderr is not None:
            proc.stderr.close()

    def _log_tail(self) -> str:
        try:
            return self.log_path.read_text(encoding="utf-8", errors="replace")[-2000:]
        except OSError:
            return ""

    def close(self) -> None:
        self.stop()
        shutil.rmtree(self._dir, ignore_errors=True)

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
