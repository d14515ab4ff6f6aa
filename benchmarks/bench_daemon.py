"""The daemon under load: 50 mock vehicles, tasks at a steady rate.

The fleet runs as `uavsched mock` in a child process, mosquitto in another;
this process runs the daemon (greedy policy) and a feeder publishing tasks
over MQTT at a steady rate. Measured: the time from a vehicle's event that
ends a job (mission complete, landed) to the start of its next mission
upload, when the policy gave it one at once (a vehicle left idle by choice
is not a sample) — median and p99 — and the daemon's CPU (this process, feeder
included, which is light) as a share of one core.

Run:  .venv/bin/python benchmarks/bench_daemon.py [--vehicles 50] [--rate 2] [--seconds 60] [--speedup 10]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import aiomqtt
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from mqtt_broker import MosquittoBroker

from mock_vehicle.geo import GeoOrigin
from mock_vehicle.scenarios import generate
from scheduler.config import DaemonConfig
from scheduler.daemon import Daemon


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


async def run(args: argparse.Namespace) -> None:
    scenario = generate("baseline", args.vehicles, 0)
    geo = GeoOrigin(scenario.origin.lat_deg, scenario.origin.lon_deg, scenario.origin.alt_m)
    port = free_udp_port()
    tmp = Path(tempfile.mkdtemp(prefix="bench-daemon-"))
    with MosquittoBroker() as broker:
        stations = []
        for st in scenario.stations:
            lat, lon, _ = geo.to_geodetic(st.east_m, st.north_m)
            stations.append({"id": st.id, "lat_deg": lat, "lon_deg": lon, "pads": st.pads})
        cfg = DaemonConfig.model_validate(
            {
                "fleet_id": "bench",
                "origin": scenario.origin.model_dump(),
                "area": scenario.area.model_dump(),
                "vehicles": [
                    {"id": v.id, "url": f"udpin://127.0.0.1:{port}", "system_id": i + 1}
                    for i, v in enumerate(scenario.fleet.vehicles)
                ],
                "stations": stations,
                "mqtt": {"url": f"mqtt://127.0.0.1:{broker.port}"},
                "store_path": str(tmp / "store.db"),
                "time_scale": args.speedup,
                "vehicle_spec": scenario.fleet.spec.model_dump(),
                "watchdog_s": 1.0,
                "log_level": "WARNING",
            }
        )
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
                rng = np.random.default_rng(0)
                cpu0, wall0 = time.process_time(), time.monotonic()
                n_tasks = int(args.rate * args.seconds)
                for k in range(n_tasks):
                    east, north = rng.uniform(200.0, scenario.area.width_m - 200.0, 2)
                    lat, lon, _ = geo.to_geodetic(east, north)
                    body = {"id": f"b{k}", "lat": lat, "lon": lon, "deadline_in_s": 3000.0, "service_s": 30.0}
                    await client.publish("uavsched/bench/tasks/submit", json.dumps(body).encode(), qos=1)
                    await asyncio.sleep(1.0 / args.rate)
                wall = time.monotonic() - wall0
                cpu = time.process_time() - cpu0
                samples = sorted(daemon.reaction_s)
                counts = daemon.store.counts()
        finally:
            mock.send_signal(signal.SIGINT)
            mock.wait(timeout=20)
    head = f"{args.vehicles} vehicles at speedup {args.speedup:g}"
    print(f"{head}, {n_tasks} tasks at {args.rate:g}/s over {wall:.0f} s")
    if samples:
        p99 = samples[min(len(samples) - 1, int(0.99 * len(samples)))]
        print(
            f"event -> next mission upload: median {statistics.median(samples) * 1000:.1f} ms, "
            f"p99 {p99 * 1000:.1f} ms, max {samples[-1] * 1000:.1f} ms ({len(samples)} samples)"
        )
    print(f"daemon process CPU: {cpu / wall:.1%} of one core")
    print("tasks:", ", ".join(f"{k}={v}" for k, v in counts.items() if v))


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--vehicles", type=int, default=50)
    parser.add_argument("--rate", type=float, default=2.0, help="tasks per wall second")
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--speedup", type=float, default=10.0)
    asyncio.run(run(parser.parse_args()))


if __name__ == "__main__":
    main()
