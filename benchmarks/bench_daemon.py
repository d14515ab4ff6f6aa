"""The daemon under load: submission intake, then 50 mock vehicles at a steady task rate, drained.

Two phases, in this one process, with mosquitto in a child process (queue settings as
docs/daemon.md asks):

1. Intake: `--flood` submissions published by `--clients` MQTT clients while the daemon is
   away (the broker queues them for its persistent session, as it would during a burst
   faster than the daemon); the intake rate is the submissions answered per second, from the
   daemon's start to the last answer; its vehicles are absent, so intake is all it does.
   Run twice side by side: the
   baseline commits each submission in its own transaction (`intake_batch_max = 1`, the old
   behaviour's one fsync per submission), the daemon as shipped commits a burst per
   transaction. Reported: both rates and their ratio.
2. Dispatch: the fleet runs as `uavsched mock` in a child process; the daemon (greedy) takes
   tasks at `--rate` per second for `--seconds`, then the drain waits (up to `--drain-s`) until
   every task is finished. Measured: the time from a vehicle's event that ends a job (mission
   complete of a served task; the end of a charge) to the start of its next mission upload,
   when the policy gave it one at once (a vehicle left idle by choice is not a sample) —
   median, p99, max; the daemon's CPU (this process, feeder included) as a share of one core;
   and what is still open at the end (nothing should be).

   With `--backlog N` the dispatch phase runs twice, each with its own daemon, store and mock
   fleet: as above, then with N open tasks submitted first (deadlines a day of mission time
   away, so none expires during the run) and taken in before the feed starts. Printed side by
   side: event -> upload median and p95 over the feed (and the drain, if any: give
   `--drain-s 0` to compare the same window), the samples, and this process's resident memory
   (VmRSS from /proc/self/status: once the vehicles are attached, after the backlog is stored,
   at the end; and the peak, VmHWM). The process holds the daemon only (the fleet is a child),
   but also the benchmark's own MQTT client, and Python returns little memory to the system:
   the backlog's cost is the rise from "attached" to "backlog stored" within one run.

3. Paced flood (`--flood-rate R --flood-seconds S`, off by default): R submissions a second for
   S seconds, live, into a running daemon, on a mosquitto that runs the shipped
   examples/mosquitto/mosquitto.conf and its ACL as they are (listeners moved to free ports;
   the daemon logs in as `uavsched-demo`, the publisher as `dispatch-demo`, the answers are
   read as `observer-demo`). The publisher is `uavsched_testing.flood` in a child process, a
   raw-socket MQTT client whose rate is what the broker PUBACKed; every eleventh submission
   resubmits an id sent a tenth of a second before. The daemon's vehicles are absent (intake
   is all it does) and its limits are the shipped defaults unless `--max-open-tasks` /
   `--max-pending` say otherwise: what exceeds them is answered `rejected: overloaded`.
   Printed: the rate achieved, distinct ids, answered accepted / rejected (by reason) /
   unanswered, stored, the intake rate and the time to drain (last PUBACK to last answer).
   Exits 1 unless every id was answered and stored exactly when accepted.

Run:  .venv/bin/python benchmarks/bench_daemon.py [--vehicles 50] [--rate 2] [--seconds 60]
      [--speedup 10] [--drain-s 600] [--flood 3000] [--clients 4]
      [--flood-rate 1000 --flood-seconds 10 [--max-open-tasks N] [--max-pending N]]
      [--backlog 5000]
The flood alone: --flood 0 --seconds 0 --flood-rate 1000 --flood-seconds 10
A backlog's cost, short: --flood 0 --backlog 5000 --seconds 40 --drain-s 0
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import json
import logging
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import aiomqtt
import numpy as np

from mock_vehicle.geo import GeoOrigin
from mock_vehicle.scenarios import Scenario, generate
from scheduler.config import DaemonConfig
from scheduler.daemon import Daemon
from scheduler.store import TaskState
from uavsched_testing.brokers import MosquittoBroker
from uavsched_testing.certs import make_pki
from uavsched_testing.flood import reason_kind

BROKER_SETTINGS = ("max_queued_messages 100000", "max_queued_bytes 0")  # as docs/daemon.md
SHIPPED = Path(__file__).resolve().parents[1] / "examples" / "mosquitto"
FLOOD_USERS = {"uavsched-demo": "daemon-pw", "dispatch-demo": "dispatch-pw", "observer-demo": "observer-pw"}
RESUBMIT_EVERY = 11  # every eleventh submission repeats an id ...
RESUBMIT_BACK = 100  # ... sent this many submissions before (0.1 s at 1000/s)
BACKLOG_DEADLINE_IN_S = 86_400.0  # mission seconds: a day away, nothing of the backlog expires


class Broker(MosquittoBroker):
    def _write_config(self, persistence: bool) -> Path:
        conf = super()._write_config(persistence)
        with conf.open("a", encoding="utf-8") as f:
            f.write("\n".join(BROKER_SETTINGS) + "\n")
        return conf


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def config(
    scenario: Scenario, broker: MosquittoBroker, store: Path, port: int, fleet: str, **extra: Any
) -> DaemonConfig:
    geo = GeoOrigin(scenario.origin.lat_deg, scenario.origin.lon_deg, scenario.origin.alt_m)
    stations = []
    for st in scenario.stations:
        lat, lon, _ = geo.to_geodetic(st.east_m, st.north_m)
        stations.append({"id": st.id, "lat_deg": lat, "lon_deg": lon, "pads": st.pads})
    return DaemonConfig.model_validate(
        {
            "fleet_id": fleet,
            "origin": scenario.origin.model_dump(),
            "area": scenario.area.model_dump(),
            "vehicles": [
                {"id": v.id, "url": f"udpin://127.0.0.1:{port}", "system_id": i + 1}
                for i, v in enumerate(scenario.fleet.vehicles)
            ],
            "stations": stations,
            "mqtt": {"url": f"mqtt://127.0.0.1:{broker.port}", "client_id": f"bench-{fleet}"},
            "store_path": str(store),
            # The dispatcher's own cost is what this measures: greedy, as its baseline figures were.
            "policy": "greedy",
            "vehicle_spec": scenario.fleet.spec.model_dump(),
            "watchdog_s": 1.0,
            "log_level": "WARNING",
            **extra,
        }
    )


def bodies(
    scenario: Scenario, prefix: str, n: int, seed: int, deadline_in_s: float = 3000.0
) -> list[tuple[str, bytes]]:
    geo = GeoOrigin(scenario.origin.lat_deg, scenario.origin.lon_deg, scenario.origin.alt_m)
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        east, north = rng.uniform(200.0, scenario.area.width_m - 200.0, 2)
        lat, lon, _ = geo.to_geodetic(east, north)
        body = {
            "id": f"{prefix}{k}",
            "lat": lat,
            "lon": lon,
            "deadline_in_s": deadline_in_s,
            "service_s": 30.0,
        }
        out.append((f"{prefix}{k}", json.dumps(body).encode()))
    return out


async def intake_rate(
    scenario: Scenario, broker: Broker, tmp: Path, n: int, clients: int, batch_max: int, label: str
) -> float:
    """Submissions taken in per second: `n` published while the daemon is away (the broker
    queues them for its persistent session), then the time from its start to the last answer.
    The daemon's vehicles are absent: intake is all it does."""
    fleet = f"intake-{label}"
    cfg = config(scenario, broker, tmp / f"{fleet}.db", free_udp_port(), fleet,
                 max_open_tasks=n + 1, max_pending_submissions=n + 1)  # fmt: skip
    async with Daemon(cfg):
        pass  # the broker now keeps a session, with its subscriptions, for this client id
    answered: set[str] = set()
    done = asyncio.Event()
    async with aiomqtt.Client("127.0.0.1", broker.port) as watcher:
        await watcher.subscribe(f"uavsched/{fleet}/tasks/+/status", qos=1)

        async def watch() -> None:
            async for msg in watcher.messages:
                answered.add(str(msg.topic).split("/")[-2])
                if len(answered) >= n:
                    done.set()

        async def publish(part: list[tuple[str, bytes]]) -> None:
            async with aiomqtt.Client("127.0.0.1", broker.port) as client:
                for _, body in part:
                    await client.publish(f"uavsched/{fleet}/tasks/submit", body, qos=1)

        work = bodies(scenario, "i", n, seed=1)
        await asyncio.gather(*(publish(work[i::clients]) for i in range(clients)))
        reader = asyncio.create_task(watch())
        daemon = Daemon(cfg)
        daemon.intake_batch_max = batch_max
        start = time.monotonic()
        async with daemon:
            await asyncio.wait_for(done.wait(), timeout=max(60.0, n / 10.0))
            elapsed = time.monotonic() - start
            stored = sum(daemon.store.counts().values())
        reader.cancel()
    if stored != n:
        raise RuntimeError(f"intake {label}: {stored} of {n} stored")
    return n / elapsed


