"""MQTT brokers for tests: a real mosquitto in a temporary directory, or the embedded amqtt one.

    async with start_broker("auto") as broker:      # mosquitto when installed, else embedded
        ...                                          # broker.host, broker.port, broker.url
        await broker.stop()                          # an outage: every client is dropped
        await broker.start()                         # back on the same port, sessions kept

`MosquittoBroker` is the blocking mosquitto process underneath (also usable on
its own, as the benchmarks do). Both kinds keep persistent sessions and their
queued QoS 1 messages across `stop()` / `start()`: mosquitto saves them to its
directory when it stops, the embedded broker keeps them in memory. Only
mosquitto can forget them (`persistence=False`).

`MosquittoBroker.from_config(path, ...)` runs a deployment's own mosquitto.conf
(e.g. examples/mosquitto/mosquitto.conf) in a temporary directory: every
`listener` moves to a free port (`broker.ports[1883]`), paths under
/etc/mosquitto/ and /var/lib/mosquitto/ point into the directory, where
`users` become the password file and `files` are copied (the ACL, certificates).
"""

from __future__ import annotations

import asyncio
import contextlib
import getpass
import os
import re
import shutil
import signal
import socket
import subprocess
import tempfile
import time
from abc import ABC, abstractmethod
from collections.abc import AsyncIterator, Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, ClassVar, Final, Literal, Self

if TYPE_CHECKING:
    from scheduler.embedded_broker import EmbeddedBroker

BrokerKind = Literal["mosquitto", "embedded"]
BrokerChoice = Literal["auto", "mosquitto", "embedded"]
BROKER_CHOICES: Final[tuple[BrokerChoice, ...]] = ("auto", "mosquitto", "embedded")

# Debian and Ubuntu put mosquitto in /usr/sbin, which is not on an ordinary user's PATH.
_SEARCH: Final = ("/usr/sbin", "/usr/local/sbin", "/usr/bin", "/usr/local/bin")
START_TIMEOUT_S: Final = 10.0
LOOPBACK: Final = "127.0.0.1"
# Where a deployment's mosquitto.conf keeps its files (Debian's layout); `from_config` maps both
# into the broker's temporary directory.
CONFIG_DIRS: Final = ("/etc/mosquitto/", "/var/lib/mosquitto/")
_LISTENER_RE: Final = re.compile(r"^(\s*listener\s+)(\d+)((?:\s+\S+)?)\s*$")
# Lines of a deployment config that a test broker replaces with its own.
_REPLACED: Final = ("user", "log_dest", "log_type", "pid_file", "include_dir")


class BrokerUnavailable(RuntimeError):  # noqa: N818 - reads as a condition, like FileNotFoundError
    """The broker a test asked for cannot run here; `kind` is the one that is missing."""

    def __init__(self, kind: BrokerKind, reason: str) -> None:
        super().__init__(reason)
        self.kind: BrokerKind = kind
        self.reason = reason


def find_program(program: str) -> str | None:
    """The path of `program` on PATH or in the sbin/bin directories, or None."""
    return shutil.which(program) or shutil.which(program, path=os.pathsep.join(_SEARCH))


def mosquitto_available() -> bool:
    return find_program("mosquitto") is not None


def _require(program: str) -> str:
    path = find_program(program)
    if path is None:
        msg = (
            f"{program} is not installed (looked on PATH and in {', '.join(_SEARCH)}); "
            "install the 'mosquitto' package (apt-get install mosquitto), or use the embedded broker"
        )
        raise BrokerUnavailable("mosquitto", msg)
    return path


def free_port(host: str = LOOPBACK) -> int:
    """A TCP port on `host` that nothing listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        port: int = sock.getsockname()[1]
        return port


def free_udp_port(host: str = LOOPBACK) -> int:
    """A UDP port on `host` that nothing is bound to right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind((host, 0))
        port: int = sock.getsockname()[1]
        return port


def accepts_connections(port: int, host: str = LOOPBACK, timeout_s: float = 0.2) -> bool:
    """Whether something accepts TCP connections on host:port now."""
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return True
    except OSError:
        return False


