"""The bridge's receive path under a big fleet's telemetry, against bare pymavlink parsing.

Traffic: `--vehicles` vehicles (200) each sending `--rate-hz` (10) telemetry
messages a second, one MAVLink 2 frame per datagram as PX4 sends on UDP, in a
fixed cycle of ten: HEARTBEAT, GLOBAL_POSITION_INT ×4, ATTITUDE ×2, SYS_STATUS,
BATTERY_STATUS, and one of MISSION_CURRENT / EXTENDED_SYS_STATE / WIND_COV /
MISSION_ITEM_REACHED in turn (so every vehicle reaches a new mission item, an
event, every four seconds). Positions and battery change from frame to frame.

Two measurements, in one process:

1. **CPU per message** (`--rounds` rounds, interleaved): the same recorded
   byte stream (`--replay-s` seconds of the whole fleet) is fed datagram by
   datagram (a) to a bare pymavlink parser (`MAVLink.parse_buffer`, nothing
   done with the messages) and (b) to a `mavlink_bridge` link's receive path
   (`Link._on_datagram`: decode, route by system/component, update each
   `VehicleState`, publish events to one subscriber per vehicle), no socket
   involved. Timed with the thread's CPU clock; reported: the median over
   rounds of µs per message for each, and bridge / bare (target ≤ 2).
2. **Event latency, live** (`--live-s` seconds): a child process sends the
   traffic over UDP at its real rate to a link (`udpin://`) in this process;
   one consumer per vehicle reads `vehicle.events()`. Reported: the median
   and p99 of send → MISSION_ITEM_REACHED seen by its consumer (ms, one
   monotonic clock for both processes), frames received against sent, and
   this process's CPU per received message (everything: the event loop, the
   socket, the bridge).

Run:  .venv/bin/python benchmarks/bench_bridge.py [--vehicles 200] [--rate-hz 10]
          [--rounds 7] [--replay-s 2] [--live-s 10] [--json]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import socket
import statistics
import subprocess
import sys
import time
from collections.abc import Iterator
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

import mavlink_bridge as mb
from mavlink_bridge.codec import MavlinkCodec

M = mavlink2
CYCLE = ("HB", "GPI", "ATT", "GPI", "SYS", "GPI", "ATT", "GPI", "BAT", "ROT")
ROTATING = ("REACHED", "MC", "ESS", "WIND")
REACHED_ID = M.MAVLINK_MSG_ID_MISSION_ITEM_REACHED


class FleetTraffic:
    """The frames of every vehicle in send order, one tick (1 / rate) at a time."""

    def __init__(self, vehicles: int) -> None:
        self.codecs = [MavlinkCodec(sysid, 1) for sysid in range(1, vehicles + 1)]
        self.frame_no = 0
        self.reached_seq = [0] * vehicles

    def tick(self, k: int) -> Iterator[tuple[int, bytes, int | None]]:
        """(system id, datagram, mission seq if it is a MISSION_ITEM_REACHED) for tick k."""
        slot = CYCLE[k % len(CYCLE)]
        if slot == "ROT":
            slot = ROTATING[(k // len(CYCLE)) % len(ROTATING)]
        for i, codec in enumerate(self.codecs):
            self.frame_no += 1
            seq = None
            if slot == "REACHED":
                self.reached_seq[i] += 1
                seq = self.reached_seq[i]
            yield i + 1, codec.encode(self._message(codec.mav, slot, i, k, seq)), seq

    def _message(self, mav: Any, slot: str, i: int, k: int, seq: int | None) -> Any:
        t_ms = k * 100
        if slot == "HB":
            return mav.heartbeat_encode(2, 12, 129, 67371008, 4)
        if slot == "GPI":
            lat = int(473977420 + 37 * k + 1000 * i)
            return mav.global_position_int_encode(
                t_ms, lat, 85455940, 518000, 30000, 120, -40, 0, 9000 + k % 100
            )
        if slot == "ATT":
            return mav.attitude_encode(t_ms, 0.01, -0.02, 1.57, 0.0, 0.0, 0.0)
        if slot == "SYS":
            return mav.sys_status_encode(
                0x1000002F, 0x1000002F, 0x1000002F, 500, 22800, 1500, 90 - k % 50, 0, 0, 0, 0, 0, 0
            )
        if slot == "BAT":
            volts = [3800] * 4 + [65535] * 6
            return mav.battery_status_encode(0, 0, 3, 2500, volts, 1500, -1, -1, 90 - k % 50, 0, 1)
        if slot == "MC":
            return mav.mission_current_encode(k % 7, 8, 2)
        if slot == "ESS":
            return mav.extended_sys_state_encode(0, 2)
        if slot == "WIND":
            return mav.wind_cov_encode(t_ms * 1000, 3.0, -1.5, 0.0, 0.4, 0.4, 30.0, 1.0, 1.0)
        return mav.mission_item_reached_encode(seq or 0)


def record(vehicles: int, rate_hz: float, seconds: float) -> list[bytes]:
    traffic = FleetTraffic(vehicles)
    ticks = max(1, round(seconds * rate_hz))
    return [data for k in range(ticks) for _, data, _ in traffic.tick(k)]


# ---- 1. CPU per message, replayed ----


def time_bare(datagrams: list[bytes]) -> float:
    parser = M.MAVLink(None)
    parser.robust_parsing = True
    parse = parser.parse_buffer
    t0 = time.thread_time()
    for d in datagrams:
        parse(d)
    return time.thread_time() - t0


async def time_bridge(datagrams: list[bytes], vehicles: int) -> tuple[float, int]:
    """CPU seconds of the link's receive path over the stream, and the events published."""
    link = mb.Link("udpin://127.0.0.1:0")  # never opened: fed directly
    addr = ("127.0.0.1", 14550)
    hello = FleetTraffic(vehicles)
    for _, data, _ in hello.tick(0):  # discover every vehicle before the clock starts
        link._on_datagram(data, addr)
    streams = [v.events() for v in link.vehicles()]  # the daemon reads every vehicle's events
    feed = link._on_datagram
    t0 = time.thread_time()
    for d in datagrams:
        feed(d, addr)
    cpu = time.thread_time() - t0
    events = sum(v._hub._subs[0].queue.qsize() + v._hub._subs[0].dropped for v in link.vehicles())
    for s in streams:
        await s.aclose()  # type: ignore[attr-defined]
    return cpu, events