class ShippedBroker(MosquittoBroker):
    """examples/mosquitto/mosquitto.conf as it is, logging as a production broker would: the
    testing kit's `log_type all` writes a line per packet, which would slow the broker down."""

    def _adapt_config(self, source: Path, files: dict[str, Path]) -> Path:
        conf = super()._adapt_config(source, files)
        text = conf.read_text(encoding="utf-8").replace("log_type all", "log_type error\nlog_type warning")
        conf.write_text(text, encoding="utf-8")
        return conf


class AbsentVehicles(logging.Filter):
    """The flood's vehicles are absent on purpose: their 'not heard yet' warnings are noise."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "not heard yet" not in record.getMessage()


def shipped_broker(tmp: Path) -> ShippedBroker:
    pki = make_pki(tmp / "pki")  # the config's TLS listeners need a server certificate
    files = {
        "acl": SHIPPED / "acl",
        "certs/ca.crt": pki.ca_file,
        "certs/server.crt": pki.server.cert_file,
        "certs/server.key": pki.server.key_file,
    }
    broker = ShippedBroker(users=FLOOD_USERS, _config=SHIPPED / "mosquitto.conf", _files=files)
    broker.start()
    return broker


def flood_payloads(scenario: Scenario, n: int) -> list[bytes]:
    """`n` submissions; every RESUBMIT_EVERY-th repeats an id sent RESUBMIT_BACK before."""
    fresh = iter(bodies(scenario, "f", n, seed=2))
    out: list[bytes] = []
    for k in range(n):
        if k % RESUBMIT_EVERY == RESUBMIT_EVERY - 1 and k >= RESUBMIT_BACK:
            out.append(out[k - RESUBMIT_BACK])
        else:
            out.append(next(fresh)[1])
    return out


async def flood(args: argparse.Namespace, scenario: Scenario, tmp: Path) -> bool:
    """The paced flood (module docstring, 3.); True when nothing was lost."""
    n = int(args.flood_rate * args.flood_seconds)
    payloads = tmp / "flood.jsonl"
    payloads.write_bytes(b"\n".join(flood_payloads(scenario, n)) + b"\n")
    limits = {"max_open_tasks": args.max_open_tasks, "max_pending_submissions": args.max_pending}
    broker = await asyncio.to_thread(shipped_broker, tmp)
    logging.getLogger("scheduler.daemon").addFilter(AbsentVehicles())
    try:
        mqtt = {"url": f"mqtt://127.0.0.1:{broker.port}", "username": "uavsched-demo",
                "password": FLOOD_USERS["uavsched-demo"]}  # fmt: skip
        cfg = config(scenario, broker, tmp / "flood.db", free_udp_port(), "demo", mqtt=mqtt,
                     **{k: v for k, v in limits.items() if v is not None})  # fmt: skip
        report_file = tmp / "flood-report.json"
        async with Daemon(cfg) as daemon:
            child = await asyncio.create_subprocess_exec(
                sys.executable, "-m", "uavsched_testing.flood", "--port", str(broker.port),
                "--fleet", "demo", "--payloads", str(payloads), "--rate", str(args.flood_rate),
                "--username", "dispatch-demo", "--password", FLOOD_USERS["dispatch-demo"],
                "--watch-username", "observer-demo", "--watch-password", FLOOD_USERS["observer-demo"],
                "--out", str(report_file),
            )  # fmt: skip
            await child.wait()
            seen = DaemonSide(
                stored={t.id for t in daemon.store.tasks()},
                intake=dict(daemon.intake_counts),
                handler_errors=daemon.bus.counters.handler_errors,
                dropped=daemon.bus.counters.publishes_dropped,
                broker_log=broker.log_text(),
            )
    finally:
        await asyncio.to_thread(broker.close)
    result = json.loads(report_file.read_text(encoding="utf-8"))
    print(
        f"flood: max_open_tasks {cfg.max_open_tasks}, max_pending_submissions "
        f"{cfg.max_pending_submissions}, vehicles absent; broker: examples/mosquitto, as shipped"
    )
    return flood_verdict(result, seen)


@dataclass(frozen=True)
class DaemonSide:
    """What the daemon and the broker hold at the end of the flood."""

    stored: set[str]
    intake: dict[str, int]
    handler_errors: int
    dropped: int
    broker_log: str


def flood_verdict(result: dict[str, Any], seen: DaemonSide) -> bool:
    """Print what the flood did; True when every id was answered and stored exactly when accepted."""
    offered, stored = result["offer"], seen.stored
    accepted, rejected, unanswered = set(result["accepted"]), result["rejected"], result["unanswered"]
    print(f"offered: {result['submissions']} submissions at {offered['rate']:g}/s, {offered['acked']} "
          f"PUBACKed, {offered['acked_rate']:.0f}/s achieved (fewest in a whole second: "
          f"{offered['slowest_second']}), last written at {offered['last_sent_s']:.2f} s, "
          f"PUBACK p99 {offered['ack_latency_p99_s'] * 1000:.1f} ms")  # fmt: skip
    print(f"distinct ids {result['distinct_ids']}: accepted {len(accepted)}, rejected {len(rejected)}, "
          f"unanswered {len(unanswered)}")  # fmt: skip
    for kind, count in collections.Counter(reason_kind(r) for r in rejected.values()).most_common():
        print(f"  rejected {count}: {kind}")
    answered = len(accepted) + len(rejected)
    last = result["last_answer_s"] or float("nan")
    print(f"stored {len(stored)}; intake: {answered} ids ({result['submissions']} submissions) answered "
          f"{last:.1f} s after the first submission: {answered / last:.0f} ids/s, "
          f"{result['submissions'] / last:.0f} submissions/s; drained {last - offered['last_acked_s']:.1f} s "
          f"after the last PUBACK")  # fmt: skip
    print(f"daemon: intake counts {seen.intake}, handler errors {seen.handler_errors}, "
          f"publishes dropped {seen.dropped}")  # fmt: skip
    problems = []
    if unanswered:
        problems.append(f"{len(unanswered)} ids unanswered, e.g. {unanswered[:5]}")
    if stored != accepted:
        problems.append(f"stored but not accepted {sorted(stored - accepted)[:5]}, "
                        f"accepted but not stored {sorted(accepted - stored)[:5]}")  # fmt: skip
    if offered["acked"] != result["submissions"]:
        problems.append(f"only {offered['acked']} of {result['submissions']} submissions PUBACKed")
    if seen.handler_errors or seen.dropped:
        problems.append(f"{seen.handler_errors} handler errors, {seen.dropped} daemon publishes dropped")
    warnings = [line for line in seen.broker_log.splitlines() if "rror" in line or "arning" in line]
    if warnings:
        print("broker warnings:", *warnings[-5:], sep="\n  ")
    print("flood: OK, nothing lost" if not problems else "flood: FAILED: " + "; ".join(problems))
    return not problems


def percentile(sorted_samples: list[float], q: float) -> float:
    return sorted_samples[min(len(sorted_samples) - 1, int(q * len(sorted_samples)))]


def memory_kib() -> dict[str, int]:
    """This process's resident memory now (VmRSS) and at its peak (VmHWM), KiB (Linux)."""
    out = {}
    for line in Path("/proc/self/status").read_text(encoding="utf-8").splitlines():
        key, _, value = line.partition(":")
        if key in ("VmRSS", "VmHWM"):
            out[key] = int(value.split()[0])
    return out