class MosquittoBroker:
    """One mosquitto process on 127.0.0.1; `start()` again after `stop()` reuses the port and the sessions.

        with MosquittoBroker(users={"daemon": "s3cret"}) as broker:
            ...  # connect to 127.0.0.1:broker.port
            broker.stop()
            broker.start()  # same port, same persisted sessions

    Persistence is on by default (saved when the broker stops), so persistent
    sessions and their queued QoS 1 messages survive `stop()` / `start()`.
    Raises `BrokerUnavailable` when mosquitto (or, with users, mosquitto_passwd) is missing.
    """

    host: ClassVar[str] = LOOPBACK

    def __init__(
        self,
        port: int | None = None,
        users: Mapping[str, str] | None = None,
        *,
        persistence: bool = True,
        _config: Path | None = None,
        _files: Mapping[str, Path] | None = None,
    ) -> None:
        self._mosquitto = _require("mosquitto")
        self.port = port if port is not None else free_port()
        self.users = dict(users or {})
        self.ports: dict[int, int] = {}
        """A deployment config's listener port → the port it listens on here (`from_config`)."""
        self._dir = Path(tempfile.mkdtemp(prefix="uavsched-mosquitto-"))
        self.log_path = self._dir / "mosquitto.log"
        self._proc: subprocess.Popen[bytes] | None = None
        try:
            if _config is None:
                self._conf = self._write_config(persistence)
            else:
                self._conf = self._adapt_config(_config, dict(_files or {}))
        except BaseException:
            shutil.rmtree(self._dir, ignore_errors=True)
            raise

    @classmethod
    def from_config(
        cls,
        config: Path | str,
        users: Mapping[str, str] | None = None,
        files: Mapping[str, Path] | None = None,
    ) -> MosquittoBroker:
        """A broker running the mosquitto.conf at `config`, in a temporary directory.

        Every `listener PORT [ADDRESS]` listens on a free port of 127.0.0.1 instead (`ports`
        maps the config's port to it; `port` is the first listener's). Paths under
        /etc/mosquitto/ and /var/lib/mosquitto/ are taken inside the directory: `users`
        (name → password) are written with mosquitto_passwd to `passwd` there, and `files`
        (name inside the directory → source) are copied in, e.g. `{"acl": shipped_acl,
        "certs/ca.crt": ...}`. The config's `user`, logging and pid lines are replaced: the
        broker runs as the current user and logs everything (denials included) to `log_path`.
        """
        return cls(users=users, _config=Path(config), _files=files)

    @property
    def directory(self) -> Path:
        """The broker's temporary directory (config, password file, persistence, log)."""
        return self._dir

    def log_text(self) -> str:
        """Everything the broker has logged so far."""
        try:
            return self.log_path.read_text(encoding="utf-8", errors="replace")
        except OSError:
            return ""

    @property
    def url(self) -> str:
        return f"mqtt://{self.host}:{self.port}"

    @property
    def pid(self) -> int | None:
        """The running process's id, or None when stopped."""
        return self._proc.pid if self.running and self._proc is not None else None

    def _write_passwd(self) -> Path:
        passwd = self._dir / "passwd"
        tool = _require("mosquitto_passwd")
        for i, (name, password) in enumerate(self.users.items()):
            flags = ["-c", "-b"] if i == 0 else ["-b"]
            subprocess.run(
                [tool, *flags, str(passwd), name, password], check=True, capture_output=True, timeout=10
            )
        return passwd

    def _adapt_config(self, source: Path, files: dict[str, Path]) -> Path:
        if self.users:
            self._write_passwd()
        for name, src in files.items():
            dest = self._dir / name
            dest.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src, dest)
        lines = _adapt_lines(source.read_text(encoding="utf-8").splitlines(), f"{self._dir}/", self.ports)
        if not self.ports:
            raise ValueError(f"{source}: no listener line")
        self.port = next(iter(self.ports.values()))
        lines += [f"user {getpass.getuser()}", f"log_dest file {self.log_path}", "log_type all"]
        conf = self._dir / "mosquitto.conf"
        conf.write_text("\n".join(lines) + "\n", encoding="utf-8")
        return conf

    def _write_config(self, persistence: bool) -> Path:
        lines = [f"listener {self.port} {self.host}", f"user {getpass.getuser()}"]
        if self.users:
            passwd = self._write_passwd()
            lines += ["allow_anonymous false", f"password_file {passwd}"]
        else:
            lines.append("allow_anonymous true")
        if persistence:
            # autosave 0: written only on exit, so a stop()/start() pair behaves like a clean restart.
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
        # Every listener: the kernel accepts on the first one while mosquitto still opens the next.
        ports = list(self.ports.values()) or [self.port]
        while not all(accepts_connections(port, self.host) for port in ports):
            if self._proc.poll() is not None:
                err = self._proc.stderr.read().decode(errors="replace") if self._proc.stderr else ""
                if self._proc.stderr is not None:
                    self._proc.stderr.close()
                self._proc = None
                msg = f"mosquitto exited at start (port {self.port}): {err.strip()} {self._log_tail()}"
                raise RuntimeError(msg)
            if time.monotonic() > deadline:
                self.stop()
                msg = f"mosquitto did not listen on ports {ports} within {START_TIMEOUT_S:g} s"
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
        return self.log_text()[-2000:]

    def close(self) -> None:
        self.stop()
        shutil.rmtree(self._dir, ignore_errors=True)

    def __enter__(self) -> Self:
        try:
            self.start()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def _adapt_lines(lines: Sequence[str], directory: str, ports: dict[int, int]) -> list[str]:
    """A deployment config's lines for a test broker: listeners on free loopback ports (recorded
    in `ports`), the config directories mapped to `directory`, its own user and logging dropped."""
    out: list[str] = []
    for line in lines:
        words = line.split()
        if words and words[0] in _REPLACED:
            continue
        match = _LISTENER_RE.match(line)
        if match:
            ports[int(match.group(2))] = port = free_port()
            line = f"{match.group(1)}{port} {LOOPBACK}"
        for prefix in CONFIG_DIRS:
            line = line.replace(prefix, directory)
        out.append(line)
    return out