async def replay(args: argparse.Namespace) -> dict[str, Any]:
    datagrams = record(args.vehicles, args.rate_hz, args.replay_s)
    n = len(datagrams)
    bare_us: list[float] = []
    bridge_us: list[float] = []
    events = 0
    for r in range(args.rounds):
        order = ("bare", "bridge") if r % 2 == 0 else ("bridge", "bare")
        for which in order:
            if which == "bare":
                bare_us.append(time_bare(datagrams) / n * 1e6)
            else:
                cpu, events = await time_bridge(datagrams, args.vehicles)
                bridge_us.append(cpu / n * 1e6)
    ratios = [b / a for a, b in zip(bare_us, bridge_us, strict=True)]
    return {
        "replay_messages": n,
        "replay_events": events,
        "bare_us_per_msg_median": statistics.median(bare_us),
        "bridge_us_per_msg_median": statistics.median(bridge_us),
        "overhead_ratio_median": statistics.median(ratios),
    }


# ---- 2. event latency, live over UDP ----


def send_main(port: int, vehicles: int, rate_hz: float, seconds: float) -> None:
    """The child: send the traffic at its real rate; print the send times of the events."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    dest = ("127.0.0.1", port)
    traffic = FleetTraffic(vehicles)
    period = 1.0 / rate_hz
    sent: list[tuple[int, int, float]] = []
    frames = 0
    start = time.monotonic()
    ticks = round(seconds * rate_hz)
    batch = max(1, vehicles // 10)  # spread each tick's frames over the tick
    for k in range(ticks):
        t_tick = start + k * period
        for j, (sysid, data, seq) in enumerate(traffic.tick(k)):
            if j % batch == 0:
                delay = t_tick + period * j / vehicles - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            if seq is not None:
                sent.append((sysid, seq, time.monotonic()))
            sock.sendto(data, dest)
            frames += 1
    json.dump({"frames": frames, "sent": sent}, sys.stdout)


async def consume(vehicle: mb.Vehicle, seen: dict[tuple[int, int], float]) -> None:
    async for event in vehicle.events():
        if event.kind is mb.EventKind.MISSION_ITEM_REACHED and event.seq is not None:
            seen[(vehicle.system_id, event.seq)] = time.monotonic()


async def live(args: argparse.Namespace) -> dict[str, Any]:
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    seen: dict[tuple[int, int], float] = {}
    async with mb.connect(f"udpin://127.0.0.1:{port}", heartbeat_timeout_s=10.0) as link:
        child = await asyncio.create_subprocess_exec(
            sys.executable,
            __file__,
            "--send",
            str(port),
            "--vehicles",
            str(args.vehicles),
            "--rate-hz",
            str(args.rate_hz),
            "--live-s",
            str(args.live_s),
            stdout=subprocess.PIPE,
        )
        consumers: list[asyncio.Task[None]] = []
        known: set[int] = set()
        cpu0, frames0 = time.process_time(), link.stats.frames_in
        wall0 = time.monotonic()
        reader = asyncio.ensure_future(child.communicate())
        while not reader.done():
            for v in link.vehicles():
                if v.system_id not in known:
                    known.add(v.system_id)
                    consumers.append(asyncio.create_task(consume(v, seen)))
            await asyncio.wait({reader}, timeout=0.05)
        await asyncio.sleep(0.2)  # let the last datagrams through
        cpu, wall = time.process_time() - cpu0, time.monotonic() - wall0
        frames = link.stats.frames_in - frames0
        for task in consumers:
            task.cancel()
        await asyncio.gather(*consumers, return_exceptions=True)
    out, _ = reader.result()
    report = json.loads(out)
    lat_ms = sorted((seen[(s, q)] - t) * 1e3 for s, q, t in report["sent"] if (s, q) in seen)
    p99 = lat_ms[min(len(lat_ms) - 1, int(0.99 * len(lat_ms)))] if lat_ms else math.nan
    return {
        "live_frames_sent": report["frames"],
        "live_frames_received": frames,
        "live_vehicles_heard": len(known),
        "live_events_sent": len(report["sent"]),
        "live_events_seen": len(lat_ms),
        "event_latency_ms_median": statistics.median(lat_ms) if lat_ms else math.nan,
        "event_latency_ms_p99": p99,
        "live_cpu_us_per_msg": cpu / max(frames, 1) * 1e6,
        "live_cpu_share": cpu / wall,
    }


def run(args: argparse.Namespace) -> dict[str, Any]:
    out: dict[str, Any] = {"vehicles": args.vehicles, "rate_hz": args.rate_hz}
    out.update(asyncio.run(replay(args)))
    out.update(asyncio.run(live(args)))
    print(
        f"{args.vehicles} vehicles × {args.rate_hz:g} Hz = {args.vehicles * args.rate_hz:.0f} msg/s\n"
        f"CPU per message (replay of {out['replay_messages']} frames, median of {args.rounds} rounds):\n"
        f"  bare pymavlink parse   {out['bare_us_per_msg_median']:7.1f} µs\n"
        f"  mavlink_bridge         {out['bridge_us_per_msg_median']:7.1f} µs"
        f"   bridge / bare {out['overhead_ratio_median']:.2f}× (target ≤ 2)\n"
        f"live over UDP ({args.live_s:g} s): {out['live_frames_received']}/{out['live_frames_sent']} frames,"
        f" {out['live_vehicles_heard']} vehicles, this process {out['live_cpu_share']:.0%} of a core,"
        f" {out['live_cpu_us_per_msg']:.1f} µs CPU per message\n"
        f"  event latency send → seen: median {out['event_latency_ms_median']:.2f} ms,"
        f" p99 {out['event_latency_ms_p99']:.2f} ms"
        f" ({out['live_events_seen']}/{out['live_events_sent']} events)"
    )
    if args.json:
        print(json.dumps(out))
    return out


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--vehicles", type=int, default=200)
    p.add_argument("--rate-hz", type=float, default=10.0)
    p.add_argument("--rounds", type=int, default=7)
    p.add_argument("--replay-s", type=float, default=2.0)
    p.add_argument("--live-s", type=float, default=10.0)
    p.add_argument("--json", action="store_true")
    p.add_argument("--send", type=int, metavar="PORT", help=argparse.SUPPRESS)  # the child
    return p.parse_args(argv)


if __name__ == "__main__":
    a = parse_args()
    if a.send is not None:
        send_main(a.send, a.vehicles, a.rate_hz, a.live_s)
    else:
        run(a)