async def submit_backlog(
    daemon: Daemon, client: aiomqtt.Client, scenario: Scenario, fleet: str, n: int
) -> float:
    """`n` open tasks with far deadlines, published at once; the wall seconds until all are stored."""
    start = time.monotonic()
    for _, body in bodies(scenario, "k", n, seed=3, deadline_in_s=BACKLOG_DEADLINE_IN_S):
        await client.publish(f"uavsched/{fleet}/tasks/submit", body, qos=1)
    while sum(daemon.store.counts().values()) < n:
        if time.monotonic() - start > max(120.0, n / 20.0):
            raise RuntimeError(f"backlog: {sum(daemon.store.counts().values())} of {n} stored")
        await asyncio.sleep(0.2)
    return time.monotonic() - start


async def dispatch(
    args: argparse.Namespace, scenario: Scenario, broker: Broker, tmp: Path, backlog: int = 0
) -> dict[str, Any]:
    port = free_udp_port()
    fleet = "bench" if not backlog else "bench-backlog"
    n_feed = int(args.rate * args.seconds)
    limits = {"max_open_tasks": backlog + n_feed + 100, "max_pending_submissions": backlog + n_feed + 100}
    cfg = config(scenario, broker, tmp / f"{fleet}.db", port, fleet, time_scale=args.speedup,
                 **(limits if backlog else {}))  # fmt: skip
    mock = subprocess.Popen(
        [
            sys.executable, "-m", "scheduler.cli", "mock", "--count", str(args.vehicles),
            "--gcs", f"udp://127.0.0.1:{port}", "--scenario", "baseline", "--n", str(args.vehicles),
            "--speedup", str(args.speedup),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        async with Daemon(cfg) as daemon, aiomqtt.Client("127.0.0.1", broker.port) as client:
            while sum(1 for tv in daemon.vehicles.values() if tv.vehicle is not None) < args.vehicles:
                await asyncio.sleep(0.2)
            memory = {"attached": memory_kib()}
            backlog_wall = await submit_backlog(daemon, client, scenario, fleet, backlog) if backlog else 0.0
            memory["backlog stored"] = memory_kib()
            open_at_feed = len(daemon.store.open_tasks())
            daemon.reaction_s.clear()  # the feed's window only (the backlog's intake is not measured)
            cpu0, wall0 = time.process_time(), time.monotonic()
            work = bodies(scenario, "b", n_feed, seed=0)
            for _, body in work:
                await client.publish(f"uavsched/{fleet}/tasks/submit", body, qos=1)
                await asyncio.sleep(1.0 / args.rate)
            feed_wall = time.monotonic() - wall0
            drain0 = time.monotonic()
            while time.monotonic() - drain0 < args.drain_s and not backlog:
                counts = daemon.store.counts()
                if sum(counts.values()) >= len(work) and not any(
                    counts[s] for s in (TaskState.ACCEPTED, TaskState.ASSIGNED, TaskState.IN_PROGRESS)
                ):
                    break
                await asyncio.sleep(1.0)
            wall = time.monotonic() - wall0
            cpu = time.process_time() - cpu0
            memory["end"] = memory_kib()
            return {
                "backlog": backlog,
                "backlog_wall": backlog_wall,
                "open_at_feed": open_at_feed,
                "memory": memory,
                "n_tasks": len(work),
                "feed_wall": feed_wall,
                "drain_wall": time.monotonic() - drain0,
                "cpu_share": cpu / wall,
                "samples": sorted(daemon.reaction_s),
                "counts": daemon.store.counts(),
                "stuck": [(t.id, str(t.state), t.vehicle_id) for t in daemon.store.open_tasks()],
            }
    finally:
        mock.send_signal(signal.SIGINT)
        mock.wait(timeout=30)


async def run(args: argparse.Namespace) -> int:
    scenario = generate("baseline", args.vehicles, 0)
    tmp = Path(tempfile.mkdtemp(prefix="bench-daemon-"))
    ok = True
    if args.flood_rate > 0:
        ok = await flood(args, scenario, tmp)
    with Broker() as broker:
        if args.flood > 0:
            base = await intake_rate(scenario, broker, tmp, args.flood, args.clients, 1, "baseline")
            ours = await intake_rate(scenario, broker, tmp, args.flood, args.clients, 500, "batched")
            print(
                f"intake, {args.flood} submissions from {args.clients} clients: one transaction each "
                f"{base:.0f}/s, a burst per transaction {ours:.0f}/s (x{ours / base:.1f})"
            )
        if args.seconds <= 0:
            return 0 if ok else 1
        r = await dispatch(args, scenario, broker, tmp)
        with_backlog = await dispatch(args, scenario, broker, tmp, args.backlog) if args.backlog else None
    print(
        f"{args.vehicles} vehicles at speedup {args.speedup:g}, {r['n_tasks']} tasks at {args.rate:g}/s "
        f"over {r['feed_wall']:.0f} s, drained in {r['drain_wall']:.0f} s"
    )
    samples = r["samples"]
    if samples:
        print(
            f"event -> next mission upload: median {statistics.median(samples) * 1000:.1f} ms, "
            f"p99 {percentile(samples, 0.99) * 1000:.1f} ms, max {samples[-1] * 1000:.1f} ms "
            f"({len(samples)} samples)"
        )
    print(f"daemon process CPU: {r['cpu_share']:.1%} of one core")
    print("tasks:", ", ".join(f"{k}={v}" for k, v in r["counts"].items() if v))
    print(f"still open at the end: {len(r['stuck'])}", *r["stuck"][:10])
    if with_backlog is not None:
        print_backlog(r, with_backlog)
    return 0 if ok else 1


def print_backlog(plain: dict[str, Any], loaded: dict[str, Any]) -> None:
    """The two dispatch runs side by side (module docstring, 2.)."""

    def ms(r: dict[str, Any], q: float) -> str:
        s = r["samples"]
        return f"{(statistics.median(s) if q == 0.5 else percentile(s, q)) * 1000:.1f}" if s else "-"

    def mib(r: dict[str, Any], when: str, key: str = "VmRSS") -> str:
        return f"{r['memory'][when][key] / 1024:.1f}"

    rows = [
        ("open tasks when the feed starts", str(plain["open_at_feed"]), str(loaded["open_at_feed"])),
        ("backlog stored in (s)", "-", f"{loaded['backlog_wall']:.1f}"),
        ("event -> upload median (ms)", ms(plain, 0.5), ms(loaded, 0.5)),
        ("event -> upload p95 (ms)", ms(plain, 0.95), ms(loaded, 0.95)),
        ("samples", str(len(plain["samples"])), str(len(loaded["samples"]))),
        ("daemon process CPU (share of a core)", f"{plain['cpu_share']:.1%}", f"{loaded['cpu_share']:.1%}"),
        ("RSS, vehicles attached (MiB)", mib(plain, "attached"), mib(loaded, "attached")),
        ("RSS, backlog stored (MiB)", mib(plain, "backlog stored"), mib(loaded, "backlog stored")),
        ("RSS, end (MiB)", mib(plain, "end"), mib(loaded, "end")),
        ("RSS peak, VmHWM (MiB)", mib(plain, "end", "VmHWM"), mib(loaded, "end", "VmHWM")),
        ("still open at the end", str(len(plain["stuck"])), str(len(loaded["stuck"]))),
    ]
    print(f"\n{'':38} {'no backlog':>12} {str(loaded['backlog']) + ' open':>12}")
    for label, a, b in rows:
        print(f"{label:38} {a:>12} {b:>12}")


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--vehicles", type=int, default=50)
    parser.add_argument("--rate", type=float, default=2.0, help="tasks per wall second")
    parser.add_argument("--seconds", type=float, default=60.0, help="feed duration; 0: intake only")
    parser.add_argument("--speedup", type=float, default=10.0)
    parser.add_argument("--drain-s", type=float, default=600.0, help="longest wait for the last tasks")
    parser.add_argument("--flood", type=int, default=3000, help="submissions of the intake phase; 0: skip")
    parser.add_argument("--clients", type=int, default=4, help="publishing clients of the intake phase")
    parser.add_argument("--flood-rate", type=float, default=0.0, help="paced flood, submissions/s; 0: skip")
    parser.add_argument("--flood-seconds", type=float, default=10.0, help="paced flood duration")
    parser.add_argument("--max-open-tasks", type=int, help="daemon limit in the flood (default: shipped)")
    parser.add_argument("--max-pending", type=int, help="daemon max_pending_submissions in the flood")
    parser.add_argument(
        "--backlog", type=int, default=0, help="dispatch again with this many open tasks first"
    )
    sys.exit(asyncio.run(run(parser.parse_args())))


if __name__ == "__main__":
    main()