class MqttBroker(ABC):
    """A running broker of either kind, as the fixtures hand it out.

    `host`, `port`, `url` say where it is; `users` (name → password) is empty for
    an anonymous broker. `await stop()` / `await start()` make an outage: every
    client connection drops, and it comes back on the same port with the
    persistent sessions it had (unless it is a mosquitto started with
    `persistence=False`).
    """

    kind: ClassVar[BrokerKind]

    def __init__(self, host: str, port: int, users: Mapping[str, str]) -> None:
        self.host = host
        self.port = port
        self.users: dict[str, str] = dict(users)

    @property
    def url(self) -> str:
        return f"mqtt://{self.host}:{self.port}"

    @property
    @abstractmethod
    def running(self) -> bool: ...

    @abstractmethod
    async def stop(self) -> None: ...

    @abstractmethod
    async def start(self) -> None: ...

    def __repr__(self) -> str:
        return f"<{self.kind} MQTT broker {self.url}{'' if self.running else ' (stopped)'}>"


class MosquittoHandle(MqttBroker):
    kind: ClassVar[BrokerKind] = "mosquitto"

    def __init__(self, process: MosquittoBroker) -> None:
        super().__init__(process.host, process.port, process.users)
        self.process = process

    @property
    def running(self) -> bool:
        return self.process.running

    @property
    def pid(self) -> int | None:
        return self.process.pid

    async def stop(self) -> None:
        # The process takes a few ms to save and exit: off the loop, so clients see the drop as it happens.
        await asyncio.to_thread(self.process.stop)

    async def start(self) -> None:
        await asyncio.to_thread(self.process.start)


class EmbeddedHandle(MqttBroker):
    kind: ClassVar[BrokerKind] = "embedded"

    def __init__(self, broker: EmbeddedBroker) -> None:
        super().__init__(broker.host, broker.port, broker.users)
        self.broker = broker

    @property
    def running(self) -> bool:
        return self.broker.running

    async def stop(self) -> None:
        await self.broker.stop()

    async def start(self) -> None:
        await self.broker.start()


def resolve_kind(choice: BrokerChoice, *, persistence: bool = True) -> BrokerKind:
    """Which broker `choice` means here: `auto` is mosquitto when installed, else embedded.

    Raises `BrokerUnavailable` when the choice cannot be met (`persistence=False` needs mosquitto).
    """
    if choice not in BROKER_CHOICES:
        raise ValueError(f"broker kind must be one of {', '.join(BROKER_CHOICES)}, got {choice!r}")
    if not persistence:
        why = "persistence=False needs mosquitto: the embedded broker always keeps its sessions"
        if choice == "embedded":
            raise BrokerUnavailable("mosquitto", why)
        if not mosquitto_available():
            raise BrokerUnavailable("mosquitto", f"{why}, and mosquitto is not installed")
        return "mosquitto"
    if choice == "auto":
        return "mosquitto" if mosquitto_available() else "embedded"
    return choice


@contextlib.asynccontextmanager
async def start_broker(
    kind: BrokerChoice = "auto",
    *,
    users: Mapping[str, str] | None = None,
    persistence: bool = True,
) -> AsyncIterator[MqttBroker]:
    """A broker on a free port of 127.0.0.1 for the duration of the block; gone (process,
    port, temporary directory) when it ends. Raises `BrokerUnavailable` when that kind cannot run."""
    resolved = resolve_kind(kind, persistence=persistence)
    if resolved == "mosquitto":
        # Starting mosquitto blocks for a few tens of ms until it listens: off the loop.
        process = await asyncio.to_thread(MosquittoBroker, users=users, persistence=persistence)
        try:
            await asyncio.to_thread(process.start)
            yield MosquittoHandle(process)
        finally:
            await asyncio.to_thread(process.close)
        return
    try:
        from scheduler.embedded_broker import EmbeddedBroker
    except ImportError as exc:
        raise BrokerUnavailable("embedded", f"the embedded broker cannot be imported: {exc}") from exc
    async with EmbeddedBroker(LOOPBACK, 0, users=users) as embedded:
        yield EmbeddedHandle(embedded)
